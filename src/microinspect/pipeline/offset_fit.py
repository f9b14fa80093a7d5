"""The batch zero-offset fit over a whole flight, :func:`fit_offsets` (``microinspect calibrate refine``): robust
least squares on the measurement model (:mod:`microinspect.pipeline.bias_model`), optionally with a small
mounting rotation of the inspection camera, with per-parameter standard deviations and an observability check.

What the centre of the footprint can and cannot tell (the observability check finds it numerically):

* one centre measurement (2 numbers) determines pan and tilt offsets;
* a mounting roll about the optical axis never moves the centre: not observable;
* a mounting rotation about the camera's y axis is *exactly* a tilt offset (the tilt joint is the innermost,
  ``G_R_Gt Ry(b) `` then ``C_R_Gt``; see :mod:`microinspect.geometry.kinematics`): never separable;
* a mounting rotation about the camera's z axis equals a pan offset at zero tilt; measurements over a wide range
  of tilt (+-30 deg) separate the two.

Math only: numpy and scipy, no OpenCV.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from microinspect.errors import CalibrationError, InputError
from microinspect.geometry.kinematics import KinematicModel
from microinspect.geometry.transforms import RigidTransform
from microinspect.interfaces.values import MAX_OFFSET_DEG, ZeroOffset
from microinspect.pipeline.bias_measurements import BiasMeasurement
from microinspect.pipeline.bias_model import _JAC_STEP_RAD, GATE_CHI2_2DOF, _correct, _depth_gradient, _Rig

#: Fewest measurements a batch fit accepts.
MIN_MEASUREMENTS = 3
#: Parameters of the batch fit, in order: the zero-offsets, then the mounting rotation vector (in C: x is the
#: optical axis, so "roll"; y "pitch"; z "yaw"), applied as ``C_R_Gt <- exp(w) C_R_Gt``.
PARAMETERS = ("pan", "tilt", "mount_roll", "mount_pitch", "mount_yaw")
#: Smallest ratio of singular values (smallest / largest) of the fit's Jacobian for a direction to count as
#: observable; columns are all radians, so the ratio is meaningful without scaling.
OBSERVABILITY_RATIO = 1e-3


@dataclass(frozen=True, eq=False)
class OffsetFit:
    """The result of :func:`fit_offsets`.

    Attributes:
        offset: the fitted pan/tilt zero-offset.
        mounting_rotvec_rad: (3,) the fitted mounting rotation in C (x = optical axis), applied as
            ``C_R_Gt <- exp(w) C_R_Gt``; zeros unless estimated.
        std_deg: per parameter (``PARAMETERS``) standard deviation, degrees; NaN for fixed or not estimated ones.
        estimated: names of the parameters estimated; ``fixed`` those held at their start (unobservable).
        residual_rms_px: RMS of the inliers' centre residuals, navigation pixels.
        n_measurements, n_inliers: how many were used, how many fit within the gate.
        inliers: (N,) bool, the inlier mask.
        notes: what was fixed and why, and anything else worth a line in a report.
        initial: the offset the fit started from.
        initial_rms_px: RMS residual at the start (all measurements).
    """

    offset: ZeroOffset
    mounting_rotvec_rad: np.ndarray
    std_deg: dict[str, float]
    estimated: tuple[str, ...]
    fixed: tuple[str, ...]
    residual_rms_px: float
    n_measurements: int
    n_inliers: int
    inliers: np.ndarray
    notes: tuple[str, ...]
    initial: ZeroOffset
    initial_rms_px: float
    estimate_mounting: bool = False

    @property
    def mounting_deg(self) -> dict[str, float]:
        """The mounting rotation vector as roll/pitch/yaw components, degrees."""
        w = np.degrees(self.mounting_rotvec_rad)
        return {"roll_deg": float(w[0]), "pitch_deg": float(w[1]), "yaw_deg": float(w[2])}

    def apply_to(self, model: KinematicModel) -> KinematicModel:
        """The model with the fitted mounting rotation folded into ``C_T_Gt`` (the offset stays separate: use the
        model with true orientations, :func:`~microinspect.gimbal.correction.corrected_rotation`)."""
        C_R = Rotation.from_rotvec(np.array(self.mounting_rotvec_rad)).as_matrix() @ model.C_T_Gt.R
        return KinematicModel(model.K_nav, model.K_ins, model.G_T_N, model.Gt_t_G,
                              RigidTransform(C_R, model.C_T_Gt.t))

    def to_dict(self) -> dict:
        return {"offset_deg": self.offset.to_dict(), "mounting_deg": self.mounting_deg,
                "std_deg": {k: (None if not math.isfinite(v) else v) for k, v in self.std_deg.items()},
                "estimated": list(self.estimated), "fixed": list(self.fixed),
                "residual_rms_px": self.residual_rms_px, "initial_rms_px": self.initial_rms_px,
                "n_measurements": self.n_measurements, "n_inliers": self.n_inliers, "notes": list(self.notes)}


_WHY_FIXED = {
    "mount_roll": "mounting roll (about the optical axis) is not observable from footprint centres: fixed at 0",
    "mount_pitch": "mounting pitch is not separable from the tilt offset (the tilt joint is innermost): it folds "
                   "into the tilt offset; fixed at 0",
    "mount_yaw": "mounting yaw is not separable from the pan offset with these measurements (it folds into it; "
                 "tilt must vary widely, e.g. +-45 deg, to tell them apart): fixed at 0",
    "pan": "the pan offset is not observable from these measurements: kept at its start",
    "tilt": "the tilt offset is not observable from these measurements: kept at its start",
}


def _within(r: np.ndarray, tol: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(N, 2) the part of residuals r (N, 2) inside each one's tolerance (along n (N, 2) where it is finite, else
    on each axis); zero where the tolerance is 0."""
    along = ~np.isnan(n[:, 0])
    out = np.clip(r, -tol[:, None], tol[:, None])
    if along.any():
        rn = np.einsum("ni,ni->n", r[along], n[along])
        out[along] = n[along] * np.clip(rn, -tol[along], tol[along])[:, None]
    return out


