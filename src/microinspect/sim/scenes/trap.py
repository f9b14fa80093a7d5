"""Greenhouse scene: a yellow sticky trap board on a post, insects of 1-2 mm stuck to it, benches and plants around.

Layout (W: z up, z = 0 is the greenhouse floor): the board (1.0 m wide along y, 0.5 m tall, 4 mm thick) stands
in the plane x = 0 with its centre at about 1.35 m height, its sticky face towards -x. A grey steel post behind it
carries it. The drone starts 1.5 m in front of the board (x = -1.5), looking along +x, in an aisle kept free of
benches (|y| < 0.9 m ahead of the board). Benches with potted plants stand behind the board and along both sides
of the aisle; the plants are green and the flowers pink, red or white, never yellow, so the board owns the yellow
hue band in the navigation view.

At 1.5 m the 12 deg inspection camera (fx 6089 px) resolves 0.23-0.25 mm per pixel: a 1.5 mm whitefly spans ~6 px,
but the smallest thrips (about 1.35 mm) asks for 0.226 mm/px, which the report says would need <= 1.31 m. The
stand-off stays at 1.5 m: flown from 1.25 m (0.19-0.22 mm/px, 5 x 5 windows) the mosaic's error went 0.31 / 0.44
/ 0.39 / 0.42 -> 0.43 / 1.66 / 1.61 / 1.78 inspection px on scene seeds 0 / 1 / 20 / 21 (docs/report.md,
"Resolution certified"). The navigation camera (fx 184.75 px) sees the board as ~123 x 62 px, about 3 x 3
windows of 38 x 21 px.
"""

from __future__ import annotations

import math

import numpy as np

from microinspect.sim import textures
from microinspect.sim.scenes.base import (
    GROUP_CLUTTER,
    GROUP_MICRO,
    GROUP_TARGET,
    MicroTarget,
    MjcfWriter,
    Scene,
    box_mesh,
    ellipsoid_mesh,
    frame_from_normal,
    merge_meshes,
    place,
    tube_mesh,
)

NAME = "trap"
BOARD_WIDTH_M = 1.0  # along y
BOARD_HEIGHT_M = 0.5  # along z
BOARD_THICKNESS_M = 0.004
GRID_M = 0.025  # printed grid pitch of commercial sticky traps
STAND_OFF_M = 1.5  # from the board's face (module docstring)
#: Yellow board in OpenCV HSV: H ~27, S ~245, V >= ~150 once lit. Leaves sit at H >= 40, pots at H <= 12.
HSV_RANGE = ((20, 150, 90), (34, 255, 255))


def _insect_meshes(w: MjcfWriter, rng: np.random.Generator) -> dict[str, list[tuple[str, np.ndarray]]]:
    """Low-poly meshes shared by the insects, a few size variants per kind: kind -> [(mesh name, semi-axes)]."""
    out: dict[str, list[tuple[str, np.ndarray]]] = {"whitefly": [], "whitefly_body": [], "thrips": [],
                                                    "fungus_gnat": [], "gnat_wing": []}
    for k in range(3):
        wf = np.array([rng.uniform(0.7e-3, 0.9e-3), rng.uniform(0.42e-3, 0.52e-3), 0.24e-3])
        out["whitefly"].append((w.mesh(f"whitefly_mesh{k}", *ellipsoid_mesh(wf, 10, 4)), wf))
        body = wf * [0.55, 0.30, 0.9]
        out["whitefly_body"].append((w.mesh(f"whitefly_body_mesh{k}", *ellipsoid_mesh(body, 8, 4)), body))
        th = np.array([rng.uniform(0.65e-3, 0.9e-3), rng.uniform(0.14e-3, 0.19e-3), 0.13e-3])
        out["thrips"].append((w.mesh(f"thrips_mesh{k}", *ellipsoid_mesh(th, 8, 4)), th))
    gn = np.array([1.15e-3, 0.28e-3, 0.26e-3])
    out["fungus_gnat"].append((w.mesh("gnat_mesh", *ellipsoid_mesh(gn, 8, 4)), gn))
    wing = np.array([0.9e-3, 0.35e-3, 0.08e-3])
    out["gnat_wing"].append((w.mesh("gnat_wing_mesh", *ellipsoid_mesh(wing, 8, 3)), wing))
    return out


