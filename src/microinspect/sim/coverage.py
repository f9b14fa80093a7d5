"""Ground-truth coverage and pointing error of a sweep (pure numpy; the environment supplies every array).

The target surface is sampled once, at sweep start, from the navigation camera's ground-truth depth and
segmentation (the paper's coverage point cloud): :func:`surface_points_W`. Two figures are then accumulated over
that fixed set of points and are always reported together:

* **Footprint coverage** (:class:`FootprintCoverage`, the paper's definition): a point is visited when it falls
  inside the inspection camera's field of view at its true pose at any moment (in front of the camera and inside
  the image). No occlusion test, no sharpness: it rises with wobble as the view smears across the surface.
* **Captured coverage** (:class:`CapturedCoverage`, stricter; the goals use it): a point counts only when a
  captured inspection frame was sharp and the point is inside that frame and not occluded: its depth in I matches
  the first-surface depth that the renderer reports at its pixel, within a tolerance.

Both are area shares when built with the area weights of :func:`surface_points_W` (``return_area=True``); with no
weights every point counts the same, which over-weights near parts of the surface (a pixel covers ``d^2`` more
area at depth ``d``).

:func:`true_pointing_error_rad` measures the angle between the inspection optical axis and the direction to a
window's target point, the world point hit by the navigation ray through the window centre at partition time
(:func:`nav_ray_hit_W`).

Frames: W is the simulator world; ``W_T_N`` and ``W_T_I`` are the true poses of the navigation and inspection
optical frames (OpenCV axes: x right, y down, z forward). Depth is along the optical axis, metres; a pixel with no
surface carries NaN, inf or a value <= 0 and is ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.transforms import RigidTransform

#: Default depth agreement for the occlusion test of captured coverage: well above the depth spread inside one
#: pixel of a reduced-resolution inspection depth image on a slanted surface (millimetres at 3 m) and above the
#: height of the micro-targets (< 1 cm), well below the gap to any occluder in the scenes (branches, clutter:
#: >= 10 cm in front of the surface).
DEFAULT_TOL_M = 0.03


def _check_transform(T, name: str) -> RigidTransform:
    if not isinstance(T, RigidTransform):
        raise InputError(f"{name}: expected a RigidTransform (geometry.transforms), got {type(T).__name__}")
    return T


def _check_intrinsics(K, name: str) -> Intrinsics:
    if not isinstance(K, Intrinsics):
        raise InputError(f"{name}: expected an Intrinsics (geometry.camera), got {type(K).__name__}")
    return K


def _check_depth(depth_m, K: Intrinsics, name: str) -> np.ndarray:
    d = np.asarray(depth_m, dtype=float)
    if d.shape != (K.height, K.width):
        raise InputError(
            f"{name}: expected shape ({K.height}, {K.width}) to match its intrinsics, got {d.shape}; pass the "
            "intrinsics of the image as rendered (Intrinsics.scaled for a reduced resolution)"
        )
    return d


def _valid_depth(d: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > 0)


#: Largest slant factor (area over the fronto-parallel area) a pixel's footprint counts with: 2, i.e. surfaces
#: seen at more than 60 deg incidence count as at 60 deg. A surface seen nearly edge-on gives unreliable areas:
#: uncapped, a one-pixel strip along the top of a car door, which the navigation camera sees edge-on from above and
#: the inspection camera below it cannot see at all, weighed 13% of the car.
MAX_SLANT_FACTOR = 2.0
#: Beyond this slant factor the central differences straddle a depth edge: the pixel counts as fronto-parallel.
_EDGE_SLANT_FACTOR = 5.0


def surface_points_W(depth_m, target_mask, K_nav: Intrinsics, W_T_N: RigidTransform, stride: int = 1, *,
                     return_area: bool = False, max_slant: float = MAX_SLANT_FACTOR):
    """The target surface as points in W, from the navigation view's ground-truth depth and segmentation.

    Args:
        depth_m: (H, W) depth along the navigation optical axis, metres; NaN/inf/<= 0 where there is no surface.
        target_mask: (H, W) bool, True on target-surface pixels (ground-truth segmentation).
        K_nav: the navigation camera's intrinsics; its size must be (W, H).
        W_T_N: (RigidTransform) the navigation optical frame's true pose at sweep start.
        stride: keep every ``stride``-th pixel in u and v (``stride**2`` fewer points).
        return_area: also return the surface area each point stands for.

    Returns:
        points_W (P, 3), metres, in row-major pixel order; with ``return_area`` also area_m2 (P,): the area of
        the pixel's footprint on the surface, ``|dP/du x dP/dv| * stride**2`` from central differences of the
        back-projected depth (exact for a plane, including its slant), falling back to the fronto-parallel
        ``d^2 / (fx fy) * stride**2`` where a neighbour is off the mask or the slant factor exceeds 5
        (a depth edge), and clipped at ``max_slant`` times that (grazing views, :data:`MAX_SLANT_FACTOR`). An empty mask gives zero points: a normal event, not an error.
    """
    K_nav = _check_intrinsics(K_nav, "K_nav")
    W_T_N = _check_transform(W_T_N, "W_T_N")
    d = _check_depth(depth_m, K_nav, "depth_m")
    mask = np.asarray(target_mask)
    if mask.shape != d.shape:
        raise InputError(f"target_mask: expected shape {d.shape} like depth_m, got {mask.shape}")
    if int(stride) != stride or stride < 1:
        raise InputError(f"stride: expected a positive integer, got {stride}")
    stride = int(stride)
    valid = mask.astype(bool) & _valid_depth(d)
    sel = np.zeros_like(valid)
    sel[::stride, ::stride] = valid[::stride, ::stride]
    v, u = np.nonzero(sel)
    dz = d[v, u]
    p_N = np.column_stack([(u - K_nav.cx) / K_nav.fx * dz, (v - K_nav.cy) / K_nav.fy * dz, dz])
    points_W = p_N @ W_T_N.R.T + W_T_N.t
    if not return_area:
        return points_W
    fronto = dz**2 / (K_nav.fx * K_nav.fy)
    area = fronto.copy()
    H, W = d.shape
    inner = (u > 0) & (u < W - 1) & (v > 0) & (v < H - 1)
    if inner.any():
        ui, vi = u[inner], v[inner]

        def back(uu, vv):
            dd = d[vv, uu]
            return np.column_stack([(uu - K_nav.cx) / K_nav.fx * dd, (vv - K_nav.cy) / K_nav.fy * dd, dd]), \
                valid[vv, uu]

        pr, okr = back(ui + 1, vi)
        pl, okl = back(ui - 1, vi)
        pd, okd = back(ui, vi + 1)
        pu, oku = back(ui, vi - 1)
        with np.errstate(invalid="ignore"):
            cross = np.cross((pr - pl) / 2, (pd - pu) / 2)
            a = np.linalg.norm(cross, axis=1)
        ok = okr & okl & okd & oku & np.isfinite(a) & (a <= _EDGE_SLANT_FACTOR * fronto[inner])
        area_inner = np.where(ok, np.minimum(a, max_slant * fronto[inner]), fronto[inner])
        area[inner] = np.maximum(area_inner, fronto[inner])  # a footprint is never smaller than fronto-parallel
    return points_W, area * stride**2


def _check_points(points_W, weights) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(points_W, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"points_W: expected shape (P, 3), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise InputError("points_W: contains NaN or inf; drop invalid points before building the accumulator")
    if weights is None:
        w = np.ones(len(P))
    else:
        w = np.asarray(weights, dtype=float).reshape(-1)
        if w.shape != (len(P),) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise InputError(f"weights: expected ({len(P)},) finite values >= 0, got shape {w.shape}")
    return np.ascontiguousarray(P), w


def _project(P: np.ndarray, W_T_X: RigidTransform, K: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (P, 3) in W to the camera X: (u, v, z), each (P,); z <= 0 behind the camera."""
    p_X = (P - W_T_X.t) @ W_T_X.R  # = R^T (p - t) row by row
    z = p_X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / z
        u = p_X[:, 0] * inv * K.fx + K.cx
        v = p_X[:, 1] * inv * K.fy + K.cy
    return u, v, z


