"""The evaluation suite's figures (plots.py) and its self-contained HTML report (report.py), on synthetic studies."""
from __future__ import annotations

import re

import matplotlib.image as mpimg
import numpy as np
import pytest

import microinspect
from microinspect.evaluation import plots
from microinspect.evaluation.report import write_index, write_study_report
from microinspect.evaluation.results import RunRow, StudyResult

SIGMAS = (0.0, 0.5, 1.0)


def _row(study, scene, seed, sigma, feedback, rng, **kw) -> RunRow:
    cap = float(np.clip((0.98 if feedback else 0.95 - 0.3 * sigma) + 0.02 * rng.standard_normal(), 0, 1))
    summary = {"captured_coverage": cap, "footprint_coverage": min(1.0, cap + 0.03),
               "true_error_mean_deg": 0.2, "est_error_mean_deg": 0.1, "collisions": 0}
    captures = [{"task": i, "est_error_deg": float(abs(rng.normal(0.1, 0.05))),
                 "true_error_deg": float(abs(rng.normal(0.3, 0.1))), "sharp": True} for i in range(12)]
    fields = {"key": f"{study}/{scene}/s{sigma:.2f}/fb{int(feedback)}/seed{seed}", "study": study, "scene": scene,
              "seed": seed, "gps_noise_m": sigma, "feedback": feedback, "params": {}, "summary": summary,
              "captures": captures, "wall_s": 1.5}
    fields.update(kw)
    return RunRow(**fields)


def _noise_study(rng, with_failure=True) -> StudyResult:
    rows = [_row("noise", scene, seed, s, fb, rng) for scene in ("car", "tree") for s in SIGMAS
            for fb in (True, False) for seed in range(3)]
    if with_failure:
        rows.append(RunRow(key="noise/car/s1.00/fb1/seed9", study="noise", scene="car", seed=9, gps_noise_m=1.0,
                           feedback=True, summary=None, error="SimError: drone <fell> & crashed"))
    return StudyResult(
        name="noise", params={"scenes": ["car", "tree"], "sigmas": list(SIGMAS), "seeds": 3, "executor": "process"},
        rows=rows,
        table=[{"scene": "car", "gps_noise_m": 1.0, "feedback": True, "captured_mean": 0.97}],
        verdicts=[{"name": "feedback_above_open_loop", "goal": "feedback > open loop at every sigma > 0",
                   "value": True, "met": True},
                  {"name": "captured_at_1m_feedback", "goal": ">= 0.90", "value": 0.85, "met": False}],
        notes=["a note with <script>alert(1)</script> in it"])


def _write_traces(path, rng, feedback: bool) -> None:
    """A synthetic sweep: a raster setpoint path; the axis follows it, pushed off at t = 5 s, returning with
    feedback and staying off without."""
    t = np.linspace(0.0, 10.0, 201)
    target_uv0 = np.stack([100 + 40 * t, 240 + 20 * np.sin(t)], axis=1)
    offset = np.where(t > 5.0, 30.0 * (np.exp(-(t - 5.0) * 2.0) if feedback else 1.0), 0.0)
    axis_uv0 = target_uv0 + np.stack([offset, -offset], axis=1) + 0.3 * rng.standard_normal((t.size, 2))
    target_W = np.stack([0.1 * t, np.zeros_like(t), np.full_like(t, 2.0)], axis=1)
    axis_W = target_W + np.stack([offset / 100.0, np.zeros_like(t), np.zeros_like(t)], axis=1)
    axis_uv0[:3] = np.nan  # the axis misses the surface for the first frames: a normal event
    np.savez(path, t=t, partition=np.zeros(t.size, int), target_uv0=target_uv0, axis_uv0=axis_uv0,
             target_W=target_W, axis_W=axis_W)


