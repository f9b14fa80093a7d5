"""Pinhole cameras in OpenCV's convention (x right, y down, z forward; pixel (0, 0) is the centre of the top-left
pixel).

Distortion coefficients are carried here (OpenCV's model and order: k1, k2, p1, p2[, k3[, k4, k5, k6]]) but never
applied: the core stays OpenCV-free, and :mod:`microinspect.perception.distortion` is the one adapter that applies
them through OpenCV. Everything in this module assumes undistorted pixels, as the paper's Appendix does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry._validate import as_points, as_values


@dataclass(frozen=True)
class ImageSize:
    """Image size in pixels."""

    width: int
    height: int

    def __post_init__(self):
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise InputError(f"image size: expected positive integers, got {self.width}x{self.height}")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one camera.

    Attributes:
        fx, fy: focal lengths in pixels (> 0).
        cx, cy: principal point in pixels.
        width, height: image size in pixels.
        dist: OpenCV distortion coefficients (empty for an undistorted/rectified image).

    >>> cam = Intrinsics.from_hfov(640, 480, 120.0)
    >>> round(cam.fx, 2)
    184.75
    >>> cam.project(cam.backproject([[100.0, 50.0]], 3.0)).round(9).tolist()
    [[100.0, 50.0]]
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] = field(default=())

    def __post_init__(self):
        for name in ("fx", "fy", "cx", "cy"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise InputError(f"intrinsics: {name} must be finite, got {v}")
            object.__setattr__(self, name, v)
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(f"intrinsics: focal lengths must be > 0, got fx={self.fx:g}, fy={self.fy:g}")
        ImageSize(self.width, self.height)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        dist = tuple(float(d) for d in self.dist)
        if len(dist) not in (0, 4, 5, 8, 12, 14):
            raise InputError(f"intrinsics: OpenCV distortion has 4, 5, 8, 12 or 14 coefficients, got {len(dist)}")
        if not all(math.isfinite(d) for d in dist):
            raise InputError("intrinsics: distortion coefficients must be finite")
        # All-zero coefficients are no distortion: normalise so that equal cameras compare equal.
        object.__setattr__(self, "dist", dist if any(dist) else ())

    # constructors -------------------------------------------------------------------------------------------
    @classmethod
    def from_matrix(cls, K, width: int, height: int, dist=()) -> Intrinsics:
        """From a 3x3 camera matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (skew must be 0)."""
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise InputError(f"camera matrix: expected shape (3, 3), got {K.shape}")
        if abs(K[0, 1]) > 1e-9 or not np.allclose(K[2], [0, 0, 1]) or abs(K[1, 0]) > 1e-9:
            raise InputError(f"camera matrix: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height, tuple(np.ravel(dist)))

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the image centre ((W-1)/2, (H-1)/2), focal length from the HFOV."""
        if not 0 < hfov_deg < 180:
            raise InputError(f"hfov_deg: expected 0 < hfov < 180, got {hfov_deg}")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    # views --------------------------------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """The camera matrix, shape (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> ImageSize:
        return ImageSize(self.width, self.height)

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.height / (2.0 * self.fy)))

    @property
    def principal_point(self) -> np.ndarray:
        return np.array([self.cx, self.cy])

    @property
    def has_distortion(self) -> bool:
        return any(d != 0.0 for d in self.dist)

    def undistorted(self) -> Intrinsics:
        """The same camera without distortion coefficients."""
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    def scaled(self, sx: float, sy: float | None = None) -> Intrinsics:
        """Intrinsics of the image resized by (sx, sy) (pixel-centre convention preserved)."""
        sy = sx if sy is None else sy
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            round(self.width * sx), round(self.height * sy), self.dist,
        )

    # maps ---------------------------------------------------------------------------------------------------
    def project(self, p_cam) -> np.ndarray:
        """Project points in the camera's optical frame, (3,) or (N, 3), to pixels (2,) or (N, 2).

        Points at or behind the camera (z <= 0) give NaN pixels rather than a mirrored image.
        """
        p, single = as_points(p_cam, 3, "p_cam")
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)
        uv[z <= 0] = np.nan
        return uv[0] if single else uv

    def rays(self, uv) -> np.ndarray:
        """Rays ``K^-1 [u, v, 1]`` (z = 1) through pixels (2,) or (N, 2): shape (3,) or (N, 3)."""
        px, single = as_points(uv, 2, "uv")
        r = np.stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy, np.ones(len(px))], axis=1)
        return r[0] if single else r

    def backproject(self, uv, depth) -> np.ndarray:
        """Pixels (2,) or (N, 2) with depth along the optical axis (metres, > 0) to points in the optical frame.

        This is the paper's Eq. 1: ``p = d * K^-1 [u, v, 1]``.
        """
        px, single = as_points(uv, 2, "uv")
        d = as_values(depth, len(px), "depth", positive=True)
        p = self.rays(px) * d[:, None]
        return p[0] if single else p

    def contains(self, uv, margin: float = 0.0) -> np.ndarray:
        """Whether pixels (N, 2) lie inside the image (pixel-centre convention), ``margin`` pixels inside the edge."""
        px, _ = as_points(uv, 2, "uv", finite=False)
        lo = -0.5 + margin
        return (
            (px[:, 0] >= lo) & (px[:, 0] <= self.width - 0.5 - margin)
            & (px[:, 1] >= lo) & (px[:, 1] <= self.height - 0.5 - margin)
        )

    def to_dict(self) -> dict:
        return {
            "width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "dist": list(self.dist),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Intrinsics:
        try:
            return cls(d["fx"], d["fy"], d["cx"], d["cy"], d["width"], d["height"], tuple(d.get("dist", ())))
        except KeyError as e:
            raise InputError(f"intrinsics: missing key {e}; expected fx, fy, cx, cy, width, height") from None
