"""ROS 2 messages as read with ``rosbags``: a bag's directory, images, stamps and attitudes in the project's terms.

Shared by the pipeline's bag source (:mod:`microinspect.io.bag_reader`) and the calibration's bag samples
(:mod:`microinspect.calibration.bag_samples`).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from microinspect.errors import CalibrationError
from microinspect.geometry.transforms import gimbal_rotation

# World ENU -> NED and body FLU -> FRD: both swap/flip axes so that roll and pitch read as PX4 reports them.
_NED_R_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FLU_R_FRD = np.diag([1.0, -1.0, -1.0])


def rosbags_reader():
    from rosbags.highlevel import AnyReader  # imported here: only bag users pay for it
    from rosbags.typesys import Stores, get_typestore

    return AnyReader, get_typestore(Stores.ROS2_HUMBLE)


def bag_directory(path) -> Path:
    """The rosbag2 directory for ``path`` (the directory itself, or the directory of a .db3/.mcap file in it)."""
    p = Path(path)
    if p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").is_file():
        return p.parent
    if p.is_dir() and (p / "metadata.yaml").is_file():
        return p
    d = p if p.is_dir() else p.parent if p.suffix in (".db3", ".mcap") else None
    if d is not None and d.is_dir() and any(f.is_file() for f in (*d.glob("*.mcap"), *d.glob("*.db3"))):
        raise CalibrationError(f"{d} holds a recording's storage file but no metadata.yaml: its writer never closed "
                               "it (the process was killed, the disk filled); use another recording")
    inside = sorted(q.parent for q in p.glob("*/metadata.yaml")) if p.is_dir() else []
    hint = f"; it holds the recording {inside[0]}: give that" if len(inside) == 1 else (
        f"; it holds the recordings {', '.join(map(str, inside))}: give one of them" if inside else "")
    raise CalibrationError(
        f"{p} is not a rosbag2 recording: expected a directory with metadata.yaml (and .db3 or .mcap files){hint}"
    )


def header_stamp_s(msg, bag_ns: int) -> float:
    header = getattr(msg, "header", None)
    if header is not None:
        t = header.stamp.sec + header.stamp.nanosec * 1e-9
        if t > 0:
            return float(t)
    return bag_ns * 1e-9


def decode_image(msg, msgtype: str, source: str) -> np.ndarray:
    """A uint8 grey or BGR image from a ``sensor_msgs`` Image or CompressedImage message."""
    if msgtype.endswith("CompressedImage"):
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise CalibrationError(f"cannot decode the compressed image {source} (format '{msg.format}')")
    else:
        enc = msg.encoding.lower()
        channels = {"mono8": 1, "8uc1": 1, "bgr8": 3, "rgb8": 3, "8uc3": 3, "bgra8": 4, "rgba8": 4, "8uc4": 4,
                    "mono16": 1, "16uc1": 1}.get(enc)
        if channels is None:
            raise CalibrationError(f"image {source}: encoding '{msg.encoding}' is not supported "
                                   "(use mono8, bgr8, rgb8, bgra8, rgba8, mono16 or a CompressedImage)")
        depth = 2 if enc in ("mono16", "16uc1") else 1
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
        if h == 0 or w == 0 or step < w * channels * depth or data.size < h * step:
            raise CalibrationError(f"image {source}: {w}x{h} with step {step} does not match its {data.size} bytes")
        rows = data[: h * step].reshape(h, step)[:, : w * channels * depth]
        if depth == 2:
            dt = np.dtype(">u2" if msg.is_bigendian else "<u2")
            img16 = rows.copy().view(dt).reshape(h, w).astype(np.float32)
            img = cv2.convertScaleAbs(img16, alpha=255.0 / max(float(img16.max()), 1.0))
        else:
            img = rows.reshape(h, w, channels) if channels > 1 else rows.reshape(h, w)
            if enc.startswith("rgb"):
                img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR if channels == 3 else cv2.COLOR_RGBA2BGR)
            elif channels == 4:
                img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
            img = np.ascontiguousarray(img)
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(float(img.max()), 1.0))
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def quat_xyzw(q) -> np.ndarray:
    v = np.array([q.x, q.y, q.z, q.w], dtype=float)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError("zero quaternion")
    return v / n


def gimbal_rotation_from_msg(msg, msgtype: str, unit: str) -> np.ndarray:
    if msgtype.endswith("QuaternionStamped"):
        return Rotation.from_quat(quat_xyzw(msg.quaternion)).as_matrix()
    v = np.array([msg.vector.x, msg.vector.y, msg.vector.z], dtype=float)
    if unit == "deg":
        v = np.radians(v)
    return gimbal_rotation(v[2], v[1], v[0])  # yaw = pan, pitch = tilt, roll


def vehicle_rotation_from_msg(msg, msgtype: str, frame: str) -> np.ndarray:
    """``E_R_B`` with E = NED and B = FRD, whatever convention the message uses."""
    if msgtype.endswith("QuaternionStamped"):
        q = msg.quaternion
    elif msgtype.endswith("PoseStamped"):
        q = msg.pose.orientation
    else:
        q = msg.orientation
    R = Rotation.from_quat(quat_xyzw(q)).as_matrix()
    if frame == "enu":
        R = _NED_R_ENU @ R @ _FLU_R_FRD
    return R
