"""The simulator behind MAVLink: what PX4 and a gimbal play for the ``mavlink`` gimbal link, in lockstep.

    env = SimEnv(SimConfig(scene="car", gps_noise_m=0.5, render={"nav": False}))
    endpoint = SimMavlinkEndpoint(env, "udpout:127.0.0.1:14540")     # PX4 SITL's onboard port
    obs = endpoint.reset()
    link = create("gimbal", "mavlink", url="udpin:127.0.0.1:14540", clock=endpoint.now_s, pump=endpoint.pump)
    while ...:
        obs = endpoint.step()                    # setpoints in, one step, that step's messages out
        state = link.state_at(obs.t_s)           # the client drains them (auto_poll)
        link.command(pan_rad, tilt_rad, obs.t_s)
    link.close(pump=endpoint.pump)               # neutral, then control released (-3)

Components (one UDP socket, MAVLink 2, dialect common, system id 1):

* autopilot, compid 1 (MAV_COMP_ID_AUTOPILOT1): HEARTBEAT (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, AUTO.LOITER)
  at 1 Hz and ATTITUDE (NED earth, FRD body, body rates) at ``attitude_rate_hz``.
* gimbal manager, also compid 1: PX4 runs its gimbal manager inside the autopilot (vmount with MNT_MODE_OUT =
  MAVLink gimbal protocol v2), so GIMBAL_MANAGER_STATUS / INFORMATION come from, and commands go to, the autopilot
  component, with ``gimbal_device_id`` = 154 naming the device. It answers MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE
  with COMMAND_ACK and then a GIMBAL_MANAGER_STATUS (explicit ids; -1 leave unchanged; -2 the autopilot itself,
  as PX4 reads it; -3 remove the sender if it is in control; 0 nobody), MAV_CMD_REQUEST_MESSAGE (the manager's
  and the device's messages, ATTITUDE) and MAV_CMD_SET_MESSAGE_INTERVAL (the streamed messages); it sends
  GIMBAL_MANAGER_STATUS at ``manager_status_rate_hz`` (5 Hz) and GIMBAL_MANAGER_INFORMATION (pitch -135..45 deg,
  yaw -pi..pi with SUPPORTS_INFINITE_YAW, roll the mechanism's +-45 deg) at ``information_rate_hz``.
  GIMBAL_MANAGER_SET_PITCHYAW is accepted only from the primary controller (others are ignored and counted, as
  PX4 does) and goes to the simulated gimbal as a horizon-relative setpoint (the flags:
  :meth:`~microinspect.sim.mavlink_setpoints.EndpointSetpoints._apply`).
* gimbal device, compid 154 (MAV_COMP_ID_GIMBAL): HEARTBEAT (MAV_TYPE_GIMBAL) at 1 Hz and
  GIMBAL_DEVICE_ATTITUDE_STATUS at ``gimbal_rate_hz`` (default: the attitude rate): the quaternion ``V_R_Gt``
  (roll and pitch relative to the horizon, yaw relative to the heading; YAW_IN_VEHICLE_FRAME, ROLL_LOCK |
  PITCH_LOCK in lock mode), its angular velocity in V, failure flags 0, ``delta_yaw`` = the vehicle's NED heading
  and ``delta_yaw_velocity`` its rate (so that ``q_earth = q_delta_yaw * q_vehicle``), ``gimbal_device_id`` 0
  (a separate component). The data is the simulator's own report
  (:meth:`microinspect.sim.gimbal.GimbalReport.to_mavlink`).

Lockstep. Nothing runs behind the caller's back and nothing waits on the wall clock. :meth:`SimMavlinkEndpoint.step`
drains what the client sent since the last step (answering commands, handing setpoints to the gimbal), advances
the simulation one step with the newest setpoint, and sends that step's due messages, stamped ``time_boot_ms`` =
simulation time in ms. The order within a step is fixed (heartbeats, ATTITUDE, GIMBAL_DEVICE_ATTITUDE_STATUS,
GIMBAL_MANAGER_STATUS, GIMBAL_MANAGER_INFORMATION, each when due on the simulation clock), so a seed gives the same
message sequence every run. A stream faster than the step rate is sent once per step: there is no state between
steps to describe. :meth:`SimMavlinkEndpoint.pump` serves the client while simulation time stands still (the
client calls it while it waits for a heartbeat or an ACK): it answers, and re-announces the current state
(heartbeats, ATTITUDE, gimbal status) until the client has been heard and whenever a client heartbeat arrives, so
that connecting and reconnecting work at any instant without moving the simulation. A setpoint that arrives in a
pump is applied by the next step, like one that arrives between steps; so is a command in the in-process run
(:class:`~microinspect.sim.backend.SimGimbalBackend`), which makes the two runs see the same gimbal.

Time stamps: ``time_boot_ms`` is whole milliseconds, and with the default 1/120 s control period a step ends
between milliseconds (rounded by up to 1/3 ms, :attr:`SimMavlinkEndpoint.stamp_rounding_s`), so the client reads
each sample as the state up to 1/3 ms earlier or later: ~1e-3 rad in ``state_at`` while the gimbal slews at
2-3 rad/s, ~2e-4 rad in the true pointing. Small, but enough for a pipeline's thresholded decisions to make it a
different run (a trap-scene sweep: 97 % against 91 % captured coverage). The backend therefore stamps the
in-process run's samples the same way (``SimGimbalBackend(ms_stamps=True)``, the default), and the two runs match
to float32 (~1e-7 rad, tests/test_sim_mavlink.py) with any control period; with a control period of whole
milliseconds (e.g. ``physics_dt_s=0.002, control_decimation=4``) the rounding disappears altogether.

Link loss: :meth:`SimMavlinkEndpoint.pause` (simulated seconds) or ``online = False`` stop all traffic both ways
(nothing is sent, what arrives is discarded) while the simulation goes on, so the client's timeouts (on the
simulation clock) fire; due messages are sent at the first step after the outage.

The code: this module holds the UDP endpoint (the socket, the lockstep, the streams and what is sent, the receive
loop); what the manager does with what it receives is mixed in from two modules beside it, the commands and the
ROI (:mod:`microinspect.sim.mavlink_commands`) and the setpoints (:mod:`microinspect.sim.mavlink_setpoints`), each
with both profiles' behaviour.
"""

