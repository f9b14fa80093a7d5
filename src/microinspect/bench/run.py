"""``microinspect bench run``: where the wall time of a whole simulated inspection goes.

Each scene's inspection (:func:`microinspect.sim.session.run_inspection`, with its run folder written to a
temporary directory) runs once with timers around the existing calls, put in place for the bench only and
removed after it (:class:`SectionTimer`, :func:`profiled`): nothing in the run changes. A section's time is
*exclusive*: the time inside its calls minus the time of the other timed sections they called (the physics
step's section leaves out the navigation render it ends with), so the sections add up to the run's wall time and
the rest is the ``other`` row.

Sections:

* physics: ``mujoco`` (``mj_step``/``mj_forward``), ``controller``, ``estimator``, ``gimbal servo``,
  ``contacts`` and ``physics (rest)``: the rest of :meth:`SimEnv.step` in Python (reports, disturbances).
* render passes, by camera: ``render nav rgb+depth`` (one draw per navigation frame), ``render nav
  segmentation``, ``render inspection rgb`` (captures), ``render inspection depth`` (occlusion truth) and any
  other camera by its size; ``set-up``: building the world, the renderers' contexts and the components.
* perception: ``segmentation``, ``tracking``, ``detection``; ``partition``; ``registration``.
* ``pipeline step (rest)``: :meth:`SweepExecutor.step` less the above; ``ground truth``: the scoring beside the
  pipeline (coverage, pointing truth); ``writing``: the run folder on the loop's thread (handing each capture
  to the folder's writer thread, then the folder's finish and its report); ``other``: the rest (the gimbal link,
  the loop that drives the run).
* beside the loop, in parentheses under the table and not in its sums: ``(writer thread)``, the wall time the
  folder's writer thread spent encoding and writing the captures while the loop went on.

A reference case in the same process gives the navigation-only real-time factor at the run's frame rate (the
``nav15`` case of ``microinspect bench sim``), timed half before and half after the run so that both see the
same machine state as far as possible; the ratio run RTF / nav-only RTF is the share of a run's time that is
physics and navigation rendering. It is given on the wall clock and per CPU second of this process (the software
renderer's threads count), which other processes sharing the machine disturb less.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import click

from microinspect.bench import FiniteFloatRange
from microinspect.errors import InputError

SCENES = ("tree", "car", "trap")
#: Section order of the table (sections not seen in a run are left out).
ORDER = (
    "mujoco", "controller", "estimator", "gimbal servo", "contacts", "physics (rest)",
    "render nav rgb+depth", "render nav segmentation", "render inspection rgb", "render inspection depth",
    "segmentation", "tracking", "detection", "partition", "registration", "pipeline step (rest)",
    "ground truth", "writing", "set-up",
)
GROUPS = {
    "physics": ("mujoco", "controller", "estimator", "gimbal servo", "contacts", "physics (rest)"),
    "render": ("render nav rgb+depth", "render nav segmentation", "render inspection rgb",
               "render inspection depth"),
    "perception": ("segmentation", "tracking", "detection"),
}


class SectionTimer:
    """Exclusive wall time and call counts per named section, for nested timed calls in one thread.

    >>> t = SectionTimer()
    >>> f = t.wrap(lambda x: x + 1, "f")
    >>> f(1), t.calls["f"]
    (2, 1)
    """

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: Counter = Counter()
        self._stack: list[list] = []  # [section, seconds spent in timed callees]
        #: wall seconds and calls of work done on other threads beside the timed one (not in ``seconds``)
        self.beside: dict[str, float] = defaultdict(float)
        self.beside_calls: Counter = Counter()
        self._lock = threading.Lock()

    def wrap_beside(self, fn: Callable, section: str) -> Callable:
        """``fn``, called on another thread, timed under ``section`` of :attr:`beside`."""
        beside, calls, lock, clock = self.beside, self.beside_calls, self._lock, time.perf_counter

        def timed(*args, **kwargs):
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                with lock:
                    beside[section] += clock() - t0
                    calls[section] += 1

        timed.__wrapped__ = fn
        return timed

    def wrap(self, fn: Callable, section: str | Callable[..., str]) -> Callable:
        """``fn`` timed under ``section`` (a name, or a function of the call's arguments giving one)."""
        stack, seconds, calls, clock = self._stack, self.seconds, self.calls, time.perf_counter

        def timed(*args, **kwargs):
            name = section(*args, **kwargs) if callable(section) else section
            frame = [name, 0.0]
            stack.append(frame)
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = clock() - t0
                stack.pop()
                seconds[name] += dt - frame[1]
                calls[name] += 1
                if stack:
                    stack[-1][1] += dt

        timed.__wrapped__ = fn
        return timed


@contextlib.contextmanager
def _patched(patches: list[tuple[object, str, Callable]]) -> Iterator[None]:
    """Set ``owner.attr = value`` for each patch, and put the originals back on exit."""
    saved = []
    try:
        for owner, attr, value in patches:
            saved.append((owner, attr, owner.__dict__[attr] if isinstance(owner, type) else getattr(owner, attr)))
            setattr(owner, attr, value)
        yield
    finally:
        for owner, attr, old in reversed(saved):
            setattr(owner, attr, old)


def _render_section(label: str) -> Callable[..., str]:
    def name(renderer, *a, **k) -> str:
        which = getattr(renderer, "_bench_label", None)
        if which == "nav":
            return "render nav segmentation" if label == "seg" else "render nav rgb+depth"
        if which in ("ins", "ins_truth"):
            return "render inspection rgb" if label == "rgb" and which == "ins" else f"render inspection {label}"
        if which is None and renderer.width * 4 == 1280 and renderer.height * 4 == 720:
            return "render inspection depth"
        return f"render {which or f'{renderer.width}x{renderer.height}'} {label}"
    return name


@contextlib.contextmanager
def profiled(timer: SectionTimer) -> Iterator[None]:
    """Time the simulator's and the pipeline's calls into ``timer`` while the context is open (see the module
    docstring); everything is put back on exit."""
    import mujoco

    from microinspect.interfaces import registry
    from microinspect.pipeline import sweep
    from microinspect.pipeline.capture import CaptureProcessor
    from microinspect.pipeline.record import FolderWriter, RunRecord
    from microinspect.sim.control import PositionController
    from microinspect.sim.env import SimEnv
    from microinspect.sim.estimator import GpsImuEstimator
    from microinspect.sim.gimbal import GimbalServo
    from microinspect.sim.render import CameraRenderer
    from microinspect.sim.scoring import GroundTruth
    from microinspect.sim.world import World

    w = timer.wrap
    orig_renderer = SimEnv.__dict__["_renderer"]

    def tagged_renderer(env, which):
        r = orig_renderer(env, which)
        r._bench_label = which
        return r

    orig_make = w(registry.make_components, "set-up")

    def make_components(*a, **k):
        seg, trk, det = orig_make(*a, **k)
        for obj, names, section in ((seg, ("segment",), "segmentation"), (trk, ("init", "update"), "tracking"),
                                    (det, ("detect",), "detection")):
            if obj is not None:
                for n in names:
                    setattr(obj, n, w(getattr(obj, n), section))
        return seg, trk, det

    patches = [
        (mujoco, "mj_step", w(mujoco.mj_step, "mujoco")),
        (mujoco, "mj_forward", w(mujoco.mj_forward, "mujoco")),
        (SimEnv, "step", w(SimEnv.step, "physics (rest)")),
        (SimEnv, "_observe", w(SimEnv._observe, "physics (rest)")),
        (SimEnv, "_renderer", tagged_renderer),
        (SimEnv, "__init__", w(SimEnv.__init__, "set-up")),
        (SimEnv, "close", w(SimEnv.close, "set-up")),
        (CameraRenderer, "__init__", w(CameraRenderer.__init__, "set-up")),
        (PositionController, "_update_floats", w(PositionController._update_floats, "controller")),
        (GpsImuEstimator, "_step", w(GpsImuEstimator._step, "estimator")),
        (GpsImuEstimator, "vehicle_state", w(GpsImuEstimator.vehicle_state, "estimator")),
        (GpsImuEstimator, "_state_floats", w(GpsImuEstimator._state_floats, "estimator")),
        (GimbalServo, "update", w(GimbalServo.update, "gimbal servo")),
        (World, "check_contacts", w(World.check_contacts, "contacts")),
        (World, "contact_clearance_m", w(World.contact_clearance_m, "contacts")),
        (CameraRenderer, "render", w(CameraRenderer.render, lambda r, *a, rgb=True, depth=False, **k:
                                     _render_section("rgb" if rgb else "depth")(r))),
        (CameraRenderer, "segmentation", w(CameraRenderer.segmentation, _render_section("seg"))),
        (registry, "make_components", make_components),
        (sweep.SweepExecutor, "step", w(sweep.SweepExecutor.step, "pipeline step (rest)")),
        (CaptureProcessor, "_register", w(CaptureProcessor._register, "registration")),
        (sweep, "partition_fast", w(sweep.partition_fast, "partition")),
        (sweep, "partition_complete", w(sweep.partition_complete, "partition")),
        (GroundTruth, "on_partition", w(GroundTruth.on_partition, "ground truth")),
        (GroundTruth, "on_frame", w(GroundTruth.on_frame, "ground truth")),
        (GroundTruth, "on_capture", w(GroundTruth.on_capture, "ground truth")),
        (RunRecord, "_write_capture", w(RunRecord._write_capture, "writing")),
        (RunRecord, "finish", w(RunRecord.finish, "writing")),
        (FolderWriter, "_run", timer.wrap_beside(FolderWriter._run, "writer thread")),
    ]
    with _patched(patches):
        yield


@dataclass(frozen=True)
class RunProfile:
    """One profiled run: simulated and wall seconds, exclusive seconds and calls per section, the summary's
    headline figures, and the navigation-only reference case at the same frame rate."""

    scene: str
    sim_s: float
    wall_s: float
    seconds: dict
    calls: dict
    captures: int
    nav_frames: int
    cpu_s: float = float("nan")
    ref_rtf: float = float("nan")
    ref_rtf_cpu: float = float("nan")
    beside: dict = field(default_factory=dict)  # section -> (seconds, calls) on threads beside the loop

    @property
    def rtf(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def rtf_cpu(self) -> float:
        return self.sim_s / self.cpu_s if self.cpu_s > 0 else float("inf")

    @property
    def other_s(self) -> float:
        return max(self.wall_s - sum(self.seconds.values()), 0.0)

    def group_s(self, group: str) -> float:
        return sum(self.seconds.get(k, 0.0) for k in GROUPS[group])

    def to_json(self) -> dict:
        return {"scene": self.scene, "sim_s": round(self.sim_s, 3), "wall_s": round(self.wall_s, 3),
                "cpu_s": round(self.cpu_s, 3), "rtf": round(self.rtf, 3), "rtf_cpu": round(self.rtf_cpu, 3),
                "nav_only_rtf": round(self.ref_rtf, 3), "nav_only_rtf_cpu": round(self.ref_rtf_cpu, 3),
                "rtf_to_nav_only": round(self.rtf / self.ref_rtf, 3) if self.ref_rtf > 0 else None,
                "rtf_to_nav_only_cpu": round(self.rtf_cpu / self.ref_rtf_cpu, 3) if self.ref_rtf_cpu > 0 else None,
                "captures": self.captures, "nav_frames": self.nav_frames,
                "seconds": {k: round(v, 4) for k, v in self.seconds.items()}, "other_s": round(self.other_s, 4),
                "calls": dict(self.calls),
                "groups_s": {g: round(self.group_s(g), 4) for g in GROUPS},
                "beside_loop_s": {k: round(v[0], 4) for k, v in self.beside.items()}}


@dataclass(frozen=True)
class RunBenchResult:
    runs: list
    load_before: tuple
    load_after: tuple
    cpus: int
    max_time_s: float
    ref_seconds: float = 0.0
    notes: list = field(default_factory=list)

    def to_json(self) -> dict:
        return {"bench": "run", "cpus": self.cpus, "max_time_s": self.max_time_s, "ref_seconds": self.ref_seconds,
                "load_before": [round(x, 2) for x in self.load_before],
                "load_after": [round(x, 2) for x in self.load_after],
                "runs": {r.scene: r.to_json() for r in self.runs}}


def _nav_only(scene: str, seconds: float, nav_rate_hz: float, gps_noise_m: float, seed: int) -> tuple[float, float, float]:
    """(simulated, wall, CPU seconds) of the simulator with the navigation camera only (physics + one RGB-D draw
    per frame)."""
    from microinspect.sim.config import SimConfig
    from microinspect.sim.env import SimEnv

    cfg = SimConfig.build(scene=scene, gps_noise_m=gps_noise_m, seed=seed, nav_rate_hz=nav_rate_hz)
    env = SimEnv(cfg)
    try:
        env.reset()  # creates the renderer (not timed)
        t0, c0 = time.perf_counter(), time.process_time()
        while env.t_s < seconds - 1e-9:
            if env.step().terminated:
                break
        return env.t_s, time.perf_counter() - t0, time.process_time() - c0
    finally:
        env.close()


def profile_run(scene: str = "tree", *, max_time_s: float = 20.0, seed: int = 0, gps_noise_m: float = 0.0,
                ref_seconds: float = 4.0) -> RunProfile:
    """Run one inspection with the section timers and return its profile (the run folder goes to a temporary
    directory that is removed after). ``ref_seconds`` > 0 also times the navigation-only reference case, half
    before the run and half after."""
    from microinspect.sim.session import RunSpec, run_inspection

    spec = RunSpec(scene=scene, seed=seed, gps_noise_m=gps_noise_m, max_time_s=max_time_s)
    refs = []
    if ref_seconds > 0:
        refs.append(_nav_only(scene, ref_seconds / 2, spec.nav_rate_hz, gps_noise_m, seed))
    timer = SectionTimer()
    with tempfile.TemporaryDirectory(prefix="microinspect-bench-run-") as tmp, profiled(timer):
        t0, c0 = time.perf_counter(), time.process_time()
        result = run_inspection(spec, os.path.join(tmp, "run"))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if ref_seconds > 0:
        refs.append(_nav_only(scene, ref_seconds / 2, spec.nav_rate_hz, gps_noise_m, seed))
    ref_sim, ref_wall, ref_cpu = (sum(x) for x in zip(*refs)) if refs else (math.nan,) * 3
    s = result.summary
    frames = timer.calls.get("render nav rgb+depth", 0)
    return RunProfile(scene=scene, sim_s=float(s["sim_time_s"]), wall_s=wall, seconds=dict(timer.seconds),
                      calls=dict(timer.calls), captures=int(s["captures"]), nav_frames=int(frames), cpu_s=cpu,
                      ref_rtf=ref_sim / ref_wall if refs else math.nan,
                      ref_rtf_cpu=ref_sim / ref_cpu if refs else math.nan,
                      beside={k: (v, timer.beside_calls[k]) for k, v in timer.beside.items()})


def run_bench(scenes=SCENES, *, max_time_s: float = 20.0, seed: int = 0, gps_noise_m: float = 0.0,
              ref_seconds: float = 4.0) -> RunBenchResult:
    """Profile one run per scene (see the module docstring)."""
    scenes = tuple(scenes)
    from microinspect.sim.scenes import SCENES as KNOWN

    for sc in scenes:
        if sc not in KNOWN:
            raise InputError(f"scene {sc!r}: expected one of {', '.join(KNOWN)}")
    load_before = os.getloadavg()
    runs = [profile_run(sc, max_time_s=max_time_s, seed=seed, gps_noise_m=gps_noise_m, ref_seconds=ref_seconds)
            for sc in scenes]
    return RunBenchResult(runs=runs, load_before=load_before, load_after=os.getloadavg(), cpus=os.cpu_count() or 0,
                          max_time_s=max_time_s, ref_seconds=ref_seconds)


def format_table(r: RunBenchResult) -> str:
    """Seconds and share of the wall time per section, one column per scene."""
    seen = [k for k in ORDER if any(k in run.seconds for run in r.runs)]
    seen += sorted({k for run in r.runs for k in run.seconds} - set(seen))
    head = f"{'section':<26}" + "".join(f"{run.scene + ' s':>10}{'%':>6}{'calls':>7}" for run in r.runs)
    lines = [head, "-" * len(head)]

    def row(label, values):
        cells = "".join(f"{v:>10.3f}{100 * v / run.wall_s if run.wall_s else 0:>6.1f}{c:>7}"
                        for (v, c), run in zip(values, r.runs))
        return f"{label:<26}{cells}"

    for k in seen:
        lines.append(row(k, [(run.seconds.get(k, 0.0), run.calls.get(k, 0)) for run in r.runs]))
    lines.append(row("other", [(run.other_s, "") for run in r.runs]))
    lines.append("-" * len(head))
    for g in GROUPS:
        lines.append(row(f"= {g}", [(run.group_s(g), "") for run in r.runs]))
    lines.append(row("= wall", [(run.wall_s, "") for run in r.runs]))
    for k in sorted({k for run in r.runs for k in run.beside}):  # beside the loop, inside its wall time
        lines.append(row(f"({k})", [run.beside.get(k, (0.0, 0)) for run in r.runs]))
    return "\n".join(lines)


@click.command("run", context_settings={"max_content_width": 110})
@click.option("--scenes", default=",".join(SCENES), show_default=True, help="comma-separated scenes")
@click.option("--max-time", "max_time_s", type=FiniteFloatRange(min=1.0, max=600.0), default=20.0,
              show_default=True, help="simulated seconds per run (a run stops earlier when its sweeps finish)")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--gps-noise", type=FiniteFloatRange(min=0.0, max=10.0), default=0.0, show_default=True,
              help="GPS noise sigma, metres")
@click.option("--ref-seconds", type=FiniteFloatRange(min=0.0, max=120.0), default=4.0, show_default=True,
              help="simulated seconds of the navigation-only reference case per scene (0: none)")
def cli(scenes, max_time_s, seed, gps_noise, ref_seconds):
    """Profile whole simulated runs: wall time per section (physics, render passes, perception, writing)."""
    names = tuple(s.strip() for s in scenes.split(",") if s.strip())
    if not names:  # (an empty table and exit 0 before)
        raise click.BadParameter("give at least one scene, e.g. tree,car,trap", param_hint="--scenes")
    r = run_bench(names, max_time_s=max_time_s, seed=seed, gps_noise_m=gps_noise, ref_seconds=ref_seconds)
    click.echo(f"whole-run profile, max {max_time_s:g} s simulated, seed {seed}, GPS sigma {gps_noise} m, {r.cpus} "
               f"CPUs, load average before {r.load_before[0]:.2f} / after {r.load_after[0]:.2f}")
    click.echo(format_table(r))
    for run in r.runs:
        j = run.to_json()
        click.echo(f"{run.scene}: {run.sim_s:.2f} s simulated in {run.wall_s:.2f} s wall / {run.cpu_s:.2f} s CPU "
                   f"(RTF {run.rtf:.2f} wall, {run.rtf_cpu:.2f} CPU), {run.nav_frames} nav frames, {run.captures} "
                   f"captures; nav-only RTF at the same rate {run.ref_rtf:.2f} wall, {run.ref_rtf_cpu:.2f} CPU; "
                   f"run / nav-only {j['rtf_to_nav_only']} wall, {j['rtf_to_nav_only_cpu']} CPU")
    click.echo(json.dumps(r.to_json()))
