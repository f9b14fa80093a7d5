"""The sweep executor's state machine, with fake components (no simulator)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from microinspect.errors import InputError
from microinspect.geometry import gimbal_rotation
from microinspect.interfaces import GimbalState, InspectionFrame, NavFrame, SurfaceMask, TrackResult
from microinspect.interfaces.config import PipelineConfig
from microinspect.pipeline.sweep import Phase, build_executor


class FakeSegmentor:
    def __init__(self, mask):
        self.mask = mask
        self.calls = 0
        self.last_reason = None

    def segment(self, frame):
        self.calls += 1
        if self.mask is None:
            self.last_reason = "nothing in HSV range"
            return None
        ys, xs = np.nonzero(self.mask)
        return SurfaceMask(self.mask, (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1))


class FakeTracker:
    """Reports a drift of ``drift`` px per frame; lost when ``lose_at`` frames have passed."""

    def __init__(self, drift=(0.0, 0.0), lose_at=None):
        self.drift, self.lose_at = np.asarray(drift), lose_at
        self.inits = 0
        self.n = 0

    def init(self, rgb, bbox, mask=None):
        self.inits += 1
        self.n = 0
        self.bbox = bbox

    def update(self, rgb):
        self.n += 1
        if self.lose_at is not None and self.n == self.lose_at:
            return TrackResult(False, self.bbox, reason="box left the image")
        du, dv = self.drift * self.n
        return TrackResult(True, self.bbox, du, dv, 1.0)


class FakeLink:
    """A gimbal that reaches each command after ``lag`` frames; ``lost`` makes it report a lost link."""

    def __init__(self, lag=1):
        self.lag = lag
        self.commands = []
        self.rates = []
        self.lost_reason = None
        self.last_setpoint = None

    def command(self, pan, tilt, stamp, rate_rad_s=None):
        self.commands.append((stamp, pan, tilt))
        self.rates.append(rate_rad_s)

    def state_at(self, stamp):
        if len(self.commands) < self.lag:
            return None
        _, pan, tilt = self.commands[-self.lag]
        return GimbalState(stamp, gimbal_rotation(pan, tilt))

    def attitude_at(self, stamp):
        return None

    def close(self):
        pass


def _mask(shape=(480, 640), box=(250, 150, 390, 330)):
    m = np.zeros(shape, bool)
    x0, y0, x1, y1 = box
    m[y0:y1, x0:x1] = True
    return m


def _frames(n, dt=1 / 15, depth=3.0):
    rgb = np.zeros((480, 640, 3), np.uint8)
    d = np.full((480, 640), depth, np.float32)
    for i in range(n):
        yield NavFrame(rgb, d, i * dt, i)


def _capture():
    return InspectionFrame(np.zeros((720, 1280, 3), np.uint8), 0.0)


def _run(ex, n, **kw):
    outs = []
    for f in _frames(n, **kw):
        outs.append(ex.step(f))
        if ex.done:
            break
    return outs


def test_one_sweep_visits_every_window_once(ideal_model):
    seg = FakeSegmentor(_mask())
    cfg = PipelineConfig(max_sweeps=1, tracking={"drift_check": False})  # the segmentor at partitioning only
    ex = build_executor(ideal_model, cfg, seg, FakeTracker(), FakeLink(lag=1), _capture)
    _run(ex, 2000)
    assert ex.done and seg.calls == 1 and ex.partitions == 1
    assert len(ex.captures) == len(ex.tasks) > 4
    assert all(t.status == "captured" for t in ex.tasks)
    # Serpentine by default: the second row is visited right to left.
    rows = [c.window.row for c in ex.captures]
    second = [c.window.col for c in ex.captures if c.window.row == rows[-1]]
    assert second == sorted(second, reverse=len(set(rows)) % 2 == 0) or len(set(rows)) == 1


def test_windows_follow_the_tracker_offset(ideal_model):
    # (the fake surface does not move with the fake tracker: the drift check would re-anchor the windows)
    ex = build_executor(ideal_model, PipelineConfig(max_sweeps=1, tracking={"drift_check": False}),
                       FakeSegmentor(_mask()), FakeTracker(drift=(0.5, -0.25)), FakeLink(), _capture)
    outs = _run(ex, 2000)
    for o in outs:
        if o.capture is not None:
            w = o.capture.window
            n = round(o.stamp_s * 15)
            np.testing.assert_allclose(o.capture.center_uv, np.add(w.center_uv, (0.5 * n, -0.25 * n)), atol=1e-6)


def test_open_loop_fixes_angles_at_partition_time(ideal_model):
    cfg = PipelineConfig(feedback=False, max_sweeps=1)
    link = FakeLink()
    ex = build_executor(ideal_model, cfg, FakeSegmentor(_mask()), None, link, _capture)
    _run(ex, 2000)
    assert ex.done
    fixed = {t.index: (t.fixed_angles.pan_rad, t.fixed_angles.tilt_rad) for t in ex.tasks}
    for c in ex.captures:
        assert (c.setpoint.pan_rad, c.setpoint.tilt_rad) == fixed[c.task]


def test_dwell_runs_on_the_robot_clock_and_failed_windows_are_revisited(ideal_model):
    # The gimbal never reports: no window can be captured; each is visited max_attempts times for dwell_s each.
    class NoState(FakeLink):
        def state_at(self, stamp):
            return None

    cfg = PipelineConfig(max_sweeps=1, dwell_s=0.5, max_attempts=2, failed_refly=0)
    ex = build_executor(ideal_model, cfg, FakeSegmentor(_mask()), FakeTracker(), NoState(), _capture)
    outs = _run(ex, 100000, dt=0.1)
    n = len(ex.tasks)
    assert ex.done and not ex.captures
    assert ex.revisits == n and all(t.status == "failed" for t in ex.tasks)
    gave_up = [e.message for e in ex.events if e.kind in ("revisit", "window_failed")]
    assert len(gave_up) == 2 * n and all("(last: no gimbal report)" in m for m in gave_up)
    # Each visit lasts dwell_s on the frame clock (0.5 s = 5 frames at 10 Hz), whatever the wall clock does.
    assert outs[-1].stamp_s == pytest.approx(n * 2 * 0.5 + 0.1, abs=0.25)


def test_a_gap_sweep_that_leaves_a_window_failed_earns_another(ideal_model):
    # The gimbal does not report during the first two sweeps: every window of both fails. The default config
    # flies one more sweep over the gaps (failed_retry_sweeps), which captures them; with 0 the run ends there.
    class Blackout(FakeLink):
        def state_at(self, stamp):
            return None if self.ex.sweeps_done < 2 else super().state_at(stamp)

    def run(**cfg):
        link = Blackout()
        ex = build_executor(ideal_model, PipelineConfig(dwell_s=0.3, tracking={"drift_check": False}, **cfg),
                            FakeSegmentor(_mask()), FakeTracker(), link, _capture)
        link.ex = ex
        _run(ex, 100000, dt=0.1)
        return ex

    ex = run()
    kinds = [e.kind for e in ex.events]
    assert PipelineConfig().max_sweeps == 2 and PipelineConfig().failed_retry_sweeps == 1
    assert ex.done and kinds.count("partition") == 3 and kinds.count("retry_sweep") == 1
    assert ex.sweeps_done == 3 and ex.captures and all(t.status == "captured" for t in ex.tasks)
    assert {c.sweep for c in ex.captures} == {2}
    retry = next(e.message for e in ex.events if e.kind == "retry_sweep")
    assert "sweep 1 left window(s)" in retry and "1 of at most 1 beyond max_sweeps" in retry

    ex = run(failed_retry_sweeps=0)
    assert ex.done and ex.sweeps_done == 2 and not ex.captures and "retry_sweep" not in [e.kind for e in ex.events]
    # more retries allowed, but the third sweep left nothing failed: no fourth
    ex = run(failed_retry_sweeps=3)
    assert ex.done and ex.sweeps_done == 3 and all(t.status == "captured" for t in ex.tasks)
    # one sweep asked for (no gap sweeps): no retry either
    ex = run(max_sweeps=1)
    assert ex.done and ex.sweeps_done == 1 and not ex.captures


class DarkWindowLink(FakeLink):
    """A :class:`FakeLink` that gives no report while window ``index`` is on one of its first ``dark`` visits (in
    sweep ``sweep`` only, or any sweep when None); ``ex`` is the executor, set once it is built."""

    def __init__(self, dark, index=2, sweep=None):
        super().__init__()
        self.dark, self.index, self.sweep, self.ex = dark, index, sweep, None

    def state_at(self, stamp):
        q = self.ex.queue
        if q and q[0].index == self.index and q[0].attempts <= self.dark and self.sweep in (None, q[0].sweep):
            return None
        return super().state_at(stamp)


def test_a_failed_window_is_flown_again_once_even_where_the_map_holds_it_covered(ideal_model):
    # Window 2 gets no gimbal report for its first `dark` visits. Every capture marks the whole coverage map, as a
    # neighbour's footprint may hold a failed window's area: no gap sweep would ever fly it again.
    def run(dark, **cfg):
        link = DarkWindowLink(dark)
        ex = build_executor(ideal_model, PipelineConfig(dwell_s=0.3, tracking={"drift_check": False}, **cfg),
                            FakeSegmentor(_mask()), FakeTracker(), link, _capture)
        link.ex = ex
        ex._mark_covered = lambda footprint: ex._covered0.fill(True)
        _run(ex, 100000, dt=0.1)
        kinds = [e.kind for e in ex.events]
        return ex, kinds, {t.index: t for t in ex.tasks}

    assert PipelineConfig().failed_refly == 1 and PipelineConfig().max_attempts == 2
    # Without the re-flight: the window fails, the map says nothing is left, and the run ends without it.
    ex, kinds, tasks = run(dark=2, failed_refly=0)
    assert ex.done and tasks[2].status == "failed" and kinds.count("window_failed") == 1
    assert "refly" not in kinds and "window_missed" not in kinds and ex.sweeps_done == 1
    assert 2 not in {c.task for c in ex.captures}
    # With it (the default): flown again in the same sweep and captured on its third visit.
    ex, kinds, tasks = run(dark=2)
    assert ex.done and ex.sweeps_done == 1 and all(t.status == "captured" for t in ex.tasks)
    assert kinds.count("window_missed") == 1 and kinds.count("refly") == 1 and "window_failed" not in kinds
    cap = next(c for c in ex.captures if c.task == 2)
    assert cap.sweep == 0 and cap.attempt == 3 and ex.captures[-1] is cap
    refly = next(e.message for e in ex.events if e.kind == "refly")
    assert "window(s) [2] failed and no later sweep would fly them" in refly  # the gap check would find no gap
    assert "re-flight 1 of at most 1" in refly
    # Never reported: flown again once (2 + 2 visits), then given up for good; the run still ends.
    ex, kinds, tasks = run(dark=100)
    assert ex.done and tasks[2].status == "failed" and tasks[2].attempts == 4 and tasks[2].reflown == 1
    assert kinds.count("refly") == 1 and kinds.count("window_missed") == 1 and kinds.count("window_failed") == 1
    # At most failed_refly times: 3 re-flights, 8 visits, then given up.
    ex, kinds, tasks = run(dark=100, failed_refly=3)
    assert ex.done and tasks[2].attempts == 8 and kinds.count("refly") == 3 and kinds.count("window_failed") == 1
    # Open loop has no track to fly it again by: given up at once.
    link = DarkWindowLink(100)
    ex = build_executor(ideal_model, PipelineConfig(feedback=False, max_sweeps=1, dwell_s=0.3), FakeSegmentor(_mask()),
                        None, link, _capture)
    link.ex = ex
    _run(ex, 100000, dt=0.1)
    kinds = [e.kind for e in ex.events]
    assert ex.done and "refly" not in kinds and kinds.count("window_failed") == 1


def test_a_failed_window_left_as_a_gap_is_flown_by_the_gap_sweep_or_again_where_none_follows(ideal_model):
    # Window 2 gets no report for its first two visits; captures mark their true footprints, so its area is
    # (mostly) a gap in the map: the gap sweep flies it, partitioned afresh; with no gap sweep it is flown again.
    def run(**cfg):
        link = DarkWindowLink(2, sweep=0)
        ex = build_executor(ideal_model, PipelineConfig(dwell_s=0.3, tracking={"drift_check": False}, **cfg),
                            FakeSegmentor(_mask()), FakeTracker(), link, _capture)
        link.ex = ex
        left = []
        gap_px = ex._gap_px
        ex._gap_px = lambda gaps, window: left.append(gap_px(gaps, window)) or left[-1]
        _run(ex, 100000, dt=0.1)
        return ex, [e.kind for e in ex.events], left

    ex, kinds, left = run()
    assert left[0] >= PipelineConfig().gap_min_pixels  # the next sweep's gap check would find it uncovered
    assert ex.done and "refly" not in kinds and kinds.count("window_failed") == 1 and kinds.count("partition") == 2
    assert {c.sweep for c in ex.captures} == {0, 1} and 2 not in {c.task for c in ex.captures}
    ex, kinds, left = run(max_sweeps=1)
    assert ex.done and kinds.count("refly") == 1 and "window_failed" not in kinds and kinds.count("partition") == 1
    assert "no later sweep would fly them" in next(e.message for e in ex.events if e.kind == "refly")
    assert next(c for c in ex.captures if c.task == 2).attempt == 3


def test_a_failed_window_held_covered_is_flown_again_though_a_gap_sweep_follows_elsewhere(ideal_model):
    # Window 2 gets no report for its first two visits; every capture marks the whole map but for a 10 x 10 px
    # corner of the surface far from window 2: the gap sweep will fly that corner, not window 2's area, so the
    # window itself is flown again in its own sweep first.
    link = DarkWindowLink(2, sweep=0)
    ex = build_executor(ideal_model, PipelineConfig(dwell_s=0.3, tracking={"drift_check": False}),
                        FakeSegmentor(_mask()), FakeTracker(), link, _capture)
    link.ex = ex

    corner = []

    def mark(footprint):
        if not corner:  # chosen in the first sweep's partition, where window 2 is
            cx, cy = ex.tasks[2].window.center_uv
            corner.append(max([(250, 150), (380, 150), (250, 320), (380, 320)],
                              key=lambda c: (c[0] - cx) ** 2 + (c[1] - cy) ** 2))
        ex._covered0.fill(True)
        x, y = corner[0]
        ex._covered0[y:y + 10, x:x + 10] = False

    ex._mark_covered = mark
    _run(ex, 100000, dt=0.1)
    kinds = [e.kind for e in ex.events]
    assert ex.done and kinds.count("refly") == 1 and kinds.count("window_missed") == 1 and "window_failed" not in kinds
    assert "the coverage map holds their area covered" in next(e.message for e in ex.events if e.kind == "refly")
    cap = next(c for c in ex.captures if c.task == 2 and c.sweep == 0)
    assert cap.attempt == 3
    assert kinds.count("partition") == 2 and {c.sweep for c in ex.captures} == {0, 1}  # the corner's gap sweep


def test_repartition_only_after_a_sweep_or_a_lost_track(ideal_model):
    seg = FakeSegmentor(_mask())
    tracker = FakeTracker(lose_at=10)
    ex = build_executor(ideal_model, PipelineConfig(max_sweeps=1, tracking={"drift_check": False}), seg, tracker,
                       FakeLink(), _capture)
    outs = _run(ex, 15)
    kinds = [e.kind for o in outs for e in o.events]
    assert kinds.count("partition") == 2 and "track_lost" in kinds
    assert seg.calls == 2 and tracker.inits == 2
    # Between partitions the segmentor is not called; the frame after the loss re-partitions.
    first, second = [i for i, o in enumerate(outs) if any(e.kind == "partition" for e in o.events)]
    lost = [i for i, o in enumerate(outs) if any(e.kind == "track_lost" for e in o.events)]
    assert first == 0 and lost == [10] and second == 11


def test_gap_sweep_covers_only_what_is_left(ideal_model):
    seg = FakeSegmentor(_mask())
    ex = build_executor(ideal_model, PipelineConfig(max_sweeps=3), seg, FakeTracker(), FakeLink(), _capture)
    _run(ex, 5000)
    # A perfect first sweep leaves (almost) nothing: the executor ends without a second pass.
    kinds = [e.kind for e in ex.events]
    assert ex.done and kinds.count("partition") == 1 and "complete" in kinds


def test_no_surface_is_an_event_not_a_crash(ideal_model):
    ex = build_executor(ideal_model, PipelineConfig(), FakeSegmentor(None), FakeTracker(), FakeLink(), _capture)
    outs = _run(ex, 5)
    assert all(o.phase is Phase.ACQUIRE for o in outs)
    assert outs[0].events[0].kind == "no_surface" and "HSV" in outs[0].events[0].message


def test_no_depth_holds_and_the_window_times_out(ideal_model):
    ex = build_executor(ideal_model, PipelineConfig(max_sweeps=1, max_attempts=1, dwell_s=0.2),
                       FakeSegmentor(_mask()), FakeTracker(), FakeLink(), _capture)
    outs = _run(ex, 3000, depth=np.nan)
    kinds = {e.kind for o in outs for e in o.events}
    assert "no_depth" in kinds and "window_failed" in kinds and ex.done and not ex.captures
    failed = [e.message for e in ex.events if e.kind == "window_failed"]
    assert failed and all("last: no depth at the window" in m for m in failed)


def test_a_window_beyond_the_gimbal_limits_says_so(ideal_model):
    # The gimbal stops at its limit short of the command; the link reports the setpoint as clipped.
    from microinspect.interfaces.values import Setpoint

    class AtLimit(FakeLink):
        def __init__(self):
            super().__init__()
            self.last_setpoint = Setpoint(0.0, 0.0, 0.0, math.radians(45.0), 0.0, True, None, clipped=True)

        def state_at(self, stamp):
            _, pan, tilt = self.commands[-1]
            return GimbalState(stamp, gimbal_rotation(pan, tilt - math.radians(1.0)))

    ex = build_executor(ideal_model, PipelineConfig(max_sweeps=1, max_attempts=1, dwell_s=0.2),
                       FakeSegmentor(_mask()), FakeTracker(), AtLimit(), _capture)
    _run(ex, 3000)
    failed = [e.message for e in ex.events if e.kind == "window_failed"]
    assert ex.done and not ex.captures and len(failed) == len(ex.tasks)
    assert all("beyond the gimbal's angle limits (setpoint clipped to pitch 45.0 deg" in m for m in failed)


def test_lost_link_pauses_and_resumes(ideal_model):
    link = FakeLink()
    ex = build_executor(ideal_model, PipelineConfig(max_sweeps=1), FakeSegmentor(_mask()), FakeTracker(), link, _capture)
    frames = list(_frames(400))
    for f in frames[:5]:
        ex.step(f)
    link.lost_reason = "no heartbeat for 3.0 s"
    paused = [ex.step(f) for f in frames[5:20]]
    assert paused[0].events[0].kind == "paused" and all(not o.events for o in paused[1:])
    n_cmd = len(link.commands)
    link.lost_reason = None
    out = ex.step(frames[20])
    assert out.events[0].kind == "resumed" and len(link.commands) > n_cmd


def test_feedback_without_tracker_is_refused(ideal_model):
    with pytest.raises(InputError, match="no tracker"):
        build_executor(ideal_model, PipelineConfig(), FakeSegmentor(_mask()), None, FakeLink(), _capture)


def test_offset_model_uses_the_exact_solver(real_model):
    ex = build_executor(real_model, PipelineConfig(max_sweeps=1), FakeSegmentor(_mask()), FakeTracker(),
                       FakeLink(), _capture)
    _run(ex, 3000)
    for c in ex.captures[:5]:
        uv_I = real_model.nav_to_ins(c.center_uv, c.depth_m, gimbal_rotation(c.setpoint.pan_rad, c.setpoint.tilt_rad))
        np.testing.assert_allclose(uv_I, real_model.K_ins.principal_point, atol=0.01)


def test_open_loop_runs_one_sweep(ideal_model):
    ex = build_executor(ideal_model, PipelineConfig(feedback=False, max_sweeps=3), FakeSegmentor(_mask()), None,
                       FakeLink(), _capture)
    _run(ex, 5000)
    assert ex.done and ex.sweeps_done == 1 and ex.partitions == 1


def test_a_drifting_track_is_held_on_the_surface_outline(ideal_model):
    """The tracker slides off a surface that stands still (as flow features do on a plain sticky trap); the
    surface's outline, compact and wholly in view, keeps the windows on it and the drift is reported."""
    drift = (0.3, -0.2)  # px per frame: 9 px after 30 frames
    cfg = PipelineConfig(max_sweeps=1)
    ex = build_executor(ideal_model, cfg, FakeSegmentor(_mask()), FakeTracker(drift=drift), FakeLink(), _capture)
    outs = _run(ex, 2000)
    assert ex.done and ex.captures
    for c in ex.captures:  # the surface did not move: every window is captured where it was partitioned
        assert np.linalg.norm(np.subtract(c.center_uv, c.window.center_uv)) < cfg.tracking.drift_tol_px
    assert any(e.kind == "track_drift" for o in outs for e in o.events)
    assert ex.reanchors >= 1 and ex.drift_px < cfg.tracking.drift_tol_px
    # Without the check the windows follow the drifting tracker off the surface.
    off = build_executor(ideal_model, PipelineConfig(max_sweeps=1, tracking={"drift_check": False}),
                        FakeSegmentor(_mask()), FakeTracker(drift=drift), FakeLink(), _capture)
    _run(off, 2000)
    worst = max(np.linalg.norm(np.subtract(c.center_uv, c.window.center_uv)) for c in off.captures)
    assert worst > 3 * cfg.tracking.drift_tol_px


