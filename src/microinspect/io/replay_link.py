"""The replay link: :class:`ReplayGimbalLink`, a :class:`~microinspect.interfaces.GimbalLink` over a bag's
recorded gimbal and vehicle attitude (read by :class:`~microinspect.io.bag_reader.BagSource`), so the pipeline
runs offline on a recorded flight (``microinspect run --replay``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry import frames
from microinspect.geometry.pointing import GimbalAngles
from microinspect.interfaces import GimbalState, VehicleAttitude
from microinspect.interfaces.values import Setpoint
from microinspect.io import topics as T
from microinspect.io.bag import Stamped, _finite_pair, _topic_list
from microinspect.io.bag_reader import BagSource


class ReplayGimbalLink:
    """A ``GimbalLink`` playing back a bag's gimbal (``G_R_Gt``) and vehicle attitude.

    ``state_at`` and ``attitude_at`` interpolate the recorded streams (slerp for the gimbal, the shorter way round
    for the angles) to the stamp asked for, holding the end values up to ``max_extrapolation_s`` past either end;
    across a gap longer than ``max_gap_s`` they answer None with a reason (:attr:`last_reason`). The link is lost
    (:attr:`lost_reason`) where the recording had no gimbal report (or attitude, when the bag has one) for longer
    than the timeouts before the clock's time, so an outage recorded in flight replays as an outage. ``command``
    is kept (:attr:`commands`) and otherwise ignored: the recording decides where the gimbal looked.

    Args:
        source: the bag.
        clock: the replay time (robot clock, s); default the stamp of the source's current navigation frame.
        max_extrapolation_s, max_gap_s: see above.
        report_timeout_s, attitude_timeout_s: how long without a recorded sample means a lost link.

    Raises:
        InputError: the bag has no gimbal attitude (neither the body topic nor a report with the vehicle
            attitude); the message lists its topics.
    """

    def __init__(self, source: BagSource, *, clock: Callable[[], float | None] | None = None,
                 max_extrapolation_s: float = 0.25, max_gap_s: float = 1.0, report_timeout_s: float = 1.0,
                 attitude_timeout_s: float = 0.5):
        if not isinstance(source, BagSource):
            raise InputError(f"source: expected a BagSource, got {type(source).__name__}")
        if not len(source._body_t):
            raise InputError(
                f"bag {source.path} has no gimbal attitude to replay: expected {T.GIMBAL_REPORT_BODY.name} "
                f"(body-relative) or {T.GIMBAL_REPORT.name} with {T.VEHICLE_ATTITUDE.name} (or name them with "
                f"body_topic / report_topic / attitude_topic); it has: {_topic_list(source.topics)}")
        for name, v in (("max_extrapolation_s", max_extrapolation_s), ("max_gap_s", max_gap_s),
                        ("report_timeout_s", report_timeout_s), ("attitude_timeout_s", attitude_timeout_s)):
            if not (isinstance(v, (int, float)) and v >= 0 and math.isfinite(v)):
                raise InputError(f"{name}: expected seconds >= 0, got {v!r}")
        self.source = source
        self._clock = clock or (lambda: source.current_stamp_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.max_gap_s = float(max_gap_s)
        self.timeouts_s = {"report": float(report_timeout_s), "attitude": float(attitude_timeout_s)}
        self._t = {"report": source._body_t * 1e-9, "attitude": source._att_t * 1e-9}
        self.commands: list[Stamped[GimbalAngles]] = []
        self.last_reason: str | None = None
        self._closed = False

    def _locate(self, name: str, stamp_s: float):
        """(i0, i1, s) bracketing ``stamp_s`` in stream ``name``, or a reason."""
        t = self._t[name]
        label = {"report": "gimbal report", "attitude": "vehicle attitude"}[name]
        if not len(t):
            return f"the bag has no {label}"
        if stamp_s <= t[0] or stamp_s >= t[-1]:
            j = 0 if stamp_s <= t[0] else len(t) - 1
            off = abs(stamp_s - t[j])
            if off > self.max_extrapolation_s:
                where = "before the first" if stamp_s < t[0] else "after the last"
                return (f"{label}: {stamp_s:.3f} s is {off:.3f} s {where} recorded sample "
                        f"(limit {self.max_extrapolation_s:g} s)")
            return j, j, 0.0
        k = int(np.searchsorted(t, stamp_s))
        if abs(t[k] - stamp_s) < 1e-9:
            return k, k, 0.0
        gap = t[k] - t[k - 1]
        if gap > self.max_gap_s:
            return f"{label}: {stamp_s:.3f} s falls in a {gap:.3f} s gap of the recording"
        return k - 1, k, (stamp_s - t[k - 1]) / gap

    # --- GimbalLink -------------------------------------------------------------------------------------------
    def command(self, pan_rad: float, tilt_rad: float, stamp_s: float, *,
                rate_rad_s: tuple[float, float] | None = None,
                horizon_rate_rad_s: tuple[float, float] | None = None) -> None:
        """Keep the command (for comparison with the recorded setpoints); the recording is not changed by it (nor
        by the setpoint's rates)."""
        pan, tilt = _finite_pair(pan_rad, tilt_rad, "command")
        t = float(stamp_s)
        if not math.isfinite(t):
            raise InputError(f"command: expected a finite stamp, got {stamp_s!r}")
        self.commands.append(Stamped(t, GimbalAngles(pan, tilt)))

    @property
    def last_setpoint(self) -> Setpoint | None:
        """The last command, as kept (a replay sends nothing: ``sent`` is false)."""
        if not self.commands:
            return None
        c = self.commands[-1]
        return Setpoint(c.stamp_s, c.value.pan_rad, c.value.tilt_rad, reason="replay: the recording is not commanded")

    def state_at(self, stamp_s: float) -> GimbalState | None:
        """The recorded body-relative gimbal state interpolated to ``stamp_s``, or None (:attr:`last_reason`)."""
        t = float(stamp_s)
        if self._closed:
            self.last_reason = "link closed"
            return None
        where = self._locate("report", t)
        if isinstance(where, str):
            self.last_reason = where
            return None
        i0, i1, s = where
        src = self.source
        q = src._body_q[i0] if i0 == i1 else frames.quat_slerp(src._body_q[i0], src._body_q[i1], s)
        w0, w1 = src._body_w[i0], src._body_w[i1]
        w = w0 if i0 == i1 else w0 + s * (w1 - w0)
        w = np.where(np.isfinite(w), w, 0.0)
        raw = {"source": "replay", "quat_wxyz_G": q.tolist(), "rate_recorded": bool(src._rate_recorded[i0])}
        G_R_Gt = frames.rotation_from_quat_wxyz(q)
        quat_V = None
        if len(self._t["attitude"]):  # what a live link gave beside G_R_Gt: V_R_Gt, the vehicle's attitude
            reason = self.last_reason
            att = self.attitude_at(t)
            self.last_reason = reason
            if att is not None:
                ns = int(src._body_t[i0])  # the report at or before the stamp
                q_V = src._report_V.get(ns) if s == 0.0 else None  # at a recorded stamp: the recorded report
                if q_V is None:
                    q_V = frames.quat_wxyz_from_rotation(frames.horizon_from_body(G_R_Gt, att.roll_rad,
                                                                                  att.pitch_rad))
                quat_V = tuple(float(v) for v in q_V)
                raw.update(vehicle_roll_rad=att.roll_rad, vehicle_pitch_rad=att.pitch_rad,
                           vehicle_yaw_rad=att.yaw_rad,
                           heading_rate_rad_s=src._heading_rate.get(ns, math.nan))
        return GimbalState(t, G_R_Gt, np.asarray(w, dtype=float), raw, quat_wxyz_V=quat_V)

    @property
    def carries_rate(self) -> bool:
        """A replay runs the pipeline as it ran on a link whose setpoints carry a rate (in-process, PX4: the
        feed-forward on by default); set ``feedforward: false`` to replay a flight flown without it (ArduPilot)."""
        return True

    def attitude_at(self, stamp_s: float) -> VehicleAttitude | None:
        """The recorded vehicle attitude interpolated to ``stamp_s``, or None (:attr:`last_reason`)."""
        t = float(stamp_s)
        where = self._locate("attitude", t)
        if isinstance(where, str):
            self.last_reason = where
            return None
        i0, i1, s = where
        a0, a1 = self.source._att_rpy[i0], self.source._att_rpy[i1]
        r, p, y = frames.wrap_angle(a0 + s * frames.wrap_angle(a1 - a0))
        return VehicleAttitude(t, float(r), float(p), float(y))

    @property
    def lost_reason(self) -> str | None:
        """Why the recorded link was down at the replay clock's time, or None."""
        if self._closed:
            return "link closed"
        now = self._clock()
        if now is None:
            return "no navigation frame replayed yet"
        for name in ("report", "attitude"):
            t = self._t[name]
            if name == "attitude" and not len(t):
                continue  # a body-relative recording without attitude is complete for the pipeline
            label = {"report": "gimbal report", "attitude": "vehicle attitude"}[name]
            k = int(np.searchsorted(t, now + 1e-9, side="right")) - 1
            if k < 0:
                return f"no {label} recorded before {now:.3f} s"
            if now - t[k] > self.timeouts_s[name]:
                return f"no {label} recorded for {now - t[k]:.2f} s (timeout {self.timeouts_s[name]:.2f} s)"
        return None

    def close(self) -> None:
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()
        return False
