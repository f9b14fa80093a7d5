"""The sweep executor: the paper's pipeline (its Figs. "pipeline" and "freqs") as a state machine over frames.

    acquire the surface -> partition -> visit each window -> sweep done -> re-partition (over the gaps)

Partitioning runs only at sweep start or after a lost track. Every navigation frame: the tracker's offset moves the
current window centre, the window's robust depth and the kinematic model give pan/tilt (the exact solver when the
model has offsets), and the gimbal is commanded. Each window is held for at most the dwell time measured on the
robot's clock; the inspection frame is captured as soon as the gimbal has settled on the setpoint, which ends the
dwell early. A window whose capture failed is revisited at the end of the sweep, and the executor keeps a map of
what its captures covered on the tracked surface, so the next sweep partitions only the gaps left by wobble.

Tracking that knows when it drifts: where the segmented surface is compact and wholly in view (a sticky trap, a
panel), its outline (:func:`~microinspect.perception.trackers.surface_anchor`) is an absolute measurement of where
the surface is. Every frame the tracked similarity is pulled towards it (``ANCHOR_GAIN``); a disagreement beyond
``tracking.drift_tol_px`` at the windows still to visit re-anchors the track on the outline with a
``track_drift`` event. (Flow features on a plain board are few; topped up from the background beside it they
follow the background, which moves differently by parallax: at 1.5 m that put the trap's windows 4-14 px off.)

Every command carries the window setpoint's body-relative (pan, tilt) rate (``rate_rad_s``: the smoothed finite
difference of successive setpoints of the same window, NaN on a new window, a re-partition or a re-anchor), for a
gimbal that feeds it forward. With ``settle.relative`` the settle test is relative to the moving setpoint's
line of sight wherever its motion is known (:meth:`SweepExecutor._settled`): a window the drone drifts past moves
(several deg/s at close range), and what smears a capture is the target's image moving, not the gimbal turning.
With the feed-forward (``feedforward``; by default wherever the link's setpoints carry a rate) the window's line
of sight is filtered in the earth frame with the vehicle's tilt as the filter's input
(:mod:`microinspect.pipeline.los_filter`): the filtered direction is the setpoint, its rate the feed-forward, and
the settle test judges the smear predicted from them, the corners' included (:meth:`SweepExecutor._los_observe`).

Each capture is registered against the navigation frame of the same instant
(:mod:`microinspect.perception.registration`): the measured footprint centre against the window centre is the
paper's angular error, measured automatically. With the colour segmentor, the inspection image's surface colour
lets a plain board be registered on its border (``ins_mask`` of
:func:`~microinspect.perception.registration.register_capture`). With ``config.refine.enabled`` a recursive estimator
(:mod:`microinspect.pipeline.refinement`) turns those measurements into the gimbal's zero-offset, and the link's
correction (:class:`~microinspect.gimbal.correction.CorrectedGimbalLink`) applies it to the following windows.

``feedback=False`` reproduces the paper's open-loop baseline: one sweep, no tracker, window centres and their angles fixed at
partition time.

Everything abnormal that can happen in flight (no surface, no valid depth, a lost track, no gimbal report, a lost
link, a frame stamped out of order or of another size than the calibration's: ``nav_stamp``, ``nav_size``, the
frame skipped) is an event with a reason in the log, never an exception.

The module stays whole although it is over 700 lines: about 580 of them are the one state machine of
:class:`SweepExecutor`, whose acquire, visit and capture steps share its state, and the rest are the values it emits.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import cv2
import numpy as np

from microinspect.errors import InputError
from microinspect.geometry.frames import rotation_from_quat_wxyz
from microinspect.geometry.kinematics import KinematicModel
from microinspect.geometry.metrics import angle_between, angular_error_rad
from microinspect.geometry.pointing import GimbalAngles, point_at
from microinspect.geometry.transforms import gimbal_rotation
from microinspect.gimbal.correction import CorrectedGimbalLink
from microinspect.interfaces import (
    Detection,
    GimbalLink,
    GimbalState,
    InspectionFrame,
    MicroDetector,
    NavFrame,
    SurfaceMask,
    SurfaceSegmentor,
    SurfaceTracker,
)
from microinspect.interfaces.config import PipelineConfig
from microinspect.interfaces.values import ZeroOffset
from microinspect.perception.registration import Registration
from microinspect.perception.segmentors import ColorSegmentor
from microinspect.perception.trackers import SurfaceAnchor, anchor_similarity, surface_anchor
from microinspect.pipeline.capture import CaptureProcessor
from microinspect.pipeline.los_filter import (
    LineOfSightFilter,
    earth_from_vehicle_vector,
    tilt_acceleration_V,
    vehicle_from_earth_vector,
)
from microinspect.pipeline.refinement import BiasEstimator
from microinspect.pipeline.similarity import Similarity
from microinspect.planning.depth import window_depth
from microinspect.planning.partition import (
    Window,
    partition_complete,
    partition_fast,
    visit_order,
    window_size,
)

log = logging.getLogger("microinspect.sweep")

#: Weight of the newest finite difference in the smoothed setpoint rate (exponential smoothing per frame).
SETPOINT_RATE_SMOOTHING = 0.5
#: Share of the disagreement with the surface's outline taken out of the tracked similarity every frame (the
#: outline is noisier frame to frame than the tracker, but does not drift); beyond the tolerance, all of it.
ANCHOR_GAIN = 0.2
#: The same for the line-of-sight rate (the feed-forward and the relative settle test). What moves the window's
#: line of sight (the drone's drift, its heading's wobble) changes within a few frames: a lagging rate cost more
#: than the noise of one finite difference (car, GPS 1 m: next-frame error 1.1 / 1.5 deg/s pitch / yaw rms without
#: smoothing, 1.2 / 1.7 at 0.5).
LOS_RATE_SMOOTHING = 1.0
#: With the feed-forward, the line of sight's rate counts as known only while its frame-to-frame change stays
#: below this share of the settle rate tolerance.
LOS_STEADY_FRACTION = 1.0
#: A navigation frame that comes more than this long after the previous one (and more than four typical frame
#: intervals) is reported as a gap in the navigation stream (``nav_gap``): a stalled camera or dropped frames.
NAV_GAP_S = 0.5
#: With the feed-forward, the line of sight is filtered (:class:`~microinspect.pipeline.los_filter.LineOfSightFilter`):
#: the jitter of one measured setpoint direction (deg) and the process noise of the filter (rad^2/s^3).
LOS_MEAS_SIGMA_DEG = 0.05
LOS_ACCEL_NOISE = 1e-3
#: ... the setpoint sent is the filtered direction (a raw setpoint's jitter steps the gimbal's goal every frame),
#: and its rate the filtered rate this long ahead (the input held), seconds. The settle test then adds what smears
#: the frame's corners but not its centre, weighted by how far the corners lie from the centre (``tan`` of half the
#: diagonal field of view): the camera's turn about its axis and the range's relative rate (a drone closing in at
#: 1 m/s on a window 4 m away smears a 12 deg frame's corners by 1.8 px in 10 ms).
LOS_FF_AHEAD_S = 0.033


def _vehicle_from_gimbal_base(state: GimbalState) -> np.ndarray:
    """``V_R_G = V_R_Gt G_R_Gt^T`` of one report (its quaternion in V and its body-relative rotation); the state
    must carry ``quat_wxyz_V``."""
    return rotation_from_quat_wxyz(state.quat_wxyz_V) @ np.asarray(state.reported, dtype=float).T


class Phase(StrEnum):
    ACQUIRE = "acquire"
    VISIT = "visit"
    DONE = "done"


class WindowStatus(StrEnum):
    """A window's fate in its sweep."""

    PENDING = "pending"  # still to visit (or to revisit)
    CAPTURED = "captured"
    FAILED = "failed"  # not captured after ``max_attempts`` visits (and each of its re-flights)
    REPLANNED = "replanned"  # dropped by a lost track; the re-partition covers it again


