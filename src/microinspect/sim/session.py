"""A whole inspection in the simulator: the pipeline's own code against the simulator's Protocol implementations.

The sweep executor (:mod:`microinspect.pipeline.sweep`) sees only what a drone would give it: navigation frames
(:class:`SimFrameSource`), the gimbal link (:class:`SimLink`: in-process, or MAVLink through
:mod:`microinspect.sim.mavlink_endpoint`), inspection frames on request, and a calibration. It runs in the one run
loop (:func:`microinspect.pipeline.run.run`), once per :class:`Phase`, and the run folder is the one run record
(:class:`~microinspect.pipeline.record.RunRecord`). Beside it, and never seen by it, the ground truth
(:class:`~microinspect.sim.scoring.GroundTruth`, an observer of the loop) scores the run.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microinspect.errors import ConfigError, InputError
from microinspect.geometry.kinematics import KinematicModel
from microinspect.gimbal.correction import CorrectedGimbalLink
from microinspect.interfaces import InspectionFrame, NavFrame, registry
from microinspect.interfaces.config import PipelineConfig
from microinspect.interfaces.values import ZeroOffset
from microinspect.interfaces.values import deg_or_none as _deg
from microinspect.perception.presets import tuned_for_scene
from microinspect.pipeline.record import RunRecord, nanmean
from microinspect.pipeline.record import overview_image as record_overview
from microinspect.pipeline.run import RunObserver, run
from microinspect.pipeline.sweep import CaptureRecord, StepOutput, SweepExecutor, build_executor
from microinspect.sim.config import DisturbanceConfig, SimConfig
from microinspect.sim.days import write_truth
from microinspect.sim.env import SimEnv
from microinspect.sim.scoring import CaptureTruth, GroundTruth

log = logging.getLogger("microinspect.run")

@dataclass(frozen=True)
class RunSpec:
    """What to run.

    Attributes:
        scene: tree, car or trap.
        gps_noise_m: GPS noise sigma per axis (the paper's noise study).
        seed: noise seed; the same spec and seed give the same run.
        disturbances: timed forces (the paper's is ``DisturbanceConfig((-50, -100, 0), "nav", start_s)``).
        pipeline: the pipeline configuration (feedback, partitioning, dwell, components).
        gimbal: "inproc" (a Python object) or "mavlink" (UDP to the simulator's MAVLink endpoint).
        mavlink_profile: which autopilot's gimbal manager the endpoint plays with ``gimbal="mavlink"``: "px4" or
            "ardupilot" (the client reads it from the heartbeat).
        calibration: the kinematic model the pipeline uses; None for the simulator's true model.
        nav_rate_hz: navigation camera rate.
        max_time_s: simulated time after which the run stops even if the sweeps have not finished.
        exposure_s, blur_px: a capture is sharp when the scene's image (at the window's target point and the
            frame's corners) moves less than blur_px inspection pixels within exposure_s: the camera's rotation
            relative to the line of sight, plus the parallax of its translation.
        sim: extra SimConfig fields (e.g. ``{"gimbal": {...}}`` for non-idealities).
        zero_offset_deg: (pan, tilt) drift of the gimbal's zero reference since calibration (the paper's "up to
            1.3 deg between power cycles"): injected in the simulated gimbal, unknown to the calibration (with
            ``calibration=None``, the true model of the power cycle before the drift).
        ins_hfov_deg: the inspection camera's field of view (zoom) for the inspection.
        register_hfov_deg: when set, a first sweep at this wider zoom registers captures and estimates the
            zero-offset (``pipeline.refine`` should be enabled), then the camera zooms to ``ins_hfov_deg`` and the
            inspection proper starts, with the estimate applied. Coverage and errors score the inspection proper.
        register_captures: accepted registrations after which the wide-zoom phase ends (or its sweep finishes).
        calibration_zero_offset_deg: the (pan, tilt) zero-offset the calibration file carries
            (``gimbal_zero_offset_deg``, e.g. from ``microinspect calibrate refine``), applied from the start.
        day: the scene's day (:mod:`microinspect.sim.days`): 0 is the scene as built; day N has its
            micro-targets changed and the drone starting from another pose.
        plan_from: a previous run folder whose windows the first sweep flies again, re-found in the navigation
            view by registration against that run's partition frame (:mod:`microinspect.pipeline.plan_from`).
    """

    scene: str = "tree"
    gps_noise_m: float = 0.0
    seed: int = 0
    disturbances: tuple[DisturbanceConfig, ...] = ()
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    gimbal: str = "inproc"
    mavlink_profile: str = "px4"
    calibration: KinematicModel | None = None
    nav_rate_hz: float = 15.0
    max_time_s: float = 240.0
    exposure_s: float = 0.01
    blur_px: float = 2.0
    sim: dict = field(default_factory=dict)
    zero_offset_deg: tuple[float, float] = (0.0, 0.0)
    ins_hfov_deg: float = 12.0
    register_hfov_deg: float | None = None
    register_captures: int = 8
    calibration_zero_offset_deg: tuple[float, float] | None = None
    day: int = 0
    plan_from: str | None = None

    def __post_init__(self):
        if self.gimbal not in ("inproc", "mavlink"):
            raise ConfigError(f"gimbal link: expected 'inproc' or 'mavlink', got {self.gimbal!r}")
        if self.mavlink_profile not in ("px4", "ardupilot"):
            raise ConfigError(f"mavlink profile: expected 'px4' or 'ardupilot', got {self.mavlink_profile!r}")
        if not (math.isfinite(self.max_time_s) and self.max_time_s > 0):  # (inf: the progress bar's total)
            raise InputError(f"max_time_s (--max-time): expected simulated seconds > 0, got {self.max_time_s}")
        if not (math.isfinite(self.gps_noise_m) and 0.0 <= self.gps_noise_m <= 10.0):
            raise InputError(f"--gps-noise: expected a GPS noise sigma of 0 to 10 m (a finite number), got "
                             f"{self.gps_noise_m}")
        if len(self.zero_offset_deg) != 2 or not all(abs(float(v)) <= 10 for v in self.zero_offset_deg):
            raise InputError(f"zero_offset_deg: expected (pan, tilt) of at most 10 deg each, got {self.zero_offset_deg}")
        for name, option in (("ins_hfov_deg", "--ins-hfov"), ("register_hfov_deg", "--register-hfov")):
            v = getattr(self, name)
            if v is not None and not 1.0 <= float(v) <= 90.0:
                raise InputError(f"{name} ({option}): expected 1..90 degrees, got {v}")
        if self.register_hfov_deg is not None and not self.pipeline.refine.enabled:
            raise ConfigError("register_hfov_deg needs refinement: set pipeline refine.enabled true "
                              "(or drop the registration zoom)")


@dataclass
class RunResult:
    """A finished run: the summary (what summary.json holds), the capture records and their truth."""

    summary: dict
    captures: list[CaptureRecord]
    truth: list[CaptureTruth]
    events: list
    traces: dict = field(default_factory=dict)
    out_dir: Path | None = None
    model: KinematicModel | None = None  # the kinematic model the pipeline used (at the final zoom)


@dataclass(frozen=True, eq=False)
class RecordContext:
    """What a recorder may read beside the ``record(step_output, observation)`` hook's arguments.

    A ``record`` callable with a ``bind(context)`` method is given this once, before the first frame. Read the
    gimbal through ``link`` (``state_at(stamp_s)``, ``attitude_at(stamp_s)``, ``last_setpoint``): those are what
    the pipeline used at that frame. ``env`` is the simulator, for ground truth only (the pipeline never sees it).
    ``endpoint`` is the simulator's MAVLink endpoint with ``gimbal="mavlink"`` (None in-process), for fault
    injection (``endpoint.pause(seconds)``: a link outage); ``source`` the run's frame source, for the same
    (``source.stall_nav(seconds)``: a navigation camera that delivers nothing).
    """

    spec: RunSpec
    env: SimEnv
    executor: SweepExecutor
    link: object
    model: KinematicModel
    endpoint: object = None
    source: SimFrameSource | None = None


def free_udp_port() -> int:
    """A free UDP port on 127.0.0.1 (for the simulator's MAVLink endpoint and its client)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class SimLink:
    """The gimbal link the pipeline uses, and the simulator side that steps with it.

    In-process: the link reads and commands a :class:`~microinspect.sim.backend.SimGimbalBackend`. MAVLink: the
    simulator's endpoint serves the same backend over UDP on 127.0.0.1 (sending to the client's port, as PX4
    SITL does) and the pipeline's MAVLink client talks to it, in lockstep with simulated time.
    """

    def __init__(self, spec: RunSpec, env: SimEnv):
        from microinspect.sim.backend import SimGimbalBackend

        self.backend = SimGimbalBackend(env)
        self.endpoint = None
        if spec.gimbal == "mavlink":
            from microinspect.sim.mavlink_endpoint import SimMavlinkEndpoint

            port = free_udp_port()
            self.endpoint = SimMavlinkEndpoint(self.backend, f"udpout:127.0.0.1:{port}", profile=spec.mavlink_profile)
        self._driver = self.endpoint or self.backend
        self.link = None

    def reset(self, seed: int):
        obs = self._driver.reset(seed)
        if self.endpoint is None:
            self.link = registry.create("gimbal", "inproc", backend=self.backend, clock=self.backend.now_s)
        else:
            port = self.endpoint.url.rsplit(":", 1)[1]
            self.link = registry.create("gimbal", "mavlink", url=f"udpin:127.0.0.1:{port}", clock=self.endpoint.now_s,
                                        pump=self.endpoint.pump, connect_timeout_s=5.0)
        return obs

    def step(self):
        return self._driver.step()

    def message_counts(self) -> dict | None:
        """Messages each side of a MAVLink run received, by type, with the ignored and unparseable ones; None
        in-process."""
        if self.endpoint is None:
            return None
        return {"client": dict(sorted(self.link.counts.items())),
                "client_wire": dict(sorted(self.link.wire_counts.items())),
                "endpoint": dict(sorted(self.endpoint.counts.items())),
                "endpoint_wire": dict(sorted(self.endpoint._reader.counts.items())),
                "profile": self.endpoint.profile}

    def close(self) -> None:
        try:
            if self.link is not None:
                if self.endpoint is not None:
                    self.link.close(pump=self.endpoint.pump)  # the endpoint must answer the release
                else:
                    self.link.close()
        finally:
            if self.endpoint is not None:
                self.endpoint.close()


class SimFrameSource:
    """The simulator as the run loop's :class:`~microinspect.interfaces.FrameSource`: each ``next_nav`` steps the
    simulation (with its gimbal, in lockstep) to the next navigation frame. It has ``finished`` when the simulated
    time reaches ``max_time_s`` or the drone collided (``collided``); ``last_obs`` is the observation of the last
    step (for recorders and ground truth)."""

    def __init__(self, env: SimEnv, link: SimLink, first_obs, *, max_time_s: float,
                 progress: Callable[[float, float], None] | None = None):
        self.env, self.link = env, link
        self.max_time_s = float(max_time_s)
        self.progress = progress
        self.last_obs = first_obs
        self._pending = first_obs
        self.collided = False
        self._finished = False
        self._stall_until_s = -math.inf
        self.stalled_nav_frames = 0

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def lost_reason(self) -> str | None:
        return "the simulated drone collided" if self.collided else None

    def again(self) -> None:
        """Deliver the last navigation frame once more (the first frame of the next phase is the frame the last
        phase ended on)."""
        self._pending = self.last_obs
        self._finished = self.collided

    def stall_nav(self, duration_s: float) -> None:
        """From now, for ``duration_s`` simulated seconds, deliver no navigation frame (the simulation goes on and
        ``next_nav`` returns None where a frame was due, as a stalled camera driver does)."""
        self._stall_until_s = self.env.t_s + float(duration_s)

    def next_nav(self) -> NavFrame | None:
        while True:
            if self._pending is not None:
                obs, self._pending = self._pending, None
            else:
                obs = self.link.step()
                if obs.collision:
                    self.collided = self._finished = True
                    log.warning("collision at t=%.2f s: %s", obs.t_s, obs.info.get("contacts"))
                    return None
                if self.progress is not None:
                    self.progress(self.env.t_s, self.max_time_s)
            self.last_obs = obs
            if self.env.t_s >= self.max_time_s:
                self._finished = True
                return None
            if obs.nav is not None:
                if self.env.t_s < self._stall_until_s:
                    self.stalled_nav_frames += 1
                    return None
                return obs.nav

    def capture_inspection(self) -> InspectionFrame:
        return InspectionFrame(self.env.render_inspection(), self.env.t_s)

    def close(self) -> None:
        return None


class _RecordHook(RunObserver):
    """A ``record(step_output, observation)`` callable as an observer (bound to the run's context first)."""

    def __init__(self, record, source: SimFrameSource, context: RecordContext):
        self.record, self.source = record, source
        bind = getattr(record, "bind", None)  # a recorder that wants the run's context
        if callable(bind):
            bind(context)

    def on_step(self, frame, out: StepOutput) -> None:
        self.record(out, self.source.last_obs)


@dataclass
class Phase:
    """One phase of a simulated inspection: what the executor runs with, and when the phase ends.

    The wide-then-zoom registration (``register_hfov_deg``) is two phases: registration at the wide zoom until
    enough zero-offset measurements were accepted, then the inspection proper at the inspection zoom, with the
    estimate applied. A plain run is the inspection phase alone.
    """

    name: str
    pipeline: PipelineConfig
    until: Callable[[SweepExecutor], bool] | None = None
    hfov_deg: float | None = None  # zoom to this field of view before the phase starts


def run_phases(spec: RunSpec) -> list[Phase]:
    """The phases ``spec`` asks for, in order."""
    if spec.register_hfov_deg is None:
        return [Phase("inspection", spec.pipeline)]
    no_refine = spec.pipeline.model_copy(update={"refine": spec.pipeline.refine.model_copy(update={"enabled": False})})
    return [Phase("registration", spec.pipeline, until=lambda ex: ex.estimator.n_accepted >= spec.register_captures),
            Phase("inspection", no_refine, hfov_deg=spec.ins_hfov_deg)]


def run_inspection(spec: RunSpec, out_dir=None, *, progress: Callable[[float, float], None] | None = None,
                   record: Callable[[StepOutput, object], None] | None = None,
                   stop: Callable[[], bool] | None = None,
                   prepare: Callable[[], None] | None = None) -> RunResult:
    """Run one inspection in the simulator and score it against ground truth.

    Args:
        spec: what to run.
        out_dir: the run folder to write (:class:`~microinspect.pipeline.record.RunRecord`: captures and events as
            they happen, the summary at the end, ``traces.json`` with the ground truth); None writes nothing.
        progress: called with (simulated seconds so far, max_time_s) after every physics step.
        record: called with (step output, observation) after every navigation frame (recorders); if it has a
            ``bind`` method, that is called once with a :class:`RecordContext` before the first frame.
        stop: polled before every frame; when it returns true the run ends there and its folder is finished with
            ``"finished": false`` (a :class:`~microinspect.io.run_folder.GracefulStop` after SIGINT/SIGTERM;
            its ``signal_name``, when it has one, is recorded as ``"interrupted"``).
        prepare: called once every input has been checked (the calibration against the cameras, the components,
            the plan), before ``out_dir`` is first written: a CLI makes or empties its folder there.
    """
    env = SimEnv(sim_config(spec))
    link = None
    folder = None
    try:
        link = SimLink(spec, env)
        obs = link.reset(spec.seed)
        if spec.calibration is not None:
            model = spec.calibration
            _check_sizes(model, env)
        else:  # the true model of the power cycle before the zero reference drifted by spec.zero_offset_deg
            yaw, roll, pitch = env.gimbal_params.zero_offset_rad
            dp, dt = (math.radians(v) for v in spec.zero_offset_deg)
            model = env.true_model(zero_offset_rad=(yaw - dp, roll, pitch - dt))
        tuned = tuned_for_scene(spec.pipeline, env.scene)
        segmentor, tracker, detector = registry.make_components(tuned)
        header = _header(spec, env, tuned)
        offset = None if spec.calibration_zero_offset_deg is None else ZeroOffset.from_deg(
            *spec.calibration_zero_offset_deg)
        source = SimFrameSource(env, link, obs, max_time_s=spec.max_time_s, progress=progress)
        planner = None
        if spec.plan_from is not None:  # the first sweep flies an earlier run's windows, re-found here
            from microinspect.pipeline.plan_from import load_plan, make_planner

            planner = make_planner(load_plan(spec.plan_from))
        phases = run_phases(spec)
        executors: list[SweepExecutor] = []
        truths: list[GroundTruth] = []
        if prepare is not None:
            prepare()
        folder = RunRecord(out_dir, header=header, capture_extra=lambda rec: truths[-1].capture_doc(rec))
        registration = None
        for k, phase in enumerate(phases):
            last = k == len(phases) - 1
            if phase.hfov_deg is not None:
                model = KinematicModel(model.K_nav, env.set_inspection_hfov(phase.hfov_deg), model.G_T_N,
                                       model.Gt_t_G, model.C_T_Gt)
                source.again()
            ex = build_executor(model, phase.pipeline, segmentor, tracker,
                               executors[-1].link if executors else link.link, source.capture_inspection, detector,
                               keep_images=last, zero_offset=executors[-1].link.offset if executors else offset,
                               planner=planner if last else None)
            truth = GroundTruth(env, blur_px=spec.blur_px, exposure_s=spec.exposure_s)
            truths.append(truth)
            observers: list[RunObserver] = [truth]
            if last:
                if record is not None:
                    raw_link = getattr(ex.link, "inner", ex.link)  # as the gimbal reported, before the correction
                    observers.append(_RecordHook(record, source, RecordContext(spec=spec, env=env, executor=ex,
                                                                               link=raw_link, model=model,
                                                                               endpoint=link.endpoint,
                                                                               source=source)))
                observers.append(folder)
            until = None if phase.until is None else (lambda ex=ex, phase=phase: phase.until(ex))
            if not source.finished and not (stop is not None and stop()):
                run(source, ex, observers, stop=stop, until=until)
            executors.append(ex)
            if not last:  # the registration phase's own figures
                registration = {"hfov_deg": spec.register_hfov_deg, "captures": len(ex.captures),
                                "accepted": ex.estimator.n_accepted, "rejected": ex.estimator.n_rejected,
                                "time_s": round(env.t_s, 3), "offset_deg": ex.link.offset.to_dict(),
                                "true_error_mean_deg": _deg(nanmean([c.true_error_rad for c in truth.capture_truth]))}
        mavlink_counts = link.message_counts()
        link.close()
        link = None
        interrupted = stop is not None and stop()
        extra = {**truth.summary(ex), "zero_offset": _zero_offset_summary(spec, executors),
                 "collisions": int(source.collided), "estimator": env.estimator_stats(), "sim_time_s": round(env.t_s, 3)}
        if mavlink_counts is not None:  # what each side received, ignored or could not parse
            extra["mavlink"] = mavlink_counts
        extra["interrupted"] = (getattr(stop, "signal_name", None) or "stopped") if interrupted else None
        if registration is not None:
            extra["registration_phase"] = registration
        if spec.day or spec.plan_from:  # (absent otherwise: a day-0 run's summary is what it always was)
            extra["day"] = spec.day
            extra["plan_from"] = None if spec.plan_from is None else str(spec.plan_from)
            if spec.plan_from is not None:  # what became of it: the windows re-found, or a fresh partition
                ev = next((e for x in executors for e in x.events if e.kind in ("plan_from", "plan_from_failed")),
                          None)
                extra["plan_from_result"] = None if ev is None else {"kind": ev.kind, "message": ev.message}
        folder.ex = folder.ex or ex  # (a run stopped before its last phase began)
        summary = folder.summary(extra=extra, now_s=env.t_s)
        if interrupted:
            summary.finished = False
        doc = summary.to_json()
        traces = truth.traces()
        result = RunResult(doc, ex.captures, truth.capture_truth, ex.events, traces=traces, model=model)
        if out_dir is not None:
            from microinspect.report import attach_report

            write_truth(out_dir, truth)  # truth.json: the day's micro-targets and the true partition poses
            method = "simulator-truth" if spec.calibration is None else "given"
            result.out_dir = folder.finish(doc, model=model, executors=executors, method=method,
                                           overview=overview_image(ex, truth) if truth.partitions else None,
                                           files={"traces.json": traces}, on_written=[attach_report])
        return result
    finally:
        if link is not None:
            link.close()
        if folder is not None:
            folder.close()
        env.close()


def _header(spec: RunSpec, env: SimEnv, tuned: PipelineConfig) -> dict:
    """What a simulated run is: the first keys of its summary (provisional and final)."""
    return {"scene": spec.scene, "scene_seed": env.config.scene_seed, "seed": spec.seed, "gps_noise_m": spec.gps_noise_m,
            "smallest_target": env.scene.smallest_target(), "feedback": spec.pipeline.feedback,
            "gimbal_link": spec.gimbal, "components": registry.components_summary(tuned),
            "disturbances": [d.model_dump(mode="json") for d in spec.disturbances],
            "calibration": "simulator truth" if spec.calibration is None else "given"}


def _check_sizes(model: KinematicModel, env: SimEnv) -> None:
    """A calibration made for other image sizes points the gimbal wrong by degrees: refuse it."""
    for what, K, K_cam in (("navigation", model.K_nav, env.K_nav), ("inspection", model.K_ins, env.K_ins)):
        if (K.width, K.height) != (K_cam.width, K_cam.height):
            raise ConfigError(f"the calibration's {what} intrinsics are {K.width}x{K.height} but the {what} camera "
                              f"delivers {K_cam.width}x{K_cam.height}; calibrate at the camera's resolution or "
                              "give the calibration of this camera")


def sim_config(spec: RunSpec) -> SimConfig:
    """The simulator configuration a run of ``spec`` is built with.

    Raises:
        ConfigError: a value the simulator refuses (an unknown scene, a negative seed, a rate out of range),
            naming the field: call it before a run folder is created or emptied.
    """
    return SimConfig.build(scene=spec.scene, gps_noise_m=spec.gps_noise_m, seed=spec.seed,
                           nav_rate_hz=spec.nav_rate_hz, disturbances=spec.disturbances, **_sim_overrides(spec))


def _sim_overrides(spec: RunSpec) -> dict:
    """The SimConfig fields of the spec: ``spec.sim`` plus the injected zero-offset drift and the zoom."""
    extra = {k: (dict(v) if isinstance(v, dict) else v) for k, v in spec.sim.items()}
    if spec.day:
        extra["day"] = spec.day
    dp, dt = spec.zero_offset_deg
    if dp or dt:
        g = dict(extra.get("gimbal", {}))
        y, r, p = g.get("zero_offset_deg", (0.0, 0.0, 0.0))
        g["zero_offset_deg"] = (y + dp, r, p + dt)
        extra["gimbal"] = g
    if spec.day:
        extra["day"] = spec.day
    hfov = spec.register_hfov_deg if spec.register_hfov_deg is not None else spec.ins_hfov_deg
    if hfov != 12.0:
        rnd = dict(extra.get("render", {}))
        rnd["ins_hfov_deg"] = hfov
        extra["render"] = rnd
    return extra


def _zero_offset_summary(spec: RunSpec, executors: list[SweepExecutor]) -> dict:
    ex = executors[-1]
    est = next((e.estimator for e in reversed(executors) if e.estimator is not None), None)
    link_off = ex.link.offset if isinstance(ex.link, CorrectedGimbalLink) else None
    out = {"injected_deg": {"pan": float(spec.zero_offset_deg[0]), "tilt": float(spec.zero_offset_deg[1])},
           "applied_deg": None if link_off is None else link_off.to_dict(), "refine": est is not None}
    if est is not None:
        out.update({"estimated_deg": est.offset.to_dict(), "sigma_deg": [round(float(v), 4) for v in est.sigma_deg],
                    "accepted": est.n_accepted, "rejected": est.n_rejected})
    return out


def overview_image(ex: SweepExecutor, truth: GroundTruth, scale: int = 2) -> np.ndarray:
    """The first partition's navigation view with its windows, the setpoint path (red) and the path the true
    inspection axis traced on the surface (green), as in the paper's coverage figure."""
    tr = truth.traces()
    paths = []
    for key, colour, width in (("target_uv0", (255, 0, 0), 3), ("axis_uv0", (0, 255, 0), 1)):
        uv = tr[key][tr["partition"] == 0] if len(tr["t"]) else np.zeros((0, 2))
        paths.append((uv, colour, width))
    return record_overview(truth.partitions[0]["rgb"], ex, None, scale=scale, paths=paths)