def test_an_outline_cut_by_the_image_border_is_no_anchor(ideal_model):
    """A surface that leaves the image (a trunk, a car seen close) is no anchor: the track is left alone."""
    mask = _mask(box=(250, 0, 390, 480))  # top to bottom of the image, like a trunk
    ex = build_executor(ideal_model, PipelineConfig(max_sweeps=1), FakeSegmentor(mask),
                       FakeTracker(drift=(0.3, 0.0)), FakeLink(), _capture)
    outs = _run(ex, 60)
    assert ex._anchor0 is None
    assert not any(e.kind == "track_drift" for o in outs for e in o.events)


def test_commands_carry_the_setpoint_rate(ideal_model):
    """Every command carries the tracked window's (pan, tilt) rate: unknown (NaN) on a window's first frame,
    then the finite difference of its setpoints, with the sign of the tracked motion."""
    link = FakeLink(lag=5)  # a slow gimbal: each window is held for several frames
    cfg = PipelineConfig(max_sweeps=1, tracking={"drift_check": False}, feedforward=True)
    ex = build_executor(ideal_model, cfg, FakeSegmentor(_mask()), FakeTracker(drift=(0.5, 0.0)), link, _capture)
    _run(ex, 40)
    rates = [r for r in link.rates]
    assert len(rates) == len(link.commands) and all(r is not None for r in rates)
    assert math.isnan(rates[0][0])
    finite = [r for r in rates if np.all(np.isfinite(r))]
    assert finite and all(r[0] > 0 for r in finite)  # the window moves right in the image: pan increases
    # 0.5 px/frame at 15 Hz through the ideal nav camera: about 7.5 / fx rad/s of pan
    assert np.median([r[0] for r in finite]) == pytest.approx(7.5 / ideal_model.K_nav.fx, rel=0.3)


