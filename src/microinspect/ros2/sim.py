"""``microinspect ros2 sim``: the simulator on ROS 2 topics, for the node to run against unchanged.

It publishes what a ZED 2 and an inspection camera driver would (the topic names of
:mod:`microinspect.ros2.topics`): the navigation colour image (rgb8), its registered depth (32FC1 metres) and
camera_info, the inspection image and camera_info, all stamped on the simulation clock, which it publishes on
``/clock`` (run the node with ``use_sim_time``). Its MAVLink endpoint (autopilot, gimbal manager and gimbal on
one UDP socket, :class:`~microinspect.sim.mavlink_endpoint.SimMavlinkEndpoint`) sends to the node's
``mavlink.url`` (``udpin:127.0.0.1:14540`` by default, PX4 SITL's onboard port).

**Lockstep.** Simulated time stands still while the node works: after each navigation frame the simulator waits
for the node's step record (``/microinspect/step``, one JSON object per frame the node handled) before it steps
the physics on, so the run is the same however slow the machine is, and it scores the run against ground truth
exactly as ``microinspect run`` does (:mod:`microinspect.sim.session`: captured and footprint coverage, true
pointing error, micro-targets), from the partitions, windows and captures the step records carry. A frame not
acknowledged within ``step_timeout_s`` (wall) is counted and the simulation goes on.

``nav_input="stereo"`` publishes the simulator's stereo navigation camera instead of RGB-D (a ZED 2 at VGA, 672x376
per eye, 0.12 m baseline: :data:`microinspect.sim.world.STEREO_INTRINSICS`; the left eye at the RGB-D camera's
optical frame): the rectified pair and both camera_infos (the right P carries the baseline) on the stereo topics,
and the calibration it writes has the left eye's intrinsics as K_nav, as ``fly --dry-run`` on a stereo drone
has. The windows of the step records are in the left eye's pixels; the scoring maps them into the RGB-D
camera's (same optical centre and orientation: the map is ``K_nav K_left^-1``). It also compares the depth the
node aimed each window with (from its stereo) against the RGB-D path's: the robust depth of the same box in the
left eye's rendered depth, on the true surface (``stereo_depth_check`` in the summary).

``camera_gap`` stops the navigation camera for a stretch of simulated time (the clock, the gimbal and the
inspection camera go on, in real time), to see the node pause its sweep and resume.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from microinspect import __version__
from microinspect.errors import InputError, SimError
from microinspect.interfaces.values import deg_or_none as _deg
from microinspect.interfaces.values import json_text
from microinspect.ros2 import convert, require_rclpy, use_shm_profile
from microinspect.ros2 import topics as T

log = logging.getLogger("microinspect.ros2.sim")


@dataclass(frozen=True)
class Ros2SimSpec:
    """What ``microinspect ros2 sim`` runs.

    Attributes:
        scene, gps_noise_m, seed, nav_rate_hz, max_time_s: as ``microinspect run``.
        mavlink_port: the UDP port on 127.0.0.1 the node listens on (its ``mavlink.url`` udpin:127.0.0.1:PORT).
        calibration_out: where to write the simulator's true calibration for the node (None: not written).
        summary_out: where to write the scored summary (JSON), None: not written.
        camera_gap: (start_s, duration_s) of simulated time without navigation frames, or None.
        wait_timeout_s: wall seconds to wait for the node (gimbal control taken, cameras subscribed).
        step_timeout_s: wall seconds to wait for the node's step record of a frame (lockstep).
        stop_when_done: end when the node reports its sweep done (else run to max_time_s).
        nav_input: "rgbd" (colour + registered depth) or "stereo" (the rectified pair + camera_infos).
    """

    scene: str = "tree"
    gps_noise_m: float = 0.0
    seed: int = 0
    nav_rate_hz: float = 15.0
    max_time_s: float = 240.0
    mavlink_port: int = 14540
    calibration_out: str | None = None
    summary_out: str | None = None
    camera_gap: tuple[float, float] | None = None
    wait_timeout_s: float = 60.0
    step_timeout_s: float = 30.0
    stop_when_done: bool = True
    nav_input: str = "rgbd"

    def __post_init__(self):
        if self.nav_input not in ("rgbd", "stereo"):
            raise InputError(f"nav input: expected rgbd or stereo, got {self.nav_input!r}")
        if not 0 < int(self.mavlink_port) < 65536:
            raise InputError(f"mavlink_port (--mavlink-port): expected a UDP port 1..65535, got {self.mavlink_port}")
        for name, option, v in (("wait_timeout_s", "--wait", self.wait_timeout_s),
                                ("step_timeout_s", None, self.step_timeout_s)):
            if not (v > 0 and math.isfinite(v)):
                raise InputError(f"{name}{f' ({option})' if option else ''}: expected finite wall seconds > 0, got {v}")
        if not self.max_time_s > 0:
            raise InputError(f"max_time_s (--max-time): expected simulated seconds > 0, got {self.max_time_s}")
        if self.camera_gap is not None:
            start, dur = self.camera_gap
            if not (start >= 0 and dur > 0):
                raise InputError(f"camera_gap (--camera-gap): expected START:DURATION with START >= 0 and DURATION > 0 "
                                 f"seconds, got {self.camera_gap}")


NODE_LOOK_S = 0.5  # while waiting for a step record, how often to look whether the node is still subscribed (s)
#: Wall seconds without a step record (the node not writing) after which a navigation frame is published again:
#: the camera topics are best effort and a loaded machine can lose a message; a node steps a frame in well under
#: a second (a capture on a loaded 2-core machine: a few seconds; a copy of a frame it has taken is stale to it).
RESEND_S = 5.0


@dataclass
class _Scoring:
    truth: object
    n_partitions: int = 0
    sweep_start: float | None = None
    sweep_end: float | None = None
    capture_truth: list = field(default_factory=list)
    captures: list = field(default_factory=list)
    frames_stepped: int = 0
    paused_frames: int = 0
    unacknowledged: int = 0
    skipped: int = 0  # frames the node took but could not use (acknowledged with the reason)
    done: bool = False
    # stereo: (node's stereo depth, RGB-D path's depth) of the window aimed at, per stepped frame
    depth_pairs: list = field(default_factory=list)


def _window(doc) -> SimpleNamespace | None:
    if doc is None:
        return None
    return SimpleNamespace(x0=doc["x0"], y0=doc["y0"], x1=doc["x1"], y1=doc["y1"], center_uv=tuple(doc["center_uv"]))


def _capture(doc) -> SimpleNamespace:
    dets = [SimpleNamespace(bbox=tuple(d["bbox"]), score=d["score"], label=d["label"]) for d in doc["detections"]]
    return SimpleNamespace(window=_window(doc["window"]), detections=dets, task=doc["window"]["task"],
                           est_error_rad=math.radians(doc["est_error_deg"]) if doc["est_error_deg"] is not None
                           else math.nan)


class SimRos:
    """The simulator's ROS side: publishers, the step-record and status subscriptions."""

    def __init__(self, context, nav_input: str = "rgbd"):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import Header, String

        self.node = Node(T.SIM_NODE_NAME, context=context)
        q = T.sensor_qos()
        self.pub_clock = self.node.create_publisher(Clock, "/clock", T.reliable_qos(1))
        self.stereo = nav_input == "stereo"
        if self.stereo:
            self.pub_left = self.node.create_publisher(Image, T.NAV_LEFT, q)
            self.pub_right = self.node.create_publisher(Image, T.NAV_RIGHT, q)
            self.pub_left_info = self.node.create_publisher(CameraInfo, T.NAV_LEFT_INFO, q)
            self.pub_right_info = self.node.create_publisher(CameraInfo, T.NAV_RIGHT_INFO, q)
            self.pub_nav = self.pub_left
        else:
            self.pub_rgb = self.node.create_publisher(Image, T.NAV_RGB, q)
            self.pub_depth = self.node.create_publisher(Image, T.NAV_DEPTH, q)
            self.pub_nav_info = self.node.create_publisher(CameraInfo, T.NAV_INFO, q)
            self.pub_nav = self.pub_rgb
        self.pub_ins = self.node.create_publisher(Image, T.INS_IMAGE, q)
        self.pub_ins_info = self.node.create_publisher(CameraInfo, T.INS_INFO, q)
        self.steps: dict[float, dict] = {}
        self.node_state: str | None = None
        self.resent = 0  # navigation frames sent again (no step record came within RESEND_S)
        self._cv = threading.Condition()
        self.node.create_subscription(String, T.STEP, self._on_step, T.reliable_qos(T.STEP_HISTORY))
        self.node.create_subscription(DiagnosticArray, T.STATUS, self._on_status, T.reliable_qos(10))
        self.capture_requested = False
        self.node.create_subscription(Header, T.CAPTURE_REQUEST, self._on_request, T.reliable_qos(5))
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self._Clock = Clock

    def _on_step(self, msg) -> None:
        rec = json.loads(msg.data)
        with self._cv:
            self.steps[round(float(rec["stamp_s"]), 6)] = rec
            self._cv.notify_all()

    def _on_request(self, msg) -> None:
        self.capture_requested = True

    def _on_status(self, msg) -> None:
        for st in msg.status:
            for kv in st.values:
                if kv.key == "state":
                    self.node_state = kv.value

    def spin(self, timeout_s: float = 0.0) -> None:
        self.executor.spin_once(timeout_sec=timeout_s)

    def clock(self, t_s: float) -> None:
        self.pub_clock.publish(self._Clock(clock=convert.s_to_stamp(t_s)))

    def wait_step(self, t_s: float, timeout_s: float, on_request=None, serve=None, resend=None) -> dict | None:
        """Spin until the node's step record for the frame at ``t_s`` comes (None after ``timeout_s`` wall),
        serving capture requests with ``on_request()`` meanwhile. While the node says it is writing an
        inspection's folder (it steps no frame then, for as long as the writing takes) the timeout starts again:
        the wait ends with the record, or with the node gone. While no sweep runs (idle, writing, done),
        ``serve()`` (the MAVLink endpoint's pump) answers its commands without moving time: its release of the
        gimbal's control at shutdown is acknowledged (the status it sent last may still say idle then). The
        camera topics are best effort, as a camera driver's: every ``RESEND_S`` without a record (and without
        the node writing) ``resend()`` publishes the frame again; a node that has it already takes the copy for
        a stale one."""
        key = round(float(t_s), 6)
        deadline = time.monotonic() + timeout_s
        look = time.monotonic() + NODE_LOOK_S
        again = time.monotonic() + RESEND_S
        while True:
            if self.node_state == "writing":
                deadline = time.monotonic() + timeout_s
                again = time.monotonic() + RESEND_S
            elif resend is not None and time.monotonic() >= again:
                self.resent += 1
                log.info("no step record for t=%.3f s after %g s: the frame is sent again", t_s, RESEND_S)
                resend()
                again = time.monotonic() + RESEND_S
            if serve is not None and self.node_state in ("idle", "writing", "done"):
                serve()
            if self.capture_requested and on_request is not None:
                self.capture_requested = False
                on_request()
            rec = self.steps.pop(key, None)
            if rec is not None:
                # Older records (a late idle acknowledgement) are of no use any more.
                for k in [k for k in self.steps if k < key]:
                    del self.steps[k]
                return rec
            if time.monotonic() >= deadline:
                return None
            if time.monotonic() >= look:  # a node that went away (Ctrl-C, a crash) ends the wait, not the timeout
                if self.pub_nav.get_subscription_count() == 0:
                    return None
                look = time.monotonic() + NODE_LOOK_S
            self.spin(0.002)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


