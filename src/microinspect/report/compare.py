"""Comparing two inspections of the same surface: their mosaics aligned, findings new / gone / persisting.

The two reports' mosaics are aligned on a pyramid level of about ``ALIGN_SIDE_PX`` on its longer side: SIFT
features, Lowe's ratio test, a RANSAC homography from B's mosaic to A's. The *alignment score* is the share of
the ratio-test matches that RANSAC kept; with fewer than ``MIN_INLIERS`` inliers or a score under ``MIN_SCORE``
the runs are refused as not the same surface (or not alignable), and nothing is written; features are taken
inside the captures' footprints and off the seam outlines the report draws (:func:`_feature_mask`), and an
alignment that disagrees with the partition frames' by over ``ALIGN_AGREE_MM`` (a repeating grid) gives way to
them. Each of B's findings is then mapped into A's mosaic (through the alignment, an affine fit to the finding
pairs, the flights' relative pose fitted in N (:func:`rigid_offsets`) and the neighbours' drift, each with and
without the neighbourhood's image match: :func:`landings`) and matched, one to one and nearest first, to A's
findings of the same class within ``MATCH_MM`` on the surface (mosaic pixels times A's GSD there): matched pairs
persist. A finding left without a partner is looked for again in the other run's *image* (:func:`look_again`:
the neighbourhood aligned, both at the coarser resolution, then the object searched a few millimetres each way):
where the other mosaic still shows it (correlation at least ``SAME_NCC`` and its core differing no more than
``CORE_RATIO_MAX`` times its surroundings) it is *unchanged* (the detector missed it or found a texture there
once), and so is a finding the detector barely passed (``WEAK_SCORE``) that the image does not contradict
strongly (``WEAK_NCC``), and one on a smooth surface whose place still correlates (``SMOOTH_SPREAD``); a finding on
an object the other run found (within ``PART_SIZE_SHARE`` of the larger size: one run boxed a part) persists with
it; where the other run's captures did not cover it, or its neighbourhood straddles the surface's outline
(``OUTLINE_SPREAD``), *unseen*; otherwise A's are *gone* and B's *new*. With the simulator's ``truth.json`` in both
folders the change claims are scored (:mod:`microinspect.report.compare_truth`: ``precision``, ``recall``).
"""

from __future__ import annotations

import html
import json
import logging
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from microinspect.errors import InputError
from microinspect.interfaces.values import json_text
from microinspect.io.run_folder import check_dir_creatable

log = logging.getLogger(__name__)

ALIGN_SIDE_PX = 1200
MIN_INLIERS = 25
MIN_SCORE = 0.3
#: Mosaic features that put B's mosaic farther than this from where the partition frames put it are a
#: repeating pattern's false alignment (set on the trap's day 2 vs day 3: 0.5 m apart; the partition frames' own
#: error on a curved surface is 20-40 mm).
ALIGN_AGREE_MM = 100.0
GUIDED_RADIUS_PX = 24
REFINE_RADIUS_MM = 30.0
REFINE_TOL_MM = 2.5
REFINE_MIN_PAIRS = 4
DRIFT_RADIUS_MM = 40.0
DRIFT_NEIGHBOURS = 4
PART_SIZE_SHARE = 0.75
RIGID_RADIUS_MM = 60.0
RIGID_TOL_MM = 3.0
RIGID_MIN_PAIRS = 5
RIGID_ITERS = 400
MATCH_MM = 5.0
VERIFY_MIN_MM = 1.5
VERIFY_SIZE_SHARE = 0.6
VERIFY_SEARCH_MM = 4.0
VERIFY_MIN_COVERED = 0.7
#: The neighbourhoods (half side, search each way; mm) tried in turn to find the alignment's local error.
CONTEXTS_MM = ((25.0, 12.0), (80.0, 30.0))
CONTEXT_MIN_NCC = 0.5
#: An unpaired finding whose object the other run's image still shows (correlation at least this) is unchanged.
SAME_NCC = 0.92
#: ... and its core differs from the other image's no more than this many times its surroundings do.
CORE_RATIO_MAX = 2.0
#: A finding the detector barely passed (the blob detector's score ``peak / (peak + threshold)`` under this: a
#: peak contrast under 1.5 times its threshold) is claimed changed only where the other image contradicts it
#: strongly: its object correlating under ``WEAK_NCC``, or its core over ``CORE_RATIO_MAX``. Measured on the
#: day pairs (0, 2) and (0, 3) of the tree and (0, 2) of the car and the trap: the wrong claims of findings this
#: weak correlated at 0.67-0.90, the right ones at 0.00-0.55.
WEAK_SCORE = 0.6
WEAK_NCC = 0.6
#: Detectors whose score is 0.5 at their own threshold (the only ones whose score tells how weak a finding is).
WEAK_SCORE_DETECTORS = frozenset({"blob"})
#: A neighbourhood whose grey levels spread more than this straddles the surface's outline (bark against the sky
#: or the ground: 52-76 on the tree's study pairs, against 12-39 on the surface of every scene): the parallax there
#: leaves nothing to tell, found again or not (the 13 outline false detections of the scene-seed study, spreading
#: 62-90, matched their neighbourhood at 0.52-0.80; no right claim spread over 33.7: docs/report.md): unseen.
OUTLINE_SPREAD = 45.0
#: A neighbourhood whose grey levels spread less than this is smooth (a car's paint: 3.0-15.5 on the study pairs,
#: bark 10.5 and a trap's board 10.0 or more): the core ratio there measures pixel noise, so a finding whose place
#: still correlates at ``SMOOTH_NCC`` is unchanged (under 10 the car's right claims correlated at 0.53 or less,
#: 9 of its 11 wrong ones at 0.69-0.99).
SMOOTH_SPREAD = 10.0
SMOOTH_NCC = 0.6
#: An unpaired finding within ``PART_SIZE_SHARE`` times the larger size of a finding of the other run (at most
#: this far; only where that reach exceeds the match's) lies on an object the other run found: no change.
PART_ACROSS_MAX_MM = 30.0
CORE_MIN_MM = 1.5
CORE_CONTEXT_MM = 3.0
#: A pixel footprint's Gaussian sigma, in pixels (the resolutions of two runs are equalised with it).
PIXEL_SIGMA = 0.5
#: compare.json's names for what the look again saw (:class:`Look`'s fields).
_LOOK_KEYS = (("ncc", "r"), ("core_ratio", "core_ratio"), ("context_ncc", "context_r"),
              ("context_spread", "context_spread"))
#: Two runs whose median capture GSDs differ by more than this factor are said to see different detail: a
#: revisit flown from farther away resolves less, and a small target it missed is no evidence it went.
RESOLUTION_RATIO_MAX = 1.2
#: How wide a seam outline drawn over the mosaic is masked (its 3 px line, anti-aliasing and JPEG ringing).
SEAM_MASK_PX = 7
_BG = 38  # the mosaic's background grey (mosaic.BACKGROUND_RGB)


@dataclass(frozen=True)
class Comparison:
    """What :func:`compare_runs` found and wrote.

    Attributes:
        A_H_B: (3, 3) B's full-resolution mosaic pixels -> A's.
        score: the alignment score (RANSAC inlier share); inliers: their number.
        persisting: list of (A finding id, B finding id, distance mm).
        gone: A's finding ids with no match in B; new: B's with none in A.
        out: the folder written (compare.json, compare.html, crops/).
    """

    A_H_B: np.ndarray
    score: float
    inliers: int
    persisting: list[tuple[str, str, float]]
    gone: list[str]
    new: list[str]
    out: Path
    unchanged_a: list[str] = ()
    unchanged_b: list[str] = ()
    unseen_a: list[str] = ()
    unseen_b: list[str] = ()
    truth: dict | None = None
    resolution: dict | None = None

    def counts(self) -> dict:
        out = {"persisting": len(self.persisting), "gone": len(self.gone), "new": len(self.new),
               "unchanged": len(self.unchanged_a) + len(self.unchanged_b),
               "unseen": len(self.unseen_a) + len(self.unseen_b),
               "alignment_score": round(self.score, 4), "inliers": self.inliers}
        if self.truth is not None:
            out.update({"precision": self.truth["precision"], "recall": self.truth["recall"]})
        return out


