"""External forces on the simulated drone: timed force disturbances and wind with gusts.

Frames: W is MuJoCo's world (z up); B the drone body (FLU); N the navigation camera's optical frame (OpenCV: x
right, y down, z forward). A force given in B or N is rotated into W with ``W_R_B`` or ``W_R_N`` (3, 3) at the
moment it acts, so a body-frame push turns with the vehicle. Every force acts at the centre of mass (no torque).

The paper's disturbance is ``N_F = [-50, -100, 0] N`` in the navigation frame (to the left and upward), applied in
a Gazebo world stepping at 4 ms. :func:`paper_disturbance` makes it one such step by default: an impulse of
|F| x 0.004 s = 0.447 N s (a 2 kg drone gets a 0.22 m/s kick). Held for 0.5 s, the same 112 N would throw the
drone tens of metres; the duration stays a parameter.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from microinspect.errors import InputError

FRAMES = ("world", "body", "nav")

#: The paper's disturbance force in the navigation camera frame N (N).
PAPER_FORCE_N = (-50.0, -100.0, 0.0)
#: The Gazebo physics step the paper's disturbance was applied for (s).
PAPER_STEP_S = 0.004


def _rotation(name: str, R) -> np.ndarray:
    if R is None:
        raise InputError(f"a disturbance in the '{name[2]}' frame needs {name} (3, 3); pass the current rotation")
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"{name} must be a finite (3, 3) rotation matrix, got shape {R.shape}")
    return R


@dataclass(frozen=True)
class ForceDisturbance:
    """A constant force in a named frame, acting from ``start_s`` for ``duration_s`` seconds.

    Attributes:
        force: (3,) force in ``frame`` (N).
        frame: "world" (W, z up), "body" (B, FLU) or "nav" (N, OpenCV optical frame of the navigation camera).
        start_s: simulation time when it starts (s).
        duration_s: how long it lasts (s), > 0.

    Use :meth:`force_W` with ``dt`` to get the force averaged over a physics step: the impulse delivered is then
    exactly ``force x duration_s`` whatever the step and however the window falls across steps.
    """

    force: tuple[float, float, float]
    frame: str = "world"
    start_s: float = 0.0
    duration_s: float = PAPER_STEP_S

    def __post_init__(self):
        f = np.asarray(self.force, dtype=float)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise InputError(f"ForceDisturbance.force must be three finite numbers (N), got {self.force!r}")
        object.__setattr__(self, "force", tuple(float(v) for v in f))
        if self.frame not in FRAMES:
            raise InputError(f"ForceDisturbance.frame must be one of {FRAMES}, got {self.frame!r}")
        if not (isinstance(self.start_s, (int, float)) and math.isfinite(self.start_s)):
            raise InputError(f"ForceDisturbance.start_s must be a finite time in seconds, got {self.start_s!r}")
        if not (isinstance(self.duration_s, (int, float)) and math.isfinite(self.duration_s) and self.duration_s > 0):
            raise InputError(f"ForceDisturbance.duration_s must be a positive time in seconds, got {self.duration_s!r}")

    @property
    def end_s(self) -> float:
        """Time when the force stops (s)."""
        return self.start_s + self.duration_s

    @property
    def impulse_Ns(self) -> float:
        """Magnitude of the impulse |force| x duration (N s)."""
        return math.sqrt(sum(v * v for v in self.force)) * self.duration_s

    def active_fraction(self, t: float, dt: float | None = None) -> float:
        """Fraction (0..1) of the step [t, t + dt) during which the force acts; with dt None, 1 or 0 at instant t."""
        if dt is None:
            return 1.0 if self.start_s <= t < self.end_s else 0.0
        if dt <= 0:
            raise InputError(f"dt must be > 0 seconds, got {dt!r}")
        overlap = min(t + dt, self.end_s) - max(t, self.start_s)
        return min(max(overlap / dt, 0.0), 1.0)

    def force_W(self, t: float, W_R_B=None, W_R_N=None, dt: float | None = None) -> np.ndarray:
        """The force (3,) in W (N) at time ``t`` or, with ``dt``, averaged over the step [t, t + dt).

        Args:
            t: simulation time (s).
            W_R_B: (3, 3) body (FLU) to world rotation; needed for frame "body".
            W_R_N: (3, 3) navigation optical frame to world rotation; needed for frame "nav".
            dt: physics step (s); give it so that the impulse is exact.
        """
        k = self.active_fraction(t, dt)
        if k == 0.0:
            return np.zeros(3)
        f = np.array(self.force)
        if self.frame == "body":
            f = _rotation("W_R_B", W_R_B) @ f
        elif self.frame == "nav":
            f = _rotation("W_R_N", W_R_N) @ f
        return k * f


def paper_disturbance(start_s: float, duration_s: float = PAPER_STEP_S) -> ForceDisturbance:
    """The paper's ``N_F = [-50, -100, 0] N`` (navigation frame: left and up), for one 4 ms step by default."""
    return ForceDisturbance(PAPER_FORCE_N, "nav", start_s, duration_s)


