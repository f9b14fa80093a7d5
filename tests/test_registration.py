"""Cross-camera registration on synthetic pairs: one textured plane z_N = d seen by both cameras."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from microinspect.errors import InputError
from microinspect.geometry import gimbal_rotation
from microinspect.geometry.pointing import point_at
from microinspect.perception.registration import (
    Registration,
    angular_error_from_registration,
    predicted_homography,
    register_capture,
)

DEPTH_N_M = 4.0
WINDOW_UV = np.array([402.3, 201.7])
TEX_RES_M = 0.004  # texture pixel size on the plane


def _plane(kind: str, rng, half_extent_m=(2.5, 2.0), center_xy=(0.0, 0.0), nav_px_m=0.0216, grid_period_px=4.0):
    """A texture image of the plane z_N = d around ``center_xy`` and its texture-pixel -> plane (x, y) map."""
    wt, ht = (int(2 * e / TEX_RES_M) for e in half_extent_m)
    if kind == "random":
        # Smooth random texture, band-limited to >= ~1.5 navigation pixels so that point-sampling the nav view
        # does not alias; two octaves so that it is not a single blob scale.
        s = nav_px_m / TEX_RES_M
        noise = rng.standard_normal((ht, wt)).astype(np.float32)
        tex = cv2.GaussianBlur(noise, (0, 0), 1.5 * s) + 0.5 * cv2.GaussianBlur(noise, (0, 0), 4.0 * s) * 4.0
        tex = (tex - tex.mean()) / (tex.std() * 6) + 0.5
    elif kind == "grid":
        # A grid with a period of a few navigation pixels, well below the footprint size.
        period = grid_period_px * nav_px_m / TEX_RES_M
        yy, xx = np.mgrid[0:ht, 0:wt].astype(np.float32)
        tex = 0.5 + 0.4 * np.sin(2 * np.pi * xx / period) * np.sin(2 * np.pi * yy / period)
    else:
        tex = np.full((ht, wt), 0.5, np.float32)
    rgb = np.clip(np.dstack([tex, 0.9 * tex + 0.05, 0.8 * tex + 0.1]) * 255, 0, 255).astype(np.uint8)
    # plane (x, y, 1) = A @ (col, row, 1)
    A = np.array([[TEX_RES_M, 0, center_xy[0] - half_extent_m[0]],
                  [0, TEX_RES_M, center_xy[1] - half_extent_m[1]], [0, 0, 1.0]])
    return rgb, A


def _render(model, tex_rgb, A, G_R_Gt_true):
    """Nav and inspection views of the plane z_N = DEPTH_N_M through the exact homographies of the model."""
    d = DEPTH_N_M
    nav_H_plane = model.K_nav.K @ np.diag([1.0, 1.0, d])  # p_N = (x, y, d)
    nav = cv2.warpPerspective(tex_rgb, nav_H_plane @ A, (model.K_nav.width, model.K_nav.height),
                              flags=cv2.INTER_LINEAR)
    I_T_N = model.I_T_N(G_R_Gt_true)
    M = np.column_stack([I_T_N.R[:, 0], I_T_N.R[:, 1], I_T_N.R[:, 2] * d + I_T_N.t])
    ins = cv2.warpPerspective(tex_rgb, model.K_ins.K @ M @ A, (model.K_ins.width, model.K_ins.height),
                              flags=cv2.INTER_LINEAR)
    return nav, ins


def _scene(model, kind, rng, pan_bias_rad=0.0, tilt_bias_rad=0.0, grid_period_px=4.0):
    angles = point_at(model, WINDOW_UV, DEPTH_N_M)
    G_R_reported = gimbal_rotation(angles.pan_rad, angles.tilt_rad)
    G_R_true = gimbal_rotation(angles.pan_rad + pan_bias_rad, angles.tilt_rad + tilt_bias_rad)
    p_N = model.K_nav.backproject(WINDOW_UV, DEPTH_N_M)
    tex, A = _plane(kind, rng, center_xy=(p_N[0], p_N[1]), grid_period_px=grid_period_px)
    nav, ins = _render(model, tex, A, G_R_true)
    pp = np.array([model.K_ins.cx, model.K_ins.cy])
    true_center = model.ins_to_nav_at_depth(pp[None], DEPTH_N_M, G_R_true)[0]
    # The caller's window range along I: from the reported pose (what the pipeline knows).
    o, dirs = model.ins_rays_in_N(pp[None], G_R_reported)
    depth_I = (DEPTH_N_M - o[2]) / dirs[0, 2]
    return nav, ins, G_R_reported, depth_I, true_center


@pytest.mark.parametrize("method", ["phase", "ecc"])
@pytest.mark.parametrize("bias_deg", [(0.3, 0.0), (0.0, -0.25), (1.3, -1.0)])
def test_recovers_injected_bias(real_model, rng, method, bias_deg):
    pan_b, tilt_b = np.radians(bias_deg)
    nav, ins, G_R, depth_I, true_c = _scene(real_model, "random", rng, pan_b, tilt_b)
    reg = register_capture(nav, ins, real_model, G_R, depth_I, method=method)
    assert reg.ok, reg.reason
    err_px = np.linalg.norm(reg.measured_center_uv - true_c)
    assert err_px < 0.2, (err_px, reg)
    # The prediction itself was off by the bias: registration must have moved it most of the way.
    assert np.linalg.norm(reg.predicted_center_uv - true_c) > 0.5
    err_deg = np.degrees(angular_error_from_registration(reg, true_c, real_model.K_nav))
    assert err_deg < 0.05
    assert reg.texture > 0.01 and reg.distinctness > 0.1


def test_no_bias_gives_near_zero_residual(ideal_model, rng):
    nav, ins, G_R, depth_I, true_c = _scene(ideal_model, "random", rng)
    reg = register_capture(nav, ins, ideal_model, G_R, depth_I)
    assert reg.ok, reg.reason
    assert np.allclose(reg.predicted_center_uv, true_c, atol=1e-6)
    assert np.linalg.norm(reg.residual_px) < 0.15


def test_angular_error_matches_metric(real_model, rng):
    nav, ins, G_R, depth_I, true_c = _scene(real_model, "random", rng, np.radians(0.8), 0.0)
    reg = register_capture(nav, ins, real_model, G_R, depth_I)
    assert reg.ok, reg.reason
    # Against the window centre, the error is that of the biased pointing: close to the injected 0.8 deg.
    err = np.degrees(angular_error_from_registration(reg, WINDOW_UV, real_model.K_nav))
    truth = np.degrees(angular_error_from_registration(
        Registration(True, None, true_c, true_c, np.zeros(2), 1.0, 1.0), WINDOW_UV, real_model.K_nav))
    assert abs(err - truth) < 0.05
    assert 0.5 < truth < 1.1


def test_flat_image_gives_no_measurement(real_model, rng):
    nav, ins, G_R, depth_I, _ = _scene(real_model, "flat", rng, np.radians(0.3))
    reg = register_capture(nav, ins, real_model, G_R, depth_I)
    assert not reg.ok
    assert reg.reason.startswith("no measurement") and "texture" in reg.reason
    assert np.all(np.isnan(reg.measured_center_uv)) and np.all(np.isnan(reg.residual_px))
    assert np.isnan(angular_error_from_registration(reg, WINDOW_UV, real_model.K_nav))


@pytest.mark.parametrize("method", ["phase", "ecc"])
@pytest.mark.parametrize("period_px", [3.0, 4.0, 10.0])
def test_repetitive_grid_gives_no_measurement(real_model, rng, method, period_px):
    nav, ins, G_R, depth_I, _ = _scene(real_model, "grid", rng, np.radians(0.3), grid_period_px=period_px)
    reg = register_capture(nav, ins, real_model, G_R, depth_I, method=method)
    assert not reg.ok
    assert "repetitive" in reg.reason
    assert reg.distinctness < 0.15


def test_deterministic(real_model):
    regs = []
    for _ in range(2):
        nav, ins, G_R, depth_I, _ = _scene(real_model, "random", np.random.default_rng(7), np.radians(0.3))
        regs.append(register_capture(nav, ins, real_model, G_R, depth_I))
    assert np.array_equal(regs[0].measured_center_uv, regs[1].measured_center_uv)


def test_predicted_homography_maps_corners_like_the_model(real_model):
    G_R = gimbal_rotation(0.2, -0.3)
    pp = np.array([real_model.K_ins.cx, real_model.K_ins.cy])
    H, center = predicted_homography(real_model, G_R, 5.0)
    o, d = real_model.ins_rays_in_N(pp[None], G_R)
    nav_depth = (o + 5.0 * d[0])[2]
    corners = np.array([[0, 0], [1279, 0], [1279, 719], [0, 719], [100.0, 600.0]])
    expect = real_model.ins_to_nav_at_depth(corners, nav_depth, G_R)
    got = cv2.perspectiveTransform(corners[None], H)[0]
    assert np.allclose(got, expect, atol=1e-6)
    assert np.allclose(center, real_model.ins_to_nav_at_depth(pp[None], nav_depth, G_R)[0])


def test_outside_image_gives_no_measurement(real_model, rng):
    nav, ins, _, _, _ = _scene(real_model, "random", rng)
    # Looking far to the right and down: the footprint is not in the navigation image.
    reg = register_capture(nav, ins, real_model, gimbal_rotation(np.radians(80), np.radians(-80)), 4.0)
    assert not reg.ok and reg.reason.startswith("no measurement")


def test_invalid_inputs_raise(real_model):
    nav = np.zeros((480, 640, 3), np.uint8)
    ins = np.zeros((720, 1280, 3), np.uint8)
    R = np.eye(3)
    with pytest.raises(InputError, match="nav_rgb: expected an RGB image"):
        register_capture(nav[..., 0], ins, real_model, R, 4.0)
    with pytest.raises(InputError, match="ins_rgb: expected an RGB image"):
        register_capture(nav, ins.astype(np.float32), real_model, R, 4.0)
    with pytest.raises(InputError, match="to match K_nav"):
        register_capture(nav[:240], ins, real_model, R, 4.0)
    with pytest.raises(InputError, match="to match K_ins"):
        register_capture(nav, ins[:, :640], real_model, R, 4.0)
    with pytest.raises(InputError, match="G_R_Gt: expected a rotation"):
        register_capture(nav, ins, real_model, 2 * R, 4.0)
    with pytest.raises(InputError, match="depth_I_m"):
        register_capture(nav, ins, real_model, R, -1.0)
    with pytest.raises(InputError, match="depth_I_m"):
        register_capture(nav, ins, real_model, R, "far")
    with pytest.raises(InputError, match="method"):
        register_capture(nav, ins, real_model, R, 4.0, method="orb")
    with pytest.raises(InputError, match="model"):
        register_capture(nav, ins, "model", R, 4.0)
    with pytest.raises(InputError, match="window_center_uv"):
        angular_error_from_registration(
            Registration(False, "no measurement", np.zeros(2), np.zeros(2), np.zeros(2), 0.0, 0.0), [1.0], None)


@pytest.mark.parametrize("method", ["phase", "ecc"])
def test_unrelated_content_is_never_a_measurement(real_model, rng, method):
    # The navigation image shows a different surface from the inspection image (occlusion, wrong window):
    # a correlation peak exists somewhere, but it must not be reported as a measurement.
    for _ in range(3):
        _, ins, G_R, depth_I, _ = _scene(real_model, "random", rng, np.radians(0.5))
        other_nav, *_ = _scene(real_model, "random", rng, np.radians(0.5))
        reg = register_capture(other_nav, ins, real_model, G_R, depth_I, method=method)
        assert not reg.ok, reg
        assert reg.reason.startswith("no measurement")


def test_sensor_noise_keeps_sub_pixel_accuracy(real_model, rng):
    nav, ins, G_R, depth_I, true_c = _scene(real_model, "random", rng, np.radians(-0.6), np.radians(0.4))
    nav = np.clip(nav + rng.normal(0.0, 5.0, nav.shape), 0, 255).astype(np.uint8)
    ins = np.clip(ins + rng.normal(0.0, 5.0, ins.shape), 0, 255).astype(np.uint8)
    for method in ("phase", "ecc"):
        reg = register_capture(nav, ins, real_model, G_R, depth_I, method=method)
        assert reg.ok, reg.reason
        assert np.linalg.norm(reg.measured_center_uv - true_c) < 0.3


def test_narrow_zoom_measures_with_ecc_and_refuses_phase(real_model):
    # At 6 deg the footprint is about 19 x 11 navigation pixels: ECC still measures, phase correlation
    # (whose Hanning window would leave a handful of rows) declines instead of returning a poor value.
    from dataclasses import replace

    from microinspect.geometry import Intrinsics

    model = replace(real_model, K_ins=Intrinsics.from_hfov(1280, 720, 6.0))
    n_ok = 0
    for seed in range(5):
        rng = np.random.default_rng(seed)
        nav, ins, G_R, depth_I, true_c = _scene(model, "random", rng, np.radians(0.4), np.radians(-0.3))
        reg = register_capture(nav, ins, model, G_R, depth_I, method="ecc")
        if reg.ok:
            n_ok += 1
            assert np.linalg.norm(reg.measured_center_uv - true_c) < 0.2
        phase = register_capture(nav, ins, model, G_R, depth_I, method="phase")
        assert not phase.ok
    assert n_ok >= 2


SILHOUETTE_BIAS_DEG = (0.4, -0.3)


def _true_rotation(model):
    angles = point_at(model, WINDOW_UV, DEPTH_N_M)
    pan_b, tilt_b = np.radians(SILHOUETTE_BIAS_DEG)
    return gimbal_rotation(angles.pan_rad + pan_b, angles.tilt_rad + tilt_b)


def _silhouette_scene(model, rng, parallax_px=6.0):
    """A weakly textured plane whose footprint's right part sees a far horizon (depth +inf in the nav image),
    shifted between the cameras by ``parallax_px`` navigation pixels, as behind a trunk or a car's roof line."""
    nav, ins, G_R, depth_I, true_c = _scene(model, "random", rng, *np.radians(SILHOUETTE_BIAS_DEG))
    nav = (0.5 * nav.astype(np.float32) + 64).astype(np.uint8)  # low contrast plane
    ins = (0.5 * ins.astype(np.float32) + 64).astype(np.uint8)
    strip_u = true_c[0] + 6.0
    depth = np.full(nav.shape[:2], DEPTH_N_M, np.float32)
    v, u = np.mgrid[0:nav.shape[0], 0:nav.shape[1]].astype(np.float32)
    back = u > strip_u
    depth[back] = np.inf

    def horizon(row):
        img = np.where((v < row)[..., None], np.uint8(235), np.uint8(20)).astype(np.uint8)
        return np.repeat(img, 3, axis=2) if img.shape[2] == 1 else img

    nav[back] = horizon(true_c[1] - 2.0)[back]
    # The inspection view of the same background, through the true footprint's homography, with the parallax.
    pp = np.array([model.K_ins.cx, model.K_ins.cy])
    G_R_true = _true_rotation(model)
    o, dirs = model.ins_rays_in_N(pp[None], G_R_true)
    depth_I_true = (DEPTH_N_M - o[2]) / dirs[0, 2]
    H_true, _ = predicted_homography(model, G_R_true, depth_I_true)
    w, h = model.K_ins.width, model.K_ins.height
    to_ins = np.linalg.inv(H_true)
    back_I = cv2.warpPerspective(back.astype(np.uint8), to_ins, (w, h), flags=cv2.INTER_NEAREST).astype(bool)
    hor_I = cv2.warpPerspective(horizon(true_c[1] - 2.0 + parallax_px), to_ins, (w, h), flags=cv2.INTER_LINEAR)
    ins[back_I] = hor_I[back_I]
    return nav, ins, G_R, depth_I, true_c, depth


