"""`microinspect run --record bag|rerun` and `--replay BAG`: a short simulated trap run recorded as a rosbag2, read
back with rosbags directly (topics, message types, counts), replayed through the pipeline without the simulator to
the same captures; the Rerun recorder against a stand-in module, and its error without rerun-sdk."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest
from click.testing import CliRunner

from microinspect.errors import ConfigError, InputError, MissingDependencyError
from microinspect.io import topics as T

MAX_TIME_S = 15.0


class _FakeRerun(types.ModuleType):
    """Stands in for ``rerun``: archetypes are recorded as (name, args, kwargs), streams keep what they logged."""

    def __init__(self):
        super().__init__("rerun")
        self.streams = []

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        if name == "RecordingStream":
            return self._stream
        return lambda *a, **k: (name, a, k)

    def _stream(self, app_id):
        s = types.SimpleNamespace(app_id=app_id, logged=[], saved=None, times=[])
        s.save = lambda path: setattr(s, "saved", path)
        s.set_time = lambda timeline, duration: s.times.append((timeline, duration))
        s.log = lambda path, item, static=False: s.logged.append((path, item[0], item[1], item[2], static))
        self.streams.append(s)
        return s


class _Tee:
    """One ``record`` hook feeding several recorders."""

    def __init__(self, *hooks):
        self.hooks = hooks

    def bind(self, ctx):
        for h in self.hooks:
            h.bind(ctx)

    def __call__(self, step, obs):
        for h in self.hooks:
            h(step, obs)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One short live trap run, recorded as a bag and (with the stand-in) as a Rerun recording."""
    from microinspect.io.rerun_log import RerunRunRecorder
    from microinspect.sim.recording import BagRunRecorder
    from microinspect.sim.session import RunSpec, run_inspection

    out = tmp_path_factory.mktemp("live")
    fake = _FakeRerun()
    saved = sys.modules.get("rerun")
    sys.modules["rerun"] = fake
    try:
        bag_rec = BagRunRecorder(out / "flight.mcap")
        rr_rec = RerunRunRecorder(out / "flight.rrd")
        try:
            result = run_inspection(RunSpec(scene="trap", max_time_s=MAX_TIME_S), out, record=_Tee(bag_rec, rr_rec))
        finally:
            bag_rec.close()
            rr_rec.close()
    finally:
        if saved is None:
            sys.modules.pop("rerun", None)
        else:
            sys.modules["rerun"] = saved
    return types.SimpleNamespace(out=out, bag=out / "flight.mcap", result=result, frames=bag_rec.frames,
                                 rerun=fake.streams[0], rr_frames=rr_rec.frames)


