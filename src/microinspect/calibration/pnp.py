"""Target pose from one image: ``cam_T_M`` by OpenCV's PnP, and the reprojection error of a pose.

Observations are undistorted pixels (:class:`~microinspect.calibration.samples.MarkerObservation`), so PnP is
given zero distortion. A single square marker uses ``SOLVEPNP_IPPE_SQUARE`` (its object points in
:class:`~microinspect.calibration.targets.MarkerTarget` are in exactly the order that solver expects); a ChArUco
board uses ``SOLVEPNP_IPPE`` (planar, four or more corners that are not collinear) with ``SOLVEPNP_ITERATIVE`` as a
fall-back. Either is polished with ``solvePnPRefineLM``.

A pose is "not available" (None), not an error, when the observation cannot determine one: too few corners,
corners on one line, a solution behind the camera. Callers count such samples as rejected with a reason.
"""

from __future__ import annotations

import cv2
import numpy as np

from microinspect.calibration.samples import MarkerObservation
from microinspect.calibration.targets import CharucoTarget, MarkerTarget
from microinspect.errors import InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.transforms import RigidTransform

_ZERO_DIST = np.zeros(5)
_REFINE_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-12)


def _check(obs, K, target) -> None:
    if not isinstance(obs, MarkerObservation):
        raise InputError(f"obs: expected a MarkerObservation, got {type(obs).__name__}")
    if not isinstance(K, Intrinsics):
        raise InputError(f"K: expected Intrinsics, got {type(K).__name__}")
    if not isinstance(target, (MarkerTarget, CharucoTarget)):
        raise InputError(f"target: expected MarkerTarget or CharucoTarget, got {type(target).__name__}")


def is_degenerate(object_points: np.ndarray, rel_tol: float = 1e-3) -> bool:
    """True when the planar object points (M, 3) lie (nearly) on one line, so PnP has no unique answer."""
    p = np.asarray(object_points, dtype=float)
    if len(p) < 3:
        return True
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    return bool(s[0] == 0 or s[1] / s[0] < rel_tol)


def _to_transform(rvec, tvec) -> RigidTransform:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return RigidTransform(R, np.asarray(tvec, dtype=np.float64).reshape(3))


def estimate_pose(obs: MarkerObservation, K: Intrinsics, target: MarkerTarget | CharucoTarget) -> RigidTransform | None:
    """The target pose ``cam_T_M`` (target frame M to the camera's optical frame) from one observation.

    Args:
        obs: corners in undistorted pixels, (M, 2), with their object points (M, 3) in M and ids (M,).
        K: the camera's intrinsics (its distortion coefficients are ignored: the pixels are undistorted).
        target: the target the corners belong to; decides the PnP flavour.

    Returns:
        ``cam_T_M``, or None when the observation cannot give a pose (fewer than 4 corners, a single marker
        without all four corners, collinear board corners, a solution behind the camera, a solver failure).
    """
    _check(obs, K, target)
    if len(obs) < 4:
        return None
    uv = np.ascontiguousarray(obs.image_points, dtype=np.float64)
    if not np.all(np.isfinite(uv)):
        return None
    Kmat = K.K
    if target.is_square_marker:
        # IPPE_SQUARE wants the four corners in the canonical order (ids 0..3) with the canonical square.
        order = np.argsort(obs.corner_ids)
        if len(obs) != 4 or not np.array_equal(obs.corner_ids[order], np.arange(4)):
            return None
        uv = np.ascontiguousarray(uv[order])
        X = np.ascontiguousarray(target.corner_points(), dtype=np.float64)
        flags = [cv2.SOLVEPNP_IPPE_SQUARE]
    else:
        X = np.ascontiguousarray(obs.object_points, dtype=np.float64)
        if is_degenerate(X):
            return None
        flags = [cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_ITERATIVE]
    for flag in flags:
        try:
            ok, rvec, tvec = cv2.solvePnP(X, uv, Kmat, _ZERO_DIST, flags=flag)
        except cv2.error:
            continue
        if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            continue
        rvec, tvec = cv2.solvePnPRefineLM(X, uv, Kmat, _ZERO_DIST, rvec, tvec, criteria=_REFINE_CRITERIA)
        cam_T_M = _to_transform(rvec, tvec)
        if np.all((cam_T_M @ X)[:, 2] > 0):
            return cam_T_M
    return None


def project_target(K: Intrinsics, cam_T_M: RigidTransform, object_points) -> np.ndarray:
    """Pixels (M, 2) of target points (M, 3) in M seen with pose ``cam_T_M``; NaN for points behind the camera."""
    return K.project(cam_T_M @ np.asarray(object_points, dtype=float).reshape(-1, 3))


def reprojection_rms(obs: MarkerObservation, K: Intrinsics, cam_T_M: RigidTransform) -> float:
    """RMS distance (pixels) between the observed corners and their projection with ``cam_T_M``.

    Returns inf when a corner projects behind the camera and NaN for an empty observation.
    """
    if not isinstance(cam_T_M, RigidTransform):
        raise InputError(f"cam_T_M: expected a RigidTransform, got {type(cam_T_M).__name__}")
    if len(obs) == 0:
        return float("nan")
    uv = project_target(K, cam_T_M, obs.object_points)
    if not np.all(np.isfinite(uv)):
        return float("inf")
    return float(np.sqrt(np.mean(np.sum((uv - obs.image_points) ** 2, axis=1))))