def _load(run_dir) -> tuple[Path, dict]:
    """The run folder and its report.json, the report built first where there is none or where an older
    microinspect built it (another format: its findings follow older rules)."""
    from microinspect.report.build import REPORT_FORMAT, build_report

    root = Path(run_dir)
    doc_path = root / "report" / "report.json"
    doc = None
    if doc_path.is_file():
        try:
            doc = json.loads(doc_path.read_text())
        except ValueError:
            doc = None  # a damaged report is built again, as a missing one
        if doc is not None and doc.get("format", 1) != REPORT_FORMAT:
            log.info("%s: its report is of format %s, this microinspect writes %d: built again", root,
                     doc.get("format", 1), REPORT_FORMAT)
            doc = None
    if doc is None:
        build_report(root)
        doc = json.loads(doc_path.read_text())
    return root, doc


def _level_image(root: Path, doc: dict) -> tuple[np.ndarray, int]:
    """The pyramid level whose longer side is closest to ALIGN_SIDE_PX (not below it where one is), as grey."""
    levels = doc["pyramid"]["levels"]
    k = 0
    while k + 1 < len(levels) and max(levels[k + 1]["width"], levels[k + 1]["height"]) >= ALIGN_SIDE_PX:
        k += 1
    lv, T, ext = levels[k], doc["pyramid"]["tile"], doc["pyramid"]["ext"]
    img = np.zeros((max(lv["height"], 1), max(lv["width"], 1)), np.uint8)
    for c, r in lv["tiles"]:
        t = cv2.imread(str(root / doc["tiles_dir"] / str(k) / f"{c}_{r}.{ext}"), cv2.IMREAD_GRAYSCALE)
        if t is None:
            raise InputError(f"{root}: mosaic tile {k}/{c}_{r} missing; rebuild with 'microinspect report {root}'")
        h, w = img[r * T:(r + 1) * T, c * T:(c + 1) * T].shape
        img[r * T:r * T + h, c * T:c * T + w] = t[:h, :w]
    return img, k


