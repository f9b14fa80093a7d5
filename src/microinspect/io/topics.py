"""The topic schema: every stream the pipeline consumes and produces, as ROS 2 topics with standard message types.

One schema serves every recorder (:class:`microinspect.io.bag_writer.BagRecorder` and later ones) and every reader
(:class:`microinspect.io.bag_reader.BagSource`). Each topic is a :class:`Topic` constant with its message type, its
``header.frame_id`` and what it means; :data:`SCHEMA` lists them all. Message types are the standard ones of the
ROS 2 Humble core set (``rosbags``' typestore has them), so a bag opens in the ROS 2 tools and in Foxglove without
custom message packages.

Conventions that hold for every topic:

* **Time.** ``header.stamp`` is the robot clock (the simulator's clock in simulation, the capture clock on a
  drone), never the wall clock of the recording process, and the bag's log time of the message is the same stamp.
* **Angles** are radians and **depth** metres (REP 103, REP 118).
* **Rotations** are quaternions of ``X_R_Y`` (the rotation taking Y-frame vectors to X), with ``header.frame_id``
  naming the reference frame X, as ``geometry_msgs/msg/QuaternionStamped`` defines it; the rotated frame Y is
  stated per topic.
* **frame_ids** (:data:`FRAME_IDS`): ``nav_optical`` (N, OpenCV optical axes), ``ins_optical`` (I),
  ``gimbal_base`` (G, FRD, zero pan/tilt), ``base_link_frd`` (B, the vehicle body, FRD as PX4), ``vehicle_heading``
  (V, the earth frame turned to the vehicle's heading, z down: MAVLink's gimbal "vehicle frame") and ``ned`` (the
  earth frame, North-East-Down). The body is ``base_link_frd`` rather than ROS's ``base_link`` because REP 105's
  ``base_link`` is FLU: a bag viewed next to a ROS TF tree must not pretend the two are the same frame.
* **Pipeline records** (windows, events, captures, steps, simulator truth) are ``std_msgs/msg/String`` holding one
  compact JSON object (layouts below, built by the ``*_json`` functions here). There is no standard message for
  them (``vision_msgs`` is not in the Humble core set, and a ``Float32MultiArray`` layout would be opaque in every
  viewer), JSON reads as text in Foxglove's raw message panel and in ``ros2 topic echo``, and new fields do not
  break old readers. Non-finite numbers are written as ``null`` (JSON has no NaN).

JSON layouts (keys in the order written):

``/pipeline/windows`` ::

    {"sweep": 0, "size": [38, 21], "windows": [{"task": 3, "box": [x0, y0, x1, y1], "center_uv": [u, v],
     "row": 0, "col": 2, "occupancy": 0.93, "rescued": false, "status": "pending"}, ...]}

    ``box`` is half-open in navigation pixels; ``task`` and ``status`` only when the windows are sweep tasks;
    ``size`` only when given.

``/pipeline/events`` :: ``{"stamp_s": 12.3, "kind": "capture", "message": "window 3 captured ..."}``

``/pipeline/captures`` :: the :class:`~microinspect.pipeline.sweep.CaptureRecord` without its image::

    {"task", "sweep", "attempt", "stamp_s", "window": {"x0", "y0", "x1", "y1", "occupancy", "row", "col",
     "rescued"}, "center_uv": [u, v], "depth_m", "setpoint": {"pan_rad", "tilt_rad"}, "G_R_Gt": 3x3 rows,
     "rate_rad_s", "footprint_uv": 4x2, "est_error_rad", "detections": [{"bbox", "score", "label", "p_N"}],
     "image": {"width": W, "height": H} or null}

``/pipeline/steps`` :: one :class:`~microinspect.pipeline.sweep.StepOutput` per navigation frame, without its
capture and events (those go to their own topics)::

    {"stamp_s", "phase", "task", "center_uv", "depth_m", "setpoint": {"pan_rad", "tilt_rad"} or null,
     "captured": bool, "events": [kinds]}

``/sim/truth`` :: whatever the simulator reports as ground truth for that frame (a JSON object).

This module has no dependency beyond numpy: the ROS message conversions live in :mod:`microinspect.io.bag_writer`
and :mod:`microinspect.io.bag_decode`.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from microinspect.errors import InputError

SCHEMA_VERSION = 1  # written into a bag's metadata (custom_data "microinspect.schema_version")
META_SCHEMA = "microinspect.schema_version"

# What a bag's metadata (custom_data) carries for a replay to rebuild the same pipeline.
META_CONFIG = "microinspect.config"  # the PipelineConfig as JSON
META_CALIBRATION = "microinspect.calibration"  # the kinematic model flown, as JSON
META_SCENE = "microinspect.scene"  # a simulated scene's record (name, colour and depth ranges, smallest target)



def check_schema_version(custom_data: Mapping, bag) -> None:
    """Refuse, in one line, a bag that microinspect wrote with another topic schema than :data:`SCHEMA_VERSION`
    (``custom_data`` is its metadata's); a bag without one (a drone's own recording) is read by its topic names."""
    v = custom_data.get(META_SCHEMA)
    if v is None:
        return
    try:
        n = int(str(v).strip())
    except ValueError:
        raise InputError(f"bag {bag}: its metadata's {META_SCHEMA} is {v!r}, not a number; this version reads "
                         f"schema {SCHEMA_VERSION}: use a recording made by microinspect") from None
    if n == SCHEMA_VERSION:
        return
    how = ("upgrade microinspect to replay it" if n > SCHEMA_VERSION
           else "replay it with the microinspect release that recorded it")
    raise InputError(f"bag {bag} was recorded with microinspect's topic schema {n}; this version reads schema "
                     f"{SCHEMA_VERSION} only: {how}")


# --- frame ids ------------------------------------------------------------------------------------------------

FRAME_NAV = "nav_optical"
FRAME_INS = "ins_optical"
FRAME_GIMBAL_BASE = "gimbal_base"
FRAME_BODY = "base_link_frd"
FRAME_HEADING = "vehicle_heading"
FRAME_NED = "ned"

FRAME_IDS: dict[str, str] = {
    FRAME_NAV: "N: navigation camera optical frame (x right, y down, z forward)",
    FRAME_INS: "I: inspection camera optical frame (x right, y down, z forward)",
    FRAME_GIMBAL_BASE: "G: gimbal base at the rotation centre, zero pan/tilt (FRD)",
    FRAME_BODY: "B: vehicle body (FRD, as PX4; not REP 105's FLU base_link)",
    FRAME_HEADING: "V: earth frame turned to the vehicle heading, z down (MAVLink's gimbal 'vehicle frame')",
    FRAME_NED: "E: earth frame, North-East-Down",
}

# --- message types --------------------------------------------------------------------------------------------

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
QUATERNION_STAMPED = "geometry_msgs/msg/QuaternionStamped"
VECTOR3_STAMPED = "geometry_msgs/msg/Vector3Stamped"
STRING = "std_msgs/msg/String"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"


@dataclass(frozen=True)
class Topic:
    """One topic of the schema.

    Attributes:
        name: the topic name.
        msgtype: the ROS 2 message type, e.g. ``sensor_msgs/msg/Image``.
        frame_id: the ``header.frame_id`` written ("" for messages without a header).
        meaning: what the messages hold, with units and frames.
        latched: written with transient-local durability (a late subscriber of a replay still gets it).
    """

    name: str
    msgtype: str
    frame_id: str
    meaning: str
    latched: bool = False


NAV_IMAGE = Topic("/nav/image", IMAGE, FRAME_NAV,
                  "navigation colour image, rgb8, (H, W) of the navigation camera")
NAV_DEPTH = Topic("/nav/depth", IMAGE, FRAME_NAV,
                  "navigation depth, 32FC1, metres along N's optical axis, registered to /nav/image pixel for "
                  "pixel and stamped like it; NaN where invalid, +-inf too far/near (REP 118)")
NAV_CAMERA_INFO = Topic("/nav/camera_info", CAMERA_INFO, FRAME_NAV,
                        "navigation camera intrinsics: K, D (OpenCV order; plumb_bob, or rational_polynomial for 8+ "
                        "coefficients), R = identity, P = [K | 0]; once at the start and again on change",
                        latched=True)
INS_IMAGE = Topic("/ins/image", IMAGE, FRAME_INS,
                  "inspection image, rgb8 (the default: lossless and shown by every viewer)")
INS_IMAGE_COMPRESSED = Topic("/ins/image/compressed", COMPRESSED_IMAGE, FRAME_INS,
                             "inspection image as PNG (format 'rgb8; png compressed bgr8', image_transport's "
                             "naming), when the recorder is asked to compress; replaces /ins/image")
INS_CAMERA_INFO = Topic("/ins/camera_info", CAMERA_INFO, FRAME_INS,
                        "inspection camera intrinsics, as /nav/camera_info (again on change, e.g. a zoom step)",
                        latched=True)
GIMBAL_SETPOINT = Topic("/gimbal/setpoint", VECTOR3_STAMPED, FRAME_GIMBAL_BASE,
                        "the pipeline's body-relative gimbal command, radians: x = roll (0 for a pan/tilt "
                        "command), y = tilt (positive up), z = pan (positive right), i.e. "
                        "G_R_Gt = Rz(z) Ry(y) Rx(x); stamped with the navigation frame it was computed for")
GIMBAL_SETPOINT_HORIZON = Topic("/gimbal/setpoint_horizon", VECTOR3_STAMPED, FRAME_HEADING,
                                "the setpoint as sent to a stabilised gimbal (GIMBAL_MANAGER_SET_PITCHYAW), radians: "
                                "x = 0, y = pitch relative to the horizon (up positive), z = yaw relative to the "
                                "heading (right positive); only when the link converted and sent it")
GIMBAL_REPORT = Topic("/gimbal/report", QUATERNION_STAMPED, FRAME_HEADING,
                      "the gimbal attitude as the gimbal reports it (GIMBAL_DEVICE_ATTITUDE_STATUS q): V_R_Gt, "
                      "roll and pitch relative to the horizon, yaw relative to the heading; frame_id 'ned' when "
                      "the report's yaw is relative to North (E_R_Gt)")
GIMBAL_REPORT_BODY = Topic("/gimbal/report_body", QUATERNION_STAMPED, FRAME_GIMBAL_BASE,
                           "the gimbal attitude the kinematic model used: G_R_Gt, body-relative, converted from the "
                           "report with the vehicle attitude at the same stamp (the navigation frame's)")
GIMBAL_RATE = Topic("/gimbal/angular_velocity", VECTOR3_STAMPED, FRAME_HEADING,
                    "the gimbal's angular velocity, rad/s, in V (x roll right, y pitch up, z yaw right), as "
                    "GimbalState carries it; stamped like /gimbal/report_body")
VEHICLE_HEADING_RATE = Topic("/vehicle/heading_rate", VECTOR3_STAMPED, FRAME_HEADING,
                             "the vehicle's heading rate as the gimbal reported it with the state the pipeline used "
                             "(GIMBAL_DEVICE_ATTITUDE_STATUS delta_yaw_velocity), rad/s, in z (x and y are 0); "
                             "stamped like /gimbal/report_body, only where the report had it (the feed-forward's "
                             "line-of-sight filter reads it, so a replay needs it to decide as the flight did)")
VEHICLE_ATTITUDE = Topic("/vehicle/attitude", QUATERNION_STAMPED, FRAME_NED,
                         "the vehicle attitude E_R_B: the FRD body (base_link_frd) in NED, the rotation of MAVLink "
                         "ATTITUDE's roll/pitch/yaw (ZYX: Rz(yaw) Ry(pitch) Rx(roll))")
PIPELINE_WINDOWS = Topic("/pipeline/windows", STRING, "",
                         "the current sweep's windows (JSON, navigation pixels), at each partitioning")
PIPELINE_EVENTS = Topic("/pipeline/events", STRING, "", "one pipeline event (JSON)")
PIPELINE_CAPTURES = Topic("/pipeline/captures", STRING, "",
                          "one capture record without its image (JSON); the image is on /ins/image at the same stamp")
PIPELINE_STEPS = Topic("/pipeline/steps", STRING, "", "what one navigation frame did (JSON)")
SIM_TRUTH = Topic("/sim/truth", STRING, "", "simulator ground truth for a frame (JSON), simulator runs only")
TF_STATIC = Topic("/tf_static", TF_MESSAGE, "",
                  "the fixed frames, once (with a calibration): base_link_frd -> gimbal_base (the axes coincide; the "
                  "calibration does not hold the body-to-gimbal offset, written as zero) and gimbal_base -> "
                  "nav_optical (G_T_N)", latched=True)
TF = Topic("/tf", TF_MESSAGE, "",
           "the moving frames: ned -> base_link_frd (E_R_B) and ned -> vehicle_heading (Rz(yaw)) with each "
           "attitude (rotation only: no position is recorded), gimbal_base -> ins_optical (G_T_I from the "
           "body-relative report and the calibration) with each gimbal report")

SCHEMA: tuple[Topic, ...] = (
    NAV_IMAGE, NAV_DEPTH, NAV_CAMERA_INFO, INS_IMAGE, INS_IMAGE_COMPRESSED, INS_CAMERA_INFO,
    GIMBAL_SETPOINT, GIMBAL_SETPOINT_HORIZON, GIMBAL_REPORT, GIMBAL_REPORT_BODY, GIMBAL_RATE, VEHICLE_ATTITUDE,
    VEHICLE_HEADING_RATE,
    PIPELINE_WINDOWS, PIPELINE_EVENTS, PIPELINE_CAPTURES, PIPELINE_STEPS, SIM_TRUTH, TF_STATIC, TF,
)
BY_NAME: dict[str, Topic] = {t.name: t for t in SCHEMA}


def topic(name: str) -> Topic:
    """The schema topic called ``name``.

    Raises:
        InputError: when the schema has no such topic (the message lists the schema's topics).
    """
    try:
        return BY_NAME[name]
    except (KeyError, TypeError):
        raise InputError(f"topic {name!r} is not in the recording schema; topics are: "
                         f"{', '.join(BY_NAME)}") from None


# --- JSON payloads --------------------------------------------------------------------------------------------

def jsonable(value, *, drop: tuple[str, ...] = ("image",)):
    """``value`` as plain JSON types: dataclasses as dicts (fields named in ``drop`` left out), numpy arrays and
    tuples as lists, numpy scalars as Python numbers, enums as their value, non-finite floats as None."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, enum.Enum):
        return jsonable(value.value, drop=drop)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        # tolist() gives Python scalars; floats still need their NaN/inf turned into None.
        return jsonable(value.tolist(), drop=drop) if value.dtype.kind == "f" else value.tolist()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name), drop=drop)
                for f in dataclasses.fields(value) if f.name not in drop}
    if isinstance(value, Mapping):
        return {str(k): jsonable(v, drop=drop) for k, v in value.items()}
    if isinstance(value, (list, tuple, Sequence)):
        return [jsonable(v, drop=drop) for v in value]
    raise InputError(f"cannot write a {type(value).__name__} as JSON; pass a dict, a dataclass or numbers")


