"""The simulated 3-axis gimbal: servo goals, lock/follow modes, non-idealities, and its MAVLink-style report.

Mechanism (see :mod:`microinspect.sim.world`): yaw (about z_G, positive right) -> roll (about the new x) ->
pitch (about the new y, positive up), so the body-relative orientation is

    G_R_Gt = Rz(yaw) Rx(roll) Ry(pitch)            (:func:`joint_rotation`)

which for roll = 0 is the kinematic model's ``gimbal_rotation(pan=yaw, tilt=pitch)``. G is aligned with the FRD
body B (``G_R_B`` = identity).

Modes (GIMBAL_DEVICE_FLAGS semantics):

* ``lock`` (default, like a stabilised gimbal): roll and pitch are held relative to the horizon, yaw relative to
  the vehicle heading. The goal is a horizon-relative orientation ``V_R_Gt = Rz(yaw) Ry(pitch)`` (roll level); at
  every control step the servo targets are the joint angles that realise it on the current vehicle attitude
  (``B_R_Gt = V_R_B^T V_R_Gt``, :mod:`microinspect.geometry.frames`).
* ``follow`` (the paper's idealisation): angles relative to the body, roll 0.

Commands (:class:`GimbalCommand`) are either horizon-relative pitch/yaw (as GIMBAL_MANAGER_SET_PITCHYAW with yaw
in the vehicle frame) or body-relative pan/tilt. A command in the other mode's frame is converted once, when it
arrives, with the vehicle attitude of that moment, by the *direction* of the optical axis (the roll about the axis
is the mode's: level in lock mode, body-relative zero in follow mode). The goal then moves towards the command at
no more than ``max_rate`` per axis (the slew limit); the position servos in MuJoCo track it (world.py: position
actuators with damping on an armature-loaded joint).

A command may carry the rate of its own angles (GIMBAL_DEVICE_SET_ATTITUDE's angular velocity beside its quaternion:
the feed-forward of a moving setpoint): the goal then moves at that rate from the moment the command arrives until
the next one, for at most ``GimbalParams.rate_timeout_s``, so that a setpoint streamed at the frame rate is
followed smoothly instead of in steps. A command with rates only (NaN angles in MAVLink) is built by the receiver
as a command at the current goal with those rates.

Non-idealities (true values, for calibration studies):

* zero-offset ``b`` (boot bias, per joint): the gimbal reports angle ``q`` while it sits at ``q + b``. Its own
  controller drives its *belief* to the goal, so the true pointing is off by ``b``. The report is built from the
  believed joint angles and the vehicle attitude.
* rotation-centre offset ``Gt_t_G`` and mounting misalignment ``C_T_Gt`` are geometry (world.py's RigGeometry).

The report (:class:`GimbalReport`) follows GIMBAL_DEVICE_ATTITUDE_STATUS with GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME:
quaternion ``V_R_Gt`` (w, x, y, z; V = NED rotated to the vehicle heading, FRD-style camera axes), angular velocity
of G_t relative to V in V's axes, ``delta_yaw`` = vehicle heading (NED yaw) and ``delta_yaw_velocity`` its rate,
so that ``q_earth = q_delta_yaw * q_vehicle``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from microinspect.errors import InputError
from microinspect.geometry.transforms import rot_x, rot_y, rot_z

# GIMBAL_DEVICE_FLAGS (common.xml)
FLAG_ROLL_LOCK = 4
FLAG_PITCH_LOCK = 8
FLAG_YAW_LOCK = 16
FLAG_YAW_IN_VEHICLE_FRAME = 32

MODES = ("lock", "follow")


def joint_rotation(yaw_rad: float, roll_rad: float, pitch_rad: float) -> np.ndarray:
    """``G_R_Gt = Rz(yaw) Rx(roll) Ry(pitch)`` (3, 3) of the yaw-roll-pitch mechanism."""
    return rot_z(yaw_rad) @ rot_x(roll_rad) @ rot_y(pitch_rad)


def joint_angles_from_rotation(G_R_Gt) -> np.ndarray:
    """(yaw, roll, pitch) radians with ``joint_rotation(*angles) == G_R_Gt``; roll in [-pi/2, pi/2]."""
    z, x, y = Rotation.from_matrix(np.asarray(G_R_Gt, dtype=float)).as_euler("ZXY")
    return np.array([z, x, y])


def axis_pan_tilt(R) -> tuple[float, float]:
    """Pan (yaw) and tilt (pitch) of the x axis of a rotation ``X_R_Gt`` (3, 3): the optical axis direction."""
    d = np.asarray(R, dtype=float)[:, 0]
    return math.atan2(d[1], d[0]), math.atan2(-d[2], math.hypot(d[0], d[1]))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def qmul(a, b) -> tuple[float, float, float, float]:
    """Hamilton product of two quaternions (w, x, y, z) as plain floats."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _qx(a):
    return (math.cos(a / 2), math.sin(a / 2), 0.0, 0.0)