@dataclass
class WindowTask:
    """One window of a sweep and its fate."""

    index: int
    sweep: int
    window: Window
    attempts: int = 0
    status: WindowStatus = WindowStatus.PENDING
    fixed_angles: GimbalAngles | None = None  # open loop: angles computed at partition time
    fixed_depth_m: float | None = None
    reflown: int = 0  # times flown again after failing (``failed_refly``), max_attempts visits each
    given_up: bool = False  # failed for good in its sweep (its ``window_failed`` event is out)


@dataclass(frozen=True, eq=False)
class CaptureRecord:
    """One captured inspection frame and what the pipeline knew when it took it.

    ``est_error_rad`` is the paper's angular error computed from the estimated footprint centre (the inspection
    principal point mapped into the navigation image through the model with the reported gimbal attitude) against
    the window centre, both in the navigation image.
    """

    task: int
    sweep: int
    attempt: int
    stamp_s: float
    window: Window
    center_uv: tuple[float, float]
    depth_m: float
    setpoint: GimbalAngles
    G_R_Gt: np.ndarray
    rate_rad_s: float
    footprint_uv: np.ndarray  # (4, 2) estimated inspection footprint corners in the capture's navigation frame
    est_error_rad: float
    detections: list[Detection]
    image: np.ndarray | None = None
    depth_I_m: float = math.nan  # the window's range along the inspection axis
    reported_G_R_Gt: np.ndarray | None = None  # the gimbal's own report, before the zero-offset correction
    registration: Registration | None = None  # None when registration is off
    measured_error_rad: float = math.nan  # the paper's metric from the registered footprint centre (NaN: none)
    zero_offset: ZeroOffset | None = None  # the correction the gimbal was pointed with
    bias_update: object | None = None  # the estimator's update from this capture (refinement on)


@dataclass
class Event:
    stamp_s: float
    kind: str
    message: str


@dataclass
class StepOutput:
    """What one navigation frame did (for recorders, overlays and tests)."""

    stamp_s: float
    phase: Phase
    task: int | None = None
    center_uv: tuple[float, float] | None = None
    depth_m: float | None = None
    setpoint: GimbalAngles | None = None
    captures: list[CaptureRecord] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)

    @property
    def capture(self) -> CaptureRecord | None:
        """The frame's last capture (a frame may capture one window and then, the gimbal already there, the
        next: ``captures`` has them all)."""
        return self.captures[-1] if self.captures else None


def _box_xywh(bbox) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = bbox
    return (float(x0), float(y0), float(x1 - x0), float(y1 - y0))


def build_executor(model: KinematicModel, config: PipelineConfig, segmentor: SurfaceSegmentor,
                   tracker: SurfaceTracker | None, link: GimbalLink, capture: Callable[[], InspectionFrame | None],
                   detector: MicroDetector | None = None, *, keep_images: bool = True,
                   zero_offset: ZeroOffset | None = None, planner=None) -> SweepExecutor:
    """A :class:`SweepExecutor` with its collaborators built from the configuration: the gimbal link wrapped in a
    :class:`~microinspect.gimbal.correction.CorrectedGimbalLink` when a zero-offset is known at start (the
    calibration file's ``gimbal_zero_offset_deg``) or ``config.refine.enabled`` estimates one, the zero-offset
    estimator (refinement on), and the :class:`~microinspect.pipeline.capture.CaptureProcessor` with the detector.

    Args:
        model: the kinematic model (from the calibration file).
        config: the pipeline configuration.
        segmentor: finds the surface at each partitioning.
        tracker: follows the surface between partitionings (ignored with ``config.feedback`` false).
        link: the gimbal (body-relative commands and states).
        capture: returns the current inspection frame (or None when the camera has none).
        detector: the micro detector, or None.
        keep_images: keep each capture's image in its record (a run folder writer drops it once on disk).
        zero_offset: the gimbal's zero-offset known at start.
        planner: the first sweep's windows from an earlier run (:func:`microinspect.pipeline.plan_from.make_planner`).
    """
    if zero_offset is not None or config.refine.enabled:
        if not isinstance(link, CorrectedGimbalLink):
            link = CorrectedGimbalLink(link, zero_offset or ZeroOffset())
        elif zero_offset is not None:
            link.set_offset(zero_offset)
    estimator = None
    if config.refine.enabled:
        r = config.refine
        estimator = BiasEstimator(model, initial=link.offset, prior_sigma_deg=r.prior_sigma_deg,
                                  process_sigma_deg_per_s=r.process_sigma_deg_per_s, gate_chi2=r.gate_chi2,
                                  min_quality=r.min_quality)
    processor = CaptureProcessor(model, config, detector, estimator,
                                 link if isinstance(link, CorrectedGimbalLink) else None)
    return SweepExecutor(model, config, segmentor, tracker, link, capture, processor, keep_images=keep_images,
                         planner=planner)


