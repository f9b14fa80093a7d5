"""microinspect fly: the drone config, readiness refusals, triggers and the runner's shutdown paths (fakes only;
the simulator end to end is in test_fly_dryrun.py, serial MAVLink in test_fly_serial.py)."""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from microinspect.errors import ConfigError
from microinspect.fly.config import TRIGGER_COMMAND, build_fly_config, load_fly_config
from microinspect.fly.readiness import NotReadyError, Readiness, Rig, prepare_rig
from microinspect.fly.runner import FlyRunner, KeyTrigger
from microinspect.interfaces import InspectionFrame, NavFrame
from microinspect.io.calibration_file import file_from_model, save_calibration

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "drone.yaml"


# --- the config ---------------------------------------------------------------------------------------------------

def test_example_drone_yaml_is_the_papers_rig_with_paths_relative_to_it():
    cfg = load_fly_config(EXAMPLE)
    nav = cfg.cameras.nav
    assert nav.kind == "stereo" and nav.spec_dict["layout"] == "side-by-side"
    assert (nav.spec_dict["width"], nav.spec_dict["height"], nav.spec_dict["fps"]) == (672, 376, 15)
    assert (cfg.cameras.ins["width"], cfg.cameras.ins["height"]) == (1280, 720)
    assert cfg.mavlink.url == "serial:/dev/ttyTHS1" and cfg.mavlink.baud == 921600
    assert cfg.mavlink.source_component == 191
    base = EXAMPLE.parent
    assert Path(cfg.calibration) == base / "drone_calibration.yaml"
    assert Path(nav.stereo_calibration) == base / "zed2_vga_stereo.yaml"
    assert Path(cfg.intrinsics.ins) == base / "sony_55mm_4x.yaml"
    assert Path(cfg.pipeline.segmentor.params["checkpoint"]) == base / "models" / "trunk-seg.onnx"
    assert nav.spec_dict["source"] == "/dev/video0"  # a device is not a path to resolve
    assert cfg.pipeline.partition.occupancy == 0.3 and cfg.pipeline.depth_range_m == (0.3, 10.0)
    # The dry run swaps the checkpoints for the simulated scene's components and keeps the rest.
    dry = cfg.for_dry_run()
    assert (dry.pipeline.segmentor.name, dry.pipeline.detector.name) == ("color", "blob")
    assert dry.pipeline.segmentor.params == {} and dry.pipeline.partition.occupancy == 0.3


def test_overrides_and_errors_name_the_field():
    cfg = load_fly_config(EXAMPLE, {"mavlink.baud": 57600, "pipeline.dwell_s": 1.5})
    assert cfg.mavlink.baud == 57600 and cfg.pipeline.dwell_s == 1.5
    with pytest.raises(ConfigError, match=r"mavlink\.baud"):
        load_fly_config(EXAMPLE, {"mavlink.baud": 0})
    with pytest.raises(ConfigError, match=r"pipeline\.partition\.overlap"):
        load_fly_config(EXAMPLE, {"pipeline.partition.overlap": 1.5})
    with pytest.raises(ConfigError, match=r"mavlink\.bogus"):
        load_fly_config(EXAMPLE, {"mavlink.bogus": 1})
    with pytest.raises(ConfigError, match="stereo_calibration"):
        build_fly_config({"cameras": {"nav": {"source": 0, "kind": "stereo"}, "ins": {"source": 1}}})
    with pytest.raises(ConfigError, match="depth"):
        build_fly_config({"cameras": {"nav": {"source": 0, "kind": "rgbd"}, "ins": {"source": 1}}})
    with pytest.raises(ConfigError, match=r"cameras\.ins"):
        build_fly_config({"cameras": {"nav": {"source": 0, "kind": "rgbd", "depth": {"source": 2}}, "ins": {}}})


# --- fakes ----------------------------------------------------------------------------------------------------------

class FakeFrame:
    def __init__(self, image, stamp_s, seq):
        self.image, self.stamp_s, self.seq = image, stamp_s, seq


