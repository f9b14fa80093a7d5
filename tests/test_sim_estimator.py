"""GPS + IMU estimator: exactness at sigma 0, error spread growing with sigma, determinism, closed-loop wobble."""

from __future__ import annotations

import math

import numpy as np
import pytest

from microinspect.errors import InputError
from microinspect.sim.control import PositionController
from microinspect.sim.estimator import GpsImuEstimator, ImuNoise, correlation_time_s
from microinspect.sim.vehicle import QuadParams, RigidBodyModel

DT = 0.004
HOVER = np.array([0.5, -1.0, 2.0])
ZERO = np.zeros(3)


def run_hover_truth(est: GpsImuEstimator, seconds: float, dt: float = DT) -> np.ndarray:
    est.reset(HOVER, dt=dt)
    out = []
    for k in range(1, int(round(seconds / dt)) + 1):
        est.step(k * dt, dt, HOVER, ZERO, ZERO)
        out.append(est.pos_W)
    return np.array(out)


def test_sigma_zero_is_exact_along_a_moving_truth():
    est = GpsImuEstimator(0.0, np.random.default_rng(0))
    est.reset([0.0, 0.0, 1.0])
    for k in range(1, 500):
        t = k * DT
        pos = np.array([math.sin(t), math.cos(2 * t), 1.0 + 0.1 * t])
        vel = np.array([math.cos(t), -2 * math.sin(2 * t), 0.1])
        acc = np.array([-math.sin(t), -4 * math.cos(2 * t), 0.0])
        est.step(t, DT, pos, vel, acc)
        np.testing.assert_array_equal(est.pos_W, pos)
        np.testing.assert_array_equal(est.vel_W, vel)
    s = est.stats()
    assert s["pos_err_rms_m"] == 0.0 and s["pos_err_std_m"] == [0.0, 0.0, 0.0]


def test_error_spread_positive_grows_with_sigma_and_stays_a_fraction_of_it():
    stds, corr = [], []
    for sigma in (0.25, 0.5, 1.0):
        est = GpsImuEstimator(sigma, np.random.default_rng(7))
        run_hover_truth(est, 80.0)
        s = est.stats()
        std = np.array(s["pos_err_std_m"])
        assert np.all(std > 0)
        # Fused with the IMU the estimate is much better than one fix, but nowhere near exact.
        assert np.all(std < 0.5 * sigma) and np.all(std > 0.1 * sigma)
        # The filter's own steady-state prediction agrees with the measured spread (a consistent filter).
        predicted = np.sqrt(est.steady_state_covariance(DT)[:, 0, 0])
        np.testing.assert_allclose(std, predicted, rtol=0.35)
        stds.append(std.mean())
        corr.append(np.mean(s["pos_err_corr_time_s"]))
    assert stds[0] < stds[1] < stds[2]
    # Correlated over seconds (the drone drifts, not jitters), longer for larger sigma (lower filter bandwidth).
    assert all(c > 0.5 for c in corr) and corr[0] < corr[2]


def test_same_seed_same_sequence_other_seed_differs():
    a = run_hover_truth(GpsImuEstimator(0.5, np.random.default_rng(11)), 5.0)
    b = run_hover_truth(GpsImuEstimator(0.5, np.random.default_rng(11)), 5.0)
    c = run_hover_truth(GpsImuEstimator(0.5, np.random.default_rng(12)), 5.0)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_gps_fixes_at_the_gps_rate():
    est = GpsImuEstimator(0.5, np.random.default_rng(1), gps_rate_hz=5.0)
    run_hover_truth(est, 10.0)
    assert est.stats()["gps_fixes"] == 50


def test_frozen_gain_matches_full_filter():
    """The steady-state-gain shortcut must not change the estimate."""
    a = GpsImuEstimator(0.5, np.random.default_rng(3))
    b = GpsImuEstimator(0.5, np.random.default_rng(3))
    a.reset(HOVER, dt=DT)
    b.reset(HOVER, dt=DT)
    for k in range(1, 3000):
        a.step(k * DT, DT, HOVER, ZERO, ZERO)
        b._frozen = False  # keep b propagating its covariance every step
        b.step(k * DT, DT, HOVER, ZERO, ZERO)
    assert a._frozen
    np.testing.assert_allclose(a.pos_W, b.pos_W, atol=1e-7)


