"""``microinspect ros2 node``: the pipeline as the ROS 2 node ``microinspect``.

The node is a front end to the flight runner of ``microinspect fly`` and nothing else: the same
:class:`~microinspect.fly.runner.FlyRunner` loop (one :class:`~microinspect.pipeline.sweep.SweepExecutor` per
inspection, camera-loss pauses, clean shutdown, the run folders), the same MAVLink gimbal link
(:class:`~microinspect.fly.runner.FlyMavlinkLink`, which never commands the vehicle's motion). What is ROS 2 here:

* the frames come from topics (:class:`~microinspect.ros2.source.RosFrameSource`);
* ``/microinspect/start`` and ``/microinspect/stop`` (std_srvs/Trigger) are the runner's triggers;
* what the runner does is published (see :mod:`microinspect.ros2.topics` and docs/ros2.md);
* every scalar field of the configuration is a ROS parameter, validated before it is taken (a bad value is
  refused with the field's name); a change applies from the next inspection on.

The run loop runs in the main thread; the rclpy executor spins in a second thread (callbacks only store
messages, answer services and publish the status).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

import cv2
import numpy as np

from microinspect.errors import ConfigError
from microinspect.fly.runner import FlyRunner
from microinspect.interfaces.values import deg_or_none as _deg
from microinspect.interfaces.values import json_default as _jsonable
from microinspect.perception.presets import tuned_for_scene
from microinspect.ros2 import convert, require_rclpy, use_shm_profile
from microinspect.ros2 import topics as T
from microinspect.ros2.config import Ros2NodeConfig, build_node_config, flat_leaves

rclpy = require_rclpy()
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402 (after the check that names the ros2 extra)
from geometry_msgs.msg import TransformStamped  # noqa: E402 (after the check that names the ros2 extra)
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult  # noqa: E402 (after the check that names the ros2 extra)
from rclpy.node import Node  # noqa: E402 (after the check that names the ros2 extra)
from sensor_msgs.msg import CameraInfo, CompressedImage, Image  # noqa: E402 (after the check that names the ros2 extra)
from std_msgs.msg import Header, String  # noqa: E402 (after the check that names the ros2 extra)
from std_srvs.srv import Trigger  # noqa: E402 (after the check that names the ros2 extra)
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402 (after the check that names the ros2 extra)

log = logging.getLogger("microinspect.ros2")

#: At the end of a run, how long (wall seconds, in all) the node waits for its subscribers to acknowledge what it
#: sent (:meth:`MicroinspectNode.wait_for_delivery`).
ACK_WAIT_S = 3.0
#: Under use_sim_time, how long (wall seconds) the sweep waits for a navigation pair with /clock standing still
#: before it pauses as on a lost camera: the simulator or bag player has stopped. The lockstep simulator answers
#: a step record with its next frame in well under a second (a loaded 2-core machine: a few seconds).
CLOCK_STALL_S = 10.0

#: Fields read once at start-up (the subscriptions, the link, the frame source's timing, the runner's start and
#: count, the scene's tuning, the components built): changing them needs a restart.
STARTUP_ONLY = ("topics.", "mavlink.", "qos", "calibration", "out_dir", "record", "status_rate_hz", "nav_input",
                "max_sync_skew_s", "stale_after_s", "capture_timeout_s", "auto_start", "max_inspections", "scene",
                "pipeline.segmentor.name", "pipeline.tracker.name", "pipeline.detector.name")


class ServiceTrigger:
    """The start/stop services as a runner trigger (``poll() -> "start" | "stop" | None``)."""

    def __init__(self):
        self.queue: deque = deque()

    def push(self, action: str) -> None:
        self.queue.append(action)

    def poll(self) -> str | None:
        return self.queue.popleft() if self.queue else None



class RosRunner(FlyRunner):
    """:class:`FlyRunner` whose events and steps are also published by the node (the loop is FlyRunner's)."""

    def __init__(self, cfg, rig, out_dir, node: MicroinspectNode, **kw):
        self.node = node
        super().__init__(cfg, rig, out_dir, **kw)

    def _event(self, kind, message, level=logging.INFO) -> None:
        # FlyRunner calls its automatic start a dry run's; here it is the auto_start parameter.
        super()._event(kind, message.replace("(dry run)", "(auto_start)"), level)
        self.node.on_event(kind, message)

    def _record(self, frame, out) -> None:
        super()._record(frame, out)
        self.node.after_step(frame, out, self.ex, self._ins)


class MicroinspectNode(Node):
    """The ROS 2 node ``microinspect`` (publishers, subscriptions, services, parameters).

    Args:
        cfg: the configuration from ``--config`` (the parameters' defaults); ``--ros-args -p`` overrides apply on
            top and the result is validated.

    Raises:
        ConfigError: a parameter's value is invalid (the message names the field).
    """

    def __init__(self, cfg: Ros2NodeConfig | None = None, **node_kw):
        super().__init__(T.NODE_NAME, **node_kw)
        base = cfg or Ros2NodeConfig()
        self._leaves = flat_leaves(base)
        desc = ParameterDescriptor(dynamic_typing=True)
        for name, default in self._leaves.items():
            self.declare_parameter(name, default, desc)
        self._refuse_unknown_overrides()
        overrides = {name: self.get_parameter(name).value for name in self._leaves}
        overrides = {k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in overrides.items()}
        self._base = base
        self.cfg = build_node_config(base.model_dump(), overrides, "parameter")
        self._scene_tuned = False
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.runner: RosRunner | None = None
        self.trigger = ServiceTrigger()
        self.source = None
        self.link = None
        self.model = None
        self._lock = threading.Lock()
        self._last_state: str | None = None
        self._last_overlay_s: float | None = None
        self._captures_published = 0
        self._markers = 0
        rel = T.reliable_qos
        self.pub_status = self.create_publisher(DiagnosticArray, T.STATUS, rel(10))
        self.pub_overlay = self.create_publisher(Image, T.OVERLAY, rel(2))
        self.pub_capture = self.create_publisher(Image, T.CAPTURE, rel(10))
        self.pub_capture_info = self.create_publisher(String, T.CAPTURE_INFO, rel(50))
        self.pub_detections = self.create_publisher(MarkerArray, T.DETECTIONS, rel(10))
        # One small record per navigation frame: a history of STEP_HISTORY (over a minute at 15 Hz) so that a
        # subscriber busy with the capture images does not lose records (at 50 a loaded machine lost 5 of 221).
        self.pub_step = self.create_publisher(String, T.STEP, rel(T.STEP_HISTORY))
        self.pub_capture_request = self.create_publisher(Header, T.CAPTURE_REQUEST, rel(5))
        self.pub_tf = self.create_publisher(TransformStamped, T.TRANSFORMS, T.latched_qos(10))
        self.pub_gimbal = self.create_publisher(TransformStamped, T.GIMBAL, rel(10))
        self.create_service(Trigger, T.START, self._srv_start)
        self.create_service(Trigger, T.STOP, self._srv_stop)
        from rclpy.clock import Clock, ClockType

        self._status_timer = self.create_timer(1.0 / self.cfg.status_rate_hz, self.publish_status,
                                               clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _refuse_unknown_overrides(self) -> None:
        """A ``-p NAME:=VALUE`` (or a params file's entry) for this node that names no parameter is refused: ROS
        keeps it undeclared and the node would run without it (a typo'd ``pipeline.dwel_s`` was never applied)."""
        given = getattr(self, "_parameter_overrides", None) or {}
        unknown = [n for n in given if not self.has_parameter(n) and not n.startswith("qos_overrides.")]
        if not unknown:
            return
        raise ConfigError(f"parameter {self._unknown(sorted(unknown)[0])}")

    def _unknown(self, name: str) -> str:
        """What is wrong with ``name``, a parameter the node does not have, and the fix."""
        from microinspect.errors import closest_name

        inside = [leaf for leaf in self._leaves if leaf.startswith(name + ".")]
        if inside:
            return (f"{name}: a section, not a parameter; set its fields ({', '.join(inside[:4])}"
                    f"{', ...' if len(inside) > 4 else ''}) or set it in --config")
        close = closest_name(name, self._leaves)
        hint = (f" (did you mean '{close}'?)" if close
                else " (the parameters are the configuration's scalar fields by dotted name, examples/ros2_node.yaml)")
        return f"{name}: unknown{hint}; correct its name or remove it"

    def set_parameters_atomically(self, parameter_list):
        """As rclpy's (what ``ros2 param set`` reaches), with a name the node does not have refused by name (rclpy
        said 'Invalid access to undeclared parameter(s): []')."""
        unknown = [p.name for p in parameter_list if not self.has_parameter(p.name)]
        if unknown:
            return SetParametersResult(successful=False, reason=self._unknown(unknown[0]))
        return super().set_parameters_atomically(parameter_list)

    # --- time ---------------------------------------------------------------------------------------------------
    def now_s(self) -> float:
        """The node's clock in seconds (the simulator's /clock under use_sim_time)."""
        return self.get_clock().now().nanoseconds * 1e-9

    @property
    def sim_time(self) -> bool:
        return bool(self.get_parameter("use_sim_time").value)

    # --- parameters ---------------------------------------------------------------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in self._leaves}
        if not changes:
            return SetParametersResult(successful=True)
        fixed = [n for n in changes if n.startswith(STARTUP_ONLY)]
        if fixed and self.runner is not None:
            return SetParametersResult(successful=False, reason=f"{fixed[0]}: read at start-up only; restart the "
                                                                 "node to change it")
        current = {name: self.get_parameter(name).value for name in self._leaves}
        current.update(changes)
        current = {k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in current.items()}
        try:
            new = build_node_config(self._base.model_dump(), current, "parameter")
        except ConfigError as e:
            return SetParametersResult(successful=False, reason=str(e).removeprefix("parameter: "))
        if self._scene_tuned:  # rebuilt from the YAML: the scene's tuning again, as prepare() wrote it
            new = with_scene_tuning(new)
        self.cfg = new
        if self.runner is not None:
            self.runner.cfg = new  # FlyRunner reads cfg.pipeline when the next inspection starts
        return SetParametersResult(successful=True)

    # --- services -----------------------------------------------------------------------------------------------
    def _srv_start(self, request, response):
        r = self.runner
        if r is None:
            response.success, response.message = False, "not ready: the rig is still being prepared"
        elif r.running:
            response.success, response.message = False, "a sweep is already running"
        else:
            self.trigger.push("start")
            response.success, response.message = True, f"inspection {len(r.inspections)} starting"
        return response

    def _srv_stop(self, request, response):
        r = self.runner
        if r is None or not r.running:
            response.success, response.message = False, "no sweep is running"
        else:
            self.trigger.push("stop")
            response.success, response.message = True, f"stopping inspection {r._ins.get('index')}"
        return response

    # --- subscriptions ------------------------------------------------------------------------------------------
    def subscribe_cameras(self, source) -> None:
        """Subscribe the frame source to the configured camera topics."""
        self.source = source
        t = self.cfg.topics
        qos = T.sensor_qos() if self.cfg.qos == "sensor_data" else T.reliable_qos(2)
        if self.cfg.nav_input == "stereo":
            self.create_subscription(Image, t.nav_left, source.on_left, qos)
            self.create_subscription(Image, t.nav_right, source.on_right, qos)
            self.create_subscription(CameraInfo, t.nav_left_info, source.on_left_info, qos)
            self.create_subscription(CameraInfo, t.nav_right_info, source.on_right_info, qos)
        else:
            self.create_subscription(Image, t.nav_rgb, source.on_rgb, qos)
            self.create_subscription(Image, t.nav_depth, source.on_depth, qos)
            self.create_subscription(CameraInfo, t.nav_info, source.on_nav_info, qos)
        self.create_subscription(CameraInfo, t.ins_info, source.on_ins_info, qos)
        if t.ins_compressed:
            self.create_subscription(CompressedImage, t.ins_image.rstrip("/") + "/compressed",
                                     lambda m: source.on_ins(m, compressed=True), qos)
        else:
            self.create_subscription(Image, t.ins_image, source.on_ins, qos)

    def request_capture(self, t_s: float) -> None:
        """Ask a triggered inspection camera for a frame (the simulator renders one at once)."""
        h = Header()
        h.stamp = convert.s_to_stamp(t_s)
        h.frame_id = T.INS_FRAME
        self.pub_capture_request.publish(h)

    def on_pair(self, stamp_s: float) -> None:
        """A colour/depth (or left/right) pair arrived: while no sweep will take it, drop it and acknowledge it as idle at once
        (a frame is acknowledged once: idle, or by the step that took it)."""
        r = self.runner
        if r is None or r.running or (r.auto_start and not r.inspections and r.stopped is None):
            return  # still preparing (nobody waits yet), stepping, or about to start by itself
        if self.source is not None and self.source.discard(stamp_s):
            self._publish_step({"stamp_s": stamp_s, "state": "idle"})

    def on_skipped(self, stamp_s: float, reason: str) -> None:
        """The run loop took a pair it could not use (no camera_info yet, a bad image): acknowledged as skipped
        with the reason, so that a lockstep simulator or player goes on at once instead of waiting for its step."""
        self._publish_step({"stamp_s": stamp_s, "state": "skipped", "reason": reason})

    # --- the rig's frames ---------------------------------------------------------------------------------------
    def publish_transforms(self, model) -> None:
        """The static frames as geometry_msgs/TransformStamped on /microinspect/transforms (transient local):
        gimbal_base -> nav_optical_frame (G_T_N) and gimbal_base -> inspection_optical_frame at zero pan/tilt."""
        self.model = model
        stamp = self.now_s()
        for child, G_T_X in ((T.NAV_FRAME, model.G_T_N), (T.INS_FRAME, model.I_T_G(np.eye(3)).inverse())):
            self.pub_tf.publish(transform_msg(G_T_X, stamp, T.GIMBAL_BASE_FRAME, child))

    def publish_gimbal(self, stamp_s: float, G_R_Gt) -> TransformStamped:
        """The gimbal joint of one navigation frame on /microinspect/gimbal: gimbal_base ->
        inspection_optical_frame at the body-relative attitude ``G_R_Gt`` (the calibration's chain
        ``model.I_T_G(G_R_Gt)`` inverted: the rotation, the induced translation and the mounting), stamped
        ``stamp_s`` (the frame's)."""
        m = transform_msg(self.model.I_T_G(G_R_Gt).inverse(), stamp_s, T.GIMBAL_BASE_FRAME, T.INS_FRAME)
        self.pub_gimbal.publish(m)
        return m

    # --- what the runner does -----------------------------------------------------------------------------------
    def on_event(self, kind: str, message: str) -> None:
        self.publish_status(event=f"{kind}: {message}")

    def state(self) -> tuple[str, str]:
        """(state, message): idle, running, paused (camera or link lost), writing (an inspection's folder), or
        done."""
        r = self.runner
        if r is None:
            return "starting", "preparing the rig"
        if r.writing is not None:
            return "writing", f"writing inspection {r.writing}'s folder (no frames stepped meanwhile)"
        if r.ex is None:
            if r.stopped:
                return "done", f"stopped: {r.stopped}"
            return "idle", "waiting for /microinspect/start"
        cam = r._camera_lost
        link = getattr(r.rig.link, "lost_reason", None)
        if cam:
            return "paused", f"sweep paused: {cam}"
        if link:
            return "paused", f"sweep paused: gimbal link: {link}"
        return "running", f"sweep running ({r.ex.phase.value})"

    def publish_status(self, event: str | None = None) -> None:
        """/microinspect/status: one DiagnosticStatus with the run's state and figures."""
        with self._lock:
            state, message = self.state()
            r = self.runner
            values = {"state": state, "event": event or ""}
            ex = r.ex if r is not None else None
            if ex is not None:
                n = len(ex.tasks)
                cur = next((i for i, t in enumerate(ex.tasks) if t.status == "pending"), n)
                est = [c.est_error_rad for c in ex.captures if np.isfinite(c.est_error_rad)]
                meas = [c.measured_error_rad for c in ex.captures if np.isfinite(c.measured_error_rad)]
                values.update({
                    "inspection": str(r._ins.get("index")), "phase": ex.phase.value,
                    "window": f"{min(cur + 1, n)} of {n}" if n else "-", "captured": str(len(ex.captures)),
                    "est_error_mean_deg": str(_deg(np.mean(est)) if est else None),
                    "measured_error_mean_deg": str(_deg(np.mean(meas)) if meas else None),
                    "sweeps": str(ex.sweeps_done), "revisits": str(ex.revisits)})
            if r is not None:
                z = r.zero_offset if ex is None or ex.estimator is None else ex.estimator.offset
                values["zero_offset_deg"] = json.dumps(None if z is None else z.to_dict())
                link = r.rig.link
                values["link"] = ("lost: " + link.lost_reason) if getattr(link, "lost_reason", None) else "ok"
                values["inspections_done"] = str(len(r.inspections))
                cam = r._camera_lost
                values["camera"] = f"lost: {cam}" if cam else "ok"
            if self.source is not None:
                values.update({f"frames_{k}": str(v) for k, v in self.source.stats.to_dict().items()})
                values["nav_input"] = self.source.nav_input
                if self.source.errors:
                    values["last_frame_error"] = self.source.errors[-1]
            st = DiagnosticStatus()
            st.level = {"paused": DiagnosticStatus.WARN, "starting": DiagnosticStatus.OK}.get(state,
                                                                                            DiagnosticStatus.OK)
            st.name, st.hardware_id, st.message = "microinspect: inspection", "microinspect", message
            st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
            msg = DiagnosticArray()
            msg.header.stamp = convert.s_to_stamp(self.now_s())
            msg.status = [st]
            self.pub_status.publish(msg)
            self._last_state = state

    def after_step(self, frame, out, ex, ins: dict) -> None:
        """After each navigation frame the executor stepped: the step record, the capture, the overlay."""
        cap = out.capture  # the step record names the last; every capture is published
        tasks = {t.index: t for t in ex.tasks}
        task = tasks.get(out.task)
        rec = {"stamp_s": frame.stamp_s, "state": "paused" if self.runner._camera_lost else "stepped",
               "inspection": ins.get("index"), "phase": out.phase.value, "partitions": ex.partitions,
               "task": out.task, "window": None if task is None else _window_doc(task.window),
               "capture": None, "done": bool(ex.done), "events": [e.kind for e in out.events]}
        for c in out.captures:
            rec["capture"] = self._publish_capture(c, ins)
        if out.center_uv is not None:
            rec["center_uv"] = [float(v) for v in out.center_uv]
            rec["depth_m"] = convert.finite_or_none(out.depth_m)
        # The gimbal joint at this frame, as the sweep's link gives it (zero-offset corrected when it corrects).
        state = ex.link.state_at(frame.stamp_s) if self.model is not None else None
        if state is not None:
            self.publish_gimbal(frame.stamp_s, state.G_R_Gt)
            rec["gimbal_G_R_Gt"] = np.asarray(state.G_R_Gt, float).tolist()
        self._publish_step(rec)
        rate = self.cfg.overlay_rate_hz
        if rate > 0 and (self._last_overlay_s is None or frame.stamp_s - self._last_overlay_s >= 1.0 / rate
                         or frame.stamp_s < self._last_overlay_s):
            self._last_overlay_s = frame.stamp_s
            self.pub_overlay.publish(convert.image_msg(overlay(frame.rgb, ex, ins, out), "rgb8", frame.stamp_s,
                                                       T.NAV_FRAME))
        if cap is not None:
            self.publish_status(event=f"capture: window {cap.task}")

    def _publish_step(self, rec: dict) -> None:
        self.pub_step.publish(String(data=json.dumps(rec, default=_jsonable)))

    def wait_for_delivery(self, timeout_s: float) -> bool:
        """Wait (at most ``timeout_s`` wall in all) until every matched subscriber of the node's data topics (step,
        status, captures and their info, detections, gimbal, overlay) has acknowledged every message sent: a node
        that exits at once loses its last step and status records to a subscriber that is slow to take them (a bag
        recorder, a busy test listener). The latched transforms reach a late subscriber anyway, and a capture
        request means nothing once the run is over. False if some were not acknowledged in time."""
        from rclpy.duration import Duration

        deadline = time.monotonic() + timeout_s
        ok = True
        for pub in (self.pub_step, self.pub_status, self.pub_capture_info, self.pub_capture, self.pub_detections,
                    self.pub_gimbal, self.pub_overlay):
            left = max(0.0, deadline - time.monotonic())
            if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                log.warning("%s: not every subscriber acknowledged the last messages within %g s", pub.topic_name,
                            timeout_s)
                ok = False
        return ok

    def _publish_capture(self, cap, ins: dict) -> dict:
        src = self.source
        t_exp = src.last_exposure_s if src is not None and src.last_exposure_s is not None else cap.stamp_s
        r = self.runner
        att = r.rig.link.attitude_at(cap.stamp_s) if r is not None else None
        doc = {
            "inspection": ins.get("index"), "capture": len(r.ex.captures) - 1 if r and r.ex else None,
            "window": {**_window_doc(cap.window), "task": cap.task, "sweep": cap.sweep, "attempt": cap.attempt},
            "stamp_s": cap.stamp_s, "exposure_stamp_s": t_exp,
            "setpoint_deg": {"pan": cap.setpoint.pan_deg, "tilt": cap.setpoint.tilt_deg},
            "reported_G_R_Gt": np.asarray(cap.G_R_Gt).tolist(),
            "vehicle_attitude_rad": None if att is None else {"roll": att.roll_rad, "pitch": att.pitch_rad,
                                                              "yaw": att.yaw_rad},
            "rate_deg_s": math.degrees(cap.rate_rad_s), "depth_m": convert.finite_or_none(cap.depth_m),
            "est_error_deg": _deg(cap.est_error_rad), "measured_error_deg": _deg(cap.measured_error_rad),
            "detections": [{"bbox": [float(v) for v in d.bbox], "score": float(d.score), "label": d.label,
                            "p_N": None if d.p_N is None else [float(v) for v in d.p_N]} for d in cap.detections],
        }
        if cap.image is not None:
            self.pub_capture.publish(convert.image_msg(cap.image, "rgb8", t_exp, T.INS_FRAME))
        self.pub_capture_info.publish(String(data=json.dumps(doc, default=_jsonable)))
        markers = MarkerArray()
        for d in cap.detections:
            if d.p_N is None or not np.all(np.isfinite(d.p_N)):
                continue
            m = Marker()
            m.header.stamp = convert.s_to_stamp(cap.stamp_s)
            m.header.frame_id = T.NAV_FRAME
            m.ns, m.id = "micro_targets", self._markers
            self._markers += 1
            m.type, m.action = Marker.SPHERE, Marker.ADD
            m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in d.p_N)
            m.pose.orientation.w = 1.0
            m.scale.x = m.scale.y = m.scale.z = 0.02
            m.color.r, m.color.g, m.color.b, m.color.a = 1.0, 0.2, 0.1, 1.0
            m.text = f"{d.label} {d.score:.2f}"
            markers.markers.append(m)
        self.pub_detections.publish(markers)
        self._captures_published += 1
        return doc


def transform_msg(P_T_C, stamp_s: float, parent: str, child: str) -> TransformStamped:
    """geometry_msgs/TransformStamped of ``P_T_C`` (child frame to parent frame, a RigidTransform)."""
    m = TransformStamped()
    m.header.stamp = convert.s_to_stamp(stamp_s)
    m.header.frame_id = parent
    m.child_frame_id = child
    tx, ty, tz = (float(v) for v in P_T_C.t)
    m.transform.translation.x, m.transform.translation.y, m.transform.translation.z = tx, ty, tz
    q = convert.quat_xyzw(P_T_C.R)
    m.transform.rotation.x, m.transform.rotation.y, m.transform.rotation.z, m.transform.rotation.w = q
    return m


def _window_doc(w) -> dict:
    cu, cv = w.center_uv
    return {"x0": int(w.x0), "y0": int(w.y0), "x1": int(w.x1), "y1": int(w.y1), "center_uv": [float(cu), float(cv)]}



def overlay(rgb: np.ndarray, ex, ins: dict, out) -> np.ndarray:
    """The navigation view with the windows (white; captured green, failed red) and the setpoint path (red)."""
    img = rgb.copy()
    colours = {"captured": (0, 200, 0), "failed": (255, 0, 0)}
    for t in ex.tasks:
        w = t.window
        cv2.rectangle(img, (int(w.x0), int(w.y0)), (int(w.x1) - 1, int(w.y1) - 1),
                      colours.get(t.status, (255, 255, 255)), 1)
    path = [p for p in ins.get("path_uv", []) if p is not None and np.all(np.isfinite(p))]
    if len(path) > 1:
        cv2.polylines(img, [np.round(np.asarray(path)).astype(np.int32)], False, (255, 0, 0), 1, cv2.LINE_AA)
    if out.center_uv is not None and np.all(np.isfinite(out.center_uv)):
        cv2.circle(img, (round(float(out.center_uv[0])), round(float(out.center_uv[1]))), 4, (255, 255, 0), 1)
    return img


# --- running the node ---------------------------------------------------------------------------------------------

def _link_factory(cfg, *, url, clock=None, pump=None, sim_time: bool = False):
    """The flight's gimbal link on the node's clock: under sim time the autopilot's boot time is the
    simulator's clock (no offset to estimate); on a drone ``mavlink.estimate_clock_offset`` maps it."""
    from microinspect.fly.runner import FlyMavlinkLink

    m = cfg.mavlink
    link = FlyMavlinkLink(url, baud=m.baud, source_system=m.source_system, source_component=m.source_component,
                          target_system=m.target_system, target_component=m.target_component,
                          gimbal_device_id=m.gimbal_device_id, claim_with=m.claim_with, clock=clock,
                          estimate_clock_offset=m.estimate_clock_offset and not sim_time, **dict(m.options))
    try:
        link.connect(timeout_s=m.connect_timeout_s, pump=pump)
        link.take_control(pump=pump)
    except BaseException:
        link.close(neutral=False)
        raise
    return link


def with_scene_tuning(cfg: Ros2NodeConfig) -> Ros2NodeConfig:
    """The configuration with a simulated scene's tuning written into the components' params, as ``run`` and ``fly
    --dry-run`` tune them (:func:`~microinspect.perception.presets.tuned_for_scene`)."""
    from microinspect.sim.scenes import build_scene

    scene = build_scene(cfg.scene, np.random.default_rng(0))  # only its colour and depth ranges are read
    return cfg.model_copy(update={"pipeline": tuned_for_scene(cfg.pipeline, scene)})


PUBLISHER_WAIT_S = 2.0  # how long the readiness waits to discover the camera topics' publishers (wall seconds)


def prepare(node: MicroinspectNode):
    """The rig of the node: calibration, components, the topic frame source, the gimbal link (checked as ``fly``
    checks them). Returns (Rig, Readiness); raises NotReadyError on a failed check."""
    from microinspect.fly.readiness import (
        NotReadyError,
        Readiness,
        Rig,
        check_components,
        check_gimbal,
    )
    from microinspect.io.calibration_file import load_calibration
    from microinspect.ros2.source import RosFrameSource

    cfg = node.cfg
    ready = Readiness()
    if not cfg.calibration:
        raise ConfigError("calibration: no calibration file given; set it in --config or with "
                          "'--ros-args -p calibration:=PATH' (microinspect ros2 sim --calibration-out writes the "
                          "simulator's)")
    model, _ = load_calibration(cfg.calibration)
    ready.add("calibration", True, f"{Path(cfg.calibration).name}: K_nav {model.K_nav.width}x{model.K_nav.height}, "
                                   f"K_ins {model.K_ins.width}x{model.K_ins.height}")
    if cfg.scene:
        cfg = node.cfg = with_scene_tuning(cfg)
        node._scene_tuned = True
    comps = check_components(ready, cfg)
    source = RosFrameSource(node.now_s, model.K_nav, model.K_ins, max_sync_skew_s=cfg.max_sync_skew_s,
                            stale_after_s=cfg.stale_after_s, capture_timeout_s=cfg.capture_timeout_s,
                            on_pair=node.on_pair, on_skipped=node.on_skipped,
                            on_capture_request=node.request_capture,
                            nav_input=cfg.nav_input, depth_range_m=cfg.pipeline.depth_range_m,
                            clock_stall_s=CLOCK_STALL_S if node.sim_time else None)
    node.subscribe_cameras(source)
    t = cfg.topics
    nav = (f"{t.nav_left}, {t.nav_right} (stereo: depth by StereoDepth)" if cfg.nav_input == "stereo"
           else f"{t.nav_rgb}, {t.nav_depth}")
    ins = f"{t.ins_image}{'/compressed' if t.ins_compressed else ''}"
    ready.add("camera topics", True, f"{nav}, {ins} ({cfg.qos})")
    row = len(ready.rows) - 1
    link = None
    if ready.ok:
        sim_time = node.sim_time
        link = check_gimbal(ready, cfg, url=cfg.mavlink.url, clock=node.now_s,
                            link_factory=lambda c, url, clock, pump: _link_factory(c, url=url, clock=clock,
                                                                                    pump=pump, sim_time=sim_time))
    # Subscribed is all the row can say ok to (a camera driver may start later); the table says which topics no
    # one publishes yet, after the gimbal's wait has given discovery its time.
    topics = [t.nav_left, t.nav_right] if cfg.nav_input == "stereo" else [t.nav_rgb, t.nav_depth]
    deadline = time.monotonic() + PUBLISHER_WAIT_S  # discovery of a running camera takes a moment
    while True:
        quiet = [x for x in (*topics, ins) if node.count_publishers(x) == 0]
        if not quiet or time.monotonic() >= deadline:
            break
        time.sleep(0.05)
    if quiet:
        r = ready.rows[row]
        which = "any of them" if len(quiet) == len(topics) + 1 else ", ".join(quiet)
        ready.rows[row] = dataclasses.replace(r, detail=f"{r.detail}; no publisher yet on {which} (the sweep waits "
                                                        "for their frames)")
    if not ready.ok:
        source.close()
        if link is not None:
            link.close(neutral=False)
        raise NotReadyError(ready)
    rig = Rig(source=source, link=link, model=model, segmentor=comps["segmentor"], tracker=comps["tracker"],
              detector=comps["detector"], config=cfg)
    node.publish_transforms(model)
    return rig, ready


def run_node(cfg: Ros2NodeConfig | None, ros_args: list[str] | None = None, echo=None) -> dict:
    """Start rclpy, run the node until its inspections are done (``max_inspections``) or Ctrl-C / SIGTERM, and
    shut everything down. Returns the session summary of :meth:`FlyRunner.run`.

    Raises:
        ConfigError: a bad parameter (the field named); NotReadyError: a readiness check failed.
    """
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    use_shm_profile()
    context = rclpy.Context()
    rclpy.init(args=["microinspect", "--ros-args", *(ros_args or [])], context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    node = executor = thread = None
    tmp = None
    try:
        node = MicroinspectNode(cfg, context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        thread = threading.Thread(target=_spin, args=(executor, context), name="rclpy", daemon=True)
        thread.start()
        _check_out_dir(node.cfg)  # before the rig takes the gimbal: an error after it left control taken
        rig, ready = prepare(node)
        (echo or (lambda s: None))(ready.table())
        out_dir = node.cfg.out_dir
        if out_dir is None:
            tmp = tempfile.TemporaryDirectory(prefix="microinspect-ros2-")
            out_dir = tmp.name
        runner = RosRunner(node.cfg, rig, out_dir, node, triggers=[node.trigger], auto_start=node.cfg.auto_start,
                           max_inspections=node.cfg.max_inspections, echo=echo, idle_sleep_s=0.005)
        node.runner = runner
        node.publish_status(event="ready")
        summary = runner.run()
        node.publish_status(event=f"stopped: {summary['stopped']}")
        node.wait_for_delivery(ACK_WAIT_S)
        return summary
    finally:
        if tmp is not None:
            tmp.cleanup()
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)
        if thread is not None:
            thread.join(timeout=2.0)


def _check_out_dir(cfg: Ros2NodeConfig) -> None:
    """``out_dir`` can be made and written, and is given when ``record`` is on (the bag goes there)."""
    from microinspect.io.run_folder import check_dir_creatable

    if cfg.record and cfg.out_dir is None:
        raise ConfigError("record: true needs out_dir (the bag goes to OUT/flight.mcap)")
    if cfg.out_dir is not None:
        check_dir_creatable(cfg.out_dir, option="out_dir")


def _spin(executor, context) -> None:
    try:
        while context.ok():
            executor.spin_once(timeout_sec=0.05)
    except Exception as e:  # noqa: BLE001 - the context went away at shutdown
        if context.ok():
            log.error("rclpy executor: %s", e)


__all__ = ["MicroinspectNode", "RosRunner", "ServiceTrigger", "prepare", "run_node", "transform_msg"]
