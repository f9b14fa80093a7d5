"""Rigid transforms in the paper's notation.

``G_T_N`` is the transform that takes a point from frame N to frame G: ``p_G = G_T_N @ p_N``. Adjacent letters
cancel: ``G_T_I = G_T_N @ N_T_I``. Rotations come from :class:`scipy.spatial.transform.Rotation`; nothing here
hand-rolls quaternion algebra.

Elementary rotations follow the right-hand rule, so in an FRD frame (x forward, y right, z down) ``rot_z(a)`` with
a > 0 turns the forward axis to the right and ``rot_y(a)`` with a > 0 lifts it up (towards -z).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from microinspect.errors import InputError
from microinspect.geometry._validate import as_points


def rot_x(angle_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) about x by ``angle_rad``."""
    return Rotation.from_rotvec([angle_rad, 0.0, 0.0]).as_matrix()


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) about y by ``angle_rad``."""
    return Rotation.from_rotvec([0.0, angle_rad, 0.0]).as_matrix()


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) about z by ``angle_rad``."""
    return Rotation.from_rotvec([0.0, 0.0, angle_rad]).as_matrix()


def gimbal_rotation(pan_rad, tilt_rad, roll_rad=0.0) -> np.ndarray:
    """The gimbal orientation ``G_R_Gt`` of a pan-tilt(-roll) gimbal.

    G is rotated by pan about z (positive right), then by tilt about the new y (positive up), then by roll about
    the new x: ``G_R_Gt = Rz(pan) @ Ry(tilt) @ Rx(roll)``. Vectorised: scalars give shape (3, 3), arrays of
    shape (N,) give (N, 3, 3).

    >>> import numpy as np
    >>> np.round(gimbal_rotation(np.pi / 2, 0.0) @ [1.0, 0.0, 0.0], 6)  # pan right: forward becomes right
    array([0., 1., 0.])
    """
    # Closed form of Rz(a) Ry(b) Rx(c): this runs every frame, and scipy's Rotation costs ~50 us a call.
    a, b, c = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (pan_rad, tilt_rad, roll_rad)))
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    R = np.empty(a.shape + (3, 3))
    R[..., 0, 0] = ca * cb
    R[..., 0, 1] = ca * sb * sc - sa * cc
    R[..., 0, 2] = ca * sb * cc + sa * sc
    R[..., 1, 0] = sa * cb
    R[..., 1, 1] = sa * sb * sc + ca * cc
    R[..., 1, 2] = sa * sb * cc - ca * sc
    R[..., 2, 0] = -sb
    R[..., 2, 1] = cb * sc
    R[..., 2, 2] = cb * cc
    return R


def pan_tilt_roll_from_rotation(G_R_Gt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`gimbal_rotation`: (pan, tilt, roll) in radians from ``G_R_Gt`` (3, 3) or (N, 3, 3)."""
    R = np.asarray(G_R_Gt, dtype=float)
    zyx = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("ZYX")
    out = [zyx[:, i].reshape(R.shape[:-2]) for i in range(3)]
    return out[0], out[1], out[2]


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class RigidTransform:
    """A rigid transform ``X_T_Y``: rotation ``R`` (3, 3) and translation ``t`` (3,), mapping points from Y to X.

    ``X_T_Y @ Y_T_Z`` composes to ``X_T_Z``; ``X_T_Y @ p_Y`` with ``p_Y`` of shape (3,) or (N, 3) maps points.

    >>> import numpy as np
    >>> N_T_G = RigidTransform(np.eye(3), [0.0, 0.0, 1.0])
    >>> (N_T_G @ N_T_G.inverse()).is_identity()
    True
    """

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        R = np.asarray(self.R, dtype=float)
        t = np.asarray(self.t, dtype=float).reshape(-1)
        if R.shape != (3, 3):
            raise InputError(f"rotation: expected shape (3, 3), got {R.shape}")
        if t.shape != (3,):
            raise InputError(f"translation: expected shape (3,), got {np.shape(self.t)}")
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise InputError("transform contains NaN or inf")
        err = np.abs(R @ R.T - np.eye(3)).max()
        if err > 1e-6 or np.linalg.det(R) < 0:
            raise InputError(f"rotation is not proper orthonormal (|R R^T - I| = {err:.2e}, det = {np.linalg.det(R):.3f})")
        object.__setattr__(self, "R", _readonly(R))
        object.__setattr__(self, "t", _readonly(t))

    # constructors -------------------------------------------------------------------------------------------
    @classmethod
    def identity(cls) -> RigidTransform:
        return cls()

    @classmethod
    def from_matrix(cls, T) -> RigidTransform:
        """From a homogeneous matrix (4, 4) whose last row is [0, 0, 0, 1]."""
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4):
            raise InputError(f"homogeneous transform: expected shape (4, 4), got {T.shape}")
        if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
            raise InputError(f"homogeneous transform: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
        return cls(T[:3, :3], T[:3, 3])

    @classmethod
    def from_rotvec(cls, rotvec, t=(0.0, 0.0, 0.0)) -> RigidTransform:
        """From an axis-angle vector (3,) in radians and a translation (3,)."""
        return cls(Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_matrix(), t)

    @classmethod
    def from_quat(cls, quat_wxyz, t=(0.0, 0.0, 0.0)) -> RigidTransform:
        """From a unit quaternion in (w, x, y, z) order and a translation (3,)."""
        q = np.asarray(quat_wxyz, dtype=float)
        return cls(Rotation.from_quat(q, scalar_first=True).as_matrix(), t)

    # views --------------------------------------------------------------------------------------------------
    @property
    def matrix(self) -> np.ndarray:
        """The homogeneous matrix, shape (4, 4)."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def rotation(self) -> Rotation:
        return Rotation.from_matrix(self.R)

    @property
    def quat_wxyz(self) -> np.ndarray:
        return self.rotation.as_quat(scalar_first=True)

    @property
    def rotvec(self) -> np.ndarray:
        return self.rotation.as_rotvec()

    def inverse(self) -> RigidTransform:
        """``Y_T_X`` from ``X_T_Y``."""
        return RigidTransform(self.R.T, -self.R.T @ self.t)

    def apply(self, p) -> np.ndarray:
        """Map points (3,) or (N, 3) from the source frame to the target frame."""
        pts, single = as_points(p, 3, "points")
        out = pts @ self.R.T + self.t
        return out[0] if single else out

    def __matmul__(self, other):
        if isinstance(other, RigidTransform):
            return RigidTransform(self.R @ other.R, self.R @ other.t + self.t)
        return self.apply(other)

    def is_identity(self, atol: float = 1e-9) -> bool:
        return bool(np.allclose(self.R, np.eye(3), atol=atol) and np.allclose(self.t, 0.0, atol=atol))

    def angle_to(self, other: RigidTransform) -> float:
        """Rotation angle (radians) of ``self.R.T @ other.R``: how far apart the two orientations are."""
        return float(Rotation.from_matrix(self.R.T @ other.R).magnitude())

    def __repr__(self) -> str:
        rv = np.degrees(self.rotvec)
        return f"RigidTransform(rotvec_deg={np.round(rv, 4).tolist()}, t={np.round(self.t, 5).tolist()})"
