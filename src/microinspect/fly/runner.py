"""The flight runner of ``microinspect fly``: triggers, sweeps over live frames, pauses, clean shutdown.

After the readiness checks (:mod:`microinspect.fly.readiness`) the runner waits for a trigger, then runs one
inspection (a :class:`~microinspect.pipeline.sweep.SweepExecutor` until it is done: the first sweep and the gap
sweeps) over the frame source's navigation frames, writes its run folder, and waits for the next trigger.

**The pipeline never commands the vehicle's motion.** The pilot or the autopilot's mission flies the drone; the
only messages the companion computer sends are gimbal protocol v2 setpoints (GIMBAL_MANAGER_SET_ATTITUDE to PX4,
GIMBAL_MANAGER_SET_PITCHYAW to ArduPilot, MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW when configured), its
HEARTBEAT, COMMAND_LONGs that configure the gimbal manager or request messages (MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
MAV_CMD_REQUEST_MESSAGE, MAV_CMD_SET_MESSAGE_INTERVAL) and COMMAND_ACKs to triggers. :class:`FlyMavlinkLink`
refuses to send anything else (no setpoints, no mode changes, no arming), and tests check what goes on the wire.

Triggers: Enter (or ``s`` then Enter) on the terminal when stdin is one; ``q`` then Enter or Ctrl-C stops. Over
MAVLink: COMMAND_LONG **MAV_CMD_USER_1 (31010)** addressed to our sysid/compid (by default 1/191,
MAV_COMP_ID_ONBOARD_COMPUTER), param1 = 1 starts a sweep, param1 = 0 stops the running one; answered with
COMMAND_ACK (ACCEPTED; TEMPORARILY_REJECTED while a sweep runs; DENIED for another param1). Why this command: the
camera commands that look close are taken by others on the vehicle (MAV_CMD_DO_TRIGGER_CONTROL enables the
autopilot's own camera-trigger driver; MAV_CMD_IMAGE_START_CAPTURE obliges the receiver to emit
CAMERA_IMAGE_CAPTURED per image as a MAVLink camera, which the pipeline is not), and mission commands such as
MAV_CMD_DO_SET_MISSION_CURRENT act on the autopilot. MAV_CMD_USER_1 is reserved for user-defined meaning, is
ignored by the autopilot, and a ground station "will not show the vehicle as flying through" it.

A camera that stops delivering (its ``lost_reason``) pauses the sweep (event ``camera_lost``; the executor's dwell
clock stands still) and the sweep resumes when frames return (``camera_back``).

Shutdown, on a normal end, ``q``, Ctrl-C (SIGINT), SIGTERM and an exception alike: the running inspection's folder
is written, the gimbal goes to neutral and control is released (-3), the cameras are closed, the bag and the
session files are flushed.
"""

from __future__ import annotations

import json
import logging
import select
import signal
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path

from microinspect import __version__
from microinspect.errors import LinkError
from microinspect.fly.config import TRIGGER_COMMAND, FlyConfig
from microinspect.gimbal.mavlink import MavlinkGimbalLink, mavlink
from microinspect.interfaces import registry
from microinspect.io.process import release_freed_memory
from microinspect.io.run_folder import write_json_atomic
from microinspect.pipeline.record import RunRecord, record_step
from microinspect.pipeline.run import Ended, RunObserver, RunOutcome, run
from microinspect.pipeline.sweep import Event, Phase, SweepExecutor, build_executor
from microinspect.report import attach_report

log = logging.getLogger("microinspect.fly")

#: COMMAND_LONG commands the companion computer may send: gimbal manager configuration and message requests.
ALLOWED_COMMANDS = frozenset({mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, mavlink.MAV_CMD_REQUEST_MESSAGE,
                              mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW})
#: pymavlink send functions the companion computer may call.
ALLOWED_SENDS = frozenset({"heartbeat_send", "command_long_send", "gimbal_manager_set_pitchyaw_send",
                           "gimbal_manager_set_attitude_send",
                           "command_ack_send"})