def test_depth_edge_is_masked_or_refused_never_wrong(real_model, rng):
    """Background behind a silhouette moves with parallax: the nav depth masks it out of the match, and the
    result is right or no measurement, where the unmasked match is pulled towards the background's edge."""
    nav, ins, G_R, depth_I, true_c, depth = _silhouette_scene(real_model, rng)
    unmasked = register_capture(nav, ins, real_model, G_R, depth_I)
    masked = register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=depth)
    assert masked.ok, masked.reason
    assert np.linalg.norm(masked.measured_center_uv - true_c) < 0.3
    # What the mask protects against: unmasked, the horizon's edge leads the match several pixels astray.
    assert not unmasked.ok or np.linalg.norm(unmasked.measured_center_uv - true_c) > 2.0
    # All background: nothing on the plane is left to match.
    far = np.full_like(depth, np.inf)
    reg = register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=far)
    assert not reg.ok and "depth edge" in reg.reason
    with pytest.raises(InputError, match="nav_depth_m"):
        register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=depth[:10])


def _trap_corner_scene(model, rng, parallax_px=8.0, corner_offset_px=(9.0, -5.0)):
    """A sticky trap's corner: a fine grid (3 nav px, nothing a texture match can lock onto) on a board whose
    top-right corner lies in the footprint; beyond its border a textured background further away, seen shifted
    by ``parallax_px`` between the cameras. Returns the views, the nav depth and the board's inspection mask."""
    nav, ins, G_R, depth_I, true_c = _scene(model, "grid", rng, *np.radians(SILHOUETTE_BIAS_DEG), grid_period_px=3.0)
    cu, cv_ = true_c + np.asarray(corner_offset_px)
    v, u = np.mgrid[0:nav.shape[0], 0:nav.shape[1]].astype(np.float32)
    board_N = (u < cu) & (v > cv_)
    bg = cv2.GaussianBlur(rng.standard_normal(nav.shape[:2]).astype(np.float32), (0, 0), 2.0)
    bg = np.clip(0.35 + bg / (6 * bg.std()), 0, 1)

    def background(shift):
        img = cv2.warpAffine(bg, np.float32([[1, 0, shift], [0, 1, 0]]), bg.shape[::-1], flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REFLECT)
        return np.repeat((img * 255).astype(np.uint8)[..., None], 3, axis=2)

    nav[~board_N] = background(0.0)[~board_N]
    depth = np.where(board_N, DEPTH_N_M, 2.5 * DEPTH_N_M).astype(np.float32)
    # The inspection view: board pixels through the true footprint's homography, the background with parallax.
    G_R_true = _true_rotation(model)
    pp = np.array([model.K_ins.cx, model.K_ins.cy])
    o, dirs = model.ins_rays_in_N(pp[None], G_R_true)
    H_true, _ = predicted_homography(model, G_R_true, (DEPTH_N_M - o[2]) / dirs[0, 2])
    w, h = model.K_ins.width, model.K_ins.height
    to_ins = np.linalg.inv(H_true)
    # The board's silhouette in I from the exact border lines, not from a resampled nav mask.
    vi, ui = np.mgrid[0:h, 0:w].astype(np.float64)
    p = H_true @ np.stack([ui.ravel(), vi.ravel(), np.ones(ui.size)])
    un, vn = (p[:2] / p[2]).reshape(2, h, w)
    board_I = (un < cu - 0.5 + 0.5) & (vn > cv_ - 0.5 + 0.5)  # pixel centres: nav pixel k spans k-0.5..k+0.5
    back_I = cv2.warpPerspective(background(parallax_px), to_ins, (w, h), flags=cv2.INTER_LINEAR)
    ins[~board_I] = back_I[~board_I]
    return nav, ins, G_R, depth_I, true_c, depth, board_I


