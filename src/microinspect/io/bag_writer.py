"""The rosbag2 writer: :class:`BagRecorder` and the ROS 2 messages it builds from our values.

A :class:`~microinspect.interfaces.Recorder` in the topic schema of :mod:`microinspect.io.topics`
(``write(topic, stamp_s, value)``: NavFrame -> image + depth, GimbalState -> G_R_Gt quaternion + rate, capture
records -> JSON, ...), MCAP storage by default. What the writer shares with the reader is in
:mod:`microinspect.io.bag`; the reader is :mod:`microinspect.io.bag_reader`.
"""

from __future__ import annotations

import logging
import math
import shutil
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry import frames
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.pointing import GimbalAngles
from microinspect.interfaces import GimbalState, InspectionFrame, NavFrame, VehicleAttitude
from microinspect.io import topics as T
from microinspect.io.bag import BAG_VERSION, STORAGES, _finite_pair, _rosbags_typestore, _stamp_ns

log = logging.getLogger(__name__)


def _looks_like_bag(p: Path) -> bool:
    if not p.is_dir():
        return False
    entries = list(p.iterdir())
    if not entries:
        return True
    if (p / "metadata.yaml").is_file():
        return True
    # An aborted recording has its storage file and no metadata yet.
    return all(e.is_file() and e.suffix in (".mcap", ".db3", ".yaml", ".zstd", ".db3-shm", ".db3-wal") for e in entries)