def dumps(obj) -> str:
    """Compact JSON of :func:`jsonable` ``(obj)`` (no NaN: strict JSON that every viewer parses)."""
    return json.dumps(jsonable(obj), separators=(",", ":"), allow_nan=False)


def loads(text: str):
    """The object of a JSON payload."""
    return json.loads(text)


def _angles(a) -> dict | None:
    if a is None:
        return None
    return {"pan_rad": jsonable(a.pan_rad), "tilt_rad": jsonable(a.tilt_rad)}


def _window_dict(w) -> dict:
    return {"box": [int(w.x0), int(w.y0), int(w.x1), int(w.y1)], "center_uv": jsonable(w.center_uv),
            "row": int(w.row), "col": int(w.col), "occupancy": jsonable(w.occupancy), "rescued": bool(w.rescued)}


def windows_json(windows, *, sweep: int | None = None, size=None) -> dict:
    """The ``/pipeline/windows`` payload.

    Args:
        windows: a ``WindowSet``, a sequence of ``Window``, or a sequence of sweep ``WindowTask`` (which adds each
            task's index and status), or a ready dict (returned as it is).
        sweep: the sweep number (taken from the tasks when not given).
        size: the window size (a ``WindowSize`` or (width, height)), when known.
    """
    if isinstance(windows, Mapping):
        return dict(windows)
    out = []
    for w in windows:
        if hasattr(w, "window") and hasattr(w, "status"):  # a WindowTask
            d = {"task": int(w.index)}
            d.update(_window_dict(w.window))
            d["status"] = str(w.status)
            if sweep is None:
                sweep = int(w.sweep)
        elif all(hasattr(w, k) for k in ("x0", "y0", "x1", "y1")):
            d = _window_dict(w)
        else:
            raise InputError(f"windows: expected Window or WindowTask items, got {type(w).__name__}")
        out.append(d)
    doc: dict = {"sweep": sweep}
    if size is not None:
        doc["size"] = [int(size.width), int(size.height)] if hasattr(size, "width") else [int(s) for s in size]
    doc["windows"] = out
    return doc


