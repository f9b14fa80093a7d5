"""The simulator in real time behind its MAVLink endpoint, like a SITL: ``microinspect sim serve``.

    result = serve("car", "udpout:127.0.0.1:14540", profile="px4", seconds=30.0)
    print(result.summary_line())

The lockstep endpoint (:class:`~microinspect.sim.mavlink_endpoint.SimMavlinkEndpoint`) moves the simulation only
when its caller steps it; here a wall-clock loop steps it so that simulated time tracks wall time, and any ground
station or companion app (QGroundControl, MAVSDK, the project's own ``mavlink`` gimbal link) can talk to it as it
would to PX4 SITL or ArduPilot SITL. Nothing else runs: no pipeline, no rendering (unless a caller's config asks for
it); the drone holds the scene's stand-off waypoint, and the gimbal does what its MAVLink clients command.

Pacing. One :meth:`~SimMavlinkEndpoint.step` is one control period (1/120 s by default), so the streams go out at
up to 120 Hz (ATTITUDE at its 100 Hz, GIMBAL_DEVICE_ATTITUDE_STATUS likewise) and a command is answered at the next
step, within one control period. Step k is taken once the wall clock reaches ``t0 + k * step_s``; ahead of that
the loop sleeps (on the stop event, so a stop is immediate). Behind, it steps without sleeping until it has caught
up, and counts those steps (``late_steps``); more than ``max_lag_s`` behind, it gives up on the lost time rather
than stepping in a burst (``resyncs``), so simulated time then lags wall time and the real-time factor (simulated
over wall seconds) says by how much.

Stopping: the ``seconds`` limit (simulated seconds), the ``stop`` event (the CLI sets it on Ctrl-C and SIGTERM;
a test sets it from its thread), or a collision (the hover ends in a contact: the run cannot go on). The socket is
closed in every case, and :class:`ServeResult` says what was served and what was received.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from microinspect.errors import InputError, LinkError
from microinspect.sim.config import SimConfig
from microinspect.sim.env import SimEnv
from microinspect.sim.mavlink_endpoint import PROFILES, SimMavlinkEndpoint
from microinspect.sim.observation import Observation

log = logging.getLogger(__name__)

#: PX4 SITL's onboard (companion) port: the endpoint sends there, as PX4 SITL does, so a client listens on it.
DEFAULT_URL = "udpout:127.0.0.1:14540"


@dataclass(frozen=True)
class ServeResult:
    """What one :func:`serve` run did.

    Attributes:
        scene, url, profile: what was served, where, as which autopilot.
        wall_s: wall-clock seconds from the first step to the stop.
        sim_s: simulated seconds served.
        steps: endpoint steps taken.
        real_time_factor: ``sim_s / wall_s`` (1.0: real time; below 1: the machine could not keep up).
        late_steps: steps taken without sleeping because the loop was behind the wall clock.
        resyncs: times the loop was more than ``max_lag_s`` behind and dropped the lost time.
        max_lag_s: the largest delay of a step behind its wall-clock time.
        stopped_by: ``"seconds"`` (the limit), ``"stop"`` (the event: Ctrl-C, SIGTERM, a test) or
            ``"collision"``.
        counts: the endpoint's counters: messages received per MAVLink type (upper case) and its
            ``ignored_*`` / ``bad_data`` / ``dropped_offline`` counters.
    """

    scene: str
    url: str
    profile: str
    wall_s: float
    sim_s: float
    steps: int
    real_time_factor: float
    late_steps: int
    resyncs: int
    max_lag_s: float
    stopped_by: str
    counts: dict[str, int] = field(default_factory=dict)

    def received(self) -> dict[str, int]:
        """Messages received per MAVLink message type (the counters without the ``ignored_*`` kind)."""
        return {k: v for k, v in self.counts.items() if k.isupper()}

    def summary_line(self) -> str:
        """One line: seconds served, the real-time factor, the messages received by type, other counters."""
        rx = self.received()
        other = {k: v for k, v in self.counts.items() if k not in rx}
        parts = [f"served {self.sim_s:.2f} s of scene {self.scene} ({self.profile}) on {self.url} in "
                 f"{self.wall_s:.2f} s wall, real-time factor {self.real_time_factor:.3f}, stopped by {self.stopped_by}"]
        parts.append("received " + (", ".join(f"{k} {v}" for k, v in sorted(rx.items())) if rx else "nothing"))
        if other:
            parts.append(", ".join(f"{k} {v}" for k, v in sorted(other.items())))
        if self.resyncs:
            parts.append(f"{self.resyncs} resyncs (more than the lag limit behind)")
        return "; ".join(parts)


def serve_config(scene: str, *, gps_noise_m: float = 0.0, seed: int = 0, **overrides) -> SimConfig:
    """The simulator config :func:`serve` uses: one control period per step, nothing rendered.

    Raises:
        ConfigError: a bad scene or value (names the field).
    """
    kw = dict(scene=scene, gps_noise_m=gps_noise_m, seed=seed, render={"nav": False})
    kw.update(overrides)
    cfg = SimConfig.build(**kw)
    if cfg.step_s is None:
        cfg = SimConfig.build(**kw, step_s=cfg.control_dt_s)
    return cfg


def serve(scene: str = "tree", url: str = DEFAULT_URL, *, profile: str = "px4", seconds: float | None = None,
          gps_noise_m: float = 0.0, seed: int = 0, stop: threading.Event | None = None,
          config: SimConfig | None = None, endpoint_options: dict | None = None,
          on_start: Callable[[SimMavlinkEndpoint], None] | None = None,
          on_step: Callable[[SimMavlinkEndpoint, Observation], None] | None = None,
          max_lag_s: float = 1.0) -> ServeResult:
    """Serve the simulator over MAVLink in real time until ``seconds`` pass or ``stop`` is set (module docstring).

    Args:
        scene: tree, car or trap (or probe).
        url: the endpoint's URL: ``udpout:HOST:PORT`` (send to a client listening there; the default is PX4
            SITL's onboard port) or ``udpin:HOST:PORT`` (listen; the client sends first).
        profile: the autopilot whose gimbal manager the endpoint plays (``px4`` or ``ardupilot``).
        seconds: simulated seconds to serve; None: until ``stop`` is set.
        gps_noise_m, seed: GPS noise sigma per axis (metres) and the noise seed.
        stop: set it (from any thread) to stop at the next step.
        config: the simulator config instead of :func:`serve_config` (``scene``, ``gps_noise_m`` and ``seed``
            are then taken from it).
        endpoint_options: extra keyword arguments of :class:`SimMavlinkEndpoint` (message rates, system id).
        on_start: called with the endpoint after its reset, before the first step (in the serving thread).
        on_step: called with the endpoint and each step's observation (in the serving thread; keep it short,
            it is part of the step's time).
        max_lag_s: how far behind the wall clock the loop may fall before it drops the lost time.

    Returns:
        what was served (:class:`ServeResult`).

    Raises:
        InputError: a bad profile, ``seconds``, ``max_lag_s`` or URL.
        LinkError: the URL cannot be opened (the message says what to change).
        ConfigError: a bad scene or simulator value.
    """
    if profile not in PROFILES:
        raise InputError(f"profile: expected one of {', '.join(PROFILES)}, got {profile!r}")
    if seconds is not None and not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise InputError(f"seconds: expected a positive number of simulated seconds (or None: until stopped), "
                         f"got {seconds!r}")
    if not (isinstance(max_lag_s, (int, float)) and max_lag_s > 0):
        raise InputError(f"max_lag_s: expected a positive number of seconds, got {max_lag_s!r}")
    SimMavlinkEndpoint._check_url(url)
    if config is None:
        config = serve_config(scene, gps_noise_m=gps_noise_m, seed=seed)
    stop = stop if stop is not None else threading.Event()
    env = SimEnv(config)
    try:
        try:
            endpoint = SimMavlinkEndpoint(env, url, profile=profile, **(endpoint_options or {}))
        except LinkError as e:
            raise LinkError(f"{e}; use an address of this machine and a free port, e.g. udpout:127.0.0.1:14540 "
                            "(send to a client listening there) or udpin:0.0.0.0:14550 (listen)") from None
        try:
            return _serve_loop(endpoint, config, url, profile, seconds, stop, on_start, on_step, max_lag_s)
        finally:
            endpoint.close()
    finally:
        env.close()


def _serve_loop(endpoint: SimMavlinkEndpoint, config: SimConfig, url: str, profile: str, seconds: float | None,
                stop: threading.Event, on_start, on_step, max_lag_s: float) -> ServeResult:
    obs = endpoint.reset(config.seed)
    if on_start is not None:
        on_start(endpoint)
    step_s = endpoint.env.step_s
    n_limit = None if seconds is None else max(1, int(math.ceil(seconds / step_s - 1e-9)))
    clock = time.monotonic
    t0 = clock()
    anchor, k_anchor = t0, 0  # step k is due at anchor + (k - k_anchor) * step_s
    k = late = resyncs = 0
    max_lag = 0.0
    stopped_by = "stop"
    log.info("serving scene %s (%s) on %s, %.1f Hz steps", config.scene, profile, url, 1.0 / step_s)
    while True:
        if n_limit is not None and k >= n_limit:
            stopped_by = "seconds"
            break
        if stop.is_set():
            break
        due = anchor + (k + 1 - k_anchor) * step_s
        now = clock()
        if now < due:
            if stop.wait(due - now):
                break
        else:
            lag = now - due
            max_lag = max(max_lag, lag)
            late += 1
            if lag > max_lag_s:
                resyncs += 1
                anchor, k_anchor = now, k + 1
                log.warning("sim serve: %.2f s behind the wall clock; dropping the lost time", lag)
        obs = endpoint.step()
        k += 1
        if on_step is not None:
            on_step(endpoint, obs)
        if obs.terminated:
            stopped_by = "collision"
            log.warning("sim serve: the drone collided at t = %.2f s; stopping", obs.t_s)
            break
    wall = clock() - t0
    sim_s = k * step_s
    return ServeResult(scene=config.scene, url=url, profile=profile, wall_s=wall, sim_s=sim_s, steps=k,
                       real_time_factor=sim_s / wall if wall > 0 else math.nan, late_steps=late, resyncs=resyncs,
                       max_lag_s=max_lag, stopped_by=stopped_by, counts=dict(endpoint.counts))


__all__ = ["DEFAULT_URL", "ServeResult", "serve", "serve_config"]
