"""What a user meets first: every command's help reads as written, and bad input is refused in one line with
nothing lost (no folder emptied, deleted or left half made)."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner

from cli_checks import one_line_error as _one_line_error
from interrupting import interrupt_when
from microinspect.cli.main import cli
from microinspect.errors import InputError
from microinspect.report.synthetic import write_synthetic_run


def _all_commands():
    """(path, command) of every command and subcommand of ``microinspect``."""
    ctx = click.Context(cli)
    todo = [((name,), cli.get_command(ctx, name)) for name in cli.list_commands(ctx)]
    while todo:
        path, cmd = todo.pop()
        yield path, cmd
        if isinstance(cmd, click.Group):
            sub = click.Context(cmd)
            todo += [((*path, n), cmd.get_command(sub, n)) for n in cmd.list_commands(sub)]


def test_every_help_prints_a_percent_sign_as_one():
    """Click does not %-format help texts: a '%%' in an option's help reaches the user as '%%'."""
    runner = CliRunner()
    seen = 0
    for path, _ in _all_commands():
        res = runner.invoke(cli, [*path, "--help"])
        assert res.exit_code == 0, (path, res.output)
        assert "%%" not in res.output, (path, [ln for ln in res.output.splitlines() if "%%" in ln])
        seen += 1
    assert seen > 20
    assert "about 20% of its" in runner.invoke(cli, ["run", "--help"]).output




@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """Two small synthetic run folders of one surface (no simulator)."""
    d = tmp_path_factory.mktemp("runs")
    return tuple(write_synthetic_run(d / name, np.random.default_rng(5), rows=1, cols=3).path for name in "ab")


@pytest.mark.parametrize("match_mm", ["0", "-1", "nan"])
def test_compare_refuses_a_match_distance_that_is_not_positive(two_runs, tmp_path, capsys, match_mm):
    a, b = two_runs
    err = _one_line_error(capsys, ["compare", a, b, "--out", tmp_path / "cmp", "--match-mm", match_mm])
    assert "--match-mm" in err and "> 0 mm" in err
    assert not (tmp_path / "cmp").exists()


def test_compare_refuses_a_folder_against_itself(two_runs, tmp_path, capsys):
    a, _ = two_runs
    err = _one_line_error(capsys, ["compare", a, a / ".", "--out", tmp_path / "cmp"])
    assert "are the same run folder" in err
    assert not (tmp_path / "cmp").exists()


def test_compare_never_deletes_a_run_folder_or_other_files_at_out(two_runs, tmp_path, capsys):
    """``--out`` used to be replaced whole: RUN_A itself, or any folder, was deleted for the comparison."""
    a, b = two_runs
    before = sorted(p.name for p in a.iterdir())
    err = _one_line_error(capsys, ["compare", a, b, "--out", a])
    assert "holds the run folder" in err and "choose another --out" in err
    assert sorted(p.name for p in a.iterdir()) == before
    err = _one_line_error(capsys, ["compare", a, b, "--out", a.parent])  # the folder above both runs
    assert "holds the run folder" in err and a.is_dir() and b.is_dir()
    other = tmp_path / "notes"
    other.mkdir()
    (other / "flight_log.txt").write_text("keep me")
    err = _one_line_error(capsys, ["compare", a, b, "--out", other])
    assert "not an earlier comparison" in err
    assert (other / "flight_log.txt").read_text() == "keep me"
    from microinspect.cli.main import main

    cmp = tmp_path / "cmp"
    assert main(["compare", str(a), str(b), "--out", str(cmp)]) == 0
    assert main(["compare", str(a), str(b), "--out", str(cmp)]) == 0  # an earlier comparison is replaced
    assert (cmp / "compare.json").is_file()


def test_compare_of_two_scenes_names_them_before_aligning(tmp_path, capsys):
    """A trap run against a car run failed the mosaic alignment with its scores and a question; the simulator's
    truth in both folders says at once which scenes they are."""
    import json

    a = write_synthetic_run(tmp_path / "trap", np.random.default_rng(5), rows=1, cols=3).path
    b = write_synthetic_run(tmp_path / "car", np.random.default_rng(99), rows=1, cols=3).path
    for run, scene in ((a, "trap"), (b, "car")):
        (run / "truth.json").write_text(json.dumps({"scene": scene, "scene_seed": 0, "day": 0, "micro_targets": []}))
    err = _one_line_error(capsys, ["compare", a, b, "--out", tmp_path / "cmp"])
    assert "simulator's trap (scene seed 0)" in err and "its car (scene seed 0)" in err and "not one surface" in err
    assert "alignment score" not in err
    assert not (tmp_path / "cmp").exists() and not (a / "report").exists()  # refused before anything was built


def test_compare_refuses_a_run_whose_summary_is_of_an_older_version(two_runs, tmp_path, capsys):
    """The version was read from the report's copy of the summary only: a folder whose summary.json says
    0.0.3 was compared as long as its report.json had been built."""
    import json
    import shutil

    from microinspect.cli.main import main

    a, b = two_runs
    assert main(["compare", str(a), str(b), "--out", str(tmp_path / "cmp0")]) == 0  # both reports built
    old = tmp_path / "old"
    shutil.copytree(b, old)
    s = json.loads((old / "summary.json").read_text())
    s["microinspect_version"] = "0.0.3"
    (old / "summary.json").write_text(json.dumps(s))
    err = _one_line_error(capsys, ["compare", a, old, "--out", tmp_path / "cmp"])
    assert "microinspect 0.0.3" in err and str(old) in err
    assert not (tmp_path / "cmp").exists()


