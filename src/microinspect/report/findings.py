"""Findings: every detection located on the surface, the same object seen in several captures counted once.

A detection's box (inspection pixels) goes through its capture's placement to the mosaic and the partition's
navigation view, and through the surface to a metric position in the navigation frame N (metres) and a size (the
box's larger side on the surface, millimetres). The surface there is the navigation depth of the partition frame
(``plan/depth.png``) around the detection: a plane fitted to the surface pixels within ``DEPTH_RADIUS_PX`` of it,
which its ray meets. A window's plane, which the placement uses, is flat across the whole window: on a trunk of
some 0.2 m radius it misses the bark at a detection off the window's centre by centimetres (16.7 mm along the
ray, median, on the simulated tree). Where the depth is not kept (an older folder) or too few surface pixels
around the detection have one (the surface's outline), the window's plane stands in. Detections of one label closer than
``max(merge_mm, 3/4 of the larger one's size)`` on the surface are one finding (views of one object
disagree by the placement's error, and a sub-part of an egg cluster is boxed on its own); it keeps the highest score and
the crop of the capture that saw it best (highest score). Then the parts of one object are joined: a caterpillar
boxed in segments, an egg cluster in patches. Two findings of one label whose boxes on the mosaic lie closer than
``PART_GAP_SHARE`` times the smaller box's longer side are one finding (the smaller's: a large false box on a
car's body line would otherwise reach over its neighbours). It spans the union of their boxes: position
at the union's centre, size its longer side, and ``parts`` the number joined. The share is scale-free, so a 1.5 mm
insect joins one within 0.75 mm only.

A detection whose centre lies off the surface the partition segmented (``plan/mask.png``: outside the mask, or
outside the frame) is not a finding: the blob detector boxes the bright background at the tree's outline (on
the simulated tree's study flights 2-4 detections per flight, 1.0-2.2 navigation px outside the mask, none
within 30 mm of a micro-target; the car's and the trap's flights had none). The report lists them apart
(``off_surface`` in ``report.json``), so that nothing a detector said is dropped unseen.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from microinspect.report.mosaic import ImageCache, MosaicLayout, PlacedCapture
from microinspect.report.surface import Plane

MERGE_MM = 5.0
#: The navigation depth around a detection that its local plane is fitted to: the surface pixels within this
#: radius, at least ``DEPTH_MIN_PIXELS`` of them (a disc of radius 2 holds 13). 2 px at 3 m is 3 cm: on a 0.2 m
#: trunk the plane's chord is then 1-2 mm off the bark at the centre, where a whole window's plane is centimetres off.
DEPTH_RADIUS_PX = 2.0
DEPTH_MIN_PIXELS = 8
#: Parts of one object: boxes closer than this share of the smaller one's longer side (on the tree's study flights
#: the parts of its caterpillars and egg clusters overlapped or lay 1.7 px apart, their boxes 9-30 px long).
PART_GAP_SHARE = 0.5


@dataclass
class Finding:
    """One object on the surface.

    Attributes:
        id: "F001", ...
        label: the detector's class.
        score: the best detection score.
        mosaic_xy: (2,) mosaic pixels.
        nav_uv: (2,) partition navigation pixels.
        p_N_m: (3,) metres in the partition's navigation frame N (on the window's plane).
        size_mm: largest side of the box on the surface, millimetres.
        views: how many captures saw it.
        captures: indices (run order) of those captures.
        best_capture: the index of the capture the crop comes from.
        bbox_I: (4,) the best box, inspection pixels of that capture.
        crop: the crop's path, relative to the report folder (set when written).
    """

    id: str
    label: str
    score: float
    mosaic_xy: np.ndarray
    nav_uv: np.ndarray
    p_N_m: np.ndarray
    size_mm: float
    views: int
    captures: list[int]
    best_capture: int
    bbox_I: np.ndarray
    crop: str | None = None
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"id": self.id, "label": self.label, "score": round(self.score, 4),
                "mosaic_xy": [round(float(v), 1) for v in self.mosaic_xy],
                "nav_uv": [round(float(v), 3) for v in self.nav_uv],
                "p_N_m": [round(float(v), 4) for v in self.p_N_m], "size_mm": round(self.size_mm, 2),
                "views": self.views, "captures": self.captures, "best_capture": self.best_capture,
                "bbox_I": [round(float(v), 1) for v in self.bbox_I], "crop": self.crop, **self.extra}


def partition_mask(run) -> np.ndarray | None:
    """The partition frame's surface mask (bool, the navigation camera's size) from ``plan/mask.png``, or None
    (not kept, damaged, or not the navigation camera's size: every detection then counts as on the surface)."""
    from microinspect.pipeline.plan_from import PLAN_DIR

    path = run.path / PLAN_DIR / "mask.png"
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
    K = run.model.K_nav
    if mask is None or mask.shape != (K.height, K.width):
        return None
    return mask > 0


def partition_depth(run, mask: np.ndarray | None = None) -> np.ndarray | None:
    """The partition frame's navigation depth (metres, float32, NaN where unknown or off the surface's mask) from
    ``plan/``, or None (not kept, damaged, or not the navigation camera's size); ``mask``: the
    :func:`partition_mask` the caller read already (else it is read here)."""
    from microinspect.pipeline.plan_from import DEPTH_FILE, PLAN_DIR, depth_from_png

    d = run.path / PLAN_DIR
    img = cv2.imread(str(d / DEPTH_FILE), cv2.IMREAD_UNCHANGED) if (d / DEPTH_FILE).is_file() else None
    K = run.model.K_nav
    if img is None or img.dtype != np.uint16 or img.shape != (K.height, K.width):
        return None
    depth = depth_from_png(img)
    mask = partition_mask(run) if mask is None else mask
    if mask is not None:
        depth[~mask] = np.nan
    return depth


def on_mask(mask: np.ndarray, uv_P) -> bool:
    """Whether partition pixel ``uv_P`` (2,), finite, rounded, lies on the mask; False outside the frame."""
    x, y = int(round(float(uv_P[0]))), int(round(float(uv_P[1])))
    return 0 <= y < mask.shape[0] and 0 <= x < mask.shape[1] and bool(mask[y, x])


def depth_plane(model, depth: np.ndarray, uv_P, radius_px: float = DEPTH_RADIUS_PX,
                min_pixels: int = DEPTH_MIN_PIXELS) -> Plane | None:
    """The plane of the navigation depth's surface pixels within ``radius_px`` of partition pixel ``uv_P`` (2,),
    fitted in least squares, normal towards the camera; None with fewer than ``min_pixels`` of them."""
    h, w = depth.shape
    u, v = float(uv_P[0]), float(uv_P[1])
    if not (np.isfinite(u) and np.isfinite(v)):
        return None
    r = int(np.ceil(radius_px))
    x0, x1 = max(int(round(u)) - r, 0), min(int(round(u)) + r + 1, w)
    y0, y1 = max(int(round(v)) - r, 0), min(int(round(v)) + r + 1, h)
    if x0 >= x1 or y0 >= y1:
        return None
    gy, gx = np.mgrid[y0:y1, x0:x1]
    z = depth[y0:y1, x0:x1]
    ok = np.isfinite(z) & ((gx - u) ** 2 + (gy - v) ** 2 <= radius_px ** 2)
    if ok.sum() < min_pixels:
        return None
    P = model.K_nav.backproject(np.column_stack([gx[ok], gy[ok]]).astype(float), z[ok].astype(float))
    ctr = P.mean(axis=0)
    _, sv, vt = np.linalg.svd(P - ctr)
    if sv[1] < 1e-6:  # collinear (a one-pixel line of surface): no plane
        return None
    n = vt[2] / np.linalg.norm(vt[2])
    if n @ ctr > 0:
        n = -n
    return Plane(n=n, offset=float(n @ ctr))


def _surface_points(layout: MosaicLayout, model, p: PlacedCapture, uv_I: np.ndarray,
                    depth: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) inspection pixels of a placed capture on the surface, in the partition frame N (metres).

    The mosaic position (with the refinement) is taken back to the partition's navigation pixels. With the
    partition's depth, the navigation ray there meets the depth's local plane around the first pixel (the
    module docstring); else it meets the window's plane moved by the capture's link to P (the plane was fitted
    around the capture's own point)."""
    uv_P = layout.mosaic_to_nav(p.to_mosaic(uv_I))
    d_P = model.K_nav.rays(uv_P)
    local = depth_plane(model, depth, uv_P[0]) if depth is not None else None
    if local is not None:
        s = local.intersect(np.zeros(3), d_P)
        return s[:, None] * d_P
    uv_N = uv_P - p.link_nav  # the same surface point in the capture's navigation frame
    d = model.K_nav.rays(uv_N)
    s = p.plane.intersect(np.zeros(3), d)
    pts_cap = s[:, None] * d
    # Back to the partition frame: the ray through the partition pixel, at the range the point has.
    return d_P * (np.linalg.norm(pts_cap, axis=1) / np.linalg.norm(d_P, axis=1))[:, None]


def locate_findings(layout: MosaicLayout, model, merge_mm: float = MERGE_MM, size_share: float = 0.75,
                    depth: np.ndarray | None = None, mask: np.ndarray | None = None,
                    off_surface: list | None = None) -> list[Finding]:
    """Every detection of the placed captures on the surface, deduplicated (module docstring); ``depth``: the
    partition frame's navigation depth (:func:`partition_depth`), None for the windows' planes alone; ``mask``:
    its surface mask (:func:`partition_mask`): a detection whose centre lies off it is left out, and appended to
    ``off_surface`` when that is a list (capture, label, score, box, navigation and mosaic pixels)."""
    dets = []
    for p in layout.placed:
        for d in p.capture.detections:
            x0, y0, x1, y1 = d["bbox"]
            uv = np.array([[(x0 + x1) / 2, (y0 + y1) / 2], [x0, y0], [x1, y0], [x0, y1]], float)
            if mask is not None:
                M0 = p.to_mosaic(uv[:1])
                uv_P = layout.mosaic_to_nav(M0)[0]
                if not np.all(np.isfinite(uv_P)):
                    continue  # (as every detection that cannot be located)
                if not on_mask(mask, uv_P):
                    if off_surface is not None:
                        off_surface.append({
                            "capture": p.capture.index, "label": d["label"], "score": round(float(d["score"]), 4),
                            "bbox_I": [round(float(v), 1) for v in d["bbox"]],
                            "nav_uv": [round(float(v), 3) for v in uv_P],
                            "mosaic_xy": [round(float(v), 1) for v in M0[0]]})
                    continue
            P = _surface_points(layout, model, p, uv, depth)
            if not np.all(np.isfinite(P)):
                continue
            size = 1000.0 * max(np.linalg.norm(P[2] - P[1]), np.linalg.norm(P[3] - P[1]))
            box = p.to_mosaic(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float))
            dets.append({"p": p, "det": d, "M": p.to_mosaic(uv[:1])[0], "P": P[0], "size": size,
                         "box": np.r_[box.min(axis=0), box.max(axis=0)]})
    # Greedy clustering by score: the best detection founds a finding; the others within reach join it.
    order = sorted(range(len(dets)), key=lambda k: -dets[k]["det"]["score"])
    groups: list[list[int]] = []
    for k in order:
        d = dets[k]
        for g in groups:
            f = dets[g[0]]
            reach = max(merge_mm, size_share * max(f["size"], d["size"])) / 1000.0
            if f["det"]["label"] == d["det"]["label"] and np.linalg.norm(f["P"] - d["P"]) <= reach:
                g.append(k)
                break
        else:
            groups.append([k])
    objects = join_parts([[dets[k] for k in g] for g in groups])
    out = []
    for n, parts in enumerate(sorted(objects, key=lambda o: (o[0][0]["M"][1], o[0][0]["M"][0]))):
        g = [d for part in parts for d in part]
        best = max(g, key=lambda d: d["det"]["score"])
        P = np.mean([d["P"] for d in g], axis=0)
        M = np.mean([d["M"] for d in g], axis=0)
        size = float(best["size"])
        extra = {}
        if len(parts) > 1:  # the union of the parts' boxes; the range is the parts' mean
            box = _union([d["box"] for d in g])
            side = max(best["box"][2] - best["box"][0], best["box"][3] - best["box"][1])
            M = 0.5 * (box[:2] + box[2:])
            size *= max(box[2] - box[0], box[3] - box[1]) / max(side, 1e-9)
            uv = layout.mosaic_to_nav(M[None])[0]
            ray = model.K_nav.rays(uv[None])[0]
            P = ray * np.mean([np.linalg.norm(d["P"]) for d in g]) / np.linalg.norm(ray)
            extra = {"parts": len(parts)}
        out.append(Finding(
            id=f"F{n + 1:03d}", label=best["det"]["label"], score=float(best["det"]["score"]), mosaic_xy=M,
            nav_uv=layout.mosaic_to_nav(M[None])[0], p_N_m=P, size_mm=size, views=len(g),
            captures=sorted({d["p"].capture.index for d in g}), best_capture=best["p"].capture.index,
            bbox_I=np.asarray(best["det"]["bbox"], float), extra=extra))
    return out


def _union(boxes) -> np.ndarray:
    b = np.asarray(boxes, float).reshape(-1, 4)
    return np.r_[b[:, :2].min(axis=0), b[:, 2:].max(axis=0)]


def box_gap(a, b) -> float:
    """The distance between two boxes (x0, y0, x1, y1); 0 where they overlap or touch."""
    dx = max(0.0, max(a[0], b[0]) - min(a[2], b[2]))
    dy = max(0.0, max(a[1], b[1]) - min(a[3], b[3]))
    return float(np.hypot(dx, dy))


def join_parts(groups: list[list[dict]], share: float = PART_GAP_SHARE) -> list[list[list[dict]]]:
    """The groups of detections (each one object's views, the first its best) joined into objects: two of one
    label whose union boxes (``"box"``, mosaic pixels) lie within ``share`` x the smaller's longer side, again
    until none is (a chain of segments joins whole). Returns each object's list of groups, best group first."""
    objs = [[g] for g in groups]
    boxes = [_union([d["box"] for d in g]) for g in groups]
    joined = True
    while joined:
        joined = False
        for i in range(len(objs)):
            for j in range(i + 1, len(objs)):
                a, b = boxes[i], boxes[j]
                reach = share * min(max(a[2] - a[0], a[3] - a[1]), max(b[2] - b[0], b[3] - b[1]))
                if objs[i][0][0]["det"]["label"] == objs[j][0][0]["det"]["label"] and box_gap(a, b) <= reach:
                    objs[i] += objs.pop(j)
                    boxes[i] = _union([a, boxes.pop(j)])
                    joined = True
                    break
            if joined:
                break
    return objs


def write_crops(findings: list[Finding], layout: MosaicLayout, folder: Path, rel_to: Path,
                images: ImageCache | None = None, min_side_px: int = 96) -> None:
    """One PNG per finding (its best capture around the box, with the box drawn); sets ``Finding.crop``."""
    images = images or ImageCache()
    folder.mkdir(parents=True, exist_ok=True)
    by_index = {p.capture.index: p for p in layout.placed}
    images.plan(by_index[f.best_capture].capture.image_path for f in findings)
    for f in findings:
        p = by_index[f.best_capture]
        img = images.get(p.capture.image_path)
        x0, y0, x1, y1 = f.bbox_I
        half = max(min_side_px / 2, 1.0 * max(x1 - x0, y1 - y0))
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        a0, b0 = int(max(0, cx - half)), int(max(0, cy - half))
        a1, b1 = int(min(img.shape[1], cx + half)), int(min(img.shape[0], cy + half))
        crop = img[b0:b1, a0:a1].copy()
        cv2.rectangle(crop, (int(x0 - a0), int(y0 - b0)), (int(x1 - a0), int(y1 - b0)), (255, 60, 60), 1)
        path = folder / f"{f.id}.png"
        cv2.imwrite(str(path), cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
        f.crop = path.relative_to(rel_to).as_posix()
