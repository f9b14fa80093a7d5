"""Comparing two inspections of the same surface: their mosaics aligned, findings new / gone / persisting.

The two reports' mosaics are aligned on a pyramid level of about ``ALIGN_SIDE_PX`` on its longer side: SIFT
features, Lowe's ratio test, a RANSAC homography from B's mosaic to A's. The *alignment score* is the share of
the ratio-test matches that RANSAC kept; with fewer than ``MIN_INLIERS`` inliers or a score under ``MIN_SCORE``
the runs are refused as not the same surface (or not alignable), and nothing is written. Each of B's findings is
then mapped into A's mosaic and matched, one to one and nearest first, to A's findings of the same class within
``MATCH_MM`` on the surface (mosaic pixels times A's GSD there): matched pairs persist, A's unmatched are gone,
B's unmatched are new.
"""

from __future__ import annotations

import html
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from microinspect.errors import InputError

ALIGN_SIDE_PX = 1200
MIN_INLIERS = 25
MIN_SCORE = 0.3
MATCH_MM = 5.0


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

    def counts(self) -> dict:
        return {"persisting": len(self.persisting), "gone": len(self.gone), "new": len(self.new),
                "alignment_score": round(self.score, 4), "inliers": self.inliers}


def _load(run_dir) -> tuple[Path, dict]:
    root = Path(run_dir)
    doc_path = root / "report" / "report.json"
    if not doc_path.is_file():
        from microinspect.report.build import build_report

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


def align_mosaics(root_a: Path, doc_a: dict, root_b: Path, doc_b: dict) -> tuple[np.ndarray | None, float, int]:
    """``A_H_B`` (3, 3) at full resolution (None when no alignment), the score and the inlier count."""
    ia, ka = _level_image(root_a, doc_a)
    ib, kb = _level_image(root_b, doc_b)
    sift = cv2.SIFT_create(nfeatures=4000)
    # Only the mosaic itself: the background colour outside the captures has no features worth matching.
    kpa, da = sift.detectAndCompute(ia, (ia > 45).astype(np.uint8) * 255)
    kpb, db = sift.detectAndCompute(ib, (ib > 45).astype(np.uint8) * 255)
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


def _gsd_at(doc: dict, f: dict) -> float:
    by = {c["index"]: c for c in doc["captures"]}
    c = by.get(f["best_capture"])
    return float(c["gsd_normal_mm"]) if c and c.get("gsd_normal_mm") else float("nan")


def compare_runs(run_a, run_b, out_dir, *, match_mm: float = MATCH_MM) -> Comparison:
    """Align run B's mosaic to run A's and sort the findings into persisting, gone and new (module docstring).

    Raises:
        InputError: a run without a report that can be built, or two mosaics that do not align (with the score).
    """
    root_a, doc_a = _load(run_a)
    root_b, doc_b = _load(run_b)
    H, score, n_in = align_mosaics(root_a, doc_a, root_b, doc_b)
    if H is None or n_in < MIN_INLIERS or score < MIN_SCORE:
        raise InputError(f"cannot align {root_b} to {root_a}: alignment score {score:.2f} with {n_in} inliers "
                         f"(needs >= {MIN_SCORE} and {MIN_INLIERS}); are they inspections of the same surface?")
    fa, fb = doc_a["findings"], doc_b["findings"]
    xb = np.array([f["mosaic_xy"] for f in fb], float).reshape(-1, 2)
    xb_in_a = cv2.perspectiveTransform(xb[None], H)[0] if len(xb) else xb
    cand = []
    for i, a in enumerate(fa):
        g = _gsd_at(doc_a, a)
        for j, b in enumerate(fb):
            if a["label"] != b["label"] or not np.isfinite(g):
                continue
            d_mm = float(np.linalg.norm(np.array(a["mosaic_xy"]) - xb_in_a[j])) * g
            if d_mm <= match_mm:
                cand.append((d_mm, i, j))
    used_a, used_b, persisting = set(), set(), []
    for d_mm, i, j in sorted(cand):
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        persisting.append((fa[i]["id"], fb[j]["id"], round(d_mm, 2)))
    gone = [f["id"] for i, f in enumerate(fa) if i not in used_a]
    new = [f["id"] for j, f in enumerate(fb) if j not in used_b]
    out = Path(out_dir)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "crops").mkdir(parents=True)

    def crop(root, f, tag):
        if not f.get("crop") or not (root / f["crop"]).is_file():
            return None
        name = f"{tag}_{f['id']}.png"
        shutil.copy(root / f["crop"], tmp / "crops" / name)
        return f"crops/{name}"

    by_a, by_b = {f["id"]: f for f in fa}, {f["id"]: f for f in fb}
    rows = ([("persisting", crop(root_a, by_a[i], "A"), crop(root_b, by_b[j], "B"), i, j, d) for i, j, d in persisting]
            + [("gone", crop(root_a, by_a[i], "A"), None, i, None, None) for i in gone]
            + [("new", None, crop(root_b, by_b[j], "B"), None, j, None) for j in new])
    res = Comparison(H, score, n_in, persisting, gone, new, out)
    doc = {"run_a": str(root_a), "run_b": str(root_b), **res.counts(), "A_H_B": np.round(H, 8).tolist(),
           "match_mm": match_mm, "pairs": [{"status": s, "a": i, "b": j, "distance_mm": d} for s, _, _, i, j, d in rows]}
    (tmp / "compare.json").write_text(json.dumps(doc, indent=1))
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
        f"new {len(new)} (matched within {match_mm:g} mm)</p>"
        "<table><tr><th>status</th><th>A</th><th>B</th><th>distance (mm)</th><th>A crop</th><th>B crop</th></tr>"
        f"{trs}</table></body></html>")
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return res