class FakeStream:
    """A camera that delivers a new (H, W, 3) frame on every latest() call, stamped 1/fps apart."""

    def __init__(self, width, height, fps=15.0):
        self.size, self.fps, self.seq, self.closed = (width, height), fps, 0, False
        self.lost_reason = None

    def latest(self, max_age_s=None):
        self.seq += 1
        return FakeFrame(np.zeros((self.size[1], self.size[0], 3), np.uint8), self.seq / self.fps, self.seq)

    def close(self):
        self.closed = True


def _opener(sizes, fps=None):
    streams = {}

    def open_(name, spec, timeout_s):
        w, h = sizes[name]
        streams[name] = FakeStream(w, h, (fps or {}).get(name, spec.get("fps") or 15.0))
        return streams[name]

    return open_, streams


def _rgbd_doc(tmp_path, model, **over):
    calib = save_calibration(file_from_model(model, "test"), tmp_path / "calibration.yaml")
    doc = {
        "cameras": {"nav": {"source": 0, "kind": "rgbd", "width": 640, "height": 480, "fps": 15,
                            "depth": {"source": 1, "width": 640, "height": 480}},
                    "ins": {"source": 2, "width": 1280, "height": 720, "fps": 30}},
        "calibration": str(calib),
        "mavlink": {"url": f"udpin:127.0.0.1:{_free_port()}", "connect_timeout_s": 0.3},
        "pipeline": {"segmentor": {"name": "color"}, "detector": {"name": "blob"}},
        "record": False,
    }
    for k, v in over.items():
        node = doc
        *head, last = k.split(".")
        for p in head:
            node = node[p]
        node[last] = v
    return doc


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- refusals -------------------------------------------------------------------------------------------------------

def test_a_damaged_calibration_is_named_once_in_the_readiness_table(tmp_path, ideal_model):
    """The calibration loader names its file; the readiness row put the path in front of it again."""
    doc = _rgbd_doc(tmp_path, ideal_model)
    calib = Path(doc["calibration"])
    calib.write_text(calib.read_text().replace("fx: ", "fx: abc #", 1))
    cfg = build_fly_config(doc)
    opener, _ = _opener({"nav": (640, 480), "nav depth": (640, 480), "ins": (1280, 720)})
    with pytest.raises(NotReadyError) as e:
        prepare_rig(cfg, camera_opener=opener, source_factory=lambda **kw: pytest.fail("no source when not ready"))
    first = e.value.readiness.first_failure
    assert first.check == "calibration" and "fx" in first.detail
    assert first.detail.count(str(calib)) == 1, first.detail


def test_calibration_whose_size_disagrees_with_the_camera_is_refused(tmp_path, ideal_model):
    # The camera delivers 320x240 where the config asks for it too, but the calibration's K_nav is 640x480.
    cfg = build_fly_config(_rgbd_doc(tmp_path, ideal_model, **{"cameras.nav.width": 320, "cameras.nav.height": 240}))
    opener, streams = _opener({"nav": (320, 240), "nav depth": (640, 480), "ins": (1280, 720)})
    with pytest.raises(NotReadyError) as e:
        prepare_rig(cfg, camera_opener=opener, source_factory=lambda **kw: pytest.fail("no source when not ready"))
    ready = e.value.readiness
    first = ready.first_failure
    assert first.check == "calibration" and "640x480" in first.detail and "320x240" in first.detail
    assert str(e.value).startswith("not ready: calibration:") and "fix:" in str(e.value)
    assert "\n" not in str(e.value)
    gimbal = next(r for r in ready.rows if r.check == "gimbal")
    assert not gimbal.ok and "not contacted" in gimbal.detail  # nothing was commanded
    assert all(s.closed for s in streams.values())  # what was opened is closed again
    table = ready.table()
    assert "FAIL" in table and "nav camera" in table and "check" in table.splitlines()[0]


