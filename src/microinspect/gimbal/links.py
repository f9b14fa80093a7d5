"""Gimbal links: the registry entries, the part every link shares, an in-process link and a fake gimbal.

Every link speaks body-relative to the pipeline (:class:`~microinspect.interfaces.GimbalLink`) and
horizon-relative to the gimbal, as a stabilised gimbal and MAVLink gimbal protocol v2 do: a setpoint is a pitch
relative to the horizon and a yaw relative to the vehicle heading, a report is a quaternion in the vehicle frame V
(or in the earth frame). :class:`TimelineGimbalLink` holds what converts between the two at the right instant: a
:class:`~microinspect.gimbal.timeline.GimbalTimeline` of vehicle attitudes and gimbal reports on the robot clock,
loss detection by timeout, and the command conversion. Two links build on it:

* ``inproc`` (:class:`InprocGimbalLink`): backed by a Python object with the :class:`GimbalBackend` methods
  (the simulator's environment, or :class:`FakeGimbal`), no sockets: fast tests, and the in-process simulator run.
* ``mavlink`` (:class:`microinspect.gimbal.mavlink.MavlinkGimbalLink`): gimbal protocol v2 over UDP or serial.
  Its module imports pymavlink, so it is imported only when that backend is created.

Because the backend speaks the gimbal's own (horizon-relative) language, an in-process run goes through the same
conversions as a MAVLink run, and the simulator's MAVLink endpoint can serve the same backend object.

Receiving: the links do not block. Each public call (``command``, ``state_at``, ``attitude_at``, ``lost_reason``)
first drains what has arrived (``auto_poll=True``, the default), and :meth:`TimelineGimbalLink.poll` does the same
explicitly (lockstep with a simulator: step, then poll). The MAVLink link can read in a background thread instead.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry import frames
from microinspect.gimbal.timeline import GimbalReport, GimbalTimeline
from microinspect.interfaces import GimbalState, VehicleAttitude
from microinspect.interfaces.registry import register
from microinspect.interfaces.values import Setpoint, finite_float

log = logging.getLogger(__name__)

_TIMELINE_KEYS = ("attitude_max_extrapolation_s", "report_max_extrapolation_s", "attitude_max_gap_s",
                  "report_max_gap_s", "horizon_s", "capacity")


# --- values ---------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GimbalLimits:
    """Angle limits of the gimbal (GIMBAL_MANAGER_INFORMATION), radians; NaN where unknown.

    Pitch positive up, yaw positive right (relative to the heading), roll positive right.
    """

    pitch_min_rad: float = float("nan")
    pitch_max_rad: float = float("nan")
    yaw_min_rad: float = float("nan")
    yaw_max_rad: float = float("nan")
    roll_min_rad: float = float("nan")
    roll_max_rad: float = float("nan")

    def clip(self, pitch_rad: float, yaw_rad: float) -> tuple[float, float, bool]:
        """The setpoint clipped to the known limits, and whether it was clipped."""
        p, y = pitch_rad, yaw_rad
        lo, hi = self.pitch_min_rad, self.pitch_max_rad
        if math.isfinite(lo) and math.isfinite(hi) and hi > lo:
            p = min(max(p, lo), hi)
        lo, hi = self.yaw_min_rad, self.yaw_max_rad
        # A yaw range of a full turn or more is unlimited (SUPPORTS_INFINITE_YAW gimbals report -pi..pi).
        if math.isfinite(lo) and math.isfinite(hi) and 0.0 < hi - lo < 2.0 * math.pi - 1e-6:
            y = min(max(y, lo), hi)
        return p, y, (p != pitch_rad or y != yaw_rad)


@runtime_checkable
class GimbalBackend(Protocol):
    """What an in-process link needs from the object behind it: a stabilised gimbal and the vehicle attitude.

    It speaks the gimbal's language, as GIMBAL_MANAGER_SET_PITCHYAW and GIMBAL_DEVICE_ATTITUDE_STATUS do:
    setpoints are pitch relative to the horizon (up positive) and yaw relative to the vehicle heading (right
    positive), in radians; reports are quaternions in the vehicle (or earth) frame. All stamps are robot-clock
    seconds. An optional attribute ``limits`` (:class:`GimbalLimits`) clips setpoints.
    """

    def now_s(self) -> float: ...

    def vehicle_attitude(self) -> VehicleAttitude | None: ...

    def gimbal_report(self) -> GimbalReport | None: ...

    def set_pitchyaw(self, pitch_rad: float, yaw_rad: float, *, neutral: bool = False,
                     rate_rad_s: tuple[float, float] | None = None) -> None: ...



# --- the shared part ------------------------------------------------------------------------------------------

class TimelineGimbalLink:
    """The part of a gimbal link that does not depend on the transport.

    Subclasses implement :meth:`_receive` (drain what has arrived into :meth:`_on_attitude` / :meth:`_on_report`),
    :meth:`_send_setpoint` and :meth:`_close_transport`, and may add link-level reasons in :meth:`_extra_reason`
    (heartbeats, connection errors, control) and periodic work in :meth:`_housekeeping`.

    Args:
        clock: the robot clock (seconds) used for receive times and timeouts; the simulator's clock in lockstep,
            ``time.monotonic`` by default.
        attitude_timeout_s: no vehicle attitude for this long (robot clock) means the link is lost.
        report_timeout_s: likewise for gimbal reports.
        neutral_on_close: send the gimbal to neutral when the link is closed.
        auto_poll: drain received messages at the start of every public call.
        latency_log_interval_s: how often (robot clock) the latencies are logged at INFO.
        G_R_B: (3, 3) gimbal base relative to the body; identity by default.
        **timeline: ``attitude_max_extrapolation_s``, ``report_max_extrapolation_s``, ``attitude_max_gap_s``,
            ``report_max_gap_s``, ``horizon_s``, ``capacity`` for the :class:`GimbalTimeline`.
    """

    def __init__(self, *, clock: Callable[[], float] | None = None, attitude_timeout_s: float = 0.5,
                 report_timeout_s: float = 1.0, neutral_on_close: bool = True, auto_poll: bool = True,
                 latency_log_interval_s: float = 10.0, G_R_B=None, **timeline):
        unknown = set(timeline) - set(_TIMELINE_KEYS)
        if unknown:
            raise InputError(f"unknown gimbal link option(s) {sorted(unknown)}; "
                             f"timeline options are {list(_TIMELINE_KEYS)}")
        for key, v in (("attitude_timeout_s", attitude_timeout_s), ("report_timeout_s", report_timeout_s)):
            if not (isinstance(v, (int, float)) and v > 0):
                raise InputError(f"{key} must be > 0 seconds, got {v!r}")
        self._clock = clock or time.monotonic
        self.timeouts_s = {"attitude": float(attitude_timeout_s), "report": float(report_timeout_s)}
        self.neutral_on_close = bool(neutral_on_close)
        self.auto_poll = bool(auto_poll)
        self.latency_log_interval_s = float(latency_log_interval_s)
        self.timeline = GimbalTimeline(G_R_B=G_R_B, **timeline)
        self.limits = GimbalLimits()
        self._lock = threading.RLock()
        self._last_rx: dict[str, float | None] = {"attitude": None, "report": None}
        self._lost: str | None = "no messages received yet"
        self._lost_since: float | None = None
        self._ever_up = False
        self.outages = 0
        self._last_setpoint: Setpoint | None = None
        self._last_reason: str | None = None
        self._last_latency_log: float | None = None
        self._closed = False

    @property
    def carries_rate(self) -> bool:
        """Whether the setpoints sent carry the rate feed-forward (``horizon_rate_rad_s`` of :meth:`command`): the
        executor's ``feedforward`` setting follows it when left unset."""
        return True

    # --- subclass hooks ------------------------------------------------------------------------------------
    def _receive(self, now_s: float) -> int:
        raise NotImplementedError

    def _send_setpoint(self, pitch_rad: float, yaw_rad: float, *, neutral: bool = False,
                       rate_rad_s: tuple[float, float] | None = None) -> bool:
        """Send a horizon-relative setpoint; ``rate_rad_s`` is its (pitch, yaw) rate, rad/s (None: no rate)."""
        raise NotImplementedError

    def _close_transport(self, neutral: bool) -> None:
        raise NotImplementedError

    def _extra_reason(self, now_s: float) -> str | None:
        return None

    def _housekeeping(self, now_s: float) -> None:
        return None

    # --- intake used by subclasses -------------------------------------------------------------------------
    def _on_attitude(self, attitude: VehicleAttitude, now_s: float) -> bool:
        self._last_rx["attitude"] = now_s
        return self.timeline.add_attitude(attitude, now_s)

    def _on_report(self, report: GimbalReport, now_s: float) -> bool:
        self._last_rx["report"] = now_s
        ok = self.timeline.add_report(report, now_s)
        if not ok:
            log.debug("gimbal report dropped: %s", self.timeline.last_drop_reason)
        return ok

    # --- state ---------------------------------------------------------------------------------------------
    def now_s(self) -> float:
        """The link's robot clock."""
        return float(self._clock())

    def poll(self, now_s: float | None = None) -> int:
        """Drain what has arrived without blocking, do the periodic work, update the loss state.

        Args:
            now_s: the robot time to use for this poll (default: the link's clock).

        Returns:
            the number of messages processed.
        """
        with self._lock:
            if self._closed:
                return 0
            now = self.now_s() if now_s is None else float(now_s)
            n = self._receive(now)
            self._housekeeping(now)
            self._update_loss(now)
            return n

    def _auto(self) -> None:
        if self.auto_poll:
            self.poll()

    def _stream_reason(self, now_s: float) -> str | None:
        labels = {"attitude": "vehicle attitude", "report": "gimbal attitude report"}
        for stream, timeout in self.timeouts_s.items():
            last = self._last_rx[stream]
            if last is None:
                return f"no {labels[stream]} received yet"
            if now_s < last:  # the robot clock went back (a new simulator episode): count from now
                self._last_rx[stream] = now_s
                continue
            if now_s - last > timeout:
                return f"no {labels[stream]} for {now_s - last:.2f} s (timeout {timeout:.2f} s)"
        return None

    def _update_loss(self, now_s: float) -> None:
        reason = self._extra_reason(now_s) or self._stream_reason(now_s)
        if reason and not self._lost:
            self.outages += 1
            self._lost_since = now_s
            log.warning("gimbal link lost: %s", reason)
        elif not reason and self._lost:
            if self._ever_up:
                since = self._lost_since if self._lost_since is not None else now_s
                log.info("gimbal link back after %.2f s", now_s - since)
            else:
                log.info("gimbal link up")
            self._ever_up = True
        self._lost = reason
        if (self.latency_log_interval_s > 0 and not reason and (self._last_latency_log is None
                or now_s - self._last_latency_log >= self.latency_log_interval_s or now_s < self._last_latency_log)):
            if self._last_latency_log is not None and self.timeline.latency.stats:
                log.info("gimbal link latency (mean/max): %s", self.timeline.latency.line())
            self._last_latency_log = now_s

    @property
    def lost_reason(self) -> str | None:
        """Why the link is not usable now (None when it is): nothing received yet, a timeout, lost control..."""
        self._auto()
        return "link closed" if self._closed else self._lost

    @property
    def last_reason(self) -> str | None:
        """Why the last ``state_at`` / ``attitude_at`` returned None or the last ``command`` was not sent."""
        return self._last_reason

    @property
    def last_setpoint(self) -> Setpoint | None:
        """The last command and what became of it."""
        return self._last_setpoint

    def latency(self) -> dict[str, dict[str, float]]:
        """The latency statistics (see :class:`GimbalTimeline`), seconds."""
        return self.timeline.latency.summary()

    # --- the GimbalLink protocol ---------------------------------------------------------------------------
    def command(self, pan_rad: float, tilt_rad: float, stamp_s: float, *,
                rate_rad_s: tuple[float, float] | None = None,
                horizon_rate_rad_s: tuple[float, float] | None = None) -> None:
        """Point the camera at a body-relative pan/tilt (the kinematic model's G frame), at the frame's stamp.

        ``rate_rad_s`` is the setpoint's own body-relative (pan, tilt) rate, rad/s, when the caller knows it (the
        tracked window's motion), kept on :attr:`last_setpoint`. ``horizon_rate_rad_s``, the (pitch, yaw) rate
        relative to the horizon and heading (the window's line-of-sight motion in the vehicle frame), is the rate
        feed-forward sent with the setpoint. The body-relative rate is not turned into one: it carries the
        vehicle's wobble, which a stabilised gimbal removes already (measured: fed forward it cut the car's
        coverage at GPS 1 m from 0.97 to 0.46-0.73). A NaN component is unknown.

        The direction is converted to the horizon-relative setpoint with the vehicle's roll and pitch interpolated
        to ``stamp_s`` (:func:`microinspect.geometry.frames.horizon_pitch_yaw_from_body`). Without an attitude at that
        time nothing is sent (:attr:`last_setpoint` says why); that is a normal event, not an error.

        Raises:
            InputError: a non-finite angle or stamp.
        """
        pan = finite_float(pan_rad, "pan_rad")
        tilt = finite_float(tilt_rad, "tilt_rad")
        stamp = finite_float(stamp_s, "stamp_s")
        rate = None
        if rate_rad_s is not None:
            rate = (float(rate_rad_s[0]), float(rate_rad_s[1]))
        self._auto()
        with self._lock:
            if self._closed:
                sp = Setpoint(stamp, pan, tilt, reason="link closed")
            else:
                lk = self.timeline.horizon_setpoint(pan, tilt, stamp)
                if not lk.ok:
                    sp = Setpoint(stamp, pan, tilt, reason=f"no vehicle attitude to convert the command: {lk.reason}")
                else:
                    pitch, yaw = lk.value
                    pitch, yaw, clipped = self.limits.clip(pitch, yaw)
                    h_rate = None
                    if horizon_rate_rad_s is not None and not clipped:
                        h_rate = (float(horizon_rate_rad_s[0]), float(horizon_rate_rad_s[1]))
                    sent = self._send_setpoint(pitch, yaw, rate_rad_s=h_rate)
                    sp = Setpoint(stamp, pan, tilt, pitch, yaw, sent, None if sent else "transport not ready", clipped,
                                  rate)
            self._last_setpoint = sp
            if not sp.sent:
                self._last_reason = sp.reason

    def state_at(self, stamp_s: float) -> GimbalState | None:
        """The body-relative gimbal state at ``stamp_s`` (reports and attitude interpolated to it), or None.

        None while the link is lost (:attr:`lost_reason`) or the stamp is out of the buffers' range
        (:attr:`last_reason`).
        """
        stamp = finite_float(stamp_s, "stamp_s")
        self._auto()
        with self._lock:
            if self._closed or self._lost:
                self._last_reason = "link closed" if self._closed else self._lost
                return None
            lk = self.timeline.state_at(stamp)
            if not lk.ok:
                self._last_reason = lk.reason
                return None
            return lk.value

    def attitude_at(self, stamp_s: float) -> VehicleAttitude | None:
        """The vehicle attitude interpolated to ``stamp_s``, or None (:attr:`last_reason` says why)."""
        stamp = finite_float(stamp_s, "stamp_s")
        self._auto()
        with self._lock:
            if self._closed:
                self._last_reason = "link closed"
                return None
            lk = self.timeline.attitude_at(stamp)
            if not lk.ok:
                self._last_reason = lk.reason
                return None
            return lk.value

    def close(self, neutral: bool | None = None) -> None:
        """Send the gimbal to neutral (default: ``neutral_on_close``), give control back, close. Never raises
        for a lost link; idempotent."""
        with self._lock:
            if self._closed:
                return
            try:
                self._close_transport(self.neutral_on_close if neutral is None else bool(neutral))
            finally:
                self._closed = True

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()


