"""``microinspect calibrate`` and ``calibrate synth`` end to end, and the errors a user meets."""

from __future__ import annotations

import math
import shutil

import cv2
import numpy as np
import pytest
import yaml

from microinspect.cli.main import main
from microinspect.geometry.kinematics import mounting_angles_deg
from microinspect.io.calibration_file import load_calibration

CHARUCO = "5:4:0.08:0.06:DICT_4X4_50"
# A rig on which the default 0.4 x 0.3 m board is readable in both cameras at 1.4-1.8 m (on the 120 deg / 12 deg
# simulation rig its markers are 4-7 px in the navigation view: see test_calibration_markers).
SYNTH_ARGS = ["--charuco", CHARUCO, "--placements", "3", "--orientations", "3", "--nav-hfov-deg", "90",
              "--ins-hfov-deg", "40", "--distance-m", "1.4:1.8", "--pan-offset-deg", "1.3", "--tilt-offset-deg",
              "-1.0", "--mounting-roll-deg", "0.5", "--seed", "2"]


def _run(capsys, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def synth_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synth") / "samples"
    assert main(["calibrate", "synth", "--out", str(folder), *SYNTH_ARGS]) == 0
    return folder


def _copy(folder, tmp_path):
    dst = tmp_path / "samples"
    shutil.copytree(folder, dst)
    return dst


def _calibrate_args(folder, out, *extra):
    return ["calibrate", "--samples", folder, "--nav-info", folder / "nav.yaml", "--ins-info", folder / "ins.yaml",
            "--charuco", CHARUCO, "-o", out, *extra]


def test_synth_writes_a_complete_sample_folder(synth_folder):
    names = {p.name for p in synth_folder.iterdir()}
    assert {"samples.csv", "nav.yaml", "ins.yaml", "truth.yaml"} <= names
    assert sum(n.startswith("nav_p") for n in names) == sum(n.startswith("ins_p") for n in names) == 9
    assert cv2.imread(str(synth_folder / "ins_p0_o0.png"), cv2.IMREAD_UNCHANGED).shape == (720, 1280)
    truth, doc = load_calibration(synth_folder / "truth.yaml")
    assert doc.method == "synthetic-truth"
    # the pan zero-offset is folded into G_T_N (yaw), the tilt zero-offset into the mounting pitch
    assert mounting_angles_deg(truth.C_T_Gt)["pitch_deg"] == pytest.approx(-1.0, abs=1e-9)
    assert mounting_angles_deg(truth.C_T_Gt)["roll_deg"] == pytest.approx(0.5, abs=1e-9)


@pytest.mark.slow
def test_calibrate_on_synth_recovers_the_truth(synth_folder, tmp_path, capsys):
    out, report = tmp_path / "calib.yaml", tmp_path / "report"
    code, stdout, err = _run(capsys, *_calibrate_args(synth_folder, out, "--report", report))
    assert code == 0, err
    model, doc = load_calibration(out)
    truth, _ = load_calibration(synth_folder / "truth.yaml")
    assert math.degrees(truth.G_T_N.angle_to(model.G_T_N)) < 0.1
    assert np.linalg.norm(truth.G_T_N.t - model.G_T_N.t) < 0.004
    est, tru = mounting_angles_deg(model.C_T_Gt), mounting_angles_deg(truth.C_T_Gt)
    assert est["roll_deg"] == pytest.approx(tru["roll_deg"], abs=0.05)
    assert est["pitch_deg"] == pytest.approx(tru["pitch_deg"], abs=0.05)
    assert doc.method == "auto"
    sel, unc = doc.model_selection, doc.uncertainty
    assert "mount roll" in sel["free_terms"] and sel["reason"]
    assert set(sel["free_terms"]) <= set(unc["sigma"]) and unc["pointing_sigma_deg"] > 0
    assert [f["term"] for f in sel["fixed"]] == unc["fixed"]
    assert doc.samples.used + len(doc.samples.rejected) + len(doc.samples.skipped) == 9
    assert doc.samples.used >= 7
    assert doc.reprojection_rms_px["ins"] < 0.5 and doc.reprojection_rms_px["nav"] < 0.5
    assert doc.target["kind"] == "charuco"
    for line in ("G_T_N rotation", "G_T_N translation", "mounting attitude", "reprojection RMS", "written",
                 "model ", "1-sigma G_T_N", "pointing sigma"):
        assert line in stdout
    pngs = sorted(p.name for p in report.glob("*.png"))
    assert sum(p.startswith("accepted_") for p in pngs) == 3
    assert sum(p.startswith("rejected_") for p in pngs) == len(doc.samples.rejected)


def test_refuses_to_overwrite_without_force(synth_folder, tmp_path, capsys):
    out = tmp_path / "calib.yaml"
    out.write_text("keep me\n")
    code, _, err = _run(capsys, *_calibrate_args(synth_folder, out, "--method", "paper"))
    assert code == 1
    assert "exists; pass --force" in err and err.count("\n") == 1
    assert out.read_text() == "keep me\n"
    code, _, err = _run(capsys, *_calibrate_args(synth_folder, out, "--method", "paper", "--force"))
    assert code == 0, err
    assert yaml.safe_load(out.read_text())["method"] == "paper"


def test_target_in_one_camera_is_skipped_and_counted(synth_folder, tmp_path, capsys):
    folder = _copy(synth_folder, tmp_path)
    blank = np.full((720, 1280), 128, np.uint8)
    cv2.imwrite(str(folder / "ins_p1_o2.png"), blank)
    out = tmp_path / "calib.yaml"
    code, stdout, err = _run(capsys, *_calibrate_args(folder, out, "--method", "paper"))
    assert code == 0, err
    doc = yaml.safe_load(out.read_text())
    assert doc["samples"]["skipped"] == [{"sample": "nav_p1_o2",
                                          "reason": "target seen only by the navigation camera"}]
    assert "skipped   nav_p1_o2: target seen only by the navigation camera" in stdout
    assert doc["samples"]["used"] + len(doc["samples"]["rejected"]) == 8


def test_fewer_than_three_usable_samples(synth_folder, tmp_path, capsys):
    folder = _copy(synth_folder, tmp_path)
    lines = (folder / "samples.csv").read_text().splitlines()
    (folder / "samples.csv").write_text("\n".join(lines[:3]) + "\n")  # header + 2 samples
    out, report = tmp_path / "calib.yaml", tmp_path / "report"
    code, _, err = _run(capsys, *_calibrate_args(folder, out, "--report", report))
    assert code == 1
    assert "only 2 usable sample(s) of 2 (need at least 3" in err
    assert not out.exists() and not report.exists()


def test_unreadable_image_names_the_file_and_writes_nothing(synth_folder, tmp_path, capsys):
    folder = _copy(synth_folder, tmp_path)
    (folder / "ins_p2_o1.png").write_bytes(b"\x89PNG broken")
    out, report = tmp_path / "calib.yaml", tmp_path / "report"
    code, _, err = _run(capsys, *_calibrate_args(folder, out, "--report", report))
    assert code == 1
    assert err.startswith("error: cannot read image ") and "ins_p2_o1.png" in err and err.count("\n") == 1
    assert not out.exists() and not report.exists()


def test_image_size_not_matching_the_intrinsics(synth_folder, tmp_path, capsys):
    out = tmp_path / "calib.yaml"
    args = ["calibrate", "--samples", synth_folder, "--nav-info", synth_folder / "ins.yaml", "--ins-info",
            synth_folder / "ins.yaml", "--charuco", CHARUCO, "-o", out]
    code, _, err = _run(capsys, *args)
    assert code == 1
    assert "navigation image" in err and "nav_p0_o0.png is 640x480 but the navigation camera_info says 1280x720" in err
    assert not out.exists()


def test_bag_without_the_named_topics_lists_its_topics(synth_folder, tmp_path, capsys):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Int32 = ts.types["std_msgs/msg/Int32"]
    bag = tmp_path / "bag"
    with Writer(bag, version=8) as w:
        c = w.add_connection("/camera/left/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        c2 = w.add_connection("/counter", Int32.__msgtype__, typestore=ts)
        w.write(c2, 1, ts.serialize_cdr(Int32(data=1), Int32.__msgtype__))
        del c
    out = tmp_path / "calib.yaml"
    args = ["calibrate", "--samples", bag, "--nav-info", synth_folder / "nav.yaml", "--ins-info",
            synth_folder / "ins.yaml", "-o", out, "--nav-topic", "/nav/image", "--ins-topic", "/ins/image",
            "--gimbal-topic", "/gimbal/attitude"]
    code, _, err = _run(capsys, *args)
    assert code == 1
    assert "has no topic /nav/image (navigation image), /ins/image (inspection image), /gimbal/attitude" in err
    assert "it has: /camera/left/image_raw (sensor_msgs/msg/Image), /counter (std_msgs/msg/Int32)" in err
    assert not out.exists()
    code, _, err = _run(capsys, "calibrate", "--samples", bag, "--nav-info", synth_folder / "nav.yaml",
                        "--ins-info", synth_folder / "ins.yaml", "-o", out)
    assert code == 1 and "name its topics (--nav-topic, --ins-topic, --gimbal-topic)" in err


def test_usage_errors(tmp_path, capsys):
    code, _, err = _run(capsys, "calibrate", "--samples", tmp_path)
    assert code == 1 and "missing --nav-info, --ins-info, -o/--output" in err
    code, _, err = _run(capsys, "calibrate", "--samples", tmp_path, "--nav-info", "a", "--ins-info", "b", "-o", "c",
                        "--marker", "DICT_4X4_50:23:0.185", "--charuco", CHARUCO)
    assert code == 1 and "either --marker or --charuco" in err
    code, _, err = _run(capsys, "calibrate", "--samples", tmp_path, "--nav-info", "a", "--ins-info", "b", "-o", "c",
                        "--marker", "DICT_4X4_50:23")
    assert code == 1 and "expected DICT:ID:SIDE_M" in err
    code, _, err = _run(capsys, "calibrate", "--samples", tmp_path, "--nav-info", "a", "--ins-info", "b", "-o", "c")
    assert code == 1 and "camera_info file not found: a" in err


def test_synth_refuses_to_overwrite(synth_folder, capsys):
    code, _, err = _run(capsys, "calibrate", "synth", "--out", synth_folder, "--placements", "1")
    assert code == 1 and "already holds files" in err and "--force" in err


def test_synth_warns_when_the_target_is_too_small(tmp_path, capsys):
    # The default board on the 120 deg / 12 deg simulation rig: unreadable in the navigation view.
    code, stdout, err = _run(capsys, "calibrate", "synth", "--out", tmp_path / "s", "--charuco", CHARUCO,
                             "--placements", "1", "--orientations", "2", "--seed", "1")
    assert code == 0, err
    assert "found in both images in only 0 of 2 samples" in stdout and "markers at about" in stdout


def test_library_errors_are_calibration_errors(synth_folder, tmp_path):
    from microinspect.calibration.tool import parse_charuco_spec, parse_marker_spec, run_calibration
    from microinspect.errors import CalibrationError, InputError

    board = parse_charuco_spec(CHARUCO)
    nav, ins = synth_folder / "nav.yaml", synth_folder / "ins.yaml"
    out = tmp_path / "calib.yaml"
    out.write_text("x")
    with pytest.raises(CalibrationError, match="calib.yaml exists; pass --force"):
        run_calibration(synth_folder, nav, ins, board, output=out)
    # the wrong target: nothing is found in either image, so nothing is usable
    with pytest.raises(CalibrationError, match=r"only 0 usable sample\(s\) of 9 .*9 target seen by neither camera"):
        run_calibration(synth_folder, nav, ins, parse_marker_spec("DICT_4X4_50:23:0.185"), output=tmp_path / "b.yaml")
    assert not (tmp_path / "b.yaml").exists()
    with pytest.raises(CalibrationError, match="neither a sample folder"):
        run_calibration(tmp_path, nav, ins, board)
    with pytest.raises(InputError, match="method: expected one of"):
        run_calibration(synth_folder, nav, ins, board, method="best")
    with pytest.raises(InputError, match="expected SX:SY:SQUARE_M:MARKER_M:DICT"):
        parse_charuco_spec("5:4:0.08")