def _feature_mask(doc: dict, img: np.ndarray, k: int, *, dark: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A pyramid level's image with the seam outlines the report drew over it filled in, and the mask (uint8,
    255) where features may be taken: inside the captures' footprints (not on their edges) and off those
    outlines; with ``dark=False`` also brighter than the background grey (the guided refinement: the few
    features of dark smooth paint match poorly). Two runs of one plan draw their outlines in the same places of
    their own mosaics, so features on them align the outlines, not the surface."""
    f = 2.0 ** -k
    lines = np.zeros(img.shape, np.uint8)
    for poly in _seam_outlines(doc):
        cv2.polylines(lines, [np.round(poly * f).astype(np.int32)], True, 255, max(3, int(round(SEAM_MASK_PX * f)) + 2))
    if lines.any():
        img = cv2.inpaint(img, lines, 3, cv2.INPAINT_TELEA)
    feet = [np.asarray(c["corners_M"], float) for c in doc.get("captures") or [] if c.get("corners_M")]
    if feet:
        mask = np.zeros(img.shape, np.uint8)
        for poly in feet:
            cv2.fillPoly(mask, [np.round(poly * f * 4).astype(np.int32)], 255, cv2.LINE_8, 2)
        mask = cv2.erode(mask, np.ones((5, 5), np.uint8))  # the footprint's own edge is no feature either
    else:
        mask = (img > 45).astype(np.uint8) * 255
    if not dark:
        mask[img <= 45] = 0
    mask[cv2.dilate(lines, np.ones((5, 5), np.uint8)) > 0] = 0
    return img, mask


def align_mosaics(root_a: Path, doc_a: dict, root_b: Path, doc_b: dict) -> tuple[np.ndarray | None, float, int]:
    """``A_H_B`` (3, 3) at full resolution (None when no alignment), the score and the inlier count."""
    ia, ka = _level_image(root_a, doc_a)
    ib, kb = _level_image(root_b, doc_b)
    sift = cv2.SIFT_create(nfeatures=4000)
    # Only the mosaic itself: not the background outside the captures, nor the seam outlines drawn over it.
    ia, mask_a = _feature_mask(doc_a, ia, ka)
    ib, mask_b = _feature_mask(doc_b, ib, kb)
    kpa, da = sift.detectAndCompute(ia, mask_a)
    kpb, db = sift.detectAndCompute(ib, mask_b)
    if da is None or db is None or len(kpa) < MIN_INLIERS or len(kpb) < MIN_INLIERS:
        return None, 0.0, 0
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(db, da, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < 0.75 * n.distance]
    if len(good) < MIN_INLIERS:
        return None, len(good) / max(len(pairs), 1), 0
    src = np.float32([kpb[m.queryIdx].pt for m in good])
    dst = np.float32([kpa[m.trainIdx].pt for m in good])
    H, inl = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
    if H is None:
        return None, 0.0, 0
    n_in = int(inl.sum())
    score = n_in / len(good)
    Sa, Sb = np.diag([2.0 ** ka, 2.0 ** ka, 1.0]), np.diag([2.0 ** kb, 2.0 ** kb, 1.0])
    return Sa @ H @ np.linalg.inv(Sb), score, n_in


def _seam_outlines(doc: dict) -> list[np.ndarray]:
    """The outlines the mosaic draws over its tiles (a capture whose registration refused, or that no pair tied:
    :func:`~microinspect.report.mosaic.render_pyramid`), as (4, 2) mosaic pixels."""
    return [np.asarray(c["corners_M"], float) for c in doc.get("captures") or []
            if c.get("corners_M") and (str(c.get("registration", "")).startswith("refused") or c.get("tied") == 0)]


class _Mosaic:
    """Full-resolution regions of a report's mosaic, read from its level-0 tiles (cached), with the seam
    outlines the report draws over them filled in from the image beside them (``SEAM_MASK_PX`` wide): a drawn
    line is no surface, and two runs draw theirs in different places."""

    def __init__(self, root: Path, doc: dict):
        self.root, self.doc = root, doc
        self.T, self.ext = doc["pyramid"]["tile"], doc["pyramid"]["ext"]
        lv = doc["pyramid"]["levels"][0]
        self.width, self.height = lv["width"], lv["height"]
        self.have = {tuple(t) for t in lv["tiles"]}
        self.seams = _seam_outlines(doc)
        self.footprints = [np.asarray(c["corners_M"], float) for c in doc.get("captures") or [] if c.get("corners_M")]
        self._tiles: dict = {}

    def covered(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """Bool (y1 - y0, x1 - x0): which of those mosaic pixels a capture covers (its placed footprint). Not the
        grey level: a car's dark paint is the mosaic's background grey."""
        out = np.zeros((max(y1 - y0, 1), max(x1 - x0, 1)), np.uint8)
        if not self.footprints:
            return ~_background(self.region(x0, y0, x1, y1))
        for poly in self.footprints:
            lo, hi = poly.min(axis=0), poly.max(axis=0)
            if hi[0] < x0 or hi[1] < y0 or lo[0] >= x1 or lo[1] >= y1:
                continue
            cv2.fillPoly(out, [np.round((poly - [x0, y0]) * 4).astype(np.int32)], 1, cv2.LINE_8, 2)
        return out.astype(bool)

    def _tile(self, c: int, r: int) -> np.ndarray | None:
        if (c, r) not in self._tiles:
            t = None
            if (c, r) in self.have:
                t = cv2.imread(str(self.root / self.doc["tiles_dir"] / "0" / f"{c}_{r}.{self.ext}"),
                               cv2.IMREAD_GRAYSCALE)
            if t is not None and self.seams:
                mask = np.zeros(t.shape, np.uint8)
                for poly in self.seams:
                    q = np.round(poly - [c * self.T, r * self.T]).astype(np.int32)
                    cv2.polylines(mask, [q], True, 255, SEAM_MASK_PX)
                if mask.any():
                    t = cv2.inpaint(t, mask, 3, cv2.INPAINT_TELEA)
            self._tiles[(c, r)] = t
        return self._tiles[(c, r)]

    def region(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """Grey (y1 - y0, x1 - x0) uint8 of mosaic pixels [x0, x1) x [y0, y1); the background outside."""
        from microinspect.report.mosaic import BACKGROUND_RGB

        bg = int(round(np.mean(BACKGROUND_RGB)))
        out = np.full((max(y1 - y0, 1), max(x1 - x0, 1)), bg, np.uint8)
        T = self.T
        for r in range(max(y0, 0) // T, min(y1, self.height) // T + 1):
            for c in range(max(x0, 0) // T, min(x1, self.width) // T + 1):
                t = self._tile(c, r)
                if t is None:
                    continue
                ax0, ay0 = max(x0, c * T), max(y0, r * T)
                ax1, ay1 = min(x1, c * T + t.shape[1]), min(y1, r * T + t.shape[0])
                if ax1 > ax0 and ay1 > ay0:
                    out[ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0] = t[ay0 - r * T:ay1 - r * T, ax0 - c * T:ax1 - c * T]
        return out


def _background(img: np.ndarray) -> np.ndarray:
    return np.abs(img.astype(int) - _BG) <= 2


def _warp_window(H_src_dst: np.ndarray, cx: float, cy: float, R: int):
    """Where the square [cx - R, cx + R] x [cy - R, cy + R] of ``src``'s pixels lies in ``dst``: its side, the box
    of ``dst`` to read (x0, y0, x1, y1) and the homography from that box to the square; box and homography None
    when the box is implausibly large (over 16 Mpx: a degenerate alignment)."""
    x0, y0 = int(round(cx)) - R, int(round(cy)) - R
    side = 2 * R + 1
    corners = np.array([[[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]]], float)
    cd = cv2.perspectiveTransform(corners, np.linalg.inv(H_src_dst))[0]
    bx0, by0 = (int(v) for v in np.floor(cd.min(axis=0)) - 2)
    bx1, by1 = (int(v) for v in np.ceil(cd.max(axis=0)) + 3)
    if (bx1 - bx0) * (by1 - by0) > 16e6:
        return side, None, None
    M = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]]) @ H_src_dst @ \
        np.array([[1.0, 0, bx0], [0, 1.0, by0], [0, 0, 1.0]])
    return side, (bx0, by0, bx1, by1), M


def _warped(dst: _Mosaic, H_src_dst: np.ndarray, cx: float, cy: float, R: int) -> np.ndarray:
    """``dst``'s mosaic in ``src``'s pixels over the square [cx - R, cx + R] x [cy - R, cy + R] (grey)."""
    side, box, M = _warp_window(H_src_dst, cx, cy, R)
    if box is None:
        return np.full((side, side), _BG, np.uint8)
    return cv2.warpPerspective(dst.region(*box), M, (side, side), flags=cv2.INTER_LINEAR, borderValue=_BG)


def _uncovered(m, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """Bool: the pixels of ``m.region(x0, y0, x1, y1)`` no capture covers."""
    cov = getattr(m, "covered", None)
    return ~cov(x0, y0, x1, y1) if cov is not None else _background(m.region(x0, y0, x1, y1))


def _warped_uncovered(dst, H_src_dst: np.ndarray, cx: float, cy: float, R: int) -> np.ndarray:
    """Bool: the pixels of :func:`_warped` no capture of ``dst`` covers."""
    if getattr(dst, "covered", None) is None:
        return _background(_warped(dst, H_src_dst, cx, cy, R))
    side, box, M = _warp_window(H_src_dst, cx, cy, R)
    if box is None:
        return np.ones((side, side), bool)
    cov = dst.covered(*box).astype(np.uint8)
    return cv2.warpPerspective(cov, M, (side, side), flags=cv2.INTER_NEAREST, borderValue=0) == 0


def _best(search: np.ndarray, tmpl: np.ndarray) -> tuple[float, np.ndarray]:
    """Best normalised cross-correlation of ``tmpl`` in ``search`` and its offset from the centre (2,)."""
    ncc = cv2.matchTemplate(search.astype(np.float32), tmpl.astype(np.float32), cv2.TM_CCOEFF_NORMED)
    ncc = np.nan_to_num(ncc, nan=-1.0)
    j, i = np.unravel_index(int(np.argmax(ncc)), ncc.shape)
    return float(ncc[j, i]), np.array([i - (ncc.shape[1] - 1) / 2.0, j - (ncc.shape[0] - 1) / 2.0])


def context_match(src: _Mosaic, dst: _Mosaic, x_src, H_src_dst: np.ndarray, gsd_mm: float):
    """Where ``dst``'s image of the neighbourhood of ``x_src`` lies against the alignment, in ``src`` pixels:
    the neighbourhood (``CONTEXTS_MM``: half side, then search each way; a wider one where the first does not
    match) matched by normalised cross-correlation in ``dst``'s mosaic warped into ``src``'s pixels. Returns
    (the offset (2,), zero where none matches at ``CONTEXT_MIN_NCC``; the best correlation of any neighbourhood
    tried, NaN where none could be; the grey-level spread of the first neighbourhood)."""
    if not np.isfinite(gsd_mm) or gsd_mm <= 0:
        return np.zeros(2), math.nan, math.nan
    cx, cy = (float(v) for v in x_src)
    ix, iy = int(round(cx)), int(round(cy))
    best, spread = math.nan, math.nan
    for ctx_mm, search_mm in CONTEXTS_MM:  # a wider neighbourhood where a smooth one tells nothing
        hc, mc = (int(math.ceil(v / gsd_mm)) for v in (ctx_mm, search_mm))
        ctx = src.region(ix - hc, iy - hc, ix + hc + 1, iy + hc + 1)
        ctx_out = _uncovered(src, ix - hc, iy - hc, ix + hc + 1, iy + hc + 1)
        if not np.isfinite(spread):
            spread = float(ctx[~ctx_out].std()) if (~ctx_out).any() else math.nan
        search = _warped(dst, H_src_dst, cx, cy, hc + mc)
        if _warped_uncovered(dst, H_src_dst, cx, cy, hc + mc).mean() < 1.0 - VERIFY_MIN_COVERED and \
                ctx_out.mean() < 0.5:
            r, off = _best(search, ctx)
            best = r if not np.isfinite(best) else max(best, r)
            if r >= CONTEXT_MIN_NCC:
                return off, best, spread
    return np.zeros(2), best, spread


def local_offset(src: _Mosaic, dst: _Mosaic, x_src, H_src_dst: np.ndarray, gsd_mm: float) -> np.ndarray:
    """The offset of :func:`context_match` alone."""
    return context_match(src, dst, x_src, H_src_dst, gsd_mm)[0]


def align_by_partition_frames(root_a: Path, doc_a: dict, root_b: Path, doc_b: dict):
    """``A_H_B`` from the two runs' stored partition frames (``plan/``): B's frame registered to A's
    (:func:`~microinspect.pipeline.plan_from.register_frames`), through each mosaic's scale and origin on its
    partition frame. Returns (A_H_B or None, the registration)."""
    from microinspect.pipeline.plan_from import load_plan, register_frames

    try:
        pa, pb = load_plan(root_a), load_plan(root_b)
    except InputError as e:
        return None, str(e).split(": ", 1)[-1]
    reg = register_frames(pb.rgb, pb.mask, pa.rgb, pa.mask)
    if not reg.ok:
        return None, reg

    def S(doc):
        m = doc["mosaic"]
        k, (u0, v0) = float(m["scale"]), m["origin_uv"]
        return np.array([[k, 0.0, -k * u0], [0.0, k, -k * v0], [0.0, 0.0, 1.0]])

    return S(doc_a) @ reg.H @ np.linalg.inv(S(doc_b)), reg


def refine_guided(root_a: Path, doc_a: dict, root_b: Path, doc_b: dict, H_prior: np.ndarray):
    """``A_H_B`` refined from a prior by guided feature matching on the alignment level: each of B's SIFT
    features is matched only among A's within ``GUIDED_RADIUS_PX`` of where the prior puts it (a repeating grid
    or a smooth panel defeats matching over the whole mosaic), then a RANSAC homography. Returns (A_H_B, inlier
    share, inliers), or (None, share, inliers) with fewer than ``MIN_INLIERS``."""
    ia, ka = _level_image(root_a, doc_a)
    ib, kb = _level_image(root_b, doc_b)
    Sa, Sb = np.diag([2.0 ** ka, 2.0 ** ka, 1.0]), np.diag([2.0 ** kb, 2.0 ** kb, 1.0])
    Hl = np.linalg.inv(Sa) @ H_prior @ Sb  # B level pixels -> A level pixels
    sift = cv2.SIFT_create(nfeatures=6000, contrastThreshold=0.01)
    ia, mask_a = _feature_mask(doc_a, ia, ka, dark=False)
    ib, mask_b = _feature_mask(doc_b, ib, kb, dark=False)
    kpa, da = sift.detectAndCompute(ia, mask_a)
    kpb, db = sift.detectAndCompute(ib, mask_b)
    if da is None or db is None or len(kpa) < MIN_INLIERS or len(kpb) < MIN_INLIERS:
        return None, 0.0, 0
    pa = np.float32([k.pt for k in kpa])
    pb = np.float32([k.pt for k in kpb])
    pred = cv2.perspectiveTransform(pb[None], Hl)[0]
    src, dst = [], []
    for j in range(len(pb)):
        near = np.nonzero(np.linalg.norm(pa - pred[j], axis=1) <= GUIDED_RADIUS_PX)[0]
        if near.size == 0:
            continue
        d = np.linalg.norm(da[near] - db[j], axis=1)
        order = np.argsort(d)
        if near.size > 1 and d[order[0]] > 0.8 * d[order[1]]:
            continue
        src.append(pb[j])
        dst.append(pa[near[order[0]]])
    if len(src) < MIN_INLIERS:
        return None, 0.0, len(src)
    H, inl = cv2.findHomography(np.float32(src), np.float32(dst), cv2.RANSAC, 3.0)
    if H is None:
        return None, 0.0, 0
    n_in = int(inl.sum())
    share = n_in / len(src)
    if n_in < MIN_INLIERS:
        return None, share, n_in
    return Sa @ H @ np.linalg.inv(Sb), share, n_in


def refine_by_findings(H: np.ndarray, fa: list[dict], fb: list[dict], gsd_mm: float) -> tuple[np.ndarray, int]:
    """``A_H_B`` corrected by the findings themselves: most objects persist, so B's findings mapped through the
    alignment lie near A's of the same class. The pairs within ``REFINE_RADIUS_MM`` give a RANSAC affine
    correction (``REFINE_TOL_MM``) applied after ``H``; (H corrected, inliers), or (H, 0) with fewer than
    ``REFINE_MIN_PAIRS`` inliers."""
    if not fa or not fb or not np.isfinite(gsd_mm) or gsd_mm <= 0:
        return H, 0
    xa = np.array([f["mosaic_xy"] for f in fa], float)
    xb = cv2.perspectiveTransform(np.array([f["mosaic_xy"] for f in fb], float)[None], H)[0]
    src, dst = [], []
    for i, a in enumerate(fa):
        d = np.linalg.norm(xb - xa[i], axis=1) * gsd_mm
        for j in np.nonzero(d <= REFINE_RADIUS_MM)[0]:
            if fb[j]["label"] == a["label"]:
                src.append(xb[j])
                dst.append(xa[i])
    if len(src) < REFINE_MIN_PAIRS:
        return H, 0
    A, inl = cv2.estimateAffine2D(np.float32(src), np.float32(dst), method=cv2.RANSAC,
                                  ransacReprojThreshold=REFINE_TOL_MM / gsd_mm, maxIters=4000, confidence=0.999)
    n = 0 if inl is None else int(inl.sum())
    if A is None or n < REFINE_MIN_PAIRS:
        return H, 0
    return np.vstack([A, [0.0, 0.0, 1.0]]) @ H, n


def _pinhole(doc: dict) -> np.ndarray | None:
    """The navigation camera's (fx, cx, fy, cy) fitted to a report's findings (their navigation pixels against
    their positions in N); None with fewer than 3 findings."""
    fs = [f for f in doc["findings"] if f.get("p_N_m") and f.get("nav_uv") and f["p_N_m"][2] > 0]
    if len(fs) < 3:
        return None
    P = np.array([f["p_N_m"] for f in fs], float)
    uv = np.array([f["nav_uv"] for f in fs], float)
    out = []
    for k in (0, 1):
        A = np.c_[P[:, k] / P[:, 2], np.ones(len(P))]
        out.extend(np.linalg.lstsq(A, uv[:, k], rcond=None)[0])
    return np.array(out)


def _to_mosaic(doc: dict, cam: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(n, 3) points of N -> (n, 2) mosaic pixels of the report (its navigation pixels, scaled from its origin)."""
    m = doc["mosaic"]
    k, (u0, v0) = float(m["scale"]), m["origin_uv"]
    z = np.maximum(P[:, 2], 1e-6)
    uv = np.c_[cam[0] * P[:, 0] / z + cam[1], cam[2] * P[:, 1] / z + cam[3]]
    return k * (uv - [u0, v0])


