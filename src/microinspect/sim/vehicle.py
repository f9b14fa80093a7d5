"""Quadrotor parameters, rotor layout and thrust allocation (the mixer) of the simulated X500-like drone.

Frames (shared by everything in ``microinspect.sim``):

* **W**: MuJoCo's world: x, y horizontal, z **up**, gravity along -z.
* **B**: the drone body as MuJoCo sees it: **FLU** (x forward, y left, z up), origin at the centre of mass.
  (ARCHITECTURE.md's B is PX4's FRD; inside ``sim/`` the body is FLU and the conversion to NED/FRD happens only
  at the MAVLink endpoint.)

Rotors follow PX4's quad-X numbering, 0-based: 0 front-right, 1 rear-left, 2 front-left, 3 rear-right, at
+-45 / +-135 deg from the forward axis. Rotors 0 and 1 spin counter-clockwise seen from above (angular velocity
along +z_B, ``rotor_spin = +1``), rotors 2 and 3 clockwise (``-1``). A rotor's drag torque on the body opposes its
spin: ``tau_z = -rotor_spin * yaw_moment_coeff_m * thrust``. Each rotor pushes along +z_B at its position.

Units: N, N m, kg, m, s. Nothing here imports MuJoCo: the simulator places the rotor sites at
:attr:`QuadParams.rotor_positions_B` and applies the thrusts there (for example with ``<motor site=...>``
actuators whose 6-D gear is :func:`actuator_gear`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from microinspect.errors import InputError

GRAVITY_MPS2 = 9.80665

#: Rotor azimuths (rad, counter-clockwise from the forward axis about +z_B) in PX4 quad-X order.
_ROTOR_AZIMUTH_RAD = (-math.pi / 4, 3 * math.pi / 4, math.pi / 4, -3 * math.pi / 4)
_ROTOR_SPIN = (1.0, 1.0, -1.0, -1.0)


@dataclass(frozen=True)
class QuadParams:
    """Physical parameters of an X500-like quadrotor (body frame FLU).

    The defaults give a 2.0 kg vehicle with 0.25 m arms (centre to rotor) whose rotors each lift at most 16 N, so
    hover needs 30.6 % of full thrust (thrust-to-weight 3.3), like a loaded X500.

    Attributes:
        mass_kg: total mass.
        arm_m: distance from the centre of mass to each rotor axis, in the x-y plane.
        inertia_diag_kgm2: principal inertia (Ixx, Iyy, Izz) about the FLU body axes.
        max_rotor_thrust_N: the most one rotor can push.
        min_rotor_thrust_N: idle thrust of a spinning rotor (0 allows the full range).
        yaw_moment_coeff_m: drag torque per newton of thrust (km), N m / N.
        motor_time_constant_s: first-order lag of a rotor's thrust behind its command; 0 means instantaneous.
        rotor_height_m: height of the rotor discs above the centre of mass (moves the sites, not the torques,
            since each thrust is along z_B).
        gravity_mps2: magnitude of gravity (acts along -z_W).
    """

    mass_kg: float = 2.0
    arm_m: float = 0.25
    inertia_diag_kgm2: tuple[float, float, float] = (0.022, 0.022, 0.04)
    max_rotor_thrust_N: float = 16.0
    min_rotor_thrust_N: float = 0.0
    yaw_moment_coeff_m: float = 0.016
    motor_time_constant_s: float = 0.02
    rotor_height_m: float = 0.0
    gravity_mps2: float = GRAVITY_MPS2
    _A: np.ndarray = field(init=False, repr=False, compare=False)
    _A_inv: np.ndarray = field(init=False, repr=False, compare=False)
    _A_rows: tuple = field(init=False, repr=False, compare=False)
    _A_inv_rows: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        for name in ("mass_kg", "arm_m", "max_rotor_thrust_N", "gravity_mps2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise InputError(f"QuadParams.{name} must be a positive finite number, got {value!r}")
        inertia = tuple(float(v) for v in self.inertia_diag_kgm2)
        if len(inertia) != 3 or not all(math.isfinite(v) and v > 0 for v in inertia):
            raise InputError(
                f"QuadParams.inertia_diag_kgm2 must be three positive numbers (Ixx, Iyy, Izz), got {self.inertia_diag_kgm2!r}"
            )
        object.__setattr__(self, "inertia_diag_kgm2", inertia)
        if not (0.0 <= self.min_rotor_thrust_N < self.max_rotor_thrust_N):
            raise InputError(
                "QuadParams.min_rotor_thrust_N must lie in [0, max_rotor_thrust_N), "
                f"got {self.min_rotor_thrust_N!r} with max {self.max_rotor_thrust_N!r}"
            )
        if not (self.yaw_moment_coeff_m > 0 and self.motor_time_constant_s >= 0):
            raise InputError(
                "QuadParams.yaw_moment_coeff_m must be > 0 and motor_time_constant_s >= 0, "
                f"got {self.yaw_moment_coeff_m!r} and {self.motor_time_constant_s!r}"
            )
        if 4 * self.max_rotor_thrust_N <= self.mass_kg * self.gravity_mps2:
            raise InputError(
                f"QuadParams cannot hover: 4 x max_rotor_thrust_N = {4 * self.max_rotor_thrust_N} N does not exceed "
                f"the weight {self.mass_kg * self.gravity_mps2:.2f} N; raise max_rotor_thrust_N"
            )
        A = _allocation_matrix(self)
        A.setflags(write=False)
        A_inv = np.linalg.inv(A)
        A_inv.setflags(write=False)
        object.__setattr__(self, "_A", A)
        object.__setattr__(self, "_A_inv", A_inv)
        # Nested tuples for the float hot path (indexing numpy scalars one by one is slow).
        object.__setattr__(self, "_A_rows", tuple(tuple(float(v) for v in row) for row in A))
        object.__setattr__(self, "_A_inv_rows", tuple(tuple(float(v) for v in row) for row in A_inv))

    @property
    def weight_N(self) -> float:
        """The vehicle's weight m g (N)."""
        return self.mass_kg * self.gravity_mps2

    @property
    def hover_thrust_per_rotor_N(self) -> float:
        """Thrust each rotor gives in hover (N)."""
        return self.weight_N / 4.0

    @property
    def hover_throttle(self) -> float:
        """Hover thrust as a fraction of a rotor's maximum (0.306 with the defaults)."""
        return self.hover_thrust_per_rotor_N / self.max_rotor_thrust_N

    @property
    def inertia_B(self) -> np.ndarray:
        """Inertia tensor (3, 3) about the centre of mass in the FLU body frame (kg m^2)."""
        return np.diag(self.inertia_diag_kgm2)

    @property
    def rotor_positions_B(self) -> np.ndarray:
        """Rotor centres (4, 3) in the FLU body frame (m), PX4 quad-X order (FR, RL, FL, RR)."""
        return np.array(
            [[self.arm_m * math.cos(a), self.arm_m * math.sin(a), self.rotor_height_m] for a in _ROTOR_AZIMUTH_RAD]
        )

    @property
    def rotor_spin(self) -> np.ndarray:
        """Spin direction (4,) of each rotor about +z_B: +1 counter-clockwise seen from above, -1 clockwise."""
        return np.array(_ROTOR_SPIN)


