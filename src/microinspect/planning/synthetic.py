"""Synthetic navigation views: a surface mask and an analytic depth image, for the demo, benchmarks and tests.

Each view is ray-cast in the navigation camera's optical frame N (x right, y down, z forward) with the camera level
and looking horizontally: the ray through pixel (u, v) is ``t * K^-1 [u, v, 1]``, so the ray parameter ``t`` of the
first hit *is* the depth along the optical axis (what an RGB-D camera reports).

* :func:`trunk_view`: a tree trunk, a vertical, slightly tapered cylinder (a cone) with an optional branch stub.
* :func:`car_view`: the side of a car body, a vertical plane with a car's silhouette and wheel arches, filling
  about half of the simulation rig's 640x480 view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry.camera import Intrinsics

__all__ = ["SyntheticView", "car_view", "trunk_view"]


@dataclass(frozen=True, eq=False)
class SyntheticView:
    """A synthetic navigation frame.

    Attributes:
        mask: (H, W) bool, the target surface.
        depth_m: (H, W) float32, depth along N's optical axis in metres; off the surface NaN, or the background
            depth when one was asked for.
        description: one line saying what the view shows.
    """

    mask: np.ndarray
    depth_m: np.ndarray
    description: str


def _pixel_rays(K_nav: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Ray directions (x, y) with z = 1 for every pixel: two (H, W) arrays."""
    u = (np.arange(K_nav.width) - K_nav.cx) / K_nav.fx
    v = (np.arange(K_nav.height) - K_nav.cy) / K_nav.fy
    rx, ry = np.meshgrid(u, v)
    return rx, ry


def _nearest_root(a, b_half, c) -> np.ndarray:
    """Smaller positive root of ``a t^2 - 2 b_half t + c = 0`` (NaN when none), elementwise, for a > 0."""
    disc = b_half * b_half - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
        t1 = (b_half - sq) / a
        t2 = (b_half + sq) / a
    return np.where(t1 > 0, t1, np.where(t2 > 0, t2, np.nan))


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{name}: expected a finite value > 0, got {value!r}")
    return v


def _finish(hit: np.ndarray, t: np.ndarray, background_depth_m: float | None, description: str) -> SyntheticView:
    depth = np.where(hit, t, np.nan if background_depth_m is None else float(background_depth_m))
    return SyntheticView(hit, depth.astype(np.float32), description)


def trunk_view(
    K_nav: Intrinsics,
    distance_m: float = 3.0,
    diameter_m: float = 1.2,
    *,
    lateral_offset_m: float = 0.0,
    taper_per_m: float = 0.04,
    camera_height_m: float = 1.5,
    trunk_height_m: float = 6.0,
    branch: bool = True,
    branch_height_m: float = 3.0,
    branch_diameter_m: float = 0.22,
    branch_length_m: float = 0.7,
    background_depth_m: float | None = None,
) -> SyntheticView:
    """A tree trunk seen from the side by a level navigation camera.

    The trunk is a vertical cone (a cylinder with taper) standing on the ground; the crown starts at
    ``trunk_height_m`` and is not part of the surface. An optional branch stub sticks out horizontally to the
    right (+x in N).

    Args:
        K_nav: navigation camera intrinsics.
        distance_m: horizontal distance from the camera centre to the trunk's axis, metres.
        diameter_m: trunk diameter at the camera's height, metres.
        lateral_offset_m: the axis's offset to the right of the optical axis (x in N), metres.
        taper_per_m: diameter lost per metre of height (0 for a cylinder).
        camera_height_m: camera height above the ground, metres.
        trunk_height_m: height of the trunk's top (the crown's base) above the ground, metres.
        branch: add the branch stub.
        branch_height_m, branch_diameter_m, branch_length_m: the stub's height above the ground, diameter, and
            length from the trunk's surface, metres.
        background_depth_m: depth off the trunk; None gives NaN there.

    Returns:
        :class:`SyntheticView`.
    """
    d = _positive("distance_m", distance_m)
    r0 = _positive("diameter_m", diameter_m) / 2.0
    if d <= r0:
        raise InputError(f"trunk_view: the camera is inside the trunk (distance {d:g} m <= radius {r0:g} m)")
    y_ground = float(camera_height_m)  # N's y points down: the ground lies below the camera
    y_top = y_ground - _positive("trunk_height_m", trunk_height_m)
    xc, zc = float(lateral_offset_m), d
    k = float(taper_per_m) / 2.0  # radius grows by k per metre downwards (+y): r(y) = r0 + k y
    rx, ry = _pixel_rays(K_nav)

    # Cone (x - xc)^2 + (z - zc)^2 = (r0 + k y)^2 along the ray t (rx, ry, 1).
    a = rx * rx + 1.0 - (k * ry) ** 2
    t_trunk = _nearest_root(a, rx * xc + zc + r0 * k * ry, xc * xc + zc * zc - r0 * r0)
    y_hit = t_trunk * ry
    with np.errstate(invalid="ignore"):
        hit_trunk = np.isfinite(t_trunk) & (y_hit >= y_top) & (y_hit <= y_ground) & (r0 + k * y_hit > 0)
    t = np.where(hit_trunk, t_trunk, np.inf)

    parts = f"trunk diameter {diameter_m:g} m (taper {taper_per_m:g} m/m) at {distance_m:g} m"
    if branch:
        rb = _positive("branch_diameter_m", branch_diameter_m) / 2.0
        yb = y_ground - float(branch_height_m)
        x_end = xc + (r0 + k * yb) + _positive("branch_length_m", branch_length_m)
        # Horizontal cylinder along x: (y - yb)^2 + (z - zc)^2 = rb^2, between the trunk axis and its end.
        t_b = _nearest_root(ry * ry + 1.0, ry * yb + zc, yb * yb + zc * zc - rb * rb)
        x_hit = t_b * rx
        with np.errstate(invalid="ignore"):
            hit_b = np.isfinite(t_b) & (x_hit >= xc) & (x_hit <= x_end) & (t_b < t)
        t = np.where(hit_b, t_b, t)
        parts += f", branch stub {branch_length_m:g} m at {branch_height_m:g} m height"

    hit = np.isfinite(t)
    return _finish(hit, t, background_depth_m, f"synthetic tree: {parts}, camera {camera_height_m:g} m up")