def _kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation and translation taking the (n, 3) ``src`` onto ``dst`` in least squares."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def rigid_offsets(H: np.ndarray, doc_a: dict, doc_b: dict, gsd_mm: float):
    """The alignment's local error near each finding from the two flights' relative pose, in A's mosaic pixels:
    ((len(fa), 2), (len(fb), 2)), or None where it cannot be fitted.

    Two flights a few decimetres apart see a curved surface (a car's ends) with parallax no homography between
    their mosaics holds. Each finding has a position in its run's partition frame N, so the pose from B's N to
    A's is fitted (RANSAC over triples, then least squares on the inliers) to the findings of one class within
    ``RIGID_RADIUS_MM`` through ``H``; an inlier lands within ``RIGID_TOL_MM`` of its partner in A's image. Each
    finding is then carried through that pose into the other run's camera, and its offset is where it lands
    there against where ``H`` puts it. Needs ``RIGID_MIN_PAIRS`` inliers."""
    fa, fb = doc_a["findings"], doc_b["findings"]
    cam_a, cam_b = _pinhole(doc_a), _pinhole(doc_b)
    if cam_a is None or cam_b is None or not np.isfinite(gsd_mm) or gsd_mm <= 0:
        return None
    xa = np.array([f["mosaic_xy"] for f in fa], float)
    xb = np.array([f["mosaic_xy"] for f in fb], float)
    pa = np.array([f["p_N_m"] for f in fa], float)
    pb = np.array([f["p_N_m"] for f in fb], float)
    xb_a = cv2.perspectiveTransform(xb[None], H)[0]
    pairs = [(i, j) for i in range(len(fa)) for j in range(len(fb)) if fa[i]["label"] == fb[j]["label"]
             and np.linalg.norm(xb_a[j] - xa[i]) * gsd_mm <= RIGID_RADIUS_MM]
    if len(pairs) < RIGID_MIN_PAIRS:
        return None
    ia, jb = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])

    def inliers(R, t):
        e = np.linalg.norm(_to_mosaic(doc_a, cam_a, pb[jb] @ R.T + t) - xa[ia], axis=1) * gsd_mm
        return e <= RIGID_TOL_MM

    rng = np.random.default_rng(0)
    best = np.zeros(len(pairs), bool)
    for _ in range(RIGID_ITERS):
        k = rng.choice(len(pairs), 3, replace=False)
        if len(set(ia[k])) < 3 or len(set(jb[k])) < 3 or \
                np.linalg.norm(np.cross(pa[ia[k[1]]] - pa[ia[k[0]]], pa[ia[k[2]]] - pa[ia[k[0]]])) < 1e-4:
            continue
        ok = inliers(*_kabsch(pb[jb[k]], pa[ia[k]]))
        if ok.sum() > best.sum():
            best = ok
    if best.sum() < RIGID_MIN_PAIRS:
        return None
    R, t = _kabsch(pb[jb[best]], pa[ia[best]])
    if inliers(R, t).sum() < RIGID_MIN_PAIRS:
        return None
    off_b = _to_mosaic(doc_a, cam_a, pb @ R.T + t) - xb_a
    xa_b = _to_mosaic(doc_b, cam_b, (pa - t) @ R)  # A's findings in B's mosaic
    off_a = xa - cv2.perspectiveTransform(xa_b[None], H)[0]
    return off_a, off_b, int(best.sum())


