"""Bad input gets one line naming the problem and exit status 1, never a traceback, and implausible results are
refused: every case of issue 21's points 6 and 7, through the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from microinspect.cli.main import main
from microinspect.geometry.camera import Intrinsics
from microinspect.io.camera_info import camera_info_dict

ROOT = Path(__file__).resolve().parents[1]
DRONE = ROOT / "examples" / "drone.yaml"
SEG_ONNX = ROOT / "models" / "yolo11n-seg-surface.onnx"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The inputs the cases use: a small synthetic calibration folder, camera_info files, broken files."""
    d = tmp_path_factory.mktemp("bad")
    synth = d / "synth"
    assert main(["calibrate", "synth", "--out", str(synth), "--placements", "3", "--orientations", "2"]) == 0
    (d / "afile").write_text("not a folder")
    (d / "latin1.yaml").write_bytes("feedback: true  # r\xe9glage\n".encode("latin-1"))
    (d / "empty.yaml").write_text("")
    csv_dir = d / "latin1_samples"
    csv_dir.mkdir()
    (csv_dir / "samples.csv").write_bytes("nav_image,ins_image,pan_deg,tilt_deg,placement\n# caf\xe9\n"
                                          .encode("latin-1"))
    nav = camera_info_dict(Intrinsics.from_hfov(640, 480, 120.0), "nav")
    rows2 = {**nav, "camera_matrix": {**nav["camera_matrix"], "rows": 2}}
    (d / "rows2.yaml").write_text(yaml.safe_dump(rows2))
    (d / "nav_latin1.yaml").write_bytes(yaml.safe_dump(nav).encode() + "# \xe9\n".encode("latin-1"))
    doc = yaml.safe_load((synth / "truth.yaml").read_text())
    doc["nav_intrinsics"].update(width=1280, height=720)
    (d / "calib_1280.yaml").write_text(yaml.safe_dump(doc))
    # a bag whose metadata.yaml was cut off mid-write
    bag = d / "cut.mcap"
    bag.mkdir()
    (bag / "cut.mcap_0.mcap").write_bytes(b"\x89MCAP0\r\n")
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: 8\n  storage_identifier: mcap\n"
                                       "  custom_data:\n    microinspect.config: '{\"feedback\": tr")
    (d / "data.yaml").write_text("path: .\n")
    return d


def _synth_args(f, *extra, nav=None, ins=None):
    s = f / "synth"
    return ["calibrate", "--samples", str(s), "--nav-info", str(nav or s / "nav.yaml"), "--ins-info",
            str(ins or s / "ins.yaml"), *extra]


