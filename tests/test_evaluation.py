"""Evaluation studies: executors agree, resume, failures, JSON round-trip, recovery time, tables, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from microinspect.errors import ConfigError, InputError
from microinspect.evaluation import executors as ex
from microinspect.evaluation.executors import Job, load_rows, run_jobs
from microinspect.evaluation.results import RunRow, StudyResult
from microinspect.evaluation.studies import (
    STUDIES,
    StudyOptions,
    evaluate,
    noise_table,
    noise_verdicts,
    recovery_time,
    register_study,
    trace_distance_m,
    write_results_csv,
)


def _row(key="noise/car/s0.50/fb1/seed0", *, scene="car", sigma=0.5, fb=True, seed=0, cap=0.9, err=None):
    summary = None if err else {"captured_coverage": cap, "footprint_coverage": min(cap + 0.05, 1.0),
                                "collisions": 0, "true_error_mean_deg": 0.1,
                                "estimator": {"pos_err_rms_m": sigma * 0.9, "wobble_rms_m": 0.01 + sigma / 10}}
    return RunRow(key, "noise", scene, seed, sigma, fb, {"label": ""}, summary,
                  [{"task": 1, "est_error_deg": 0.1, "true_error_deg": float("nan"), "sharp": True}], None, err, 1.5)


def test_rows_round_trip_through_json():
    rows = [_row(), _row("noise/car/s0.50/fb1/seed1", seed=1, err="seed 1: SimError: boom")]
    res = StudyResult("noise", {"sigmas": (0.5,), "arr": np.arange(2)}, rows, [{"a": np.float64(1.5)}],
                      [{"name": "v", "goal": ">= 0.9", "value": 0.95, "met": True}], {"curve": "curve.png"}, ["n"])
    back = StudyResult.from_json(json.loads(json.dumps(res.to_json())))
    assert back.name == "noise" and back.figures == {"curve": "curve.png"} and back.notes == ["n"]
    assert back.params == {"sigmas": [0.5], "arr": [0, 1]} and back.table == [{"a": 1.5}]
    assert back.rows[0].summary == rows[0].summary and back.rows[0].feedback is True
    assert back.rows[0].captures[0]["true_error_deg"] is None  # NaN -> null in JSON
    assert back.rows[1].error == "seed 1: SimError: boom" and not back.rows[1].ok and back.rows[0].ok
    assert RunRow.from_dict(rows[0].to_dict()).to_dict() == rows[0].to_dict()


def test_job_keys_are_stable_and_distinct():
    assert Job("noise", "car", 2, gps_noise_m=0.5, feedback=True).key == "noise/car/s0.50/fb1/seed2"
    assert Job("disturbance", "car", 0, feedback=False, label="push0.2s").key == "disturbance/car/s0.00/fb0/push0.2s/seed0"
    with pytest.raises(InputError, match="share a key"):
        run_jobs([Job("noise", "car", 0), Job("noise", "car", 0)], "/tmp/never_written", progress=False)



def test_pool_starts_the_likely_longest_jobs_first():
    """More GPS noise first, then the longer time limit; equal jobs keep their order (the study's own)."""
    jobs = [Job("noise", "car", s, gps_noise_m=g, feedback=fb) for g in (0.0, 1.5, 0.5) for fb in (True, False)
            for s in (0, 1)] + [Job("noise", "car", 9, gps_noise_m=0.5, max_time_s=600.0)]
    order = ex.longest_first(jobs)
    assert sorted(j.key for j in order) == sorted(j.key for j in jobs)
    assert [j.gps_noise_m for j in order] == [1.5] * 4 + [0.5] * 5 + [0.0] * 4
    assert order[4].seed == 9  # the longer limit among the 0.5 m jobs
    assert [j.key for j in order[:4]] == [j.key for j in jobs if j.gps_noise_m == 1.5]

def test_resume_skips_recorded_keys_and_reruns_failed(tmp_path, monkeypatch):
    calls = []

    def fake(job):
        calls.append(job.key)
        bad = job.seed == 1 and len(calls) <= 3  # seed 1 fails the first time only
        return _row(job.key, seed=job.seed, err=f"seed {job.seed}: boom" if bad else None)

    monkeypatch.setattr(ex, "run_job", fake)
    jobs = [Job("noise", "car", s, gps_noise_m=0.5) for s in range(3)]
    rows = run_jobs(jobs, tmp_path, progress=False)
    assert [r.key for r in rows] == [j.key for j in jobs] and len(calls) == 3
    assert rows[1].error and rows[0].ok and rows[2].ok
    rows2 = run_jobs(jobs, tmp_path, progress=False)
    assert calls[3:] == [jobs[1].key]  # only the failed one again
    assert all(r.ok for r in rows2)
    recorded = load_rows(tmp_path / "rows.jsonl")
    assert set(recorded) == {j.key for j in jobs} and recorded[jobs[1].key].ok
    # a truncated last line (a killed study) is skipped, not fatal
    with (tmp_path / "rows.jsonl").open("a") as f:
        f.write('{"key": "noise/car')
    assert set(load_rows(tmp_path / "rows.jsonl")) == {j.key for j in jobs}


def test_recovery_time_on_synthetic_trace():
    t = np.arange(0, 10, 0.05)
    d = np.full_like(t, 0.01)
    push = 4.0
    # a 12 cm excursion decaying back below 3 cm after 1.5 s, a NaN gap inside
    bump = (t >= push) & (t < push + 1.5)
    d[bump] = 0.12 * np.exp(-(t[bump] - push) / 0.6) + 0.03
    d[(t > 4.5) & (t < 4.6)] = np.nan
    r = recovery_time(t, d, push)
    assert r["baseline_m"] == pytest.approx(0.01) and r["threshold_m"] == pytest.approx(0.03)
    assert r["peak_m"] == pytest.approx(0.15)
    assert r["recovery_s"] == pytest.approx(1.5, abs=0.051)
    # a brief dip below the threshold that does not hold is not a recovery
    d2 = d.copy()
    d2[(t >= 4.8) & (t < 4.9)] = 0.005
    assert recovery_time(t, d2, push)["recovery_s"] == pytest.approx(1.5, abs=0.051)
    # never back: None; never left: 0
    d3 = np.where(t >= push, 0.2, 0.01)
    assert recovery_time(t, d3, push)["recovery_s"] is None
    assert recovery_time(t, np.full_like(t, 0.01), push)["recovery_s"] == 0.0
    # the axis off the scene (+inf) is off target, not missing data
    d4 = d.copy()
    d4[(t >= 5.6) & (t < 5.8)] = np.inf
    r4 = recovery_time(t, d4, push)
    assert r4["recovery_s"] == pytest.approx(1.8, abs=0.051) and r4["off_target_samples"] == 4
    # the sweep's own window switches (target jumps) are not taken for the push's effect
    target = np.zeros((len(t), 3))
    target[t >= 7.0, 0] = 0.5
    d5 = np.full_like(t, 0.01)
    d5[(t >= 7.0) & (t < 7.15)] = 0.4
    assert recovery_time(t, d5, 6.9)["recovery_s"] == pytest.approx(0.25, abs=0.051)
    assert recovery_time(t, d5, 6.9, target_W=target)["recovery_s"] == 0.0
    with pytest.raises(InputError):
        recovery_time(t, d[:-1], push)


def test_trace_distance():
    tr = {"t": np.array([0.0, 1.0]), "axis_W": np.array([[0, 0, 0], [1, 0, 0]], float),
          "target_W": np.array([[0, 0.03, 0.04], [np.nan, 0, 0]])}
    t, d = trace_distance_m(tr)
    assert d[0] == pytest.approx(0.05) and np.isnan(d[1])
    tr["target_W"][1] = [1, 0, 0]
    tr["axis_W"][1] = np.nan
    assert np.isinf(trace_distance_m(tr)[1][1])


def test_noise_table_and_verdicts():
    rows = [_row(f"k{i}", sigma=s, fb=fb, seed=i, cap=c)
            for i, (s, fb, c) in enumerate([(0.0, True, 0.99), (0.0, False, 0.98), (1.0, True, 0.92),
                                            (1.0, True, 0.96), (1.0, False, 0.5), (1.0, False, 0.0)])]
    rows[-1] = _row("k5", sigma=1.0, fb=False, seed=5, err="seed 5: boom")
    table = noise_table(rows)
    t = {(r["gps_noise_m"], r["feedback"]): r for r in table}
    assert t[(1.0, True)]["captured_mean"] == pytest.approx(0.94) and t[(1.0, True)]["n"] == 2
    assert t[(1.0, True)]["captured_std"] == pytest.approx(np.std([0.92, 0.96], ddof=1))
    assert t[(1.0, False)]["failed"] == 1 and t[(1.0, False)]["n"] == 1
    assert t[(1.0, True)]["est_err_rms_m"] == pytest.approx(0.9)
    v = {x["name"]: x for x in noise_verdicts(table, ["car"])}
    assert v["car: feedback above open loop"]["met"] is True
    assert v["car: captured coverage at 1 m with feedback"]["met"] is True
    rows[2] = _row("k2", sigma=1.0, fb=True, seed=2, cap=0.3)
    rows[3] = _row("k3", sigma=1.0, fb=True, seed=3, cap=0.3)
    v = {x["name"]: x for x in noise_verdicts(noise_table(rows), ["car"])}
    assert v["car: feedback above open loop"]["met"] is False
    assert v["car: captured coverage at 1 m with feedback"]["met"] is False


def test_results_csv_is_flat(tmp_path):
    path = write_results_csv([_row(), _row("b", err="seed 0: boom\ntrace")], tmp_path / "r.csv")
    lines = path.read_text().splitlines()
    assert "estimator.pos_err_rms_m" in lines[0] and len(lines) == 3 and "seed 0: boom" in lines[2]


def test_registry_and_unknown_study(tmp_path):
    assert {"noise", "disturbance", "pointing"} <= set(STUDIES)
    register_study("dummy_test", lambda opts: StudyResult("dummy_test", notes=[str(opts.seeds)]))
    try:
        assert evaluate("dummy_test", StudyOptions(tmp_path, seeds=2))[0].notes == ["2"]
    finally:
        STUDIES.pop("dummy_test")
    with pytest.raises(ConfigError, match="unknown"):
        evaluate("nope", StudyOptions(tmp_path))
    with pytest.raises(ConfigError, match="executor"):
        list(ex.execute([Job("noise", "car", 0)], "threads"))
    with pytest.raises(InputError):
        StudyOptions(tmp_path, sigmas=(-1.0,))


def test_cli_help_and_bad_sigmas(tmp_path):
    from microinspect.cli.main import cli

    r = CliRunner().invoke(cli, ["evaluate", "--help"])
    assert r.exit_code == 0 and "--sigmas" in r.output and "--push-duration" in r.output
    r = CliRunner().invoke(cli, ["evaluate", "--sigmas", "a,b", "--out", str(tmp_path)])
    assert isinstance(r.exception, ConfigError)


def _comparable(row: RunRow) -> dict:
    d = row.to_dict()
    d.pop("wall_s")
    d["summary"].pop("wall_time_s")
    return d


TINY = dict(max_time_s=1.5)


def _tiny_jobs(study_dir):
    jobs = [Job("noise", "trap", 0, gps_noise_m=0.5, feedback=fb, study_dir=str(study_dir), **TINY)
            for fb in (True, False)]
    return jobs + [Job("noise", "no_such_scene", 7, study_dir=str(study_dir), **TINY)]


@pytest.mark.slow
def test_serial_and_process_give_identical_rows_and_failures_are_isolated(tmp_path):
    serial = run_jobs(_tiny_jobs(tmp_path / "a"), tmp_path / "a", "serial", progress=False)
    process = run_jobs(_tiny_jobs(tmp_path / "b"), tmp_path / "b", "process", workers=2, progress=False)
    assert [r.key for r in serial] == [r.key for r in process]
    bad = [r for r in serial + process if r.scene == "no_such_scene"]
    assert len(bad) == 2 and all(r.error.startswith("seed 7:") and "no_such_scene" in r.error for r in bad)
    good_s = [r for r in serial if r.ok]
    good_p = [r for r in process if r.ok]
    assert len(good_s) == 2 and len(good_p) == 2
    assert [_comparable(r) for r in good_s] == [_comparable(r) for r in good_p]
    for a, b in zip(good_s, good_p):
        with np.load(tmp_path / "a" / a.traces_file) as za, np.load(tmp_path / "b" / b.traces_file) as zb:
            assert set(za.files) >= {"t", "partition", "target_uv0", "axis_uv0", "target_W", "axis_W"}
            for k in za.files:
                np.testing.assert_array_equal(za[k], zb[k])
    assert len((tmp_path / "a" / "rows.jsonl").read_text().splitlines()) == 3


@pytest.mark.slow
def test_ray_executor_matches_serial(tmp_path):
    ray = pytest.importorskip("ray", reason="the Ray executor needs the 'ray' extra: pip install 'microinspect[ray]'")
    jobs = _tiny_jobs(tmp_path / "a")[:1]
    serial = run_jobs(jobs, tmp_path / "a", "serial", progress=False)
    try:
        via_ray = run_jobs(_tiny_jobs(tmp_path / "b")[:1], tmp_path / "b", "ray", workers=1, progress=False)
    finally:
        ray.shutdown()
    assert via_ray[0].ok, via_ray[0].error
    assert _comparable(serial[0]) == _comparable(via_ray[0])


@pytest.mark.slow
def test_tiny_noise_study_writes_its_folder(tmp_path):
    opts = StudyOptions(tmp_path, scenes=("trap",), seeds=1, sigmas=(0.5,), feedback=(True,), progress=False, **TINY)
    (res,) = evaluate("noise", opts)
    d = tmp_path / "noise"
    assert (d / "rows.jsonl").exists() and (d / "results.csv").exists()
    back = StudyResult.from_json(json.loads((d / "study.json").read_text()))
    assert back.table == res.table and len(back.rows) == 1 and back.rows[0].ok
    assert res.table[0]["n"] == 1 and res.table[0]["gps_noise_m"] == 0.5


def test_capture_recovery_on_synthetic_captures():
    from microinspect.evaluation.studies import capture_recovery

    caps = [{"stamp_s": t, "true_error_deg": e} for t, e in
            [(1.0, 0.02), (2.0, 0.03), (3.0, 0.02), (4.5, 1.5), (5.0, 0.9), (5.5, 0.1), (6.0, 0.05), (7.0, 0.03)]]
    r = capture_recovery(caps, 4.0)
    assert r["recovery_s"] == pytest.approx(1.5) and r["peak_deg"] == 1.5 and r["threshold_deg"] == 0.2
    never = capture_recovery([{"stamp_s": 1.0, "true_error_deg": 0.02}, {"stamp_s": 5.0, "true_error_deg": 2.0}], 4.0)
    assert never["recovery_s"] is None
    assert capture_recovery([{"stamp_s": 5.0, "true_error_deg": 0.01}], 4.0)["recovery_s"] == 0.0


def test_bias_study_jobs_table_and_verdicts(tmp_path, monkeypatch):
    """The bias study's variants reach RunSpec, and its table and verdicts follow the rows (fake runs)."""
    seen = []

    def fake(job):
        seen.append(job)
        spec = ex._spec(job)  # the job's run fields must make a valid RunSpec
        refine = spec.pipeline.refine.enabled
        biased = spec.zero_offset_deg != (0.0, 0.0)
        err = 0.05 if refine or not biased else 1.6
        cov = 0.999 if refine or not biased else 0.96
        caps = [{"task": i, "true_error_deg": (1.6 if i < 2 and biased else err), "measured_error_deg": err}
                for i in range(8)]
        summary = {"footprint_coverage": cov, "captured_coverage": cov - 0.01,
                   "zero_offset": {"estimated_deg": {"pan_deg": 1.3, "tilt_deg": -1.0}} if refine else {}}
        return RunRow(job.key, job.study, job.scene, job.seed, job.gps_noise_m, job.feedback, ex._row_params(job),
                      summary, caps)

    monkeypatch.setattr(ex, "run_job", fake)
    opts = StudyOptions(tmp_path, scenes=("tree",), seeds=1, progress=False)
    (res,) = evaluate("bias", opts)
    labels = [j.label for j in seen]
    assert labels == ["unbiased", "biased", "biased+refine", "zoom3.7-unbiased", "zoom3.7-biased",
                      "zoom3.7-biased+refine@12"]
    zoomed = ex._spec(seen[-1])
    assert zoomed.ins_hfov_deg == 3.7 and zoomed.register_hfov_deg == 12.0 and zoomed.zero_offset_deg == (1.3, -1.0)
    by = {t["variant"]: t for t in res.table}
    assert by["biased"]["true_error_mean_after5_deg"] == pytest.approx(1.6)
    assert by["biased+refine"]["true_error_mean_after5_deg"] == pytest.approx(0.05)
    assert by["biased+refine"]["est_pan_deg"] == pytest.approx(1.3)
    met = {v["name"]: v["met"] for v in res.verdicts}
    assert met == {"refined pointing error after 5 windows (tree)": True, "footprint coverage restored (tree)": True}
    # Variants can be picked.
    seen.clear()
    evaluate("bias", StudyOptions(tmp_path / "b", scenes=("car",), seeds=1, progress=False,
                                  extra={"variants": ["biased"]}))
    assert [j.label for j in seen] == ["biased"]