class FlyMavlinkLink(MavlinkGimbalLink):
    """The gimbal link of a flight: :class:`~microinspect.gimbal.mavlink.MavlinkGimbalLink` that also takes the
    MAVLink sweep trigger (MAV_CMD_USER_1 addressed to us) and refuses to send anything that is not gimbal control,
    a heartbeat, a message request or an acknowledgement (it never commands the vehicle's motion).

    Attributes:
        trigger_handler: ``(param1, (sysid, compid)) -> MAV_RESULT``, called for each trigger (the runner sets it);
            without one a trigger is queued in :attr:`triggers` and accepted.
        triggers: queued triggers ``(action, stamp_s, (sysid, compid))``, action "start" or "stop".
        sent: what was sent, counted by message (``"COMMAND_LONG MAV_CMD_..."`` for commands).
    """

    def __init__(self, url: str, **kwargs):
        self.trigger_handler = None
        self.triggers: deque = deque(maxlen=16)
        self.sent: Counter = Counter()
        super().__init__(url, **kwargs)

    def _handle(self, msg, now_s: float) -> None:
        if (msg.get_type() == "COMMAND_LONG" and msg.command == TRIGGER_COMMAND
                and (msg.target_system, msg.target_component) == (self.source_system, self.source_component)):
            self._on_trigger(msg, now_s)
            return
        super()._handle(msg, now_s)

    def _on_trigger(self, msg, now_s: float) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        p1 = float(msg.param1)
        if self.trigger_handler is not None:
            result = int(self.trigger_handler(p1, src))
        elif p1 in (0.0, 1.0):
            self.triggers.append(("start" if p1 == 1.0 else "stop", now_s, src))
            result = mavlink.MAV_RESULT_ACCEPTED
        else:
            result = mavlink.MAV_RESULT_DENIED
        log.info("MAVLink trigger from %d/%d (param1 %g): %s", *src, p1, mavlink.enums["MAV_RESULT"][result].name)
        self._send("command_ack_send", TRIGGER_COMMAND, result, 0, 0, src[0], src[1])

    def _send(self, fn_name: str, *args) -> bool:
        if fn_name not in ALLOWED_SENDS or (fn_name == "command_long_send" and int(args[2]) not in ALLOWED_COMMANDS):
            # A programming error, never a flight condition: the pipeline must not command the vehicle.
            raise LinkError(f"refusing to send {fn_name} {args[2] if fn_name == 'command_long_send' else ''}: "
                            "microinspect fly only controls the gimbal, never the vehicle")
        name = fn_name.removesuffix("_send").upper()
        if fn_name == "command_long_send":
            entry = mavlink.enums["MAV_CMD"].get(int(args[2]))
            name += f" {entry.name if entry is not None else int(args[2])}"
        self.sent[name] += 1
        return super()._send(fn_name, *args)


# --- triggers ---------------------------------------------------------------------------------------------------

class KeyTrigger:
    """Enter (or 's' + Enter) starts a sweep, 'q' + Enter stops; only when ``stream`` is a terminal."""

    def __init__(self, stream=None):
        self.stream = sys.stdin if stream is None else stream
        try:
            self.enabled = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self.enabled = False

    def poll(self) -> str | None:
        if not self.enabled:
            return None
        try:
            ready, _, _ = select.select([self.stream], [], [], 0)
        except (OSError, ValueError):
            self.enabled = False
            return None
        if not ready:
            return None
        line = self.stream.readline()
        if line == "":  # end of input
            self.enabled = False
            return None
        key = line.strip().lower()
        return {"": "start", "s": "start", "q": "stop-all"}.get(key)


class MavlinkTrigger:
    """Triggers from the link's MAV_CMD_USER_1 handler (see :class:`FlyMavlinkLink`)."""

    def __init__(self, link, runner: FlyRunner):
        self.link = link
        self.queue: deque = deque()
        self.runner = runner
        link.trigger_handler = self._handle

    def _handle(self, param1: float, src) -> int:
        if param1 == 1.0:
            if self.runner.running:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self.queue.append("start")
            return mavlink.MAV_RESULT_ACCEPTED
        if param1 == 0.0:
            self.queue.append("stop")
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_DENIED

    def poll(self) -> str | None:
        return self.queue.popleft() if self.queue else None


