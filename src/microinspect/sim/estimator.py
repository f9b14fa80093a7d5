"""A small GPS + IMU position estimator: what makes the simulated drone wobble as the paper's did.

The paper added white Gaussian noise to the simulated GPS and let PX4's EKF2 fuse it with the IMU, so the
vehicle chased a smooth but wandering estimate. :class:`GpsImuEstimator` does the same in spirit with one linear
Kalman filter per world axis, state ``[position, velocity, accelerometer bias]``:

* **predict** at the physics rate with the IMU's world-frame acceleration (specific force rotated to W plus
  gravity), simulated as ``true_acc_W + bias + white noise``;
* **correct** with GPS position fixes ``true_pos_W + N(0, sigma^2)`` per axis at the GPS rate (PX4 GPS modules
  deliver 5-10 Hz), measurement variance ``sigma^2``, as EKF2 takes it from the receiver's reported accuracy;
* optionally fuse a barometer for z instead of the GPS height (PX4's EKF2 can use baro as its height reference)
  and GPS velocity (off by default: the paper noised the GPS position).

Frames: W is MuJoCo's world (z up, gravity -z). Everything here is in W; the accelerometer bias is modelled in W
(for a drone holding its heading the body-frame bias is a fixed W vector).

The process noise is EKF2's (``EKF2_ACC_NOISE`` 0.35 m/s^2 per 10 ms prediction, i.e. 0.035 m/s^2/sqrt(Hz), and
``EKF2_ACC_B_NOISE``), larger than the simulated sensor's, as in PX4, where it also covers vibration. With a GPS
sigma of 1 m at 10 Hz the filter's position bandwidth is about 0.3 rad/s, so the estimate error is a fraction of
sigma and correlated over seconds: the drone drifts slowly around its setpoint rather than jittering. sigma = 0
switches the estimator off: the estimate is the truth, exactly, and no random numbers are drawn.

Randomness comes only from the Generator passed in; the same seed and the same inputs give the same sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from microinspect.errors import InputError
from microinspect.sim.control import VehicleState

_HEIGHT_SOURCES = ("gps", "baro")


def _vec3(name: str, value) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be a finite array of shape (3,), got {value!r}")
    return a


def _nonneg(name: str, value, positive: bool = False) -> float:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise InputError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")
    return float(value)


def correlation_time_s(series, dt_s: float) -> float:
    """Time (s) at which the normalised autocorrelation of ``series`` (N,) first drops below 1/e.

    A first-order Gauss-Markov process with time constant tau returns about tau. Returns ``nan`` for a series
    that is constant or shorter than 3 samples, and the series' duration if it never decorrelates.
    """
    x = np.asarray(series, dtype=float)
    if x.ndim != 1:
        raise InputError(f"correlation_time_s expects a 1-D series, got shape {x.shape}")
    if x.size < 3:
        return float("nan")
    x = x - x.mean()
    var = float(x @ x)
    if var <= 0.0:
        return float("nan")
    n = x.size
    # Autocorrelation through the FFT (zero-padded: linear, not circular), biased estimator.
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n] / var
    below = np.flatnonzero(ac < math.exp(-1.0))
    if below.size == 0:
        return n * dt_s
    k = int(below[0])
    # Linear interpolation between the last lag above and the first below 1/e.
    a0, a1 = ac[k - 1], ac[k]
    frac = (a0 - math.exp(-1.0)) / (a0 - a1) if a0 != a1 else 0.0
    return (k - 1 + frac) * dt_s


@dataclass(frozen=True)
class ImuNoise:
    """The simulated accelerometer (applied in W; see the module docstring).

    Attributes:
        accel_noise_density: white noise, m/s^2/sqrt(Hz) (per-sample std = density / sqrt(dt)); 0.004 is the
            Gazebo PX4 SITL IMU's, a real airframe's vibration is larger.
        accel_bias_std_mps2: std of the turn-on bias drawn at reset, per axis.
        accel_bias_random_walk: bias random walk, m/s^3/sqrt(Hz) (Gazebo SITL 0.006).
    """

    accel_noise_density: float = 0.004
    accel_bias_std_mps2: float = 0.02
    accel_bias_random_walk: float = 0.006

    def __post_init__(self):
        for name in ("accel_noise_density", "accel_bias_std_mps2", "accel_bias_random_walk"):
            _nonneg(f"ImuNoise.{name}", getattr(self, name))


class GpsImuEstimator:
    """Per-axis Kalman filter fusing simulated GPS position fixes (and optionally baro) with the simulated IMU.

    Args:
        gps_sigma_m: std (m) of the white Gaussian noise added to each GPS position fix, per axis; 0 gives an
            exact estimate (the estimator passes the truth through).
        rng: the only source of randomness (sensor noise, turn-on bias, initial error).
        gps_rate_hz: GPS fix rate (PX4 receivers 5-10 Hz).
        imu: the simulated accelerometer.
        process_accel_noise: the filter's accelerometer noise density, m/s^2/sqrt(Hz) (EKF2_ACC_NOISE 0.35 m/s^2
            at its 100 Hz prediction rate = 0.035).
        process_bias_noise: the filter's bias random walk, m/s^3/sqrt(Hz) (EKF2_ACC_B_NOISE 0.003).
        estimate_accel_bias: keep the bias state (True, as EKF2) or fix it at zero.
        height_source: "gps" fuses the GPS z like x and y (the paper's noise then acts in 3-D); "baro" fuses a
            barometer for z instead: ``z + drift + N(0, baro_sigma_m^2)`` at ``baro_rate_hz``, drift a random
            walk of ``baro_drift_mps_per_sqrt_s``.
        gps_vel_sigma_mps: when given, also fuse GPS velocity fixes with this noise (m/s per axis).
        attitude_noise_rad, gyro_noise_radps: white noise added by :meth:`vehicle_state` to the attitude (a random
            small rotation, std per axis) and body rates the controller sees; 0 by default (the attitude
            estimate of a real IMU is good).
    """

    def __init__(
        self,
        gps_sigma_m: float,
        rng: np.random.Generator,
        *,
        gps_rate_hz: float = 10.0,
        imu: ImuNoise = ImuNoise(),
        process_accel_noise: float = 0.035,
        process_bias_noise: float = 0.003,
        estimate_accel_bias: bool = True,
        height_source: str = "gps",
        baro_sigma_m: float = 0.1,
        baro_rate_hz: float = 50.0,
        baro_drift_mps_per_sqrt_s: float = 0.0,
        gps_vel_sigma_mps: float | None = None,
        attitude_noise_rad: float = 0.0,
        gyro_noise_radps: float = 0.0,
    ):
        if not isinstance(rng, np.random.Generator):
            raise InputError(
                f"GpsImuEstimator needs a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}"
            )
        if not isinstance(imu, ImuNoise):
            raise InputError(f"imu must be an ImuNoise, got {type(imu).__name__}")
        if height_source not in _HEIGHT_SOURCES:
            raise InputError(f"height_source must be one of {_HEIGHT_SOURCES}, got {height_source!r}")
        self.gps_sigma_m = _nonneg("gps_sigma_m", gps_sigma_m)
        self.gps_rate_hz = _nonneg("gps_rate_hz", gps_rate_hz, positive=True)
        self.process_accel_noise = _nonneg("process_accel_noise", process_accel_noise, positive=True)
        self.process_bias_noise = _nonneg("process_bias_noise", process_bias_noise)
        self.baro_sigma_m = _nonneg("baro_sigma_m", baro_sigma_m, positive=height_source == "baro")
        self.baro_rate_hz = _nonneg("baro_rate_hz", baro_rate_hz, positive=True)
        self.baro_drift = _nonneg("baro_drift_mps_per_sqrt_s", baro_drift_mps_per_sqrt_s)
        self.gps_vel_sigma_mps = None if gps_vel_sigma_mps is None else _nonneg("gps_vel_sigma_mps", gps_vel_sigma_mps, True)
        self.attitude_noise_rad = _nonneg("attitude_noise_rad", attitude_noise_rad)
        self.gyro_noise_radps = _nonneg("gyro_noise_radps", gyro_noise_radps)
        self.imu = imu
        self.estimate_accel_bias = bool(estimate_accel_bias)
        self.height_source = height_source
        self.rng = rng
        self.exact = self.gps_sigma_m == 0.0
        self._n_state = 3 if self.estimate_accel_bias else 2
        self._dt_cached = None
        self._initialised = False
        # The state, per axis [position, velocity(, bias)], as plain floats: the hot path (every control step)
        # does its arithmetic on floats in the order numpy would, so the numbers are numpy's, bit for bit.
        self._xs = [[0.0] * self._n_state for _ in range(3)]
        self._P = np.zeros((3, self._n_state, self._n_state))

    # --- filter matrices ---------------------------------------------------------------------------------------

    def _matrices(self, dt: float):
        if self._dt_cached == dt:
            return self._F, self._Q
        n = self._n_state
        F = np.eye(n)
        F[0, 1] = dt
        qa = self.process_accel_noise**2
        Q = np.zeros((n, n))
        Q[0, 0], Q[0, 1], Q[1, 0], Q[1, 1] = qa * dt**3 / 3, qa * dt**2 / 2, qa * dt**2 / 2, qa * dt
        if n == 3:
            # v' = a_meas - b: the bias enters the velocity with a minus sign.
            F[0, 2], F[1, 2] = -0.5 * dt * dt, -dt
            Q[2, 2] = self.process_bias_noise**2 * dt
        self._F, self._Q, self._dt_cached = F, Q, dt
        return F, Q

    def _meas_var_pos(self) -> np.ndarray:
        r = np.full(3, self.gps_sigma_m**2)
        if self.height_source == "baro":
            r[2] = self.baro_sigma_m**2
        return r

    def steady_state_covariance(self, dt: float) -> np.ndarray:
        """The filter's covariance (3, n, n) right after a position fix once it has converged (x, y, z axes).

        Solves the discrete algebraic Riccati equation of the per-fix system (the physics steps between two fixes
        folded into one transition; at the baro rate for z with ``height_source="baro"``). n is 3 with the bias
        state, else 2. Exact when the fix period is a whole number of physics steps ``dt``.
        """
        from scipy.linalg import solve_discrete_are

        F, Q = self._matrices(dt)
        n = self._n_state
        out = np.zeros((3, n, n))
        for axis in range(3):
            baro = self.height_source == "baro" and axis == 2
            rate = self.baro_rate_hz if baro else self.gps_rate_hz
            m = max(1, int(round(1.0 / (rate * dt))))
            Phi, Qp = np.eye(n), np.zeros((n, n))
            for _ in range(m):
                Phi, Qp = F @ Phi, F @ Qp @ F.T + Q
            rows, r = [np.eye(n)[0]], [self.baro_sigma_m**2 if baro else self.gps_sigma_m**2]
            if self.gps_vel_sigma_mps is not None and not baro:
                rows.append(np.eye(n)[1])
                r.append(self.gps_vel_sigma_mps**2)
            H, R = np.array(rows), np.diag(r)
            # Filtering DARE is the dual of the control one: pass the transposed transition and the measurement rows.
            P_prior = solve_discrete_are(Phi.T, H.T, Qp + 1e-15 * np.eye(n), R)
            S = H @ P_prior @ H.T + R
            K = P_prior @ H.T @ np.linalg.inv(S)
            P = P_prior - K @ H @ P_prior
            out[axis] = 0.5 * (P + P.T)
        return out

    # --- public API --------------------------------------------------------------------------------------------

    def reset(self, pos_W, vel_W=(0.0, 0.0, 0.0), *, t: float = 0.0, settled: bool = True, dt: float = 0.004) -> None:
        """Start the estimator at the true state ``pos_W`` (3,), ``vel_W`` (3,) (W, m and m/s) at time ``t``.

        With ``settled`` (default) the initial estimate error is drawn from the filter's steady-state covariance
        (computed for physics step ``dt``), so a run is statistically stationary from its first step instead of
        starting exact and drifting apart over the first seconds. Also draws the IMU's turn-on bias.
        """
        pos = _vec3("pos_W", pos_W)
        vel = _vec3("vel_W", vel_W)
        self._t = float(t)
        self._next_gps = self._t + 1.0 / self.gps_rate_hz
        self._next_baro = self._t + 1.0 / self.baro_rate_hz
        self._truth_pos, self._truth_vel = pos.tolist(), vel.tolist()
        self._stats_reset()
        self._initialised = True
        self.gps_fixes = 0
        self._gains: dict = {}
        self._gains_list: dict = {}
        self._converged: set = set()
        self._frozen = False
        self._n_meas = 3 + (3 if self.gps_vel_sigma_mps is not None else 0)
        if self.exact:
            x = np.zeros((3, self._n_state))
            x[:, 0], x[:, 1] = pos, vel
            self._xs = x.tolist()
            self._bias_W = [0.0, 0.0, 0.0]
            self._baro_drift = 0.0
            return
        bias = self.imu.accel_bias_std_mps2 * self.rng.standard_normal(3)
        self._bias_W = bias.tolist()
        self._baro_drift = 0.0
        n = self._n_state
        if settled:
            self._P = self.steady_state_covariance(dt)
            err = np.array([np.linalg.cholesky(self._P[i] + 1e-15 * np.eye(n)) @ self.rng.standard_normal(n) for i in range(3)])
        else:
            self._P = np.broadcast_to(
                np.diag([self.gps_sigma_m**2, 0.1, self.imu.accel_bias_std_mps2**2 + 1e-8][:n]), (3, n, n)
            ).copy()
            err = np.zeros((3, n))
        x = np.zeros((3, n))
        x[:, 0] = pos + err[:, 0]
        x[:, 1] = vel + err[:, 1]
        if n == 3:
            x[:, 2] = bias + err[:, 2]
        self._xs = x.tolist()

    def step(self, t: float, dt: float, true_pos_W, true_vel_W, true_acc_W) -> None:
        """Simulate the sensors over the last physics step and fuse them.

        Call once per physics step, after advancing the physics, with the new time ``t`` (s), the step ``dt`` (s)
        and the true state at ``t`` in W: position (3,) (m), velocity (3,) (m/s) and the linear acceleration (3,)
        (m/s^2, gravity excluded: what the accelerometer measures rotated to W, plus gravity) over the step.
        A GPS fix is taken whenever ``t`` reaches the next GPS epoch. An estimator never reset starts at the truth.
        """
        if not (dt > 0 and math.isfinite(dt)):
            raise InputError(f"dt must be a positive number of seconds, got {dt!r}")
        pos = np.asarray(true_pos_W, dtype=float)
        vel = np.asarray(true_vel_W, dtype=float)
        acc = np.asarray(true_acc_W, dtype=float)
        # One cheap check for all three (this runs every physics step): shapes, then finiteness of a sum.
        if pos.shape != (3,) or vel.shape != (3,) or acc.shape != (3,) or not math.isfinite(float(pos.sum() + vel.sum() + acc.sum())):
            _vec3("true_pos_W", true_pos_W), _vec3("true_vel_W", true_vel_W), _vec3("true_acc_W", true_acc_W)
            raise InputError("step expects finite arrays of shape (3,)")
        if not self._initialised:
            self.reset(pos, vel, t=t - dt, dt=dt, settled=False)
        self._step(float(t), dt, pos.tolist(), vel.tolist(), acc.tolist())

    def _step(self, t: float, dt: float, pos: list, vel: list, acc: list) -> None:
        """:meth:`step` on plain floats (the caller has checked the inputs): the simulator's hot path."""
        self._t = t
        self._truth_pos, self._truth_vel = pos, vel
        xs = self._xs
        if self.exact:
            for i in range(3):
                xi = xs[i]
                xi[0], xi[1] = pos[i], vel[i]
            self._stats_add(pos, vel)
            return
        rng = self.rng
        imu = self.imu
        # Sensor: bias random walk, then the measured acceleration (one draw of 6 normals per step).
        w = rng.standard_normal(6).tolist()
        b = self._bias_W
        if imu.accel_bias_random_walk > 0.0:
            c = imu.accel_bias_random_walk * math.sqrt(dt)
            b = self._bias_W = [b[0] + c * w[3], b[1] + c * w[4], b[2] + c * w[5]]
        c = imu.accel_noise_density / math.sqrt(dt)
        # Predict (each line is the numpy expression it replaced, element by element, in the same order).
        has_bias = self._n_state == 3
        for i in range(3):
            xi = xs[i]
            a = (acc[i] + b[i]) + c * w[i]
            if has_bias:
                a = a - xi[2]
            xi[0] += xi[1] * dt + 0.5 * a * dt * dt
            xi[1] += a * dt
        if not self._frozen:
            F, Q = self._matrices(dt)
            self._P = F @ self._P @ F.T + Q
        # Baro.
        if self.height_source == "baro":
            if self.baro_drift > 0.0:
                self._baro_drift += self.baro_drift * math.sqrt(dt) * rng.standard_normal()
            while self._t >= self._next_baro - 1e-9:
                self._next_baro += 1.0 / self.baro_rate_hz
                z = pos[2] + self._baro_drift + self.baro_sigma_m * rng.standard_normal()
                self._update(2, 0, z, self.baro_sigma_m**2)
        # GPS.
        if self._t >= self._next_gps - 1e-9:
            while self._t >= self._next_gps - 1e-9:
                self._next_gps += 1.0 / self.gps_rate_hz
            self.gps_fixes += 1
            sigma = self.gps_sigma_m
            n = rng.standard_normal(3).tolist()
            axes = 3 if self.height_source == "gps" else 2
            for i in range(axes):
                self._update(i, 0, pos[i] + sigma * n[i], sigma**2)
            if self.gps_vel_sigma_mps is not None:
                vn = rng.standard_normal(3).tolist()
                for i in range(3):
                    self._update(i, 1, vel[i] + self.gps_vel_sigma_mps * vn[i], self.gps_vel_sigma_mps**2)
            self._series.append(np.array([xs[0][0] - pos[0], xs[1][0] - pos[1], xs[2][0] - pos[2]]))
        self._stats_add(pos, vel)

    def _update(self, axis: int, k: int, z: float, r: float) -> None:
        key = (axis, k)
        if self._frozen:
            K = self._gains_list[key]
        else:
            P = self._P[axis]
            Ka = P[:, k] / (P[k, k] + r)
            self._P[axis] = P - np.outer(Ka, P[k, :])
            # Once the gain of every measurement repeats from one fix to the next, the filter has reached its
            # periodic steady state: keep those gains and stop propagating the covariance (the hot path gets
            # three times cheaper, the estimate is unchanged to ~1e-9).
            prev = self._gains.get(key)
            if prev is not None and np.allclose(Ka, prev, rtol=1e-9, atol=1e-12):
                self._converged.add(key)
            else:
                self._converged.discard(key)
            self._gains[key] = Ka
            K = self._gains_list[key] = Ka.tolist()
            if len(self._converged) == self._n_meas:
                self._frozen = True
        xa = self._xs[axis]
        innovation = z - xa[k]
        for j in range(len(xa)):
            xa[j] += K[j] * innovation

    @property
    def _x(self) -> np.ndarray:
        """The state (3, n) as an array (a copy): rows x, y, z; columns position, velocity(, bias)."""
        return np.array(self._xs)

    @property
    def pos_W(self) -> np.ndarray:
        """Estimated position (3,) in W (m)."""
        xs = self._xs
        return np.array([xs[0][0], xs[1][0], xs[2][0]])

    @property
    def vel_W(self) -> np.ndarray:
        """Estimated velocity (3,) in W (m/s)."""
        xs = self._xs
        return np.array([xs[0][1], xs[1][1], xs[2][1]])

    @property
    def accel_bias_W(self) -> np.ndarray:
        """Estimated accelerometer bias (3,) in W (m/s^2); zeros without the bias state or when exact."""
        return self._x[:, 2] if self._n_state == 3 else np.zeros(3)

    @property
    def pos_error_W(self) -> np.ndarray:
        """Estimate minus truth (3,) (m) at the last step."""
        return self.pos_W - np.array(self._truth_pos)

    def vehicle_state(self, true_quat_wxyz, true_omega_B) -> VehicleState:
        """The state the controller sees: estimated position and velocity, attitude and rates (+ optional noise).

        Args:
            true_quat_wxyz: (4,) true ``W_R_B`` quaternion (w, x, y, z).
            true_omega_B: (3,) true body rates in B (FLU), rad/s.
        """
        q = np.asarray(true_quat_wxyz, dtype=float)
        w = np.asarray(true_omega_B, dtype=float)
        if not self.exact and self.attitude_noise_rad > 0.0:
            # Right-multiply by a small random rotation: an attitude error expressed in the body frame.
            e = 0.5 * self.attitude_noise_rad * self.rng.standard_normal(3)
            dq = np.array([1.0, e[0], e[1], e[2]])
            q = np.array(
                [
                    q[0] * dq[0] - q[1] * dq[1] - q[2] * dq[2] - q[3] * dq[3],
                    q[0] * dq[1] + q[1] * dq[0] + q[2] * dq[3] - q[3] * dq[2],
                    q[0] * dq[2] - q[1] * dq[3] + q[2] * dq[0] + q[3] * dq[1],
                    q[0] * dq[3] + q[1] * dq[2] - q[2] * dq[1] + q[3] * dq[0],
                ]
            )
        if not self.exact and self.gyro_noise_radps > 0.0:
            w = w + self.gyro_noise_radps * self.rng.standard_normal(3)
        if q.shape != (4,) or w.shape != (3,):
            raise InputError(f"vehicle_state expects a (4,) quaternion and (3,) rates, got {q.shape} and {w.shape}")
        return VehicleState._trusted(self.pos_W, self.vel_W, q, w.copy())

    def _state_floats(self) -> tuple[list, list] | None:
        """The estimated position and velocity as float lists when :meth:`vehicle_state` adds no noise (the
        simulator's hot path reads them so), else None."""
        if not self.exact and (self.attitude_noise_rad > 0.0 or self.gyro_noise_radps > 0.0):
            return None
        xs = self._xs
        x, y, z = xs
        return [x[0], y[0], z[0]], [x[1], y[1], z[1]]

    # --- statistics --------------------------------------------------------------------------------------------

    def _stats_reset(self) -> None:
        self._n = 0
        self._s_p = [0.0, 0.0, 0.0]
        self._s2_p = [0.0, 0.0, 0.0]
        self._s_v = [0.0, 0.0, 0.0]
        self._s2_v = [0.0, 0.0, 0.0]
        self._series: list[np.ndarray] = []

    def _stats_add(self, pos: list, vel: list) -> None:
        # Plain sums of the error and its square: the errors are centimetres to metres, far from cancellation.
        self._n += 1
        s_p, s2_p, s_v, s2_v = self._s_p, self._s2_p, self._s_v, self._s2_v
        for i, xi in enumerate(self._xs):
            ep = xi[0] - pos[i]
            ev = xi[1] - vel[i]
            s_p[i] += ep
            s2_p[i] += ep * ep
            s_v[i] += ev
            s2_v[i] += ev * ev

    def stats(self) -> dict:
        """Running spread of the estimate error since the last reset, for reports.

        Returns a dict of plain floats and lists: ``samples`` (steps), ``gps_fixes``, ``gps_sigma_m``,
        ``pos_err_mean_m`` [x, y, z], ``pos_err_std_m`` [x, y, z], ``pos_err_rms_m`` (3-D RMS about zero),
        ``pos_err_rms_xy_m`` (horizontal RMS), ``vel_err_std_mps`` [x, y, z] and ``pos_err_corr_time_s``
        [x, y, z] (1/e time of the error's autocorrelation, sampled at the GPS fixes; nan until enough fixes).
        """
        n = max(self._n, 1)
        mean_p, mean_v = np.array(self._s_p) / n, np.array(self._s_v) / n
        ms_p = np.array(self._s2_p) / n
        var_p = np.maximum(ms_p - mean_p**2, 0.0) * (n / max(n - 1, 1))
        var_v = np.maximum(np.array(self._s2_v) / n - mean_v**2, 0.0) * (n / max(n - 1, 1))
        corr = [float("nan")] * 3
        if len(self._series) >= 20:
            s = np.array(self._series)
            corr = [correlation_time_s(s[:, i], 1.0 / self.gps_rate_hz) for i in range(3)]
        return {
            "samples": int(self._n),
            "gps_fixes": int(getattr(self, "gps_fixes", 0)),
            "gps_sigma_m": self.gps_sigma_m,
            "pos_err_mean_m": mean_p.tolist(),
            "pos_err_std_m": np.sqrt(var_p).tolist(),
            "pos_err_rms_m": float(np.sqrt(ms_p.sum())),
            "pos_err_rms_xy_m": float(np.sqrt(ms_p[:2].sum())),
            "vel_err_std_mps": np.sqrt(var_v).tolist(),
            "pos_err_corr_time_s": corr,
        }

