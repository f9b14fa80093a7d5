"""Damaged input files: the calibration file, a configuration file, a run folder's summary.json and
measurements.jsonl. Each gives one line naming the file, the field and the fix (exit 1), or a warning naming
what was assumed; never a traceback, never a silently different result."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest
import yaml

from cli_checks import one_line_error as _one_line_error
from microinspect.cli.main import main
from microinspect.errors import CalibrationError, ConfigError, InputError
from microinspect.geometry.transforms import gimbal_rotation
from microinspect.gimbal.correction import corrected_rotation
from microinspect.interfaces.values import ZeroOffset
from microinspect.io.calibration_file import file_from_model, load_calibration, save_calibration
from microinspect.io.config import load_config
from microinspect.pipeline.bias_measurements import load_measurements, measurement_record, write_measurements
from microinspect.pipeline.bias_model import predicted_center_uv
from microinspect.report.folder import check_version, load_run_folder
from microinspect.report.synthetic import write_synthetic_run


@pytest.fixture
def calib_doc(real_model) -> dict:
    """A calibration file's contents as the simulator writes them (gimbal_zero_offset_deg: null)."""
    doc = file_from_model(real_model, "simulator-truth").model_dump(mode="json")
    doc["gimbal_zero_offset_deg"] = None
    return doc


def _write(tmp_path, doc: dict, name: str = "calib.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


# --- 1. every field of the calibration file type-checked ------------------------------------------------------

@pytest.mark.parametrize("where, value, field, expected", [
    (("nav_intrinsics", "fx"), "abc", "nav_intrinsics.fx", "expected a number > 0"),
    (("nav_intrinsics", "width"), "wide", "nav_intrinsics.width", "expected an integer > 0"),
    (("ins_intrinsics", "cy"), [1, 2], "ins_intrinsics.cy", "expected a number"),
    (("ins_intrinsics", "height"), 720.5, "ins_intrinsics.height", "expected an integer > 0"),
    (("nav_intrinsics", "dist"), "none", "nav_intrinsics.dist", "expected a list of finite OpenCV distortion"),
    (("nav_intrinsics", "dist"), [0.1, 0.2, 0.3], "nav_intrinsics.dist", "expected 0, 4, 5, 8, 12 or 14"),
    (("nav_intrinsics",), 42, "nav_intrinsics", "expected a mapping of fx, fy, cx, cy, width, height"),
    (("G_T_N",), "abc", "G_T_N", "valid list"),
    (("samples", "used"), "many", "samples.used", "valid integer"),
    (("notes",), "hello", "notes", "valid list"),
    (("gimbal_zero_offset_deg",), {"pan": "abc"}, "gimbal_zero_offset_deg.pan", "valid number"),
    (("reprojection_rms_px",), {"nav": "abc"}, "reprojection_rms_px.nav", "valid number"),
])
def test_a_calibration_field_of_the_wrong_type_is_named_with_what_is_expected(tmp_path, calib_doc, where, value,
                                                                               field, expected):
    """'fx: abc' was ValueError: could not convert string to float: 'abc' (a traceback)."""
    node = calib_doc
    for k in where[:-1]:
        node = node[k]
    node[where[-1]] = value
    p = _write(tmp_path, calib_doc)
    with pytest.raises(CalibrationError) as e:
        load_calibration(p)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1 and msg.startswith(f"{p}: field '{field}'") and expected in msg, msg


def test_a_bad_intrinsics_value_names_the_file_path(tmp_path, calib_doc):
    """'calibration file: nav_intrinsics: intrinsics: focal lengths must be > 0' named no file."""
    calib_doc["nav_intrinsics"]["fx"] = -1.0
    p = _write(tmp_path, calib_doc)
    with pytest.raises(CalibrationError, match=r"field 'nav_intrinsics.fx': expected a number > 0") as e:
        load_calibration(p)
    assert str(e.value).startswith(str(p))


def test_a_valid_calibration_file_still_loads(tmp_path, calib_doc, real_model):
    calib_doc["nav_intrinsics"]["width"] = 640.0  # an integral float is an integer
    calib_doc["site"] = "orchard 4"  # a user's own field, unlike any of the schema's, is kept
    model, doc = load_calibration(_write(tmp_path, calib_doc))
    assert model.K_nav.width == 640 and model.K_nav.fx == pytest.approx(real_model.K_nav.fx)
    assert doc.model_extra["site"] == "orchard 4"


def test_a_damaged_calibration_file_is_one_line_in_every_command(tmp_path, calib_doc, capsys):
    """report DIR, run --calibration, evaluate --calibration and calibrate refine --calibration all died in
    float() / int()."""
    calib_doc["nav_intrinsics"]["fx"] = "abc"
    bad = _write(tmp_path, calib_doc, "bad.yaml")
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(3))
    (run.path / "calibration.yaml").write_text(bad.read_text())
    for argv in (["report", run.path],
                 ["run", "--scene", "trap", "--calibration", bad, "--max-time", "1", "--quiet", "--out",
                  tmp_path / "o"],
                 ["evaluate", "--study", "noise", "--scenes", "trap", "--seeds", "1", "--sigmas", "0",
                  "--calibration", bad, "--max-time", "1", "--quiet", "--workers", "1", "--out", tmp_path / "ev"],
                 ["calibrate", "refine", "--from", run.path, "--calibration", bad, "-o", tmp_path / "new.yaml"]):
        err = _one_line_error(capsys, argv)
        assert "calibration.yaml" in err or str(bad) in err, (argv, err)
        assert "field 'nav_intrinsics.fx': expected a number > 0" in err, (argv, err)
    assert not (tmp_path / "o").exists() and not (tmp_path / "new.yaml").exists()


