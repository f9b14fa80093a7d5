"""``microinspect run`` loses nothing: --force never deletes what the run reads, a refused run leaves --out as it
was, options that would be ignored are refused, and what it says after a signal agrees with its summary."""

from __future__ import annotations

import json
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from cli_checks import one_line_error as _one_line_error
from microinspect.errors import ConfigError
from microinspect.report.synthetic import write_synthetic_run


def _tree(path: Path) -> dict:
    """Every file under ``path`` with its bytes (what a refused run must leave as it was)."""
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def earlier_run(tmp_path_factory):
    """A run folder of this version with a plan/ and a calibration.yaml (synthetic: no simulator)."""
    from microinspect import __version__

    d = tmp_path_factory.mktemp("earlier") / "run"
    write_synthetic_run(d, np.random.default_rng(3), rows=1, cols=1, ins_size=(160, 90), plan=True)  # no windows
    windows = [{"x0": 200 + 60 * k, "y0": 200, "x1": 250 + 60 * k, "y1": 230, "row": 0, "col": k, "occupancy": 1.0}
               for k in range(2)]
    (d / "plan" / "plan.json").write_text(json.dumps({"microinspect_version": __version__,
                                                      "planned_from_earlier_run": False, "windows": windows}))
    return d


def test_force_refuses_an_input_inside_out_before_anything_is_deleted(tmp_path, capsys, earlier_run):
    """--plan-from parent/pf --out parent --force deleted parent/pf, the run it flies from; a --config or
    --calibration file in --out was deleted likewise."""
    base = ["run", "--scene", "trap", "--max-time", "1", "--quiet", "--force"]
    parent = tmp_path / "parent"
    shutil.copytree(earlier_run, parent / "pf")
    before = _tree(parent)
    err = _one_line_error(capsys, [*base, "--plan-from", parent / "pf", "--out", parent])
    assert f"--out {parent} holds the --plan-from folder {parent / 'pf'}: --force would delete it" in err
    assert "choose another --out" in err and _tree(parent) == before
    err = _one_line_error(capsys, [*base, "--plan-from", parent / "pf", "--out", parent / "pf" / "captures"])
    assert "lies in the --plan-from folder" in err and _tree(parent) == before

    cfgin = tmp_path / "cfgin"
    cfgin.mkdir()
    (cfgin / "c.yaml").write_text("partition: {overlap: 0.2}\n")
    err = _one_line_error(capsys, [*base, "--config", cfgin / "c.yaml", "--out", cfgin])
    assert "holds the --config file" in err and (cfgin / "c.yaml").read_text() == "partition: {overlap: 0.2}\n"

    ccopy = tmp_path / "ccopy"
    ccopy.mkdir()
    shutil.copy(earlier_run / "calibration.yaml", ccopy / "calibration.yaml")
    calib = (ccopy / "calibration.yaml").read_bytes()
    err = _one_line_error(capsys, [*base, "--calibration", ccopy / "calibration.yaml", "--out", ccopy])
    assert "holds the --calibration file" in err and (ccopy / "calibration.yaml").read_bytes() == calib
    (tmp_path / "outside.yaml").write_text(f"calibration: {ccopy / 'calibration.yaml'}\n")  # the config's own
    err = _one_line_error(capsys, [*base, "--config", tmp_path / "outside.yaml", "--out", ccopy])
    assert "holds the calibration file of the configuration" in err and (ccopy / "calibration.yaml").is_file()

    bag = tmp_path / "bagin"  # a replay too: its --config in --out (the bag is refused as before)
    (bag / "flight.mcap").mkdir(parents=True)
    (bag / "c.yaml").write_text("partition: {overlap: 0.2}\n")
    err = _one_line_error(capsys, ["run", "--replay", bag / "flight.mcap", "--config", bag / "c.yaml", "--out",
                                   bag, "--force"])
    assert "holds the recording" in err
    other = tmp_path / "elsewhere.mcap"
    other.mkdir()
    err = _one_line_error(capsys, ["run", "--replay", other, "--config", bag / "c.yaml", "--out", bag, "--force"])
    assert "holds the --config file" in err and (bag / "c.yaml").is_file()


