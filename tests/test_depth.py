"""Per-window robust depth, and the synthetic views' analytic depth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from microinspect.errors import InputError
from microinspect.geometry import Intrinsics
from microinspect.planning.depth import WindowDepth, window_depth, window_depths
from microinspect.planning.synthetic import car_view, trunk_view

BAD_VALUES = [np.nan, np.inf, -np.inf, 0.0, -2.0, 0.1, 19.5, 1e6]  # (0.2, 19.0) m is the valid range


@pytest.fixture
def surface(rng):
    """A 120 x 160 depth image of a rough surface near 3 m, float32 like a camera's."""
    return (3.0 + 0.2 * rng.standard_normal((120, 160))).astype(np.float32)


BOX = (40, 30, 78, 51)  # 38 x 21 pixels: columns 40..77, rows 30..50


@pytest.mark.parametrize("bad", BAD_VALUES)
def test_one_bad_pixel_does_not_move_a_flat_window(bad):
    d = np.full((120, 160), 2.5, dtype=np.float32)
    d[40, 59] = bad  # the window centre's neighbourhood, where the 5x5 mean of the original looked
    r = window_depth(d, BOX)
    assert r.depth_m == 2.5 and r.source == "window" and r.reason is None
    assert r.valid_pixels == 38 * 21 - 1


@pytest.mark.parametrize("bad", BAD_VALUES)
def test_a_bad_pixel_is_dropped_not_averaged(surface, bad):
    d = surface.copy()
    d[35:46, 50:61] = bad  # 121 bad pixels in the window
    r = window_depth(d, BOX)
    keep = np.ones(d.shape, dtype=bool)
    keep[35:46, 50:61] = False
    expected = np.median(surface[30:51, 40:78][keep[30:51, 40:78]].astype(float))
    assert r.depth_m == pytest.approx(expected, abs=1e-9)
    assert r.valid_pixels == 38 * 21 - 121


def test_the_median_resists_valid_outliers(surface):
    d = surface.copy()
    d[30:36, 40:78] = 15.0  # a quarter of the window sees a far background, still in range
    r = window_depth(d, BOX)
    assert abs(r.depth_m - 3.0) < 0.2


def test_mask_pixels_come_first():
    d = np.full((100, 100), 9.0)
    d[40:60, 45:100] = 2.0
    mask = np.zeros((100, 100), dtype=bool)
    mask[40:60, 45:100] = True
    box = (30, 35, 68, 56)
    assert window_depth(d, box).depth_m == 9.0  # most of the window sees the background
    r = window_depth(d, box, mask)
    assert (r.depth_m, r.source, r.reason) == (2.0, "mask", None)
    assert r.valid_pixels == 16 * 23  # rows 40..55, columns 45..67


def test_fallback_to_the_window_when_the_mask_has_no_valid_depth():
    d = np.full((100, 100), 4.0)
    mask = np.zeros((100, 100), dtype=bool)
    mask[40:50, 40:50] = True
    d[mask] = np.nan
    r = window_depth(d, (30, 30, 68, 51), mask)
    assert (r.depth_m, r.source) == (4.0, "window")
    assert r.reason.startswith("no valid depth on the mask")
    r = window_depth(d, (0, 0, 20, 20), mask)  # no mask pixel at all in the window
    assert (r.depth_m, r.source) == (4.0, "window")


def test_no_valid_depth_gives_a_reason_never_an_exception():
    d = np.full((100, 100), np.nan)
    d[:, :50] = 30.0  # beyond the range
    r = window_depth(d, (20, 20, 70, 40), np.ones((100, 100), dtype=bool))
    assert r == WindowDepth(None, None, 0, r.reason) and not r.ok
    assert r.reason.startswith("no valid depth in window") and "0.2-19 m" in r.reason


def test_window_half_off_the_image(surface):
    r = window_depth(surface, (-19, 100, 19, 121))  # left half and bottom row outside
    assert r.valid_pixels == 19 * 20
    assert r.depth_m == pytest.approx(np.median(surface[100:120, 0:19].astype(float)))


def test_window_outside_or_between_pixels():
    d = np.full((50, 60), 3.0)
    for box in [(60, 0, 98, 21), (-38, 10, 0, 31), (0, 50, 38, 71), (0, -21, 38, 0)]:
        r = window_depth(d, box)
        assert (r.depth_m, r.reason) == (None, "window outside the image")
    r = window_depth(d, (10.6, 10.6, 11.4, 20.0))  # holds no pixel centre (those lie at i + 0.5)
    assert (r.depth_m, r.reason) == (None, "window holds no pixel centre")


