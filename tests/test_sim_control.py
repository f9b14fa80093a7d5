"""Vehicle parameters, mixer and the cascaded controller, flown on the numpy rigid-body model (no MuJoCo)."""

from __future__ import annotations

import doctest
import math

import numpy as np
import pytest

from microinspect.errors import InputError
from microinspect.sim.control import (
    ControlGains,
    PositionController,
    VehicleState,
    tilt_angle_rad,
    yaw_angle_rad,
    yaw_quat_wxyz,
)
from microinspect.sim.vehicle import (
    QuadParams,
    RigidBodyModel,
    RotorDynamics,
    actuator_gear,
    allocate,
    mixer,
    mixer_inverse,
)

DT = 0.004
#: The two loop timings: one physics step per control step at 4 ms (the paper's Gazebo step), and the simulator's
#: default, control at 120 Hz over four 1/480 s physics steps (zero-order hold).
RATES = [pytest.param(DT, 1, id="4ms"), pytest.param(1 / 120, 4, id="120Hz-zoh")]


def fly(params, ctrl, body, setpoint, yaw_sp, seconds, dt=DT, force_W=None, substeps=1):
    """Close the loop with perfect estimates; returns time series of position, speed, tilt, yaw, thrusts."""
    n = int(round(seconds / dt))
    log = {k: [] for k in ("pos", "vel", "tilt", "yaw", "thrust")}
    for k in range(n):
        est = VehicleState(body.pos_W, body.vel_W, body.quat_wxyz, body.omega_B)
        f = ctrl.update(est, setpoint, yaw_sp, dt)
        for _ in range(substeps):
            body.step(f, dt / substeps, force_W=None if force_W is None else force_W(k * dt))
        log["pos"].append(body.pos_W.copy())
        log["vel"].append(body.vel_W.copy())
        log["tilt"].append(tilt_angle_rad(body.quat_wxyz))
        log["yaw"].append(yaw_angle_rad(body.quat_wxyz))
        log["thrust"].append(f.copy())
    return {k: np.array(v) for k, v in log.items()}


# --- vehicle and mixer -------------------------------------------------------------------------------------------


def test_params_hover_throttle_in_x500_range():
    p = QuadParams()
    assert 0.25 <= p.hover_throttle <= 0.35
    assert p.rotor_positions_B.shape == (4, 3)
    np.testing.assert_allclose(np.hypot(p.rotor_positions_B[:, 0], p.rotor_positions_B[:, 1]), p.arm_m)
    # X configuration: every rotor at +-45 / +-135 deg from the forward axis.
    az = np.degrees(np.arctan2(p.rotor_positions_B[:, 1], p.rotor_positions_B[:, 0]))
    np.testing.assert_allclose(np.sort(np.abs(az)), [45, 45, 135, 135])
    assert sorted(p.rotor_spin.tolist()) == [-1, -1, 1, 1]


def test_mixer_maps_thrusts_to_wrench_by_lever_arms():
    p = QuadParams()
    A = mixer(p)
    rng = np.random.default_rng(3)
    f = rng.uniform(0, p.max_rotor_thrust_N, 4)
    r = p.rotor_positions_B
    # Independent computation: sum of r x (0, 0, f) plus the drag torques opposing each spin.
    tau = sum(np.cross(r[i], [0, 0, f[i]]) for i in range(4)) + np.array(
        [0, 0, -np.sum(p.rotor_spin * p.yaw_moment_coeff_m * f)]
    )
    np.testing.assert_allclose(A @ f, [f.sum(), *tau], atol=1e-12)
    np.testing.assert_allclose(mixer_inverse(p) @ A, np.eye(4), atol=1e-12)
    gear = actuator_gear(p)
    np.testing.assert_allclose(gear[:, 5] * f, -p.rotor_spin * p.yaw_moment_coeff_m * f)


def test_rotor_sense_roll_pitch_yaw():
    p = QuadParams()
    front = p.rotor_positions_B[:, 0] > 0
    left = p.rotor_positions_B[:, 1] > 0
    f = np.full(4, 5.0)
    # More thrust on the left lifts the left side: a roll to the right, +tau_x about the forward axis (FLU).
    assert (mixer(p) @ (f + 1.0 * left))[1] > 0
    # More thrust at the front pitches nose up: about +y in FLU that is a negative torque.
    assert (mixer(p) @ (f + 1.0 * front))[2] < 0
    # Speeding up the clockwise rotors (spin -1) yaws the body counter-clockwise (+z).
    assert (mixer(p) @ (f + 1.0 * (p.rotor_spin < 0)))[3] > 0


