"""What happens to a capture once it is taken: detect -> back-project -> register -> update the zero-offset.

:class:`CaptureProcessor` is handed to the sweep executor (:class:`~microinspect.pipeline.sweep.SweepExecutor`),
which only decides *when* to capture. Each step is optional: no detector, registration off, no estimator.

* **Detect** the micro-targets in the inspection image and **back-project** each to the surface in N, on the plane
  through the window's target point parallel to the inspection image (:func:`back_project`).
* **Register** the capture against the navigation frame of the same instant
  (:func:`~microinspect.perception.registration.register_capture`): the measured footprint centre against the
  window centre is the paper's angular error, measured automatically.
* **Update** the zero-offset estimate (:class:`~microinspect.pipeline.refinement.BiasEstimator`) with the
  registration and apply it to the corrected link (:class:`~microinspect.gimbal.correction.CorrectedGimbalLink`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry.kinematics import KinematicModel
from microinspect.geometry.pointing import depth_along_ins_axis, ins_pixels_to_nav
from microinspect.gimbal.correction import CorrectedGimbalLink
from microinspect.interfaces import Detection, GimbalState, InspectionFrame, MicroDetector, NavFrame
from microinspect.interfaces.config import PipelineConfig
from microinspect.perception.registration import Registration, angular_error_from_registration, register_capture
from microinspect.pipeline.bias_measurements import BiasMeasurement
from microinspect.pipeline.refinement import BiasEstimator, BiasUpdate

#: ``event(kind, message, level)``: how the processor reports what it did (the executor's event log).
EventSink = Callable[[str, str, int], None]


def back_project(detections: list[Detection], model: KinematicModel, G_R_Gt, depth_I_m) -> list[Detection]:
    """The detections with ``p_N`` set: each centre back on the surface in N (:func:`~microinspect.geometry.
    pointing.ins_pixels_to_nav`), in the same order; ``depth_I_m`` a scalar or one per detection."""
    if not isinstance(model, KinematicModel):
        raise InputError(f"back_project: expected a KinematicModel, got {type(model).__name__}")
    if len(detections) == 0:
        return []
    p_N = ins_pixels_to_nav(model, G_R_Gt, np.array([d.center_uv for d in detections], dtype=float), depth_I_m)
    return [replace(d, p_N=tuple(float(v) for v in p)) for d, p in zip(detections, p_N, strict=True)]


@dataclass(frozen=True, eq=False)
class ProcessedCapture:
    """What processing one capture gave.

    Attributes:
        detections: the micro-targets, back-projected (``p_N``) when the window's depth is known.
        depth_I_m: the window's range along the inspection axis (the plane through its target point).
        registration: the registration (None when off or impossible).
        measured_error_rad: the paper's metric from the registered footprint centre (NaN: none).
        bias_update: the estimator's update from this capture (None without an estimator or a registration).
    """

    detections: list[Detection]
    depth_I_m: float
    registration: Registration | None
    measured_error_rad: float
    bias_update: BiasUpdate | None


class CaptureProcessor:
    """Detection, registration and zero-offset estimation for the captures of a sweep (see the module docstring).

    Args:
        model: the kinematic model (calibration).
        config: the pipeline configuration (``detect``, ``registration``).
        detector: the micro detector, or None.
        estimator: the zero-offset estimator, or None (refinement off).
        link: the corrected link the estimate is applied to (needed with an estimator).
    """

    def __init__(self, model: KinematicModel, config: PipelineConfig, detector: MicroDetector | None = None,
                 estimator: BiasEstimator | None = None, link: CorrectedGimbalLink | None = None):
        if estimator is not None and not isinstance(link, CorrectedGimbalLink):
            raise InputError("a zero-offset estimator needs the CorrectedGimbalLink it corrects; build the executor "
                             "with build_executor")
        self.model, self.config = model, config
        self.detector = detector
        self.estimator = estimator
        self.link = link

    def process(self, frame: NavFrame, insp: InspectionFrame, state: GimbalState, center_uv, depth_m: float,
                task: int, event: EventSink, *, ins_mask: np.ndarray | None = None) -> ProcessedCapture:
        """Process one capture of window ``task`` (its centre ``center_uv`` at ``depth_m`` in ``frame``).

        ``ins_mask`` (H, W) bool is the surface in the inspection image, for a board registered on its border.
        """
        # The window's range along the inspection axis: the plane through the window's target point.
        p_N = self.model.K_nav.backproject(center_uv, depth_m)
        depth_I = float(depth_along_ins_axis(self.model, state.G_R_Gt, p_N))
        K = self.model.K_ins
        h, w = np.shape(insp.rgb)[:2]
        sized = (h, w) == (K.height, K.width)
        if not sized:  # its pixels are not the calibration's: nothing can be placed through K_ins
            event("inspection_size", f"inspection frame is {w}x{h} px but the calibration's inspection camera is "
                                     f"{K.width}x{K.height}: its detections are not placed on the surface and it is "
                                     "not registered; capture at the calibrated resolution or calibrate at this one",
                  logging.WARNING)
        detections: list[Detection] = []
        if self.detector is not None and self.config.detect:
            detections = self.detector.detect(insp.rgb)
            if detections and depth_I > 0 and sized:
                detections = back_project(detections, self.model, state.G_R_Gt, depth_I)
        if not sized:
            return ProcessedCapture(detections, depth_I, None, math.nan, None)
        reg, measured, update = self._register(frame, insp, state, center_uv, depth_I, task, event, ins_mask)
        return ProcessedCapture(detections, depth_I, reg, measured, update)

    def _register(self, frame, insp, state: GimbalState, center_uv, depth_I: float, task: int, event: EventSink,
                  ins_mask):
        """(registration, measured error, estimator update) of one capture."""
        rc = self.config.registration
        if not rc.enabled or not depth_I > 0:
            return None, math.nan, None
        try:
            reg = register_capture(frame.rgb, insp.rgb, self.model, state.G_R_Gt, depth_I, method=rc.method,
                                   nav_depth_m=frame.depth_m, ins_mask=ins_mask)
        except InputError as e:  # e.g. images that do not match the calibration's sizes: say so, keep flying
            event("no_registration", str(e), logging.WARNING)
            return None, math.nan, None
        if not reg.ok:
            return reg, math.nan, None
        measured = float(angular_error_from_registration(reg, center_uv, self.model.K_nav))
        if self.estimator is None:
            return reg, measured, None
        # A texture match goes in as a point, its template halves' spread not as an interval (as it does into
        # measurements.jsonl, the batch fit and the mosaic): taken as intervals in flight, the car's GPS-noise
        # runs pointed worse (seeds 4 and 6 at 1.0 m: true error 0.31 -> 0.37 and 0.17 -> 0.25 deg).
        m = BiasMeasurement(stamp_s=frame.stamp_s, G_R_Gt_reported=np.asarray(state.reported, dtype=float),
                            depth_I_m=depth_I, measured_center_uv=np.asarray(reg.measured_center_uv, float),
                            sigma_px=rc.sigma_px, quality=float(reg.quality), task=task,
                            direction_uv=reg.direction_uv, tolerance_px=reg.tolerance_px)
        update = self.estimator.update(m)
        if update.accepted:
            self.link.set_offset(self.estimator.offset)
            off = self.estimator.offset
            event("zero_offset", f"zero-offset estimate pan {off.pan_deg:+.3f} deg, tilt {off.tilt_deg:+.3f} deg "
                                 f"({self.estimator.n_accepted} measurements)", logging.INFO)
        else:
            event("measurement_rejected", f"registration not used: {update.reason}", logging.INFO)
        return reg, measured, update