def _parts_of_paired(fs: list[dict], paired: set[int], doc: dict, match_mm: float) -> set[int]:
    """Indices of unpaired findings within ``max(match_mm, PART_SIZE_SHARE x the larger size)`` of a paired one
    of the same class in the same run."""
    out = set()
    for k, f in enumerate(fs):
        if k in paired:
            continue
        g = _gsd_at(doc, f)
        for m in paired:
            o = fs[m]
            reach = max(match_mm, PART_SIZE_SHARE * max(f["size_mm"], o["size_mm"]))
            if o["label"] == f["label"] and np.isfinite(g) and \
                    np.linalg.norm(np.subtract(f["mosaic_xy"], o["mosaic_xy"])) * g <= reach:
                out.add(k)
                break
    return out


def part_reach_mm(size_a: float, size_b: float, match_mm: float = MATCH_MM) -> float:
    """How far from a finding of the other run an unpaired one still lies on that object: ``PART_SIZE_SHARE``
    times the larger size, at most ``PART_ACROSS_MAX_MM``; 0 where that is no farther than a match reaches (small
    objects are matched one to one, or not at all)."""
    reach = min(PART_SIZE_SHARE * max(float(size_a), float(size_b)), PART_ACROSS_MAX_MM)
    return reach if reach > match_mm else 0.0


def _best_look(src, dst, x, Hs, size_mm, gsd_mm, gsd_dst_mm=math.nan):
    """:func:`look_again` through each of the alignments ``Hs``: the look whose object correlates best (None
    where none can tell)."""
    looks = [look_again(src, dst, x, Hk, size_mm, gsd_mm, gsd_dst_mm) for Hk in Hs]
    looks = [lk for lk in looks if np.isfinite(lk.r)]
    return max(looks, key=lambda lk: lk.r) if looks else None


def _unchanged(r: float, q: float) -> bool:
    """The other run's image still shows the object: it correlates (``SAME_NCC``) and its core differs no more
    than ``CORE_RATIO_MAX`` times its surroundings (a ratio that cannot be told does not count against it)."""
    return r >= SAME_NCC and not (np.isfinite(q) and q > CORE_RATIO_MAX)


def _verdict(look, weak: bool = False) -> str:
    """``unseen`` (nothing to tell from), ``unchanged`` or ``changed`` for an unpaired finding's look again.

    Unseen also where the neighbourhood straddles the surface's outline (``OUTLINE_SPREAD``), found again or
    not; a ``weak`` finding (``WEAK_SCORE``) is unchanged unless the look contradicts it strongly, and so is one on
    a smooth surface (``SMOOTH_SPREAD``) whose place still correlates at ``SMOOTH_NCC``."""
    if look is None:
        return "unseen"
    if look.context_spread > OUTLINE_SPREAD:
        return "unseen"
    if _unchanged(look.r, look.core_ratio):
        return "unchanged"
    if weak and look.r >= WEAK_NCC and not (np.isfinite(look.core_ratio) and look.core_ratio > CORE_RATIO_MAX):
        return "unchanged"
    if look.context_spread < SMOOTH_SPREAD and look.r >= SMOOTH_NCC:
        return "unchanged"
    return "changed"


def _weak(doc: dict, f: dict) -> bool:
    """Whether a finding's score is under ``WEAK_SCORE`` from a detector of ``WEAK_SCORE_DETECTORS``."""
    det = ((doc.get("summary") or {}).get("components") or {}).get("detector") or {}
    return det.get("name") in WEAK_SCORE_DETECTORS and float(f.get("score", 1.0)) < WEAK_SCORE


def _shifted(H: np.ndarray, o) -> np.ndarray:
    return np.array([[1.0, 0.0, o[0]], [0.0, 1.0, o[1]], [0.0, 0.0, 1.0]]) @ H


def neighbour_drift(xa: np.ndarray, xb_in_a: np.ndarray, fa: list[dict], fb: list[dict], gsd_mm: float):
    """The alignment's local error near each finding, in A's mosaic pixels: ((len(fa), 2), (len(fb), 2)).

    Candidate pairs are mutual nearest findings of one class within ``DRIFT_RADIUS_MM``; a finding's drift is
    the median offset (A minus B) of the ``DRIFT_NEIGHBOURS`` pairs nearest to it that do not hold it (its own
    pair would pull a changed object onto anything near it). Zero with fewer pairs than that."""
    off_a, off_b = np.zeros((len(fa), 2)), np.zeros((len(fb), 2))
    if not len(xa) or not len(xb_in_a) or not np.isfinite(gsd_mm) or gsd_mm <= 0:
        return off_a, off_b
    D = np.linalg.norm(xa[:, None, :] - xb_in_a[None, :, :], axis=2) * gsd_mm
    same = np.array([[a["label"] == b["label"] for b in fb] for a in fa])
    D = np.where(same, D, np.inf)
    pairs = [(i, int(np.argmin(D[i]))) for i in range(len(fa))
             if np.isfinite(D[i].min()) and D[i].min() <= DRIFT_RADIUS_MM and int(np.argmin(D[:, np.argmin(D[i])])) == i]
    if len(pairs) <= DRIFT_NEIGHBOURS:
        return off_a, off_b
    P = np.array([xa[i] for i, _ in pairs])
    d = np.array([xa[i] - xb_in_a[j] for i, j in pairs])

    def drift(x, exclude):
        keep = np.array([k for k, p in enumerate(pairs) if p not in exclude])
        near = keep[np.argsort(np.linalg.norm(P[keep] - x, axis=1))[:DRIFT_NEIGHBOURS]]
        return np.median(d[near], axis=0)

    for i in range(len(fa)):
        off_a[i] = drift(xa[i], {p for p in pairs if p[0] == i})
    for j in range(len(fb)):
        off_b[j] = drift(xb_in_a[j], {p for p in pairs if p[1] == j})
    return off_a, off_b


class Look(NamedTuple):
    """What :func:`look_again` saw: the object's best correlation ``r``, the share of the search region the
    other mosaic ``covered``, the ``core_ratio`` there, and the neighbourhood's best correlation ``context_r``
    and grey-level ``context_spread`` (:func:`context_match`)."""

    r: float
    covered: float
    core_ratio: float
    context_r: float
    context_spread: float


def _core_ratio(tmpl: np.ndarray, match: np.ndarray, core: np.ndarray) -> float:
    """How much more ``match`` differs from ``tmpl`` on the object's ``core`` than around it: the RMS residual
    of ``match ~ gain x tmpl + offset`` (fitted on the surroundings) on the core over that on the surroundings."""
    t, m = tmpl.astype(float), match.astype(float)
    ring = ~core
    A = np.c_[t[ring], np.ones(int(ring.sum()))]
    coef = np.linalg.lstsq(A, m[ring], rcond=None)[0]
    e = m - (coef[0] * t + coef[1])
    return float(np.sqrt(np.mean(e[core] ** 2)) / max(np.sqrt(np.mean(e[ring] ** 2)), 1e-6))


def _soften(img: np.ndarray, sigma_px: float) -> np.ndarray:
    return img if sigma_px <= 0.05 else cv2.GaussianBlur(img, (0, 0), sigma_px)


