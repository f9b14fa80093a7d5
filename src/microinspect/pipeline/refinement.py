"""Online estimation of the gimbal's pointing bias from cross-camera registration, during the sweep.

* :class:`BiasEstimator`: an extended Kalman filter on the zero-offset ``x = (b_pan, b_tilt)`` (random-walk
  process noise), with gates on the registration quality and on the innovation's Mahalanobis distance, for the
  running sweep; each update is a :class:`BiasUpdate`.

The measurement model it linearises (where the model puts the inspection camera's principal point in the
navigation image) is :mod:`microinspect.pipeline.bias_model`; the measurements and their records
(``measurements.jsonl``) are :mod:`microinspect.pipeline.bias_measurements`; the batch fit over a whole flight
(``microinspect calibrate refine``) is :mod:`microinspect.pipeline.offset_fit`.

Math only: numpy and scipy, no OpenCV (registration is done elsewhere).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry.kinematics import KinematicModel
from microinspect.interfaces.values import ZeroOffset
from microinspect.pipeline.bias_measurements import BiasMeasurement, _num
from microinspect.pipeline.bias_model import (
    _JAC_STEP_RAD,
    GATE_CHI2_2DOF,
    _correct,
    _depth_gradient,
    _Rig,
)

#: A border measurement updates an offset only if it moves the measured component by at least this share of
#: what the most sensitive offset does (see ``BiasEstimator._updated_states``).
BORDER_MIN_SENSITIVITY = 0.3


@dataclass(frozen=True, eq=False)
class BiasUpdate:
    """What :meth:`BiasEstimator.update` did with one measurement.

    Attributes:
        stamp_s, task: the measurement's.
        accepted: whether it updated the estimate.
        reason: why not (e.g. "quality 0.62 < 0.8", "innovation gated: Mahalanobis 41.2 > 13.8"), None if accepted.
        innovation_px: (2,) measured minus predicted centre before the update, navigation pixels (NaN when no
            prediction was possible).
        mahalanobis: squared Mahalanobis distance of the innovation (chi-square, 2 dof); NaN when not computed.
        offset: the estimate after this measurement.
        sigma_deg: (2,) pan/tilt standard deviations after it.
    """

    stamp_s: float
    task: int
    accepted: bool
    reason: str | None
    innovation_px: np.ndarray
    mahalanobis: float
    offset: ZeroOffset
    sigma_deg: np.ndarray

    def to_dict(self) -> dict:
        return {"stamp_s": self.stamp_s, "task": self.task, "accepted": self.accepted, "reason": self.reason,
                "innovation_px": [float(v) for v in self.innovation_px], "mahalanobis": float(self.mahalanobis),
                "offset_deg": self.offset.to_dict(), "sigma_deg": [float(v) for v in self.sigma_deg]}


class BiasEstimator:
    """An extended Kalman filter on the gimbal's pan/tilt zero-offset, fed by registered captures.

    State ``x = (b_pan, b_tilt)`` radians; the bias is modelled as a slow drift: between two measurements
    ``dt`` seconds apart, each offset's variance grows by ``(process_sigma_deg_per_s * dt)^2`` (a drift of up to
    about that rate; thermal drift of a gimbal is far below the default). Each measurement is gated on
    its registration quality, then on the squared Mahalanobis distance of its innovation (``gate_chi2``; 13.8 is
    the 99.9 % point of chi-square with 2 dof). The update is an iterated EKF step (Gauss-Newton on the
    linearisation point), with a 2 x 2 Jacobian by central differences; the covariance update is Joseph's form.

    The prior (default 2 deg) admits the first measurements of a 1.3 deg bias (about 4 navigation pixels on
    the simulation rig, where 1 deg is about 3.2 px near the centre of the navigation image); once converged a
    wrong measurement of a few pixels is rejected and does not move the estimate.

    Args:
        model: the kinematic model (for true orientations).
        initial: the starting offset (e.g. from the calibration file).
        prior_sigma_deg: the starting standard deviation of each offset.
        process_sigma_deg_per_s: drift rate of the offset (see above); 0 for a constant offset.
        gate_chi2: innovation gate (squared Mahalanobis distance).
        min_quality: registrations of lower quality are rejected.
        sigma_floor_px: the measurement standard deviation is at least this (registration's own figure may be
            optimistic; it also covers small model errors).
    """

    def __init__(self, model: KinematicModel, *, initial: ZeroOffset | None = None, prior_sigma_deg: float = 2.0,
                 process_sigma_deg_per_s: float = 0.002, gate_chi2: float = GATE_CHI2_2DOF, min_quality: float = 0.8,
                 sigma_floor_px: float = 0.15):
        if not isinstance(model, KinematicModel):
            raise InputError(f"BiasEstimator: expected a KinematicModel, got {type(model).__name__}")
        initial = ZeroOffset() if initial is None else initial
        if not isinstance(initial, ZeroOffset):
            raise InputError(f"initial: expected a ZeroOffset, got {type(initial).__name__}")
        self.model = model
        self.prior_sigma_deg = _num(prior_sigma_deg, "prior_sigma_deg", positive=True)
        self.process_sigma_deg_per_s = _num(process_sigma_deg_per_s, "process_sigma_deg_per_s")
        if self.process_sigma_deg_per_s < 0:
            raise InputError(f"process_sigma_deg_per_s: expected >= 0, got {process_sigma_deg_per_s}")
        self.gate_chi2 = _num(gate_chi2, "gate_chi2", positive=True)
        self.min_quality = _num(min_quality, "min_quality")
        self.sigma_floor_px = _num(sigma_floor_px, "sigma_floor_px")
        self._rig = _Rig(model)
        self._x = initial.as_array
        self._P = np.eye(2) * math.radians(self.prior_sigma_deg) ** 2
        self._last_stamp: float | None = None
        self._history: list[BiasUpdate] = []
        self._n_accepted = 0
        self._n_rejected = 0

    # --- state ---------------------------------------------------------------------------------------------
    @property
    def offset(self) -> ZeroOffset:
        """The current estimate."""
        return ZeroOffset(float(self._x[0]), float(self._x[1]))

    @property
    def covariance_rad2(self) -> np.ndarray:
        """(2, 2) covariance of (pan, tilt), rad^2."""
        return self._P.copy()

    @property
    def sigma_deg(self) -> np.ndarray:
        """(2,) standard deviations of the pan and tilt offsets, degrees."""
        return np.degrees(np.sqrt(np.diag(self._P)))

    @property
    def n_accepted(self) -> int:
        return self._n_accepted

    @property
    def n_rejected(self) -> int:
        return self._n_rejected

    @property
    def history(self) -> list[BiasUpdate]:
        """Every update so far, in order (a copy)."""
        return list(self._history)

    def converged(self, max_sigma_deg: float = 0.05, min_measurements: int = 3) -> bool:
        """True once both offsets are known to ``max_sigma_deg`` from at least ``min_measurements`` accepted ones."""
        return self._n_accepted >= min_measurements and bool(np.all(self.sigma_deg <= max_sigma_deg))

    def predict_center_uv(self, m: BiasMeasurement, x=None) -> np.ndarray:
        """The centre (2,) the estimate (or ``x`` (2,) radians) predicts for a measurement, navigation pixels."""
        x = self._x if x is None else np.asarray(x, dtype=float)
        return self._h(m, x[None])[0]

    def _h(self, m: BiasMeasurement, X: np.ndarray) -> np.ndarray:
        """h for several states X (K, 2) at once: (K, 2) navigation pixels."""
        R = _correct(m.G_R_Gt_reported[None], X[:, 0], X[:, 1])
        return self._rig.predict(R, np.full(len(X), m.depth_I_m))

    def _measurement_cov(self, m: BiasMeasurement, x: np.ndarray) -> np.ndarray:
        """(2, 2) covariance of a measurement: pixel noise (at least the floor) plus the range error's effect."""
        sigma = max(m.sigma_px, self.sigma_floor_px)
        Rm = np.eye(2) * sigma * sigma + m.unmeasured_cov()
        if m.depth_sigma_m > 0:
            R = _correct(m.G_R_Gt_reported[None], x[0], x[1])
            g = _depth_gradient(self._rig, R, np.array([m.depth_I_m]))[0]
            Rm = Rm + m.depth_sigma_m ** 2 * np.outer(g, g)
        return Rm

    @staticmethod
    def _updated_states(m: BiasMeasurement, H: np.ndarray) -> np.ndarray:
        """Which of (pan, tilt) a measurement may update: both for a full centre; for one measured across a
        straight border, those it moves by at least ``BORDER_MIN_SENSITIVITY`` of the most (a horizontal edge
        measures tilt, a vertical one pan). The other is held: the border's sub-pixel errors (its edge is
        quantised to a navigation pixel) would otherwise leak into an offset the edge hardly sees, by the weak
        geometric coupling between them (a 0.3 px tilt residual once moved pan by 0.8 deg)."""
        if m.direction_uv is None:
            return np.ones(2)
        sens = np.abs(m.direction_uv @ H)
        return (sens >= BORDER_MIN_SENSITIVITY * sens.max()).astype(float)

    def _h_and_jacobian(self, m: BiasMeasurement, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        e = _JAC_STEP_RAD
        X = np.array([x, x + (e, 0), x - (e, 0), x + (0, e), x - (0, e)])
        uv = self._h(m, X)
        H = np.column_stack([(uv[1] - uv[2]) / (2 * e), (uv[3] - uv[4]) / (2 * e)])
        return uv[0], H

    def summary(self) -> dict:
        """The estimate and its bookkeeping, for the run summary."""
        reasons: dict[str, int] = {}
        for u in self._history:
            if not u.accepted:
                key = u.reason.split(":")[0].split(" ")[0] if u.reason else "?"
                reasons[key] = reasons.get(key, 0) + 1
        return {"offset_deg": self.offset.to_dict(), "sigma_deg": [float(v) for v in self.sigma_deg],
                "n_accepted": self._n_accepted, "n_rejected": self._n_rejected, "converged": self.converged(),
                "rejected_by": reasons}

    # --- the filter ----------------------------------------------------------------------------------------
    def _reject(self, m: BiasMeasurement, reason: str, innovation=None, mahalanobis=float("nan")) -> BiasUpdate:
        self._n_rejected += 1
        u = BiasUpdate(m.stamp_s, m.task, False, reason,
                       np.full(2, np.nan) if innovation is None else np.asarray(innovation, float),
                       float(mahalanobis), self.offset, self.sigma_deg)
        self._history.append(u)
        return u

    def update(self, m: BiasMeasurement) -> BiasUpdate:
        """Predict to the measurement's time, gate it, and (if it passes) update the estimate with it."""
        if not isinstance(m, BiasMeasurement):
            raise InputError(f"update: expected a BiasMeasurement, got {type(m).__name__}")
        # Predict: random walk since the last measurement (time going backwards, e.g. a replay restart, adds none).
        if self._last_stamp is not None:
            dt = max(m.stamp_s - self._last_stamp, 0.0)
            q = math.radians(self.process_sigma_deg_per_s) * dt
            self._P = self._P + np.eye(2) * q * q
        self._last_stamp = m.stamp_s
        if not math.isfinite(m.quality):
            return self._reject(m, f"quality unknown < {self.min_quality:g}")
        if m.quality < self.min_quality:
            return self._reject(m, f"quality {m.quality:.2f} < {self.min_quality:g}")
        x0, P = self._x, self._P
        uv0, H = self._h_and_jacobian(m, x0)
        if not (np.all(np.isfinite(uv0)) and np.all(np.isfinite(H))):
            return self._reject(m, "no prediction: the window point is behind the navigation camera")
        Rm = self._measurement_cov(m, x0)
        y0 = m.measured_center_uv - uv0
        if m.tolerance_px > 0:
            # An interval (a border quantised to the navigation pixel, or a texture match whose halves disagree:
            # the same error for every capture of those features): a prediction inside it is all it can say, and
            # only what lies beyond it is an innovation.
            y0 = m.residual_beyond_tolerance(uv0)
            if not np.any(y0):
                r = float(np.linalg.norm(m.measured_center_uv - uv0))
                return self._reject(m, f"within the measurement's quantisation or spread (residual {r:.2f} px <= "
                                       f"{m.tolerance_px:.2f} px)", y0, 0.0)
            m = replace(m, measured_center_uv=uv0 + y0)
        S = H @ P @ H.T + Rm
        d2 = float(y0 @ np.linalg.solve(S, y0))
        if not d2 <= self.gate_chi2:
            return self._reject(m, f"innovation gated: Mahalanobis {d2:.1f} > {self.gate_chi2:g}", y0, d2)
        # Iterated EKF: relinearise at the updated state; converges in two or three steps for a degree or so.
        x = x0.copy()
        keep = self._updated_states(m, H)
        for _ in range(4):
            uv, Hi = (uv0, H) if x is x0 else self._h_and_jacobian(m, x)
            S = Hi @ P @ Hi.T + Rm
            K = (P @ Hi.T @ np.linalg.inv(S)) * keep[:, None]
            x_new = x0 + K @ (m.measured_center_uv - uv - Hi @ (x0 - x))
            done = np.max(np.abs(x_new - x)) < 1e-9
            x, H = x_new, Hi
            if done:
                break
        _, H = self._h_and_jacobian(m, x)
        S = H @ P @ H.T + Rm
        K = (P @ H.T @ np.linalg.inv(S)) * keep[:, None]
        A = np.eye(2) - K @ H  # Joseph form: a valid covariance for any gain, the restricted one included
        self._P = A @ P @ A.T + K @ Rm @ K.T
        self._x = x
        self._n_accepted += 1
        u = BiasUpdate(m.stamp_s, m.task, True, None, y0, d2, self.offset, self.sigma_deg)
        self._history.append(u)
        return u


__all__ = [
    "BiasEstimator",
    "BiasUpdate",
]
