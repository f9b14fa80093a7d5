"""microinspect on ROS 2 under real rclpy (extra ros2): conversions, the topic frame source, parameters, and the
node against ``microinspect ros2 sim`` (slow).

Discovery stays on this machine: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a test-only ROS_DOMAIN_ID, set
here before any rclpy context exists (the subprocesses inherit them); no traffic leaves loopback.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# test-only, away from the default 0 (MICROINSPECT_TEST_ROS_DOMAIN_ID picks one, e.g. beside another test run)
os.environ["ROS_DOMAIN_ID"] = os.environ.get("MICROINSPECT_TEST_ROS_DOMAIN_ID") or str(150 + os.getpid() % 60)

HAVE_RCLPY = importlib.util.find_spec("rclpy") is not None
needs_rclpy = pytest.mark.skipif(not HAVE_RCLPY, reason="the ROS 2 extra is not installed: pip install "
                                                        "'microinspect[ros2]'")
SRC = Path(__file__).resolve().parents[1] / "src"


def test_without_rclpy_the_commands_name_the_extra(monkeypatch):
    from microinspect.errors import MissingDependencyError
    from microinspect.ros2 import require_rclpy

    monkeypatch.setitem(sys.modules, "rclpy", None)
    with pytest.raises(MissingDependencyError, match=r"microinspect\[ros2\]"):
        require_rclpy()


# --- conversions ------------------------------------------------------------------------------------------------

@needs_rclpy
def test_images_and_camera_info_round_trip():
    from microinspect.geometry.camera import Intrinsics
    from microinspect.ros2 import convert

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    m = convert.image_msg(rgb, "rgb8", 12.345678901, "cam")
    assert (m.width, m.height, m.step, m.header.frame_id) == (64, 48, 192, "cam")
    assert convert.stamp_to_s(m.header.stamp) == pytest.approx(12.345678901, abs=1e-9)
    np.testing.assert_array_equal(convert.image_array(m), rgb)
    bgr = convert.image_msg(np.ascontiguousarray(rgb[..., ::-1]), "bgr8", 0.0, "cam")
    np.testing.assert_array_equal(convert.image_array(bgr), rgb)
    depth = rng.uniform(0.5, 9.0, (48, 64)).astype(np.float32)
    depth[3, 4] = np.nan
    d = convert.image_array(convert.image_msg(depth, "32FC1", 0.0, "cam"))
    np.testing.assert_array_equal(convert.depth_m(d, "32FC1"), depth)
    mm = np.full((48, 64), 1500, np.uint16)
    mm[0, 0] = 0
    dm = convert.depth_m(convert.image_array(convert.image_msg(mm, "16UC1", 0.0, "cam")), "16UC1")
    assert dm[1, 1] == pytest.approx(1.5) and np.isnan(dm[0, 0])
    K = Intrinsics.from_hfov(640, 480, 120.0)
    K2 = convert.intrinsics_of(convert.camera_info_msg(K, 0.0, "cam"))
    assert (K2.width, K2.height) == (640, 480) and K2.fx == pytest.approx(K.fx) and K2.cy == pytest.approx(K.cy)
    m.encoding = "yuv422"
    with pytest.raises(Exception, match="yuv422.*not supported"):
        convert.image_array(m)


@needs_rclpy
def test_frame_source_pairs_by_stamp_keeps_the_newest_and_sees_a_lost_camera():
    from microinspect.geometry.camera import Intrinsics
    from microinspect.ros2 import convert
    from microinspect.ros2.source import RosFrameSource

    K = Intrinsics.from_hfov(64, 48, 120.0)
    now = {"t": 0.0}
    src = RosFrameSource(lambda: now["t"], K, K, stale_after_s=0.5, capture_timeout_s=0.05)
    rgb = np.zeros((48, 64, 3), np.uint8)
    depth = np.ones((48, 64), np.float32)

    def send(t, colour=True, dep=True):
        if colour:
            src.on_rgb(convert.image_msg(rgb + int(t * 10), "rgb8", t, "n"))
        if dep:
            src.on_depth(convert.image_msg(depth * t, "32FC1", t, "n"))

    assert src.next_nav() is None and src.lost_reason is None  # nothing yet is not a lost camera
    send(0.1)
    send(0.2)  # replaces 0.1 before the loop took it: dropped
    f = src.next_nav()
    assert f.stamp_s == pytest.approx(0.2) and f.depth_m[0, 0] == pytest.approx(0.2)
    assert src.stats.dropped == 1 and src.next_nav() is None
    send(0.3, dep=False)
    send(0.4)
    assert src.next_nav().stamp_s == pytest.approx(0.4)
    send(0.15)  # older than what was taken
    assert src.stats.stale == 1 and src.next_nav() is None
    send(0.5)
    assert not src.discard(0.45) and src.discard(0.5) and src.next_nav() is None  # acknowledged idle: never stepped
    now["t"] = 1.2
    assert "no colour/depth pair for 0.7 s" in src.lost_reason
    assert src.capture_inspection() is None and "no frame exposed after t=1.200" in src.last_reason
    src.on_ins(convert.image_msg(rgb, "rgb8", 1.25, "i"))
    assert src.capture_inspection().stamp_s == pytest.approx(1.25)
    import cv2
    from sensor_msgs.msg import CompressedImage

    png = CompressedImage(format="png")
    png.header.stamp = convert.s_to_stamp(1.3)
    png.data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]) + 7)[1].tobytes()
    src.on_ins(png, compressed=True)
    got = src.capture_inspection()
    assert got.stamp_s == pytest.approx(1.3) and got.rgb.shape == (48, 64, 3) and int(got.rgb[0, 0, 0]) == 7
    src.on_nav_info(convert.camera_info_msg(Intrinsics.from_hfov(640, 480, 120.0), 0.0, "n"))
    assert "does not match the calibration" in src.errors[-1]


@needs_rclpy
def test_pairs_from_a_camera_clock_that_started_again_are_said_to_be_so():
    """A simulator restarted (or a bag played again) under a node that stayed up: its frames are stamped before the
    last one taken, all stale. The node waited silently ('running', no lost camera: its clock had gone back too);
    it now says why and what to do, while a late copy a moment old stays an ordinary stale frame."""
    from microinspect.geometry.camera import Intrinsics
    from microinspect.ros2 import convert
    from microinspect.ros2.source import STAMPS_BACK_S, RosFrameSource

    K = Intrinsics.from_hfov(64, 48, 120.0)
    now = {"t": 5.0}
    src = RosFrameSource(lambda: now["t"], K, K, stale_after_s=0.5)
    rgb, depth = np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32)

    def send(t):
        src.on_rgb(convert.image_msg(rgb, "rgb8", t, "n"))
        src.on_depth(convert.image_msg(depth, "32FC1", t, "n"))

    send(5.0)
    assert src.next_nav().stamp_s == pytest.approx(5.0)
    send(5.0 - 0.5 * STAMPS_BACK_S)  # a late copy
    assert src.stats.stale == 1 and src.lost_reason is None
    now["t"] = 0.2  # the restarted simulator's /clock
    send(0.2)
    assert src.stats.stale == 2 and src.next_nav() is None
    reason = src.lost_reason
    assert reason is not None and "stamped 0.200 s, 4.8 s before the last one taken" in reason, reason
    assert "restart the node" in reason
    now["t"] = 5.1
    send(5.1)  # the same clock again (it had only jumped): frames are taken, nothing is lost
    assert src.lost_reason is None and src.next_nav().stamp_s == pytest.approx(5.1)


@needs_rclpy
def test_a_camera_whose_frames_never_make_a_usable_pair_is_lost_with_why(monkeypatch):
    """Images that never pair (one stream only, stamps 30 ms apart), pairs that cannot be used (a depth encoding
    not read) and pairs on another clock (a bag played without --clock) had the node wait 'running' or say 'no
    pair for 86400 s'; each is now a lost camera whose reason says what is wrong and what to do."""
    from microinspect.geometry.camera import Intrinsics
    from microinspect.ros2 import convert
    from microinspect.ros2 import source as S

    wall = {"t": 100.0}
    monkeypatch.setattr(S.time, "monotonic", lambda: wall["t"])
    K = Intrinsics.from_hfov(64, 48, 120.0)
    rgb, depth = np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32)
    colour = lambda t: convert.image_msg(rgb, "rgb8", t, "n")  # noqa: E731
    def dep(t, enc="32FC1"):
        if enc == "32FC1":
            return convert.image_msg(depth, enc, t, "n")
        m = convert.image_msg(depth.astype(np.uint16), "16UC1", t, "n")
        m.encoding = enc  # a driver's encoding the node does not read
        return m

    # Colour only: after NEVER_PAIRED_S of wall time, which stream is missing.
    now = {"t": 1.0}
    src = S.RosFrameSource(lambda: now["t"], K, K)
    src.on_rgb(colour(1.0))
    assert src.lost_reason is None  # a moment: nothing yet is not lost
    wall["t"] += S.NEVER_PAIRED_S + 0.1
    assert src.lost_reason == ("navigation camera: colour images arrive but no depth image (is its topic right, "
                               "is it published?)")
    # Both streams, 30 ms apart (5 ms allowed).
    src = S.RosFrameSource(lambda: now["t"], K, K, max_sync_skew_s=0.005)
    for k in range(3):
        src.on_rgb(colour(1.0 + 0.1 * k))
        src.on_depth(dep(1.03 + 0.1 * k))
    wall["t"] += S.NEVER_PAIRED_S + 0.1
    assert "colour and depth images arrive but none pair (stamps 30.0 ms apart), max_sync_skew_s 5 ms" in \
        src.lost_reason and "raise max_sync_skew_s" in src.lost_reason
    # Pairs that cannot be used: SKIPS_LOST in a row is a lost camera with the last one's reason; a good one ends it.
    skipped = []
    src = S.RosFrameSource(lambda: now["t"], K, K, on_skipped=lambda t, why: skipped.append(why))
    for k in range(S.SKIPS_LOST):
        assert src.lost_reason is None
        src.on_rgb(colour(2.0 + 0.1 * k))
        src.on_depth(dep(2.0 + 0.1 * k, "mono16"))
        assert src.next_nav() is None
    assert len(skipped) == S.SKIPS_LOST and "mono16" in skipped[-1]
    assert src.lost_reason.startswith(f"navigation camera: the last {S.SKIPS_LOST} colour/depth pairs could not be "
                                      "used: ") and "mono16" in src.lost_reason
    src.on_rgb(colour(3.0))
    src.on_depth(dep(3.0))
    assert src.next_nav() is not None and src.lost_reason is None
    # Pairs that keep coming stamped a day behind the node's clock.
    now["t"] = 86400.0 + 3.0
    src.on_rgb(colour(3.1))
    src.on_depth(dep(3.1))
    assert src.next_nav() is not None
    assert "pairs arrive stamped 86399.9 s behind the node's clock: play a bag with --clock" in src.lost_reason
    # ... and ahead of a clock that reads 0: use_sim_time with no /clock.
    now["t"] = 0.0
    src.on_rgb(colour(1.7e9))
    src.on_depth(dep(1.7e9))
    assert src.next_nav() is not None
    assert src.lost_reason is None  # a frame before the first /clock: not yet
    wall["t"] += 0.3
    src.on_rgb(colour(1.7e9 + 0.3))
    src.on_depth(dep(1.7e9 + 0.3))
    assert src.next_nav() is not None and src.lost_reason is None
    wall["t"] += 0.3
    src.on_rgb(colour(1.7e9 + 0.6))
    src.on_depth(dep(1.7e9 + 0.6))
    assert src.next_nav() is not None
    assert src.lost_reason == ("navigation camera: colour/depth pairs arrive stamped 1700000000.6 s ahead of the "
                               "node's clock (0.000 s): use_sim_time without /clock? play the bag with --clock, or "
                               "set use_sim_time false")
    # A camera that stops (its last colour image without its depth): the plain reason, once no image comes.
    now["t"] = 4.0
    src = S.RosFrameSource(lambda: now["t"], K, K, stale_after_s=0.5)
    src.on_rgb(colour(4.0))
    src.on_depth(dep(4.0))
    assert src.next_nav() is not None
    src.on_rgb(colour(4.1))
    now["t"], wall["t"] = 4.7, wall["t"] + 0.7
    assert src.lost_reason == "navigation camera: no colour/depth pair for 0.7 s"
    # ... while depth that stopped alone, colour still coming, is said so.
    src.on_rgb(colour(4.7))
    assert src.lost_reason == ("navigation camera: no colour/depth pair for 0.7 s: colour images arrive but no depth "
                               "image for 0.7 s of wall time (is its topic right, is it published?)")


