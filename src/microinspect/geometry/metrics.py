"""The angular pointing error of the paper's real-world evaluation.

For an observed inspection-footprint centre ``c_o`` and the intended window centre ``c_r``, both in the navigation
image, the error is the angle between their back-projected rays ``d = K_nav^-1 [u, v, 1]``.
"""

from __future__ import annotations

import math

import numpy as np

from microinspect.geometry._validate import as_points
from microinspect.geometry.camera import Intrinsics


def angle_between(a, b) -> np.ndarray:
    """Angle (radians) between vectors a and b, (3,) or (N, 3); numerically stable near 0 (atan2 form)."""
    va, single = as_points(a, 3, "a")
    vb, _ = as_points(b, 3, "b")
    cross = np.linalg.norm(np.cross(va, vb), axis=1)
    dot = np.einsum("ni,ni->n", va, vb)
    ang = np.arctan2(cross, dot)
    return ang[0] if single else ang


def angular_error_rad(uv_observed, uv_reference, K_nav: Intrinsics) -> np.ndarray:
    """The paper's angular error between navigation pixels ``uv_observed`` and ``uv_reference`` (2,) or (N, 2).

    >>> cam = Intrinsics.from_hfov(640, 480, 120.0)
    >>> float(angular_error_rad([319.5, 239.5], [319.5, 239.5], cam))
    0.0
    """
    return angle_between(K_nav.rays(uv_observed), K_nav.rays(uv_reference))


def measurement_tolerance_px(reg) -> float:
    """The half-width (navigation pixels) within which a registration (a
    :class:`~microinspect.perception.registration.Registration`) cannot tell its centre from another: its
    quantisation (``tolerance_px``) or its halves' ``spread_px``, the larger. The batch fit (measurements.jsonl,
    ``calibrate refine``) and the mosaic take only the part of a residual beyond it (an error shared by every
    capture of the same features: it would otherwise be read as an offset); the online filter in flight takes
    a texture match as a point (:mod:`microinspect.pipeline.capture`)."""
    tol = float(getattr(reg, "tolerance_px", 0.0) or 0.0)
    spread = float(getattr(reg, "spread_px", float("nan")))
    return max(tol, spread) if math.isfinite(spread) else tol


def residual_beyond_tolerance(residual_px, direction_uv=None, tolerance_px: float = 0.0) -> np.ndarray:
    """The part (2,) of a registration's residual (measured minus predicted centre, navigation pixels) that lies
    beyond its quantisation: zero when the prediction is within ``tolerance_px`` of the measurement (along
    ``direction_uv`` when given, else on each axis), else the residual shortened by the tolerance. With no
    tolerance, the residual itself."""
    r = np.asarray(residual_px, dtype=float).reshape(2)
    tol = float(tolerance_px or 0.0)
    if not tol > 0:
        return r.copy()
    if direction_uv is None:
        return r - np.clip(r, -tol, tol)
    n = np.asarray(direction_uv, dtype=float).reshape(2)
    n = n / np.linalg.norm(n)
    rn = float(r @ n)
    return n * (rn - float(np.clip(rn, -tol, tol)))
