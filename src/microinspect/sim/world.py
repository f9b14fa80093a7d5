"""The MJCF world builder: one scene, the X500-like drone, its gimbal, both cameras, the ground and the lights.

Frames (agreed across ``microinspect.sim``; every conversion below is explicit and tested):

* **W**: MuJoCo's world, x east, y north, z **up** (ENU, as Gazebo and ROS use it), z = 0 on the ground.
  MAVLink's earth frame is NED: ``p_NED = NED_R_W @ p_W`` with :data:`NED_R_W`.
* **F**: the drone body as MuJoCo holds it: FLU (x forward, y left, z up), origin at the centre of mass.
  ARCHITECTURE.md's body frame **B** is PX4's FRD: ``F_R_B = diag(1, -1, -1)`` (:data:`F_R_B`).
* **G**: the gimbal base, FRD, at the rotation centre, aligned with B (``G_R_B`` = identity).
* **G_t**: the gimbal's innermost (pitch) link. The mechanism is yaw (about z_G, positive right) -> roll (about
  the new x) -> pitch (about the new y, positive up), so ``G_R_Gt = Rz(yaw) Rx(roll) Ry(pitch)``; with roll 0
  this is :func:`microinspect.geometry.transforms.gimbal_rotation` (pan = yaw, tilt = pitch).
* **C**: the inspection camera body, ``C_T_Gt`` (mounting misalignment) from G_t, whose origin sits at
  ``-Gt_t_G`` in G_t when the rotation-centre offset ``Gt_t_G`` is set (the paper's induced translation).
* **N**, **I**: optical frames, OpenCV (x right, y down, z forward). A MuJoCo camera looks along its -z with y
  up, so ``X_R_mjcam = X_R_N @ diag(1, -1, -1)`` (:data:`N_R_MJCAM`) for either camera.

Names: every element this module writes starts with ``drone_``, ``gimbal_``, ``cam_`` or ``world_``; the scenes
prefix theirs with the scene name. Drone geoms are in group 3, which the sensor cameras do not draw (the
navigation camera would otherwise see the propeller tips at the edge of its 120 deg view); the overview camera
of the contact sheet draws them.

Contacts: drone geoms have ``contype=2 conaffinity=1`` so they collide with the scene (default ``contype=1``) and
the ground but never with each other. A contact ends a run, so contact *forces* are never needed: the physics
steps with contacts disabled (collision detection against hundreds of static scene geoms would be a third of a
step) and :meth:`World.check_contacts` runs the detection once per control period (8 ms: at 1 m/s the drone
moves 8 mm, less than the thinnest drone part plus scene part it could pass through).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from microinspect.errors import InputError, SimError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import I_R_C, KinematicModel
from microinspect.geometry.transforms import RigidTransform
from microinspect.sim.vehicle import QuadParams, actuator_gear

#: MuJoCo camera frame (x right, y up, looking along -z) to the OpenCV optical frame: ``N_R_mjcam``.
N_R_MJCAM = np.diag([1.0, -1.0, -1.0])
#: FRD body B to MuJoCo's FLU body F: ``F_R_B`` (its own inverse).
F_R_B = np.diag([1.0, -1.0, -1.0])
#: The world W (ENU, z up) to MAVLink's NED earth frame: ``p_NED = NED_R_W @ p_W``.
NED_R_W = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
for _a in (N_R_MJCAM, F_R_B, NED_R_W):
    _a.setflags(write=False)

#: Geom group of the drone's own geoms (not drawn by the sensor cameras).
GROUP_DRONE = 3

GIMBAL_JOINTS = ("gimbal_yaw", "gimbal_roll", "gimbal_pitch")
ROTOR_SITES = tuple(f"drone_rotor{i}" for i in range(4))
NAV_CAMERA = "cam_nav"
INS_CAMERA = "cam_ins"
OVERVIEW_CAMERA = "cam_overview"
#: The stereo navigation camera (a ZED 2 at VGA): left eye at the RGB-D navigation camera's optical centre and
#: orientation, right eye STEREO_BASELINE_M along N's +x (to the right). Drawn only when SimEnv.render_stereo asks.
STEREO_LEFT_CAMERA = "cam_stereo_left"
STEREO_RIGHT_CAMERA = "cam_stereo_right"
STEREO_BASELINE_M = 0.12
#: Per eye: 672x376 with the real ZED 2's VGA focal length 263.29 px (reference facts; HFOV 103.8 deg, the
#: 110 deg of ZED's data sheet is the sensor's full width), square pixels, centred principal point.
STEREO_INTRINSICS = Intrinsics(263.29, 263.29, 335.5, 187.5, 672, 376)
DRONE_BODY = "drone"
GIMBAL_LINK_BODY = "gimbal_pitch_link"


def _fmt(x) -> str:
    vals = np.atleast_1d(np.asarray(x, dtype=float)).reshape(-1)
    out = []
    for v in vals:
        s = f"{v:.9g}"
        out.append("0" if s in ("-0", "0") else s)
    return " ".join(out)


def _quat(R) -> str:
    q = RigidTransform(np.asarray(R, dtype=float)).quat_wxyz
    return _fmt(q if q[0] >= 0 else -q)


def _vec3(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name}: expected 3 finite numbers, got {x!r}")
    return a


@dataclass(frozen=True, eq=False)
class RigGeometry:
    """Where the cameras and the gimbal sit on the drone (the true geometry the calibration should recover).

    Attributes:
        B_t_N: (3,) navigation camera optical centre in the FRD body frame B, metres.
        B_R_N: (3, 3) navigation optical frame to B; the default looks straight ahead (``I_R_C.T``: z_N = x_B).
        B_t_G: (3,) gimbal rotation centre in B, metres (below and ahead of the centre of mass).
        Gt_t_G: (3,) the induced translation of a gimbal that does not turn about its centre (kinematics.py).
        C_T_Gt: the inspection camera's mounting misalignment (identity when ideal).
    """

    B_t_N: np.ndarray = field(default_factory=lambda: np.array([0.16, 0.0, -0.03]))
    B_R_N: np.ndarray = field(default_factory=lambda: I_R_C.T.copy())
    B_t_G: np.ndarray = field(default_factory=lambda: np.array([0.10, 0.0, 0.10]))
    Gt_t_G: np.ndarray = field(default_factory=lambda: np.zeros(3))
    C_T_Gt: RigidTransform = field(default_factory=RigidTransform)

    def __post_init__(self):
        for name in ("B_t_N", "B_t_G", "Gt_t_G"):
            a = _vec3(getattr(self, name), name)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        R = RigidTransform(self.B_R_N).R  # validates orthonormality
        object.__setattr__(self, "B_R_N", R)
        if not isinstance(self.C_T_Gt, RigidTransform):
            raise InputError(f"C_T_Gt: expected a RigidTransform, got {type(self.C_T_Gt).__name__}")
        if np.linalg.norm(self.Gt_t_G) > 0.1 or np.linalg.norm(self.C_T_Gt.t) > 0.1:
            raise InputError("Gt_t_G and C_T_Gt.t are small mechanical offsets: expected at most 0.1 m each")

    @property
    def B_T_N(self) -> RigidTransform:
        return RigidTransform(self.B_R_N, self.B_t_N)

    @property
    def G_T_N(self) -> RigidTransform:
        """The true extrinsic G_T_N (G is aligned with B, at the rotation centre)."""
        return RigidTransform(self.B_R_N, self.B_t_N - self.B_t_G)

    def kinematic_model(self, K_nav: Intrinsics, K_ins: Intrinsics) -> KinematicModel:
        """The kinematic model of this geometry with no zero-offsets (see ``SimEnv.true_model`` for the folds)."""
        return KinematicModel(K_nav, K_ins, self.G_T_N, self.Gt_t_G, self.C_T_Gt)


@dataclass(frozen=True)
class ServoParams:
    """The gimbal's mechanical and servo parameters (one value for all three joints unless noted).

    Attributes:
        link_mass_kg: (yaw, roll, pitch+camera) link masses; their centres of mass sit on the rotation centre
            (a balanced gimbal), so gravity does not load the servos.
        link_inertia_kgm2: diagonal inertia of each link about its centre.
        armature_kgm2: reflected rotor inertia on each joint (a tiny-inertia servo diverges without it).
        kp_Nm_per_rad, kv_Nms_per_rad: MuJoCo position-actuator gains (PD about the moving reference).
        max_torque_Nm: actuator torque limit.
        roll_limit_rad, pitch_limits_rad: joint limits (pitch -135..45 deg); yaw is unlimited.
    """

    link_mass_kg: tuple[float, float, float] = (0.08, 0.08, 0.20)
    link_inertia_kgm2: tuple[float, float, float] = (1.5e-4, 1.5e-4, 2.5e-4)
    armature_kgm2: float = 2e-3
    kp_Nm_per_rad: float = 3.0
    kv_Nms_per_rad: float = 0.15
    max_torque_Nm: float = 2.0
    roll_limit_rad: float = math.radians(45.0)
    pitch_limits_rad: tuple[float, float] = (math.radians(-135.0), math.radians(45.0))

    def __post_init__(self):
        if len(self.link_mass_kg) != 3 or min(self.link_mass_kg) <= 0:
            raise InputError(f"link_mass_kg: expected three positive masses, got {self.link_mass_kg}")
        if len(self.link_inertia_kgm2) != 3 or min(self.link_inertia_kgm2) <= 0:
            raise InputError(f"link_inertia_kgm2: expected three positive values, got {self.link_inertia_kgm2}")
        for name in ("armature_kgm2", "kp_Nm_per_rad", "kv_Nms_per_rad", "max_torque_Nm", "roll_limit_rad"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name}: expected > 0, got {getattr(self, name)}")
        lo, hi = self.pitch_limits_rad
        if not lo < 0 < hi:
            raise InputError(f"pitch_limits_rad: expected lo < 0 < hi, got {self.pitch_limits_rad}")

    @property
    def total_mass_kg(self) -> float:
        return float(sum(self.link_mass_kg))


@dataclass(frozen=True)
class RenderSettings:
    """What the MJCF needs to know about rendering.

    Attributes:
        near_m, far_m: clipping planes (the depth camera's range 0.2-19 m must lie inside).
        shadows: cast shadows from the sun (about 3x the cost on a software renderer).
    """

    near_m: float = 0.05
    far_m: float = 60.0
    shadows: bool = False

    def __post_init__(self):
        if not 0 < self.near_m < 0.2 or not self.far_m > 19.0:
            raise InputError(
                f"clipping planes must not clip 0.2-19 m: expected near < 0.2 m and far > 19 m, "
                f"got near {self.near_m} m, far {self.far_m} m"
            )


def fovy_deg(K: Intrinsics) -> float:
    """MuJoCo's vertical field of view (degrees) for square-pixel intrinsics with a centred principal point.

    A symmetric OpenGL frustum of height H pixels and vertical angle fovy has ``fy = (H / 2) / tan(fovy / 2)``
    and its principal point at the image centre, ((W-1)/2, (H-1)/2) in OpenCV's pixel-centre convention.

    Raises:
        InputError: the intrinsics cannot be rendered by a symmetric square-pixel frustum.
    """
    if abs(K.fx - K.fy) > 1e-9 * K.fx:
        raise InputError(f"MuJoCo renders square pixels: expected fx == fy, got {K.fx} and {K.fy}")
    if abs(K.cx - (K.width - 1) / 2.0) > 1e-9 or abs(K.cy - (K.height - 1) / 2.0) > 1e-9:
        raise InputError(
            f"MuJoCo renders a centred principal point: expected ({(K.width - 1) / 2}, {(K.height - 1) / 2}), "
            f"got ({K.cx}, {K.cy})"
        )
    return math.degrees(2.0 * math.atan((K.height / 2.0) / K.fy))


def _stereo_camera_xml(F_t_N: np.ndarray, F_R_N: np.ndarray) -> list[str]:
    """The two eyes of the stereo navigation camera (MJCF camera elements in the drone body F)."""
    K = STEREO_INTRINSICS
    quat = _quat(F_R_N @ N_R_MJCAM)
    out = []
    for name, x_N in ((STEREO_LEFT_CAMERA, 0.0), (STEREO_RIGHT_CAMERA, STEREO_BASELINE_M)):
        pos = F_t_N + F_R_N @ np.array([x_N, 0.0, 0.0])
        out.append(f'  <camera name="{name}" pos="{_fmt(pos)}" quat="{quat}" fovy="{_fmt(fovy_deg(K))}" '
                   f'resolution="{K.width} {K.height}"/>')
    return out


def _drone_xml(params: QuadParams, rig: RigGeometry, servo: ServoParams, K_nav: Intrinsics, K_ins: Intrinsics,
               start_pos_W, start_yaw_rad: float) -> tuple[str, str]:
    """The drone body (worldbody XML) and its actuators (actuator XML)."""
    m_gimbal = servo.total_mass_kg
    m_main = params.mass_kg - m_gimbal
    if m_main <= 0.5:
        raise InputError(f"the gimbal ({m_gimbal} kg) leaves too little of the {params.mass_kg} kg vehicle mass")
    # Place the airframe's centre of mass so that the vehicle's (airframe + balanced gimbal) is at the body
    # origin: the controller assumes its thrust and torques act about the origin.
    F_t_G = F_R_B @ rig.B_t_G
    com_main_F = -m_gimbal * F_t_G / m_main
    # Inertia: the airframe gets QuadParams' inertia about its own centre; the gimbal adds ~0.004-0.007 kg m^2
    # about the vehicle's. The controller, tuned on QuadParams, sees a plant 10-30 % heavier in roll and pitch,
    # as a real tune does. (Subtracting the gimbal's share instead breaks the triangle inequality in yaw.)
    I_main_diag = np.asarray(params.inertia_diag_kgm2, dtype=float)

    drone_geom = f'contype="2" conaffinity="1" group="{GROUP_DRONE}"'
    rotors = params.rotor_positions_B  # FLU (vehicle.py's B is MuJoCo's F)
    prop_r = min(0.127, 0.9 * params.arm_m * math.sin(math.pi / 4))
    lines = []
    yaw_q = np.array([math.cos(start_yaw_rad / 2), 0.0, 0.0, math.sin(start_yaw_rad / 2)])
    lines.append(f'<body name="{DRONE_BODY}" pos="{_fmt(start_pos_W)}" quat="{_fmt(yaw_q)}">')
    lines.append('  <freejoint name="drone_free"/>')
    lines.append(f'  <inertial pos="{_fmt(com_main_F)}" mass="{_fmt(m_main)}" diaginertia="{_fmt(I_main_diag)}"/>')
    lines.append(f'  <geom name="drone_hull" type="box" size="0.09 0.07 0.04" rgba="0.15 0.15 0.17 1" '
                 f'mass="0" {drone_geom}/>')
    for i, p in enumerate(rotors):
        lines.append(f'  <geom name="drone_arm{i}" type="capsule" fromto="0 0 0 {_fmt(p[:2])} 0" size="0.012" '
                     f'rgba="0.2 0.2 0.2 1" mass="0" {drone_geom}/>')
        lines.append(f'  <geom name="drone_prop{i}" type="cylinder" pos="{_fmt(p + [0, 0, 0.03])}" '
                     f'size="{_fmt(prop_r)} 0.006" rgba="{"0.8 0.3 0.2 0.6" if i in (0, 2) else "0.3 0.3 0.3 0.6"}" '
                     f'mass="0" {drone_geom}/>')
        lines.append(f'  <site name="{ROTOR_SITES[i]}" pos="{_fmt(p)}"/>')
    for i, y in enumerate((0.12, -0.12)):
        lines.append(f'  <geom name="drone_leg{i}" type="capsule" fromto="-0.05 {y} -0.04 -0.05 {y} -0.17" '
                     f'size="0.008" rgba="0.2 0.2 0.2 1" mass="0" {drone_geom}/>')
    # Navigation camera (body-fixed).
    F_R_mjnav = F_R_B @ rig.B_R_N @ N_R_MJCAM
    F_t_N = F_R_B @ rig.B_t_N
    lines.append(f'  <geom name="drone_navcam" type="box" pos="{_fmt(F_t_N - F_R_B @ rig.B_R_N @ [0, 0, 0.015])}" '
                 f'size="0.015 0.06 0.015" rgba="0.05 0.05 0.05 1" mass="0" {drone_geom}/>')
    lines.append(f'  <camera name="{NAV_CAMERA}" pos="{_fmt(F_t_N)}" quat="{_quat(F_R_mjnav)}" '
                 f'fovy="{_fmt(fovy_deg(K_nav))}" resolution="{K_nav.width} {K_nav.height}"/>')
    lines.extend(_stereo_camera_xml(F_t_N, F_R_B @ rig.B_R_N))
    # Gimbal: base frame G (FRD) at the rotation centre; yaw -> roll -> pitch links; camera body C on the pitch
    # link; the MuJoCo inspection camera in C.
    j = f'armature="{_fmt(servo.armature_kgm2)}" damping="0"'
    mg = servo.link_mass_kg
    ig = servo.link_inertia_kgm2
    lines.append(f'  <body name="gimbal_base" pos="{_fmt(F_t_G)}" quat="{_quat(F_R_B)}">')
    lines.append(f'    <geom name="gimbal_mount" type="cylinder" pos="0 0 -0.03" size="0.02 0.01" rgba="0.3 0.3 0.3 1" '
                 f'mass="0" {drone_geom}/>')
    lines.append('    <body name="gimbal_yaw_link">')
    lines.append(f'      <joint name="gimbal_yaw" type="hinge" axis="0 0 1" limited="false" {j}/>')
    lines.append(f'      <inertial pos="0 0 0" mass="{_fmt(mg[0])}" diaginertia="{_fmt([ig[0]] * 3)}"/>')
    lines.append(f'      <geom name="gimbal_yaw_arm" type="capsule" fromto="0 0 -0.02 0 0.03 0" size="0.006" '
                 f'rgba="0.25 0.25 0.25 1" mass="0" {drone_geom}/>')
    lines.append('      <body name="gimbal_roll_link">')
    lines.append(f'        <joint name="gimbal_roll" type="hinge" axis="1 0 0" range="{_fmt([-servo.roll_limit_rad, servo.roll_limit_rad])}" {j}/>')
    lines.append(f'        <inertial pos="0 0 0" mass="{_fmt(mg[1])}" diaginertia="{_fmt([ig[1]] * 3)}"/>')
    lines.append(f'        <body name="{GIMBAL_LINK_BODY}">')
    lines.append(f'          <joint name="gimbal_pitch" type="hinge" axis="0 1 0" range="{_fmt(servo.pitch_limits_rad)}" {j}/>')
    lines.append(f'          <inertial pos="0 0 0" mass="{_fmt(mg[2])}" diaginertia="{_fmt([ig[2]] * 3)}"/>')
    # C in the pitch link (= G_t): Gt_T_C = C_T_Gt^-1, then shifted so that p_Gt = Gt_R_G p_G + Gt_t_G holds.
    Gt_T_C = RigidTransform(np.eye(3), -rig.Gt_t_G) @ rig.C_T_Gt.inverse()
    lines.append(f'          <body name="gimbal_camera" pos="{_fmt(Gt_T_C.t)}" quat="{_quat(Gt_T_C.R)}">')
    lines.append(f'            <geom name="gimbal_camera_box" type="box" pos="-0.02 0 0" size="0.035 0.03 0.03" '
                 f'rgba="0.1 0.1 0.12 1" mass="0" {drone_geom}/>')
    C_R_mjins = I_R_C.T @ N_R_MJCAM
    lines.append(f'            <camera name="{INS_CAMERA}" pos="0 0 0" quat="{_quat(C_R_mjins)}" '
                 f'fovy="{_fmt(fovy_deg(K_ins))}" resolution="{K_ins.width} {K_ins.height}"/>')
    lines.append('          </body>')
    lines.append('        </body>')
    lines.append('      </body>')
    lines.append('    </body>')
    lines.append('  </body>')
    lines.append('</body>')

    gear = actuator_gear(params)
    tau = params.motor_time_constant_s
    dyn = f'dyntype="filter" dynprm="{_fmt(tau)}"' if tau > 0 else ""
    act = []
    for i in range(4):
        act.append(f'<general name="drone_motor{i}" site="{ROTOR_SITES[i]}" gear="{_fmt(gear[i])}" {dyn} '
                   f'ctrlrange="{_fmt([params.min_rotor_thrust_N, params.max_rotor_thrust_N])}" ctrllimited="true"/>')
    for name in GIMBAL_JOINTS:
        act.append(f'<position name="{name}_servo" joint="{name}" kp="{_fmt(servo.kp_Nm_per_rad)}" '
                   f'kv="{_fmt(servo.kv_Nms_per_rad)}" forcerange="{_fmt([-servo.max_torque_Nm, servo.max_torque_Nm])}" '
                   f'forcelimited="true"/>')
    return "\n".join(lines), "\n".join(act)


def build_mjcf(scene, params: QuadParams, rig: RigGeometry, servo: ServoParams, K_nav: Intrinsics,
               K_ins: Intrinsics, *, physics_dt_s: float = 0.002, render: RenderSettings = RenderSettings()) -> str:
    """The MJCF document of the world: scene + ground + lights + drone (at the scene's start pose).

    Args:
        scene: a :class:`microinspect.sim.scenes.Scene` (or anything with its attributes).
        params: the vehicle (mass, inertia, rotor layout; vehicle.py).
        rig: camera and gimbal placement on the body.
        servo: gimbal mechanics.
        K_nav, K_ins: camera intrinsics (square pixels, centred principal point).
        physics_dt_s: MuJoCo time step.
        render: clipping planes and shadows.
    """
    if not 0.0002 <= physics_dt_s <= 0.004:
        raise InputError(f"physics_dt_s: expected 0.0002..0.004 s (a quadrotor needs small steps), got {physics_dt_s}")
    ext = float(max(scene.extent_m, 1.0))
    center = np.asarray(scene.target_center_W, dtype=float)
    drone, actuators = _drone_xml(params, rig, servo, K_nav, K_ins, scene.start_position_W, scene.start_yaw_rad)
    # An overview camera behind, above and to the side of the start point, for the contact sheet.
    start = np.asarray(scene.start_position_W, dtype=float)
    fwd = center - start
    fwd[2] = 0.0
    fwd = fwd / (np.linalg.norm(fwd) or 1.0)
    left = np.array([-fwd[1], fwd[0], 0.0])
    eye = start - 2.5 * fwd + 1.6 * left + np.array([0.0, 0.0, 1.2])
    shadow = "true" if render.shadows else "false"
    shadowsize = 2048 if render.shadows else 0
    ground = 4.0 * ext + 20.0
    # The ground's rendering grid (the plane's third size): MuJoCo draws a plane as one quad per grid square, and
    # the software renderer pays for every vertex of it in every camera's every frame, on screen or not. At 0.1 m
    # the grid was 40 % of a navigation frame's time; at 2 m the images differ in a few dozen edge pixels
    # (flat material, directional light: a plane shades the same whatever its grid).
    ground_grid = 2.0
    offw = max(K_nav.width, K_ins.width, 1280)
    offh = max(K_nav.height, K_ins.height, 720)
    return f"""<mujoco model="microinspect_{scene.name}">
<compiler angle="radian" autolimits="true"/>
<option timestep="{_fmt(physics_dt_s)}" integrator="implicitfast" gravity="0 0 {_fmt(-params.gravity_mps2)}"/>
<statistic extent="{_fmt(ext)}" center="{_fmt(center)}"/>
<visual>
  <global offwidth="{offw}" offheight="{offh}"/>
  <map znear="{_fmt(render.near_m / ext)}" zfar="{_fmt(render.far_m / ext)}"/>
  <quality shadowsize="{shadowsize}"/>
  <headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3" specular="0.05 0.05 0.05"/>
</visual>
<asset>
  <texture name="world_ground_tex" type="2d" builtin="checker" rgb1="0.36 0.42 0.30" rgb2="0.32 0.37 0.27" width="256" height="256"/>
  <material name="world_ground_mat" texture="world_ground_tex" texrepeat="{_fmt(ground / 2)} {_fmt(ground / 2)}" specular="0"/>
{scene.assets_xml}
</asset>
<worldbody>
  <light name="world_sun" directional="true" castshadow="{shadow}" pos="0 0 20" dir="0.35 0.25 -1" diffuse="0.6 0.6 0.58" specular="0.1 0.1 0.1"/>
  <geom name="world_ground" type="plane" size="{_fmt(ground)} {_fmt(ground)} {_fmt(ground_grid)}" material="world_ground_mat" group="2"/>
  <camera name="{OVERVIEW_CAMERA}" pos="{_fmt(eye)}" mode="targetbody" target="{DRONE_BODY}" fovy="55"/>
{scene.worldbody_xml}
{drone}
</worldbody>
<actuator>
{actuators}
</actuator>
</mujoco>
"""


class World:
    """A compiled world: the MuJoCo model and data of one scene with the drone, and its elements by name.

    Attributes:
        xml: the MJCF text.
        model, data: ``mujoco.MjModel`` / ``mujoco.MjData``.
        scene: the scene it was built from.
        rig, servo, params: the geometry, gimbal mechanics and vehicle used.

    Everything is reached by name at construction and cached as ids/addresses here; the hot loop uses these.
    """

    def __init__(self, scene, params: QuadParams, rig: RigGeometry, servo: ServoParams, K_nav: Intrinsics,
                 K_ins: Intrinsics, *, physics_dt_s: float = 0.002, render: RenderSettings = RenderSettings()):
        from microinspect.sim.render import import_mujoco

        mujoco = import_mujoco()
        self.scene = scene
        self.params = params
        self.rig = rig
        self.servo = servo
        self.K_nav = K_nav
        self.K_ins = K_ins
        self.render_settings = render
        self.xml = build_mjcf(scene, params, rig, servo, K_nav, K_ins, physics_dt_s=physics_dt_s, render=render)
        assets = dict(getattr(scene, "assets", {}) or {})
        try:
            self.model = mujoco.MjModel.from_xml_string(self.xml, assets)
        except ValueError as e:
            raise SimError(f"the world of scene {scene.name!r} does not compile: {e}") from None
        self.data = mujoco.MjData(self.model)
        m = self.model
        OBJ = mujoco.mjtObj

        def _id(kind, name):
            i = mujoco.mj_name2id(m, kind, name)
            if i < 0:
                raise SimError(f"world: no {kind.name} named {name!r}")
            return i

        self.drone_body = _id(OBJ.mjOBJ_BODY, DRONE_BODY)
        self.gimbal_link_body = _id(OBJ.mjOBJ_BODY, GIMBAL_LINK_BODY)
        self.gimbal_base_body = _id(OBJ.mjOBJ_BODY, "gimbal_base")
        free = _id(OBJ.mjOBJ_JOINT, "drone_free")
        self.qadr_free = int(m.jnt_qposadr[free])
        self.vadr_free = int(m.jnt_dofadr[free])
        joints = [_id(OBJ.mjOBJ_JOINT, n) for n in GIMBAL_JOINTS]
        self.qadr_gimbal = np.array([m.jnt_qposadr[j] for j in joints])
        self.vadr_gimbal = np.array([m.jnt_dofadr[j] for j in joints])
        self.act_rotor = np.array([_id(OBJ.mjOBJ_ACTUATOR, f"drone_motor{i}") for i in range(4)])
        self.act_gimbal = np.array([_id(OBJ.mjOBJ_ACTUATOR, f"{n}_servo") for n in GIMBAL_JOINTS])
        # The builder writes the actuators in order: contiguous slices are cheaper than fancy indexing.
        if not (np.array_equal(self.act_rotor, np.arange(4)) and np.array_equal(self.act_gimbal, np.arange(4, 7))):
            raise SimError("world: unexpected actuator order (rotors 0-3, gimbal servos 4-6)")
        self.ctrl_rotor = slice(0, 4)
        self.ctrl_gimbal = slice(4, 7)
        self.cam_nav = _id(OBJ.mjOBJ_CAMERA, NAV_CAMERA)
        self.cam_ins = _id(OBJ.mjOBJ_CAMERA, INS_CAMERA)
        self.cam_overview = _id(OBJ.mjOBJ_CAMERA, OVERVIEW_CAMERA)
        self.cam_stereo_left = _id(OBJ.mjOBJ_CAMERA, STEREO_LEFT_CAMERA)
        self.cam_stereo_right = _id(OBJ.mjOBJ_CAMERA, STEREO_RIGHT_CAMERA)
        # Geoms of the drone (any body in its subtree) for contact checks.
        root = self.drone_body
        in_drone = np.zeros(m.nbody, dtype=bool)
        for b in range(m.nbody):
            p = b
            while p > 0 and p != root:
                p = m.body_parentid[p]
            in_drone[b] = p == root
        self.drone_geom = in_drone[m.geom_bodyid].copy()
        self._in_drone = in_drone
        self._clearance = None  # contact_clearance_m's geometry, built on first use
        # Scene ground truth by geom id.
        self.geom_names = tuple(mujoco.mj_id2name(m, OBJ.mjOBJ_GEOM, g) or "" for g in range(m.ngeom))
        name_to_id = {n: g for g, n in enumerate(self.geom_names) if n}
        missing = [n for n in scene.target_geoms if n not in name_to_id]
        if missing:
            raise SimError(f"scene {scene.name!r}: target geoms missing from the compiled world: {missing[:5]}")
        self.target_geom = np.zeros(m.ngeom, dtype=bool)
        self.target_geom[[name_to_id[n] for n in scene.target_geoms]] = True
        # Micro-target index per geom (-1: none); a target's parts are named f"{name}_<part>".
        self.micro_index = np.full(m.ngeom, -1, dtype=np.int32)
        for k, t in enumerate(scene.micro_targets):
            for g, n in enumerate(self.geom_names):
                if n == t.name or n.startswith(t.name + "_"):
                    self.micro_index[g] = k
        self._contact_bit = int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        m.opt.disableflags |= self._contact_bit
        gear_z = m.actuator_gear[self.act_rotor, 2]
        if not np.allclose(gear_z, 1.0):
            raise SimError("world: rotor actuators must push 1 N per unit of control")
        self._mujoco = mujoco

    # --- state ------------------------------------------------------------------------------------------------
    def reset_state(self, pos_W, yaw_rad: float, gimbal_q_rad=(0.0, 0.0, 0.0), thrust_N: float | None = None) -> None:
        """Put the drone at rest at ``pos_W`` (3,) with heading ``yaw_rad`` (about +z_W), the gimbal at joint
        angles (yaw, roll, pitch), and the rotors (their thrust filters) at ``thrust_N`` each (hover if None)."""
        mujoco = self._mujoco
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        a = self.qadr_free
        d.qpos[a:a + 3] = _vec3(pos_W, "pos_W")
        d.qpos[a + 3:a + 7] = [math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]
        d.qpos[self.qadr_gimbal] = np.asarray(gimbal_q_rad, dtype=float)
        d.ctrl[self.act_gimbal] = d.qpos[self.qadr_gimbal]
        f = self.params.hover_thrust_per_rotor_N if thrust_N is None else float(thrust_N)
        d.ctrl[self.act_rotor] = f
        if m.na:
            d.act[m.actuator_actadr[self.act_rotor]] = f
        mujoco.mj_forward(m, d)

    def W_T_F(self) -> RigidTransform:
        """The MuJoCo (FLU) body pose in W."""
        d = self.data
        return RigidTransform(d.xmat[self.drone_body].reshape(3, 3), d.xpos[self.drone_body])

    def W_T_B(self) -> RigidTransform:
        """The FRD body pose in W (ARCHITECTURE's B)."""
        T = self.W_T_F()
        return RigidTransform(T.R @ F_R_B, T.t)

    def W_T_camera(self, cam_id: int) -> RigidTransform:
        """The OpenCV optical frame (N or I) of a MuJoCo camera, in W: ``W_R_X = W_R_mjcam @ N_R_MJCAM.T``."""
        d = self.data
        return RigidTransform(d.cam_xmat[cam_id].reshape(3, 3) @ N_R_MJCAM.T, d.cam_xpos[cam_id])

    def W_T_G(self) -> RigidTransform:
        d = self.data
        return RigidTransform(d.xmat[self.gimbal_base_body].reshape(3, 3), d.xpos[self.gimbal_base_body])

    def W_T_Gt(self) -> RigidTransform:
        """The gimbal's innermost link frame G_t in W (origin at the rotation centre)."""
        d = self.data
        return RigidTransform(d.xmat[self.gimbal_link_body].reshape(3, 3), d.xpos[self.gimbal_link_body])

    def gimbal_joint_angles(self) -> np.ndarray:
        """True joint angles (yaw, roll, pitch), radians."""
        return self.data.qpos[self.qadr_gimbal].copy()

    def check_contacts(self) -> list[tuple[str, str]]:
        """Run collision detection on the current geom poses; (drone geom, other geom) names of the contacts."""
        m, d = self.model, self.data
        m.opt.disableflags &= ~self._contact_bit
        try:
            self._mujoco.mj_collision(m, d)
        finally:
            m.opt.disableflags |= self._contact_bit
        return self.drone_contacts() if d.ncon else []

    def contact_clearance_m(self, drone_pos_W) -> float:
        """A lower bound (m) on how far the drone body's origin may move from ``drone_pos_W`` (3,) before any
        drone geom, at any gimbal angle, can touch a scene geom it collides with; <= 0 when it may touch now.

        The drone is bounded by a sphere about its body origin (every geom's bounding sphere, pushed out along
        the kinematic chain by the largest reach of each joint); each scene geom by its box (``geom_aabb`` in its
        frame) or, for a plane, its half-space. Scene geoms sit on the world body, so their poses are fixed; a
        scene with a moving body has no bound (``-inf``: always run the collision check). The simulator skips
        :meth:`check_contacts` while the drone stays within this distance of where it was bounded (it could not
        have found a contact there: the figures do not change).
        """
        if self._clearance is None:
            self._clearance = self._clearance_geometry()
        if self._clearance is False:
            return -math.inf
        R, planes, boxes = self._clearance
        p = np.asarray(drone_pos_W, dtype=float)
        best = math.inf
        if planes is not None:
            n, c = planes
            best = float(np.min(np.einsum("ij,ij->i", n, p - c)))
        if boxes is not None:
            Rt, c, h = boxes
            local = np.abs(np.einsum("kji,kj->ki", Rt, p - c)) - h
            best = min(best, float(np.sqrt(np.min(np.sum(np.maximum(local, 0.0) ** 2, axis=1)))))
        return best - R

    def _clearance_geometry(self):
        """(drone radius, planes (normals, points) or None, boxes (rotations, centres, half sizes) or None) of
        :meth:`contact_clearance_m`, or False when a collidable scene geom can move."""
        m = self.model
        drone = self.drone_geom
        ct, ca = m.geom_contype, m.geom_conaffinity
        dct = int(np.bitwise_or.reduce(ct[drone])) if drone.any() else 0
        dca = int(np.bitwise_or.reduce(ca[drone])) if drone.any() else 0
        scene = ~drone & (((ct & dca) != 0) | ((ca & dct) != 0))
        if np.any(m.geom_bodyid[scene] != 0):
            return False
        # Reach of each drone body's frame from the drone's origin over all joint angles: a hinge turns its body
        # about the anchor, so the child's origin stays within |anchor in the parent| + |anchor in the child|.
        reach = np.zeros(m.nbody)
        for b in range(m.nbody):
            if not self._in_drone[b] or b == self.drone_body:
                continue
            parent = m.body_parentid[b]
            js = range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])
            if any(int(m.jnt_type[j]) != int(self._mujoco.mjtJoint.mjJNT_HINGE) for j in js):
                return False
            step = float(np.linalg.norm(m.body_pos[b]))
            for j in js:
                anchor = np.zeros(3)
                self._mujoco.mju_rotVecQuat(anchor, m.jnt_pos[j], m.body_quat[b])
                step = max(step, float(np.linalg.norm(m.body_pos[b] + anchor) + np.linalg.norm(m.jnt_pos[j])))
            reach[b] = reach[parent] + step
        coll = drone & ((ct != 0) | (ca != 0))
        gids = np.flatnonzero(coll)
        R = max((reach[m.geom_bodyid[g]] + float(np.linalg.norm(m.geom_pos[g])) + float(m.geom_rbound[g])
                 for g in gids), default=0.0)
        R += 2.0 * float(np.max(m.geom_margin)) + 1e-6 if m.ngeom else 1e-6
        sg = np.flatnonzero(scene)
        # World-body geoms: their world pose is their pose in the model (no data needed, nothing recomputed).
        xmat = np.zeros((m.ngeom, 9))
        for g in sg:
            self._mujoco.mju_quat2Mat(xmat[g], m.geom_quat[g])
        xpos = m.geom_pos
        is_plane = m.geom_type[sg] == int(self._mujoco.mjtGeom.mjGEOM_PLANE)
        planes = boxes = None
        pl = sg[is_plane]
        if pl.size:
            planes = (xmat[pl].reshape(-1, 3, 3)[:, :, 2].copy(), xpos[pl].copy())
        bx = sg[~is_plane]
        if bx.size:
            Rw = xmat[bx].reshape(-1, 3, 3)
            centre = xpos[bx] + np.einsum("kij,kj->ki", Rw, m.geom_aabb[bx, :3])
            boxes = (Rw.copy(), centre, m.geom_aabb[bx, 3:].copy())
        return R, planes, boxes

    def drone_contacts(self) -> list[tuple[str, str]]:
        """(drone geom, other geom) names of the contacts found by the last collision detection."""
        d = self.data
        out = []
        for c in d.contact[: d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if self.drone_geom[g1] != self.drone_geom[g2]:
                a, b = (g1, g2) if self.drone_geom[g1] else (g2, g1)
                out.append((self.geom_names[a], self.geom_names[b]))
        return out


def probe_scene(wall_distance_m: float = 3.0, spheres_W=(), sphere_radius_m: float = 0.02,
                wall_normal_deg: float = 0.0, height_m: float = 2.0):
    """A small scene for checking the cameras and the physics: a textured wall ahead of the start point, and
    small spheres at known positions.

    The drone starts at (0, 0, ``height_m``) facing +x; the wall's centre is ``wall_distance_m`` ahead at the
    same height, its face turned by ``wall_normal_deg`` about z (0: facing the drone squarely). The wall (a
    4 x 0.05 x 3 m box named ``probe_wall``) is the target surface; sphere k is the micro-target ``probe_sphere{k}``.
    """
    from microinspect.sim.scenes.base import MicroTarget, Scene

    if not wall_distance_m > 0.3:
        raise InputError(f"wall_distance_m: expected > 0.3 m, got {wall_distance_m}")
    a = math.radians(wall_normal_deg)
    center = np.array([wall_distance_m, 0.0, height_m])
    R = RigidTransform.from_rotvec([0.0, 0.0, a]).R
    assets = ('<texture name="probe_tex" type="2d" builtin="checker" rgb1="0.8 0.75 0.6" rgb2="0.35 0.3 0.25" '
              'width="512" height="512" mark="random" random="0.05" markrgb="0.1 0.1 0.1"/>\n'
              '<material name="probe_mat" texture="probe_tex" texrepeat="8 6" texuniform="false"/>')
    body = [f'<geom name="probe_wall" type="box" pos="{_fmt(center + R @ [0.025, 0, 0])}" quat="{_quat(R)}" '
            f'size="0.025 2 1.5" material="probe_mat" group="0"/>']
    targets = []
    for k, p in enumerate(spheres_W):
        p = _vec3(p, f"spheres_W[{k}]")
        body.append(f'<geom name="probe_sphere{k}" type="sphere" pos="{_fmt(p)}" size="{_fmt(sphere_radius_m)}" '
                    f'rgba="0.9 0.1 0.1 1" group="1" contype="0" conaffinity="0"/>')
        targets.append(MicroTarget(f"probe_sphere{k}", p, 2 * sphere_radius_m, "sphere"))
    return Scene(
        name="probe", assets_xml=assets, worldbody_xml="\n".join(body), target_geoms=("probe_wall",),
        micro_targets=tuple(targets), start_position_W=np.array([0.0, 0.0, height_m]), start_yaw_rad=0.0,
        target_center_W=center, extent_m=max(5.0, wall_distance_m + 3.0), description="camera probe: a wall",
        micro_target_geoms=tuple(t.name for t in targets),
    )