# (id, argv builder from the files folder, what the one line must say)
CASES = [
    # point 7: tracebacks before
    ("config-not-utf8", lambda f: ["run", "--config", str(f / "latin1.yaml"), "--out", str(f / "o")], "not UTF-8"),
    ("csv-not-utf8", lambda f: ["calibrate", "--samples", str(f / "latin1_samples"), "--nav-info",
                                str(f / "synth" / "nav.yaml"), "--ins-info", str(f / "synth" / "ins.yaml"),
                                "-o", str(f / "c.yaml")], "not UTF-8"),
    ("camera-info-not-utf8", lambda f: _synth_args(f, "-o", str(f / "c.yaml"), nav=f / "nav_latin1.yaml"),
     "not UTF-8"),
    ("run-out-unwritable", lambda f: ["run", "--out", str(f / "afile" / "x")], "cannot write there"),
    ("sim-out-unwritable", lambda f: ["sim", "--seconds", "1", "--out", str(f / "afile" / "x")], "cannot write"),
    ("fly-out-unwritable", lambda f: ["fly", "--config", str(DRONE), "--dry-run", "--out", str(f / "afile" / "x")],
     "cannot write"),
    ("evaluate-out-unwritable", lambda f: ["evaluate", "--study", "noise", "--seeds", "1", "--out",
                                           str(f / "afile" / "x")], "cannot write"),
    ("demo-out-unwritable", lambda f: ["demo", "--out", str(f / "afile" / "x")], "cannot write"),
    ("dataset-out-unwritable", lambda f: ["dataset", "--scene", "tree", "--frames", "1", "--out", str(f / "afile" / "x")],
     "cannot write"),
    ("train-out-unwritable", lambda f: ["train", "--task", "detect", "--data", str(f / "data.yaml"), "--out",
                                        str(f / "afile" / "x")], "cannot write"),
    ("synth-out-unwritable", lambda f: ["calibrate", "synth", "--out", str(f / "afile" / "x")], "cannot write"),
    ("calibrate-o-unwritable", lambda f: _synth_args(f, "-o", str(f / "afile" / "c.yaml")), "cannot create"),
    ("refine-o-unwritable", lambda f: ["calibrate", "refine", "--from", str(f / "synth"), "--calibration",
                                       str(f / "synth" / "truth.yaml"), "-o", str(f / "afile" / "c.yaml")],
     "cannot create"),
    ("synth-out-file", lambda f: ["calibrate", "synth", "--out", str(f / "afile")], "is a file, not a folder"),
    ("calibrate-o-dir-force", lambda f: _synth_args(f, "-o", str(f / "synth"), "--force"), "is a folder"),
    ("truncated-bag-metadata", lambda f: ["run", "--replay", str(f / "cut.mcap"), "--out", str(f / "o")],
     "damaged bag metadata"),
    ("disturbance-no-start", lambda f: ["run", "--disturbance", "paper@", "--out", str(f / "o")],
     "the start must be a number"),
    ("disturbance-start-abc", lambda f: ["run", "--disturbance", "paper@abc", "--out", str(f / "o")],
     "the start must be a number"),
    ("disturbance-start-negative", lambda f: ["run", "--disturbance", "paper@-5", "--out", str(f / "o")],
     ">= 0"),
    ("segmentor-checkpoint-without-backend", lambda f: ["run", "--segmentor-checkpoint", "x.onnx", "--out",
                                                        str(f / "o")], "loads no checkpoint"),
    ("detector-checkpoint-without-backend", lambda f: ["run", "--detector-checkpoint", "x.onnx", "--out",
                                                       str(f / "o")], "loads no checkpoint"),
    # point 6: accepted silently before
    ("calibration-implausible-translation", lambda f: _synth_args(f, "--marker", "DICT_4X4_50:23:18.5", "-o",
                                                                  str(f / "poor.yaml")), "implausible calibration"),
    ("calibrate-intrinsics-not-the-frames", lambda f: _synth_args(f, "-o", str(f / "c.yaml"),
                                                                  nav=f / "synth" / "ins.yaml"), "is 640x480 but"),
    ("run-intrinsics-not-the-frames", lambda f: ["run", "--calibration", str(f / "calib_1280.yaml"), "--quiet",
                                                 "--max-time", "2", "--out", str(f / "o1280")],
     "intrinsics are 1280x720"),
    ("segmentation-checkpoint-as-detector", lambda f: ["run", "--detector", "yolo-onnx", "--detector-checkpoint",
                                                       str(SEG_ONNX), "--quiet", "--max-time", "2", "--out",
                                                       str(f / "oseg")], "is a segment model"),
    ("camera-info-rows-2", lambda f: _synth_args(f, "-o", str(f / "c.yaml"), nav=f / "rows2.yaml"),
     "'camera_matrix.rows' must be 3"),
    ("empty-config", lambda f: ["run", "--config", str(f / "empty.yaml"), "--out", str(f / "o")], "is empty"),
]


@pytest.mark.parametrize("argv, expected", [pytest.param(a, e, id=i) for i, a, e in CASES])
def test_bad_input_is_one_line_and_exit_1(files, capsys, argv, expected):
    code = main(argv(files))
    err = capsys.readouterr().err.strip()
    assert code == 1, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert expected in lines[0]


def test_accept_poor_writes_the_implausible_calibration_with_its_reason(files, capsys):
    out = files / "accepted_poor.yaml"
    assert main(_synth_args(files, "--marker", "DICT_4X4_50:23:18.5", "--accept-poor", "-o", str(out))) == 0
    doc = yaml.safe_load(out.read_text())
    assert any("written with --accept-poor" in n and "from the gimbal centre" in n for n in doc["notes"])
    assert np.linalg.norm(np.asarray(doc["G_T_N"])[:3, 3]) > 1.0
