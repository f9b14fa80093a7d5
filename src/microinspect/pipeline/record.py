"""The one run record: a run folder written as the run goes, and the one summary written at its end.

Every driver (the simulator, a replay, ``fly``'s inspections, the ROS 2 node through ``fly``) writes its folder
with :class:`RunRecord`, an observer of the run loop (:mod:`microinspect.pipeline.run`):

    captures/NNNN_wTTT.png + .json   each capture as it is taken (its image then leaves memory), written off the
                                     run loop's thread (:class:`FolderWriter`) so that a PNG's encoding never
                                     holds up the next frame; on disk when :meth:`RunRecord.finish` returns
    nav/NNNN_wTTT.png                the navigation frame each capture was taken in (grey): the report links it
                                     to the partition frame in ``plan/`` directly (the mosaic)
    events.jsonl                     each event as it happens (flushed)
    summary.json                     provisional (``"finished": false, "running": true``) until the end, then
                                     the run's :class:`RunSummary`
    overview.png                     the first partition's view with its windows and the window-centre path
    plan/                            the first partition's frame, mask and windows (``--plan-from`` reads it)
    calibration.yaml, measurements.jsonl, angular_errors.csv
                                     the model flown and every registration (``calibrate refine --from DIR``)

A capture's JSON is the ``/pipeline/captures`` payload of :func:`microinspect.io.topics.capture_json` (the same
record a bag holds), plus what the driver adds (the simulator's ground truth). What the drivers add to the
summary goes in :attr:`RunSummary.extra`; the common figures are computed here once.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from microinspect import __version__
from microinspect.geometry.kinematics import KinematicModel
from microinspect.interfaces.values import deg_or_none, json_default, json_text
from microinspect.io import topics as T
from microinspect.io.run_folder import write_json_atomic
from microinspect.pipeline.plan_from import write_plan
from microinspect.pipeline.run import RunObserver, RunOutcome
from microinspect.pipeline.sweep import CaptureRecord, StepOutput, SweepExecutor


def _mean_max(values) -> tuple[float | None, float | None]:
    a = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    return (deg_or_none(a.mean()), deg_or_none(a.max())) if a.size else (None, None)


@dataclass
class RunSummary:
    """What ``summary.json`` holds: the figures every run has, and the driver's own (``extra``).

    The common figures come from the executor (:meth:`from_executor`); ``extra`` holds what only a driver knows
    (the simulator's coverage against ground truth, a bag's recorded captures, a flight's trigger), written after
    ``header`` and before the common figures' tail (``events``, ``wall_time_s``), in the order given.
    """

    header: dict
    captures: int
    windows_planned: int
    windows_failed: int
    revisits: int
    partitions: int
    sweeps: int
    track_losses: int
    detections: int
    sweep_time_s: float | None
    finished: bool
    est_error_mean_deg: float | None
    est_error_max_deg: float | None
    registered_captures: int
    registration_tried: int
    measured_error_mean_deg: float | None
    measured_error_median_deg: float | None
    measured_error_max_deg: float | None
    events: dict
    wall_time_s: float
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_executor(cls, ex: SweepExecutor, *, header: dict, sweep_time_s: float | None, wall_time_s: float,
                      extra: dict | None = None) -> RunSummary:
        kinds = Counter(e.kind for e in ex.events)
        est_mean, est_max = _mean_max(c.est_error_rad for c in ex.captures)
        meas = [c.measured_error_rad for c in ex.captures if np.isfinite(c.measured_error_rad)]
        meas_mean, meas_max = _mean_max(meas)
        return cls(
            header=dict(header), captures=len(ex.captures),
            windows_planned=len({c.task for c in ex.captures} | {t.index for t in ex.tasks}),
            windows_failed=int(kinds.get("window_failed", 0)), revisits=ex.revisits, partitions=ex.partitions,
            sweeps=ex.sweeps_done, track_losses=int(kinds.get("track_lost", 0)),
            detections=int(sum(len(c.detections) for c in ex.captures)),
            sweep_time_s=sweep_time_s, finished=ex.done,
            est_error_mean_deg=est_mean, est_error_max_deg=est_max,
            registered_captures=len(meas), registration_tried=sum(c.registration is not None for c in ex.captures),
            measured_error_mean_deg=meas_mean, measured_error_median_deg=deg_or_none(float(np.median(meas)))
            if meas else None, measured_error_max_deg=meas_max,
            events=dict(kinds), wall_time_s=round(wall_time_s, 2), extra=dict(extra or {}),
        )

    def to_json(self) -> dict:
        """The summary as ``summary.json`` holds it: header, common figures, the driver's, events, wall time."""
        common = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name not in ("header", "extra", "events", "wall_time_s")}
        return {"microinspect_version": __version__, **self.header, **common, **self.extra,
                "events": self.events, "wall_time_s": self.wall_time_s}