def test_unknown_scene_is_said_without_pydantic_words(capsys, tmp_path):
    err = _one_line_error(capsys, ["sim", "--scene", "forest", "--seconds", "1", "--out", tmp_path / "s"])
    assert err == "error: simulator config: scene (--scene): unknown scene 'forest'; expected one of: tree, car, trap"


@pytest.mark.parametrize("bad", [["--scene", "forest"], ["--seed", "-1"], ["--nav-rate", "0"]],
                         ids=["scene", "seed", "nav-rate"])
def test_run_refuses_a_bad_simulator_value_before_touching_out(tmp_path, capsys, bad):
    """These were checked once the simulator was built, after --out was made (an empty folder left) or, with
    --force, emptied: a typo in --scene lost the earlier run."""
    fresh = tmp_path / "fresh"
    err = _one_line_error(capsys, ["run", *bad, "--max-time", "1", "--quiet", "--out", fresh])
    assert "simulator config:" in err and f"({bad[0]})" in err  # the option named, as for --max-time
    assert not fresh.exists()
    used = tmp_path / "used"
    used.mkdir()
    (used / "summary.json").write_text("{}")
    _one_line_error(capsys, ["run", *bad, "--max-time", "1", "--quiet", "--out", used, "--force"])
    assert (used / "summary.json").read_text() == "{}"


@pytest.mark.parametrize("case", ["calibration-sizes", "checkpoint-kind"])
def test_run_refused_after_the_simulator_starts_leaves_out_as_it_was(tmp_path, capsys, case):
    """The inputs checked once the simulator is up (a calibration of another camera size, a segmentation model
    given as the detector) are refused before --out is made, or emptied with --force."""
    import yaml

    from microinspect.calibration.tool import write_synthetic_folder

    if case == "calibration-sizes":
        synth = write_synthetic_folder(tmp_path / "synth", np.random.default_rng(0), placements=1, orientations=1,
                                       check_detection=False)
        doc = yaml.safe_load((synth.folder / "truth.yaml").read_text())
        doc["nav_intrinsics"].update(width=1280, height=720)
        (tmp_path / "calib_1280.yaml").write_text(yaml.safe_dump(doc))
        bad, said = ["--calibration", tmp_path / "calib_1280.yaml"], "intrinsics are 1280x720"
    else:
        seg = Path(__file__).resolve().parents[1] / "models" / "yolo11n-seg-surface.onnx"
        bad, said = ["--detector", "yolo-onnx", "--detector-checkpoint", seg], "is a segment model"
    fresh = tmp_path / "fresh"
    assert said in _one_line_error(capsys, ["run", "--scene", "trap", *bad, "--max-time", "1", "--quiet",
                                            "--out", fresh])
    assert not fresh.exists()
    used = tmp_path / "used"
    used.mkdir()
    (used / "summary.json").write_text("{}")
    assert said in _one_line_error(capsys, ["run", "--scene", "trap", *bad, "--max-time", "1", "--quiet",
                                            "--out", used, "--force"])
    assert (used / "summary.json").read_text() == "{}"


@pytest.mark.parametrize("bad", [["--placements", "0"], ["--orientations", "-2"], ["--distance-m", "3:2"]],
                         ids=["placements", "orientations", "distance"])
def test_calibrate_synth_refuses_bad_counts_before_touching_out(tmp_path, capsys, bad):
    fresh = tmp_path / "fresh"
    _one_line_error(capsys, ["calibrate", "synth", *bad, "--out", fresh])
    assert not fresh.exists()
    used = tmp_path / "used"
    used.mkdir()
    (used / "samples.csv").write_text("nav_image,ins_image,placement,pan_deg,tilt_deg\n")
    _one_line_error(capsys, ["calibrate", "synth", *bad, "--out", used, "--force"])
    assert (used / "samples.csv").is_file()


def test_evaluate_refuses_zero_workers_before_the_study_folder(tmp_path, capsys):
    """It drew the progress bar, made OUT/noise/rows.jsonl, then said 'workers must be >= 1'."""
    out = tmp_path / "eval"
    err = _one_line_error(capsys, ["evaluate", "--study", "noise", "--seeds", "1", "--workers", "0", "--out", out])
    assert "--workers" in err and "got 0" in err
    assert not out.exists()