def test_allocate_exact_when_feasible():
    p = QuadParams()
    w = np.array([p.weight_N, 0.3, -0.2, 0.05])
    res = allocate(p, w)
    assert not res.saturated
    np.testing.assert_allclose(res.wrench, w, atol=1e-9)


def test_allocate_keeps_roll_pitch_clips_collective_then_yaw():
    p = QuadParams()
    # Near-full collective with a strong roll torque: collective is lowered, roll kept exactly.
    res = allocate(p, [4 * p.max_rotor_thrust_N, 2.0, 0.0, 0.0])
    assert res.saturated
    np.testing.assert_allclose(res.wrench[1:3], [2.0, 0.0], atol=1e-9)
    assert res.wrench[0] < 4 * p.max_rotor_thrust_N
    assert np.all(res.thrusts_N <= p.max_rotor_thrust_N + 1e-12) and np.all(res.thrusts_N >= 0)
    # Huge yaw request at hover: roll/pitch untouched, yaw scaled down.
    res = allocate(p, [p.weight_N, 0.5, 0.5, 10.0])
    np.testing.assert_allclose(res.wrench[1:3], [0.5, 0.5], atol=1e-9)
    assert 0 < res.yaw_scale < 1 and 0 < res.wrench[3] < 10.0
    # Impossible roll/pitch alone: scaled as a whole, direction kept.
    res = allocate(p, [p.weight_N, 40.0, 20.0, 0.0])
    assert res.roll_pitch_scale < 1
    np.testing.assert_allclose(res.wrench[2] / res.wrench[1], 0.5, rtol=1e-9)


def test_bad_inputs_raise():
    with pytest.raises(InputError, match="cannot hover"):
        QuadParams(max_rotor_thrust_N=4.0)
    with pytest.raises(InputError, match="inertia"):
        QuadParams(inertia_diag_kgm2=(0.02, -1, 0.04))
    with pytest.raises(InputError, match="shape \\(4,\\)"):
        allocate(QuadParams(), [1.0, 2.0])
    with pytest.raises(InputError, match="tilt_limit_deg"):
        PositionController(QuadParams(), tilt_limit_deg=95)
    with pytest.raises(InputError, match="quat_wxyz"):
        VehicleState(np.zeros(3), np.zeros(3), np.zeros(4), np.zeros(3))
    with pytest.raises(InputError, match="dt"):
        PositionController(QuadParams()).update(VehicleState.hover_at([0, 0, 1]), [0, 0, 1], 0.0, 0.0)
    with pytest.raises(InputError, match="ControlGains"):
        ControlGains(vel_xy_p=-1.0)


def test_rotor_dynamics_first_order_lag():
    p = QuadParams()
    rd = RotorDynamics(p)
    rd.reset(np.zeros(4))
    tau = p.motor_time_constant_s
    for _ in range(int(round(tau / 0.001))):
        f = rd.step(np.full(4, 10.0), 0.001)
    np.testing.assert_allclose(f, 10.0 * (1 - math.exp(-1)), rtol=1e-6)


# --- closed loop -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dt, substeps", RATES)
def test_hover_holds_within_1cm(dt, substeps):
    p = QuadParams()
    body = RigidBodyModel(p, [1.0, -2.0, 3.0], yaw_rad=0.4)
    ctrl = PositionController(p)
    sp = np.array([1.0, -2.0, 3.0])
    log = fly(p, ctrl, body, sp, 0.4, 5.0, dt=dt, substeps=substeps)
    err = np.linalg.norm(log["pos"] - sp, axis=1)
    assert err.max() < 0.01
    np.testing.assert_allclose(log["thrust"][-1], p.hover_thrust_per_rotor_N, rtol=1e-3)