def _refusing_tracker(monkeypatch):
    """The flow tracker refuses its parameters when it is built (as a ConfigError from its constructor would)."""
    from microinspect.perception.trackers import FlowTracker

    def refuse(self, *args, **kwargs):
        raise ConfigError("flow tracker max_corners: expected >= 1, got -5")

    monkeypatch.setattr(FlowTracker, "__init__", refuse)


def test_components_that_cannot_be_built_leave_out_as_it_was(tmp_path, capsys, monkeypatch):
    """A component its parameters cannot build was refused after the folder was made (summary.json "running":
    true, an empty captures/), which then needed --force."""
    _refusing_tracker(monkeypatch)
    base = ["run", "--scene", "trap", "--max-time", "1", "--quiet"]
    err = _one_line_error(capsys, [*base, "--out", tmp_path / "new"])
    assert "max_corners" in err and not (tmp_path / "new").exists()
    used = tmp_path / "used"
    used.mkdir()
    (used / "keep.txt").write_text("mine")
    _one_line_error(capsys, [*base, "--out", used, "--force"])
    assert _tree(used) == {"keep.txt": b"mine"}
    bag = tmp_path / "bag.mcap"  # a replay builds its components before its folder too
    bag.mkdir()
    (tmp_path / "c.yaml").write_text("partition: {overlap: 0.2}\n")
    err = _one_line_error(capsys, ["run", "--replay", bag, "--config", tmp_path / "c.yaml", "--out",
                                   tmp_path / "replayed"])
    assert "max_corners" in err and not (tmp_path / "replayed").exists()