#: A hatchback's side silhouette: (s, h) metres, s from the rear bumper forwards, h above the ground.
_CAR_OUTLINE = np.array([
    [0.00, 0.35], [0.00, 0.95], [0.15, 1.05], [0.55, 1.42], [2.60, 1.45], [3.25, 1.05],
    [4.25, 0.90], [4.40, 0.70], [4.40, 0.35],
])
#: Wheel arches cut out of the body: (s, h, radius) metres.
_CAR_ARCHES = ((0.85, 0.33, 0.40), (3.55, 0.33, 0.40))


def _inside_polygon(x: np.ndarray, y: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test for arrays of points (x, y) against polygon vertices (K, 2)."""
    inside = np.zeros(x.shape, dtype=bool)
    for (x1, y1), (x2, y2) in zip(poly, np.roll(poly, -1, axis=0)):
        if y1 == y2:
            continue
        crosses = (y1 > y) != (y2 > y)
        x_at = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (x < x_at)
    return inside


def car_view(
    K_nav: Intrinsics,
    distance_m: float = 0.8,
    *,
    yaw_deg: float = 10.0,
    lateral_offset_m: float = 0.2,
    camera_height_m: float = 0.9,
    background_depth_m: float | None = None,
) -> SyntheticView:
    """The side of a car body seen by a level navigation camera, filling about half of a 640x480 wide view.

    The body side is a vertical plane through the point ``(lateral_offset_m, ground, distance_m)`` in N, the car's
    middle, turned by ``yaw_deg`` about the vertical (positive: the front end, on the right, is farther away),
    with a hatchback's silhouette and its two wheel arches cut out (a non-convex mask).

    Args:
        K_nav: navigation camera intrinsics.
        distance_m: distance from the camera centre to the body side at the car's middle, metres.
        yaw_deg: the car's yaw relative to the image plane, degrees.
        lateral_offset_m: the car's middle to the right of the optical axis (x in N), metres.
        camera_height_m: camera height above the ground, metres.
        background_depth_m: depth off the car; None gives NaN there.
    """
    d = _positive("distance_m", distance_m)
    yaw = math.radians(float(yaw_deg))
    if not abs(yaw) < math.radians(80):
        raise InputError(f"car_view: yaw_deg must lie within +-80 deg for the side to face the camera, got {yaw_deg}")
    rx, ry = _pixel_rays(K_nav)
    length = float(_CAR_OUTLINE[:, 0].max())
    c = np.array([float(lateral_offset_m), float(camera_height_m), d])  # car middle at ground level, in N
    e_s = np.array([math.cos(yaw), 0.0, math.sin(yaw)])  # along the car, rear -> front
    n = np.array([-math.sin(yaw), 0.0, math.cos(yaw)])  # plane normal, pointing away from the camera
    denom = n[0] * rx + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(denom > 1e-9, (n @ c) / denom, np.nan)
    s = (t * rx - c[0]) * e_s[0] + (t - c[2]) * e_s[2] + length / 2.0
    h = c[1] - t * ry  # height above the ground (y down)
    with np.errstate(invalid="ignore"):
        hit = np.isfinite(t) & (t > 0) & _inside_polygon(s, h, _CAR_OUTLINE)
        for sa, ha, ra in _CAR_ARCHES:
            hit &= (s - sa) ** 2 + (h - ha) ** 2 > ra * ra
    desc = f"synthetic car body side at {distance_m:g} m, yaw {yaw_deg:g} deg, camera {camera_height_m:g} m up"
    return _finish(hit, t, background_depth_m, desc)
