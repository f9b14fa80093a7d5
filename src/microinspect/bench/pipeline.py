"""``microinspect bench pipeline``: the per-frame cost of the pipeline step, without rendering or inference.

One pipeline step on a navigation frame during a sweep is: tracker update -> window centre shift -> robust window
depth -> kinematics and pointing -> gimbal command (and the gimbal state lookup for the settle test). The frames
are rendered by the simulator first (tree scene, GPS noise so that the view moves); only the step is timed, on
one core. The parts are timed separately on the same frames, and the step is run with each tracker so the table
compares the default (sparse flow) against Median Flow (the paper's) and KCF in the same run. Goal: under 3 ms at 640x480.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import click
import numpy as np

GOAL_MS = 3.0


@dataclass
class PipelineBenchResult:
    frames: int
    rows: list[dict]
    parts_ms: dict[str, float]

    def to_json(self) -> dict:
        return {"bench": "pipeline", "frames": self.frames, "goal_ms": GOAL_MS,
                "step_ms": {r["tracker"]: r["median_ms"] for r in self.rows},
                "step_p90_ms": {r["tracker"]: r["p90_ms"] for r in self.rows}, "parts_ms": self.parts_ms}


def _frames(n: int, seed: int):
    from microinspect.sim.config import SimConfig
    from microinspect.sim.env import SimEnv

    env = SimEnv(SimConfig(scene="tree", gps_noise_m=0.5, seed=seed, nav_rate_hz=15.0))
    try:
        obs = env.reset(seed=seed)
        frames = [obs.nav]
        while len(frames) < n:
            obs = env.step()
            if obs.nav is not None:
                frames.append(obs.nav)
        return frames, env.true_model(), env.scene
    finally:
        env.close()


class FrameList:
    """Pre-rendered navigation frames as a :class:`~microinspect.interfaces.FrameSource` (no inspection camera)."""

    def __init__(self, frames):
        from microinspect.interfaces import InspectionFrame

        self._frames = list(frames)
        self._next = 0
        self._blank = InspectionFrame(np.zeros((8, 8, 3), np.uint8), 0.0)

    @property
    def finished(self) -> bool:
        return self._next >= len(self._frames)

    lost_reason = None

    def next_nav(self):
        if self.finished:
            return None
        self._next += 1
        return self._frames[self._next - 1]

    def capture_inspection(self):
        return self._blank

    def close(self) -> None:
        return None


def bench_executor(model, scene, tracker: str = "flow"):
    """An executor that aims and commands on every frame (a slow fake gimbal never settles, detection off) and a
    function that moves the gimbal's clock to a frame's stamp: what the pipeline and ROS 2 benches time."""
    from microinspect.gimbal.links import FakeGimbal
    from microinspect.interfaces import registry
    from microinspect.interfaces.config import PipelineConfig
    from microinspect.pipeline.sweep import build_executor

    seg = registry.create("segmentor", "color", hsv_range=scene.hsv_range, depth_range_m=scene.depth_range_m)
    clock = {"t": 0.0}
    fake = FakeGimbal(tau_s=10.0)  # slow: it never settles, so every frame is a full aim-and-command step
    link = registry.create("gimbal", "inproc", backend=fake, clock=lambda: clock["t"])
    cfg = PipelineConfig(dwell_s=1e6, detect=False, max_sweeps=1)
    source = FrameList(())
    ex = build_executor(model, cfg, seg, registry.create("tracker", tracker), link, source.capture_inspection, None,
                       keep_images=False)

    def advance(frame) -> None:
        clock["t"] = frame.stamp_s
        fake.step_to(frame.stamp_s)

    return ex, advance


def run_pipeline_bench(n_frames: int = 90, seed: int = 0, trackers=("flow", "medianflow", "kcf")) -> PipelineBenchResult:
    """Time the sweep executor's per-frame step on pre-rendered frames (see the module docstring)."""
    import cv2

    from microinspect.geometry.pointing import point_at
    from microinspect.interfaces import registry
    from microinspect.pipeline.run import RunObserver, run
    from microinspect.pipeline.sweep import Phase
    from microinspect.planning.depth import window_depth

    class StepTimes(RunObserver):
        """The executor's own time per frame in the run loop (the partitioning frame left out)."""

        def __init__(self, advance):
            self.advance, self.times, self.n, self.t0 = advance, [], 0, 0.0

        def before_step(self, frame) -> None:
            self.advance(frame)
            self.t0 = time.perf_counter()

        def on_step(self, frame, out) -> None:
            dt = time.perf_counter() - self.t0
            if self.n > 0 and out.phase is Phase.VISIT:  # frame 0 partitions; it is not the per-frame step
                self.times.append(dt * 1e3)
            self.n += 1

    cv2.setNumThreads(1)
    frames, model, scene = _frames(n_frames + 1, seed)
    rows = []
    for name in trackers:
        ex, advance = bench_executor(model, scene, name)
        timer = StepTimes(advance)
        run(FrameList(frames), ex, [timer])
        times = timer.times
        ex.link.close()
        a = np.array(times)
        rows.append({"tracker": name, "frames": len(a), "median_ms": round(float(np.median(a)), 3),
                     "p90_ms": round(float(np.percentile(a, 90)), 3), "max_ms": round(float(a.max()), 3),
                     "goal_met": bool(np.median(a) < GOAL_MS)})

    # The parts, on the same frames (median over frames).
    f0 = frames[0]
    seg = registry.create("segmentor", "color", hsv_range=scene.hsv_range, depth_range_m=scene.depth_range_m)
    surface = seg.segment(f0)
    x0, y0, x1, y1 = surface.bbox
    tr = registry.create("tracker", "flow")
    tr.init(f0.rgb, (x0, y0, x1 - x0, y1 - y0))
    cu, cv_ = (x0 + x1) / 2, (y0 + y1) / 2
    box = (cu - 19, cv_ - 10.5, cu + 19, cv_ + 10.5)
    parts = {"tracker_flow": [], "window_depth": [], "pointing": []}
    for f in frames[1:]:
        t0 = time.perf_counter()
        tr.update(f.rgb)
        t1 = time.perf_counter()
        wd = window_depth(f.depth_m, box, surface.mask)
        t2 = time.perf_counter()
        point_at(model, (cu, cv_), wd.depth_m or 3.0)
        t3 = time.perf_counter()
        parts["tracker_flow"].append(t1 - t0)
        parts["window_depth"].append(t2 - t1)
        parts["pointing"].append(t3 - t2)
    parts_ms = {k: round(float(np.median(v)) * 1e3, 3) for k, v in parts.items()}
    return PipelineBenchResult(len(frames) - 1, rows, parts_ms)


def format_result(r: PipelineBenchResult) -> str:
    lines = [f"pipeline step per navigation frame (640x480, one core, {r.frames} frames, tree scene, GPS 0.5 m)",
             f"{'tracker':<12}{'frames':>8}{'median ms':>11}{'p90 ms':>9}{'max ms':>9}  goal < {GOAL_MS:g} ms"]
    for row in r.rows:
        lines.append(f"{row['tracker']:<12}{row['frames']:>8}{row['median_ms']:>11.3f}{row['p90_ms']:>9.3f}"
                     f"{row['max_ms']:>9.3f}  {'met' if row['goal_met'] else 'missed'}")
    lines.append("parts (median ms): " + ", ".join(f"{k} {v:.3f}" for k, v in r.parts_ms.items()))
    return "\n".join(lines)


@click.command("pipeline")
@click.option("--frames", type=click.IntRange(min=1), default=90, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
def cli(frames, seed):
    """Per-frame cost of the pipeline step: tracking + depth + kinematics + command (table + JSON line)."""
    r = run_pipeline_bench(frames, seed)
    click.echo(format_result(r))
    click.echo(json.dumps(r.to_json()))
