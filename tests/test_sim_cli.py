"""``microinspect sim`` and ``microinspect bench sim``: clear one-line errors for bad input, a tiny run writes
frames, a contact sheet and a calibration file the calibration loader reads back as the true model."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("mujoco")

from microinspect.cli.main import main  # noqa: E402


@pytest.mark.parametrize("args, message", [
    (["--scene", "forest"], "unknown scene 'forest'"),
    (["--seconds", "-1"], "--seconds"),
    (["--gps-noise", "-0.5"], "--gps-noise"),
    (["--nav-every", "0"], "--nav-every"),
])
def test_bad_arguments_give_one_line_errors(tmp_path, capsys, args, message):
    code = main(["sim", "--out", str(tmp_path / "run"), *args])
    err = capsys.readouterr().err
    assert code == 1
    assert message in err and err.startswith("error:") and err.count("\n") == 1


def test_bad_choice_is_a_usage_error(tmp_path, capsys):
    assert main(["sim", "--out", str(tmp_path), "--gimbal-mode", "fpv"]) == 1
    assert "fpv" in capsys.readouterr().err


def test_a_short_run_writes_frames_sheet_and_true_calibration(tmp_path, capsys):
    import cv2

    from microinspect.io.calibration_file import load_calibration
    from microinspect.sim.config import SimConfig
    from microinspect.sim.env import SimEnv

    out = tmp_path / "run"
    code = main(["sim", "--scene", "probe", "--seconds", "0.6", "--out", str(out), "--targets", "0",
                 "--gimbal-mode", "follow"])
    assert code == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "wrote 2 navigation" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scene"] == "probe" and not summary["collision"]
    assert abs(summary["seconds"] - 0.6) < 1e-9
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[1] == 3 * 640
    nav = cv2.imread(str(out / "nav_0000.png"))
    assert nav.shape == (480, 640, 3) and nav.std() > 5  # a picture, not a blank
    model, doc = load_calibration(out / "calibration.yaml")
    assert doc.method == "simulator-truth"
    truth = SimEnv(SimConfig(scene="probe", render={"nav": False})).true_model()
    assert np.allclose(model.G_T_N.matrix, truth.G_T_N.matrix, atol=1e-9)
    assert json.loads((out / "true_parameters.json").read_text())["gimbal_mode"] == "follow"


@pytest.mark.slow
def test_inspection_views_are_centred_on_micro_targets(tmp_path, capsys):
    from microinspect.sim.config import SimConfig
    from microinspect.sim.preview import record_preview
    from microinspect.sim.world import probe_scene

    scene = probe_scene(2.5, spheres_W=[(2.45, 0.3, 2.2), (2.45, -0.4, 1.8)], sphere_radius_m=0.01)
    result = record_preview(SimConfig(scene="probe", gps_noise_m=0.2), 2.0, tmp_path, n_targets=2, scene=scene)
    assert len(result.inspections) == 2
    for c in result.summary["captures"]:
        assert c["true_pointing_error_deg"] < 0.2
        assert np.allclose(c["uv_ins"], [639.5, 359.5], atol=25)


@pytest.mark.slow
def test_bench_sim_prints_a_table_and_a_json_line(capsys):
    assert main(["bench", "sim", "--scene", "probe", "--seconds", "0.5"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    j = json.loads(lines[-1])
    assert j["bench"] == "sim" and set(j["rtf"]) == {"mujoco", "physics", "nav15", "nav30"}
    assert all(v > 0 for v in j["rtf"].values())
    assert any(line.startswith("physics") for line in lines)