def test_tracks_a_moving_truth_without_lag():
    """IMU prediction makes the estimate follow manoeuvres; only the GPS noise is filtered."""
    est = GpsImuEstimator(0.5, np.random.default_rng(5))
    est.reset([0.0, 0.0, 2.0], [1.0, 1.5, 0.0], dt=DT)
    errs = []
    for k in range(1, int(60 / DT)):
        t = k * DT
        pos = np.array([t, 3 * math.sin(0.5 * t), 2.0])
        vel = np.array([1.0, 1.5 * math.cos(0.5 * t), 0.0])
        acc = np.array([0.0, -0.75 * math.sin(0.5 * t), 0.0])
        est.step(t, DT, pos, vel, acc)
        errs.append(est.pos_W - pos)
    errs = np.array(errs)
    assert np.abs(errs.mean(axis=0)).max() < 0.1  # no lag-induced bias
    assert errs.std(axis=0).max() < 0.25


def test_baro_height_source_decouples_z_from_gps_noise():
    est = GpsImuEstimator(1.0, np.random.default_rng(2), height_source="baro", baro_sigma_m=0.1)
    run_hover_truth(est, 60.0)
    std = est.stats()["pos_err_std_m"]
    assert std[2] < 0.5 * min(std[0], std[1])


def test_gps_velocity_fusion_reduces_error():
    plain = GpsImuEstimator(1.0, np.random.default_rng(4))
    with_vel = GpsImuEstimator(1.0, np.random.default_rng(4), gps_vel_sigma_mps=0.1)
    run_hover_truth(plain, 60.0)
    run_hover_truth(with_vel, 60.0)
    assert with_vel.stats()["vel_err_std_mps"][0] < plain.stats()["vel_err_std_mps"][0]


def test_vehicle_state_noise_options():
    rng = np.random.default_rng(0)
    est = GpsImuEstimator(0.5, rng, attitude_noise_rad=0.01, gyro_noise_radps=0.02)
    est.reset(HOVER, dt=DT)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    states = [est.vehicle_state(q, ZERO) for _ in range(400)]
    ang = np.array([2 * math.acos(min(1.0, abs(s.quat_wxyz[0]))) for s in states])
    rates = np.array([s.omega_B for s in states])
    assert 0.005 < np.sqrt(np.mean(ang**2)) / math.sqrt(3) < 0.02
    assert 0.01 < rates.std() < 0.04
    np.testing.assert_array_equal(states[0].pos_W, est.pos_W)
    exact = GpsImuEstimator(0.0, np.random.default_rng(0), attitude_noise_rad=0.01)
    exact.reset(HOVER)
    np.testing.assert_array_equal(exact.vehicle_state(q, ZERO).quat_wxyz, q)


def test_correlation_time_of_gauss_markov():
    rng = np.random.default_rng(9)
    tau, dt = 2.0, 0.05
    a = math.exp(-dt / tau)
    x = np.zeros(40000)
    for k in range(1, x.size):
        x[k] = a * x[k - 1] + math.sqrt(1 - a * a) * rng.standard_normal()
    assert correlation_time_s(x, dt) == pytest.approx(tau, rel=0.15)
    assert math.isnan(correlation_time_s(np.ones(10), dt))


def test_bad_parameters_raise():
    rng = np.random.default_rng(0)
    with pytest.raises(InputError, match="gps_sigma_m"):
        GpsImuEstimator(-1.0, rng)
    with pytest.raises(InputError, match="Generator"):
        GpsImuEstimator(0.5, 42)
    with pytest.raises(InputError, match="height_source"):
        GpsImuEstimator(0.5, rng, height_source="lidar")
    with pytest.raises(InputError, match="accel_noise_density"):
        ImuNoise(accel_noise_density=-0.1)
    est = GpsImuEstimator(0.5, rng)
    with pytest.raises(InputError, match="shape \\(3,\\)"):
        est.step(0.004, DT, [0.0, 0.0], ZERO, ZERO)
    with pytest.raises(InputError, match="dt"):
        est.step(0.004, -1.0, HOVER, ZERO, ZERO)