def _equalise(gsd_src: float, gsd_dst: float) -> tuple[float, float]:
    """Gaussian sigmas (src mosaic px) for src's and dst's patches that bring both to the coarser run's
    resolution: a capture of ``g`` mm/px is about a ``g``-wide pixel footprint (sigma ``PIXEL_SIGMA`` of it), so
    the finer one gains the difference in quadrature. (0, 0) where either is unknown."""
    if not (np.isfinite(gsd_src) and np.isfinite(gsd_dst)) or gsd_src <= 0 or gsd_dst <= 0:
        return 0.0, 0.0
    extra = PIXEL_SIGMA * math.sqrt(abs(gsd_dst ** 2 - gsd_src ** 2)) / gsd_src
    return (extra, 0.0) if gsd_dst > gsd_src else (0.0, extra)


def look_again(src: _Mosaic, dst: _Mosaic, x_src, H_src_dst: np.ndarray, size_mm: float, gsd_mm: float,
               gsd_dst_mm: float = math.nan):
    """Is the object a finding of ``src`` shows at ``x_src`` (src mosaic pixels) still in ``dst``'s image?

    First the neighbourhood is matched, by normalised cross-correlation, in ``dst``'s mosaic warped into
    ``src``'s pixels (:func:`local_offset`: the alignment's local error);
    then the object itself (``max(VERIFY_MIN_MM, VERIFY_SIZE_SHARE x size)`` on each side) is searched there,
    ``VERIFY_SEARCH_MM`` each way (a target's move). Where it matches best, the object's core (a disc of half its
    size, at least ``CORE_MIN_MM`` across) is compared with its surroundings (``max(CORE_CONTEXT_MM, size)`` on
    each side): an object gone from a patterned or textured background leaves the pattern matching (a high
    correlation) but a residual on the core well above the surroundings' (:func:`_core_ratio`).
    Where ``dst`` was captured coarser (``gsd_dst_mm``) or finer, both are first brought to the coarser
    resolution (:func:`_equalise`): a texture the finer run resolved is no change.
    Returns a :class:`Look`; NaN correlation (and ratio) where either mosaic covers too little to tell.
    """
    if not np.isfinite(gsd_mm) or gsd_mm <= 0:
        return Look(math.nan, 0.0, math.nan, math.nan, math.nan)
    cx, cy = (float(v) for v in x_src)
    ix, iy = int(round(cx)), int(round(cy))
    offset, r_ctx, spread = context_match(src, dst, x_src, H_src_dst, gsd_mm)
    ho = int(math.ceil(max(VERIFY_MIN_MM, VERIFY_SIZE_SHARE * size_mm) / gsd_mm))
    hr = max(ho, int(math.ceil(max(CORE_CONTEXT_MM, size_mm) / gsd_mm)))
    mo = int(math.ceil(VERIFY_SEARCH_MM / gsd_mm))
    s_src, s_dst = _equalise(gsd_mm, gsd_dst_mm)
    pad = int(math.ceil(3 * s_src))
    around = _soften(src.region(ix - hr - pad, iy - hr - pad, ix + hr + pad + 1, iy + hr + pad + 1), s_src)
    around = around[pad:pad + 2 * hr + 1, pad:pad + 2 * hr + 1]
    tmpl = around[hr - ho:hr + ho + 1, hr - ho:hr + ho + 1]
    wide = _soften(_warped(dst, H_src_dst, cx + offset[0], cy + offset[1], hr + mo), s_dst)
    search = wide[hr - ho:hr + ho + 2 * mo + 1, hr - ho:hr + ho + 2 * mo + 1]
    wide_out = _warped_uncovered(dst, H_src_dst, cx + offset[0], cy + offset[1], hr + mo)
    covered = float(1.0 - wide_out[hr - ho:hr + ho + 2 * mo + 1, hr - ho:hr + ho + 2 * mo + 1].mean())
    around_out = _uncovered(src, ix - hr, iy - hr, ix + hr + 1, iy + hr + 1)
    if covered < VERIFY_MIN_COVERED or \
            around_out[hr - ho:hr + ho + 1, hr - ho:hr + ho + 1].mean() > 1.0 - VERIFY_MIN_COVERED:
        return Look(math.nan, covered, math.nan, r_ctx, spread)
    r, off = _best(search, tmpl)
    di, dj = int(round(off[0])), int(round(off[1]))
    match = wide[mo + dj:mo + dj + 2 * hr + 1, mo + di:mo + di + 2 * hr + 1]
    yy, xx = np.mgrid[-hr:hr + 1, -hr:hr + 1]
    core = np.hypot(xx, yy) <= max(0.5 * size_mm, 0.5 * CORE_MIN_MM) / gsd_mm
    if match.shape != around.shape or around_out.mean() > 1.0 - VERIFY_MIN_COVERED or core.all():
        return Look(r, covered, math.nan, r_ctx, spread)
    return Look(r, covered, _core_ratio(around, match, core), r_ctx, spread)


def _run_gsd(doc: dict) -> float:
    """A run's median capture GSD, mm/px (NaN without one)."""
    g = [float(c["gsd_normal_mm"]) for c in doc["captures"] if c.get("gsd_normal_mm")]
    return float(np.median(g)) if g else math.nan


def _run_resolution(doc: dict) -> dict:
    """One run's resolution as its report certified it: median GSD, capture range, the budget and its coverage."""
    r = doc.get("resolution") or {}
    rng = r.get("range_m") or [math.nan, math.nan]
    return {"gsd_median_mm": _round(_run_gsd(doc)), "range_m": [_round(v, 3) for v in rng],
            "budget_mm": _round(r.get("budget_mm")), "coverage_at_resolution": r.get("coverage_at_resolution"),
            "px_across": r.get("px_across")}


def _round(v, nd: int = 4):
    return None if v is None or not np.isfinite(v) else round(float(v), nd)


def resolution_note(doc_a: dict, doc_b: dict) -> dict:
    """Both runs' resolution and, when their median GSDs differ by more than ``RESOLUTION_RATIO_MAX``, a sentence
    saying which run resolves less, the smallest target both resolve at the report's pixels across, and the
    range at which the coarser run would match the finer (its range scaled by the GSDs' ratio)."""
    a, b = _run_resolution(doc_a), _run_resolution(doc_b)
    out = {"a": a, "b": b, "note": None}
    ga, gb = a["gsd_median_mm"], b["gsd_median_mm"]
    empty = [n for n, d in (("A", doc_a), ("B", doc_b)) if "mosaic" in d and not d["mosaic"].get("placed")]
    if empty:  # (a run stopped before its first capture): every finding of the other is unseen, none gone or new
        out["note"] = (f"run {' and run '.join(empty)} placed no capture in its mosaic: the other's findings can "
                       "be neither paired nor told gone or new there (unseen); fly it again")
        return out
    if ga is None or gb is None or max(ga, gb) <= RESOLUTION_RATIO_MAX * min(ga, gb):
        return out
    coarse, fine, cn, fn = (b, a, "B", "A") if gb > ga else (a, b, "A", "B")
    px = float(coarse.get("px_across") or fine.get("px_across") or 6.0)
    lo, hi = coarse["range_m"]
    k = fine["gsd_median_mm"] / coarse["gsd_median_mm"]
    where = "" if lo is None or hi is None else (
        f" at {lo:.2f}-{hi:.2f} m; flown at {lo * k:.2f}-{hi * k:.2f} m it would match {fn}")
    out["note"] = (f"run {cn} resolves {coarse['gsd_median_mm']:.3f} mm/px against {fn}'s "
                   f"{fine['gsd_median_mm']:.3f} (x{1 / k:.2f}){where}: a target under "
                   f"{px * coarse['gsd_median_mm']:.2f} mm ({px:g} px) that {cn} did not find may be there all the same")
    return out


def _gsd_at(doc: dict, f: dict) -> float:
    by = {c["index"]: c for c in doc["captures"]}
    c = by.get(f["best_capture"])
    return float(c["gsd_normal_mm"]) if c and c.get("gsd_normal_mm") else float("nan")