@needs_rclpy
def test_depth_in_another_frame_than_colour_is_warned_of_once(caplog):
    """A depth image in its own optical frame (a RealSense's depth/image_rect_raw, not aligned to colour) pairs at
    the colour's size and was taken silently; the node now says, once, what it assumes and what to subscribe to."""
    from microinspect.geometry.camera import Intrinsics
    from microinspect.ros2 import convert
    from microinspect.ros2.source import RosFrameSource

    K = Intrinsics.from_hfov(64, 48, 120.0)
    src = RosFrameSource(lambda: 1.0, K, K)
    rgb, depth = np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32)
    with caplog.at_level("WARNING", logger="microinspect.ros2.source"):
        for t in (1.0, 1.1):
            src.on_rgb(convert.image_msg(rgb, "rgb8", t, "camera_color_optical_frame"))
            src.on_depth(convert.image_msg(depth, "32FC1", t, "camera_depth_optical_frame"))
            assert src.next_nav() is not None
    said = [r.getMessage() for r in caplog.records if "aligned_depth_to_color" in r.getMessage()]
    assert len(said) == 1 and "depth in frame 'camera_depth_optical_frame', colour in 'camera_color_optical_frame'" \
        in said[0]


@needs_rclpy
def test_under_sim_time_a_clock_that_stands_still_while_the_loop_waits_is_a_lost_camera(monkeypatch):
    """Under use_sim_time a simulator (or bag player) that stops stops node time too: no gap in it could show the
    lost camera, and the node waited silently. The loop waiting clock_stall_s wall seconds with /clock standing
    still is a lost camera; the clock moving again, or a pair, ends it; with the wall clock (None) it is not
    checked."""
    from microinspect.geometry.camera import Intrinsics
    from microinspect.ros2 import convert
    from microinspect.ros2 import source as S

    wall = {"t": 100.0}
    monkeypatch.setattr(S.time, "monotonic", lambda: wall["t"])
    K = Intrinsics.from_hfov(64, 48, 120.0)
    now = {"t": 1.0}
    rgb = np.zeros((48, 64, 3), np.uint8)
    depth = np.ones((48, 64), np.float32)

    def send(src, t):
        src.on_rgb(convert.image_msg(rgb, "rgb8", t, "n"))
        src.on_depth(convert.image_msg(depth, "32FC1", t, "n"))

    src = S.RosFrameSource(lambda: now["t"], K, K, stale_after_s=0.5, clock_stall_s=10.0)
    send(src, 1.0)
    assert src.next_nav() is not None and src.next_nav() is None  # the loop waits from wall 100 s
    wall["t"] = 109.0
    assert src.lost_reason is None
    wall["t"] = 111.0
    assert "/clock standing at 1.000 s for 11 s of wall time" in src.lost_reason
    now["t"] = 1.05  # the simulator runs again (its frame still on its way)
    assert src.lost_reason is None
    wall["t"] = 125.0  # ... and stops again: the stall counts from when the clock last moved
    assert "/clock standing at 1.050 s for 14 s of wall time" in src.lost_reason
    send(src, 1.1)
    assert src.next_nav() is not None and src.lost_reason is None
    wall_clock = S.RosFrameSource(lambda: now["t"], K, K, stale_after_s=0.5)
    send(wall_clock, 1.1)
    assert wall_clock.next_nav() is not None and wall_clock.next_nav() is None
    wall["t"] = 500.0
    assert wall_clock.lost_reason is None