def test_hover_rejects_constant_wind_force_with_integrator():
    p = QuadParams()
    body = RigidBodyModel(p, [0.0, 0.0, 2.0])
    ctrl = PositionController(p)
    sp = np.array([0.0, 0.0, 2.0])
    log = fly(p, ctrl, body, sp, 0.0, 40.0, force_W=lambda t: np.array([1.5, -1.0, 0.5]))
    # A proportional-only loop would sit 0.3-0.6 m downwind; the integrators bring it back.
    assert np.linalg.norm(log["pos"][-1] - sp) < 0.02


@pytest.mark.parametrize("dt, substeps", RATES)
@pytest.mark.parametrize("target", [(2.0, 0.0, 2.0), (0.0, -2.0, 2.0), (-1.2, 1.6, 2.0), (8.0, 0.0, 2.0)])
def test_step_settles_within_speed_and_tilt_limits(target, dt, substeps):
    p = QuadParams()
    body = RigidBodyModel(p, [0.0, 0.0, 2.0])
    ctrl = PositionController(p, tilt_limit_deg=30.0, vel_limit_mps=1.0)
    sp = np.array(target)
    dist = np.linalg.norm(sp - body.pos_W)
    log = fly(p, ctrl, body, sp, 0.0, dist / 1.0 + 8.0, dt=dt, substeps=substeps)
    speed_xy = np.hypot(log["vel"][:, 0], log["vel"][:, 1])
    assert speed_xy.max() <= 1.0 * 1.01  # the limit, within 1 % of discrete-time tracking
    assert speed_xy.max() > 0.9  # and it does use the allowed speed (8 m step) or nearly (2 m)
    assert np.degrees(log["tilt"].max()) <= 30.0
    assert np.linalg.norm(log["pos"][-1] - sp) < 0.01
    # Overshoot along the step direction stays small.
    u = (sp - np.array([0, 0, 2.0])) / dist
    along = (log["pos"] - np.array([0, 0, 2.0])) @ u
    assert along.max() < dist + 0.03


def test_vertical_step_respects_vertical_limit():
    p = QuadParams()
    body = RigidBodyModel(p, [0.0, 0.0, 1.0])
    ctrl = PositionController(p, vel_limit_z_mps=1.0)
    log = fly(p, ctrl, body, np.array([0.0, 0.0, 4.0]), 0.0, 9.0)
    assert np.abs(log["vel"][:, 2]).max() <= 1.01
    assert abs(log["pos"][-1, 2] - 4.0) < 0.01


def test_yaw_step_turns_and_holds_position():
    p = QuadParams()
    body = RigidBodyModel(p, [0.0, 0.0, 2.0])
    ctrl = PositionController(p)
    sp = np.array([0.0, 0.0, 2.0])
    log = fly(p, ctrl, body, sp, math.radians(120.0), 8.0)
    yaw_err = math.remainder(log["yaw"][-1] - math.radians(120.0), 2 * math.pi)
    assert abs(yaw_err) < math.radians(0.5)
    assert np.linalg.norm(log["pos"] - sp, axis=1).max() < 0.05
    # The yaw rate limit holds: 120 deg at <= 60 deg/s takes at least 2 s.
    i_half = np.argmax(np.abs(np.array(log["yaw"])) > math.radians(60.0))
    assert i_half * DT > 0.9


def test_yaw_wraps_the_short_way():
    p = QuadParams()
    body = RigidBodyModel(p, [0.0, 0.0, 2.0], yaw_rad=math.radians(170.0))
    ctrl = PositionController(p)
    log = fly(p, ctrl, body, np.array([0.0, 0.0, 2.0]), math.radians(-170.0), 3.0)
    # 20 deg through +-180, not 340 deg the long way round.
    assert abs(math.remainder(log["yaw"][-1] - math.radians(-170.0), 2 * math.pi)) < math.radians(1.0)
    assert np.all(np.abs(log["yaw"]) > math.radians(150.0))


