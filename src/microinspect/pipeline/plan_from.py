"""Fly the windows of an earlier inspection again: ``run``/``fly --plan-from RUN_DIR``.

Every run folder keeps its first partition in ``plan/``: the navigation frame it was made in (``nav.png``), the
segmented surface (``mask.png``), its navigation depth (``depth.png``: the report locates findings on it) and the
windows in visit order (``plan.json``). A later inspection of the same
surface starts from another pose, so its navigation view shows the surface elsewhere. At its first partition the
executor asks the planner made here instead of partitioning: the current frame is registered against the stored
one and the stored windows are mapped through that registration (each window keeps its size, the inspection
camera's footprint, and is centred where its old centre lands).

Registration: SIFT features on the two surfaces (the masks, grown a little), Lowe's ratio test and a RANSAC
homography from the stored frame to the current one; where too few features match (a trap's printed grid repeats)
the two segmented outlines give the starting similarity instead. Either start is refined by ECC on the grey
images over the current surface (OpenCV's ``findTransformECC``, homography), and the result is accepted when the
ECC correlation reaches ``MIN_CORRELATION`` and the stored surface, mapped, overlaps the current one by
``MIN_OVERLAP`` (intersection over union). Where ECC does not converge from the outlines' start (a surface
with little texture at navigation resolution) the outlines' similarity is kept when they overlap by
``MIN_OUTLINE_OVERLAP``. Where none of that is accepted, ECC is started once more from the outlines' shape
registration (the masks themselves registered: a car seen 10 deg of yaw away is no similarity of itself) and
accepted on the same correlation and overlap. Otherwise the executor is told so and partitions afresh (a
``plan_from_failed`` event with the reason).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from microinspect.errors import InputError
from microinspect.io.run_folder import reads_version, refuse_unread_version
from microinspect.planning.partition import Window

PLAN_DIR = "plan"
#: The partition frame's navigation depth: 16-bit PNG, millimetres along the optical axis, 0 where unknown.
DEPTH_FILE = "depth.png"


def depth_to_png(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) depth in metres (NaN, inf or <= 0: unknown) as ``DEPTH_FILE`` stores it: uint16 millimetres, 0 for
    unknown and for anything beyond 65.5 m."""
    d = np.asarray(depth_m, np.float64) * 1000.0
    ok = np.isfinite(d) & (d > 0.5) & (d < 65535.0)
    return np.round(np.where(ok, d, 0.0)).astype(np.uint16)


def depth_from_png(img: np.ndarray) -> np.ndarray:
    """``DEPTH_FILE``'s pixels back to metres, float32, NaN where unknown."""
    d = np.asarray(img, np.float32) / 1000.0
    d[d <= 0] = np.nan
    return d

MIN_MATCHES = 12
MIN_CORRELATION = 0.6
MIN_OVERLAP = 0.6
MIN_OUTLINE_OVERLAP = 0.9
#: The masks' blur (px) for registering the outlines' shapes: the start where the outlines' similarity leaves ECC
#: short (a car seen 10 deg of yaw and 0.5 m away: its near end larger, the outline no similarity of the other).
SHAPE_BLUR_PX = 4.0


@dataclass(frozen=True, eq=False)
class Plan:
    """A stored first partition: its frame (rgb (H, W, 3) uint8), surface mask (H, W) bool and windows."""

    source: Path
    rgb: np.ndarray
    mask: np.ndarray
    windows: list[Window]


@dataclass(frozen=True)
class FrameRegistration:
    """The stored partition frame registered to the current one.

    Attributes:
        H: (3, 3) stored-frame pixels -> current-frame pixels, or None when no registration was accepted.
        correlation: ECC correlation coefficient over the stored surface (NaN: not refined).
        overlap: intersection over union of the mapped stored mask and the current one.
        matches: feature matches RANSAC kept (0 when the outlines gave the start).
        start: "features", "outline" or "outline (no ECC)" (the outlines' similarity, unrefined).
        reason: why no registration was accepted (None when one was).
    """

    H: np.ndarray | None
    correlation: float
    overlap: float
    matches: int
    start: str
    reason: str | None = None

    @property
    def ok(self) -> bool:
        return self.H is not None