from __future__ import annotations

import logging
import math
import os
import socket
from collections import deque

os.environ["MAVLINK20"] = "1"  # before pymavlink: it picks its v1 or v2 dialect modules from this variable

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from microinspect.errors import InputError, LinkError, SimError  # noqa: E402
from microinspect.gimbal.wire import MavlinkReader, bind_exactly, load_signing_key, setup_signing  # noqa: E402
from microinspect.sim.backend import SimGimbalBackend  # noqa: E402
from microinspect.sim.env import SimEnv
from microinspect.sim.gimbal import GimbalCommand  # noqa: E402
from microinspect.sim.mavlink_commands import EndpointCommands, _CommandView  # noqa: E402
from microinspect.sim.mavlink_setpoints import EndpointSetpoints, ReceivedSetpoint  # noqa: E402
from microinspect.sim.observation import Command, Observation

log = logging.getLogger(__name__)

#: PX4's custom_mode for AUTO.LOITER (main mode 4 in bits 16-23, sub mode 3 in bits 24-31): the drone holds its
#: stand-off waypoint, as the simulated scenario does.
PX4_CUSTOM_MODE_AUTO_LOITER = (4 << 16) | (3 << 24)
#: ArduCopter's custom_mode for LOITER.
ARDUCOPTER_MODE_LOITER = 5
#: Where the simulated world's origin is on Earth: PX4 SITL's default home (lat, lon deg; alt m AMSL).
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
#: The flight software versions the endpoint announces in AUTOPILOT_VERSION (major, minor, patch): the releases
#: whose gimbal manager each profile plays (docs/flying.md).
PROFILE_VERSIONS = {"px4": (1, 15, 0), "ardupilot": (4, 5, 0)}

