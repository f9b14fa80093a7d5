"""The line-of-sight filter of the feed-forward (pipeline/los_filter.py)."""

import math

import numpy as np

from microinspect.pipeline.los_filter import LineOfSightFilter, tilt_acceleration_V

DT = 1.0 / 15.0


def _camera_past_target(accel_m_s2: float, n: int, jitter_rad: float, seed: int = 0):
    """A camera 3 m in front of a static target, swaying sideways (acceleration ``accel_m_s2 sin(2 pi t / 2 s)``,
    as a drone holding a noisy position does): the measured directions (with jitter), the true line-of-sight rates
    (E), the accelerations and the ranges."""
    rng = np.random.default_rng(seed)
    target = np.array([3.0, 0.0, 0.0])
    om = math.pi  # rad/s: a 2 s period
    out = []
    for k in range(n):
        t = k * DT
        # the mean acceleration over the frame before t (what the filter takes as its input)
        a = np.array([0.0, accel_m_s2 * (math.cos(om * (t - DT)) - math.cos(om * t)) / (om * DT), 0.0])
        v = np.array([0.0, accel_m_s2 / om * (1.0 - math.cos(om * t)), 0.0])
        c = np.array([0.0, accel_m_s2 / om * (t - math.sin(om * t) / om), 0.0])
        r = target - c
        d = r / np.linalg.norm(r)
        w = np.cross(r, -v) / (r @ r)
        noisy = d + rng.normal(0.0, jitter_rad, 3)
        out.append((t, noisy / np.linalg.norm(noisy), w, a, float(np.linalg.norm(r))))
    return out


def _rms_rate_error(samples, use_input: bool, q: float = 1e-3):
    f = LineOfSightFilter(math.radians(0.05), q)
    errs, raw = [], []
    prev = None
    for t, d, w, a, rng_m in samples:
        f.update(t, d, a if use_input else None, rng_m)
        if prev is not None:
            raw.append(np.cross(prev, d) / DT - w)
        prev = d
        if f.rate() is not None:
            errs.append(f.rate() - w)
    errs, raw = np.array(errs[10:]), np.array(raw[10:])
    return float(np.sqrt((errs ** 2).sum(1).mean())), float(np.sqrt((raw ** 2).sum(1).mean()))


def test_filter_averages_the_jitter_of_a_steady_line_of_sight():
    filt, raw = _rms_rate_error(_camera_past_target(0.0, 60, math.radians(0.05)), use_input=True)
    assert filt < 0.4 * raw, (filt, raw)


def test_acceleration_input_removes_the_lag_on_an_accelerating_camera():
    samples = _camera_past_target(0.4, 30, 0.0)  # no jitter: what is left is lag
    with_input, _ = _rms_rate_error(samples, use_input=True)
    without, _ = _rms_rate_error(samples, use_input=False)
    assert with_input < 0.2 * without, (with_input, without)
    assert math.degrees(with_input) < 0.1


def test_no_rate_before_two_measurements_and_reset_forgets():
    f = LineOfSightFilter(math.radians(0.05), 1e-3)
    f.update(0.0, [1.0, 0.0, 0.0])
    assert f.rate() is None
    f.update(DT, [1.0, 0.001, 0.0])
    assert f.rate() is not None and f.rate()[2] > 0  # turning right (about down)
    f.reset()
    assert f.rate() is None and f.direction is None


def test_tilt_acceleration_signs():
    assert tilt_acceleration_V(0.0, math.radians(-10))[0] > 1.7  # nose down: forward
    assert tilt_acceleration_V(math.radians(10), 0.0)[1] > 1.7  # right wing down: right
    assert np.allclose(tilt_acceleration_V(0.0, 0.0), 0.0)