def landings(xb: np.ndarray, alts: list, refined) -> list[np.ndarray]:
    """Where B's findings ``xb`` (n, 2) may lie in A's mosaic: through each alignment of ``alts`` (lists of one
    (3, 3) per finding) as it maps them, but the last (the neighbours' drift), and through every one of them
    with ``refined(H, x, j)`` (the neighbourhood's image match). On a repeating grid (a sticky trap's) the image
    match can lock one period off where the mapping alone was right, so both count. Returns (n, 2) arrays,
    the neighbours' drift refined last."""
    raw = [np.array([cv2.perspectiveTransform(np.asarray(x, float)[None, None], Hj)[0, 0]
                     for x, Hj in zip(xb, Hs)]).reshape(-1, 2) for Hs in alts[:-1]]
    return raw + [np.array([refined(Hj, x, j) for j, (x, Hj) in enumerate(zip(xb, Hs))]).reshape(-1, 2)
                  for Hs in alts]


def _disagree_mm(H1: np.ndarray, H2: np.ndarray, doc_b: dict, gsd_mm: float) -> float:
    """How far apart two alignments put B's mosaic in A's: the median over a 3 x 3 grid of B's mosaic, in A's
    mosaic pixels times ``gsd_mm``."""
    w, h = doc_b["mosaic"]["width"], doc_b["mosaic"]["height"]
    pts = np.array([[[w * a, h * b] for a in (0.25, 0.5, 0.75) for b in (0.25, 0.5, 0.75)]], float)
    d = np.linalg.norm(cv2.perspectiveTransform(pts, H1)[0] - cv2.perspectiveTransform(pts, H2)[0], axis=1)
    return float(np.median(d) * gsd_mm) if np.isfinite(gsd_mm) else 0.0


def _resolution_html(res: dict) -> str:
    def one(tag, r):
        g, (lo, hi) = r["gsd_median_mm"], r["range_m"]
        gs = "-" if g is None else f"{g:.3f} mm/px"
        rs = "" if lo is None or hi is None else f" at {lo:.2f}-{hi:.2f} m"
        return f"{tag}: median GSD {gs}{rs}"
    note = "" if not res["note"] else f"<br><b>{html.escape(res['note'])}</b>"
    return f"<p>resolution: {one('A', res['a'])}; {one('B', res['b'])}{note}</p>"


