"""The pipeline's configuration: one typed tree, a help text per field, validated by pydantic.

Everything the paper calls use-case specific lives here (checkpoints, overlap, occupancy, dwell, cameras,
calibration). YAML loading is at the edge (:func:`microinspect.io.config.load_config`); an invalid value raises a
ConfigError naming the field.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class ConfigModel(BaseModel):
    """The base of every configuration model (pipeline, simulator, flight, ROS 2 node): frozen, and an unknown
    field is refused rather than ignored, and so is a NaN or infinite number ("Input should be a finite number").
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ComponentConfig(ConfigModel):
    """A component picked by name from its registry, with keyword arguments for its constructor."""

    name: str = Field(description="backend name in the component registry")
    params: dict[str, Any] = Field(default_factory=dict, description="keyword arguments for the backend")


class PartitionConfig(ConfigModel):
    overlap: float = Field(0.0, ge=0.0, lt=1.0, description="window overlap o in [0, 1) (Algorithm 1)")
    occupancy: float = Field(0.5, gt=0.0, le=1.0, description="occupancy threshold tau in (0, 1] (sim 0.5, real 0.3)")
    variant: Literal["complete", "paper"] = Field(
        "complete", description="'complete': coverage-complete grid; 'paper': Algorithm 1 as printed"
    )
    order: Literal["serpentine", "paper"] = Field("serpentine", description="window visit order")


class SettleConfig(ConfigModel):
    angle_tol_deg: float = Field(0.1, gt=0.0, description="capture when the inspection axis is this close to the setpoint")
    rate_tol_deg_s: float = Field(
        1.0, gt=0.0, description="... and the gimbal turns slower than this: at 1 deg/s a 10 ms exposure smears 1 px at 12 deg HFOV"
    )
    hold_s: float = Field(0.0, ge=0.0, description="settled for at least this long before capturing")
    relative: bool = Field(
        True, description="judge the rate relative to the window's line of sight (the gimbal's angular velocity "
                          "minus the tracked window's, both in the vehicle frame) when that motion is known: what "
                          "smears a capture is the target's image moving; at close range a window the drone drifts "
                          "past moves several deg/s and a gimbal following it is settled on it")
    relative_within_m: float | None = Field(
        None, gt=0.0, description="... only for windows nearer than this; null: at every range (a drone drifting "
                                  "at 0.1 m/s moves a window's line of sight 1.9 deg/s at 3 m, which smears a 12 deg "
                                  "capture by 2 px in 10 ms even with the gimbal held still)")
    max_smear_px: float | None = Field(
        1.0, gt=0.0, description="... and slower than smears this many inspection pixels in one exposure: the rate "
                                 "tolerance follows the zoom (0.94 deg/s at 12 deg HFOV, 0.29 deg/s at 3.7 deg); "
                                 "null: rate_tol_deg_s alone")
    exposure_s: float = Field(0.01, gt=0.0, description="inspection camera exposure time, for max_smear_px")


class TrackingConfig(ConfigModel):
    """The executor's check of the tracked surface. When a track counts as lost (a jump, a scale step, too little of
    the box in view) is the tracker's own setting: ``tracker.params`` (e.g. ``max_jump_frac``, ``max_scale_step``;
    docs/perception.md lists them with their defaults)."""

    drift_check: bool = Field(
        True, description="check the tracked similarity against the surface's outline every frame where the "
                          "segmented surface is compact and wholly in view (a sticky trap, a panel); a drift beyond "
                          "drift_tol_px re-anchors the track on the outline, with an event")
    drift_tol_px: float = Field(1.5, gt=0, description="largest disagreement, navigation pixels at the windows, "
                                                       "between the tracked similarity and the outline's")


class RegistrationConfig(ConfigModel):
    """Cross-camera registration of each capture (where the inspection image really lies in the navigation image)."""

    enabled: bool = Field(True, description="register every capture: the measured footprint centre gives the "
                                            "paper's angular error automatically, and feeds the bias estimator")
    method: Literal["ecc", "phase"] = Field("ecc", description="sub-pixel refinement: ECC or phase correlation")
    sigma_px: float = Field(0.3, gt=0.0, description="standard deviation of a measured centre, navigation pixels")


