"""The one adapter that applies lens distortion (OpenCV's model) so that the math core stays OpenCV-free.

:class:`microinspect.geometry.camera.Intrinsics` carries the coefficients; everything in the core works on
undistorted pixels. Use these functions at the edge: undistort detected points or whole images before they enter
the core, distort model predictions before drawing them over a raw image.
"""

from __future__ import annotations

import cv2
import numpy as np

from microinspect.geometry._validate import as_points
from microinspect.geometry.camera import Intrinsics


def _dist(cam: Intrinsics) -> np.ndarray:
    return np.asarray(cam.dist if cam.dist else np.zeros(5), dtype=np.float64)


def undistort_points(uv, cam: Intrinsics) -> np.ndarray:
    """Raw pixels (N, 2) to undistorted pixels (N, 2) of the same camera matrix."""
    px, single = as_points(uv, 2, "uv")
    if not cam.has_distortion:
        return px[0] if single else px
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, _dist(cam), None, None, cam.K, criteria).reshape(-1, 2)
    return out[0] if single else out


def distort_points(uv, cam: Intrinsics) -> np.ndarray:
    """Undistorted pixels (N, 2) to raw pixels (N, 2) as the real lens images them."""
    px, single = as_points(uv, 2, "uv")
    if not cam.has_distortion:
        return px[0] if single else px
    rays = cam.rays(px) if len(px) else np.zeros((0, 3))
    out, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, _dist(cam))
    out = out.reshape(-1, 2)
    return out[0] if single else out


def project_points(p_cam, cam: Intrinsics) -> np.ndarray:
    """Points in the camera's optical frame (N, 3) to raw (distorted) pixels (N, 2)."""
    p, single = as_points(p_cam, 3, "p_cam")
    out, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, _dist(cam))
    out = out.reshape(-1, 2)
    return out[0] if single else out


class ImageUndistorter:
    """Undistorts whole images of one camera with a precomputed map (cheap per frame)."""

    def __init__(self, cam: Intrinsics):
        self.cam = cam
        self._maps = None
        if cam.has_distortion:
            self._maps = cv2.initUndistortRectifyMap(
                cam.K, _dist(cam), None, cam.K, (cam.width, cam.height), cv2.CV_32FC1
            )

    def __call__(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        if self._maps is None:
            return image
        return cv2.remap(image, self._maps[0], self._maps[1], interpolation)
