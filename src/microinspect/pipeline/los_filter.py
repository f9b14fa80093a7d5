"""The tracked window's line of sight, filtered: its direction and rate in the earth frame (pure numpy).

The setpoint direction of a tracked window jitters from frame to frame with the tracker (car, GPS 1.5 m: about
0.2 navigation px, 1 deg/s as a finite difference at 15 Hz), while what moves the true line of sight is the
drone's own motion: its heading, which the gimbal reports, and its translation, whose acceleration the vehicle's
tilt gives. A static point seen from a camera accelerating at ``a`` turns at

    d'' = -(a - (a . d) d) / r                 (d the unit direction, r the range; small terms in d' dropped)

so a constant-rate Kalman filter per component of ``d``, driven by that input, follows the line of sight's changes
without the lag a smoother of the raw differences has, and averages the tracker's jitter over several frames.

Frames: E is the earth frame turned to north (NED axes), V the vehicle's heading frame (``E = Rz(yaw) V``).
"""

from __future__ import annotations

import math

import numpy as np

from microinspect.geometry.frames import V_R_B_from_roll_pitch

GRAVITY_M_S2 = 9.81


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tilt_acceleration_V(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """The horizontal acceleration (3,) m/s^2 in V that a multirotor's tilt gives at a held altitude (the thrust
    balancing gravity: ``a = g u_h / -u_z`` with ``u`` the thrust direction); its vertical component is 0.

    >>> np.round(tilt_acceleration_V(0.0, math.radians(-10.0)), 3).tolist()  # nose down 10 deg: forward 1.73 m/s^2
    [1.73, 0.0, 0.0]
    """
    u = -V_R_B_from_roll_pitch(roll_rad, pitch_rad)[:, 2]
    if u[2] >= -1e-6:  # thrust not upward: no held altitude to speak of
        return np.zeros(3)
    a = GRAVITY_M_S2 * u / -u[2]
    a[2] = 0.0
    return a


class LineOfSightFilter:
    """A window's line of sight in E: direction ``d`` and its derivative, a constant-rate Kalman filter per
    component with the camera's acceleration as input (see the module docstring).

    Args:
        meas_sigma_rad: the jitter of one measured direction, radians.
        accel_noise: the process noise (the part of d'' the input misses), rad^2/s^3.
        rate_sigma0_rad_s: the prior uncertainty of the rate on a new window.
    """

    def __init__(self, meas_sigma_rad: float, accel_noise: float, rate_sigma0_rad_s: float = 0.2,
                 range_sigma_m: float = 0.005, range_accel_noise: float = 0.05):
        self.r2 = float(meas_sigma_rad) ** 2
        self.q = float(accel_noise)
        self.p_v0 = float(rate_sigma0_rad_s) ** 2
        self.rr2 = float(range_sigma_m) ** 2
        self.qr = float(range_accel_noise)
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None  # (2, 3): direction, its derivative
        self.P = np.zeros((2, 2))
        self.stamp_s = math.nan
        self.n = 0  # measurements since the reset
        self._u = np.zeros(3)
        self.xr: np.ndarray | None = None  # range, range rate (the same filter along the line of sight)
        self.Pr = np.zeros((2, 2))
        self.nr = 0

    @property
    def range_rate(self) -> float:
        """The range's rate, m/s (NaN before two ranges)."""
        return float(self.xr[1]) if self.xr is not None and self.nr >= 2 else math.nan

    @property
    def range_m(self) -> float:
        return float(self.xr[0]) if self.xr is not None else math.nan

    @property
    def direction(self) -> np.ndarray | None:
        return None if self.x is None else self.x[0] / np.linalg.norm(self.x[0])

    def rate(self, ahead_s: float = 0.0) -> np.ndarray | None:
        """The line of sight's angular velocity (3,) in E, rad/s, ``ahead_s`` after the last update (the input
        held); None before two measurements."""
        if self.x is None or self.n < 2:
            return None
        return np.cross(self.direction, self.x[1] + self._u * ahead_s)

    def update(self, stamp_s: float, d_E, accel_E=None, range_m: float = math.nan) -> None:
        """Add a measured direction ``d_E`` (3,) at ``stamp_s``, the camera's mean acceleration ``accel_E`` (3,)
        since the last update and the range to the window (no input when either is not known)."""
        d = np.asarray(d_E, dtype=float)
        d = d / np.linalg.norm(d)
        if self.x is None:
            self.x = np.vstack([d, np.zeros(3)])
            self.P = np.diag([self.r2, self.p_v0])
            self.stamp_s, self.n = float(stamp_s), 1
            self._update_range(0.0, range_m, 0.0)
            return
        dt = float(stamp_s) - self.stamp_s
        if not dt > 0:
            return
        self.stamp_s = float(stamp_s)
        u = np.zeros(3)
        ur = 0.0
        if accel_E is not None and math.isfinite(range_m) and range_m > 0:
            a = np.asarray(accel_E, dtype=float)
            d0 = self.direction
            u = -(a - np.dot(a, d0) * d0) / range_m
            ur = -float(np.dot(a, d0))
        self._u = u
        self._update_range(dt, range_m, ur)
        F = np.array([[1.0, dt], [0.0, 1.0]])
        self.x = F @ self.x + np.outer([0.5 * dt * dt, dt], u)
        Q = self.q * np.array([[dt ** 3 / 3.0, dt ** 2 / 2.0], [dt ** 2 / 2.0, dt]])
        self.P = F @ self.P @ F.T + Q
        S = self.P[0, 0] + self.r2
        K = self.P[:, 0] / S
        self.x = self.x + np.outer(K, d - self.x[0])
        self.P = self.P - np.outer(K, self.P[0])
        self.n += 1

    def _update_range(self, dt: float, range_m: float, u: float) -> None:
        if not (math.isfinite(range_m) and range_m > 0):
            return
        if self.xr is None or dt <= 0:
            self.xr = np.array([range_m, 0.0])
            self.Pr = np.diag([self.rr2, 1.0])
            self.nr = 1
            return
        F = np.array([[1.0, dt], [0.0, 1.0]])
        self.xr = F @ self.xr + np.array([0.5 * dt * dt, dt]) * u
        Q = self.qr * np.array([[dt ** 3 / 3.0, dt ** 2 / 2.0], [dt ** 2 / 2.0, dt]])
        self.Pr = F @ self.Pr @ F.T + Q
        K = self.Pr[:, 0] / (self.Pr[0, 0] + self.rr2)
        self.xr = self.xr + K * (range_m - self.xr[0])
        self.Pr = self.Pr - np.outer(K, self.Pr[0])
        self.nr += 1


def earth_from_vehicle_vector(v_V, yaw_rad: float) -> np.ndarray:
    """A vector (3,) in V to E (``Rz(yaw) v``)."""
    return _rz(yaw_rad) @ np.asarray(v_V, dtype=float)


def vehicle_from_earth_vector(v_E, yaw_rad: float) -> np.ndarray:
    """A vector (3,) in E to V (``Rz(yaw)^T v``)."""
    return _rz(yaw_rad).T @ np.asarray(v_E, dtype=float)