def run_sim(spec: Ros2SimSpec, echo=None) -> dict:
    """Run the simulator on ROS 2 topics until the node's sweep is done (or ``max_time_s``, Ctrl-C, SIGTERM);
    returns the scored summary (also written to ``summary_out``).

    Raises:
        SimError: the node did not appear within ``wait_timeout_s``.
    """
    require_rclpy()
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from microinspect.io.calibration_file import file_from_model, save_calibration
    from microinspect.sim.backend import SimGimbalBackend
    from microinspect.sim.config import SimConfig
    from microinspect.sim.env import SimEnv
    from microinspect.sim.mavlink_endpoint import SimMavlinkEndpoint
    from microinspect.sim.scoring import GroundTruth

    say = echo or (lambda s: None)
    wall0 = time.perf_counter()
    env = SimEnv(SimConfig.build(scene=spec.scene, gps_noise_m=spec.gps_noise_m, seed=spec.seed,
                                 nav_rate_hz=spec.nav_rate_hz))
    stereo = spec.nav_input == "stereo"
    use_shm_profile()
    context = rclpy.Context()
    rclpy.init(args=["microinspect_sim"], context=context, signal_handler_options=SignalHandlerOptions.NO)
    ros = endpoint = None
    in_main = threading.current_thread() is threading.main_thread()
    old_term = signal.signal(signal.SIGTERM, _terminate) if in_main else None
    stopped = "done"
    signal_name = None
    score = None
    try:
        endpoint = SimMavlinkEndpoint(SimGimbalBackend(env), f"udpout:127.0.0.1:{int(spec.mavlink_port)}")
        obs = endpoint.reset(spec.seed)
        model = env.true_model()
        if stereo:  # the left eye sits at the RGB-D camera's optical frame: its extrinsics, the eye's intrinsics
            import dataclasses

            from microinspect.sim.world import STEREO_INTRINSICS

            model = dataclasses.replace(model, K_nav=STEREO_INTRINSICS)
        if spec.calibration_out:
            save_calibration(file_from_model(model, method="simulator truth"), spec.calibration_out, force=True)
            say(f"calibration written: {spec.calibration_out}")
        ros = SimRos(context, spec.nav_input)
        say(f"waiting for the node: MAVLink udpout:127.0.0.1:{spec.mavlink_port}, cameras on "
            f"{T.NAV_LEFT if stereo else T.NAV_RGB} ...")
        _wait_for_node(ros, endpoint, spec)
        say("node up: gimbal control taken, cameras subscribed; running")
        score = _Scoring(truth=GroundTruth(env))
        period = 1.0 / spec.nav_rate_hz
        while env.t_s < spec.max_time_s:
            t = env.t_s
            ros.clock(t)
            if obs.nav is not None:
                if _in_gap(spec, t):
                    ros.spin(0.0)
                    time.sleep(period)  # real time, so that the node sees the clock run without frames
                else:
                    st, msgs = _stereo_messages(ros, env, obs.nav, model) if stereo else \
                        (None, _frame_messages(ros, obs.nav, model))
                    _publish(msgs)
                    rec = ros.wait_step(obs.nav.stamp_s, spec.step_timeout_s,
                                        on_request=lambda: _publish_inspection(ros, env, model),
                                        serve=endpoint.pump, resend=lambda m=msgs: _publish(m))
                    if rec is None and ros.pub_nav.get_subscription_count() == 0:
                        stopped = "node gone"
                        break
                    if rec is None:
                        score.unacknowledged += 1
                        log.warning("no step record for t=%.3f s within %g s", t, spec.step_timeout_s)
                    elif rec.get("state") == "skipped":
                        score.skipped += 1
                        log.info("frame t=%.3f s skipped by the node: %s", t, rec.get("reason"))
                    elif rec.get("state") != "idle":
                        if stereo:
                            _check_stereo_depth(score, rec, st, env)
                            rec = _to_nav_pixels(rec, model.K_nav, env.K_nav)
                        _score(score, rec, obs)
                        if score.done and spec.stop_when_done:
                            break
            obs = endpoint.step()
            if obs.collision:
                stopped = "collision"
                break
        else:
            stopped = "max_time"
    except KeyboardInterrupt as e:
        stopped = "interrupted"
        signal_name = "SIGTERM" if isinstance(e, _Terminated) else "SIGINT"
    finally:
        try:
            if ros is not None and endpoint is not None:
                _serve_release(ros, endpoint, env)
        finally:
            if old_term is not None:
                signal.signal(signal.SIGTERM, old_term)
            if ros is not None:
                ros.close()
            if context.ok():
                rclpy.shutdown(context=context)
            received = dict(endpoint.counts) if endpoint is not None else {}
            if endpoint is not None:
                endpoint.close()
    summary = _summary(spec, env, score, stopped, time.perf_counter() - wall0, received,
                       resent=ros.resent if ros is not None else 0)
    summary["interrupted"] = signal_name
    env.close()
    if spec.summary_out:
        p = Path(spec.summary_out)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json_text(summary, indent=1))
    return summary


