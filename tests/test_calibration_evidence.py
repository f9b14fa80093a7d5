"""Model selection by evidence and the stated uncertainty: honest sigmas, named fixed terms, the protocol."""

from __future__ import annotations

import math

import numpy as np
import pytest

from microinspect.calibration.evidence import MOUNT_TERMS, parameter_errors
from microinspect.calibration.protocol import make_trial, misread_sample, rig_cameras
from microinspect.calibration.solve import calibrate
from microinspect.errors import InputError


def _calibrate(trial, method):
    sc = trial.scenario
    return calibrate(trial.samples, sc.truth.K_nav, sc.truth.K_ins, sc.target, method=method)


def test_protocol_trial_follows_the_issue():
    tr = make_trial(np.random.default_rng(0), "real")
    K_nav, K_ins = rig_cameras("real")
    assert (K_nav.width, K_nav.height, K_nav.fx) == (672, 376, 263.29)
    assert (K_ins.width, K_ins.height, K_ins.fx) == (1280, 720, 8070.0)
    sc = tr.scenario
    assert sc.placements == 5 and all(len(r) == 4 for r in sc.reported)
    assert len(tr.misread) == 1 and len(tr.uv_N) == 50
    assert np.all((tr.depth_m >= 1.5) & (tr.depth_m <= 6.0))
    # orientations within about +-1 deg of each placement's mean, the mounting 0.3 deg and 1 cm
    for Rs in sc.actual:
        mean_dir = np.mean([R[:, 0] for R in Rs], axis=0)
        for R in Rs:
            ang = math.degrees(math.acos(np.clip(R[:, 0] @ mean_dir / np.linalg.norm(mean_dir), -1, 1)))
            assert ang < 1.5
    assert math.degrees(np.linalg.norm(sc.truth.C_T_Gt.rotvec)) == pytest.approx(0.3, abs=1e-9)
    assert np.linalg.norm(sc.truth.C_T_Gt.t) == pytest.approx(0.01, abs=1e-12)
    with pytest.raises(InputError):
        rig_cameras("moon")
    with pytest.raises(InputError):
        misread_sample(tr.samples[0], "smudge", np.random.default_rng(0))


def test_auto_names_its_model_its_reason_and_every_fixed_term():
    tr = make_trial(np.random.default_rng(3), "real")
    res = _calibrate(tr, "auto")
    sel, unc = res.selection, res.uncertainty
    assert res.method == "auto"
    assert sel["chosen"].startswith("joint") and "pointing" in sel["reason"]
    fixed = [f["term"] for f in sel["fixed"]]
    assert sorted(fixed + sel["free_terms"]) == sorted(MOUNT_TERMS)
    assert all(f["reason"] and f["value"] == 0.0 for f in sel["fixed"])
    # every estimated parameter has a sigma, every fixed one none
    assert set(unc["sigma"]) == {*(f"G_T_N rot {a}" for a in "xyz"), *(f"G_T_N t {a}" for a in "xyz"),
                                 *sel["free_terms"]}
    assert all(v > 0 for v in unc["sigma"].values())
    assert 0 < unc["pointing_sigma_deg"] < 2.0
    assert any(n.startswith("model chosen by evidence") for n in res.notes)
    # the mis-read sample is found
    assert tr.misread[0][0] in [n for n, _ in res.rejected]


def test_auto_estimates_every_term_exact_data_determine():
    tr = make_trial(np.random.default_rng(4), "sim", noise_px=0.0, misread=0)
    res = _calibrate(tr, "auto")
    assert res.selection["free_terms"] == list(MOUNT_TERMS) and res.selection["fixed"] == []
    assert tr.pointing_error_deg(res.model) < 1e-4


def test_auto_fixes_and_names_what_the_protocol_cannot_determine():
    """+-1 deg steps cannot pin the offset across the optical axis: it is fixed, named, with what would fix it."""
    tr = make_trial(np.random.default_rng(8), "real")
    sel = _calibrate(tr, "auto").selection
    assert set(sel["undetermined"]) & {"offset y", "offset z"}
    reasons = {f["term"]: f["reason"] for f in sel["fixed"]}
    assert {"offset x", "offset y", "offset z"} <= set(reasons)  # the offset is fixed as one vector
    term = sel["undetermined"][0]
    assert "cannot be determined by these samples" in reasons[term] and "add placements" in reasons[term]
    assert all("fixed with the undetermined offset" in reasons[t] for t in sel["fixed_with_offset"])
    # the placement that would determine it, predicted with the model
    sug = sel["suggestion"]
    assert set(sug["sigma_now"]) == set(sel["undetermined"])
    assert all(sug["sigma_with_it"][k] < sug["sigma_now"][k] for k in sug["sigma_now"])
    assert sug["range_m"] > 3.0  # the 0.185 m marker fits the 720 px, fx 8070 view only beyond about 3 m
    assert "mount pitch" in sel["free_terms"]


@pytest.mark.slow
def test_stated_sigmas_are_honest_over_50_trials():
    """Pooled over the 12 parameters of the full model (correct for the truth), the true errors normalised by the
    stated 1-sigma fall within 1 about 68 % of the time."""
    z, predicted, true = [], [], []
    for t in range(50):
        tr = make_trial(np.random.default_rng([18, t]), "real", misread=0)
        res = _calibrate(tr, "joint-mounting")
        sig = res.uncertainty["sigma"]
        err = parameter_errors(res.model, tr.scenario.identifiable_truth(), sig)
        z.extend(abs(err[k]) / sig[k] for k in sig)
        predicted.append(res.uncertainty["predicted_mean_pointing_error_deg"])
        true.append(tr.pointing_error_deg(res.model))
    z = np.asarray(z)
    frac, frac2 = float(np.mean(z <= 1.0)), float(np.mean(z <= 2.0))
    print(f"within 1 sigma: {100 * frac:.1f} % of {len(z)}, within 2 sigma: {100 * frac2:.1f} %; mean pointing "
          f"error predicted {np.mean(predicted):.4f} deg, true {np.mean(true):.4f} deg")
    assert 0.63 <= frac <= 0.73, frac
    # the predicted pointing error, too, is what the trials show (the mean over trials, within 30 %)
    assert 0.7 <= np.mean(predicted) / np.mean(true) <= 1.3


def test_an_inconsistent_placement_id_is_flagged_and_solved_apart():
    import dataclasses

    tr = make_trial(np.random.default_rng(5), "sim", misread=0)
    samples = list(tr.samples)
    moved = [s.name for s in samples if s.placement == 1][:2]
    samples = [dataclasses.replace(s, placement=0) if s.name in moved else s for s in samples]
    sc = tr.scenario
    res = calibrate(samples, sc.truth.K_nav, sc.truth.K_ins, sc.target, method="joint")
    assert sorted(n for n, _ in res.flags) == sorted(moved)
    assert all("inconsistent placement id 0" in why and "moved" in why for _, why in res.flags)
    assert set(moved) <= set(res.used) and not res.rejected  # solved as a placement of their own, not outliers
    assert any("flagged" in n for n in res.notes)


def test_opencv_handeye_says_why_it_is_unreliable_with_small_turns():
    tr = make_trial(np.random.default_rng(6), "real", misread=0)
    res = _calibrate(tr, "opencv-handeye")
    assert any("unreliable" in n and "AX = XB" in n for n in res.notes)