@needs_rclpy
def test_a_copy_of_a_frame_dropped_while_idle_is_stale_and_acknowledged_once():
    """A lockstep simulator sends a frame again when no record came: a copy of one the idle node dropped (and
    acknowledged) is stale like a copy of a taken one, not a new frame to acknowledge or, after a start, to step."""
    from microinspect.geometry.camera import Intrinsics
    from microinspect.ros2 import convert
    from microinspect.ros2.source import RosFrameSource

    K = Intrinsics(200.0, 200.0, 159.5, 119.5, 320, 240)
    acked = []
    src = RosFrameSource(lambda: 0.0, K, K, on_pair=lambda t: src.discard(t) and acked.append(t))
    rgb, depth = np.zeros((240, 320, 3), np.uint8), np.ones((240, 320), np.float32)
    for _ in range(2):
        src.on_rgb(convert.image_msg(rgb, "rgb8", 1.0, "n"))
        src.on_depth(convert.image_msg(depth, "32FC1", 1.0, "n"))
    assert acked == [1.0] and src.stats.stale == 1 and src.next_nav() is None
    src.on_pair = None  # a sweep runs now: the next frame is taken
    src.on_rgb(convert.image_msg(rgb, "rgb8", 1.1, "n"))
    src.on_depth(convert.image_msg(depth, "32FC1", 1.1, "n"))
    assert src.next_nav().stamp_s == pytest.approx(1.1)


def test_the_lockstep_simulator_sends_a_frame_again_that_no_step_record_answers(monkeypatch):
    """The camera topics are best effort: a frame the node never got is published again after RESEND_S (not
    while the node writes its folder), and the wait ends with the record the copy brought."""
    from types import SimpleNamespace

    from microinspect.ros2 import sim

    monkeypatch.setattr(sim, "RESEND_S", 0.05)
    sent = []
    ros = SimpleNamespace(node_state="running", capture_requested=False, steps={}, resent=0,
                          pub_nav=SimpleNamespace(get_subscription_count=lambda: 1), spin=lambda s: time.sleep(s))

    def resend():
        sent.append(time.monotonic())
        if len(sent) == 2:  # the second copy gets through
            ros.steps[1.25] = {"stamp_s": 1.25, "state": "stepped"}

    t0 = time.monotonic()
    rec = sim.SimRos.wait_step(ros, 1.25, 5.0, resend=resend)
    assert rec == {"stamp_s": 1.25, "state": "stepped"} and ros.resent == 2 and len(sent) == 2
    assert sent[0] - t0 >= 0.05 and sent[1] - sent[0] >= 0.05
    # While the node writes an inspection's folder it steps nothing: no copies, and the timeout waits too.
    ros.node_state, sent[:] = "writing", []
    threading.Timer(0.3, lambda: ros.steps.__setitem__(2.5, {"stamp_s": 2.5, "state": "idle"})).start()
    assert sim.SimRos.wait_step(ros, 2.5, 0.2, resend=resend)["state"] == "idle" and sent == []
    # No record at all: None after the timeout, the frame sent every RESEND_S meanwhile.
    ros.node_state = "running"
    assert sim.SimRos.wait_step(ros, 3.75, 0.5, resend=lambda: sent.append(0)) is None and 2 <= len(sent) <= 10