def test_trap_border_is_registered_with_the_background_masked(real_model, rng):
    """A gridded board gives the texture match nothing; its border, with the off-plane background blacked out
    in both views, measures the footprint (a corner fixes both axes) to a fraction of a pixel."""
    nav, ins, G_R, depth_I, true_c, depth, board_I = _trap_corner_scene(real_model, rng)
    texture_only = register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=depth)
    assert not texture_only.ok or np.linalg.norm(texture_only.measured_center_uv - true_c) > 1.0
    reg = register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=depth, ins_mask=board_I)
    assert reg.ok, reg.reason
    assert reg.mode == "border" and reg.tolerance_px == 0.5
    assert np.linalg.norm(reg.measured_center_uv - true_c) < 0.35
    # The border needs both: no navigation depth, no border measurement.
    assert register_capture(nav, ins, real_model, G_R, depth_I, ins_mask=board_I).mode == "texture"
    with pytest.raises(InputError, match="ins_mask"):
        register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=depth, ins_mask=board_I[:10])


def test_a_straight_trap_border_measures_across_it_only(real_model, rng):
    """Only the board's top edge in the footprint: the border gives the residual across it (and says so with
    ``direction_uv``), never a made-up component along it."""
    nav, ins, G_R, depth_I, true_c, depth, board_I = _trap_corner_scene(real_model, rng, corner_offset_px=(80.0, -4.0))
    assert not register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=depth).ok
    reg = register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=depth, ins_mask=board_I)
    assert reg.ok and reg.mode == "border", reg.reason
    n = reg.direction_uv
    assert n is not None and abs(abs(n[1]) - 1.0) < 0.02  # across a horizontal edge
    assert abs((reg.measured_center_uv - true_c) @ n) < 0.3
    assert abs(reg.residual_px @ np.array([-n[1], n[0]])) < 1e-9  # nothing claimed along the border
    assert reg.tolerance_px == 0.5  # its silhouette in the navigation depth is one bit per pixel