log = logging.getLogger(__name__)
#: The most captures waiting for the folder's writer thread (each holds its images: about 3 MB at 1280x720).
WRITE_PENDING = 8


class FolderWriter:
    """Writes a run folder's files off the run loop's thread: jobs run in the order given, by one worker thread at
    a time, at most ``max_pending`` waiting (a caller beyond that waits: the memory they hold stays bounded). The
    worker ends when nothing is waiting (no thread outlives the run); an interpreter exiting waits for it. A job
    is always queued, also when an interrupt (Ctrl-C, SIGTERM) lands while its caller waits for room; a job's
    exception is raised by the next :meth:`submit` (once its own job is queued) or by :meth:`flush`, and the
    jobs after it still run. Where no thread can be started, :meth:`flush` runs what waits on its own thread."""

    def __init__(self, max_pending: int = WRITE_PENDING):
        self.max_pending = int(max_pending)
        self._cv = threading.Condition()
        self._jobs: deque[Callable[[], object]] = deque()
        self._busy = False  # a worker thread is running
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def submit(self, job: Callable[[], object]) -> None:
        with self._cv:
            try:
                while len(self._jobs) >= self.max_pending and self._busy:
                    self._cv.wait()
            finally:
                self._jobs.append(job)
                self._start()
            self._raise()

    def _start(self) -> None:  # (holding the lock)
        if self._busy:
            return
        t = threading.Thread(target=self._work, name="microinspect-folder-writer")
        self._busy = True
        try:
            t.start()
        except BaseException:
            self._busy = False  # the jobs stay queued: flush runs them
            raise
        self._thread = t

    def _run(self, job: Callable[[], object]) -> None:
        try:
            job()
        except BaseException as e:  # raised on the run loop's thread, at its next call
            with self._cv:
                if self._error is None:
                    self._error = e

    def _work(self) -> None:
        while True:
            with self._cv:
                if not self._jobs:
                    self._busy = False
                    self._cv.notify_all()
                    return
                job = self._jobs.popleft()
                self._cv.notify_all()
            self._run(job)

    def flush(self, *, raise_error: bool = True) -> None:
        """Wait until every job given so far has run; then raise the first error of one (``raise_error``), else
        log it."""
        with self._cv:
            while self._busy:
                self._cv.wait()
            leftover, self._jobs = list(self._jobs), deque()
        for job in leftover:  # no worker could be started for them
            self._run(job)
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        with self._cv:
            if raise_error:
                self._raise()
            elif self._error is not None:
                log.error("writing the run folder failed: %s", self._error)
                self._error = None

    def _raise(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            raise e


class RunRecord(RunObserver):
    """The run folder of one run, written as it goes (see the module docstring); ``out_dir`` None writes nothing
    but still keeps the bookkeeping (first partition frame, window-centre path, sweep start and end).

    Args:
        out_dir: the run folder (created; an existing one is the caller's to refuse or empty).
        header: the first keys of every summary written (what the run is: scene and seed, source, inspection).
        capture_extra: ``CaptureRecord -> dict`` of fields the driver adds to each capture's JSON (ground truth).
        write_captures: write the captures and events (False for a phase whose captures are not the inspection's,
            e.g. the simulator's wide-zoom registration).
    """

    def __init__(self, out_dir=None, *, header: dict | None = None,
                 capture_extra: Callable[[CaptureRecord], dict] | None = None, write_captures: bool = True):
        self.out = None if out_dir is None else Path(out_dir)
        self.header = dict(header or {})
        self.capture_extra = capture_extra
        self.write_captures = write_captures and self.out is not None
        self.ex: SweepExecutor | None = None
        self.wall0 = time.perf_counter()
        self.frames = 0
        self.first_rgb: np.ndarray | None = None
        self.sweep_start_s: float | None = None
        self.sweep_end_s: float | None = None
        self.last_stamp_s: float | None = None
        self.path_uv: list[tuple[float, float]] = []
        self.n_captures = 0
        self.n_events = 0
        self._events = None
        self._drop: list[CaptureRecord] = []
        self._writer = FolderWriter()
        if self.write_captures:
            (self.out / "captures").mkdir(parents=True, exist_ok=True)
            self._events = (self.out / "events.jsonl").open("w")
            self._provisional()

    # --- the run loop's hooks --------------------------------------------------------------------------------
    def on_start(self, executor: SweepExecutor) -> None:
        self.ex = executor

    def before_step(self, frame) -> None:
        self._drop_image()  # the last step's captures are on disk, and every observer has seen them

    def on_step(self, frame, out: StepOutput) -> None:
        ex = self.ex
        self.frames += 1
        stamp = frame.stamp_s
        if math.isfinite(stamp) and (self.last_stamp_s is None or stamp > self.last_stamp_s):
            self.last_stamp_s = stamp  # one stamped NaN or out of order is skipped by the executor (nav_stamp)
        if self.first_rgb is None and ex.partitions:
            self.first_rgb, self.sweep_start_s = frame.rgb, frame.stamp_s
        if ex.partitions == 1 and out.center_uv is not None:
            self.path_uv.append(out.center_uv)
        if not self.write_captures:
            return
        for rec in out.captures:
            self._write_capture(rec, frame)
        self._write_events()

    def on_end(self, outcome: RunOutcome) -> None:
        self._drop_image()
        if outcome.done_stamp_s is not None and math.isfinite(outcome.done_stamp_s):
            self.sweep_end_s = outcome.done_stamp_s
        self._write_events()

    # --- writing --------------------------------------------------------------------------------------------------
    def _provisional_doc(self) -> dict:
        return {"microinspect_version": __version__, **self.header, "finished": False, "running": True,
                "captures": self.n_captures, "events_written": self.n_events,
                "last_stamp_s": None if self.last_stamp_s is None else round(self.last_stamp_s, 3)}

    def _provisional(self) -> None:
        write_json_atomic(self.out / "summary.json", self._provisional_doc(), indent=1, default=json_default)

    def _write_capture(self, rec: CaptureRecord, frame=None) -> None:
        """``captures/NNNN_wTTT.png`` and ``.json``, ``nav/NNNN_wTTT.png`` (the navigation frame ``frame`` it was
        taken in, grey), then the provisional summary counting it, handed to the folder's writer thread: what it
        writes is made here (the images converted, so copies: the job never reads a buffer the camera may reuse),
        the encoding and the disk are the thread's. The executor's record drops its image at the next step."""
        stem = self.out / "captures" / f"{self.n_captures:04d}_w{rec.task:03d}"
        pngs = []
        if rec.image is not None:
            pngs.append((stem.with_suffix(".png"), cv2.cvtColor(rec.image, cv2.COLOR_RGB2BGR)))
        rgb = getattr(frame, "rgb", None)
        if rec.image is not None and rgb is not None and np.ndim(rgb) == 3 and np.shape(rgb)[2] == 3:
            (self.out / "nav").mkdir(exist_ok=True)
            grey = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
            pngs.append((self.out / "nav" / stem.with_suffix(".png").name, grey))
        doc = T.capture_json(rec)
        # The paper's angular errors in degrees beside the record's radians, for a person reading the folder.
        doc.update({"est_error_deg": deg_or_none(rec.est_error_rad), "measured_error_deg": deg_or_none(rec.measured_error_rad),
                    "setpoint_deg": {"pan": rec.setpoint.pan_deg, "tilt": rec.setpoint.tilt_deg}})
        if self.capture_extra is not None:
            doc.update(T.jsonable(self.capture_extra(rec)))
        text = json.dumps(doc, indent=1)
        self.n_captures += 1
        provisional = self._provisional_doc()  # never counts a capture before its files are there
        summary = self.out / "summary.json"

        def job():
            for path, img in pngs:
                cv2.imwrite(str(path), img)
            stem.with_suffix(".json").write_text(text)
            write_json_atomic(summary, provisional, indent=1, default=json_default)

        self._drop.append(rec)  # its image leaves memory before the next step (observers after this one read it)
        self._writer.submit(job)

    def flush(self) -> None:
        """Wait until the captures handed to the writer so far are on disk (raising a write's error)."""
        self._writer.flush()

    def _drop_image(self) -> None:
        drop, self._drop = {id(r) for r in self._drop}, []
        caps = self.ex.captures if self.ex is not None else []
        for k in range(len(caps) - 1, -1, -1):  # they are among the last (the executor may have added more since)
            if not drop:
                break
            if id(caps[k]) in drop:
                drop.discard(id(caps[k]))
                caps[k] = dataclasses.replace(caps[k], image=None)

    def _write_events(self) -> None:
        if self._events is None or self._events.closed or self.ex is None:
            return
        events = self.ex.events
        for e in events[self.n_events:]:
            self._events.write(json.dumps({"t": round(e.stamp_s, 4), "kind": e.kind, "message": e.message}) + "\n")
        if len(events) > self.n_events:
            self._events.flush()
        self.n_events = len(events)

    def sweep_time_s(self, now_s: float | None = None) -> float | None:
        """From the first partition to the frame the sweep finished on (or ``now_s``, or the last frame)."""
        if self.sweep_start_s is None:
            return None
        end = self.sweep_end_s if self.sweep_end_s is not None else (now_s if now_s is not None else self.last_stamp_s)
        return round(end - self.sweep_start_s, 3)

    def summary(self, *, extra: dict | None = None, now_s: float | None = None) -> RunSummary:
        """The run's :class:`RunSummary` (the executor's figures; ``extra`` the driver's); an unfinished sweep's time
        runs to ``now_s`` (default: the last frame)."""
        return RunSummary.from_executor(self.ex, header=self.header, sweep_time_s=self.sweep_time_s(now_s),
                                        wall_time_s=time.perf_counter() - self.wall0, extra=extra)

    def finish(self, summary: RunSummary | dict, *, model: KinematicModel | None = None,
               executors: Sequence[SweepExecutor | None] = (), method: str = "given",
               overview: np.ndarray | None = None, files: dict[str, object] | None = None,
               on_written: Sequence[Callable[[Path], object]] = ()) -> Path | None:
        """Write the rest of the folder and the final summary; then call ``on_written`` with the folder (the
        report). ``model`` and ``executors`` give the refinement inputs (default: this run's executor);
        ``overview`` replaces the default overview image; ``files`` are extra JSON files by name."""
        if self.out is None:
            return None
        self._writer.flush()  # the captures on disk, and no provisional summary after the final one
        self.out.mkdir(parents=True, exist_ok=True)
        self._write_events()
        if self._events is not None:
            self._events.close()
        doc = summary.to_json() if isinstance(summary, RunSummary) else summary
        if overview is None and self.first_rgb is not None and self.ex is not None:
            overview = overview_image(self.first_rgb, self.ex, self.path_uv)
        if overview is not None:
            cv2.imwrite(str(self.out / "overview.png"), cv2.cvtColor(overview, cv2.COLOR_RGB2BGR))
        for name, value in (files or {}).items():
            (self.out / name).write_text(json_text(value))
        write_json_atomic(self.out / "summary.json", doc, indent=1, default=json_default)
        if model is not None:
            write_refinement_inputs(self.out, model, list(executors) or [self.ex], method=method)
        if self.ex is not None:
            write_plan(self.out, self.ex)  # plan/: the first partition's frame and windows, for a later --plan-from
        for fn in on_written:
            fn(self.out)
        return self.out

    def close(self) -> None:
        """Finish the captures' writes and close the events file (a run that ended in an exception: a write's error
        is logged, not raised over it); idempotent."""
        self._writer.flush(raise_error=False)
        if self._events is not None and not self._events.closed:
            self._events.close()


def record_step(recorder, link, executor: SweepExecutor, frame, out: StepOutput, *, truth: dict | None = None) -> None:
    """Write one step of a run into a recorder (a bag), on the schema's topics (:func:`~microinspect.io.topics.
    record_frame`): the frame, the vehicle attitude and the gimbal state the pipeline used at its stamp, the gimbal's
    own report (in the vehicle frame, when the link gives it), the setpoint, the windows at a partitioning, the
    step; ``truth`` the simulator's ground truth of the frame."""
    t = frame.stamp_s
    state = link.state_at(t)
    if state is not None and state.quat_wxyz_V is not None:
        # The report as the gimbal sent it (V_R_Gt, MAVLink's vehicle frame), beside the body-relative one.
        recorder.write(T.GIMBAL_REPORT.name, t, state)
    partitioned = any(e.kind == "partition" for e in out.events)
    T.record_frame(recorder, frame=frame, step=out, state=state, attitude=link.attitude_at(t),
                   setpoint=link.last_setpoint if out.setpoint is not None else None,
                   windows=executor.tasks if partitioned else None, truth=truth)


def overview_image(first_rgb: np.ndarray, ex: SweepExecutor, path_uv, *, scale: int = 2,
                   paths: Sequence[tuple[np.ndarray, tuple[int, int, int], int]] | None = None) -> np.ndarray:
    """The first partition's navigation view (x ``scale``) with the first sweep's captured windows (white) and the
    window-centre path (red); ``paths`` replaces the path by ``(uv (N, 2), colour, width)`` polylines (the
    simulator draws the true axis beside the target path, as in the paper's coverage figure)."""
    img = cv2.resize(first_rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    for c in {c.task: c for c in ex.captures if c.sweep == 0}.values():
        w = c.window
        cv2.rectangle(img, (w.x0 * scale, w.y0 * scale), (w.x1 * scale - 1, w.y1 * scale - 1), (255, 255, 255), 1)
    if paths is None:
        paths = [(np.array(path_uv, float).reshape(-1, 2), (255, 0, 0), 2)]
    for uv, colour, width in paths:
        uv = uv[np.isfinite(uv).all(axis=1)]
        if len(uv) > 1:
            cv2.polylines(img, [np.round(uv * scale).astype(np.int32)], False, colour, width, cv2.LINE_AA)
    return img


def angular_error_rows(executors) -> list[dict]:
    """The paper's angular error per capture, automatic: estimated (model) and measured (registration)."""
    rows = []
    for e in executors:
        for c in e.captures:
            r = c.registration
            rows.append({
                "task": c.task, "sweep": c.sweep, "stamp_s": round(float(c.stamp_s), 6),
                "est_error_deg": deg_or_none(c.est_error_rad),
                "measured_error_deg": deg_or_none(c.measured_error_rad) if np.isfinite(c.measured_error_rad) else None,
                "registration_quality": None if r is None or not np.isfinite(r.quality) else round(float(r.quality), 4),
                "reason": None if r is None else r.reason,
            })
    return rows


def write_refinement_inputs(out: Path, model: KinematicModel, executors, *, method: str) -> None:
    """A run folder's ``calibration.yaml`` (the model flown, with the zero-offset it started from),
    ``measurements.jsonl`` (every registration: what ``microinspect calibrate refine --from DIR`` reads) and
    ``angular_errors.csv`` (the automatic angular-error table)."""
    from microinspect.io.calibration_file import file_from_model, save_calibration, with_zero_offset
    from microinspect.pipeline.bias_measurements import measurement_record, write_measurements

    executors = [e for e in executors if e is not None]
    doc = file_from_model(model, method)
    first = next((c.zero_offset for e in executors for c in e.captures if c.zero_offset is not None), None)
    if first is not None:
        doc = with_zero_offset(doc, first)
    out.mkdir(parents=True, exist_ok=True)
    save_calibration(doc, out / "calibration.yaml", force=True)
    rows = [measurement_record(task=c.task, stamp_s=c.stamp_s, reported_G_R_Gt=c.reported_G_R_Gt,
                               depth_I_m=c.depth_I_m, sigma_px=e.config.registration.sigma_px,
                               registration=c.registration)
            for e in executors for c in e.captures if c.registration is not None and c.reported_G_R_Gt is not None]
    write_measurements(out / "measurements.jsonl", rows)
    table = angular_error_rows(executors)
    with (out / "angular_errors.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["task", "sweep", "stamp_s", "est_error_deg", "measured_error_deg",
                                          "registration_quality", "reason"])
        w.writeheader()
        w.writerows(table)


def nanmean(x) -> float:
    """The mean of the finite values of ``x`` (NaN when there are none)."""
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else math.nan