def test_a_lost_track_is_re_anchored_on_the_outline_not_re_partitioned(ideal_model):
    """With the surface's outline in view, a lost track (a spurious content check on a plain board) is taken up
    again from the outline: no re-partition, the sweep's windows are all captured."""
    seg = FakeSegmentor(_mask())
    tracker = FakeTracker(lose_at=10)
    ex = build_executor(ideal_model, PipelineConfig(max_sweeps=1), seg, tracker, FakeLink(lag=3), _capture)
    outs = _run(ex, 2000)
    kinds = [e.kind for o in outs for e in o.events]
    assert "track_reanchored" in kinds and "track_lost" not in kinds
    assert kinds.count("partition") == 1 and tracker.inits >= 2
    assert ex.done and all(t.status == "captured" for t in ex.tasks)


def _los_states(pan_rates_deg_s, gimbal_turns: bool, dt=1 / 15):
    """Gimbal states on a setpoint whose pan moves at the given rates (deg/s, one per frame interval), the
    vehicle level (V = G): (state, angles, stamp) per frame, the gimbal exactly on the setpoint and turning with
    its line of sight (``gimbal_turns``) or holding still."""
    from scipy.spatial.transform import Rotation

    from microinspect.geometry.pointing import GimbalAngles

    pan, tilt = 0.1, -0.05
    pans = [pan + math.radians(sum(pan_rates_deg_s[:i])) * dt for i in range(len(pan_rates_deg_s) + 1)]
    Rs = [gimbal_rotation(p, tilt) for p in pans]
    out = []
    for i, R in enumerate(Rs):
        j = max(i, 1)  # the axis's turn over the interval that ends here (the first: the one after it)
        omega = np.cross(Rs[j - 1][:, 0], Rs[j][:, 0]) / dt if gimbal_turns else np.zeros(3)
        q_V = tuple(Rotation.from_matrix(R).as_quat(scalar_first=True).tolist())
        out.append((GimbalState(i * dt, R, omega, quat_wxyz_V=q_V), GimbalAngles(pans[i], tilt), i * dt))
    return out


