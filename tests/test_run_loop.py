"""The one run loop and the one run record, with the executor's fake components (no simulator)."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest

from microinspect.interfaces.config import PipelineConfig
from microinspect.pipeline.record import RunRecord, RunSummary
from microinspect.pipeline.run import Ended, RunObserver, run
from microinspect.pipeline.sweep import build_executor
from test_sweep import FakeLink, FakeSegmentor, FakeTracker, _capture, _frames, _mask


class Frames:
    """A finite FrameSource; ``gaps`` are indices where ``next_nav`` has no frame (a stalled camera)."""

    def __init__(self, n, gaps=()):
        self.frames = list(_frames(n))
        self.gaps, self.calls, self.i = set(gaps), 0, 0

    @property
    def finished(self):
        return self.i >= len(self.frames)

    lost_reason = None

    def next_nav(self):
        self.calls += 1
        if self.calls in self.gaps or self.finished:
            return None
        self.i += 1
        return self.frames[self.i - 1]

    def capture_inspection(self):
        return _capture()

    def close(self):
        pass


class Log(RunObserver):
    def __init__(self):
        self.calls = []

    def on_start(self, executor):
        self.calls.append("start")

    def before_step(self, frame):
        self.calls.append(("before", frame.seq))

    def on_step(self, frame, out):
        self.calls.append(("step", frame.seq))

    def on_no_frame(self):
        self.calls.append("none")

    def on_end(self, outcome):
        self.calls.append(("end", outcome.ended))


def _executor(ideal_model, **cfg):
    cfg = PipelineConfig(**{"max_sweeps": 1, "tracking": {"drift_check": False}, **cfg})
    return build_executor(ideal_model, cfg, FakeSegmentor(_mask()), FakeTracker(), FakeLink(), _capture)


def test_the_loop_runs_to_the_end_of_the_sweep_and_tells_every_observer(ideal_model):
    ex, log = _executor(ideal_model), Log()
    out = run(Frames(3000, gaps=(3,)), ex, [log])
    assert out.ended is Ended.DONE and ex.done and ex.captures
    assert log.calls[0] == "start" and log.calls[-1] == ("end", Ended.DONE)
    assert log.calls[1:4] == [("before", 0), ("step", 0), ("before", 1)]
    assert "none" in log.calls  # the stalled frame is a normal event, not the end
    steps = [c for c in log.calls if isinstance(c, tuple) and c[0] == "step"]
    assert len(steps) == out.frames and out.done_stamp_s == out.last_stamp_s


def test_the_loop_ends_on_stop_until_and_the_end_of_the_source(ideal_model):
    ex = _executor(ideal_model)
    polls = []
    out = run(Frames(3000), ex, stop=lambda: polls.append(1) or len(polls) > 5)
    assert out.ended is Ended.STOPPED and out.frames == 5 and not ex.done
    out = run(Frames(3000), _executor(ideal_model), until=lambda: True)
    assert out.ended is Ended.UNTIL and out.frames == 1 and out.done_stamp_s == 0.0
    out = run(Frames(4), _executor(ideal_model))
    assert out.ended is Ended.SOURCE_ENDED and out.frames == 4 and out.done_stamp_s is None


def test_the_folders_writes_leave_the_run_loop_in_order_and_their_errors_come_back(ideal_model, tmp_path,
                                                                                     monkeypatch, caplog):
    """A disk that does not write (every PNG held back) does not hold up the run loop: it goes on capturing while
    the writer thread waits, up to the writer's bound on waiting captures (then the loop waits: the memory stays
    bounded); at every moment the provisional summary counts only captures whose files are all there; finish
    waits for what is still held and its summary is the last word. A write that fails is raised by finish (and
    logged, not raised, by close after an exception). (Ordered by events, not timed: no machine is too slow.)"""
    import threading
    from pathlib import Path

    from microinspect.pipeline import record as R

    real = R.cv2.imwrite
    disk = threading.Event()  # the disk writes nothing until the loop has handed over the writer's bound
    late = threading.Event()  # ... and nothing of the captures from the 10th on until finish waits for them

    def held(path, img, *a):
        name = Path(path).name  # captures/ and nav/ NNNN_wTTT.png; the folder's other images pass
        assert disk.wait(30) and (not name[:4].isdigit() or int(name[:4]) < 10 or late.wait(30))
        return real(path, img, *a)

    monkeypatch.setattr(R.cv2, "imwrite", held)
    ex = _executor(ideal_model)
    record = RunRecord(tmp_path, header={"source": "test"})
    on_disk_at_bound, checks = [], []
    bound = record._writer.max_pending

    class Watch(RunObserver):
        def on_step(self, frame, out):
            if out.captures and len(ex.captures) == bound:  # the loop got here with nothing written yet
                on_disk_at_bound.append(len(list((tmp_path / "captures").glob("*.png"))))
                disk.set()
            s = json.loads((tmp_path / "summary.json").read_text())
            for i in range(s["captures"]):  # what the provisional summary counts is on disk: its PNG and JSON
                checks.append(len(list((tmp_path / "captures").glob(f"{i:04d}_*"))) == 2)

    run(Frames(3000), ex, [record, Watch()], until=lambda: len(ex.captures) >= 12)
    n = len(ex.captures)
    assert n >= 12 and all(checks) and checks
    assert on_disk_at_bound == [0]  # written in the loop, the first capture would have been on disk
    assert len(list((tmp_path / "captures").glob("*.png"))) <= 10 < n  # the writer still holds the later ones
    threading.Timer(0.3, late.set).start()
    record.finish(record.summary(), model=ex.model, method="given")
    assert len(list((tmp_path / "captures").glob("*.png"))) == n and len(list((tmp_path / "nav").glob("*.png"))) == n
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc.get("running") is None and doc["captures"] == n
    assert not any(t.name == "microinspect-folder-writer" for t in threading.enumerate())

    # A write that fails is raised on the loop's thread by the next capture's hand-over (its own job queued
    # first) or by finish; close, in the driver's clean-up after it, waits for the rest and logs their errors.
    def broken(path, img, *a):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(R.cv2, "imwrite", broken)
    ex = _executor(ideal_model)
    rec = RunRecord(tmp_path / "full", header={"source": "test"})
    with pytest.raises(OSError, match="No space left"):
        run(Frames(3000), ex, [rec], until=lambda: len(ex.captures) >= 3)
        rec.finish(rec.summary(), model=ex.model, method="given")
    with caplog.at_level(logging.ERROR, logger="microinspect.pipeline.record"):
        rec.close()
    assert "writing the run folder failed" in caplog.text and "No space left" in caplog.text
    assert not any(t.name == "microinspect-folder-writer" for t in threading.enumerate())


def test_the_folder_writer_keeps_every_job_through_interrupts_and_a_thread_that_cannot_start(monkeypatch):
    """An interrupt while the caller waits for room still queues its job; where no thread can be started the
    hand-over raises that, and flush writes what waits on the caller's own thread (it never hangs)."""
    import signal
    import threading

    from microinspect.pipeline.record import FolderWriter

    done = []
    gate = threading.Event()
    w = FolderWriter(max_pending=1)
    w.submit(lambda: (gate.wait(5), done.append(0)))
    w.submit(lambda: done.append(1))  # waits in the queue: it is full now
    threading.Timer(0.5, gate.set).start()
    main = threading.main_thread().ident
    threading.Timer(0.05, lambda: signal.pthread_kill(main, signal.SIGINT)).start()  # Ctrl-C, to this thread
    interrupted = False
    try:
        w.submit(lambda: done.append(2))  # interrupted while it waits for room
    except KeyboardInterrupt:
        interrupted = True
    assert interrupted and not gate.is_set()  # (before the first job could end)
    w.flush()
    assert done == [0, 1, 2]

    def no_thread(self):
        raise RuntimeError("can't start new thread")

    monkeypatch.setattr(threading.Thread, "start", no_thread)
    w = FolderWriter()
    with pytest.raises(RuntimeError, match="can't start"):
        w.submit(lambda: done.append(3))
    with pytest.raises(RuntimeError, match="can't start"):
        w.submit(lambda: done.append(4))
    w.flush()
    assert done == [0, 1, 2, 3, 4]