def mixer(params: QuadParams) -> np.ndarray:
    """The allocation matrix (4, 4) mapping rotor thrusts (N) to the body wrench.

    ``[T, tau_x, tau_y, tau_z] = mixer(params) @ thrusts``: collective thrust T (N) along +z_B and torques (N m)
    about the FLU body axes at the centre of mass.

    >>> A = mixer(QuadParams())
    >>> (np.round(A @ np.full(4, 5.0), 9) + 0.0).tolist()  # equal thrusts: pure lift, no torque
    [20.0, 0.0, 0.0, 0.0]
    """
    return params._A


def mixer_inverse(params: QuadParams) -> np.ndarray:
    """The inverse (4, 4) of :func:`mixer`: rotor thrusts (N) from ``[T, tau_x, tau_y, tau_z]``, no saturation."""
    return params._A_inv


def _allocation_matrix(params: QuadParams) -> np.ndarray:
    r = np.array([[params.arm_m * math.cos(a), params.arm_m * math.sin(a)] for a in _ROTOR_AZIMUTH_RAD])
    spin = np.array(_ROTOR_SPIN)
    # Thrust f along +z_B at (x, y): torque r x f = (y f, -x f, 0); drag torque opposes the spin.
    return np.vstack([np.ones(4), r[:, 1], -r[:, 0], -spin * params.yaw_moment_coeff_m])


