"""The drone configuration of ``microinspect fly``: cameras, calibration, MAVLink, pipeline, triggers, output.

One YAML file (``examples/drone.yaml`` is the paper's rig) loaded with :func:`load_fly_config`, with dotted
overrides as :func:`microinspect.io.config.load_config` takes them (``{"mavlink.baud": 57600}``). File paths in
the YAML (calibration, intrinsics, stereo calibration, video files given as camera sources) are relative to the
YAML file; ``out_dir`` is relative to the working directory. An invalid value raises a ConfigError naming the
field (``drone.yaml: mavlink.baud: Input should be greater than 0``).

The ``pipeline`` section is the :class:`~microinspect.interfaces.config.PipelineConfig` of ``microinspect run
--config``, with the same keys.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from microinspect.errors import ConfigError
from microinspect.interfaces.config import ConfigModel, PipelineConfig
from microinspect.io.config import _dotted, _merge, validated

#: The MAVLink command that starts a sweep (see :class:`TriggerConfig`): MAV_CMD_USER_1.
TRIGGER_COMMAND = 31010



def _camera_spec(data: dict, where: str):
    """Validate a camera mapping as the camera module's CameraSpec (None when that module is not installed)."""
    try:
        from microinspect.io.camera_spec import CameraSpec
    except ImportError:  # the camera module is optional until a real camera is opened (dry runs on the simulator)
        return None
    try:
        return CameraSpec.model_validate(data)
    except ValidationError as e:
        first = next((x for x in e.errors() if x["type"] == "extra_forbidden"), e.errors()[0])
        loc = ".".join(str(x) for x in [where, *first["loc"]] if x != "")
        msg = first["msg"].removeprefix("Value error, ")
        if first["type"] == "extra_forbidden":  # a typo'd camera key: which one was meant
            from microinspect.io.config import _unknown_field

            msg = _unknown_field(CameraSpec, first["loc"])
        raise ValueError(f"{loc}: {msg}" if loc else msg) from None


class NavCameraConfig(BaseModel):
    """The navigation camera N: a CameraSpec (source, width, height, fps, layout, api, loop, stale_after_s,
    fourcc: the camera module's fields, given in this same mapping) plus how depth is obtained.

    ``kind``: "stereo" (a stereo pair, side-by-side in one image as a ZED appears over UVC, or two devices with
    ``right``; depth from the stereo calibration), "rgbd" (colour and a depth stream from two devices, ``depth``
    16-bit millimetres) or "mono-depth-stream" (same as rgbd for a camera whose depth is a separate stream of an
    already registered image).
    """

    model_config = ConfigDict(extra="allow", frozen=True)

    kind: Literal["rgbd", "stereo", "mono-depth-stream"] = Field(
        "stereo", description="how depth is obtained for the navigation frames")
    stereo_calibration: str | None = Field(
        None, description="stereo calibration (ROS camera_info 'left.yaml,right.yaml' pair or an OpenCV YAML), "
                          "kind stereo")
    right: dict[str, Any] | None = Field(None, description="the right eye as its own camera (kind stereo, layout mono)")
    depth: dict[str, Any] | None = Field(None, description="the depth stream's camera (kind rgbd / mono-depth-stream)")

    @model_validator(mode="after")
    def _check(self):
        if "source" not in (self.model_extra or {}):
            raise ValueError("source: field required (a device like /dev/video0, an index, a GStreamer pipeline, "
                             "an RTSP URL or a video file)")
        _camera_spec(self.spec_dict, "")
        if self.kind == "stereo" and not self.stereo_calibration:
            raise ValueError("stereo_calibration: kind 'stereo' needs a stereo calibration file")
        if self.kind != "stereo" and self.depth is None:
            raise ValueError(f"depth: kind {self.kind!r} needs the depth stream's camera (depth: {{source: ...}})")
        for key in ("right", "depth"):
            sub = getattr(self, key)
            if sub is not None:
                _camera_spec(sub, key)
        return self

    @property
    def spec_dict(self) -> dict[str, Any]:
        """The CameraSpec fields of this camera."""
        return dict(self.model_extra or {})

    def spec(self):
        """This camera's CameraSpec (needs :mod:`microinspect.io.camera_spec`)."""
        from microinspect.io.camera_spec import CameraSpec

        return CameraSpec.model_validate(self.spec_dict)


class CamerasConfig(ConfigModel):
    nav: NavCameraConfig
    ins: dict[str, Any] = Field(description="the inspection camera I: a CameraSpec mapping")

    @field_validator("ins")
    @classmethod
    def _ins(cls, v):
        if "source" not in v:
            raise ValueError("source: field required (the inspection camera's device, pipeline or file)")
        _camera_spec(v, "")
        return v

    def ins_spec(self):
        from microinspect.io.camera_spec import CameraSpec

        return CameraSpec.model_validate(self.ins)