# --- in-process -----------------------------------------------------------------------------------------------

@register("gimbal", "inproc")
class InprocGimbalLink(TimelineGimbalLink):
    """A gimbal link backed by a Python object (:class:`GimbalBackend`), e.g. the simulator or a :class:`FakeGimbal`.

    Each poll takes the backend's newest attitude and report (when their stamps are new) into the timeline. Link
    loss is the backend going quiet: no new samples for the timeouts, on the backend's clock.

    Args:
        backend: the gimbal and vehicle; a level, motionless :class:`FakeGimbal` when omitted.
        clock: defaults to ``backend.now_s``.
        other keyword arguments: see :class:`TimelineGimbalLink`.
    """

    def __init__(self, backend: GimbalBackend | None = None, *, clock: Callable[[], float] | None = None, **kwargs):
        backend = FakeGimbal() if backend is None else backend
        missing = [m for m in ("now_s", "vehicle_attitude", "gimbal_report", "set_pitchyaw")
                   if not callable(getattr(backend, m, None))]
        if missing:
            raise InputError(f"inproc gimbal backend {type(backend).__name__} lacks {missing}; see GimbalBackend")
        super().__init__(clock=clock or backend.now_s, **kwargs)
        self.backend = backend
        limits = getattr(backend, "limits", None)
        if isinstance(limits, GimbalLimits):
            self.limits = limits

    def _receive(self, now_s: float) -> int:
        n = 0
        att = self.backend.vehicle_attitude()
        newest = self.timeline.attitude.newest_s
        if att is not None and (newest is None or att.stamp_s != newest):
            self._on_attitude(att, now_s)
            n += 1
        rep = self.backend.gimbal_report()
        newest = self.timeline.gimbal.newest_s
        if rep is not None and (newest is None or rep.stamp_s != newest):
            self._on_report(rep, now_s)
            n += 1
        return n

    def _send_setpoint(self, pitch_rad: float, yaw_rad: float, *, neutral: bool = False,
                       rate_rad_s: tuple[float, float] | None = None) -> bool:
        if rate_rad_s is None:
            self.backend.set_pitchyaw(pitch_rad, yaw_rad, neutral=neutral)
        else:
            self.backend.set_pitchyaw(pitch_rad, yaw_rad, neutral=neutral, rate_rad_s=rate_rad_s)
        return True

    def _close_transport(self, neutral: bool) -> None:
        if neutral:
            try:
                self.backend.set_pitchyaw(0.0, 0.0, neutral=True)
            except Exception as e:  # closing must not fail because the backend is gone
                log.warning("could not send the gimbal to neutral on close: %s", e)


