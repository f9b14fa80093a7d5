"""Where a capture lies on the surface: the window's plane, the capture's homography into the partition frame,
and the ground sampling distance.

Every capture is placed in the navigation image of its partition (frame P: the navigation view the windows were
cut from). The chain, for an inspection pixel ``uv_I``:

1. its ray in the capture's navigation frame N (the kinematic model f with the attitude the pipeline used);
2. where that ray meets the window's plane: through the window's own point (its centre at its measured depth)
   with the normal of a plane fitted to the neighbouring windows' centres at their depths (the navigation
   depth around the window); fronto-parallel when too few neighbours;
3. projected into the capture's navigation image and moved so that the principal point lands where the
   registration measured it (where it predicted it, without a measurement: the registration's prediction sets
   the depth of the point the parallax between the cameras acts on), then by the tracked shift from the
   capture's frame back to P (window centre in P minus the tracked centre at capture: the tracker's similarity
   is known there only as this translation), or by that shift measured between the two navigation images
   where the mosaic has it (:func:`microinspect.report.mosaic.link_to_partition`).

The result is exactly a homography for a plane, so it is computed from a 3 x 3 grid of pixels and fitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from microinspect.geometry.kinematics import KinematicModel
from microinspect.geometry.metrics import residual_beyond_tolerance
from microinspect.report.folder import CaptureDoc


@dataclass(frozen=True, eq=False)
class Plane:
    """A plane in a navigation frame: ``n . p = offset`` with ``n`` (3,) unit, pointing towards the camera."""

    n: np.ndarray
    offset: float

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Ray parameters (N,) where rays ``o + s d`` (o (3,), d (N, 3)) meet the plane; NaN where not ahead."""
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (self.offset - o.dot(self.n)) / d.dot(self.n)
        return np.where(s > 0, s, np.nan)


def window_points_N(model: KinematicModel, captures: list[CaptureDoc]) -> np.ndarray:
    """(M, 3) each capture's window centre back-projected at its depth, in the partition frame (NaN: no depth)."""
    out = np.full((len(captures), 3), np.nan)
    for i, c in enumerate(captures):
        if c.depth_m > 0:
            out[i] = model.K_nav.backproject(c.window_center_uv, c.depth_m)
    return out


def local_plane(model: KinematicModel, c: CaptureDoc, points_N: np.ndarray, neighbours: int = 8,
                radius_windows: float = 2.5) -> Plane:
    """The window's plane in the capture's navigation frame (see the module docstring, step 2): fitted to the
    ``neighbours`` nearest window points within ``radius_windows`` window widths."""
    p0 = model.K_nav.backproject(c.center_uv, c.depth_m)
    q0 = model.K_nav.backproject(c.window_center_uv, c.depth_m)
    radius_m = radius_windows * (c.window_uv[2] - c.window_uv[0]) * c.depth_m / model.K_nav.fx
    n = np.array([0.0, 0.0, -1.0])
    P = points_N[np.isfinite(points_N).all(axis=1)]
    if len(P) >= 3:
        dist = np.linalg.norm(P - q0, axis=1)
        near = P[np.argsort(dist)[:neighbours]]
        near = near[np.linalg.norm(near - q0, axis=1) <= radius_m]
        if len(near) >= 3:
            ctr = near.mean(axis=0)
            _, sv, vt = np.linalg.svd(near - ctr)
            # Collinear neighbours (one row of windows) leave the normal undetermined: keep fronto-parallel.
            if sv[1] > 1e-3 * max(sv[0], 1e-12):
                cand = vt[2] / np.linalg.norm(vt[2])
                if cand[2] > 0:
                    cand = -cand
                if abs(cand[2]) > 0.2:  # never a plane seen almost edge-on from a window fit
                    n = cand
    return Plane(n=n, offset=float(n.dot(p0)))