def test_no_gimbal_answer_within_the_timeout_is_refused(tmp_path, ideal_model):
    cfg = build_fly_config(_rgbd_doc(tmp_path, ideal_model))
    opener, streams = _opener({"nav": (640, 480), "nav depth": (640, 480), "ins": (1280, 720)})
    with pytest.raises(NotReadyError) as e:
        prepare_rig(cfg, camera_opener=opener, source_factory=lambda **kw: pytest.fail("no source when not ready"))
    ready = e.value.readiness
    assert [r.check for r in ready.rows if r.ok] == ["nav camera", "nav depth camera", "ins camera", "calibration",
                                                     "segmentor", "tracker", "detector"]
    bad = ready.first_failure
    assert bad.check == "gimbal" and "no vehicle heartbeat" in bad.detail and "0.3 s" in bad.detail
    assert "mavlink.url" in bad.fix
    assert all(s.closed for s in streams.values())


def test_camera_below_its_frame_rate_is_refused(tmp_path, ideal_model):
    cfg = build_fly_config(_rgbd_doc(tmp_path, ideal_model, readiness={"fps_window_s": 0.05}))
    opener, _ = _opener({"nav": (640, 480), "nav depth": (640, 480), "ins": (1280, 720)}, fps={"ins": 20.0})
    with pytest.raises(NotReadyError) as e:
        prepare_rig(cfg, camera_opener=opener)
    bad = e.value.readiness.first_failure
    assert bad.check == "ins camera" and "20.0 fps" in bad.detail and "expected 30 fps" in bad.detail


def test_missing_camera_is_refused_by_the_command(tmp_path, ideal_model):
    pytest.importorskip("microinspect.io.cameras")
    doc = _rgbd_doc(tmp_path, ideal_model)
    doc["cameras"]["nav"]["source"] = str(tmp_path / "no-such-nav.mp4")
    (tmp_path / "drone.yaml").write_text(json.dumps(doc))  # JSON is YAML
    from microinspect.cli.fly import fly

    result = CliRunner().invoke(fly, ["--config", str(tmp_path / "drone.yaml")])
    assert result.exit_code == 2, result.output
    lines = result.output.splitlines()
    assert lines[0].split()[:3] == ["check", "status", "detail"]
    assert any(line.startswith("nav camera") and "FAIL" in line for line in lines)
    err = [line for line in lines if line.startswith("error: not ready: nav camera:")]
    assert len(err) == 1 and "no-such-nav.mp4" in err[0] and "fix:" in err[0]


# --- triggers -------------------------------------------------------------------------------------------------------

def test_key_trigger_on_a_terminal_only():
    master, slave = os.openpty()
    try:
        with os.fdopen(slave, "r", closefd=False) as tty:
            key = KeyTrigger(tty)
            assert key.enabled and key.poll() is None
            os.write(master, b"\n")
            assert key.poll() == "start"
            os.write(master, b"s\n")
            assert key.poll() == "start"
            os.write(master, b"x\n")
            assert key.poll() is None
            os.write(master, b"q\n")
            assert key.poll() == "stop-all"
    finally:
        os.close(master)
        os.close(slave)
    r, w = os.pipe()
    try:
        with os.fdopen(r, "r", closefd=False) as pipe:
            assert not KeyTrigger(pipe).enabled  # CI: stdin is no terminal, no key trigger
    finally:
        os.close(r)
        os.close(w)


def test_trigger_command_is_mav_cmd_user_1():
    from pymavlink.dialects.v20 import common as mavlink

    assert TRIGGER_COMMAND == mavlink.MAV_CMD_USER_1 == 31010


# --- the runner's shutdown paths --------------------------------------------------------------------------------

class RecLink:
    """A gimbal link that records what the runner does with it."""

    def __init__(self):
        self.closed_with, self.commands = None, []
        self.lost_reason = None
        self.last_setpoint = None

    def command(self, pan_rad, tilt_rad, stamp_s, rate_rad_s=None):
        self.commands.append((pan_rad, tilt_rad))

    def state_at(self, stamp_s):
        return None

    def attitude_at(self, stamp_s):
        return None

    def close(self, neutral=None):
        self.closed_with = {"neutral": neutral}