@pytest.mark.parametrize("text, says", [
    ("feedbak: true\n", "feedbak: unknown field (did you mean 'feedback'?); correct its name or remove it"),
    ("partition:\n  ovrlap: 0.2\n", "partition.ovrlap: unknown field (did you mean 'overlap'?)"),
    ("partition:\n  zzz: 1\n", "partition.zzz: unknown field (the fields here: overlap, occupancy, variant, order)"),
    ("segmentor:\n  nme: color\n", "segmentor.nme: unknown field (did you mean 'name'?)"),  # not 'name: required'
    # a drone or node file's pipeline: section given whole to run --config
    ("pipeline:\n  dwell_s: 0.5\n  feedback: true\n", "pipeline: unknown field, but what it holds (dwell_s, "
     "feedback) are fields of this configuration's top level: write them there, without 'pipeline:'"),
    # two errors: the second is named too ('(and 1 more)' said nothing of it)
    ("feedbak: true\npartition:\n  overlap: 7\n", "(and 1 more: partition.overlap: Input should be less than"),
], ids=["top", "nested", "no-close-name", "meant-field-missing", "a-whole-section", "the-next-error"])
def test_a_typo_in_a_config_key_names_the_key_meant(tmp_path, capsys, text, says):
    """pydantic's 'Extra inputs are not permitted' named the key but not the fix."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text(text)
    err = _one_line_error(capsys, ["run", "--config", cfg, "--max-time", "1", "--quiet", "--out", tmp_path / "o"])
    assert says in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("key, typo, says", [
    ("  baud: ", "  buad: ", "mavlink.buad: unknown field (did you mean 'baud'?)"),
    ("    fourcc: YUYV", "    forcc: YUYV", "cameras.nav: forcc: unknown field (did you mean 'fourcc'?)"),  # CameraSpec
], ids=["mavlink", "camera"])
def test_a_typo_in_the_drone_config_names_the_key_meant(tmp_path, capsys, key, typo, says):
    drone = Path(__file__).resolve().parents[1] / "examples" / "drone.yaml"
    text = drone.read_text()
    assert key in text
    (tmp_path / "drone.yaml").write_text(text.replace(key, typo, 1))
    err = _one_line_error(capsys, ["fly", "--config", tmp_path / "drone.yaml", "--check-only"])
    assert says in err


def test_a_command_line_that_does_not_parse_is_one_line_and_exit_1_as_the_readme_says(tmp_path, capsys):
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert "so does a command line that does not parse" in readme
    (tmp_path / "afile").write_text("")
    err = _one_line_error(capsys, ["run", "--out", tmp_path / "afile"])
    assert "is a file" in err and err.endswith("; see 'microinspect run --help'")
    err = _one_line_error(capsys, ["run", "--foo"])
    assert "No such option '--foo'" in err and "--force" in err  # click's suggestion kept


def test_plan_from_says_what_the_folder_is_when_it_is_not_a_run(tmp_path, capsys):
    """A fly session folder (this version) was said to be 'written by microinspect 0.1.0; rerun that inspection
    with this version', and an empty folder 'written by a microinspect version that did not store it'."""
    import json

    from microinspect import __version__

    session = tmp_path / "session"
    (session / "inspection_000" / "plan").mkdir(parents=True)
    (session / "inspection_000" / "plan" / "plan.json").write_text("{}")
    (session / "summary.json").write_text(json.dumps({"microinspect_version": __version__, "dry_run": True}))
    argv = ["run", "--day", "1", "--max-time", "1", "--quiet", "--out", tmp_path / "o", "--plan-from"]
    err = _one_line_error(capsys, [*argv, session])
    assert "is a 'fly' session folder" in err and str(session / "inspection_000") in err
    (tmp_path / "empty").mkdir()
    err = _one_line_error(capsys, [*argv, tmp_path / "empty"])
    assert "not a run folder (no summary.json, no plan/)" in err
    old = tmp_path / "old"
    old.mkdir()
    (old / "summary.json").write_text(json.dumps({"microinspect_version": "0.0.3"}))
    assert "written by microinspect 0.0.3" in _one_line_error(capsys, [*argv, old])  # as before
    assert not (tmp_path / "o").exists()


def test_plan_from_a_run_of_another_simulated_surface_is_refused_and_the_summary_says_what_became_of_it(
        tmp_path, capsys):
    """A plan from the car flown on the tree could not be re-found: the run said so only in its events and
    partitioned afresh. Now another scene or scene seed is refused before the folder is touched, and the run's
    summary has a 'plan from' row: the windows re-found, or NOT RE-FOUND with the reason."""
    import json

    from microinspect.cli.main import main
    from microinspect.cli.run import format_summary

    car = tmp_path / "car"
    assert main(["run", "--scene", "car", "--max-time", "1", "--quiet", "--out", str(car)]) == 0
    capsys.readouterr()
    for argv, said in ((["--scene", "tree"], "a run of the simulator's car (scene seed 0), not of the tree (scene "
                                            "seed 0)"),
                       (["--scene", "car", "--scene-seed", "3"], "not of the car (scene seed 3)")):
        err = _one_line_error(capsys, ["run", *argv, "--day", "1", "--max-time", "1", "--quiet", "--plan-from", car,
                                       "--out", tmp_path / "o"])
        assert said in err and "fly --scene car --scene-seed 0, or plan afresh without --plan-from" in err, err
        assert not (tmp_path / "o").exists()
    assert main(["run", "--scene", "car", "--day", "1", "--max-time", "1", "--plan-from", str(car),
                 "--out", str(tmp_path / "day1")]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("plan from"))
    assert "windows of" in row and "re-found by registration" in row, row
    base = json.loads((tmp_path / "day1" / "summary.json").read_text())
    failed = {**base, "plan_from_result": {"kind": "plan_from_failed", "message": "no usable registration"}}
    assert "plan from" in format_summary(failed) and "NOT RE-FOUND: no usable registration" in format_summary(failed)