@pytest.mark.parametrize("dt, substeps", RATES)
def test_saturation_does_not_flip(dt, substeps):
    p = QuadParams()
    ctrl = PositionController(p)
    # Start upset: 60 deg roll, spinning, falling, with a far setpoint demanding everything at once.
    body = RigidBodyModel(p, [0.0, 0.0, 10.0])
    body.quat_wxyz = np.array([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0, 0.0])
    body.omega_B = np.array([3.0, -2.0, 4.0])
    body.vel_W = np.array([2.0, 0.0, -3.0])
    log = fly(p, ctrl, body, np.array([50.0, -50.0, 30.0]), 2.5, 6.0, dt=dt, substeps=substeps)
    assert np.degrees(log["tilt"].max()) < 90.0
    assert np.degrees(log["tilt"][int(1.0 / dt):].max()) <= 30.5  # back inside the tilt limit after 1 s
    assert np.all(log["thrust"] <= p.max_rotor_thrust_N + 1e-12) and np.all(log["thrust"] >= 0)
    assert log["pos"][:, 2].min() > 5.0  # it caught the fall


def test_controller_reset_forgets_integrators():
    p = QuadParams()
    body = RigidBodyModel(p, [0.0, 0.0, 2.0])
    ctrl = PositionController(p)
    fly(p, ctrl, body, np.array([0.0, 0.0, 2.0]), 0.0, 5.0, force_W=lambda t: np.array([2.0, 0.0, 0.0]))
    est = VehicleState.hover_at([0.0, 0.0, 2.0])
    charged = ctrl.update(est, np.array([0.0, 0.0, 2.0]), 0.0, DT)
    ctrl.reset()
    fresh = ctrl.update(est, np.array([0.0, 0.0, 2.0]), 0.0, DT)
    assert not np.allclose(charged, fresh)
    np.testing.assert_allclose(fresh, p.hover_thrust_per_rotor_N, rtol=1e-9)


def test_heavier_plant_than_tuned_still_settles():
    """The simulator's vehicle carries a gimbal: 10-30 % more roll/pitch inertia than QuadParams says."""
    p = QuadParams()
    heavy = QuadParams(inertia_diag_kgm2=(0.029, 0.029, 0.046), motor_time_constant_s=0.03)
    body = RigidBodyModel(heavy, [0.0, 0.0, 2.0])
    log = fly(p, PositionController(p), body, np.array([2.0, 1.0, 2.5]), 1.0, 10.0, dt=1 / 120, substeps=4)
    assert np.linalg.norm(log["pos"][-1] - [2.0, 1.0, 2.5]) < 0.01
    assert np.hypot(log["vel"][:, 0], log["vel"][:, 1]).max() <= 1.01
    # No sustained oscillation: the last second is quiet.
    assert np.abs(np.diff(log["tilt"][-120:])).max() < 1e-3


def test_same_inputs_same_outputs():
    p = QuadParams()
    runs = []
    for _ in range(2):
        body = RigidBodyModel(p, [0.0, 0.0, 2.0])
        runs.append(fly(p, PositionController(p), body, np.array([1.0, 1.0, 2.5]), 0.3, 2.0)["pos"])
    np.testing.assert_array_equal(runs[0], runs[1])


def test_yaw_quat_and_angles_roundtrip():
    for yaw in (-3.0, -0.5, 0.0, 1.0, 3.1):
        q = yaw_quat_wxyz(yaw)
        assert abs(yaw_angle_rad(q) - yaw) < 1e-12
        assert tilt_angle_rad(q) < 1e-7


def test_quaternion_sign_does_not_matter():
    p = QuadParams()
    q = np.array([0.9, 0.1, -0.2, 0.3])
    a = PositionController(p).update(VehicleState([0, 0, 2.0], [0.1, 0, 0], q, [0.2, 0, 0.1]), [1, 0, 2.0], 0.5, DT)
    b = PositionController(p).update(VehicleState([0, 0, 2.0], [0.1, 0, 0], -q, [0.2, 0, 0.1]), [1, 0, 2.0], 0.5, DT)
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_module_doctests():
    import microinspect.sim.control as control_mod
    import microinspect.sim.disturbance as disturbance_mod
    import microinspect.sim.vehicle as vehicle_mod

    for mod in (vehicle_mod, control_mod, disturbance_mod):
        result = doctest.testmod(mod)
        assert result.attempted > 0 and result.failed == 0, mod.__name__


def test_flight_modules_do_not_import_mujoco():
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import microinspect.sim.vehicle, microinspect.sim.control, microinspect.sim.estimator, microinspect.sim.disturbance\n"
        "assert 'mujoco' not in sys.modules, 'flight physics helpers must stay MuJoCo-free'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