class NoSurface:
    last_reason = "test: no surface"

    def segment(self, frame):
        return None


class ScriptedSource:
    """Navigation frames with a script: ``lost`` frame numbers have no frame and a lost camera; ``on_frame(n)`` may
    raise (Ctrl-C, a crash)."""

    def __init__(self, n_frames=40, lost=(), on_frame=None):
        self.n, self.n_frames, self.lost, self.on_frame = 0, n_frames, set(lost), on_frame
        self.lost_reason, self.closed, self.finished = None, False, False
        self.roi_holder = None

    def next_nav(self):
        self.n += 1
        if self.on_frame is not None:
            self.on_frame(self.n)
        if self.n > self.n_frames:
            self.finished = True
            return None
        if self.n in self.lost:
            self.lost_reason = "camera 'nav' (/dev/video0): no frame for 0.6 s (stale_after_s 0.5)"
            return None
        self.lost_reason = None
        rgb = np.zeros((480, 640, 3), np.uint8)
        return NavFrame(rgb, np.full((480, 640), 3.0, np.float32), self.n / 15.0, self.n)

    def capture_inspection(self):
        return InspectionFrame(np.zeros((720, 1280, 3), np.uint8), self.n / 15.0)

    def close(self):
        self.closed = True


def _fake_rig(model, source):
    return Rig(source=source, link=RecLink(), model=model, segmentor=NoSurface(), tracker=None, detector=None)


def _runner(tmp_path, model, source, record=False, compress=False, **kw):
    cfg = build_fly_config({"cameras": {"nav": {"source": 0, "kind": "rgbd", "depth": {"source": 1}},
                                        "ins": {"source": 2}},
                            "pipeline": {"feedback": False}, "record": record, "record_compress": compress})
    rig = _fake_rig(model, source)
    ready = Readiness()
    ready.add("test", True, "fake rig")
    return FlyRunner(cfg, rig, tmp_path / "session", readiness=ready, idle_sleep_s=0.0, **kw), rig


class QuitAfter:
    def __init__(self, polls):
        self.polls = polls

    def poll(self):
        self.polls -= 1
        return "stop-all" if self.polls <= 0 else None


def _assert_clean(rig, session: Path, stopped: str):
    assert rig.link.closed_with == {"neutral": True}  # gimbal to neutral (and control released by the link)
    assert rig.source.closed
    summary = json.loads((session / "summary.json").read_text())
    assert summary["stopped"] == stopped
    assert (session / "readiness.json").is_file()
    kinds = [json.loads(line)["kind"] for line in (session / "session.jsonl").read_text().splitlines()]
    assert kinds[-1] == "shutdown"
    ins = session / "inspection_000"
    assert (ins / "summary.json").is_file() and (ins / "events.jsonl").is_file()
    comps = json.loads((ins / "summary.json").read_text())["components"]  # which components produced it
    assert comps["segmentor"]["name"] == "color" and "tracker" not in comps  # the test config: defaults, open loop
    return summary, kinds, ins


def test_writing_an_inspections_folder_is_announced_and_the_runner_says_so_meanwhile(tmp_path, ideal_model,
                                                                                     monkeypatch):
    """Writing a folder takes seconds: an ``inspection_writing`` event comes first, ``runner.writing`` names the
    inspection while it lasts (what the ROS 2 node's status says: its lockstep simulator waits on it), and it is
    None again once the folder is written."""
    from microinspect.pipeline.record import RunRecord

    src = ScriptedSource(n_frames=1000)
    runner, rig = _runner(tmp_path, ideal_model, src, auto_start=True, triggers=[QuitAfter(20)])
    seen = []
    finish = RunRecord.finish

    def spy(self, *a, **kw):
        seen.append(runner.writing)
        return finish(self, *a, **kw)

    monkeypatch.setattr(RunRecord, "finish", spy)
    runner.run()
    _, kinds, _ = _assert_clean(rig, tmp_path / "session", "quit")
    assert seen == [0] and runner.writing is None
    assert kinds.index("inspection_writing") < kinds.index("inspection_end")


