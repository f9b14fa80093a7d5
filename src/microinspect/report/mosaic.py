"""The surface mosaic: every capture placed on the surface, refined against its neighbours, blended into an
image pyramid of tiles on disk.

Placement (:mod:`microinspect.report.surface`) puts each capture in the partition's navigation frame P from the
kinematic model, the window's plane and the capture's registration. The mosaic frame is P scaled to inspection
resolution (``scale`` mosaic pixels per navigation pixel: the median over the captures of the inspection pixels
a navigation pixel spans) and shifted to the captures' bounding box.

A navigation pixel is some 30 inspection pixels, so the placement alone leaves seams of a few inspection pixels
(the registration's hundredths of a navigation pixel, the tracker's shift, the plane). The refinement measures
the shift between every pair of overlapping captures directly at inspection resolution (normalised
cross-correlation of the two warps over their common rectangle, with a sub-pixel parabola on the peak) and solves
one least-squares problem for a translation per capture: the pairs tie neighbours together, and each capture's
placement is a prior with the accuracy of what placed it (registered or not). Before that, each pair's offset has
the parallax of the two captures' planes taken out (:func:`link_parallax`): a plane wrong at the overlap draws
the content there off, which no translation of the placement explains. A capture whose registration
refused keeps its outline drawn on the mosaic (a seam that shows); one that no pair tied either is flagged.

What anchors the whole mosaic: a placement goes through the capture's own navigation frame and the tracked
shift from it to P, and the tracker drifts slowly over a sweep (on the tree, 0.03 navigation px at the first
window to 0.1 px at the last: 1-3 inspection px, the same sign for every capture), which the pairs cannot see.
So a capture that registered on its texture is registered once more, directly against the partition frame P
kept in ``plan/`` (its inspection image at navigation scale through its placement, ECC translation on the
surface's mask): that anchors it to P itself, with the registration's accuracy and no tracker in between.
The tracked shift itself is replaced: the capture's own navigation frame (``nav/`` in the run folder) is matched
against P's, the same camera a fraction of a pixel apart (:func:`link_to_partition`): over the whole surface
where it registered on a board's outline (the trap, whose aliased grid and hard edges leave nothing to register
its inspection images on at navigation scale), near the capture's window where it registered on texture.

Rendering is tile by tile: each output tile warps only the captures that cover it, from a small cache of decoded
images, so memory stays at a few captures plus one tile whatever the surface's size.
"""

from __future__ import annotations

import json
import math
import os
from collections import OrderedDict, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from microinspect.report.folder import CaptureDoc, RunFolder
from microinspect.report.surface import (
    Plane,
    capture_homography,
    local_plane,
    partition_shift,
    window_points_N,
)

TILE_PX = 512
#: Worker threads measuring the mosaic's links and blending its full-resolution tiles (at most the CPUs this
#: process may use).
REPORT_THREADS = 2
#: Prior accuracy of a capture's placement, in navigation pixels: registered, and model-only.
PRIOR_SIGMA_REGISTERED_NAV_PX = 0.15
PRIOR_SIGMA_UNREGISTERED_NAV_PX = 1.0
#: ... and placed by the model with the shift to P measured between the navigation images (:func:`link_to_partition`):
#: the refitted prediction and the link, each some hundredths of a pixel. (Set on the study flights of scene seeds
#: 1, 2, 4, 5 (car) and 1, 2 (trap): refined car 1.87 / 3.07 / 1.80 / 3.32 -> 1.45 / 2.17 / 1.74 / 2.95 px, trap
#: 1.71 / 0.36 -> 1.66 / 0.31 against 1.0.)
PRIOR_SIGMA_LINKED_NAV_PX = 0.3
#: A registered centre's standard deviation in the fit of the rig's zero-offset (:func:`rig_offset_captures`),
#: navigation pixels: the pipeline's ``registration.sigma_px`` default, as in measurements.jsonl.
RIG_FIT_SIGMA_PX = 0.3
#: Prior accuracy of a capture registered directly against the partition frame, navigation pixels (the
#: registration's: 0.05 px median against the truth on the tree).
PRIOR_SIGMA_PARTITION_NAV_PX = 0.05
#: Gates of that registration: the least ECC correlation and template texture (the capture registration's
#: defaults), and the largest correction it may make, twice a registered placement's accuracy (beyond that the
#: two registrations of one capture disagree, and neither is trusted over the other: on the car's paint, whose
#: registrations are themselves 0.1-0.2 px off, it moved captures 0.27 and 0.46 px the wrong way).
PARTITION_MIN_QUALITY = 0.8
PARTITION_MIN_TEXTURE = 0.01
PARTITION_MAX_SHIFT_NAV_PX = 2 * PRIOR_SIGMA_REGISTERED_NAV_PX
#: Anchors are used only where the surface registers: on at least this many captures and this share of them
#: (what they measure, the tracker's drift, is common to the sweep; one anchor on the car's paint was 0.4 px
#: off and, tied to every capture by the pairs, moved the whole mosaic).
PARTITION_MIN_ANCHORS = 3
PARTITION_MIN_ANCHORED_SHARE = 0.25
#: Accuracy of a pairwise shift at inspection resolution, mosaic pixels.
PAIR_SIGMA_PX = 0.3
#: Search margin of the pairwise match, mosaic pixels (the placement's error is well inside it).
PAIR_SEARCH_PX = 24
PAIR_MIN_NCC = 0.6
#: A pairwise shift farther than this from the joint solution is an outlier, mosaic pixels.
PAIR_OUTLIER_PX = 2.0
#: A pairwise shift is weighted by its agreement with the joint solution, 1 / (1 + (residual / this)^2), mosaic px.
PAIR_ROBUST_PX = 0.5
#: A pairwise shift whose residual at the placements exceeds this many times what the two placements and the
#: match can be off by together (their priors' and PAIR_SIGMA_PX, in quadrature) is refused before the solve.
PAIR_PRIOR_GATE = 6.0
#: The link from a capture's navigation frame to the partition frame, measured between the two navigation images
#: (:func:`link_to_partition`): the surface's mask grown by this many pixels (its outline and what lies just
#: around it: at navigation scale a board's grid is aliased and its edges are hard, so its outline against its
#: surroundings carries most of the sub-pixel signal), both images blurred by this sigma, pixels. Set on the
#: trap's day-1 flight: the link's error against the truth, rms over its 9 captures, grown by 8 / 20 / 40 / 60 /
#: 100 px: 0.18 / 0.08 / 0.04 / 0.06 / 0.10 nav px (the tracked shift: 0.12); only the window's box and 40 px
#: around it instead of the whole surface: 0.06.
LINK_GROW_PX = 40
LINK_BLUR_PX = 1.0
#: Where the surface registers on its texture, the link is measured near the capture's window only: its box grown
#: by this many pixels (and within the grown mask). A surface in depth seen from a drone that moved between the
#: two frames (the car: 3 m away, its body curving and stepping) does not shift as one translation; over the
#: whole surface the link was 2.0-3.4 inspection px off the truth on the car's scene seeds 1, 2, 4, 5 (median,
#: the tracked shift 2.6-4.3), over its window's neighbourhood 1.19 / 1.34 / 1.20 / 2.48 (grown by 40 px
#: instead: 1.84 / 1.52 / 1.56 / 2.16, by 80: 0.97 / 1.48 / 1.21 / 2.36). A board registered on its outline
#: keeps the whole surface, its outline the signal (window-local on the trap: 1.38 / 0.80 -> 1.50 / 0.75).
LINK_BOX_GROW_PX = 60
#: Gates of the link: the least ECC correlation, and the largest difference from the tracked shift (beyond it the
#: match locked onto something else and the tracked shift stands), navigation pixels.
LINK_MIN_QUALITY = 0.9
LINK_MAX_DIFF_NAV_PX = 1.0
BACKGROUND_RGB = (38, 38, 38)
SEAM_REFUSED_RGB = (255, 0, 255)
SEAM_UNTIED_RGB = (255, 140, 0)


