"""microinspect bench run: the section timers account exclusive time, leave nothing patched, change nothing."""

from __future__ import annotations

import json
import time

import pytest
from click.testing import CliRunner

from microinspect.bench.run import SectionTimer, profiled, run_bench


def test_section_timer_is_exclusive_and_counts_calls():
    t = SectionTimer()
    inner = t.wrap(lambda: time.sleep(0.02), "inner")

    def outer_body():
        time.sleep(0.01)
        inner()
        inner()

    outer = t.wrap(outer_body, "outer")
    t0 = time.perf_counter()
    outer()
    total = time.perf_counter() - t0
    assert t.calls == {"inner": 2, "outer": 1}
    assert t.seconds["inner"] >= 0.04
    assert 0.01 <= t.seconds["outer"] < 0.03  # the inner calls are not counted twice
    assert t.seconds["inner"] + t.seconds["outer"] == pytest.approx(total, abs=2e-3)


def test_section_timer_names_by_arguments_and_survives_raises():
    t = SectionTimer()

    def boom(x):
        raise ValueError(x)

    f = t.wrap(boom, lambda x: f"s{x}")
    with pytest.raises(ValueError):
        f(3)
    assert t.calls == {"s3": 1} and not t._stack


def test_profiled_puts_everything_back():
    import mujoco

    from microinspect.interfaces import registry
    from microinspect.pipeline import sweep
    from microinspect.pipeline.record import FolderWriter, RunRecord
    from microinspect.sim.env import SimEnv
    from microinspect.sim.render import CameraRenderer

    before = (mujoco.mj_step, SimEnv.__dict__["step"], SimEnv.__dict__["_renderer"], CameraRenderer.__dict__["render"],
              registry.make_components, sweep.partition_fast, RunRecord.__dict__["finish"], FolderWriter.__dict__["_run"])
    with profiled(SectionTimer()):
        assert mujoco.mj_step is not before[0] and SimEnv.__dict__["step"] is not before[1]
        assert FolderWriter.__dict__["_run"] is not before[-1]
    after = (mujoco.mj_step, SimEnv.__dict__["step"], SimEnv.__dict__["_renderer"], CameraRenderer.__dict__["render"],
             registry.make_components, sweep.partition_fast, RunRecord.__dict__["finish"], FolderWriter.__dict__["_run"])
    assert all(a is b for a, b in zip(before, after))


def test_unknown_scene_is_refused():
    from microinspect.errors import InputError

    with pytest.raises(InputError, match="scene 'moon'"):
        run_bench(("moon",))


@pytest.mark.slow
def test_bench_run_cli_sections_add_up_and_the_run_is_unchanged():
    from microinspect.cli.main import cli
    from microinspect.sim.session import RunSpec, run_inspection

    res = CliRunner().invoke(cli, ["bench", "run", "--scenes", "tree", "--max-time", "2", "--ref-seconds", "0.5"])
    assert res.exit_code == 0, res.output
    assert "render nav rgb+depth" in res.output and "= physics" in res.output
    doc = json.loads(res.output.strip().splitlines()[-1])
    run = doc["runs"]["tree"]
    assert run["sim_s"] == pytest.approx(2.0, abs=0.05)
    assert sum(run["seconds"].values()) + run["other_s"] == pytest.approx(run["wall_s"], rel=0.01, abs=0.01)
    assert run["calls"]["render nav rgb+depth"] == run["nav_frames"] > 0
    # The folder's writer thread beside the loop: timed apart, one job per capture, not in the sums above.
    assert run["captures"] > 0 and run["beside_loop_s"]["writer thread"] > 0 and "(writer thread)" in res.output
    # The timers change nothing: the same run, profiled or not, gives the same summary.
    spec = RunSpec(scene="tree", max_time_s=2.0)
    plain = run_inspection(spec).summary
    with profiled(SectionTimer()):
        timed = run_inspection(spec).summary
    plain.pop("wall_time_s")
    timed.pop("wall_time_s")
    assert json.dumps(plain, sort_keys=True) == json.dumps(timed, sort_keys=True)  # NaN == NaN as text