def fit_offsets(model: KinematicModel, measurements: Sequence[BiasMeasurement], *,
                initial: ZeroOffset | None = None, estimate_mounting: bool = False, loss: str = "huber",
                gate_chi2: float = GATE_CHI2_2DOF, sigma_floor_px: float = 0.15,
                max_mounting_std_deg: float = 0.1) -> OffsetFit:
    """Batch robust least-squares of the pan/tilt zero-offset (and optionally a mounting rotation) over a flight.

    Residuals are the measured minus predicted footprint centres whitened by each measurement's covariance (its
    sigma, at least ``sigma_floor_px``, plus the effect of ``depth_sigma_m``), under a robust ``loss`` (scipy's least_squares: "huber", "soft_l1", "cauchy", "linear",
    ...) with its scale at 1.5 sigma. Directions the measurements cannot determine (smallest / largest singular
    value of the Jacobian below 1e-3) are fixed at their start, mounting parameters first, and named in
    ``notes``; so is a mounting angle whose standard deviation after the fit exceeds ``max_mounting_std_deg``
    (then the fit is repeated without it). Standard deviations come from the inliers' Jacobian, scaled by their
    reduced chi-square. Inliers are the measurements whose squared normalised residual is within ``gate_chi2``.

    Raises:
        CalibrationError: fewer than 3 measurements.
    """
    if not isinstance(model, KinematicModel):
        raise InputError(f"fit_offsets: expected a KinematicModel, got {type(model).__name__}")
    ms = list(measurements)
    for k, m in enumerate(ms):
        if not isinstance(m, BiasMeasurement):
            raise InputError(f"measurement {k}: expected a BiasMeasurement, got {type(m).__name__}")
    n = len(ms)
    if n < MIN_MEASUREMENTS:
        raise CalibrationError(f"refining the zero offset needs at least {MIN_MEASUREMENTS} registered captures, "
                               f"got {n}: {MIN_MEASUREMENTS - n} more needed (fly more windows with texture)")
    initial = ZeroOffset() if initial is None else initial
    if not isinstance(initial, ZeroOffset):
        raise InputError(f"initial: expected a ZeroOffset, got {type(initial).__name__}")
    rig = _Rig(model)
    R_rep = np.array([m.G_R_Gt_reported for m in ms])
    depth = np.array([m.depth_I_m for m in ms])
    uv_meas = np.array([m.measured_center_uv for m in ms])
    sigma = np.maximum(np.array([m.sigma_px for m in ms]), float(sigma_floor_px))
    depth_sigma = np.array([m.depth_sigma_m for m in ms])
    tol = np.array([m.tolerance_px for m in ms])
    band_dir = np.array([np.full(2, np.nan) if m.direction_uv is None else m.direction_uv for m in ms])
    banded = tol > 0
    C_R0 = model.C_T_Gt.R
    names = PARAMETERS if estimate_mounting else PARAMETERS[:2]
    p0 = np.zeros(len(names))
    p0[:2] = initial.as_array

    def residual_px(p_full: np.ndarray, rows=slice(None)) -> np.ndarray:
        C_R = C_R0 if len(p_full) == 2 else Rotation.from_rotvec(p_full[2:5]).as_matrix() @ C_R0
        R = _correct(R_rep[rows], p_full[0], p_full[1])
        r = uv_meas[rows] - rig.predict(R, depth[rows], C_R)
        if banded.any():  # intervals (quantised borders): only what lies beyond the tolerance is a residual
            r = r - _within(r, tol[rows], band_dir[rows])
        return r

    # Whitening W_i (N, 2, 2) with W_i^T W_i = inverse of the measurement covariance: isotropic pixel noise plus
    # the range error along the direction it moves the prediction (fixed at the start; it hardly changes).
    cov = np.eye(2)[None] * (sigma ** 2)[:, None, None] + np.array([m.unmeasured_cov() for m in ms])
    if np.any(depth_sigma > 0):
        g = _depth_gradient(rig, _correct(R_rep, p0[0], p0[1]), depth)
        cov = cov + (depth_sigma ** 2)[:, None, None] * np.einsum("ni,nj->nij", g, g)
    W = np.transpose(np.linalg.cholesky(np.linalg.inv(cov)), (0, 2, 1))

    def white(r: np.ndarray, rows=slice(None)) -> np.ndarray:
        return np.einsum("nij,nj->ni", W[rows], r)

    def jacobian(p_full: np.ndarray, cols: list[int], rows=slice(None)) -> np.ndarray:
        J = []
        for c in cols:
            e = np.zeros(len(p_full))
            e[c] = _JAC_STEP_RAD
            d = (residual_px(p_full + e, rows) - residual_px(p_full - e, rows)) / (2 * _JAC_STEP_RAD)
            J.append(white(d, rows).ravel())
        return np.column_stack(J)

    r0 = residual_px(p0)
    if not np.all(np.isfinite(r0)):
        bad = np.nonzero(~np.all(np.isfinite(r0), axis=1))[0]
        raise CalibrationError(f"measurements {bad.tolist()} cannot be predicted (the window point is behind the "
                               "navigation camera): check their depth_I_m and reported_G_R_Gt")
    initial_rms = float(np.sqrt(np.mean(np.sum(r0 ** 2, axis=1))))

    # Observability at the start: fix the weakest direction until the rest is well conditioned.
    free = list(range(len(names)))
    notes: list[str] = []
    fixed: list[str] = []
    J0 = jacobian(p0, free)
    while free:
        s, Vt = np.linalg.svd(J0[:, free], full_matrices=False)[1:]
        ratio = s[-1] / s[0] if s[0] > 0 else 0.0
        if ratio >= OBSERVABILITY_RATIO:
            break
        v = np.abs(Vt[-1])
        mount = [(v[i], c) for i, c in enumerate(free) if c >= 2 and v[i] > 0.1]
        c = max(mount)[1] if mount else free[int(np.argmax(v))]
        free.remove(c)
        fixed.append(names[c])
        notes.append(_WHY_FIXED[names[c]] + f" (singular value ratio {ratio:.1e})")

    scale = 1.5  # robust loss scale, in sigmas

    def solve(free: list[int]):
        p = p0.copy()
        if free:
            def fun(q: np.ndarray) -> np.ndarray:
                pf = p0.copy()
                pf[free] = q
                return white(residual_px(pf)).ravel()

            res = least_squares(fun, p0[free], loss=loss, f_scale=scale, method="trf", x_scale=1e-2,
                                xtol=1e-12, ftol=1e-12, gtol=1e-12)
            p[free] = res.x
        r = residual_px(p)
        chi2 = np.sum(white(r) ** 2, axis=1)
        inliers = chi2 <= float(gate_chi2)
        std = {k: float("nan") for k in PARAMETERS}
        singular = False
        if free and inliers.any():
            J = jacobian(p, free, inliers)
            dof = 2 * int(inliers.sum()) - len(free)
            s2 = float(np.sum(chi2[inliers]) / dof) if dof > 0 else 1.0
            try:
                cov = np.linalg.inv(J.T @ J) * s2
                for i, c in enumerate(free):
                    std[names[c]] = math.degrees(math.sqrt(max(cov[i, i], 0.0)))
            except np.linalg.LinAlgError:
                singular = True
        return p, r, inliers, std, singular

    p, r, inliers, std, singular = solve(free)
    # A mounting angle the data barely determine trades off against the offsets (mounting yaw against pan moves
    # the centre differently only by cos(tilt)): writing it into a calibration would hurt at other tilts.
    weak = [c for c in free if c >= 2 and not std[names[c]] <= max_mounting_std_deg]
    if weak:
        for c in weak:
            free.remove(c)
            fixed.append(names[c])
            notes.append(f"{names[c]} is poorly determined (std {std[names[c]]:.2f} deg > {max_mounting_std_deg:g}): "
                         "fixed at 0; vary pan and especially tilt more widely (e.g. +-45 deg) to estimate it")
        p, r, inliers, std, singular = solve(free)
    if singular:
        notes.append("the inliers' Jacobian is singular: no standard deviations")
    n_in = int(inliers.sum())
    rms = float(np.sqrt(np.mean(np.sum(r[inliers] ** 2, axis=1)))) if n_in else float("nan")
    if n_in < n:
        notes.append(f"{n - n_in} of {n} measurements are outliers (beyond the chi-square gate {gate_chi2:g})")
    if max(abs(p[0]), abs(p[1])) > math.radians(MAX_OFFSET_DEG):
        raise CalibrationError(f"the fitted zero-offset (pan {math.degrees(p[0]):+.2f}, tilt {math.degrees(p[1]):+.2f} "
                               f"deg) exceeds {MAX_OFFSET_DEG:g} deg: the measurements do not belong to this "
                               "calibration (check --calibration)")
    w = np.zeros(3)
    if estimate_mounting:
        w = p[2:5].copy()
    w.setflags(write=False)
    inliers.setflags(write=False)
    return OffsetFit(
        offset=ZeroOffset(float(p[0]), float(p[1])), mounting_rotvec_rad=w, std_deg=std,
        estimated=tuple(names[c] for c in free), fixed=tuple(fixed), residual_rms_px=rms, n_measurements=n,
        n_inliers=n_in, inliers=inliers, notes=tuple(notes), initial=initial, initial_rms_px=initial_rms,
        estimate_mounting=bool(estimate_mounting),
    )


__all__ = [
    "PARAMETERS",
    "OffsetFit",
    "fit_offsets",
]