def _in_image(u, v, z, K: Intrinsics) -> np.ndarray:
    # OpenCV pixel-centre convention: the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5].
    return (z > 0) & (u >= -0.5) & (u <= K.width - 0.5) & (v >= -0.5) & (v <= K.height - 0.5)


class _Accumulator:
    def __init__(self, points_W, weights=None):
        self.points_W, self.weights = _check_points(points_W, weights)
        self.visits = np.zeros(len(self.points_W), dtype=np.int32)
        self._total = float(self.weights.sum())

    @property
    def visited(self) -> np.ndarray:
        """(P,) bool: points counted at least once."""
        return self.visits > 0

    @property
    def fraction(self) -> float:
        """Weighted share of the surface counted at least once, in [0, 1] (0 for an empty surface)."""
        if self._total <= 0:
            return 0.0
        return float(self.weights[self.visits > 0].sum() / self._total)

    @property
    def n_points(self) -> int:
        return len(self.points_W)


class FootprintCoverage(_Accumulator):
    """The paper's coverage: the share of the surface that has been inside the inspection camera's field of view.

    Args:
        points_W: (P, 3) target-surface points in W (:func:`surface_points_W`).
        weights: (P,) area per point (``return_area=True``) for an area share; None counts points equally.

    >>> import numpy as np
    >>> from microinspect.geometry.camera import Intrinsics
    >>> from microinspect.geometry.transforms import RigidTransform
    >>> cov = FootprintCoverage([[0.0, 0.0, 3.0], [5.0, 0.0, 3.0]])
    >>> cov.add(RigidTransform(), Intrinsics.from_hfov(1280, 720, 12.0))
    1
    >>> cov.fraction
    0.5
    """

    def add(self, W_T_I: RigidTransform, K_ins: Intrinsics) -> int:
        """Mark the points inside the inspection view at the true pose ``W_T_I``; returns how many are inside.

        Vectorised over the points (about a millisecond for tens of thousands): call it every physics or render
        step.
        """
        W_T_I = _check_transform(W_T_I, "W_T_I")
        K_ins = _check_intrinsics(K_ins, "K_ins")
        u, v, z = _project(self.points_W, W_T_I, K_ins)
        inside = _in_image(u, v, z, K_ins)
        self.visits += inside
        return int(np.count_nonzero(inside))


