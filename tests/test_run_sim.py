"""A whole inspection in the simulator, end to end (slow: it renders)."""

from __future__ import annotations

import json

import pytest

from microinspect.cli.main import main
from microinspect.interfaces.config import PipelineConfig
from microinspect.sim.session import RunSpec, run_inspection

pytestmark = pytest.mark.slow


def test_trap_sweep_end_to_end(tmp_path):
    spec = RunSpec(scene="trap", pipeline=PipelineConfig(max_sweeps=1), max_time_s=60.0)
    r = run_inspection(spec, tmp_path / "run")
    s = r.summary
    assert s["finished"] and s["collisions"] == 0
    assert s["captures"] >= s["windows_planned"] - s["windows_failed"] > 3
    assert s["captured_coverage"] > 0.9 and s["footprint_coverage"] >= s["captured_coverage"]
    assert s["true_error_mean_deg"] < 0.3
    assert (tmp_path / "run" / "summary.json").exists() and (tmp_path / "run" / "overview.png").exists()
    assert len(list((tmp_path / "run" / "captures").glob("*.png"))) == s["captures"]
    # Detections are back-projected onto the surface: about the window's distance in front of the nav camera.
    dets = [(d, c) for c in r.captures for d in c.detections]
    assert dets and s["micro_targets_found"] > 0
    for d, c in dets:
        assert d.p_N is not None and abs(d.p_N[2] - c.depth_m) < 0.2


def test_open_loop_run_and_cli(tmp_path, capsys):
    rc = main(["run", "--scene", "trap", "--no-feedback", "--max-time", "40", "--quiet", "--out", str(tmp_path / "o")])
    assert rc == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["feedback"] is False and summary["captures"] > 0
    assert "tracker" not in summary["components"] and summary["components"]["segmentor"]["name"] == "color"
    assert "captured coverage" in capsys.readouterr().out


def test_bad_disturbance_is_a_one_line_error(tmp_path, capsys):
    assert main(["run", "--disturbance", "1,2", "--out", str(tmp_path / "x")]) == 1
    assert "--disturbance" in capsys.readouterr().err


def test_yolo_backends_without_checkpoint_name_the_shipped_one_and_the_fix(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MICROINSPECT_MODELS", str(tmp_path / "empty"))
    rc = main(["run", "--scene", "tree", "--segmentor", "yolo-onnx", "--max-time", "2", "--quiet",
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc != 0 and "yolo11n-seg-surface.onnx" in err and "MICROINSPECT_MODELS" in err


def test_tree_run_with_the_shipped_yolo_models(tmp_path, capsys):
    """The issue-9 path end to end: both shipped ONNX models in the simulated tree inspection (the classical
    components capture 100 % and find 13 of 14 targets here; see models/MODEL_CARD.md for the figures)."""
    out = tmp_path / "yolo"
    rc = main(["run", "--scene", "tree", "--segmentor", "yolo-onnx", "--detector", "yolo-onnx",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())
    assert s["finished"] and s["collisions"] == 0
    assert s["captured_coverage"] >= 0.97 and s["footprint_coverage"] >= 0.99
    assert s["micro_targets_found"] >= 12 and s["micro_targets_present"] == 14
    assert s["false_detections"] <= 10
    # The run folder names the models that produced it, with the shipped parameters.
    seg, det = s["components"]["segmentor"], s["components"]["detector"]
    assert seg["name"] == det["name"] == "yolo-onnx"
    assert seg["params"]["checkpoint"].endswith("yolo11n-seg-surface.onnx") and seg["params"]["box_margin"] == 0.5
    assert det["params"]["checkpoint"].endswith("yolo11n-microtargets.onnx") and det["params"]["conf"] == 0.40
    assert "yolo-onnx (yolo11n-seg-surface.onnx) / yolo-onnx (yolo11n-microtargets.onnx)" in capsys.readouterr().out


def test_scene_seed_flies_another_scene_of_the_same_kind(tmp_path):
    """--scene-seed changes the layout (where the insects sit), --seed only the noise; both are recorded."""
    def truth(*args):
        out = tmp_path / "-".join(args)
        assert main(["run", "--scene", "trap", "--max-time", "0.5", "--quiet", "--out", str(out), *args]) == 0
        doc = json.loads((out / "truth.json").read_text())
        return doc, json.loads((out / "summary.json").read_text())

    t0, s0 = truth("--seed", "3")
    t1, s1 = truth("--scene-seed", "2")
    assert (t0["scene_seed"], s0["scene_seed"], s0["seed"]) == (0, 0, 3)
    assert (t1["scene_seed"], s1["scene_seed"], s1["seed"]) == (2, 2, 0)
    where = [{m["name"]: m["position_W"] for m in t["micro_targets"]} for t in (t0, t1)]
    assert where[0] != where[1]
    assert main(["run", "--scene", "trap", "--scene-seed", "-1", "--out", str(tmp_path / "bad")]) == 1  # a usage error