def _qy(a):
    return (math.cos(a / 2), 0.0, math.sin(a / 2), 0.0)


def _qz(a):
    return (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))


def euler_zyx_from_quat(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) ZYX Euler angles of a unit quaternion (w, x, y, z) (``R = Rz(yaw) Ry(pitch) Rx(roll)``)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def horizon_quat(joint_angles, vehicle_roll_rad: float, vehicle_pitch_rad: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of ``V_R_Gt = Ry(pitch_v) Rx(roll_v) Rz(yaw) Rx(roll) Ry(pitch)``: the joint angles
    (yaw, roll, pitch) seen from the horizon (frames.horizon_from_body on joint_rotation, as floats; w >= 0)."""
    jy, jr, jp = (float(v) for v in joint_angles)
    q = qmul(qmul(_qy(vehicle_pitch_rad), _qx(vehicle_roll_rad)), qmul(qmul(_qz(jy), _qx(jr)), _qy(jp)))
    return q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])


def _body_from_horizon_angles(yaw_h: float, pitch_h: float, roll_v: float, pitch_v: float) -> tuple[float, float, float]:
    """Joint angles (yaw, roll, pitch) realising the level horizon orientation ``Rz(yaw_h) Ry(pitch_h)`` on a
    vehicle rolled by ``roll_v`` and pitched by ``pitch_v``: ``B_R_Gt = (Ry(pitch_v) Rx(roll_v)).T Rz Ry``
    (:func:`microinspect.geometry.frames.body_from_horizon`), decomposed as Rz Rx Ry. Plain floats: this runs at
    the control rate (a test checks it against frames.body_from_horizon and joint_angles_from_rotation)."""
    ca, sa = math.cos(yaw_h), math.sin(yaw_h)
    cp, sp = math.cos(pitch_h), math.sin(pitch_h)
    # H = Rz(yaw_h) Ry(pitch_h)
    H = ((ca * cp, -sa, ca * sp), (sa * cp, ca, sa * sp), (-sp, 0.0, cp))
    cr, sr = math.cos(roll_v), math.sin(roll_v)
    ct, st = math.cos(pitch_v), math.sin(pitch_v)
    # VB = V_R_B = Ry(t) Rx(r) = ((ct, st sr, st cr), (0, cr, -sr), (-st, ct sr, ct cr)); m_ij below is
    # (V_R_B^T H)[i, j] = VB[0][i] H[0][j] + VB[1][i] H[1][j] + VB[2][i] H[2][j], written out (zero terms kept).
    (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = H
    b02, b12, b22 = st * cr, -sr, ct * cr
    m21 = b02 * h01 + b12 * h11 + b22 * h21
    m01 = ct * h01 + 0.0 * h11 + -st * h21
    m11 = st * sr * h01 + cr * h11 + ct * sr * h21
    m20 = b02 * h00 + b12 * h10 + b22 * h20
    m22 = b02 * h02 + b12 * h12 + b22 * h22
    r21 = max(-1.0, min(1.0, m21))
    return math.atan2(-m01, m11), math.asin(r21), math.atan2(-m20, m22)


@dataclass(frozen=True)
class GimbalCommand:
    """A gimbal setpoint.

    Attributes:
        frame: "horizon" (pitch relative to the horizon, yaw relative to the vehicle heading: the MAVLink
            GIMBAL_MANAGER_SET_PITCHYAW convention) or "body" (pan/tilt relative to the gimbal base on the body:
            the kinematic model's G).
        yaw_rad: horizon yaw or body pan, positive right.
        pitch_rad: horizon pitch or body tilt, positive up.
    """

    frame: str
    yaw_rad: float
    pitch_rad: float
    yaw_rate_rad_s: float = float("nan")
    pitch_rate_rad_s: float = float("nan")
    rate_only: bool = False

    def __post_init__(self):
        if self.frame not in ("horizon", "body"):
            raise InputError(f"GimbalCommand.frame: expected 'horizon' or 'body', got {self.frame!r}")
        for name in ("yaw_rad", "pitch_rad"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v):
                raise InputError(f"GimbalCommand.{name}: expected a finite number of radians, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("yaw_rate_rad_s", "pitch_rate_rad_s"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating)) or math.isinf(v):
                raise InputError(f"GimbalCommand.{name}: expected a finite rate in rad/s or NaN, got {v!r}")
            object.__setattr__(self, name, float(v))

    @classmethod
    def body(cls, pan_rad: float, tilt_rad: float) -> GimbalCommand:
        """Body-relative pan/tilt (the kinematic model's angles)."""
        return cls("body", pan_rad, tilt_rad)

    @classmethod
    def horizon(cls, pitch_rad: float, yaw_rad: float, *, pitch_rate_rad_s: float = float("nan"),
                yaw_rate_rad_s: float = float("nan")) -> GimbalCommand:
        """Horizon-relative pitch, heading-relative yaw (GIMBAL_MANAGER_SET_ATTITUDE with PITCH_LOCK), with the
        rates of those angles as feed-forward (NaN: none)."""
        return cls("horizon", yaw_rad, pitch_rad, yaw_rate_rad_s, pitch_rate_rad_s)

    @classmethod
    def rates(cls, pitch_rate_rad_s: float, yaw_rate_rad_s: float) -> GimbalCommand:
        """A rate setpoint (horizon pitch and heading yaw rates, NaN: 0): the gimbal moves its own goal at these
        rates, from wherever it is (a MAVLink setpoint with a NaN quaternion and its angular velocity)."""
        return cls("horizon", 0.0, 0.0, yaw_rate_rad_s, pitch_rate_rad_s, True)

    @property
    def has_rate(self) -> bool:
        """Whether the command carries a usable rate (NaN axes count as 0 when the other is set)."""
        return math.isfinite(self.yaw_rate_rad_s) or math.isfinite(self.pitch_rate_rad_s)


@dataclass(frozen=True, eq=False)
class GimbalReport:
    """The gimbal's attitude as GIMBAL_DEVICE_ATTITUDE_STATUS gives it (yaw in the vehicle frame).

    Attributes:
        stamp_s: simulation time of the report; ``time_boot_ms`` the same in milliseconds.
        quat_wxyz: (4,) ``V_R_Gt``: camera axes (FRD-like: x along the optical axis) relative to V, the NED
            frame rotated to the vehicle heading. Its ZYX Euler angles are ``yaw_rad`` (relative to the heading),
            ``pitch_rad`` and ``roll_rad`` (relative to the horizon).
        angular_velocity_rad_s: (3,) angular velocity of G_t relative to V, in V's axes (x roll right, y pitch
            up, z yaw right).
        flags: GIMBAL_DEVICE_FLAGS (ROLL_LOCK | PITCH_LOCK in lock mode, always YAW_IN_VEHICLE_FRAME).
        delta_yaw_rad, delta_yaw_velocity_rad_s: the vehicle's NED heading and its rate.
        failure_flags: GIMBAL_DEVICE_ERROR_FLAGS (0).
    """

    stamp_s: float
    time_boot_ms: int
    quat_wxyz: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    angular_velocity_rad_s: np.ndarray
    flags: int
    delta_yaw_rad: float
    delta_yaw_velocity_rad_s: float
    failure_flags: int = 0

    @property
    def V_R_Gt(self) -> np.ndarray:
        """The reported orientation (3, 3) relative to the vehicle heading frame."""
        return Rotation.from_quat(self.quat_wxyz, scalar_first=True).as_matrix()

    def to_mavlink(self) -> dict:
        """The GIMBAL_DEVICE_ATTITUDE_STATUS fields (for the MAVLink endpoint)."""
        w = self.angular_velocity_rad_s
        return {
            "time_boot_ms": int(self.time_boot_ms), "flags": int(self.flags),
            "q": [float(v) for v in self.quat_wxyz],
            "angular_velocity_x": float(w[0]), "angular_velocity_y": float(w[1]), "angular_velocity_z": float(w[2]),
            "failure_flags": int(self.failure_flags), "delta_yaw": float(self.delta_yaw_rad),
            "delta_yaw_velocity": float(self.delta_yaw_velocity_rad_s),
        }


@dataclass(frozen=True)
class GimbalParams:
    """Behaviour of the simulated gimbal (mechanics are world.ServoParams).

    Attributes:
        mode: "lock" or "follow".
        max_rate_rad_s: (yaw, roll, pitch) slew limits of the goal.
        zero_offset_rad: (yaw, roll, pitch) boot bias: true angle = reported angle + offset.
        roll_limit_rad, pitch_limits_rad: joint limits (copied from the mechanics).
        rate_timeout_s: how long a command's rate moves the goal when no new command arrives.
    """

    mode: str = "lock"
    max_rate_rad_s: tuple[float, float, float] = (math.radians(120.0),) * 3
    zero_offset_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    roll_limit_rad: float = math.radians(45.0)
    pitch_limits_rad: tuple[float, float] = (math.radians(-135.0), math.radians(45.0))
    rate_timeout_s: float = 0.5

    def __post_init__(self):
        if self.mode not in MODES:
            raise InputError(f"gimbal mode: expected one of {MODES}, got {self.mode!r}")
        rates = tuple(float(v) for v in self.max_rate_rad_s)
        if len(rates) != 3 or min(rates) <= 0:
            raise InputError(f"max_rate_rad_s: expected three positive rates (yaw, roll, pitch), got {self.max_rate_rad_s}")
        off = tuple(float(v) for v in self.zero_offset_rad)
        if len(off) != 3 or max(abs(v) for v in off) > math.radians(10.0):
            raise InputError(f"zero_offset_rad: expected three offsets of at most 10 deg, got {self.zero_offset_rad}")
        object.__setattr__(self, "max_rate_rad_s", rates)
        object.__setattr__(self, "zero_offset_rad", off)


class GimbalServo:
    """The gimbal's own controller: goal in the mode's frame, slew limit, joint targets for the MuJoCo servos.

    Call :meth:`command` when a setpoint arrives, :meth:`update` every control step (it returns the true joint
    targets for the position actuators), and :meth:`report` when the gimbal publishes its attitude.
    """

    def __init__(self, params: GimbalParams):
        self.params = params
        self._offset = np.array(params.zero_offset_rad)
        self.reset()

    def reset(self, goal: tuple[float, float] = (0.0, 0.0)) -> None:
        """Start at rest with the goal ``(yaw, pitch)`` in the mode's frame (horizon in lock, body in follow)."""
        self._goal = [float(goal[0]), float(goal[1])]
        self._smooth = list(self._goal)
        self._last_command: GimbalCommand | None = None
        self._rate: tuple[float, float] | None = None  # (yaw, pitch) goal rate in the mode's frame
        self._rate_left_s = 0.0

    @property
    def goal(self) -> tuple[float, float]:
        """(yaw, pitch) the gimbal is slewing to, radians, in the mode's frame."""
        return self._goal[0], self._goal[1]

    @property
    def smoothed_goal(self) -> tuple[float, float]:
        """The slew-limited goal (yaw, pitch) of this instant, radians, in the mode's frame."""
        return self._smooth[0], self._smooth[1]

    @property
    def last_command(self) -> GimbalCommand | None:
        return self._last_command

    def command(self, cmd: GimbalCommand, vehicle_roll_rad: float, vehicle_pitch_rad: float) -> None:
        """Accept a setpoint; a command in the other mode's frame is converted with the vehicle's roll and pitch
        of this moment (MAVLink ATTITUDE angles)."""
        from microinspect.geometry.frames import body_from_horizon, horizon_from_body

        if not isinstance(cmd, GimbalCommand):
            raise InputError(f"gimbal command: expected a GimbalCommand, got {type(cmd).__name__}")
        self._last_command = cmd
        lock = self.params.mode == "lock"
        R_cmd = joint_rotation(cmd.yaw_rad, 0.0, cmd.pitch_rad)
        if (cmd.frame == "horizon") == lock:
            yaw, pitch = cmd.yaw_rad, cmd.pitch_rad
        elif lock:  # body pan/tilt -> the horizon direction of that axis now
            yaw, pitch = axis_pan_tilt(horizon_from_body(R_cmd, vehicle_roll_rad, vehicle_pitch_rad))
        else:  # horizon pitch/yaw -> the body direction of that axis now
            yaw, pitch = axis_pan_tilt(body_from_horizon(R_cmd, vehicle_roll_rad, vehicle_pitch_rad))
        lo, hi = self.params.pitch_limits_rad
        if not cmd.rate_only:
            self._goal = [yaw, min(max(pitch, lo), hi)]
        self._rate = None
        if cmd.has_rate and (cmd.frame == "horizon") == lock:  # a rate in the other frame is not converted
            ry = cmd.yaw_rate_rad_s if math.isfinite(cmd.yaw_rate_rad_s) else 0.0
            rp = cmd.pitch_rate_rad_s if math.isfinite(cmd.pitch_rate_rad_s) else 0.0
            self._rate = (ry, rp)
            self._rate_left_s = self.params.rate_timeout_s

    def update(self, dt: float, vehicle_roll_rad: float, vehicle_pitch_rad: float, q_true) -> list[float]:
        """Advance the slew by ``dt`` and return the true joint targets (yaw, roll, pitch) for the servos.

        Args:
            dt: seconds since the last update.
            vehicle_roll_rad, vehicle_pitch_rad: the vehicle's attitude relative to the horizon (NED/FRD).
            q_true: (3,) current true joint angles (for yaw unwrapping).
        """
        p = self.params
        ry, _, rp = p.max_rate_rad_s
        s = self._smooth
        if self._rate is not None:
            h = min(dt, self._rate_left_s)
            lo, hi = p.pitch_limits_rad
            self._goal = [_wrap(self._goal[0] + self._rate[0] * h),
                          min(max(self._goal[1] + self._rate[1] * h, lo), hi)]
            self._rate_left_s -= h
            if self._rate_left_s <= 0.0:
                self._rate = None
        g0, g1 = self._goal
        if g0 != s[0]:
            e = _wrap(g0 - s[0])
            s[0] = _wrap(s[0] + min(max(e, -ry * dt), ry * dt))
        if g1 != s[1]:
            s[1] += min(max(g1 - s[1], -rp * dt), rp * dt)
        if p.mode == "lock":
            by, br, bp = _body_from_horizon_angles(s[0], s[1], vehicle_roll_rad, vehicle_pitch_rad)
        else:
            by, br, bp = s[0], 0.0, s[1]
        oy, orl, op = p.zero_offset_rad
        # Yaw is continuous: go the short way from where the joint is.
        q0 = float(q_true[0])
        yaw = q0 + _wrap(by + oy - q0)
        rl = p.roll_limit_rad
        roll = min(max(br + orl, -rl), rl)
        lo, hi = p.pitch_limits_rad
        pitch = min(max(bp + op, lo), hi)
        return [yaw, roll, pitch]

    def believed_angles(self, q_true) -> np.ndarray:
        """The joint angles (3,) the gimbal believes it has: true minus the zero-offset."""
        return np.asarray(q_true, dtype=float) - self._offset

    def report(self, stamp_s: float, q_true, vehicle_roll_rad: float, vehicle_pitch_rad: float, omega_V_rad_s,
               heading_ned_rad: float, heading_rate_rad_s: float) -> GimbalReport:
        """The attitude report at ``stamp_s`` (see :class:`GimbalReport`).

        Args:
            q_true: (3,) true joint angles (yaw, roll, pitch).
            vehicle_roll_rad, vehicle_pitch_rad: the vehicle's attitude relative to the horizon.
            omega_V_rad_s: (3,) angular velocity of G_t relative to V, in V.
            heading_ned_rad, heading_rate_rad_s: vehicle NED yaw and its rate.
        """
        off = self.params.zero_offset_rad  # believed_angles on floats (the same differences)
        enc = (float(q_true[0]) - off[0], float(q_true[1]) - off[1], float(q_true[2]) - off[2])
        q = horizon_quat(enc, vehicle_roll_rad, vehicle_pitch_rad)
        roll, pitch, yaw = euler_zyx_from_quat(q)
        flags = FLAG_YAW_IN_VEHICLE_FRAME
        if self.params.mode == "lock":
            flags |= FLAG_ROLL_LOCK | FLAG_PITCH_LOCK
        return GimbalReport(
            stamp_s=float(stamp_s), time_boot_ms=int(round(stamp_s * 1000.0)), quat_wxyz=np.array(q),
            roll_rad=float(roll), pitch_rad=float(pitch), yaw_rad=float(yaw),
            angular_velocity_rad_s=np.asarray(omega_V_rad_s, dtype=float).copy(), flags=flags,
            delta_yaw_rad=float(heading_ned_rad), delta_yaw_velocity_rad_s=float(heading_rate_rad_s),
        )