class RefineConfig(ConfigModel):
    """Online estimation of the gimbal's zero-offset (pan/tilt bias) from the registrations."""

    # On by default: the zero reference moves at every power cycle, and with no drift the estimate stays within
    # about 0.03 deg of zero (simulator: tree 0.003 deg, car 0.026 deg), costing nothing measurable.
    enabled: bool = Field(True, description="correct the pointing online with the estimated zero-offset")
    prior_sigma_deg: float = Field(2.0, gt=0.0, description="prior uncertainty of the zero-offset per axis")
    process_sigma_deg_per_s: float = Field(0.002, ge=0.0, description="random walk of the zero-offset")
    gate_chi2: float = Field(13.8, gt=0.0, description="Mahalanobis gate (chi-square, 2 dof) for outliers")
    min_quality: float = Field(0.8, ge=0.0, le=1.0, description="least registration quality accepted")


class PipelineConfig(ConfigModel):
    """The whole pipeline configuration."""

    segmentor: ComponentConfig = Field(default_factory=lambda: ComponentConfig(name="color"))
    # The paper tracks with Median Flow ("medianflow", still one line away). Sparse flow with a RANSAC similarity
    # ("flow") is the default: in the simulator Median Flow's box drifted ~3.5 px (1.1 deg) during a still hover
    # in front of the car, and sparse flow also measures the in-plane rotation a rolling drone causes.
    tracker: ComponentConfig = Field(default_factory=lambda: ComponentConfig(name="flow"))
    detector: ComponentConfig = Field(default_factory=lambda: ComponentConfig(name="blob"))
    partition: PartitionConfig = Field(default_factory=PartitionConfig)
    settle: SettleConfig = Field(default_factory=SettleConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    registration: RegistrationConfig = Field(default_factory=RegistrationConfig)
    refine: RefineConfig = Field(default_factory=RefineConfig)
    feedback: bool = Field(True, description="surface-tracking feedback; false = the paper's open-loop baseline")
    feedforward: bool | None = Field(None, description="send the window's line-of-sight rate with every setpoint as "
                                                       "the gimbal's rate feed-forward (PX4 forwards it to the "
                                                       "device) and settle on the filtered line of sight; null (the "
                                                       "default): wherever the link's setpoints carry a rate "
                                                       "(in-process and PX4; not ArduPilot, which drops a setpoint "
                                                       "with both angles and rates). docs/flying.md")
    dwell_s: float = Field(2.0, gt=0.0, description="longest time spent on one window (robot clock)")
    depth_range_m: tuple[float, float] = Field((0.2, 19.0), description="valid navigation depth range, metres")
    max_attempts: int = Field(2, ge=1, description="visits per window before it is given up (1 = no revisit)")
    max_sweeps: int = Field(2, ge=1, description="sweeps per run: the first, then passes over the gaps left")
    failed_refly: int = Field(
        1, ge=0, description="with feedback: times a window that failed (not captured after max_attempts visits) "
                             "is flown again, max_attempts visits each, at the end of its sweep (a 'refly' "
                             "event), where no later sweep would reach it: the coverage map holds its area covered, "
                             "or no further sweep is to fly; 0: a failed window is given up at once")
    failed_retry_sweeps: int = Field(
        1, ge=0, description="... and, where gap sweeps are flown (max_sweeps >= 2), up to this many more while "
                             "the sweep before left a window failed (not captured after max_attempts visits and "
                             "its failed_refly re-flights): a failed window of the last sweep is a whole window of "
                             "surface lost, and the drone's motion that kept it from settling passes")
    gap_min_pixels: int = Field(
        40, ge=1, description="a later sweep runs only when at least this many surface pixels are left uncovered"
    )
    calibration: str | None = Field(None, description="calibration file from 'microinspect calibrate' (None: simulator truth)")
    detect: bool = Field(True, description="run the micro detector on every capture")

    @field_validator("depth_range_m")
    @classmethod
    def _range(cls, v):
        lo, hi = v
        if not 0 < lo < hi:
            raise ValueError(f"expected 0 < min < max, got {v}")
        return v

    @model_validator(mode="after")
    def _feedback_needs_tracker(self):
        if self.feedback and not self.tracker.name:
            raise ValueError("feedback: true needs a tracker name")
        return self