_M = mavlink

#: The autopilots whose gimbal manager the endpoint can play (see the module docstring).
PROFILES = ("px4", "ardupilot")

# Streams in the order they are sent within a step: (name, MAVLink message id or None).
_STREAMS = (
    ("heartbeat", None),
    ("attitude", _M.MAVLINK_MSG_ID_ATTITUDE),
    ("gimbal_device_attitude_status", _M.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS),
    ("gimbal_manager_status", _M.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS),
    ("gimbal_manager_information", _M.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION),
)


class _Stream:
    """A message sent every ``period_us`` microseconds of simulation time, on a fixed grid (0 = off)."""

    __slots__ = ("name", "msg_id", "default_us", "period_us", "due_us")

    def __init__(self, name: str, msg_id: int | None, period_us: int):
        self.name, self.msg_id = name, msg_id
        self.default_us = self.period_us = int(period_us)
        self.due_us = 0

    def take(self, t_us: int) -> bool:
        """Whether the message is due at ``t_us``; if so, the next due time moves to the next grid point."""
        if self.period_us <= 0 or t_us < self.due_us:
            return False
        self.due_us = (t_us // self.period_us + 1) * self.period_us
        return True


def _period_us(rate_hz: float | None, name: str) -> int:
    if rate_hz is None or rate_hz == 0:
        return 0
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and 0 < rate_hz <= 1000):
        raise InputError(f"{name}: expected a rate in Hz in (0, 1000] (0 or None: off), got {rate_hz!r}")
    return max(1, int(round(1e6 / rate_hz)))


