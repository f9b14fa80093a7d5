"""``microinspect bench sim``: the simulator's real-time factor, physics only and with the navigation camera.

Cases, each over the same simulated seconds in one scene:

The real-time factor is given on the wall clock (the goal) and per CPU second of this process (the work; the
software renderer's threads count), because other processes share the machine.

* ``mujoco``: bare ``mj_step`` of the same model with constant controls: the engine alone, the reference of the
  run (the ratio to it is the cost of the controller, estimator, gimbal and reports in Python).
* ``physics``: :class:`microinspect.sim.env.SimEnv` with GPS noise, no rendering.
* ``nav15`` / ``nav30``: the same with the navigation camera rendering RGB + depth at 15 and 30 Hz (one draw per
  frame, colour and depth read from it).

The real-time factor is simulated seconds per wall-clock second. Goals (issue 4): physics >= 50x, nav15 >= 1x,
on a 2-core machine; they are reported as met or not, never asserted. The load average before and after is
printed because other processes share the machine.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field

import click

from microinspect.bench import FiniteFloatRange

GOALS = {"physics": 50.0, "nav15": 1.0}


@dataclass(frozen=True)
class SimBenchCase:
    """One timed case: simulated seconds, wall seconds, CPU seconds of this process (all its threads: the
    software renderer's too) and navigation frames rendered."""

    name: str
    sim_s: float
    wall_s: float
    cpu_s: float
    frames: int = 0

    @property
    def rtf(self) -> float:
        """Real-time factor on the wall clock (what a user waits for)."""
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf

    @property
    def rtf_cpu(self) -> float:
        """Simulated seconds per CPU second: the work, less sensitive to other processes sharing the machine."""
        return self.sim_s / self.cpu_s if self.cpu_s > 0 else math.inf


@dataclass(frozen=True)
class SimBenchResult:
    """Timings of :func:`run_sim_bench`.

    Attributes:
        scene: scene name; backend: the OpenGL backend of the renderers; cpus: CPUs the OS reports.
        cases: name -> :class:`SimBenchCase`.
        load_before, load_after: 1/5/15-minute load averages.
        render_ms_per_frame: extra wall time per navigation frame over physics only, per rate.
    """

    scene: str
    backend: str
    cpus: int
    cases: dict
    load_before: tuple
    load_after: tuple
    render_ms_per_frame: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        rtf = {k: round(c.rtf, 3) for k, c in self.cases.items()}
        rtf_cpu = {k: round(c.rtf_cpu, 3) for k, c in self.cases.items()}
        return {
            "bench": "sim", "scene": self.scene, "backend": self.backend, "cpus": self.cpus,
            "load_before": [round(x, 2) for x in self.load_before], "load_after": [round(x, 2) for x in self.load_after],
            "rtf": rtf, "rtf_cpu": rtf_cpu, "render_ms_per_frame": {k: round(v, 2) for k, v in self.render_ms_per_frame.items()},
            "ratio_physics_to_mujoco": round(self.cases["physics"].rtf / self.cases["mujoco"].rtf, 4),
            "goals": {k: {"goal_rtf": g, "rtf": rtf.get(k), "met": bool(rtf.get(k, 0) >= g)} for k, g in GOALS.items()},
        }


def run_sim_bench(scene: str = "tree", seconds: float = 10.0, gps_noise_m: float = 0.5, rates=(15.0, 30.0),
                  seed: int = 0) -> SimBenchResult:
    """Measure the real-time factors (see the module docstring).

    Args:
        scene: scene to simulate.
        seconds: simulated seconds per case.
        gps_noise_m: GPS noise of the flight (the estimator's cost depends on it being non-zero).
        rates: navigation frame rates to time with rendering.
        seed: noise seed.
    """
    from microinspect.sim.config import SimConfig
    from microinspect.sim.env import SimEnv

    load_before = os.getloadavg()
    cases = {}
    base = SimConfig.build(scene=scene, gps_noise_m=gps_noise_m, seed=seed, render={"nav": False})
    env = SimEnv(base)
    env.reset()
    # Reference: the engine alone on this model.
    mujoco = env.world._mujoco
    m, d = env.world.model, env.world.data
    n = int(round(seconds / m.opt.timestep))
    t0, c0 = time.perf_counter(), time.process_time()
    mujoco.mj_step(m, d, n)
    cases["mujoco"] = SimBenchCase("mujoco", n * m.opt.timestep, time.perf_counter() - t0, time.process_time() - c0)
    env.reset()
    cases["physics"] = _time_env(env, seconds, "physics")
    env.close()
    backend = "-"
    for rate in rates:
        cfg = base.model_copy(update={"nav_rate_hz": float(rate), "step_s": 1.0 / rate,
                                      "render": base.render.model_copy(update={"nav": True})})
        env = SimEnv(cfg)
        env.reset()  # creates the renderer (not timed) and renders frame 0
        env.step()
        name = f"nav{int(rate)}"
        cases[name] = _time_env(env, seconds, name)
        backend = env._nav_renderer.backend if env._nav_renderer is not None else backend
        env.close()
    phys = cases["physics"]
    render_ms = {}
    for rate in rates:
        c = cases[f"nav{int(rate)}"]
        if c.frames:
            per_sim_s = c.wall_s / c.sim_s - phys.wall_s / phys.sim_s
            render_ms[f"nav{int(rate)}"] = 1000.0 * per_sim_s / rate
    return SimBenchResult(scene=env.scene.name, backend=backend, cpus=os.cpu_count() or 0, cases=cases,
                          load_before=load_before, load_after=os.getloadavg(), render_ms_per_frame=render_ms)


def _time_env(env, seconds: float, name: str) -> SimBenchCase:
    t_start = env.t_s
    frames = 0
    t0, c0 = time.perf_counter(), time.process_time()
    while env.t_s - t_start < seconds - 1e-9:
        obs = env.step()
        frames += obs.nav is not None
        if obs.terminated:
            break
    return SimBenchCase(name, env.t_s - t_start, time.perf_counter() - t0, time.process_time() - c0, frames)


@click.command("sim", context_settings={"max_content_width": 110})
@click.option("--scene", default="tree", show_default=True, help="Scene to simulate (tree, car, trap, probe).")
@click.option("--seconds", type=FiniteFloatRange(min=0.5, max=600), default=10.0, show_default=True,
              help="Simulated seconds per case.")
@click.option("--gps-noise", type=FiniteFloatRange(min=0.0, max=10.0), default=0.5, show_default=True,
              help="GPS noise sigma, metres.")
def cli(scene, seconds, gps_noise):
    """Real-time factor of the simulator: physics only, and with the navigation camera at 15 and 30 Hz."""
    r = run_sim_bench(scene=scene, seconds=seconds, gps_noise_m=gps_noise)
    j = r.to_json()
    click.echo(f"simulator real-time factor, scene {r.scene}, {seconds:g} s simulated per case, GPS sigma "
               f"{gps_noise} m, {r.cpus} CPUs, renderer {r.backend}, load average before "
               f"{r.load_before[0]:.2f} / after {r.load_after[0]:.2f}")
    click.echo(f"{'case':<10}{'sim s':>8}{'wall s':>9}{'cpu s':>9}{'frames':>8}{'RTF':>9}{'RTF cpu':>9}{'goal':>7}"
               "  met (wall)")
    for name, c in r.cases.items():
        goal = GOALS.get(name)
        met = "" if goal is None else ("yes" if c.rtf >= goal else "no")
        click.echo(f"{name:<10}{c.sim_s:>8.2f}{c.wall_s:>9.3f}{c.cpu_s:>9.3f}{c.frames:>8d}{c.rtf:>9.2f}"
                   f"{c.rtf_cpu:>9.2f}{'' if goal is None else f'{goal:g}x':>7}  {met}")
    for k, v in r.render_ms_per_frame.items():
        click.echo(f"render cost per frame ({k}): {v:.1f} ms")
    click.echo(f"physics / bare MuJoCo: {j['ratio_physics_to_mujoco']:.3f}")
    click.echo(json.dumps(j))