@register("gimbal", "mavlink")
def open_mavlink_link(url: str, *, connect: bool = True, take_control: bool = True,
                      connect_timeout_s: float = 5.0, pump: Callable[[], object] | None = None, **kwargs):
    """Build a :class:`~microinspect.gimbal.mavlink.MavlinkGimbalLink`, wait for the vehicle and take control.

    Args:
        url: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` or a serial device (``/dev/ttyTHS1``,
            with ``baud=``).
        connect: wait (up to ``connect_timeout_s``) for the vehicle's heartbeat.
        take_control: then take gimbal control (MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE naming us).
        pump: called while waiting, for a peer stepped in the same thread (the simulator endpoint).
        **kwargs: :class:`~microinspect.gimbal.mavlink.MavlinkGimbalLink` options.

    Raises:
        LinkError: no heartbeat in time, control refused or not acknowledged (the link is closed then).
    """
    from microinspect.gimbal.mavlink import MavlinkGimbalLink  # pymavlink only when this backend is picked

    link = MavlinkGimbalLink(url, **kwargs)
    try:
        if connect or take_control:
            link.connect(timeout_s=connect_timeout_s, pump=pump)
        if take_control:
            link.take_control(pump=pump)
    except BaseException:
        link.close(neutral=False)
        raise
    return link