# --- 2. unknown keys refused, the correctly spelt one present or not --------------------------------------------

def test_a_misspelt_key_is_refused_even_beside_the_correct_one(tmp_path, calib_doc, capsys):
    """gimbal_zero_offst_deg beside the simulator's 'gimbal_zero_offset_deg: null' was ignored: flown without."""
    calib_doc["gimbal_zero_offst_deg"] = {"pan": 1, "tilt": 0}
    p = _write(tmp_path, calib_doc)
    err = _one_line_error(capsys, ["run", "--scene", "trap", "--calibration", p, "--max-time", "1", "--quiet",
                                   "--out", tmp_path / "o"])
    assert str(p) in err and "unknown field 'gimbal_zero_offst_deg' (did you mean 'gimbal_zero_offset_deg'?)" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("where, key, field, meant", [
    (("nav_intrinsics",), "fxx", "nav_intrinsics.fxx", "fx"),
    (("samples",), "usd", "samples.usd", "used"),
    (("gimbal_zero_offset_deg",), "pann", "gimbal_zero_offset_deg.pann", "pan"),
])
def test_an_unknown_nested_key_is_refused_with_did_you_mean(tmp_path, calib_doc, where, key, field, meant):
    calib_doc["gimbal_zero_offset_deg"] = {"pan": 0.5, "tilt": 0.0}
    node = calib_doc
    for k in where:
        node = node[k]
    node[key] = 1
    p = _write(tmp_path, calib_doc)
    with pytest.raises(CalibrationError) as e:
        load_calibration(p)
    assert f"{p}: field '{field}': unknown field (did you mean '{meant}'?)" in str(e.value)


# --- 3. invalid YAML: where and how to fix it ---------------------------------------------------------------

