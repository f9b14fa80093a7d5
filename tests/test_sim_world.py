"""The MJCF world builder and the gimbal mechanism: the model compiles with the drone, gimbal, cameras, ground and
lights; masses, centre of mass, contacts, joints and intrinsics are what the docs say; the gimbal's fast paths
agree with geometry/frames.py; bad parameters give clear errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from microinspect.errors import InputError  # noqa: E402
from microinspect.geometry.camera import Intrinsics  # noqa: E402
from microinspect.geometry.frames import body_from_horizon, horizon_from_body  # noqa: E402
from microinspect.geometry.kinematics import I_R_C  # noqa: E402
from microinspect.geometry.transforms import RigidTransform, gimbal_rotation  # noqa: E402
from microinspect.sim import gimbal as gm  # noqa: E402
from microinspect.sim.vehicle import QuadParams, actuator_gear  # noqa: E402
from microinspect.sim.world import (  # noqa: E402
    F_R_B,
    GROUP_DRONE,
    NED_R_W,
    RenderSettings,
    RigGeometry,
    ServoParams,
    World,
    build_mjcf,
    fovy_deg,
    probe_scene,
)

K_NAV = Intrinsics.from_hfov(640, 480, 120.0)
K_INS = Intrinsics.from_hfov(1280, 720, 12.0)


@pytest.fixture(scope="module")
def world():
    return World(probe_scene(3.0, spheres_W=[(2.9, 0.2, 2.1)]), QuadParams(), RigGeometry(), ServoParams(), K_NAV, K_INS,
                 physics_dt_s=1 / 360)


def test_model_options_and_elements(world):
    m = world.model
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert math.isclose(m.opt.timestep, 1 / 360)
    assert m.nu == 7  # four rotors, three gimbal servos
    assert m.vis.global_.offwidth >= 1280 and m.vis.global_.offheight >= 720
    for j in ("gimbal_yaw", "gimbal_roll", "gimbal_pitch"):
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        assert m.dof_armature[m.jnt_dofadr[jid]] > 0
    pitch = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "gimbal_pitch")
    assert np.allclose(np.degrees(m.jnt_range[pitch]), [-135.0, 45.0])
    yaw = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "gimbal_yaw")
    assert not m.jnt_limited[yaw]
    # No shadows by default.
    assert all(not m.light_castshadow[i] for i in range(m.nlight))
    shadowed = World(probe_scene(3.0), QuadParams(), RigGeometry(), ServoParams(), K_NAV, K_INS,
                     render=RenderSettings(shadows=True))
    assert any(shadowed.model.light_castshadow)


def test_mass_and_centre_of_mass(world):
    p = QuadParams()
    m, d = world.model, world.data
    world.reset_state([0.0, 0.0, 2.0], 0.3)
    assert math.isclose(m.body_subtreemass[world.drone_body], p.mass_kg, rel_tol=1e-9)
    # The balanced gimbal and the shifted airframe put the vehicle's centre of mass on the body origin.
    assert np.linalg.norm(d.subtree_com[world.drone_body] - d.xpos[world.drone_body]) < 1e-9


def test_rotor_sites_and_gears_follow_vehicle_params(world):
    p = QuadParams()
    m = world.model
    for i in range(4):
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"drone_rotor{i}")
        assert np.allclose(m.site_pos[sid], p.rotor_positions_B[i])
    assert np.allclose(m.actuator_gear[world.act_rotor], actuator_gear(p))
    assert np.allclose(m.actuator_ctrlrange[world.act_rotor], [p.min_rotor_thrust_N, p.max_rotor_thrust_N])


def test_drone_geoms_hidden_from_sensors_and_collide_with_scene_only(world):
    m = world.model
    drone = np.nonzero(world.drone_geom)[0]
    assert len(drone) > 5
    assert (m.geom_group[drone] == GROUP_DRONE).all()
    assert (m.geom_contype[drone] == 2).all() and (m.geom_conaffinity[drone] == 1).all()
    # In the air: no contacts at all (drone parts never touch each other).
    world.reset_state([0.0, 0.0, 2.0], 0.0)
    assert world.check_contacts() == [] and world.data.ncon == 0
    # Legs on the ground: contacts with the ground are reported by name.
    world.reset_state([0.0, 0.0, 0.1], 0.0, thrust_N=0.0)
    contacts = world.check_contacts()
    assert contacts and all(other == "world_ground" for _, other in contacts)
    # Contact forces are off in the physics (a contact ends the run): detection runs on demand.
    assert m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)


def test_ground_truth_geom_maps(world):
    wall = world.geom_names.index("probe_wall")
    sphere = world.geom_names.index("probe_sphere0")
    assert world.target_geom[wall] and not world.target_geom[sphere]
    assert world.micro_index[sphere] == 0 and world.micro_index[wall] == -1
    assert world.target_geom.sum() == 1


def test_frames_of_the_rig(world):
    world.reset_state([1.0, 2.0, 3.0], math.radians(30.0))
    W_T_B = world.W_T_B()
    # FRD body: x forward along the heading, z down.
    assert np.allclose(W_T_B.R[:, 0], [math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
    assert np.allclose(W_T_B.R[:, 2], [0.0, 0.0, -1.0])
    assert np.allclose(world.W_T_F().R @ F_R_B, W_T_B.R)
    # G is aligned with B at the gimbal centre; N is where the rig says.
    rig = RigGeometry()
    assert np.allclose(world.W_T_G().R, W_T_B.R, atol=1e-12)
    assert np.allclose(world.W_T_G().t, W_T_B @ rig.B_t_G)
    assert np.allclose((W_T_B.inverse() @ world.W_T_camera(world.cam_nav)).matrix, rig.B_T_N.matrix, atol=1e-9)
    # ENU -> NED: east becomes the second NED axis, up becomes -down.
    assert np.allclose(NED_R_W @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    assert np.allclose(NED_R_W @ [0.0, 0.0, 1.0], [0.0, 0.0, -1.0])


def test_rig_offsets_appear_in_the_camera_pose():
    C_T_Gt = RigidTransform.from_rotvec(np.radians([0.5, -0.3, 0.2]), [0.003, -0.002, 0.004])
    rig = RigGeometry(Gt_t_G=[0.01, 0.02, -0.015], C_T_Gt=C_T_Gt)
    w = World(probe_scene(3.0), QuadParams(), rig, ServoParams(), K_NAV, K_INS)
    w.reset_state([0.0, 0.0, 2.0], 0.0, gimbal_q_rad=(0.3, 0.1, -0.4))
    model = rig.kinematic_model(K_NAV, K_INS)
    G_R_Gt = gm.joint_rotation(0.3, 0.1, -0.4)
    I_T_G_true = w.W_T_camera(w.cam_ins).inverse() @ w.W_T_G()
    assert np.allclose(I_T_G_true.matrix, model.I_T_G(G_R_Gt).matrix, atol=1e-9)


def test_fovy_is_the_vertical_angle_of_the_intrinsics():
    assert math.isclose(fovy_deg(K_NAV), 104.82, abs_tol=0.01)
    assert math.isclose(fovy_deg(K_INS), 2 * math.degrees(math.atan(360 / 6089.19)), abs_tol=1e-3)
    with pytest.raises(InputError, match="square pixels"):
        fovy_deg(Intrinsics(500.0, 510.0, 319.5, 239.5, 640, 480))
    with pytest.raises(InputError, match="principal point"):
        fovy_deg(Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480))


def test_bad_parameters_give_clear_errors():
    with pytest.raises(InputError, match="physics_dt_s"):
        build_mjcf(probe_scene(), QuadParams(), RigGeometry(), ServoParams(), K_NAV, K_INS, physics_dt_s=0.01)
    with pytest.raises(InputError, match="clip"):
        RenderSettings(near_m=0.3)
    with pytest.raises(InputError, match="0.1 m"):
        RigGeometry(Gt_t_G=[0.5, 0.0, 0.0])
    with pytest.raises(InputError, match="3 finite"):
        RigGeometry(B_t_G=[0.1, 0.0])
    with pytest.raises(InputError, match="pitch_limits"):
        ServoParams(pitch_limits_rad=(0.1, 0.5))
    with pytest.raises(InputError, match="wall_distance_m"):
        probe_scene(0.1)


# --- the gimbal mechanism ---------------------------------------------------------------------------------------

def test_joint_rotation_is_the_model_rotation_without_roll():
    rng = np.random.default_rng(4)
    for pan, tilt in rng.uniform(-2, 1, (5, 2)):
        assert np.allclose(gm.joint_rotation(pan, 0.0, tilt), gimbal_rotation(pan, tilt))
        R = gm.joint_rotation(pan, 0.3, tilt)
        assert np.allclose(gm.joint_rotation(*gm.joint_angles_from_rotation(R)), R)


def test_fast_paths_agree_with_gimbal_frames():
    rng = np.random.default_rng(5)
    for yh, ph, rv, pv in rng.uniform(-0.8, 0.8, (8, 4)):
        angles = gm._body_from_horizon_angles(yh, ph, rv, pv)
        B_R_Gt = body_from_horizon(gm.joint_rotation(yh, 0.0, ph), rv, pv)
        assert np.allclose(gm.joint_rotation(*angles), B_R_Gt, atol=1e-12)
        joints = rng.uniform(-0.5, 0.5, 3)
        q = gm.horizon_quat(joints, rv, pv)
        R = RigidTransform.from_quat(q).R
        assert np.allclose(R, horizon_from_body(gm.joint_rotation(*joints), rv, pv), atol=1e-12)
        roll, pitch, yaw = gm.euler_zyx_from_quat(q)
        assert np.allclose(gimbal_rotation(yaw, pitch, roll), R, atol=1e-12)


def test_servo_slews_at_the_rate_limit_and_applies_the_zero_offset():
    params = gm.GimbalParams(mode="follow", max_rate_rad_s=(1.0, 1.0, 0.5), zero_offset_rad=(0.01, 0.0, -0.02))
    servo = gm.GimbalServo(params)
    servo.command(gm.GimbalCommand.body(0.6, -0.4), 0.0, 0.0)
    target = servo.update(0.1, 0.0, 0.0, np.zeros(3))
    assert np.allclose(servo.smoothed_goal, (0.1, -0.05))
    assert np.allclose(target, [0.1 + 0.01, 0.0, -0.05 - 0.02])
    for _ in range(20):
        target = servo.update(0.1, 0.0, 0.0, np.array(target))
    assert np.allclose(servo.smoothed_goal, (0.6, -0.4))
    assert np.allclose(servo.believed_angles(target), [0.6, 0.0, -0.4])


def test_lock_mode_holds_the_horizon_on_a_tilted_vehicle():
    servo = gm.GimbalServo(gm.GimbalParams(mode="lock"))
    servo.reset((0.2, -0.3))
    roll_v, pitch_v = math.radians(8.0), math.radians(-5.0)
    target = servo.update(0.01, roll_v, pitch_v, np.zeros(3))
    rep = servo.report(1.0, target, roll_v, pitch_v, np.zeros(3), 0.0, 0.0)
    assert math.isclose(rep.pitch_rad, -0.3, abs_tol=1e-9) and math.isclose(rep.yaw_rad, 0.2, abs_tol=1e-9)
    assert math.isclose(rep.roll_rad, 0.0, abs_tol=1e-9)
    assert rep.flags & gm.FLAG_ROLL_LOCK and rep.flags & gm.FLAG_PITCH_LOCK and rep.flags & gm.FLAG_YAW_IN_VEHICLE_FRAME
    assert abs(target[1]) > 0.05  # the roll joint works against the vehicle roll
    # A body-relative command in lock mode is converted by the direction of its axis at that moment.
    servo.command(gm.GimbalCommand.body(0.1, -0.2), roll_v, pitch_v)
    axis_V = horizon_from_body(gimbal_rotation(0.1, -0.2), roll_v, pitch_v)[:, 0]
    yaw, pitch = servo.goal
    assert np.allclose(gimbal_rotation(yaw, pitch)[:, 0], axis_V)
    fields = rep.to_mavlink()
    assert set(fields) >= {"q", "flags", "angular_velocity_x", "delta_yaw", "time_boot_ms"}


def test_gimbal_values_are_validated():
    with pytest.raises(InputError, match="frame"):
        gm.GimbalCommand("camera", 0.0, 0.0)
    with pytest.raises(InputError, match="finite"):
        gm.GimbalCommand.body(float("nan"), 0.0)
    with pytest.raises(InputError, match="mode"):
        gm.GimbalParams(mode="fpv")
    with pytest.raises(InputError, match="10 deg"):
        gm.GimbalParams(zero_offset_rad=(0.5, 0.0, 0.0))
    with pytest.raises(InputError, match="GimbalCommand"):
        gm.GimbalServo(gm.GimbalParams()).command((0.1, 0.2), 0.0, 0.0)


def test_optical_frame_constant():
    # I_R_C re-axes FRD camera body axes into optical axes; the nav default looks ahead.
    assert np.allclose(RigGeometry().B_R_N, I_R_C.T)


@pytest.mark.parametrize("scene", ["probe", "car"])
def test_contact_clearance_bounds_the_collision_check(scene):
    """A positive clearance means MuJoCo finds no drone contact at any pose within it (any gimbal angle); the
    bound is not vacuous: poses touching the scene have none, poses far off have one."""
    from microinspect.sim.config import SimConfig
    from microinspect.sim.env import SimEnv

    env = SimEnv(SimConfig(scene=scene, render={"nav": False}))
    env.reset()
    w, m, d = env.world, env.world.model, env.world.data
    rng = np.random.default_rng(3)
    start = np.array(env.scene.start_position_W, dtype=float)
    seen = {"contact": 0, "clear": 0}
    for _ in range(600):
        p = start + rng.uniform([-1.0, -1.0, -2.5], [4.0, 1.0, 1.0]) * (4.0 if scene == "car" else 1.0)
        d.qpos[w.qadr_free:w.qadr_free + 3] = p
        q = rng.normal(size=4)
        d.qpos[w.qadr_free + 3:w.qadr_free + 7] = q / np.linalg.norm(q)
        d.qpos[w.qadr_gimbal] = rng.uniform([-3.0, -0.7, -2.3], [3.0, 0.7, 0.7])
        mujoco.mj_kinematics(m, d)
        c = w.contact_clearance_m(d.xpos[w.drone_body])
        touching = bool(w.check_contacts())
        assert not (touching and c > 0), (p, c)
        seen["contact"] += touching
        seen["clear"] += c > 0.05
    assert seen["contact"] > 10 and seen["clear"] > 100, seen