@needs_rclpy
def test_frame_source_on_a_rectified_stereo_pair_computes_the_depth_and_refuses_bad_camera_infos():
    import cv2

    from microinspect.geometry.camera import Intrinsics
    from microinspect.ros2 import convert
    from microinspect.ros2.source import RosFrameSource

    K = Intrinsics(200.0, 200.0, 159.5, 119.5, 320, 240)
    B, Z = 0.12, 2.0
    d_px = round(K.fx * B / Z)  # 12 px: a fronto-parallel plane 2 m ahead
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320 + d_px)).astype(np.float32), (0, 0), 1.2)
    tex = np.clip((tex - tex.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    left = np.repeat(tex[:, :320, None], 3, axis=2)   # x_right = x_left - d: the right eye sees it shifted left
    right = np.repeat(tex[:, d_px:, None], 3, axis=2)
    skipped = []  # every pair taken but not used is handed back with its reason (the node acknowledges it)
    src = RosFrameSource(lambda: 0.0, K, K, nav_input="stereo", depth_range_m=(1.0, 19.0),
                         on_skipped=lambda t, why: skipped.append((round(t, 6), why)))

    def send(t, left_info, right_info):
        src.on_left_info(left_info)
        src.on_right_info(right_info)
        src.on_right(convert.image_msg(right, "rgb8", t, "r"))
        src.on_left(convert.image_msg(left, "rgb8", t, "l"))

    src.on_left(convert.image_msg(left, "rgb8", 0.1, "l"))
    src.on_right(convert.image_msg(right, "rgb8", 0.1, "r"))
    assert src.next_nav() is None and "waiting for the camera_info of both eyes" in src.last_reason
    assert skipped == [(0.1, src.last_reason)]
    # Swapped topics: the 'left' info carries the baseline.
    send(0.2, convert.camera_info_msg(K, 0.2, "r", baseline_m=B), convert.camera_info_msg(K, 0.2, "l"))
    assert src.next_nav() is None and "swapped" in src.last_reason
    # A monocular right camera_info: no baseline.
    send(0.3, convert.camera_info_msg(K, 0.3, "l"), convert.camera_info_msg(K, 0.3, "r"))
    assert src.next_nav() is None and "baseline" in src.last_reason
    send(0.4, convert.camera_info_msg(K, 0.4, "l"), convert.camera_info_msg(K, 0.4, "r", baseline_m=B))
    f = src.next_nav()
    assert f is not None and f.stamp_s == pytest.approx(0.4)
    np.testing.assert_array_equal(f.rgb, left)  # the navigation view is the left image, as it came
    assert src.stereo.calib.baseline_m == pytest.approx(B) and src.stereo.rectified_intrinsics == K
    inner = f.depth_m[20:-20, 60:-20]  # away from the borders SGBM cannot match
    assert np.isfinite(inner).mean() > 0.9
    assert np.nanmedian(inner) == pytest.approx(Z, rel=0.01)
    # Only the surface box is matched once the runner asks for one.
    src.roi_holder["fn"] = lambda: (100, 80, 200, 160)
    send(0.5, convert.camera_info_msg(K, 0.5, "l"), convert.camera_info_msg(K, 0.5, "r", baseline_m=B))
    f = src.next_nav()
    assert np.isfinite(f.depth_m[80:160, 100:200]).mean() > 0.9 and not np.isfinite(f.depth_m[:60]).any()
    assert (src.stats.nav_pairs, src.stats.taken, src.stats.bad_messages) == (5, 2, 2)
    assert [t for t, _ in skipped] == [0.1, 0.2, 0.3] and "baseline" in skipped[2][1]
    assert src.next_nav() is None and len(skipped) == 3  # no pair waiting is not a skipped one


def test_the_example_node_configurations_validate():
    from microinspect.ros2.config import load_node_config

    examples = Path(__file__).resolve().parents[1] / "examples"
    assert load_node_config(examples / "ros2_node.yaml").nav_input == "rgbd"
    stereo = load_node_config(examples / "ros2_node_stereo.yaml")
    assert stereo.nav_input == "stereo" and stereo.topics.nav_right_info == "/zed/zed_node/right/camera_info"


# --- parameters -------------------------------------------------------------------------------------------------

@needs_rclpy
def test_parameters_map_onto_the_config_and_bad_values_are_refused_with_the_field():
    import rclpy
    from rclpy.parameter import Parameter

    from microinspect.errors import ConfigError
    from microinspect.ros2.node import MicroinspectNode

    ctx = rclpy.Context()
    rclpy.init(args=["t", "--ros-args", "-p", "pipeline.dwell_s:=1.5", "-p", "topics.nav_rgb:=/cam/rgb"],
               context=ctx)
    try:
        node = MicroinspectNode(context=ctx)
        assert node.cfg.pipeline.dwell_s == 1.5 and node.cfg.topics.nav_rgb == "/cam/rgb"
        res = node.set_parameters([Parameter("pipeline.max_attempts", value=0)])[0]
        assert not res.successful and "pipeline.max_attempts" in res.reason and "greater than or equal to 1" \
            in res.reason
        res = node.set_parameters([Parameter("qos", value="fast")])[0]
        assert not res.successful and res.reason.startswith("qos:")
        res = node.set_parameters([Parameter("nav_input", value="mono")])[0]
        assert not res.successful and res.reason == "nav_input: Input should be 'rgbd' or 'stereo'"
        assert node.set_parameters([Parameter("nav_input", value="stereo")])[0].successful
        assert node.cfg.pipeline.max_attempts == 2  # unchanged
        assert node.set_parameters([Parameter("pipeline.max_attempts", value=3)])[0].successful
        assert node.cfg.pipeline.max_attempts == 3
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    ctx = rclpy.Context()
    rclpy.init(args=["t", "--ros-args", "-p", "pipeline.dwell_s:=-1.0"], context=ctx)
    try:
        with pytest.raises(ConfigError, match=r"pipeline\.dwell_s: Input should be greater than 0"):
            MicroinspectNode(context=ctx)
    finally:
        rclpy.shutdown(context=ctx)


@needs_rclpy
@pytest.mark.parametrize("arg, said", [
    ("pipeline.dwel_s:=1.5", "parameter pipeline.dwel_s: unknown (did you mean 'pipeline.dwell_s'?)"),
    ("microinspect:nosuch:=1", "parameter nosuch: unknown (the parameters are the configuration's scalar fields"),
    ("pipeline.partition:=3", "parameter pipeline.partition: a section, not a parameter; set its fields "
                              "(pipeline.partition.overlap"),
])
def test_a_parameter_the_node_does_not_have_is_refused(arg, said):
    """A -p NAME:=VALUE naming no parameter was kept undeclared by ROS and the node ran without it."""
    import rclpy

    from microinspect.errors import ConfigError
    from microinspect.ros2.node import MicroinspectNode

    ctx = rclpy.Context()
    rclpy.init(args=["t", "--ros-args", "-p", "use_sim_time:=true", "-p", "other_node:foo:=1", "-p", arg],
               context=ctx)
    try:
        with pytest.raises(ConfigError) as e:
            MicroinspectNode(context=ctx)
        assert str(e.value).startswith(said), str(e.value)
    finally:
        rclpy.shutdown(context=ctx)


@needs_rclpy
def test_ros2_param_set_of_a_name_the_node_does_not_have_says_which_was_meant():
    """'ros2 param set /microinspect pipeline.dwel_s 1.5' was answered 'Invalid access to undeclared
    parameter(s): []'."""
    import rclpy
    from rcl_interfaces.srv import SetParameters
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from microinspect.ros2.node import MicroinspectNode

    ctx = rclpy.Context()
    rclpy.init(args=["t"], context=ctx)
    try:
        node = MicroinspectNode(context=ctx)
        client_node = rclpy.create_node("qa_param_client", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.add_node(client_node)
        cli = client_node.create_client(SetParameters, "/microinspect/set_parameters")
        reasons = []
        for name, value in (("pipeline.dwel_s", 1.5), ("pipeline.dwell_s", 1.5)):
            req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
            fut = cli.call_async(req)
            ex.spin_until_future_complete(fut, timeout_sec=10)
            res = fut.result().results[0]
            reasons.append((res.successful, res.reason))
        assert reasons[0] == (False, "pipeline.dwel_s: unknown (did you mean 'pipeline.dwell_s'?); correct its name "
                                     "or remove it")
        assert reasons[1][0] and node.cfg.pipeline.dwell_s == 1.5
        ex.shutdown()
        node.destroy_node()
        client_node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


@needs_rclpy
def test_a_running_node_refuses_what_it_read_at_start_up_and_keeps_the_scenes_tuning():
    """Once the rig is prepared, a parameter read only at start-up is refused (it was accepted and never applied),
    and an accepted change keeps the scene's tuning of the components (it rebuilt the pipeline from the YAML)."""
    import rclpy
    from rclpy.parameter import Parameter

    from microinspect.ros2.node import MicroinspectNode, with_scene_tuning

    ctx = rclpy.Context()
    rclpy.init(args=["t", "--ros-args", "-p", "scene:=car"], context=ctx)
    try:
        node = MicroinspectNode(context=ctx)
        node.cfg, node._scene_tuned = with_scene_tuning(node.cfg), True  # what prepare() does with a scene
        tuned = node.cfg.pipeline.segmentor.params
        assert tuned and tuned != MicroinspectNode(context=ctx).cfg.pipeline.segmentor.params
        node.runner = SimpleNamespace(cfg=node.cfg)  # prepared: the source, the runner and the components are built
        for name, value in (("auto_start", True), ("max_inspections", 2), ("stale_after_s", 2.0),
                            ("scene", "tree"), ("pipeline.tracker.name", "kcf")):
            res = node.set_parameters([Parameter(name, value=value)])[0]
            assert not res.successful and res.reason == f"{name}: read at start-up only; restart the node to change it"
        assert node.set_parameters([Parameter("pipeline.max_attempts", value=3)])[0].successful
        assert node.cfg.pipeline.max_attempts == 3 and node.cfg.pipeline.segmentor.params == tuned
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


@needs_rclpy
def test_node_command_refuses_a_bad_parameter_in_one_line():
    p = subprocess.run([sys.executable, "-m", "microinspect.cli.main", "ros2", "node", "--ros-args", "-p",
                        "pipeline.partition.overlap:=1.5"], capture_output=True, text=True, timeout=60, check=False,
                       env=_env())
    assert p.returncode == 1
    assert p.stderr.strip().splitlines()[-1] == ("error: parameter: pipeline.partition.overlap: Input should be "
                                                "less than 1")


@needs_rclpy
@pytest.mark.parametrize("params, said", [
    (["out_dir:=FILE"], "error: out_dir FILE is a file, not a folder; give a folder path"),
    (["record:=true"], "error: record: true needs out_dir (the bag goes to OUT/flight.mcap)"),
])
def test_node_refuses_an_out_dir_it_cannot_use_before_the_gimbal(tmp_path, params, said):
    """Both were refused after the readiness had taken the gimbal's control (and left it taken): out_dir a file
    said 'File exists; check the path and its permissions'."""
    from microinspect.geometry import I_R_C, Intrinsics, KinematicModel, RigidTransform
    from microinspect.io.calibration_file import file_from_model, save_calibration

    model = KinematicModel(Intrinsics.from_hfov(640, 480, 120.0), Intrinsics.from_hfov(1280, 720, 12.0),
                           RigidTransform(I_R_C.T, [0.10, 0.0, -0.25]))
    cal = save_calibration(file_from_model(model, method="test"), tmp_path / "cal.yaml")
    (tmp_path / "afile").write_text("x")
    ros = [a for p in params for a in ("-p", p.replace("FILE", str(tmp_path / "afile")))]
    p = subprocess.run([sys.executable, "-m", "microinspect.cli.main", "ros2", "node", "--ros-args", "-p",
                        f"calibration:={cal}", "-p", f"mavlink.url:=udpin:127.0.0.1:{_free_port()}", *ros],
                       capture_output=True, text=True, timeout=60, check=False, env=_env())
    assert p.returncode == 1, p.stdout + p.stderr
    assert p.stderr.strip().splitlines()[-1] == said.replace("FILE", str(tmp_path / "afile"))
    assert "gimbal" not in p.stdout  # refused before the readiness table


@needs_rclpy
def test_the_readiness_table_says_when_no_one_publishes_the_camera_topics(tmp_path):
    """The camera topics' row said ok with the topics' names only, whether or not a camera published them."""
    from microinspect.geometry import I_R_C, Intrinsics, KinematicModel, RigidTransform
    from microinspect.io.calibration_file import file_from_model, save_calibration

    model = KinematicModel(Intrinsics.from_hfov(640, 480, 120.0), Intrinsics.from_hfov(1280, 720, 12.0),
                           RigidTransform(I_R_C.T, [0.10, 0.0, -0.25]))
    cal = save_calibration(file_from_model(model, method="test"), tmp_path / "cal.yaml")
    p = subprocess.run([sys.executable, "-m", "microinspect.cli.main", "ros2", "node", "--ros-args", "-p",
                        f"calibration:={cal}", "-p", f"mavlink.url:=udpin:127.0.0.1:{_free_port()}", "-p",
                        "mavlink.connect_timeout_s:=1.0", "-p", "topics.nav_rgb:=/qa/nobody/rgb"],
                       capture_output=True, text=True, timeout=60, check=False, env=_env())
    assert p.returncode == 2, p.stdout + p.stderr  # the gimbal did not answer
    row = next(line for line in p.stdout.splitlines() if line.startswith("camera topics"))
    assert "ok" in row and row.endswith("; no publisher yet on any of them (the sweep waits for their frames)"), row


@needs_rclpy
def test_gimbal_joint_is_published_per_frame_as_a_transform_of_the_attitude():
    """/microinspect/gimbal: gimbal_base -> inspection_optical_frame at the given attitude, with the frame's stamp;
    the optical axis is the gimbal's forward axis and the origin the calibration's induced translation."""
    import rclpy
    from geometry_msgs.msg import TransformStamped
    from rclpy.executors import SingleThreadedExecutor
    from scipy.spatial.transform import Rotation

    from microinspect.geometry.camera import Intrinsics
    from microinspect.geometry.kinematics import KinematicModel
    from microinspect.geometry.transforms import RigidTransform, gimbal_rotation
    from microinspect.ros2 import convert
    from microinspect.ros2 import topics as T
    from microinspect.ros2.node import MicroinspectNode

    K = Intrinsics.from_hfov(64, 48, 90.0)
    Gt_t_G = np.array([0.01, -0.005, 0.02])
    model = KinematicModel(K, K, RigidTransform(gimbal_rotation(0.1, -0.2), [0.05, 0.0, -0.03]), Gt_t_G)
    ctx = rclpy.Context()
    rclpy.init(args=["t"], context=ctx)
    got: list = []
    try:
        node = MicroinspectNode(context=ctx)
        node.model = model
        sub = rclpy.create_node("gimbal_listener", context=ctx)
        sub.create_subscription(TransformStamped, T.GIMBAL, got.append, T.reliable_qos(10))
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.add_node(sub)
        cases = [(12.25, gimbal_rotation(0.3, -0.5)), (12.3125, gimbal_rotation(-1.1, 0.4, 0.05))]
        deadline = time.monotonic() + 10
        while sub.count_publishers(T.GIMBAL) == 0 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        for stamp, R in cases:
            node.publish_gimbal(stamp, R)
        while len(got) < len(cases) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        ex.shutdown(timeout_sec=1)
        sub.destroy_node()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    assert len(got) == len(cases)
    for m, (stamp, R) in zip(got, cases):
        assert (m.header.frame_id, m.child_frame_id) == (T.GIMBAL_BASE_FRAME, T.INS_FRAME)
        assert convert.stamp_to_s(m.header.stamp) == pytest.approx(stamp, abs=1e-9)
        r = m.transform.rotation
        q = np.array([r.x, r.y, r.z, r.w])
        assert abs(np.linalg.norm(q) - 1.0) < 1e-9
        G_R_I = Rotation.from_quat(q).as_matrix()
        np.testing.assert_allclose(G_R_I[:, 2], R[:, 0], atol=1e-6)  # looks along the gimbal's forward axis
        np.testing.assert_allclose(G_R_I[:, 0], R[:, 1], atol=1e-6)  # image right = the gimbal's right
        tr = m.transform.translation
        np.testing.assert_allclose([tr.x, tr.y, tr.z], -R @ Gt_t_G, atol=1e-9)


# --- the node against the simulator (slow) ----------------------------------------------------------------------

def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(SRC), env.get("PYTHONPATH", "")])
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _free_port() -> int:
    """A free UDP port for MAVLink, outside the block DDS takes for this domain's participants (7400 + 250 x
    domain, 250 ports: RTPS's well-known ports). With the test's domains (150-209) that block lies in the
    ephemeral range, and a participant of the sim, the node or the listener could bind the port picked before
    the node's MAVLink did ("Address already in use")."""
    base = 7400 + 250 * int(os.environ["ROS_DOMAIN_ID"])
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if not base <= port < base + 250:
            return port


class _Pair:
    """``microinspect ros2 sim`` and ``microinspect ros2 node`` as subprocesses, always ended."""

    def __init__(self, tmp: Path, sim_args: list[str], node_params: dict):
        self.tmp = tmp
        port = _free_port()
        cal = tmp / "cal.yaml"
        self.summary = tmp / "sim.json"
        cmd = [sys.executable, "-m", "microinspect.cli.main", "ros2"]
        self._logs = [open(tmp / "sim.log", "w"), open(tmp / "node.log", "w")]  # noqa: SIM115 - closed in close()
        self.sim = subprocess.Popen(cmd + ["sim", "--mavlink-port", str(port), "--calibration-out", str(cal),
                                           "--summary-out", str(self.summary), "--wait", "60", *sim_args],
                                    stdout=self._logs[0], stderr=subprocess.STDOUT, env=_env())
        deadline = time.monotonic() + 60
        while not cal.exists() and time.monotonic() < deadline and self.sim.poll() is None:
            time.sleep(0.2)
        assert cal.exists(), (tmp / "sim.log").read_text()
        params = {"use_sim_time": "true", "calibration": str(cal), "mavlink.url": f"udpin:127.0.0.1:{port}",
                  "capture_timeout_s": "20.0", **node_params}
        ros = [a for k, v in params.items() for a in ("-p", f"{k}:={v}")]
        self.node = subprocess.Popen(cmd + ["node", "--ros-args", *ros], stdout=self._logs[1],
                                     stderr=subprocess.STDOUT, env=_env())

    def logs(self) -> str:
        return (self.tmp / "node.log").read_text() + "\n--- sim ---\n" + (self.tmp / "sim.log").read_text()

    def close(self) -> None:
        for p in (self.node, self.sim):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in (self.node, self.sim):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in self._logs:
            f.close()


class _Listener:
    """A subscriber to everything the node publishes, spinning in a thread of the test process."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import Image
        from std_msgs.msg import String
        from visualization_msgs.msg import MarkerArray

        from microinspect.ros2 import topics as T

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("microinspect_test_listener", context=self.ctx)
        self.got: dict[str, list] = {k: [] for k in ("status", "overlay", "capture", "capture_info", "detections",
                                                     "transforms", "step", "gimbal")}
        subs = [("status", DiagnosticArray, T.STATUS, T.reliable_qos(50)),
                ("overlay", Image, T.OVERLAY, T.reliable_qos(2)),
                ("capture", Image, T.CAPTURE, T.reliable_qos(50)),
                ("capture_info", String, T.CAPTURE_INFO, T.reliable_qos(50)),
                ("detections", MarkerArray, T.DETECTIONS, T.reliable_qos(50)),
                ("transforms", TransformStamped, T.TRANSFORMS, T.latched_qos(10)),
                ("step", String, T.STEP, T.reliable_qos(T.STEP_HISTORY)),
                ("gimbal", TransformStamped, T.GIMBAL, T.reliable_qos(50))]
        for key, typ, topic, qos in subs:
            self.node.create_subscription(typ, topic, lambda m, k=key: self.got[k].append(m), qos)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while not self._stop.is_set() and self.ctx.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def states(self) -> list[tuple[str, str]]:
        out = []
        for m in list(self.got["status"]):
            v = {kv.key: kv.value for kv in m.status[0].values}
            out.append((v["state"], m.status[0].message))
        return out

    def wait_for(self, pred, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred():
                return
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}; states seen: {self.states()[-8:]}")

    def settle(self, quiet_s: float = 1.0, timeout_s: float = 20.0) -> None:
        """Return once nothing new has come for ``quiet_s`` (at most ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        last, since = -1, time.monotonic()
        while time.monotonic() < deadline:
            n = sum(len(v) for v in self.got.values())
            if n != last:
                last, since = n, time.monotonic()
            elif time.monotonic() - since >= quiet_s:
                return
            time.sleep(0.05)

    def call(self, srv_name: str, timeout_s: float = 20.0):
        from std_srvs.srv import Trigger

        cli = self.node.create_client(Trigger, srv_name)
        assert cli.wait_for_service(timeout_sec=timeout_s), f"{srv_name} not offered"
        fut = cli.call_async(Trigger.Request())
        deadline = time.monotonic() + timeout_s
        while not fut.done() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert fut.done(), f"{srv_name}: no answer"
        self.node.destroy_client(cli)
        return fut.result()

    def close(self):
        import rclpy

        self._stop.set()
        self.thread.join(timeout=2)
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


#: Captures a listener may miss at the start of a topic (discovery matched it after the node's first captures).
CAPTURES_MISSED_MAX = 8


@needs_rclpy
@pytest.mark.slow
def test_node_against_ros2_sim_matches_run_and_publishes_every_topic(tmp_path):
    """The car at GPS sigma 1.0 m: the sweep finishes with captured coverage within 1 point of ``run``."""
    from microinspect.ros2 import convert
    from microinspect.ros2 import topics as T
    from microinspect.sim.session import RunSpec, run_inspection

    listener = _Listener()
    pair = _Pair(tmp_path, ["--scene", "car", "--gps-noise", "1.0", "--seed", "0"],
                 {"scene": "car", "auto_start": "true", "max_inspections": "1", "out_dir": str(tmp_path / "out")})
    try:
        assert pair.node.wait(timeout=400) == 0, pair.logs()
        assert pair.sim.wait(timeout=60) == 0, pair.logs()
        listener.settle()  # a busy listener may still be taking what the node sent before it went
    finally:
        pair.close()
        listener.close()
    ros = json.loads(pair.summary.read_text())
    ref = run_inspection(RunSpec(scene="car", gps_noise_m=1.0, seed=0)).summary
    print("ros2 captured coverage", ros["captured_coverage"], "run", ref["captured_coverage"])
    assert ros["finished"] and ref["finished"] and ros["unacknowledged_frames"] == 0
    assert abs(ros["captured_coverage"] - ref["captured_coverage"]) <= 0.01
    assert (tmp_path / "out" / "inspection_000" / "summary.json").is_file()  # the same run folder as fly

    got = listener.got
    n = ros["captures"]
    # Every capture is published on the three topics; the listener can miss the first few of a topic whose
    # endpoints discovery matched after the node's first captures (volatile QoS does not replay them: a fresh
    # clone's CI run took 22 of 27 on each), never one after it has taken one.
    assert n > 10 and all(n - CAPTURES_MISSED_MAX <= len(got[k]) <= n for k in ("capture", "capture_info",
                                                                              "detections")), \
        (n, {k: len(got[k]) for k in ("capture", "capture_info", "detections")})
    for img in got["capture"]:
        assert (img.width, img.height, img.encoding, img.header.frame_id) == (1280, 720, "rgb8", T.INS_FRAME)
        assert len(img.data) == img.step * img.height
    info = [json.loads(m.data) for m in got["capture_info"]]
    assert {"window", "setpoint_deg", "reported_G_R_Gt", "vehicle_attitude_rad", "est_error_deg",
            "measured_error_deg", "detections", "exposure_stamp_s"} <= set(info[0])
    # The records taken are the last ones, none missing among them; each capture's markers (stamped with the
    # capture's stamp) are its detections that have a position.
    assert [i["capture"] for i in info] == list(range(n - len(info), n))
    by_stamp = {round(i["stamp_s"], 6): i for i in info}
    exposures = {round(i["exposure_stamp_s"], 6) for i in info}
    assert sum(round(convert.stamp_to_s(img.header.stamp), 6) in exposures for img in got["capture"]) \
        >= min(len(info), len(got["capture"])) - CAPTURES_MISSED_MAX
    checked = 0
    for arr in got["detections"]:
        if not arr.markers:
            continue
        i = by_stamp.get(round(convert.stamp_to_s(arr.markers[0].header.stamp), 6))
        if i is not None:
            located = [d for d in i["detections"] if d["p_N"] is not None and all(map(math.isfinite, d["p_N"]))]
            assert len(arr.markers) == len(located)
            checked += 1
    assert checked > 0
    assert all(mk.header.frame_id == T.NAV_FRAME for m in got["detections"] for mk in m.markers)
    ov = got["overlay"][-1]
    assert (ov.width, ov.height, ov.encoding) == (640, 480, "rgb8") and len(got["overlay"]) > 10
    assert {t.child_frame_id for t in got["transforms"]} == {T.NAV_FRAME, T.INS_FRAME}
    assert all(abs(t.transform.rotation.w ** 2 + t.transform.rotation.x ** 2 + t.transform.rotation.y ** 2
                   + t.transform.rotation.z ** 2 - 1) < 1e-6 for t in got["transforms"])
    steps = [json.loads(m.data) for m in got["step"]]
    assert steps[-1]["done"] and _stepped_tail(steps, ros["frames_stepped"]) >= ros["frames_stepped"] - 15
    last = {kv.key: kv.value for kv in got["status"][-1].status[0].values}
    running = [{kv.key: kv.value for kv in m.status[0].values} for m in got["status"]
               if m.status[0].values[0].value == "running"]
    assert {"window", "captured", "est_error_mean_deg", "measured_error_mean_deg", "zero_offset_deg",
            "link"} <= set(running[-1])
    assert running[-1]["link"] == "ok" and last["state"] == "done"
    assert _check_gimbal_transforms(listener, tmp_path / "cal.yaml") > 100


def _stepped_tail(steps: list[dict], frames_stepped: int) -> int:
    """How many of the node's step records the listener took, checking that they are every record from its first
    on: one per navigation frame, none missing between. A listener started before the node can still miss the
    first few: with ``auto_start`` the node steps its first frames while discovery may still be matching the
    listener's subscription (a fresh clone on a loaded machine took 213 of 221), which volatile QoS does not
    replay. Those can only be the first, since the last taken is the sweep's last (``done``). A frame the node
    took but could not use has its ``skipped`` record in the row (the simulator does not count it stepped)."""
    answered = [s for s in steps if s["state"] != "idle"]
    stamps = np.array([s["stamp_s"] for s in answered])
    gaps = np.diff(stamps)
    assert np.all(gaps > 0) and np.allclose(gaps, gaps.min(), atol=1e-6), "a step record lost mid-sweep"
    n = sum(s["state"] in ("stepped", "paused") for s in answered)
    assert 0 < n <= frames_stepped
    return n


def _check_gimbal_transforms(listener, calibration) -> int:
    """Every /microinspect/gimbal message: a unit quaternion, gimbal_base -> inspection_optical_frame, stamped with
    a stepped frame's stamp, and within 1e-6 of the calibration's chain at the G_R_Gt that frame's step record says
    the sweep used. Returns how many were checked."""
    from scipy.spatial.transform import Rotation

    from microinspect.io.calibration_file import load_calibration
    from microinspect.ros2 import convert
    from microinspect.ros2 import topics as T

    model = load_calibration(calibration)[0]
    steps = {round(s["stamp_s"], 6): s for s in (json.loads(m.data) for m in listener.got["step"])
             if s["state"] in ("stepped", "paused")}
    assert steps and listener.got["gimbal"], "no step record or no gimbal transform"
    # The first few of either topic can be lost to discovery (see _stepped_tail): from where both were taken on,
    # every step record with a gimbal attitude has its transform and no transform is without its record.
    first = max(min(steps), min(convert.stamp_to_s(m.header.stamp) for m in listener.got["gimbal"])) - 1e-6
    got = [m for m in listener.got["gimbal"] if convert.stamp_to_s(m.header.stamp) >= first]
    after = [s for s in steps.values() if s["stamp_s"] >= first]
    assert len(got) == sum("gimbal_G_R_Gt" in s for s in after) > 0.9 * len(after)
    for m in got:
        assert (m.header.frame_id, m.child_frame_id) == (T.GIMBAL_BASE_FRAME, T.INS_FRAME)
        step = steps[round(convert.stamp_to_s(m.header.stamp), 6)]
        r, tr = m.transform.rotation, m.transform.translation
        q = np.array([r.x, r.y, r.z, r.w])
        assert abs(np.linalg.norm(q) - 1.0) < 1e-6
        G_T_I = model.I_T_G(np.array(step["gimbal_G_R_Gt"])).inverse()
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), G_T_I.R, atol=1e-6)
        np.testing.assert_allclose([tr.x, tr.y, tr.z], G_T_I.t, atol=1e-6)
    return len(got)