def test_invalid_yaml_names_the_file_line_column_and_a_fix(tmp_path, calib_doc, capsys):
    text = "format: microinspect-calibration/1\nmethod: x\nG_T_N\n  - 1\n"  # 'G_T_N' without its colon
    p = tmp_path / "calib.yaml"
    p.write_text(text)
    with pytest.raises(CalibrationError) as e:
        load_calibration(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: not valid YAML at line 3, column 1") and "check the indentation and quoting at " \
        "line 3" in msg and len(msg.splitlines()) == 1, msg
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("feedback: true\npartition:\n  overlap: [0.2\n")
    with pytest.raises(ConfigError, match=r"not valid YAML at line 3, column 12: .*check the indentation and "
                                          r"quoting at line 3: close the '\[' or '\{'"):
        load_config(cfg)
    err = _one_line_error(capsys, ["run", "--scene", "trap", "--config", cfg, "--max-time", "1", "--quiet",
                                   "--out", tmp_path / "o"])
    assert str(cfg) in err and "line 3" in err


# --- 4. summary.json that is not an object ------------------------------------------------------------------

def test_a_summary_that_is_not_a_json_object_is_one_line(tmp_path, capsys):
    """'[]' was AttributeError: 'list' object has no attribute 'get' in check_version."""
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(3))
    (run.path / "summary.json").write_text("[]")
    err = _one_line_error(capsys, ["report", run.path])
    assert f"{run.path / 'summary.json'}: not a JSON object" in err and "rerun the inspection" in err
    with pytest.raises(InputError, match="not a JSON object"):
        check_version([], run.path)


# --- 5. measurements.jsonl with its last line cut short -----------------------------------------------------

def _measurement_run(tmp_path, model, n: int = 39):
    """A run folder: calibration.yaml and ``n`` registered captures with a 1.0 / -0.5 deg zero-offset."""
    rng = np.random.default_rng(7)
    run = tmp_path / "run"
    run.mkdir()
    save_calibration(file_from_model(model, "joint"), run / "calibration.yaml")
    offset = ZeroOffset.from_deg(1.0, -0.5)
    recs = []
    for k in range(n):
        R = gimbal_rotation(math.radians(rng.uniform(-25, 25)), math.radians(rng.uniform(-20, 15)))
        d = float(rng.uniform(2.5, 4.0))
        uv = predicted_center_uv(model, corrected_rotation(R, offset), d) + rng.normal(0.0, 0.2, 2)
        recs.append(measurement_record(task=k, stamp_s=3.0 * k, reported_G_R_Gt=R, depth_I_m=d, sigma_px=0.2,
                                       ok=True, measured_center_uv=uv, predicted_center_uv=uv, quality=0.9))
    write_measurements(run / "measurements.jsonl", recs)
    return run