def _insect(w: MjcfWriter, name: str, kind: str, centre_on_face: np.ndarray, yaw: float,
            rng: np.random.Generator, mats: dict[str, str], meshes) -> MicroTarget:
    """Write the geoms of one insect stuck in the glue at ``centre_on_face`` (a point on the front face)."""
    n = np.array([-1.0, 0.0, 0.0])
    t = np.array([0.0, math.cos(yaw), math.sin(yaw)])  # in-plane heading of the body's long axis
    R = frame_from_normal(n, t)  # local x along the body, z out of the board
    v = int(rng.integers(0, 3))
    if kind == "whitefly":
        mesh, (a, b, c) = meshes["whitefly"][v]
        # Sunk to 30% of its height into the glue: proud of the face, no coplanar surfaces to z-fight.
        p = centre_on_face + n * (0.4 * c)
        full = w.geom(name, "mesh", None, p, R=R, mesh=mesh, material=mats["whitefly"], group=GROUP_MICRO)
        body_mesh, _ = meshes["whitefly_body"][v]
        w.geom(f"{name}_body", "mesh", None, p + n * (0.5 * c), R=R, mesh=body_mesh,
               material=mats["whitefly_body"], group=GROUP_MICRO)
        size = 2 * a
    elif kind == "thrips":
        mesh, (a, b, c) = meshes["thrips"][v]
        p = centre_on_face + n * (0.4 * c)
        full = w.geom(name, "mesh", None, p, R=R, mesh=mesh, material=mats["thrips"], group=GROUP_MICRO)
        size = 2 * a
    else:  # fungus gnat: black body and two grey wings splayed backwards
        mesh, (a, b, c) = meshes["fungus_gnat"][0]
        p = centre_on_face + n * (0.4 * c)
        full = w.geom(name, "mesh", None, p, R=R, mesh=mesh, material=mats["gnat"], group=GROUP_MICRO)
        wing_mesh, _ = meshes["gnat_wing"][0]
        for side, sgn in (("l", 1.0), ("r", -1.0)):
            ang = sgn * math.radians(25.0)
            tw = math.cos(ang) * R[:, 0] + math.sin(ang) * R[:, 1]
            pw = p - tw * 0.8e-3 + n * 0.05e-3
            w.geom(f"{name}_wing_{side}", "mesh", None, pw, R=frame_from_normal(n, tw), mesh=wing_mesh,
                   material=mats["gnat_wing"], group=GROUP_MICRO)
        size = 2 * a + 0.6e-3
    return MicroTarget(full, p, float(size), kind, n)


def _shared_clutter_meshes(w: MjcfWriter) -> dict[str, str]:
    pot_c = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.14]])
    return {
        "pot": w.mesh("pot_mesh", *tube_mesh(pot_c, np.array([0.06, 0.08]), 12)),
        "flower": w.mesh("flower_mesh", *ellipsoid_mesh([0.04, 0.04, 0.02], 10, 4)),
    }


def _plant(w: MjcfWriter, name: str, base: np.ndarray, rng: np.random.Generator, mats: dict[str, str],
           shared: dict[str, str]) -> None:
    """A potted plant: terracotta pot, one mesh of stem and green leaves, sometimes a flower."""
    w.geom(f"{name}_pot", "mesh", None, base, mesh=shared["pot"], material=mats["pot"], group=GROUP_CLUTTER)
    top_z = 0.14
    height = rng.uniform(0.18, 0.32)
    stem = tube_mesh(np.array([[0.0, 0.0, top_z - 0.02], [0.0, 0.0, top_z + height]]), np.array([0.008, 0.006]), 6)
    parts = [stem]
    for _ in range(int(rng.integers(3, 6))):
        az = rng.uniform(0, 2 * math.pi)
        z = top_z + rng.uniform(0.3, 0.9) * height
        d = np.array([math.cos(az), math.sin(az), 0.35])
        R = frame_from_normal([0.0, 0.0, 1.0], d)
        leaf = ellipsoid_mesh([rng.uniform(0.06, 0.09), 0.035, 0.008], 8, 4)
        parts.append((place(leaf[0], R, np.array([0.0, 0.0, z]) + d * 0.07), leaf[1]))
    foliage = w.mesh(f"{name}_foliage_mesh", *merge_meshes(parts))
    w.geom(f"{name}_foliage", "mesh", None, base, mesh=foliage,
           material=mats["leaf_a" if rng.random() < 0.5 else "leaf_b"], group=GROUP_CLUTTER)
    if rng.random() < 0.6:
        flower = ("flower_pink", "flower_red", "flower_white")[int(rng.integers(0, 3))]
        w.geom(f"{name}_flower", "mesh", None, base + [0, 0, top_z + height + 0.01], mesh=shared["flower"],
               material=mats[flower], group=GROUP_CLUTTER)


