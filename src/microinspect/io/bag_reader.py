"""The rosbag2 reader: :class:`BagSource`, a recorded flight as a :class:`~microinspect.interfaces.FrameSource`.

Navigation frames in stamp order (image and depth paired by stamp), the inspection frame nearest to the current
navigation frame, the camera intrinsics, and the recorded gimbal, attitude and pipeline streams; the bag is
indexed in one pass when opened. Topic names are options, so a bag recorded on a drone with its own names works
too. The messages are decoded by :mod:`microinspect.io.bag_decode`; :meth:`BagSource.replay_link` gives the
:class:`~microinspect.io.replay_link.ReplayGimbalLink` over the bag.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from microinspect.errors import CalibrationError, InputError
from microinspect.geometry import frames
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.pointing import GimbalAngles
from microinspect.interfaces import GimbalState, InspectionFrame, NavFrame, VehicleAttitude
from microinspect.io import topics as T
from microinspect.io.bag import Stamped, _ns_to_s, _rosbags_typestore, _stamp_ns, _topic_list
from microinspect.io.bag_decode import _decode_depth, _decode_rgb, _header_stamp_ns, _intrinsics_from_msg

if TYPE_CHECKING:
    from microinspect.io.replay_link import ReplayGimbalLink

log = logging.getLogger(__name__)


class CameraInfos(NamedTuple):
    """The two cameras' intrinsics from a bag (None where the bag has no camera_info)."""

    nav: Intrinsics | None
    ins: Intrinsics | None


NAV_TYPES = (T.IMAGE, T.COMPRESSED_IMAGE)
DEPTH_TYPES = (T.IMAGE,)
ROTATION_TYPES = (T.QUATERNION_STAMPED, T.VECTOR3_STAMPED)
ATTITUDE_TYPES = (T.QUATERNION_STAMPED, "geometry_msgs/msg/PoseStamped", "sensor_msgs/msg/Imu")


@dataclass(frozen=True)
class _Entry:
    """One indexed message: its stamp, and how to find it again (connection id, log time, duplicate index)."""

    stamp_ns: int
    key: tuple[int, int, int]


def bag_custom_data(path) -> dict[str, str]:
    """The ``custom_data`` of a rosbag2's ``metadata.yaml`` ({} when there is none); a bag that microinspect wrote
    with another topic schema is refused (:func:`microinspect.io.topics.check_schema_version`)."""
    from pathlib import Path

    import yaml

    from microinspect.io.ros_messages import bag_directory
    from microinspect.io.text import read_text

    try:
        d = bag_directory(path)
    except CalibrationError as e:  # the sample reader's error: here it is an input problem
        raise InputError(str(e)) from None
    meta = Path(d) / "metadata.yaml"
    if not meta.is_file():
        return {}
    try:
        doc = yaml.safe_load(read_text(meta, "bag metadata", InputError)) or {}
    except yaml.YAMLError as e:
        raise InputError(f"{meta}: damaged bag metadata, not valid YAML ({str(e).splitlines()[0]}); rebuild it "
                         "with 'ros2 bag reindex' or use another recording") from None
    if not isinstance(doc, dict):
        raise InputError(f"{meta}: damaged bag metadata (not a mapping); rebuild it with 'ros2 bag reindex'")
    custom = dict((doc.get("rosbag2_bagfile_information") or {}).get("custom_data") or {})
    T.check_schema_version(custom, path)
    return custom


