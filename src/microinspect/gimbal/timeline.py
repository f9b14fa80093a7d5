"""Stamped ring buffers of vehicle attitude and gimbal reports, interpolated to a navigation frame's stamp.

The gimbal reports its attitude relative to the horizon; turning that into the body-relative ``G_R_Gt`` the
kinematic model wants needs the vehicle's roll and pitch *at the same instant*, and both must be taken at the
navigation frame's stamp, not at whatever time the newest message happened to arrive (a 100 ms skew at 10 deg/s is
1 deg). So every message is stamped on the robot clock and kept for a short while:

* :class:`AngleTimeline`: Euler angles, interpolated linearly along the shorter way round the circle;
* :class:`RotationTimeline`: quaternions, interpolated by slerp (checked against scipy's ``Slerp`` in the tests);
* both extrapolate past their ends by at most ``max_extrapolation_s`` (linearly: the rate of the last stretch) and
  answer with a reason instead of a value beyond that, across a gap longer than ``max_gap_s`` (an outage), or
  before the oldest sample kept (``horizon_s``);
* :class:`GimbalTimeline` holds one of each and does the conversions (with :mod:`microinspect.geometry.frames`);
* :class:`BootClock` maps a MAVLink ``time_boot_ms`` to the robot clock;
* :class:`LatencyMonitor` keeps the skews between the streams for the logs.

Samples must arrive in stamp order (UDP can reorder: a late one is dropped and counted); one far older than the
newest (``reset_after_s``) means the sender's clock restarted (a reboot), and the buffer starts again.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry import frames
from microinspect.interfaces import GimbalState, VehicleAttitude

T = TypeVar("T")

YAW_FRAMES = ("vehicle", "earth")


def _finite_stamp(stamp_s, what: str) -> float:
    try:
        t = float(stamp_s)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected a stamp in seconds (float), got {stamp_s!r}") from None
    if not math.isfinite(t):
        raise InputError(f"{what}: expected a finite stamp in seconds, got {t}")
    return t


# --- values ---------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Lookup(Generic[T]):
    """The answer of a timeline query: a value, or None and the reason why not.

    Attributes:
        value: the interpolated value, or None.
        reason: why there is no value (out of range, a gap, nothing received), else None.
        extrapolated_s: how far past the newest (> 0) or before the oldest (< 0) sample the query was; 0 inside.
    """

    value: T | None
    reason: str | None = None
    extrapolated_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.value is not None


@dataclass(frozen=True, eq=False)
class GimbalReport:
    """One gimbal attitude report as the gimbal gives it (GIMBAL_DEVICE_ATTITUDE_STATUS semantics).

    Attributes:
        stamp_s: the time the attitude holds for, on the robot clock.
        quat_wxyz: (4,) the gimbal attitude (w, x, y, z): ``V_R_Gt`` when ``yaw_frame`` is "vehicle" (roll and pitch
            relative to the horizon, yaw relative to the vehicle heading), ``E_R_Gt`` when "earth" (yaw from North).
        yaw_frame: "vehicle" or "earth".
        angular_velocity_rad_s: (3,) in the same frame (x roll right, y pitch up, z yaw right); NaN where unknown.
        delta_yaw_rad: the yaw between the earth and vehicle frames the gimbal used (NaN if unknown).
        delta_yaw_velocity_rad_s: its rate (NaN if unknown).
        flags: the sender's flags (GIMBAL_DEVICE_FLAGS for MAVLink), for logs.
        source: who sent it (e.g. "1/154"), for logs.
    """

    stamp_s: float
    quat_wxyz: np.ndarray
    yaw_frame: str = "vehicle"
    angular_velocity_rad_s: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    delta_yaw_rad: float = float("nan")
    delta_yaw_velocity_rad_s: float = float("nan")
    flags: int = 0
    source: str = ""

    def __post_init__(self):
        object.__setattr__(self, "stamp_s", _finite_stamp(self.stamp_s, "gimbal report"))
        q = np.asarray(self.quat_wxyz, dtype=float).reshape(-1)
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            raise InputError("gimbal report: expected a finite quaternion (w, x, y, z), "
                             f"got {np.asarray(self.quat_wxyz).tolist()}")
        if self.yaw_frame not in YAW_FRAMES:
            raise InputError(f"gimbal report: yaw_frame must be one of {YAW_FRAMES}, got {self.yaw_frame!r}")
        w = np.asarray(self.angular_velocity_rad_s, dtype=float).reshape(-1)
        if w.shape != (3,):
            raise InputError(f"gimbal report: angular velocity must have shape (3,), got {w.shape}")
        object.__setattr__(self, "quat_wxyz", q)
        object.__setattr__(self, "angular_velocity_rad_s", w)


# --- buffers --------------------------------------------------------------------------------------------------

class _StampedRing:
    """Stamps in increasing order, the bracketing logic and the bounds; subclasses keep the values."""

    def __init__(self, name: str, *, capacity: int = 512, horizon_s: float = 2.0, max_extrapolation_s: float = 0.1,
                 max_gap_s: float = 0.5, reset_after_s: float = 1.0, rate_baseline_s: float = 0.02):
        if capacity < 2:
            raise InputError(f"{name}: capacity must be at least 2, got {capacity}")
        for key, v in (("horizon_s", horizon_s), ("max_gap_s", max_gap_s), ("reset_after_s", reset_after_s)):
            if not v > 0:
                raise InputError(f"{name}: {key} must be > 0, got {v}")
        if not max_extrapolation_s >= 0:
            raise InputError(f"{name}: max_extrapolation_s must be >= 0, got {max_extrapolation_s}")
        self.name = name
        self.capacity = int(capacity)
        self.horizon_s = float(horizon_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.max_gap_s = float(max_gap_s)
        self.reset_after_s = float(reset_after_s)
        # Extrapolation takes its rate over at least this long a stretch, so that two samples 1 ms apart do not
        # turn their jitter into a wild rate.
        self.rate_baseline_s = float(rate_baseline_s)
        self._t: list[float] = []
        self.dropped_out_of_order = 0
        self.resets = 0

    def __len__(self) -> int:
        return len(self._t)

    @property
    def newest_s(self) -> float | None:
        return self._t[-1] if self._t else None

    @property
    def oldest_s(self) -> float | None:
        return self._t[0] if self._t else None

    def clear(self) -> None:
        self._t.clear()
        self._clear_values()

    # subclass hooks
    def _clear_values(self) -> None:
        raise NotImplementedError

    def _append_value(self, value) -> None:
        raise NotImplementedError

    def _replace_last_value(self, value) -> None:
        raise NotImplementedError

    def _drop_front(self, n: int) -> None:
        raise NotImplementedError

    def _insert(self, stamp_s: float, value) -> bool:
        t = self._t
        if t and stamp_s < t[-1]:
            if stamp_s < t[-1] - self.reset_after_s:
                # The sender's clock went back: it restarted. Old samples are on another time base now.
                self.resets += 1
                self.clear()
            else:
                self.dropped_out_of_order += 1
                return False
        if t and stamp_s == t[-1]:
            self._replace_last_value(value)
            return True
        t.append(stamp_s)
        self._append_value(value)
        n_drop = max(len(t) - self.capacity, 0)
        n_drop = max(n_drop, bisect.bisect_left(t, stamp_s - self.horizon_s))
        n_drop = min(n_drop, len(t) - 1)
        if n_drop:
            del t[:n_drop]
            self._drop_front(n_drop)
        return True

    def _locate(self, stamp_s: float):
        """(i0, i1, s, extrapolated_s) with the value at ``v[i0] + s (v[i1] - v[i0])``, or a reason (str)."""
        t = self._t
        n = len(t)
        if n == 0:
            return f"no {self.name} received yet"
        if stamp_s > t[-1] or stamp_s < t[0]:
            after = stamp_s > t[-1]
            off = stamp_s - (t[-1] if after else t[0])
            if abs(off) > self.max_extrapolation_s:
                where = "after the newest" if after else "before the oldest"
                return (f"{self.name}: stamp {stamp_s:.3f} s is {abs(off) * 1e3:.0f} ms {where} sample "
                        f"(extrapolation limit {self.max_extrapolation_s * 1e3:.0f} ms)")
            if n == 1:
                return 0, 0, 0.0, off
            if after:
                i1 = n - 1
                i0 = max(min(bisect.bisect_right(t, t[i1] - self.rate_baseline_s) - 1, i1 - 1), 0)
            else:
                i0 = 0
                i1 = min(max(bisect.bisect_left(t, t[0] + self.rate_baseline_s), 1), n - 1)
            span = t[i1] - t[i0]
            if span > self.max_gap_s:  # the last stretch spans an outage: its rate means nothing, hold instead
                k = i1 if after else i0
                return k, k, 0.0, off
            return i0, i1, (stamp_s - t[i0]) / span, off
        i1 = bisect.bisect_left(t, stamp_s)
        if t[i1] == stamp_s:
            return i1, i1, 0.0, 0.0
        i0 = i1 - 1
        gap = t[i1] - t[i0]
        if gap > self.max_gap_s:
            return (f"{self.name}: stamp {stamp_s:.3f} s falls in a {gap * 1e3:.0f} ms gap between samples "
                    f"(limit {self.max_gap_s * 1e3:.0f} ms; a link outage?)")
        return i0, i1, (stamp_s - t[i0]) / gap, 0.0


class AngleTimeline(_StampedRing):
    """A stamped buffer of angle vectors (k,), in radians, interpolated along the shorter way round.

    >>> tl = AngleTimeline("yaw", max_gap_s=2.0)
    >>> _ = tl.add(0.0, [3.1]); _ = tl.add(1.0, [-3.1])  # crossing +-pi, not a full turn back
    >>> round(float(abs(tl.at(0.5).value[0])), 6)
    3.141593
    """

    def __init__(self, name: str = "angles", **kwargs):
        super().__init__(name, **kwargs)
        self._v: list[np.ndarray] = []

    def _clear_values(self):
        self._v.clear()

    def _append_value(self, value):
        self._v.append(value)

    def _replace_last_value(self, value):
        self._v[-1] = value

    def _drop_front(self, n):
        del self._v[:n]

    def add(self, stamp_s: float, angles_rad) -> bool:
        """Add a sample; False when it was dropped (out of order). A restart of the clock clears the buffer."""
        stamp = _finite_stamp(stamp_s, self.name)
        a = np.array(angles_rad, dtype=float).reshape(-1)
        if not np.all(np.isfinite(a)):
            raise InputError(f"{self.name}: expected finite angles in radians, got {a.tolist()}")
        if self._v and a.shape != self._v[-1].shape:
            raise InputError(f"{self.name}: expected {self._v[-1].shape[0]} angles like the samples before, "
                             f"got {a.shape[0]}")
        return self._insert(stamp, a)

    def at(self, stamp_s: float) -> Lookup[np.ndarray]:
        """The angles (k,) at ``stamp_s``, wrapped to [-pi, pi)."""
        where = self._locate(_finite_stamp(stamp_s, self.name))
        if isinstance(where, str):
            return Lookup(None, where)
        i0, i1, s, off = where
        a0 = self._v[i0]
        a = a0 if i0 == i1 else a0 + s * frames.wrap_angle(self._v[i1] - a0)
        return Lookup(np.asarray(frames.wrap_angle(a), dtype=float).reshape(-1), None, off)


@dataclass(frozen=True, eq=False)
class RotationSample:
    """A rotation from a :class:`RotationTimeline`: matrix (3, 3), quaternion (4,) (w, x, y, z), rate (3,)."""

    R: np.ndarray
    quat_wxyz: np.ndarray
    angular_velocity_rad_s: np.ndarray


class RotationTimeline(_StampedRing):
    """A stamped buffer of rotations with their reported angular velocities (3,), NaN where not reported.

    Rotations are kept as (w, x, y, z) quaternions and interpolated by spherical linear interpolation of the
    bracketing pair (:func:`microinspect.geometry.frames.quat_slerp`, the rotations scipy's ``Slerp`` gives, at a
    fraction of its per-call cost); past the ends, within the limit, the same great circle is continued.
    """

    def __init__(self, name: str = "rotations", **kwargs):
        super().__init__(name, **kwargs)
        self._q: list[np.ndarray] = []  # (4,) w, x, y, z, unit
        self._w: list[np.ndarray] = []

    def _clear_values(self):
        self._q.clear()
        self._w.clear()

    def _append_value(self, value):
        self._q.append(value[0])
        self._w.append(value[1])

    def _replace_last_value(self, value):
        self._q[-1], self._w[-1] = value

    def _drop_front(self, n):
        del self._q[:n]
        del self._w[:n]

    def add(self, stamp_s: float, rotation, angular_velocity_rad_s=(np.nan, np.nan, np.nan)) -> bool:
        """Add a rotation, a (w, x, y, z) quaternion (4,) or a matrix (3, 3), with its angular velocity (3,)
        (NaN where unknown); False when dropped (out of order)."""
        stamp = _finite_stamp(stamp_s, self.name)
        r = np.asarray(rotation, dtype=float)
        if r.shape == (3, 3):
            if not np.all(np.isfinite(r)):
                raise InputError(f"{self.name}: rotation matrix contains NaN or inf")
            q = frames.quat_wxyz_from_rotation(r)
        elif r.shape == (4,):
            q = frames.normalized_quat_wxyz(r)
        else:
            raise InputError(f"{self.name}: expected a quaternion (4,) or a rotation matrix (3, 3), "
                             f"got shape {r.shape}")
        w = np.array(angular_velocity_rad_s, dtype=float).reshape(-1)
        if w.shape != (3,):
            raise InputError(f"{self.name}: angular velocity must have shape (3,), got {w.shape}")
        return self._insert(stamp, (q, w))

    def _rate_estimate(self, i0: int, i1: int) -> np.ndarray:
        """Angular velocity (3,) from a pair of samples, expressed in the frame the rotations are relative to."""
        if i0 == i1:
            if len(self._t) < 2:
                return np.full(3, np.nan)
            i0, i1 = (i1 - 1, i1) if i1 > 0 else (0, 1)
        dt = self._t[i1] - self._t[i0]
        if dt <= 0 or dt > self.max_gap_s:
            return np.full(3, np.nan)
        # R1 = exp([w] dt) R0 for a rate w expressed in the reference frame (V for gimbal reports).
        return frames.quat_rotvec(frames.quat_multiply(self._q[i1], frames.quat_conjugate(self._q[i0]))) / dt

    def at(self, stamp_s: float) -> Lookup[RotationSample]:
        """The rotation and angular velocity at ``stamp_s``.

        The angular velocity is the reported one, interpolated; components the sender left unknown (NaN) are
        estimated from the rotation between neighbouring samples, so the value is finite once two reports exist.
        """
        where = self._locate(_finite_stamp(stamp_s, self.name))
        if isinstance(where, str):
            return Lookup(None, where)
        i0, i1, s, off = where
        if i0 == i1:
            q = self._q[i0]
            w = self._w[i0].copy()
        else:
            q = frames.quat_slerp(self._q[i0], self._q[i1], s)
            s_w = min(max(s, 0.0), 1.0)  # rates are held at the ends, not extrapolated
            w = self._w[i0] + s_w * (self._w[i1] - self._w[i0])
        if not np.all(np.isfinite(w)):
            w = np.where(np.isfinite(w), w, self._rate_estimate(i0, i1))
        return Lookup(RotationSample(frames.rotation_from_quat_wxyz(q), q, w), None, off)


# --- clocks and latency ---------------------------------------------------------------------------------------

class BootClock:
    """Maps a sender's boot time (MAVLink ``time_boot_ms`` / 1000) to the robot clock: ``robot = boot + offset``.

    Two modes, kept simple on purpose:

    * fixed (default): ``offset_s`` is given. In the simulator the autopilot's boot time *is* the simulator clock
      (offset 0); on a drone whose navigation frames are stamped with the autopilot's time, likewise.
    * ``estimate=True``: the offset is the smallest ``receive_s - boot_s`` seen over the last ``window`` messages,
      i.e. the receive clock (the robot clock) minus the boot clock, biased late by the smallest transport delay
      (about a millisecond on a serial link at 921600 baud). Use it when the navigation frames are stamped with the
      companion computer's clock and the autopilot's clock is not synchronised to it, or for a gimbal device with
      its own boot clock. (MAVLink TIMESYNC would remove that bias; it is not implemented.)

    A boot time that jumps back by more than a second is a reboot: the estimate starts again.
    """

    def __init__(self, offset_s: float = 0.0, *, estimate: bool = False, window: int = 500):
        if not math.isfinite(offset_s):
            raise InputError(f"clock offset must be finite seconds, got {offset_s}")
        self.fixed_offset_s = float(offset_s)
        self.estimate = bool(estimate)
        self._diffs: deque[float] = deque(maxlen=max(int(window), 1))
        self._last_boot_s: float | None = None
        self.reboots = 0

    @property
    def offset_s(self) -> float:
        if self.estimate and self._diffs:
            return min(self._diffs)
        return self.fixed_offset_s

    def to_robot(self, boot_s: float, receive_s: float = float("nan")) -> float:
        """The robot-clock stamp (s) of a boot-time stamp (s); ``receive_s`` (robot clock) feeds the estimate."""
        if self._last_boot_s is not None and boot_s < self._last_boot_s - 1.0:
            self.reboots += 1
            self._diffs.clear()
        self._last_boot_s = boot_s
        if self.estimate and math.isfinite(receive_s):
            self._diffs.append(receive_s - boot_s)
        return boot_s + self.offset_s


@dataclass
class LatencyStats:
    """Running statistics of one latency, seconds."""

    count: int = 0
    last: float = float("nan")
    mean: float = float("nan")
    min: float = float("nan")
    max: float = float("nan")

    def add(self, x: float) -> None:
        if not math.isfinite(x):
            return
        self.count += 1
        self.last = x
        self.mean = x if self.count == 1 else self.mean + (x - self.mean) / self.count
        self.min = x if self.count == 1 else min(self.min, x)
        self.max = x if self.count == 1 else max(self.max, x)


class LatencyMonitor:
    """Named :class:`LatencyStats`; what the links measure is documented where they add to it."""

    def __init__(self):
        self.stats: dict[str, LatencyStats] = {}

    def add(self, name: str, seconds: float) -> None:
        self.stats.setdefault(name, LatencyStats()).add(float(seconds))

    def summary(self) -> dict[str, dict[str, float]]:
        return {k: {"count": v.count, "last_s": v.last, "mean_s": v.mean, "min_s": v.min, "max_s": v.max}
                for k, v in self.stats.items()}

    def line(self) -> str:
        """One log line: ``name mean/max ms`` per statistic."""
        return ", ".join(f"{k} {v.mean * 1e3:.1f}/{v.max * 1e3:.1f} ms (n={v.count})"
                         for k, v in self.stats.items() if v.count)

    def reset(self) -> None:
        self.stats.clear()


# --- the two streams together ---------------------------------------------------------------------------------

class GimbalTimeline:
    """Vehicle attitude and gimbal reports on the robot clock, and the conversions between body and horizon.

    Args:
        G_R_B: (3, 3) the gimbal base G relative to the body B (identity when the base is mounted square).
        attitude_max_extrapolation_s, report_max_extrapolation_s: how far past the newest sample a query may go.
            Gimbal reports come slower (GIMBAL_DEVICE_ATTITUDE_STATUS "e.g. 5 Hz") than ATTITUDE (50-100 Hz).
        attitude_max_gap_s, report_max_gap_s: a longer gap between two samples is an outage, not interpolated.
        horizon_s: how long samples are kept, relative to the newest.
        capacity: most samples kept per stream.

    Latencies recorded (:attr:`latency`):
        ``report_age_s``: newest attitude stamp minus a gimbal report's stamp when the report arrives (how far the
        gimbal stream lags the attitude stream); ``report_receive_delay_s`` / ``attitude_receive_delay_s``: receive
        time minus stamp (transport plus clock offset error); ``query_ahead_of_report_s``: a ``state_at`` stamp minus
        the newest report stamp (how far the report had to be extrapolated, negative when interpolated).
    """

    def __init__(self, *, G_R_B=None, attitude_max_extrapolation_s: float = 0.1,
                 report_max_extrapolation_s: float = 0.25, attitude_max_gap_s: float = 0.5,
                 report_max_gap_s: float = 1.0, horizon_s: float = 2.0, capacity: int = 512):
        if G_R_B is not None:
            G_R_B = np.asarray(G_R_B, dtype=float)
            if G_R_B.shape != (3, 3) or np.abs(G_R_B @ G_R_B.T - np.eye(3)).max() > 1e-6 or np.linalg.det(G_R_B) < 0:
                raise InputError("G_R_B: expected a proper rotation matrix (3, 3)")
        self.G_R_B = G_R_B
        self.attitude = AngleTimeline("vehicle attitude", capacity=capacity, horizon_s=horizon_s,
                                      max_extrapolation_s=attitude_max_extrapolation_s, max_gap_s=attitude_max_gap_s)
        self.gimbal = RotationTimeline("gimbal report", capacity=capacity, horizon_s=horizon_s,
                                       max_extrapolation_s=report_max_extrapolation_s, max_gap_s=report_max_gap_s)
        self.latency = LatencyMonitor()
        self.last_drop_reason: str | None = None
        self._last_report: GimbalReport | None = None

    def clear(self) -> None:
        self.attitude.clear()
        self.gimbal.clear()
        self._last_report = None

    # --- input ---------------------------------------------------------------------------------------------
    def add_attitude(self, attitude: VehicleAttitude, receive_s: float = float("nan")) -> bool:
        """Add a vehicle attitude; False when dropped (out of order)."""
        ok = self.attitude.add(attitude.stamp_s, [attitude.roll_rad, attitude.pitch_rad, attitude.yaw_rad])
        if ok:
            self.latency.add("attitude_receive_delay_s", receive_s - attitude.stamp_s)
        return ok

    def add_report(self, report: GimbalReport, receive_s: float = float("nan")) -> bool:
        """Add a gimbal report, normalised to the vehicle frame; False (and :attr:`last_drop_reason`) if dropped.

        An earth-frame report is turned to the vehicle frame with its own ``delta_yaw`` when given, else with the
        vehicle's yaw at the report's stamp (so it needs an attitude around that time).
        """
        q = frames.normalized_quat_wxyz(report.quat_wxyz)
        w = np.array(report.angular_velocity_rad_s, dtype=float)
        if report.yaw_frame == "earth":
            yaw = report.delta_yaw_rad
            if not math.isfinite(yaw):
                att = self.attitude.at(report.stamp_s)
                if not att.ok:
                    self.last_drop_reason = ("earth-frame gimbal report without delta_yaw and no vehicle yaw: "
                                             f"{att.reason}")
                    return False
                yaw = float(att.value[2])
            q = frames.vehicle_quat_from_earth(q, yaw)
            w = frames.vehicle_rate_from_earth(w, report.delta_yaw_velocity_rad_s)
        if not self.gimbal.add(report.stamp_s, q, w):
            self.last_drop_reason = (f"gimbal report at {report.stamp_s:.3f} s is older than the newest "
                                     f"({self.gimbal.newest_s:.3f} s): out of order")
            return False
        self._last_report = report
        if self.attitude.newest_s is not None:
            self.latency.add("report_age_s", self.attitude.newest_s - report.stamp_s)
        self.latency.add("report_receive_delay_s", receive_s - report.stamp_s)
        return True

    # --- queries -------------------------------------------------------------------------------------------
    def attitude_at(self, stamp_s: float) -> Lookup[VehicleAttitude]:
        """The vehicle attitude interpolated to ``stamp_s``."""
        lk = self.attitude.at(stamp_s)
        if not lk.ok:
            return Lookup(None, lk.reason)
        r, p, y = (float(v) for v in lk.value)
        return Lookup(VehicleAttitude(float(stamp_s), r, p, y), None, lk.extrapolated_s)

    def state_at(self, stamp_s: float) -> Lookup[GimbalState]:
        """The body-relative gimbal state at ``stamp_s``: report and vehicle attitude both interpolated to it.

        ``G_R_Gt = G_R_B V_R_B(t)^T V_R_Gt(t)``, from the full reported quaternion, so the camera's real roll about
        its axis (whatever the levelled gimbal and the vehicle's roll make it) reaches the kinematic model.
        The angular velocity is the gimbal's, in the vehicle frame V (see :class:`RotationTimeline`).
        """
        g = self.gimbal.at(stamp_s)
        if not g.ok:
            return Lookup(None, g.reason)
        a = self.attitude.at(stamp_s)
        if not a.ok:
            return Lookup(None, a.reason)
        V_R_Gt, w_V = g.value.R, g.value.angular_velocity_rad_s
        roll, pitch, yaw = (float(v) for v in a.value)
        G_R_Gt = frames.body_from_horizon(V_R_Gt, roll, pitch, G_R_B=self.G_R_B)
        self.latency.add("query_ahead_of_report_s", float(stamp_s) - self.gimbal.newest_s)
        last = self._last_report
        raw = {
            "vehicle_roll_rad": roll, "vehicle_pitch_rad": pitch, "vehicle_yaw_rad": yaw,
            "report_extrapolated_s": g.extrapolated_s, "attitude_extrapolated_s": a.extrapolated_s,
            "newest_report_s": self.gimbal.newest_s, "newest_attitude_s": self.attitude.newest_s,
            "flags": last.flags if last is not None else 0,
            "yaw_frame": last.yaw_frame if last is not None else "vehicle",
            "source": last.source if last is not None else "",
            # the vehicle's heading rate as the newest report gives it (delta_yaw_velocity; NaN: not sent)
            "heading_rate_rad_s": last.delta_yaw_velocity_rad_s if last is not None else float("nan"),
        }
        return Lookup(GimbalState(float(stamp_s), G_R_Gt, np.asarray(w_V, dtype=float), raw,
                                  quat_wxyz_V=tuple(float(v) for v in g.value.quat_wxyz)), None,
                      max(g.extrapolated_s, a.extrapolated_s, key=abs))

    def horizon_setpoint(self, pan_rad: float, tilt_rad: float, stamp_s: float) -> Lookup[tuple[float, float]]:
        """The horizon-relative (pitch, yaw) setpoint for a body-relative pan/tilt, with the attitude at ``stamp_s``."""
        a = self.attitude.at(stamp_s)
        if not a.ok:
            return Lookup(None, a.reason)
        roll, pitch, _ = (float(v) for v in a.value)
        return Lookup(frames.horizon_pitch_yaw_from_body(pan_rad, tilt_rad, roll, pitch, G_R_B=self.G_R_B), None,
                      a.extrapolated_s)