def closed_loop_wobble(sigma: float, seconds: float, seed: int = 0, dt: float = DT) -> dict:
    """Hover with the controller chasing the estimate; returns estimate-error and true-position spreads."""
    p = QuadParams()
    body = RigidBodyModel(p, HOVER)
    ctrl = PositionController(p)
    est = GpsImuEstimator(sigma, np.random.default_rng(seed))
    est.reset(HOVER, dt=dt)
    pos = []
    for k in range(1, int(round(seconds / dt)) + 1):
        f = ctrl.update(est.vehicle_state(body.quat_wxyz, body.omega_B), HOVER, 0.0, dt)
        body.step(f, dt)
        est.step(k * dt, dt, body.pos_W, body.vel_W, body.acc_W)
        pos.append(body.pos_W.copy())
    dev = np.array(pos) - HOVER
    s = est.stats()
    return {"est_err_std": np.array(s["pos_err_std_m"]), "wobble_std": dev.std(axis=0), "dev": dev, "stats": s}


def test_sigma_zero_closed_loop_is_a_steady_hover():
    r = closed_loop_wobble(0.0, 10.0)
    assert np.abs(r["dev"]).max() < 0.02


@pytest.mark.slow
def test_closed_loop_wobble_follows_the_estimate_error():
    prev = 0.0
    for sigma in (0.25, 0.5, 1.0):
        r = closed_loop_wobble(sigma, 60.0, seed=1)
        wob = float(np.sqrt(np.mean(r["wobble_std"][:2] ** 2)))
        err = float(np.sqrt(np.mean(r["est_err_std"][:2] ** 2)))
        # The drone chases its estimate: the true position wanders by about the estimate error, a little more
        # (the estimate also jumps at each fix and the controller follows those jumps: ~1.2-1.4x here).
        assert 0.8 * err < wob < 2.0 * err
        assert wob > prev
        prev = wob


def _reference_filter_run(est: GpsImuEstimator, steps: int, dt: float, truth) -> np.ndarray:
    """The filter written on numpy vectors (3 axes at once), as it was before the float path: the estimate
    after each step, for a truth sequence ``truth(k) -> (pos, vel, acc)``."""
    rng = np.random.default_rng()
    rng.bit_generator.state = est.rng.bit_generator.state
    x, P, bias = np.array(est._xs), est._P.copy(), np.array(est._bias_W)
    F, Q = est._matrices(dt)
    gains, frozen, next_gps, t, out = {}, False, est._next_gps, 0.0, []
    for k in range(1, steps + 1):
        t = k * dt
        pos, vel, acc = truth(k)
        w = rng.standard_normal(6)
        bias = bias + est.imu.accel_bias_random_walk * math.sqrt(dt) * w[3:]
        a = acc + bias + (est.imu.accel_noise_density / math.sqrt(dt)) * w[:3] - x[:, 2]
        x[:, 0] += x[:, 1] * dt + 0.5 * a * dt * dt
        x[:, 1] += a * dt
        if not frozen:
            P = F @ P @ F.T + Q
        if t >= next_gps - 1e-9:
            while t >= next_gps - 1e-9:
                next_gps += 1.0 / est.gps_rate_hz
            fix = pos + est.gps_sigma_m * rng.standard_normal(3)
            same = 0
            for i in range(3):
                if frozen:
                    K = gains[i]
                else:
                    K = P[i][:, 0] / (P[i][0, 0] + est.gps_sigma_m**2)
                    P[i] = P[i] - np.outer(K, P[i][0, :])
                    same += i in gains and np.allclose(K, gains[i], rtol=1e-9, atol=1e-12)
                    gains[i] = K
                x[i] += K * (fix[i] - x[i, 0])
            frozen = frozen or same == 3
        out.append(x[:, 0].copy())
    return np.array(out)


def test_float_path_matches_the_vectorised_filter_bit_for_bit():
    """The estimator's per-step float arithmetic gives the numbers of the numpy version, exactly (also across
    the switch to the frozen gains)."""
    dt, steps = 1.0 / 120.0, 1500

    def truth(k):
        t = k * dt
        return (np.array([math.sin(t), math.cos(2 * t), 1.0 + 0.1 * t]),
                np.array([math.cos(t), -2 * math.sin(2 * t), 0.1]), np.array([-math.sin(t), -4 * math.cos(2 * t), 0.0]))

    est = GpsImuEstimator(0.7, np.random.default_rng(21))
    est.reset(truth(0)[0], dt=dt)
    ref = _reference_filter_run(est, steps, dt, truth)
    got = []
    for k in range(1, steps + 1):
        est.step(k * dt, dt, *truth(k))
        got.append(est.pos_W)
    assert est._frozen
    np.testing.assert_array_equal(np.array(got), ref)
