"""The simulation environment: a Gymnasium-like ``reset``/``step`` around the MuJoCo world.

    env = SimEnv(SimConfig(scene="tree", gps_noise_m=0.5, seed=3))
    obs = env.reset()                          # nav frame at t = 0
    obs = env.step(GimbalCommand.body(pan_rad, tilt_rad))
    rgb = env.render_inspection()              # (720, 1280, 3) uint8, expensive: on request only
    truth = env.ground_truth()                 # what the pipeline must not see
    model = env.true_model()                   # the true KinematicModel (zero-offsets folded)

Time. The physics steps at ``physics_dt_s`` (default 1/360 s, implicitfast); every ``control_decimation`` physics
steps (default 3: 120 Hz) the estimator fuses its sensors, the controller computes rotor thrusts from the
*estimated* position and velocity (true attitude and rates, as a real IMU gives them nearly), the gimbal servo
updates its targets and the disturbances and wind are applied. One :meth:`SimEnv.step` advances ``step_s``
seconds (default one navigation frame period, 1/30 s, rounded to whole control periods); a navigation frame is
rendered at the end of a step whenever one is due at ``nav_rate_hz``. With the defaults every step returns a
frame. Reports (gimbal, attitude) describe the state at the end of the step.

Frames: see :mod:`microinspect.sim.world` (W is ENU z-up, the MuJoCo body is FLU, N and I are OpenCV optical
frames, G and G_t FRD). The observation speaks MAVLink: attitude as ATTITUDE (NED earth, FRD body), the gimbal as
GIMBAL_DEVICE_ATTITUDE_STATUS (see :mod:`microinspect.sim.gimbal`). Ground truth (:class:`GroundTruth`) speaks W.

Failures. A contact between any drone geom and the scene (or the ground) ends the run: the observation has
``collision=True`` and ``terminated=True``, ``info["contacts"]`` names the geoms, and further ``step`` calls
raise :class:`SimError` until :meth:`SimEnv.reset`. Contacts are looked for after every control step, except while
the drone stays within :meth:`World.contact_clearance_m` of where that bound was taken (no contact is possible
there, so the run is the same).

Speed. The control loop reads MuJoCo's arrays into floats and calls the components' float paths
(``PositionController._update_floats``, ``GpsImuEstimator._step``); their arithmetic is the numpy version's,
operation for operation, so the numbers are the same to the bit (tests/test_sim_env.py compares the two).

Determinism: the same config and seed give the same run, bit for bit (one numpy Generator per noise source,
spawned from the seed; MuJoCo is deterministic on one machine).
"""

from __future__ import annotations

import math

import numpy as np

from microinspect.errors import InputError, SimError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import KinematicModel
from microinspect.geometry.transforms import RigidTransform, rot_y, rot_z
from microinspect.interfaces import NavFrame
from microinspect.sim.config import NAV_INTRINSICS, SimConfig, ins_intrinsics
from microinspect.sim.gimbal import GimbalCommand, GimbalParams, GimbalReport, GimbalServo, qmul
from microinspect.sim.observation import AttitudeReport, Command, Observation, StereoObservation
from microinspect.sim.truth import GroundTruth, TrueParameters
from microinspect.sim.world import F_R_B, RenderSettings, RigGeometry, ServoParams, World

#: Quaternions (w, x, y, z) of NED_R_W (half-turn about (1, 1, 0)/sqrt 2) and F_R_B (half-turn about x).
_Q_NED_W = (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0)
_Q_F_B = (0.0, 1.0, 0.0, 0.0)