def event_json(event) -> dict:
    """The ``/pipeline/events`` payload of a sweep ``Event`` (or any object with stamp_s, kind, message)."""
    if isinstance(event, Mapping):
        return dict(event)
    return {"stamp_s": jsonable(event.stamp_s), "kind": str(event.kind), "message": str(event.message)}


def capture_json(record) -> dict:
    """The ``/pipeline/captures`` payload of a ``CaptureRecord``: every field but the image (its size instead)."""
    if isinstance(record, Mapping):
        return dict(record)
    d = jsonable(record, drop=("image",))
    d["setpoint"] = _angles(record.setpoint)
    img = getattr(record, "image", None)
    d["image"] = None if img is None else {"width": int(img.shape[1]), "height": int(img.shape[0])}
    return d


def step_json(step) -> dict:
    """The ``/pipeline/steps`` payload of a ``StepOutput`` (its capture and events go to their own topics)."""
    if isinstance(step, Mapping):
        return dict(step)
    return {
        "stamp_s": jsonable(step.stamp_s),
        "phase": jsonable(step.phase),
        "task": None if step.task is None else int(step.task),
        "center_uv": jsonable(step.center_uv),
        "depth_m": jsonable(step.depth_m),
        "setpoint": _angles(step.setpoint),
        "captured": step.capture is not None,
        "events": [str(e.kind) for e in step.events],
    }