def write_plan(out_dir, executor) -> Path | None:
    """``plan/`` of a run folder from the executor's first partition (nothing when it never partitioned)."""
    from microinspect import __version__

    fp = executor.first_plan
    if not fp:
        return None
    d = Path(out_dir) / PLAN_DIR
    d.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(d / "nav.png"), cv2.cvtColor(np.asarray(fp["rgb"], np.uint8), cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(d / "mask.png"), np.asarray(fp["mask"], bool).astype(np.uint8) * 255)
    if fp.get("depth_m") is not None:
        cv2.imwrite(str(d / DEPTH_FILE), depth_to_png(fp["depth_m"]))
    doc = {"microinspect_version": __version__, "planned_from_earlier_run": bool(fp.get("planned")),
           "windows": [{"x0": int(w.x0), "y0": int(w.y0), "x1": int(w.x1), "y1": int(w.y1), "row": int(w.row),
                        "col": int(w.col), "occupancy": round(float(w.occupancy), 5)} for w in fp["windows"]]}
    (d / "plan.json").write_text(json.dumps(doc, indent=1))
    return d


def load_plan(run_dir) -> Plan:
    """The first partition stored in a run folder.

    Raises:
        InputError: no such folder, or one without ``plan/`` (written before microinspect stored it: its version
            is named), or damaged files.
    """
    root = Path(run_dir)
    if not root.is_dir():
        raise InputError(f"--plan-from {root}: no such run folder; pass the --out folder of an earlier "
                         "'microinspect run' or 'fly'")
    d = root / PLAN_DIR
    if not (d / "plan.json").is_file():
        from microinspect.io.run_folder import refuse_fly_session

        refuse_fly_session(root, needs=f"{PLAN_DIR}/plan.json", what="--plan-from ")  # its inspections are runs
        if not (root / "summary.json").is_file():
            raise InputError(f"--plan-from {root}: not a run folder (no summary.json, no plan/); pass the --out "
                             "folder of an earlier 'microinspect run' or an inspection_NNN/ of 'fly'")
        version = _summary_version(root)
        if version is not None and reads_version(version):
            # This version writes plan/ at the first partition: the run ended before it (a crash, a stop, no
            # surface found), so there is no plan to fly.
            raise InputError(f"--plan-from {root}: the run folder has no plan/ (its partition frame and windows): "
                             "that run ended before its first partition (see its events.jsonl); fly the plan of "
                             "a run that partitioned")
        who = f"microinspect {version}" if version else "a microinspect version that did not store it"
        raise InputError(f"--plan-from {root}: the run folder has no plan/ (its partition frame and windows; "
                         f"written by {who}); rerun that inspection with this version")
    try:
        doc = json.loads((d / "plan.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"--plan-from {d / 'plan.json'}: damaged ({e}); rerun that inspection") from None
    _check_version(root, doc)  # (an InputError is a ValueError: not inside the try below)
    try:
        windows = [Window(int(w["x0"]), int(w["y0"]), int(w["x1"]), int(w["y1"]), float(w["occupancy"]),
                          int(w["row"]), int(w["col"])) for w in doc["windows"]]
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"--plan-from {d / 'plan.json'}: damaged ({e}); rerun that inspection") from None
    bgr = cv2.imread(str(d / "nav.png"), cv2.IMREAD_COLOR)
    mask = cv2.imread(str(d / "mask.png"), cv2.IMREAD_GRAYSCALE)
    if bgr is None or mask is None or bgr.shape[:2] != mask.shape:
        raise InputError(f"--plan-from {d}: nav.png or mask.png missing or damaged; rerun that inspection")
    if not windows:
        raise InputError(f"--plan-from {d / 'plan.json'}: the stored plan has no windows; rerun that inspection")
    return Plan(root, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), mask > 127, windows)


def _check_version(root: Path, plan_doc) -> None:
    """Refuse a run folder whose summary or plan was written by a microinspect version this does not read (as
    ``report`` and ``compare`` refuse one); a version not recorded is let through (the files are checked as read)."""
    # No summary (or a damaged one): the plan's own version decides.
    for v in (_summary_version(root), plan_doc.get("microinspect_version") if isinstance(plan_doc, dict) else None):
        refuse_unread_version(v, f"--plan-from {root}", "--plan-from", "rerun that inspection")


def _summary_version(root: Path):
    """The ``microinspect_version`` a run folder's summary.json records; None where it has none or does not read."""
    try:
        summary = json.loads((root / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return summary.get("microinspect_version") if isinstance(summary, dict) else None


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2GRAY)


def _grown(mask: np.ndarray, px: int = 5) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8) * 255, np.ones((2 * px + 1, 2 * px + 1), np.uint8))