def actuator_gear(params: QuadParams) -> np.ndarray:
    """6-D gear (4, 6) per rotor for MuJoCo site actuators: force (0, 0, 1) and torque (0, 0, -spin km) per newton.

    With ``<motor site="rotor_i" gear="..."/>`` and ctrl = thrust (N), MuJoCo applies the thrust along the site's
    z axis and the rotor's drag torque about it (site frames aligned with the body).
    """
    gear = np.zeros((4, 6))
    gear[:, 2] = 1.0
    gear[:, 5] = -np.array(_ROTOR_SPIN) * params.yaw_moment_coeff_m
    return gear


@dataclass(frozen=True)
class AllocationResult:
    """What :func:`allocate` did.

    Attributes:
        thrusts_N: rotor thrusts (4,) within [min, max], PX4 quad-X order.
        wrench: the wrench (4,) those thrusts produce, ``[T, tau_x, tau_y, tau_z]`` (N, N m, body FLU).
        saturated: True when the requested wrench could not be produced exactly.
        roll_pitch_scale: factor (0..1] applied to the roll/pitch torque (1 = full authority kept).
        yaw_scale: factor [0..1] applied to the yaw torque.
    """

    thrusts_N: np.ndarray
    wrench: np.ndarray
    saturated: bool
    roll_pitch_scale: float
    yaw_scale: float


def allocate(params: QuadParams, wrench) -> AllocationResult:
    """Rotor thrusts for a desired body wrench, with PX4-like desaturation priorities.

    Priorities, highest first: roll/pitch torque (scaled as a whole only if it alone exceeds the thrust range),
    collective thrust (clipped to what leaves room for the roll/pitch torque: attitude authority is kept, the
    vehicle climbs or sinks a little rather than flips), then yaw torque (scaled down to fit).

    Args:
        params: vehicle parameters.
        wrench: (4,) ``[T, tau_x, tau_y, tau_z]``: collective thrust (N, along +z_B) and torques (N m, FLU body).

    Returns:
        :class:`AllocationResult`.
    """
    w = np.asarray(wrench, dtype=float)
    if w.shape != (4,) or not np.all(np.isfinite(w)):
        raise InputError(f"allocate expects a finite wrench of shape (4,) [T, tau_x, tau_y, tau_z], got {w!r}")
    return _allocate(params, float(w[0]), float(w[1]), float(w[2]), float(w[3]))


def _allocate(params: QuadParams, T: float, tx: float, ty: float, tz: float) -> AllocationResult:
    f, c, rp_scale, yaw_scale = _allocate_floats(params, T, tx, ty, tz)
    A = params._A_rows
    produced = np.array([A[r][0] * f[0] + A[r][1] * f[1] + A[r][2] * f[2] + A[r][3] * f[3] for r in range(4)])
    saturated = rp_scale < 1.0 or yaw_scale < 1.0 or abs(c * 4.0 - T) > 1e-9
    return AllocationResult(np.array(f), produced, saturated, rp_scale, yaw_scale)