@pytest.mark.parametrize("compress", [False, True])
def test_quit_after_a_camera_outage_pauses_and_shuts_down_cleanly(tmp_path, ideal_model, compress):
    src = ScriptedSource(n_frames=1000, lost=range(5, 9))
    runner, rig = _runner(tmp_path, ideal_model, src, record=True, compress=compress, auto_start=True,
                          triggers=[QuitAfter(20)])
    summary = runner.run()
    _, kinds, ins = _assert_clean(rig, tmp_path / "session", "quit")
    assert "camera_lost" in kinds and "camera_back" in kinds
    assert kinds.index("camera_lost") < kinds.index("camera_back")
    events = [json.loads(line) for line in (ins / "events.jsonl").read_text().splitlines()]
    ev_kinds = [e["kind"] for e in events]
    # The executor saw the lost camera as a paused sweep and resumed after it.
    assert "camera_lost" in ev_kinds and "paused" in ev_kinds and "resumed" in ev_kinds
    assert ev_kinds.index("camera_lost") < ev_kinds.index("paused") < ev_kinds.index("resumed")
    assert summary["inspections"][0]["status"] == "stopped"
    assert Path(summary["bag"]).is_dir()  # the bag was flushed
    from microinspect.pipeline.replay import bag_metadata

    assert "microinspect.config" in bag_metadata(summary["bag"])


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_and_sigterm_shut_down_cleanly(tmp_path, ideal_model, signum):
    def interrupt(n):
        if n == 6:
            signal.raise_signal(signum)

    src = ScriptedSource(n_frames=1000, on_frame=interrupt)
    runner, rig = _runner(tmp_path, ideal_model, src, auto_start=True)
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    summary = runner.run()
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before  # restored
    _assert_clean(rig, tmp_path / "session", "interrupted")
    assert summary["inspections"][0]["status"] == "interrupted"
    # SIGTERM was told as 'Ctrl-C: shutting down' and exit status 130: the signal is named, 128 + its number
    name = signal.Signals(signum).name
    assert summary["interrupted"] == name and runner.exit_code == 128 + signum
    said = {"SIGINT": "Ctrl-C: shutting down", "SIGTERM": "SIGTERM: shutting down"}[name]
    assert said in (tmp_path / "session" / "session.jsonl").read_text()


def test_an_exception_shuts_down_cleanly_and_is_raised(tmp_path, ideal_model):
    def crash(n):
        if n == 4:
            raise RuntimeError("segmentor crashed")

    src = ScriptedSource(n_frames=1000, on_frame=crash)
    runner, rig = _runner(tmp_path, ideal_model, src, auto_start=True)
    with pytest.raises(RuntimeError, match="segmentor crashed"):
        runner.run()
    _, kinds, _ = _assert_clean(rig, tmp_path / "session", "error")
    assert "error" in kinds


def test_end_of_frames_ends_the_inspection_cleanly(tmp_path, ideal_model, monkeypatch):
    import microinspect.fly.runner as fly_runner

    handed_back = []  # the freed heap goes back to the system after every inspection (a long flight stays flat)
    monkeypatch.setattr(fly_runner, "release_freed_memory", lambda: handed_back.append(runner.ex) or True)
    src = ScriptedSource(n_frames=10)
    runner, rig = _runner(tmp_path, ideal_model, src, auto_start=True)
    summary = runner.run()
    _assert_clean(rig, tmp_path / "session", "source ended")
    assert summary["inspections"][0]["frames"] == 10
    assert rig.link.commands == []  # no surface: nothing was pointed at
    assert handed_back == [None]  # once, after the inspection's executor was let go


# --- the real camera module, on image folders ---------------------------------------------------------------------