class _Terminated(KeyboardInterrupt):
    """SIGTERM, stopping the simulation as Ctrl-C does (and told apart from it)."""


def _terminate(signum, frame):
    raise _Terminated


def _in_gap(spec: Ros2SimSpec, t: float) -> bool:
    return spec.camera_gap is not None and spec.camera_gap[0] <= t < spec.camera_gap[0] + spec.camera_gap[1]


def _wait_for_node(ros: SimRos, endpoint, spec: Ros2SimSpec) -> None:
    """Serve MAVLink (without moving time) until the node has taken the gimbal, subscribed the cameras and its
    runner is up."""
    deadline = time.monotonic() + spec.wait_timeout_s
    while time.monotonic() < deadline:
        endpoint.pump()
        ros.clock(endpoint.now_s())
        ros.spin(0.01)
        if (endpoint.primary_control != (0, 0) and ros.pub_nav.get_subscription_count() > 0
                and ros.pub_ins.get_subscription_count() > 0 and ros.node_state in ("idle", "running")):
            return
    raise SimError(f"no microinspect node within {spec.wait_timeout_s:g} s: start 'microinspect ros2 node' with "
                   f"mavlink.url udpin:127.0.0.1:{spec.mavlink_port}, use_sim_time:=true and nav_input:="
                   f"{spec.nav_input} (same ROS_DOMAIN_ID)")