@dataclass
class PlacedCapture:
    """One capture in the mosaic.

    Attributes:
        capture: the run folder's record.
        plane: the window's plane in the capture's navigation frame.
        P_H_I: (3, 3) inspection pixels -> partition navigation pixels (placement only).
        M_H_I: (3, 3) inspection pixels -> mosaic pixels (placement, then the refinement's translation).
        shift_px: (2,) the refinement's translation, mosaic pixels.
        tied: how many overlapping neighbours the refinement matched it with.
        anchor_nav: (2,) its placement's error measured against the partition frame (navigation pixels to add),
            or None where it was not registered against it.
        link_nav: (2,) the shift from the capture's navigation frame to P its placement used, navigation pixels:
            measured between the two navigation images, else the tracked shift.
        linked: whether ``link_nav`` was measured (False: the tracked shift).
        measured: whether the placement stands on the capture's registration (False: the model's prediction; a
            refused registration, or a texture match of unknown accuracy, :func:`_unknown_accuracy`).
    """

    capture: CaptureDoc
    plane: Plane
    P_H_I: np.ndarray
    M_H_I: np.ndarray
    shift_px: np.ndarray = field(default_factory=lambda: np.zeros(2))
    tied: int = 0
    anchor_nav: np.ndarray | None = None
    link_nav: np.ndarray = field(default_factory=lambda: np.zeros(2))
    linked: bool = False
    measured: bool = False

    @property
    def refused(self) -> bool:
        return self.capture.registration_ok is False

    def corners_M(self, w: int, h: int) -> np.ndarray:
        """(4, 2) the capture's corners in mosaic pixels (top-left, top-right, bottom-right, bottom-left)."""
        c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
        return cv2.perspectiveTransform(c[None], self.M_H_I)[0]

    def to_mosaic(self, uv_I) -> np.ndarray:
        """Inspection pixels (N, 2) of this capture to mosaic pixels (N, 2)."""
        return cv2.perspectiveTransform(np.asarray(uv_I, float).reshape(1, -1, 2), self.M_H_I)[0]


@dataclass
class MosaicLayout:
    """Where every capture lies in the mosaic.

    Attributes:
        scale: mosaic pixels per partition navigation pixel.
        origin_uv: (2,) the partition navigation pixel at mosaic pixel (0, 0).
        width, height: mosaic size, pixels.
        placed: the captures placed (partition 0, with an image and a plane the rays meet).
        skipped: (capture index, reason) of those left out.
        pairs: the pairwise matches, (i, j, shift (2,), ncc) with indices into ``placed``.
    """

    scale: float
    origin_uv: np.ndarray
    width: int
    height: int
    ins_size: tuple[int, int]
    placed: list[PlacedCapture]
    skipped: list[tuple[int, str]]
    pairs: list[tuple[int, int, np.ndarray, float]] = field(default_factory=list)

    def mosaic_to_nav(self, xy_M) -> np.ndarray:
        """Mosaic pixels (N, 2) to partition navigation pixels (N, 2)."""
        return np.asarray(xy_M, float) / self.scale + self.origin_uv

    def nav_to_mosaic(self, uv_P) -> np.ndarray:
        """Partition navigation pixels (N, 2) to mosaic pixels (N, 2)."""
        return (np.asarray(uv_P, float) - self.origin_uv) * self.scale

    def centers_M(self) -> np.ndarray:
        """(K, 2) each placed capture's principal point in mosaic pixels."""
        w, h = self.ins_size
        return np.array([p.to_mosaic([[(w - 1) / 2, (h - 1) / 2]])[0] for p in self.placed]).reshape(-1, 2)


def _scale_M(scale: float, origin: np.ndarray) -> np.ndarray:
    return np.array([[scale, 0, -scale * origin[0]], [0, scale, -scale * origin[1]], [0, 0, 1.0]])


def rig_offset_captures(run: RunFolder, caps: list[CaptureDoc]) -> list[CaptureDoc]:
    """``caps`` as the gimbal's zero-offset fitted over all of the run's registrations would point them: each
    registration taken as the interval its quantisation or its template halves' spread says
    (:func:`~microinspect.pipeline.offset_fit.fit_offsets`, from the offset the run started with), each capture's
    attitude and predicted centre moved from the online estimate it was pointed with to that fit; a registration
    with no interval (its halves could not be registered) is left out of it. The online filter takes every
    texture match as a point (its pointing under GPS noise is better for it), so on the car's paint it had read
    the aliasing of the navigation frame as an offset (0.35, -0.43 mrad on day 0, the truth 0), and the captures
    placed by the model alone carried it. Unchanged where fewer registrations than the batch fit's least
    (:data:`~microinspect.pipeline.offset_fit.MIN_MEASUREMENTS`) have an interval (a folder written before the
    spread was recorded has none) or an attitude or offset was not recorded."""
    from microinspect.errors import CalibrationError
    from microinspect.gimbal.correction import corrected_rotation
    from microinspect.interfaces.values import ZeroOffset
    from microinspect.pipeline.bias_measurements import BiasMeasurement
    from microinspect.pipeline.bias_model import predicted_center_uv
    from microinspect.pipeline.offset_fit import MIN_MEASUREMENTS, fit_offsets

    every = sorted(run.captures, key=lambda c: c.stamp_s)
    if not every or any(c.reported_G_R_Gt is None or c.zero_offset_rad is None for c in every):
        return caps
    reg = [c for c in every if c.registration_ok and c.measured_center_uv is not None and c.depth_I_m > 0]
    # A texture match whose halves could not be registered (a template too small to split, a half ECC refused)
    # has no interval: its error is unknown, and taken as a point it pulls the fit as the online filter was
    # pulled. On the car's day-2 and day-3 flights one such match each (0.51 and 0.49 nav px off the truth) had
    # kept the refit from running at all; left out, the placement's median went 5.59 -> 2.93 and 8.35 -> 6.59
    # px. A folder in which none has an interval was written before the spread was recorded: as flown.
    reg = [c for c in reg if c.interval_px > 0]
    if len(reg) < MIN_MEASUREMENTS:
        return caps
    ms = [BiasMeasurement(c.stamp_s, c.reported_G_R_Gt, c.depth_I_m, c.measured_center_uv, RIG_FIT_SIGMA_PX,
                          task=c.task, direction_uv=c.direction_uv, tolerance_px=c.interval_px) for c in reg]
    try:
        fit = fit_offsets(run.model, ms, initial=ZeroOffset(*every[0].zero_offset_rad))
    except CalibrationError:
        return caps
    out = []
    for c in caps:
        R = corrected_rotation(c.reported_G_R_Gt, fit.offset)
        pred = c.predicted_center_uv
        if pred is not None and c.depth_I_m > 0:
            pred = pred + (predicted_center_uv(run.model, R, c.depth_I_m)
                           - predicted_center_uv(run.model, c.G_R_Gt, c.depth_I_m))
            if not np.all(np.isfinite(pred)):
                out.append(c)
                continue
        out.append(replace(c, G_R_Gt=R, predicted_center_uv=pred))
    return out