def _ned_attitude(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of the FRD body in NED from MuJoCo's FLU-in-ENU quaternion (w, x, y, z).

    With R = W_R_F, ``NED_R_B = NED_R_W R F_R_B`` has entries (2,0) = -R20, (2,1) = R21, (2,2) = R22,
    (0,0) = R10, (1,0) = R00, so the ZYX angles follow without building the matrix.
    """
    w, x, y, z = q
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + w * z)
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    return math.atan2(r21, r22), math.asin(max(-1.0, min(1.0, r20))), math.atan2(r00, r10)


class SimEnv:
    """The simulated drone, gimbal and cameras in one scene (see the module docstring).

    Args:
        config: the run's configuration.
        scene: a scene object to use instead of ``config.scene`` (tests; e.g. :func:`world.probe_scene`).
        rig: the camera/gimbal placement (default :class:`RigGeometry`); the gimbal config's offsets replace
            its ``Gt_t_G`` and ``C_T_Gt``.
    """

    def __init__(self, config: SimConfig | None = None, *, scene=None, rig: RigGeometry | None = None):
        from microinspect.sim.control import PositionController
        from microinspect.sim.vehicle import QuadParams

        if config is None:
            config = SimConfig()
        if not isinstance(config, SimConfig):
            raise InputError(f"SimEnv needs a SimConfig, got {type(config).__name__}")
        self.config = config
        if scene is None:
            self.day_changes = None  # what changed on the scene's day (microinspect.sim.days), None on day 0
            if config.scene == "probe":
                from microinspect.sim.world import probe_scene

                scene = probe_scene()
            else:
                from microinspect.sim.scenes import build_scene

                scene = build_scene(config.scene, np.random.default_rng(config.scene_seed))
                if config.day:  # the same surface N days later (microinspect.sim.days)
                    from microinspect.sim.days import scene_on_day

                    scene, self.day_changes = scene_on_day(scene, config.scene_seed, config.day)
        gc = config.gimbal
        base = rig or RigGeometry()
        # The gimbal config's offsets, when set, replace the rig's (the config is what CLIs and YAML drive).
        Gt_t_G = np.array(gc.rotation_centre_offset_m) if any(gc.rotation_centre_offset_m) else base.Gt_t_G
        C_T_Gt = base.C_T_Gt
        if any(gc.mount_rotvec_deg) or any(gc.mount_offset_m):
            C_T_Gt = RigidTransform.from_rotvec(np.radians(gc.mount_rotvec_deg), gc.mount_offset_m)
        self.rig = RigGeometry(B_t_N=base.B_t_N, B_R_N=base.B_R_N, B_t_G=base.B_t_G, Gt_t_G=Gt_t_G, C_T_Gt=C_T_Gt)
        self.params = QuadParams()
        self.servo_params = ServoParams()
        self.gimbal_params = GimbalParams(
            mode=gc.mode, max_rate_rad_s=(math.radians(gc.max_rate_deg_s),) * 3,
            zero_offset_rad=tuple(math.radians(v) for v in gc.zero_offset_deg),
            roll_limit_rad=self.servo_params.roll_limit_rad, pitch_limits_rad=self.servo_params.pitch_limits_rad,
        )
        self.K_nav = NAV_INTRINSICS
        self.K_ins = ins_intrinsics(config.render.ins_hfov_deg)
        self.world = World(scene, self.params, self.rig, self.servo_params, self.K_nav, self.K_ins,
                           physics_dt_s=config.physics_dt_s, render=RenderSettings(shadows=config.render.shadows))
        self.scene = scene
        self.control_dt_s = config.control_dt_s
        step_s = config.step_s if config.step_s is not None else 1.0 / config.nav_rate_hz
        self.controls_per_step = max(1, int(round(step_s / self.control_dt_s)))
        self.step_s = self.controls_per_step * self.control_dt_s
        self._controller = PositionController(self.params, tilt_limit_deg=config.tilt_limit_deg,
                                              vel_limit_mps=config.vel_limit_mps)
        self._servo = GimbalServo(self.gimbal_params)
        self._nav_renderer = None
        self._ins_renderer = None
        self._ins_truth_renderer = None
        self._overview_renderer = None
        self._extra_renderers: dict = {}
        self._F_R_N = F_R_B @ self.rig.B_R_N
        self._reset_done = False

    # --- lifecycle --------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> Observation:
        """Start a run at the scene's stand-off waypoint, hovering, gimbal level ahead; returns the first frame.

        Args:
            seed: noise seed for this run (default ``config.seed``); the scene layout stays as built.
        """
        from microinspect.sim.disturbance import DisturbanceSchedule, ForceDisturbance, Wind
        from microinspect.sim.estimator import GpsImuEstimator

        cfg = self.config
        seed = cfg.seed if seed is None else seed
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise InputError(f"seed: expected a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        est_ss, wind_ss = np.random.SeedSequence(self.seed).spawn(2)
        start = np.asarray(self.scene.start_position_W, dtype=float)
        yaw = float(self.scene.start_yaw_rad)
        self._sp_pos = start.copy()
        self._sp_yaw = yaw
        self._servo.reset((0.0, math.radians(cfg.gimbal.initial_pitch_deg)))
        self._last_target = self._servo.update(0.0, 0.0, 0.0, np.zeros(3))
        self.world.reset_state(start, yaw, self._last_target)
        self._controller.reset()
        self._est = GpsImuEstimator(cfg.gps_noise_m, np.random.default_rng(est_ss), gps_rate_hz=cfg.gps_rate_hz,
                                    height_source=cfg.height_source)
        self._est.reset(start, np.zeros(3), t=0.0, settled=True, dt=self.control_dt_s)
        self._dist = DisturbanceSchedule(
            ForceDisturbance(tuple(d.force_N), d.frame, d.start_s, d.duration_s) for d in cfg.disturbances)
        self._wind = None
        if cfg.wind is not None:
            w = cfg.wind
            self._wind = Wind(w.mean_mps, w.gust_std_mps, w.correlation_time_s, np.random.default_rng(wind_ss),
                              drag_coeff=w.drag_coeff)
        self._k = 0  # control steps taken
        self._nav_seq = 0
        self._next_nav_k = 0
        self._terminated = False
        self._collided = False
        self._contacts: list = []
        self._last_nav = None
        self._last_nav_k = None
        self._last_depth_true = None
        self._last_seg = None
        self._reset_done = True
        self._wobble = _Welford()
        self._clear_ref = [0.0, 0.0, 0.0]
        self._clear2 = 0.0  # squared distance the drone may move from _clear_ref unchecked (0: check every step)
        self._clear_next_k = 0
        return self._observe(physics_steps=0)

    #: Below this clearance (m) the contact check runs every step and the bound is renewed only every
    #: ``_CLEAR_RETRY_STEPS`` control steps (renewing costs about as much as two checks).
    _CLEAR_MIN_M = 0.05
    _CLEAR_RETRY_STEPS = 12

    def _update_clearance(self, xp: list) -> None:
        c = self.world.contact_clearance_m(xp)
        if c > self._CLEAR_MIN_M:
            self._clear_ref = xp
            self._clear2 = c * c
        else:
            self._clear2 = 0.0
            self._clear_next_k = self._k + self._CLEAR_RETRY_STEPS

    def close(self) -> None:
        """Free the renderers (call from the thread that rendered)."""
        for r in (self._nav_renderer, self._ins_renderer, self._ins_truth_renderer, self._overview_renderer,
                  *self._extra_renderers.values()):
            if r is not None:
                r.close()
        self._extra_renderers = {}
        self._nav_renderer = self._ins_renderer = self._ins_truth_renderer = self._overview_renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def t_s(self) -> float:
        return self._k * self.control_dt_s

    # --- stepping ---------------------------------------------------------------------------------------------
    def step(self, command: Command | GimbalCommand | None = None) -> Observation:
        """Apply ``command`` and advance ``step_s`` seconds (see the module docstring)."""
        if not self._reset_done:
            raise SimError("call reset() before step()")
        if self._terminated:
            raise SimError(f"the run ended at t = {self.t_s:.3f} s (collision: {self._contacts[:2]}); call reset()")
        if isinstance(command, GimbalCommand):
            command = Command(gimbal=command)
        if command is not None and not isinstance(command, Command):
            raise InputError(f"step: expected a Command, a GimbalCommand or None, got {type(command).__name__}")
        w = self.world
        d = w.data
        a = w.qadr_free
        va = w.vadr_free
        if command is not None:
            if command.position_W is not None:
                p = np.asarray(command.position_W, dtype=float)
                if p.shape != (3,) or not np.all(np.isfinite(p)):
                    raise InputError(f"Command.position_W: expected 3 finite numbers (W, metres), got {command.position_W!r}")
                self._sp_pos = p
            if command.yaw_rad is not None:
                if not math.isfinite(command.yaw_rad):
                    raise InputError(f"Command.yaw_rad: expected a finite angle, got {command.yaw_rad!r}")
                self._sp_yaw = float(command.yaw_rad)
            if command.gimbal is not None:
                roll, pitch, _ = _ned_attitude(d.qpos[a + 3:a + 7].tolist())
                self._servo.command(command.gimbal, roll, pitch)
        mujoco = w._mujoco
        m = w.model
        dt = self.control_dt_s
        nsub = self.config.control_decimation
        ctrl_rotor = w.ctrl_rotor
        ctrl_gimbal = w.ctrl_gimbal
        qg = w.qadr_gimbal
        body = w.drone_body
        est, ctrl, servo = self._est, self._controller, self._servo
        ff = self.servo_params.kv_Nms_per_rad / self.servo_params.kp_Nm_per_rad / dt
        dist, wind = self._dist, self._wind
        sp, sp_yaw = self._sp_pos, self._sp_yaw
        have_dist = len(dist) > 0
        steps = 0
        qpos, qvel, ctrl_arr = d.qpos, d.qvel, d.ctrl
        q_view = qpos[a + 3:a + 7]
        qg0 = int(qg[0])
        sp_list = sp.tolist()
        r0, r1 = ctrl_rotor.start, ctrl_gimbal.start
        # The loop runs on plain floats read from MuJoCo's arrays (see the components' float paths); a state the
        # estimator would noise goes through vehicle_state as before.
        floats = est._state_floats() is not None
        xpos_drone = d.xpos[body]
        qp, qv = qpos.tolist(), qvel.tolist()
        for _ in range(self.controls_per_step):
            t = self._k * dt
            q = qp[a + 3:a + 7]
            if floats:
                x, y, z = est._xs
                est_pos, est_vel = [x[0], y[0], z[0]], [x[1], y[1], z[1]]
                qn = math.sqrt(float(q_view @ q_view))
                if not (qn > 1e-6 and math.isfinite(qn)):
                    raise InputError(f"VehicleState.quat_wxyz must be a non-zero finite quaternion, got {q!r}")
                f = ctrl._update_floats(est_pos, est_vel, [q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn],
                                        qv[va + 3:va + 6], sp_list, sp_yaw, dt)
            else:
                state = est.vehicle_state(q_view, qvel[va + 3:va + 6])
                f = ctrl._update_floats(state.pos_W.tolist(), state.vel_W.tolist(), state.quat_wxyz.tolist(),
                                        state.omega_B.tolist(), sp_list, sp_yaw, dt)
            ctrl_arr[r0:r0 + 4] = f
            roll, pitch, _ = _ned_attitude(q)
            target = servo.update(dt, roll, pitch, (qp[qg0],))
            # A position servo with damping lags a moving reference by kv/kp times its rate; leading the
            # setpoint by that much makes it a PD on the reference's position and velocity.
            last = self._last_target
            self._last_target = target
            ctrl_arr[r1:r1 + 3] = (target[0] + (target[0] - last[0]) * ff, target[1] + (target[1] - last[1]) * ff,
                                   target[2] + (target[2] - last[2]) * ff)
            if have_dist or wind is not None:
                F = np.zeros(3)
                if have_dist and dist.active(t, dt):
                    W_R_F = d.xmat[body].reshape(3, 3)
                    F += dist.force_W(t, W_R_F, W_R_F @ self._F_R_N, dt)
                if wind is not None:
                    wind.step(dt)
                    F += wind.force_W(qvel[va:va + 3])
                d.xfrc_applied[body, :3] = F
            vel0 = qv[va:va + 3]
            mujoco.mj_step(m, d, nsub)
            steps += nsub
            self._k += 1
            qp, qv = qpos.tolist(), qvel.tolist()
            vel1 = qv[va:va + 3]
            pos1 = qp[a:a + 3]
            acc = [(vel1[0] - vel0[0]) / dt, (vel1[1] - vel0[1]) / dt, (vel1[2] - vel0[2]) / dt]
            if not math.isfinite(pos1[0] + pos1[1] + pos1[2] + vel1[0] + vel1[1] + vel1[2]):
                raise InputError(f"the simulated state is not finite at t = {self._k * dt:.3f} s (the physics "
                                 "diverged): check the scene's and the vehicle's configuration")
            est._step(self._k * dt, dt, pos1, vel1, acc)
            self._wobble.add_floats(pos1)
            # Collision detection runs on the poses of the last physics step's kinematics (xpos, as before);
            # while the drone is provably clear of the scene it is skipped (World.contact_clearance_m).
            xp = xpos_drone.tolist()
            cr = self._clear_ref
            ex, ey, ez = xp[0] - cr[0], xp[1] - cr[1], xp[2] - cr[2]
            if ex * ex + ey * ey + ez * ez < self._clear2:
                continue
            contacts = w.check_contacts()
            if not contacts and self._k >= self._clear_next_k:
                self._update_clearance(xp)
            if contacts:
                self._contacts = contacts
                self._collided = True
                self._terminated = True
                break
        return self._observe(physics_steps=steps)

    def _observe(self, physics_steps: int) -> Observation:
        w = self.world
        d = w.data
        w._mujoco.mj_forward(w.model, d)
        t = self.t_s
        nav = None
        if self.config.render.nav and self._k >= self._next_nav_k and not self._collided:
            nav = self._render_nav(t)
            period = 1.0 / self.config.nav_rate_hz
            self._nav_seq += 1
            self._next_nav_k = int(math.ceil((self._nav_seq * period - 1e-9) / self.control_dt_s))
        info = {"steps": physics_steps}
        if self._collided:
            info["contacts"] = list(self._contacts)
        # The attitude and body rates once, for both reports.
        q_WF = d.qpos[w.qadr_free + 3:w.qadr_free + 7].tolist()
        rpy = _ned_attitude(q_WF)
        pqr = self._body_rates_frd().tolist()
        return Observation(t_s=t, nav=nav, gimbal=self._gimbal_report(t, rpy, pqr),
                           attitude=self._attitude(t, q_WF, rpy, pqr),
                           collision=self._collided, terminated=self._terminated, info=info)

    # --- reports ----------------------------------------------------------------------------------------------
    def _body_rates_frd(self) -> np.ndarray:
        w = self.world
        return F_R_B @ w.data.qvel[w.vadr_free + 3:w.vadr_free + 6]

    def _attitude(self, t: float, q_WF=None, rpy=None, pqr=None) -> AttitudeReport:
        w = self.world
        a = w.qadr_free
        if q_WF is None:
            q_WF = w.data.qpos[a + 3:a + 7].tolist()
        roll, pitch, yaw = _ned_attitude(q_WF) if rpy is None else rpy
        p, q, r = self._body_rates_frd().tolist() if pqr is None else pqr
        quat = qmul(qmul(_Q_NED_W, q_WF), _Q_F_B)
        if quat[0] < 0:
            quat = tuple(-v for v in quat)
        return AttitudeReport(t, int(round(t * 1000)), roll, pitch, yaw, p, q, r, tuple(float(v) for v in quat))

    def _gimbal_report(self, t: float, rpy=None, pqr=None) -> GimbalReport:
        w = self.world
        d = w.data
        roll, pitch, yaw = _ned_attitude(d.qpos[w.qadr_free + 3:w.qadr_free + 7].tolist()) if rpy is None else rpy
        p, q, r = self._body_rates_frd().tolist() if pqr is None else pqr
        cp = math.cos(pitch)
        yaw_rate = (q * math.sin(roll) + r * math.cos(roll)) / cp if abs(cp) > 1e-6 else 0.0
        # Angular velocity of G_t relative to V, in V: world rate -> NED -> V (Rz(yaw)^T), minus the heading rate.
        wx, wy, wz = d.cvel[w.gimbal_link_body, :3].tolist()
        nx, ny, nz = wy, wx, -wz  # NED_R_W
        cy, sy = math.cos(yaw), math.sin(yaw)
        omega_V = [cy * nx + sy * ny, -sy * nx + cy * ny, nz - yaw_rate]
        return self._servo.report(t, d.qpos[w.qadr_gimbal].tolist(), roll, pitch, omega_V, yaw, yaw_rate)

    # --- rendering --------------------------------------------------------------------------------------------
    def _renderer(self, which: str):
        from microinspect.sim.render import CameraRenderer

        w = self.world
        if which == "nav":
            if self._nav_renderer is None:
                self._nav_renderer = CameraRenderer(w.model, w.cam_nav, self.K_nav.width, self.K_nav.height)
            return self._nav_renderer
        if which == "ins_truth":  # no multisampling: a resolve would blend the id colours at edges
            if self._ins_truth_renderer is None:
                self._ins_truth_renderer = CameraRenderer(w.model, w.cam_ins, self.K_ins.width, self.K_ins.height)
            return self._ins_truth_renderer
        if which == "ins":
            if self._ins_renderer is None:
                self._ins_renderer = CameraRenderer(w.model, w.cam_ins, self.K_ins.width, self.K_ins.height,
                                                    samples=self.config.render.inspection_samples)
            return self._ins_renderer
        if self._overview_renderer is None:
            self._overview_renderer = CameraRenderer(w.model, w.cam_overview, 640, 480, show_groups=(0, 1, 2, 3),
                                                     samples=4)
        return self._overview_renderer

    def _render_nav(self, t: float) -> NavFrame:
        r = self._renderer("nav")
        rgb, depth_true = r.render(self.world.data, rgb=True, depth=True)
        depth = depth_true.copy()
        rc = self.config.render
        depth[depth > rc.max_depth_m] = np.inf
        depth[depth < rc.min_depth_m] = np.nan
        self._last_depth_true = depth_true
        self._last_seg = r.segmentation(self.world.data) if rc.segmentation else None
        self._last_nav_k = self._k
        frame = NavFrame(rgb=rgb, depth_m=depth, stamp_s=t, seq=self._nav_seq)
        self._last_nav = frame
        return frame

    def set_inspection_hfov(self, hfov_deg: float) -> Intrinsics:
        """Zoom the inspection camera to ``hfov_deg`` (horizontal field of view, degrees); returns the new K_ins.

        The resolution stays 1280 x 720 and the principal point centred; only the focal length changes, as with
        a zoom lens. Ground truth, ``true_model()`` and the renders use the new intrinsics from now on.
        """
        from microinspect.sim.world import fovy_deg

        K = ins_intrinsics(hfov_deg)
        self.K_ins = K
        self.world.model.cam_fovy[self.world.cam_ins] = fovy_deg(K)
        # The renderers cache their ray directions (sky painting) for the field of view they were made with.
        for r in (self._ins_renderer, self._ins_truth_renderer):
            if r is not None:
                r.close()
        self._ins_renderer = self._ins_truth_renderer = None
        for key in [k for k in self._extra_renderers if k[0] == "ins_depth"]:
            self._extra_renderers.pop(key).close()
        return K

    def render_inspection(self) -> np.ndarray:
        """The inspection camera's view now: (720, 1280, 3) uint8 RGB (tens of milliseconds: call on capture)."""
        self._require_reset()
        return self._renderer("ins").render(self.world.data)[0]

    def render_inspection_truth(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of the inspection view now: depth (720, 1280) float32 metres along I's axis (+inf: no
        hit) and geom ids (720, 1280) int32 (-1: none). For coverage evaluation, not for the pipeline."""
        self._require_reset()
        r = self._renderer("ins_truth")
        return r.render(self.world.data, rgb=False, depth=True)[1], r.segmentation(self.world.data)

    def render_inspection_depth(self, scale: float = 0.25) -> tuple[np.ndarray, Intrinsics]:
        """First-surface depth of the inspection view now at a reduced resolution, for occlusion tests.

        Args:
            scale: resolution factor; ``1280 * scale`` and ``720 * scale`` must be whole (0.25: 320 x 180).

        Returns:
            depth (h, w) float32 metres along I's optical axis (+inf: no hit) and its intrinsics, exactly
            ``K_ins.scaled(scale)`` (same frustum, pixel-centre convention kept).
        """
        self._require_reset()
        from microinspect.sim.render import CameraRenderer

        w_px, h_px = self.K_ins.width * scale, self.K_ins.height * scale
        if not (0 < scale <= 1 and abs(w_px - round(w_px)) < 1e-9 and abs(h_px - round(h_px)) < 1e-9):
            raise InputError(f"scale: expected 0 < scale <= 1 giving whole pixels (0.25, 0.5, 1), got {scale}")
        key = ("ins_depth", int(round(w_px)), int(round(h_px)))
        r = self._extra_renderers.get(key)
        if r is None:
            w = self.world
            r = CameraRenderer(w.model, w.cam_ins, key[1], key[2])
            self._extra_renderers[key] = r
        return r.render(self.world.data, rgb=False, depth=True)[1], self.K_ins.scaled(scale)

    def render_nav_truth(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of the navigation view now (whether or not a frame is due): depth (480, 640) float32
        metres along N's axis (+inf: no hit, no range limits) and geom ids (480, 640) int32 (-1: none)."""
        self._require_reset()
        r = self._renderer("nav")
        return r.render(self.world.data, rgb=False, depth=True)[1], r.segmentation(self.world.data)

    def render_stereo(self, *, segmentation: bool = False) -> StereoObservation:
        """The stereo navigation camera's pair now (two 672x376 renders; on request only, never per step).

        Args:
            segmentation: also render the left eye's geom ids (ground truth, for evaluation).
        """
        self._require_reset()
        from microinspect.sim.render import CameraRenderer
        from microinspect.sim.world import STEREO_BASELINE_M, STEREO_INTRINSICS

        K = STEREO_INTRINSICS
        w = self.world
        eyes = []
        for key, cam in ((("stereo", "left"), w.cam_stereo_left), (("stereo", "right"), w.cam_stereo_right)):
            r = self._extra_renderers.get(key)
            if r is None:
                r = CameraRenderer(w.model, cam, K.width, K.height)
                self._extra_renderers[key] = r
            eyes.append(r)
        left_rgb, depth = eyes[0].render(w.data, rgb=True, depth=True)
        right_rgb = eyes[1].render(w.data, rgb=True)[0]
        seg = eyes[0].segmentation(w.data) if segmentation else None
        return StereoObservation(left_rgb=left_rgb, right_rgb=right_rgb, depth_left_m=depth, K=K,
                                 baseline_m=STEREO_BASELINE_M, stamp_s=self.t_s, segmentation_left=seg)

    def stereo_calibration(self):
        """The exact calibration of the stereo navigation camera (zero distortion, parallel eyes):
        a :class:`microinspect.perception.stereo_calibration.StereoCalibration` with ``p_right = p_left - (B, 0, 0)``."""
        from microinspect.perception.stereo_calibration import StereoCalibration
        from microinspect.sim.world import STEREO_BASELINE_M, STEREO_INTRINSICS

        K = STEREO_INTRINSICS
        return StereoCalibration(K, K, np.eye(3), np.array([-STEREO_BASELINE_M, 0.0, 0.0]), (K.width, K.height),
                                 source="simulator stereo camera")

    def masks(self, geom_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target-surface mask (H, W) bool and micro-target index (H, W) int32 (-1: none) of a geom-id image."""
        ids = np.asarray(geom_ids)
        valid = ids >= 0
        target = np.zeros(ids.shape, dtype=bool)
        target[valid] = self.world.target_geom[ids[valid]]
        micro = np.full(ids.shape, -1, dtype=np.int32)
        micro[valid] = self.world.micro_index[ids[valid]]
        return target, micro

    def render_overview(self) -> np.ndarray:
        """A third-person view of the drone at the target (640x480 RGB, drone geoms drawn), for contact sheets."""
        self._require_reset()
        return self._renderer("overview").render(self.world.data)[0]

    def _require_reset(self):
        if not self._reset_done:
            raise SimError("call reset() first")

    # --- ground truth -----------------------------------------------------------------------------------------
    def ground_truth(self, *, segmentation: bool = True) -> GroundTruth:
        """True poses, gimbal, estimator error, last nav frame's depth and segmentation (kept apart from obs).

        Segmentation is rendered with every frame when ``render.segmentation`` is set; otherwise it is rendered
        here on request (once per frame, then cached), which is possible only while the state is still that of
        the last frame (no step since); otherwise, or with ``segmentation=False``, it is None unless rendered.
        """
        self._require_reset()
        w = self.world
        d = w.data
        seg = self._last_seg
        if seg is None and segmentation and self._last_nav is not None and self._last_nav_k == self._k:
            seg = self._renderer("nav").segmentation(d)
            self._last_seg = seg
        target = micro = None
        if seg is not None:
            target, micro = self.masks(seg)
        W_T_G = w.W_T_G()
        W_T_Gt = w.W_T_Gt()
        a, va = w.qadr_free, w.vadr_free
        pos = d.qpos[a:a + 3].copy()
        q = w.gimbal_joint_angles()
        return GroundTruth(
            t_s=self.t_s, W_T_B=w.W_T_B(), W_T_N=w.W_T_camera(w.cam_nav), W_T_G=W_T_G, W_T_Gt=W_T_Gt,
            W_T_I=w.W_T_camera(w.cam_ins), G_R_Gt=W_T_G.R.T @ W_T_Gt.R, joint_angles_rad=q,
            reported_joint_angles_rad=self._servo.believed_angles(q), pos_W=pos, vel_W=d.qvel[va:va + 3].copy(),
            est_pos_W=self._est.pos_W, est_vel_W=self._est.vel_W, est_error_W=self._est.pos_W - pos,
            setpoint_pos_W=self._sp_pos.copy(),
            nav_stamp_s=None if self._last_nav is None else self._last_nav.stamp_s,
            nav_depth_m=self._last_depth_true, nav_segmentation=seg, nav_target_mask=target, nav_micro_ids=micro,
            scene=self.scene, collided=self._collided,
        )

    def estimator_stats(self) -> dict:
        """The estimator's error spread since reset (sim/estimator.py) plus the true position wobble about its
        mean: ``wobble_std_m`` [x, y, z] and ``wobble_rms_m`` (3-D), the figures that make runs comparable."""
        self._require_reset()
        s = dict(self._est.stats())
        std = self._wobble.std()
        s["wobble_std_m"] = std.tolist()
        s["wobble_rms_m"] = float(np.sqrt((std ** 2).sum()))
        s["max_offset_from_setpoint_m"] = float(self._wobble.max_dist(self._sp_pos))
        return s

    # --- calibration truth ------------------------------------------------------------------------------------
    def true_parameters(self) -> TrueParameters:
        """Everything raw: intrinsics, mounting, gimbal zero-offsets, offsets, limits, servo and time steps."""
        gp = self.gimbal_params
        notes = []
        if gp.zero_offset_rad[1] != 0.0:
            notes.append("roll zero-offset cannot be folded into the kinematic model; true_model() ignores it")
        return TrueParameters(
            K_nav=self.K_nav, K_ins=self.K_ins, B_T_N=self.rig.B_T_N, B_t_G=self.rig.B_t_G.copy(),
            G_T_N=self.rig.G_T_N, Gt_t_G=self.rig.Gt_t_G.copy(), C_T_Gt=self.rig.C_T_Gt,
            zero_offset_rad=gp.zero_offset_rad, gimbal_mode=gp.mode, max_rate_rad_s=gp.max_rate_rad_s,
            roll_limit_rad=gp.roll_limit_rad, pitch_limits_rad=gp.pitch_limits_rad, servo=self.servo_params,
            physics_dt_s=self.config.physics_dt_s, control_dt_s=self.control_dt_s, notes=tuple(notes),
        )

    def true_model(self, *, fold_zero_offsets: bool = True, zero_offset_rad=None) -> KinematicModel:
        """The true kinematic model for *reported* gimbal angles (what a perfect calibration would find).

        The gimbal sits at ``Rz(b_yaw) G_R_Gt_reported Ry(b_pitch)`` (yaw outermost, pitch innermost), so the
        zero-offsets fold exactly (geometry/kinematics.py): ``G_T_N <- Rz(b_yaw)^T G_T_N`` (rotation and
        translation), ``C_R_Gt <- C_R_Gt Ry(b_pitch)^T`` and ``Gt_t_G <- Ry(b_pitch) Gt_t_G``. With
        ``fold_zero_offsets=False`` the model is the raw geometry (for true joint angles). ``zero_offset_rad``
        (yaw, roll, pitch) folds these offsets instead of the gimbal's (the calibration of an earlier power cycle,
        before the zero reference drifted).
        """
        base = self.rig.kinematic_model(self.K_nav, self.K_ins)
        if not fold_zero_offsets:
            return base
        by, _, bp = self.gimbal_params.zero_offset_rad if zero_offset_rad is None else zero_offset_rad
        Rz_b = RigidTransform(rot_z(by))
        G_T_N = Rz_b.inverse() @ base.G_T_N
        C_T_Gt = RigidTransform(base.C_T_Gt.R @ rot_y(bp).T, base.C_T_Gt.t)
        return KinematicModel(base.K_nav, base.K_ins, G_T_N, rot_y(bp) @ base.Gt_t_G, C_T_Gt)

    def pointing_angles(self, p_W, *, reported: bool = True) -> GimbalCommand:
        """Body-relative pan/tilt that put the world point ``p_W`` (3,) on the inspection principal point now,
        with the true model (exact solver with offsets); for scripted views and tests."""
        from microinspect.geometry.pointing import point_at

        p = np.asarray(p_W, dtype=float)
        gt = self.ground_truth(segmentation=False)
        model = self.true_model(fold_zero_offsets=reported)
        p_N = gt.W_T_N.inverse() @ p
        if p_N[2] <= 0:
            raise InputError(f"point {p.tolist()} is behind the navigation camera")
        uv = self.K_nav.project(p_N)
        ang = point_at(model, uv, float(p_N[2]))
        return GimbalCommand.body(ang.pan_rad, ang.tilt_rad)


class _Welford:
    """Running mean/variance of positions (3,) (Welford, on floats: it runs every control step) and a sparse
    sample of them for the largest distance from a point (wobble figures)."""

    def __init__(self):
        self.n = 0
        self.mean = [0.0, 0.0, 0.0]
        self.m2 = [0.0, 0.0, 0.0]
        self._pts: list = []

    def add(self, p) -> None:
        self.add_floats(p.tolist())

    def add_floats(self, x: list) -> None:
        self.n += 1
        n = self.n
        mean, m2 = self.mean, self.m2
        for i in range(3):
            delta = x[i] - mean[i]
            mean[i] += delta / n
            m2[i] += delta * (x[i] - mean[i])
        if n % 12 == 0:
            self._pts.append(x)

    def std(self) -> np.ndarray:
        return np.sqrt(np.array(self.m2) / max(self.n - 1, 1))

    def max_dist(self, c) -> float:
        if not self._pts:
            return 0.0
        return float(np.max(np.linalg.norm(np.array(self._pts) - c, axis=1)))


__all__ = ["SimEnv"]
