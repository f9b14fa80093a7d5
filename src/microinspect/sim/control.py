"""Cascaded multicopter controller in the spirit of PX4's position hold.

position P -> velocity PID -> acceleration -> thrust vector + yaw -> desired attitude -> attitude P (quaternion
error, PX4's reduced-yaw-priority law) -> body-rate PID -> torques -> :func:`~microinspect.sim.vehicle.allocate`
-> rotor thrusts.

Frames (see :mod:`microinspect.sim.vehicle`): world W is z-up with gravity along -z_W; the body B is FLU.
``quat_wxyz`` is the unit quaternion (w, x, y, z) of ``W_R_B`` as MuJoCo stores it in ``qpos``; ``omega_B`` is the
body angular velocity in B (MuJoCo's free-joint ``qvel[3:6]``); ``vel_W`` is in W (``qvel[0:3]``).
Yaw (``setpoint_yaw_rad``) is the heading of the body x axis measured counter-clockwise about +z_W from +x_W
(ENU-style, *not* PX4's clockwise-from-North heading; the MAVLink endpoint converts).

Every gain is a plain physical gain (SI units), with the PX4 parameter that inspired it in its comment. The rate
loop works in angular acceleration and multiplies by the inertia, so the gains do not depend on the airframe.

The update is the simulator's hot path (once per physics step), so its inside uses plain Python floats rather
than numpy on 3-vectors (a ``np.cross`` alone costs more than the whole update).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from microinspect.errors import InputError
from microinspect.sim.vehicle import AllocationResult, QuadParams, _allocate_floats


@dataclass(frozen=True)
class ControlGains:
    """Gains and limits of :class:`PositionController` (SI units, PX4-like defaults).

    Attributes:
        pos_xy_p: horizontal position gain, (m/s)/m (MPC_XY_P 0.95).
        pos_z_p: vertical position gain, (m/s)/m (MPC_Z_P 1.0).
        ref_acc_xy_mps2, ref_acc_z_mps2: acceleration limit of the setpoint smoother (MPC_ACC_HOR 3, MPC_ACC_UP_MAX).
        ref_p: how fast the smoothed setpoint closes the last stretch, (m/s)/m (a time constant of 1/ref_p).
        ref_filter_radps: natural frequency of the critically damped filter that bounds the reference's jerk.
        ff_lag_s: lead (s) given to the acceleration feedforward to make up for the attitude loop's lag (keeps
            the vehicle's speed at, not above, the limit while the reference accelerates).
        vel_xy_p, vel_xy_i, vel_xy_d: horizontal velocity PID, acceleration per velocity error: 1/s, 1/s^2, -
            (MPC_XY_VEL_P_ACC 1.8, MPC_XY_VEL_I_ACC 0.4, MPC_XY_VEL_D_ACC 0.2).
        vel_z_p, vel_z_i, vel_z_d: vertical velocity PID (MPC_Z_VEL_P_ACC 4.0, MPC_Z_VEL_I_ACC 2.0, D 0).
        vel_int_limit_mps2: bound on each velocity integrator (acceleration units).
        vel_d_cutoff_hz: low-pass on the velocity derivative used by the D term (derivative on measurement).
        att_rp_p: roll/pitch attitude gain, (rad/s)/rad (MC_ROLL_P, MC_PITCH_P 6.5).
        att_yaw_p: yaw attitude gain (MC_YAW_P 2.8); as in PX4 it sets how much of the yaw error is corrected
            alongside the tilt (weight att_yaw_p / att_rp_p), so tilt always has priority.
        rate_rp_p, rate_rp_i, rate_rp_d: roll/pitch rate PID in angular acceleration per rate error: 1/s, 1/s^2, -
            (PX4's MC_ROLLRATE_P 0.15 of normalised torque is some 20-40 1/s on an X500, depending on how
            its mixer normalises).
        rate_yaw_p, rate_yaw_i: yaw rate PI (the yaw authority of drag torques is small).
        rate_int_limit_radps2: bound on each rate integrator (angular acceleration units).
        rate_d_cutoff_hz: low-pass on the angular acceleration used by the rate D term.
        max_rate_rp_radps: roll/pitch rate limit (MC_ROLLRATE_MAX 220 deg/s).
        max_rate_yaw_radps: yaw rate limit (60 deg/s: gentle, like PX4's auto-mode yaw rate MPC_YAWRAUTO_MAX).
        min_collective_frac, max_collective_frac: collective thrust bounds as fractions of the total maximum
            (MPC_THR_MIN 0.12; the top is kept below 1 so that attitude torques always have headroom).
    """

    pos_xy_p: float = 0.95
    pos_z_p: float = 1.0
    ref_acc_xy_mps2: float = 3.0
    ref_acc_z_mps2: float = 3.0
    ref_p: float = 2.0
    ref_filter_radps: float = 4.0
    ff_lag_s: float = 0.12
    vel_xy_p: float = 1.8
    vel_xy_i: float = 0.4
    vel_xy_d: float = 0.2
    vel_z_p: float = 4.0
    vel_z_i: float = 2.0
    vel_z_d: float = 0.0
    vel_int_limit_mps2: float = 3.0
    vel_d_cutoff_hz: float = 5.0
    att_rp_p: float = 6.5
    att_yaw_p: float = 2.8
    rate_rp_p: float = 25.0
    rate_rp_i: float = 10.0
    rate_rp_d: float = 0.25
    rate_yaw_p: float = 10.0
    rate_yaw_i: float = 5.0
    rate_int_limit_radps2: float = 30.0
    rate_d_cutoff_hz: float = 30.0
    max_rate_rp_radps: float = math.radians(220.0)
    max_rate_yaw_radps: float = math.radians(60.0)
    min_collective_frac: float = 0.12
    max_collective_frac: float = 0.9

    def __post_init__(self):
        for name, value in self.__dict__.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise InputError(f"ControlGains.{name} must be a finite number >= 0, got {value!r}")
        if self.att_rp_p <= 0 or self.max_rate_rp_radps <= 0 or self.max_rate_yaw_radps <= 0:
            raise InputError("ControlGains.att_rp_p and the rate limits must be > 0")
        if not (0.0 <= self.min_collective_frac < self.max_collective_frac <= 1.0):
            raise InputError(
                "ControlGains needs 0 <= min_collective_frac < max_collective_frac <= 1, got "
                f"{self.min_collective_frac!r} and {self.max_collective_frac!r}"
            )


def _vec3(name: str, value) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"VehicleState.{name} must be a finite array of shape (3,), got {value!r}")
    return a


@dataclass(frozen=True, eq=False)
class VehicleState:
    """What the controller sees: estimated position and velocity, (nearly) true attitude and body rates.

    Attributes:
        pos_W: (3,) position of the centre of mass in W (m).
        vel_W: (3,) velocity in W (m/s).
        quat_wxyz: (4,) unit quaternion (w, x, y, z) of ``W_R_B`` (B = FLU body); normalised on construction.
        omega_B: (3,) body angular velocity in B (rad/s).
    """

    pos_W: np.ndarray
    vel_W: np.ndarray
    quat_wxyz: np.ndarray
    omega_B: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "pos_W", _vec3("pos_W", self.pos_W))
        object.__setattr__(self, "vel_W", _vec3("vel_W", self.vel_W))
        object.__setattr__(self, "omega_B", _vec3("omega_B", self.omega_B))
        q = np.asarray(self.quat_wxyz, dtype=float)
        n = float(np.sqrt(q @ q)) if q.shape == (4,) else 0.0
        if q.shape != (4,) or not math.isfinite(n) or n < 1e-6:
            raise InputError(f"VehicleState.quat_wxyz must be a non-zero quaternion (w, x, y, z) of shape (4,), got {self.quat_wxyz!r}")
        object.__setattr__(self, "quat_wxyz", q / n)

    @classmethod
    def _trusted(cls, pos_W: np.ndarray, vel_W: np.ndarray, quat_wxyz: np.ndarray, omega_B: np.ndarray) -> VehicleState:
        """Build without validation (hot path; callers pass float arrays of the right shapes). Normalises q."""
        self = object.__new__(cls)
        n = math.sqrt(float(quat_wxyz @ quat_wxyz))
        if not (n > 1e-6 and math.isfinite(n)):
            raise InputError(f"VehicleState.quat_wxyz must be a non-zero finite quaternion, got {quat_wxyz!r}")
        object.__setattr__(self, "pos_W", pos_W)
        object.__setattr__(self, "vel_W", vel_W)
        object.__setattr__(self, "quat_wxyz", quat_wxyz / n)
        object.__setattr__(self, "omega_B", omega_B)
        return self

    @property
    def W_R_B(self) -> np.ndarray:
        """Rotation matrix (3, 3) taking body (FLU) vectors to W."""
        return np.array(_quat_to_matrix(*self.quat_wxyz.tolist()))

    @staticmethod
    def hover_at(pos_W, yaw_rad: float = 0.0) -> VehicleState:
        """A state at rest at ``pos_W`` (3,), level, heading ``yaw_rad`` (counter-clockwise about +z_W)."""
        return VehicleState(pos_W, np.zeros(3), yaw_quat_wxyz(yaw_rad), np.zeros(3))


def yaw_quat_wxyz(yaw_rad: float) -> np.ndarray:
    """Quaternion (4,) (w, x, y, z) of a level attitude with heading ``yaw_rad`` about +z_W."""
    return np.array([math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0)])


def tilt_angle_rad(quat_wxyz) -> float:
    """Angle (rad) between the body z axis and +z_W for the quaternion (4,) (w, x, y, z) of ``W_R_B``."""
    w, x, y, z = (float(v) for v in np.asarray(quat_wxyz, dtype=float) / np.linalg.norm(quat_wxyz))
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))


def yaw_angle_rad(quat_wxyz) -> float:
    """Heading (rad, counter-clockwise about +z_W) of the body x axis projected on the horizontal plane."""
    w, x, y, z = (float(v) for v in np.asarray(quat_wxyz, dtype=float) / np.linalg.norm(quat_wxyz))
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# --- float quaternion helpers (hot path) -------------------------------------------------------------------------


def _quat_to_matrix(w, x, y, z):
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def _quat_from_matrix(R):
    # Shepperd's method: pick the largest pivot for numerical stability.
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


def _lowpass_alpha(cutoff_hz: float, dt: float) -> float:
    if cutoff_hz <= 0.0:
        return 1.0
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


@dataclass(frozen=True)
class ControlDebug:
    """Intermediate setpoints of the last :meth:`PositionController.update` (for plots and tests).

    Attributes:
        vel_sp_W: (3,) velocity setpoint in W (m/s), after the velocity limits.
        acc_sp_W: (3,) acceleration setpoint in W (m/s^2), after the tilt and thrust limits.
        thrust_W: (3,) desired thrust vector in W (N).
        quat_sp_wxyz: (4,) desired attitude ``W_R_B`` (w, x, y, z).
        rate_sp_B: (3,) body-rate setpoint in B (rad/s).
        wrench_B: (4,) requested ``[T, tau_x, tau_y, tau_z]`` (N, N m).
        allocation: what the mixer produced.
        ref_pos_W, ref_vel_W: (3,) the smoothed position setpoint and its velocity in W (equal to the setpoint
            and zero without smoothing).
    """

    vel_sp_W: np.ndarray
    acc_sp_W: np.ndarray
    thrust_W: np.ndarray
    quat_sp_wxyz: np.ndarray
    rate_sp_B: np.ndarray
    wrench_B: np.ndarray
    allocation: AllocationResult
    ref_pos_W: np.ndarray
    ref_vel_W: np.ndarray


class PositionController:
    """PX4-style cascaded position-hold controller producing rotor thrusts (see the module docstring for frames).

    Args:
        params: the vehicle.
        gains: controller gains and limits.
        tilt_limit_deg: largest tilt of the thrust vector from +z_W (PX4 MPC_TILTMAX_AIR, 30 deg here).
        vel_limit_mps: horizontal speed limit (norm of the x-y velocity setpoint; PX4 MPC_XY_VEL_MAX).
        vel_limit_z_mps: vertical speed limit, up and down (PX4 MPC_Z_VEL_MAX_UP / _DN).
        smooth_setpoint: move an internal reference towards each new position setpoint at no more than the
            speed and acceleration limits and feed its velocity and acceleration forward (PX4 does the same with
            its trajectory generator). Without it a step charges the velocity integrator, and the loop
            position P + velocity PI has a slow (about 5 s) pole that turns that charge into a long overshoot.

    The controller reads estimates only; a constant setpoint makes the reference sit on it, so hovering under GPS
    noise is plain feedback on the estimate (the drone chases the estimate error, as PX4 does).

    >>> ctrl = PositionController(QuadParams())
    >>> thrusts = ctrl.update(VehicleState.hover_at([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 2.0]), 0.0, 0.004)
    >>> bool(np.allclose(thrusts, QuadParams().hover_thrust_per_rotor_N))
    True
    """

    def __init__(
        self,
        params: QuadParams,
        gains: ControlGains = ControlGains(),
        tilt_limit_deg: float = 30.0,
        vel_limit_mps: float = 1.0,
        *,
        vel_limit_z_mps: float = 1.0,
        smooth_setpoint: bool = True,
    ):
        if not isinstance(params, QuadParams):
            raise InputError(f"PositionController needs a QuadParams, got {type(params).__name__}")
        if not isinstance(gains, ControlGains):
            raise InputError(f"PositionController needs ControlGains, got {type(gains).__name__}")
        if not (0.0 < tilt_limit_deg < 90.0):
            raise InputError(f"tilt_limit_deg must lie in (0, 90) degrees, got {tilt_limit_deg!r}")
        if not (vel_limit_mps > 0 and vel_limit_z_mps > 0):
            raise InputError(
                f"vel_limit_mps and vel_limit_z_mps must be > 0, got {vel_limit_mps!r} and {vel_limit_z_mps!r}"
            )
        self.params = params
        self.gains = gains
        self.tilt_limit_rad = math.radians(tilt_limit_deg)
        self.vel_limit_mps = float(vel_limit_mps)
        self.vel_limit_z_mps = float(vel_limit_z_mps)
        self.smooth_setpoint = bool(smooth_setpoint)
        self._yaw_w = min(max(gains.att_yaw_p / gains.att_rp_p, 0.0), 1.0)
        self._consts = None
        self._last = None
        self.reset()

    def reset(self) -> None:
        """Forget the integrators, derivative filters and the last saturation state."""
        self._vel_int = [0.0, 0.0, 0.0]
        self._rate_int = [0.0, 0.0, 0.0]
        self._vel_prev: list[float] | None = None
        self._vel_dot = [0.0, 0.0, 0.0]
        self._omega_prev: list[float] | None = None
        self._omega_dot = [0.0, 0.0, 0.0]
        self._rp_saturated = False
        self._yaw_saturated = False
        self._ref_p: list[float] | None = None
        self._ref_v = [0.0, 0.0, 0.0]
        self._last = None

    @property
    def last(self) -> ControlDebug | None:
        """Intermediate setpoints of the last update (None before the first)."""
        if self._last is None:
            return None
        vel_sp, acc_sat, thrust, qd, rate_sp, wrench, (f, c, rp_scale, yaw_scale), ref_p, ref_v = self._last
        A = self.params._A_rows
        produced = np.array([A[r][0] * f[0] + A[r][1] * f[1] + A[r][2] * f[2] + A[r][3] * f[3] for r in range(4)])
        saturated = rp_scale < 1.0 or yaw_scale < 1.0 or abs(c * 4.0 - wrench[0]) > 1e-9
        alloc = AllocationResult(np.array(f), produced, saturated, rp_scale, yaw_scale)
        return ControlDebug(
            vel_sp_W=np.array(vel_sp), acc_sp_W=np.array(acc_sat), thrust_W=np.array(thrust),
            quat_sp_wxyz=np.array(qd), rate_sp_B=np.array(rate_sp), wrench_B=np.array(wrench), allocation=alloc,
            ref_pos_W=np.array(ref_p), ref_vel_W=np.array(ref_v),
        )

    def update(self, est: VehicleState, setpoint_pos_W, setpoint_yaw_rad: float, dt: float) -> np.ndarray:
        """One control step: rotor thrusts (4,) (N, PX4 quad-X order) for the current estimate.

        Args:
            est: the state the controller sees (estimated position/velocity, attitude, body rates).
            setpoint_pos_W: (3,) position setpoint in W (m).
            setpoint_yaw_rad: heading setpoint (rad, counter-clockwise about +z_W).
            dt: time since the previous update (s), > 0.
        """
        sp = np.asarray(setpoint_pos_W, dtype=float)
        if sp.shape != (3,) or not np.all(np.isfinite(sp)):
            raise InputError(f"setpoint_pos_W must be a finite array of shape (3,), got {setpoint_pos_W!r}")
        if not (dt > 0 and math.isfinite(dt)):
            raise InputError(f"dt must be a positive number of seconds, got {dt!r}")
        if not math.isfinite(setpoint_yaw_rad):
            raise InputError(f"setpoint_yaw_rad must be finite, got {setpoint_yaw_rad!r}")
        return self._update(
            est.pos_W.tolist(), est.vel_W.tolist(), est.quat_wxyz.tolist(), est.omega_B.tolist(),
            sp.tolist(), float(setpoint_yaw_rad), float(dt),
        )

    def _constants(self, dt: float) -> tuple:
        """The gains, limits and filter factors ``_update`` uses, as plain floats, for the step ``dt`` (cached:
        each is the same expression the loop evaluated every step, so the numbers do not change)."""
        if self._consts is not None and self._consts[0] == dt:
            return self._consts
        g, p = self.gains, self.params
        t_max = 4.0 * p.max_rotor_thrust_N
        kp = (g.vel_xy_p, g.vel_xy_p, g.vel_z_p)
        self._consts = (
            dt, _lowpass_alpha(g.vel_d_cutoff_hz, dt), _lowpass_alpha(g.rate_d_cutoff_hz, dt),
            g.min_collective_frac * t_max, g.max_collective_frac * t_max, math.tan(self.tilt_limit_rad),
            g.ref_acc_xy_mps2 * dt, g.ref_acc_z_mps2 * dt, g.ref_filter_radps * g.ref_filter_radps,
            2.0 * g.ref_filter_radps, tuple((2.0 / k if k > 0 else 0.0) for k in kp),
        )
        return self._consts

    # The body of the loop, on floats. Every expression keeps the operand order of the plain version it
    # replaced (IEEE arithmetic then gives the same bits); clamps are written out as comparisons with the
    # semantics of min(max(x, lo), hi).
    def _update(self, pos, vel, q, omega, sp, yaw_sp, dt) -> np.ndarray:
        return np.array(self._update_floats(pos, vel, q, omega, sp, yaw_sp, dt))

    def _update_floats(self, pos, vel, q, omega, sp, yaw_sp, dt) -> list:
        g = self.gains
        p = self.params
        m, grav = p.mass_kg, p.gravity_mps2
        _, a_lp_v, a_lp_r, fz_min, fz_max, tan_tilt, acc_xy_dt, acc_z_dt, w2, tw, aw_gain = self._constants(dt)
        vl, vlz = self.vel_limit_mps, self.vel_limit_z_mps
        p0, p1, p2 = pos
        v0, v1, v2 = vel

        # --- setpoint smoothing: a reference that moves within the speed and acceleration limits ---
        if not self.smooth_setpoint:
            r0, r1, r2 = sp
            rv0 = rv1 = rv2 = 0.0
            ra0 = ra1 = ra2 = 0.0
        else:
            if self._ref_p is None:
                self._ref_p, self._ref_v = list(pos), list(vel)
                self._flt_p, self._flt_v = list(pos), list(vel)
            ref_p, rv = self._ref_p, self._ref_v
            ex, ey, ez_ = sp[0] - ref_p[0], sp[1] - ref_p[1], sp[2] - ref_p[2]
            d = math.hypot(ex, ey)
            if d > 1e-12:
                k = vl / d
                if not (k < g.ref_p):  # min(g.ref_p, k)
                    k = g.ref_p
            else:
                k = 0.0
            dvx, dvy = k * ex - rv[0], k * ey - rv[1]
            dvn = math.hypot(dvx, dvy)
            if dvn > acc_xy_dt:
                dvx, dvy = dvx * g.ref_acc_xy_mps2 * dt / dvn, dvy * g.ref_acc_xy_mps2 * dt / dvn
            dvz = g.ref_p * ez_
            if -vlz > dvz:
                dvz = -vlz
            if vlz < dvz:
                dvz = vlz
            dvz = dvz - rv[2]
            lo = -g.ref_acc_z_mps2 * dt
            if lo > dvz:
                dvz = lo
            if acc_z_dt < dvz:
                dvz = acc_z_dt
            rv0, rv1, rv2 = rv[0] + dvx, rv[1] + dvy, rv[2] + dvz
            ref_p[0] = ref_p[0] + rv0 * dt
            ref_p[1] = ref_p[1] + rv1 * dt
            ref_p[2] = ref_p[2] + rv2 * dt
            rv[0], rv[1], rv[2] = rv0, rv1, rv2
            # A critically damped second-order filter on the trapezoidal reference makes its acceleration
            # continuous (bounded jerk), which the attitude loop can follow; its kernel is positive with unit
            # integral, so the filtered speed never exceeds the limit either.
            fp, fv = self._flt_p, self._flt_v
            af0 = w2 * (ref_p[0] - fp[0]) - tw * fv[0]
            af1 = w2 * (ref_p[1] - fp[1]) - tw * fv[1]
            af2 = w2 * (ref_p[2] - fp[2]) - tw * fv[2]
            f0 = fv[0] + af0 * dt
            f1 = fv[1] + af1 * dt
            f2 = fv[2] + af2 * dt
            fv[0], fv[1], fv[2] = f0, f1, f2
            r0, r1, r2 = fp[0] + f0 * dt, fp[1] + f1 * dt, fp[2] + f2 * dt
            fp[0], fp[1], fp[2] = r0, r1, r2
            # Jerk feedforward: the acceleration reaches the airframe through the attitude loop, about
            # lag_s late; leading the feedforward by that much keeps the vehicle on the reference.
            lag = g.ff_lag_s
            ra0 = af0 + lag * (w2 * (rv0 - f0) - tw * af0)
            ra1 = af1 + lag * (w2 * (rv1 - f1) - tw * af1)
            ra2 = af2 + lag * (w2 * (rv2 - f2) - tw * af2)
            rv0, rv1, rv2 = f0, f1, f2

        # --- position P (+ reference velocity) -> velocity setpoint (limited) ---
        vx = rv0 + g.pos_xy_p * (r0 - p0)
        vy = rv1 + g.pos_xy_p * (r1 - p1)
        vz = rv2 + g.pos_z_p * (r2 - p2)
        vxy = math.hypot(vx, vy)
        xy_limited = vxy > vl
        if xy_limited:
            vx, vy = vx * vl / vxy, vy * vl / vxy
        z_limited = abs(vz) > vlz
        if z_limited:
            vz = math.copysign(vlz, vz)

        # --- velocity PID -> acceleration setpoint ---
        vd = self._vel_dot
        prev = self._vel_prev
        if prev is not None:
            vd[0] += a_lp_v * ((v0 - prev[0]) / dt - vd[0])
            vd[1] += a_lp_v * ((v1 - prev[1]) / dt - vd[1])
            vd[2] += a_lp_v * ((v2 - prev[2]) / dt - vd[2])
        self._vel_prev = [v0, v1, v2]
        kpxy, kpz = g.vel_xy_p, g.vel_z_p
        kdxy, kdz = g.vel_xy_d, g.vel_z_d
        vi = self._vel_int
        e0, e1, e2 = vx - v0, vy - v1, vz - v2
        acc0 = ra0 + kpxy * e0 + vi[0] + kdxy * (ra0 - vd[0])
        acc1 = ra1 + kpxy * e1 + vi[1] + kdxy * (ra1 - vd[1])
        acc2 = ra2 + kpz * e2 + vi[2] + kdz * (ra2 - vd[2])

        # --- thrust vector with vertical priority, tilt limit and total-thrust limit ---
        fz = m * (acc2 + grav)
        if fz_min > fz:
            fz = fz_min
        if fz_max < fz:
            fz = fz_max
        fx, fy = m * acc0, m * acc1
        fxy = math.hypot(fx, fy)
        dz = fz_max * fz_max - fz * fz
        fxy_max = math.sqrt(dz if not (0.0 > dz) else 0.0)
        a_tilt = fz * tan_tilt
        if not (fxy_max < a_tilt):
            fxy_max = a_tilt
        if fxy > fxy_max:
            fx, fy = fx * fxy_max / fxy, fy * fxy_max / fxy
        as0, as1, as2 = fx / m, fy / m, fz / m - grav

        # Integrate with back-calculation anti-windup (PX4 uses the same idea with gain 2/Kp): what the limits
        # removed from the acceleration is taken out of the error the integrator sees. While the velocity setpoint
        # itself is limited the integrator holds: charging it during a long limited leg only causes overshoot.
        lim = g.vel_int_limit_mps2
        if not xy_limited:
            v = vi[0] + g.vel_xy_i * (e0 - (acc0 - as0) * aw_gain[0]) * dt
            vi[0] = -lim if -lim > v else (lim if lim < v else v)
            v = vi[1] + g.vel_xy_i * (e1 - (acc1 - as1) * aw_gain[1]) * dt
            vi[1] = -lim if -lim > v else (lim if lim < v else v)
        if not z_limited:
            v = vi[2] + g.vel_z_i * (e2 - (acc2 - as2) * aw_gain[2]) * dt
            vi[2] = -lim if -lim > v else (lim if lim < v else v)

        # --- desired attitude: body z along the thrust, heading yaw_sp (PX4 bodyzToAttitude) ---
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        zd0, zd1, zd2 = fx / fn, fy / fn, fz / fn
        # y_C is the horizontal left axis of the heading; x_d = y_C x z_d keeps the heading as the tilt grows.
        ycx, ycy = -math.sin(yaw_sp), math.cos(yaw_sp)
        xdx, xdy, xdz = ycy * zd2, -ycx * zd2, ycx * zd1 - ycy * zd0
        n = math.sqrt(xdx * xdx + xdy * xdy + xdz * xdz)
        xdx, xdy, xdz = xdx / n, xdy / n, xdz / n
        ydx = zd1 * xdz - zd2 * xdy
        ydy = zd2 * xdx - zd0 * xdz
        ydz = zd0 * xdy - zd1 * xdx
        qd = _quat_from_matrix(((xdx, ydx, zd0), (xdy, ydy, zd1), (xdz, ydz, zd2)))

        # Collective: the thrust vector's component along the current body z (less lift while still tilting).
        qw, qx, qy, qz = q
        ez0, ez1, ez2 = 2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)
        collective = fx * ez0 + fy * ez1 + fz * ez2
        if 0.0 > collective:
            collective = 0.0

        # --- attitude P on the quaternion error, tilt first then a fraction of yaw (PX4 AttitudeControl) ---
        # qd_red = the shortest rotation taking ez onto zd, then applied after q (Hamilton products written out).
        cx = ez1 * zd2 - ez2 * zd1
        cy = ez2 * zd0 - ez0 * zd2
        cz = ez0 * zd1 - ez1 * zd0
        w = 1.0 + ez0 * zd0 + ez1 * zd1 + ez2 * zd2
        nb = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
        bw, bx, by, bz = w / nb, cx / nb, cy / nb, cz / nb
        if abs(bx) > 1 - 1e-5 or abs(by) > 1 - 1e-5:
            rw, rx, ry, rz = qd  # 180 deg apart: the reduced attitude is undefined, go straight for the full one
        else:
            rw = bw * qw - bx * qx - by * qy - bz * qz
            rx = bw * qx + bx * qw + by * qz - bz * qy
            ry = bw * qy - bx * qz + by * qw + bz * qx
            rz = bw * qz + bx * qy - by * qx + bz * qw
        dw, dx, dy, dzq = qd
        # q_mix = conj(qd_red) * qd; only its w and z are needed.
        mxw = rw * dw - (-rx) * dx - (-ry) * dy - (-rz) * dzq
        mxz = rw * dzq + (-rx) * dy - (-ry) * dx + (-rz) * dw
        if mxw < 0.0:
            mxw, mxz = -mxw, -mxz
        yw_ = self._yaw_w
        mw = math.cos(yw_ * math.acos(-1.0 if -1.0 > mxw else (1.0 if 1.0 < mxw else mxw)))
        mz = math.sin(yw_ * math.asin(-1.0 if -1.0 > mxz else (1.0 if 1.0 < mxz else mxz)))
        # qd_att = qd_red * (mw, 0, 0, mz), the zero terms kept (they decide the sign of an exact zero)
        aw_ = rw * mw - rx * 0.0 - ry * 0.0 - rz * mz
        ax_ = rw * 0.0 + rx * mw + ry * mz - rz * 0.0
        ay_ = rw * 0.0 - rx * mz + ry * mw + rz * 0.0
        az_ = rw * mz + rx * 0.0 - ry * 0.0 + rz * mw
        # qe = conj(q) * qd_att (w and the vector part)
        nqx, nqy, nqz = -qx, -qy, -qz
        qew = qw * aw_ - nqx * ax_ - nqy * ay_ - nqz * az_
        qex = qw * ax_ + nqx * aw_ + nqy * az_ - nqz * ay_
        qey = qw * ay_ - nqx * az_ + nqy * aw_ + nqz * ax_
        qez = qw * az_ + nqx * ay_ - nqy * ax_ + nqz * aw_
        s = 2.0 if qew >= 0.0 else -2.0
        mr, my = g.max_rate_rp_radps, g.max_rate_yaw_radps
        kpa = g.att_rp_p
        u = kpa * s * qex
        rs0 = -mr if -mr > u else (mr if mr < u else u)
        u = kpa * s * qey
        rs1 = -mr if -mr > u else (mr if mr < u else u)
        u = kpa * s * qez
        rs2 = -my if -my > u else (my if my < u else u)

        # --- body-rate PID -> angular acceleration -> torque ---
        o0, o1, o2 = omega
        od = self._omega_dot
        oprev = self._omega_prev
        if oprev is not None:
            od[0] += a_lp_r * ((o0 - oprev[0]) / dt - od[0])
            od[1] += a_lp_r * ((o1 - oprev[1]) / dt - od[1])
            od[2] += a_lp_r * ((o2 - oprev[2]) / dt - od[2])
        self._omega_prev = [o0, o1, o2]
        ri = self._rate_int
        lim = g.rate_int_limit_radps2
        rkp, rki, rkd = g.rate_rp_p, g.rate_rp_i, g.rate_rp_d
        e = rs0 - o0
        al0 = rkp * e + ri[0] - rkd * od[0]
        if not self._rp_saturated:
            u = ri[0] + rki * e * dt
            ri[0] = -lim if -lim > u else (lim if lim < u else u)
        e = rs1 - o1
        al1 = rkp * e + ri[1] - rkd * od[1]
        if not self._rp_saturated:
            u = ri[1] + rki * e * dt
            ri[1] = -lim if -lim > u else (lim if lim < u else u)
        e = rs2 - o2
        al2 = g.rate_yaw_p * e + ri[2] - 0.0 * od[2]
        if not self._yaw_saturated:
            u = ri[2] + g.rate_yaw_i * e * dt
            ri[2] = -lim if -lim > u else (lim if lim < u else u)
        J0, J1, J2 = p.inertia_diag_kgm2
        Jw0, Jw1, Jw2 = J0 * o0, J1 * o1, J2 * o2
        # tau = J alpha + omega x J omega: cancel the gyroscopic coupling so that each axis sees alpha.
        tx = J0 * al0 + o1 * Jw2 - o2 * Jw1
        ty = J1 * al1 + o2 * Jw0 - o0 * Jw2
        tz = J2 * al2 + o0 * Jw1 - o1 * Jw0

        f, c, rp_scale, yaw_scale = _allocate_floats(p, collective, tx, ty, tz)
        self._rp_saturated = rp_scale < 1.0
        self._yaw_saturated = yaw_scale < 1.0
        self._last = ((vx, vy, vz), (as0, as1, as2), (fx, fy, fz), qd, [rs0, rs1, rs2], (collective, tx, ty, tz),
                      (f, c, rp_scale, yaw_scale), (r0, r1, r2), (rv0, rv1, rv2))
        return f