def _unknown_accuracy(caps: list[CaptureDoc]) -> set[int]:
    """The indices of the texture registrations whose accuracy is unknown: in a run that recorded its matches'
    spread (some texture match has ``spread_px`` > 0), a match with none (its template's halves could not be
    registered). The refit of the rig's offset leaves them out (:func:`rig_offset_captures`); the mosaic places
    them by the model's prediction, as a capture that did not register. On the car's scene seed 1 one such match
    was 0.28 nav px off the truth (8.3 inspection px), trusted as a registered prior it held three of its
    neighbours 4-5 px off where the model had them within 2-4."""
    texture = [c for c in caps if c.registration_ok and not c.tolerance_px > 0]
    if not any(c.spread_px > 0 for c in texture):
        return set()
    return {c.index for c in texture if not c.spread_px > 0}


def layout_mosaic(run: RunFolder, *, refine: bool = True, use_registration: bool = True,
                  images: ImageCache | None = None) -> MosaicLayout:
    """Place every capture of the run's first partition in one mosaic frame (module docstring)."""
    model = run.model
    caps = [c for c in run.captures if run.partition_of(c) == 0]
    if use_registration:
        caps = rig_offset_captures(run, caps)
    skipped = [*run.unreadable] + [(c.index, "a later partition (its windows are in another navigation view)")
                                   for c in run.captures if run.partition_of(c) != 0]
    pts = window_points_N(model, caps)
    w, h = model.K_ins.width, model.K_ins.height
    placed: list[PlacedCapture] = []
    scales = []
    frame = _partition_frame(run)
    # The nav-to-nav link replaces the tracked shift for every capture. (It once went only with placements made
    # by geometry: a registration on the texture reads the navigation image as the tracker does, and before the
    # rig's refit their errors cancelled along the chain, the link moving the car's mosaic 2.65 -> 5.06 px. Since
    # the refit the car's placements stand on the model's prediction, 0.00-0.04 nav px off at its registered
    # captures against their matches' 0.06-0.3, and the tracked shift is what is left: with the link measured
    # near the window (LINK_BOX_GROW_PX) the car's placement went 4.20 / 3.71 / 2.82 / 3.51 -> 1.45 / 1.48 /
    # 2.10 / 3.05 px on scene seeds 1, 2, 4, 5, the tree's 1.01 -> 0.84.)
    textured = any(c.registration_ok and not c.tolerance_px > 0 for c in caps)
    linking = use_registration and frame is not None
    unknown = _unknown_accuracy(caps) if use_registration else set()
    for c in caps:
        if c.image_path is None:
            skipped.append((c.index, "no image kept"))
            continue
        if not (c.depth_m > 0) or not np.all(np.isfinite(c.center_uv)):
            skipped.append((c.index, "no depth"))
            continue
        plane = local_plane(model, c, pts)
        tracked = partition_shift(c)
        link = None
        if linking and c.nav_path is not None:
            nav = cv2.imread(str(c.nav_path), cv2.IMREAD_GRAYSCALE)
            if nav is not None and nav.shape == frame[0].shape:
                link = link_to_partition(nav.astype(np.float32) / 255.0, *frame, tracked,
                                         box=c.window_uv if textured else None)
        link_nav = tracked if link is None else link
        H = capture_homography(model, c, plane, use_registration and c.index not in unknown, shift_nav=link_nav)
        if H is None:
            skipped.append((c.index, "the inspection rays miss the window's plane"))
            continue
        # Inspection pixels per navigation pixel at the principal point: sqrt of the inverse Jacobian's det.
        pp = np.array([(w - 1) / 2, (h - 1) / 2])
        d = np.array([[pp[0], pp[1]], [pp[0] + 1, pp[1]], [pp[0], pp[1] + 1]], float)
        m = cv2.perspectiveTransform(d[None], H)[0]
        J = np.column_stack([m[1] - m[0], m[2] - m[0]])
        scales.append(1.0 / math.sqrt(abs(np.linalg.det(J))))
        placed.append(PlacedCapture(capture=c, plane=plane, P_H_I=H, M_H_I=H.copy(), link_nav=link_nav,
                                    linked=link is not None, measured=bool(use_registration and c.registration_ok
                                                                           and c.index not in unknown)))
    if not placed:
        return MosaicLayout(1.0, np.zeros(2), 0, 0, (w, h), [], skipped)
    scale = round(float(np.median(scales)), 2)
    corners = np.vstack([cv2.perspectiveTransform(
        np.array([[[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]]], float), p.P_H_I)[0] for p in placed])
    margin = 2.0 / scale
    origin = corners.min(axis=0) - margin
    size = np.ceil((corners.max(axis=0) + margin - origin) * scale).astype(int)
    S = _scale_M(scale, origin)
    for p in placed:
        p.M_H_I = S @ p.P_H_I
    layout = MosaicLayout(scale, origin, int(size[0]), int(size[1]), (w, h), placed, skipped)
    if refine and len(placed) > 1:
        images = images or ImageCache()
        pairs = _overlapping_pairs(placed, w, h)
        matches = _measure(layout, pairs, frame, images)
        if frame is not None:
            anchored = sum(p.anchor_nav is not None for p in placed)
            if anchored < max(PARTITION_MIN_ANCHORS, PARTITION_MIN_ANCHORED_SHARE * len(placed)):
                for p in placed:  # a surface that hardly registers: a lone anchor would move every capture
                    p.anchor_nav = None
        _refine(layout, [(i, j, X, off - link_parallax(layout, model, i, j, X, off), q)
                         for i, j in pairs for X, off, q in matches[i, j]])
    return layout