@needs_rclpy
@pytest.mark.slow
def test_node_on_a_stereo_pair_aims_with_depth_close_to_the_rgbd_path(tmp_path):
    """``ros2 sim --nav-input stereo`` (the car, GPS sigma 0.5 m, a ZED 2 at VGA, 0.12 m baseline) and the node
    with ``nav_input:=stereo``, for the first 3 simulated seconds of the sweep (bounded; the whole sweep takes
    minutes on a 2-core machine): the node's depth at the window it aims at is its own stereo's and lies within
    3 % (median) of the RGB-D path's at the same box; windows are captured; a gimbal transform per frame."""
    listener = _Listener()
    # GPS 0.5 m: at 1.0 m a capture waits for a slow line of sight (settled relative to it), and the first one
    # comes after the 3 s this test can afford.
    pair = _Pair(tmp_path, ["--scene", "car", "--gps-noise", "0.5", "--seed", "0", "--nav-input", "stereo",
                            "--max-time", "3"],
                 {"scene": "car", "nav_input": "stereo", "auto_start": "true", "max_inspections": "1"})
    try:
        def late_enough():
            return any(json.loads(m.data)["stamp_s"] >= 2.6 for m in list(listener.got["step"])) \
                or pair.sim.poll() is not None
        listener.wait_for(late_enough, 150, "the sweep to reach t = 2.6 s")
        r = listener.call("/microinspect/stop")  # the inspection ends, its folder is written, the node exits
        assert r.success, r.message
        assert pair.node.wait(timeout=60) == 0, pair.logs()
        assert pair.sim.wait(timeout=60) == 0, pair.logs()
    finally:
        pair.close()
        listener.close()
    sim = json.loads(pair.summary.read_text())
    check = sim["stereo_depth_check"]
    print("stereo depth check", check, "captures", sim["captures"])
    # Every frame is answered (a pair the node takes but cannot use, as one before both camera_infos came, is
    # acknowledged as skipped: it had been left unanswered, and the simulator waited 30 s for it), and the gimbal's
    # release at the node's shutdown is acknowledged.
    assert sim["nav_input"] == "stereo" and sim["unacknowledged_frames"] == 0, pair.logs()
    assert sim["skipped_frames"] <= 1, pair.logs()
    assert "release not acknowledged" not in pair.logs(), pair.logs()
    assert check["frames"] >= 25 and check["median_rel"] <= 0.03 and check["median_abs_m"] <= 0.1
    assert sim["captures"] >= 2 and sim["true_error_mean_deg"] < 1.0
    status = {kv.key: kv.value for kv in listener.got["status"][-1].status[0].values}
    assert status["nav_input"] == "stereo" and status["frames_bad_messages"] == "0"
    infos = [json.loads(m.data) for m in listener.got["capture_info"]]
    assert len(infos) == sim["captures"] and all(1.5 < i["depth_m"] < 5.0 for i in infos)
    assert _check_gimbal_transforms(listener, tmp_path / "cal.yaml") >= 25


