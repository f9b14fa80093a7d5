"""The small Protocols through which the pipeline talks to the world, and the values that cross them.

The simulator and real hardware implement the same Protocols, so the pipeline code that flies is the code the
simulator tests. Each component kind has a registry ``name -> factory`` (see :mod:`microinspect.pipeline.registry`)
and the configuration names the backend.

Time: every ``stamp_s`` is seconds on the robot's clock (the simulator's clock in simulation, the autopilot's boot
time or the capture clock on a drone), never the wall clock of the process.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


# --- values -----------------------------------------------------------------------------------------------------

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
        raw: the report as received (e.g. the MAVLink quaternion and flags), for logs.
    """

    stamp_s: float
    G_R_Gt: np.ndarray
    angular_velocity_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    raw: dict = field(default_factory=dict)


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


# --- protocols --------------------------------------------------------------------------------------------------

@runtime_checkable
class SurfaceSegmentor(Protocol):
    """Finds the target surface in a navigation frame; None (with a logged reason) when there is none."""

    def segment(self, frame: NavFrame) -> SurfaceMask | None: ...


@runtime_checkable
class SurfaceTracker(Protocol):
    """Follows the surface between partitionings; its offsets move every window centre."""

    def init(self, rgb: np.ndarray, bbox_xywh: tuple[float, float, float, float], mask=None) -> None:
        """Start on the box (x, y, w, h); ``mask`` (H, W) bool, when given, is the surface's segmentation in
        this frame (a backend may use it to keep to the surface, or ignore it)."""

    def update(self, rgb: np.ndarray) -> TrackResult: ...


@runtime_checkable
class MicroDetector(Protocol):
    """Detects micro-targets in an inspection image."""

    def detect(self, rgb: np.ndarray) -> list[Detection]: ...


@runtime_checkable
class GimbalLink(Protocol):
    """The gimbal (and the vehicle attitude it needs) as the pipeline sees it.

    Commands and states are body-relative (the kinematic model's G frame); the link converts to and from the
    gimbal's horizon-relative convention with the vehicle attitude at the right time. ``state_at`` interpolates
    gimbal and vehicle attitude to a navigation frame's stamp; it returns None while no report has arrived or the
    link is lost (``lost_reason`` says why).
    """

    def command(self, pan_rad: float, tilt_rad: float, stamp_s: float, *,
                rate_rad_s: tuple[float, float] | None = None,
                horizon_rate_rad_s: tuple[float, float] | None = None) -> None:
        """Point at body-relative pan/tilt; ``rate_rad_s`` is the setpoint's own (pan, tilt) rate in G, rad/s
        (NaN components unknown), ``horizon_rate_rad_s`` its (pitch, yaw) rate as a stabilised gimbal holds it
        (relative to the horizon and the heading), for a gimbal that can feed it forward."""

    def state_at(self, stamp_s: float) -> GimbalState | None: ...

    def attitude_at(self, stamp_s: float) -> VehicleAttitude | None: ...

    @property
    def lost_reason(self) -> str | None: ...

    def close(self) -> None: ...


@runtime_checkable
class FrameSource(Protocol):
    """Delivers navigation frames (newest first) and, on request, inspection frames."""

    def next_nav(self) -> NavFrame | None: ...

    def capture_inspection(self) -> InspectionFrame | None: ...

    def close(self) -> None: ...


@runtime_checkable
class Recorder(Protocol):
    """Receives everything the pipeline consumes and produces, by topic (schema in :mod:`microinspect.io.topics`)."""

    def write(self, topic: str, stamp_s: float, value) -> None: ...

    def close(self) -> None: ...