@pytest.mark.parametrize("argv, option", [
    (["run", "--max-time", "0"], "--max-time"),
    (["run", "--max-time", "inf"], "--max-time"),  # a traceback from the progress bar (int(inf)) before
    (["run", "--ins-hfov", "0"], "--ins-hfov"),
    (["run", "--register-hfov", "200"], "--register-hfov"),
    (["evaluate", "--study", "noise", "--seeds", "0"], "--seeds"),
    (["evaluate", "--study", "noise", "--max-time", "-1"], "--max-time"),
    (["evaluate", "--study", "noise", "--max-time", "inf"], "--max-time"),  # every run failed with it
    (["evaluate", "--study", "disturbance", "--push-duration", "0"], "--push-duration"),
    (["ros2", "sim", "--scene", "car", "--max-time", "-1"], "--max-time"),
], ids=["run-max-time", "run-max-time-inf", "run-ins-hfov", "run-register-hfov", "evaluate-seeds", "evaluate-max-time", "evaluate-max-time-inf",
        "evaluate-push-duration", "ros2-sim-max-time"])
def test_a_number_out_of_range_names_the_option_to_change(tmp_path, capsys, argv, option):
    """They named the library's parameter only ('max_time_s must be > 0'), not the option the user typed."""
    out = [] if argv[0] == "ros2" else ["--out", tmp_path / "o"]  # (ros2 sim writes no folder)
    err = _one_line_error(capsys, [*argv, *out])
    assert f"({option}): expected" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("option", ["--target-mm", "--px-across"])
def test_report_numbers_out_of_range_name_the_option(two_runs, capsys, option):
    err = _one_line_error(capsys, ["report", two_runs[0], option, "-1"])
    assert f"({option}): expected" in err


def test_report_and_compare_of_a_fly_session_folder_name_its_inspections(two_runs, tmp_path, capsys):
    """They said 'no calibration.yaml; the report needs the kinematic model flown (run folders written by
    'microinspect run' or 'fly' keep it)' of the folder 'fly' wrote."""
    import json
    import shutil

    from microinspect import __version__

    session = tmp_path / "session"
    session.mkdir()
    (session / "summary.json").write_text(json.dumps({"microinspect_version": __version__, "dry_run": True}))
    shutil.copytree(two_runs[0], session / "inspection_000")
    err = _one_line_error(capsys, ["report", session])
    assert "is a 'fly' session folder" in err and str(session / "inspection_000") in err
    err = _one_line_error(capsys, ["compare", session, two_runs[1], "--out", tmp_path / "cmp"])
    assert "is a 'fly' session folder" in err


def test_calibrate_refine_from_a_fly_session_folder_names_its_inspections(two_runs, tmp_path, capsys):
    """It said 'calibration file not found: SESSION/calibration.yaml; pass the one the run used'."""
    import shutil

    session = tmp_path / "session"
    session.mkdir()
    (session / "summary.json").write_text("{}")
    shutil.copytree(two_runs[0], session / "inspection_000")
    (session / "inspection_000" / "measurements.jsonl").write_text("")
    err = _one_line_error(capsys, ["calibrate", "refine", "--from", session, "--out", tmp_path / "c.yaml"])
    assert "--from " in err and "is a 'fly' session folder" in err and str(session / "inspection_000") in err


