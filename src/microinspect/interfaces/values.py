"""The values that cross the pipeline's Protocols: frames, attitudes, masks, tracks, detections, the zero-offset.

Time: every ``stamp_s`` is seconds on the robot's clock (the simulator's clock in simulation, the autopilot's boot
time or the capture clock on a drone), never the wall clock of the process.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry.pointing import PanTilt


@dataclass(frozen=True, eq=False)
class NavFrame:
    """One navigation frame.

    Attributes:
        rgb: (H, W, 3) uint8, RGB order.
        depth_m: (H, W) float32 depth along N's optical axis, metres; NaN, inf or <= 0 where invalid.
        stamp_s: capture time on the robot clock.
        seq: frame counter of the source.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    stamp_s: float
    seq: int = 0


@dataclass(frozen=True, eq=False)
class InspectionFrame:
    """One inspection frame: (H, W, 3) uint8 RGB and its capture time."""

    rgb: np.ndarray
    stamp_s: float
    seq: int = 0


@dataclass(frozen=True)
class VehicleAttitude:
    """The vehicle's attitude as MAVLink ATTITUDE gives it (NED earth frame, FRD body; radians)."""

    stamp_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True, eq=False)
class GimbalState:
    """The gimbal attitude in the kinematic model's terms, at ``stamp_s``.

    Attributes:
        stamp_s: time the attitude holds for (after interpolation to a navigation frame, that frame's stamp).
        G_R_Gt: (3, 3) the camera's rotation relative to the gimbal base on the body (body-relative), converted
            from the gimbal's horizon-relative report with the vehicle attitude at the same time.
        angular_velocity_rad_s: (3,) the gimbal's reported angular velocity (its own frame convention documented
            by the link), used to decide whether it has settled.
        raw: the report as received (e.g. the MAVLink flags), for logs.
        reported_G_R_Gt: (3, 3) the orientation as the gimbal reported it, before a zero-offset correction
            (:class:`~microinspect.gimbal.correction.CorrectedGimbalLink` sets it; None: ``G_R_Gt`` is the report).
        quat_wxyz_V: the gimbal's own report, the camera's orientation in the vehicle frame V (horizon-relative,
            MAVLink's GIMBAL_DEVICE_ATTITUDE_STATUS ``q``), when the link has it; its angular velocity is in V too.
    """

    stamp_s: float
    G_R_Gt: np.ndarray
    angular_velocity_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    raw: dict = field(default_factory=dict)
    reported_G_R_Gt: np.ndarray | None = None
    quat_wxyz_V: tuple[float, float, float, float] | None = None

    @property
    def reported(self) -> np.ndarray:
        """The orientation as the gimbal reported it: ``reported_G_R_Gt`` when a correction changed it, else
        ``G_R_Gt``."""
        return self.G_R_Gt if self.reported_G_R_Gt is None else self.reported_G_R_Gt


@dataclass(frozen=True)
class Setpoint:
    """What a gimbal link did with the last command (``GimbalLink.last_setpoint``: logs, the recorded setpoint
    topic, and the executor, which says a window is out of reach when the limits clipped it).

    Attributes:
        stamp_s: the command's stamp (the navigation frame's), robot clock.
        pan_rad, tilt_rad: the body-relative command.
        pitch_rad, yaw_rad: the horizon-relative setpoint sent (NaN when none could be computed).
        sent: whether it went out.
        reason: why not, else None.
        clipped: whether the gimbal's limits clipped it.
        rate_rad_s: the body-relative (pan, tilt) rate of the setpoint given with the command (the feed-forward:
            how fast the tracked window moves), rad/s; None when not given.
    """

    stamp_s: float
    pan_rad: float
    tilt_rad: float
    pitch_rad: float = float("nan")
    yaw_rad: float = float("nan")
    sent: bool = False
    reason: str | None = None
    clipped: bool = False
    rate_rad_s: tuple[float, float] | None = None


@dataclass(frozen=True, eq=False)
class SurfaceMask:
    """A segmented target surface in the navigation image.

    Attributes:
        mask: (H, W) bool.
        bbox: (x0, y0, x1, y1) ints, half-open box around the mask.
        score: the segmentor's confidence in [0, 1].
        label: class name or id.
    """

    mask: np.ndarray
    bbox: tuple[int, int, int, int]
    score: float = 1.0
    label: str = "surface"


