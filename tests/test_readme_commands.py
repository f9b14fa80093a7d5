"""What a user reads is true: every command the README shows runs, at small sizes, and says what it does (the
defaults printer, evaluate --config/--calibration/--quiet, progress of the long commands, plain messages)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from microinspect.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
DRONE = ROOT / "examples" / "drone.yaml"
SRC = ROOT / "src"

# Every subcommand the README's command table shows, and the test that runs it (train needs the 'train' extra,
# which CI does not install: its test checks the command up to the one-line install message).
COVERED = {"run": "test_readme_run_commands, test_readme_record_replay_and_zoom_commands, "
                  "test_days.py::test_run_day_one_flies_day_zeros_windows", "sim": "test_readme_sim_calibrate_demo_dataset",
           "calibrate": "test_readme_sim_calibrate_demo_dataset", "demo": "test_readme_sim_calibrate_demo_dataset",
           "evaluate": "test_readme_evaluate", "dataset": "test_readme_sim_calibrate_demo_dataset",
           "train": "test_models_training.py::test_train_refuses_without_the_training_stack", "bench": "test_readme_bench",
           "fly": "test_readme_fly", "report": "test_report.py", "compare": "test_report.py::test_compare*",
           "ros2": "test_ros2.py (the node against ros2 sim under rclpy)"}


def test_every_readme_command_is_covered():
    table = README.split("## Commands", 1)[1].split("\n## ", 1)[0]
    shown = set(re.findall(r"^\| `microinspect (\w+)", table, flags=re.M))
    assert shown and shown <= set(COVERED), f"README commands without a test: {shown - set(COVERED)}"


def test_readme_library_snippet_runs():
    code = README.split("## Using the library", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)  # noqa: S102 - the README's own example
    import numpy as np

    np.testing.assert_allclose(scope["uv_I"][0], scope["K_ins"].principal_point, atol=1e-6)


def test_dump_config_gives_the_defaults_as_a_config_file(tmp_path):
    from microinspect.interfaces.config import PipelineConfig
    from microinspect.io.config import dump_config, load_config

    text = dump_config()
    path = tmp_path / "defaults.yaml"
    path.write_text(text)
    assert load_config(path) == PipelineConfig() and yaml.safe_load(text)["feedback"] is True


def test_gps_noise_nan_is_named_as_not_a_number(capsys):
    assert main(["run", "--gps-noise", "nan", "--out", "/nonexistent/never"]) == 1
    err = capsys.readouterr().err
    assert "--gps-noise" in err and "finite" in err and "less than or equal" not in err


def test_bench_calibration_shows_progress(capsys):
    assert main(["bench", "calibration", "--trials", "1"]) == 0
    captured = capsys.readouterr()
    assert "calibration bench" in captured.err and "trial" in captured.err
    json.loads(captured.out.strip().splitlines()[-1])  # stdout keeps its table and one JSON line


@pytest.mark.slow
def test_readme_run_commands(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["sim", "--scene", "trap", "--seconds", "1", "--out", str(sim)]) == 0
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("partition:\n  overlap: 0.1\n")
    base = ["--max-time", "2", "--quiet"]
    assert main(["run", "--scene", "trap", "--gps-noise", "0.3", "--disturbance", "paper@1", "--no-feedback",
                 "--gimbal", "mavlink", "--config", str(cfg), "--calibration", str(sim / "calibration.yaml"),
                 *base, "--out", str(tmp_path / "a")]) == 0
    assert main(["run", "--scene", "tree", "--segmentor", "yolo-onnx", "--detector", "yolo-onnx", *base,
                 "--out", str(tmp_path / "yolo")]) == 0
    out = capsys.readouterr().out
    assert out.count("run folder:") == 2
    # Where the report is and what it holds, beside the folder (what a user of make demo opens next).
    lines = [ln for ln in out.splitlines() if ln.startswith("report: ")]
    assert len(lines) == 2 and f"{tmp_path / 'a' / 'report.html'} (open it in a browser): " in lines[0], lines
    doc = json.loads((tmp_path / "a" / "report" / "report.json").read_text())
    assert f": {len(doc['findings'])} findings" in lines[0] and "coverage at resolution" in lines[0], lines
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["gimbal_link"] == "mavlink" and s["feedback"] is False and s["calibration"] == "given"


@pytest.mark.slow
def test_readme_record_replay_and_zoom_commands(tmp_path, capsys):
    base = ["--max-time", "2", "--quiet"]
    rec = tmp_path / "rec"
    assert main(["run", "--scene", "trap", "--record", "bag", "--max-time", "3", "--quiet", "--out", str(rec)]) == 0
    assert main(["run", "--replay", str(rec / "flight.mcap"), "--out", str(tmp_path / "replay")]) == 0
    assert main(["run", "--scene", "tree", "--zero-offset", "1.3,-1.0", "--register-hfov", "12", "--ins-hfov", "3.7",
                 *base, "--out", str(tmp_path / "zoom")]) == 0
    out = capsys.readouterr().out
    assert out.count("run folder:") == 3
    assert f"report: {tmp_path / 'replay' / 'report.html'} (open it in a browser)" in out
    r = json.loads((rec / "summary.json").read_text())["recording"]
    assert r["compression"] == "zstd chunks" and r["bytes_per_s"] > 0 and r["bytes"] > 0
    assert (tmp_path / "replay" / "angular_errors.csv").is_file()


@pytest.mark.slow
def test_readme_sim_calibrate_demo_dataset(tmp_path):
    synth = tmp_path / "synth"
    assert main(["calibrate", "synth", "--out", str(synth), "--placements", "3", "--orientations", "2"]) == 0
    assert main(["calibrate", "--samples", str(synth), "--nav-info", str(synth / "nav.yaml"), "--ins-info",
                 str(synth / "ins.yaml"), "-o", str(tmp_path / "calib.yaml")]) == 0
    run = tmp_path / "run"
    assert main(["run", "--scene", "tree", "--max-time", "6", "--quiet", "--out", str(run)]) == 0
    assert main(["calibrate", "refine", "--from", str(run), "--out", str(tmp_path / "refined.yaml")]) == 0
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 0
    assert main(["dataset", "--scene", "tree", "--frames", "2", "--out", str(tmp_path / "ds")]) == 0
    assert (tmp_path / "demo" / "demo.png").is_file() and (tmp_path / "ds" / "nav" / "data.yaml").is_file()


@pytest.mark.slow
def test_readme_bench(capsys):
    for argv in (["partition", "--repeats", "1", "--min-time", "0"], ["sim", "--seconds", "0.5"],
                 ["pipeline", "--frames", "5"]):
        assert main(["bench", *argv]) == 0, argv
        json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _cli(args, **kw):
    env = {**os.environ, "PYTHONPATH": str(SRC), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "microinspect.cli.main", *args], env=env, capture_output=True,
                          text=True, timeout=300, **kw)


@pytest.mark.slow
def test_readme_evaluate(tmp_path):
    """``evaluate`` with the user's --config and --calibration; --quiet prints the tables, not the runs' events."""
    sim = tmp_path / "sim"
    assert main(["sim", "--scene", "trap", "--seconds", "1", "--out", str(sim)]) == 0
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("partition:\n  overlap: 0.2\n")
    p = _cli(["evaluate", "--study", "noise", "--scenes", "trap", "--seeds", "1", "--sigmas", "0", "--feedback",
              "on", "--executor", "serial", "--max-time", "3", "--config", str(cfg), "--calibration",
              str(sim / "calibration.yaml"), "--quiet", "--out", str(tmp_path / "e")])
    assert p.returncode == 0, p.stderr
    assert p.stderr.strip() == "", p.stderr  # nothing per run, no pipeline events
    assert "== noise ==" in p.stdout
    study = json.loads((tmp_path / "e" / "noise" / "study.json").read_text())
    assert study["params"]["pipeline_config"]["partition"]["overlap"] == 0.2
    assert study["params"]["calibration"].endswith("calibration.yaml")
    row = json.loads((tmp_path / "e" / "noise" / "rows.jsonl").read_text().splitlines()[0])
    assert row["summary"]["calibration"] == "given" and row["params"]["pipeline"]["partition"]["overlap"] == 0.2


@pytest.mark.slow
def test_readme_fly(tmp_path):
    """``fly --check-only`` and a short ``fly --dry-run``, which says what it is doing and shows its progress."""
    p = _cli(["fly", "--config", str(DRONE), "--dry-run", "--check-only"])
    assert p.returncode == 0 and "ready (check only" in p.stdout, p.stderr
    p = _cli(["fly", "--config", str(DRONE), "--dry-run", "--set", "dry_run.max_time_s=1", "--out",
              str(tmp_path / "fly")])
    assert p.returncode == 0, p.stderr
    assert "dry run: starting the simulator" in p.stderr and "sim s" in p.stderr
    assert json.loads((tmp_path / "fly" / "summary.json").read_text())["dry_run"] is True


# --- every command line the docs show parses against the real CLI ---------------------------------------------

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _doc_commands(text: str):
    """(line, argv) of every ``microinspect ...`` command in a page: in fenced blocks (continuation lines joined,
    a pipe or ``&&`` ends a command, a ``#`` comment is dropped), in inline code, and in a launch file's
    ``cmd=[...]`` list."""
    import ast
    import shlex

    for m in re.finditer(r"```[a-z]*\n(.*?)```", text, flags=re.S):
        first = text[:m.start()].count("\n") + 2
        for i, line in enumerate(m.group(1).replace("\\\n", " ").splitlines()):
            for part in re.split(r"&&|\|\||;|\s\|\s|\s&\s*$|\s&$", line):
                j = part.find("microinspect ")
                if j >= 0 and (j == 0 or part[j - 1] in " $/("):
                    yield first + i, shlex.split(part[j:].split(" #")[0])
    for m in re.finditer(r"`(microinspect [^`]+)`", text):
        yield text[:m.start()].count("\n") + 1, shlex.split(m.group(1))
    for m in re.finditer(r"cmd=(\[[^\]]*\])", text):
        argv = ast.literal_eval(m.group(1))
        if argv and argv[0] == "microinspect":
            yield text[:m.start()].count("\n") + 1, argv


def _placeholder(token: str) -> bool:
    """A value the page leaves to the reader (FILE, DIR, tree|car|trap, ..., $VAR, <x>)."""
    return token == "" or "..." in token or bool(re.search(r"[A-Z|$<>]", token))


def _alternatives(token: str) -> list[str]:
    """The choices a page offers in one token (``tree|car|trap``), or [] when it offers none."""
    parts = token.split("|")
    return parts if len(parts) > 1 and all(re.fullmatch(r"[a-z0-9-]+", p) for p in parts) else []


def _node_parameters() -> set[str]:
    from microinspect.ros2.config import Ros2NodeConfig, flat_leaves

    return set(flat_leaves(Ros2NodeConfig())) | {"use_sim_time"}


def _fly_key_known(key: str) -> bool:
    """Whether a dotted key names a field of the drone configuration (``fly --set KEY=VALUE``); below a mapping
    field (a component's params, ``mavlink.options``, a camera) any key is taken."""
    from pydantic import BaseModel

    from microinspect.fly.config import FlyConfig

    model = FlyConfig
    for part in key.split("."):
        f = model.model_fields.get(part) if model is not None else None
        if f is None:
            return model is None or model.model_config.get("extra") == "allow"
        ann = f.annotation
        model = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
    return True


def _problems(argv: list[str]) -> list[str]:
    """What in one command line does not parse: an unknown subcommand or option, a value a choice lacks, a ROS
    parameter the node does not declare, a ``fly --set`` key the drone configuration lacks."""
    import click

    from microinspect.cli.main import cli

    toks = [t.strip("[]") for t in argv[1:]]
    toks = [t for t in toks if t and t != "..."]
    cmd, ctx, path = cli, click.Context(cli), ["microinspect"]
    while isinstance(cmd, click.Group) and toks and not toks[0].startswith("-"):
        names = _alternatives(toks[0])
        if len(names) > 1:  # 'bench partition|calibration|...': every one must be a subcommand
            return [f"{' '.join(path)} has no subcommand {n!r}" for n in names if cmd.get_command(ctx, n) is None]
        sub = cmd.get_command(ctx, toks[0])
        if sub is None:
            return [] if _placeholder(toks[0]) else [f"{' '.join(path)} has no subcommand {toks[0]!r}"]
        path.append(toks.pop(0))
        cmd = sub
    where = " ".join(path)
    if isinstance(cmd, click.Group):
        return []
    params = {o: p for p in cmd.params if isinstance(p, click.Option) for o in (*p.opts, *p.secondary_opts)}
    out, i = [], 0
    while i < len(toks):
        t = toks[i]
        i += 1
        if t == "--ros-args":
            rest = toks[i:]
            for flag, value in zip(rest, rest[1:]):
                if flag == "-p" and ":=" in value and value.split(":=")[0] not in _node_parameters():
                    out.append(f"{where}: the node has no parameter {value.split(':=')[0]!r}")
            break
        if not re.fullmatch(r"--?[A-Za-z][\w-]*(=.*)?", t):
            continue  # an argument
        name, _, inline = t.partition("=")
        if name in ("-h", "--help"):
            continue
        p = params.get(name)
        if p is None:
            out.append(f"{where} has no option {name}")
            continue
        if p.is_flag or p.count:
            continue
        value = inline if inline else (toks[i] if i < len(toks) else "")
        i += 0 if inline else 1
        if isinstance(p.type, click.Choice):
            values = _alternatives(value) or ([] if _placeholder(value) else [value])
            out += [f"{where} {name}: {v!r} is not one of {list(p.type.choices)}" for v in values
                    if v not in p.type.choices]
        if where == "microinspect fly" and name == "--set" and "=" in value:
            key = value.split("=")[0]
            if not _placeholder(key) and not _fly_key_known(key):
                out.append(f"{where} --set: the drone configuration has no field {key!r}")
    return out


def test_every_command_in_the_docs_parses():
    """A renamed subcommand, option or choice, a node parameter or a drone-config key the docs still name fails
    here, with the page and line."""
    found, bad = 0, []
    for page in DOCS:
        for line, argv in _doc_commands(page.read_text()):
            found += 1
            bad += [f"{page.relative_to(ROOT)}:{line}: {p}" for p in _problems(argv)]
    assert found > 100, found  # the pages' commands were found at all
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("argv, problem", [
    ("microinspect runn --scene car", "no subcommand 'runn'"),
    ("microinspect run --scenes car", "no option --scenes"),
    ("microinspect run --scene tree --gimbal mavlinkk", "'mavlinkk' is not one of"),
    ("microinspect run --scene tree --gimbal inproc|mavlinkk", "'mavlinkk' is not one of"),
    ("microinspect bench partition|runn", "no subcommand 'runn'"),
    ("microinspect ros2 node --ros-args -p auto_starts:=true", "no parameter 'auto_starts'"),
    ("microinspect fly --config d.yaml --set mavlink.bauds=57600", "no field 'mavlink.bauds'"),
])
def test_a_wrong_command_in_the_docs_is_caught(argv, problem):
    import shlex

    got = _problems(shlex.split(argv))
    assert any(problem in p for p in got), got
    assert _problems(shlex.split(argv.replace("runn", "run").replace("scenes", "scene").replace("mavlinkk", "mavlink")
                                 .replace("auto_starts", "auto_start").replace("bauds", "baud"))) == []


#: Dotted names in the docs that are not configuration keys: the sections of a simulated MAVLink run's
#: summary.json (``mavlink.client``, ``mavlink.endpoint``).
_NOT_CONFIG_KEYS = {"mavlink.client", "mavlink.endpoint"}


def _unknown_config_keys(text: str) -> list[tuple[int, str]]:
    """(line, key) of every configuration key a page names in inline code (``mavlink.baud``, ``topics.nav_rgb``,
    ``settle.relative_within_m``, ``pipeline.feedforward: null``) that the drone configuration, the node
    configuration or the pipeline configuration lacks. Module paths (``pipeline.run.run``) and file names
    (``readiness.json``) are not keys."""
    from microinspect.ros2.config import Ros2NodeConfig, flat_leaves

    node = set(flat_leaves(Ros2NodeConfig()))
    fly_roots = {"mavlink", "dry_run", "cameras", "trigger", "readiness", "intrinsics", "pipeline"}
    pipeline_roots = {"settle", "partition", "tracking", "registration", "refine", "segmentor", "detector", "tracker"}
    out = []
    for m in re.finditer(r"`([a-z_]+(?:\.[a-z_*]+)+)(?::[^`]*)?`", text):
        key = m.group(1)
        parts = key.split(".")
        if key in _NOT_CONFIG_KEYS or key.endswith("*") or parts[-1] in ("json", "yaml", "csv", "md", "py") \
                or (SRC / "microinspect" / parts[0] / f"{parts[1]}.py").is_file():
            continue
        if parts[0] == "topics":
            known = key in node
        elif parts[0] in fly_roots:
            known = _fly_key_known(key)
        elif parts[0] in pipeline_roots:
            known = _fly_key_known("pipeline." + key)
        else:
            continue
        if not known:
            out.append((text[:m.start()].count("\n") + 1, key))
    return out


def test_every_config_key_in_the_docs_exists():
    """A renamed or moved configuration field that a page still names fails here (``mavlink.profile`` is
    refused: the link's profile is ``mavlink.options``)."""
    bad = [f"{page.relative_to(ROOT)}:{line}: no configuration field {key!r}"
           for page in DOCS for line, key in _unknown_config_keys(page.read_text())]
    assert not bad, "\n".join(bad)
    assert _unknown_config_keys("`mavlink.profile: auto`, `topics.nav_rgbb`, `settle.hold`") == [
        (1, "mavlink.profile"), (1, "topics.nav_rgbb"), (1, "settle.hold")]
    assert _unknown_config_keys("`mavlink.options`, `topics.nav_rgb`, `settle.hold_s`, `pipeline.run.run`") == []