def _check_inputs(run_a, run_b, out_dir, match_mm: float) -> None:
    """What can be refused before any report is built or any image read (each in one line, nothing written)."""
    check_dir_creatable(out_dir)  # a file in the way or no permission: before the two reports are aligned
    if not (math.isfinite(match_mm) and match_mm > 0):
        raise InputError(f"--match-mm: expected a distance on the surface > 0 mm, got {match_mm:g}")
    if Path(run_a).resolve() == Path(run_b).resolve():
        raise InputError(f"{run_a} and {run_b} are the same run folder; compare two inspections of one surface "
                         "(e.g. day 0 and a later revisit)")
    out = Path(out_dir).resolve()
    for run in (run_a, run_b):
        if out == Path(run).resolve() or out in Path(run).resolve().parents:
            raise InputError(f"--out {out_dir} holds the run folder {run}: writing the comparison there would "
                             "delete it; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not (out / "compare.json").is_file():
        raise InputError(f"--out {out_dir} already holds files and is not an earlier comparison (no compare.json); "
                         "choose a new folder")


def _check_summary_version(root: Path) -> None:
    from microinspect.report.folder import check_version

    p = root / "summary.json"
    if p.is_file():
        try:
            summary = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            return  # the report's reader says what is wrong with it
        if isinstance(summary, dict):
            check_version(summary, root)


def _check_same_scene(run_a, run_b) -> None:
    """Two simulated runs of different scenes (or scene seeds) are not one surface: say so before aligning."""
    from microinspect.report.compare_truth import simulated_surface

    sa, sb = (simulated_surface(r) if Path(r).is_dir() else None for r in (run_a, run_b))
    if sa is None or sb is None:
        return
    if sa != sb:
        raise InputError(f"{run_a} is the simulator's {sa[0]} (scene seed {sa[1]}) and {run_b} its {sb[0]} (scene "
                         f"seed {sb[1]}): not one surface; compare two runs of the same --scene and --scene-seed "
                         "(e.g. --day 0 and --day 1)")


def compare_runs(run_a, run_b, out_dir, *, match_mm: float = MATCH_MM) -> Comparison:
    """Align run B's mosaic to run A's and sort the findings into persisting, gone and new (module docstring).

    Raises:
        InputError: a run without a report that can be built, or two mosaics that do not align (with the score).
    """
    _check_inputs(run_a, run_b, out_dir, match_mm)
    _check_same_scene(run_a, run_b)
    for run in (run_a, run_b):  # the folder's own summary: its report may have been built before it was changed
        _check_summary_version(Path(run))
    root_a, doc_a = _load(run_a)
    root_b, doc_b = _load(run_b)
    for doc, root in ((doc_a, root_a), (doc_b, root_b)):
        from microinspect.report.folder import check_version

        check_version(doc.get("summary") or {}, root)  # the run's version, then the report's
        check_version({"microinspect_version": doc.get("version")}, root / "report")
    H, score, n_in = align_mosaics(root_a, doc_a, root_b, doc_b)
    Hp, reg = align_by_partition_frames(root_a, doc_a, root_b, doc_b)
    if H is not None and n_in >= MIN_INLIERS and score >= MIN_SCORE and Hp is not None and \
            _disagree_mm(H, Hp, doc_b, _run_gsd(doc_a)) > ALIGN_AGREE_MM:
        # A repeating pattern (a trap's printed grid) can align its mosaics a few cells off with many inliers;
        # the partition frames register the whole surface's outline and cannot.
        how = f"mosaic features ({n_in} inliers) disagreed with the partition frames by " \
              f"{_disagree_mm(H, Hp, doc_b, _run_gsd(doc_a)):.0f} mm; "
        H = None
    else:
        how = ""
    if H is None or n_in < MIN_INLIERS or score < MIN_SCORE:
        if Hp is None:
            why = reg if isinstance(reg, str) else reg.reason
            raise InputError(f"cannot align {root_b} to {root_a}: mosaic alignment score {score:.2f} with {n_in} "
                             f"inliers (needs >= {MIN_SCORE} and {MIN_INLIERS}), and the partition frames: {why}; "
                             "are they inspections of the same surface?")
        H, score, n_in = Hp, reg.overlap, 0
        how += f"partition frames ({reg.start}, surface overlap {reg.overlap:.2f})"
        Hg, share, n_g = refine_guided(root_a, doc_a, root_b, doc_b, Hp)
        if Hg is not None and share >= MIN_SCORE:
            H, score, n_in = Hg, share, n_g
            how += f", refined by {n_g} guided feature matches"
    if not how:
        how = "mosaic features"
    fa, fb = doc_a["findings"], doc_b["findings"]
    gsd_a = np.array([_gsd_at(doc_a, f) for f in fa], float)
    gsd = float(np.nanmedian(gsd_a)) if np.isfinite(gsd_a).any() else math.nan
    ma, mb = _Mosaic(root_a, doc_a), _Mosaic(root_b, doc_b)
    xa = np.array([f["mosaic_xy"] for f in fa], float).reshape(-1, 2)
    xb = np.array([f["mosaic_xy"] for f in fb], float).reshape(-1, 2)
    # The mosaics of two flights are no one homography apart (each is laid out on its own partition frame): each
    # finding's own correction is its neighbours' drift (the pairs nearby, without itself), then its
    # neighbourhood's image match where the surface has texture.
    off_a, off_b = neighbour_drift(xa, cv2.perspectiveTransform(xb[None], H)[0] if len(xb) else xb, fa, fb, gsd)
    H_a = [_shifted(H, o) for o in off_a]  # B -> A as seen near A's finding i
    H_b = [_shifted(H, o) for o in off_b]
    def through(Hj, x, f):
        return cv2.perspectiveTransform((x + local_offset(mb, ma, x, np.linalg.inv(Hj), _gsd_at(doc_b, f)))[None, None],
                                        Hj)[0, 0]

    # Where each B finding lands in A: through the alignment, through it corrected by the findings' affine fit,
    # and through it with the neighbours' drift; a pair, or an image that still shows the object, through any.
    H_fit, n_fit = refine_by_findings(H, fa, fb, gsd)
    if n_fit:
        how += f"; affine fit to {n_fit} finding pairs"
    alts_b = [[H] * len(fb), [H_fit] * len(fb), H_b]
    alts_a = [[H] * len(fa), [H_fit] * len(fa), H_a]
    rigid = rigid_offsets(H, doc_a, doc_b, gsd) if len(fa) and len(fb) else None
    if rigid is not None:  # through the flights' relative pose: the parallax of a curved surface
        ra, rb, n_rigid = rigid
        alts_b.insert(2, [_shifted(H, o) for o in rb])
        alts_a.insert(2, [_shifted(H, o) for o in ra])
        how += f"; relative pose from {n_rigid} finding pairs"
    xb_in_a = landings(xb, alts_b, lambda Hj, x, j: through(Hj, x, fb[j]))
    cand, within = [], []
    for i, a in enumerate(fa):
        g = _gsd_at(doc_a, a)
        for j, b in enumerate(fb):
            if a["label"] != b["label"] or not np.isfinite(g):
                continue
            ds = [float(np.linalg.norm(np.array(a["mosaic_xy"]) - x[j])) * g for x in xb_in_a]
            if min(ds) <= match_mm:  # the distance said is the one the neighbours' drift leaves (its own move)
                cand.append((min(ds), ds[-1], i, j))
            if min(ds) <= part_reach_mm(a["size_mm"], b["size_mm"], match_mm):
                within.append((i, j))
    used_a, used_b, persisting = set(), set(), []
    for _, d_mm, i, j in sorted(cand):
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        persisting.append((fa[i]["id"], fb[j]["id"], round(d_mm, 2)))
    # A finding with no partner but beside a paired one of its class is part of that object (the detector boxed
    # a long scratch or caterpillar twice): it persists with it.
    part_a = _parts_of_paired(fa, used_a, doc_a, match_mm)
    part_b = _parts_of_paired(fb, used_b, doc_b, match_mm)
    used_a |= part_a
    used_b |= part_b
    # ... and so is one that lies on an object the other run found (one run boxed a caterpillar's or an egg
    # cluster's part, the other the whole or another part): no change there.
    used_a |= {i for i, _ in within}
    used_b |= {j for _, j in within}
    # A finding with no partner is a change only when the other run's image shows it changed there.
    gone, new, unchanged_a, unchanged_b, unseen_a, unseen_b = [], [], [], [], [], []
    looked = {}
    for i, f in enumerate(fa):
        if i not in used_a:
            lk = _best_look(ma, mb, f["mosaic_xy"], [alt[i] for alt in alts_a], f["size_mm"], _gsd_at(doc_a, f),
                            _run_gsd(doc_b))
            looked[("A", f["id"])] = lk
            verdict = _verdict(lk, _weak(doc_a, f))
            {"unseen": unseen_a, "unchanged": unchanged_a, "changed": gone}[verdict].append(f["id"])
    for j, f in enumerate(fb):
        if j not in used_b:
            lk = _best_look(mb, ma, f["mosaic_xy"], [np.linalg.inv(alt[j]) for alt in alts_b], f["size_mm"],
                            _gsd_at(doc_b, f), _run_gsd(doc_a))
            looked[("B", f["id"])] = lk
            verdict = _verdict(lk, _weak(doc_b, f))
            {"unseen": unseen_b, "unchanged": unchanged_b, "changed": new}[verdict].append(f["id"])
    truth = None
    from microinspect.report.compare_truth import read_truth

    ta, tb = read_truth(root_a), read_truth(root_b)
    if ta is not None and tb is not None:  # the simulator's: score the change claims
        from microinspect.report.compare_truth import score_changes

        truth = score_changes(doc_a, doc_b, ta, tb, persisting, gone, new)
    out = Path(out_dir)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        (tmp / "crops").mkdir(parents=True)
    except OSError as e:  # (the folder is written beside --out first: name --out, not that one)
        raise InputError(f"--out {out}: cannot write there ({e.strerror or e}); choose a writable folder") from None

    def crop(root, f, tag):
        if not f.get("crop") or not (root / f["crop"]).is_file():
            return None
        name = f"{tag}_{f['id']}.png"
        shutil.copy(root / f["crop"], tmp / "crops" / name)
        return f"crops/{name}"

    by_a, by_b = {f["id"]: f for f in fa}, {f["id"]: f for f in fb}
    rows = ([("persisting", crop(root_a, by_a[i], "A"), crop(root_b, by_b[j], "B"), i, j, d) for i, j, d in persisting]
            + [("gone", crop(root_a, by_a[i], "A"), None, i, None, None) for i in gone]
            + [("new", None, crop(root_b, by_b[j], "B"), None, j, None) for j in new]
            + [("unchanged (A only)", crop(root_a, by_a[i], "A"), None, i, None, None) for i in unchanged_a]
            + [("unchanged (B only)", None, crop(root_b, by_b[j], "B"), None, j, None) for j in unchanged_b]
            + [("not seen in B", crop(root_a, by_a[i], "A"), None, i, None, None) for i in unseen_a]
            + [("not seen in A", None, crop(root_b, by_b[j], "B"), None, j, None) for j in unseen_b])
    res = Comparison(H, score, n_in, persisting, gone, new, out, unchanged_a, unchanged_b, unseen_a, unseen_b, truth,
                     resolution_note(doc_a, doc_b))

    def ncc(i, j, k="r"):
        lk = looked.get(("A", i) if i else ("B", j))
        v = math.nan if lk is None else getattr(lk, k)
        return None if not np.isfinite(v) else round(float(v), 3)

    doc = {"run_a": str(root_a), "run_b": str(root_b), **res.counts(), "alignment": how,
           "A_H_B": np.round(H, 8).tolist(),
           "match_mm": match_mm, "same_ncc": SAME_NCC, "core_ratio_max": CORE_RATIO_MAX, "truth": truth,
           "resolution": res.resolution,
           "pairs": [{"status": s, "a": i, "b": j, "distance_mm": d,
                      **({} if s == "persisting" else {key: ncc(i, j, k) for key, k in _LOOK_KEYS})}
                     for s, _, _, i, j, d in rows]}
    (tmp / "compare.json").write_text(json_text(doc, indent=1))
    esc = html.escape
    trs = "".join(
        f"<tr><td>{esc(s)}</td><td>{esc(i or '-')}</td><td>{esc(j or '-')}</td><td>{'-' if d is None else d}</td>"
        f"<td>{f'<img src={chr(34)}{esc(ca)}{chr(34)} alt=A>' if ca else '-'}</td>"
        f"<td>{f'<img src={chr(34)}{esc(cb)}{chr(34)} alt=B>' if cb else '-'}</td></tr>"
        for s, ca, cb, i, j, d in rows)
    (tmp / "compare.html").write_text(
        "<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>microinspect compare</title>"
        "<style>body{font-family:system-ui,sans-serif;margin:18px}td,th{border:1px solid #ddd;padding:3px 6px}"
        "table{border-collapse:collapse;font-size:13px}img{max-width:160px;max-height:120px}</style></head><body>"
        f"<h1>Compare</h1><p>A: {esc(str(root_a))}<br>B: {esc(str(root_b))}</p>"
        f"<p>alignment score {score:.2f} ({n_in} inliers); persisting {len(persisting)}, gone {len(gone)}, "
        f"new {len(new)} (matched within {match_mm:g} mm); unchanged in the other run's image "
        f"{len(unchanged_a) + len(unchanged_b)}, not seen by the other run {len(unseen_a) + len(unseen_b)}</p>"
        + ("" if truth is None else f"<p>against the simulator's truth: precision {truth['precision']}, recall "
                                    f"{truth['recall']} ({truth['claims_right']}/{truth['claims']} claims right, "
                                    f"{truth['changes_caught']}/{truth['true_changes']} changes caught)</p>") +
        _resolution_html(res.resolution) +
        "<table><tr><th>status</th><th>A</th><th>B</th><th>distance (mm)</th><th>A crop</th><th>B crop</th></tr>"
        f"{trs}</table></body></html>")
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return res