def test_a_recording_path_that_cannot_be_written_is_refused_before_the_folder(tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    base = ["run", "--scene", "trap", "--max-time", "1", "--quiet", "--record", "bag", "--out", tmp_path / "o"]
    err = _one_line_error(capsys, [*base, "--record-path", tmp_path / "afile" / "sub" / "x.mcap"])
    assert err.startswith(f"error: --record-path {tmp_path / 'afile' / 'sub' / 'x.mcap'}: cannot write")
    assert not (tmp_path / "o").exists() and (tmp_path / "afile").read_text() == ""
    if Path("/proc/self").is_dir():  # the audit's case: a folder that cannot be made, even by root
        assert "--record-path /proc/nope/x" in _one_line_error(capsys, [*base, "--record-path", "/proc/nope/x"])
        assert not (tmp_path / "o").exists()


def test_the_recording_path_check_leaves_nothing_behind(tmp_path, monkeypatch):
    from microinspect.cli.run import _check_recording_path

    probed = []  # what the check wrote: it must really have tried the folder, then removed it all
    write_bytes = Path.write_bytes
    monkeypatch.setattr(Path, "write_bytes", lambda self, data: (probed.append(self), write_bytes(self, data))[1])
    _check_recording_path(tmp_path / "a" / "b" / "flight.mcap", tmp_path / "out")  # elsewhere: probed, removed
    assert probed == [tmp_path / "a" / "b" / ".microinspect-write-test"]
    _check_recording_path(tmp_path / "out" / "flight.mcap", tmp_path / "out")  # in the folder: creates nothing
    assert len(probed) == 1
    assert list(tmp_path.iterdir()) == []


def _summary(**kw) -> dict:
    return {"sim_time_s": 10.7, "finished": True, "interrupted": None, **kw}


def test_what_run_says_after_a_signal_agrees_with_its_summary():
    """A SIGINT after the sweep had ended said 'stopped by SIGINT ... "finished": false' while summary.json said
    "finished": true, "interrupted": null."""
    from microinspect.cli.run import stopped_line

    late = stopped_line("SIGINT", _summary(), "up to 10.7 s sim")
    assert late.startswith("SIGINT came after the run had ended") and '"finished": true' in late
    assert '"interrupted": null' in late and "stopped by" not in late
    late = stopped_line("SIGTERM", _summary(finished=False), "up to 10.7 s sim")  # max-time reached, then SIGTERM
    assert '"finished": false, "interrupted": null' in late
    early = stopped_line("SIGINT", _summary(finished=False, interrupted="SIGINT"), "up to 10.7 s sim")
    assert early == 'stopped by SIGINT: the run folder is complete up to 10.7 s sim (summary.json "finished": false)'


def test_a_signal_after_the_run_ended_exits_130_and_says_so(tmp_path, monkeypatch):
    """The whole command: the signal arrives once run_inspection has finished the folder."""
    from click.testing import CliRunner

    from microinspect.cli.main import cli
    from microinspect.sim import session

    real = session.run_inspection

    def then_sigint(*args, stop=None, **kwargs):
        result = real(*args, stop=stop, **kwargs)
        stop._handle(signal.SIGINT, None)  # what the handler does when Ctrl-C comes now
        return result

    monkeypatch.setattr(session, "run_inspection", then_sigint)
    out = tmp_path / "o"
    res = CliRunner().invoke(cli, ["run", "--scene", "trap", "--max-time", "1", "--quiet", "--out", str(out)])
    assert res.exit_code == 130, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is None and "running" not in s  # the final summary
    said = res.stderr.strip().splitlines()[-1]
    assert said.startswith("SIGINT came after the run had ended") and \
        f'"finished": {json.dumps(s["finished"])}, "interrupted": null' in said, said


def test_plan_from_a_folder_of_another_version_is_refused(tmp_path, capsys, earlier_run):
    from microinspect.pipeline.plan_from import load_plan

    assert load_plan(earlier_run).windows  # this version's: read
    old = tmp_path / "old"
    shutil.copytree(earlier_run, old)
    s = json.loads((old / "summary.json").read_text())
    (old / "summary.json").write_text(json.dumps({**s, "microinspect_version": "0.0.9"}))
    err = _one_line_error(capsys, ["run", "--scene", "trap", "--max-time", "1", "--quiet", "--plan-from", old,
                                   "--out", tmp_path / "o"])
    assert "run folder written by microinspect 0.0.9" in err and "rerun that inspection" in err
    assert not (tmp_path / "o").exists()
    (old / "summary.json").write_text(json.dumps(s))  # the plan's own version counts too
    plan = json.loads((old / "plan" / "plan.json").read_text())
    (old / "plan" / "plan.json").write_text(json.dumps({**plan, "microinspect_version": "9.0.0"}))
    with pytest.raises(Exception, match=r"microinspect 9\.0\.0"):
        load_plan(old)


def test_options_that_would_be_ignored_are_refused(tmp_path, capsys):
    bag = tmp_path / "bag.mcap"
    bag.mkdir()
    out = tmp_path / "o"
    err = _one_line_error(capsys, ["run", "--replay", bag, "--plan-from", tmp_path / "nope", "--out", out])
    assert "--plan-from" in err and "--replay do not go together" in err
    err = _one_line_error(capsys, ["run", "--replay", bag, "--record-path", tmp_path / "r", "--out", out])
    assert "--record-path and --replay do not go together" in err
    base = ["run", "--scene", "trap", "--max-time", "1", "--quiet", "--out", out]
    assert "--record-images needs --record bag" in _one_line_error(capsys, [*base, "--record-images", "png"])
    assert "not --record rerun" in _one_line_error(capsys, [*base, "--record", "rerun", "--record-images", "png"])
    assert "--record-path needs --record" in _one_line_error(capsys, [*base, "--record-path", tmp_path / "r"])
    assert not out.exists()