def _parallax_M(layout: MosaicLayout, model, p: PlacedCapture, X: np.ndarray, depth_m: float) -> np.ndarray:
    """(2,) mosaic pixels: where capture ``p`` draws what it sees at mosaic pixel ``X`` (on its plane) minus where
    that would lie at navigation depth ``depth_m`` on the same inspection ray: the parallax between the two
    cameras over the plane's depth error there. Zero where the ray meets neither."""
    uv_I = cv2.perspectiveTransform(np.asarray(X, float).reshape(1, 1, 2), np.linalg.inv(p.M_H_I))[0]
    o, d = model.ins_rays_in_N(uv_I, p.capture.G_R_Gt)
    s_plane = p.plane.intersect(o, d)[0]
    s_depth = (depth_m - o[2]) / d[0, 2] if abs(d[0, 2]) > 1e-9 else math.nan
    if not (np.isfinite(s_plane) and s_depth > 0):
        return np.zeros(2)
    a = model.K_nav.project((o + s_plane * d[0])[None])[0]
    b = model.K_nav.project((o + s_depth * d[0])[None])[0]
    return layout.scale * (a - b)


def link_parallax(layout: MosaicLayout, model, i: int, j: int, X, off) -> np.ndarray:
    """(2,) mosaic pixels: the part of a pairwise offset (content at ``X`` in capture j's placement lies at
    ``X + off`` in i's) that the two captures' planes make, not their placements.

    A plane passes through its capture's own window point at its measured depth; away from it a plane tilted
    the wrong way has the surface nearer or farther than it is, and the capture draws what it sees there off by
    the parallax between the inspection and the navigation camera. At the overlap of two captures, the surface
    is taken on the line between their window points (their measured depths, interpolated); each capture's
    parallax against it (:func:`_parallax_M`) is subtracted, so that the refinement moves placements by what
    they are off, not by what the planes are. (A plane fitted across a step of the surface, the car's body below
    its cabin, tilts the rows on both sides by some 13 degrees; their links were 4-14 px off against the truth,
    and this parallax predicted each of them to within 0.2 px.) A plane tilted alike in both captures cancels."""
    pi, pj = layout.placed[i], layout.placed[j]
    wi, wj = pi.capture.window_center_uv, pj.capture.window_center_uv
    X = np.asarray(X, float)
    uv = layout.mosaic_to_nav(X[None])[0]
    d = wj - wi
    t = float(np.clip((uv - wi) @ d / max(float(d @ d), 1e-9), 0.0, 1.0))
    z = (1 - t) * pi.capture.depth_m + t * pj.capture.depth_m
    return _parallax_M(layout, model, pi, X + np.asarray(off, float), z) - _parallax_M(layout, model, pj, X, z)


def _partition_frame(run: RunFolder) -> tuple[np.ndarray, np.ndarray] | None:
    """The partition frame P (grey, 0..1) and its surface mask from ``plan/``, or None (none kept, or not the
    navigation camera's size)."""
    d = run.path / "plan"
    if not ((d / "nav.png").is_file() and (d / "mask.png").is_file()):
        return None
    img = cv2.imread(str(d / "nav.png"), cv2.IMREAD_GRAYSCALE)
    mask = cv2.imread(str(d / "mask.png"), cv2.IMREAD_GRAYSCALE)
    K = run.model.K_nav
    if img is None or mask is None or img.shape != (K.height, K.width) or mask.shape != img.shape:
        return None
    return img.astype(np.float32) / 255.0, mask > 0


def link_to_partition(nav: np.ndarray, frame: np.ndarray, mask: np.ndarray, tracked: np.ndarray,
                      grow_px: int = LINK_GROW_PX, blur_px: float = LINK_BLUR_PX, box=None,
                      box_grow_px: int = LINK_BOX_GROW_PX) -> np.ndarray | None:
    """(2,) navigation pixels added to a pixel of the capture's navigation frame ``nav`` (grey 0..1) to land in
    the partition frame ``frame`` (grey 0..1, surface ``mask``): the two images matched by ECC (translation)
    over the surface and what lies around it, started from the tracked shift ``tracked``. Both come from the same
    camera a moment apart, so they differ by a fraction of a pixel; the tracker's shift is off by 0.05-0.2 px
    there (its similarity, known at capture only as this translation), which the pairs of the mosaic cannot see
    when it is common to the captures. With ``box`` (x0, y0, x1, y1 in P) the match is made only near it (grown
    by ``box_grow_px``): the capture's window, on a surface in depth. None where the match does not pass its
    gates (correlation, a result far from the tracked shift): the tracked shift stands."""
    tracked = np.asarray(tracked, float)
    if not np.all(np.isfinite(tracked)) or nav.shape != frame.shape or mask.shape != frame.shape:
        return None
    k = 2 * grow_px + 1
    use = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8))
    if box is not None:
        x0, y0, x1, y1 = (int(round(float(v))) for v in box)
        near = np.zeros_like(use)
        near[max(0, y0 - box_grow_px):y1 + box_grow_px, max(0, x0 - box_grow_px):x1 + box_grow_px] = 1
        use &= near
    if int(use.sum()) < 64:
        return None
    a = cv2.GaussianBlur(frame.astype(np.float32), (0, 0), blur_px) if blur_px > 0 else frame.astype(np.float32)
    b = cv2.GaussianBlur(nav.astype(np.float32), (0, 0), blur_px) if blur_px > 0 else nav.astype(np.float32)
    warp = np.eye(2, 3, dtype=np.float32)
    warp[:, 2] = -tracked  # frame pixel x lies at x - shift in nav
    try:
        q, warp = cv2.findTransformECC(a, b, warp, cv2.MOTION_TRANSLATION,
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 300, 1e-8), use, 1)
    except cv2.error:
        return None
    link = -warp[:, 2].astype(float)
    if not (q >= LINK_MIN_QUALITY and np.all(np.isfinite(link))
            and np.abs(link - tracked).max() <= LINK_MAX_DIFF_NAV_PX):
        return None
    return link


