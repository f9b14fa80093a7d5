"""The report's image cache: a planned order decodes each capture about once, and changes nothing built."""

from __future__ import annotations

import cv2
import numpy as np

from microinspect.report import load_run_folder
from microinspect.report.mosaic import ImageCache, layout_mosaic, render_pyramid
from microinspect.report.synthetic import write_synthetic_run


def _images(tmp_path, n):
    paths = []
    for k in range(n):
        p = tmp_path / f"{k}.png"
        cv2.imwrite(str(p), np.full((4, 4, 3), 10 * k, np.uint8))
        paths.append(p)
    return paths


def test_a_planned_order_keeps_what_comes_next(tmp_path):
    a, b, c = _images(tmp_path, 3)
    seq = [a, b, c, a, b, c, a]
    lru = ImageCache(capacity=2)
    got_lru = [int(lru.get(p)[0, 0, 0]) for p in seq]
    planned = ImageCache(capacity=2)
    planned.plan(seq)
    got = [int(planned.get(p)[0, 0, 0]) for p in seq]
    assert got == got_lru == [0, 10, 20, 0, 10, 20, 0]
    assert lru.decodes == 7  # least recently used: a cyclic order misses every time
    assert planned.decodes == 5  # drop the one needed farthest ahead


def test_requests_off_the_plan_are_still_served(tmp_path):
    a, b, c = _images(tmp_path, 3)
    cache = ImageCache(capacity=2)
    cache.plan([a, b, a])
    assert int(cache.get(c)[0, 0, 0]) == 20  # not planned
    assert int(cache.get(a)[0, 0, 0]) == 0
    assert int(cache.get(a)[0, 0, 0]) == 0  # a planned request skipped (b) and one repeated
    assert int(cache.get(b)[0, 0, 0]) == 10
    assert cache.decodes == 3


def test_the_mosaic_decodes_each_capture_once_and_renders_as_one_whole_canvas_would(tmp_path, monkeypatch):
    from microinspect.report import mosaic as M

    monkeypatch.setattr(M, "REPORT_THREADS", 1)  # one cache sees every request (each worker thread has its own)
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(5), rows=4, cols=2, refused=(), plan=True)
    cache = ImageCache(capacity=4)
    layout = layout_mosaic(load_run_folder(run.path), images=cache)
    assert len(layout.placed) == 8 and cache.decodes == 8  # the anchors and the pairs: each image read once
    assert all(p.tied > 0 for p in layout.placed)  # no seam lines drawn: the tiles are the blend alone
    before = cache.decodes
    pyr = render_pyramid(layout, tmp_path / "tiles", images=cache, tile_px=128, ext="png")
    assert cache.decodes - before <= 8
    # The reference: every capture warped over the whole mosaic at once, blended with the same weights.
    w, h = layout.ins_size
    m = np.zeros((h, w), np.uint8)
    m[1:-1, 1:-1] = 1
    feather = np.minimum(cv2.distanceTransform(m, cv2.DIST_L2, 3), 64.0).astype(np.float32) / 64.0 + 1e-3
    size = (layout.width, layout.height)
    acc = np.zeros((layout.height, layout.width, 3), np.float32)
    wsum = np.zeros((layout.height, layout.width), np.float32)
    for p in layout.placed:
        img = cv2.cvtColor(cv2.imread(str(p.capture.image_path)), cv2.COLOR_BGR2RGB)
        wi = cv2.warpPerspective(feather, p.M_H_I, size, flags=cv2.INTER_LINEAR)
        acc += cv2.warpPerspective(img, p.M_H_I, size, flags=cv2.INTER_LINEAR).astype(np.float32) * wi[..., None]
        wsum += wi
    ref = np.where((wsum > 1e-6)[..., None], np.clip(acc / np.maximum(wsum, 1e-6)[..., None] + 0.5, 0, 255),
                   np.array([38, 38, 38], np.float32)).astype(np.uint8)
    _, _, cols, rows, tiles = pyr.levels[0]
    assert len(tiles) == cols * rows
    diff = []
    for tx, ty in tiles:
        t = cv2.cvtColor(cv2.imread(str(tmp_path / "tiles" / "0" / f"{tx}_{ty}.png")), cv2.COLOR_BGR2RGB)
        r = ref[ty * 128:(ty + 1) * 128, tx * 128:(tx + 1) * 128]
        diff.append(np.abs(t[:r.shape[0], :r.shape[1]].astype(int) - r).ravel())
    diff = np.concatenate(diff)
    assert diff.max() <= 1 and np.mean(diff > 0) < 1e-3  # a warp's sub-pixel rounding at most


def test_the_tiles_are_the_same_bytes_whatever_the_worker_threads(tmp_path, monkeypatch):
    """The mosaic's links measured and its full-resolution tiles blended by one thread or by three (each its own
    cache and part of the work): the same placements, the same files, byte for byte, and the same pyramid.json
    (the tiles listed in the same order)."""
    from microinspect.report import mosaic as M

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(7), rows=3, cols=3, refused=(1,), plan=True)
    got, placed = {}, {}
    monkeypatch.setattr(M.os, "sched_getaffinity", lambda pid: set(range(4)), raising=False)
    for threads in (1, 3):
        monkeypatch.setattr(M, "REPORT_THREADS", threads)
        layout = layout_mosaic(load_run_folder(run.path))
        placed[threads] = [(p.M_H_I.tobytes(), p.tied, None if p.anchor_nav is None else p.anchor_nav.tobytes())
                           for p in layout.placed]
        out = tmp_path / f"tiles{threads}"
        render_pyramid(layout, out, tile_px=96, ext="png")
        got[threads] = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    assert placed[1] == placed[3] and sum(t for _, t, _ in placed[1]) > 0
    assert len(got[1]) > 10 and got[1] == got[3]
