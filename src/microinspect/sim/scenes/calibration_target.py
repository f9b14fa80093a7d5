"""A printed ArUco calibration marker on a stand, as a simulator scene.

The marker is a thin box (5 mm) whose front face carries the image of ``cv2.aruco.generateImageMarker`` with a
white quiet zone of one marker cell on every side (the detector needs it), as a PNG texture with explicit texture
coordinates; the other faces show the white margin. A thin grey post holds it from the ground. Nothing is
downloaded.

Marker frame M (as :mod:`microinspect.calibration.targets`): origin at the centre of the black square, x right,
y up, z out of the printed face towards the viewer. :func:`marker_pose_facing` builds ``W_T_M`` for a marker
centred at a point and facing another; :func:`calibration_scene` writes one scene with the marker at a pose.

The scene's target surface (group 0) is the marker board itself; the drone starts at ``start_position_W``
looking along +x (yaw 0) unless told otherwise.
"""

from __future__ import annotations

import cv2
import numpy as np

from microinspect.calibration.targets import MarkerTarget, aruco_dictionary
from microinspect.errors import InputError
from microinspect.geometry.transforms import RigidTransform
from microinspect.sim.scenes.base import GROUP_CLUTTER, GROUP_TARGET, MjcfWriter, Scene
from microinspect.sim.textures import png_bytes

#: Quiet zone (white margin) on each side, in marker cells (one cell = side / (bits + 2)).
QUIET_CELLS = 1
_THICKNESS_M = 0.005


def marker_image(target: MarkerTarget, cell_px: int = 64) -> tuple[np.ndarray, float]:
    """The printed marker: (S, S, 3) uint8 RGB with the white quiet zone, and the printed side in metres.

    ``S = (bits + 2 + 2 * QUIET_CELLS) * cell_px``; the black square (border bits included) is ``target.side_m``.
    """
    if not isinstance(target, MarkerTarget):
        raise InputError(f"target: expected a MarkerTarget, got {type(target).__name__}")
    d = aruco_dictionary(target.dictionary)
    cells = int(d.markerSize) + 2
    img = cv2.aruco.generateImageMarker(d, target.marker_id, cells * cell_px, borderBits=1)
    q = QUIET_CELLS * cell_px
    img = cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
    printed_m = target.side_m * (cells + 2 * QUIET_CELLS) / cells
    return np.repeat(img[:, :, None], 3, axis=2), printed_m


def marker_pose_facing(centre_W, towards_W, up_W=(0.0, 0.0, 1.0)) -> RigidTransform:
    """``W_T_M`` of a marker centred at ``centre_W`` (3,) whose face (z_M) points at ``towards_W`` (3,), y_M as
    close to ``up_W`` as possible (an upright print turned to face the viewer)."""
    c = np.asarray(centre_W, dtype=float)
    z = np.asarray(towards_W, dtype=float) - c
    if c.shape != (3,) or z.shape != (3,) or not np.linalg.norm(z) > 1e-6:
        raise InputError("marker_pose_facing: expected two distinct 3-D points")
    z = z / np.linalg.norm(z)
    y = np.asarray(up_W, dtype=float)
    y = y - z * (y @ z)
    if np.linalg.norm(y) < 1e-6:
        raise InputError("marker_pose_facing: up_W is parallel to the viewing direction")
    y = y / np.linalg.norm(y)
    return RigidTransform(np.column_stack([np.cross(y, z), y, z]), c)


