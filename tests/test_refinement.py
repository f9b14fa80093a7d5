"""The pointing-bias estimator: the measurement model, the online EKF, the batch fit and measurements.jsonl.

Measurements are synthesised from a model with known offsets on the simulation rig's cameras (nav 640x480 at
120 deg, inspection 1280x720 at 12 deg) with 0.2 px noise; 1 deg of bias is about 3.2 navigation pixels there.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from microinspect.errors import CalibrationError, InputError
from microinspect.geometry import KinematicModel, RigidTransform
from microinspect.geometry.transforms import gimbal_rotation
from microinspect.gimbal.correction import corrected_rotation
from microinspect.interfaces.values import ZeroOffset
from microinspect.pipeline.bias_measurements import (
    BiasMeasurement,
    load_measurements,
    measurement_record,
    write_measurements,
)
from microinspect.pipeline.bias_model import predicted_center_uv
from microinspect.pipeline.offset_fit import fit_offsets
from microinspect.pipeline.refinement import BiasEstimator

TRUE = ZeroOffset.from_deg(1.3, -1.0)
NOISE_PX = 0.2


def synth(model: KinematicModel, rng: np.random.Generator, n: int, *, offset: ZeroOffset = TRUE,
          pan_deg=(-25.0, 25.0), tilt_deg=(-20.0, 15.0), noise_px: float = NOISE_PX, depth_m=(2.5, 4.0),
          quality: float = 0.95, t0: float = 0.0) -> list[BiasMeasurement]:
    """Measurements of windows at random pan/tilt (reported) from ``model`` with the true ``offset``."""
    out = []
    for k in range(n):
        R_rep = gimbal_rotation(math.radians(rng.uniform(*pan_deg)), math.radians(rng.uniform(*tilt_deg)))
        d = rng.uniform(*depth_m)
        uv = predicted_center_uv(model, corrected_rotation(R_rep, offset), d) + rng.normal(0.0, noise_px, 2)
        out.append(BiasMeasurement(t0 + 2.0 * k, R_rep, d, uv, noise_px, quality, k))
    return out


def shifted(m: BiasMeasurement, du: float, dv: float = 0.0, **kw) -> BiasMeasurement:
    return BiasMeasurement(kw.get("stamp_s", m.stamp_s), m.G_R_Gt_reported, m.depth_I_m,
                           m.measured_center_uv + (du, dv), m.sigma_px, kw.get("quality", m.quality), m.task)


# --- the measurement model ------------------------------------------------------------------------------------

def test_predicted_centre_is_the_registrations_footprint_centre(real_model, rng):
    # The registration's prediction: the principal-point ray meets the fronto-parallel plane through the window
    # point at range d along the optical axis (perception/registration.py predicted_homography).
    K = real_model.K_ins
    pp = np.array([[K.cx, K.cy]])
    for _ in range(10):
        R = gimbal_rotation(rng.uniform(-0.6, 0.6), rng.uniform(-0.5, 0.4))
        d = rng.uniform(1.5, 8.0)
        o_N, dir_N = real_model.ins_rays_in_N(pp, R)
        nav_depth = float((o_N + d * dir_N[0])[2])
        expected = real_model.ins_to_nav_at_depth(pp, nav_depth, R)[0]
        assert np.allclose(predicted_center_uv(real_model, R, d), expected, atol=1e-9)
    Rs = np.array([gimbal_rotation(0.1 * k, -0.05 * k) for k in range(4)])
    batch = predicted_center_uv(real_model, Rs, 3.0)
    assert batch.shape == (4, 2)
    assert np.allclose(batch[2], predicted_center_uv(real_model, Rs[2], 3.0))
    with pytest.raises(InputError, match="depth_I_m"):
        predicted_center_uv(real_model, Rs[0], -1.0)


def test_a_1_3_deg_bias_moves_the_centre_by_a_few_nav_pixels(ideal_model):
    R = gimbal_rotation(0.0, 0.0)
    shift = predicted_center_uv(ideal_model, corrected_rotation(R, TRUE), 3.0) - predicted_center_uv(ideal_model, R, 3.0)
    # f_nav = 184.75 px/rad: 1.3 deg right and 1.0 deg down is about (+4.2, +3.2) px.
    assert shift[0] == pytest.approx(math.radians(1.3) * 184.75, rel=0.1)
    assert shift[1] == pytest.approx(math.radians(1.0) * 184.75, rel=0.1)


def test_measurement_validation():
    with pytest.raises(InputError, match="rotation matrix"):
        BiasMeasurement(0.0, np.ones((3, 3)), 3.0, (1.0, 2.0), 0.2)
    with pytest.raises(InputError, match="depth_I_m"):
        BiasMeasurement(0.0, np.eye(3), 0.0, (1.0, 2.0), 0.2)
    with pytest.raises(InputError, match="measured_center_uv"):
        BiasMeasurement(0.0, np.eye(3), 3.0, (np.nan, 2.0), 0.2)
    with pytest.raises(InputError, match="sigma_px"):
        BiasMeasurement(0.0, np.eye(3), 3.0, (1.0, 2.0), -0.2)
    assert math.isnan(BiasMeasurement(0.0, np.eye(3), 3.0, (1.0, 2.0), 0.2, None).quality)


def test_from_registration_keeps_only_measurements():
    class Reg:
        ok, reason, quality = True, None, 0.93
        measured_center_uv = np.array([320.5, 240.25])
        predicted_center_uv = np.array([316.0, 237.0])

    m = BiasMeasurement.from_registration(Reg(), stamp_s=4.0, G_R_Gt_reported=np.eye(3), depth_I_m=3.0,
                                          sigma_px=0.3, task=7)
    assert m.task == 7 and m.quality == 0.93 and np.array_equal(m.measured_center_uv, Reg.measured_center_uv)
    Reg.ok = False
    assert BiasMeasurement.from_registration(Reg(), stamp_s=4.0, G_R_Gt_reported=np.eye(3), depth_I_m=3.0,
                                             sigma_px=0.3) is None


def test_the_estimator_needs_no_opencv_mujoco_or_pymavlink():
    import subprocess
    import sys

    code = ("import sys\nfor m in ('cv2', 'mujoco', 'pymavlink'): sys.modules[m] = None\n"
            "import microinspect.pipeline.refinement, microinspect.pipeline.offset_fit\n"
            "import microinspect.gimbal.correction\nprint('ok')")
    out = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


# --- the online estimator -------------------------------------------------------------------------------------

def test_ekf_converges_to_the_true_offset_within_five_measurements(real_model, rng):
    est = BiasEstimator(real_model)
    ms = synth(real_model, rng, 5)
    first = est.update(ms[0])
    assert first.accepted, first.reason  # the 2 deg prior admits a 1.3/-1.0 deg bias
    assert np.hypot(*first.innovation_px) > 4.0  # it was a large innovation
    for m in ms[1:]:
        assert est.update(m).accepted
    off = est.offset
    assert abs(off.pan_deg - TRUE.pan_deg) < 0.05 and abs(off.tilt_deg - TRUE.tilt_deg) < 0.05
    assert est.converged() and est.n_accepted == 5 and est.n_rejected == 0
    # The reported uncertainty is consistent with the error (two noisy pixels per measurement).
    assert np.all(est.sigma_deg < 0.05)
    assert abs(off.pan_deg - TRUE.pan_deg) < 4 * est.sigma_deg[0]
    assert abs(off.tilt_deg - TRUE.tilt_deg) < 4 * est.sigma_deg[1]


def test_ekf_is_not_converged_before_enough_measurements(ideal_model, rng):
    est = BiasEstimator(ideal_model)
    assert not est.converged() and np.allclose(est.sigma_deg, 2.0)
    est.update(synth(ideal_model, rng, 1)[0])
    assert not est.converged()  # one measurement: sigma ~0.06 deg, and fewer than 3


def test_ekf_rejects_an_outlier_after_convergence_and_keeps_its_estimate(real_model, rng):
    est = BiasEstimator(real_model)
    ms = synth(real_model, rng, 6)
    for m in ms[:5]:
        est.update(m)
    before, cov = est.offset, est.covariance_rad2
    u = est.update(shifted(ms[5], 20.0))
    assert not u.accepted and u.reason.startswith("innovation gated: Mahalanobis")
    assert u.mahalanobis > est.gate_chi2 and u.innovation_px[0] == pytest.approx(20.0, abs=1.0)
    assert est.offset == before and est.n_rejected == 1
    assert np.all(np.diag(est.covariance_rad2) >= np.diag(cov))  # only the process noise was added
    u10 = est.update(shifted(ms[5], 0.0, 10.0, stamp_s=ms[5].stamp_s + 1.0))
    assert not u10.accepted and est.offset == before
    ok = est.update(ms[5])  # the same capture without the error is accepted
    assert ok.accepted, ok.reason


def test_ekf_rejects_low_quality(ideal_model, rng):
    est = BiasEstimator(ideal_model)
    m = synth(ideal_model, rng, 1, quality=0.62)[0]
    u = est.update(m)
    assert not u.accepted and u.reason == "quality 0.62 < 0.8"
    assert est.offset == ZeroOffset() and est.n_rejected == 1 and est.n_accepted == 0
    u = est.update(BiasMeasurement(1.0, m.G_R_Gt_reported, m.depth_I_m, m.measured_center_uv, 0.2, None))
    assert not u.accepted and "quality unknown" in u.reason
    assert est.summary()["rejected_by"] == {"quality": 2}
    assert [h.accepted for h in est.history] == [False, False]


def test_ekf_process_noise_grows_the_uncertainty_with_time(ideal_model, rng):
    ms = synth(ideal_model, rng, 4)
    est = BiasEstimator(ideal_model, process_sigma_deg_per_s=0.01)
    for m in ms[:3]:
        est.update(m)
    s = est.sigma_deg.copy()
    late = BiasMeasurement(ms[2].stamp_s + 100.0, ms[3].G_R_Gt_reported, ms[3].depth_I_m,
                           ms[3].measured_center_uv, ms[3].sigma_px, 0.5)  # rejected for quality, after predict
    est.update(late)
    grown = np.sqrt(s ** 2 + 1.0 ** 2)  # 0.01 deg/s for 100 s
    assert np.allclose(est.sigma_deg, grown, rtol=1e-6)


def test_ekf_starts_from_the_initial_offset(ideal_model, rng):
    est = BiasEstimator(ideal_model, initial=TRUE, prior_sigma_deg=0.05)
    m = synth(ideal_model, rng, 1)[0]
    u = est.update(m)
    assert u.accepted and u.mahalanobis < 13.8
    assert abs(est.offset.pan_deg - TRUE.pan_deg) < 0.05
    with pytest.raises(InputError, match="BiasMeasurement"):
        est.update({"stamp_s": 1.0})
    with pytest.raises(InputError, match="KinematicModel"):
        BiasEstimator("model")


def test_range_uncertainty_widens_the_gate_along_the_parallax(real_model, rng):
    # A capture whose range is off by 0.6 m: its centre is predicted a few pixels off along the parallax.
    ms = synth(real_model, rng, 6)
    est = BiasEstimator(real_model)
    for m in ms[:5]:
        est.update(m)
    m = ms[5]
    wrong = BiasMeasurement(m.stamp_s, m.G_R_Gt_reported, m.depth_I_m + 0.6, m.measured_center_uv, m.sigma_px,
                            m.quality, m.task)
    assert np.linalg.norm(est.predict_center_uv(wrong) - est.predict_center_uv(m)) > 1.0
    assert not est.update(wrong).accepted
    honest = BiasMeasurement(m.stamp_s, m.G_R_Gt_reported, m.depth_I_m + 0.6, m.measured_center_uv, m.sigma_px,
                             m.quality, m.task, depth_sigma_m=0.4)
    before = est.offset
    u = est.update(honest)
    assert u.accepted, u.reason
    # The range error lies along the parallax direction, which the widened covariance discounts.
    assert abs(est.offset.pan_deg - before.pan_deg) < 0.03 and abs(est.offset.tilt_deg - before.tilt_deg) < 0.03


# --- the batch fit --------------------------------------------------------------------------------------------

def test_batch_fit_recovers_the_offsets_with_outliers(real_model, rng):
    ms = synth(real_model, rng, 20)
    ms[3] = shifted(ms[3], 15.0, -8.0)
    ms[11] = shifted(ms[11], -25.0)
    fit = fit_offsets(real_model, ms)
    assert abs(fit.offset.pan_deg - TRUE.pan_deg) < 0.05 and abs(fit.offset.tilt_deg - TRUE.tilt_deg) < 0.05
    assert fit.n_measurements == 20 and fit.n_inliers == 18
    assert not fit.inliers[3] and not fit.inliers[11]
    assert fit.residual_rms_px < 2.5 * NOISE_PX and fit.initial_rms_px > 3.0
    assert 0.0 < fit.std_deg["pan"] < 0.05 and 0.0 < fit.std_deg["tilt"] < 0.05
    assert math.isnan(fit.std_deg["mount_yaw"]) and fit.estimated == ("pan", "tilt") and fit.fixed == ()
    assert any("2 of 20 measurements are outliers" in n for n in fit.notes)
    assert fit.apply_to(real_model).C_T_Gt.R == pytest.approx(real_model.C_T_Gt.R)


def _mounted(model: KinematicModel, rotvec_deg) -> KinematicModel:
    C_R = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix() @ model.C_T_Gt.R
    return KinematicModel(model.K_nav, model.K_ins, model.G_T_N, model.Gt_t_G, RigidTransform(C_R, model.C_T_Gt.t))


def test_batch_fit_recovers_a_mounting_yaw_over_widely_varied_tilt(ideal_model, rng):
    # Mounting yaw (about the camera's z) moves the centre like a pan offset scaled by 1/cos(tilt): only a wide
    # range of tilt separates them (at +-30 deg and 40 captures its std is ~0.23 deg; at +-45 deg and 150, ~0.04).
    truth = _mounted(ideal_model, (0.0, 0.0, 0.5))
    ms = synth(truth, rng, 150, pan_deg=(-30.0, 30.0), tilt_deg=(-45.0, 45.0))
    fit = fit_offsets(ideal_model, ms, estimate_mounting=True)
    assert fit.mounting_deg["yaw_deg"] == pytest.approx(0.5, abs=max(0.15, 3 * fit.std_deg["mount_yaw"]))
    assert fit.std_deg["mount_yaw"] < 0.1
    assert abs(fit.offset.pan_deg - TRUE.pan_deg) < 0.15 and abs(fit.offset.tilt_deg - TRUE.tilt_deg) < 0.05
    assert "mount_roll" in fit.fixed and "mount_pitch" in fit.fixed and "mount_yaw" in fit.estimated
    assert any("roll (about the optical axis) is not observable" in n for n in fit.notes)
    # The fitted model with the fitted offset predicts new windows as well as the truth does.
    fitted = fit.apply_to(ideal_model)
    for R in (gimbal_rotation(0.4, 0.7), gimbal_rotation(-0.3, -0.7)):
        uv_true = predicted_center_uv(truth, corrected_rotation(R, TRUE), 3.0)
        assert np.linalg.norm(predicted_center_uv(fitted, corrected_rotation(R, fit.offset), 3.0) - uv_true) < 0.3


def test_batch_fit_folds_a_mounting_pitch_into_the_tilt_offset(ideal_model, rng):
    truth = _mounted(ideal_model, (0.0, 0.5, 0.0))
    ms = synth(truth, rng, 40, pan_deg=(-30.0, 30.0), tilt_deg=(-30.0, 30.0))
    fit = fit_offsets(ideal_model, ms, estimate_mounting=True)
    assert "mount_pitch" in fit.fixed
    assert any("mounting pitch is not separable from the tilt offset" in n for n in fit.notes)
    # A rotation of +0.5 deg about the camera's y axis is a tilt offset of -0.5 deg: the centres still fit.
    assert fit.offset.tilt_deg == pytest.approx(TRUE.tilt_deg - 0.5, abs=0.05)
    assert fit.residual_rms_px < 2.5 * NOISE_PX and fit.n_inliers == 40


def test_batch_fit_without_varied_tilt_fixes_the_mounting_yaw_and_says_so(ideal_model, rng):
    truth = _mounted(ideal_model, (0.0, 0.0, 0.5))
    ms = synth(truth, rng, 30, pan_deg=(-30.0, 30.0), tilt_deg=(-3.0, 3.0))
    fit = fit_offsets(ideal_model, ms, estimate_mounting=True)
    assert set(fit.fixed) == {"mount_roll", "mount_pitch", "mount_yaw"} and fit.estimated == ("pan", "tilt")
    assert any("mounting yaw is not separable from the pan offset" in n for n in fit.notes)
    assert np.array_equal(fit.mounting_rotvec_rad, np.zeros(3))
    assert fit.residual_rms_px < 2.5 * NOISE_PX  # the pan offset absorbs it at these tilts


def test_batch_fit_refuses_too_few_measurements(ideal_model, rng):
    ms = synth(ideal_model, rng, 2)
    with pytest.raises(CalibrationError, match="at least 3 registered captures, got 2: 1 more needed"):
        fit_offsets(ideal_model, ms)
    with pytest.raises(CalibrationError, match="got 0: 3 more needed"):
        fit_offsets(ideal_model, [])
    with pytest.raises(InputError, match="BiasMeasurement"):
        fit_offsets(ideal_model, [1, 2, 3])


# --- measurements.jsonl ---------------------------------------------------------------------------------------

def test_measurements_file_round_trip(tmp_path, real_model, rng):
    ms = synth(real_model, rng, 3)
    recs = [measurement_record(task=m.task, stamp_s=m.stamp_s, reported_G_R_Gt=m.G_R_Gt_reported,
                               depth_I_m=m.depth_I_m, sigma_px=m.sigma_px, ok=True,
                               measured_center_uv=m.measured_center_uv, predicted_center_uv=m.measured_center_uv - 1,
                               quality=m.quality) for m in ms]
    m1 = ms[1]
    recs[1] = measurement_record(task=m1.task, stamp_s=m1.stamp_s, reported_G_R_Gt=m1.G_R_Gt_reported,
                                 depth_I_m=m1.depth_I_m, sigma_px=m1.sigma_px, ok=True,
                                 measured_center_uv=m1.measured_center_uv, quality=m1.quality, depth_sigma_m=0.25)
    recs.append(measurement_record(task=9, stamp_s=9.0, reported_G_R_Gt=np.eye(3), depth_I_m=3.0, sigma_px=0.2,
                                   ok=False, measured_center_uv=np.full(2, np.nan), predicted_center_uv=(1.0, 2.0),
                                   quality=float("nan"), reason="no measurement: low texture"))
    assert recs[-1]["measured_center_uv"] is None and recs[-1]["quality"] is None
    path = tmp_path / "run" / "measurements.jsonl"
    assert write_measurements(path, recs[:2]) == 2
    assert write_measurements(path, recs[2:], append=True) == 2
    assert len(path.read_text().splitlines()) == 4
    back = load_measurements(path)
    assert len(back) == 3  # the failed registration is not a measurement
    assert [b.depth_sigma_m for b in back] == [0.0, 0.25, 0.0]
    for a, b in zip(ms, back):
        assert np.allclose(a.G_R_Gt_reported, b.G_R_Gt_reported) and np.allclose(a.measured_center_uv,
                                                                                   b.measured_center_uv)
        assert (a.task, a.stamp_s, a.depth_I_m, a.quality) == (b.task, b.stamp_s, b.depth_I_m, b.quality)


def test_measurements_file_errors_name_the_line(tmp_path):
    with pytest.raises(InputError, match="measurements file not found"):
        load_measurements(tmp_path / "nope.jsonl")
    good = measurement_record(task=0, stamp_s=1.0, reported_G_R_Gt=np.eye(3), depth_I_m=3.0, sigma_px=0.2, ok=True,
                              measured_center_uv=(320.0, 240.0), quality=0.9)
    p = tmp_path / "m.jsonl"
    p.write_text(json.dumps(good) + "\n\n" + "{not json\n")
    with pytest.raises(InputError, match=r"line 3: not valid JSON"):
        load_measurements(p)
    p.write_text(json.dumps(good) + "\n" + json.dumps({**good, "measured_center_uv": None}) + "\n")
    with pytest.raises(InputError, match=r"line 2: 'ok' is true but 'measured_center_uv' is null"):
        load_measurements(p)
    p.write_text(json.dumps({**good, "depth_I_m": -2.0}) + "\n")
    with pytest.raises(InputError, match=r"line 1: depth_I_m"):
        load_measurements(p)
    p.write_text(json.dumps({"task": 1}) + "\n")
    with pytest.raises(InputError, match=r"line 1: missing"):
        load_measurements(p)
    with pytest.raises(InputError, match="record 0: 'ok' is true"):
        write_measurements(tmp_path / "w.jsonl", [{**good, "measured_center_uv": None}])


# --- against the simulator ------------------------------------------------------------------------------------

def test_estimate_from_simulated_captures_corrects_the_simulated_gimbal():
    # Sign conventions end to end: measurements made from the simulator's ground truth (where the true
    # inspection axis meets the window range, seen by the true navigation camera) and the gimbal's own reports
    # give the simulator's zero-offset, and the correcting link then points the true axis where it is told.
    pytest.importorskip("mujoco")
    from microinspect.gimbal.correction import CorrectedGimbalLink
    from microinspect.gimbal.links import InprocGimbalLink
    from microinspect.sim.backend import SimGimbalBackend
    from microinspect.sim.config import SimConfig
    from microinspect.sim.env import SimEnv

    env = SimEnv(SimConfig(scene="car", render={"nav": False}, gimbal={"zero_offset_deg": (1.3, 0.0, -1.0)}))
    model = env.true_model(fold_zero_offsets=False)  # the rig's geometry, for true joint angles
    backend = SimGimbalBackend(env)
    obs = backend.reset()
    link = CorrectedGimbalLink(InprocGimbalLink(backend, latency_log_interval_s=0))
    est = BiasEstimator(model)
    targets = [(0.15, -0.1), (-0.2, 0.05), (0.3, -0.25), (-0.1, -0.3), (0.05, 0.1)]
    try:
        for k, (pan, tilt) in enumerate(targets):
            t_end = obs.t_s + 0.6
            while obs.t_s < t_end:
                link.command(pan, tilt, obs.t_s)
                obs = backend.step()
            gt = env.ground_truth(segmentation=False)
            state = link.state_at(obs.t_s)
            depth_I = 3.0
            p_W = gt.W_T_I.t + depth_I * gt.W_T_I.R[:, 2]
            uv = env.K_nav.project(gt.W_T_N.inverse() @ p_W[None])[0]
            m = BiasMeasurement(obs.t_s, state.reported, depth_I, uv, 0.2, 0.95, k)
            assert est.update(m).accepted
        off = est.offset
        assert off.pan_deg == pytest.approx(1.3, abs=0.02) and off.tilt_deg == pytest.approx(-1.0, abs=0.02)
        link.set_offset(off)
        pan, tilt = 0.1, -0.2
        t_end = obs.t_s + 0.6
        while obs.t_s < t_end:
            link.command(pan, tilt, obs.t_s)
            obs = backend.step()
        gt = env.ground_truth(segmentation=False)
        d_G = gt.W_T_G.R.T @ gt.W_T_I.R[:, 2]
        assert math.degrees(math.atan2(d_G[1], d_G[0])) == pytest.approx(math.degrees(pan), abs=0.03)
        assert math.degrees(math.atan2(-d_G[2], math.hypot(d_G[0], d_G[1]))) == pytest.approx(math.degrees(tilt),
                                                                                             abs=0.03)
    finally:
        link.close()


def test_border_measurements_count_across_the_border_only(real_model, rng):
    """A straight border measures one component of the centre: the other, however wrong, moves nothing, and
    borders in two directions (a trap's top and side edges) recover both offsets, in the EKF and the batch fit."""
    ms = synth(real_model, rng, 8)
    one_d = []
    for k, m in enumerate(ms):
        n = np.array([0.0, 1.0]) if k % 2 == 0 else np.array([1.0, 0.0])
        t = np.array([-n[1], n[0]])
        # the unmeasured component is garbage (a registration along a straight border cannot know it)
        uv = m.measured_center_uv + rng.uniform(-20, 20) * t
        one_d.append(BiasMeasurement(m.stamp_s, m.G_R_Gt_reported, m.depth_I_m, uv, m.sigma_px, m.quality, m.task,
                                     direction_uv=n))
    est = BiasEstimator(real_model)
    for m in one_d:
        assert est.update(m).accepted
    assert abs(est.offset.pan_deg - TRUE.pan_deg) < 0.1 and abs(est.offset.tilt_deg - TRUE.tilt_deg) < 0.1
    fit = fit_offsets(real_model, one_d)
    assert abs(fit.offset.pan_deg - TRUE.pan_deg) < 0.1 and abs(fit.offset.tilt_deg - TRUE.tilt_deg) < 0.1
    # Taken as 2-D measurements, the same centres pull the estimate off.
    est2 = BiasEstimator(real_model, gate_chi2=1e9)
    for m in one_d:
        est2.update(BiasMeasurement(m.stamp_s, m.G_R_Gt_reported, m.depth_I_m, m.measured_center_uv, m.sigma_px,
                                    m.quality, m.task))
    assert max(abs(est2.offset.pan_deg - TRUE.pan_deg), abs(est2.offset.tilt_deg - TRUE.tilt_deg)) > 0.3
    rec = measurement_record(task=0, stamp_s=0.0, reported_G_R_Gt=np.eye(3), depth_I_m=2.0, sigma_px=0.3, ok=True,
                             measured_center_uv=(1.0, 2.0), quality=0.9, direction_uv=(0.0, 2.0))
    assert rec["direction_uv"] == [0.0, 2.0]
    with pytest.raises(InputError, match="direction_uv"):
        BiasMeasurement(0.0, np.eye(3), 2.0, (1.0, 2.0), 0.3, direction_uv=(0.0, 0.0))


def test_a_horizontal_border_updates_tilt_only(real_model, rng):
    """Horizontal edges (a trap's top and bottom) measure tilt; their sub-pixel errors do not leak into pan, which
    they hardly see, however the windows are turned."""
    truth = ZeroOffset.from_deg(0.0, -1.0)
    ms = synth(real_model, rng, 6, offset=truth, noise_px=0.3)
    est = BiasEstimator(real_model)
    for m in ms:
        u = est.update(BiasMeasurement(m.stamp_s, m.G_R_Gt_reported, m.depth_I_m, m.measured_center_uv, 0.3,
                                       m.quality, m.task, direction_uv=(0.0, 1.0)))
        assert u.accepted
    assert est.offset.pan_deg == 0.0 and est.sigma_deg[0] == pytest.approx(2.0, abs=0.01)
    assert abs(est.offset.tilt_deg - truth.tilt_deg) < 0.1


def test_a_quantised_border_is_an_interval_not_an_offset(real_model, rng):
    """A border measured on silhouettes is known only to +-0.5 nav px, and every capture of the same edge shares
    the error (a trap's bottom edge read 0.30 px low on all of them): inside that tolerance it moves nothing, in
    the EKF or the batch fit; taken as plain measurements the same centres become a 0.09 deg tilt offset."""
    truth = ZeroOffset()
    ms = synth(real_model, rng, 6, offset=truth, noise_px=1e-6, pan_deg=(-15.0, 15.0), tilt_deg=(-5.0, 5.0),
               depth_m=(1.3, 1.4))
    edge = [BiasMeasurement(m.stamp_s, m.G_R_Gt_reported, m.depth_I_m, m.measured_center_uv + (0.0, 0.3), 0.3,
                            m.quality, m.task, direction_uv=(0.0, 1.0), tolerance_px=0.5) for m in ms]
    est = BiasEstimator(real_model)
    for m in edge:
        u = est.update(m)
        assert not u.accepted and "quantisation" in u.reason
    assert est.offset.pan_deg == 0.0 and est.offset.tilt_deg == 0.0
    plain = BiasEstimator(real_model)
    for m in edge:
        plain.update(BiasMeasurement(m.stamp_s, m.G_R_Gt_reported, m.depth_I_m, m.measured_center_uv, 0.3,
                                     m.quality, m.task, direction_uv=(0.0, 1.0)))
    assert abs(plain.offset.tilt_deg) > 0.05
    # Beyond the tolerance only the excess counts: a 1 deg tilt seen 0.3 px low ends within the interval.
    truth = ZeroOffset.from_deg(0.0, -1.0)
    ms = synth(real_model, rng, 6, offset=truth, noise_px=1e-6, pan_deg=(-15.0, 15.0), tilt_deg=(-5.0, 5.0),
               depth_m=(1.3, 1.4))
    edge = [BiasMeasurement(m.stamp_s, m.G_R_Gt_reported, m.depth_I_m, m.measured_center_uv + (0.0, 0.3), 0.3,
                            m.quality, m.task, direction_uv=(0.0, 1.0), tolerance_px=0.5) for m in ms]
    est = BiasEstimator(real_model)
    assert est.update(edge[0]).accepted
    for m in edge[1:]:
        est.update(m)
    for m in edge:
        r = m.measured_center_uv - est.predict_center_uv(m)
        assert abs(r[1]) <= 0.5 + 0.1
    assert abs(est.offset.tilt_deg - truth.tilt_deg) < 0.2
    fit = fit_offsets(real_model, edge, initial=ZeroOffset())
    assert abs(fit.offset.tilt_deg - truth.tilt_deg) < 0.2
    rec = measurement_record(task=0, stamp_s=0.0, reported_G_R_Gt=np.eye(3), depth_I_m=2.0, sigma_px=0.3, ok=True,
                             measured_center_uv=(1.0, 2.0), quality=0.9, direction_uv=(0.0, 1.0), tolerance_px=0.5)
    assert rec["tolerance_px"] == 0.5
    with pytest.raises(InputError, match="tolerance_px"):
        BiasMeasurement(0.0, np.eye(3), 2.0, (1.0, 2.0), 0.3, tolerance_px=-1.0)


def test_a_texture_match_whose_halves_disagree_is_an_interval_not_an_offset(real_model, rng):
    """The car's first capture on day 1: predicted 0.01 nav px from the truth (no offset yet, none to find), its
    texture match 0.41 px off with the template's halves 0.57 px apart. The measurement carries the spread as
    its tolerance: inside it the estimate stays at zero; a plain reading of the same centres (the old code)
    becomes an offset. Beyond it the excess counts, so a real offset is still found."""
    truth = ZeroOffset()
    ms = synth(real_model, rng, 5, offset=truth, noise_px=1e-6)

    class Reg:
        ok, reason, quality, tolerance_px, direction_uv = True, None, 0.98, 0.0, None

    def reg(m, du, dv, spread):
        r = Reg()
        r.measured_center_uv, r.spread_px = m.measured_center_uv + (du, dv), spread
        r.predicted_center_uv = m.measured_center_uv
        return BiasMeasurement.from_registration(r, stamp_s=m.stamp_s, G_R_Gt_reported=m.G_R_Gt_reported,
                                                 depth_I_m=m.depth_I_m, sigma_px=0.3, task=m.task)

    est, plain = BiasEstimator(real_model), BiasEstimator(real_model)
    for m in ms:
        a = reg(m, 0.18, -0.37, 0.57)
        assert a.tolerance_px == 0.57
        u = est.update(a)
        assert not u.accepted and "spread" in u.reason
        plain.update(reg(m, 0.18, -0.37, float("nan")))
    assert est.offset.pan_deg == 0.0 and est.offset.tilt_deg == 0.0
    assert math.hypot(plain.offset.pan_deg, plain.offset.tilt_deg) > 0.05
    rec = measurement_record(task=0, stamp_s=0.0, reported_G_R_Gt=np.eye(3), depth_I_m=2.0, sigma_px=0.3,
                             registration=_as_reg(ms[0], 0.57))
    assert rec["tolerance_px"] == 0.57  # calibrate refine --from DIR reads it as the batch fit's interval
    truth = ZeroOffset.from_deg(0.5, -0.4)
    ms = synth(real_model, rng, 6, offset=truth, noise_px=1e-6)
    est = BiasEstimator(real_model)
    for m in ms:
        est.update(reg(m, 0.0, 0.0, 0.3))
    assert abs(est.offset.pan_deg - 0.5) < 0.15 and abs(est.offset.tilt_deg + 0.4) < 0.15


def _as_reg(m, spread):
    class R:
        ok, reason, quality, tolerance_px, direction_uv = True, None, 0.98, 0.0, None
    r = R()
    r.measured_center_uv = r.predicted_center_uv = m.measured_center_uv
    r.spread_px = spread
    return r
