"""The simulator's scenes: each compiles in MuJoCo on its own, names are unique and grouped, the ground truth
matches the geometry (micro-targets visible from the stand-off and just proud of the target surface), the target
is segmentable by its recorded HSV + depth range, the sizes give the paper's windows, and one seed gives one
scene."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

pytest.importorskip("mujoco")
from microinspect.sim.render import import_mujoco  # noqa: E402  (sets MUJOCO_GL before the first import)

mujoco = import_mujoco()

from microinspect.errors import InputError, SimError  # noqa: E402
from microinspect.geometry import Intrinsics  # noqa: E402
from microinspect.sim.scenes import SCENES, build_scene, standalone_xml  # noqa: E402
from microinspect.sim.scenes.base import GROUP_CLUTTER, GROUP_MICRO, GROUP_TARGET  # noqa: E402

K_NAV = Intrinsics.from_hfov(640, 480, 120.0)
K_INS = Intrinsics.from_hfov(1280, 720, 12.0)
WINDOW_PX = (K_NAV.fx / K_INS.fx * 1280, K_NAV.fy / K_INS.fy * 720)  # (38.8, 21.8): the paper's window
STAND_OFF_M = {"tree": 3.0, "car": 3.0, "trap": 1.5}
#: Minimum extent of the target in the navigation view, in windows (across, tall).
MIN_WINDOWS = {"tree": (1.9, 6.0), "car": (5.0, 2.5), "trap": (2.5, 2.5)}


@pytest.fixture(scope="module", params=SCENES)
def built(request):
    scene = build_scene(request.param, np.random.default_rng(7))
    model = mujoco.MjModel.from_xml_string(standalone_xml(scene), scene.assets)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return scene, model, data


def _renderer(model, width: int, height: int):
    """The simulator's own offscreen renderer (one GL context per renderer, as the environment uses it; mixing
    it with ``mujoco.Renderer`` in one process is fragile) on the standalone camera, ground plane included."""
    from microinspect.sim.render import CameraRenderer

    try:
        return CameraRenderer(model, model.camera("standoff").id, width, height, show_groups=(0, 1, 2, 3))
    except SimError as e:  # no OpenGL here: the geometry tests still run
        pytest.skip(f"offscreen rendering unavailable: {e}")


@pytest.fixture(scope="module")
def nav_renders(built):
    """RGB, depth and geom ids of the standalone scene from the stand-off with the navigation camera's
    intrinsics (640x480, 120 deg HFOV: fovy 104.8 deg)."""
    scene, model, data = built
    model.cam_fovy[model.camera("standoff").id] = K_NAV.vfov_deg
    mujoco.mj_forward(model, data)
    r = _renderer(model, K_NAV.width, K_NAV.height)
    try:
        rgb, depth = r.render(data, rgb=True, depth=True)
        seg = r.segmentation(data)
    finally:
        r.close()
    return rgb, depth, seg


def _ids(model, names) -> list[int]:
    return [model.geom(n).id for n in names]


# --- registry -------------------------------------------------------------------------------------------------

def test_registry_lists_three_scenes():
    assert SCENES == ("tree", "car", "trap")


def test_unknown_scene_lists_names():
    with pytest.raises(SimError, match="tree, car, trap"):
        build_scene("forest", np.random.default_rng(0))


def test_rng_must_be_generator():
    with pytest.raises(InputError, match="Generator"):
        build_scene("trap", 3)


@pytest.mark.parametrize("name", SCENES)
def test_same_seed_same_scene_other_seed_other_scene(name):
    a = build_scene(name, np.random.default_rng(3))
    b = build_scene(name, np.random.default_rng(3))
    c = build_scene(name, np.random.default_rng(4))
    assert a.worldbody_xml == b.worldbody_xml and a.assets_xml == b.assets_xml and a.assets == b.assets
    assert [t.position_W.tolist() for t in a.micro_targets] == [t.position_W.tolist() for t in b.micro_targets]
    assert a.worldbody_xml != c.worldbody_xml


# --- structure ------------------------------------------------------------------------------------------------

def test_geom_names_unique_grouped_and_accounted_for(built):
    scene, model, _ = built
    names = [model.geom(i).name for i in range(model.ngeom)]
    assert all(names), "every geom is named"
    assert len(set(names)) == len(names)
    own = [n for n in names if not n.startswith("standalone_")]
    assert all(n.startswith(scene.name + "_") for n in own)
    assert set(own) == set(scene.target_geoms) | set(scene.micro_target_geoms) | set(scene.clutter_geoms)
    assert not set(scene.target_geoms) & set(scene.clutter_geoms)
    for group, listed in ((GROUP_TARGET, scene.target_geoms), (GROUP_MICRO, scene.micro_target_geoms),
                          (GROUP_CLUTTER, scene.clutter_geoms)):
        assert all(model.geom(g).group[0] == group for g in listed)
    for t in scene.micro_targets:
        assert t.name in scene.micro_target_geoms
    for g in range(model.ngeom):
        collides = model.geom_contype[g] or model.geom_conaffinity[g]
        assert bool(collides) == (model.geom(g).name not in scene.micro_target_geoms)
    assert len({t.name for t in scene.micro_targets}) == len(scene.micro_targets)
    assert len(scene.micro_targets) >= 5
    assert scene.assets and all(f in scene.assets_xml for f in scene.assets)


def _world_aabbs(model, data) -> np.ndarray:
    """(ngeom, 2, 3) world-axis-aligned boxes (min, max) of every geom from MuJoCo's local AABBs."""
    out = np.empty((model.ngeom, 2, 3))
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)
    for g in range(model.ngeom):
        c, h = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        R = data.geom_xmat[g].reshape(3, 3)
        corners = (c + signs * h) @ R.T + data.geom_xpos[g]
        out[g] = corners.min(0), corners.max(0)
    return out