def anchor_to_partition(img_rgb: np.ndarray, P_H_I: np.ndarray, nav: np.ndarray, mask: np.ndarray,
                        margin_px: int = 3, passes: int = 4) -> np.ndarray | None:
    """The translation (2,), partition navigation pixels, that moves a placement ``P_H_I`` onto the partition
    frame ``nav`` (grey 0..1): the inspection image low-passed to navigation scale, warped through the placement
    and matched by ECC (translation) on the surface's pixels (``mask``, eroded). A pass re-warps the template at
    the placement corrected so far (a single ECC step from a template warped 0.2 px off overshot by 10-20 % on
    synthetic pairs; three passes left 0.01 px). None where it does not pass the gates (texture, correlation, a
    correction larger than a placement can be wrong by) or the footprint is cut by the frame."""
    h, w = img_rgb.shape[:2]
    pp = np.array([(w - 1) / 2, (h - 1) / 2])
    m = cv2.perspectiveTransform(np.array([[pp, pp + [1, 0], pp + [0, 1]]], float), P_H_I)[0]
    s = math.sqrt(abs(np.linalg.det(np.column_stack([m[1] - m[0], m[2] - m[0]]))))
    if not (np.isfinite(s) and 0 < s < 1):
        return None
    sw, sh = max(round(w * s), 2), max(round(h * s), 2)
    gray = cv2.cvtColor(img_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    small = cv2.resize(gray, (sw, sh), interpolation=cv2.INTER_AREA)
    S = np.array([[sw / w, 0, 0.5 * sw / w - 0.5], [0, sh / h, 0.5 * sh / h - 0.5], [0, 0, 1]])  # pixel centres
    c = cv2.perspectiveTransform(np.array([[[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]]], float), P_H_I)[0]
    x0, y0 = (np.floor(c.min(axis=0)).astype(int) - margin_px).tolist()
    x1, y1 = (np.ceil(c.max(axis=0)).astype(int) + margin_px + 1).tolist()
    if x0 < 0 or y0 < 0 or x1 > nav.shape[1] or y1 > nav.shape[0]:
        return None
    size = (x1 - x0, y1 - y0)
    crop = nav[y0:y1, x0:x1]
    k = np.ones((5, 5), np.uint8)
    surface = cv2.erode(mask[y0:y1, x0:x1].astype(np.uint8), k)
    total = np.zeros(2)
    for _ in range(passes):
        T = _translate(-x0 + total[0], -y0 + total[1]) @ P_H_I @ np.linalg.inv(S)
        tmpl = cv2.warpPerspective(small, T, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        valid = cv2.warpPerspective(np.ones_like(small), T, size, flags=cv2.INTER_LINEAR) > 0.999
        use = cv2.erode(valid.astype(np.uint8), k) & surface
        inner = cv2.erode(use, np.ones((3, 3), np.uint8)) > 0
        if inner.sum() < 64:
            return None
        gx = cv2.Sobel(tmpl, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(tmpl, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        if float(np.sqrt(np.mean((gx ** 2 + gy ** 2)[inner]))) < PARTITION_MIN_TEXTURE:
            return None
        warp = np.eye(2, 3, dtype=np.float32)
        try:
            q, warp = cv2.findTransformECC(tmpl, crop, warp, cv2.MOTION_TRANSLATION,
                                           (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6), use, 1)
        except cv2.error:
            return None
        d = warp[:, 2].astype(float)
        if not (q >= PARTITION_MIN_QUALITY and np.all(np.isfinite(d))):
            return None
        total = total + d
        if np.abs(total).max() > PARTITION_MAX_SHIFT_NAV_PX:
            return None
        if np.abs(d).max() < 0.005:
            break
    return total


class ImageCache:
    """A few decoded captures (RGB uint8): what bounds the memory.

    A caller that knows the order it will ask for images in hands it to :meth:`plan`; the cache then drops the
    image needed farthest ahead (Belady's rule, the fewest decodes any cache of this size can do), so a pass over
    the mosaic decodes each capture about once instead of once per tile or pair. Without a plan (or for a request
    off the plan) the least recently used image goes first. A plan changes which images are decoded again, never
    what :meth:`get` returns.
    """

    def __init__(self, capacity: int = 10):
        self.capacity = capacity
        self.decodes = 0
        self._d: OrderedDict[Path, np.ndarray] = OrderedDict()
        self._pos = 0
        self._next: dict[Path, deque] = {}

    def plan(self, paths) -> None:
        """The order of the coming :meth:`get` calls (replaces any plan not yet used up)."""
        self._pos = 0
        self._next = {}
        for k, q in enumerate(paths):
            self._next.setdefault(q, deque()).append(k)

    def _next_use(self, path: Path) -> float:
        q = self._next.get(path)
        while q and q[0] < self._pos:  # planned requests that never came
            q.popleft()
        return q[0] if q else math.inf

    def get(self, path: Path) -> np.ndarray:
        q = self._next.get(path)
        if q:
            self._pos = q.popleft()
        if path in self._d:
            self._d.move_to_end(path)
            return self._d[path]
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            from microinspect.errors import InputError

            raise InputError(f"{path}: not a readable image; the run folder is damaged, rerun the inspection")
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        self.decodes += 1
        if len(self._d) >= self.capacity:
            # The one needed farthest ahead (never again: infinitely far; ties: least recently used first).
            far = max(self._d, key=self._next_use)
            del self._d[far]
        self._d[path] = img
        return img


def _translate(dx: float, dy: float) -> np.ndarray:
    return np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1.0]])


def _gray_warp(img: np.ndarray, M: np.ndarray, x0: int, y0: int, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    T = _translate(-x0, -y0) @ M
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    out = cv2.warpPerspective(g, T, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    valid = cv2.warpPerspective(np.ones(g.shape, np.uint8), T, (w, h), flags=cv2.INTER_NEAREST,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    return out, valid


def _inner_rect(valid: np.ndarray) -> tuple[int, int, int, int] | None:
    """A rectangle (x0, y0, x1, y1) with every pixel valid, shrunk from the valid pixels' bounding box."""
    xs, ys = np.flatnonzero(valid.any(axis=0)), np.flatnonzero(valid.any(axis=1))
    if len(xs) == 0:
        return None
    x0, x1, y0, y1 = xs[0], xs[-1] + 1, ys[0], ys[-1] + 1
    ii = cv2.integral(valid.astype(np.uint8))
    for _ in range(200):
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        full = ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]
        if full == (x1 - x0) * (y1 - y0):
            return int(x0), int(y0), int(x1), int(y1)
        # Shrink the side with the most invalid pixels along it.
        sides = [(~valid[y0:y1, x0]).sum(), (~valid[y0:y1, x1 - 1]).sum(),
                 (~valid[y0, x0:x1]).sum(), (~valid[y1 - 1, x0:x1]).sum()]
        k = int(np.argmax(sides))
        step = max(1, (x1 - x0 if k < 2 else y1 - y0) // 50)
        if k == 0:
            x0 += step
        elif k == 1:
            x1 -= step
        elif k == 2:
            y0 += step
        else:
            y1 -= step
    return None


def match_pair(img_i: np.ndarray, M_i: np.ndarray, img_j: np.ndarray, M_j: np.ndarray, ins_size,
               search_px: int = PAIR_SEARCH_PX, max_side_px: int = 768, block_px: int = 192) -> list:
    """Point correspondences between two overlapping captures, measured at inspection resolution.

    The common rectangle of the two warps is cut into blocks; each block of j's warp (shrunk by the search margin)
    is searched for in i's warp by normalised cross-correlation, with a sub-pixel parabola on the peak.

    Returns:
        a list of (X_j (2,), offset (2,), ncc): the content at mosaic pixel X_j in j's placement lies at
        X_j + offset in i's placement. Empty where they do not overlap enough or no block is trusted.
    """
    w, h = ins_size
    c = np.array([[[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]]], float)
    pi = cv2.perspectiveTransform(c, M_i)[0].astype(np.float32)
    pj = cv2.perspectiveTransform(c, M_j)[0].astype(np.float32)
    area, inter = cv2.intersectConvexConvex(pi, pj)
    if inter is None or area < (2 * search_px + 16) ** 2:
        return []
    inter = inter.reshape(-1, 2)
    lo = np.floor(inter.min(axis=0)).astype(int) - search_px
    hi = np.ceil(inter.max(axis=0)).astype(int) + search_px
    ctr = (lo + hi) // 2
    half = np.minimum((hi - lo) // 2, max_side_px // 2 + search_px)
    lo, hi = ctr - half, ctr + half
    W, H = int(hi[0] - lo[0]), int(hi[1] - lo[1])
    gi, vi = _gray_warp(img_i, M_i, int(lo[0]), int(lo[1]), W, H)
    gj, vj = _gray_warp(img_j, M_j, int(lo[0]), int(lo[1]), W, H)
    r = _inner_rect(cv2.erode((vi & vj).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
    if r is None:
        return []
    x0, y0, x1, y1 = r
    # A narrow overlap gets a smaller search margin rather than no match (the template needs 24 px).
    sp = int(min(search_px, max(6, (min(x1 - x0, y1 - y0) - 24) // 2)))
    nbx = max(1, round((x1 - x0) / block_px))
    nby = max(1, round((y1 - y0) / block_px))
    xs = np.linspace(x0, x1, nbx + 1).astype(int)
    ys = np.linspace(y0, y1, nby + 1).astype(int)
    out = []
    for by in range(nby):
        for bx in range(nbx):
            m = _match_block(gi, vi, gj, xs[bx], ys[by], xs[bx + 1], ys[by + 1], sp)
            if m is not None:
                X, off, q = m
                out.append((X + lo, off, q))
    return out


def _match_block(gi, vi, gj, x0, y0, x1, y1, sp):
    tx0, ty0, tx1, ty1 = x0 + sp, y0 + sp, x1 - sp, y1 - sp
    if tx1 - tx0 < 16 or ty1 - ty0 < 16:
        return None
    templ = gj[ty0:ty1, tx0:tx1]
    if float(templ.std()) < 2.0:
        return None  # no texture to match
    srch = gi[y0:y1, x0:x1].copy()
    srch[~vi[y0:y1, x0:x1]] = float(templ.mean())
    ncc = cv2.matchTemplate(srch, templ, cv2.TM_CCOEFF_NORMED)
    _, peak, _, (px, py) = cv2.minMaxLoc(ncc)
    if peak < PAIR_MIN_NCC or not (0 < px < ncc.shape[1] - 1 and 0 < py < ncc.shape[0] - 1):
        return None
    # A second peak as high as the best away from it: a repetitive texture, no trusted shift. (A smooth texture
    # keeps the correlation high around the peak, so only a separate maximum counts; outliers that pass are
    # dropped by the least squares' residual test.)
    sup = ncc.copy()
    cv2.circle(sup, (px, py), 4, -1.0, -1)
    if peak - float(sup.max()) < 0.002:
        return None

    def parabola(a, b, cc):
        den = a - 2 * b + cc
        return 0.0 if abs(den) < 1e-12 else 0.5 * (a - cc) / den

    sx = px + parabola(ncc[py, px - 1], ncc[py, px], ncc[py, px + 1])
    sy = py + parabola(ncc[py - 1, px], ncc[py, px], ncc[py + 1, px])
    # The template's content, at (tx0, ty0) in j's warp, lies at (x0 + sx, y0 + sy) in i's warp.
    off = np.array([x0 + sx - tx0, y0 + sy - ty0])
    centre = np.array([(tx0 + tx1 - 1) / 2.0, (ty0 + ty1 - 1) / 2.0])
    return centre, off, float(peak)


def _overlapping_pairs(placed: list[PlacedCapture], w: int, h: int) -> list[tuple[int, int]]:
    """(i, j), i < j, of the captures whose bounding boxes in the mosaic meet, in row-major order."""
    n = len(placed)
    corners = np.array([p.corners_M(w, h) for p in placed]).reshape(n, 4, 2)
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    apart = ((hi[:, None] < lo[None]) | (hi[None] < lo[:, None])).any(axis=2)
    return [(i, j) for i in range(n) for j in range(i + 1, n) if not apart[i, j]]


def _in_parts(items: list, fn, images: ImageCache) -> list:
    """``fn(part, cache)`` (a list back) over contiguous parts of ``items``, one worker thread per part with its
    own image cache (the first gets ``images``), up to :data:`REPORT_THREADS` and the CPUs this process may use;
    the results joined in the items' order. OpenCV's work and numpy's arithmetic leave Python's lock, so two
    threads take some 30 % off on two CPUs; what one item gives must not depend on another."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    n = max(1, min(REPORT_THREADS, cpus, len(items)))
    if n == 1:
        return fn(items, images)
    parts = [items[len(items) * i // n: len(items) * (i + 1) // n] for i in range(n)]
    caches = [images] + [ImageCache(images.capacity) for _ in range(n - 1)]
    with ThreadPoolExecutor(n, thread_name_prefix="microinspect-report") as pool:
        return [r for got in pool.map(fn, parts, caches) for r in got]


def _measure(layout: MosaicLayout, pairs: list[tuple[int, int]], frame, images: ImageCache) -> dict:
    """Each capture's anchor to the partition frame (``frame``, or None: none; sets ``anchor_nav``) and each
    pair's :func:`match_pair`, keyed (i, j).

    Both are measured front to back along the mosaic's long side (its far end first), a capture's anchor and then its pairs with
    those before it, and the cache is told that order: the captures near the front stay decoded, so each is
    read about once (in run order a serpentine sweep pairs a capture with one a whole line of windows away).
    The order changes nothing measured: each measurement sees only its own one or two images."""
    placed = layout.placed
    axis = int(layout.height > layout.width)
    along = layout.centers_M()[:, axis]
    # From the far end: the front then ends where the tiles begin (render_pyramid), with those captures decoded.
    order = sorted(range(len(placed)), key=lambda k: (-along[k], k))
    rank = {k: r for r, k in enumerate(order)}
    later: dict[int, list[tuple[int, int]]] = {k: [] for k in order}
    for i, j in pairs:
        later[max(i, j, key=rank.get)].append((i, j))
    jobs = []
    for k in order:
        if frame is not None and not placed[k].capture.tolerance_px > 0:
            jobs.append((k,))
        # The nearest partners first: they are the likeliest still decoded.
        jobs += sorted(later[k], key=lambda ij: -min(rank[ij[0]], rank[ij[1]]))

    def run_part(part: list, images: ImageCache) -> list:
        images.plan(placed[k].capture.image_path for job in part for k in job)
        got = []
        for job in part:
            if len(job) == 1:
                p = placed[job[0]]
                got.append((job, anchor_to_partition(images.get(p.capture.image_path), p.P_H_I, *frame)))
                continue
            i, j = job
            got.append((job, match_pair(images.get(placed[i].capture.image_path), placed[i].M_H_I,
                                        images.get(placed[j].capture.image_path), placed[j].M_H_I, layout.ins_size)))
        return got

    matches = {}
    for job, value in _in_parts(jobs, run_part, images):
        if len(job) == 1:
            placed[job[0]].anchor_nav = value
        else:
            matches[job] = value
    return matches


def _refine(layout: MosaicLayout, links: list) -> None:
    """The joint solution over ``links`` (i, j, X_j (2,), offset (2,), ncc): each capture's correction."""
    placed = layout.placed
    centres = layout.centers_M()
    # A link must agree with the priors first: its residual at the placements (no correction) within
    # PAIR_PRIOR_GATE of what the two placements and the match can be off by together: a link beyond that says
    # a placement is wrong by far more than it can be, and a block matched on a repeated feature is the likelier
    # explanation. (A guard: on the study flights, car and trap scene seeds 1 and 2, tree 1, no link reached it.)
    sig_M = np.array([_prior_sigma_nav(p) * layout.scale for p in placed])
    zero = np.zeros(6 * len(placed))
    links = [lk for lk in links if np.linalg.norm(_residual(zero, centres, lk)) <= PAIR_PRIOR_GATE * math.sqrt(
        sig_M[lk[0]] ** 2 + sig_M[lk[1]] ** 2 + PAIR_SIGMA_PX ** 2)]
    # Robust: solve with each link weighted by how well it agreed with the last solution (Cauchy, scale
    # PAIR_ROBUST_PX), drop the links that disagree with it by more than PAIR_OUTLIER_PX, solve again.
    weights = np.ones(len(links))
    for _ in range(6):
        x = _solve(placed, links, centres, layout.scale, weights)
        res = np.array([np.linalg.norm(_residual(x, centres, lk)) for lk in links]).reshape(-1)
        keep = res <= PAIR_OUTLIER_PX
        new_w = 1.0 / (1.0 + (res[keep] / PAIR_ROBUST_PX) ** 2)
        if keep.all() and np.allclose(new_w, weights, atol=0.01):
            break
        links = [lk for lk, k in zip(links, keep) if k]
        weights = new_w
    layout.pairs = [(i, j, off, q) for i, j, _, off, q in links]
    for i, j in {(lk[0], lk[1]) for lk in links}:
        placed[i].tied += 1
        placed[j].tied += 1
    for k, p in enumerate(placed):
        a, B = x[6 * k:6 * k + 2], x[6 * k + 2:6 * k + 6].reshape(2, 2) / AFFINE_UNIT_PX
        C = np.eye(3)
        C[:2, :2] += B
        C[:2, 2] = a - B @ centres[k]
        p.shift_px = a
        p.M_H_I = C @ p.M_H_I


#: The affine part of a capture's correction is solved per this many pixels (conditioning), with this prior.
AFFINE_UNIT_PX = 1000.0
#: (0.1 % was tried, set on the day-1 flights of bench report --days: trap 1.66 -> 0.79 px, tree 0.91 -> 0.81,
#: car 3.45 -> 2.57 there; on the day-0 runs the bench's mosaic table reports it gave trap 1.04 -> 0.72 but tree
#: 0.87 -> 1.15 and car 4.61 -> 5.17, so it did not carry over and 0.5 % stays.)
PRIOR_SIGMA_AFFINE = 5.0  # pixels per AFFINE_UNIT_PX: a 0.5 % scale or shear, a 0.3 deg rotation


def _corr_rows(k: int, X: np.ndarray, c: np.ndarray, n: int, sign: float) -> np.ndarray:
    """(2, 6n) the correction a + B (X - c) of capture k at mosaic pixel X, as rows of the unknowns."""
    d = (X - c) / AFFINE_UNIT_PX
    R = np.zeros((2, 6 * n))
    R[0, 6 * k] = R[1, 6 * k + 1] = sign
    R[0, 6 * k + 2:6 * k + 4] = sign * d
    R[1, 6 * k + 4:6 * k + 6] = sign * d
    return R


def _residual(x, centres, lk) -> np.ndarray:
    i, j, X, off, _ = lk
    n = len(centres)
    return (_corr_rows(i, X + off, centres[i], n, 1.0) - _corr_rows(j, X, centres[j], n, 1.0)) @ x + off


def _prior_sigma_nav(p: PlacedCapture) -> float:
    """The accuracy of a capture's placement as a prior, navigation pixels (:func:`_solve`)."""
    sig = PRIOR_SIGMA_REGISTERED_NAV_PX if p.measured else (
        PRIOR_SIGMA_LINKED_NAV_PX if p.linked else PRIOR_SIGMA_UNREGISTERED_NAV_PX)
    if p.measured and p.capture.interval_px > 0:
        sig = max(sig, p.capture.interval_px / math.sqrt(3.0))
    if p.anchor_nav is not None:
        sig = PRIOR_SIGMA_PARTITION_NAV_PX
    return sig


def _solve(placed, links, centres, scale: float, weights=None) -> np.ndarray:
    """Least squares over each capture's affine correction (a (2,), B (2, 2)): links tie neighbours together,
    priors keep each near its placement. A registration quantised to a tolerance (a board's border, +-0.5 nav px)
    places its capture anywhere inside that interval alike, so its prior is at least the interval's standard
    deviation (0.29 px for +-0.5), not a texture registration's 0.15: on the trap's day-1 flight the refined
    median went 0.54 -> 0.42 px with it. So is a texture registration whose template halves disagree (its
    ``spread_px``: the car's paint, 0.1-0.6 px)."""
    n = len(placed)
    rows, rhs = [], []
    for k, p in enumerate(placed):
        sig = _prior_sigma_nav(p)
        target = np.zeros(6)
        if p.anchor_nav is not None:  # registered against P itself: that, not the placement, is the prior
            target[:2] = p.anchor_nav * scale
        P = np.zeros((6, 6 * n))
        P[:, 6 * k:6 * k + 6] = np.eye(6)
        P[:2] /= sig * scale
        P[2:] /= PRIOR_SIGMA_AFFINE
        rows.append(P)
        rhs.append(target / np.r_[sig * scale, sig * scale, [PRIOR_SIGMA_AFFINE] * 4])
    for k, (i, j, X, off, _) in enumerate(links):
        wk = 1.0 if weights is None else math.sqrt(float(weights[k]))
        R = (_corr_rows(i, X + off, centres[i], n, 1.0) - _corr_rows(j, X, centres[j], n, 1.0)) * (wk / PAIR_SIGMA_PX)
        rows.append(R)
        rhs.append(-off * (wk / PAIR_SIGMA_PX))
    A = np.vstack(rows)
    b = np.concatenate(rhs)
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _feather(w: int, h: int) -> np.ndarray:
    """(h, w) blending weight: distance to the frame's border, capped, so seams fade over ~64 px."""
    m = np.zeros((h, w), np.uint8)
    m[1:-1, 1:-1] = 1
    d = cv2.distanceTransform(m, cv2.DIST_L2, 3)
    return np.minimum(d, 64.0).astype(np.float32) / 64.0 + 1e-3


@dataclass(frozen=True)
class Pyramid:
    """The tiles written: ``levels[k]`` = (width, height, columns, rows, [(col, row), ...]) at 2^-k scale."""

    folder: Path
    tile_px: int
    ext: str
    levels: list[tuple[int, int, int, int, list[tuple[int, int]]]]

    def to_json(self) -> dict:
        return {"tile": self.tile_px, "ext": self.ext,
                "levels": [{"width": lw, "height": lh, "cols": c, "rows": r, "tiles": [list(t) for t in ts]}
                           for lw, lh, c, r, ts in self.levels]}


def render_pyramid(layout: MosaicLayout, out_dir, *, images: ImageCache | None = None, tile_px: int = TILE_PX,
                   ext: str = "jpg", quality: int = 88) -> Pyramid:
    """Write the mosaic as tiles ``out_dir/<level>/<col>_<row>.<ext>``; level 0 at full resolution, each next
    level half the size, up to the one that fits one tile. Tiles no capture covers are not written."""
    images = images or ImageCache()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    w, h = layout.ins_size
    feather = _feather(w, h)
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext == "jpg" else []
    boxes, reach = [], []
    edge = np.array([[[-1, -1], [w, -1], [w, h], [-1, h]]], float)
    for p in layout.placed:
        c = p.corners_M(w, h)
        boxes.append((c.min(0), c.max(0)))
        # Where its warp can be non-zero: bilinear sampling reaches one source pixel past the frame.
        e = cv2.perspectiveTransform(edge, p.M_H_I)[0]
        reach.append((np.floor(e.min(0)).astype(int) - 2, np.ceil(e.max(0)).astype(int) + 3))
    cols, rows = math.ceil(layout.width / tile_px), math.ceil(layout.height / tile_px)
    levels = []
    (out / "0").mkdir(exist_ok=True)
    # Row-major over tiles, captures in run order; the cache is told the whole order of requests, so it keeps the
    # captures the next tiles need and decodes each about once.
    cover = []
    for ty in range(rows):
        for tx in range(cols):
            x0, y0 = tx * tile_px, ty * tile_px
            cover.append((tx, ty, [k for k, (lo, hi) in enumerate(boxes) if not (
                hi[0] < x0 or hi[1] < y0 or lo[0] >= x0 + tile_px or lo[1] >= y0 + tile_px)]))
    seams = [(p.corners_M(w, h), SEAM_REFUSED_RGB if p.refused else SEAM_UNTIED_RGB) for p in layout.placed
             if p.refused or p.tied == 0]

    def blend_tile(tx: int, ty: int, ks: list[int], images: ImageCache) -> bool:
        x0, y0 = tx * tile_px, ty * tile_px
        acc = np.zeros((tile_px, tile_px, 3), np.float32)
        wsum = np.zeros((tile_px, tile_px), np.float32)
        hit = False
        for k in ks:
            p = layout.placed[k]
            img = images.get(p.capture.image_path)
            # Only the part of the tile the capture can reach is warped and blended (the same pixels as the
            # whole tile's warp: outside that part it is zero).
            (a0, b0), (a1, b1) = reach[k] - np.array([x0, y0])
            a0, b0, a1, b1 = int(max(a0, 0)), int(max(b0, 0)), int(min(a1, tile_px)), int(min(b1, tile_px))
            if a1 <= a0 or b1 <= b0:
                continue
            T = _translate(-x0 - a0, -y0 - b0) @ p.M_H_I
            wi = cv2.warpPerspective(feather, T, (a1 - a0, b1 - b0), flags=cv2.INTER_LINEAR)
            if p.capture.sharp is False:
                wi *= 0.05  # a blurred frame only fills what no sharp one covers
            if not wi.any():
                continue
            im = cv2.warpPerspective(img, T, (a1 - a0, b1 - b0), flags=cv2.INTER_LINEAR)
            acc[b0:b1, a0:a1] += np.multiply(im, wi[..., None], dtype=np.float32)
            wsum[b0:b1, a0:a1] += wi
            hit = True
        if not hit:
            return False
        ok = wsum > 1e-6
        mean = acc / np.where(ok, wsum, np.float32(1))[..., None]
        mean += 0.5
        np.clip(mean, 0, 255, out=mean)
        tile = mean.astype(np.uint8)
        tile[~ok] = BACKGROUND_RGB
        for poly, colour in seams:
            cv2.polylines(tile, [np.round((poly - np.array([x0, y0])) * 4).astype(np.int32)], True, colour, 3,
                          cv2.LINE_AA, 2)
        cv2.imwrite(str(out / "0" / f"{tx}_{ty}.{ext}"), cv2.cvtColor(tile, cv2.COLOR_RGB2BGR), params)
        return True

    def run_part(part: list, images: ImageCache) -> list[tuple[int, int]]:
        images.plan(layout.placed[k].capture.image_path for _, _, ks in part for k in ks)
        return [(tx, ty) for tx, ty, ks in part if blend_tile(tx, ty, ks, images)]

    # Each tile is what it is alone, so the tiles are the same bytes whatever the threads.
    written = _in_parts(cover, run_part, images)
    levels.append((layout.width, layout.height, cols, rows, written))
    k = 0
    while levels[-1][0] > tile_px or levels[-1][1] > tile_px:
        lw, lh, _, _, have = levels[-1]
        have = set(have)
        nw, nh = math.ceil(lw / 2), math.ceil(lh / 2)
        nc, nr = math.ceil(nw / tile_px), math.ceil(nh / tile_px)
        (out / str(k + 1)).mkdir(exist_ok=True)
        got = []
        for ty in range(nr):
            for tx in range(nc):
                kids = [(2 * tx + a, 2 * ty + b) for b in (0, 1) for a in (0, 1) if (2 * tx + a, 2 * ty + b) in have]
                if not kids:
                    continue
                canvas = np.empty((2 * tile_px, 2 * tile_px, 3), np.uint8)
                canvas[:] = BACKGROUND_RGB[::-1]
                for cx, cy in kids:
                    t = cv2.imread(str(out / str(k) / f"{cx}_{cy}.{ext}"), cv2.IMREAD_COLOR)
                    ox, oy = (cx - 2 * tx) * tile_px, (cy - 2 * ty) * tile_px
                    canvas[oy:oy + tile_px, ox:ox + tile_px] = t
                small = cv2.resize(canvas, (tile_px, tile_px), interpolation=cv2.INTER_AREA)
                cv2.imwrite(str(out / str(k + 1) / f"{tx}_{ty}.{ext}"), small, params)
                got.append((tx, ty))
        levels.append((nw, nh, nc, nr, got))
        k += 1
    pyr = Pyramid(out, tile_px, ext, levels)
    (out / "pyramid.json").write_text(json.dumps(pyr.to_json()))
    return pyr


def overview_image(pyr: Pyramid) -> np.ndarray:
    """The coarsest level as one RGB image (it fits one tile)."""
    lw, lh, _, _, tiles = pyr.levels[-1]
    k = len(pyr.levels) - 1
    img = np.empty((max(lh, 1), max(lw, 1), 3), np.uint8)
    img[:] = BACKGROUND_RGB
    if tiles:
        t = cv2.cvtColor(cv2.imread(str(pyr.folder / str(k) / f"0_0.{pyr.ext}")), cv2.COLOR_BGR2RGB)
        img[:] = t[:lh, :lw]
    return img