def _folder(path: Path, n: int, w: int, h: int, depth: bool = False) -> str:
    import cv2

    path.mkdir(parents=True)
    for i in range(n):
        img = np.full((h, w), 3000, np.uint16) if depth else np.full((h, w, 3), 40 + i, np.uint8)
        cv2.imwrite(str(path / f"{i:04d}.png"), img)
    return str(path)


def _folder_doc(tmp_path, model, nav_size):
    doc = _rgbd_doc(tmp_path, model, readiness={"fps_window_s": 0.3, "camera_timeout_s": 2.0})
    loop = {"loop": True, "fps": 15}
    doc["cameras"] = {
        "nav": {"kind": "rgbd", "source": _folder(tmp_path / "nav", 3, *nav_size), "width": nav_size[0],
                "height": nav_size[1], **loop,
                "depth": {"source": _folder(tmp_path / "depth", 3, *nav_size, depth=True), "format": "depth_mm",
                          **loop}},
        "ins": {"source": _folder(tmp_path / "ins", 3, 128, 72), "width": 128, "height": 72, **loop},
    }
    return doc


def test_real_cameras_from_folders_pass_and_a_calibration_of_another_size_is_refused(tmp_path):
    pytest.importorskip("microinspect.io.cameras")
    from microinspect.geometry import Intrinsics, KinematicModel, RigidTransform

    model = KinematicModel(Intrinsics.from_hfov(64, 48, 90.0), Intrinsics.from_hfov(128, 72, 10.0),
                           RigidTransform(np.eye(3), np.zeros(3)))
    # Cameras and calibration agree: every camera row passes on the real CameraStream; the gimbal is not there.
    cfg = build_fly_config(_folder_doc(tmp_path / "a", model, (64, 48)))
    with pytest.raises(NotReadyError) as e:
        prepare_rig(cfg)
    rows = {r.check: r for r in e.value.readiness.rows}
    assert rows["nav camera"].ok and "64x48" in rows["nav camera"].detail and "fps" in rows["nav camera"].detail
    assert rows["ins camera"].ok and rows["calibration"].ok
    assert e.value.readiness.first_failure.check == "gimbal"
    # The same cameras against a calibration made at 640x480.
    cfg = build_fly_config(_folder_doc(tmp_path / "b", model, (80, 60)))
    with pytest.raises(NotReadyError) as e:
        prepare_rig(cfg)
    bad = e.value.readiness.first_failure
    assert bad.check == "calibration" and "64x48" in bad.detail and "80x60" in bad.detail


class _AnsweringLink(RecLink):
    """A gimbal that answered the readiness check (heartbeat, attitude report, control granted)."""

    target_system, has_control = 1, True

    def __init__(self):
        super().__init__()
        self.timeline = type("T", (), {"gimbal": type("G", (), {"newest_s": 0.0})()})()

    def poll(self):
        return 0


def test_real_rig_from_folders_runs_and_closes_every_camera(tmp_path):
    pytest.importorskip("microinspect.io.drone_source")
    from microinspect.geometry import Intrinsics, KinematicModel, RigidTransform

    model = KinematicModel(Intrinsics.from_hfov(64, 48, 90.0), Intrinsics.from_hfov(128, 72, 10.0),
                           RigidTransform(np.eye(3), np.zeros(3)))
    cfg = build_fly_config(_folder_doc(tmp_path, model, (64, 48)))
    rig, ready = prepare_rig(cfg, link_factory=lambda cfg, **kw: _AnsweringLink())
    assert ready.ok and [r.check for r in ready.rows][-1] == "gimbal"
    from microinspect.io.drone_source import DroneFrameSource

    assert isinstance(rig.source, DroneFrameSource)
    runner = FlyRunner(cfg, rig, tmp_path / "session", auto_start=True, idle_sleep_s=0.0)
    t_end = time.monotonic() + 10.0

    class QuitAfterFrames:  # the folders deliver at 15 fps: quit after a few frames (or 10 s)
        def poll(self):
            return "stop-all" if runner._ins.get("frames", 0) >= 4 or time.monotonic() > t_end else None

    runner.triggers = [QuitAfterFrames()]
    summary = runner.run()
    assert summary["stopped"] == "quit" and summary["inspections"][0]["frames"] >= 4
    assert rig.link.closed_with == {"neutral": True}
    assert all(not getattr(c, "is_open", False) for c in rig.cameras)  # every stream closed