@needs_rclpy
@pytest.mark.slow
def test_start_stop_services_and_a_camera_gap_pauses_and_resumes_the_sweep(tmp_path):
    listener = _Listener()
    # The gap at 5 s of simulated time: while the node is idle the simulator steps in lockstep with its idle
    # records, and a gap at 2 s once began before the start service was called (camera_lost before
    # inspection_start). The car's sweep from the start at 1-3 s runs past 7 s, so the gap still falls inside it.
    pair = _Pair(tmp_path, ["--scene", "car", "--camera-gap", "5.0:2.0", "--max-time", "30", "--keep-running"],
                 {"scene": "car", "stale_after_s": "0.3", "out_dir": str(tmp_path / "out")})
    try:
        listener.wait_for(lambda: any(s == "idle" for s, _ in listener.states()), 90, "the node to be idle")
        assert not listener.call("/microinspect/stop").success  # nothing running yet
        r = listener.call("/microinspect/start")
        assert r.success, r.message
        listener.wait_for(lambda: any(s == "running" for s, _ in listener.states()), 30, "the sweep to run")
        again = listener.call("/microinspect/start")
        assert not again.success and "already running" in again.message
        listener.wait_for(lambda: any(s == "paused" and "camera" in m for s, m in listener.states()), 90,
                          "the sweep to pause on the lost camera")
        n = len(listener.states())
        listener.wait_for(lambda: any(s == "running" for s, _ in listener.states()[n:]), 90,
                          "the sweep to resume")
        steps_before = sum(json.loads(m.data)["state"] == "stepped" for m in listener.got["step"])
        listener.wait_for(lambda: sum(json.loads(m.data)["state"] == "stepped" for m in listener.got["step"])
                          > steps_before + 5, 60, "frames stepped after the gap")
        r = listener.call("/microinspect/stop")
        assert r.success, r.message
        # idle once the run folder is written (the status counts the inspections done)
        listener.wait_for(lambda: any({kv.key: kv.value for kv in m.status[0].values}.get("inspections_done") == "1"
                                      for m in list(listener.got["status"])), 60, "the stopped inspection's folder")
        states = [st for st, _ in listener.states()]
        # while the folder was written the node said so (ros2 sim waits on it, not counting the frame lost)
        assert "writing" in states and states[-1] == "idle"
        assert states.index("running") < len(states) - 1 - states[::-1].index("writing")
    finally:
        pair.close()
        listener.close()
    kinds = [json.loads(line)["kind"] for line in (tmp_path / "out" / "session.jsonl").read_text().splitlines()]
    assert "camera_lost" in kinds and "camera_back" in kinds
    assert kinds.index("inspection_start") < kinds.index("camera_lost") < kinds.index("camera_back") \
        < kinds.index("inspection_end")
    msgs = [m for _, m in listener.states()]
    assert any(m.startswith("sweep paused: navigation camera: no colour/depth pair") for m in msgs), msgs