def _feature_start(g0, m0, g1, m1) -> tuple[np.ndarray | None, int]:
    sift = cv2.SIFT_create(nfeatures=3000, contrastThreshold=0.02)
    k0, d0 = sift.detectAndCompute(g0, _grown(m0))
    k1, d1 = sift.detectAndCompute(g1, _grown(m1))
    if d0 is None or d1 is None or len(k0) < MIN_MATCHES or len(k1) < MIN_MATCHES:
        return None, 0
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < 0.75 * n.distance]
    if len(good) < MIN_MATCHES:
        return None, len(good)
    src = np.float32([k0[m.queryIdx].pt for m in good])
    dst = np.float32([k1[m.trainIdx].pt for m in good])
    H, inl = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
    if H is None or int(inl.sum()) < MIN_MATCHES:
        return None, 0 if inl is None else int(inl.sum())
    return H, int(inl.sum())


def _outline_start(m0: np.ndarray, m1: np.ndarray) -> np.ndarray | None:
    """The similarity (no rotation) that puts the stored outline's centroid and area on the current one's."""
    a0, a1 = float(m0.sum()), float(m1.sum())
    if a0 < 20 or a1 < 20:
        return None
    y0, x0 = np.nonzero(m0)
    y1, x1 = np.nonzero(m1)
    s = math.sqrt(a1 / a0)
    c0, c1 = np.array([x0.mean(), y0.mean()]), np.array([x1.mean(), y1.mean()])
    t = c1 - s * c0
    return np.array([[s, 0.0, t[0]], [0.0, s, t[1]], [0.0, 0.0, 1.0]])


def _overlap(H: np.ndarray, m0: np.ndarray, m1: np.ndarray) -> float:
    w = cv2.warpPerspective(m0.astype(np.uint8), H, (m1.shape[1], m1.shape[0]), flags=cv2.INTER_NEAREST) > 0
    union = np.logical_or(w, m1).sum()
    return float(np.logical_and(w, m1).sum() / union) if union else 0.0


def _shape_start(m0: np.ndarray, m1: np.ndarray, H: np.ndarray) -> np.ndarray | None:
    """The outlines' similarity ``H`` refined on the two masks themselves (blurred ``SHAPE_BLUR_PX``): ECC
    affine, then homography; None where it does not converge. A start, never a registration: the masks of two
    different surfaces can be warped onto each other too, only the grey images tell them apart."""
    b0 = cv2.GaussianBlur(m0.astype(np.float32) * 255.0, (0, 0), SHAPE_BLUR_PX)
    b1 = cv2.GaussianBlur(m1.astype(np.float32) * 255.0, (0, 0), SHAPE_BLUR_PX)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-6)
    try:
        _, w = cv2.findTransformECC(b0, b1, (H / H[2, 2])[:2].astype(np.float32), cv2.MOTION_AFFINE, crit, None, 5)
        _, w = cv2.findTransformECC(b0, b1, np.vstack([w, [0.0, 0.0, 1.0]]).astype(np.float32),
                                    cv2.MOTION_HOMOGRAPHY, crit, None, 5)
    except cv2.error:
        return None
    return w.astype(float)


def register_frames(rgb0, mask0, rgb1, mask1) -> FrameRegistration:
    """Register the stored partition frame (rgb0, mask0) to the current one (module docstring); where that is
    not accepted, once more from the outlines' shape registration
    (:func:`_shape_start`), accepted on the same correlation and overlap."""
    reg = _register(rgb0, mask0, rgb1, mask1)
    m0, m1 = np.asarray(mask0, bool), np.asarray(mask1, bool)
    H0 = None if reg.ok or m0.shape != m1.shape else _outline_start(m0, m1)
    H0 = None if H0 is None else _shape_start(m0, m1, H0)
    if H0 is None:
        return reg
    again = _register(rgb0, mask0, rgb1, mask1, start=(H0, "outline shape"))
    if again.ok:
        return again
    return FrameRegistration(None, reg.correlation, reg.overlap, reg.matches, reg.start,
                             f"{reg.reason}; from the outlines' shape: {again.reason.rsplit(' from the ', 1)[0]}")