@dataclass(frozen=True)
class CaptureRecord:
    """What one captured inspection frame contributed.

    Attributes:
        index: 0-based order of the capture.
        sharp: whether the frame was sharp (only sharp frames count).
        n_in_frame: points inside the frame (in front of the camera, inside the image).
        n_visible: of those, the points not occluded (depth agrees with the first surface); 0 when not sharp.
        n_new: of those, the points counted for the first time.
    """

    index: int
    sharp: bool
    n_in_frame: int
    n_visible: int
    n_new: int


class CapturedCoverage(_Accumulator):
    """The stricter coverage: the share of the surface seen unoccluded in sharp captured inspection frames.

    Args:
        points_W: (P, 3) target-surface points in W (:func:`surface_points_W`).
        weights: (P,) area per point for an area share; None counts points equally.
    """

    def __init__(self, points_W, weights=None):
        super().__init__(points_W, weights)
        self.captures: list[CaptureRecord] = []

    def add_capture(self, W_T_I: RigidTransform, K_ins: Intrinsics, depth_I, sharp: bool,
                    tol_m: float = DEFAULT_TOL_M, K_depth: Intrinsics | None = None) -> CaptureRecord:
        """Count the points that one captured inspection frame shows.

        Args:
            W_T_I: the inspection optical frame's true pose during the exposure.
            K_ins: the inspection camera's intrinsics (decides "inside the frame").
            depth_I: (h, w) first-surface depth along the inspection optical axis, metres, rendered at the same
                pose; NaN/inf/<= 0 where nothing was hit. It may be rendered at a reduced resolution: then pass
                its intrinsics as ``K_depth`` (e.g. ``K_ins.scaled(0.25)``); by default ``K_ins``.
            sharp: False (gimbal moving during the exposure) records the capture and counts nothing.
            tol_m: a point is visible when ``|z_I - depth_I[pixel]| <= tol_m`` at its (nearest) depth pixel.

        Returns:
            The :class:`CaptureRecord`, also appended to :attr:`captures`.
        """
        W_T_I = _check_transform(W_T_I, "W_T_I")
        K_ins = _check_intrinsics(K_ins, "K_ins")
        K_d = K_ins if K_depth is None else _check_intrinsics(K_depth, "K_depth")
        depth = _check_depth(depth_I, K_d, "depth_I")
        if not (np.isfinite(tol_m) and tol_m > 0):
            raise InputError(f"tol_m: expected a positive distance in metres, got {tol_m}")
        u, v, z = _project(self.points_W, W_T_I, K_ins)
        inside = _in_image(u, v, z, K_ins)
        n_in = int(np.count_nonzero(inside))
        if not sharp or n_in == 0:
            rec = CaptureRecord(len(self.captures), bool(sharp), n_in, 0, 0)
            self.captures.append(rec)
            return rec
        idx = np.nonzero(inside)[0]
        if K_d is K_ins:
            ud, vd = u[idx], v[idx]
        else:  # the same ray, the depth image's pixel grid
            ud = (u[idx] - K_ins.cx) / K_ins.fx * K_d.fx + K_d.cx
            vd = (v[idx] - K_ins.cy) / K_ins.fy * K_d.fy + K_d.cy
        col = np.clip(np.floor(ud + 0.5).astype(np.int64), 0, K_d.width - 1)
        row = np.clip(np.floor(vd + 0.5).astype(np.int64), 0, K_d.height - 1)
        first = depth[row, col]
        with np.errstate(invalid="ignore"):
            ok = _valid_depth(first) & (np.abs(z[idx] - first) <= tol_m)
        seen = idx[ok]
        n_new = int(np.count_nonzero(self.visits[seen] == 0))
        self.visits[seen] += 1
        rec = CaptureRecord(len(self.captures), True, n_in, int(seen.size), n_new)
        self.captures.append(rec)
        return rec