# --- stereo and checkpoints ---------------------------------------------------------------------------------------

class FakeStereo(FakeStream):
    def latest(self, max_age_s=None):
        f = super().latest()
        f.left, f.right = f.image, f.image.copy()
        return f


def _stereo_doc(tmp_path, model, calib_size):
    from microinspect.geometry import Intrinsics
    from microinspect.perception.stereo_calibration import StereoCalibration

    w, h = calib_size
    K = Intrinsics(263.29 * w / 672, 263.29 * w / 672, (w - 1) / 2, (h - 1) / 2, w, h)
    StereoCalibration(K, K, np.eye(3), np.array([-0.12, 0.0, 0.0]), (w, h)).to_opencv_yaml(tmp_path / "zed.yaml")
    doc = _rgbd_doc(tmp_path, model)
    doc["cameras"]["nav"] = {"kind": "stereo", "source": 0, "layout": "side-by-side", "width": 672, "height": 376,
                             "fps": 15, "stereo_calibration": str(tmp_path / "zed.yaml")}
    return doc


def test_stereo_calibration_of_another_size_is_refused_and_a_matching_one_gives_k_nav(tmp_path):
    from microinspect.geometry import Intrinsics, KinematicModel, RigidTransform

    model = KinematicModel(Intrinsics.from_hfov(672, 376, 104.0), Intrinsics.from_hfov(1280, 720, 9.1),
                           RigidTransform(np.eye(3), np.zeros(3)))
    opener, _ = _opener({"nav": (1280, 720), "ins": (1280, 720)})
    streams = {}

    def stereo_opener(name, spec, timeout_s):
        streams[name] = FakeStereo(672, 376, 15.0)
        return streams[name]

    # Calibrated at HD720 while the camera runs at VGA: refused.
    cfg = build_fly_config(_stereo_doc(tmp_path / "a", model, (1280, 720)))
    with pytest.raises(NotReadyError) as e:
        prepare_rig(cfg, camera_opener=opener, stereo_opener=stereo_opener)
    bad = e.value.readiness.first_failure
    assert bad.check == "stereo calibration" and "1280x720" in bad.detail and "672x376" in bad.detail
    assert streams["nav"].closed
    # Calibrated at VGA: the rectified left eye's intrinsics become K_nav (the gimbal is not there).
    cfg = build_fly_config(_stereo_doc(tmp_path / "b", model, (672, 376)))
    with pytest.raises(NotReadyError) as e:
        prepare_rig(cfg, camera_opener=opener, stereo_opener=stereo_opener)
    rows = {r.check: r for r in e.value.readiness.rows}
    assert rows["stereo calibration"].ok and "rectified 672x376" in rows["stereo calibration"].detail
    assert rows["calibration"].ok and "stereo rectification" in rows["calibration"].detail
    assert e.value.readiness.first_failure.check == "gimbal"


def test_missing_checkpoint_is_refused(tmp_path, ideal_model):
    doc = _rgbd_doc(tmp_path, ideal_model)
    doc["pipeline"]["detector"] = {"name": "yolo-onnx", "params": {"checkpoint": str(tmp_path / "micro.onnx")}}
    cfg = build_fly_config(doc)
    opener, _ = _opener({"nav": (640, 480), "nav depth": (640, 480), "ins": (1280, 720)})
    with pytest.raises(NotReadyError) as e:
        prepare_rig(cfg, camera_opener=opener)
    bad = e.value.readiness.first_failure
    assert bad.check == "detector" and "micro.onnx" in bad.detail and "yolo export" in bad.fix
    gimbal = next(r for r in e.value.readiness.rows if r.check == "gimbal")
    assert "not contacted" in gimbal.detail