def _register(rgb0, mask0, rgb1, mask1, start=None) -> FrameRegistration:
    m0, m1 = np.asarray(mask0, bool), np.asarray(mask1, bool)
    if m0.shape != m1.shape:
        return FrameRegistration(None, math.nan, 0.0, 0, "none",
                                 f"the stored frame is {m0.shape[1]}x{m0.shape[0]} px, this one "
                                 f"{m1.shape[1]}x{m1.shape[0]} px (another camera?)")
    g0, g1 = _grey(rgb0), _grey(rgb1)
    if start is not None:
        (H, start), n = start, 0
    else:
        H, n = _feature_start(g0, m0, g1, m1)
        start = "features"
    if H is None:
        H, start = _outline_start(m0, m1), "outline"
        if H is None:
            return FrameRegistration(None, math.nan, 0.0, n, start,
                                     f"{n} feature matches (needs {MIN_MATCHES}) and no surface outline to start from")
    warp = (H / H[2, 2]).astype(np.float32)
    f0 = cv2.GaussianBlur(g0, (0, 0), 1.0).astype(np.float32)
    f1 = cv2.GaussianBlur(g1, (0, 0), 1.0).astype(np.float32)
    try:
        rho, warp = cv2.findTransformECC(f0, f1, warp, cv2.MOTION_HOMOGRAPHY,
                                         (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6),
                                         _grown(m1, 2), 5)  # the mask is the input image's
    except cv2.error:
        ov = _overlap(H, m0, m1)
        if start == "outline" and ov >= MIN_OUTLINE_OVERLAP:
            # A surface with too little texture at navigation resolution for ECC (a trap's yellow board) but
            # whose outline, wholly in view, lies on the current one: the outline's similarity is the registration.
            return FrameRegistration(H, math.nan, ov, n, "outline (no ECC)")
        return FrameRegistration(None, math.nan, ov, n, start,
                                 f"ECC refinement did not converge from the {start} start and the outlines "
                                 f"overlap {ov:.2f} (needs {MIN_OUTLINE_OVERLAP} without ECC)")
    H = warp.astype(float)
    ov = _overlap(H, m0, m1)
    if rho < MIN_CORRELATION or ov < MIN_OVERLAP:
        return FrameRegistration(None, float(rho), ov, n, start,
                                 f"correlation {rho:.2f} (needs {MIN_CORRELATION}), surface overlap {ov:.2f} "
                                 f"(needs {MIN_OVERLAP}) from the {start} start")
    return FrameRegistration(H, float(rho), ov, n, start)


def map_windows(plan: Plan, H: np.ndarray, mask: np.ndarray, size) -> list[Window]:
    """The stored windows in the current frame: each centred where ``H`` takes its old centre, of the current
    footprint ``size``, in the stored order; those whose centre leaves the image or the current surface
    (occupancy 0) are left out."""
    m = np.asarray(mask, bool)
    h_img, w_img = m.shape
    c0 = np.array([w.center_uv for w in plan.windows], float)
    c1 = cv2.perspectiveTransform(c0[None], H)[0]
    out = []
    for w, (u, v) in zip(plan.windows, c1):
        if not (np.isfinite(u) and np.isfinite(v) and -0.5 <= u < w_img - 0.5 and -0.5 <= v < h_img - 0.5):
            continue
        x0 = int(round(float(u) - (size.width - 1) / 2.0))
        y0 = int(round(float(v) - (size.height - 1) / 2.0))
        x1, y1 = x0 + size.width, y0 + size.height
        occ = float(m[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)].sum()) / (size.width * size.height)
        if occ <= 0.0:
            continue
        out.append(Window(x0, y0, x1, y1, occ, w.row, w.col))
    return out


def make_planner(plan: Plan):
    """The executor's planner (``SweepExecutor.planner``) for a stored plan."""

    def planner(frame, mask, size):
        reg = register_frames(plan.rgb, plan.mask, frame.rgb, mask)
        if not reg.ok:
            return None, "plan_from_failed", (f"no usable registration against the partition frame of "
                                              f"{plan.source}: {reg.reason}; partitioning afresh")
        windows = map_windows(plan, reg.H, mask, size)
        if not windows:
            return None, "plan_from_failed", (f"the {len(plan.windows)} windows of {plan.source} map off this "
                                              "view's surface; partitioning afresh")
        c = np.array([w.center_uv for w in plan.windows], float).mean(axis=0)
        # The local scale at the windows' centroid (a homography's scale changes across the image).
        q = cv2.perspectiveTransform(np.array([[c, c + [1.0, 0.0], c + [0.0, 1.0]]]), reg.H)[0]
        scale = math.sqrt(abs(np.linalg.det(np.column_stack([q[1] - q[0], q[2] - q[0]]))))
        shift = float(np.linalg.norm(q[0] - c))
        return windows, "plan_from", (
            f"{len(windows)}/{len(plan.windows)} windows of {plan.source} re-found by registration "
            f"(correlation {reg.correlation:.3f}, surface overlap {reg.overlap:.2f}, {reg.matches} feature matches, "
            f"{reg.start} start; scale {scale:.3f}, shift {shift:.1f} px)")

    return planner