class SweepExecutor:
    """Runs sweeps over navigation frames; call :meth:`step` once per navigation frame.

    Build one with :func:`build_executor`, which makes the collaborators from the configuration.

    Args:
        model: the kinematic model (from the calibration file).
        config: the pipeline configuration.
        segmentor: finds the surface at each partitioning.
        tracker: follows the surface between partitionings (ignored with ``config.feedback`` false).
        link: the gimbal (body-relative commands and states), corrected for its zero-offset when one is known.
        capture: returns the current inspection frame (or None when the camera has none).
        processor: what each capture goes through (detection, registration, the zero-offset estimate).
        keep_images: keep each capture's image in its record.
        planner: ``planner(frame, mask, size) -> (windows or None, event kind, message)``: the first sweep's windows
            from a plan instead of a fresh partition (:mod:`microinspect.pipeline.plan_from`); None partitions.
    """

    def __init__(self, model: KinematicModel, config: PipelineConfig, segmentor: SurfaceSegmentor,
                 tracker: SurfaceTracker | None, link: GimbalLink, capture: Callable[[], InspectionFrame | None],
                 processor: CaptureProcessor, *, keep_images: bool = True, planner=None):
        if config.feedback and tracker is None:
            raise InputError("feedback is on but no tracker was given; pass one or set feedback: false")
        self.model = model
        self.config = config
        self.segmentor = segmentor
        self.tracker = tracker if config.feedback else None
        self.processor = processor
        self.link = link
        self.capture_fn = capture
        self.keep_images = keep_images
        self.size = window_size(model.K_nav, model.K_ins)
        st = config.settle
        self._why_not = "not visited yet"  # why the current window is not captured yet (for the give-up events)
        self._rate_tol_rad_s = math.radians(st.rate_tol_deg_s)
        if st.max_smear_px is not None:  # at a narrow zoom the same turn rate smears more inspection pixels
            self._rate_tol_rad_s = min(self._rate_tol_rad_s, st.max_smear_px / model.K_ins.fx / st.exposure_s)
        self._corner_over_f = math.hypot(model.K_ins.width / 2.0, model.K_ins.height / 2.0) / model.K_ins.fx
        self._ins_footprint_px = np.array(
            [[-0.5, -0.5], [model.K_ins.width - 0.5, -0.5],
             [model.K_ins.width - 0.5, model.K_ins.height - 0.5], [-0.5, model.K_ins.height - 0.5],
             model.K_ins.principal_point]
        )

        self.phase = Phase.ACQUIRE
        self.sweeps_done = 0
        self.partitions = 0
        self.revisits = 0
        self.tasks: list[WindowTask] = []
        self.queue: deque[WindowTask] = deque()
        self.captures: list[CaptureRecord] = []
        self.events: list[Event] = []
        self._next_index = 0
        self._task_start: float | None = None
        self._settled_since: float | None = None
        self._last_stamp: float | None = None
        self._frame_dt = 0.0  # the typical interval between navigation frames (smoothed), for the gap report
        self._paused_reason: str | None = None
        # Partition-time reference: the surface mask and the tracked box, and the map of what captures covered,
        # all in the navigation pixels of the frame the current partition was made in.
        self._mask0: np.ndarray | None = None
        self._box0: tuple[float, float, float, float] | None = None
        self._covered0: np.ndarray | None = None
        self._offset = (0.0, 0.0, 1.0, 0.0)  # du, dv, scale, rotation of the tracked surface since the tracker's init
        # The tracker is (re-)initialised on the box _track_box0 of the frame it was last anchored in; _base is the
        # similarity from the partition frame to that frame (identity until the outline re-anchors the track).
        self._track_box0: tuple[float, float, float, float] | None = None
        self._base = Similarity()
        self._anchor0: SurfaceAnchor | None = None  # the surface's outline at partitioning (None: no anchor)
        self._anchor_why: str | None = None
        self.drift_px: float = math.nan  # the last disagreement between the track and the outline, nav pixels
        self.reanchors = 0
        # The setpoint's motion: the last command of the current window (stamp, pan, tilt), the smoothed
        # body-relative (pan, tilt) rate, rad/s (NaN: unknown).
        self._sp_prev: tuple[float, float, float, int] | None = None  # stamp, pan, tilt, task
        self._sp_rate = (math.nan, math.nan)
        self._sp_before: tuple[float, float, float, int] | None = None  # the command before the last, same window
        # The setpoint's direction in V at the last report (stamp, unit vector, task) and its smoothed rate (3,).
        self._los_prev: tuple[float, np.ndarray, int] | None = None
        self._los_rate: np.ndarray | None = None
        self._rel_rate_rad_s = math.nan
        self._los_step_rad_s = math.nan  # how much the line of sight's rate changed over the last frame
        # With the feed-forward: the filtered line of sight of the current window, the task it belongs to, the
        # last frame's (stamp, heading, camera acceleration in E) and the rate to feed forward (V, (3,)).
        self._los_filter = LineOfSightFilter(math.radians(LOS_MEAS_SIGMA_DEG), LOS_ACCEL_NOISE)
        self._los_task: int | None = None
        self._los_last: tuple[float, float, np.ndarray | None] | None = None
        self._los_rate_ff: np.ndarray | None = None
        self._last_setpoint: GimbalAngles | None = None
        self._last_depth: float | None = None
        self._aimed_task: int | None = None  # the window the last setpoint was aimed at (a held one stays its)
        self._partition_seq: int | None = None
        # The first sweep's windows from a plan instead of a fresh partition: planner(frame, mask, size) ->
        # (windows in visit order or None to partition, event kind, message); see microinspect.pipeline.plan_from.
        self.planner = planner
        self.first_plan: dict | None = None  # the first partition's frame, mask and windows (a later run's plan)

    # ------------------------------------------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    @property
    def _feedforward(self) -> bool:
        """The rate feed-forward: the config's ``feedforward``, or where it is unset (null) whether the link's
        setpoints carry a rate (in-process and PX4 yes, ArduPilot no: ``carries_rate``)."""
        ff = self.config.feedforward
        return bool(getattr(self.link, "carries_rate", False)) if ff is None else ff

    @property
    def estimator(self) -> BiasEstimator | None:
        """The zero-offset estimator (refinement on), else None."""
        return self.processor.estimator

    def _event(self, out: StepOutput, kind: str, message: str, level=logging.INFO, stamp_s: float | None = None) -> None:
        ev = Event(out.stamp_s if stamp_s is None else stamp_s, kind, message)
        out.events.append(ev)
        self.events.append(ev)
        log.log(level, "t=%.3f %s: %s", ev.stamp_s, kind, message)

    def _similarity(self) -> Similarity:
        """The tracked similarity from the partition frame to the current one.

        The tracker's part (:meth:`_tracker_similarity`) applied after the base similarity from the partition frame
        to the frame the tracker was initialised in (identity until the outline re-anchors the track).
        """
        return self._base.then(self._tracker_similarity())

    def _tracker_similarity(self) -> Similarity:
        """The tracker's own similarity, from the frame it was initialised in to the current one, about the tracked
        box's centre at its init (the tracker's convention, :class:`~microinspect.interfaces.TrackResult`)."""
        x, y, w, h = self._track_box0 if self._track_box0 is not None else self._box0
        return Similarity.about((x + w / 2.0, y + h / 2.0), *self._offset)

    def _to_current(self, uv0) -> np.ndarray:
        """Partition-frame pixels (2,) or (N, 2) to the current frame with the tracked similarity."""
        return self._similarity().apply(uv0)

    def _to_partition(self, uv) -> np.ndarray:
        return self._similarity().apply_inverse(uv)

    # ------------------------------------------------------------------------------------------------------------
    def step(self, frame: NavFrame) -> StepOutput:
        """Advance the executor by one navigation frame."""
        out = StepOutput(frame.stamp_s, self.phase)
        if self.phase is not Phase.DONE and not self._stamp_in_order(frame, out):
            return out
        dt = 0.0 if self._last_stamp is None else max(0.0, frame.stamp_s - self._last_stamp)
        self._last_stamp = frame.stamp_s
        if self.phase is Phase.DONE or not self._sized(frame, out):
            return out
        if self._frame_dt > 0.0 and dt > max(NAV_GAP_S, 4.0 * self._frame_dt):
            self._event(out, "nav_gap", f"no navigation frame for {dt:.2f} s (a stalled camera or dropped frames)",
                        logging.WARNING)
        elif dt > 0.0:  # the first interval sets the typical one
            self._frame_dt = dt if self._frame_dt == 0.0 else 0.9 * self._frame_dt + 0.1 * dt

        reason = self.link.lost_reason
        if reason is not None:
            if self._paused_reason is None:
                self._event(out, "paused", f"gimbal link lost ({reason}); sweep paused", logging.WARNING)
            self._paused_reason = reason
            if self._task_start is not None:
                self._task_start += dt  # the dwell clock stands still while paused
            return out
        if self._paused_reason is not None:
            self._event(out, "resumed", "gimbal link back; sweep resumed")
            self._paused_reason = None

        if self.phase is Phase.ACQUIRE:
            self._acquire(frame, out)
        if self.phase is Phase.VISIT:
            self._visit(frame, out)
        out.phase = self.phase
        return out

    def _stamp_in_order(self, frame: NavFrame, out: StepOutput) -> bool:
        """Whether the frame's stamp is a finite time after the last frame's; else a ``nav_stamp`` event (the frame
        is skipped: the dwell, the settle hold and the setpoint rates run on the frame clock, and the gimbal has
        been commanded at the later stamp already)."""
        stamp, last = frame.stamp_s, self._last_stamp
        if math.isfinite(stamp) and (last is None or stamp > last):
            return True
        at = None
        if not math.isfinite(stamp):
            why = f"frame {frame.seq}: stamp {stamp} is not a time"
            at = last if last is not None else 0.0  # the event's stamp: the run's log (JSON) has no NaN
        elif stamp == last:
            why = f"frame {frame.seq}: stamp {stamp:.3f} s repeats the previous frame's"
        else:
            why = f"frame {frame.seq}: stamp {stamp:.3f} s is {last - stamp:.3f} s before the previous frame's"
        self._event(out, "nav_stamp", f"{why}; frame skipped", logging.WARNING, stamp_s=at)
        return False

    def _sized(self, frame: NavFrame, out: StepOutput) -> bool:
        """Whether the frame's image and depth are the calibration's navigation size; else a ``nav_size`` event (the
        frame is skipped: its pixels are not the ones the windows, the track and the pointing are in)."""
        K = self.model.K_nav
        rgb, depth = np.shape(frame.rgb), np.shape(frame.depth_m)
        if rgb == (K.height, K.width, 3) and depth == (K.height, K.width):
            return True
        self._event(out, "nav_size", f"frame {frame.seq}: image {rgb} and depth {depth}, the calibration's navigation "
                                     f"camera is {K.width}x{K.height} (expected ({K.height}, {K.width}, 3) and "
                                     f"({K.height}, {K.width})); frame skipped", logging.WARNING)
        return False

    # --- acquire and partition ----------------------------------------------------------------------------------
    def _acquire(self, frame: NavFrame, out: StepOutput) -> None:
        seg: SurfaceMask | None = self.segmentor.segment(frame)
        if seg is None:
            why = self.segmentor.last_reason or "segmentor found no surface"
            self._event(out, "no_surface", why)
            return
        mask = np.asarray(seg.mask, dtype=bool)
        gaps = mask
        if self._covered0 is not None and self.sweeps_done > 0:
            gaps = mask & ~self._carry_covered(mask.shape)
            left = int(gaps.sum())
            if left < self.config.gap_min_pixels:
                self._event(out, "complete", f"{left} surface pixels left uncovered: no further sweep needed")
                self.phase = Phase.DONE
                return
        p = self.config.partition
        partition = partition_complete if p.variant == "complete" else partition_fast
        planned = self._planned(frame, mask, out)
        windows = planned if planned is not None else partition(gaps, self.size, p.overlap, p.occupancy)
        if not windows:
            self._event(out, "no_windows", f"surface of {int(mask.sum())} px holds no {self.size.width}x"
                                           f"{self.size.height} px window at occupancy {p.occupancy}")
            if self.sweeps_done > 0:
                self.phase = Phase.DONE
            return
        windows = planned if planned is not None else visit_order(windows, p.order)
        anchor, anchor_why = None, "drift check off"
        if self.tracker is not None and self.config.tracking.drift_check:
            anchor, anchor_why = surface_anchor(mask)
        if self.tracker is not None:
            # The mask keeps flow's features on a compact surface whose box reaches the background (a board); a
            # trunk's colour mask has holes at its bark's crevices, its best features, and is not given.
            try:
                self.tracker.init(frame.rgb, _box_xywh(seg.bbox), mask=mask if anchor is not None else None)
            except InputError as e:  # a surface it cannot start on (a box of a pixel, mostly outside the image)
                self._event(out, "no_surface", f"the tracker cannot start on the segmented surface: {e}",
                            logging.WARNING)
                return
        if self.first_plan is None:
            self.first_plan = {"rgb": frame.rgb, "depth_m": frame.depth_m, "mask": mask, "windows": list(windows),
                               "planned": planned is not None}
        sweep = self.sweeps_done
        self.tasks = [WindowTask(self._next_index + i, sweep, w) for i, w in enumerate(windows)]
        self._next_index += len(windows)
        self.queue = deque(self.tasks)
        # The covered map is carried with the similarity of the previous partition, before it is replaced.
        self._covered0 = self._carry_covered(mask.shape) if self._covered0 is not None else np.zeros(mask.shape, bool)
        self._mask0 = mask
        self._box0 = self._track_box0 = _box_xywh(seg.bbox)
        self._offset = (0.0, 0.0, 1.0, 0.0)
        self._base = Similarity()
        self._anchor0, self._anchor_why = anchor, anchor_why
        self._forget_motion()
        if self.tracker is None:
            for t in self.tasks:  # open loop: fix each window's depth and angles now
                t.fixed_depth_m, t.fixed_angles = self._aim(frame, t.window.center_uv, t.window, out)
        self.partitions += 1
        self._partition_seq = frame.seq
        self._task_start = None
        self.phase = Phase.VISIT
        self._event(out, "partition", f"sweep {sweep}: {len(windows)} windows ({p.variant}, {p.order} order)")

    def _planned(self, frame: NavFrame, mask: np.ndarray, out: StepOutput):
        """The planner's windows for the first partition (None: partition afresh), with its event."""
        if self.planner is None or self.partitions > 0:
            return None
        windows, kind, message = self.planner(frame, mask, self.size)
        self._event(out, kind, message, logging.INFO if windows else logging.WARNING)
        return list(windows) if windows else None

    def _carry_covered(self, shape) -> np.ndarray:
        """The covered map moved from the last partition frame into the current one (tracked offset/scale)."""
        if self._covered0 is None or self._box0 is None:
            return np.zeros(shape, bool)
        M = self._similarity().matrix()
        warped = cv2.warpAffine(self._covered0.astype(np.uint8), M, (shape[1], shape[0]), flags=cv2.INTER_NEAREST)
        return warped.astype(bool)

    # --- visit ----------------------------------------------------------------------------------------------------
    def _aim(self, frame: NavFrame, center_uv, window: Window, out: StepOutput):
        """Robust depth and pan/tilt for a window centre in the current frame; (None, None) with an event if not."""
        x0, y0 = window.x0, window.y0
        cu, cv_ = center_uv
        w, h = window.x1 - window.x0, window.y1 - window.y0
        box = (cu - (w - 1) / 2.0, cv_ - (h - 1) / 2.0, cu + (w + 1) / 2.0, cv_ + (h + 1) / 2.0)
        mask = None
        if self._mask0 is not None:
            # The partition-time mask under the window, placed where the window is now.
            mask = np.zeros(frame.depth_m.shape, bool)
            sx, sy = int(round(box[0] - x0)), int(round(box[1] - y0))
            src = self._mask0[max(y0, 0):max(window.y1, 0), max(x0, 0):max(window.x1, 0)]
            ty0, tx0 = max(y0, 0) + sy, max(x0, 0) + sx
            ty1, tx1 = ty0 + src.shape[0], tx0 + src.shape[1]
            cy0, cx0 = max(ty0, 0), max(tx0, 0)
            cy1, cx1 = min(ty1, mask.shape[0]), min(tx1, mask.shape[1])
            if cy1 > cy0 and cx1 > cx0:
                mask[cy0:cy1, cx0:cx1] = src[cy0 - ty0:cy1 - ty0, cx0 - tx0:cx1 - tx0]
        wd = window_depth(frame.depth_m, box, mask, depth_range_m=self.config.depth_range_m)
        if wd.depth_m is None:
            self._why_not = f"no depth at the window ({wd.reason})"
            self._event(out, "no_depth", f"window at ({cu:.1f}, {cv_:.1f}): {wd.reason}")
            return None, None
        try:
            return wd.depth_m, point_at(self.model, (cu, cv_), wd.depth_m)
        except InputError as e:
            self._why_not = f"no pointing solution ({e})"
            self._event(out, "no_pointing", str(e))
            return None, None

    def _visit(self, frame: NavFrame, out: StepOutput) -> None:
        if self.tracker is not None and frame.seq != self._partition_seq:  # the partition frame has zero offset
            tr = self.tracker.update(frame.rgb)
            if not tr.ok and self._anchor0 is not None and self._recover(frame, out, tr.reason):
                pass  # re-anchored on the outline: the windows and the coverage map carry on
            elif not tr.ok:
                self._event(out, "track_lost", f"{tr.reason or 'tracker failed'}; re-partitioning", logging.WARNING)
                self._lost_track()
                return
            else:
                self._offset = (tr.du, tr.dv, tr.scale, tr.rotation_rad)
                if self._anchor0 is not None:
                    self._check_drift(frame, out)
        if self._work_on_task(frame, out):
            # The window was captured or given up: start on the next one in this same frame.
            self._work_on_task(frame, out)

    def _check_drift(self, frame: NavFrame, out: StepOutput) -> None:
        """Compare the tracked similarity with the surface's outline in this frame; re-anchor beyond the tolerance.

        The outline (:func:`~microinspect.perception.trackers.surface_anchor`) is an absolute measurement of where
        the surface is, free of the drift that features tracked on a plain board accumulate. The disagreement is
        measured where it matters, at the centres of the windows still to visit. The outline is noisier from
        frame to frame than the tracker (its edges are quantised to a pixel) but does not drift: every frame
        ``ANCHOR_GAIN`` of the disagreement is taken out of the tracked similarity, and beyond the tolerance
        (a track that jumped or slid) all of it, with an event.
        """
        seg = self.segmentor.segment(frame)
        if seg is None:
            return
        anchor, _ = surface_anchor(np.asarray(seg.mask, dtype=bool))
        if anchor is None:
            return
        S = self._similarity()
        M = Similarity(*anchor_similarity(self._anchor0, anchor, S.rotation_rad))
        x, y, w, h = self._box0
        pts = [t.window.center_uv for t in self.queue] or [(x + w / 2.0, y + h / 2.0)]
        pts = np.asarray(pts, dtype=float)
        drift = float(np.max(np.linalg.norm(pts @ (S.A - M.A).T + (S.b - M.b), axis=1)))
        self.drift_px = drift
        tol = self.config.tracking.drift_tol_px
        gain = ANCHOR_GAIN
        if drift > tol:
            self._event(out, "track_drift", f"tracked surface {drift:.2f} px off its outline (tolerance {tol:g} px); "
                                            "re-anchored on the outline")
            self._reanchor(frame, seg, M)
            return
        # The blended similarity S' = S + gain (M - S), kept as the base under the tracker's own: B' = T^-1 S'.
        blended = S.blend(M, gain)
        K = self._tracker_similarity()
        A_inv = np.linalg.inv(K.A)
        self._base = Similarity(A_inv @ blended.A, A_inv @ (blended.b - K.b))

    def _reanchor(self, frame: NavFrame, seg: SurfaceMask, outline: Similarity) -> None:
        """Put the track on the outline: the similarity becomes the outline's, the tracker starts afresh on it."""
        self.reanchors += 1
        self._base = outline
        self._track_box0 = _box_xywh(seg.bbox)
        self._offset = (0.0, 0.0, 1.0, 0.0)
        self.tracker.init(frame.rgb, self._track_box0, mask=np.asarray(seg.mask, dtype=bool))
        self._forget_motion()  # the setpoint jumps: its rate is unknown

    def _recover(self, frame: NavFrame, out: StepOutput, reason: str | None) -> bool:
        """After a lost track, re-anchor on the surface's outline when it is in view (True), instead of
        re-partitioning: the windows still to visit and the coverage map are kept."""
        seg = self.segmentor.segment(frame)
        anchor = surface_anchor(np.asarray(seg.mask, dtype=bool))[0] if seg is not None else None
        if anchor is None:
            return False
        outline = Similarity(*anchor_similarity(self._anchor0, anchor, self._similarity().rotation_rad))
        self._event(out, "track_reanchored", f"{reason or 'tracker failed'}; re-anchored on the surface's outline",
                    logging.WARNING)
        self._reanchor(frame, seg, outline)
        return True

    def _forget_motion(self) -> None:
        """The setpoint's motion is unknown from here (a new window, a re-partition, a re-anchored track)."""
        self._sp_prev, self._sp_rate, self._sp_before = None, (math.nan, math.nan), None
        self._los_prev, self._los_rate = None, None
        self._los_task, self._los_rate_ff = None, None
        self._los_filter.reset()

    def _setpoint_rate(self, task: WindowTask, angles: GimbalAngles, stamp_s: float) -> tuple[float, float]:
        """The body-relative (pan, tilt) rate of the current window's setpoint, rad/s; NaN where unknown.

        A finite difference of successive setpoints of the same window over their frame stamps, smoothed
        exponentially (the window's depth and the tracked offset carry frame-to-frame noise); unknown on a new
        window, after a (re-)partition or a re-anchor, and over a gap of more than half a second.
        """
        prev = self._sp_prev
        self._sp_prev = (stamp_s, angles.pan_rad, angles.tilt_rad, task.index)
        self._sp_before = prev if prev is not None and prev[3] == task.index else None
        if prev is None or prev[3] != task.index or not 0.0 < stamp_s - prev[0] <= 0.5:
            self._sp_rate = (math.nan, math.nan)
            return self._sp_rate
        dt = stamp_s - prev[0]
        dpan = math.remainder(angles.pan_rad - prev[1], math.tau) / dt
        dtilt = (angles.tilt_rad - prev[2]) / dt
        a = SETPOINT_RATE_SMOOTHING
        rp, rt = self._sp_rate
        self._sp_rate = (dpan if not math.isfinite(rp) else a * dpan + (1 - a) * rp,
                         dtilt if not math.isfinite(rt) else a * dtilt + (1 - a) * rt)
        return self._sp_rate

    def _work_on_task(self, frame: NavFrame, out: StepOutput) -> bool:
        """Aim at, command and maybe capture the current window; True when it is finished (captured or given up)."""
        if not self.queue:
            if not self._refly(frame, out):
                self._finish_sweep(out)
            return False
        task = self.queue[0]
        if self._task_start is None:
            self._task_start = frame.stamp_s
            self._settled_since = None
            self._why_not = "no frame with an aim yet"
            task.attempts += 1
        out.task = task.index

        if self.tracker is None:
            center = task.window.center_uv
            depth, angles = task.fixed_depth_m, task.fixed_angles
        else:
            center = tuple(self._to_current(task.window.center_uv).tolist())
            depth, angles = self._aim(frame, center, task.window, out)
        held = angles is None
        if held:  # no depth / no solution this frame: hold the last setpoint
            angles, depth = self._last_setpoint, self._last_depth
        elif self._feedforward and self.tracker is not None:
            st = self.link.state_at(frame.stamp_s)
            filtered = self._los_observe(st, angles, task, depth) if st is not None else None
            if filtered is not None:
                angles = filtered
        out.center_uv, out.depth_m, out.setpoint = center, depth, angles
        if angles is not None:
            if self.tracker is None:
                rate = (0.0, 0.0)  # open loop: the setpoint stands still relative to the body
            elif held:
                rate = self._sp_rate
            else:
                rate = self._setpoint_rate(task, angles, frame.stamp_s)
            if not self._feedforward:
                self.link.command(angles.pan_rad, angles.tilt_rad, frame.stamp_s)
            else:
                h_rate = self._horizon_rate(task, angles) if not held else None
                if h_rate is not None:
                    self.link.command(angles.pan_rad, angles.tilt_rad, frame.stamp_s, rate_rad_s=rate,
                                      horizon_rate_rad_s=h_rate)
                else:
                    self.link.command(angles.pan_rad, angles.tilt_rad, frame.stamp_s, rate_rad_s=rate)
            self._last_setpoint, self._last_depth = angles, depth
            if not held:
                self._aimed_task = task.index
            state = self.link.state_at(frame.stamp_s)
            if state is None:
                self._why_not = "no gimbal report"
                self._event(out, "no_gimbal_state", "no gimbal report for this frame yet")
            elif held and self._aimed_task != task.index:
                pass  # the setpoint held is another window's: no capture of this one (``_aim`` said why)
            elif self._settled(state, angles, frame.stamp_s, depth):
                if self._capture(frame, task, center, depth, angles, state, out):
                    return True
            else:
                sp = self.link.last_setpoint
                if sp is not None and sp.clipped:  # the link clipped the setpoint to the gimbal's angle limits
                    self._why_not = (f"the window lies beyond the gimbal's angle limits (setpoint clipped to pitch "
                                     f"{math.degrees(sp.pitch_rad):.1f} deg, yaw {math.degrees(sp.yaw_rad):.1f} deg); "
                                     "out of its reach from here")
        if frame.stamp_s - self._task_start >= self.config.dwell_s - 1e-9:
            self._give_up(task, out)
            return True
        return False

    def _horizon_rate(self, task: WindowTask, angles: GimbalAngles) -> tuple[float, float] | None:
        """The window's (pitch, yaw) rate as a horizon-stabilised gimbal holds it, rad/s: the filtered
        line-of-sight rate in the vehicle frame, ``LOS_FF_AHEAD_S`` ahead (:meth:`_los_observe`), at the setpoint's
        direction, or None while it is not known (a new window, no report carrying a V attitude)."""
        w = self._los_rate_ff
        if w is None or self._los_prev is None or self._los_prev[2] != task.index:
            return None
        d = self._los_prev[1]
        h = 0.01
        d1 = d + np.cross(w, d) * h

        def pitch_yaw(v):
            return math.atan2(-v[2], math.hypot(v[0], v[1])), math.atan2(v[1], v[0])

        (p0, y0), (p1, y1) = pitch_yaw(d), pitch_yaw(d1)
        return (p1 - p0) / h, math.remainder(y1 - y0, math.tau) / h

    def _relative_rate(self, state: GimbalState, angles: GimbalAngles, task: WindowTask) -> float:
        """The turn rate of the inspection axis relative to the moving setpoint, rad/s; NaN when not known.

        In the vehicle frame V, where the gimbal reports its angular velocity: the setpoint's direction is taken
        into V with the rotation ``V_R_G = V_R_Gt G_R_Gt^T`` of the same report (its quaternion in V and its
        body-relative rotation), and its rate is the finite difference over successive frames of the same
        window (smoothed by ``LOS_RATE_SMOOTHING``). That rate is the line of sight's (the drone drifting past a window at close range), which
        varies slowly, unlike the body-relative setpoint, which carries the vehicle's wobble. Only components
        across the axis count: a turn about the axis does not move the footprint's centre. NaN for a link whose
        reports carry no V attitude (then the absolute rate is judged).
        """
        if self._feedforward:
            return self._filtered_relative_rate(state, task)
        lp = self._los_prev
        if lp is not None and lp[0] == state.stamp_s and lp[2] == task.index:  # this report is counted already
            return self._rel_rate_rad_s
        self._rel_rate_rad_s = math.nan
        if state.quat_wxyz_V is None:
            return math.nan
        V_R_G = _vehicle_from_gimbal_base(state)
        d = V_R_G @ gimbal_rotation(angles.pan_rad, angles.tilt_rad)[:, 0]
        prev, self._los_prev = self._los_prev, (state.stamp_s, d, task.index)
        if prev is None or prev[2] != task.index or not 0.0 < state.stamp_s - prev[0] <= 0.5:
            self._los_rate = None
            return math.nan
        w = np.cross(prev[1], d) / (state.stamp_s - prev[0])
        a = LOS_RATE_SMOOTHING
        self._los_step_rad_s = math.nan if self._los_rate is None else float(np.linalg.norm(w - self._los_rate))
        self._los_rate = w if self._los_rate is None else a * w + (1 - a) * self._los_rate
        axis = V_R_G @ np.asarray(state.G_R_Gt, dtype=float)[:, 0]
        w_g = np.asarray(state.angular_velocity_rad_s, dtype=float)
        if not np.all(np.isfinite(w_g)):
            return math.nan
        rel = w_g - self._los_rate
        self._rel_rate_rad_s = float(np.linalg.norm(rel - np.dot(rel, axis) * axis))
        return self._rel_rate_rad_s

    def _los_observe(self, state: GimbalState, angles: GimbalAngles, task: WindowTask,
                     depth_m: float | None) -> GimbalAngles | None:
        """With the feed-forward: add this frame's setpoint direction to the window's line-of-sight filter; the
        filtered setpoint (body-relative), or None for a link whose reports carry no V attitude.

        The direction is taken into V as in :meth:`_relative_rate`, then into E with the vehicle's heading; the
        filter's input is the camera's acceleration that the vehicle's tilt gives (the mean of this frame's and the
        last one's). The rate is taken back into V with the heading rate the gimbal reports (its
        ``delta_yaw_velocity``; else the heading's change since the last frame): the rate relative to V that the
        gimbal must turn at. Sets ``_los_rate`` (now), ``_los_rate_ff`` (``LOS_FF_AHEAD_S`` ahead), ``_los_step_rad_s``
        and ``_los_prev`` (the filtered direction in V).
        """
        if state.quat_wxyz_V is None:
            return None
        raw = state.raw or {}
        V_R_G = _vehicle_from_gimbal_base(state)
        d_V = V_R_G @ gimbal_rotation(angles.pan_rad, angles.tilt_rad)[:, 0]
        yaw = float(raw.get("vehicle_yaw_rad", math.nan))
        roll, pitch = float(raw.get("vehicle_roll_rad", math.nan)), float(raw.get("vehicle_pitch_rad", math.nan))
        if not math.isfinite(yaw):
            yaw = 0.0  # no heading: the filter runs in V
        acc = earth_from_vehicle_vector(tilt_acceleration_V(roll, pitch), yaw) \
            if math.isfinite(roll) and math.isfinite(pitch) else None
        last, self._los_last = self._los_last, (state.stamp_s, yaw, acc)
        gap_ok = last is not None and 0.0 < state.stamp_s - last[0] <= 0.5
        if self._los_task != task.index or not gap_ok:
            self._los_filter.reset()
            self._los_task = task.index
            self._los_rate = self._los_rate_ff = None
        acc_in = None
        if acc is not None and gap_ok and last[2] is not None:
            acc_in = 0.5 * (acc + last[2])
        self._los_filter.update(state.stamp_s, earth_from_vehicle_vector(d_V, yaw), acc_in,
                                float(depth_m) if depth_m is not None else math.nan)
        hr = float(raw.get("heading_rate_rad_s", math.nan))
        if not math.isfinite(hr):
            hr = math.remainder(yaw - last[1], math.tau) / (state.stamp_s - last[0]) if gap_ok else 0.0
        z = np.array([0.0, 0.0, hr])
        d_f = vehicle_from_earth_vector(self._los_filter.direction, yaw)
        self._los_prev = (state.stamp_s, d_f, task.index)
        w_E, w_ff = self._los_filter.rate(), self._los_filter.rate(LOS_FF_AHEAD_S)
        before = self._los_rate
        self._los_rate = None if w_E is None else vehicle_from_earth_vector(w_E, yaw) - z
        self._los_rate_ff = None if w_ff is None else vehicle_from_earth_vector(w_ff, yaw) - z
        self._los_step_rad_s = math.nan if before is None or self._los_rate is None else \
            float(np.linalg.norm(self._los_rate - before))
        d_G = V_R_G.T @ d_f
        return GimbalAngles(math.atan2(d_G[1], d_G[0]), math.atan2(-d_G[2], math.hypot(d_G[0], d_G[1])))

    def _filtered_relative_rate(self, state: GimbalState, task: WindowTask) -> float:
        """:meth:`_relative_rate` from the filtered line of sight (:meth:`_los_observe`); NaN when not known."""
        lp = self._los_prev
        if self._los_rate is None or lp is None or lp[2] != task.index or state.quat_wxyz_V is None:
            return math.nan
        V_R_G = _vehicle_from_gimbal_base(state)
        axis = V_R_G @ np.asarray(state.G_R_Gt, dtype=float)[:, 0]
        w_g = np.asarray(state.angular_velocity_rad_s, dtype=float)
        if not np.all(np.isfinite(w_g)):
            return math.nan
        rel = w_g - self._los_rate
        across = float(np.linalg.norm(rel - np.dot(rel, axis) * axis))
        hr = float((state.raw or {}).get("heading_rate_rad_s", math.nan))
        corner = abs(float(np.dot(w_g, axis)) + (hr * axis[2] if math.isfinite(hr) else 0.0))  # about the axis
        f = self._los_filter
        if math.isfinite(f.range_rate):
            corner += abs(f.range_rate) / f.range_m
        return across + self._corner_over_f * corner

    def _settled(self, state: GimbalState, angles: GimbalAngles, stamp_s: float, depth_m: float | None = None) -> bool:
        """Whether the gimbal has settled on the (moving) setpoint; sets ``_why_not`` when not.

        Absolute: the axis within ``angle_tol_deg`` of the setpoint and turning slower than the rate tolerance.
        Relative to the moving setpoint (``settle.relative``, with a tracked window whose motion is known): a
        gimbal that follows a setpoint moving at ``w`` is, at a frame's stamp, still on the previous command
        (the new one has not reached it yet) unless the link feeds the rate forward. It is settled when it is
        within the tolerance of the previous command and no further from the current one than that tolerance
        plus one frame of the setpoint's motion, and when it turns with the setpoint (the target's image then
        stays still during the exposure). The capture's estimated error, measured
        against the current window centre, keeps the lag honest. The rate judged is then the turn relative to
        the line of sight alone (:meth:`_relative_rate`): it is what moves the target's image during the
        exposure, so a gimbal holding still while the drone drifts past the window is not settled, and one
        turning with it is. At every range, or only for windows nearer than ``settle.relative_within_m``
        (``depth_m``) when that is set; the absolute rate while the window's motion is not known.
        """
        axis = state.G_R_Gt[:, 0]
        want = gimbal_rotation(angles.pan_rad, angles.tilt_rad)[:, 0]
        err = float(angle_between(axis, want))
        rate = float(np.linalg.norm(state.angular_velocity_rad_s))
        tol = math.radians(self.config.settle.angle_tol_deg)
        what, rate_tol = "rate", self._rate_tol_rad_s
        within = self.config.settle.relative_within_m
        near = within is None or (depth_m is not None and depth_m <= within)
        if self.config.settle.relative and self.tracker is not None and near:
            rel = self._relative_rate(state, angles, self.queue[0])
            if math.isfinite(rel):  # what smears the capture: the turn relative to the line of sight
                rate, what = rel, "rate relative to the line of sight"
                if self._feedforward:
                    # A gimbal fed the rate follows the estimate, so rel cannot see the estimate's own error; the
                    # rate is trusted only while it holds steady from one frame to the next (not within a change
                    # of the drift or a swing of the heading, where the next frame's motion is not this one's).
                    step = self._los_step_rad_s
                    if not math.isfinite(step) or step > LOS_STEADY_FRACTION * rate_tol:
                        rate = math.inf if not math.isfinite(step) else step
                        what, rate_tol = "change of the line of sight's rate in one frame", LOS_STEADY_FRACTION * rate_tol
            before = self._sp_before
            if err > tol and before is not None and self._los_rate is not None:
                step = float(np.linalg.norm(self._los_rate)) * max(0.0, self._sp_prev[0] - before[0])
                err_before = float(angle_between(axis, gimbal_rotation(before[1], before[2])[:, 0]))
                if err_before <= tol and err <= tol + step:
                    err = err_before
        ok = err <= tol and rate <= rate_tol
        if not ok:
            self._why_not = (f"gimbal not settled: pointing error {math.degrees(err):.3f} deg (tolerance "
                             f"{self.config.settle.angle_tol_deg:g}), {what} {math.degrees(rate):.3f} deg/s "
                             f"(tolerance {math.degrees(rate_tol):.3f})")
            self._settled_since = None
            return False
        if self._settled_since is None:
            self._settled_since = stamp_s
        return stamp_s - self._settled_since >= self.config.settle.hold_s

    def _capture(self, frame, task, center, depth, angles, state: GimbalState, out: StepOutput) -> bool:
        insp = self.capture_fn()
        if insp is None:
            # The frame source says why where it can (a timeout, an encoding it cannot read).
            reason = getattr(getattr(self.capture_fn, "__self__", None), "last_reason", None)
            why = "inspection camera delivered no frame" + (f": {reason}" if reason else "")
            self._why_not = f"the {why}"
            self._event(out, "no_inspection_frame", why)
            return False
        offset = self.link.offset if isinstance(self.link, CorrectedGimbalLink) else None
        pc = self.processor.process(frame, insp, state, center, depth, self.queue[0].index,
                                    lambda kind, message, level: self._event(out, kind, message, level),
                                    ins_mask=self._ins_surface(insp))
        # The inspection image's corners and principal point, into the navigation image at the window depth.
        fp = self.model.ins_to_nav_at_depth(self._ins_footprint_px, depth, state.G_R_Gt)
        footprint, centre_est = fp[:4], fp[4]
        err = float(angular_error_rad(centre_est, center, self.model.K_nav)) if np.all(np.isfinite(centre_est)) else math.nan
        rec = CaptureRecord(
            task=task.index, sweep=task.sweep, attempt=task.attempts, stamp_s=frame.stamp_s, window=task.window,
            center_uv=tuple(center), depth_m=float(depth), setpoint=angles, G_R_Gt=state.G_R_Gt,
            rate_rad_s=float(np.linalg.norm(state.angular_velocity_rad_s)), footprint_uv=footprint,
            est_error_rad=err, detections=pc.detections, image=insp.rgb if self.keep_images else None,
            depth_I_m=pc.depth_I_m, reported_G_R_Gt=np.asarray(state.reported, dtype=float),
            registration=pc.registration, measured_error_rad=pc.measured_error_rad, zero_offset=offset,
            bias_update=pc.bias_update,
        )
        self.captures.append(rec)
        out.captures.append(rec)
        task.status = WindowStatus.CAPTURED
        self._mark_covered(footprint)
        measured = pc.measured_error_rad
        meas = "no measurement" if not math.isfinite(measured) else f"measured {math.degrees(measured):.3f} deg"
        self._event(out, "capture", f"window {task.index} captured (attempt {task.attempts}, "
                                    f"{len(pc.detections)} detections, est. error {math.degrees(err):.3f} deg, {meas})")
        self._next_task()
        return True

    def _ins_surface(self, insp: InspectionFrame) -> np.ndarray | None:
        """The surface's colour in the inspection image, or None: it lets a plain board (compact, wholly in view:
        the outline anchors it) be registered on its border. An irregular outline (a car's roof line against
        reflections, a trunk) is left to its texture."""
        if not self.config.registration.enabled:
            return None
        if self._anchor0 is not None and isinstance(self.segmentor, ColorSegmentor) and np.shape(insp.rgb)[-1:] == (3,):
            return self.segmentor.color_mask(np.ascontiguousarray(insp.rgb)) > 0
        return None

    def _mark_covered(self, footprint_uv: np.ndarray) -> None:
        if self._covered0 is None or not np.all(np.isfinite(footprint_uv)):
            return
        poly = self._to_partition(footprint_uv)
        m = np.zeros(self._covered0.shape, np.uint8)
        cv2.fillPoly(m, [np.round(poly).astype(np.int32)], 1)
        self._covered0 |= m.astype(bool)

    def _give_up(self, task: WindowTask, out: StepOutput) -> None:
        self.queue.popleft()
        if task.attempts < self.config.max_attempts * (1 + task.reflown):
            self.queue.append(task)  # revisit at the end of the sweep
            self.revisits += 1
            self._event(out, "revisit", f"window {task.index} not captured within {self.config.dwell_s:g} s "
                                        f"(last: {self._why_not}); queued for another visit")
        elif self.tracker is not None and task.reflown < self.config.failed_refly:
            task.status = WindowStatus.FAILED  # until the sweep's end decides (:meth:`_refly`)
            self._event(out, "window_missed", f"window {task.index} not captured after {task.attempts} visits "
                                              f"(last: {self._why_not}); flown again at the end of the sweep "
                                              "unless a later sweep reaches it", logging.WARNING)
        else:
            task.status, task.given_up = WindowStatus.FAILED, True
            self._event(out, "window_failed", f"window {task.index} not captured after {task.attempts} visits "
                                              f"(last: {self._why_not})", logging.WARNING)
        self._task_start = None

    def _refly(self, frame: NavFrame, out: StepOutput) -> bool:
        """At the end of a sweep's visits, queue its failed windows once more (True), ``max_attempts`` visits
        each, at most ``failed_refly`` times per window; False when none is due (the sweep then finishes).

        A failed window is flown again here where no later sweep would reach it: where the coverage map, carried
        into this frame as the next sweep's gap check carries it, holds its area covered (fewer than
        ``gap_min_pixels`` of the surface under it uncovered: a neighbour's footprint may hold it while the surface
        it was planned for was never inspected, or the view has moved), where that check would find no gap sweep
        to fly, or where no further sweep is to fly. Where its area is a gap and a gap sweep (or a retry sweep)
        follows, that sweep flies it, partitioned afresh. The windows themselves are flown, in the same partition and tracked view. Open loop has no
        track to fly them by (their angles are fixed at partition time) and gives them up at once.
        """
        if self.tracker is None:
            return False
        c = self.config
        waiting = [t for t in self.tasks if t.status is WindowStatus.FAILED and not t.given_up]
        if not waiting:
            return False
        later = self.sweeps_done + 1 < self._sweep_limit()
        gaps = None
        if later:  # the gaps as the next sweep's check will see them
            seg = self.segmentor.segment(frame)
            if seg is not None:
                gaps = np.asarray(seg.mask, dtype=bool) & ~self._carry_covered(np.shape(seg.mask))
            later = gaps is not None and int(gaps.sum()) >= c.gap_min_pixels
        due = []
        for t in waiting:
            left = self._gap_px(gaps, t.window) if later else 0
            if not later or left < c.gap_min_pixels:
                due.append(t)
            else:
                t.given_up = True
                self._event(out, "window_failed", f"window {t.index} not captured after {t.attempts} visits; "
                                                  f"{left} px of its surface are a gap: left to the next sweep",
                            logging.WARNING)
        if not due:
            return False
        for t in due:
            t.status = WindowStatus.PENDING
            t.reflown += 1
            self.queue.append(t)
        self._task_start = None
        why = "no later sweep would fly them" if not later else "the coverage map holds their area covered"
        self._event(out, "refly", f"sweep {self.sweeps_done}: window(s) {[t.index for t in due]} failed and {why}: "
                                  f"flown again ({c.max_attempts} visits each, re-flight "
                                  f"{max(t.reflown for t in due)} of at most {c.failed_refly})")
        return True

    def _gap_px(self, gaps: np.ndarray, window: Window) -> int:
        """Gap pixels (current frame) under a window of the partition frame, placed where it is now."""
        cu, cv_ = self._to_current(window.center_uv)
        hw, hh = (window.x1 - window.x0) / 2.0, (window.y1 - window.y0) / 2.0
        h, w = gaps.shape
        x0, y0 = max(int(round(cu - hw)), 0), max(int(round(cv_ - hh)), 0)
        x1, y1 = min(int(round(cu + hw)), w), min(int(round(cv_ + hh)), h)
        return int(gaps[y0:y1, x0:x1].sum()) if x1 > x0 and y1 > y0 else 0

    def _sweep_limit(self) -> int:
        """The most sweeps a run may fly: ``max_sweeps``, and where gap sweeps are flown (``max_sweeps`` >= 2) the
        retry sweeps a failed window earns (``failed_retry_sweeps``)."""
        c = self.config
        return c.max_sweeps + (c.failed_retry_sweeps if c.max_sweeps >= 2 else 0)

    def _next_task(self) -> None:
        self.queue.popleft()
        self._task_start = None

    def _finish_sweep(self, out: StepOutput) -> None:
        self.sweeps_done += 1
        captured = sum(t.status is WindowStatus.CAPTURED for t in self.tasks)
        self._event(out, "sweep_done", f"sweep {self.sweeps_done - 1} done: {captured}/{len(self.tasks)} windows captured")
        if self.tracker is None and self.sweeps_done < self.config.max_sweeps:
            # Open loop has no tracked coverage map to carry into a new frame: a second sweep would only repeat
            # the first (the paper's baseline is one sweep).
            self._event(out, "complete", "open loop: one sweep (no tracked coverage map for a gap sweep)")
            self.phase = Phase.DONE
            return
        failed = [t.index for t in self.tasks if t.status is WindowStatus.FAILED]
        if self.sweeps_done < self.config.max_sweeps:
            self.phase = Phase.ACQUIRE
        elif failed and self.sweeps_done < self._sweep_limit():
            self.phase = Phase.ACQUIRE
            self._event(out, "retry_sweep", f"sweep {self.sweeps_done - 1} left window(s) {failed} failed: one more "
                                            f"sweep over the gaps ({self.sweeps_done + 1 - self.config.max_sweeps} "
                                            f"of at most {self.config.failed_retry_sweeps} beyond max_sweeps)")
        else:
            self.phase = Phase.DONE

    def _lost_track(self) -> None:
        # The pending windows are dropped; the coverage map cannot be carried without the tracked offset, so the
        # re-partition starts from the whole surface (captured windows are kept in the records).
        for t in self.queue:
            if t.status is WindowStatus.PENDING:
                t.status = WindowStatus.REPLANNED
        self.queue.clear()
        self._covered0 = None
        self._forget_motion()
        self._task_start = None
        self.phase = Phase.ACQUIRE