class IntrinsicsConfig(ConfigModel):
    nav: str | None = Field(None, description="ROS camera_info YAML of N (replaces the calibration file's K_nav)")
    ins: str | None = Field(None, description="ROS camera_info YAML of I at the zoom flown (replaces K_ins)")


class MavlinkConfig(ConfigModel):
    """The link to the autopilot (PX4) and its gimbal manager."""

    url: str = Field("serial:/dev/ttyTHS1", description="'serial:/dev/ttyTHS1', '/dev/ttyTHS1', "
                                                        "'udpin:0.0.0.0:14540', 'udpout:HOST:PORT' or 'tcp:HOST:PORT'")
    baud: int = Field(921600, gt=0, description="serial baud rate (PX4's SER_TEL2_BAUD / MAV_1 port)")
    source_system: int = Field(1, ge=1, le=255, description="our sysid (the vehicle's, as a companion computer)")
    source_component: int = Field(191, ge=1, le=255, description="our compid (191 = MAV_COMP_ID_ONBOARD_COMPUTER)")
    target_system: int | None = Field(None, ge=1, le=255, description="the vehicle's sysid (None: first heard)")
    target_component: int | None = Field(None, ge=1, le=255, description="the gimbal manager's compid (None: found)")
    gimbal_device_id: int = Field(0, ge=0, le=255, description="gimbal device to address (0: all)")
    connect_timeout_s: float = Field(5.0, gt=0, description="wait this long for the heartbeat and the gimbal")
    claim_with: Literal["explicit", "self"] = Field("explicit", description="how control is claimed (see "
                                                                           "MavlinkGimbalLink)")
    estimate_clock_offset: bool = Field(True, description="map the autopilot's boot time to the companion clock")
    options: dict[str, Any] = Field(default_factory=dict, description="further MavlinkGimbalLink keyword options")

    @field_validator("url")
    @classmethod
    def _url(cls, v: str):
        if not v:
            raise ValueError("expected a serial device or udpin:/udpout:/tcp: URL")
        if v.startswith("serial:") and not v[len("serial:"):]:
            raise ValueError("'serial:' needs a device path, e.g. serial:/dev/ttyTHS1")
        return v


class TriggerConfig(ConfigModel):
    """What starts a sweep.

    key: Enter (or 's' then Enter) on the terminal, when stdin is a terminal; 'q' then Enter stops.
    mavlink: a COMMAND_LONG MAV_CMD_USER_1 (31010) addressed to our sysid/compid, param1 = 1 starts a sweep,
    param1 = 0 stops the one running; answered with COMMAND_ACK (docs/flying.md says why this command).
    """

    key: bool = Field(True, description="start a sweep on Enter (or 's' + Enter) when stdin is a terminal")
    mavlink: bool = Field(True, description="start a sweep on MAV_CMD_USER_1 (31010) addressed to us")


class ReadinessConfig(ConfigModel):
    camera_timeout_s: float = Field(5.0, gt=0, description="wait this long for a camera's first frame")
    fps_tolerance: float = Field(0.2, gt=0, lt=1, description="measured fps within this fraction of the spec's")
    fps_window_s: float = Field(1.0, gt=0, description="measure the frame rate over this long")


class DryRunConfig(ConfigModel):
    """``--dry-run``: the simulator's gimbal through MAVLink on 127.0.0.1 and cameras from the simulator (or the
    configured video files with cameras: config); a sweep starts by itself."""

    scene: str = Field("tree", description="simulated scene: tree, car or trap")
    cameras: Literal["auto", "sim", "sim-stereo", "config"] = Field(
        "auto", description="'sim': the simulator renders both cameras (RGB-D navigation camera); 'sim-stereo': "
                            "its stereo pair (ZED 2 at VGA) with the stereo depth a stereo drone computes; 'auto': "
                            "sim-stereo when cameras.nav.kind is stereo, else sim; 'config': the configured "
                            "cameras (video files)")
    seed: int = Field(0, description="simulator seed")
    max_time_s: float = Field(120.0, gt=0, allow_inf_nan=False,
                              description="simulated seconds after which the dry run stops")
    settle_s: float = Field(1.0, ge=0, allow_inf_nan=False, description="simulated seconds run after shutdown to watch the gimbal "
                                                   "reach neutral")
    pipeline: dict[str, Any] = Field(
        default_factory=lambda: {"segmentor": {"name": "color", "params": {}},
                                 "detector": {"name": "blob", "params": {}}},
        description="pipeline fields replaced in a dry run (the simulated scene is not the checkpoints' domain: by "
                    "default the colour segmentor and blob detector tuned for the scene)")


