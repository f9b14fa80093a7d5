"""MAVLink gimbal protocol v2 messages of the ``mavlink`` gimbal link: the autopilot profiles, what the link
sends (heartbeat, commands, setpoints) and how it reads what it receives (heartbeats, attitudes, the gimbal
manager's status, information and acknowledgements).

:class:`MavlinkMessages` is the base of :class:`~microinspect.gimbal.mavlink.MavlinkGimbalLink` that holds this
half; it works on the link's state (ids, clocks, counters, the last control status) and sends through its
``_send``. The module docstring of :mod:`microinspect.gimbal.mavlink` describes the link as a whole.

* Setpoints, by the autopilot's profile (``profile``: "auto" reads it from the autopilot's heartbeat; see
  docs/flying.md for the source lines behind each choice):

  - **px4**: GIMBAL_MANAGER_SET_ATTITUDE, the quaternion of (roll 0, pitch, yaw) and the angular velocity
    (x: roll rate NaN, y: pitch rate, z: yaw rate; NaN where unknown) as the feed-forward of the moving window.
    PX4's receiver handles SET_ATTITUDE and forwards q and rates to the gimbal device (GIMBAL_DEVICE_SET_ATTITUDE);
    it has no handler for GIMBAL_MANAGER_SET_PITCHYAW. ``setpoint_message="command"`` sends
    MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW instead (degrees, deg/s), unacknowledged-in-the-loop, as a fallback.
  - **ardupilot**: GIMBAL_MANAGER_SET_PITCHYAW with angles only: AP_Mount drops a setpoint carrying both angles
    and rates, so the feed-forward is not sent.

  Flags: ROLL_LOCK | PITCH_LOCK (roll and pitch relative to the horizon, what a stabilised gimbal holds) |
  YAW_IN_VEHICLE_FRAME (yaw relative to the vehicle heading; no YAW_LOCK, which both autopilots read as North).
* Reports: GIMBAL_DEVICE_ATTITUDE_STATUS (quaternion and angular velocity; yaw in the vehicle frame or, with
  YAW_IN_EARTH_FRAME, or YAW_LOCK when neither frame flag is set, in the earth frame, turned to the vehicle frame
  with ``delta_yaw`` or the vehicle's yaw), ATTITUDE (roll, pitch, yaw of the body), GIMBAL_MANAGER_INFORMATION
  (angle limits, requested once with MAV_CMD_REQUEST_MESSAGE; setpoints are clipped to them).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

os.environ["MAVLINK20"] = "1"  # before pymavlink: it picks its v1 or v2 dialect modules from this variable

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from microinspect.geometry import frames  # noqa: E402
from microinspect.gimbal.links import GimbalLimits  # noqa: E402
from microinspect.gimbal.timeline import BootClock, GimbalReport  # noqa: E402
from microinspect.interfaces import VehicleAttitude  # noqa: E402

log = logging.getLogger(__name__)

#: The autopilot profiles and the setpoint messages (see the module docstring).
PROFILES = ("auto", "px4", "ardupilot")
SETPOINT_MESSAGES = ("auto", "set_attitude", "set_pitchyaw", "command")

#: Flags of every setpoint: roll and pitch relative to the horizon, yaw to the vehicle heading.
SETPOINT_FLAGS = (mavlink.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | mavlink.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
                  | mavlink.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME)

# Heartbeats of these are not a vehicle's (pymavlink's own rule, plus cameras).
_NOT_VEHICLE_TYPES = {mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB,
                      mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_CAMERA}

_RESULT_HINTS = {
    mavlink.MAV_RESULT_DENIED: "another controller may hold gimbal control, or the manager does not allow it",
    mavlink.MAV_RESULT_UNSUPPORTED: ("the autopilot has no gimbal protocol v2 manager: on PX4 set MNT_MODE_IN and "
                                     "MNT_MODE_OUT to MAVLink gimbal protocol v2 and reboot"),
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "the manager is busy; try again",
    mavlink.MAV_RESULT_FAILED: "the manager failed to apply it",
}


def result_name(result: int) -> str:
    """The MAV_RESULT name of a COMMAND_ACK result."""
    entry = mavlink.enums["MAV_RESULT"].get(int(result))
    return entry.name if entry is not None else f"MAV_RESULT {result}"


def yaw_frame_from_device_flags(flags: int) -> str:
    """"vehicle" or "earth": the frame of a GIMBAL_DEVICE_ATTITUDE_STATUS yaw, by the message's rules.

    YAW_IN_VEHICLE_FRAME or YAW_IN_EARTH_FRAME decide; with neither set (older gimbals), YAW_LOCK means earth.
    """
    if flags & mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME:
        return "vehicle"
    if flags & mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME:
        return "earth"
    return "earth" if flags & mavlink.GIMBAL_DEVICE_FLAGS_YAW_LOCK else "vehicle"


@dataclass(frozen=True)
class ControlStatus:
    """Who controls the gimbal (GIMBAL_MANAGER_STATUS) and when that was heard (link clock)."""

    primary_sysid: int
    primary_compid: int
    secondary_sysid: int
    secondary_compid: int
    flags: int
    received_s: float
    seq: int = 0  # order of arrival among all messages, to tell a status sent after an ACK from one before it


def _float(x) -> float:
    return float(x) if x is not None else float("nan")


class MavlinkMessages:
    """The message half of :class:`~microinspect.gimbal.mavlink.MavlinkGimbalLink` (its base): the profile and
    setpoint message in use, what is sent, and the handlers of what is received (see the module docstring)."""

    def _send_heartbeat(self) -> bool:
        return self._send("heartbeat_send", mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                          0, 0, mavlink.MAV_STATE_ACTIVE)

    def _send_command(self, command: int, params, confirmation: int = 0) -> bool:
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        return self._send("command_long_send", self.target_system or 0, self.manager_component, command,
                          confirmation, *p)

    @property
    def profile(self) -> str:
        """The autopilot profile in use: the configured one, else read from the heartbeat ("px4" until then)."""
        if self._profile_setting != "auto":
            return self._profile_setting
        return "ardupilot" if self._autopilot_kind == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA else "px4"

    @property
    def setpoint_message(self) -> str:
        """The message the setpoints go in: configured, else the profile's."""
        if self._setpoint_setting != "auto":
            return self._setpoint_setting
        return "set_pitchyaw" if self.profile == "ardupilot" else "set_attitude"

    @property
    def carries_rate(self) -> bool:
        """Whether the setpoints carry the rate feed-forward: SET_ATTITUDE or the command to PX4; ArduPilot drops a
        setpoint with both angles and rates, and SET_PITCHYAW is sent with angles only."""
        return self.profile != "ardupilot" and self.setpoint_message in ("set_attitude", "command")

    def _send_setpoint(self, pitch_rad: float, yaw_rad: float, *, neutral: bool = False,
                       rate_rad_s: tuple[float, float] | None = None) -> bool:
        if self.target_system is None:
            return False
        flags = self.setpoint_flags | (mavlink.GIMBAL_MANAGER_FLAGS_NEUTRAL if neutral else 0)
        nan = float("nan")
        pitch, yaw = float(pitch_rad), float(yaw_rad)
        pr, yr = (nan, nan) if rate_rad_s is None or neutral else (float(rate_rad_s[0]), float(rate_rad_s[1]))
        kind = self.setpoint_message
        self._count(f"sent_{kind}")
        if kind == "set_attitude":
            # q of (roll 0, pitch, yaw) ZYX; the roll rate is unknown (NaN). ArduPilot drops q with a full rate
            # vector, so for it the rates stay NaN.
            if self.profile == "ardupilot":
                pr = yr = nan
            q = frames.setpoint_quat_wxyz(pitch, yaw)
            return self._send("gimbal_manager_set_attitude_send", self.target_system, self.manager_component, flags,
                              self.gimbal_device_id, q, nan, pr, yr)
        if kind == "command":
            deg = math.degrees
            return self._send_command(mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
                                      [deg(pitch), deg(yaw), deg(pr), deg(yr), flags, 0, self.gimbal_device_id])
        return self._send("gimbal_manager_set_pitchyaw_send", self.target_system, self.manager_component, flags,
                          self.gimbal_device_id, pitch, yaw, nan, nan)

    @property
    def manager_component(self) -> int:
        """The gimbal manager's compid: configured, else the sender of its status, else the autopilot's."""
        for c in (self._configured_target_component, self._manager_component, self._autopilot_component):
            if c is not None:
                return c
        return mavlink.MAV_COMP_ID_AUTOPILOT1

    def _count(self, key: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1

    def _boot_clock(self, src: tuple[int, int]) -> BootClock:
        bc = self._boot_clocks.get(src)
        if bc is None:
            bc = self._boot_clocks[src] = BootClock(self._clock_offset_s, estimate=self._estimate_clock)
        return bc

    def _handle(self, msg, now_s: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._count("bad_data")
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.source_system, self.source_component):
            return
        self._rx_seq += 1
        self._count(mtype)
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, src, now_s)
            return
        if self.target_system is None or src[0] != self.target_system:
            return  # another vehicle, or one not identified yet
        handler = {
            "ATTITUDE": self._on_attitude_msg,
            "GIMBAL_DEVICE_ATTITUDE_STATUS": self._on_device_attitude,
            "GIMBAL_MANAGER_STATUS": self._on_manager_status,
            "GIMBAL_MANAGER_INFORMATION": self._on_manager_information,
            "COMMAND_ACK": self._on_ack,
        }.get(mtype)
        if handler is not None:
            handler(msg, src, now_s)

    def _on_heartbeat(self, msg, src, now_s: float) -> None:
        vehicle_like = (msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.type not in _NOT_VEHICLE_TYPES
                        and src[1] != mavlink.MAV_COMP_ID_GIMBAL)
        if self.target_system is None and vehicle_like:
            self.target_system = src[0]
            self._autopilot_kind = int(msg.autopilot)
            log.info("vehicle found on %s: sysid %d, autopilot compid %d", self.url, src[0], src[1])
        if src[0] != self.target_system:
            return
        if self._autopilot_component is None and vehicle_like:
            self._autopilot_component = src[1]
        if src[1] == self._autopilot_component:
            self._last_heartbeat_rx = now_s

    def _on_attitude_msg(self, msg, src, now_s: float) -> None:
        stamp = self._boot_clock(src).to_robot(msg.time_boot_ms * 1e-3, now_s)
        self._on_attitude(VehicleAttitude(stamp, float(msg.roll), float(msg.pitch), float(msg.yaw)), now_s)

    def _on_device_attitude(self, msg, src, now_s: float) -> None:
        dev = self.gimbal_device_id
        if dev and src[1] != dev and getattr(msg, "gimbal_device_id", 0) != dev:
            return
        stamp = self._boot_clock(src).to_robot(msg.time_boot_ms * 1e-3, now_s)
        newest_att = self.timeline.attitude.newest_s
        if not self._clock_warned and newest_att is not None and abs(stamp - newest_att) > 1.0:
            self._clock_warned = True
            log.warning("gimbal reports from %d/%d are stamped %.1f s away from the vehicle attitude: the gimbal "
                        "has its own boot clock; use estimate_clock_offset=True", src[0], src[1], stamp - newest_att)
        if msg.failure_flags != self._failure_flags:
            self._failure_flags = msg.failure_flags
            if msg.failure_flags:
                log.warning("gimbal %d/%d reports failure flags 0x%x (GIMBAL_DEVICE_ERROR_FLAGS)",
                            *src, msg.failure_flags)
        w = [_float(msg.angular_velocity_x), _float(msg.angular_velocity_y), _float(msg.angular_velocity_z)]
        report = GimbalReport(stamp, list(msg.q), yaw_frame_from_device_flags(msg.flags), w,
                              delta_yaw_rad=_float(getattr(msg, "delta_yaw", None)),
                              delta_yaw_velocity_rad_s=_float(getattr(msg, "delta_yaw_velocity", None)),
                              flags=int(msg.flags), source=f"{src[0]}/{src[1]}")
        self._on_report(report, now_s)

    def _on_manager_status(self, msg, src, now_s: float) -> None:
        if self.gimbal_device_id and msg.gimbal_device_id not in (0, self.gimbal_device_id):
            return
        if self._manager_component is None:
            self._manager_component = src[1]
        self.control = ControlStatus(msg.primary_control_sysid, msg.primary_control_compid,
                                     msg.secondary_control_sysid, msg.secondary_control_compid, msg.flags, now_s,
                                     self._rx_seq)

    def _on_manager_information(self, msg, src, now_s: float) -> None:
        if self.gimbal_device_id and msg.gimbal_device_id not in (0, self.gimbal_device_id):
            return
        if self._manager_component is None:
            self._manager_component = src[1]
        self.limits = GimbalLimits(_float(msg.pitch_min), _float(msg.pitch_max), _float(msg.yaw_min),
                                   _float(msg.yaw_max), _float(msg.roll_min), _float(msg.roll_max))
        log.info("gimbal limits: pitch %.1f..%.1f deg, yaw %.1f..%.1f deg", *(math.degrees(v) for v in (
            self.limits.pitch_min_rad, self.limits.pitch_max_rad, self.limits.yaw_min_rad, self.limits.yaw_max_rad)))

    def _on_ack(self, msg, src, now_s: float) -> None:
        ts, tc = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
        if (ts and ts != self.source_system) or (tc and tc != self.source_component):
            return  # an answer to someone else's command
        self._acks[int(msg.command)] = (int(msg.result), now_s)
        self._ack_seq[int(msg.command)] = self._rx_seq
        if msg.command == mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE and self._rerequest_s is not None:
            # The answer to a re-request sent without waiting (after a reconnect or a manager restart).
            self._rerequest_s = None
            if msg.result == mavlink.MAV_RESULT_ACCEPTED:
                self._control_ack_seq = self._rx_seq
                log.info("gimbal control taken back")
            else:
                log.warning("gimbal control re-request refused: %s", result_name(msg.result))

    def _claim_params(self) -> list[float]:
        """MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE params 1-7 that make us the primary controller.

        The spec's -2 ("set itself in control, for missions where the own sysid is still unknown") means the
        *receiving* system: PX4 puts its own sysid/compid in control for -2 (the autopilot running a mission),
        ArduPilot the sender's. Our own ids, stated explicitly, mean the same to both; ``claim_with="self"``
        sends -2 for managers that want it. The secondary controller is left unchanged (-1).
        """
        ids = (-2, -2) if self.claim_with == "self" else (self.source_system, self.source_component)
        return [ids[0], ids[1], -1, -1, 0, 0, self.gimbal_device_id]
