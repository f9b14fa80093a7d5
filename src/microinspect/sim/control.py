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
from microinspect.sim.vehicle import AllocationResult, QuadParams, _allocate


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


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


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


def _quat_between(a, b):
    """Shortest rotation (w, x, y, z) taking unit vector a onto unit vector b (a, b not opposite)."""
    cx = a[1] * b[2] - a[2] * b[1]
    cy = a[2] * b[0] - a[0] * b[2]
    cz = a[0] * b[1] - a[1] * b[0]
    w = 1.0 + a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    n = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / n, cx / n, cy / n, cz / n)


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
        vel_sp, acc_sat, thrust, qd, rate_sp, wrench, alloc, ref_p, ref_v = self._last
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

    # The body of the loop, on floats.
    def _update(self, pos, vel, q, omega, sp, yaw_sp, dt) -> np.ndarray:
        g = self.gains
        p = self.params
        m, grav = p.mass_kg, p.gravity_mps2

        # --- setpoint smoothing: a reference that moves within the speed and acceleration limits ---
        if not self.smooth_setpoint:
            ref_p, ref_v, ref_a = sp, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        else:
            if self._ref_p is None:
                self._ref_p, self._ref_v = list(pos), list(vel)
                self._flt_p, self._flt_v = list(pos), list(vel)
            ref_p, rv = self._ref_p, self._ref_v
            ex, ey, ez_ = sp[0] - ref_p[0], sp[1] - ref_p[1], sp[2] - ref_p[2]
            d = math.hypot(ex, ey)
            k = min(g.ref_p, self.vel_limit_mps / d) if d > 1e-12 else 0.0
            dvx, dvy = k * ex - rv[0], k * ey - rv[1]
            dvn = math.hypot(dvx, dvy)
            if dvn > g.ref_acc_xy_mps2 * dt:
                dvx, dvy = dvx * g.ref_acc_xy_mps2 * dt / dvn, dvy * g.ref_acc_xy_mps2 * dt / dvn
            dvz = min(max(g.ref_p * ez_, -self.vel_limit_z_mps), self.vel_limit_z_mps) - rv[2]
            dvz = min(max(dvz, -g.ref_acc_z_mps2 * dt), g.ref_acc_z_mps2 * dt)
            ref_v = (rv[0] + dvx, rv[1] + dvy, rv[2] + dvz)
            ref_p = (ref_p[0] + ref_v[0] * dt, ref_p[1] + ref_v[1] * dt, ref_p[2] + ref_v[2] * dt)
            self._ref_p, self._ref_v = list(ref_p), list(ref_v)
            # A critically damped second-order filter on the trapezoidal reference makes its acceleration
            # continuous (bounded jerk), which the attitude loop can follow; its kernel is positive with unit
            # integral, so the filtered speed never exceeds the limit either.
            w = g.ref_filter_radps
            fp, fv = self._flt_p, self._flt_v
            a_f = tuple(w * w * (ref_p[i] - fp[i]) - 2.0 * w * fv[i] for i in range(3))
            for i in range(3):
                fv[i] += a_f[i] * dt
                fp[i] += fv[i] * dt
            # Jerk feedforward: the acceleration reaches the airframe through the attitude loop, about
            # lag_s late; leading the feedforward by that much keeps the vehicle on the reference.
            lag = g.ff_lag_s
            ref_a = tuple(a_f[i] + lag * (w * w * (ref_v[i] - fv[i]) - 2.0 * w * a_f[i]) for i in range(3))
            ref_p, ref_v = tuple(fp), tuple(fv)

        # --- position P (+ reference velocity) -> velocity setpoint (limited) ---
        vx = ref_v[0] + g.pos_xy_p * (ref_p[0] - pos[0])
        vy = ref_v[1] + g.pos_xy_p * (ref_p[1] - pos[1])
        vz = ref_v[2] + g.pos_z_p * (ref_p[2] - pos[2])
        vxy = math.hypot(vx, vy)
        xy_limited = vxy > self.vel_limit_mps
        if xy_limited:
            vx, vy = vx * self.vel_limit_mps / vxy, vy * self.vel_limit_mps / vxy
        z_limited = abs(vz) > self.vel_limit_z_mps
        if z_limited:
            vz = math.copysign(self.vel_limit_z_mps, vz)
        vel_sp = (vx, vy, vz)

        # --- velocity PID -> acceleration setpoint ---
        a_lp = _lowpass_alpha(g.vel_d_cutoff_hz, dt)
        if self._vel_prev is not None:
            for i in range(3):
                self._vel_dot[i] += a_lp * ((vel[i] - self._vel_prev[i]) / dt - self._vel_dot[i])
        self._vel_prev = list(vel)
        kp = (g.vel_xy_p, g.vel_xy_p, g.vel_z_p)
        ki = (g.vel_xy_i, g.vel_xy_i, g.vel_z_i)
        kd = (g.vel_xy_d, g.vel_xy_d, g.vel_z_d)
        err_v = [vel_sp[i] - vel[i] for i in range(3)]
        acc = [ref_a[i] + kp[i] * err_v[i] + self._vel_int[i] + kd[i] * (ref_a[i] - self._vel_dot[i]) for i in range(3)]

        # --- thrust vector with vertical priority, tilt limit and total-thrust limit ---
        t_max = 4.0 * p.max_rotor_thrust_N
        fz_min, fz_max = g.min_collective_frac * t_max, g.max_collective_frac * t_max
        fz = min(max(m * (acc[2] + grav), fz_min), fz_max)
        fx, fy = m * acc[0], m * acc[1]
        fxy = math.hypot(fx, fy)
        fxy_max = min(fz * math.tan(self.tilt_limit_rad), math.sqrt(max(fz_max * fz_max - fz * fz, 0.0)))
        if fxy > fxy_max:
            fx, fy = fx * fxy_max / fxy, fy * fxy_max / fxy
        acc_sat = (fx / m, fy / m, fz / m - grav)

        # Integrate with back-calculation anti-windup (PX4 uses the same idea with gain 2/Kp): what the limits
        # removed from the acceleration is taken out of the error the integrator sees. While the velocity setpoint
        # itself is limited the integrator holds: charging it during a long limited leg only causes overshoot.
        for i in range(3):
            if (xy_limited and i < 2) or (z_limited and i == 2):
                continue
            err_aw = err_v[i] - (acc[i] - acc_sat[i]) * (2.0 / kp[i] if kp[i] > 0 else 0.0)
            v = self._vel_int[i] + ki[i] * err_aw * dt
            self._vel_int[i] = min(max(v, -g.vel_int_limit_mps2), g.vel_int_limit_mps2)

        # --- desired attitude: body z along the thrust, heading yaw_sp (PX4 bodyzToAttitude) ---
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        zd = (fx / fn, fy / fn, fz / fn)
        # y_C is the horizontal left axis of the heading; x_d = y_C x z_d keeps the heading as the tilt grows.
        ycx, ycy = -math.sin(yaw_sp), math.cos(yaw_sp)
        xdx, xdy, xdz = ycy * zd[2], -ycx * zd[2], ycx * zd[1] - ycy * zd[0]
        n = math.sqrt(xdx * xdx + xdy * xdy + xdz * xdz)
        xdx, xdy, xdz = xdx / n, xdy / n, xdz / n
        ydx = zd[1] * xdz - zd[2] * xdy
        ydy = zd[2] * xdx - zd[0] * xdz
        ydz = zd[0] * xdy - zd[1] * xdx
        qd = _quat_from_matrix(((xdx, ydx, zd[0]), (xdy, ydy, zd[1]), (xdz, ydz, zd[2])))

        # Collective: the thrust vector's component along the current body z (less lift while still tilting).
        qw, qx, qy, qz = q
        ez = (2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy))
        collective = max(fx * ez[0] + fy * ez[1] + fz * ez[2], 0.0)

        # --- attitude P on the quaternion error, tilt first then a fraction of yaw (PX4 AttitudeControl) ---
        qd_red = _quat_between(ez, zd)
        if abs(qd_red[1]) > 1 - 1e-5 or abs(qd_red[2]) > 1 - 1e-5:
            qd_red = qd  # 180 deg apart: the reduced attitude is undefined, go straight for the full one
        else:
            qd_red = _qmul(qd_red, q)
        q_mix = _qmul(_qconj(qd_red), qd)
        if q_mix[0] < 0.0:
            q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
        mw = math.cos(self._yaw_w * math.acos(max(-1.0, min(1.0, q_mix[0]))))
        mz = math.sin(self._yaw_w * math.asin(max(-1.0, min(1.0, q_mix[3]))))
        qd_att = _qmul(qd_red, (mw, 0.0, 0.0, mz))
        qe = _qmul(_qconj(q), qd_att)
        s = 2.0 if qe[0] >= 0.0 else -2.0
        rate_sp = [
            min(max(g.att_rp_p * s * qe[1], -g.max_rate_rp_radps), g.max_rate_rp_radps),
            min(max(g.att_rp_p * s * qe[2], -g.max_rate_rp_radps), g.max_rate_rp_radps),
            min(max(g.att_rp_p * s * qe[3], -g.max_rate_yaw_radps), g.max_rate_yaw_radps),
        ]

        # --- body-rate PID -> angular acceleration -> torque ---
        a_lp = _lowpass_alpha(g.rate_d_cutoff_hz, dt)
        if self._omega_prev is not None:
            for i in range(3):
                self._omega_dot[i] += a_lp * ((omega[i] - self._omega_prev[i]) / dt - self._omega_dot[i])
        self._omega_prev = list(omega)
        rkp = (g.rate_rp_p, g.rate_rp_p, g.rate_yaw_p)
        rki = (g.rate_rp_i, g.rate_rp_i, g.rate_yaw_i)
        rkd = (g.rate_rp_d, g.rate_rp_d, 0.0)
        alpha = [0.0, 0.0, 0.0]
        lim = g.rate_int_limit_radps2
        for i in range(3):
            e = rate_sp[i] - omega[i]
            alpha[i] = rkp[i] * e + self._rate_int[i] - rkd[i] * self._omega_dot[i]
            # Freeze an integrator while the mixer could not deliver its axis (PX4's saturation flags).
            if not (self._rp_saturated if i < 2 else self._yaw_saturated):
                self._rate_int[i] = min(max(self._rate_int[i] + rki[i] * e * dt, -lim), lim)
        J = p.inertia_diag_kgm2
        Jw = (J[0] * omega[0], J[1] * omega[1], J[2] * omega[2])
        # tau = J alpha + omega x J omega: cancel the gyroscopic coupling so that each axis sees alpha.
        tx = J[0] * alpha[0] + omega[1] * Jw[2] - omega[2] * Jw[1]
        ty = J[1] * alpha[1] + omega[2] * Jw[0] - omega[0] * Jw[2]
        tz = J[2] * alpha[2] + omega[0] * Jw[1] - omega[1] * Jw[0]

        alloc = _allocate(p, collective, tx, ty, tz)
        self._rp_saturated = alloc.roll_pitch_scale < 1.0
        self._yaw_saturated = alloc.yaw_scale < 1.0
        self._last = (vel_sp, acc_sat, (fx, fy, fz), qd, rate_sp, (collective, tx, ty, tz), alloc, ref_p, ref_v)
        return alloc.thrusts_N