def _bench(w: MjcfWriter, name: str, x0: float, x1: float, y0: float, y1: float, rng: np.random.Generator,
           mats: dict[str, str], shared: dict[str, str]) -> None:
    """A greenhouse bench (top at 0.75 m) with a grid of potted plants."""
    top_z = 0.75
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    w.geom(f"{name}_top", "box", [(x1 - x0) / 2, (y1 - y0) / 2, 0.015], [cx, cy, top_z - 0.015],
           material=mats["bench"], group=GROUP_CLUTTER)
    for i, (lx, ly) in enumerate(((x0, y0), (x0, y1), (x1, y0), (x1, y1))):
        lx += 0.04 if lx == x0 else -0.04
        ly += 0.04 if ly == y0 else -0.04
        w.geom(f"{name}_leg{i}", "box", [0.02, 0.02, (top_z - 0.03) / 2], [lx, ly, (top_z - 0.03) / 2],
               material=mats["steel"], group=GROUP_CLUTTER)
    nx = max(1, int((x1 - x0) / 0.3))
    ny = max(1, int((y1 - y0) / 0.3))
    k = 0
    for i in range(nx):
        for j in range(ny):
            px = x0 + (i + 0.5) * (x1 - x0) / nx + rng.uniform(-0.03, 0.03)
            py = y0 + (j + 0.5) * (y1 - y0) / ny + rng.uniform(-0.03, 0.03)
            _plant(w, f"{name}_plant{k}", np.array([px, py, top_z]), rng, mats, shared)
            k += 1