class DisturbanceSchedule:
    """A set of :class:`ForceDisturbance`; the total force is their sum.

    >>> sched = DisturbanceSchedule([ForceDisturbance((1.0, 0.0, 0.0), "world", 1.0, 0.5)])
    >>> sched.force_W(1.2).tolist(), sched.force_W(2.0).tolist()
    ([1.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    """

    def __init__(self, disturbances: Iterable[ForceDisturbance] = ()):
        items = tuple(disturbances)
        for d in items:
            if not isinstance(d, ForceDisturbance):
                raise InputError(f"DisturbanceSchedule takes ForceDisturbance items, got {type(d).__name__}")
        self.disturbances = tuple(sorted(items, key=lambda d: d.start_s))

    def __len__(self) -> int:
        return len(self.disturbances)

    def __iter__(self):
        return iter(self.disturbances)

    def active(self, t: float, dt: float | None = None) -> bool:
        """Whether any disturbance acts at ``t`` (or during [t, t + dt))."""
        return any(d.active_fraction(t, dt) > 0.0 for d in self.disturbances)

    def force_W(self, t: float, W_R_B=None, W_R_N=None, dt: float | None = None) -> np.ndarray:
        """Sum (3,) in W (N) of the disturbances at ``t`` (averaged over [t, t + dt) when ``dt`` is given)."""
        total = np.zeros(3)
        for d in self.disturbances:
            if d.active_fraction(t, dt) > 0.0:
                total += d.force_W(t, W_R_B, W_R_N, dt)
        return total


class Wind:
    """Mean wind plus Dryden-like gusts (first-order Gauss-Markov per axis) and the drag force they cause.

    The gust ``g`` on each W axis follows ``dg = -g / tau dt + sigma sqrt(2 / tau) dW``, discretised exactly
    (``g <- e^{-dt/tau} g + sigma sqrt(1 - e^{-2 dt/tau}) n``), so its stationary std is ``gust_std`` whatever
    the step and its autocorrelation is ``exp(-|lag| / tau)``. A full Dryden model shapes the spectrum with the
    airspeed and altitude; at hover speeds one time constant is what matters.

    Drag on the airframe, with the air velocity relative to the drone ``v_rel = wind_W - vel_W``:

    * ``"quadratic"`` (default): ``F = 0.5 rho Cd A |v_rel| v_rel`` with ``drag_coeff = 0.5 rho Cd A``
      (N s^2/m^2). 0.06 is an X500-sized frame (Cd A about 0.1 m^2): 5 m/s of wind pushes with 1.5 N.
    * ``"linear"``: ``F = drag_coeff v_rel`` (N s/m), a rotor-drag-like model for small airspeeds.

    Args:
        mean_W: (3,) mean wind velocity in W (m/s).
        gust_std: std of the gusts (m/s), a scalar or (3,) per W axis.
        correlation_time_s: tau (s) of the gusts.
        rng: the only source of randomness.
        drag_coeff: see above.
        drag_model: "quadratic" or "linear".
    """

    def __init__(
        self,
        mean_W,
        gust_std,
        correlation_time_s: float,
        rng: np.random.Generator,
        *,
        drag_coeff: float = 0.06,
        drag_model: str = "quadratic",
    ):
        self.mean_W = np.asarray(mean_W, dtype=float)
        if self.mean_W.shape != (3,) or not np.all(np.isfinite(self.mean_W)):
            raise InputError(f"Wind.mean_W must be a finite (3,) velocity in W (m/s), got {mean_W!r}")
        std = np.broadcast_to(np.asarray(gust_std, dtype=float), (3,)).copy() if np.ndim(gust_std) <= 1 else None
        if std is None or not np.all(np.isfinite(std)) or np.any(std < 0):
            raise InputError(f"Wind.gust_std must be a non-negative scalar or (3,) (m/s), got {gust_std!r}")
        if not (isinstance(correlation_time_s, (int, float)) and math.isfinite(correlation_time_s) and correlation_time_s > 0):
            raise InputError(f"Wind.correlation_time_s must be > 0 seconds, got {correlation_time_s!r}")
        if not isinstance(rng, np.random.Generator):
            raise InputError(f"Wind needs a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
        if drag_model not in ("quadratic", "linear"):
            raise InputError(f"Wind.drag_model must be 'quadratic' or 'linear', got {drag_model!r}")
        if not (isinstance(drag_coeff, (int, float)) and math.isfinite(drag_coeff) and drag_coeff >= 0):
            raise InputError(f"Wind.drag_coeff must be a finite number >= 0, got {drag_coeff!r}")
        self.gust_std = std
        self.correlation_time_s = float(correlation_time_s)
        self.rng = rng
        self.drag_coeff = float(drag_coeff)
        self.drag_model = drag_model
        self.reset()

    def reset(self) -> None:
        """Draw a new gust state from the stationary distribution (so the statistics hold from t = 0)."""
        self._gust = self.gust_std * self.rng.standard_normal(3)

    @property
    def gust_W(self) -> np.ndarray:
        """Current gust velocity (3,) in W (m/s)."""
        return self._gust.copy()

    @property
    def wind_W(self) -> np.ndarray:
        """Current wind velocity (3,) in W (m/s): mean plus gust."""
        return self.mean_W + self._gust

    def step(self, dt: float) -> None:
        """Advance the gusts by ``dt`` seconds."""
        if not (dt > 0 and math.isfinite(dt)):
            raise InputError(f"dt must be a positive number of seconds, got {dt!r}")
        a = math.exp(-dt / self.correlation_time_s)
        self._gust = a * self._gust + self.gust_std * math.sqrt(1.0 - a * a) * self.rng.standard_normal(3)

    def force_W(self, vel_W) -> np.ndarray:
        """Drag force (3,) in W (N) on a drone moving at ``vel_W`` (3,) (m/s) in the current wind."""
        v = np.asarray(vel_W, dtype=float)
        if v.shape != (3,):
            raise InputError(f"vel_W must have shape (3,), got {v.shape}")
        rel = self.wind_W - v
        if self.drag_model == "linear":
            return self.drag_coeff * rel
        return self.drag_coeff * float(np.linalg.norm(rel)) * rel