class FlyConfig(ConfigModel):
    """The whole ``microinspect fly`` configuration (see the module docstring)."""

    cameras: CamerasConfig
    calibration: str | None = Field(None, description="calibration file from 'microinspect calibrate'")
    intrinsics: IntrinsicsConfig = Field(default_factory=IntrinsicsConfig)
    mavlink: MavlinkConfig = Field(default_factory=MavlinkConfig)
    pipeline: PipelineConfig = Field(default_factory=PipelineConfig)
    trigger: TriggerConfig = Field(default_factory=TriggerConfig)
    readiness: ReadinessConfig = Field(default_factory=ReadinessConfig)
    dry_run: DryRunConfig = Field(default_factory=DryRunConfig)
    out_dir: str = Field("runs/flight", description="session folder: one run folder per inspection, the bag")
    record: bool = Field(True, description="record the session as a ROS 2 bag (OUT/flight.mcap)")
    record_compress: bool = Field(True, description="zstd-compress the bag's chunks (lossless) and PNG the inspection "
                                                    "images (raw frames at 15 Hz are ~30 MB/s; off saves CPU)")
    max_inspections: int | None = Field(None, ge=1, description="stop after this many inspections (None: on 'q')")

    def for_dry_run(self) -> FlyConfig:
        """This configuration with ``dry_run.pipeline`` merged over ``pipeline`` (components replaced whole)."""
        doc = self.model_dump(mode="python")
        # A component named here replaces the configured one whole (a checkpoint path means nothing to another one).
        base = self.pipeline.model_dump(mode="python")
        for k in ("segmentor", "detector", "tracker"):
            if k in self.dry_run.pipeline:
                base.pop(k)
        doc["pipeline"] = _merge(base, self.dry_run.pipeline)
        try:
            return FlyConfig.model_validate(doc)
        except ValidationError as e:
            first = e.errors()[0]
            raise ConfigError(f"dry_run.pipeline: {'.'.join(str(x) for x in first['loc'][1:])}: "
                              f"{first['msg']}") from None

    @property
    def calibration_path(self) -> str | None:
        """The calibration file: ``calibration``, else the pipeline section's."""
        return self.calibration or self.pipeline.calibration


_PATH_KEYS = (("calibration",), ("intrinsics", "nav"), ("intrinsics", "ins"), ("cameras", "nav", "stereo_calibration"),
              ("pipeline", "calibration"))
_CHECKPOINT_KEYS = (("pipeline", "segmentor", "params", "checkpoint"), ("pipeline", "detector", "params", "checkpoint"),
                    ("pipeline", "tracker", "params", "checkpoint"))
_SOURCE_KEYS = (("cameras", "nav"), ("cameras", "ins"), ("cameras", "nav", "right"), ("cameras", "nav", "depth"))


def _get(doc: dict, keys):
    node = doc
    for k in keys[:-1]:
        node = node.get(k) if isinstance(node, dict) else None
        if not isinstance(node, dict):
            return None, None
    return node, keys[-1]


def _resolve_paths(doc: dict, base: Path) -> dict:
    """Paths in the file relative to the file's folder (camera sources only when such a file exists)."""
    for keys in _PATH_KEYS:
        node, k = _get(doc, keys)
        if node is not None and isinstance(node.get(k), str):
            # a stereo pair 'left.yaml,right.yaml' is two paths
            node[k] = ",".join(str(p) if Path(p).is_absolute() else str(base / p) for p in node[k].split(","))
    for keys in _CHECKPOINT_KEYS:
        node, k = _get(doc, keys)
        if node is not None and isinstance(node.get(k), str) and not Path(node[k]).is_absolute():
            node[k] = str(base / node[k])
    for keys in _SOURCE_KEYS:
        node, k = _get(doc, keys + ("source",))
        if node is None:
            continue
        src = node.get(k)
        if isinstance(src, str) and not Path(src).is_absolute() and "!" not in src and "://" not in src \
                and (base / src).exists():
            node[k] = str(base / src)
    return doc


def build_fly_config(data: dict, overrides: dict[str, Any] | None = None, source: str = "fly config",
                     base: Path | None = None) -> FlyConfig:
    """A validated FlyConfig from a mapping plus dotted overrides; relative paths against ``base``."""
    doc = _merge(data, _dotted(overrides or {}))
    if base is not None:
        doc = _resolve_paths(doc, base)
    try:
        return validated(FlyConfig, doc, None, source)
    except ConfigError as e:  # a field the command line set: name the --set, not the file that lacks it
        for key in overrides or {}:
            if str(e).startswith(f"{source}: {key}: "):
                raise ConfigError(f"--set {key}: {str(e).removeprefix(f'{source}: {key}: ')}") from None
        raise


def load_fly_config(path, overrides: dict[str, Any] | None = None) -> FlyConfig:
    """Load a drone YAML file (paths in it relative to it) and apply dotted overrides."""
    from microinspect.io.config import read_yaml_mapping

    p = Path(path)
    data = read_yaml_mapping(p, "drone config file")
    return build_fly_config(data, overrides, str(p), p.resolve().parent)
