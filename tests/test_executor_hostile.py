"""Hostile frames through the one run loop: a frame with no surface, no valid depth or a lost track is a normal
event with a reason in the log, never a crash.

A :class:`~microinspect.pipeline.sweep.SweepExecutor` built as every driver builds it
(:func:`~microinspect.pipeline.sweep.build_executor` with the default components: the colour segmentor, the flow
tracker, the blob detector; the in-process gimbal link on a :class:`~microinspect.gimbal.links.FakeGimbal`) is run by
:func:`microinspect.pipeline.run.run` over scripted navigation frames of a textured green panel, into which
hypothesis mixes hostile ones: depth all NaN, zero, inf, negative or valid at a few pixels only; the surface's
colour nowhere, everywhere or at one pixel; an image all black, saturated or noise; a stamp that repeats or goes
back or is NaN; an inspection capture that never comes or comes at the wrong size; masks as a segmentor backend
may give them (empty, the whole image, one pixel); the gimbal link silent; and the surface vanishing for several
frames and coming back; closed and open loop, registration on and off, one to three sweeps. Every frame must give
a step output, every abnormal one an event that says why, the events must be JSON as the run record writes them,
every capture must be of its own window, and the sweep must go on (or end with a reason) once the frames are normal
again.
"""

from __future__ import annotations

import json
import math
import re

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from microinspect.gimbal.links import FakeGimbal, InprocGimbalLink
from microinspect.interfaces import InspectionFrame, NavFrame, SurfaceMask, registry
from microinspect.interfaces.config import PipelineConfig
from microinspect.pipeline.run import Ended, RunObserver, run
from microinspect.pipeline.sweep import Phase, build_executor

W, H = 640, 480  # the conftest navigation camera
INS = (720, 1280)  # the conftest inspection camera (rows, columns)
DT = 1 / 15
PANEL = (250, 150, 390, 330)  # x0, y0, x1, y1 of the green panel
HSV_RANGE = ((50, 100, 50), (70, 255, 255))

_rng = np.random.default_rng(2026)
_TEXTURE = _rng.integers(90, 256, (H, W), dtype=np.uint8)
_BACKGROUND = _rng.integers(60, 200, (H, W), dtype=np.uint8)
_INSPECTION = _rng.integers(0, 256, (*INS, 3), dtype=np.uint8)


def _hsv_image(green: np.ndarray) -> np.ndarray:
    """RGB: grey-ish noise, textured green where ``green`` is set."""
    hsv = np.zeros((H, W, 3), np.uint8)
    hsv[..., 1], hsv[..., 2] = 20, _BACKGROUND
    hsv[green, 0], hsv[green, 1], hsv[green, 2] = 60, 200, _TEXTURE[green]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def _panel_mask() -> np.ndarray:
    m = np.zeros((H, W), bool)
    x0, y0, x1, y1 = PANEL
    m[y0:y1, x0:x1] = True
    return m


_MASK = _panel_mask()
_RGB = _hsv_image(_MASK)
_DEPTH = np.where(_MASK, 3.0, 6.0).astype(np.float32)
_ONE = np.zeros((H, W), bool)
_ONE[240, 320] = True
_SPARSE = np.full((H, W), np.nan, np.float32)
_SPARSE.flat[_rng.choice(H * W, 12, replace=False)] = 3.0

#: What each kind of frame is: its RGB and depth (None: the normal one), and the reasons it may be given.
DEPTHS = {"depth_nan": np.full((H, W), np.nan, np.float32), "depth_zero": np.zeros((H, W), np.float32),
          "depth_inf": np.full((H, W), np.inf, np.float32), "depth_negative": np.full((H, W), -3.0, np.float32),
          "depth_sparse": _SPARSE}
IMAGES = {"mask_empty": _hsv_image(np.zeros((H, W), bool)), "mask_full": _hsv_image(np.ones((H, W), bool)),
          "mask_pixel": _hsv_image(_ONE), "rgb_black": np.zeros((H, W, 3), np.uint8),
          "rgb_saturated": np.full((H, W, 3), 255, np.uint8),
          "rgb_noise": _rng.integers(0, 256, (H, W, 3), dtype=np.uint8)}
