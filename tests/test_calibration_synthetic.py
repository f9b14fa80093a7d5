"""The synthetic calibration scenarios: protocol geometry, the identifiable truth, observations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from microinspect.calibration.samples import CalibrationSample
from microinspect.calibration.synthetic import make_scenario, observe, simulation_rig_G_T_N
from microinspect.calibration.targets import CharucoTarget, MarkerTarget
from microinspect.errors import InputError
from microinspect.geometry import I_R_C
from microinspect.geometry.transforms import gimbal_rotation, pan_tilt_roll_from_rotation

OFFSETS = dict(pan_offset_deg=1.3, tilt_offset_deg=-1.0, mounting_rotvec_deg=(0.5, -0.3, 0.2),
               mounting_offset_m=(0.01, -0.004, 0.006), induced_translation_m=(0.015, 0.01, -0.02))


def test_default_extrinsic_is_the_simulated_rig(K_nav, K_ins, rng):
    N_T_G = simulation_rig_G_T_N().inverse()
    np.testing.assert_allclose(N_T_G.R, [[0, 1, 0], [0, 0, 1], [1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(N_T_G.t, [0.0, 0.25, 0.1], atol=1e-12)
    sc = make_scenario(rng, MarkerTarget(), K_nav, K_ins)
    np.testing.assert_allclose(sc.truth.G_T_N.matrix, simulation_rig_G_T_N().matrix)


@pytest.mark.parametrize("target", [MarkerTarget(), CharucoTarget()], ids=["marker", "charuco"])
def test_identifiable_truth_explains_reported_angles(target, K_nav, K_ins, G_T_N, rng):
    sc = make_scenario(rng, target, K_nav, K_ins, G_T_N=G_T_N, **OFFSETS)
    ident = sc.identifiable_truth()
    assert np.allclose(ident.Gt_t_G, 0.0)
    np.testing.assert_allclose(ident.C_T_Gt.t, sc.truth.combined_offset_C, atol=1e-15)
    for k in range(sc.placements):
        for R_rep, R_act in zip(sc.reported[k], sc.actual[k]):
            np.testing.assert_allclose(ident.I_T_N(R_rep).matrix, sc.truth.I_T_N(R_act).matrix, atol=1e-12)
            # actual = reported + offset, in angles
            p_r, t_r, _ = pan_tilt_roll_from_rotation(R_rep)
            p_a, t_a, _ = pan_tilt_roll_from_rotation(R_act)
            assert np.degrees(p_a - p_r) == pytest.approx(1.3, abs=1e-9)
            assert np.degrees(t_a - t_r) == pytest.approx(-1.0, abs=1e-9)


def test_protocol_geometry(K_nav, K_ins, rng):
    sc = make_scenario(rng, MarkerTarget(), K_nav, K_ins, placements=5, orientations=4, distance_m=(2.0, 3.0))
    assert sc.placements == 5 and all(len(r) == 4 for r in sc.reported)
    centres = np.array([T.t for T in sc.N_T_M])
    ranges = np.linalg.norm(centres, axis=1)
    assert np.all((ranges >= 2.0 - 1e-9) & (ranges <= 3.0 + 1e-9))
    uv = K_nav.project(centres)
    # spread across the view: stratified over the central 60% in both directions
    assert np.ptp(uv[:, 0]) > 0.3 * K_nav.width and np.ptp(uv[:, 1]) > 0.3 * K_nav.height
    for T in sc.N_T_M:  # the printed face (+z of a marker) turns towards the navigation camera
        assert T.R[:, 2] @ (-T.t) > 0
    # the orientations at one placement differ in both pan and tilt
    pans, tilts, _ = pan_tilt_roll_from_rotation(np.stack(sc.actual[0]))
    assert np.ptp(pans) > np.radians(0.2) and np.ptp(tilts) > np.radians(0.1)


def test_observe_zero_noise_is_exact_and_labelled(K_nav, K_ins, G_T_N, rng):
    target = MarkerTarget()
    sc = make_scenario(rng, target, K_nav, K_ins, G_T_N=G_T_N, **OFFSETS)
    samples = observe(sc, rng, 0.0)
    assert len(samples) == 5 * 4
    X_M = target.corner_points()
    for s in samples:
        assert isinstance(s, CalibrationSample) and s.seen_by_both
        k, j = s.placement, int(s.name.split("_o")[1])
        assert s.name == f"p{k}_o{j}"
        np.testing.assert_array_equal(s.G_R_Gt, sc.reported[k][j])  # what the gimbal says, not the truth
        assert len(s.nav) == 4 and len(s.ins) == 4  # a single marker is reported whole
        np.testing.assert_allclose(s.nav.image_points, K_nav.project(sc.N_T_M[k] @ X_M), atol=1e-9)
        uv_I = K_ins.project(sc.truth.I_T_N(sc.actual[k][j]) @ (sc.N_T_M[k] @ X_M))
        np.testing.assert_allclose(s.ins.image_points, uv_I, atol=1e-9)
        assert np.all(K_ins.contains(s.ins.image_points))


def test_board_partly_outside_the_inspection_view(K_nav, K_ins, rng):
    target = CharucoTarget()
    sc = make_scenario(rng, target, K_nav, K_ins)
    samples = observe(sc, rng, 0.0)
    n_all = len(target.corner_points())
    counts = np.array([len(s.ins) for s in samples])
    assert np.all(counts >= 6)
    assert np.any(counts < n_all)  # part of the board leaves the 12 deg view
    assert all(len(s.nav) == n_all for s in samples)


def test_noise_level_and_determinism(K_nav, K_ins):
    target = CharucoTarget()
    sc = make_scenario(np.random.default_rng(3), target, K_nav, K_ins)
    a = observe(sc, np.random.default_rng(9), 0.5)
    b = observe(sc, np.random.default_rng(9), 0.5)
    exact = observe(sc, np.random.default_rng(9), 0.0)
    diffs = []
    for sa, sb, se in zip(a, b, exact):
        np.testing.assert_array_equal(sa.nav.image_points, sb.nav.image_points)
        np.testing.assert_array_equal(sa.ins.image_points, sb.ins.image_points)
        common = np.intersect1d(sa.ins.corner_ids, se.ins.corner_ids)
        pa = sa.ins.image_points[np.searchsorted(sa.ins.corner_ids, common)]
        pe = se.ins.image_points[np.searchsorted(se.ins.corner_ids, common)]
        diffs.append((pa - pe).ravel())
        diffs.append((sa.nav.image_points - se.nav.image_points).ravel())
    d = np.concatenate(diffs)
    assert np.std(d) == pytest.approx(0.5, rel=0.1)
    # the same seed gives the same scene
    sc2 = make_scenario(np.random.default_rng(3), target, K_nav, K_ins)
    for T1, T2 in zip(sc.N_T_M, sc2.N_T_M):
        np.testing.assert_array_equal(T1.matrix, T2.matrix)


def test_require_full_view(K_nav, K_ins, rng):
    target = MarkerTarget()
    sc = make_scenario(rng, target, K_nav, K_ins, placements=1, orientations=1)
    # Aim half an inspection field of view to one side: the marker straddles the image edge.
    pan, tilt, _ = pan_tilt_roll_from_rotation(sc.actual[0][0])
    half_fov = np.radians(K_ins.hfov_deg / 2)
    R = gimbal_rotation(pan + half_fov, tilt)
    edge = dataclasses.replace(sc, actual=[[R]], reported=[[R]])
    full = observe(edge, rng, 0.0)[0]
    part = observe(edge, rng, 0.0, require_full_view=False)[0]
    assert full.ins is None and not full.seen_by_both
    assert part.ins is not None and 0 < len(part.ins) < 4
    assert full.nav is not None and len(full.nav) == 4


def test_bad_input(K_nav, K_ins, rng):
    with pytest.raises(InputError, match="Generator"):
        make_scenario(np.random.RandomState(0), MarkerTarget(), K_nav, K_ins)
    with pytest.raises(InputError, match="distance_m"):
        make_scenario(rng, MarkerTarget(), K_nav, K_ins, distance_m=(3.0, 2.0))
    with pytest.raises(InputError, match="placements"):
        make_scenario(rng, MarkerTarget(), K_nav, K_ins, placements=0)
    with pytest.raises(InputError, match="increase distance_m"):  # too near: the marker overfills the 12 deg view
        make_scenario(rng, MarkerTarget(), K_nav, K_ins, distance_m=(0.6, 0.7))
    sc = make_scenario(rng, MarkerTarget(), K_nav, K_ins, placements=1, orientations=1)
    with pytest.raises(InputError, match="corner_noise_px"):
        observe(sc, rng, -1.0)


def test_mounting_rotvec_is_about_the_camera_axes(K_nav, K_ins, rng):
    sc = make_scenario(rng, MarkerTarget(), K_nav, K_ins, mounting_rotvec_deg=(0.5, 0.0, 0.0), placements=1)
    # roll about C's forward axis (x_C): the inspection optical axis (z_I = x_C) is unchanged
    z_C = I_R_C.T @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(sc.truth.C_T_Gt.R @ z_C, z_C, atol=1e-12)
    assert np.degrees(sc.truth.C_T_Gt.rotation.magnitude()) == pytest.approx(0.5)
