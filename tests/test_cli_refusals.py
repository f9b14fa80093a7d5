"""Command lines refuse what they would overwrite, cannot run or would ignore, before anything runs."""

import json

import pytest

from cli_checks import one_line_error as _error


def test_bench_report_refuses_to_write_over_an_earlier_bench_without_force(tmp_path, capsys):
    """'bench report --out br' wrote the tree's run over br/tree (a car run and a user's notes there)."""
    earlier = tmp_path / "br" / "tree"
    earlier.mkdir(parents=True)
    (earlier / "my_notes.txt").write_text("keep me")
    err = _error(capsys, ["bench", "report", "--scenes", "tree", "--out", tmp_path / "br"])
    assert "already holds tree" in err and "--force" in err
    assert (earlier / "my_notes.txt").read_text() == "keep me"
    day1 = tmp_path / "br" / "tree-day1"
    day1.mkdir()
    (day1 / "x").write_text("x")
    err = _error(capsys, ["bench", "report", "--scenes", "tree", "--days", "--out", tmp_path / "br"])
    assert "tree, tree-day1" in err


def test_bench_report_refuses_a_run_folder_as_its_out(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({"microinspect_version": "0"}))
    err = _error(capsys, ["bench", "report", "--scenes", "trap", "--out", run])
    assert "is a run folder" in err and not (run / "trap").exists()


def test_sim_serve_refuses_a_mavlink_url_without_a_port_before_the_simulator_starts(capsys):
    for url in ("udpout:127.0.0.1", "udpout:127.0.0.1:99999", "tcp::5760"):
        err = _error(capsys, ["sim", "serve", "--seconds", "1", "--mavlink", url])
        assert url in err and "HOST:PORT" in err


def test_the_benchmarks_refuse_counts_that_measure_nothing(capsys):
    for argv in (["bench", "partition", "--min-time", "nan"], ["bench", "partition", "--min-time", "inf"],
                 ["bench", "models", "--max-frames", "0"], ["bench", "ros2", "--frames", "0"],
                 ["bench", "pipeline", "--frames", "-5"]):
        err = _error(capsys, argv)
        assert argv[2] in err, err


def test_evaluate_refuses_an_unknown_variant_and_a_push_start_that_is_not_a_time(tmp_path, capsys):
    err = _error(capsys, ["evaluate", "--study", "bias", "--variants", "nosuch", "--out", tmp_path / "e"])
    assert "'nosuch'" in err and "biased+refine" in err
    for bad in ("nan", "-1"):
        err = _error(capsys, ["evaluate", "--study", "disturbance", "--push-start", bad, "--out", tmp_path / "e"])
        assert "--push-start" in err
    assert not (tmp_path / "e").exists()


def test_evaluate_refuses_an_empty_scene_list_and_an_address_without_ray(tmp_path, capsys):
    assert "--scenes" in _error(capsys, ["evaluate", "--scenes", "", "--out", tmp_path / "e"])
    assert "--address" in _error(capsys, ["evaluate", "--executor", "process", "--address", "127.0.0.1:1",
                                          "--out", tmp_path / "e"])
    assert not (tmp_path / "e").exists()


def test_a_replay_of_a_run_folder_names_the_recording_inside_it(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "flight.mcap").mkdir(parents=True)
    (run / "flight.mcap" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    err = _error(capsys, ["run", "--replay", run, "--out", tmp_path / "o"])
    assert "not a rosbag2 recording" in err and str(run / "flight.mcap") in err


def test_run_refuses_zoom_and_autopilot_options_it_would_ignore(tmp_path, capsys):
    """--no-refine --register-hfov ran with the refinement on; --register-hfov narrower than --ins-hfov and
    --mavlink-profile without --gimbal mavlink were taken and did nothing."""
    out = ["--scene", "trap", "--out", tmp_path / "o"]
    assert "--no-refine" in _error(capsys, ["run", "--no-refine", "--register-hfov", "20", *out])
    assert "wider zoom" in _error(capsys, ["run", "--register-hfov", "5", "--ins-hfov", "12", *out])
    assert "--gimbal mavlink" in _error(capsys, ["run", "--mavlink-profile", "ardupilot", *out])
    assert not (tmp_path / "o").exists()


def test_a_compare_that_cannot_write_names_its_out_not_a_working_folder(tmp_path, capsys):
    """It said '/proc/nope.partial: No such file or directory' (the folder it writes first, beside --out)."""
    import numpy as np

    from microinspect.report.synthetic import write_synthetic_run

    a = write_synthetic_run(tmp_path / "a", np.random.default_rng(1), rows=1, cols=3).path
    b = write_synthetic_run(tmp_path / "b", np.random.default_rng(1), rows=1, cols=3).path
    blocker = tmp_path / "file"
    blocker.write_text("x")
    err = _error(capsys, ["compare", a, b, "--out", blocker / "cmp"])
    assert f"--out {blocker / 'cmp'}" in err and ".partial" not in err
    # A folder the system refuses to create though nothing is in the way (root may write anywhere but /proc).
    err = _error(capsys, ["compare", a, b, "--out", "/proc/microinspect-no-such/cmp"])
    assert "--out /proc/microinspect-no-such/cmp: cannot write there" in err and ".partial" not in err


def test_plan_from_a_run_of_this_version_that_never_partitioned_says_so(tmp_path, capsys):
    """It said 'written by microinspect 0.1.0; rerun that inspection with this version' of this very version."""
    from microinspect import __version__

    early = tmp_path / "early"
    early.mkdir()
    (early / "summary.json").write_text(json.dumps({"microinspect_version": __version__, "finished": False}))
    err = _error(capsys, ["run", "--scene", "car", "--plan-from", early, "--out", tmp_path / "new"])
    assert "ended before its first partition" in err and "this version" not in err
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("option", [["--target-mm", "inf"], ["--target-mm", "nan"], ["--target-mm", "0"],
                                    ["--px-across", "1e-300"], ["--px-across", "-6"],
                                    ["--px-across", "inf"]])
def test_report_refuses_a_budget_that_is_not_a_finite_positive_number(tmp_path, capsys, option):
    from microinspect.cli.main import main

    assert main(["report", str(tmp_path), *option]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"({option[0]}): expected" in err[0]
