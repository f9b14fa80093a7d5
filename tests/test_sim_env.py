"""The environment: hover, GPS-noise wobble, disturbance recovery, determinism, contacts, MAVLink-style reports,
frame timing and validation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pydantic import ValidationError

pytest.importorskip("mujoco")

from microinspect.errors import ConfigError, InputError, SimError  # noqa: E402
from microinspect.geometry.frames import body_from_horizon  # noqa: E402
from microinspect.sim.config import SimConfig
from microinspect.sim.env import SimEnv, _ned_attitude
from microinspect.sim.gimbal import GimbalCommand  # noqa: E402
from microinspect.sim.observation import Command
from microinspect.sim.world import probe_scene  # noqa: E402

NO_NAV = {"nav": False}


def _env(**cfg) -> SimEnv:
    base = {"scene": "probe", "render": NO_NAV}
    base.update(cfg)
    return SimEnv(SimConfig(**base))


def _run(env: SimEnv, seconds: float, command=None):
    """Step for ``seconds``; returns the true positions (N, 3) after each step."""
    out = []
    obs = env.step(command)
    out.append(env.ground_truth().pos_W)
    while obs.t_s < seconds - 1e-9:
        obs = env.step()
        out.append(env.ground_truth().pos_W)
    return np.array(out)


def test_hover_without_gps_noise_is_steady():
    env = _env(gimbal={"mode": "lock"})
    env.reset()
    start = np.asarray(env.scene.start_position_W)
    # Slew the gimbal around while hovering: its reaction torques must not shake the drone off its spot.
    pos = _run(env, 4.0, GimbalCommand.horizon(math.radians(-60), math.radians(40)))
    pos = np.vstack([pos, _run(env, 8.0, GimbalCommand.horizon(math.radians(10), math.radians(-30)))])
    assert np.linalg.norm(pos - start, axis=1).max() < 0.02
    gt = env.ground_truth()
    assert np.all(gt.est_error_W == 0.0)
    stats = env.estimator_stats()
    assert stats["wobble_rms_m"] < 0.01 and stats["pos_err_rms_m"] == 0.0


@pytest.mark.slow
def test_gps_noise_gives_a_wobble_of_the_reported_order():
    wobble = {}
    for sigma in (0.5, 1.0):
        env = _env(gps_noise_m=sigma, seed=11)
        env.reset()
        _run(env, 40.0)
        s = env.estimator_stats()
        est_xy = float(np.hypot(*s["pos_err_std_m"][:2]))
        wob_xy = float(np.hypot(*s["wobble_std_m"][:2]))
        # The drone chases its estimate: its true wobble is of the order of the estimate error it reports.
        assert 0.4 < wob_xy / est_xy < 2.5, (sigma, wob_xy, est_xy)
        assert wob_xy > 0.05 * sigma
        wobble[sigma] = wob_xy
        assert np.linalg.norm(env.ground_truth().est_error_W) > 0.0
    assert wobble[1.0] > 1.3 * wobble[0.5]


def test_paper_disturbance_pushes_the_drone_away_and_it_recovers():
    # The paper's N_F = (-50, -100, 0) N in the navigation frame for one 4 ms step: to the left and upward.
    env = _env(disturbances=({"force_N": (-50.0, -100.0, 0.0), "frame": "nav", "start_s": 1.0, "duration_s": 0.004},))
    env.reset()
    start = np.asarray(env.scene.start_position_W)
    pos = _run(env, 8.0)
    dev = pos - start
    peak = dev[np.argmax(np.linalg.norm(dev, axis=1))]
    assert np.linalg.norm(peak) > 0.03
    assert peak[1] > 0.02 and peak[2] > 0.0  # the drone faces +x: left is +y, up is +z
    assert np.linalg.norm(dev[:25], axis=1).max() < 0.002  # nothing before the push at t = 1 s
    assert np.linalg.norm(dev[-1]) < 0.02


def test_same_seed_same_run_and_another_seed_differs():
    def run(seed):
        env = SimEnv(SimConfig(scene="probe", gps_noise_m=0.8, seed=seed, nav_rate_hz=2.0,
                               wind={"mean_mps": (1.0, 0.0, 0.0), "gust_std_mps": 0.5}))
        obs = env.reset()
        frames = [obs.nav.rgb]
        for _ in range(4):  # 2 s, a frame every step
            obs = env.step(GimbalCommand.body(0.2, -0.1))
            frames.append(obs.nav.rgb)
        gt = env.ground_truth()
        env.close()
        return gt.pos_W, gt.est_pos_W, obs.gimbal.quat_wxyz, frames

    a, b, c = run(3), run(3), run(4)
    for x, y in zip(a[:3], b[:3]):
        assert np.array_equal(x, y)
    assert all(np.array_equal(x, y) for x, y in zip(a[3], b[3]))
    assert not np.array_equal(a[0], c[0])


def test_contact_ends_the_run_as_a_failure():
    env = _env(vel_limit_mps=1.0)
    env.reset()
    obs = env.step(Command(position_W=(5.0, 0.0, 2.0)))  # straight through the wall 3 m ahead
    while not obs.terminated and obs.t_s < 10.0:
        obs = env.step()
    assert obs.collision and obs.terminated
    assert any(other == "probe_wall" for _, other in obs.info["contacts"])
    assert env.ground_truth().collided
    with pytest.raises(SimError, match="collision"):
        env.step()
    # reset starts a fresh run.
    obs = env.reset()
    assert not obs.collision and not obs.terminated


def test_vehicle_setpoint_moves_the_drone():
    env = _env()
    env.reset()
    target = (0.6, -0.4, 2.3)
    _run(env, 6.0, Command(position_W=target))
    assert np.linalg.norm(env.ground_truth().pos_W - target) < 0.05


def test_reports_speak_mavlink_while_the_vehicle_tilts():
    env = _env(gimbal={"mode": "lock"})
    env.reset()
    obs = env.step(Command(gimbal=GimbalCommand.horizon(math.radians(-20), math.radians(15)), position_W=(0.0, 1.5, 2.0)))
    max_tilt = 0.0
    for _ in range(40):
        obs = env.step()
        gt = env.ground_truth()
        att, rep = obs.attitude, obs.gimbal
        # The report converted back to body-relative with the attitude report is the true gimbal orientation.
        G_R_Gt = body_from_horizon(rep.V_R_Gt, att.roll_rad, att.pitch_rad)
        assert np.allclose(G_R_Gt, gt.G_R_Gt, atol=1e-7)
        max_tilt = max(max_tilt, math.hypot(att.roll_rad, att.pitch_rad))
        if obs.t_s > 0.5:  # slewed: the horizon attitude holds while the vehicle tilts under it
            assert abs(rep.pitch_rad - math.radians(-20)) < math.radians(0.5)
            assert abs(rep.yaw_rad - math.radians(15)) < math.radians(0.5)
            assert abs(rep.roll_rad) < math.radians(0.5)
    assert max_tilt > math.radians(3.0)
    assert math.isclose(rep.delta_yaw_rad, att.yaw_rad)
    assert rep.time_boot_ms == att.time_boot_ms == round(obs.t_s * 1000)


def test_frames_arrive_at_the_navigation_rate_with_depth_marked():
    env = SimEnv(SimConfig(scene="probe", nav_rate_hz=15.0, step_s=1 / 30, render={"max_depth_m": 2.0}),
                 scene=probe_scene(2.6))
    obs = env.reset()
    assert obs.nav is not None and obs.nav.stamp_s == 0.0
    frames = [obs.nav is not None]
    for _ in range(6):
        obs = env.step()
        frames.append(obs.nav is not None)
    assert frames == [True, False, True, False, True, False, True]
    assert obs.nav.rgb.shape == (480, 640, 3) and obs.nav.rgb.dtype == np.uint8
    assert obs.nav.depth_m.shape == (480, 640) and obs.nav.depth_m.dtype == np.float32
    # The wall is 2.44 m from the camera: beyond the 2 m range it is +inf in the observation, finite in the truth.
    assert np.isposinf(obs.nav.depth_m[240, 320])
    assert math.isclose(env.ground_truth().nav_depth_m[240, 320], 2.44, abs_tol=0.01)
    assert math.isclose(env.step_s, 1 / 30) and env.controls_per_step == 4
    env.close()


def test_true_parameters_and_model():
    env = _env(gimbal={"zero_offset_deg": (0.7, 0.2, -0.4), "rotation_centre_offset_m": (0.01, 0.0, 0.02)})
    env.reset()
    params = env.true_parameters()
    d = params.to_dict()
    json.dumps(d)
    assert np.allclose(d["zero_offset_deg"], [0.7, 0.2, -0.4])
    assert any("roll zero-offset" in n for n in params.notes)
    raw = env.true_model(fold_zero_offsets=False)
    folded = env.true_model()
    assert np.allclose(raw.G_T_N.matrix, params.G_T_N.matrix)
    assert math.isclose(math.degrees(raw.G_T_N.angle_to(folded.G_T_N)), 0.7, abs_tol=1e-9)
    assert not folded.is_ideal and _env().true_model().is_ideal


def test_configuration_errors_are_clear():
    with pytest.raises(ValidationError, match="unknown scene 'forest'"):
        SimConfig(scene="forest")
    with pytest.raises(ConfigError, match=r"scene \(--scene\): .*tree, car, trap"):
        SimConfig.build(scene="forest")
    with pytest.raises(ConfigError, match=r"gps_noise_m \(--gps-noise\)"):  # the option that sets it named
        SimConfig.build(gps_noise_m=-0.1)
    with pytest.raises(ConfigError, match="physics_dt_s"):
        SimConfig.build(physics_dt_s=0.01)
    with pytest.raises(ConfigError, match="zero_offset_deg"):
        SimConfig.build(gimbal={"zero_offset_deg": (20.0, 0.0, 0.0)})
    with pytest.raises(ConfigError, match="gps_nosie_m"):
        SimConfig.build(gps_nosie_m=0.5)
    with pytest.raises(ConfigError, match="frame"):
        SimConfig.build(disturbances=({"force_N": (1, 0, 0), "frame": "camera", "start_s": 1.0},))


def test_usage_errors_are_clear():
    env = _env()
    with pytest.raises(SimError, match="reset"):
        env.step()
    env.reset()
    with pytest.raises(InputError, match="Command"):
        env.step((0.1, 0.2))
    with pytest.raises(InputError, match="position_W"):
        env.step(Command(position_W=(1.0, 2.0)))
    with pytest.raises(InputError, match="seed"):
        env.reset(seed=-1)
    with pytest.raises(InputError, match="SimConfig"):
        SimEnv({"scene": "probe"})


def test_gimbal_angular_velocity_is_reported_in_the_vehicle_frame():
    env = _env(gimbal={"max_rate_deg_s": 90.0})
    env.reset()
    env.step(GimbalCommand.horizon(0.0, math.radians(60)))
    for _ in range(4):
        obs = env.step()
    w = obs.gimbal.angular_velocity_rad_s
    assert math.isclose(w[2], math.radians(90.0), rel_tol=0.03)  # yawing right at the slew limit
    assert abs(w[0]) < 0.01 and abs(w[1]) < 0.01
    for _ in range(30):
        obs = env.step()
    assert np.linalg.norm(obs.gimbal.angular_velocity_rad_s) < 1e-3  # settled


def _reference_step(env: SimEnv, command=None):
    """One step as the environment took it before its float path: each component through its public API and
    the contact check after every control step. For the comparison below."""
    w, d = env.world, env.world.data
    a, va = w.qadr_free, w.vadr_free
    if command is not None:
        if command.position_W is not None:
            env._sp_pos = np.asarray(command.position_W, dtype=float)
        if command.gimbal is not None:
            roll, pitch, _ = _ned_attitude(d.qpos[a + 3:a + 7].tolist())
            env._servo.command(command.gimbal, roll, pitch)
    dt, steps = env.control_dt_s, 0
    ff = env.servo_params.kv_Nms_per_rad / env.servo_params.kp_Nm_per_rad / dt
    for _ in range(env.controls_per_step):
        state = env._est.vehicle_state(d.qpos[a + 3:a + 7], d.qvel[va + 3:va + 6])
        d.ctrl[w.ctrl_rotor] = env._controller.update(state, env._sp_pos, env._sp_yaw, dt)
        roll, pitch, _ = _ned_attitude(d.qpos[a + 3:a + 7].tolist())
        target = env._servo.update(dt, roll, pitch, d.qpos[w.qadr_gimbal])
        last, env._last_target = env._last_target, target
        d.ctrl[w.ctrl_gimbal] = [target[i] + (target[i] - last[i]) * ff for i in range(3)]
        vel0 = d.qvel[va:va + 3].copy()
        w._mujoco.mj_step(w.model, d, env.config.control_decimation)
        steps += env.config.control_decimation
        env._k += 1
        vel1 = d.qvel[va:va + 3]
        env._est.step(env._k * dt, dt, d.qpos[a:a + 3], vel1, (vel1 - vel0) / dt)
        env._wobble.add(d.qpos[a:a + 3])
        contacts = w.check_contacts()
        if contacts:
            env._contacts, env._collided, env._terminated = contacts, True, True
            break
    return env._observe(physics_steps=steps)


@pytest.mark.parametrize("gps_noise", [0.0, 0.6])
def test_step_gives_the_numbers_of_the_component_apis_bit_for_bit(gps_noise):
    """The float path of step (and its skipped contact checks while the drone is provably clear) changes no
    number: the same states, reports and collision as stepping each component through its API, to the bit."""
    fast, ref = _env(gps_noise_m=gps_noise, seed=5, vel_limit_mps=2.0), _env(gps_noise_m=gps_noise, seed=5, vel_limit_mps=2.0)
    fast.reset(), ref.reset()
    skipped = []
    check = fast.world.check_contacts
    fast.world.check_contacts = lambda: skipped.append(fast._k) or check()
    for k in range(200):
        cmd = None
        if k == 0:
            cmd = Command(position_W=(0.5, 0.3, 2.2), gimbal=GimbalCommand.body(0.3, -0.2))
        if k == 40:  # then straight through the wall 3 m ahead
            cmd = Command(position_W=(5.0, 0.0, 2.0))
        a, b = fast.step(cmd), _reference_step(ref, cmd)
        for arr in ("qpos", "qvel", "ctrl"):
            assert getattr(fast.world.data, arr).tobytes() == getattr(ref.world.data, arr).tobytes(), (k, arr)
        assert a.gimbal.quat_wxyz.tobytes() == b.gimbal.quat_wxyz.tobytes() and a.attitude == b.attitude
        assert fast._est.pos_W.tobytes() == ref._est.pos_W.tobytes()
        if b.terminated:
            break
    assert a.terminated and b.terminated and a.info["contacts"] == b.info["contacts"]
    assert repr(fast.estimator_stats()) == repr(ref.estimator_stats())  # repr: NaN correlation times
    assert 0 < len(skipped) < 0.5 * fast._k  # most checks were skipped, and the last ones ran