@pytest.mark.slow
def test_the_bag_reads_back_with_rosbags(recorded):
    from rosbags.highlevel import AnyReader

    res = recorded.result
    assert res.summary["captures"] >= 4, "the short trap run should capture several windows"
    with AnyReader([recorded.bag]) as reader:
        types_ = {c.topic: c.msgtype for c in reader.connections}
        counts = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        import yaml

        info = yaml.safe_load((recorded.bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["storage_identifier"] == "mcap" and list(recorded.bag.glob("*.mcap"))
        assert info["custom_data"]["microinspect.schema_version"] == str(T.SCHEMA_VERSION)
        for name in (T.NAV_IMAGE.name, T.NAV_DEPTH.name, T.NAV_CAMERA_INFO.name, T.INS_CAMERA_INFO.name,
                     T.INS_IMAGE.name, T.GIMBAL_REPORT_BODY.name, T.VEHICLE_ATTITUDE.name, T.GIMBAL_SETPOINT.name,
                     T.PIPELINE_WINDOWS.name, T.PIPELINE_EVENTS.name, T.PIPELINE_CAPTURES.name,
                     T.PIPELINE_STEPS.name, T.SIM_TRUTH.name):
            assert types_.get(name) == T.topic(name).msgtype, name
        n = recorded.frames
        for name in (T.NAV_IMAGE.name, T.NAV_DEPTH.name, T.GIMBAL_REPORT_BODY.name, T.VEHICLE_ATTITUDE.name,
                     T.PIPELINE_STEPS.name, T.SIM_TRUTH.name):
            assert counts[name] == n, name
        assert counts[T.NAV_CAMERA_INFO.name] == counts[T.INS_CAMERA_INFO.name] == 1
        assert counts[T.PIPELINE_CAPTURES.name] == counts[T.INS_IMAGE.name] == len(res.captures)
        assert counts[T.PIPELINE_WINDOWS.name] == res.summary["partitions"]
        assert counts[T.PIPELINE_EVENTS.name] == len(res.events)
        # The raw report (V_R_Gt as MAVLink sends it) beside the body-relative one the model used.
        assert types_.get(T.GIMBAL_REPORT.name) == T.GIMBAL_REPORT.msgtype and counts[T.GIMBAL_REPORT.name] == n
        assert 0 < counts[T.GIMBAL_SETPOINT.name] <= n
        # Message contents: the capture records and the first image decode to what the live run had.
        conns = [c for c in reader.connections if c.topic == T.PIPELINE_CAPTURES.name]
        caps = [json.loads(reader.deserialize(raw, c.msgtype).data) for c, _, raw in reader.messages(conns)]
        assert [(c["task"], round(c["stamp_s"], 6)) for c in caps] == \
            [(c.task, round(c.stamp_s, 6)) for c in res.captures]
        conns = [c for c in reader.connections if c.topic == T.NAV_IMAGE.name]
        c, stamp, raw = next(iter(reader.messages(conns)))
        msg = reader.deserialize(raw, c.msgtype)
        assert (msg.height, msg.width, msg.encoding) == (480, 640, "rgb8")
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamp  # log time = header stamp
        conns = [c for c in reader.connections if c.topic == T.SIM_TRUTH.name]
        truth = json.loads(reader.deserialize(next(iter(reader.messages(conns)))[2], T.STRING).data)
        assert set(truth) >= {"W_T_N", "W_T_I", "W_T_B"} and len(truth["W_T_N"]["q_wxyz"]) == 4


@pytest.mark.slow
def test_replay_reaches_the_same_captures(recorded, tmp_path):
    from microinspect.pipeline.replay import replay_bag
    from microinspect.report import attach_report

    res = recorded.result
    s = replay_bag(recorded.bag, tmp_path / "replay", on_written=attach_report)
    assert s["same_captures_as_recorded"]
    # Not stopped: "interrupted" is null, as a simulated run's summary has it (what run says after a late signal).
    assert s["finished"] is True and "interrupted" in s and s["interrupted"] is None
    assert s["captures"] == len(res.captures) and s["revisits"] == res.summary["revisits"]
    assert s["windows_planned"] == res.summary["windows_planned"]
    assert s["est_error_mean_deg"] == pytest.approx(res.summary["est_error_mean_deg"], abs=1e-4)
    assert s["frames"] == recorded.frames
    assert s["components"] == res.summary["components"]  # the same components, built the same way
    assert s["detections"] == sum(len(c.detections) for c in res.captures)  # the same images, the same detector
    written = json.loads((tmp_path / "replay" / "summary.json").read_text())
    assert written["captures"] == s["captures"]
    caps = sorted((tmp_path / "replay" / "captures").glob("*.json"))
    assert len(caps) == len(res.captures) and len(list((tmp_path / "replay" / "captures").glob("*.png"))) == len(caps)
    doc = json.loads(caps[0].read_text())
    assert doc["task"] == res.captures[0].task and "true_error_deg" not in doc  # no ground truth offline
    live_windows = [(c.window.x0, c.window.y0, c.window.x1, c.window.y1) for c in res.captures]
    replay_windows = [(d["window"]["x0"], d["window"]["y0"], d["window"]["x1"], d["window"]["y1"])
                      for d in (json.loads(p.read_text()) for p in caps)]
    assert replay_windows == live_windows
    # A replay's folder gets the report too: the replay's capture JSON (corrected attitude, no truth) reads.
    rep = json.loads((tmp_path / "replay" / "report" / "report.json").read_text())
    assert (tmp_path / "replay" / "report.html").is_file() and rep["mosaic"]["placed"] == len(caps)


@pytest.mark.slow
def test_cli_replay_prints_the_summary(recorded, tmp_path):
    from microinspect.cli.run import run

    r = CliRunner().invoke(run, ["--replay", str(recorded.bag), "--out", str(tmp_path / "r")])
    assert r.exit_code == 0, r.output
    last = json.loads(r.output.strip().splitlines()[-1])
    assert last["captures"] == len(recorded.result.captures) and last["same_captures_as_recorded"] is True
    assert "same captures as recorded" in r.output
    # Another configuration (open loop) is a different pipeline: it runs, and says whether it matched.
    r = CliRunner().invoke(run, ["--replay", str(recorded.bag), "--no-feedback", "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output.strip().splitlines()[-1])["captures"] >= 0


@pytest.mark.slow
def test_rerun_recording_logs_views_windows_paths_and_scene(recorded):
    s = recorded.rerun
    assert s.saved.endswith("flight.rrd")
    by_path = {}
    for path, kind, args, kwargs, static in s.logged:
        by_path.setdefault(path, []).append((kind, args, kwargs, static))
    n = recorded.rr_frames
    assert [k for k, *_ in by_path["nav/image"]].count("Image") == n
    assert [k for k, *_ in by_path["ins/image"]].count("Image") == len(recorded.result.captures)
    kind, _, kw, _ = by_path["nav/image/windows"][0]
    assert kind == "Boxes2D" and len(kw["mins"]) == recorded.result.summary["windows_planned"]
    for strip in ("nav/image/setpoint_path", "nav/image/actual_path"):
        kind, args, _, _ = by_path[strip][-1]
        assert kind == "LineStrips2D" and len(args[0][0]) > 1
    # The actual path follows the setpoint path (the sweep's estimated error is a fraction of a degree).
    sp = np.array(by_path["nav/image/setpoint_path"][-1][1][0][0])
    act = np.array(by_path["nav/image/actual_path"][-1][1][0][0])
    nearest = np.min(np.linalg.norm(act[:, None, :] - sp[None, :, :], axis=2), axis=1)
    assert np.median(nearest) < 3.0
    kind, args, kw, _ = by_path["world/scene"][0]
    assert kind == "Points3D" and len(args[0]) > 100 and len(kw["colors"]) == len(args[0])
    assert [k for k, *_ in by_path["world/ins_camera"]].count("Transform3D") == n
    assert ("Pinhole", True) in [(k, st) for k, _, _, st in by_path["world/nav_camera"]]
    assert all(t == "sim_time" for t, _ in s.times) and len(s.times) == n


def test_rerun_without_rerun_sdk_is_one_line_with_the_install_command(monkeypatch, tmp_path, capsys):
    from microinspect.cli.main import main
    from microinspect.io.rerun_log import RerunRunRecorder

    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    with pytest.raises(MissingDependencyError, match=r"pip install 'microinspect\[viz\]'"):
        RerunRunRecorder(tmp_path / "x.rrd")
    # The CLI fails before the run starts, with the one-line message on stderr.
    assert main(["run", "--scene", "trap", "--record", "rerun", "--quiet", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "rerun-sdk" in err and "pip install 'microinspect[viz]'" in err
    assert not (tmp_path / "o").exists()


def test_a_recording_is_not_overwritten_and_options_are_checked(tmp_path):
    from microinspect.cli.run import run
    from microinspect.pipeline.replay import replay_bag
    from microinspect.sim.recording import BagRunRecorder

    (tmp_path / "flight.mcap").mkdir()
    with pytest.raises(InputError, match="never overwritten"):
        BagRunRecorder(tmp_path / "flight.mcap")
    r = CliRunner().invoke(run, ["--record-path", str(tmp_path / "b"), "--out", str(tmp_path / "o")])
    assert isinstance(r.exception, ConfigError) and "--record" in str(r.exception)
    with pytest.raises(InputError):
        replay_bag(tmp_path / "flight.mcap")  # an empty directory is not a bag


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_replay_stopped_by_a_signal_leaves_a_complete_folder(recorded, tmp_path, sig):
    """Ctrl-C mid-replay printed 'aborted' and left captures/ with summary.json "running": true (no
    calibration.yaml, so 'microinspect report' refused the folder)."""
    import os
    import signal
    import subprocess
    import time
    from pathlib import Path

    out = tmp_path / "r"
    src = Path(__file__).resolve().parents[1] / "src"
    env = {**os.environ, "PYTHONPATH": str(src), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "microinspect.cli.main", "run", "--replay", str(recorded.bag),
                             "--out", str(out)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any((out / "captures").glob("*.json")):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + getattr(signal, sig), err
    assert f"stopped by {sig}: the run folder is complete" in err and "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["finished"] is False and s["interrupted"] == sig and "running" not in s
    assert s["captures"] < len(recorded.result.captures)
    assert (out / "calibration.yaml").is_file() and (out / "report.html").is_file()