def nav_ray_hit_W(uv, depth_m, K_nav: Intrinsics, W_T_N: RigidTransform) -> np.ndarray:
    """The world point hit by the navigation ray through pixel(s) ``uv``, from the navigation depth image.

    The ray passes through the exact (sub-pixel) ``uv``; its depth is the depth image's value at the nearest
    pixel (no interpolation across depth edges). This is a window's target point when ``uv`` is the window centre
    and the depth image the one at partition time.

    Args:
        uv: (2,) or (N, 2) navigation pixels (u right, v down).
        depth_m: (H, W) navigation depth along the optical axis, metres.
        K_nav: navigation intrinsics (size (W, H)); W_T_N: the navigation optical frame's true pose.

    Returns:
        (3,) or (N, 3) points in W; NaN rows where the pixel is outside the image or has no valid depth (no
        surface there: a normal event).
    """
    K_nav = _check_intrinsics(K_nav, "K_nav")
    W_T_N = _check_transform(W_T_N, "W_T_N")
    d = _check_depth(depth_m, K_nav, "depth_m")
    px = np.asarray(uv, dtype=float)
    single = px.shape == (2,)
    if single:
        px = px[None, :]
    if px.ndim != 2 or px.shape[1] != 2:
        raise InputError(f"uv: expected shape (2,) or (N, 2), got {np.shape(uv)}")
    out = np.full((len(px), 3), np.nan)
    inside = np.isfinite(px).all(axis=1) & K_nav.contains(px)
    col = np.clip(np.floor(px[inside, 0] + 0.5).astype(np.int64), 0, K_nav.width - 1)
    row = np.clip(np.floor(px[inside, 1] + 0.5).astype(np.int64), 0, K_nav.height - 1)
    dz = d[row, col]
    ok = _valid_depth(dz)
    sel = np.nonzero(inside)[0][ok]
    rays = K_nav.rays(px[sel]) if sel.size else np.zeros((0, 3))
    out[sel] = (rays * dz[ok][:, None]) @ W_T_N.R.T + W_T_N.t
    return out[0] if single else out


def true_pointing_error_rad(W_T_I: RigidTransform, target_point_W) -> float:
    """Angle (radians) between the inspection optical axis (+z of I) and the direction from the camera centre
    to ``target_point_W`` (3,). NaN when the target point is NaN (no surface under the window centre)."""
    W_T_I = _check_transform(W_T_I, "W_T_I")
    p = np.asarray(target_point_W, dtype=float).reshape(-1)
    if p.shape != (3,):
        raise InputError(f"target_point_W: expected shape (3,), got {np.shape(target_point_W)}")
    if not np.all(np.isfinite(p)):
        return float("nan")
    to = p - W_T_I.t
    n = np.linalg.norm(to)
    if n == 0:
        raise InputError("target_point_W coincides with the inspection camera centre: no direction to point at")
    axis = W_T_I.R[:, 2]
    return float(np.arctan2(np.linalg.norm(np.cross(axis, to)), axis @ to))