def _publish(messages: list) -> None:
    for pub, msg in messages:
        pub.publish(msg)


def _frame_messages(ros: SimRos, nav, model) -> list:
    """(publisher, message) of the RGB-D navigation frame and the camera_infos, in the order they are sent."""
    t = nav.stamp_s
    return [(ros.pub_nav_info, convert.camera_info_msg(model.K_nav, t, T.NAV_FRAME)),
            (ros.pub_ins_info, convert.camera_info_msg(model.K_ins, t, T.INS_FRAME)),
            (ros.pub_depth, convert.image_msg(np.asarray(nav.depth_m, np.float32), "32FC1", t, T.NAV_FRAME)),
            (ros.pub_rgb, convert.image_msg(nav.rgb, "rgb8", t, T.NAV_FRAME))]


def _stereo_messages(ros: SimRos, env, nav, model):
    """The stereo navigation camera's pair at the navigation frame's time (rendered now: time stands still until
    the frame is acknowledged), with both camera_infos: the StereoObservation (with the left eye's segmentation,
    for the depth check) and the (publisher, message) list."""
    t = nav.stamp_s
    st = env.render_stereo(segmentation=True)
    return st, [(ros.pub_left_info, convert.camera_info_msg(st.K, t, T.NAV_FRAME)),
                (ros.pub_right_info, convert.camera_info_msg(st.K, t, T.NAV_RIGHT_FRAME, baseline_m=st.baseline_m)),
                (ros.pub_ins_info, convert.camera_info_msg(model.K_ins, t, T.INS_FRAME)),
                (ros.pub_right, convert.image_msg(st.right_rgb, "rgb8", t, T.NAV_RIGHT_FRAME)),
                (ros.pub_left, convert.image_msg(st.left_rgb, "rgb8", t, T.NAV_FRAME))]