def _rays_to_nav(model: KinematicModel, c: CaptureDoc, plane: Plane, uv_I: np.ndarray):
    o, d = model.ins_rays_in_N(uv_I, c.G_R_Gt)
    s = plane.intersect(o, d)
    p = o + s[:, None] * d
    uv = np.full((len(uv_I), 2), np.nan)
    ok = np.isfinite(s)
    if ok.any():
        uv[ok] = model.K_nav.project(p[ok])
    return uv, p, s, d


def partition_shift(c: CaptureDoc) -> np.ndarray:
    """(2,) navigation pixels added to a capture-frame pixel to land in the partition frame (step 3)."""
    return c.window_center_uv - c.center_uv


def centre_anchor(c: CaptureDoc, use_registration: bool = True) -> np.ndarray | None:
    """(2,) where the principal point lies in the capture's nav frame: measured, else predicted, else None.

    A measurement with a tolerance (a border quantised to the navigation pixel) is an interval: the prediction
    where it lies inside it, else the interval's nearest point. So is a texture match whose halves disagree
    (``CaptureDoc.interval_px``)."""
    if use_registration and c.measured_center_uv is not None:
        if c.interval_px > 0 and c.predicted_center_uv is not None:
            return c.predicted_center_uv + residual_beyond_tolerance(
                c.measured_center_uv - c.predicted_center_uv, c.direction_uv, c.interval_px)
        return c.measured_center_uv
    return c.predicted_center_uv


def capture_homography(model: KinematicModel, c: CaptureDoc, plane: Plane, use_registration: bool = True,
                       shift_nav: np.ndarray | None = None):
    """``P_H_I`` (3, 3): inspection pixels -> partition navigation pixels; None where the rays miss the plane.
    ``shift_nav`` (2,) replaces the tracked shift of step 3 (a link measured between the two navigation frames)."""
    w, h = model.K_ins.width, model.K_ins.height
    gu, gv = np.meshgrid([0.0, (w - 1) / 2, w - 1.0], [0.0, (h - 1) / 2, h - 1.0])
    uv_I = np.column_stack([gu.ravel(), gv.ravel()])
    uv_N, _, _, _ = _rays_to_nav(model, c, plane, uv_I)
    if not np.all(np.isfinite(uv_N)):
        return None
    anchor = centre_anchor(c, use_registration)
    if anchor is not None:
        uv_N = uv_N + (anchor - uv_N[4])  # grid point 4 is the principal point
    uv_P = uv_N + (partition_shift(c) if shift_nav is None else np.asarray(shift_nav, float))
    H, _ = cv2.findHomography(uv_I, uv_P, 0)
    return H


@dataclass(frozen=True)
class Sampling:
    """Ground sampling at one inspection pixel.

    Attributes:
        gsd_mm: the larger side of an inspection pixel on the surface, millimetres (range / f / cos incidence).
        gsd_normal_mm: the side across the tilt direction (range / f), millimetres.
        incidence_deg: angle between the ray and the surface normal, degrees.
        range_m: distance from the inspection camera to the surface along the ray, metres.
    """

    gsd_mm: float
    gsd_normal_mm: float
    incidence_deg: float
    range_m: float


def sampling_at(model: KinematicModel, c: CaptureDoc, plane: Plane, uv_I) -> Sampling:
    """The :class:`Sampling` of capture ``c`` at inspection pixel ``uv_I`` (2,) on ``plane``."""
    _, _, s, d = _rays_to_nav(model, c, plane, np.asarray(uv_I, float).reshape(1, 2))
    r = float(s[0])
    if not np.isfinite(r):
        return Sampling(math.nan, math.nan, math.nan, math.nan)
    K = model.K_ins
    # The pixel's angular size shrinks off-axis by cos^2 along the radial direction; at 12 deg that is < 0.5 %,
    # so the on-axis focal length stands for the whole frame.
    f = 0.5 * (K.fx + K.fy)
    cos_inc = abs(float(d[0].dot(plane.n)))
    g = r / f * 1000.0
    return Sampling(gsd_mm=g / max(cos_inc, 1e-3), gsd_normal_mm=g,
                    incidence_deg=math.degrees(math.acos(min(1.0, cos_inc))), range_m=r)