class SimMavlinkEndpoint(EndpointCommands, EndpointSetpoints):
    """Autopilot, gimbal manager and gimbal device of a simulated drone on one UDP socket (see the module docstring).

    Args:
        sim: the simulation: a :class:`SimEnv` (wrapped in a new :class:`SimGimbalBackend`) or the backend itself
            (so that an in-process link and the endpoint can share one).
        url: ``udpout:HOST:PORT`` (send to a client listening there: PX4 SITL's way, the default port being its
            onboard port 14540) or ``udpin:HOST:PORT`` (listen; the client sends first with ``udpout:``).
        system_id: the vehicle's sysid.
        attitude_rate_hz: ATTITUDE rate (simulation time).
        gimbal_rate_hz: GIMBAL_DEVICE_ATTITUDE_STATUS rate; None: the attitude rate.
        heartbeat_rate_hz: HEARTBEAT rate of the autopilot and the gimbal device.
        manager_status_rate_hz: GIMBAL_MANAGER_STATUS rate.
        information_rate_hz: GIMBAL_MANAGER_INFORMATION rate (also sent on request).
        profile: whose gimbal manager to play: "px4" or "ardupilot" (the module docstring, docs/flying.md).
        signing_key: MAVLink 2 signing (a key file or 32 bytes): everything sent is signed, unsigned or wrongly
            signed messages are refused (``wire`` counts them as ``bad_crc_or_signature``).

    Attributes:
        primary_control, secondary_control: (sysid, compid) in control, (0, 0) for nobody.
        setpoints: the last 1000 accepted setpoints (:class:`ReceivedSetpoint`).
        events: the last 1000 notable events, ``(t_s, text)``: control changes, outages, refused commands.
        counts: messages received per type, plus ``ignored_*`` / ``dropped_offline`` counters.
        sent: the last 10000 messages sent, ``(time_boot_ms, message type, compid)``, in order.
        clients: (sysid, compid) -> simulation time last heard, for everyone who sent us something.

    Raises:
        InputError: a malformed URL or rate.
        LinkError: the socket cannot be opened.
    """

    def __init__(self, sim: SimEnv | SimGimbalBackend, url: str = "udpout:127.0.0.1:14540", *, system_id: int = 1,
                 attitude_rate_hz: float = 100.0, gimbal_rate_hz: float | None = None,
                 heartbeat_rate_hz: float = 1.0, manager_status_rate_hz: float = 5.0,
                 information_rate_hz: float = 0.2, profile: str = "px4", signing_key=None):
        if isinstance(sim, SimEnv):
            sim = SimGimbalBackend(sim)
        if not isinstance(sim, SimGimbalBackend):
            raise InputError(f"SimMavlinkEndpoint needs a SimEnv or a SimGimbalBackend, got {type(sim).__name__}")
        if not (isinstance(system_id, int) and 1 <= system_id <= 255):
            raise InputError(f"system_id must be an integer in 1..255, got {system_id!r}")
        if profile not in PROFILES:
            raise InputError(f"simulator MAVLink endpoint profile: expected one of {list(PROFILES)}, got {profile!r}")
        self.profile = profile
        self.backend = sim
        self.env = sim.env
        self.system_id = system_id
        self.autopilot_component = _M.MAV_COMP_ID_AUTOPILOT1
        self.manager_component = _M.MAV_COMP_ID_AUTOPILOT1  # PX4: the manager runs in the autopilot
        self.gimbal_component = _M.MAV_COMP_ID_GIMBAL
        # PX4 with MNT_MODE_OUT 2 manages a MAVLink gimbal device that is its own component (154, gimbal_device_id
        # 0 in its messages); ArduPilot reports the mounts it drives itself, from the autopilot component, as
        # gimbal device 1 (AP_Mount_Backend: instance + 1).
        px4 = profile == "px4"
        self.device_component = self.gimbal_component if px4 else self.autopilot_component
        self.device_id = 0 if px4 else 1
        rates = {
            "heartbeat": _period_us(heartbeat_rate_hz, "heartbeat_rate_hz"),
            "attitude": _period_us(attitude_rate_hz, "attitude_rate_hz"),
            "gimbal_device_attitude_status": _period_us(
                attitude_rate_hz if gimbal_rate_hz is None else gimbal_rate_hz, "gimbal_rate_hz"),
            "gimbal_manager_status": _period_us(manager_status_rate_hz, "manager_status_rate_hz"),
            "gimbal_manager_information": _period_us(information_rate_hz, "information_rate_hz"),
        }
        self._streams = [_Stream(name, mid, rates[name]) for name, mid in _STREAMS]
        self._by_msg_id = {s.msg_id: s for s in self._streams if s.msg_id is not None}
        self.url = self._check_url(url)
        try:
            self._conn = mavutil.mavlink_connection(url, source_system=system_id,
                                                    source_component=self.autopilot_component, dialect="common")
            bind_exactly(self._conn, url)
        except Exception as e:  # OSError: address in use, bad host
            raise LinkError(f"simulator MAVLink endpoint: cannot open {url}: {e}; pick a free port or another "
                            "address") from e
        if signing_key is not None:
            key = bytes(signing_key) if isinstance(signing_key, (bytes, bytearray)) else load_signing_key(signing_key)
            setup_signing(self._conn, key)
        self.signed = signing_key is not None
        self._reader = MavlinkReader(self._conn)
        self._ap = self._conn.mav
        if px4:
            self._gimbal = _M.MAVLink(self._conn, srcSystem=system_id, srcComponent=self.gimbal_component)
            if self.signed:  # the device component signs with the same key (one link, one signing state)
                self._gimbal.signing = self._conn.mav.signing
        else:
            self._gimbal = self._ap
        self.primary_control: tuple[int, int] = (0, 0)
        self.secondary_control: tuple[int, int] = (0, 0)
        lock = self.env.gimbal_params.mode == "lock"
        self._default_flags = ((_M.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | _M.GIMBAL_MANAGER_FLAGS_PITCH_LOCK if lock else 0)
                               | _M.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME)
        self._manager_flags = self._default_flags
        self._target: tuple[float, float] | None = None  # last (pitch, yaw) forwarded, for NaN axes
        self.setpoints: deque[ReceivedSetpoint] = deque(maxlen=1000)
        self.events: deque[tuple[float, str]] = deque(maxlen=1000)
        self.counts: dict[str, int] = {}
        self.sent: deque[tuple[int, str, int]] = deque(maxlen=10000)
        self.clients: dict[tuple[int, int], float] = {}
        self.home_lat_lon_alt: tuple[float, float, float] = DEFAULT_HOME
        self.roi_W: np.ndarray | None = None  # the region of interest being tracked, in W
        self._online = True
        self._paused_until_s: float | None = None
        self._closed = False
        #: Largest rounding of a step's time to whole milliseconds (time_boot_ms), seconds: 0 when the control
        #: period is whole milliseconds, else the client's stamps are off the simulation's by up to this much.
        step_ms = self.env.step_s * 1000.0
        self.stamp_rounding_s = max(abs(k * step_ms - round(k * step_ms)) for k in range(1, 1001)) * 1e-3
        if self.stamp_rounding_s > 1e-9:
            log.info("simulator MAVLink endpoint: the step %.4f ms is not whole milliseconds; time_boot_ms rounds "
                     "stamps by up to %.3f ms", step_ms, self.stamp_rounding_s * 1e3)

    @staticmethod
    def _check_url(url) -> str:
        """The URL, once its scheme is udpin/udpout, its port one from 1 to 65535 and its host resolves.

        Checked before anything opens (an unresolvable ``udpout`` host otherwise stalled every send and a served
        run ended with "received nothing", exit 0).

        Raises:
            InputError: the URL is not one of those (the message names it and the HOST:PORT form).
        """
        if not isinstance(url, str) or not url.startswith(("udpin:", "udpout:")):
            raise InputError(f"simulator MAVLink endpoint url: expected 'udpin:HOST:PORT' or 'udpout:HOST:PORT', "
                             f"got {url!r}")
        kind, _, rest = url.partition(":")
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise InputError(f"simulator MAVLink endpoint url {url!r}: expected {kind}:HOST:PORT with a port from 1 "
                             f"to 65535, e.g. {kind}:127.0.0.1:14540")
        try:
            socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as e:
            raise InputError(f"simulator MAVLink endpoint url {url!r}: cannot resolve the host {host!r} ({e}); give "
                             "an IP address such as 127.0.0.1 or a name this machine resolves") from None
        return url

    # --- clock and state -----------------------------------------------------------------------------------
    def now_s(self) -> float:
        """Simulation time: the clock to give the client (``clock=endpoint.now_s``)."""
        return self.backend.now_s()

    @property
    def observation(self) -> Observation | None:
        return self.backend.observation

    @property
    def online(self) -> bool:
        """Whether traffic flows: not set offline and not inside a :meth:`pause`."""
        if not self._online:
            return False
        if self._paused_until_s is not None:
            if self.now_s() < self._paused_until_s - 1e-9:
                return False
            self._paused_until_s = None
            self._event("link back after the pause")
        return True

    @online.setter
    def online(self, value: bool) -> None:
        value = bool(value)
        if value != self._online or (value and self._paused_until_s is not None):
            self._event("link " + ("back" if value else "cut (online = False)"))
        self._online = value
        if value:
            self._paused_until_s = None

    def pause(self, seconds: float) -> None:
        """Stop all traffic for ``seconds`` of simulation time from now (a link outage; the simulation goes on).

        Raises:
            InputError: ``seconds`` not a positive finite number.
        """
        if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
            raise InputError(f"pause: expected a positive number of simulated seconds, got {seconds!r}")
        self._paused_until_s = self.now_s() + float(seconds)
        self._event(f"link paused for {seconds:.3f} s")

    @property
    def client_heard(self) -> bool:
        return bool(self.clients)

    def _event(self, text: str) -> None:
        t = self.now_s() if self.backend.observation is not None else 0.0
        self.events.append((t, text))
        log.info("sim MAVLink endpoint t=%.3f s: %s", t, text)

    def _count(self, key: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1

    def _require_obs(self) -> Observation:
        obs = self.backend.observation
        if obs is None:
            raise SimError("simulator MAVLink endpoint: call reset() first")
        if self._closed:
            raise SimError("simulator MAVLink endpoint is closed")
        return obs

    def _ms(self) -> int:
        return int(round(self.now_s() * 1000.0))

    # --- lockstep ------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> Observation:
        """Reset the simulation (a new episode: simulation time, and so ``time_boot_ms``, restarts at 0) and send
        the first state. Control and message rates are kept (the manager did not restart)."""
        if self._closed:
            raise SimError("simulator MAVLink endpoint is closed")
        obs = self.backend.reset(seed)
        for s in self._streams:
            s.due_us = 0
        self._paused_until_s = None
        self._target = None
        self._send_due(obs)
        return obs

    def step(self, command: Command | GimbalCommand | None = None) -> Observation:
        """Drain and apply what the client sent, advance the simulation one step, send that step's messages.

        Args:
            command: the environment-side command (vehicle setpoints); a gimbal setpoint received over MAVLink
                replaces its gimbal part (see :meth:`SimGimbalBackend.step`).

        Returns:
            the step's observation (the pipeline's navigation frame is ``obs.nav``).

        Raises:
            SimError: before :meth:`reset`, after a collision ended the run, or after :meth:`close`.
        """
        self._require_obs()
        self._drain()
        self._point_at_roi()
        obs = self.backend.step(command)
        self._send_due(obs)
        return obs

    def pump(self) -> int:
        """Serve the client without moving simulation time: drain and answer, and announce the current state
        (heartbeats, ATTITUDE, GIMBAL_DEVICE_ATTITUDE_STATUS) until the client has been heard and whenever a
        client heartbeat arrives. Give it to the client as ``pump=`` for its blocking waits.

        Returns:
            the number of messages received.
        """
        obs = self._require_obs()
        n, heartbeats = self._drain()
        if self.online and (heartbeats or not self.clients):
            self._send_heartbeats()
            self._send_attitude(obs)
            self._send_device_status(obs)
        return n

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._conn.close()
        except Exception:  # already closed
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- sending -------------------------------------------------------------------------------------------
    def _log_sent(self, ms: int, mtype: str, compid: int) -> None:
        self.sent.append((ms, mtype, compid))

    def _send_due(self, obs: Observation) -> None:
        if not self.online:
            return  # the streams stay due: they go out at the first step after the outage
        t_us = int(round(obs.t_s * 1e6))
        for s in self._streams:
            if not s.take(t_us):
                continue
            if s.name == "heartbeat":
                self._send_heartbeats()
            elif s.name == "attitude":
                self._send_attitude(obs)
            elif s.name == "gimbal_device_attitude_status":
                self._send_device_status(obs)
            elif s.name == "gimbal_manager_status":
                self._send_manager_status()
            else:
                self._send_information()

    def _send_heartbeats(self) -> None:
        ms = self._ms()
        px4 = self.profile == "px4"
        self._ap.heartbeat_send(_M.MAV_TYPE_QUADROTOR, _M.MAV_AUTOPILOT_PX4 if px4 else _M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _M.MAV_MODE_FLAG_SAFETY_ARMED
                                | _M.MAV_MODE_FLAG_STABILIZE_ENABLED,
                                PX4_CUSTOM_MODE_AUTO_LOITER if px4 else ARDUCOPTER_MODE_LOITER, _M.MAV_STATE_ACTIVE)
        self._log_sent(ms, "HEARTBEAT", self.autopilot_component)
        if self.device_component != self.autopilot_component:
            self._gimbal.heartbeat_send(_M.MAV_TYPE_GIMBAL, _M.MAV_AUTOPILOT_INVALID, 0, 0, _M.MAV_STATE_ACTIVE)
            self._log_sent(ms, "HEARTBEAT", self.gimbal_component)

    def _send_attitude(self, obs: Observation) -> None:
        a = obs.attitude
        self._ap.attitude_send(a.time_boot_ms, a.roll_rad, a.pitch_rad, a.yaw_rad,
                               a.rollspeed_rad_s, a.pitchspeed_rad_s, a.yawspeed_rad_s)
        self._log_sent(a.time_boot_ms, "ATTITUDE", self.autopilot_component)

    def _send_device_status(self, obs: Observation) -> None:
        f = obs.gimbal.to_mavlink()
        # target 0/0: broadcast, as a gimbal device publishes it; gimbal_device_id 0 (px4): the device is its own
        # component, 1 (ardupilot): the autopilot's first mount.
        self._gimbal.gimbal_device_attitude_status_send(
            0, 0, f["time_boot_ms"], f["flags"], f["q"], f["angular_velocity_x"], f["angular_velocity_y"],
            f["angular_velocity_z"], f["failure_flags"], f["delta_yaw"], f["delta_yaw_velocity"], self.device_id)
        self._log_sent(f["time_boot_ms"], "GIMBAL_DEVICE_ATTITUDE_STATUS", self.device_component)

    def _send_manager_status(self) -> None:
        ms = self._ms()
        self._ap.gimbal_manager_status_send(ms, self._manager_flags, self.manager_device_id,
                                            *self.primary_control, *self.secondary_control)
        self._log_sent(ms, "GIMBAL_MANAGER_STATUS", self.manager_component)

    def _send_information(self) -> None:
        ms = self._ms()
        lim = self.backend.limits
        cap = self._cap_flags("GIMBAL_MANAGER_CAP_FLAGS")
        self._ap.gimbal_manager_information_send(ms, cap | _M.GIMBAL_MANAGER_CAP_FLAGS_CAN_POINT_LOCATION_GLOBAL,
                                                 self.manager_device_id, lim.roll_min_rad, lim.roll_max_rad,
                                                 lim.pitch_min_rad, lim.pitch_max_rad, lim.yaw_min_rad,
                                                 lim.yaw_max_rad)
        self._log_sent(ms, "GIMBAL_MANAGER_INFORMATION", self.manager_component)

    def _cap_flags(self, enum: str) -> int:
        """The gimbal's capabilities as GIMBAL_MANAGER_CAP_FLAGS or GIMBAL_DEVICE_CAP_FLAGS (the same low bits)."""
        lock = self.env.gimbal_params.mode == "lock"
        names = ["HAS_NEUTRAL", "HAS_ROLL_AXIS", "HAS_PITCH_AXIS", "HAS_YAW_AXIS", "HAS_YAW_FOLLOW",
                 "SUPPORTS_INFINITE_YAW"] + (["HAS_ROLL_LOCK", "HAS_PITCH_LOCK"] if lock
                                             else ["HAS_ROLL_FOLLOW", "HAS_PITCH_FOLLOW"])
        cap = 0
        for n in names:
            cap |= getattr(_M, f"{enum}_{n}")
        return cap

    @property
    def manager_device_id(self) -> int:
        """The gimbal_device_id the manager names its gimbal by: PX4 the device's compid, ArduPilot the 1-based
        mount instance."""
        return self.gimbal_component if self.profile == "px4" else 1

    def _send_device_information(self) -> None:
        """GIMBAL_DEVICE_INFORMATION from the device component (what MAVSDK asks for to find the gimbal)."""
        ms = self._ms()
        lim = self.backend.limits
        cap = self._cap_flags("GIMBAL_DEVICE_CAP_FLAGS")
        self._gimbal.gimbal_device_information_send(
            ms, b"microinspect", b"simulated gimbal", b"", 1, 1, 0x6D69000000000001, cap, 0,
            lim.roll_min_rad, lim.roll_max_rad, lim.pitch_min_rad, lim.pitch_max_rad, lim.yaw_min_rad,
            lim.yaw_max_rad, self.device_id)
        self._log_sent(ms, "GIMBAL_DEVICE_INFORMATION", self.device_component)

    def _send_autopilot_version(self) -> None:
        """AUTOPILOT_VERSION with the capability bits a ground station checks (the gimbal manager among them)."""
        major, minor, patch = PROFILE_VERSIONS[self.profile]
        version = (major << 24) | (minor << 16) | (patch << 8) | _M.FIRMWARE_VERSION_TYPE_OFFICIAL
        cap = (_M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | _M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
               | _M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | _M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
               | _M.MAV_PROTOCOL_CAPABILITY_COMPONENT_IMPLEMENTS_GIMBAL_MANAGER)
        self._ap.autopilot_version_send(cap, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.system_id)
        self._log_sent(self._ms(), "AUTOPILOT_VERSION", self.autopilot_component)

    def _ack(self, cmd, result: int, src: tuple[int, int], *, compid: int | None = None) -> None:
        command = cmd.command if isinstance(cmd, _CommandView) else int(cmd)
        sender = self._ap if compid in (None, self.autopilot_component) else self._gimbal
        sender.command_ack_send(command, result, 0, 0, src[0], src[1])
        self._log_sent(self._ms(), "COMMAND_ACK", compid or self.manager_component)

    # --- receiving -----------------------------------------------------------------------------------------
    def _drain(self) -> tuple[int, int]:
        """Handle everything the socket holds; (messages, client heartbeats among them)."""
        n = heartbeats = 0
        ours = {(self.system_id, self.autopilot_component), (self.system_id, self.gimbal_component)}
        try:
            msgs = self._reader.read()  # every datagram waiting, frames resynchronised after garbage
        except Exception as e:  # noqa: BLE001 - a broken socket must not end the simulation
            self._count("receive_error")
            log.warning("simulator MAVLink endpoint: receive failed: %s", e)
            msgs = []
        for msg in msgs:
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                self._count("bad_data")
                continue
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if src in ours:
                continue
            n += 1
            if not self.online:
                self._count("dropped_offline")
                continue
            self._count(mtype)
            if src not in self.clients:
                self._event(f"heard {src[0]}/{src[1]} ({mtype})")
            self.clients[src] = self.now_s()
            try:
                if mtype == "HEARTBEAT":
                    heartbeats += 1
                elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
                    self._on_command(_CommandView(msg), src)
                elif mtype == "GIMBAL_MANAGER_SET_ATTITUDE":
                    self._on_set_attitude(msg, src)
                elif mtype == "GIMBAL_MANAGER_SET_PITCHYAW":
                    self._on_set_pitchyaw(msg, src)
                elif mtype == "GIMBAL_MANAGER_SET_MANUAL_CONTROL":
                    self._on_manual_control(msg, src)
                elif mtype == "PING":
                    self._on_ping(msg, src)
            except (InputError, ValueError, OverflowError, TypeError) as e:  # NaN/inf where a number is needed
                self._count(f"malformed_{mtype}")
                log.debug("simulator MAVLink endpoint: ignored %s from %s: %s", mtype, src, e)
        return n, heartbeats

    def _for_system(self, target_system: int) -> bool:
        return target_system in (0, self.system_id)

    def _for_manager(self, msg) -> bool:
        return self._for_system(msg.target_system) and msg.target_component in (0, self.manager_component)

    def _is_primary(self, src: tuple[int, int]) -> bool:
        return src == self.primary_control

    def _on_ping(self, msg, src: tuple[int, int]) -> None:
        if msg.target_system == 0 and msg.target_component == 0:  # a request: answer it, addressed to the sender
            self._ap.ping_send(int(msg.time_usec), int(msg.seq), src[0], src[1])
            self._log_sent(self._ms(), "PING", self.autopilot_component)


__all__ = ["PROFILES", "PX4_CUSTOM_MODE_AUTO_LOITER", "SimMavlinkEndpoint"]