def _check_stereo_depth(score: _Scoring, rec: dict, st, env) -> None:
    """The node's window depth (its stereo) against the RGB-D path's at the same box: the robust depth of the
    left eye's rendered depth on the true target surface, as the executor takes it (frames whose depth was held
    from an earlier frame are left out)."""
    from microinspect.planning.depth import window_depth

    w, d = rec.get("window"), rec.get("depth_m")
    if w is None or d is None or rec.get("center_uv") is None or "no_depth" in rec.get("events", ()):
        return
    cu, cv_ = rec["center_uv"]
    bw, bh = w["x1"] - w["x0"], w["y1"] - w["y0"]
    box = (cu - (bw - 1) / 2.0, cv_ - (bh - 1) / 2.0, cu + (bw + 1) / 2.0, cv_ + (bh + 1) / 2.0)
    target, _ = env.masks(st.segmentation_left)
    ref = window_depth(np.where(np.isfinite(st.depth_left_m), st.depth_left_m, np.nan), box, target)
    if ref.depth_m is not None:
        score.depth_pairs.append((float(d), float(ref.depth_m)))


def _to_nav_pixels(rec: dict, K_from, K_to) -> dict:
    """A step record with its window and capture window moved from the stereo left eye's pixels into the RGB-D
    navigation camera's (same optical centre and orientation: ``u' = cx' + fx'/fx (u - cx)``)."""

    def uv(u, v):
        return (K_to.cx + K_to.fx / K_from.fx * (u - K_from.cx), K_to.cy + K_to.fy / K_from.fy * (v - K_from.cy))

    def window(doc):
        if doc is None:
            return None
        x0, y0 = uv(doc["x0"] - 0.5, doc["y0"] - 0.5)  # pixel edges map to pixel edges
        x1, y1 = uv(doc["x1"] - 0.5, doc["y1"] - 0.5)
        return {**doc, "x0": round(x0 + 0.5), "y0": round(y0 + 0.5), "x1": round(x1 + 0.5),
                "y1": round(y1 + 0.5), "center_uv": list(uv(*doc["center_uv"]))}

    out = {**rec, "window": window(rec.get("window"))}
    if rec.get("capture") is not None:
        cap = rec["capture"]
        out["capture"] = {**cap, "window": window(cap["window"])}
    return out