def test_nothing_below_ground_and_all_inside_extent(built):
    scene, model, data = built
    boxes = _world_aabbs(model, data)
    own = [g for g in range(model.ngeom) if not model.geom(g).name.startswith("standalone_")]
    assert boxes[own, 0, 2].min() >= -1e-4, "z = 0 is ground level: no scene geom goes below it"
    corners = np.concatenate([boxes[own, 0], boxes[own, 1]])
    assert np.linalg.norm(corners - scene.target_center_W, axis=1).max() <= scene.extent_m * 1.05
    assert np.linalg.norm(scene.start_position_W - scene.target_center_W) < scene.extent_m


def test_start_pose_faces_target_at_stand_off_in_free_space(built):
    scene, model, data = built
    assert scene.stand_off_m == pytest.approx(STAND_OFF_M[scene.name], abs=0.1)
    d = scene.target_center_W - scene.start_position_W
    assert math.atan2(d[1], d[0]) == pytest.approx(scene.start_yaw_rad, abs=1e-9)
    # The drone (about 0.5 m across) starts clear of everything: no surface within 0.8 m in 98 directions.
    rng = np.random.default_rng(0)
    dirs = rng.standard_normal((98, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    gid = np.zeros(1, np.int32)
    for v in dirs:
        dist = mujoco.mj_ray(model, data, scene.start_position_W, v, None, 1, -1, gid)
        assert dist < 0 or dist > 0.8, f"{model.geom(int(gid[0])).name} is {dist:.2f} m from the start point"
    # Looking from the start towards the target's centre hits the target surface first, at the stand-off.
    fwd = d / np.linalg.norm(d)
    dist = mujoco.mj_ray(model, data, scene.start_position_W, fwd, None, 1, -1, gid)
    assert model.geom(int(gid[0])).name in scene.target_geoms
    assert dist * math.hypot(fwd[0], fwd[1]) == pytest.approx(STAND_OFF_M[scene.name], abs=0.1)


def test_micro_targets_visible_from_stand_off_and_just_proud_of_the_surface(built):
    scene, model, data = built
    eye = scene.start_position_W
    gid = np.zeros(1, np.int32)
    no_micro = np.array([1, 0, 1, 0, 0, 0], np.uint8)  # target surface and clutter, not micro-targets
    for t in scene.micro_targets:
        to = t.position_W - eye
        rng_m = np.linalg.norm(to)
        v = to / rng_m
        d_micro = mujoco.mj_ray(model, data, eye, v, None, 1, -1, gid)
        first = model.geom(int(gid[0])).name
        assert first == t.name or first.startswith(t.name + "_"), f"{t.name} hidden behind {first}"
        d_surf = mujoco.mj_ray(model, data, eye, v, no_micro, 1, -1, gid)
        assert model.geom(int(gid[0])).name in scene.target_geoms, f"{t.name} is not on the target surface"
        # proud (in front of the surface, no z-fighting) but touching it: at most its own thickness, measured
        # along the surface normal
        height = (d_surf - d_micro) * abs(t.normal_W @ v)
        assert 0.1e-3 < height < 7e-3, (t.name, height)
        assert abs(d_surf - rng_m) < t.size_m
        assert t.normal_W @ v < -0.5, "the target faces the stand-off"
        # Resolved by the 12 deg inspection camera: at least 4 px (1 mm at 1.5 m).
        assert t.size_m * K_INS.fx / rng_m >= 4.0


def test_render_budget(built):
    """Hundreds of finely tessellated primitives would dominate the software renderer: small things are meshes."""
    scene, model, _ = built
    curved = {mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_CAPSULE,
              mujoco.mjtGeom.mjGEOM_CYLINDER}
    n_curved = sum(int(model.geom_type[g]) in {int(c) for c in curved} for g in range(model.ngeom))
    assert n_curved <= 40
    assert model.nmeshface <= 150_000


# --- rendering ------------------------------------------------------------------------------------------------

def test_target_segments_by_hsv_and_depth_range(built, nav_renders):
    cv2 = pytest.importorskip("cv2")
    scene, model, _ = built
    rgb, depth, seg = nav_renders
    truth = np.isin(seg, _ids(model, scene.target_geoms + scene.micro_target_geoms))
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    lo, hi = (np.array(x) for x in scene.hsv_range)
    pred = np.all((hsv >= lo) & (hsv <= hi), axis=2)
    pred &= (depth > scene.depth_range_m[0]) & (depth < scene.depth_range_m[1])
    # Anti-aliased RGB blends colours along every silhouette while the segmentation does not: judge the pixels
    # more than one pixel away from a boundary.
    kernel = np.ones((3, 3), np.uint8)
    t8 = truth.astype(np.uint8)
    interior = (cv2.erode(t8, kernel) == 1) | (cv2.dilate(t8, kernel) == 0)
    tp = (pred & truth & interior).sum()
    recall = tp / (truth & interior).sum()
    precision = tp / max((pred & interior).sum(), 1)
    assert recall > 0.97 and precision > 0.97, (recall, precision)
    assert (depth[truth] > scene.depth_range_m[0]).all() and (depth[truth] < scene.depth_range_m[1]).all()


def test_target_spans_the_papers_windows(built, nav_renders):
    scene, model, _ = built
    _, _, seg = nav_renders
    truth = np.isin(seg, _ids(model, scene.target_geoms))
    rows, cols = np.nonzero(truth)
    across = (cols.max() - cols.min() + 1) / WINDOW_PX[0]
    tall = (rows.max() - rows.min() + 1) / WINDOW_PX[1]
    need_across, need_tall = MIN_WINDOWS[scene.name]
    assert across >= need_across and tall >= need_tall, (across, tall)
    # and the target is not cut by the image border
    assert rows.min() > 0 and cols.min() > 0 and cols.max() < K_NAV.width - 1


def test_render_time_is_printed(built, nav_renders):
    """Not asserted (machines differ): the navigation frame cost of the scene alone, for the record."""
    scene, model, data = built
    r = _renderer(model, K_NAV.width, K_NAV.height)
    try:
        r.render(data)
        t0 = time.perf_counter()
        for _ in range(5):
            r.render(data, rgb=True, depth=True)
        dt = (time.perf_counter() - t0) / 5
    finally:
        r.close()
    print(f"\n{scene.name}: {model.ngeom} geoms, {model.nmeshface} mesh faces, RGB + depth 640x480 {dt * 1e3:.1f} ms")
    assert dt > 0