def _disturbance_study(rng, tmp_path) -> StudyResult:
    rows = []
    for fb in (False, True):
        rel = f"traces/fb{int(fb)}.npz"
        (tmp_path / "traces").mkdir(parents=True, exist_ok=True)
        _write_traces(tmp_path / rel, rng, fb)
        r = _row("disturbance", "car", 0, 0.0, fb, rng, traces_file=rel)
        r.summary["disturbances"] = [{"force_N": [-50, -100, 0], "frame": "nav", "start_s": 5.0,
                                      "duration_s": 0.004}]
        rows.append(r)
    table = [{"feedback": False, "recovery_time_s": None}, {"feedback": True, "recovery_time_s": 1.7}]
    return StudyResult(name="disturbance", params={"scenes": ["car"]}, rows=rows, table=table,
                       verdicts=[{"name": "feedback_recovers", "goal": "< 5 s", "value": 1.7, "met": True}])


def _calibration_study(rng) -> StudyResult:
    table = [{"method": "marker", "rot_err_deg": 0.21, "trans_err_mm": 4.2},
             {"method": "charuco", "rot_err_deg": 0.08, "trans_err_mm": 1.9},
             {"calibration": "true", "captured_coverage": 0.97, "footprint_coverage": 0.99,
              "true_error_mean_deg": 0.12},
             {"calibration": "estimated", "captured_coverage": 0.95, "true_error_mean_deg": None},
             {"flown_with": "nothing"}]  # a row without any of the keys: tolerated
    rows = [_row("calibration", "car", 0, 0.0, True, rng, params={"calibration": lab}) for lab in ("true", "est")]
    # the calibration tool's verdict records say passed/detail rather than met/value
    verdicts = [{"name": "marker rotation within 0.5 deg", "passed": True, "detail": "0.21 deg"}]
    return StudyResult(name="calibration", rows=rows, table=table, verdicts=verdicts)


def _assert_png(path, min_bytes=5_000):
    assert path.exists(), path
    assert path.stat().st_size > min_bytes
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    # not a blank canvas: something was drawn
    assert float(np.std(img[..., :3])) > 0.01


@pytest.fixture
def rng():
    return np.random.default_rng(6)


def test_plot_noise_writes_png(tmp_path, rng):
    out = plots.plot_noise(_noise_study(rng), tmp_path / "noise.png")
    _assert_png(out)


def test_plot_disturbance_writes_png(tmp_path, rng):
    study = _disturbance_study(rng, tmp_path)
    out = plots.plot_disturbance(study, tmp_path, tmp_path / "dist.png")
    _assert_png(out)
    assert plots._recovery_s(study, True) == pytest.approx(1.7)
    assert plots._recovery_s(study, False) is None
    assert plots._push_time_s(study.rows[0]) == pytest.approx(5.0)


def test_plot_pointing_and_calibration_write_png(tmp_path, rng):
    _assert_png(plots.plot_pointing(_noise_study(rng), tmp_path / "p.png"))
    _assert_png(plots.plot_calibration(_calibration_study(rng), tmp_path / "c.png"))


@pytest.mark.parametrize("name", ["noise", "disturbance", "pointing", "calibration", "something_else"])
def test_empty_and_failed_studies_draw_no_data(tmp_path, name):
    failed = RunRow(key=f"{name}/car/x", study=name, scene="car", seed=1, gps_noise_m=0.5, feedback=True,
                    error="boom", traces_file="missing.npz")
    for i, study in enumerate((StudyResult(name=name), StudyResult(name=name, rows=[failed]))):
        sdir = tmp_path / f"{name}{i}"
        figs = plots.plot_study(study, sdir)
        assert figs, "every study gets at least one figure"
        for rel in figs.values():
            _assert_png(sdir / rel, min_bytes=2_000)
        assert not study.notes, study.notes  # no figure raised


def test_plot_study_dispatch(tmp_path, rng):
    assert set(plots.plot_study(_noise_study(rng), tmp_path)) == {"noise"}
    assert set(plots.plot_study(_calibration_study(rng), tmp_path)) == {"calibration", "pointing"}
    dist = _disturbance_study(rng, tmp_path)
    figs = plots.plot_study(dist, tmp_path)
    assert set(figs) == {"disturbance"} and (tmp_path / figs["disturbance"]).exists()