@dataclass(frozen=True)
class TrackResult:
    """One tracker update.

    Attributes:
        ok: False when the track is lost (the reason says why); the pipeline then re-partitions.
        bbox: (x, y, w, h) floats, the tracked box in the current frame.
        du, dv: offset of the box centre from the box at initialisation, pixels.
        scale: box size relative to initialisation (1.0 = unchanged); window offsets from the box centre scale with it.
        reason: why the track was lost, or None.
        rotation_rad: in-plane rotation of the surface about the box centre since initialisation, radians, positive
            from +u towards +v (clockwise on screen); 0 from trackers that do not estimate it. A window at ``w0``
            at initialisation (box centre ``c0``) is now at ``c0 + (du, dv) + scale * R(rotation_rad) (w0 - c0)``.
    """

    ok: bool
    bbox: tuple[float, float, float, float]
    du: float = 0.0
    dv: float = 0.0
    scale: float = 1.0
    reason: str | None = None
    rotation_rad: float = 0.0


@dataclass(frozen=True)
class Detection:
    """A micro-target found in an inspection image.

    Attributes:
        bbox: (x0, y0, x1, y1) floats, inspection pixels.
        score: confidence in [0, 1].
        label: class name.
        p_N: (3,) approximate position on the surface in the navigation frame, when back-projected (else None).
    """

    bbox: tuple[float, float, float, float]
    score: float
    label: str = "target"
    p_N: tuple[float, float, float] | None = None

    @property
    def center_uv(self) -> tuple[float, float]:
        return ((self.bbox[0] + self.bbox[2]) / 2.0, (self.bbox[1] + self.bbox[3]) / 2.0)


def finite_float(x, what: str) -> float:
    """``x`` as a finite float; an :class:`~microinspect.errors.InputError` naming ``what`` otherwise."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected a number, got {x!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{what}: expected a finite number, got {v}")
    return v


def jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays, tuples and non-finite floats to plain JSON values.

    NaN and infinities become ``None`` (JSON has no NaN); numpy arrays become lists.
    """
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


def deg_or_none(x, digits: int = 4) -> float | None:
    """Radians to degrees rounded to ``digits`` for a summary; None where missing or not finite."""
    return None if x is None or not np.isfinite(x) else round(math.degrees(float(x)), digits)


def json_default(x):
    """``default=`` for :func:`json.dumps`: numpy arrays and scalars as plain values, paths as strings."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if hasattr(x, "__fspath__"):
        return str(x)
    raise TypeError(type(x).__name__)


def json_text(doc, *, default=json_default, **dump_kwargs) -> str:
    """``doc`` as standard JSON (what jq, a browser's ``JSON.parse`` or pandas read): NaN and infinities as
    ``null``, numpy values as plain ones, also inside what ``default`` returns for other objects."""

    def convert(x):
        return jsonable(default(x))

    return json.dumps(jsonable(doc), default=convert, allow_nan=False, **dump_kwargs)


#: The largest zero-offset accepted, degrees: a boot bias, not a re-mounted camera.
MAX_OFFSET_DEG = 10.0


@dataclass(frozen=True)
class ZeroOffset(PanTilt):
    """The gimbal's pan/tilt zero-offset: true joint angle = reported joint angle + offset (radians).

    Attributes:
        pan_rad: offset of the yaw (pan) joint, positive right.
        tilt_rad: offset of the pitch (tilt) joint, positive up.
    """

    pan_rad: float = 0.0
    tilt_rad: float = 0.0

    def __post_init__(self):
        for name in ("pan_rad", "tilt_rad"):
            v = finite_float(getattr(self, name), f"ZeroOffset.{name}")
            if abs(v) > math.radians(MAX_OFFSET_DEG):
                raise InputError(f"ZeroOffset.{name}: expected at most {MAX_OFFSET_DEG} deg, "
                                 f"got {math.degrees(v):.3f} deg")
            object.__setattr__(self, name, v)

    @property
    def as_array(self) -> np.ndarray:
        """(pan_rad, tilt_rad) as an array (2,)."""
        return np.array([self.pan_rad, self.tilt_rad])

    @classmethod
    def from_deg(cls, pan_deg: float, tilt_deg: float) -> ZeroOffset:
        return cls(math.radians(finite_float(pan_deg, "pan_deg")), math.radians(finite_float(tilt_deg, "tilt_deg")))

    def to_dict(self) -> dict[str, float]:
        """``{"pan_deg", "tilt_deg"}`` for reports and files."""
        return {"pan_deg": self.pan_deg, "tilt_deg": self.tilt_deg}

    def __str__(self) -> str:
        return f"pan {self.pan_deg:+.3f} deg, tilt {self.tilt_deg:+.3f} deg"