def _publish_inspection(ros: SimRos, env, model) -> None:
    """The triggered inspection camera: a frame exposed now (simulated time stands still in lockstep), as
    ``microinspect run`` renders one for each capture."""
    ros.pub_ins.publish(convert.image_msg(env.render_inspection(), "rgb8", env.t_s, T.INS_FRAME))


def _score(score: _Scoring, rec: dict, obs) -> None:
    """The ground truth of one stepped frame, in the order :class:`~microinspect.sim.scoring.GroundTruth` keeps in a run."""
    truth = score.truth
    score.frames_stepped += 1
    score.paused_frames += rec.get("state") == "paused"
    if rec["partitions"] > score.n_partitions:
        score.n_partitions = rec["partitions"]
        truth.on_partition(obs.nav.rgb)
        score.sweep_start = obs.t_s if score.sweep_start is None else score.sweep_start
    truth.on_frame(obs.t_s, _window(rec.get("window")))
    if rec.get("capture") is not None:
        cap = _capture(rec["capture"])
        score.captures.append(cap)
        score.capture_truth.append(truth.on_capture(cap))
    if rec.get("done"):
        score.done = True
        score.sweep_end = obs.t_s


def _serve_release(ros: SimRos, endpoint, env, timeout_s: float = 30.0) -> None:
    """Answer the node's neutral setpoint and control release (it waits for the ACK, after writing its run folder)
    without moving time; until released, the node gone or ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and endpoint.primary_control != (0, 0) \
            and ros.pub_nav.get_subscription_count() > 0:
        endpoint.pump()
        ros.clock(env.t_s)
        ros.spin(0.01)


def _depth_check(pairs: list) -> dict:
    """The node's stereo window depths against the RGB-D path's: count, median and p90 of the absolute and
    relative differences."""
    if not pairs:
        return {"frames": 0}
    d = np.array(pairs, float)
    diff = np.abs(d[:, 0] - d[:, 1])
    rel = diff / d[:, 1]
    return {"frames": len(d), "median_abs_m": round(float(np.median(diff)), 4),
            "p90_abs_m": round(float(np.percentile(diff, 90)), 4), "max_abs_m": round(float(diff.max()), 4),
            "median_rel": round(float(np.median(rel)), 5), "p90_rel": round(float(np.percentile(rel, 90)), 5),
            "rgbd_depth_range_m": [round(float(d[:, 1].min()), 3), round(float(d[:, 1].max()), 3)]}



def _summary(spec: Ros2SimSpec, env, score: _Scoring | None, stopped: str, wall_s: float, received: dict,
             resent: int = 0) -> dict:
    truth = score.truth if score is not None else None
    ct = score.capture_truth if score is not None else []
    true_err = np.array([c.true_error_rad for c in ct], float)
    finite = true_err[np.isfinite(true_err)]
    captured = truth.captured if truth is not None else None
    footprint = truth.footprint if truth is not None else None
    return {
        "microinspect_version": __version__, "source": "ros2 sim",
        "scene": spec.scene, "seed": spec.seed, "gps_noise_m": spec.gps_noise_m, "stopped": stopped,
        "finished": bool(score and score.done),
        "captured_coverage": round(captured.fraction, 5) if captured else 0.0,
        "footprint_coverage": round(footprint.fraction, 5) if footprint else 0.0,
        "captures": len(ct), "sharp_captures": int(sum(c.sharp for c in ct)),
        "true_error_mean_deg": _deg(finite.mean()) if finite.size else None,
        "true_error_max_deg": _deg(finite.max()) if finite.size else None,
        "micro_targets_present": len(truth.present) if truth else 0,
        "micro_targets_found": len(truth.found & truth.present) if truth else 0,
        "sweep_time_s": None if not score or score.sweep_start is None else
        round((score.sweep_end if score.sweep_end is not None else env.t_s) - score.sweep_start, 3),
        "frames_stepped": score.frames_stepped if score else 0,
        "paused_frames": score.paused_frames if score else 0,
        "unacknowledged_frames": score.unacknowledged if score else 0,
        "skipped_frames": score.skipped if score else 0,
        "resent_frames": int(resent),
        "camera_gap": list(spec.camera_gap) if spec.camera_gap else None,
        "nav_input": spec.nav_input,
        "stereo_depth_check": _depth_check(score.depth_pairs) if score and spec.nav_input == "stereo" else None,
        "mavlink_received": {k: v for k, v in received.items() if k.isupper()},
        "sim_time_s": round(env.t_s, 3), "wall_time_s": round(wall_s, 2),
    }
