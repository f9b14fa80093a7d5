"""The simulator's configuration: the rig's cameras and every field that defines a run (validated by pydantic; an
error names the field). :class:`SimConfig` is what :class:`~microinspect.sim.env.SimEnv` is built from."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, ValidationError, field_validator

from microinspect.errors import ConfigError, InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.interfaces.config import ConfigModel

Vec3 = tuple[float, float, float]

#: The simulated rig (reference facts): navigation 640x480 at 120 deg HFOV, inspection 1280x720 at 12 deg.
NAV_INTRINSICS = Intrinsics.from_hfov(640, 480, 120.0)
INS_INTRINSICS = Intrinsics.from_hfov(1280, 720, 12.0)


def ins_intrinsics(hfov_deg: float) -> Intrinsics:
    if not 1.0 <= float(hfov_deg) <= 90.0:
        raise InputError(f"inspection hfov_deg: expected 1..90 degrees, got {hfov_deg}")
    if float(hfov_deg) == 12.0:
        return INS_INTRINSICS
    return Intrinsics.from_hfov(1280, 720, float(hfov_deg))


# --- configuration ----------------------------------------------------------------------------------------------


class DisturbanceConfig(ConfigModel):
    """A force applied at the centre of mass (sim/disturbance.py). The paper's: (-50, -100, 0) N in 'nav'."""

    force_N: Vec3 = Field(description="force in `frame`, newtons")
    frame: Literal["world", "body", "nav"] = Field("nav", description="world (W, z up), body (FLU) or nav (N optical)")
    start_s: float = Field(ge=0.0, description="simulation time at which it starts")
    duration_s: float = Field(0.004, gt=0.0, le=10.0, description="how long it acts (0.004 s: the paper's one step)")


class WindConfig(ConfigModel):
    """Mean wind plus first-order gusts (sim/disturbance.py Wind)."""

    mean_mps: Vec3 = Field((0.0, 0.0, 0.0), description="mean wind velocity in W, m/s")
    gust_std_mps: float = Field(0.0, ge=0.0, le=10.0, description="gust standard deviation per axis, m/s")
    correlation_time_s: float = Field(2.0, gt=0.0, description="gust correlation time, s")
    drag_coeff: float = Field(0.06, ge=0.0, description="0.5 rho Cd A, N s^2/m^2")


class GimbalConfig(ConfigModel):
    """The gimbal's behaviour and its (true) non-idealities."""

    mode: Literal["lock", "follow"] = Field("lock", description="lock: horizon-stabilised; follow: body-relative")
    max_rate_deg_s: float = Field(120.0, gt=0.0, le=1000.0, description="slew rate limit per axis")
    zero_offset_deg: Vec3 = Field((0.0, 0.0, 0.0), description="boot bias (yaw, roll, pitch): true = reported + offset")
    rotation_centre_offset_m: Vec3 = Field((0.0, 0.0, 0.0), description="induced translation Gt_t_G, metres")
    mount_rotvec_deg: Vec3 = Field((0.0, 0.0, 0.0), description="camera mounting misalignment C_R_Gt as axis*angle")
    mount_offset_m: Vec3 = Field((0.0, 0.0, 0.0), description="camera mounting offset C_t_Gt, metres")
    initial_pitch_deg: float = Field(0.0, ge=-135.0, le=45.0, description="horizon pitch held at reset")

    @field_validator("zero_offset_deg")
    @classmethod
    def _v_offset(cls, v):
        if max(abs(x) for x in v) > 10.0:
            raise ValueError("zero-offsets are small boot biases: expected at most 10 deg each")
        return v

    @field_validator("rotation_centre_offset_m", "mount_offset_m")
    @classmethod
    def _v_small(cls, v):
        if math.sqrt(sum(x * x for x in v)) > 0.1:
            raise ValueError("a mechanical offset of at most 0.1 m is expected")
        return v

    @field_validator("mount_rotvec_deg")
    @classmethod
    def _v_rot(cls, v):
        if math.sqrt(sum(x * x for x in v)) > 10.0:
            raise ValueError("a mounting misalignment of at most 10 deg is expected")
        return v