STAMPS = ("stamp_repeat", "stamp_back", "stamp_nan")
#: Masks as a segmentor backend may give them (a YOLO one with min_area_px 0, a plug-in): the frame is normal.
_EMPTY = np.zeros((H, W), bool)
SEG_MASKS = {"seg_empty": _EMPTY, "seg_full": np.ones((H, W), bool), "seg_pixel": _ONE}
CAPTURES = ("capture_none", "capture_wrong_size")
#: A frame of another size than the calibration's (a camera left at another resolution, a depth not registered).
NAV_SIZES = {"nav_half": (_RGB[::2, ::2], _DEPTH[::2, ::2]), "nav_depth_half": (_RGB, _DEPTH[::2, ::2])}
LINK = ("link_silent",)  # the gimbal and the vehicle say nothing (a link dropping out)
KINDS = ("normal", *DEPTHS, *IMAGES, *STAMPS, *CAPTURES, *SEG_MASKS, *NAV_SIZES, *LINK)

#: The surface is not where it was: the events that may say so, by the phase the frame met.
_NO_SURFACE = {Phase.ACQUIRE: {"no_surface", "no_windows"},
               Phase.VISIT: {"track_lost", "track_reanchored", "track_drift", "no_surface"}}
#: The window's depth is not valid.
_NO_DEPTH = {Phase.ACQUIRE: {"no_surface", "no_windows"}, Phase.VISIT: {"no_depth"}}
#: A frame met in a visit may first lose (or re-anchor) the track: that is its reason then.
_TRACK = {"track_lost", "track_reanchored", "track_drift"}
#: Events that end or turn a sweep (a frame may finish a sweep before it meets what is wrong with it).
_TURNS = {"sweep_done", "complete", "refly", "retry_sweep", "revisit", "window_missed", "window_failed", "capture"}
_END_REASONS = {"complete", "sweep_done", "no_windows"}


def _wanted(kind: str, phase: Phase, open_loop: bool = False) -> set[str] | None:
    """The event kinds of which a frame of ``kind`` met in ``phase`` must give one; None: none needed."""
    if phase is Phase.DONE:
        return None
    if kind in STAMPS:
        return {"nav_stamp"}
    if kind in NAV_SIZES:
        return {"nav_size"}
    if open_loop and phase is Phase.VISIT:
        return None  # open loop looks at no frame between partitions: its angles were fixed then
    if kind in ("mask_empty", "mask_pixel", "rgb_black", "rgb_saturated", "rgb_noise"):
        return _NO_SURFACE[phase]
    if kind in ("depth_nan", "depth_zero", "depth_inf", "depth_negative"):
        return _NO_DEPTH[phase]
    if kind == "seg_empty" and phase is Phase.ACQUIRE:
        return {"no_surface", "no_windows"}
    if kind == "seg_pixel" and phase is Phase.ACQUIRE and not open_loop:
        return {"no_surface", "no_windows"}  # (open loop flies the window the partition puts on it)
    return None