# --- a fake gimbal for tests ----------------------------------------------------------------------------------

AttitudeSource = Callable[[float], tuple[float, float, float]]


class FakeGimbal:
    """A stabilised 2-axis gimbal on a vehicle, in Python: the :class:`GimbalBackend` for tests and demos.

    The gimbal follows horizon-relative pitch/yaw setpoints as a first-order servo (time constant ``tau_s``),
    keeps its roll level with the horizon, and reports ``V_R_Gt = Rz(yaw) Ry(pitch)`` (or the earth-frame
    quaternion with ``delta_yaw``) with its angular velocity in the same frame. The vehicle attitude comes from
    ``attitude``: a constant (roll, pitch, yaw) in radians or a function of time. Time moves only when the test
    calls :meth:`advance` / :meth:`step_to`. ``online = False`` makes it go silent (a lost link).

    Args:
        tau_s: servo time constant (s).
        attitude: (roll, pitch, yaw) radians, or ``f(t_s) -> (roll, pitch, yaw)``.
        pitch_limits_rad: (min, max) of the horizon-relative pitch (default -135..45 deg, the simulated rig's).
        report_delay_s: reports describe the gimbal this long before ``now_s`` (a sensor/transport delay).
        earth_frame: report yaw relative to North (GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME) instead of the heading.
        t0_s: the start time.
    """

    def __init__(self, *, tau_s: float = 0.05, attitude: tuple[float, float, float] | AttitudeSource = (0.0, 0.0, 0.0),
                 pitch_limits_rad: tuple[float, float] = (math.radians(-135.0), math.radians(45.0)),
                 report_delay_s: float = 0.0, earth_frame: bool = False, t0_s: float = 0.0):
        if not tau_s > 0:
            raise InputError(f"tau_s must be > 0, got {tau_s}")
        if not report_delay_s >= 0:
            raise InputError(f"report_delay_s must be >= 0, got {report_delay_s}")
        self.tau_s = float(tau_s)
        self._attitude = attitude if callable(attitude) else (lambda t, a=tuple(float(v) for v in attitude): a)
        self.limits = GimbalLimits(pitch_min_rad=float(pitch_limits_rad[0]), pitch_max_rad=float(pitch_limits_rad[1]),
                                   yaw_min_rad=-math.pi, yaw_max_rad=math.pi, roll_min_rad=0.0, roll_max_rad=0.0)
        self.report_delay_s = float(report_delay_s)
        self.earth_frame = bool(earth_frame)
        self.t_s = float(t0_s)
        self.online = True
        self.pitch_rad = 0.0
        self.yaw_rad = 0.0
        self.target = (0.0, 0.0)
        self.setpoints: deque[tuple[float, float, float, bool]] = deque(maxlen=1000)  # (t, pitch, yaw, neutral)
        self._history: deque[tuple[float, float, float, float, float]] = deque(maxlen=4096)
        self._report_cache: tuple | None = None
        self._record()

    # --- simulation ----------------------------------------------------------------------------------------
    def attitude_of(self, t_s: float) -> tuple[float, float, float]:
        """The vehicle's (roll, pitch, yaw) at ``t_s``."""
        r, p, y = self._attitude(t_s)
        return float(r), float(p), float(y)

    def _rates(self) -> tuple[float, float]:
        return ((self.target[0] - self.pitch_rad) / self.tau_s,
                frames.wrap_angle(self.target[1] - self.yaw_rad) / self.tau_s)

    def _record(self) -> None:
        self._history.append((self.t_s, self.pitch_rad, self.yaw_rad, *self._rates()))

    def advance(self, dt_s: float) -> None:
        """Move time on by ``dt_s``; the servo follows its target exactly (exponential approach)."""
        if not dt_s >= 0:
            raise InputError(f"dt_s must be >= 0, got {dt_s}")
        k = 1.0 - math.exp(-dt_s / self.tau_s)
        self.pitch_rad += k * (self.target[0] - self.pitch_rad)
        self.yaw_rad = frames.wrap_angle(self.yaw_rad + k * frames.wrap_angle(self.target[1] - self.yaw_rad))
        self.t_s += dt_s
        self._record()

    def step_to(self, t_s: float) -> None:
        self.advance(max(float(t_s) - self.t_s, 0.0))

    def V_R_Gt(self) -> np.ndarray:
        """The gimbal attitude now, vehicle frame (3, 3)."""
        return frames.horizon_rotation(self.pitch_rad, self.yaw_rad)

    def true_G_R_Gt(self, G_R_B=None) -> np.ndarray:
        """The body-relative attitude now (3, 3): what a perfect link should return for ``state_at(now)``."""
        roll, pitch, _ = self.attitude_of(self.t_s)
        return frames.body_from_horizon(self.V_R_Gt(), roll, pitch, G_R_B=G_R_B)

    # --- GimbalBackend -------------------------------------------------------------------------------------
    def now_s(self) -> float:
        return self.t_s

    def vehicle_attitude(self) -> VehicleAttitude | None:
        if not self.online:
            return None
        return VehicleAttitude(self.t_s, *self.attitude_of(self.t_s))

    def gimbal_report(self) -> GimbalReport | None:
        if not self.online:
            return None
        want = self.t_s - self.report_delay_s
        entry = None
        for h in reversed(self._history):
            if h[0] <= want + 1e-12:
                entry = h
                break
        if entry is None:
            return None
        if self._report_cache is not None and self._report_cache[0] is entry:
            return self._report_cache[1]  # polled again with no time passed: the same report
        t, pitch, yaw, pitch_rate, yaw_rate = entry
        q_pitch = np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
        q_V = frames.quat_multiply(frames.quat_about_z(yaw), q_pitch)
        # Rate of Rz(yaw) Ry(pitch), expressed in V: yaw about z, pitch about the yawed y axis.
        w_V = np.array([-pitch_rate * math.sin(yaw), pitch_rate * math.cos(yaw), yaw_rate])
        if not self.earth_frame:
            rep = GimbalReport(t, q_V, "vehicle", w_V, source="fake")
        else:
            vyaw = self.attitude_of(t)[2]
            h = 1e-4
            vyaw_rate = frames.wrap_angle(self.attitude_of(t + h)[2] - self.attitude_of(t - h)[2]) / (2 * h)
            q_E = frames.quat_multiply(frames.quat_about_z(vyaw), q_V)
            w_E = w_V + np.array([0.0, 0.0, vyaw_rate])
            rep = GimbalReport(t, q_E, "earth", w_E, delta_yaw_rad=vyaw, delta_yaw_velocity_rad_s=vyaw_rate,
                               source="fake")
        self._report_cache = (entry, rep)
        return rep

    def set_pitchyaw(self, pitch_rad: float, yaw_rad: float, *, neutral: bool = False,
                     rate_rad_s: tuple[float, float] | None = None) -> None:
        if not self.online:
            return
        if neutral:
            self.target = (0.0, 0.0)
        else:
            lo, hi = self.limits.pitch_min_rad, self.limits.pitch_max_rad
            self.target = (min(max(float(pitch_rad), lo), hi), frames.wrap_angle(float(yaw_rad)))
        self.setpoints.append((self.t_s, *self.target, bool(neutral)))