def _specks_scene(model, rng, aliased: bool):
    """A plain surface (faint smooth noise) with a few dark specks of 1-3 navigation pixels, hard-edged (a car's
    scratches, dents and trim). ``aliased``: the navigation view point-sampled, as a renderer without
    anti-aliasing draws it (each speck's edges land on pixel boundaries); else averaged over each pixel."""
    angles = point_at(model, WINDOW_UV, DEPTH_N_M)
    G_R = gimbal_rotation(angles.pan_rad, angles.tilt_rad)
    p_N = model.K_nav.backproject(WINDOW_UV, DEPTH_N_M)
    _, A = _plane("flat", rng, half_extent_m=(0.6, 0.4), center_xy=(p_N[0], p_N[1]))
    ht, wt = int(2 * 0.4 / TEX_RES_M), int(2 * 0.6 / TEX_RES_M)
    tex = 0.55 + 0.01 * cv2.GaussianBlur(rng.standard_normal((ht, wt)).astype(np.float32), (0, 0), 3)
    for _ in range(40):
        w, h = rng.integers(3, 14, 2)
        x, y = rng.integers(0, wt - w), rng.integers(0, ht - h)
        tex[y:y + h, x:x + w] = rng.uniform(0.05, 0.3)
    rgb = np.clip(np.dstack([tex, 0.9 * tex + 0.05, 0.8 * tex + 0.1]) * 255, 0, 255).astype(np.uint8)
    K, d = model.K_nav, DEPTH_N_M
    nav_H_tex = K.K @ np.diag([1.0, 1.0, d]) @ A
    if aliased:
        nav = cv2.warpPerspective(rgb, nav_H_tex, (K.width, K.height), flags=cv2.INTER_NEAREST)
    else:
        s = 4
        S = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1.0]])
        big = cv2.warpPerspective(rgb, S @ nav_H_tex, (K.width * s, K.height * s), flags=cv2.INTER_LINEAR)
        nav = cv2.resize(big, (K.width, K.height), interpolation=cv2.INTER_AREA)
    I_T_N = model.I_T_N(G_R)
    M = np.column_stack([I_T_N.R[:, 0], I_T_N.R[:, 1], I_T_N.R[:, 2] * d + I_T_N.t])
    ins = cv2.warpPerspective(rgb, model.K_ins.K @ M @ A, (model.K_ins.width, model.K_ins.height),
                              flags=cv2.INTER_LINEAR)
    pp = np.array([model.K_ins.cx, model.K_ins.cy])
    true_c = model.ins_to_nav_at_depth(pp[None], d, G_R)[0]
    o, dirs = model.ins_rays_in_N(pp[None], G_R)
    return nav, ins, G_R, (d - o[2]) / dirs[0, 2], true_c


