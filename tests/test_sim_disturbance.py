"""Force disturbances (impulse, frames) and wind gusts; the paper's push on the closed-loop drone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from microinspect.errors import InputError
from microinspect.geometry.transforms import rot_z
from microinspect.sim.control import PositionController, VehicleState
from microinspect.sim.disturbance import (
    PAPER_FORCE_N,
    DisturbanceSchedule,
    ForceDisturbance,
    Wind,
    paper_disturbance,
)
from microinspect.sim.vehicle import QuadParams, RigidBodyModel

#: Navigation camera looking along the body's forward axis: x_N = right = -y_B, y_N = down = -z_B, z_N = x_B (FLU).
B_R_N_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def impulse(dist, dt, t0=0.0, t1=2.0, **rot):
    ts = np.arange(t0, t1, dt)
    return sum(dist.force_W(t, dt=dt, **rot) for t in ts) * dt


@pytest.mark.parametrize("dt", [0.004, 0.002, 0.003, 0.0017, 0.01])
@pytest.mark.parametrize("start", [0.5, 0.5011])
def test_impulse_equals_force_times_duration_for_any_step(dt, start):
    d = ForceDisturbance((3.0, -4.0, 12.0), "world", start, 0.004)
    np.testing.assert_allclose(impulse(d, dt), np.array(d.force) * 0.004, rtol=1e-9, atol=1e-12)
    assert d.impulse_Ns == pytest.approx(13.0 * 0.004)


def test_paper_default_is_one_gazebo_step():
    d = paper_disturbance(start_s=3.0)
    assert d.frame == "nav" and d.force == PAPER_FORCE_N and d.duration_s == 0.004
    assert d.impulse_Ns == pytest.approx(math.hypot(50, 100) * 0.004)  # 0.447 N s
    long = paper_disturbance(3.0, duration_s=0.5)
    assert long.impulse_Ns == pytest.approx(math.hypot(50, 100) * 0.5)


def test_nav_frame_force_is_left_and_up():
    W_R_B = rot_z(math.radians(90.0))  # facing +y_W: left is -x_W
    W_R_N = W_R_B @ B_R_N_FORWARD
    f = paper_disturbance(0.0).force_W(0.001, W_R_N=W_R_N)
    # [-50, -100, 0] in N: 50 N to the left (-x_W here) and 100 N up (+z_W).
    np.testing.assert_allclose(f, [-50.0, 0.0, 100.0], atol=1e-12)


def test_body_and_world_frames():
    W_R_B = rot_z(math.radians(30.0))
    body = ForceDisturbance((10.0, 0.0, 0.0), "body", 0.0, 1.0)
    np.testing.assert_allclose(body.force_W(0.5, W_R_B=W_R_B), [10 * math.cos(math.pi / 6), 5.0, 0.0], atol=1e-12)
    world = ForceDisturbance((10.0, 0.0, 0.0), "world", 0.0, 1.0)
    np.testing.assert_allclose(world.force_W(0.5, W_R_B=W_R_B), [10.0, 0.0, 0.0])


def test_instant_window_is_half_open():
    d = ForceDisturbance((1.0, 0.0, 0.0), "world", 1.0, 0.5)
    assert d.force_W(0.999)[0] == 0.0 and d.force_W(1.0)[0] == 1.0 and d.force_W(1.5)[0] == 0.0


def test_schedule_sums_overlapping_disturbances():
    s = DisturbanceSchedule(
        [ForceDisturbance((0.0, 0.0, 5.0), "world", 2.0, 1.0), ForceDisturbance((1.0, 0.0, 0.0), "body", 1.0, 1.5)]
    )
    assert [d.start_s for d in s] == [1.0, 2.0]
    np.testing.assert_allclose(s.force_W(2.2, W_R_B=np.eye(3)), [1.0, 0.0, 5.0])
    np.testing.assert_allclose(s.force_W(0.5, W_R_B=np.eye(3)), 0.0)
    assert s.active(2.2) and not s.active(3.5)
    np.testing.assert_allclose(impulse(s, 0.003, t1=4.0, W_R_B=np.eye(3)), [1.5, 0.0, 5.0], rtol=1e-9)


def test_bad_disturbances_raise():
    with pytest.raises(InputError, match="frame"):
        ForceDisturbance((1.0, 0.0, 0.0), "camera")
    with pytest.raises(InputError, match="duration_s"):
        ForceDisturbance((1.0, 0.0, 0.0), "world", 0.0, 0.0)
    with pytest.raises(InputError, match="three finite"):
        ForceDisturbance((1.0, 0.0), "world")
    with pytest.raises(InputError, match="W_R_N"):
        paper_disturbance(0.0).force_W(0.001)
    with pytest.raises(InputError, match="ForceDisturbance"):
        DisturbanceSchedule([(1.0, 0.0, 0.0)])


def test_wind_gusts_have_the_stated_std_and_correlation():
    tau, dt = 1.5, 0.02
    w = Wind([3.0, 0.0, 0.0], [1.0, 0.5, 0.2], tau, np.random.default_rng(4))
    g = []
    for _ in range(60000):
        w.step(dt)
        g.append(w.gust_W)
    g = np.array(g)
    np.testing.assert_allclose(g.std(axis=0), [1.0, 0.5, 0.2], rtol=0.1)
    lag = int(tau / dt)
    rho = np.corrcoef(g[:-lag, 0], g[lag:, 0])[0, 1]
    assert rho == pytest.approx(math.exp(-1), abs=0.06)
    np.testing.assert_allclose(w.wind_W, w.mean_W + w.gust_W)


def test_wind_drag_models():
    calm = Wind([4.0, 0.0, 0.0], 0.0, 1.0, np.random.default_rng(0), drag_coeff=0.06)
    np.testing.assert_allclose(calm.force_W([0.0, 0.0, 0.0]), [0.06 * 16, 0.0, 0.0])
    np.testing.assert_allclose(calm.force_W([4.0, 0.0, 0.0]), 0.0)  # moving with the air: no drag
    lin = Wind([4.0, 0.0, 0.0], 0.0, 1.0, np.random.default_rng(0), drag_coeff=0.3, drag_model="linear")
    np.testing.assert_allclose(lin.force_W([0.0, 1.0, 0.0]), [1.2, -0.3, 0.0])
    with pytest.raises(InputError, match="drag_model"):
        Wind([0, 0, 0], 0.1, 1.0, np.random.default_rng(0), drag_model="cubic")
    with pytest.raises(InputError, match="Generator"):
        Wind([0, 0, 0], 0.1, 1.0, 7)


def test_same_seed_same_gusts():
    a = Wind([1.0, 0, 0], 0.8, 2.0, np.random.default_rng(5))
    b = Wind([1.0, 0, 0], 0.8, 2.0, np.random.default_rng(5))
    for _ in range(100):
        a.step(0.004)
        b.step(0.004)
    np.testing.assert_array_equal(a.wind_W, b.wind_W)


def test_paper_push_moves_drone_and_it_recovers():
    p = QuadParams()
    dt = 0.004
    sp = np.array([0.0, 0.0, 2.0])
    body = RigidBodyModel(p, sp)
    ctrl = PositionController(p)
    sched = DisturbanceSchedule([paper_disturbance(start_s=1.0)])
    pos, vel = [], []
    for k in range(int(12.0 / dt)):
        t = k * dt
        W_R_B = body.W_R_B
        f_ext = sched.force_W(t, W_R_B=W_R_B, W_R_N=W_R_B @ B_R_N_FORWARD, dt=dt)
        thr = ctrl.update(VehicleState(body.pos_W, body.vel_W, body.quat_wxyz, body.omega_B), sp, 0.0, dt)
        body.step(thr, dt, force_W=f_ext)
        pos.append(body.pos_W.copy())
        vel.append(body.vel_W.copy())
    pos, vel = np.array(pos), np.array(vel)
    k = int(1.0 / dt)
    # The kick: delta-v = impulse / mass, to the left (+y, yaw 0) and up.
    dv = vel[k] - vel[k - 1]
    np.testing.assert_allclose(dv[1:], np.array([50.0, 100.0]) * 0.004 / p.mass_kg, rtol=0.05)
    dev = np.linalg.norm(pos - sp, axis=1)
    assert dev.max() > 0.03  # it was pushed
    assert dev[-1] < 0.01  # and it came back