class Script:
    """A FrameSource of scripted frames; the fake gimbal moves on to each frame's stamp (lockstep)."""

    def __init__(self, kinds, fake: FakeGimbal):
        self.kinds, self.fake = list(kinds), fake
        self.i, self.t = 0, 0.0
        self.frames: list[tuple[str, NavFrame]] = []
        self.current = "normal"
        self.captured: list[int] = []  # the frames (seq) the executor asked for a capture on

    lost_reason = None

    @property
    def finished(self):
        return self.i >= len(self.kinds)

    def next_nav(self):
        if self.finished:
            return None
        kind = self.kinds[self.i]
        if kind == "stamp_nan":
            stamp = math.nan
        elif kind == "stamp_back" and self.frames:
            stamp = self.t - 2.5 * DT
        elif kind == "stamp_repeat" and self.frames:
            stamp = self.t
        else:
            kind = "normal" if kind in STAMPS else kind  # a first frame has no stamp to repeat or go back from
            self.t = self.t + DT if self.frames else 0.0
            stamp = self.t
        if math.isfinite(stamp):
            self.fake.online = True
            self.fake.step_to(stamp)
        self.fake.online = kind not in LINK
        rgb, depth = NAV_SIZES.get(kind, (IMAGES.get(kind, _RGB), DEPTHS.get(kind, _DEPTH)))
        frame = NavFrame(rgb, depth, stamp, self.i)
        self.frames.append((kind, frame))
        self.current = kind
        self.i += 1
        return frame

    def capture_inspection(self):
        self.captured.append(self.i - 1)
        if self.current == "capture_none":
            self.last_reason = "no frame exposed after the request within 1 s"  # what a frame source says
            return None
        if self.current == "capture_wrong_size":
            return InspectionFrame(_INSPECTION[: INS[0] // 2, : INS[1] // 3], self.fake.now_s())
        return InspectionFrame(_INSPECTION, self.fake.now_s())

    def close(self):
        pass


class HostileMasks:
    """The colour segmentor, but on a ``seg_*`` frame of the script the mask of :data:`SEG_MASKS` as it is."""

    def __init__(self, segmentor, script: Script):
        self.segmentor, self.script = segmentor, script

    @property
    def last_reason(self):
        return self.segmentor.last_reason

    def segment(self, frame):
        mask = SEG_MASKS.get(self.script.current)
        if mask is None:
            return self.segmentor.segment(frame)
        ys, xs = np.nonzero(mask)
        box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1) if len(xs) else (0, 0, 0, 0)
        return SurfaceMask(mask, box)


class Watch(RunObserver):
    """Every step as the run record sees it: the phase the frame met, its output, its events as JSON lines."""

    def __init__(self, ex):
        self.ex = ex
        self.steps = []
        self.lines = []

    def before_step(self, frame):
        self.phase = self.ex.phase

    def on_step(self, frame, out):
        self.steps.append((frame, self.phase, out))
        for e in out.events:  # as pipeline.record.RunRecord writes events.jsonl, but strict about NaN
            self.lines.append(json.dumps({"t": round(e.stamp_s, 4), "kind": e.kind, "message": e.message},
                                         allow_nan=False))


def _executor(ideal_model, **cfg):
    config = PipelineConfig(**{"dwell_s": 0.4, "max_attempts": 1, **cfg})
    seg = registry.create("segmentor", "color", hsv_range=HSV_RANGE)
    tracker = registry.create("tracker", "flow")
    detector = registry.create("detector", "blob")
    fake = FakeGimbal(tau_s=0.03)
    link = InprocGimbalLink(fake, latency_log_interval_s=0)
    tracker = tracker if config.feedback else None
    return fake, lambda script: build_executor(ideal_model, config, HostileMasks(seg, script), tracker, link,
                                               script.capture_inspection, detector)


def drive(ideal_model, kinds, tail=0, **cfg):
    """Run the script ``kinds`` (then ``tail`` normal frames) through the run loop; (script, watch, outcome)."""
    fake, make = _executor(ideal_model, **cfg)
    script = Script(list(kinds) + ["normal"] * tail, fake)
    ex = make(script)
    watch = Watch(ex)
    outcome = run(script, ex, [watch])
    return ex, script, watch, outcome


def check_hostile(ex, script, watch, outcome, tail):
    """The properties (module docstring)."""
    # Every frame given was stepped and gave its own output.
    assert outcome.ended in (Ended.DONE, Ended.SOURCE_ENDED)
    assert len(watch.steps) == outcome.frames == len(script.frames)
    partitioned_on = None  # the kind of frame the current partition was made on
    for (kind, frame), (stepped, phase, out) in zip(script.frames, watch.steps, strict=True):
        assert stepped is frame and out is not None
        assert out.stamp_s == frame.stamp_s or math.isnan(out.stamp_s) and math.isnan(frame.stamp_s)
        for e in out.events:
            assert re.fullmatch(r"[a-z_]+", e.kind) and isinstance(e.message, str) and e.message.strip(), e
            assert math.isfinite(e.stamp_s)
        kinds = {e.kind for e in out.events}
        wanted = _wanted(kind, phase, open_loop=ex.tracker is None)
        if partitioned_on == "seg_full" and phase is Phase.VISIT and kind in IMAGES:
            wanted = None  # the whole image was called surface (its background tracks on): nothing vanished from it
        if "partition" in kinds:
            partitioned_on = kind
        if wanted is not None and phase is Phase.VISIT:
            wanted = wanted | _TRACK
        if wanted is not None and not kinds & wanted and not (phase is Phase.VISIT and kinds & _TURNS):
            pytest.fail(f"frame {frame.seq} ({kind}, met in {phase}) gave no reason: events {sorted(kinds)} "
                        f"(wanted one of {sorted(wanted)}); script {[k for k, _ in script.frames]}")
    # A capture that did not come (or came at the wrong size) is said on its frame.
    for (kind, frame), (_, _, out) in zip(script.frames, watch.steps, strict=True):
        kinds = [e.kind for e in out.events]
        if kind == "capture_none" and frame.seq in script.captured:
            assert "no_inspection_frame" in kinds and not out.captures, (frame.seq, kinds)
            said = [e.message for e in out.events if e.kind == "no_inspection_frame"]
            assert said[0] == "inspection camera delivered no frame: no frame exposed after the request within 1 s"
        if kind == "capture_wrong_size" and out.captures:
            assert "inspection_size" in kinds and all(c.registration is None for c in out.captures), (frame.seq, kinds)
    # A capture is of its own window: the gimbal pointed at it (a setpoint held from the window before is not).
    tol = math.radians(PipelineConfig().settle.angle_tol_deg) + math.radians(0.5)
    for c in ex.captures:
        assert c.est_error_rad < tol, (c.task, math.degrees(c.est_error_rad), [k for k, _ in script.frames])
    assert len(watch.lines) == len(ex.events)
    # After the hostile part, normal frames: the sweep goes on, or has ended with a reason.
    if ex.done:
        end = next(out for _, _, out in watch.steps if out.phase is Phase.DONE)
        assert {e.kind for e in end.events} & _END_REASONS, [e.kind for e in end.events]
    elif tail:
        tail_events = [e.kind for _, _, out in watch.steps[-tail:] for e in out.events]
        assert {"capture", "partition", "track_reanchored"} & set(tail_events), tail_events


_segment = st.tuples(st.sampled_from(KINDS), st.integers(1, 4))


@settings(max_examples=45, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(segments=st.lists(_segment, min_size=1, max_size=6), lead=st.integers(0, 3), register=st.booleans(),
       feedback=st.booleans(), hold_s=st.sampled_from([0.0, 0.1]), max_sweeps=st.integers(1, 3))
def test_hostile_frames_are_events_never_crashes(ideal_model, segments, lead, register, feedback, hold_s, max_sweeps):
    kinds = ["normal"] * lead + [k for k, n in segments for _ in range(n)]
    tail = 12
    ex, script, watch, outcome = drive(ideal_model, kinds, tail=tail, registration={"enabled": register},
                                       feedback=feedback, settle={"hold_s": hold_s}, max_sweeps=max_sweeps)
    check_hostile(ex, script, watch, outcome, tail)


def _kinds_of(watch, seq):
    return [e.kind for e in watch.steps[seq][2].events]


def test_a_repeated_earlier_or_nan_stamp_is_a_nav_stamp_event_and_the_frame_is_skipped(ideal_model):
    # Found by the property test: a repeated or earlier stamp was stepped without a word (its dwell and settle
    # clocks ran backwards, the gimbal was commanded at a stamp older than the last command), and a NaN stamp
    # raised InputError out of the gimbal link's command ('stamp_s: expected a finite number, got nan').
    kinds = ["normal"] * 6 + ["stamp_repeat", "stamp_back", "stamp_nan"] + ["normal"] * 12
    ex, script, watch, outcome = drive(ideal_model, kinds)
    assert outcome.ended is Ended.SOURCE_ENDED and outcome.frames == len(kinds)
    for seq, what in ((6, "repeats the previous frame's"), (7, "0.167 s before the previous frame's"),
                      (8, "stamp nan is not a time")):
        (event,) = watch.steps[seq][2].events
        assert event.kind == "nav_stamp" and what in event.message and "frame skipped" in event.message
        stamp = script.frames[seq][1].stamp_s
        assert event.stamp_s == (stamp if seq < 8 else script.frames[5][1].stamp_s)  # NaN: the last good stamp
    assert "nav_gap" not in [e.kind for e in ex.events]  # the next frame's interval is from the last good one
    assert any("capture" in _kinds_of(watch, seq) for seq in range(9, len(kinds)))  # the sweep went on
    check_hostile(ex, script, watch, outcome, 12)


@pytest.mark.parametrize("register", [True, False])
def test_an_inspection_frame_of_the_wrong_size_is_an_inspection_size_event(ideal_model, register):
    # Found by the property test: with registration off a capture of another size than the calibration's K_ins
    # was recorded without a word (its detections back-projected through intrinsics they are not in); with it on
    # only the registration said so.
    kinds = ["normal"] * 3 + ["capture_wrong_size"] * 4
    ex, script, watch, outcome = drive(ideal_model, kinds, registration={"enabled": register})
    (frame, _, out), = [s for s in watch.steps if s[2].captures]
    assert script.frames[frame.seq][0] == "capture_wrong_size"
    (event,) = [e for e in out.events if e.kind == "inspection_size"]
    assert "inspection frame is 426x360 px but the calibration's inspection camera is 1280x720" in event.message
    assert "no_registration" not in [e.kind for e in out.events]
    assert out.capture.registration is None and all(d.p_N is None for d in out.capture.detections)


def test_a_surface_the_tracker_cannot_start_on_is_no_surface(ideal_model):
    # Found by the property test: a one-pixel mask (a segmentor backend with min_area_px 0) partitioned, then the
    # flow tracker's init raised InputError out of the run ('expected a finite box at least 2x2 px').
    kinds = ["seg_pixel"] * 2 + ["normal"] * 6
    ex, script, watch, outcome = drive(ideal_model, kinds)
    for seq in (0, 1):
        (event,) = watch.steps[seq][2].events
        assert event.kind == "no_surface" and "the tracker cannot start on the segmented surface" in event.message
        assert "at least 2x2 px" in event.message and watch.steps[seq][2].phase is Phase.ACQUIRE
    assert ex.partitions == 1 and "partition" in _kinds_of(watch, 2) and ex.tasks[0].attempts >= 1
    check_hostile(ex, script, watch, outcome, 0)


def test_a_window_without_an_aim_is_not_captured_at_the_window_before(ideal_model):
    # Found by the property test: on frames without valid depth each new window held the setpoint of the window
    # before, and the gimbal, settled there, "captured" it (est. error 9-34 deg): every window of the sweep marked
    # captured in eight frames, none of them where it was.
    kinds = ["normal"] * 4 + ["depth_nan"] * 8 + ["normal"] * 8
    ex, script, watch, outcome = drive(ideal_model, kinds)
    blind = [c.task for c in ex.captures if script.frames[4][1].stamp_s <= c.stamp_s <= script.frames[11][1].stamp_s]
    assert blind == [0]  # the window aimed at before the depth went, on the setpoint it was aimed with
    assert all(c.est_error_rad < math.radians(0.5) for c in ex.captures), [c.est_error_rad for c in ex.captures]
    missed = [e.message for e in ex.events if e.kind == "window_missed"]
    assert missed and "window 1 not captured after 1 visits (last: no depth at the window (no valid depth" in missed[0]
    check_hostile(ex, script, watch, outcome, 8)


def test_a_navigation_frame_of_another_size_is_a_nav_size_event_and_skipped(ideal_model):
    # Found by probing beside the property test: a half-size frame mid-visit re-anchored the track on an outline in
    # other pixels without a word, and a depth image of another size than the colour one raised InputError out of
    # the colour segmentor ('NavFrame.depth_m: expected shape (480, 640) (as the RGB image), got (240, 320)').
    kinds = ["normal"] * 2 + ["nav_half", "nav_depth_half"] + ["normal"] * 8
    ex, script, watch, outcome = drive(ideal_model, kinds)
    for seq, shapes in ((2, "image (240, 320, 3) and depth (240, 320)"), (3, "image (480, 640, 3) and depth (240, 320)")):
        (event,) = watch.steps[seq][2].events
        assert event.kind == "nav_size" and shapes in event.message and "frame skipped" in event.message
        assert "the calibration's navigation camera is 640x480" in event.message
    assert ex.partitions == 1 and not [e for e in ex.events if e.kind.startswith("track_")]
    assert any(out.captures for _, _, out in watch.steps[4:])  # the sweep went on
    check_hostile(ex, script, watch, outcome, 8)


def _strict_json(text: str):
    def refuse(name):
        raise ValueError(f"{name} in JSON")
    return json.loads(text, parse_constant=refuse)


def test_the_run_record_of_hostile_frames_is_strict_json(ideal_model, tmp_path):
    # A run whose last frames were stamped back in time or NaN (skipped by the executor: nav_stamp) wrote its
    # summary with "sweep_time_s": NaN (not JSON; the provisional one's "last_stamp_s" too), or a sweep time that
    # ended before its last frame.
    from microinspect.pipeline.record import RunRecord

    kinds = ["normal"] * 5 + ["capture_none", "depth_nan", "rgb_black", "mask_empty", "stamp_repeat", "normal",
                              "stamp_back", "stamp_nan"]
    fake, make = _executor(ideal_model)
    script = Script(kinds, fake)
    ex = make(script)
    record = RunRecord(tmp_path, header={"source": "hostile"})
    watch = Watch(ex)
    outcome = run(script, ex, [record, watch])
    record.finish(record.summary(), model=ex.model)
    last_good = script.frames[10][1].stamp_s
    summary = _strict_json((tmp_path / "summary.json").read_text())
    assert summary["sweep_time_s"] == round(last_good - script.frames[0][1].stamp_s, 3)
    events = [_strict_json(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in events] == [e.kind for e in ex.events] and len(events) == len(watch.lines)
    assert [e["kind"] for e in events].count("nav_stamp") == 3 and events[-1]["t"] == round(last_good, 4)
    assert record.last_stamp_s == last_good and outcome.frames == len(kinds)