def _tear_last_line(path):
    text = path.read_text()
    path.write_text(text[:-len(text.splitlines()[-1]) // 2])  # half the last line, no line end


def test_a_torn_last_measurement_line_is_skipped_with_a_warning(tmp_path, real_model, capsys):
    """A killed run's measurements.jsonl (its last line cut short) was refused whole: 'line 39: not valid JSON'."""
    run = _measurement_run(tmp_path, real_model)
    _tear_last_line(run / "measurements.jsonl")
    warnings: list[str] = []
    assert len(load_measurements(run / "measurements.jsonl", warnings=warnings)) == 38
    assert len(warnings) == 1 and "line 39: the last line is cut short" in warnings[0], warnings
    code = main(["calibrate", "refine", "--from", str(run), "-o", str(tmp_path / "refined.yaml")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "captures  38 registered" in out
    assert len(err.strip().splitlines()) == 1 and err.startswith("warning: ") and "line 39" in err \
        and "skipped" in err, err
    assert (tmp_path / "refined.yaml").is_file()


def test_a_bad_middle_measurement_line_is_still_an_error_with_a_fix(tmp_path, real_model, capsys):
    run = _measurement_run(tmp_path, real_model, n=5)
    lines = (run / "measurements.jsonl").read_text().splitlines(keepends=True)
    lines[2] = lines[2][:40] + "\n"
    (run / "measurements.jsonl").write_text("".join(lines))
    err = _one_line_error(capsys, ["calibrate", "refine", "--from", run, "-o", tmp_path / "refined.yaml"])
    assert f"{run / 'measurements.jsonl'}, line 3: not valid JSON" in err and "delete that line" in err
    # a last line that ends as a line does was written whole: damaged, not torn, so refused as well
    lines[2] = lines[3]
    lines[-1] = "{not json\n"
    (run / "measurements.jsonl").write_text("".join(lines))
    with pytest.raises(InputError, match="line 5: not valid JSON"):
        load_measurements(run / "measurements.jsonl")


# --- 6. the report's fallback target said, not silent -------------------------------------------------------

@pytest.fixture
def scene_run(tmp_path):
    """A synthetic run folder whose summary names its scene's smallest target (12 mm), as a simulated run's does."""
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(3))
    s = json.loads((run.path / "summary.json").read_text())
    s["smallest_target"] = {"mm": 12.0, "kind": "beetle"}
    (run.path / "summary.json").write_text(json.dumps(s))
    return run.path


def _report(capsys, caplog, run) -> tuple[dict, list[str]]:
    """``microinspect report RUN``: its JSON line and the fallback warnings it gave (logged: on stderr)."""
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        code = main(["report", str(run)])
    out, err = capsys.readouterr()
    assert code == 0, err
    warned = [r.getMessage() for r in caplog.records if "assumes a 1.5 mm smallest target" in r.getMessage()]
    assert all(len(w.splitlines()) == 1 for w in warned)
    return json.loads(out.strip().splitlines()[-1]), warned


def test_the_report_says_when_it_falls_back_to_the_default_target(scene_run, capsys, caplog):
    """Deleted or damaged, summary.json's target silently became 1.5 mm: coverage at resolution changed, rc 0."""
    good, w = _report(capsys, caplog, scene_run)
    assert good["budget_mm"] == pytest.approx(2.0) and not w, w
    summary = json.loads((scene_run / "summary.json").read_text())
    for damaged in ("abc", {"mm": "abc", "kind": "beetle"}, {"mm": -3}):
        (scene_run / "summary.json").write_text(json.dumps({**summary, "smallest_target": damaged}))
        got, w = _report(capsys, caplog, scene_run)
        assert len(w) == 1 and "summary.json" in w[0] and '"smallest_target" is unreadable' in w[0] \
            and "--target-mm" in w[0], w
        assert got["budget_mm"] == pytest.approx(0.25) and got["captures"] == good["captures"]
    (scene_run / "summary.json").unlink()
    got, w = _report(capsys, caplog, scene_run)
    assert len(w) == 1 and "no summary.json" in w[0] and "--target-mm" in w[0], w
    assert got["placed"] == good["placed"] and got["budget_mm"] == pytest.approx(0.25)


def test_a_summary_without_a_scene_target_keeps_the_documented_default_quietly(tmp_path, caplog):
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(3))  # a summary with no smallest_target
    with caplog.at_level(logging.WARNING):
        folder = load_run_folder(run.path)
    assert "smallest_target" not in folder.summary and not caplog.records



def test_a_users_own_key_beside_a_field_with_a_value_is_kept(tmp_path, calib_doc):
    """A file 'calibrate' wrote stopped loading when the user added 'note:' beside its 'notes', 'source:' beside
    the tool's 'sources' or 'created_by:' beside 'created' (each was taken for a misspelling)."""
    doc = {**calib_doc, "notes": ["from the bench"], "sources": {"nav": "x"}, "note": "re-shimmed the camera",
           "source": "bench rig 3", "created_by": "alice"}
    model, _ = load_calibration(_write(tmp_path, doc))
    assert model.K_nav.width == calib_doc["nav_intrinsics"]["width"]
    # Beside an empty right spelling a near name is still a misspelling.
    with pytest.raises(CalibrationError, match="gimbal_zero_offst_deg.*did you mean 'gimbal_zero_offset_deg'"):
        load_calibration(_write(tmp_path, {**calib_doc, "gimbal_zero_offst_deg": {"pan": 1.0, "tilt": 0.0}},
                                "c2.yaml"))