# --- one frame's worth ----------------------------------------------------------------------------------------

def record_frame(recorder, *, frame=None, step=None, state=None, attitude=None, setpoint=None, windows=None,
                 truth=None, stamp_s: float | None = None) -> None:
    """Write what one navigation frame of a run consumed and produced, on the schema's topics.

    Every argument is optional; what is given is written at ``stamp_s`` (default: the frame's, else the step's
    stamp), in this order: the navigation frame (/nav/image + /nav/depth), the vehicle attitude, the gimbal state
    the pipeline used (/gimbal/report_body + rate), the setpoint (a ``GimbalAngles`` or a link's ``Setpoint``),
    the windows (at a partitioning), the step (/pipeline/steps, its events, its capture and the captured image),
    the simulator truth. Works with any ``Recorder``.

    Raises:
        InputError: no stamp to write at (neither ``stamp_s`` nor a frame or step).
    """
    if stamp_s is None:
        src = frame if frame is not None else step
        if src is None:
            raise InputError("record_frame: pass stamp_s, a frame or a step (nothing to take the stamp from)")
        stamp_s = src.stamp_s
    if frame is not None:
        recorder.write(NAV_IMAGE.name, stamp_s, frame)
    if attitude is not None:
        recorder.write(VEHICLE_ATTITUDE.name, stamp_s, attitude)
    if state is not None:
        recorder.write(GIMBAL_REPORT_BODY.name, stamp_s, state)
    if setpoint is not None:
        recorder.write(GIMBAL_SETPOINT.name, stamp_s, setpoint)
    if windows is not None:
        recorder.write(PIPELINE_WINDOWS.name, stamp_s, windows)
    if step is not None:
        recorder.write(PIPELINE_STEPS.name, stamp_s, step)
    if truth is not None:
        recorder.write(SIM_TRUTH.name, stamp_s, truth)