class BagSource:
    """A recorded flight as a ``FrameSource``, with its gimbal, attitude and pipeline streams.

    Navigation frames come in stamp order: each navigation image is paired with the depth image whose stamp is
    nearest, if within ``slop_s`` (the same depth may serve two images); images without one are skipped and
    counted (:attr:`unpaired_images`). :meth:`capture_inspection` gives the inspection image nearest to the current
    navigation frame's stamp (in a recorded flight, the frame actually captured then), or None when there is none
    within ``ins_max_dt_s``.

    Opening indexes the bag in one pass (image stamps are read from the message headers without decoding the
    images; the small streams are loaded). Images are decoded when delivered.

    Args:
        path: the rosbag2 directory (or a .mcap/.db3 file in it).
        nav_topic, depth_topic: the navigation colour and depth topics (required). Colour: Image (any encoding
            the calibration reader takes) or CompressedImage; depth: Image 32FC1 (metres) or 16UC1 (millimetres),
            registered to the colour image.
        ins_topic: the inspection image topic; default /ins/image, else /ins/image/compressed when the bag has it.
        nav_info_topic, ins_info_topic: sensor_msgs/msg/CameraInfo topics.
        body_topic: body-relative gimbal attitude G_R_Gt (QuaternionStamped).
        report_topic: gimbal attitude as reported (QuaternionStamped or Vector3Stamped x=roll, y=pitch, z=yaw),
            relative to ``gimbal_reference``; used when the bag has no body topic (with ``attitude_topic``).
        rate_topic: gimbal angular velocity (Vector3Stamped, rad/s).
        attitude_topic: vehicle attitude (QuaternionStamped, PoseStamped or Imu; ``vehicle_frame`` says how).
        setpoint_topic, windows_topic, events_topic, captures_topic, steps_topic, truth_topic: recorded pipeline
            streams (schema names by default).
        nav_intrinsics, ins_intrinsics: use these instead of the bag's camera_info.
        slop_s: largest stamp difference (s) between a navigation image and its depth.
        ins_max_dt_s: largest stamp difference (s) between the current navigation frame and the inspection frame
            :meth:`capture_inspection` returns.
        gimbal_reference: what ``report_topic`` is relative to when its frame_id does not say: "horizon" (V,
            MAVLink), "earth" (NED, needs the vehicle yaw) or "body".
        gimbal_angles_unit: "rad" or "deg", for Vector3Stamped gimbal reports.
        vehicle_frame: "ned" (FRD body in NED, PX4 and this schema) or "enu" (FLU body in ENU, ROS/MAVROS).

    A topic named explicitly must exist; a schema default that the bag lacks just gives nothing. The topic errors
    list the topics the bag has.

    Raises:
        InputError: not a rosbag2, a required or named topic missing or of the wrong type, no navigation image
            with a depth within ``slop_s``.
    """

    def __init__(self, path, *, nav_topic: str = T.NAV_IMAGE.name, depth_topic: str = T.NAV_DEPTH.name,
                 ins_topic: str | None = None, nav_info_topic: str | None = None,
                 ins_info_topic: str | None = None, body_topic: str | None = None, report_topic: str | None = None,
                 rate_topic: str | None = None, attitude_topic: str | None = None,
                 setpoint_topic: str | None = None, windows_topic: str | None = None,
                 events_topic: str | None = None, captures_topic: str | None = None,
                 steps_topic: str | None = None, truth_topic: str | None = None,
                 nav_intrinsics: Intrinsics | None = None, ins_intrinsics: Intrinsics | None = None,
                 slop_s: float = 0.01, ins_max_dt_s: float = 0.5, gimbal_reference: str = "horizon",
                 gimbal_angles_unit: str = "rad", vehicle_frame: str = "ned"):
        from rosbags.highlevel import AnyReader

        from microinspect.io.ros_messages import bag_directory

        for name, v in (("slop_s", slop_s), ("ins_max_dt_s", ins_max_dt_s)):
            if not (isinstance(v, (int, float)) and v >= 0 and not math.isnan(v)):
                raise InputError(f"{name}: expected a number of seconds >= 0, got {v!r}")
        if gimbal_reference not in ("horizon", "earth", "body"):
            raise InputError(f"gimbal_reference: expected horizon, earth or body, got {gimbal_reference!r}")
        if gimbal_angles_unit not in ("rad", "deg"):
            raise InputError(f"gimbal_angles_unit: expected rad or deg, got {gimbal_angles_unit!r}")
        if vehicle_frame not in ("ned", "enu"):
            raise InputError(f"vehicle_frame: expected ned or enu, got {vehicle_frame!r}")
        if nav_topic == depth_topic:
            raise InputError(f"nav_topic and depth_topic are both {nav_topic!r}; name the colour and the depth topic")
        try:
            self.path = bag_directory(path)
        except CalibrationError as e:
            raise InputError(str(e)) from None
        self.slop_s = float(slop_s)
        self.ins_max_dt_s = float(ins_max_dt_s)
        self.gimbal_reference = gimbal_reference
        self.gimbal_angles_unit = gimbal_angles_unit
        self.vehicle_frame = vehicle_frame
        bag_custom_data(self.path)  # a bag of another topic schema is refused before it is read
        try:
            self._reader = AnyReader([self.path], default_typestore=_rosbags_typestore())
            self._reader.open()
        except Exception as e:  # rosbags raises several types for damaged bags
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            if "metadata" in first.lower():
                hint = "a damaged metadata.yaml can be rebuilt with 'ros2 bag reindex'"
            elif "files are missing" in first:
                hint = "a file its metadata.yaml names is not there: copy the whole bag folder"
            else:  # what rosbags says of the storage file itself (an MCAP without its end: never closed)
                hint = ("its storage file is cut short or damaged: a recording whose writer never closed it (killed, "
                        "a full disk) has no index to read it by; use another recording")
            raise InputError(f"cannot open rosbag2 {self.path}: {first} ({hint})") from None
        try:
            self._setup(nav_topic, depth_topic, ins_topic, nav_info_topic, ins_info_topic, body_topic, report_topic,
                        rate_topic, attitude_topic, setpoint_topic, windows_topic, events_topic, captures_topic,
                        steps_topic, truth_topic)
        except BaseException:
            self._reader.close()
            raise
        self._override = {"nav": nav_intrinsics, "ins": ins_intrinsics}
        self._next = 0
        self._stamp_ns: int | None = None
        self._stream: Iterator | None = None
        self._buffer: dict[tuple[int, int, int], bytes] = {}
        self._ins_cache: tuple[int, InspectionFrame] | None = None
        self._checked_shape = False
        self._closed = False
        self.last_reason: str | None = None

    # --- opening ---------------------------------------------------------------------------------------------
    def _setup(self, nav_topic, depth_topic, ins_topic, nav_info_topic, ins_info_topic, body_topic, report_topic,
               rate_topic, attitude_topic, setpoint_topic, windows_topic, events_topic, captures_topic, steps_topic,
               truth_topic) -> None:
        reader = self._reader
        self.topics: dict[str, str] = {name: (info.msgtype or "?") for name, info in reader.topics.items()}
        if ins_topic is None:
            ins_default = T.INS_IMAGE.name if T.INS_IMAGE.name in self.topics else T.INS_IMAGE_COMPRESSED.name
        else:
            ins_default = None
        # role -> (topic, explicit, accepted types, what)
        spec = {
            "nav": (nav_topic, True, NAV_TYPES, "navigation image"),
            "depth": (depth_topic, True, DEPTH_TYPES, "navigation depth"),
            "ins": (ins_topic or ins_default, ins_topic is not None, NAV_TYPES, "inspection image"),
            "nav_info": (nav_info_topic or T.NAV_CAMERA_INFO.name, nav_info_topic is not None, (T.CAMERA_INFO,),
                         "navigation camera_info"),
            "ins_info": (ins_info_topic or T.INS_CAMERA_INFO.name, ins_info_topic is not None, (T.CAMERA_INFO,),
                         "inspection camera_info"),
            "body": (body_topic or T.GIMBAL_REPORT_BODY.name, body_topic is not None, ROTATION_TYPES,
                     "body-relative gimbal attitude"),
            "report": (report_topic or T.GIMBAL_REPORT.name, report_topic is not None, ROTATION_TYPES,
                       "gimbal report"),
            "rate": (rate_topic or T.GIMBAL_RATE.name, rate_topic is not None, (T.VECTOR3_STAMPED,),
                     "gimbal angular velocity"),
            "attitude": (attitude_topic or T.VEHICLE_ATTITUDE.name, attitude_topic is not None, ATTITUDE_TYPES,
                         "vehicle attitude"),
            "heading_rate": (T.VEHICLE_HEADING_RATE.name, False, (T.VECTOR3_STAMPED,), "vehicle heading rate"),
            "setpoint": (setpoint_topic or T.GIMBAL_SETPOINT.name, setpoint_topic is not None, (T.VECTOR3_STAMPED,),
                         "gimbal setpoint"),
            "windows": (windows_topic or T.PIPELINE_WINDOWS.name, windows_topic is not None, (T.STRING,), "windows"),
            "events": (events_topic or T.PIPELINE_EVENTS.name, events_topic is not None, (T.STRING,), "events"),
            "captures": (captures_topic or T.PIPELINE_CAPTURES.name, captures_topic is not None, (T.STRING,),
                         "captures"),
            "steps": (steps_topic or T.PIPELINE_STEPS.name, steps_topic is not None, (T.STRING,), "steps"),
            "truth": (truth_topic or T.SIM_TRUTH.name, truth_topic is not None, (T.STRING,), "simulator truth"),
        }
        missing = [f"{topic} ({what})" for topic, explicit, _, what in spec.values()
                   if explicit and topic not in self.topics]
        if missing:
            raise InputError(f"bag {self.path} has no topic {', '.join(missing)}; it has: {_topic_list(self.topics)}")
        for topic, _, types, what in spec.values():
            if topic in self.topics and self.topics[topic] not in types:
                raise InputError(f"bag {self.path}: topic {topic} ({what}) is {self.topics[topic]}; expected "
                                 f"{' or '.join(types)}")
        self.topic_of = {role: s[0] for role, s in spec.items() if s[0] in self.topics}
        self._conns = {role: [c for c in reader.connections if c.topic == topic]
                       for role, topic in self.topic_of.items()}
        self._conn_by_id = {c.id: c for c in reader.connections}

        index: dict[str, list[_Entry]] = {"nav": [], "depth": [], "ins": []}
        small: dict[str, list[tuple[int, Any]]] = {r: [] for r in self._conns if r not in index}
        role_of = {c.id: role for role, conns in self._conns.items() for c in conns}
        seen: dict[tuple[int, int], int] = {}
        wanted = [c for conns in self._conns.values() for c in conns]
        for conn, log_ns, raw in reader.messages(connections=wanted):
            role = role_of[conn.id]
            if role in index:
                dup = seen.get((conn.id, log_ns), 0)
                seen[(conn.id, log_ns)] = dup + 1
                stamp = _header_stamp_ns(raw, conn.msgtype)
                if stamp is None:
                    stamp = self._msg_stamp_ns(reader.deserialize(raw, conn.msgtype), log_ns)
                index[role].append(_Entry(stamp if stamp > 0 else log_ns, (conn.id, log_ns, dup)))
            else:
                msg = reader.deserialize(raw, conn.msgtype)
                small[role].append((self._msg_stamp_ns(msg, log_ns), (conn.msgtype, msg)))
        for lst in index.values():
            lst.sort(key=lambda e: e.stamp_ns)
        for lst in small.values():
            lst.sort(key=lambda e: e[0])
        self._index = index
        self._small = small
        self._pair()
        self._load_streams()

    @staticmethod
    def _msg_stamp_ns(msg, log_ns: int) -> int:
        header = getattr(msg, "header", None)
        if header is not None:
            t = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
            if t > 0:
                return t
        return int(log_ns)

    def _pair(self) -> None:
        nav, depth = self._index["nav"], self._index["depth"]
        if not nav:
            raise InputError(f"bag {self.path}: the navigation image topic {self.topic_of['nav']} has no messages")
        if not depth:
            raise InputError(f"bag {self.path}: the depth topic {self.topic_of['depth']} has no messages")
        d_t = np.array([e.stamp_ns for e in depth], dtype=np.int64)
        slop_ns = int(round(self.slop_s * 1e9))
        pairs, offsets = [], []
        for e in nav:
            k = int(np.searchsorted(d_t, e.stamp_ns))
            best = min((j for j in (k - 1, k) if 0 <= j < len(d_t)), key=lambda j: abs(int(d_t[j]) - e.stamp_ns))
            off = abs(int(d_t[best]) - e.stamp_ns)
            offsets.append(off)
            if off <= slop_ns:
                pairs.append((e, depth[best]))
        self.unpaired_images = len(nav) - len(pairs)
        if not pairs:
            raise InputError(
                f"bag {self.path}: no navigation image on {self.topic_of['nav']} has a depth image on "
                f"{self.topic_of['depth']} within slop_s = {self.slop_s:g} s (median offset "
                f"{np.median(offsets) * 1e-9:.4f} s); raise slop_s or check the topics")
        if self.unpaired_images:
            log.warning("%s: %d of %d navigation images have no depth within %g s and are skipped", self.path,
                        self.unpaired_images, len(nav), self.slop_s)
        self._pairs = pairs
        self._uses: dict[tuple[int, int, int], int] = {}
        for img, dep in pairs:
            for key in (img.key, dep.key):
                self._uses[key] = self._uses.get(key, 0) + 1
        self._ins_t = np.array([e.stamp_ns for e in self._index["ins"]], dtype=np.int64)

    def _load_streams(self) -> None:
        """Turn the small streams into arrays and values (the gimbal attitudes body-relative)."""
        from scipy.spatial.transform import Rotation

        from microinspect.io.ros_messages import gimbal_rotation_from_msg, vehicle_rotation_from_msg

        def rotations(role):
            t, R, fid = [], [], []
            for ns, (msgtype, msg) in self._small.get(role, []):
                try:
                    R.append(gimbal_rotation_from_msg(msg, msgtype, self.gimbal_angles_unit))
                except ValueError:
                    continue  # a zero quaternion: skip the reading
                t.append(ns)
                fid.append(getattr(msg.header, "frame_id", ""))
            return np.array(t, dtype=np.int64), np.array(R, dtype=float).reshape(-1, 3, 3), fid

        # Vehicle attitude: E_R_B (NED/FRD) -> roll, pitch, yaw.
        t, rpy = [], []
        for ns, (msgtype, msg) in self._small.get("attitude", []):
            try:
                E_R_B = vehicle_rotation_from_msg(msg, msgtype, self.vehicle_frame)
            except ValueError:
                continue
            yaw, pitch, roll = Rotation.from_matrix(E_R_B).as_euler("ZYX")
            t.append(ns)
            rpy.append((roll, pitch, yaw))
        self._att_t = np.array(t, dtype=np.int64)
        self._att_rpy = np.array(rpy, dtype=float).reshape(-1, 3)

        # Gimbal: the body-relative topic when there is one, else the report converted with the attitude.
        b_t, b_R, _ = rotations("body")
        v_q = None
        r_t, r_R, r_fid = rotations("report")
        if len(r_t):
            v_R = []
            keep = []
            for i, (ns, R, fid) in enumerate(zip(r_t, r_R, r_fid)):
                ref = {T.FRAME_HEADING: "horizon", T.FRAME_NED: "earth",
                       T.FRAME_GIMBAL_BASE: "body"}.get(fid, self.gimbal_reference)
                if ref == "earth":
                    a = self._attitude_interp(ns)
                    if a is None:
                        continue
                    R = frames.vehicle_from_earth(R, a[2])
                elif ref == "body":
                    a = self._attitude_interp(ns)
                    if a is None:
                        continue
                    R = frames.horizon_from_body(R, a[0], a[1])
                v_R.append(R)
                keep.append(i)
            r_t = r_t[keep]
            v_R = np.array(v_R, dtype=float).reshape(-1, 3, 3)
            v_q = {int(ns): frames.quat_wxyz_from_rotation(R) for ns, R in zip(r_t, v_R)}
            if not len(b_t):
                t_ok, R_ok = [], []
                for ns, R in zip(r_t, v_R):
                    a = self._attitude_interp(ns)
                    if a is not None:
                        t_ok.append(ns)
                        R_ok.append(frames.body_from_horizon(R, a[0], a[1]))
                b_t, b_R = np.array(t_ok, dtype=np.int64), np.array(R_ok, dtype=float).reshape(-1, 3, 3)
        self._body_t = b_t
        self._body_q = (Rotation.from_matrix(b_R).as_quat(scalar_first=True) if len(b_t)
                        else np.zeros((0, 4)))
        self._body_q[self._body_q[:, 0] < 0] *= -1
        self._report_V = v_q or {}
        # The heading rate the gimbal reported with each state (what the feed-forward's filter read), by stamp.
        self._heading_rate = {int(ns): float(m.vector.z) for ns, (_, m) in self._small.get("heading_rate", [])}

        # Rates: recorded at the body stamps, else estimated from the neighbouring attitudes (NaN at gaps).
        rates = {ns: np.array([m.vector.x, m.vector.y, m.vector.z], dtype=float)
                 for ns, (_, m) in self._small.get("rate", [])}
        w = np.full((len(b_t), 3), np.nan)
        for i, ns in enumerate(b_t):
            r = rates.get(int(ns))
            if r is not None:
                w[i] = r
        self._rate_recorded = np.all(np.isfinite(w), axis=1)
        if len(b_t) >= 2 and not self._rate_recorded.all():
            Rs = Rotation.from_quat(self._body_q, scalar_first=True)
            i0 = np.clip(np.arange(len(b_t)) - 1, 0, len(b_t) - 1)
            i1 = np.clip(np.arange(len(b_t)) + 1, 0, len(b_t) - 1)
            i0[0], i1[-1] = 0, len(b_t) - 1
            dt = (b_t[i1] - b_t[i0]) * 1e-9
            est = (Rs[i1] * Rs[i0].inv()).as_rotvec() / np.where(dt > 0, dt, np.nan)[:, None]
            est[dt > 1.0] = np.nan  # across an outage the difference is no rate
            w = np.where(self._rate_recorded[:, None], w, est)
        self._body_w = w

    def _attitude_interp(self, ns: int, max_gap_ns: int = 500_000_000):
        """(roll, pitch, yaw) at ``ns`` interpolated from the recorded attitude, or None."""
        t = self._att_t
        if not len(t):
            return None
        k = int(np.searchsorted(t, ns))
        if k < len(t) and t[k] == ns:
            return self._att_rpy[k]
        if k == 0 or k == len(t):
            j = 0 if k == 0 else len(t) - 1
            return self._att_rpy[j] if abs(int(t[j]) - ns) <= 100_000_000 else None
        gap = int(t[k] - t[k - 1])
        if gap > max_gap_ns:
            return None
        s = (ns - int(t[k - 1])) / gap
        a0, a1 = self._att_rpy[k - 1], self._att_rpy[k]
        return frames.wrap_angle(a0 + s * frames.wrap_angle(a1 - a0))

    # --- the FrameSource protocol ----------------------------------------------------------------------------
    def __len__(self) -> int:
        """The number of navigation frames (paired image and depth) the bag delivers."""
        return len(self._pairs)

    def __iter__(self) -> Iterator[NavFrame]:
        while (f := self.next_nav()) is not None:
            yield f

    @property
    def current_stamp_s(self) -> float | None:
        """The stamp of the last navigation frame delivered (None before the first)."""
        return None if self._stamp_ns is None else _ns_to_s(self._stamp_ns)

    @property
    def finished(self) -> bool:
        """Every navigation frame of the bag has been delivered."""
        return self._next >= len(self._pairs)

    @property
    def lost_reason(self) -> str | None:
        """A recording has no outages of its own to report (a gap in it is the gimbal link's business)."""
        return None

    def next_nav(self) -> NavFrame | None:
        """The next navigation frame in stamp order, or None at the end of the bag."""
        self._check_open()
        if self._next >= len(self._pairs):
            return None
        img, dep = self._pairs[self._next]
        raws = {}
        for key in (img.key, dep.key):
            raws[key] = self._fetch_streamed(key)
        for key in (img.key, dep.key):
            self._uses[key] -= 1
            if self._uses[key] <= 0:
                self._buffer.pop(key, None)
        c_img = self._conn_by_id[img.key[0]]
        c_dep = self._conn_by_id[dep.key[0]]
        stamp_s = _ns_to_s(img.stamp_ns)
        rgb = _decode_rgb(self._reader.deserialize(raws[img.key], c_img.msgtype), c_img.msgtype,
                          f"{c_img.topic} @ {stamp_s:.3f} s")
        depth = _decode_depth(self._reader.deserialize(raws[dep.key], c_dep.msgtype),
                              f"{c_dep.topic} @ {_ns_to_s(dep.stamp_ns):.3f} s")
        if depth.shape != rgb.shape[:2]:
            raise InputError(f"bag {self.path}: depth {depth.shape[1]}x{depth.shape[0]} on {c_dep.topic} is not "
                             f"registered to the {rgb.shape[1]}x{rgb.shape[0]} image on {c_img.topic}; record the "
                             "depth aligned to the colour image (e.g. RealSense align_depth)")
        if not self._checked_shape:
            self._checked_shape = True
            nav = self.camera_info().nav
            if nav is not None and (nav.width, nav.height) != (rgb.shape[1], rgb.shape[0]):
                log.warning("%s: navigation images are %dx%d but the camera_info says %dx%d", self.path,
                            rgb.shape[1], rgb.shape[0], nav.width, nav.height)
        frame = NavFrame(rgb=rgb, depth_m=depth, stamp_s=stamp_s, seq=self._next)
        self._next += 1
        self._stamp_ns = img.stamp_ns
        return frame

    def _fetch_streamed(self, key) -> bytes:
        """The raw message ``key`` from the navigation stream, reading ahead (and keeping what will be needed)."""
        if key in self._buffer:
            return self._buffer[key]
        if self._stream is None:
            self._stream = self._nav_stream()
        for k, raw in self._stream:
            if k in self._uses and self._uses[k] > 0:
                self._buffer[k] = raw
            if k == key:
                return raw
        # Messages are read in log order; a message is never behind the stream unless the stream was rebuilt.
        self._stream = None
        self._buffer.clear()
        raise InputError(f"bag {self.path}: message {key} vanished while reading; is the bag being modified?")

    def _nav_stream(self):
        seen: dict[tuple[int, int], int] = {}
        for conn, log_ns, raw in self._reader.messages(connections=self._conns["nav"] + self._conns["depth"]):
            dup = seen.get((conn.id, log_ns), 0)
            seen[(conn.id, log_ns)] = dup + 1
            yield (conn.id, log_ns, dup), bytes(raw)

    def capture_inspection(self) -> InspectionFrame | None:
        """The inspection frame nearest to the current navigation frame's stamp, or None (:attr:`last_reason`)."""
        self._check_open()
        if "ins" not in self._conns or not len(self._ins_t):
            self.last_reason = "the bag has no inspection images"
            return None
        if self._stamp_ns is None:
            self.last_reason = "no navigation frame delivered yet"
            return None
        k = int(np.searchsorted(self._ins_t, self._stamp_ns))
        j = min((i for i in (k - 1, k) if 0 <= i < len(self._ins_t)),
                key=lambda i: abs(int(self._ins_t[i]) - self._stamp_ns))
        dt = abs(int(self._ins_t[j]) - self._stamp_ns) * 1e-9
        if dt > self.ins_max_dt_s:
            self.last_reason = (f"nearest inspection image is {dt:.3f} s from the navigation frame "
                                f"(ins_max_dt_s {self.ins_max_dt_s:g} s)")
            return None
        self.last_reason = None
        return self._ins_frame(j)

    def _ins_frame(self, j: int) -> InspectionFrame:
        if self._ins_cache is not None and self._ins_cache[0] == j:
            return self._ins_cache[1]
        entry = self._index["ins"][j]
        conn_id, log_ns, dup = entry.key
        conn = self._conn_by_id[conn_id]
        n = 0
        for c, ns, raw in self._reader.messages(connections=[conn], start=log_ns, stop=log_ns + 1):
            if c.id == conn_id and ns == log_ns:
                if n == dup:
                    stamp_s = _ns_to_s(entry.stamp_ns)
                    rgb = _decode_rgb(self._reader.deserialize(raw, c.msgtype), c.msgtype,
                                      f"{c.topic} @ {stamp_s:.3f} s")
                    frame = InspectionFrame(rgb=rgb, stamp_s=stamp_s, seq=j)
                    self._ins_cache = (j, frame)
                    return frame
                n += 1
        raise InputError(f"bag {self.path}: inspection image {entry.key} vanished while reading")

    def inspection_frames(self) -> Iterator[InspectionFrame]:
        """Every inspection frame in stamp order."""
        for j in range(len(self._ins_t)):
            yield self._ins_frame(j)

    def close(self) -> None:
        """Close the bag; idempotent."""
        if not self._closed:
            self._closed = True
            self._stream = None
            self._buffer.clear()
            self._reader.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()
        return False

    def _check_open(self) -> None:
        if self._closed:
            raise InputError(f"bag {self.path} is closed")

    # --- the other streams -----------------------------------------------------------------------------------
    def camera_info(self, stamp_s: float | None = None) -> CameraInfos:
        """Both cameras' intrinsics in force at ``stamp_s`` (default: the current navigation frame; the first
        before any), the constructor's overrides first. None for a camera without camera_info."""
        ns = self._stamp_ns if stamp_s is None else _stamp_ns(stamp_s)
        out = []
        for cam, role in (("nav", "nav_info"), ("ins", "ins_info")):
            if self._override[cam] is not None:
                out.append(self._override[cam])
                continue
            msgs = self._small.get(role, [])
            if not msgs:
                out.append(None)
                continue
            k = 0 if ns is None else max(bisect.bisect_right([m[0] for m in msgs], ns) - 1, 0)
            t, (_, msg) = msgs[k]
            out.append(_intrinsics_from_msg(msg, f"{self.topic_of[role]} @ {_ns_to_s(t):.3f} s"))
        return CameraInfos(*out)

    def gimbal_reports(self) -> Iterator[GimbalState]:
        """The recorded gimbal attitudes, body-relative (``G_R_Gt``), with their angular velocity (recorded, or
        estimated from the neighbouring attitudes, in G, when the bag has none)."""
        for i, ns in enumerate(self._body_t):
            raw = {"source": "bag", "rate_recorded": bool(self._rate_recorded[i])}
            q_V = self._report_V.get(int(ns))
            yield GimbalState(_ns_to_s(int(ns)), frames.rotation_from_quat_wxyz(self._body_q[i]),
                              self._body_w[i].copy(), raw,
                              quat_wxyz_V=None if q_V is None else tuple(float(v) for v in q_V))

    def attitudes(self) -> Iterator[VehicleAttitude]:
        """The recorded vehicle attitudes (NED/FRD roll, pitch, yaw in radians)."""
        for ns, (r, p, y) in zip(self._att_t, self._att_rpy):
            yield VehicleAttitude(_ns_to_s(int(ns)), float(r), float(p), float(y))

    def setpoints(self) -> Iterator[Stamped[GimbalAngles]]:
        """The recorded body-relative gimbal setpoints."""
        for ns, (_, m) in self._small.get("setpoint", []):
            yield Stamped(_ns_to_s(ns), GimbalAngles(float(m.vector.z), float(m.vector.y)))

    def _json(self, role: str) -> Iterator[Stamped[Any]]:
        for ns, (_, m) in self._small.get(role, []):
            try:
                value = T.loads(m.data)
            except ValueError:
                raise InputError(f"bag {self.path}: {self.topic_of[role]} @ {_ns_to_s(ns):.3f} s is not JSON: "
                                 f"{m.data[:80]!r}") from None
            yield Stamped(_ns_to_s(ns), value)

    def windows(self) -> Iterator[Stamped[dict]]:
        """The recorded /pipeline/windows payloads (see :mod:`microinspect.io.topics`)."""
        return self._json("windows")

    def events(self) -> Iterator[Stamped[dict]]:
        """The recorded pipeline events."""
        return self._json("events")

    def captures(self) -> Iterator[Stamped[dict]]:
        """The recorded capture records (without images: those are the inspection frames at the same stamps)."""
        return self._json("captures")

    def steps(self) -> Iterator[Stamped[dict]]:
        """The recorded per-frame pipeline steps."""
        return self._json("steps")

    def truth(self) -> Iterator[Stamped[dict]]:
        """The recorded simulator truth."""
        return self._json("truth")

    def counts(self) -> dict[str, int]:
        """Messages per topic in the bag."""
        return {name: info.msgcount for name, info in self._reader.topics.items()}

    def replay_link(self, **kwargs) -> ReplayGimbalLink:
        """A :class:`ReplayGimbalLink` over this bag, on its navigation clock."""
        from microinspect.io.replay_link import ReplayGimbalLink  # the link module imports this one

        return ReplayGimbalLink(self, **kwargs)