class _PausableLink:
    """The link the executor sees: lost while a camera is lost, so that the executor pauses the sweep (and stops
    its dwell clock) exactly as it does for a lost gimbal link."""

    def __init__(self, link):
        self._link = link
        self.camera_reason: str | None = None

    @property
    def lost_reason(self):
        return self.camera_reason or self._link.lost_reason

    def __getattr__(self, name):
        return getattr(self._link, name)


# --- the runner -------------------------------------------------------------------------------------------------

class _FlightObserver(RunObserver):
    """What a flight does around each frame of the run loop: the cameras' state (a lost camera pauses the sweep,
    and the first frame back is stepped still paused so the dwell clock moves past the outage), progress, the bag
    (and, in the ROS 2 node, the publishers)."""

    def __init__(self, runner: FlyRunner):
        self.r = runner
        self._resuming = False

    def before_step(self, frame) -> None:
        r = self.r
        r._camera_state()
        r._stamp = frame.stamp_s
        if r._resume_pending:
            r.link.camera_reason = "frames just returned"
            r._resume_pending = False
            self._resuming = True
        if r.progress is not None:
            r.progress(frame.stamp_s)

    def on_step(self, frame, out) -> None:
        r = self.r
        r._record(frame, out)
        if self._resuming:
            r.link.camera_reason = None
            self._resuming = False

    def on_no_frame(self) -> None:
        self.r._camera_state()
        if not getattr(self.r.rig.source, "finished", False):
            time.sleep(0.002)