class BagRecorder:
    """A rosbag2 recorder in the topic schema (:mod:`microinspect.io.topics`); a ``Recorder``.

    ``write(topic, stamp_s, value)`` converts by topic (the value types each topic takes are in
    :meth:`write`). ``header.stamp`` and the bag's log time are both ``stamp_s``. The camera intrinsics are
    written once, at the first message's stamp, with transient-local (latched) QoS, and again when a different
    one is written to the camera_info topic. Topics appear in the bag when first written.

    Use it as a context manager: the bag is closed (metadata and index written) also when the block raises, so
    the recording up to a crash stays readable.

    Args:
        path: the rosbag2 directory to create.
        storage: "mcap" (default: Foxglove and the ROS 2 tools open it) or "sqlite3".
        nav_intrinsics, ins_intrinsics: the cameras, for /nav/camera_info and /ins/camera_info.
        overwrite: replace an existing bag at ``path`` (a directory that is not a bag is never deleted).
        ins_compression: None (raw rgb8 on /ins/image) or "png" (lossless CompressedImage on
            /ins/image/compressed).
        compress: zstd-compress the MCAP chunks (lossless; the default for MCAP: rosbags, the ``mcap`` library,
            Foxglove and the ROS 2 tools read it); None: on for MCAP, off for sqlite3.
        model: the calibration (a ``KinematicModel``): with it the bag also carries /tf_static (the fixed
            frames) and /tf (the vehicle attitude and the inspection camera, with each attitude and report).
        capture_images: a capture record (alone or in a step) with an image also writes that image on the
            inspection image topic at the record's stamp, unless the same image array was just written there.
        custom_data: extra ``key: value`` strings for the bag's metadata.yaml.

    Raises:
        InputError: ``path`` exists (and ``overwrite`` is false, or it is not a bag), an unknown storage, or
            options that do not go together.
    """

    def __init__(self, path, *, storage: str = "mcap", nav_intrinsics: Intrinsics | None = None,
                 ins_intrinsics: Intrinsics | None = None, overwrite: bool = False,
                 ins_compression: str | None = None, compress: bool | None = None, capture_images: bool = True,
                 custom_data: dict[str, str] | None = None, model=None):
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        if storage not in STORAGES:
            raise InputError(f"storage: expected one of {STORAGES}, got {storage!r}")
        if ins_compression not in (None, "png"):
            raise InputError(f"ins_compression: expected None (raw rgb8) or 'png', got {ins_compression!r}")
        if compress and storage != "mcap":
            raise InputError("compress: chunk compression is an MCAP feature; use storage='mcap' or compress=False")
        if compress is None:
            compress = storage == "mcap"
        self.compress = bool(compress)
        self.model = model
        for name, cam in (("nav_intrinsics", nav_intrinsics), ("ins_intrinsics", ins_intrinsics)):
            if cam is not None and not isinstance(cam, Intrinsics):
                raise InputError(f"{name}: expected Intrinsics or None, got {type(cam).__name__}")
        p = Path(path)
        if p.exists():
            if not overwrite:
                raise InputError(f"{p} exists; a recording is never overwritten silently: choose another path or "
                                 "pass overwrite=True")
            if not _looks_like_bag(p):
                raise InputError(f"{p} exists and is not a rosbag2 directory; refusing to delete it even with "
                                 "overwrite=True: choose another path")
            shutil.rmtree(p)
        if not p.parent.is_dir():
            p.parent.mkdir(parents=True, exist_ok=True)
        self.path = p
        self.storage = storage
        self.ins_compression = ins_compression
        self.capture_images = bool(capture_images)
        self._ts = _rosbags_typestore()
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._writer = Writer(p, version=BAG_VERSION, storage_plugin=plugin)
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.set_custom_data(T.META_SCHEMA, str(T.SCHEMA_VERSION))
        for k, v in (custom_data or {}).items():
            self._writer.set_custom_data(str(k), str(v))
        self._writer.open()
        self._lock = threading.RLock()
        self._conns: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self._intrinsics = {T.NAV_CAMERA_INFO.name: nav_intrinsics, T.INS_CAMERA_INFO.name: ins_intrinsics}
        self._info_written: dict[str, Intrinsics] = {}
        self._started = False
        self._closed = False
        self._last_ins_array: np.ndarray | None = None
        self._size_warned: set[str] = set()
        self._handlers: dict[str, Callable[[int, Any, str], None]] = {
            T.NAV_IMAGE.name: self._w_nav_image,
            T.NAV_DEPTH.name: self._w_nav_depth,
            T.NAV_CAMERA_INFO.name: self._w_camera_info,
            T.INS_CAMERA_INFO.name: self._w_camera_info,
            T.INS_IMAGE.name: self._w_ins_image,
            T.INS_IMAGE_COMPRESSED.name: self._w_ins_image,
            T.GIMBAL_SETPOINT.name: self._w_setpoint,
            T.GIMBAL_SETPOINT_HORIZON.name: self._w_setpoint_horizon,
            T.GIMBAL_REPORT.name: self._w_report,
            T.GIMBAL_REPORT_BODY.name: self._w_report_body,
            T.GIMBAL_RATE.name: self._w_rate,
            T.VEHICLE_HEADING_RATE.name: self._w_heading_rate,
            T.VEHICLE_ATTITUDE.name: self._w_attitude,
            T.PIPELINE_WINDOWS.name: self._w_windows,
            T.PIPELINE_EVENTS.name: self._w_events,
            T.PIPELINE_CAPTURES.name: self._w_capture,
            T.PIPELINE_STEPS.name: self._w_step,
            T.SIM_TRUTH.name: self._w_json,
        }

    # --- the Recorder protocol -----------------------------------------------------------------------------
    def write(self, topic: str, stamp_s: float, value) -> None:
        """Write ``value`` on ``topic`` at ``stamp_s`` (robot clock, seconds).

        What each topic takes:

        ====================================  ==========================================================================
        /nav/image                            ``NavFrame`` (writes /nav/depth too) or an (H, W, 3) uint8 RGB array
        /nav/depth                            (H, W) depth in metres (float), or a ``NavFrame`` (its depth only)
        /ins/image, /ins/image/compressed     ``InspectionFrame`` or an (H, W, 3) uint8 RGB array (compressed to PNG
                                              on the second, or on the first when the recorder compresses)
        /nav/camera_info, /ins/camera_info    ``Intrinsics`` (written only when it differs from the last one)
        /gimbal/setpoint                      ``GimbalAngles``, (pan_rad, tilt_rad), or a link's ``Setpoint`` (whose
                                              horizon-relative setpoint, when sent, goes to /gimbal/setpoint_horizon)
        /gimbal/setpoint_horizon              (pitch_rad, yaw_rad) or a ``Setpoint``
        /gimbal/report                        ``GimbalReport`` (vehicle- or earth-frame yaw), or a ``GimbalState``
                                              that carries the horizon-relative ``quat_wxyz_V``
        /gimbal/report_body                   ``GimbalState`` (writes /gimbal/angular_velocity too when it is finite)
                                              or a (3, 3) ``G_R_Gt``
        /gimbal/angular_velocity              (3,) rad/s
        /vehicle/attitude                     ``VehicleAttitude``
        /pipeline/windows                     ``WindowSet``, windows, sweep tasks, or a dict
        /pipeline/events                      ``Event``, a list of them, or a dict
        /pipeline/captures                    ``CaptureRecord`` (and its image, see ``capture_images``) or a dict
        /pipeline/steps                       ``StepOutput``: the step, each of its events, its capture
        /sim/truth                            a dict or dataclass
        ====================================  ==========================================================================

        Raises:
            InputError: an unknown topic (the message lists the schema), a value the topic does not take, a bad
                stamp, or a closed recorder.
        """
        if not isinstance(topic, str) or topic not in self._handlers:
            raise InputError(f"topic {topic!r} is not in the recording schema; topics are: "
                             f"{', '.join(self._handlers)}")
        ns = _stamp_ns(stamp_s)
        with self._lock:
            if self._closed:
                raise InputError(f"the recorder for {self.path} is closed; open a new one to record more")
            if not self._started:
                self._started = True
                self.first_ns = ns
                for info_topic, cam in self._intrinsics.items():
                    if cam is not None:
                        self._w_camera_info(ns, cam, info_topic)
                if self.model is not None:
                    from microinspect.geometry.transforms import RigidTransform

                    self._send(T.TF_STATIC, ns, self._tf_msg(ns, [
                        (T.FRAME_BODY, T.FRAME_GIMBAL_BASE, RigidTransform.identity()),
                        (T.FRAME_GIMBAL_BASE, T.FRAME_NAV, self.model.G_T_N)]))
            self.last_ns = max(ns, getattr(self, "last_ns", ns))
            self._handlers[topic](ns, value, topic)

    def close(self) -> None:
        """Write the metadata and the index and close the bag; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.close()
            except BaseException:
                try:
                    self._writer.abort()
                finally:
                    raise

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        # Close properly even when the block raised: the recording up to a crash is what one needs to debug it.
        self.close()
        return False

    # --- plumbing ------------------------------------------------------------------------------------------
    def _send(self, topic: T.Topic, ns: int, msg) -> None:
        conn = self._conns.get(topic.name)
        if conn is None:
            qos = [_latched_qos()] if topic.latched else []
            conn = self._writer.add_connection(topic.name, topic.msgtype, typestore=self._ts,
                                               offered_qos_profiles=qos)
            self._conns[topic.name] = conn
        self._writer.write(conn, ns, self._ts.serialize_cdr(msg, topic.msgtype))
        self.counts[topic.name] = self.counts.get(topic.name, 0) + 1

    def _header(self, ns: int, frame_id: str):
        ts = self._ts.types
        sec, nsec = divmod(ns, 1_000_000_000)
        return ts["std_msgs/msg/Header"](stamp=ts["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                         frame_id=frame_id)

    def _image_msg(self, ns: int, frame_id: str, arr: np.ndarray, encoding: str):
        h, w = arr.shape[:2]
        data = np.ascontiguousarray(arr).view(np.uint8).reshape(-1)
        return self._ts.types[T.IMAGE](header=self._header(ns, frame_id), height=h, width=w, encoding=encoding,
                                       is_bigendian=0, step=int(data.size // h), data=data)

    def _quat_msg(self, ns: int, frame_id: str, q_wxyz):
        ts = self._ts.types
        w, x, y, z = (float(v) for v in q_wxyz)
        return ts[T.QUATERNION_STAMPED](header=self._header(ns, frame_id),
                                        quaternion=ts["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))

    def _vec_msg(self, ns: int, frame_id: str, v):
        ts = self._ts.types
        x, y, z = (float(a) for a in v)
        return ts[T.VECTOR3_STAMPED](header=self._header(ns, frame_id),
                                     vector=ts["geometry_msgs/msg/Vector3"](x=x, y=y, z=z))

    def _tf_msg(self, ns: int, links):
        """A TFMessage of (parent frame, child frame, parent_T_child) links, at ``ns``."""
        ts = self._ts.types
        out = []
        for parent, child, X in links:
            R, t = (X.R, X.t) if hasattr(X, "R") else X
            w, x, y, z = (float(v) for v in frames.quat_wxyz_from_rotation(np.asarray(R, float)))
            tx, ty, tz = (float(v) for v in np.asarray(t, float).reshape(3))
            out.append(ts["geometry_msgs/msg/TransformStamped"](
                header=self._header(ns, parent), child_frame_id=child,
                transform=ts["geometry_msgs/msg/Transform"](
                    translation=ts["geometry_msgs/msg/Vector3"](x=tx, y=ty, z=tz),
                    rotation=ts["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))))
        return ts[T.TF_MESSAGE](transforms=out)

    def stats(self) -> dict:
        """What the recording holds so far: bytes on disk, the robot-clock span of its messages, and bytes per
        second of that span (None before two distinct stamps)."""
        size = sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file()) if self.path.exists() else 0
        first, last = getattr(self, "first_ns", None), getattr(self, "last_ns", None)
        span = None if first is None or last is None else (last - first) / 1e9
        return {"path": str(self.path), "bytes": int(size), "seconds": None if span is None else round(span, 3),
                "bytes_per_s": round(size / span) if span else None,
                "compression": "zstd chunks" if self.compress else "none",
                "messages": int(sum(self.counts.values()))}

    def _string_msg(self, text: str):
        return self._ts.types[T.STRING](data=text)

    # --- handlers ------------------------------------------------------------------------------------------
    def _w_nav_image(self, ns: int, value, topic: str) -> None:
        if isinstance(value, NavFrame):
            rgb = _rgb_array(value.rgb, "NavFrame.rgb")
            depth = _depth_array(value.depth_m, "NavFrame.depth_m")
            if depth.shape != rgb.shape[:2]:
                raise InputError(f"NavFrame: depth {depth.shape} must be registered to the image {rgb.shape[:2]} "
                                 "(same size)")
            self._check_size(T.NAV_CAMERA_INFO.name, rgb.shape)
            self._send(T.NAV_IMAGE, ns, self._image_msg(ns, T.NAV_IMAGE.frame_id, rgb, "rgb8"))
            self._send(T.NAV_DEPTH, ns, self._image_msg(ns, T.NAV_DEPTH.frame_id, depth, "32FC1"))
            return
        rgb = _rgb_array(value, f"{topic} value")
        self._check_size(T.NAV_CAMERA_INFO.name, rgb.shape)
        self._send(T.NAV_IMAGE, ns, self._image_msg(ns, T.NAV_IMAGE.frame_id, rgb, "rgb8"))

    def _w_nav_depth(self, ns: int, value, topic: str) -> None:
        depth = _depth_array(value.depth_m if isinstance(value, NavFrame) else value, f"{topic} value")
        self._send(T.NAV_DEPTH, ns, self._image_msg(ns, T.NAV_DEPTH.frame_id, depth, "32FC1"))

    def _w_ins_image(self, ns: int, value, topic: str) -> None:
        rgb = _rgb_array(value.rgb if isinstance(value, InspectionFrame) else value, f"{topic} value")
        self._check_size(T.INS_CAMERA_INFO.name, rgb.shape)
        self._last_ins_array = value.rgb if isinstance(value, InspectionFrame) else value
        if topic == T.INS_IMAGE_COMPRESSED.name or self.ins_compression == "png":
            import cv2

            ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
            if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
                raise InputError("the inspection image could not be encoded as PNG")
            msg = self._ts.types[T.COMPRESSED_IMAGE](header=self._header(ns, T.INS_IMAGE_COMPRESSED.frame_id),
                                                     format="rgb8; png compressed bgr8",
                                                     data=np.frombuffer(buf.tobytes(), dtype=np.uint8))
            self._send(T.INS_IMAGE_COMPRESSED, ns, msg)
        else:
            self._send(T.INS_IMAGE, ns, self._image_msg(ns, T.INS_IMAGE.frame_id, rgb, "rgb8"))

    def _w_camera_info(self, ns: int, value, topic: str) -> None:
        if not isinstance(value, Intrinsics):
            raise InputError(f"{topic}: expected Intrinsics, got {type(value).__name__}")
        self._intrinsics[topic] = value
        if self._info_written.get(topic) == value:
            return
        t = T.BY_NAME[topic]
        self._send(t, ns, _camera_info_msg(self._ts, self._header(ns, t.frame_id), value))
        self._info_written[topic] = value

    def _check_size(self, info_topic: str, shape) -> None:
        cam = self._intrinsics.get(info_topic)
        if cam is not None and (shape[1], shape[0]) != (cam.width, cam.height) and info_topic not in self._size_warned:
            self._size_warned.add(info_topic)
            log.warning("%s: image is %dx%d but the camera_info says %dx%d", info_topic, shape[1], shape[0],
                        cam.width, cam.height)

    def _w_setpoint(self, ns: int, value, topic: str) -> None:
        horizon = None
        if isinstance(value, GimbalAngles):
            pan, tilt = value.pan_rad, value.tilt_rad
        elif hasattr(value, "pan_rad") and hasattr(value, "tilt_rad"):  # a link's Setpoint
            pan, tilt = value.pan_rad, value.tilt_rad
            p, y = getattr(value, "pitch_rad", math.nan), getattr(value, "yaw_rad", math.nan)
            if getattr(value, "sent", False) and math.isfinite(p) and math.isfinite(y):
                horizon = (p, y)
        else:
            pan, tilt = _pair(value, topic, "(pan_rad, tilt_rad)")
        pan, tilt = _finite_pair(pan, tilt, topic)
        self._send(T.GIMBAL_SETPOINT, ns, self._vec_msg(ns, T.GIMBAL_SETPOINT.frame_id, (0.0, tilt, pan)))
        if horizon is not None:
            self._send(T.GIMBAL_SETPOINT_HORIZON, ns,
                       self._vec_msg(ns, T.GIMBAL_SETPOINT_HORIZON.frame_id, (0.0, horizon[0], horizon[1])))

    def _w_setpoint_horizon(self, ns: int, value, topic: str) -> None:
        if hasattr(value, "pitch_rad") and hasattr(value, "yaw_rad"):
            p, y = value.pitch_rad, value.yaw_rad
        else:
            p, y = _pair(value, topic, "(pitch_rad, yaw_rad)")
        p, y = _finite_pair(p, y, topic)
        self._send(T.GIMBAL_SETPOINT_HORIZON, ns, self._vec_msg(ns, T.GIMBAL_SETPOINT_HORIZON.frame_id, (0.0, p, y)))

    def _w_report(self, ns: int, value, topic: str) -> None:
        if isinstance(value, GimbalState):
            q = value.quat_wxyz_V
            if q is None:
                raise InputError(f"{topic}: this GimbalState carries no horizon-relative report (quat_wxyz_V);"
                                 f" write it on {T.GIMBAL_REPORT_BODY.name} instead")
            frame_id = T.FRAME_HEADING
        elif hasattr(value, "quat_wxyz") and hasattr(value, "yaw_frame"):  # a GimbalReport
            q = value.quat_wxyz
            frame_id = T.FRAME_NED if value.yaw_frame == "earth" else T.FRAME_HEADING
        else:
            raise InputError(f"{topic}: expected a GimbalReport or a GimbalState, got {type(value).__name__}")
        self._send(T.GIMBAL_REPORT, ns, self._quat_msg(ns, frame_id, frames.normalized_quat_wxyz(q)))

    def _w_report_body(self, ns: int, value, topic: str) -> None:
        rate = None
        if isinstance(value, GimbalState):
            R = value.G_R_Gt
            rate = np.asarray(value.angular_velocity_rad_s, dtype=float).reshape(-1)
        else:
            R = value
        R = np.asarray(R, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise InputError(f"{topic}: expected a GimbalState or a finite (3, 3) G_R_Gt, got shape {R.shape}")
        self._send(T.GIMBAL_REPORT_BODY, ns,
                   self._quat_msg(ns, T.GIMBAL_REPORT_BODY.frame_id, frames.quat_wxyz_from_rotation(R)))
        if self.model is not None:
            self._send(T.TF, ns, self._tf_msg(ns, [(T.FRAME_GIMBAL_BASE, T.FRAME_INS, self.model.I_T_G(R).inverse())]))
        if rate is not None and rate.shape == (3,) and np.all(np.isfinite(rate)):
            self._send(T.GIMBAL_RATE, ns, self._vec_msg(ns, T.GIMBAL_RATE.frame_id, rate))
        hr = float((value.raw or {}).get("heading_rate_rad_s", math.nan)) if isinstance(value, GimbalState) else math.nan
        if math.isfinite(hr):
            self._send(T.VEHICLE_HEADING_RATE, ns, self._vec_msg(ns, T.VEHICLE_HEADING_RATE.frame_id, (0.0, 0.0, hr)))

    def _w_heading_rate(self, ns: int, value, topic: str) -> None:
        hr = float(value)
        if not math.isfinite(hr):
            raise InputError(f"{topic}: expected a finite heading rate in rad/s, got {value!r}")
        self._send(T.VEHICLE_HEADING_RATE, ns, self._vec_msg(ns, T.VEHICLE_HEADING_RATE.frame_id, (0.0, 0.0, hr)))

    def _w_rate(self, ns: int, value, topic: str) -> None:
        w = np.asarray(value, dtype=float).reshape(-1)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise InputError(f"{topic}: expected 3 finite angular rates in rad/s, got {np.asarray(value).tolist()}")
        self._send(T.GIMBAL_RATE, ns, self._vec_msg(ns, T.GIMBAL_RATE.frame_id, w))

    def _w_attitude(self, ns: int, value, topic: str) -> None:
        if not isinstance(value, VehicleAttitude):
            raise InputError(f"{topic}: expected a VehicleAttitude, got {type(value).__name__}")
        q = quat_wxyz_from_euler_zyx(value.roll_rad, value.pitch_rad, value.yaw_rad)
        self._send(T.VEHICLE_ATTITUDE, ns, self._quat_msg(ns, T.VEHICLE_ATTITUDE.frame_id, q))
        if self.model is not None:
            zero = np.zeros(3)
            cy, sy = math.cos(value.yaw_rad), math.sin(value.yaw_rad)
            self._send(T.TF, ns, self._tf_msg(ns, [
                (T.FRAME_NED, T.FRAME_BODY, (frames.rotation_from_quat_wxyz(q), zero)),
                (T.FRAME_NED, T.FRAME_HEADING, (np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]), zero))]))

    def _w_windows(self, ns: int, value, topic: str) -> None:
        self._send(T.PIPELINE_WINDOWS, ns, self._string_msg(T.dumps(T.windows_json(value))))

    def _w_events(self, ns: int, value, topic: str) -> None:
        events = value if isinstance(value, (list, tuple)) else [value]
        for ev in events:
            self._send(T.PIPELINE_EVENTS, ns, self._string_msg(T.dumps(T.event_json(ev))))

    def _w_capture(self, ns: int, value, topic: str) -> None:
        self._send(T.PIPELINE_CAPTURES, ns, self._string_msg(T.dumps(T.capture_json(value))))
        img = getattr(value, "image", None)
        if self.capture_images and isinstance(img, np.ndarray) and img is not self._last_ins_array:
            self._w_ins_image(ns, img, T.INS_IMAGE.name)

    def _w_step(self, ns: int, value, topic: str) -> None:
        if not all(hasattr(value, k) for k in ("phase", "events", "captures")):
            raise InputError(f"{topic}: expected a StepOutput, got {type(value).__name__}")
        self._send(T.PIPELINE_STEPS, ns, self._string_msg(T.dumps(T.step_json(value))))
        if value.events:
            self._w_events(ns, list(value.events), T.PIPELINE_EVENTS.name)
        for rec in value.captures:  # every capture of the frame
            self._w_capture(ns, rec, T.PIPELINE_CAPTURES.name)

    def _w_json(self, ns: int, value, topic: str) -> None:
        self._send(T.BY_NAME[topic], ns, self._string_msg(T.dumps(value)))


def _latched_qos():
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, zero, zero,
               QosLiveliness.AUTOMATIC, zero, False)


def _camera_info_msg(ts, header, cam: Intrinsics):
    dist = list(cam.dist) if cam.dist else [0.0] * 5
    if len(dist) == 4:
        dist.append(0.0)  # ROS plumb_bob has five coefficients; k3 = 0 is OpenCV's four-coefficient model
    model = "plumb_bob" if len(dist) == 5 else "rational_polynomial"
    K = cam.K
    P = np.hstack([K, np.zeros((3, 1))])
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return ts.types[T.CAMERA_INFO](
        header=header, height=int(cam.height), width=int(cam.width), distortion_model=model,
        d=np.asarray(dist, dtype=np.float64), k=K.reshape(-1).astype(np.float64),
        r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0, binning_y=0, roi=roi)


def quat_wxyz_from_euler_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """The (w, x, y, z) quaternion (4,) of ``Rz(yaw) Ry(pitch) Rx(roll)`` (MAVLink ATTITUDE's Euler order)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    q = np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])
    return -q if q[0] < 0 else q


def _rgb_array(value, what: str) -> np.ndarray:
    a = np.asarray(value)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8 or a.shape[0] == 0 or a.shape[1] == 0:
        raise InputError(f"{what}: expected an (H, W, 3) uint8 RGB image, got {a.dtype} {a.shape}")
    return a


def _depth_array(value, what: str) -> np.ndarray:
    a = np.asarray(value)
    if a.ndim != 2 or a.dtype.kind != "f" or a.size == 0:
        raise InputError(f"{what}: expected an (H, W) float depth in metres, got {a.dtype} {a.shape}")
    d = np.array(a, dtype="<f4", copy=True)
    # REP 118: invalid is NaN (+-inf for too far / too near). Finite depths <= 0 mean invalid in NavFrame.
    with np.errstate(invalid="ignore"):
        d[np.isfinite(d) & (d <= 0)] = np.nan
    return d


def _pair(value, topic: str, what: str) -> tuple[float, float]:
    try:
        a, b = value
        return float(a), float(b)
    except (TypeError, ValueError):
        raise InputError(f"{topic}: expected {what} in radians, got {value!r}") from None