def test_the_run_record_writes_the_folder_as_it_goes(ideal_model, tmp_path):
    ex = _executor(ideal_model)
    seen = []

    class Midway(RunObserver):  # what a reader of the folder sees during the run, once the writer has caught up
        def on_step(self, frame, out):
            if out.captures and not seen:
                record.flush()
                seen.append((json.loads((tmp_path / "summary.json").read_text()),
                             sorted(p.name for p in (tmp_path / "captures").iterdir()), list(out.captures)))

    record = RunRecord(tmp_path, header={"source": "test"}, capture_extra=lambda rec: {"extra": rec.task})
    run(Frames(3000), ex, [record, Midway()])
    provisional, files, first_step = seen[0]
    assert provisional["finished"] is False and provisional["running"] is True and provisional["source"] == "test"
    # Every capture of the step is on disk, also when one frame captured two windows (this gimbal is there at once).
    assert len(first_step) == 2 and provisional["captures"] == 2
    assert files == sorted(f"{i:04d}_w{c.task:03d}.{ext}" for i, c in enumerate(first_step) for ext in ("json", "png"))
    assert all(c.image is None for c in ex.captures)  # on disk: out of memory
    summary = record.summary(extra={"scored": 1})
    assert isinstance(summary, RunSummary) and summary.captures == len(ex.captures) and summary.finished
    record.finish(summary, model=ex.model, method="given")
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["source"] == "test" and doc["scored"] == 1 and doc["captures"] == len(ex.captures)
    assert doc["sweep_time_s"] == record.sweep_time_s() and doc["windows_planned"] == len(ex.tasks)
    caps = sorted((tmp_path / "captures").glob("*.json"))
    assert len(caps) == len(ex.captures)
    # The navigation frame of each capture, grey (the mosaic links it to plan/'s partition frame).
    navs = sorted((tmp_path / "nav").glob("*.png"))
    assert [p.name for p in navs] == [c.with_suffix(".png").name for c in caps]
    grey = cv2.imread(str(navs[0]), cv2.IMREAD_UNCHANGED)
    assert grey.ndim == 2 and grey.shape == cv2.imread(str(tmp_path / "plan" / "nav.png")).shape[:2]
    first = json.loads(caps[0].read_text())
    assert first["extra"] == ex.captures[0].task and np.shape(first["G_R_Gt"]) == (3, 3)
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in events] == [e.kind for e in ex.events]
    for name in ("overview.png", "calibration.yaml", "measurements.jsonl", "angular_errors.csv"):
        assert (tmp_path / name).is_file(), name


def test_a_gap_in_the_navigation_frames_is_reported_once_and_a_slow_steady_stream_is_not(ideal_model):
    from microinspect.interfaces import NavFrame

    frames = list(_frames(40))
    ex = _executor(ideal_model)
    for f in frames[:3]:
        ex.step(f)
    late = [NavFrame(f.rgb, f.depth_m, f.stamp_s + 2.5, f.seq) for f in frames[3:]]  # a 2.5 s stall, then 15 Hz
    for f in late:
        ex.step(f)
    assert ex.done  # the sweep went on after the gap
    gaps = [e for e in ex.events if e.kind == "nav_gap"]
    assert len(gaps) == 1 and "2.57 s" in gaps[0].message and gaps[0].stamp_s == late[0].stamp_s
    slow = _executor(ideal_model)  # a 1 Hz navigation camera: every interval is the typical one after the first
    for f in _frames(6, dt=1.0):
        slow.step(f)
    assert not [e for e in slow.events if e.kind == "nav_gap"]