def build(rng: np.random.Generator) -> Scene:
    w = MjcfWriter(NAME)
    board_z = 1.35 + rng.uniform(-0.05, 0.05)
    centre = np.array([0.0, 0.0, board_z])
    front_x = -BOARD_THICKNESS_M / 2

    trap_tex = w.png_texture("board_tex", textures.png_bytes(textures.sticky_trap_tile(rng, 512, cells=4)))
    mats = {
        "board": w.material("board", texture=trap_tex, specular=0.15, shininess=0.3),
        "whitefly": w.material("whitefly", (0.97, 0.97, 0.95, 1), specular=0.05),
        "whitefly_body": w.material("whitefly_body", (0.92, 0.88, 0.60, 1), specular=0.05),
        "thrips": w.material("thrips", (0.20, 0.14, 0.08, 1), specular=0.2),
        "gnat": w.material("gnat", (0.06, 0.06, 0.06, 1), specular=0.3),
        "gnat_wing": w.material("gnat_wing", (0.55, 0.55, 0.58, 1), specular=0.4),
        "steel": w.material("steel", (0.55, 0.56, 0.58, 1), specular=0.3),
        "bench": w.material("bench", (0.75, 0.76, 0.78, 1), specular=0.2),
        "pot": w.material("pot", (0.62, 0.30, 0.16, 1)),
        "stem": w.material("stem", (0.20, 0.40, 0.12, 1)),
        "leaf_a": w.material("leaf_a", (0.16, 0.42, 0.12, 1)),
        "leaf_b": w.material("leaf_b", (0.13, 0.45, 0.20, 1)),
        "flower_pink": w.material("flower_pink", (0.90, 0.40, 0.65, 1)),
        "flower_red": w.material("flower_red", (0.80, 0.10, 0.15, 1)),
        "flower_white": w.material("flower_white", (0.95, 0.95, 0.93, 1)),
    }

    # --- the target: the board ---------------------------------------------------------------------------
    w.comment("sticky trap board (target surface)")
    V, F, UV = box_mesh([BOARD_THICKNESS_M / 2, BOARD_WIDTH_M / 2, BOARD_HEIGHT_M / 2], 4 * GRID_M)
    board_mesh = w.mesh("board_mesh", V, F, UV)
    board = w.geom("board", "mesh", None, centre, mesh=board_mesh, material=mats["board"], group=GROUP_TARGET)

    # --- post, clamp and hanger (not target) -------------------------------------------------------------
    w.comment("post and clamp")
    post_x = BOARD_THICKNESS_M / 2 + 0.025
    post_top = board_z + BOARD_HEIGHT_M / 2 - 0.03
    w.geom("post", "cylinder", [0.02, post_top / 2], [post_x, 0.0, post_top / 2], material=mats["steel"],
           group=GROUP_CLUTTER)
    w.geom("post_foot", "cylinder", [0.15, 0.01], [post_x, 0.0, 0.01], material=mats["steel"], group=GROUP_CLUTTER)
    w.geom("clamp", "box", [0.012, 0.08, 0.02], [BOARD_THICKNESS_M / 2 + 0.012, 0.0, board_z + 0.1],
           material=mats["steel"], group=GROUP_CLUTTER)

    # --- insects -----------------------------------------------------------------------------------------
    w.comment("insects (micro-targets)")
    insect_meshes = _insect_meshes(w, rng)
    counts = {"whitefly": int(rng.integers(80, 141)), "thrips": int(rng.integers(8, 16)),
              "fungus_gnat": int(rng.integers(3, 7))}
    margin = 0.012
    placed: list[np.ndarray] = []
    targets: list[MicroTarget] = []
    for kind, count in counts.items():
        for i in range(count):
            for _ in range(200):  # rejection sampling: at least 6 mm between insect centres
                y = rng.uniform(-BOARD_WIDTH_M / 2 + margin, BOARD_WIDTH_M / 2 - margin)
                z = board_z + rng.uniform(-BOARD_HEIGHT_M / 2 + margin, BOARD_HEIGHT_M / 2 - margin)
                q = np.array([front_x, y, z])
                if all(np.linalg.norm(q - o) > 0.006 for o in placed):
                    break
            placed.append(q)
            targets.append(_insect(w, f"{kind}{i:02d}", kind, q, rng.uniform(0, 2 * math.pi), rng, mats, insect_meshes))

    # --- benches with plants (clutter); the aisle in front of the board stays free --------------------------
    w.comment("benches and plants")
    shared = _shared_clutter_meshes(w)
    _bench(w, "bench_back", 0.35, 1.25, -1.6, 1.6, rng, mats, shared)
    _bench(w, "bench_left", -2.6, -0.2, 1.0, 1.9, rng, mats, shared)
    _bench(w, "bench_right", -2.6, -0.2, -1.9, -1.0, rng, mats, shared)
    for i, y in enumerate((-2.4, 2.4)):
        w.geom(f"frame_pillar{i}", "box", [0.04, 0.04, 1.6], [1.8, y, 1.6], material=mats["bench"],
               group=GROUP_CLUTTER)

    start = np.array([-STAND_OFF_M, 0.0, board_z])
    return w.scene(
        NAME, target_geoms=(board,), micro_targets=targets, start_position_W=start, facing_W=centre,
        target_center_W=np.array([front_x, 0.0, board_z]),
        extent_m=3.6,
        description=(
            "Greenhouse: a 1.0 x 0.5 m yellow sticky trap on a steel post with "
            f"{counts['whitefly']} whiteflies, {counts['thrips']} thrips and {counts['fungus_gnat']} fungus gnats "
            "(1-3 mm) stuck to its front, benches with potted plants around; stand-off 1.5 m."
        ),
        hsv_range=HSV_RANGE,
        depth_range_m=(0.9, 2.2),
    )