def test_ctrl_c_during_sim_leaves_a_complete_folder(tmp_path):
    """SIGINT mid-flight printed 'aborted' and left navigation PNGs only: no contact sheet, no calibration.yaml,
    no summary.json."""
    import json
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "sim"
    src = Path(__file__).resolve().parents[1] / "src"
    env = {**os.environ, "PYTHONPATH": str(src), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "microinspect.cli.main", "sim", "--scene", "trap", "--seconds",
                             "60", "--nav-every", "0.2", "--out", str(out)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, stderr = interrupt_when(proc, (out / "nav_0002.png").exists, signal.SIGINT, "navigation frame on disk")
    assert proc.returncode == 130, stderr
    assert "stopped by SIGINT" in stderr and "Traceback" not in stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["finished"] is False and s["interrupted"] == "SIGINT" and 0 < s["seconds"] < 60
    assert (out / "contact_sheet.png").is_file() and (out / "calibration.yaml").is_file()
    assert [f"nav_{k:04d}.png" for k in range(len(s["nav_frames"]))] == s["nav_frames"]


def _interrupt_once(argv, ready, sig=None, timeout_s=60.0):
    """Start ``microinspect argv``, wait until ``ready()`` is true, send ``sig`` (SIGINT); (exit status, stderr)."""
    import os
    import signal
    import subprocess
    import sys

    src = Path(__file__).resolve().parents[1] / "src"
    env = {**os.environ, "PYTHONPATH": str(src), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "microinspect.cli.main", *map(str, argv)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, stderr = interrupt_when(proc, ready, sig or signal.SIGINT, "sign of progress", timeout_s=timeout_s)
    return proc.returncode, stderr


def test_ctrl_c_during_dataset_says_what_is_kept_and_how_to_resume(tmp_path):
    """It printed 'aborted' only."""
    out = tmp_path / "ds"
    code, err = _interrupt_once(["dataset", "--scene", "trap", "--frames", "400", "--kind", "nav", "--out", out],
                                lambda: len(list((out / "nav" / "labels").glob("*/*.txt"))) >= 2)
    assert code == 130, err
    assert "interrupted: the frames written so far are kept" in err and "rerun the same command to resume" in err
    assert "Traceback" not in err and (out / "nav" / "data.yaml").is_file()


def test_ctrl_c_during_evaluate_says_what_is_kept_and_how_to_resume(tmp_path):
    out = tmp_path / "ev"
    rows = out / "noise" / "rows.jsonl"
    code, err = _interrupt_once(["evaluate", "--study", "noise", "--scenes", "trap", "--seeds", "1", "--sigmas",
                                 "0,0.5,1,1.5", "--feedback", "on", "--max-time", "1", "--workers", "1", "--quiet",
                                 "--out", out],
                                lambda: rows.is_file() and rows.read_text().count("\n") >= 1)
    assert code == 130, err
    assert "stopped by SIGINT: the runs finished so far are kept" in err and "to resume" in err
    assert "Traceback" not in err and rows.read_text().strip()


def test_a_misspelt_calibration_field_is_refused_not_kept_unused(tmp_path, capsys):
    """The calibration file keeps extra fields, so 'gimbal_zero_offst_deg' was kept and the offset never applied
    (exit 0), and 'G_TN' was said to be 'G_T_N: Field required' without the key that was meant."""
    import yaml

    from microinspect.calibration.tool import write_synthetic_folder
    from microinspect.io.calibration_file import load_calibration

    synth = write_synthetic_folder(tmp_path / "synth", np.random.default_rng(0), placements=1, orientations=1,
                                   check_detection=False)
    doc = yaml.safe_load((synth.folder / "truth.yaml").read_text())
    doc["gimbal_zero_offst_deg"] = {"pan": 1.3, "tilt": -1.0}
    doc["site"] = "orchard 4"  # an extra field of the user's own is kept, as before
    (tmp_path / "zo.yaml").write_text(yaml.safe_dump(doc))
    err = _one_line_error(capsys, ["run", "--scene", "trap", "--calibration", tmp_path / "zo.yaml", "--max-time", "1",
                                   "--quiet", "--out", tmp_path / "o"])
    assert "unknown field 'gimbal_zero_offst_deg' (did you mean 'gimbal_zero_offset_deg'?)" in err
    doc["gimbal_zero_offset_deg"] = doc.pop("gimbal_zero_offst_deg")
    doc["G_TN"] = doc.pop("G_T_N")
    (tmp_path / "gtn.yaml").write_text(yaml.safe_dump(doc))
    err = _one_line_error(capsys, ["run", "--scene", "trap", "--calibration", tmp_path / "gtn.yaml", "--max-time",
                                   "1", "--quiet", "--out", tmp_path / "o"])
    assert "unknown field 'G_TN' (did you mean 'G_T_N'?)" in err
    doc["G_T_N"] = doc.pop("G_TN")
    (tmp_path / "ok.yaml").write_text(yaml.safe_dump(doc))
    _, loaded = load_calibration(tmp_path / "ok.yaml")
    assert loaded.gimbal_zero_offset_deg is not None and loaded.model_extra["site"] == "orchard 4"
    assert not (tmp_path / "o").exists()


def test_fly_dry_run_refuses_an_endless_max_time(tmp_path, capsys):
    """--set dry_run.max_time_s=inf died in the progress bar with OverflowError's traceback, an empty session
    folder left."""
    drone = Path(__file__).resolve().parents[1] / "examples" / "drone.yaml"
    out = tmp_path / "session"
    err = _one_line_error(capsys, ["fly", "--config", drone, "--dry-run", "--out", out, "--set",
                                   "dry_run.max_time_s=inf"])
    assert "dry_run.max_time_s: Input should be a finite number" in err
    assert not out.exists()


def test_fly_refused_by_the_rig_leaves_the_session_folder_as_it_was(tmp_path, capsys):
    """The session folder was made (or emptied with --force) before the dry-run rig was built: an unknown
    dry_run.scene left an empty folder, or an emptied earlier session."""
    from microinspect.cli.main import main

    def refused(argv) -> str:  # the dry run's notice, then the one error line
        code = main([str(a) for a in argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 1 and err[-1].startswith("error: ") and len(err) <= 2, err
        return err[-1]

    drone = Path(__file__).resolve().parents[1] / "examples" / "drone.yaml"
    bad = ["--set", "dry_run.scene=forest"]
    fresh = tmp_path / "fresh"
    err = refused(["fly", "--config", drone, "--dry-run", "--out", fresh, *bad])
    assert "unknown scene 'forest'" in err and not fresh.exists()
    used = tmp_path / "used"
    used.mkdir()
    (used / "session.jsonl").write_text("{}\n")
    refused(["fly", "--config", drone, "--dry-run", "--out", used, "--force", *bad])
    assert (used / "session.jsonl").read_text() == "{}\n"
    err = _one_line_error(capsys, ["fly", "--config", drone, "--dry-run", "--out", used])  # no --force: at once
    assert "already holds files" in err


@pytest.mark.parametrize("bench", ["run", "models", "report"])
def test_a_bench_over_no_scene_is_a_usage_error(bench):
    """'bench run --scenes ""' printed an empty table and exit 0."""
    res = CliRunner().invoke(cli, ["bench", bench, "--scenes", " , "])
    assert res.exit_code == 2 and "--scenes" in res.output, res.output


def test_bench_report_refuses_an_unknown_scene_before_flying_the_others(capsys):
    """'bench report --scenes tree,nope' flew the tree for a minute, then failed naming '--scene'."""
    err = _one_line_error(capsys, ["bench", "report", "--scenes", "tree,nope"])
    assert "--scenes" in err and "unknown scene(s) nope; expected some of tree, car, trap" in err, err


def test_replay_of_a_bag_whose_recorded_config_does_not_load_says_how_to_replay_it(tmp_path, capsys):
    """A recorded configuration this version refuses (a bag from another version) gave pydantic's traceback."""
    import json

    import yaml

    from microinspect.interfaces.config import PipelineConfig

    bag = tmp_path / "old.mcap"
    bag.mkdir()
    (bag / "old.mcap_0.mcap").write_bytes(b"\x89MCAP0\r\n")
    recorded = PipelineConfig().model_dump(mode="json")
    recorded["feedbak"] = recorded.pop("feedback")  # a field this version does not know
    meta = {"rosbag2_bagfile_information": {"version": 8, "storage_identifier": "mcap",
                                            "custom_data": {"microinspect.config": json.dumps(recorded)}}}
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    err = _one_line_error(capsys, ["run", "--replay", bag, "--out", tmp_path / "o"])
    assert "the pipeline configuration it was recorded with does not load in this version (feedbak:" in err
    assert "--config FILE" in err and not (tmp_path / "o").exists()


def test_replay_of_a_bag_whose_recorded_calibration_does_not_load_leaves_out_as_it_was(tmp_path, capsys):
    """It said 'kinematic model: missing key 'G_T_N'' after --out was made (or emptied with --force)."""
    import json

    import yaml

    bag = tmp_path / "cal.mcap"
    bag.mkdir()
    (bag / "cal.mcap_0.mcap").write_bytes(b"\x89MCAP0\r\n")
    meta = {"rosbag2_bagfile_information": {"version": 8, "storage_identifier": "mcap", "custom_data": {
        "microinspect.calibration": json.dumps({"K_nav": {}, "K_ins": {}})}}}
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    fresh = tmp_path / "fresh"
    err = _one_line_error(capsys, ["run", "--replay", bag, "--out", fresh])
    assert "the calibration it was recorded with does not load" in err and "--calibration FILE" in err
    assert not fresh.exists()
    used = tmp_path / "used"
    used.mkdir()
    (used / "summary.json").write_text("{}")
    _one_line_error(capsys, ["run", "--replay", bag, "--out", used, "--force"])
    assert (used / "summary.json").read_text() == "{}"


def test_replay_of_a_bag_whose_scene_record_does_not_load_is_one_line(tmp_path, capsys):
    """A scene record without a field this version reads gave a KeyError traceback."""
    import json

    import yaml

    bag = tmp_path / "scene.mcap"
    bag.mkdir()
    (bag / "scene.mcap_0.mcap").write_bytes(b"\x89MCAP0\r\n")
    from microinspect.geometry import I_R_C, Intrinsics, KinematicModel, RigidTransform

    model = KinematicModel(Intrinsics.from_hfov(640, 480, 120.0), Intrinsics.from_hfov(1280, 720, 12.0),
                           RigidTransform(I_R_C.T, [0.10, 0.0, -0.25]))
    meta = {"rosbag2_bagfile_information": {"version": 8, "storage_identifier": "mcap", "custom_data": {
        "microinspect.calibration": json.dumps(model.to_dict()),
        "microinspect.scene": json.dumps({"name": "trap", "depth_range_m": [0.9, 2.2]})}}}
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    err = _one_line_error(capsys, ["run", "--replay", bag, "--out", tmp_path / "o"])
    assert "the simulated scene's record in its metadata does not load (KeyError: 'hsv_range')" in err
    assert not (tmp_path / "o").exists()


def _bag_with_calibration(tmp_path, name: str, custom: dict | None = None):
    """A bag folder whose metadata.yaml carries a calibration (and ``custom``) and whose MCAP is cut short."""
    import json

    import yaml

    from microinspect.geometry import I_R_C, Intrinsics, KinematicModel, RigidTransform

    bag = tmp_path / f"{name}.mcap"
    bag.mkdir()
    (bag / f"{name}.mcap_0.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(100))
    model = KinematicModel(Intrinsics.from_hfov(640, 480, 120.0), Intrinsics.from_hfov(1280, 720, 12.0),
                           RigidTransform(I_R_C.T, [0.10, 0.0, -0.25]))
    meta = {"rosbag2_bagfile_information": {
        "version": 8, "storage_identifier": "mcap", "relative_file_paths": [f"{name}.mcap_0.mcap"],
        "duration": {"nanoseconds": 0}, "starting_time": {"nanoseconds_since_epoch": 0}, "message_count": 0,
        "topics_with_message_count": [], "compression_format": "", "compression_mode": "", "files": [],
        "ros_distro": "rosbags", "custom_data": {"microinspect.calibration": json.dumps(model.to_dict()),
                                                 **(custom or {})}}}
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    return bag


def test_replay_of_a_cut_short_bag_leaves_out_as_it_was(tmp_path, capsys):
    """A bag whose MCAP file does not open (cut in half) was refused only after --out was made (or emptied with
    --force): a folder with summary.json "running": true was left."""
    bag = _bag_with_calibration(tmp_path, "cut")
    fresh = tmp_path / "fresh"
    err = _one_line_error(capsys, ["run", "--replay", bag, "--out", fresh])
    assert "cannot open rosbag2" in err and not fresh.exists()
    # the storage file is what is damaged, not the metadata.yaml that 'ros2 bag reindex' would rebuild
    assert "its storage file is cut short or damaged" in err and "reindex" not in err
    (bag / "cut.mcap_0.mcap").unlink()
    err = _one_line_error(capsys, ["run", "--replay", bag, "--out", fresh])
    assert "a file its metadata.yaml names is not there: copy the whole bag folder" in err
    used = tmp_path / "used"
    used.mkdir()
    (used / "summary.json").write_text("{}")
    _one_line_error(capsys, ["run", "--replay", bag, "--out", used, "--force"])
    assert (used / "summary.json").read_text() == "{}"


@pytest.mark.parametrize("version, how", [("2", "upgrade microinspect"), ("0", "the microinspect release that"),
                                          ("one", "not a number")])
def test_replay_of_a_bag_of_another_topic_schema_is_one_line(tmp_path, capsys, version, how):
    """The recorder writes microinspect.schema_version, but nothing read it: a bag of another schema was replayed
    as if it were this one's."""
    from microinspect.io.bag_reader import BagSource

    bag = _bag_with_calibration(tmp_path, "other", {"microinspect.schema_version": version})
    err = _one_line_error(capsys, ["run", "--replay", bag, "--out", tmp_path / "o"])
    assert "schema" in err and how in err and not (tmp_path / "o").exists()
    with pytest.raises(InputError, match=how):
        BagSource(bag)


def test_replay_takes_the_segmentor_and_detector_options(tmp_path, capsys):
    """--segmentor/--detector (and their checkpoints) were silently ignored with --replay: the bag's recorded
    components ran instead."""
    bag = _bag_with_calibration(tmp_path, "comp")
    err = _one_line_error(capsys, ["run", "--replay", bag, "--detector", "nosuch", "--out", tmp_path / "o"])
    assert err == "error: unknown detector 'nosuch'; available: blob, yolo-onnx" and not (tmp_path / "o").exists()
    err = _one_line_error(capsys, ["run", "--replay", bag, "--segmentor-checkpoint", tmp_path / "none.onnx",
                                   "--out", tmp_path / "o"])
    assert "the segmentor 'color' loads no checkpoint" in err and not (tmp_path / "o").exists()


def test_a_recording_killed_before_it_was_closed_is_named_as_such(tmp_path, capsys):
    """A run killed (SIGKILL) mid-way leaves an MCAP without metadata.yaml: it was said to be 'not a rosbag2
    recording'."""
    bag = tmp_path / "run" / "flight.mcap"
    bag.mkdir(parents=True)
    (bag / "flight.mcap.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(100))
    for target in (bag, bag / "flight.mcap.mcap"):
        err = _one_line_error(capsys, ["run", "--replay", target, "--out", tmp_path / "o"])
        assert err == (f"error: {bag} holds a recording's storage file but no metadata.yaml: its writer never "
                       "closed it (the process was killed, the disk filled); use another recording")
    # the run folder that holds the bag folder is not such a recording, nor is a file beside it
    (tmp_path / "run" / "summary.json").write_text("{}")
    for target in (tmp_path / "run", tmp_path / "run" / "summary.json"):
        err = _one_line_error(capsys, ["run", "--replay", target, "--out", tmp_path / "o"])
        assert err.endswith("is not a rosbag2 recording: expected a directory with metadata.yaml (and .db3 or .mcap "
                            "files)"), err


def test_report_leaves_out_a_capture_image_cut_short(tmp_path, capsys):
    """A capture PNG cut short (a copy interrupted, a full disk) ended the whole report ('not a readable image;
    the run folder is damaged'), while a deleted one is left out of the mosaic."""
    import json

    from microinspect.cli.main import main

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(5), rows=1, cols=3).path
    pngs = sorted((run / "captures").glob("*.png"))
    pngs[1].write_bytes(pngs[1].read_bytes()[:2000])
    assert main(["report", str(run)]) == 0, capsys.readouterr().err
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["captures"] == len(pngs) and last["placed"] == len(pngs) - 1


def test_report_leaves_out_a_capture_whose_json_is_damaged_and_says_which(tmp_path, capsys, caplog):
    """A capture JSON cut short (or without a capture's fields) refused the whole report ('not readable JSON;
    the run folder is damaged'): it is left out, named in the page's list of captures not placed and in a
    warning, and the others are placed; a folder whose every capture is damaged is still refused in one line."""
    import json

    from microinspect.cli.main import main

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(5), rows=1, cols=3).path
    docs = sorted((run / "captures").glob("*.json"))
    docs[1].write_text(docs[1].read_text()[:40])
    assert main(["report", str(run)]) == 0, capsys.readouterr().err
    out, err = capsys.readouterr()
    last = json.loads(out.strip().splitlines()[-1])
    assert last["captures"] == len(docs) and last["placed"] == len(docs) - 1
    assert f"capture 1 left out of the report: {docs[1].name}: not readable JSON" in caplog.text
    page = (run / "report.html").read_text()
    assert f"capture 1: {docs[1].name}: not readable JSON" in page
    skipped = json.loads((run / "report" / "report.json").read_text())["mosaic"]["skipped"]
    assert [i for i, _ in skipped] == [1]
    for d in docs:
        d.write_text("{}")
    assert main(["report", str(run)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "window" in err[0], err


def test_report_names_a_comparison_folder_given_as_a_run(tmp_path, capsys):
    """A compare --out folder passed where a run folder goes was said to lack calibration.yaml."""
    from microinspect.cli.main import main

    cmp_dir = tmp_path / "cmp"
    cmp_dir.mkdir()
    (cmp_dir / "compare.json").write_text("{}")
    (cmp_dir / "compare.html").write_text("<html></html>")
    assert main(["report", str(cmp_dir)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "a comparison folder of 'microinspect compare' (open its compare.html)" in err[0], err


def test_report_on_a_killed_run_says_it_did_not_end(tmp_path, capsys):
    """A run folder with summary.json "running": true (killed) was said to lack what 'run' folders keep."""
    from microinspect import __version__

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.json").write_text(
        f'{{"microinspect_version": "{__version__}", "finished": false, "running": true, "captures": 3}}')
    err = _one_line_error(capsys, ["report", tmp_path / "run"])
    assert 'the run has not ended (summary.json "running": true)' in err and "rerun the inspection" in err


def test_ctrl_c_during_calibrate_collect_says_what_is_kept_and_what_to_run(tmp_path):
    """It printed 'aborted' only, though the folder holds the finished placements' samples."""
    import csv

    out = tmp_path / "samples"
    code, err = _interrupt_once(["calibrate", "collect", "--sim", "car", "--out", out],
                                lambda: (out / "samples.csv").is_file())
    assert code == 130, err
    assert "interrupted: the samples of the finished placements are kept" in err
    assert f"microinspect calibrate --samples {out} --nav-info {out}/nav.yaml" in err and "Traceback" not in err
    with (out / "samples.csv").open() as f:
        assert len(list(csv.DictReader(f))) >= 1


def test_a_set_override_that_is_wrong_is_named_as_the_set_not_as_the_file(capsys):
    drone = Path(__file__).resolve().parents[1] / "examples" / "drone.yaml"
    err = _one_line_error(capsys, ["fly", "--config", drone, "--set", "nosuch=3", "--check-only"])
    assert err.startswith("error: --set nosuch: unknown field") and "drone.yaml" not in err
    err = _one_line_error(capsys, ["fly", "--config", drone, "--set", "pipeline.dwell_s=-1", "--check-only"])
    assert err == "error: --set pipeline.dwell_s: Input should be greater than 0"


@pytest.mark.parametrize("argv, says", [
    (["run", "--nav-rate", "nan"], "nav_rate_hz (--nav-rate): Input should be a finite number"),
    (["run", "--disturbance", "1,2,nan"], "force_N.2: Input should be a finite number"),
])
def test_a_nan_in_a_configuration_is_refused_as_not_finite(tmp_path, capsys, argv, says):
    """NaN fails every comparison, so a range check alone named the wrong bound ('less than or equal to 120')."""
    err = _one_line_error(capsys, [*argv, "--out", tmp_path / "run"])
    assert says in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("argv", [["--min-time", "-1"], ["--overlap", "1"], ["--occupancy", "0"], ["--repeats", "0"]])
def test_bench_partition_refuses_numbers_out_of_range(capsys, argv):
    err = _one_line_error(capsys, ["bench", "partition", *argv])
    assert f"Invalid value for '{argv[0]}'" in err


def test_the_report_line_says_when_no_report_was_written_and_how_to_build_it(tmp_path):
    from microinspect.cli.run import report_line

    (tmp_path / "report").mkdir()
    (tmp_path / "report" / "report.json").write_text("{not json")  # damaged, as a killed build leaves it
    (tmp_path / "report.html").write_text("<html></html>")
    assert report_line(tmp_path) == (f"report: none in {tmp_path} (a warning above says why, if the run wrote one); "
                                     f"build it with 'microinspect report {tmp_path}'")
