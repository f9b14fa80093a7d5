"""Target rendering and detection: rendered corners land where the camera model puts them, and the detector
finds them there (single marker and ChArUco, small and large in the image, grey and colour, through a lens)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from microinspect.calibration.markers import MIN_CHARUCO_CORNERS, as_grey, detect, refine_marker_corners
from microinspect.calibration.render import render_target, target_image
from microinspect.calibration.targets import CharucoTarget, MarkerTarget, aruco_dictionary
from microinspect.errors import InputError
from microinspect.geometry import Intrinsics, RigidTransform

TOL_PX = 0.3


def _facing_marker(rng, depth_m, offset_frac=(0.0, 0.0), tilt_rad=0.3) -> RigidTransform:
    """A marker pose in a camera frame: facing the camera (M's z towards it), tilted at random."""
    R = Rotation.from_rotvec([np.pi, 0.0, 0.0]) * Rotation.from_rotvec(rng.normal(0.0, tilt_rad / 2, 3))
    return RigidTransform(R.as_matrix(), [offset_frac[0] * depth_m, offset_frac[1] * depth_m, depth_m])


def _facing_board(rng, target: CharucoTarget, depth_m, offset=(0.0, 0.0), tilt_rad=0.3) -> RigidTransform:
    """A board pose: OpenCV's board frame (z into the board) roughly aligned with the camera, board centred."""
    R = Rotation.from_rotvec(rng.normal(0.0, tilt_rad / 2, 3)).as_matrix()
    centre = np.array([target.extent_m[0] / 2, target.extent_m[1] / 2, 0.0])
    return RigidTransform(R, np.array([offset[0], offset[1], depth_m]) - R @ centre)


def _errors(obs, K, cam_T_M) -> np.ndarray:
    true = K.project(cam_T_M.apply(obs.object_points))
    return np.linalg.norm(obs.image_points - true, axis=1)


# --- rendering -----------------------------------------------------------------------------------------------

def test_rendered_marker_darkness_equals_projected_black_area():
    # Fronto-parallel marker over a background as bright as the print's white: the summed darkness, divided by
    # the black/white contrast, is the projected area of the black cells, whatever the sub-pixel position.
    K = Intrinsics(400.0, 400.0, 200.3, 150.7, 400, 300)
    target = MarkerTarget()
    cells = aruco_dictionary(target.dictionary).markerSize + 2
    bits = cv2.aruco.generateImageMarker(aruco_dictionary(target.dictionary), target.marker_id, cells, 1)
    n_black = int(np.sum(bits == 0))
    for depth, dx in ((1.3, 0.0123), (2.7, -0.031)):
        T = RigidTransform.from_rotvec([np.pi, 0.0, 0.0], [dx, 0.017, depth])
        img = render_target(target, K, T, background_level=230.0, black_level=25.0, white_level=230.0,
                            supersample=4)
        darkness = np.sum(230.0 - img.astype(float)) / (230.0 - 25.0)
        cell_px = K.fx * target.side_m / cells / depth
        expected = n_black * cell_px**2
        assert darkness == pytest.approx(expected, rel=2e-3)


def test_target_image_maps_marker_corners_to_target_frame():
    target = MarkerTarget(side_m=0.2)
    timg = target_image(target, cell_px=5)
    corners_M = np.column_stack([timg.outline_px, np.ones(4)]) @ timg.M_from_px.T
    np.testing.assert_allclose(corners_M[:, :2], target.corner_points()[:, :2], atol=1e-12)
    # The outer corner pixel really is black and the pixel outside it white.
    r, c = int(timg.outline_px[0, 1] + 0.5), int(timg.outline_px[0, 0] + 0.5)
    assert timg.image[r, c] == 0 and timg.image[r - 1, c - 1] == 255


def test_render_is_deterministic_and_validates(rng):
    K = Intrinsics.from_hfov(320, 240, 60.0)
    T = _facing_marker(rng, 1.0)
    a = render_target(MarkerTarget(), K, T, rng=np.random.default_rng(3), image_noise_sigma=2.0, background="texture")
    b = render_target(MarkerTarget(), K, T, rng=np.random.default_rng(3), image_noise_sigma=2.0, background="texture")
    assert a.dtype == np.uint8 and a.shape == (240, 320)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(InputError, match="rng"):
        render_target(MarkerTarget(), K, T, image_noise_sigma=2.0)
    with pytest.raises(InputError, match="behind the camera"):
        render_target(MarkerTarget(), K, RigidTransform.from_rotvec([np.pi, 0, 0], [0.0, 0.0, -1.0]))
    with pytest.raises(InputError, match="background"):
        render_target(MarkerTarget(), K, T, background="stripes")


# --- single marker ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("depth_m", [2.0, 2.5, 3.0])
def test_small_marker_in_navigation_camera_is_found_to_a_fraction_of_a_pixel(K_nav, depth_m):
    # 0.185 m at 2-3 m in the 120 deg navigation camera: 11-17 px. OpenCV's own corners are up to 1.5 px off
    # here; the photometric refinement brings them well inside the tolerance.
    rng = np.random.default_rng(int(depth_m * 10))
    target = MarkerTarget()
    for offset in ((0.0, 0.0), (0.5, 0.3), (-0.6, -0.25)):
        T = _facing_marker(rng, depth_m, offset)
        img = render_target(target, K_nav, T, rng=rng, background="texture", image_noise_sigma=2.0,
                            blur_sigma_px=0.5)
        obs = detect(img, target, K_nav)
        assert obs is not None
        np.testing.assert_array_equal(obs.corner_ids, [0, 1, 2, 3])
        np.testing.assert_allclose(obs.object_points, target.corner_points())
        assert _errors(obs, K_nav, T).max() < TOL_PX


def test_small_marker_refinement_does_not_rely_on_the_renderers_blur(K_nav, rng):
    # The refinement models a Gaussian blur; blur the image with a box filter instead (another lens).
    target = MarkerTarget()
    T = _facing_marker(rng, 2.5, (0.2, 0.1))
    img = render_target(target, K_nav, T, rng=rng, image_noise_sigma=1.5)
    img = cv2.blur(img, (3, 3))  # a symmetric box, no shift
    obs = detect(img, target, K_nav)
    assert obs is not None
    assert _errors(obs, K_nav, T).max() < TOL_PX


def test_small_marker_under_uneven_light(K_nav, rng):
    target = MarkerTarget()
    T = _facing_marker(rng, 2.2, (-0.3, 0.2))
    img = render_target(target, K_nav, T, rng=rng, image_noise_sigma=1.5, blur_sigma_px=0.5).astype(float)
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    centre = K_nav.project(T.t)
    img = np.clip(img * (1.0 + 0.04 * (u - centre[0]) + 0.02 * (v - centre[1])), 0, 255).astype(np.uint8)
    obs = detect(img, target, K_nav)
    assert obs is not None
    assert _errors(obs, K_nav, T).max() < TOL_PX


def test_refinement_is_not_trusted_when_the_model_does_not_fit(K_nav, rng):
    # Half the marker covered by a grey card: the pattern no longer explains the grey levels.
    target = MarkerTarget()
    T = _facing_marker(rng, 1.5)
    img = render_target(target, K_nav, T, rng=rng, image_noise_sigma=1.0)
    uv = K_nav.project(T.apply(target.corner_points()))
    good = refine_marker_corners(img, uv + 0.3, target, K_nav)
    assert good is not None and np.abs(good - uv).max() < TOL_PX
    lo, hi = uv.min(axis=0).astype(int), uv.max(axis=0).astype(int)
    img[lo[1]:hi[1] + 1, (lo[0] + hi[0]) // 2:hi[0] + 1] = 128
    assert refine_marker_corners(img, uv + 0.3, target, K_nav) is None


def test_large_marker_in_inspection_camera(K_ins, rng):
    target = MarkerTarget()
    for depth in (2.2, 3.0):
        T = _facing_marker(rng, depth, (0.002, -0.003), tilt_rad=0.4)
        img = render_target(target, K_ins, T, rng=rng, image_noise_sigma=2.0, blur_sigma_px=0.7)
        obs = detect(img, target, K_ins)
        assert obs is not None
        assert _errors(obs, K_ins, T).max() < TOL_PX


def test_colour_and_grey_input_give_the_same_corners(K_nav, rng):
    target = MarkerTarget()
    T = _facing_marker(rng, 1.5)
    grey = render_target(target, K_nav, T, rng=rng, image_noise_sigma=1.0)
    colour = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    a, b = detect(grey, target, K_nav), detect(colour, target, K_nav)
    assert a is not None and b is not None
    np.testing.assert_allclose(a.image_points, b.image_points, atol=1e-9)


def test_marker_through_a_distorting_lens_comes_back_in_undistorted_pixels(rng):
    K = Intrinsics(260.0, 260.0, 335.2, 187.9, 672, 376, dist=(-0.17, 0.025, 0.0004, -0.0003, 0.0))
    target = MarkerTarget()
    T = _facing_marker(rng, 1.2, (0.55, 0.25), tilt_rad=0.2)  # off-axis, where the lens bends most
    img = render_target(target, K, T, rng=rng, image_noise_sigma=1.0)
    obs = detect(img, target, K)
    assert obs is not None
    assert _errors(obs, K, T).max() < TOL_PX
    # and the raw (distorted) detection would not be: distortion matters at this position
    raw = detect(img, target, K.undistorted())
    assert _errors(raw, K, T).max() > 1.0


def test_other_marker_id_or_no_marker_gives_none(K_nav, rng):
    T = _facing_marker(rng, 1.0)
    img = render_target(MarkerTarget(marker_id=7), K_nav, T)
    assert detect(img, MarkerTarget(marker_id=23), K_nav) is None
    assert detect(img, MarkerTarget(marker_id=7), K_nav) is not None
    assert detect(np.full((480, 640), 128, np.uint8), MarkerTarget(), K_nav) is None


def test_refinement_gives_up_on_an_image_without_the_marker(K_nav):
    flat = np.full((480, 640), 90, np.uint8)
    uv0 = np.array([[300.0, 200.0], [315.0, 200.0], [315.0, 215.0], [300.0, 215.0]])
    assert refine_marker_corners(flat, uv0, MarkerTarget(), K_nav) is None


def test_as_grey_rejects_what_is_not_an_8_bit_image():
    with pytest.raises(InputError, match="uint8"):
        as_grey(np.zeros((4, 4), np.uint16))
    with pytest.raises(InputError, match="shape"):
        as_grey(np.zeros((4, 4, 2), np.uint8))
    assert as_grey(np.zeros((4, 4, 4), np.uint8)).shape == (4, 4)


# --- ChArUco ----------------------------------------------------------------------------------------------------

def test_charuco_board_in_a_wide_camera(rng):
    target = CharucoTarget()
    K = Intrinsics.from_hfov(640, 480, 90.0)  # squares of 13-17 px at these distances
    for depth in (1.5, 1.9):
        T = _facing_board(rng, target, depth, (0.3 * depth * rng.uniform(-1, 1), 0.2 * depth * rng.uniform(-1, 1)))
        img = render_target(target, K, T, rng=rng, background="texture", image_noise_sigma=2.0, blur_sigma_px=0.5)
        obs = detect(img, target, K)
        assert obs is not None and len(obs) >= MIN_CHARUCO_CORNERS
        np.testing.assert_allclose(obs.object_points, target.object_points(obs.corner_ids))
        assert _errors(obs, K, T).max() < TOL_PX


def test_charuco_board_partly_outside_the_inspection_view(K_ins, rng):
    target = CharucoTarget()
    T = _facing_board(rng, target, 2.5, (0.15, 0.0), tilt_rad=0.1)
    all_uv = K_ins.project(T.apply(target.corner_points()))
    assert not np.all(K_ins.contains(all_uv))  # the test's premise: part of the board is out of view
    img = render_target(target, K_ins, T, rng=rng, image_noise_sigma=2.0, blur_sigma_px=0.7)
    obs = detect(img, target, K_ins)
    assert obs is not None and MIN_CHARUCO_CORNERS <= len(obs) < len(target.corner_points())
    assert np.all(K_ins.contains(obs.image_points))
    assert _errors(obs, K_ins, T).max() < TOL_PX


def test_charuco_too_small_to_read_gives_none(K_nav, rng):
    # The default 0.4 x 0.3 m board at 2.5 m in the 120 deg navigation camera: markers of ~4 px, unreadable.
    target = CharucoTarget()
    img = render_target(target, K_nav, _facing_board(rng, target, 2.5), rng=rng, image_noise_sigma=1.0)
    assert detect(img, target, K_nav) is None


def test_fit_reports_its_residual_and_the_limit_is_a_parameter(K_nav, rng):
    target = MarkerTarget()
    T = _facing_marker(rng, 2.4, (0.1, -0.1))
    img = render_target(target, K_nav, T, rng=rng, image_noise_sigma=1.5, blur_sigma_px=0.5)
    from microinspect.calibration.markers import _find_marker

    uv = _find_marker(img, target, 2)
    stats = {}
    assert refine_marker_corners(img, uv, target, K_nav, stats=stats) is not None
    assert 0 < stats["residual_ratio"] < 0.05 and stats["contrast"] > 100 and stats["shift_px"] < 2.0
    # Below the fit's own residual the same fit is not trusted: the detector's corners are kept.
    assert refine_marker_corners(img, uv, target, K_nav, max_residual=0.5 * stats["residual_ratio"]) is None


def test_markers_bench_rows_and_table():
    from microinspect.bench.markers import format_table, run_markers_bench

    rows = run_markers_bench(("crisp", "sharpen+gamma+jpeg"), poses=3, seed=1)
    assert [r["condition"] for r in rows] == ["crisp", "sharpen+gamma+jpeg"]
    crisp = rows[0]
    assert crisp["found"] == 3 and crisp["accepted"] == 3
    assert crisp["fit_err_px"] < 0.1 < crisp["opencv_err_px"]  # the fit beats OpenCV's corners on a render
    assert rows[1]["residual_ratio"] > crisp["residual_ratio"]  # the camera's processing is what the fit misses
    assert "trusted when residual/contrast <= 0.12" in format_table(rows)
