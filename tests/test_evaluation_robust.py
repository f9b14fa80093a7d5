"""Studies that say what happened: a resume with changed options reruns, a push that never happened is no data,
failed runs exit non-zero, and the process pool's workers end with the study."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from microinspect.cli.evaluate import format_verdicts
from microinspect.cli.main import main
from microinspect.evaluation import executors
from microinspect.evaluation.executors import Job, RunRow, _row_params, run_jobs
from microinspect.evaluation.studies import StudyOptions, disturbance_study

SRC = Path(__file__).resolve().parents[1] / "src"


def _row(job: Job, summary: dict | None = None, error: str | None = None) -> RunRow:
    return RunRow(job.key, job.study, job.scene, job.seed, job.gps_noise_m, job.feedback, _row_params(job),
                  summary if error is None else None, [], None, error, 0.1)


def test_resume_reruns_rows_recorded_with_other_options(tmp_path, monkeypatch, caplog):
    old = [Job("noise", "car", s, max_time_s=240.0) for s in range(2)]
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(_row(j, {"x": 1}).to_dict()) + "\n" for j in old))
    asked = []

    def fake_execute(jobs, executor="serial", **kw):
        asked.extend(j.key for j in jobs)
        return iter([_row(j, {"x": 2}) for j in jobs])

    monkeypatch.setattr(executors, "execute", fake_execute)
    same = run_jobs(old, tmp_path, progress=False)
    assert asked == [] and [r.summary for r in same] == [{"x": 1}] * 2  # same options: resumed, nothing rerun
    new = [Job("noise", "car", s, max_time_s=10.0) for s in range(2)]
    with caplog.at_level("WARNING", logger="microinspect.evaluate"):
        rows = run_jobs(new, tmp_path, progress=False)
    assert asked == [j.key for j in new]
    assert [r.summary for r in rows] == [{"x": 2}] * 2 and all(r.params["max_time_s"] == 10.0 for r in rows)
    assert "2 recorded run(s) used other options (max_time_s 240.0 -> 10.0); running them again" in caplog.text


def test_a_push_after_the_sweep_ended_is_no_data_not_a_verdict(tmp_path):
    class Opts(StudyOptions):
        def run(self, name, jobs):
            return [_row(j, {"sim_time_s": 7.6, "captured_coverage": 0.9, "collisions": 0}) for j in jobs]

    res = disturbance_study(Opts(out_dir=tmp_path, scenes=("car",), seeds=1, push_start_s=8.0, progress=False))
    assert res.verdicts and all(v["met"] is None and "came after 2 run(s) had ended" in v["no_data"]
                                for v in res.verdicts)
    text = format_verdicts(res.verdicts)
    assert "NOT MET" not in text and text.count("[NO DATA]") == 2 and "--push-start below 7.6" in text
    assert "no data" in (tmp_path / "disturbance" / "report.html").read_text()


def test_failed_runs_give_a_non_zero_exit(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(executors, "run_job", lambda job: _row(job, error=f"seed {job.seed}: SimError: boom"))
    code = main(["evaluate", "--study", "noise", "--scenes", "car", "--seeds", "2", "--sigmas", "0", "--feedback",
                 "on", "--executor", "serial", "--quiet", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err[-1].startswith("error: 2 of 2 runs failed")


def test_an_unknown_scene_is_refused_before_any_run(tmp_path, capsys):
    assert main(["evaluate", "--study", "noise", "--scenes", "moon", "--out", str(tmp_path)]) == 1
    assert "unknown 'moon'" in capsys.readouterr().err


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc to find the workers")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_workers_end_with_the_study(tmp_path, sig):
    """SIGTERM (the pool is shut down) or SIGKILL (the workers notice) to ``evaluate --workers 2`` mid-study:
    no worker outlives it."""
    env = {**os.environ, "PYTHONPATH": str(SRC), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "microinspect.cli.main", "evaluate", "--study", "noise",
                             "--scenes", "trap", "--seeds", "2", "--sigmas", "0", "--feedback", "on", "--workers", "2",
                             "--max-time", "60", "--quiet", "--out", str(tmp_path)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:  # the pool's workers (and spawn's resource tracker) are up
            workers = _children(proc.pid)
            if len(workers) >= 3:
                break
            time.sleep(0.2)
        assert len(workers) >= 2, f"workers did not start: {workers}"
        time.sleep(2.0)  # inside their runs
        proc.send_signal(sig)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.2)
        assert not [p for p in workers if _alive(p)], "orphaned workers"
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in workers:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