def _board_mesh(half_m: float, thickness_m: float):
    """A box (2 half, 2 half, thickness) with its front face at z = 0 and the back at z = -thickness: vertices
    (24, 3), faces (12, 3) counter-clockwise outside, texcoords (24, 2). The front face maps the whole texture
    (texture row 0 at the top, y = +half); every other vertex maps to a quiet-zone pixel near the corner."""
    h, t = half_m, thickness_m
    verts, faces, uvs = [], [], []

    def quad(corners, uv):
        base = len(verts)
        verts.extend(corners)
        uvs.extend(uv)
        faces.extend([[base, base + 1, base + 2], [base, base + 2, base + 3]])

    white = [[0.01, 0.01]] * 4
    # front (+z), counter-clockwise seen from +z: (-h,-h) (h,-h) (h,h) (-h,h)
    quad([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], [[0, 1], [1, 1], [1, 0], [0, 0]])
    quad([[-h, -h, -t], [-h, h, -t], [h, h, -t], [h, -h, -t]], white)  # back (-z)
    quad([[h, -h, -t], [h, h, -t], [h, h, 0], [h, -h, 0]], white)  # +x
    quad([[-h, -h, -t], [-h, -h, 0], [-h, h, 0], [-h, h, -t]], white)  # -x
    quad([[-h, h, -t], [-h, h, 0], [h, h, 0], [h, h, -t]], white)  # +y
    quad([[-h, -h, -t], [h, -h, -t], [h, -h, 0], [-h, -h, 0]], white)  # -y
    return np.array(verts, dtype=float), np.array(faces, dtype=np.int64), np.array(uvs, dtype=float)


def calibration_scene(W_T_M: RigidTransform, *, target: MarkerTarget | None = None,
                      start_position_W=(0.0, 0.0, 1.5), start_yaw_rad: float = 0.0, name: str = "calib") -> Scene:
    """A scene holding one marker at ``W_T_M`` (marker frame M, see the module docstring) on a post.

    Args:
        W_T_M: the marker's pose in W (its centre above the ground).
        target: the marker (default: DICT_4X4_50 id 23, 0.185 m).
        start_position_W: (3,) where the drone hovers.
        start_yaw_rad: the drone's heading.
        name: scene name (prefix of every MJCF name).
    """
    target = MarkerTarget() if target is None else target
    if not isinstance(W_T_M, RigidTransform):
        raise InputError(f"W_T_M: expected a RigidTransform, got {type(W_T_M).__name__}")
    img, printed_m = marker_image(target)
    half = printed_m / 2.0
    if W_T_M.t[2] - half < 0.05:
        raise InputError(f"marker centre at z = {W_T_M.t[2]:.3f} m: the print ({printed_m:.3f} m) would touch the "
                         "ground; raise it")
    w = MjcfWriter(name)
    tex = w.png_texture("marker_tex", png_bytes(img))
    mat = w.material("marker_mat", (1, 1, 1, 1), texture=tex, specular=0.0, shininess=0.0)
    V, F, UV = _board_mesh(half, _THICKNESS_M)
    mesh = w.mesh("marker_mesh", V, F, UV)
    board = w.geom("marker", "mesh", None, W_T_M.t, R=W_T_M.R, mesh=mesh, material=mat, group=GROUP_TARGET)
    # The post stands well behind the board (horizontally away from the face): a board turned to face a viewer
    # below or above it leans, and a post close behind its centre would pierce the print or show in front of it.
    away = -W_T_M.R[:, 2].copy()
    away[2] = 0.0
    away = away / np.linalg.norm(away) if np.linalg.norm(away) > 1e-6 else np.array([1.0, 0.0, 0.0])
    top = W_T_M.t + away * 0.12 - np.array([0.0, 0.0, half * 0.3])
    w.geom("post", "cylinder", [0.015], None, fromto=np.r_[top[:2], 0.0, top], rgba=(0.4, 0.4, 0.42, 1),
           group=GROUP_CLUTTER)
    start = np.asarray(start_position_W, dtype=float)
    extent = float(np.linalg.norm(W_T_M.t - start)) + 3.0
    return Scene(
        name=name, assets_xml=w.assets_xml, worldbody_xml=w.worldbody_xml, target_geoms=(board,),
        micro_targets=(), start_position_W=start, start_yaw_rad=float(start_yaw_rad), target_center_W=W_T_M.t,
        extent_m=max(5.0, extent), description=f"calibration: {target.dictionary} id {target.marker_id} "
        f"{target.side_m} m on a post", assets=dict(w.assets), clutter_geoms=tuple(w.groups[GROUP_CLUTTER]),
    )
