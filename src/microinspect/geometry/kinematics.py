"""The paper's kinematic model f between the navigation and inspection images (Appendix, Eqs. 1-2 and after).

    uv_I = f(uv_N, d, G_R_Gt; theta),   theta = {K_nav, K_ins, G_T_N, Gt_t_G, C_T_Gt, I_T_C}

The chain, for a navigation pixel ``uv_N`` with depth ``d`` along N's optical axis:

    p_N  = d K_nav^-1 [u, v, 1]                      (Eq. 1)
    p_G  = G_R_N p_N + G_t_N                         (Eq. 2)
    p_Gt = Gt_R_G p_G + Gt_t_G                       induced translation: rotation not about the centre
    p_C  = C_R_Gt p_Gt + C_t_Gt                      mounting misalignment: delta-alpha about n, plus delta-t
    p_I  = I_R_C p_C                                 re-axis, I_R_C = [[0,1,0],[0,0,1],[1,0,0]]
    uv_I = K_ins p_I / p_I.z

The gimbal orientation enters as a full rotation ``G_R_Gt`` (``Gt_R_G = G_R_Gt.T``), of shape (3, 3) or one per
point (N, 3, 3); :func:`microinspect.geometry.transforms.gimbal_rotation` builds it from pan/tilt(/roll). A
roll-stabilised gimbal on a rolled drone is not a pure pan-tilt rotation of the base, which is why the model does
not take angles.

What data can and cannot tell apart (the calibration tool relies on this):

* A constant pan zero-offset b (the gimbal reports pan while it sits at pan + b) is a rotation of G_T_N about the
  pan axis: ``Rz(pan + b) = Rz(b) Rz(pan)``, so it is absorbed by ``G_R_N <- Rz(b).T G_R_N``.
* A constant tilt zero-offset b is a mounting rotation about y: ``Ry(tilt + b) = Ry(tilt) Ry(b)``, so it is part
  of ``C_R_Gt`` (``C_R_Gt <- C_R_Gt Ry(b).T``).
* The induced translation ``Gt_t_G`` and the mounting offset ``C_t_Gt`` enter only as
  ``C_R_Gt Gt_t_G + C_t_Gt``: one offset vector (:attr:`KinematicModel.combined_offset_C`). Only that sum is
  observable; the model keeps both so a simulator can set them apart, but a calibration estimates the sum.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from microinspect.errors import InputError
from microinspect.geometry._validate import as_points, as_rotations, as_values
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.transforms import RigidTransform

#: The re-axis rotation from the inspection camera body C (FRD-like: x forward) to its optical frame I.
I_R_C = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
I_R_C.setflags(write=False)


def misalignment(angle_rad: float, axis, offset_m=(0.0, 0.0, 0.0)) -> RigidTransform:
    """The mounting misalignment ``C_T_Gt``: a rotation of ``angle_rad`` about the unit ``axis`` and an offset."""
    n = np.asarray(axis, dtype=float)
    norm = np.linalg.norm(n)
    if n.shape != (3,) or not np.isfinite(norm) or norm == 0:
        raise InputError(f"misalignment axis: expected a non-zero vector of shape (3,), got {axis}")
    return RigidTransform.from_rotvec(n / norm * angle_rad, offset_m)


@dataclass(frozen=True, eq=False)
class KinematicModel:
    """The parameters theta of the paper's model f, with f, its inverse and the helpers built on them.

    Attributes:
        K_nav: navigation camera intrinsics (undistorted pixels).
        K_ins: inspection camera intrinsics (undistorted pixels).
        G_T_N: navigation optical frame N to gimbal base G (FRD, at the rotation centre, zero pan/tilt).
        Gt_t_G: induced translation (3,), metres, in G_t (zero for a gimbal that turns about its centre).
        C_T_Gt: mounting misalignment of the inspection camera on the gimbal (identity when ideal).
    """

    K_nav: Intrinsics
    K_ins: Intrinsics
    G_T_N: RigidTransform
    Gt_t_G: np.ndarray = field(default_factory=lambda: np.zeros(3))
    C_T_Gt: RigidTransform = field(default_factory=RigidTransform)

    def __post_init__(self):
        t = np.asarray(self.Gt_t_G, dtype=float).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise InputError(f"Gt_t_G: expected a finite vector of shape (3,), got {self.Gt_t_G}")
        t.setflags(write=False)
        object.__setattr__(self, "Gt_t_G", t)
        for name, typ in (("K_nav", Intrinsics), ("K_ins", Intrinsics), ("G_T_N", RigidTransform),
                          ("C_T_Gt", RigidTransform)):
            if not isinstance(getattr(self, name), typ):
                raise InputError(f"{name}: expected {typ.__name__}, got {type(getattr(self, name)).__name__}")

    # parameters ---------------------------------------------------------------------------------------------
    @property
    def N_T_G(self) -> RigidTransform:
        return self.G_T_N.inverse()

    @property
    def I_R_Gt(self) -> np.ndarray:
        """Rotation from the gimbal's instantaneous frame to the inspection optical frame, (3, 3)."""
        return I_R_C @ self.C_T_Gt.R

    @property
    def combined_offset_C(self) -> np.ndarray:
        """The one observable offset ``C_R_Gt Gt_t_G + C_t_Gt`` (3,), metres, in C."""
        return self.C_T_Gt.R @ self.Gt_t_G + self.C_T_Gt.t

    @property
    def is_ideal(self) -> bool:
        """True when the paper's assumptions hold (no induced translation, no misalignment)."""
        return bool(np.allclose(self.Gt_t_G, 0.0) and self.C_T_Gt.is_identity())

    def ideal(self) -> KinematicModel:
        """The same model with the paper's assumptions: no induced translation, no misalignment."""
        return replace(self, Gt_t_G=np.zeros(3), C_T_Gt=RigidTransform())

    def I_T_G(self, G_R_Gt) -> RigidTransform:
        """The transform from the gimbal base G to the inspection optical frame I at one orientation (3, 3)."""
        R = as_rotations(G_R_Gt, 1, "G_R_Gt")[0]
        Gt_T_G = RigidTransform(R.T, self.Gt_t_G)
        return RigidTransform(I_R_C) @ self.C_T_Gt @ Gt_T_G

    def I_T_N(self, G_R_Gt) -> RigidTransform:
        """The transform from N to I at one gimbal orientation (3, 3)."""
        return self.I_T_G(G_R_Gt) @ self.G_T_N

    # the forward chain ----------------------------------------------------------------------------------------
    def nav_to_G(self, uv_N, depth_m) -> np.ndarray:
        """Eqs. 1-2: navigation pixels (N, 2) with depths (N,) to points in the gimbal base, p_G (N, 3)."""
        p_N = self.K_nav.backproject(uv_N, depth_m)
        return self.G_T_N.apply(p_N)

    def G_to_I(self, p_G, G_R_Gt) -> np.ndarray:
        """Points in the gimbal base (N, 3) to the inspection optical frame (N, 3) at orientation(s) G_R_Gt."""
        p, single = as_points(p_G, 3, "p_G")
        R = as_rotations(G_R_Gt, len(p), "G_R_Gt")
        p_Gt = np.einsum("nji,nj->ni", R, p) + self.Gt_t_G  # Gt_R_G = G_R_Gt^T
        p_C = p_Gt @ self.C_T_Gt.R.T + self.C_T_Gt.t
        p_I = p_C @ I_R_C.T
        return p_I[0] if single else p_I

    def nav_to_ins(self, uv_N, depth_m, G_R_Gt) -> np.ndarray:
        """The paper's f: navigation pixels (N, 2) with depths (N,) to inspection pixels (N, 2).

        Points behind the inspection camera give NaN.
        """
        uv, single = as_points(uv_N, 2, "uv_N")
        p_I = self.G_to_I(self.nav_to_G(uv, depth_m), G_R_Gt)
        uv_I = self.K_ins.project(p_I)
        return uv_I[0] if single else uv_I

    # the inverse chain ----------------------------------------------------------------------------------------
    def I_to_G(self, p_I, G_R_Gt) -> np.ndarray:
        """Points in the inspection optical frame (N, 3) back to the gimbal base (N, 3)."""
        p, single = as_points(p_I, 3, "p_I")
        R = as_rotations(G_R_Gt, len(p), "G_R_Gt")
        p_C = p @ I_R_C  # I_R_C^T applied
        p_Gt = (p_C - self.C_T_Gt.t) @ self.C_T_Gt.R  # C_R_Gt^T applied
        p_G = np.einsum("nij,nj->ni", R, p_Gt - self.Gt_t_G)
        return p_G[0] if single else p_G

    def ins_to_nav(self, uv_I, depth_I_m, G_R_Gt) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of f: inspection pixels (N, 2) with depth along I's optical axis (N,) to navigation pixels.

        Returns:
            uv_N (N, 2) and the depth along N's optical axis (N,).
        """
        uv, single = as_points(uv_I, 2, "uv_I")
        p_I = self.K_ins.backproject(uv, depth_I_m)
        p_N = self.N_T_G.apply(self.I_to_G(p_I, G_R_Gt))
        uv_N = self.K_nav.project(p_N)
        if single:
            return uv_N[0], p_N[0, 2]
        return uv_N, p_N[:, 2]

    def ins_rays_in_N(self, uv_I, G_R_Gt) -> tuple[np.ndarray, np.ndarray]:
        """Rays through inspection pixels (N, 2), expressed in N: origin (3,) and unit directions (N, 3)."""
        uv, _ = as_points(uv_I, 2, "uv_I")
        R = as_rotations(G_R_Gt, 1, "G_R_Gt")[0]
        N_T_I = self.I_T_N(R).inverse()
        d_I = self.K_ins.rays(uv)
        d_N = d_I @ N_T_I.R.T
        return N_T_I.t.copy(), d_N / np.linalg.norm(d_N, axis=1, keepdims=True)

    def ins_to_nav_at_depth(self, uv_I, nav_depth_m: float, G_R_Gt) -> np.ndarray:
        """Inspection pixels (N, 2) to navigation pixels (N, 2) where their rays meet the plane z_N = nav_depth_m.

        This draws an inspection footprint in the navigation view when the surface is roughly fronto-parallel
        at the window's depth. Rays that do not reach the plane give NaN.
        """
        o, d = self.ins_rays_in_N(uv_I, G_R_Gt)
        depth = float(as_values(nav_depth_m, 1, "nav_depth_m", positive=True)[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (depth - o[2]) / d[:, 2]
        uv_N = np.full((len(d), 2), np.nan)
        ok = s > 0
        if np.any(ok):
            uv_N[ok] = self.K_nav.project(o + s[ok, None] * d[ok])
        return uv_N

    def optical_axis_in_G(self, G_R_Gt) -> tuple[np.ndarray, np.ndarray]:
        """The inspection optical axis in G at one orientation: origin (3,) and unit direction (3,)."""
        R = as_rotations(G_R_Gt, 1, "G_R_Gt")[0]
        G_T_I = self.I_T_G(R).inverse()
        return G_T_I.t.copy(), G_T_I.R[:, 2].copy()

    # serialisation ------------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "K_nav": self.K_nav.to_dict(),
            "K_ins": self.K_ins.to_dict(),
            "G_T_N": self.G_T_N.matrix.tolist(),
            "Gt_t_G": self.Gt_t_G.tolist(),
            "C_T_Gt": self.C_T_Gt.matrix.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> KinematicModel:
        try:
            return cls(
                K_nav=Intrinsics.from_dict(d["K_nav"]),
                K_ins=Intrinsics.from_dict(d["K_ins"]),
                G_T_N=RigidTransform.from_matrix(d["G_T_N"]),
                Gt_t_G=np.asarray(d.get("Gt_t_G", [0.0, 0.0, 0.0])),
                C_T_Gt=RigidTransform.from_matrix(d.get("C_T_Gt", np.eye(4))),
            )
        except KeyError as e:
            raise InputError(f"kinematic model: missing key {e}") from None


def mounting_angles_deg(C_T_Gt: RigidTransform) -> dict[str, float]:
    """A mounting misalignment as roll/pitch/yaw degrees (intrinsic ZYX of C_R_Gt^T), for reports."""
    yaw, pitch, roll = Rotation.from_matrix(C_T_Gt.R.T).as_euler("ZYX", degrees=True)
    return {"roll_deg": float(roll), "pitch_deg": float(pitch), "yaw_deg": float(yaw)}
