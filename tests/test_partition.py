"""Partitioning (Algorithm 1, its fast twin, the coverage-complete variant), visit order, travel and coverage."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from microinspect.errors import ConfigError, InputError
from microinspect.geometry import Intrinsics
from microinspect.geometry.pointing import solve_pan_tilt
from microinspect.planning.partition import (
    PartitionConfigError,
    Window,
    WindowSet,
    WindowSize,
    gimbal_travel_rad,
    mask_coverage,
    partition_complete,
    partition_fast,
    partition_reference,
    visit_order,
    window_boxes,
    window_centers_uv,
    window_size,
)
from microinspect.planning.synthetic import car_view, trunk_view

PARTITIONERS = [partition_reference, partition_fast, partition_complete]
SIM = WindowSize(38, 21)

# Bounded, derandomised property tests: the same examples on every run, a few seconds in all.
PROPERTY = settings(max_examples=120, deadline=None, derandomize=True)


# window size ------------------------------------------------------------------------------------------------------


def test_window_size_simulation_rig(K_nav, K_ins):
    assert window_size(K_nav, K_ins) == WindowSize(38, 21)


def test_window_size_real_rig():
    # ZED 2 VGA (672x376, fx 263.29) and the Sony ILX-LR1 at 55 mm x4 digital zoom (1280x720, fx ~8070).
    nav = Intrinsics(263.29, 263.29, 335.5, 187.5, 672, 376)
    ins = Intrinsics(8070.0, 8070.0, 639.5, 359.5, 1280, 720)
    assert window_size(nav, ins) == WindowSize(41, 23)


def test_window_size_uses_the_inspection_image_size(K_nav, K_ins):
    # The paper's equation prints W_nav, H_nav; the footprint scales with the inspection image instead.
    half = Intrinsics(K_ins.fx, K_ins.fy, 319.5, 179.5, 640, 360)
    assert window_size(K_nav, half) == WindowSize(math.floor(640 * K_nav.fx / K_ins.fx),
                                                  math.floor(360 * K_nav.fy / K_ins.fy))


def test_window_size_rejects_swapped_cameras(K_nav, K_ins):
    tiny = Intrinsics(20000.0, 20000.0, 5.5, 5.5, 12, 12)
    with pytest.raises(InputError, match="under one pixel"):
        window_size(K_nav, tiny)
    with pytest.raises(InputError, match="expected two Intrinsics"):
        window_size(K_nav, (38, 21))


@pytest.mark.parametrize("w, h", [(0, 21), (38, -1), (38.5, 21), (True, 21), ("38", 21)])
def test_window_size_validation(w, h):
    with pytest.raises(InputError, match="positive integer"):
        WindowSize(w, h)


def test_window_centre_uses_the_pixel_centre_convention():
    w = Window(10, 20, 48, 41, 1.0, 0, 0)
    assert w.center_uv == (28.5, 30.0)  # pixels 10..47 and 20..40
    assert (w.width, w.height, w.box) == (38, 21, (10, 20, 48, 41))
    np.testing.assert_array_equal(window_centers_uv([w]), [[28.5, 30.0]])
    np.testing.assert_array_equal(window_boxes([w]), [[10, 20, 48, 41]])


# Algorithm 1 by hand ----------------------------------------------------------------------------------------------


def _rect_mask():
    m = np.zeros((10, 12), dtype=bool)
    m[2:7, 1:9] = True  # rows 2..6, columns 1..8
    return m


def test_reference_follows_algorithm_1_on_a_worked_example():
    # X0 = 1:4:8 -> (1, 5); Y0 = 2:3:6 -> (2, 5), reversed -> (5, 2). Windows at y0 = 5 see mask rows 5..6 only:
    # 2 x 4 = 8 of 12 pixels; windows at y0 = 2 see rows 2..4: 12 of 12.
    got = partition_reference(_rect_mask(), (4, 3), 0.0, 0.6)
    assert [(w.x0, w.y0, w.x1, w.y1) for w in got] == [(1, 5, 5, 8), (5, 5, 9, 8), (1, 2, 5, 5), (5, 2, 9, 5)]
    assert [w.occupancy for w in got] == pytest.approx([8 / 12, 8 / 12, 1.0, 1.0])
    assert [(w.row, w.col) for w in got] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    high = partition_reference(_rect_mask(), (4, 3), 0.0, 0.7)
    assert [(w.x0, w.y0) for w in high] == [(1, 2), (5, 2)]


def test_reference_strides_with_overlap():
    # sx = floor(4 * 0.5) = 2, sy = floor(3 * 0.5) = 1: X0 = 1, 3, 5, 7; Y0 = 6, 5, 4, 3, 2.
    got = partition_reference(_rect_mask(), (4, 3), 0.5, 1.0)
    assert sorted({w.x0 for w in got}) == [1, 3, 5]  # x0 = 7 reaches column 10, off the mask
    assert [w.y0 for w in got][::3] == [4, 3, 2]  # rows 6 and 5 hang below the mask, bottom first


def test_threshold_ties_are_accepted_by_both():
    m = np.zeros((60, 80), dtype=bool)
    m[10:31, 5:24] = True  # 21 x 19 = 399 = 0.5 * 38 * 21 pixels in the first window
    ref = partition_reference(m, SIM, 0.0, 0.5)
    assert len(ref) == 1 and ref[0].occupancy == 0.5
    assert partition_fast(m, SIM, 0.0, 0.5) == ref
    # Just above the tie, tau * A = 399.0000000008 rejects the 399 pixels (a threshold rounded to an integer, or
    # compared in float32, would accept them).
    assert partition_reference(m, SIM, 0.0, 0.5 + 1e-12) == []
    assert partition_fast(m, SIM, 0.0, 0.5 + 1e-12) == []


def test_empty_mask_gives_no_windows():
    for part in PARTITIONERS:
        assert part(np.zeros((48, 64), dtype=np.uint8), SIM) == []
        assert part(np.zeros((0, 0), dtype=bool), SIM) == []


def test_integer_and_float_masks_equal_bool(rng):
    m = rng.random((120, 160)) < 0.6
    for part in PARTITIONERS:
        expected = part(m, SIM, 0.0, 0.3)
        assert part(m.astype(np.uint8), SIM, 0.0, 0.3) == expected
        assert part(m.astype(float), SIM, 0.0, 0.3) == expected


# validation -------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("part", PARTITIONERS)
def test_validation_errors(part):
    m = np.ones((50, 60), dtype=bool)
    with pytest.raises(InputError, match=r"2D array \(H, W\), got shape \(50, 60, 3\)"):
        part(np.ones((50, 60, 3), dtype=bool), SIM)
    with pytest.raises(InputError, match="2D array"):
        part(np.ones(60, dtype=bool), SIM)
    with pytest.raises(InputError, match=r"found 255 \(3000 pixels\)"):
        part(np.full((50, 60), 255, dtype=np.uint8), SIM)
    bad = m.astype(float)
    bad[3, 4] = np.nan
    with pytest.raises(InputError, match="found nan"):
        part(bad, SIM)
    with pytest.raises(InputError, match="got dtype <U1"):
        part(np.full((5, 5), "a"), SIM)
    with pytest.raises(InputError, match="positive integer"):
        part(m, (0, 21))
    with pytest.raises(InputError, match="positive integer"):
        part(m, (38.5, 21))
    with pytest.raises(InputError, match="WindowSize or"):
        part(m, 38)
    with pytest.raises(InputError, match=r"0 <= overlap < 1"):
        part(m, SIM, 1.0)
    with pytest.raises(InputError, match=r"0 <= overlap < 1"):
        part(m, SIM, -0.1)
    with pytest.raises(InputError, match=r"0 < occupancy <= 1"):
        part(m, SIM, 0.0, 0.0)
    with pytest.raises(InputError, match=r"0 < occupancy <= 1"):
        part(m, SIM, 0.0, 1.5)
    with pytest.raises(InputError, match="must be numbers"):
        part(m, SIM, "lots")


@pytest.mark.parametrize("part", PARTITIONERS)
def test_zero_stride_is_a_configuration_error_even_for_an_empty_mask(part):
    for mask in (np.ones((20, 20), dtype=bool), np.zeros((20, 20), dtype=bool)):
        with pytest.raises(PartitionConfigError, match=r"sy = floor\(1 \* \(1 - 0.5\)\) = 0") as err:
            part(mask, (38, 1), 0.5)
        assert isinstance(err.value, InputError) and isinstance(err.value, ConfigError)
    with pytest.raises(PartitionConfigError, match=r"sx = floor\(38 \* \(1 - 0.99\)\) = 0"):
        part(np.ones((20, 20), dtype=bool), SIM, 0.99)


# fast == reference ------------------------------------------------------------------------------------------------


def _random_mask(seed: int, kind: str) -> np.ndarray:
    """A seeded random mask: ellipse blobs (some with holes, some over the border), speckle, or a full image."""
    r = np.random.default_rng(seed)
    H, W = int(r.integers(1, 140)), int(r.integers(1, 160))
    yy, xx = np.mgrid[:H, :W]
    m = np.zeros((H, W), dtype=bool)
    if kind == "full":
        return ~m
    if kind == "speckle":
        return r.random((H, W)) < r.uniform(0.05, 0.95)
    for _ in range(int(r.integers(1, 5))):
        # centres may lie outside the image, so blobs get cut by the border
        cy, cx = r.uniform(-0.2 * H, 1.2 * H), r.uniform(-0.2 * W, 1.2 * W)
        ay, ax = r.uniform(1, 0.7 * H + 2), r.uniform(1, 0.7 * W + 2)
        blob = ((yy - cy) / ay) ** 2 + ((xx - cx) / ax) ** 2 <= 1
        m = (m & ~blob) if (kind == "holes" and m.any() and r.random() < 0.5) else (m | blob)
    return m


@PROPERTY
@given(
    seed=st.integers(0, 2**32 - 1),
    kind=st.sampled_from(["blobs", "holes", "speckle", "full"]),
    w=st.integers(1, 60),
    h=st.integers(1, 40),
    # 0.75 and 0.9 make windows span many strides (h = q sy + r with q up to 10)
    overlap=st.sampled_from([0.0, 0.5, 0.25, 0.75, 0.9]),
    occupancy=st.one_of(st.sampled_from([0.05, 0.3, 0.5, 1.0]), st.floats(0.01, 1.0)),
)
def test_fast_equals_reference(seed, kind, w, h, overlap, occupancy):
    mask = _random_mask(seed, kind)
    try:
        ref = partition_reference(mask, (w, h), overlap, occupancy)
    except PartitionConfigError:
        with pytest.raises(PartitionConfigError):
            partition_fast(mask, (w, h), overlap, occupancy)
        return
    assert partition_fast(mask, (w, h), overlap, occupancy) == ref


def test_fast_equals_reference_with_windows_larger_than_the_mask_and_image():
    m = np.zeros((30, 40), dtype=bool)
    m[5:12, 30:40] = True  # touches the right border
    for tau in (0.01, 0.05, 0.1):
        ref = partition_reference(m, (64, 48), 0.0, tau)
        assert partition_fast(m, (64, 48), 0.0, tau) == ref
    assert len(partition_reference(m, (64, 48), 0.0, 0.02)) == 1


@pytest.mark.parametrize("view", ["trunk", "car"])
@pytest.mark.parametrize("overlap, occupancy", [(0.0, 0.5), (0.5, 0.3), (0.3, 1.0)])
def test_fast_equals_reference_on_the_synthetic_views(K_nav, view, overlap, occupancy):
    mask = (trunk_view if view == "trunk" else car_view)(K_nav).mask
    ref = partition_reference(mask, SIM, overlap, occupancy)
    assert ref and partition_fast(mask, SIM, overlap, occupancy) == ref


def test_fast_handles_widths_that_are_not_a_multiple_of_eight_and_tall_windows(rng):
    # The fast path sums eight columns per uint64 word (padding odd widths), which holds at most 255 rows per sum:
    # strides of more rows are summed in chunks.
    m = rng.random((600, 37)) < 0.7
    for size in [(5, 3), (7, 300), (40, 599), (3, 256)]:
        for overlap in (0.0, 0.5):
            assert partition_fast(m, size, overlap, 0.5) == partition_reference(m, size, overlap, 0.5)
    view = np.lib.stride_tricks.as_strided(m, shape=(300, 37), strides=(m.strides[0] * 2, m.strides[1]))
    assert partition_fast(view, (5, 3), 0.0, 0.5) == partition_reference(view, (5, 3), 0.0, 0.5)
    # a contiguous mask that starts at an odd address: its rows viewed as uint64 words are unaligned
    buf = np.zeros(120 * 64 + 3, dtype=bool)
    odd = buf[3:].reshape(120, 64)
    odd[...] = rng.random((120, 64)) < 0.5
    assert odd.flags.c_contiguous and not odd.view(np.uint64).flags.aligned
    for overlap in (0.0, 0.5):
        assert partition_fast(odd, (9, 5), overlap, 0.5) == partition_reference(odd, (9, 5), overlap, 0.5)


# the WindowSet returned by the fast and complete partitioners ------------------------------------------------------


def _car_sets(K_nav):
    mask = car_view(K_nav).mask
    return mask, partition_reference(mask, SIM, 0.0, 0.5), partition_fast(mask, SIM, 0.0, 0.5)


def test_window_set_is_a_sequence_of_windows(K_nav):
    from collections.abc import Sequence

    _, ref, ws = _car_sets(K_nav)
    assert isinstance(ws, WindowSet) and isinstance(ws, Sequence) and type(ref) is list
    assert len(ws) == len(ref) > 100 and bool(ws) and not WindowSet.empty()
    assert ws[0] == ref[0] and ws[-1] == ref[-1] and ws[np.int64(5)] == ref[5]
    assert type(ws[3]) is Window and type(ws[3].x0) is int and type(ws[3].occupancy) is float
    assert type(ws[3].rescued) is bool
    assert list(ws) == ref and list(reversed(ws)) == ref[::-1] and ref[7] in ws
    assert ws.index(ref[9]) == 9 and ws.count(ref[9]) == 1
    with pytest.raises(IndexError, match="out of range"):
        ws[len(ws)]
    with pytest.raises(IndexError, match="out of range"):
        ws[-len(ws) - 1]
    with pytest.raises(TypeError, match="integers or slices"):
        ws["0"]


def test_window_set_windows_are_made_once(K_nav):
    _, _, ws = _car_sets(K_nav)
    first = ws[4]  # made alone, before the rest
    assert ws[4] is first and list(ws)[4] is first and ws[-1] is list(ws)[-1]
    assert visit_order(ws, "paper")[4] is first  # the pipeline's order hands out the same objects


def test_window_set_slicing(K_nav):
    _, ref, ws = _car_sets(K_nav)
    for sl in (slice(3, 17), slice(None, None, -1), slice(5, None, 4), slice(50, 10), slice(-3, None)):
        part = ws[sl]
        assert isinstance(part, WindowSet) and part == ref[sl] and len(part) == len(ref[sl])
        np.testing.assert_array_equal(part.boxes, ws.boxes[sl])
    made = ws[10]
    assert ws[8:12][2] is made


def test_window_set_equality(K_nav):
    mask, ref, ws = _car_sets(K_nav)
    assert ws == ref and ref == ws and ws == tuple(ref) and not (ws != ref)
    assert ws == partition_fast(mask, SIM, 0.0, 0.5) and ws == WindowSet.from_windows(ref)
    assert ws != ref[:-1] and ws != ref[::-1] and ws != partition_fast(mask, SIM, 0.0, 0.6)
    changed = list(ref)
    changed[20] = Window(*changed[20].box, changed[20].occupancy, changed[20].row, changed[20].col, rescued=True)
    assert ws != changed and ws != WindowSet.from_windows(changed)
    assert ws != "windows" and ws != None  # noqa: E711 (== with a foreign type is False, not an error)
    assert WindowSet.empty() == [] and [] == WindowSet.empty() and WindowSet.empty() != ref
    with pytest.raises(TypeError):
        hash(ws)


def test_window_set_is_immutable(K_nav):
    _, ref, ws = _car_sets(K_nav)
    for name in ("boxes", "occupancy", "row", "col", "rescued", "centers_uv"):
        a = getattr(ws, name)
        if name == "centers_uv":  # computed: a new array each time, so writing it cannot reach the set
            a[0] = -1.0
            assert getattr(ws, name)[0, 0] != -1.0
            continue
        with pytest.raises(ValueError, match="read-only"):
            a[0] = 0
        with pytest.raises(ValueError):
            a.setflags(write=True)
    with pytest.raises(AttributeError, match="immutable"):
        ws.boxes = np.zeros((1, 4), dtype=int)
    with pytest.raises(AttributeError, match="immutable"):
        ws.extra = 1
    with pytest.raises(AttributeError, match="immutable"):
        del ws.boxes
    with pytest.raises(TypeError):
        ws[0] = ref[0]
    # the public constructor copies: changing the arrays it was given does not change the set
    boxes = np.array([[0, 0, 4, 3]])
    one = WindowSet(boxes, [0.5], [0], [0])
    boxes[0, 0] = 2
    assert one[0] == Window(0, 0, 4, 3, 0.5, 0, 0)


def test_window_set_arrays_match_the_windows(K_nav):
    _, ref, ws = _car_sets(K_nav)
    np.testing.assert_array_equal(ws.boxes, [w.box for w in ref])
    np.testing.assert_array_equal(ws.centers_uv, [w.center_uv for w in ref])
    np.testing.assert_array_equal(ws.occupancy, [w.occupancy for w in ref])
    np.testing.assert_array_equal(ws.row, [w.row for w in ref])
    np.testing.assert_array_equal(ws.col, [w.col for w in ref])
    assert ws.boxes.dtype == np.int64 and ws.boxes.shape == (len(ref), 4) and ws.rescued.dtype == bool
    assert WindowSet.empty().boxes.shape == (0, 4) and WindowSet.empty().centers_uv.shape == (0, 2)


def test_window_set_construction_and_pickling(K_nav):
    import pickle

    _, ref, ws = _car_sets(K_nav)
    assert WindowSet.from_windows(ref) == ws and WindowSet.from_windows([]) == []
    back = pickle.loads(pickle.dumps(ws))
    assert back == ws and back == ref and not back.boxes.flags.writeable
    assert "WindowSet(182 windows" in repr(ws) and repr(WindowSet.empty()) == "WindowSet([])"
    with pytest.raises(InputError, match=r"boxes of shape \(N, 4\)"):
        WindowSet(np.zeros((2, 3), dtype=int), [0.5, 0.5], [0, 0], [0, 1])
    with pytest.raises(InputError, match=r"occupancy of shape \(2,\)"):
        WindowSet([[0, 0, 4, 3], [4, 0, 8, 3]], [0.5], [0, 0], [0, 1])
    with pytest.raises(InputError, match="integer boxes"):
        WindowSet([[0, 0, 4.5, 3]], [0.5], [0], [0])
    with pytest.raises(InputError, match="x1 > x0 and y1 > y0"):
        WindowSet([[4, 0, 4, 3]], [0.5], [0], [0])
    with pytest.raises(InputError, match=r"occupancy in \[0, 1\]"):
        WindowSet([[0, 0, 4, 3]], [1.5], [0], [0])
    with pytest.raises(InputError, match="boolean rescued"):
        WindowSet([[0, 0, 4, 3]], [0.5], [0], [0], [1])
    with pytest.raises(InputError, match="expected Window objects"):
        WindowSet.from_windows([(0, 0, 4, 3)])


def test_complete_returns_a_window_set(K_nav):
    mask = car_view(K_nav).mask
    wins = partition_complete(mask, SIM, 0.0, 0.5)
    assert isinstance(wins, WindowSet) and wins.rescued.any() and not wins.rescued.all()
    assert [w.rescued for w in wins] == wins.rescued.tolist()
    assert WindowSet.from_windows(list(wins)) == wins


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(["blobs", "holes", "speckle"]),
       overlap=st.sampled_from([0.0, 0.5]), complete=st.booleans())
def test_pipeline_helpers_accept_window_sets_and_lists(seed, kind, overlap, complete):
    mask = _random_mask(seed, kind)
    ws = (partition_complete if complete else partition_fast)(mask, (13, 7), overlap, 0.3)
    wl = list(ws)
    assert isinstance(ws, WindowSet)
    for order in ("paper", "serpentine"):
        got = visit_order(ws, order)
        assert type(got) is list and got == visit_order(wl, order)
    # shuffled input: visit_order sorts a WindowSet the way it sorts a list
    perm = np.random.default_rng(seed).permutation(len(wl))
    shuffled = [wl[i] for i in perm]
    assert visit_order(WindowSet.from_windows(shuffled), "serpentine") == visit_order(shuffled, "serpentine")
    np.testing.assert_array_equal(window_boxes(ws), window_boxes(wl))
    np.testing.assert_array_equal(window_centers_uv(ws), window_centers_uv(wl))
    assert window_boxes(ws).dtype == float and window_boxes(ws).shape == (len(wl), 4)
    assert mask_coverage(mask, ws) == mask_coverage(mask, wl)


# coverage-complete variant ----------------------------------------------------------------------------------------


def _convex_mask(seed: int, w: int, h: int, shape: str) -> np.ndarray:
    """A seeded convex surface at least a window wide and tall: a rotated ellipse or a random convex polygon.

    The surface may run off the image; the visible part is still convex.
    """
    from scipy.spatial import ConvexHull

    r = np.random.default_rng(seed)
    H, W = int(r.integers(h + 2, 200)), int(r.integers(w + 2, 240))
    yy, xx = np.mgrid[:H, :W]
    cx, cy = r.uniform(-0.1 * W, 1.1 * W), r.uniform(-0.1 * H, 1.1 * H)
    if shape == "ellipse":
        a, b, th = r.uniform(w / 2, W), r.uniform(h / 2, H), r.uniform(0, np.pi)
        u = (xx - cx) * np.cos(th) + (yy - cy) * np.sin(th)
        v = -(xx - cx) * np.sin(th) + (yy - cy) * np.cos(th)
        m = (u / a) ** 2 + (v / b) ** 2 <= 1
    else:
        pts = r.uniform(-1, 1, (int(r.integers(3, 12)), 2)) * [r.uniform(w, W), r.uniform(h, H)] + [cx, cy]
        hull = ConvexHull(pts)
        eq = hull.equations  # (K, 3): n . p + c <= 0 inside
        m = np.all(eq[:, 0, None, None] * xx + eq[:, 1, None, None] * yy + eq[:, 2, None, None] <= 1e-9, axis=0)
    ys, xs = np.nonzero(m)
    if ys.size == 0 or np.ptp(xs) + 1 < w or np.ptp(ys) + 1 < h:
        return np.zeros_like(m)  # the visible part is smaller than a window: outside the guarantee
    return m


@PROPERTY
@given(
    seed=st.integers(0, 2**32 - 1),
    shape=st.sampled_from(["ellipse", "polygon"]),
    w=st.integers(3, 50),
    h=st.integers(3, 30),
    overlap=st.sampled_from([0.0, 0.5]),
    occupancy=st.sampled_from([0.1, 0.3, 0.5, 0.8, 1.0]),
)
def test_complete_covers_every_pixel_of_a_convex_surface(seed, shape, w, h, overlap, occupancy):
    mask = _convex_mask(seed, w, h, shape)
    wins = partition_complete(mask, (w, h), overlap, occupancy)
    assert mask_coverage(mask, wins) == 1.0
    for win in wins:
        # accepted by the threshold, or by the coverage rule; never both
        assert win.rescued == (win.occupancy < occupancy)
        assert (win.width, win.height) == (w, h)


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(["blobs", "holes", "speckle"]),
       overlap=st.sampled_from([0.0, 0.5]), occupancy=st.sampled_from([0.3, 0.5, 1.0]))
def test_complete_covers_any_mask(seed, kind, overlap, occupancy):
    mask = _random_mask(seed, kind)
    assert mask_coverage(mask, partition_complete(mask, (13, 7), overlap, occupancy)) == 1.0


def test_algorithm_1_leaves_a_strip_that_complete_covers(K_nav):
    mask = car_view(K_nav).mask
    paper = partition_fast(mask, SIM, 0.0, 0.5)
    complete = partition_complete(mask, SIM, 0.0, 0.5)
    assert mask_coverage(mask, paper) < 0.99
    assert mask_coverage(mask, complete) == 1.0
    # fitting the grid to the surface should not cost many more windows than the paper's grid
    assert len(complete) <= 1.25 * len(paper)


def test_complete_centres_a_narrow_run_and_fits_a_wide_one():
    m = np.zeros((100, 200), dtype=bool)
    m[20:80, 100:110] = True  # 10 px wide: narrower than the window
    wins = partition_complete(m, SIM, 0.0, 0.5)
    assert {w.center_uv[0] for w in wins} == {104.5}
    assert {w.x0 for w in wins} == {86}
    # rows from y = 20 to 79: 60 px, three windows of 21 with steps <= 21, the last ending at row 79
    assert sorted(w.y0 for w in wins) == [20, 39, 59]
    assert [w.row for w in wins] == [0, 1, 2] and wins[0].y0 == 59  # bottom row first

    m = np.zeros((100, 200), dtype=bool)
    m[40:61, 10:110] = True  # a 100 x 21 strip: three windows of 38 cover 100 columns, slack shared
    wins = partition_complete(m, SIM, 0.0, 0.5)
    x0 = [w.x0 for w in wins]
    assert x0[0] == 10 and x0[-1] + 38 == 110 and max(np.diff(x0)) <= 38
    assert mask_coverage(m, wins) == 1.0


def test_complete_windows_may_extend_past_the_image():
    m = np.zeros((50, 50), dtype=bool)
    m[0:5, 0:10] = True  # a sliver in the top-left corner, smaller than a window
    wins = partition_complete(m, SIM, 0.0, 0.9)
    assert len(wins) == 1
    w = wins[0]
    assert w.x0 < 0 and w.y0 < 0 and w.center_uv == (4.5, 2.0)
    assert w.occupancy == pytest.approx(50 / SIM.area) and w.rescued
    assert mask_coverage(m, wins) == 1.0


def test_complete_keeps_the_threshold_for_redundant_sparse_windows():
    # Columns 10..85 with a hole at 35..60: with 50 % overlap the run gets windows at x0 = 10, 29, 48. The outer
    # two hold 25 of 38 columns (occupancy 0.66), the middle one 12 (0.32), all of them inside the outer two:
    # the coverage rule has nothing to add, so the sparse middle window stays out.
    m = np.zeros((60, 120), dtype=bool)
    m[10:31, 10:86] = True
    m[10:31, 35:61] = False
    wins = partition_complete(m, SIM, 0.5, 0.6)
    assert [w.x0 for w in wins] == [10, 48]
    assert [w.col for w in wins] == [0, 2]
    assert not any(w.rescued for w in wins) and mask_coverage(m, wins) == 1.0
    # at a threshold above their occupancy the outer windows are rescued, the middle one still is not needed
    wins = partition_complete(m, SIM, 0.5, 0.9)
    assert [w.x0 for w in wins] == [10, 48] and all(w.rescued for w in wins)


# visit order and travel -------------------------------------------------------------------------------------------


def _grid_windows():
    # rows 0, 1, 3 (row 2 has no window), 3, 2 and 1 windows
    spec = [(0, [0, 40, 80]), (1, [20, 60]), (3, [40])]
    return [Window(x, 100 - 20 * r, x + 38, 121 - 20 * r, 1.0, r, x // 20) for r, xs in spec for x in xs]


def test_visit_orders():
    wins = _grid_windows()
    shuffled = [wins[i] for i in (4, 0, 5, 2, 1, 3)]
    assert visit_order(shuffled, "paper") == wins
    serp = visit_order(shuffled, "serpentine")
    assert [(w.row, w.x0) for w in serp] == [(0, 0), (0, 40), (0, 80), (1, 60), (1, 20), (3, 40)]
    assert visit_order([], "serpentine") == []
    with pytest.raises(InputError, match="expected one of paper, serpentine, got 'zigzag'"):
        visit_order(wins, "zigzag")


def test_paper_order_is_algorithm_1s_output_order(K_nav):
    wins = partition_reference(trunk_view(K_nav).mask, SIM, 0.0, 0.5)
    assert visit_order(wins, "paper") == wins


def test_serpentine_shortens_gimbal_travel(ideal_model):
    mask = car_view(ideal_model.K_nav).mask
    wins = partition_complete(mask, SIM, 0.0, 0.5)
    travel = {}
    for order in ("paper", "serpentine"):
        ordered = visit_order(wins, order)
        uv = window_centers_uv(ordered)
        # a flat surface 1 m away is enough to compare the orders
        sol = solve_pan_tilt(ideal_model, uv, np.ones(len(uv)))
        travel[order] = gimbal_travel_rad(np.stack([sol.pan_rad, sol.tilt_rad], axis=1))
    assert travel["serpentine"] < 0.7 * travel["paper"]


def test_gimbal_travel_is_the_great_circle_sum():
    assert gimbal_travel_rad(np.zeros((0, 2))) == 0.0
    assert gimbal_travel_rad([[0.3, 0.2]]) == 0.0
    path = [[0.0, 0.0], [math.pi / 2, 0.0], [math.pi / 2, math.pi / 4]]
    assert gimbal_travel_rad(path) == pytest.approx(math.pi / 2 + math.pi / 4)
    # at tilt 60 deg, a pan step of d turns the axis by 2 asin(cos 60 sin(d / 2)), less than d
    d = 0.4
    got = gimbal_travel_rad([[0.0, math.radians(60)], [d, math.radians(60)]])
    assert got == pytest.approx(2 * math.asin(0.5 * math.sin(d / 2)))
    with pytest.raises(InputError, match="NaN or inf"):
        gimbal_travel_rad([[0.0, 0.0], [np.nan, 0.0]])
    with pytest.raises(InputError, match=r"\(N, 2\)"):
        gimbal_travel_rad([[0.0, 0.0, 0.0]])


def test_mask_coverage():
    m = np.zeros((20, 30), dtype=bool)
    m[5:10, 5:25] = True  # 100 pixels
    assert mask_coverage(m, []) == 0.0
    assert mask_coverage(m, [Window(-10, -10, 40, 40, 1.0, 0, 0)]) == 1.0
    halves = [Window(0, 0, 15, 20, 1.0, 0, 0), Window(10, 0, 15, 20, 1.0, 0, 1)]  # overlapping windows
    assert mask_coverage(m, halves) == 0.5
    assert mask_coverage(np.zeros((4, 4)), []) == 1.0


# the benchmark and the core's dependencies ------------------------------------------------------------------------


def test_partition_bench_runs_and_reports_every_key():
    from microinspect.bench.partition import cli, run_partition_bench

    result = run_partition_bench(repeats=2, min_time_s=0.0)
    for name in ("trunk", "car"):
        m = result.masks[name]
        assert m.identical and m.windows > 0 and m.coverage_complete == 1.0 and m.coverage_paper < 1.0
    out = CliRunner().invoke(cli, ["--repeats", "2", "--min-time", "0"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.output.strip().splitlines()[-1])
    for name in ("trunk", "car"):
        assert {"reference_ms", "fast_ms", "fast_list_ms", "speedup", "windows", "identical", "coverage_paper",
                "coverage_complete"} <= set(doc[name])


def test_planning_imports_without_opencv():
    code = (
        "import sys; sys.modules['cv2'] = None\n"
        "import microinspect.planning.partition, microinspect.planning.depth, microinspect.planning.synthetic\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
