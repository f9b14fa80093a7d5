"""The simulator's cameras against the exported calibration: depth is the analytic distance along the optical
axis, a 3-D point projected with the exported K and transforms lands on the rendered sphere in both cameras
(< 0.5 px), the commanded gimbal angles point the inspection axis where the model says (< 0.05 deg), the MuJoCo
camera -> OpenCV conversion is right, and a renderer refuses a foreign thread."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

pytest.importorskip("mujoco")

from microinspect.errors import InputError, SimError  # noqa: E402
from microinspect.geometry.frames import body_from_horizon  # noqa: E402
from microinspect.geometry.kinematics import I_R_C  # noqa: E402
from microinspect.geometry.transforms import gimbal_rotation  # noqa: E402
from microinspect.sim.config import SimConfig
from microinspect.sim.env import SimEnv
from microinspect.sim.gimbal import GimbalCommand  # noqa: E402
from microinspect.sim.world import NED_R_W, RigGeometry, probe_scene  # noqa: E402

SPHERES_W = [(2.0, 0.5, 2.3), (2.4, -0.9, 1.5), (1.6, 0.05, 2.05), (2.2, 1.1, 1.3)]
RADIUS_M = 0.05


def _rig() -> RigGeometry:
    # A navigation camera pitched down 4 deg and yawed 1.5 deg so that no check passes by symmetry.
    from scipy.spatial.transform import Rotation

    B_R_N = Rotation.from_euler("ZY", [1.5, -4.0], degrees=True).as_matrix() @ I_R_C.T
    return RigGeometry(B_R_N=B_R_N)


def _env(scene, **cfg) -> SimEnv:
    base = {"scene": "probe", "render": {"nav": False}}
    base.update(cfg)
    return SimEnv(SimConfig(**base), scene=scene, rig=_rig())


def _centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


@pytest.fixture(scope="module")
def sphere_env():
    env = _env(probe_scene(3.0, spheres_W=SPHERES_W, sphere_radius_m=RADIUS_M),
               gimbal={"mode": "lock", "zero_offset_deg": (0.8, 0.0, -0.6), "rotation_centre_offset_m": (0.01, -0.005, 0.02),
                       "mount_rotvec_deg": (0.3, -0.5, 0.4), "mount_offset_m": (0.004, 0.003, -0.006)})
    env.reset()
    yield env
    env.close()


def test_depth_is_distance_along_optical_axis_to_a_tilted_plane():
    env = _env(probe_scene(2.5, wall_normal_deg=25.0), render={"segmentation": True})
    env.reset()
    gt = env.ground_truth()
    depth = gt.nav_depth_m
    wall = env.world.geom_names.index("probe_wall")
    # The wall's front face: normal n_W (towards the drone), through the point c_W.
    a = math.radians(25.0)
    n_W = -np.array([math.cos(a), math.sin(a), 0.0])
    c_W = np.array([2.5, 0.0, 2.0])
    v, u = np.mgrid[0:480:7, 0:640:7]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(float)
    on_wall = gt.nav_segmentation[uv[:, 1].astype(int), uv[:, 0].astype(int)] == wall
    # Keep away from the wall's edges (a pixel there may see the side face).
    inner = np.zeros_like(on_wall)
    seg = gt.nav_segmentation == wall
    for k, (uu, vv) in enumerate(uv.astype(int)):
        inner[k] = on_wall[k] and seg[max(vv - 2, 0):vv + 3, max(uu - 2, 0):uu + 3].all()
    assert inner.sum() > 500
    rays_W = env.K_nav.rays(uv[inner]) @ gt.W_T_N.R.T  # z_N = 1 rays: the parameter along them is the depth
    o = gt.W_T_N.t
    s = ((c_W - o) @ n_W) / (rays_W @ n_W)
    measured = depth[uv[inner, 1].astype(int), uv[inner, 0].astype(int)]
    assert np.abs(measured - s).max() < 2e-3
    # Not the Euclidean range: off-axis pixels differ from it by far more than the tolerance.
    rng_m = s * np.linalg.norm(rays_W, axis=1)
    assert np.abs(measured - rng_m).max() > 0.3
    # Sky is +inf in the true depth; the observation marks it +inf as well.
    assert np.isposinf(depth[0, 0]) and np.isposinf(env._last_nav.depth_m[0, 0])
    env.close()


def test_reduced_inspection_depth_has_the_scaled_intrinsics():
    env = _env(probe_scene(2.5, wall_normal_deg=-20.0))
    env.reset()
    env.step(GimbalCommand.horizon(math.radians(-5.0), math.radians(12.0)))
    for _ in range(20):
        env.step()
    gt = env.ground_truth()
    depth, K = env.render_inspection_depth(0.25)
    assert depth.shape == (180, 320) and (K.width, K.height) == (320, 180)
    a = math.radians(-20.0)
    n_W = -np.array([math.cos(a), math.sin(a), 0.0])
    c_W = np.array([2.5, 0.0, 2.0])
    v, u = np.mgrid[2:178:9, 2:318:9]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(float)
    rays_W = K.rays(uv) @ gt.W_T_I.R.T
    s = ((c_W - gt.W_T_I.t) @ n_W) / (rays_W @ n_W)
    assert np.abs(depth[uv[:, 1].astype(int), uv[:, 0].astype(int)] - s).max() < 2e-3
    with pytest.raises(InputError, match="whole pixels"):
        env.render_inspection_depth(0.33)
    env.close()


def test_nav_projection_of_spheres_within_half_a_pixel(sphere_env):
    env = sphere_env
    gt = env.ground_truth()
    _, ids = env.render_nav_truth()
    _, micro = env.masks(ids)
    N_T_W = gt.W_T_N.inverse()
    for k, p in enumerate(SPHERES_W):
        g = env.world.geom_names.index(f"probe_sphere{k}")
        mask = ids == g
        assert mask.sum() > 40, f"sphere {k} barely visible"
        uv = env.K_nav.project(N_T_W @ np.array(p))
        assert np.linalg.norm(_centroid(mask) - uv) < 0.5, (k, _centroid(mask), uv)
        # The micro-target map names the same pixels.
        assert (micro[mask] == k).all()


def test_exported_model_predicts_sphere_in_inspection_image(sphere_env):
    """The pipeline's chain: nav pixel + depth, the gimbal's MAVLink report converted to body-relative with the
    attitude report, the exported (folded) model -> the inspection pixel of the rendered sphere."""
    env = sphere_env
    model = env.true_model()
    for k in (0, 2):
        p = np.array(SPHERES_W[k])
        obs = env.step(env.pointing_angles(p))
        for _ in range(45):
            obs = env.step()
        gt = env.ground_truth()
        G_R_Gt = body_from_horizon(obs.gimbal.V_R_Gt, obs.attitude.roll_rad, obs.attitude.pitch_rad)
        p_N = gt.W_T_N.inverse() @ p
        uv_N = env.K_nav.project(p_N)
        uv_I = model.nav_to_ins(uv_N, p_N[2], G_R_Gt)
        _, ids = env.render_inspection_truth()
        mask = ids == env.world.geom_names.index(f"probe_sphere{k}")
        assert mask.sum() > 2000
        assert np.linalg.norm(_centroid(mask) - uv_I) < 0.5, (k, _centroid(mask), uv_I)
        # The non-idealities are real: the raw model with reported angles misses by many pixels.
        raw = env.true_model(fold_zero_offsets=False).nav_to_ins(uv_N, p_N[2], G_R_Gt)
        assert np.linalg.norm(raw - uv_I) > 20


@pytest.mark.parametrize("mode", ["follow", "lock"])
def test_commanded_angles_point_the_optical_axis_where_the_model_says(mode):
    env = _env(probe_scene(3.0), gimbal={"mode": mode, "zero_offset_deg": (0.5, 0.0, -0.7)})
    env.reset()
    pan, tilt = math.radians(17.0), math.radians(-23.0)
    cmd = GimbalCommand.body(pan, tilt) if mode == "follow" else GimbalCommand.horizon(tilt, pan)
    env.step(cmd)
    for _ in range(45):  # 1.5 s
        obs = env.step()
    gt = env.ground_truth()
    model = env.true_model()
    if mode == "follow":
        G_R_Gt = gimbal_rotation(pan, tilt)
    else:  # the commanded horizon attitude, seen from the body with this moment's vehicle attitude
        G_R_Gt = body_from_horizon(gimbal_rotation(pan, tilt), obs.attitude.roll_rad, obs.attitude.pitch_rad)
    origin_G, axis_G = model.optical_axis_in_G(G_R_Gt)
    # The model's G is the calibrated one (pan zero-offset folded in): reach W through N, which is physical.
    W_T_G_model = gt.W_T_N @ model.G_T_N.inverse()
    predicted_W = W_T_G_model.R @ axis_G
    true_W = gt.W_T_I.R[:, 2]
    assert np.linalg.norm(W_T_G_model @ origin_G - gt.W_T_I.t) < 1e-6
    err_deg = math.degrees(math.acos(min(1.0, float(predicted_W @ true_W))))
    assert err_deg < 0.05
    # And the axis really moved there (not a model that follows whatever the gimbal did).
    assert math.degrees(math.acos(float(true_W @ gt.W_T_N.R[:, 2]))) > 20
    env.close()


def test_mujoco_camera_to_opencv_frames():
    env = _env(probe_scene(3.0), gimbal={"mode": "follow"})
    env.reset()
    gt = env.ground_truth()
    W_R_B = gt.W_T_B.R
    # Navigation camera: z_N along the body forward axis (up to the 4 deg mount pitch), x_N right, y_N down.
    assert math.degrees(math.acos(gt.W_T_N.R[:, 2] @ W_R_B[:, 0])) < 4.5
    assert gt.W_T_N.R[:, 0] @ W_R_B[:, 1] > 0.99  # FRD y is right
    assert gt.W_T_N.R[:, 1] @ np.array([0.0, 0.0, -1.0]) > 0.99  # image down is world down
    # W_R_N = W_R_mjcam @ diag(1, -1, -1)
    W_R_mj = env.world.data.cam_xmat[env.world.cam_nav].reshape(3, 3)
    assert np.allclose(gt.W_T_N.R, W_R_mj @ np.diag([1.0, -1.0, -1.0]))
    # G_T_N exported equals the rendered geometry: G_T_N = W_T_G^-1 W_T_N.
    assert np.allclose((gt.W_T_G.inverse() @ gt.W_T_N).matrix, env.true_model().G_T_N.matrix, atol=1e-9)
    # The attitude report's NED quaternion agrees with W_T_B through NED_R_W.
    obs = env.step()
    gt = env.ground_truth()
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(obs.attitude.quat_wxyz, scalar_first=True).as_matrix()
    assert np.allclose(R, NED_R_W @ gt.W_T_B.R, atol=1e-9)
    assert math.isclose(obs.attitude.yaw_rad, math.pi / 2, abs_tol=1e-3)  # facing +x_W = East
    env.close()


def test_intrinsics_match_the_mujoco_cameras(sphere_env):
    m = sphere_env.world.model
    w = sphere_env.world
    assert math.isclose(m.cam_fovy[w.cam_nav], 104.82, abs_tol=0.01)
    assert math.isclose(sphere_env.K_nav.fx, 184.75, abs_tol=0.01)
    assert math.isclose(sphere_env.K_ins.fx, 6089.19, abs_tol=0.01)
    assert tuple(m.cam_resolution[w.cam_ins]) == (1280, 720)
    assert m.vis.global_.offwidth >= 1280 and m.vis.global_.offheight >= 720
    near = m.vis.map.znear * m.stat.extent
    far = m.vis.map.zfar * m.stat.extent
    assert near < 0.2 and far > 19.0


def test_renderer_refuses_another_thread(sphere_env):
    sphere_env.render_inspection()  # created here, in the main thread
    errors = []

    def other():
        try:
            sphere_env.render_inspection()
        except SimError as e:
            errors.append(str(e))

    t = threading.Thread(target=other, name="worker")
    t.start()
    t.join()
    assert errors and "thread" in errors[0] and "worker" in errors[0]


def test_osmesa_fallback_renders_the_same_view():
    """With MUJOCO_GL=osmesa (the fallback when EGL is missing) the renderer works and sees the same scene."""
    import ctypes.util
    import subprocess
    import sys

    if ctypes.util.find_library("OSMesa") is None:
        pytest.skip("libOSMesa not installed (make install installs libosmesa6)")
    code = (
        "import numpy as np\n"
        "from microinspect.sim.env import SimConfig, SimEnv\n"
        "env = SimEnv(SimConfig(scene='probe', render={'segmentation': True}))\n"
        "obs = env.reset()\n"
        "print(env._nav_renderer.backend, float(obs.nav.depth_m[240, 320]), int((env.ground_truth().nav_target_mask).sum()))\n"
    )
    import os

    env = dict(os.environ, MUJOCO_GL="osmesa")
    env.pop("PYOPENGL_PLATFORM", None)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    backend, depth, target_px = out.stdout.splitlines()[0].split()
    assert backend == "osmesa"
    assert abs(float(depth) - 2.84) < 1e-3
    assert int(target_px) > 10000
    assert "Exception ignored" not in out.stderr  # contexts are closed before the interpreter exits


def test_zoom_changes_the_inspection_intrinsics_and_the_render_follows(sphere_env):
    """A settable field of view: after zooming out to 24 deg the model with the new K_ins still predicts the
    sphere in the rendered inspection image (< 0.5 px), and the sphere looks half as large as at 12 deg."""
    env = sphere_env
    p = np.array(SPHERES_W[0])
    obs = env.step(env.pointing_angles(p))
    for _ in range(45):
        obs = env.step()
    geom = env.world.geom_names.index("probe_sphere0")
    area_12 = (env.render_inspection_truth()[1] == geom).sum()
    try:
        K = env.set_inspection_hfov(24.0)
        assert K.width == 1280 and math.isclose(K.fx, 640 / math.tan(math.radians(12.0)), rel_tol=1e-9)
        assert env.K_ins is K and env.true_model().K_ins is K
        gt = env.ground_truth()
        G_R_Gt = body_from_horizon(obs.gimbal.V_R_Gt, obs.attitude.roll_rad, obs.attitude.pitch_rad)
        p_N = gt.W_T_N.inverse() @ p
        uv_I = env.true_model().nav_to_ins(env.K_nav.project(p_N), p_N[2], G_R_Gt)
        mask = env.render_inspection_truth()[1] == geom
        assert np.linalg.norm(_centroid(mask) - uv_I) < 0.5
        assert 0.2 < mask.sum() / area_12 < 0.3  # (tan 6 / tan 12)^2 = 0.245
        assert env.render_inspection().shape == (720, 1280, 3)
        with pytest.raises(InputError, match="hfov"):
            env.set_inspection_hfov(0.5)
    finally:
        env.set_inspection_hfov(12.0)
    assert math.isclose(env.K_ins.fx, 6089.19, abs_tol=0.01)


@pytest.mark.parametrize("rows", [None, (5, 21)])
def test_sky_painting_matches_the_per_pixel_formula(rows):
    """The sky painter (row block by row block, masked copies) gives the bytes of the masked per-pixel formula,
    with sky everywhere or in a band of rows only (the ground below, as a navigation frame has it)."""
    from types import SimpleNamespace

    from microinspect.sim.render import CameraRenderer

    rng = np.random.default_rng(5)
    h, w = 48, 64
    planes = [rng.uniform(-1, 1, (h, w)).astype(np.float32) for _ in range(3)]
    fake = SimpleNamespace(_ray_flat=tuple(p.ravel() for p in planes))
    R = gimbal_rotation(0.3, -0.4).astype(np.float32)  # any rotation
    sky = np.flipud(rng.random((h, w)) < 0.4)  # a flipped view, as render() passes it
    if rows is not None:
        sky[:rows[0]] = False
        sky[rows[1]:] = False
    rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    expected = rgb.copy()
    up = np.clip(R[2, 0] * planes[0][sky] + R[2, 1] * planes[1][sky] + R[2, 2] * planes[2][sky], 0.0, 1.0)[:, None]
    horizon = np.array([225.0, 232.0, 240.0], dtype=np.float32)
    zenith = np.array([120.0, 160.0, 215.0], dtype=np.float32)
    expected[sky] = (horizon + (zenith - horizon) * np.sqrt(up)).astype(np.uint8)
    CameraRenderer._paint_sky(fake, rgb, sky, R.ravel())
    np.testing.assert_array_equal(rgb, expected)