class RenderConfig(ConfigModel):
    """What the cameras render."""

    nav: bool = Field(True, description="render navigation RGB + depth frames at nav_rate_hz")
    segmentation: bool = Field(False, description="also render ground-truth segmentation with every nav frame")
    shadows: bool = Field(False, description="sun shadows (about 3x the render cost on a software renderer)")
    inspection_samples: int = Field(4, ge=0, le=16, description="anti-aliasing samples of inspection captures")
    ins_hfov_deg: float = Field(12.0, ge=1.0, le=90.0,
                                description="inspection camera horizontal field of view at start (zoom); "
                                            "SimEnv.set_inspection_hfov changes it in flight")
    min_depth_m: float = Field(0.2, gt=0.0, description="navigation depth below this is NaN (too close)")
    max_depth_m: float = Field(19.0, gt=0.0, description="navigation depth beyond this (or no return) is +inf")


class SimConfig(ConfigModel):
    """Everything that defines a simulation run (validated; an error names the field)."""

    scene: str = Field("tree", description="scene name: tree, car or trap")
    scene_seed: int = Field(0, ge=0, description="seed of the scene's layout (fixed for the life of an env)")
    day: int = Field(0, ge=0, le=365, description="day of the scene (microinspect.sim.days): 0 is the scene as "
                                                 "built; day N has its micro-targets changed N times and the drone "
                                                 "starting elsewhere")
    seed: int = Field(0, ge=0, description="seed of the noise (GPS, IMU, wind); reset(seed=...) overrides it")
    gps_noise_m: float = Field(0.0, ge=0.0, le=10.0, allow_inf_nan=False,
                               description="GPS position noise sigma per axis, metres")
    gps_rate_hz: float = Field(10.0, gt=0.0, le=100.0, description="GPS fix rate")
    height_source: Literal["gps", "baro"] = Field(
        "gps", description="height source of the estimator: 'gps' (the GPS noise acts per axis, in 3-D, as in the "
                           "paper's noise study) or 'baro' (a barometer holds the height; the noise acts horizontally)")
    physics_dt_s: float = Field(1.0 / 360.0, ge=0.0002, le=0.004, description="MuJoCo time step (2.8 ms)")
    control_decimation: int = Field(3, ge=1, le=20, description="physics steps per control/estimator step (120 Hz)")
    step_s: float | None = Field(None, gt=0.0, le=10.0, description="time one step() advances; default 1/nav_rate_hz")
    nav_rate_hz: float = Field(30.0, gt=0.0, le=120.0, description="navigation camera frame rate")
    disturbances: tuple[DisturbanceConfig, ...] = Field((), description="timed forces")
    wind: WindConfig | None = Field(None, description="wind with gusts (None: still air)")
    gimbal: GimbalConfig = Field(default_factory=GimbalConfig)
    render: RenderConfig = Field(default_factory=RenderConfig)
    tilt_limit_deg: float = Field(30.0, gt=0.0, lt=90.0, description="controller tilt limit (PX4 MPC_TILTMAX_AIR)")
    vel_limit_mps: float = Field(1.0, gt=0.0, le=20.0, description="controller horizontal speed limit")

    @field_validator("scene")
    @classmethod
    def _v_scene(cls, v):
        from microinspect.sim.scenes import SCENES

        if v not in SCENES and v != "probe":
            raise ValueError(f"unknown scene {v!r}; expected one of: {', '.join(SCENES)}")
        return v

    @property
    def control_dt_s(self) -> float:
        return self.physics_dt_s * self.control_decimation

    @classmethod
    def build(cls, **kwargs) -> SimConfig:
        """Like the constructor, but a bad value raises :class:`ConfigError` naming the field (for CLIs)."""
        try:
            return cls(**kwargs)
        except ValidationError as e:
            first = e.errors()[0]
            where = ".".join(str(x) for x in first["loc"]) or "config"
            opt = _OPTION_OF.get(where)
            where = f"{where} ({opt})" if opt else where
            raise ConfigError(f"simulator config: {where}: {first['msg'].removeprefix('Value error, ')}") from None


#: The command-line option that sets a simulator field (run, sim, ros2 sim, evaluate), named in its error.
_OPTION_OF = {"scene": "--scene", "seed": "--seed", "gps_noise_m": "--gps-noise", "nav_rate_hz": "--nav-rate",
              "scene_seed": "--scene-seed"}