def _settle_executor(ideal_model, **cfg):
    ex = build_executor(ideal_model, PipelineConfig(max_sweeps=1, tracking={"drift_check": False}, **cfg),
                        FakeSegmentor(_mask()), FakeTracker(), FakeLink(), _capture)
    _run(ex, 1)  # partition: a window to settle on
    ex._forget_motion()
    return ex


def test_settling_is_judged_relative_to_the_line_of_sight_at_a_cars_range(ideal_model):
    """At 3 m (beyond the former 2.2 m limit) a window moving at 3 deg/s: a gimbal turning with it is settled
    (its target's image stands still), one holding still is not; while the motion is unknown (a window's first
    report) the absolute rate is judged."""
    ex = _settle_executor(ideal_model)
    (s0, a0, t0), (s1, a1, t1) = _los_states([3.0], gimbal_turns=True)
    assert not ex._settled(s0, a0, t0, 3.0) and "rate 2.99" in ex._why_not  # unknown motion: absolute
    assert ex._settled(s1, a1, t1, 3.0)
    ex = _settle_executor(ideal_model)
    (s0, a0, t0), (s1, a1, t1) = _los_states([3.0], gimbal_turns=False)
    assert ex._settled(s0, a0, t0, 3.0)  # still, motion unknown: the absolute test passes
    assert not ex._settled(s1, a1, t1, 3.0) and "relative to the line of sight 2.99" in ex._why_not
    ex = _settle_executor(ideal_model, settle={"relative_within_m": 2.2})  # the former behaviour, nearer only
    (s0, a0, t0), (s1, a1, t1) = _los_states([3.0], gimbal_turns=True)
    ex._settled(s0, a0, t0, 3.0)
    assert not ex._settled(s1, a1, t1, 3.0)


def test_with_feedforward_the_line_of_sight_rate_must_hold_steady(ideal_model):
    """A gimbal fed the rate follows the estimate, so the estimate must hold from one frame to the next: a rate
    that jumped (3 to 6 deg/s) is no settle, a steady one is. (With the feed-forward each frame's setpoint goes
    through the line-of-sight filter first, as the visit does.)"""
    for rates, settled in (([3.0, 3.0], True), ([3.0, 6.0], False)):
        ex = _settle_executor(ideal_model, feedforward=True)
        states = _los_states(rates, gimbal_turns=True)
        results = []
        for s, a, t in states:
            ex._los_observe(s, a, ex.queue[0], 3.0)
            results.append(ex._settled(s, a, t, 3.0))
        assert results[-1] is settled, (rates, ex._why_not)
        if not settled:
            assert "change of the line of sight's rate" in ex._why_not