def test_fractional_box_uses_the_pixels_whose_centres_it_holds():
    rows, cols = np.mgrid[:80, :100]
    d = 1.0 + cols + 1000.0 * rows  # every pixel distinct, to read back which ones were used
    r = window_depth(d, (10.4, 20.6, 48.4, 41.6), depth_range_m=(0.5, 1e6))
    # columns ceil(9.9) = 10 .. ceil(47.9) - 1 = 47, rows ceil(20.1) = 21 .. ceil(41.1) - 1 = 41
    assert r.valid_pixels == 38 * 21
    assert r.depth_m == pytest.approx(np.median(d[21:42, 10:48]))
    # a box shifted by exactly half a pixel keeps the pixel whose centre sits on its left edge
    assert window_depth(d, (10.5, 20.0, 48.5, 41.0), depth_range_m=(0.5, 1e6)).valid_pixels == 38 * 21


def test_depth_range_is_inclusive():
    d = np.array([[0.2, 19.0], [0.19, 19.01]])
    r = window_depth(d, (0, 0, 2, 2))
    assert r.valid_pixels == 2 and r.depth_m == pytest.approx((0.2 + 19.0) / 2)


def test_vectorised_equals_one_at_a_time(rng):
    d = (2.0 + rng.random((90, 120)) * 5).astype(np.float32)
    d[rng.random(d.shape) < 0.3] = np.nan
    d[rng.random(d.shape) < 0.05] = np.inf
    d[:, 100:] = np.nan
    mask = rng.random(d.shape) < 0.5
    mask[:40] = False
    x0 = rng.uniform(-40, 130, 60)
    y0 = rng.uniform(-30, 100, 60)
    boxes = np.stack([x0, y0, x0 + rng.uniform(1, 45, 60), y0 + rng.uniform(1, 25, 60)], axis=1)
    for m in (None, mask):
        many = window_depths(d, boxes, m)
        assert len(many) == 60
        singles = [window_depth(d, b, m) for b in boxes]
        assert [many[i] for i in range(60)] == singles
        np.testing.assert_array_equal(many.ok, [s.ok for s in singles])
        # the one-at-a-time result against a plain numpy median of the same pixels
        for b, s in zip(boxes, singles):
            c0, r0 = max(math.ceil(b[0] - 0.5), 0), max(math.ceil(b[1] - 0.5), 0)
            c1, r1 = min(max(math.ceil(b[2] - 0.5), 0), 120), min(max(math.ceil(b[3] - 0.5), 0), 90)
            patch = d[r0:r1, c0:c1].astype(float)
            ok = np.isfinite(patch) & (patch >= 0.2) & (patch <= 19.0)
            if m is not None and np.any(ok & m[r0:r1, c0:c1]):
                ok &= m[r0:r1, c0:c1]
            if ok.any():
                assert s.depth_m == pytest.approx(np.median(patch[ok]), abs=1e-12)
            else:
                assert s.depth_m is None
    assert len(window_depths(d, np.zeros((0, 4)))) == 0


def test_validation_errors():
    d = np.full((10, 10), 2.0)
    with pytest.raises(InputError, match=r"2D depth image \(H, W\)"):
        window_depth(np.ones((10, 10, 3)), (0, 0, 5, 5))
    with pytest.raises(InputError, match="numeric depth image"):
        window_depth(np.full((4, 4), "x"), (0, 0, 2, 2))
    with pytest.raises(InputError, match=r"box: expected \(x0, y0, x1, y1\)"):
        window_depth(d, (0, 0, 5))
    with pytest.raises(InputError, match=r"boxes: expected shape \(N, 4\)"):
        window_depths(d, np.zeros((3, 3)))
    with pytest.raises(InputError, match="x1 > x0 and y1 > y0"):
        window_depth(d, (5, 0, 5, 5))
    with pytest.raises(InputError, match="NaN or inf"):
        window_depth(d, (0, 0, np.nan, 5))
    with pytest.raises(InputError, match=r"mask: expected the depth image's shape \(10, 10\)"):
        window_depth(d, (0, 0, 5, 5), np.ones((5, 5), dtype=bool))
    with pytest.raises(InputError, match=r"boolean or 0/1 values, found \[2\]"):
        window_depth(d, (0, 0, 5, 5), np.full((10, 10), 2))
    for bad in [(5.0, 1.0), (-1.0, 3.0), (0.2, np.inf), "near"]:
        with pytest.raises(InputError, match="depth_range_m"):
            window_depth(d, (0, 0, 5, 5), depth_range_m=bad)


