"""Registration of a surface with relief: a part standing off the window's plane (a door handle, a wheel rim) is
seen from the two cameras' centres with a parallax; with the navigation depth the template places it where the
navigation camera sees it, through the plane alone the match follows it off the truth."""

from __future__ import annotations

import cv2
import numpy as np

from microinspect.geometry import gimbal_rotation
from microinspect.geometry.pointing import point_at
from microinspect.perception.registration import predicted_homography, register_capture

DEPTH_M = 4.0
WINDOW_UV = np.array([402.3, 201.7])
TEX_RES_M = 0.004
BIAS_DEG = (0.35, -0.25)


def _texture(rng, shape, nav_px, contrast):
    """Random texture band-limited to >= ~1.5 navigation pixels (``nav_px`` texture pixels each) so that the
    point-sampled navigation view does not alias, in two octaves."""
    noise = rng.standard_normal(shape).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 1.5 * nav_px) + 4.0 * cv2.GaussianBlur(noise, (0, 0), 4.0 * nav_px)
    return np.clip(0.5 + contrast * tex / tex.std(), 0, 1).astype(np.float32)


def _raycast(o, dirs, plane_tex, part_tex, origin_xy, part_box, part_z, fade_m):
    """Grey image and depth along N's axis of rays (origin o (3,), directions (n, 3) in N): the part's front face
    (the rectangle ``part_box`` (x0, y0, x1, y1) at z_N = part_z) where they meet it, else the plane z_N = DEPTH_M.
    The part's texture fades into the plane's over ``fade_m`` inside its border: no hard edge for the
    point-sampled navigation view to alias, only the parallax under test."""
    t_part = (part_z - o[2]) / dirs[:, 2]
    p = o + t_part[:, None] * dirs
    x0, y0, x1, y1 = part_box
    on_part = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
    t_plane = (DEPTH_M - o[2]) / dirs[:, 2]
    q = o + t_plane[:, None] * dirs
    hit = np.where(on_part[:, None], p, q)
    n = len(hit)
    cols = -(-n // 1024) * 1024  # remap takes maps under 32767 wide: sample in rows of 1024
    col = np.zeros(cols, np.float32)
    row = np.zeros(cols, np.float32)
    col[:n] = (hit[:, 0] - origin_xy[0]) / TEX_RES_M
    row[:n] = (hit[:, 1] - origin_xy[1]) / TEX_RES_M
    col, row = col.reshape(-1, 1024), row.reshape(-1, 1024)
    plane = cv2.remap(plane_tex, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).ravel()[:n]
    part = cv2.remap(part_tex, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).ravel()[:n]
    inside = np.minimum.reduce([hit[:, 0] - x0, x1 - hit[:, 0], hit[:, 1] - y0, y1 - hit[:, 1]])
    weight = np.where(on_part, np.clip(inside / fade_m, 0.0, 1.0), 0.0)
    grey = plane + weight * (part - plane)
    return grey, hit[:, 2]


def _relief_scene(model, rng, proud_m):
    """A weakly textured plane with a strongly textured rectangle ``proud_m`` in front of it across the middle of
    the footprint (the strongest texture in view, as a handle on a plain door). Returns nav (H, W, 3), ins
    (h, w, 3), the reported rotation, the window's range along I, the true centre and the navigation depth."""
    angles = point_at(model, WINDOW_UV, DEPTH_M)
    G_R = gimbal_rotation(angles.pan_rad, angles.tilt_rad)
    G_R_true = gimbal_rotation(angles.pan_rad + np.radians(BIAS_DEG[0]), angles.tilt_rad + np.radians(BIAS_DEG[1]))
    pp = np.array([[model.K_ins.cx, model.K_ins.cy]])
    o, d = model.ins_rays_in_N(pp, G_R)
    depth_I = float((DEPTH_M - o[2]) / d[0, 2])
    H, _ = predicted_homography(model, G_R, depth_I)
    w, h = model.K_ins.width, model.K_ins.height
    corners = cv2.perspectiveTransform(np.array([[[0, 0], [w - 1, h - 1]]], float), H)[0]
    K = model.K_nav
    xy = (corners - [K.cx, K.cy]) / [K.fx, K.fy] * DEPTH_M  # the footprint on the plane, metres
    c, half = xy.mean(axis=0), np.abs(xy[1] - xy[0]) / 2
    part_box = (c[0] - 0.45 * half[0], c[1] - 0.12 * half[1], c[0] + 0.45 * half[0], c[1] + 0.22 * half[1])
    origin = c - 2.5
    n_tex = int(5.0 / TEX_RES_M)
    nav_px_m = DEPTH_M / K.fx
    plane_tex = _texture(rng, (n_tex, n_tex), nav_px_m / TEX_RES_M, 0.03)
    part_tex = _texture(rng, (n_tex, n_tex), nav_px_m / TEX_RES_M, 0.2)
    part_z = DEPTH_M - proud_m
    vv, uu = np.mgrid[0:K.height, 0:K.width].astype(float)
    rays_N = np.column_stack([(uu.ravel() - K.cx) / K.fx, (vv.ravel() - K.cy) / K.fy, np.ones(uu.size)])
    nav, depth = _raycast(np.zeros(3), rays_N, plane_tex, part_tex, origin, part_box, part_z, 3 * nav_px_m)
    vi, ui = np.mgrid[0:h, 0:w].astype(float)
    o_I, d_I = model.ins_rays_in_N(np.column_stack([ui.ravel(), vi.ravel()]), G_R_true)
    ins, _ = _raycast(o_I, d_I, plane_tex, part_tex, origin, part_box, part_z, 3 * nav_px_m)
    to8 = lambda g, shape: np.repeat((g.reshape(shape) * 255).astype(np.uint8)[..., None], 3, axis=2)  # noqa: E731
    # The true centre, as a registration measures it: where the true inspection axis meets the window's plane.
    true_c = model.ins_to_nav_at_depth(pp, DEPTH_M, G_R_true)[0]
    return (to8(nav, (K.height, K.width)), to8(ins, (h, w)), G_R, depth_I, true_c,
            depth.reshape(K.height, K.width).astype(np.float32), part_z)


def _parallax_px(model, G_R, depth_I, part_z):
    """How far the plane's homography places a point on the part's face from where the nav camera sees it."""
    pp = np.array([[model.K_ins.cx, model.K_ins.cy]])
    o, d = model.ins_rays_in_N(pp, G_R)
    on_part = o + (part_z - o[2]) / d[0, 2] * d[0]
    through_plane = o + (DEPTH_M - o[2]) / d[0, 2] * d[0]
    K = model.K_nav
    return float(np.linalg.norm(K.project(through_plane[None])[0] - K.project(on_part[None])[0]))


def test_relief_is_registered_where_the_navigation_camera_sees_it(real_model):
    rng = np.random.default_rng(7)
    nav, ins, G_R, depth_I, true_c, depth, part_z = _relief_scene(real_model, rng, proud_m=0.2)
    # What the test guards against: the part's parallax between the cameras is a large fraction of a pixel.
    assert _parallax_px(real_model, G_R, depth_I, part_z) > 0.4
    through_depth = register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=depth)
    assert through_depth.ok, through_depth.reason
    assert np.linalg.norm(through_depth.predicted_center_uv - true_c) > 1.0  # the pointing was off
    assert np.linalg.norm(through_depth.measured_center_uv - true_c) < 0.08
    # The same pair with the part taken as lying on the plane (a flat depth): the match follows its parallax.
    flat = np.where(np.isfinite(depth), np.float32(DEPTH_M), depth)
    through_plane = register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=flat)
    assert through_plane.ok, through_plane.reason
    assert np.linalg.norm(through_plane.measured_center_uv - true_c) > 0.25


def test_a_flat_surface_registers_the_same_through_its_depth_or_its_plane(real_model):
    rng = np.random.default_rng(8)
    nav, ins, G_R, depth_I, true_c, depth, _ = _relief_scene(real_model, rng, proud_m=0.0)
    with_depth = register_capture(nav, ins, real_model, G_R, depth_I, nav_depth_m=depth)
    without = register_capture(nav, ins, real_model, G_R, depth_I)
    assert with_depth.ok and without.ok, (with_depth.reason, without.reason)
    # Both within the synthetic pairs' few hundredths of a pixel (ECC's interpolation), apart by no more.
    assert np.linalg.norm(with_depth.measured_center_uv - without.measured_center_uv) < 0.05
    assert np.linalg.norm(with_depth.measured_center_uv - true_c) < 0.06
    assert np.linalg.norm(without.measured_center_uv - true_c) < 0.06