def test_the_halves_spread_follows_the_error_of_a_point_sampled_navigation_frame(ideal_model):
    """Small hard-edged specks on a plain surface, the navigation frame point-sampled (the simulator draws it
    without anti-aliasing): each speck reads up to half a pixel off, the match is off by some 0.1 px with a
    quality that says nothing, and the template's halves disagree by about as much. Averaged over each pixel,
    the same scenes register closer and the halves agree."""
    res = {}
    for aliased in (True, False):
        err, spread = [], []
        for seed in range(12):
            nav, ins, G_R, depth_I, true_c = _specks_scene(ideal_model, np.random.default_rng(seed), aliased)
            reg = register_capture(nav, ins, ideal_model, G_R, depth_I)
            if reg.ok:
                assert reg.quality > 0.8 and np.isfinite(reg.spread_px)
                err.append(np.linalg.norm(reg.measured_center_uv - true_c))
                spread.append(reg.spread_px)
        assert len(err) >= 8
        res[aliased] = float(np.sqrt(np.mean(np.square(err)))), float(np.sqrt(np.mean(np.square(spread))))
    (e_a, s_a), (e_s, s_s) = res[True], res[False]
    assert e_a > 0.08 and 0.6 * e_a < s_a < 1.6 * e_a, res
    assert s_a > 2.0 * s_s and e_s < e_a, res


def test_the_spread_is_the_measurement_tolerance_where_it_exceeds_the_quantisation(real_model, rng):
    from microinspect.geometry.metrics import measurement_tolerance_px

    nav, ins, G_R, depth_I, _ = _scene(real_model, "random", rng)
    reg = register_capture(nav, ins, real_model, G_R, depth_I)
    assert reg.ok and 0.0 < reg.spread_px < 0.15  # a smooth texture's halves agree
    assert measurement_tolerance_px(reg) == reg.spread_px
    assert measurement_tolerance_px(replace(reg, tolerance_px=0.5)) == 0.5
    assert measurement_tolerance_px(replace(reg, spread_px=float("nan"))) == 0.0
    phase = register_capture(nav, ins, real_model, G_R, depth_I, method="phase")
    assert phase.ok and np.isnan(phase.spread_px)  # not measured by phase correlation