def _allocate_floats(params: QuadParams, T: float, tx: float, ty: float, tz: float):
    """The mixer on plain floats (the hot path, every control step): rotor thrusts [4], the collective per rotor
    and the roll/pitch and yaw scales (see :func:`allocate`)."""
    # Unrolled over the four rotors; the clamps are min(max(x, lo), hi) written out (same results).
    (_, a01, a02, a03), (_, a11, a12, a13), (_, a21, a22, a23), (_, a31, a32, a33) = params._A_inv_rows
    lo, hi = params.min_rotor_thrust_N, params.max_rotor_thrust_N
    span = hi - lo
    r0, r1, r2, r3 = a01 * tx + a02 * ty, a11 * tx + a12 * ty, a21 * tx + a22 * ty, a31 * tx + a32 * ty
    yw = (a03 * tz, a13 * tz, a23 * tz, a33 * tz)
    rp_scale = 1.0
    rp_spread = max(r0, r1, r2, r3) - min(r0, r1, r2, r3)
    if rp_spread > span:
        rp_scale = span / rp_spread
        r0, r1, r2, r3 = r0 * rp_scale, r1 * rp_scale, r2 * rp_scale, r3 * rp_scale
    # Collective per rotor, clipped so that the roll/pitch differential fits inside [lo, hi].
    c_lo, c_hi = lo - min(r0, r1, r2, r3), hi - max(r0, r1, r2, r3)
    c = T / 4.0
    if c_lo > c:
        c = c_lo
    if c_hi < c:
        c = c_hi
    base = (c + r0, c + r1, c + r2, c + r3)
    # Largest yaw fraction s in [0, 1] keeping every rotor within bounds.
    yaw_scale = 1.0
    for b, y in zip(base, yw):
        if y > 0.0 and b + y > hi:
            yaw_scale = min(yaw_scale, (hi - b) / y)
        elif y < 0.0 and b + y < lo:
            yaw_scale = min(yaw_scale, (lo - b) / y)
    yaw_scale = max(yaw_scale, 0.0)
    f = []
    for b, y in zip(base, yw):
        v = b + yaw_scale * y
        if lo > v:
            v = lo
        if hi < v:
            v = hi
        f.append(v)
    return f, c, rp_scale, yaw_scale


class RotorDynamics:
    """First-order lag of the rotor thrusts behind their commands (time constant ``params.motor_time_constant_s``).

    Optional: the simulator may instead use MuJoCo's actuator filter dynamics with the same time constant.
    The update is the exact discretisation ``f += (1 - exp(-dt / tau)) (cmd - f)``, stable for any dt.
    """

    def __init__(self, params: QuadParams):
        self.params = params
        self._f = np.full(4, params.hover_thrust_per_rotor_N)

    def reset(self, thrusts_N=None) -> None:
        """Set the current thrusts (4,) (N); hover thrust when None."""
        if thrusts_N is None:
            self._f = np.full(4, self.params.hover_thrust_per_rotor_N)
        else:
            f = np.asarray(thrusts_N, dtype=float)
            if f.shape != (4,):
                raise InputError(f"RotorDynamics.reset expects thrusts of shape (4,), got shape {f.shape}")
            self._f = f.copy()

    @property
    def thrusts_N(self) -> np.ndarray:
        """Current rotor thrusts (4,) (N)."""
        return self._f.copy()

    def step(self, command_N, dt: float) -> np.ndarray:
        """Advance by ``dt`` seconds towards ``command_N`` (4,) and return the new thrusts (4,) (N)."""
        cmd = np.clip(np.asarray(command_N, dtype=float), self.params.min_rotor_thrust_N, self.params.max_rotor_thrust_N)
        tau = self.params.motor_time_constant_s
        if tau <= 0.0:
            self._f = cmd.copy()
        else:
            self._f = self._f + (1.0 - math.exp(-dt / tau)) * (cmd - self._f)
        return self._f.copy()