class FlyRunner:
    """Runs inspections on triggers over a prepared rig and shuts it down cleanly (see the module docstring).

    Args:
        cfg: the drone configuration.
        rig: the prepared rig (:func:`~microinspect.fly.readiness.prepare_rig` / ``prepare_dry_rig``).
        out_dir: the session folder: ``inspection_NNN/`` (the simulator's run-folder layout, without ground truth),
            ``flight.mcap`` (with ``record``), ``session.jsonl`` (events), ``readiness.json``, ``summary.json``.
        triggers: objects with ``poll() -> "start" | "stop" | "stop-all" | None``.
        auto_start: start the first inspection without a trigger (the dry run).
        max_inspections: stop after this many inspections (None: until 'q' or Ctrl-C).
        readiness: the readiness table, written to ``readiness.json``.
        idle_sleep_s: how long to wait between polls while idle (wall clock).
        echo: called with each session event as one line (the command prints them), or None.
    """

    def __init__(self, cfg: FlyConfig, rig, out_dir, *, triggers=(), auto_start: bool = False,
                 max_inspections: int | None = None, readiness=None, idle_sleep_s: float = 0.02,
                 echo=None):
        self.cfg = getattr(rig, "config", None) or cfg  # a dry run flies with its dry_run.pipeline applied
        self.rig = rig
        self.out = Path(out_dir)
        self.triggers = list(triggers)
        self.auto_start = auto_start
        self.max_inspections = max_inspections if max_inspections is not None else cfg.max_inspections
        self.readiness = readiness
        self.idle_sleep_s = float(idle_sleep_s)
        self.echo = echo or (lambda s: None)
        self.progress = None  # called with each navigation frame's stamp (s), e.g. a progress bar's update
        self.link = _PausableLink(rig.link)
        self.session_events: list[dict] = []
        self.inspections: list[dict] = []
        self.ex: SweepExecutor | None = None
        self.recorder = None
        self.stopped: str | None = None
        self.writing: int | None = None  # the index of the inspection whose folder is being written
        self.signal_name: str | None = None  # "SIGINT" or "SIGTERM" once one of them stopped the session
        self.shutdown_info: dict = {}
        self._camera_lost: str | None = None
        self._resume_pending = False
        self._stamp = 0.0
        self._ins: dict = {}
        self._pending_action: str | None = None
        # The gimbal's zero-offset: the calibration file's, then each inspection's online estimate carried to
        # the next (refine.enabled), so a drift measured once keeps being corrected for the rest of the flight.
        self.zero_offset = self._calibration_zero_offset()
        self.plan = None  # an earlier run's first partition (pipeline.plan_from.load_plan) for every inspection

    @property
    def running(self) -> bool:
        return self.ex is not None

    # --- events -------------------------------------------------------------------------------------------------
    def _event(self, kind: str, message: str, level=logging.INFO) -> None:
        ev = {"t": round(self._stamp, 4), "wall": round(time.time(), 3), "kind": kind, "message": message}
        self.session_events.append(ev)
        log.log(level, "%s: %s", kind, message)
        self.echo(f"[{kind}] {message}")
        if self.ex is not None and kind.startswith("camera"):
            self.ex.events.append(Event(self._stamp, kind, message))

    # --- recording ----------------------------------------------------------------------------------------------
    def _open_recorder(self) -> None:
        if not self.cfg.record:
            return
        from microinspect.io.bag_writer import BagRecorder
        from microinspect.io.topics import META_CALIBRATION, META_CONFIG, META_SCENE

        meta = {META_CONFIG: self.cfg.pipeline.model_dump_json(),
                META_CALIBRATION: json.dumps(self.rig.model.to_dict())}
        if self.rig.sim is not None:  # the simulated scene's colour range, for a replay's colour segmentor
            scene = self.rig.sim.env.scene
            meta[META_SCENE] = json.dumps(scene.record())
        compress = self.cfg.record_compress
        self.recorder = BagRecorder(self.out / "flight.mcap", nav_intrinsics=self.rig.model.K_nav,
                                    ins_intrinsics=self.rig.model.K_ins, custom_data=meta, compress=compress,
                                    ins_compression="png" if compress else None, model=self.rig.model)

    def _record(self, frame, out) -> None:
        """One stepped frame into the flight's bag (when recording)."""
        if self.recorder is not None:
            record_step(self.recorder, self.rig.link, self.ex, frame, out)

    # --- inspections --------------------------------------------------------------------------------------------
    def _calibration_zero_offset(self):
        path = self.cfg.calibration_path
        if self.rig.sim is not None or not path:
            return None
        from microinspect.io.calibration_file import (
            load_calibration,
            zero_offset_from_file,
        )

        doc = load_calibration(path)[1]
        return zero_offset_from_file(doc) if doc.gimbal_zero_offset_deg is not None else None

    def _start(self, why: str) -> None:
        r = self.rig
        planner = None
        if self.plan is not None:  # --plan-from: the first sweep flies the earlier run's windows, re-found
            from microinspect.pipeline.plan_from import make_planner

            planner = make_planner(self.plan)
        self.ex = build_executor(r.model, self.cfg.pipeline, r.segmentor, r.tracker, self.link,
                                 r.source.capture_inspection, r.detector, zero_offset=self.zero_offset, planner=planner)
        holder = getattr(r.source, "roi_holder", None)
        if holder is not None:
            holder["fn"] = self._surface_roi
        index = len(self.inspections)
        header = {"source": "fly" + (" --dry-run" if self.rig.sim else ""), "inspection": index, "trigger": why,
                  "feedback": self.cfg.pipeline.feedback, "components": registry.components_summary(self.cfg.pipeline)}
        folder = RunRecord(self.out / f"inspection_{index:03d}", header=header)
        folder.on_start(self.ex)
        self._ins = {"index": index, "trigger": why, "record": folder, "path_uv": folder.path_uv}
        self._event("inspection_start", f"inspection {index} started ({why})")

    def _surface_roi(self):
        """Where depth is needed: the whole frame while acquiring, else the partition's windows grown by a
        quarter of their extent (the surface moves between frames; the tracker's offset is not known yet)."""
        ex = self.ex
        if ex is None or ex.phase is not Phase.VISIT or not ex.tasks:
            return None
        x0 = min(t.window.x0 for t in ex.tasks)
        y0 = min(t.window.y0 for t in ex.tasks)
        x1 = max(t.window.x1 for t in ex.tasks)
        y1 = max(t.window.y1 for t in ex.tasks)
        gx, gy = (x1 - x0) // 4 + 8, (y1 - y0) // 4 + 8
        K = self.rig.model.K_nav
        return (max(0, x0 - gx), max(0, y0 - gy), min(K.width, x1 + gx), min(K.height, y1 + gy))

    def _finish(self, status: str) -> None:
        ex, ins = self.ex, self._ins
        self.ex = None
        holder = getattr(self.rig.source, "roi_holder", None)
        if holder is not None:
            holder["fn"] = None
        if ex.estimator is not None and ex.estimator.n_accepted:
            self.zero_offset = ex.estimator.offset
        folder: RunRecord = ins["record"]
        # Writing the folder (captures, mosaic, report) takes seconds, tens of them on a busy computer: said
        # first, so that whoever waits on the session (a ROS 2 status listener, the lockstep simulator) knows.
        self.writing = ins["index"]
        self._event("inspection_writing", f"inspection {ins['index']} {status}: writing its folder {folder.out}")
        try:
            folder.on_end(RunOutcome())
            summary = folder.summary(extra={"status": status, "frames": folder.frames, "zero_offset_deg": None
                                            if self.zero_offset is None else self.zero_offset.to_dict()},
                                     now_s=self._stamp)
            doc = summary.to_json()
            folder.finish(doc, model=self.rig.model, method="flown", on_written=[attach_report])
        finally:
            self.writing = None
        doc["folder"] = str(folder.out)
        self.inspections.append(doc)
        self._event("inspection_end", f"inspection {ins['index']} {status}: {summary.captures} captures, "
                                      f"{summary.windows_planned} windows, folder {folder.out}")
        # The inspection's frames, images and arrays are garbage now: hand the freed heap back before the next one
        # (a drone flies inspection after inspection in one process; glibc would keep the pages).
        self._ins = {}
        del ex, ins, folder
        release_freed_memory()

    # --- the loop -----------------------------------------------------------------------------------------------
    def _poll_triggers(self) -> str | None:
        for t in self.triggers:
            action = t.poll()
            if action is not None:
                return action
        return None

    def _camera_state(self) -> None:
        reason = getattr(self.rig.source, "lost_reason", None)
        if reason and not self._camera_lost:
            self._camera_lost = reason
            self._event("camera_lost", f"{reason}; sweep paused" if self.running else reason, logging.WARNING)
        elif not reason and self._camera_lost:
            self._event("camera_back", "frames are back" + ("; sweep resumes" if self.running else ""))
            self._camera_lost = None
            self._resume_pending = self.running  # the sweep's first frame back is stepped as still paused
        self.link.camera_reason = self._camera_lost

    def _loop(self) -> None:
        src = self.rig.source
        if self.auto_start:
            self._start("automatic (dry run)")
        while True:
            action = self._poll_triggers()
            if action == "stop-all":
                self.stopped = "quit"
                if self.running:
                    self._finish("stopped")
                return
            if action == "stop" and self.running:
                self._finish("stopped by trigger")
            elif action == "start":
                if self.running:
                    self._event("trigger_ignored", "a sweep is already running")
                else:
                    self._start("trigger")
            if not self.running:
                if self.max_inspections is not None and len(self.inspections) >= self.max_inspections:
                    self.stopped = "done"
                    return
                self._camera_state()
                poll = getattr(self.rig.link, "poll", None)
                if callable(poll):
                    poll()  # heartbeats and triggers while idle
                if getattr(src, "finished", False):
                    self.stopped = "source ended"
                    return
                time.sleep(self.idle_sleep_s)
                continue
            self._pending_action = None
            outcome = run(src, self.ex, [self._ins["record"], _FlightObserver(self)], stop=self._between_frames)
            if outcome.ended is Ended.DONE:
                self._finish("done")
            elif outcome.ended is Ended.SOURCE_ENDED:
                self.stopped = "source ended"
                self._finish("source ended")
                return
            elif self._pending_action == "stop-all":
                self.stopped = "quit"
                self._finish("stopped")
                return
            elif self._pending_action == "stop":
                self._finish("stopped by trigger")

    def _between_frames(self) -> bool:
        """The run loop's ``stop``: the triggers, polled before every frame; True for a stop (kept for the loop)."""
        action = self._poll_triggers()
        if action == "start":
            self._event("trigger_ignored", "a sweep is already running")
            return False
        if action in ("stop", "stop-all"):
            self._pending_action = action
            return True
        return False

    def run(self) -> dict:
        """Run until the inspections are done, 'q', Ctrl-C (or SIGTERM) or an exception; always shut down cleanly.

        Returns:
            the session summary (also written to ``summary.json``): ``stopped`` ("done", "quit", "interrupted",
            "source ended"), the inspections' summaries, and what the shutdown did.

        Raises:
            whatever the pipeline raised, after the shutdown.
        """
        self.out.mkdir(parents=True, exist_ok=True)
        error = None
        in_main = threading.current_thread() is threading.main_thread()
        # SIGTERM (systemd's stop, a kill) shuts down like Ctrl-C.
        old_term = signal.signal(signal.SIGTERM, self._terminate) if in_main else None
        # Ctrl-C raises KeyboardInterrupt whatever the process inherited (an ignored SIGINT would run to the end).
        old_int = signal.signal(signal.SIGINT, signal.default_int_handler) if in_main else None
        try:
            self._open_recorder()
            self._event("ready", "waiting for a trigger" if not self.auto_start else "starting (dry run)")
            self._loop()
        except KeyboardInterrupt:
            self.stopped = "interrupted"
            self.signal_name = self.signal_name or "SIGINT"
            self._event("interrupted", f"{'Ctrl-C' if self.signal_name == 'SIGINT' else self.signal_name}: "
                        "shutting down", logging.WARNING)
        except BaseException as e:  # noqa: BLE001 - shut down on anything, then re-raise it
            self.stopped = "error"
            error = e
            self._event("error", f"{type(e).__name__}: {e}", logging.ERROR)
        finally:
            try:
                self._shutdown()
            finally:
                if old_term is not None:
                    signal.signal(signal.SIGTERM, old_term)
                if old_int is not None:
                    signal.signal(signal.SIGINT, old_int)
        if error is not None:
            raise error
        return self.summary()

    def _terminate(self, signum, frame):
        self.signal_name = signal.Signals(signum).name
        raise KeyboardInterrupt

    @property
    def exit_code(self) -> int:
        """The shell's 128 + signal number for the signal that stopped the session (0 when none did)."""
        return 0 if self.signal_name is None else 128 + int(getattr(signal, self.signal_name))

    def _shutdown(self) -> None:
        """Write the running inspection, neutral + release the gimbal, close cameras, flush the bag."""
        in_main = threading.current_thread() is threading.main_thread()
        # A second Ctrl-C (or a SIGTERM) must not cut the shutdown short.
        old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
        try:
            if self.ex is not None:
                try:
                    self._finish(self.stopped or "stopped")
                except Exception as e:  # noqa: BLE001 - the gimbal must still go to neutral
                    log.error("writing the interrupted inspection: %s", e)
            self.shutdown_info = self.rig.close(neutral=True)
            self._event("shutdown", "gimbal to neutral, control released, cameras closed"
                        + (f" ({self.shutdown_info})" if self.shutdown_info else ""))
            if self.recorder is not None:
                try:
                    self.recorder.close()
                except Exception as e:  # noqa: BLE001
                    log.error("closing the bag: %s", e)
            self._write_session()
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)

    def summary(self) -> dict:
        return {
            "microinspect_version": __version__, "dry_run": self.rig.sim is not None, "stopped": self.stopped,
            "interrupted": self.signal_name,
            "inspections": [{k: v for k, v in s.items() if k != "events"} for s in self.inspections],
            "shutdown": self.shutdown_info,
            "bag": str(self.recorder.path) if self.recorder is not None else None,
        }

    def _write_session(self) -> None:
        try:
            with (self.out / "session.jsonl").open("w") as f:
                for ev in self.session_events:
                    f.write(json.dumps(ev) + "\n")
            if self.readiness is not None:
                write_json_atomic(self.out / "readiness.json", self.readiness.to_json(), indent=1)
            write_json_atomic(self.out / "summary.json", self.summary(), indent=1, default=str)
        except Exception as e:  # noqa: BLE001
            log.error("writing the session files: %s", e)