@needs_rclpy
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ros2_sim_stopped_by_a_signal_exits_128_plus_it(tmp_path, sig):
    """Ctrl-C or SIGTERM printed the run so far and exited 0, as if the run had ended (sim, run, evaluate exit
    130 / 143)."""
    log = tmp_path / "sim.log"
    with log.open("w") as f:
        p = subprocess.Popen([sys.executable, "-m", "microinspect.cli.main", "ros2", "sim", "--scene", "car",
                              "--mavlink-port", str(_free_port()), "--summary-out", str(tmp_path / "s.json")],
                             stdout=f, stderr=subprocess.STDOUT, env=_env())
        try:
            deadline = time.monotonic() + 60
            while "waiting for the node" not in log.read_text() and time.monotonic() < deadline:
                assert p.poll() is None, log.read_text()
                time.sleep(0.1)
            p.send_signal(sig)
            p.wait(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    name = signal.Signals(sig).name
    assert p.returncode == 128 + sig, log.read_text()
    assert f"stopped by {name}" in log.read_text() and "Traceback" not in log.read_text()
    assert json.loads((tmp_path / "s.json").read_text())["interrupted"] == name


@needs_rclpy
@pytest.mark.parametrize("args, said", [
    (["--wait", "-1"], "error: wait_timeout_s (--wait): expected finite wall seconds > 0, got -1.0"),
    (["--mavlink-port", "0"], "error: mavlink_port (--mavlink-port): expected a UDP port 1..65535, got 0"),
    (["--camera-gap", "-1:2"], "error: camera_gap (--camera-gap): expected START:DURATION with START >= 0"),
])
def test_ros2_sim_refuses_a_bad_number_naming_its_option(args, said, capsys):
    """--wait -1 was taken (and the sim said 'no microinspect node within -1 s'); the port and the gap were
    refused without the option's name."""
    from microinspect.cli.main import main

    assert main(["ros2", "sim", *args]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(said), err


@needs_rclpy
@pytest.mark.slow
def test_ros2_sim_ends_soon_after_the_node_goes(tmp_path):
    """After the node's Ctrl-C the simulator waited out its 30 s step timeout before it saw the node gone; and
    while the node wrote its folder and shut down the simulator answered no MAVLink ('gimbal control release
    not acknowledged')."""
    out = tmp_path / "out"
    pair = _Pair(tmp_path, ["--scene", "car"], {"scene": "car", "auto_start": "true", "max_inspections": "1",
                                                  "out_dir": str(out)})
    try:
        deadline = time.monotonic() + 120
        while not any(out.glob("inspection_000/captures/*.json")) and time.monotonic() < deadline:
            assert pair.node.poll() is None, pair.logs()
            time.sleep(0.2)
        pair.node.send_signal(signal.SIGINT)
        assert pair.node.wait(timeout=60) == 130, pair.logs()
        assert pair.sim.wait(timeout=10) == 0, pair.logs()
    finally:
        pair.close()
    assert json.loads(pair.summary.read_text())["stopped"] == "node gone"
    node_log = (tmp_path / "node.log").read_text()
    assert "control released" in node_log and "release not acknowledged" not in node_log, node_log
    assert "not every subscriber acknowledged" not in node_log, node_log


@needs_rclpy
@pytest.mark.slow
def test_node_under_sim_time_pauses_when_the_simulator_dies(tmp_path):
    """A simulator killed mid-sweep stopped /clock and with it the node's time: the node waited silently,
    'running', for ever. It pauses with the reason once it has waited 10 s of wall time with the clock still."""
    listener = _Listener()
    pair = _Pair(tmp_path, ["--scene", "car"], {"scene": "car", "auto_start": "true", "max_inspections": "1"})
    try:
        listener.wait_for(lambda: sum(json.loads(m.data)["state"] == "stepped" for m in list(listener.got["step"]))
                          > 5, 120, "the sweep to step frames")
        pair.sim.kill()
        pair.sim.wait(timeout=10)
        listener.wait_for(lambda: any(st == "paused" and "/clock standing at" in msg
                                      for st, msg in listener.states()), 60, "the node to pause on the still clock")
        assert pair.node.poll() is None, pair.logs()
    finally:
        pair.close()
        listener.close()
    msgs = [msg for st, msg in listener.states() if st == "paused" and "/clock" in msg]
    assert "has the simulator or bag player stopped?" in msgs[0], msgs