class RigidBodyModel:
    """A minimal rigid-body quadrotor (no MuJoCo): a reference for tests, benches and cross-checks.

    Translational motion in W (z up, gravity -z) and rotational motion in B (FLU), semi-implicit Euler: the
    velocities are updated first and the new velocities move the pose. Rotor thrusts pass through
    :class:`RotorDynamics` (the motor lag) and :func:`mixer`. An external force (3,) in W acts at the centre of mass.

    Attributes (all read/write numpy arrays):
        pos_W (3,), vel_W (3,), quat_wxyz (4,) of ``W_R_B``, omega_B (3,), acc_W (3,) (last linear acceleration,
        what an ideal IMU plus attitude gives: specific force rotated to W plus gravity).
    """

    def __init__(self, params: QuadParams, pos_W=(0.0, 0.0, 0.0), yaw_rad: float = 0.0):
        self.params = params
        self.rotors = RotorDynamics(params)
        self.reset(pos_W, yaw_rad)

    def reset(self, pos_W=(0.0, 0.0, 0.0), yaw_rad: float = 0.0) -> None:
        """Put the vehicle at rest at ``pos_W`` (3,), level, heading ``yaw_rad`` (about +z_W), rotors at hover."""
        self.pos_W = np.array(pos_W, dtype=float)
        self.vel_W = np.zeros(3)
        self.quat_wxyz = np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)])
        self.omega_B = np.zeros(3)
        self.acc_W = np.zeros(3)
        self.rotors.reset()

    @property
    def W_R_B(self) -> np.ndarray:
        """Rotation (3, 3) from the FLU body to W."""
        w, x, y, z = self.quat_wxyz
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )

    def step(self, thrust_cmd_N, dt: float, force_W=None, torque_B=None) -> None:
        """Advance ``dt`` seconds with rotor thrust commands (4,) (N), an optional force (3,) in W and torque (3,) in B."""
        p = self.params
        f = self.rotors.step(thrust_cmd_N, dt)
        wrench = p._A @ f
        R = self.W_R_B
        F_W = R[:, 2] * wrench[0] - np.array([0.0, 0.0, p.mass_kg * p.gravity_mps2])
        if force_W is not None:
            F_W = F_W + np.asarray(force_W, dtype=float)
        self.acc_W = F_W / p.mass_kg
        J = np.array(p.inertia_diag_kgm2)
        tau = wrench[1:] if torque_B is None else wrench[1:] + np.asarray(torque_B, dtype=float)
        w = self.omega_B
        Jw = J * w
        # omega x J omega, written out (np.cross costs ~20 us on 3-vectors).
        gyro = np.array([w[1] * Jw[2] - w[2] * Jw[1], w[2] * Jw[0] - w[0] * Jw[2], w[0] * Jw[1] - w[1] * Jw[0]])
        self.omega_B = w + dt * (tau - gyro) / J
        self.vel_W = self.vel_W + dt * self.acc_W
        self.pos_W = self.pos_W + dt * self.vel_W
        # Body-rate rotation: q <- q (x) exp(omega dt / 2), exact for a constant rate over the step.
        ang = float(np.linalg.norm(self.omega_B)) * dt
        if ang > 0.0:
            ax = self.omega_B * dt / ang
            dq = np.array([math.cos(ang / 2), *(math.sin(ang / 2) * ax)])
            q = self.quat_wxyz
            qn = np.array(
                [
                    q[0] * dq[0] - q[1] * dq[1] - q[2] * dq[2] - q[3] * dq[3],
                    q[0] * dq[1] + q[1] * dq[0] + q[2] * dq[3] - q[3] * dq[2],
                    q[0] * dq[2] - q[1] * dq[3] + q[2] * dq[0] + q[3] * dq[1],
                    q[0] * dq[3] + q[1] * dq[2] - q[2] * dq[1] + q[3] * dq[0],
                ]
            )
            self.quat_wxyz = qn / np.linalg.norm(qn)