# synthetic views --------------------------------------------------------------------------------------------------


@pytest.fixture
def K_axis():
    """The simulation navigation camera with its principal point on a pixel centre (320, 240)."""
    K = Intrinsics.from_hfov(640, 480, 120.0)
    return Intrinsics(K.fx, K.fy, 320.0, 240.0, 640, 480)


def test_trunk_depth_is_the_ray_cylinder_intersection(K_axis):
    view = trunk_view(K_axis, 3.0, 1.2, taper_per_m=0.0, branch=False)
    assert view.depth_m.dtype == np.float32 and view.mask.dtype == bool
    np.testing.assert_array_equal(np.isfinite(view.depth_m), view.mask)
    assert view.depth_m[240, 320] == pytest.approx(3.0 - 0.6, abs=1e-5)
    # every surface pixel back-projects onto the cylinder (x - 0)^2 + (z - 3)^2 = 0.6^2
    v, u = np.nonzero(view.mask)
    p = K_axis.backproject(np.stack([u, v], axis=1).astype(float), view.depth_m[v, u].astype(float))
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 2] - 3.0), 0.6, atol=1e-5)
    # silhouette: the tangent rays at +-asin(r / d)
    row = np.flatnonzero(view.mask[240])
    half_width = K_axis.fx * math.tan(math.asin(0.6 / 3.0))
    assert abs((row[-1] - row[0] + 1) - 2 * half_width) <= 2


def test_trunk_taper_branch_and_ground(K_axis):
    view = trunk_view(K_axis, 3.0, 1.2, taper_per_m=0.1, camera_height_m=1.5, trunk_height_m=4.0)
    v, u = np.nonzero(view.mask)
    p = K_axis.backproject(np.stack([u, v], axis=1).astype(float), view.depth_m[v, u].astype(float))
    on_cone = np.abs(np.hypot(p[:, 0], p[:, 2] - 3.0) - (0.6 + 0.05 * p[:, 1])) < 1e-4
    on_branch = np.abs(np.hypot(p[:, 1] - (1.5 - 3.0), p[:, 2] - 3.0) - 0.11) < 1e-4
    assert np.all(on_cone | on_branch) and on_branch.sum() > 50
    assert np.all(p[on_branch, 0] > 0)  # the stub points right
    assert p[:, 1].max() <= 1.5 + 1e-6 and p[:, 1].min() >= 1.5 - 4.0 - 1e-6  # between ground and crown
    # the taper makes the trunk narrower higher up (smaller v)
    assert np.count_nonzero(view.mask[100]) < np.count_nonzero(view.mask[300])


def test_trunk_background_and_validation(K_nav):
    view = trunk_view(K_nav, background_depth_m=15.0)
    assert np.all(view.depth_m[~view.mask] == 15.0) and np.all(view.depth_m[view.mask] < 15.0)
    assert "trunk diameter 1.2 m" in view.description
    with pytest.raises(InputError, match="inside the trunk"):
        trunk_view(K_nav, 0.5, 1.2)
    with pytest.raises(InputError, match="distance_m"):
        trunk_view(K_nav, -3.0)


def test_car_view_is_a_plane_filling_half_the_image(K_axis):
    view = car_view(K_axis)
    assert 0.4 < view.mask.mean() < 0.6
    v, u = np.nonzero(view.mask)
    p = K_axis.backproject(np.stack([u, v], axis=1).astype(float), view.depth_m[v, u].astype(float))
    yaw = math.radians(10.0)
    n = np.array([-math.sin(yaw), 0.0, math.cos(yaw)])
    np.testing.assert_allclose(p @ n, n @ [0.2, 0.9, 0.8], atol=1e-5)
    # the wheel arches make the mask non-convex: some image row crosses the body, an arch, and the body again
    assert any(np.any(np.diff(np.flatnonzero(row)) > 1) for row in view.mask)
    with pytest.raises(InputError, match="yaw_deg"):
        car_view(K_axis, yaw_deg=85.0)