def _no_external_refs(text: str) -> None:
    # base64 may spell "http" by chance, so check what each reference is rather than grep for "http"
    for kind, attr in re.findall(r'(src|href)\s*=\s*"([^"]*)"', text):
        if kind == "src":
            assert attr.startswith("data:image/png;base64,"), attr[:80]
        else:
            assert attr.startswith("#") and "http" not in attr, attr
    stripped = re.sub(r'data:image/png;base64,[A-Za-z0-9+/=]+', "", text)
    assert "http" not in stripped and "url(" not in stripped
    assert "<script" not in text.lower()
    assert "<link" not in text.lower()


def test_study_report_is_self_contained_and_escaped(tmp_path, rng):
    study = _noise_study(rng)
    path = write_study_report(study, tmp_path)
    assert path == tmp_path / "report.html"
    text = path.read_text(encoding="utf-8")
    assert study.figures == {"noise": "noise.png"}
    assert text.count("data:image/png;base64,") == 1
    for v in study.verdicts:
        assert v["name"] in text
    assert 'class="met"' in text and 'class="missed"' in text
    # the note and the failed run's error are escaped, not interpreted
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    assert "SimError: drone &lt;fell&gt; &amp; crashed" in text
    assert "noise/car/s1.00/fb1/seed9" in text
    assert f"<td>microinspect version</td><td>{microinspect.__version__}</td>" in text
    assert "<td>executor</td><td>process</td>" in text
    _no_external_refs(text)


def test_index_embeds_every_study(tmp_path, rng):
    studies = [_noise_study(rng), _disturbance_study(rng, tmp_path / "disturbance"), _calibration_study(rng)]
    path = write_index(studies, tmp_path)
    text = path.read_text(encoding="utf-8")
    for s in studies:
        assert f'id="{s.name}"' in text
        for v in s.verdicts:
            assert v["name"] in text
    assert "3 of 4 verdicts met" in text
    assert "0.21 deg" in text
    assert text.count("data:image/png;base64,") == 4  # noise, disturbance, calibration + its pointing
    assert "&lt;script&gt;" in text
    _no_external_refs(text)


def test_report_reads_nested_study_options(tmp_path, rng):
    """studies.py nests the CLI options under params["options"] and carries a long pipeline config."""
    study = _noise_study(rng)
    study.params = {"version": "9.9.9", "options": {"executor": "ray", "workers": 4, "seeds": 3},
                    "pipeline_config": {f"field_{i}": i for i in range(80)}, "sigmas": [0.0, 0.5]}
    text = write_study_report(study, tmp_path).read_text(encoding="utf-8")
    assert "<td>microinspect version</td><td>9.9.9</td>" in text
    assert "<td>executor</td><td>ray (4 workers)</td>" in text
    assert "<details><summary>pipeline_config</summary>" in text and "field_79" in text
    _no_external_refs(text)


def test_push_outside_the_trace_is_not_marked_on_the_path(tmp_path, rng):
    study = _disturbance_study(rng, tmp_path)
    for r in study.rows:  # the layout studies.py writes: the push time in params, no summary copy
        r.summary.pop("disturbances")
        r.params = {"push_start_s": 50.0}
    assert plots._push_time_s(study.rows[0]) == pytest.approx(50.0)
    plots.plot_disturbance(study, tmp_path, tmp_path / "d.png")  # must not raise
    fig, ax = plots.plt.subplots()
    r, tr = study.rows[0], plots._load_traces(tmp_path, study.rows[0].traces_file)
    plots._draw_uv_paths(ax, r, tr)
    labels = ax.get_legend_handles_labels()[1]
    plots.plt.close(fig)
    assert any("outside this trace" in lab for lab in labels), labels


def test_panels_follow_the_requested_scene_order(rng):
    study = _noise_study(rng)
    study.params["scenes"] = ["tree", "car"]
    rows = plots._ok_rows(study)
    assert plots._scenes(study, rows) == ["tree", "car"]
    study.params["scenes"] = ["tree"]  # a scene the params do not name still gets its panel
    assert plots._scenes(study, rows) == ["tree", "car"]
    assert plots._scenes(StudyResult(name="noise", params={"scenes": "car"}), []) == ["car"]
