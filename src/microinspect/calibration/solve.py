"""Extrinsic calibration of the dual-camera system: the paper's method, a joint refinement, OpenCV's hand-eye.

All three take the same :class:`~microinspect.calibration.samples.CalibrationSample` list (undistorted pixels,
body-relative reported gimbal orientation ``G_R_Gt``) and return a :class:`CalibrationResult`.

* :func:`calibrate_paper`: the paper's section "Extrinsic Calibration": for every sample
  ``N_T_G(k) = N_T_M(k) I_T_M(k)^-1 Gt_T_I^-1 G_T_Gt(k)^-1`` with the re-axis ``Gt_T_I`` (``I_R_C``), translations
  averaged, rotations averaged by SVD projection of their sum (chordal mean). Beyond the paper, samples whose
  estimate lies far from the others (a multiple of the median absolute deviation of rotation angle or
  translation distance from a robust centre) are rejected and named.
* :func:`calibrate_joint`: one robust ``scipy.optimize.least_squares`` problem minimising corner reprojection
  error in both images over all samples, estimating ``G_T_N``, one target pose per placement and, with
  ``mounting=True``, the inspection camera's mounting rotation ``C_R_Gt`` and the one observable offset.
* :func:`calibrate_opencv_handeye`: OpenCV's ``calibrateRobotWorldHandEye`` per placement (world = target,
  base = G, gripper = G_t, camera = I), then ``G_T_N`` through the navigation camera's target poses.

What the data cannot tell apart (see :mod:`microinspect.geometry.kinematics`) is parameterised once: a pan
zero-offset lives in ``G_T_N``, a tilt zero-offset in ``C_R_Gt``, the induced translation and the mounting offset
are one vector (stored as ``C_T_Gt.t`` with ``Gt_t_G = 0``). Each result says so in ``notes``.

Samples not seen by both cameras, or whose corners give no pose, are skipped and listed in ``rejected``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from microinspect.calibration.pnp import estimate_pose
from microinspect.calibration.samples import CalibrationSample, MarkerObservation
from microinspect.calibration.targets import CharucoTarget, MarkerTarget
from microinspect.errors import CalibrationError, InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import I_R_C, KinematicModel, mounting_angles_deg
from microinspect.geometry.transforms import RigidTransform, gimbal_rotation

METHODS = ("auto", "paper", "joint", "joint-mounting", "opencv-handeye")
LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")
MIN_SAMPLES = 3
#: Below this median gimbal turn within placements, OpenCV's hand-eye is flagged unreliable (see its notes).
HANDEYE_MIN_TURN_DEG = 10.0
_MAD_TO_SIGMA = 1.4826  # median absolute deviation of a normal distribution, in standard deviations


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """What a calibration found and how well it explains the corners.

    Attributes:
        model: the estimate: the given intrinsics, ``G_T_N``, and ``C_T_Gt`` (mounting rotation and the combined
            offset) when the method estimates it (``Gt_t_G`` is always zero: only the combination is observable).
        method: "paper", "joint", "joint-mounting" or "opencv-handeye".
        rms_px: {"nav": ..., "ins": ...}: RMS reprojection error (pixels) of the used samples' corners with the
            estimate (the target pose per placement fitted with the model held fixed when the method has none).
        used: names of the samples used.
        rejected: (sample name, reason) for every sample left out.
        notes: what cannot be observed or was folded into what, in words.
        N_T_M: per placement id, the target pose in N that goes with ``model`` (for drawing reprojections).
        sample_rms_px: per used sample name, {"nav": ..., "ins": ...} RMS reprojection error in pixels.
        skipped: names (a subset of ``rejected``) left out before solving: target not in both images, or no
            pose from its corners. The rest of ``rejected`` are outliers or samples the method cannot use.
        uncertainty: for the joint methods, the 1-sigma of every estimated parameter (``sigma``, ``units``,
            ``frames``), the estimated corner noise, the predicted pointing sigma over the navigation view and the
            terms held fixed (see :mod:`microinspect.calibration.evidence`); None for the others.
        selection: for "auto", the chosen model, why, every fixed term with its reason, the candidates' scores.
        flags: (sample name, reason) for samples whose placement id did not fit where the target sits in the
            navigation image; they were solved as a placement of their own.
    """

    model: KinematicModel
    method: str
    rms_px: dict[str, float]
    used: list[str]
    rejected: list[tuple[str, str]]
    notes: list[str]
    N_T_M: dict[int, RigidTransform] = field(default_factory=dict)
    sample_rms_px: dict[str, dict[str, float]] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    uncertainty: dict | None = None
    selection: dict | None = None
    flags: list[tuple[str, str]] = field(default_factory=list)

    @property
    def outliers(self) -> list[tuple[str, str]]:
        """(name, reason) of the rejected samples that were not merely skipped."""
        skipped = set(self.skipped)
        return [(n, r) for n, r in self.rejected if n not in skipped]


# --- preparation: validation, usable samples, per-sample poses -------------------------------------------------

@dataclass(frozen=True, eq=False)
class _Prepared:
    sample: CalibrationSample
    N_T_M: RigidTransform  # target pose from the navigation image alone
    I_T_M: RigidTransform  # target pose from the inspection image alone


def _validate(samples, K_nav, K_ins, target) -> list[CalibrationSample]:
    for name, K in (("K_nav", K_nav), ("K_ins", K_ins)):
        if not isinstance(K, Intrinsics):
            raise InputError(f"{name}: expected Intrinsics, got {type(K).__name__}")
    if not isinstance(target, (MarkerTarget, CharucoTarget)):
        raise InputError(f"target: expected MarkerTarget or CharucoTarget, got {type(target).__name__}")
    samples = list(samples)
    for s in samples:
        if not isinstance(s, CalibrationSample):
            raise InputError(f"samples: expected CalibrationSample items, got {type(s).__name__}")
    return samples


def _prepare(samples, K_nav, K_ins, target) -> tuple[list[_Prepared], list[tuple[str, str]]]:
    """Samples with a target pose in both images, and (name, reason) for the others."""
    usable, rejected = [], []
    for s in samples:
        if not s.seen_by_both:
            missing = [cam for cam, obs in (("navigation", s.nav), ("inspection", s.ins))
                       if obs is None or not len(obs)]
            rejected.append((s.name, f"target not seen by the {' and '.join(missing)} camera"))
            continue
        N_T_M = estimate_pose(s.nav, K_nav, target)
        I_T_M = estimate_pose(s.ins, K_ins, target)
        if N_T_M is None or I_T_M is None:
            which = " and ".join(c for c, p in (("navigation", N_T_M), ("inspection", I_T_M)) if p is None)
            rejected.append((s.name, f"no target pose from the {which} image (too few corners, or on one line)"))
            continue
        usable.append(_Prepared(s, N_T_M, I_T_M))
    return usable, rejected


def _require_enough(usable: list[_Prepared], rejected, what: str) -> None:
    if len(usable) < MIN_SAMPLES:
        detail = f"; skipped: {len(rejected)}" if rejected else ""
        raise CalibrationError(
            f"{what}: only {len(usable)} usable sample(s), need at least {MIN_SAMPLES} in which both cameras see "
            f"the whole target{detail}. Add placements or gimbal orientations where the target is in both views."
        )


# --- averaging --------------------------------------------------------------------------------------------------

def chordal_mean(R) -> np.ndarray:
    """The rotation (3, 3) nearest (Frobenius) to the sum of rotations (N, 3, 3): SVD projection, det fixed to +1."""
    M = np.sum(np.asarray(R, dtype=float).reshape(-1, 3, 3), axis=0)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def mean_transform(transforms: list[RigidTransform]) -> RigidTransform:
    """Translations averaged, rotations by chordal mean (the paper's averaging)."""
    R = np.stack([T.R for T in transforms])
    t = np.mean([T.t for T in transforms], axis=0)
    return RigidTransform(chordal_mean(R), t)


def _angles_between(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Rotation angles (N,) of R_a[i]^T R_b[i] (or against one R_b (3, 3))."""
    rel = np.einsum("nji,njk->nik", R_a, np.broadcast_to(R_b, R_a.shape))
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.arccos(cos)


def _mad_threshold(values: np.ndarray, k: float, floor: float, *, min_ratio: float = 0.0) -> float:
    """``median + k * 1.4826 * MAD``, but at least ``floor`` and ``min_ratio * median``."""
    med = float(np.median(values))
    mad = float(np.median(np.abs(values - med)))
    return max(med + k * _MAD_TO_SIGMA * mad, floor, min_ratio * med)


def robust_mean(
    transforms: list[RigidTransform], k_mad: float, *, floor_rad: float = math.radians(0.05), floor_m: float = 0.002
) -> tuple[RigidTransform, np.ndarray, np.ndarray, np.ndarray, tuple[float, float]]:
    """Average transforms after dropping those far from a robust centre.

    The centre is the medoid rotation (least summed angle to the others) and the coordinate-wise median
    translation; a transform is an outlier when its angle or its distance to the centre exceeds
    ``median + k_mad * 1.4826 * MAD`` of those quantities (with small floors, so that noise-free data keeps all).

    Returns:
        the mean of the inliers, the inlier mask (N,), angles (N,) and distances (N,) to the centre, and the
        (angle, distance) thresholds.
    """
    R = np.stack([T.R for T in transforms])
    t = np.stack([T.t for T in transforms])
    n = len(R)
    if n <= 2:
        return mean_transform(transforms), np.ones(n, bool), np.zeros(n), np.zeros(n), (math.inf, math.inf)
    pair = np.stack([_angles_between(R, R[i]) for i in range(n)])
    R_c = R[int(np.argmin(pair.sum(axis=1)))]
    t_c = np.median(t, axis=0)
    ang = _angles_between(R, R_c)
    dist = np.linalg.norm(t - t_c, axis=1)
    thr_a = _mad_threshold(ang, k_mad, floor_rad)
    thr_d = _mad_threshold(dist, k_mad, floor_m)
    inlier = (ang <= thr_a) & (dist <= thr_d)
    mean = mean_transform([T for T, ok in zip(transforms, inlier) if ok])
    return mean, inlier, ang, dist, (thr_a, thr_d)


# --- the joint problem --------------------------------------------------------------------------------------------

def _exp(rotvecs: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_matrix()


class _Problem:
    """Corner reprojection residuals in both images for samples grouped by placement.

    Unknowns (each rotation as a local rotation vector on a reference, R = R0 exp(w)):
    ``G_T_N`` (6, optional), mounting ``C_R_Gt`` and the combined offset ``c`` in C (6, optional), and one target
    pose per placement, parameterised as ``G_T_M(k)`` (6 each): the inspection camera pins that pose tightly, so
    the problem stays well conditioned, and it maps one-to-one onto ``N_T_M(k) = N_T_G G_T_M(k)``.

    Navigation residual:  K_nav proj(N_T_G G_T_M(k) X)
    Inspection residual:  K_ins proj(I_R_C (C_R_Gt Gt_R_G(s) G_T_M(k) X + c))
    """

    def __init__(self, prepared: list[_Prepared], K_nav: Intrinsics, K_ins: Intrinsics, *,
                 G_T_N: RigidTransform, C_T_Gt: RigidTransform, G_T_M: dict[int, RigidTransform],
                 estimate_extrinsic: bool, mounting):
        self.K_nav, self.K_ins = K_nav, K_ins
        self.mask = _mounting_mask(mounting)
        self.estimate_extrinsic, self.mounting = estimate_extrinsic, bool(self.mask.any())
        self.placements = sorted({p.sample.placement for p in prepared})
        index = {pl: i for i, pl in enumerate(self.placements)}
        self.names = [p.sample.name for p in prepared]
        X_n, uv_n, pl_n, s_n, X_i, uv_i, pl_i, s_i, R_i = [], [], [], [], [], [], [], [], []
        for si, p in enumerate(prepared):
            k = index[p.sample.placement]
            nav, ins = p.sample.nav, p.sample.ins
            X_n.append(nav.object_points), uv_n.append(nav.image_points)
            pl_n.append(np.full(len(nav), k)), s_n.append(np.full(len(nav), si))
            X_i.append(ins.object_points), uv_i.append(ins.image_points)
            pl_i.append(np.full(len(ins), k)), s_i.append(np.full(len(ins), si))
            R_i.append(np.broadcast_to(p.sample.G_R_Gt.T, (len(ins), 3, 3)))
        self.X_n, self.uv_n = np.concatenate(X_n), np.concatenate(uv_n)
        self.pl_n, self.s_n = np.concatenate(pl_n), np.concatenate(s_n)
        self.X_i, self.uv_i = np.concatenate(X_i), np.concatenate(uv_i)
        self.pl_i, self.s_i = np.concatenate(pl_i), np.concatenate(s_i)
        self.Gt_R_G = np.concatenate(R_i)
        # reference values
        self.R0_GN, self.t0_GN = G_T_N.R.copy(), G_T_N.t.copy()
        self.R0_C, self.c0 = C_T_Gt.R.copy(), C_T_Gt.t.copy()
        self.R0_M = np.stack([G_T_M[pl].R for pl in self.placements])
        self.t0_M = np.stack([G_T_M[pl].t for pl in self.placements])
        # layout
        self.o_ext = 0
        self.o_mnt = 6 if estimate_extrinsic else 0
        self.o_pl = self.o_mnt + int(self.mask.sum())
        self.n_params = self.o_pl + 6 * len(self.placements)

    def x0(self) -> np.ndarray:
        x = np.zeros(self.n_params)
        if self.estimate_extrinsic:
            x[3:6] = self.t0_GN
        if self.mounting:
            x[self.o_mnt:self.o_pl] = np.concatenate([np.zeros(3), self.c0])[self.mask]
        x[self.o_pl:].reshape(-1, 6)[:, 3:] = self.t0_M
        return x

    def unpack(self, x: np.ndarray):
        if self.estimate_extrinsic:
            R_GN, t_GN = self.R0_GN @ _exp(x[0:3])[0], x[3:6]
        else:
            R_GN, t_GN = self.R0_GN, self.t0_GN
        if self.mounting:
            m = np.concatenate([np.zeros(3), self.c0])
            m[self.mask] = x[self.o_mnt:self.o_pl]
            R_C, c = self.R0_C @ _exp(m[:3])[0], m[3:]
        else:
            R_C, c = self.R0_C, self.c0
        pl = x[self.o_pl:].reshape(-1, 6)
        R_M = np.einsum("nij,njk->nik", self.R0_M, _exp(pl[:, :3]))
        return R_GN, t_GN, R_C, c, R_M, pl[:, 3:]

    @staticmethod
    def _project(K: Intrinsics, p: np.ndarray) -> np.ndarray:
        z = np.maximum(p[:, 2], 1e-9)  # the start is near the truth; keep a stray point finite
        return np.stack([K.fx * p[:, 0] / z + K.cx, K.fy * p[:, 1] / z + K.cy], axis=1)

    def residual_parts(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R_GN, t_GN, R_C, c, R_M, t_M = self.unpack(x)
        p_G = np.einsum("nij,nj->ni", R_M[self.pl_n], self.X_n) + t_M[self.pl_n]
        p_N = (p_G - t_GN) @ R_GN  # N_T_G = G_T_N^-1: R^T (p - t)
        r_n = self._project(self.K_nav, p_N) - self.uv_n
        p_G = np.einsum("nij,nj->ni", R_M[self.pl_i], self.X_i) + t_M[self.pl_i]
        p_Gt = np.einsum("nij,nj->ni", self.Gt_R_G, p_G)
        p_I = (p_Gt @ R_C.T + c) @ I_R_C.T
        r_i = self._project(self.K_ins, p_I) - self.uv_i
        return r_n, r_i

    def residual(self, x: np.ndarray) -> np.ndarray:
        r_n, r_i = self.residual_parts(x)
        return np.concatenate([r_n.ravel(), r_i.ravel()])

    def column_groups(self) -> list[np.ndarray]:
        """Parameter columns that touch disjoint residual rows, so one evaluation differences a whole group.

        Each shared parameter (``G_T_N``, mounting) is its own group; the j-th parameter of every placement
        shares a group, because a placement's pose touches only its own corners. That is 6 + 6 + 6 evaluations
        per Jacobian however many placements there are.
        """
        groups = [np.array([i]) for i in range(self.o_pl)]
        n_pl = len(self.placements)
        groups += [self.o_pl + 6 * np.arange(n_pl) + j for j in range(6)]
        return groups

    def sparsity(self) -> lil_matrix:
        """The Jacobian's structure (rows: residuals, columns: parameters), for inspection and tests."""
        n_n, n_i = len(self.X_n), len(self.X_i)
        S = lil_matrix((2 * (n_n + n_i), self.n_params), dtype=np.int8)
        for i, k in enumerate(self.pl_n):
            rows = slice(2 * i, 2 * i + 2)
            if self.estimate_extrinsic:
                S[rows, 0:6] = 1
            S[rows, self.o_pl + 6 * k:self.o_pl + 6 * k + 6] = 1
        for i, k in enumerate(self.pl_i):
            rows = slice(2 * (n_n + i), 2 * (n_n + i) + 2)
            if self.mounting:
                S[rows, self.o_mnt:self.o_pl] = 1
            S[rows, self.o_pl + 6 * k:self.o_pl + 6 * k + 6] = 1
        return S

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Forward-difference Jacobian, dense, evaluated group by group along the sparsity structure."""
        if not hasattr(self, "_row_placement"):
            n_n, n_i = len(self.X_n), len(self.X_i)
            self._row_placement = np.concatenate([np.repeat(self.pl_n, 2), np.repeat(self.pl_i, 2)])
            self._n_rows = 2 * (n_n + n_i)
        r0 = self.residual(x)
        J = np.zeros((self._n_rows, self.n_params))
        h = 1e-7  # radians and metres: both scales put the step far above rounding, far below curvature
        for g in self.column_groups():
            xp = x.copy()
            xp[g] += h
            d = (self.residual(xp) - r0) / h
            if len(g) == 1:
                J[:, g[0]] = d
            else:  # column o_pl + 6k + j owns the rows of placement k
                cols = g[self._row_placement]
                J[np.arange(self._n_rows), cols] = d
        return J

    def solve(self, loss: str, f_scale_px: float, x0: np.ndarray | None = None) -> np.ndarray:
        x0 = self.x0() if x0 is None else x0
        # A small dense problem (6 per placement + 12): the exact trust-region solver converges in a handful of
        # iterations where LSMR on the sparse form crawls (the target poses and G_T_N are strongly coupled).
        res = least_squares(
            self.residual, x0, jac=self.jacobian, method="trf", tr_solver="exact", loss=loss, f_scale=f_scale_px,
            x_scale="jac", xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=100,
        )
        self.converged = bool(res.status > 0)  # 0: stopped at max_nfev
        return res.x

    def sample_rms(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per sample (in ``names`` order) RMS reprojection error in the navigation and inspection images."""
        r_n, r_i = self.residual_parts(x)
        n = len(self.names)
        sq_n = np.bincount(self.s_n, np.sum(r_n ** 2, axis=1), minlength=n)
        sq_i = np.bincount(self.s_i, np.sum(r_i ** 2, axis=1), minlength=n)
        c_n = np.bincount(self.s_n, minlength=n)
        c_i = np.bincount(self.s_i, minlength=n)
        return np.sqrt(sq_n / np.maximum(c_n, 1)), np.sqrt(sq_i / np.maximum(c_i, 1))

    def camera_rms(self, x: np.ndarray) -> dict[str, float]:
        r_n, r_i = self.residual_parts(x)
        return {"nav": float(np.sqrt(np.mean(np.sum(r_n ** 2, axis=1)))),
                "ins": float(np.sqrt(np.mean(np.sum(r_i ** 2, axis=1))))}

    def model(self, x: np.ndarray) -> KinematicModel:
        G_T_N, C_T_Gt, _ = self.transforms(x)
        return KinematicModel(self.K_nav, self.K_ins, G_T_N, np.zeros(3), C_T_Gt)

    def transforms(self, x: np.ndarray):
        R_GN, t_GN, R_C, c, R_M, t_M = self.unpack(x)
        G_T_N = RigidTransform(R_GN, t_GN)
        C_T_Gt = RigidTransform(R_C, c)
        N_T_G = G_T_N.inverse()
        N_T_M = {pl: N_T_G @ RigidTransform(R_M[i], t_M[i]) for i, pl in enumerate(self.placements)}
        return G_T_N, C_T_Gt, N_T_M


#: The six mounting terms in the order of a mounting mask: rotation about C's x (roll, about the optical axis), y
#: (pitch), z (yaw), and the combined offset along C's x, y, z.
MOUNTING_TERMS = ("mount roll", "mount pitch", "mount yaw", "offset x", "offset y", "offset z")


def _mounting_mask(mounting) -> np.ndarray:
    """A boolean (6,) mask of the free mounting terms from True/False or six booleans (see MOUNTING_TERMS)."""
    if isinstance(mounting, (bool, np.bool_)):
        return np.full(6, bool(mounting))
    m = np.asarray(mounting, dtype=bool).reshape(-1)
    if m.shape != (6,):
        raise InputError(f"mounting: expected True, False or six booleans ({', '.join(MOUNTING_TERMS)}), "
                         f"got {mounting!r}")
    return m


def _G_T_M_from_ins(prepared: list[_Prepared], model: KinematicModel) -> dict[int, RigidTransform]:
    """Per placement, the target pose in G from the inspection images' PnP poses under ``model`` (averaged)."""
    by_pl: dict[int, list[RigidTransform]] = {}
    for p in prepared:
        G_T_I = model.I_T_G(p.sample.G_R_Gt).inverse()
        by_pl.setdefault(p.sample.placement, []).append(G_T_I @ p.I_T_M)
    return {pl: mean_transform(ts) for pl, ts in by_pl.items()}


def _fit_target_poses(prepared, model: KinematicModel):
    """Per placement target poses (model held fixed) and the problem that scores them.

    The placements do not interact once the model is fixed, so each is a 6-parameter fit of its own.
    """
    G_T_M = _G_T_M_from_ins(prepared, model)
    C_T_Gt = RigidTransform(model.C_T_Gt.R, model.combined_offset_C)
    common = dict(G_T_N=model.G_T_N, C_T_Gt=C_T_Gt, estimate_extrinsic=False, mounting=False)
    for pl in list(G_T_M):
        sub = [p for p in prepared if p.sample.placement == pl]
        prob = _Problem(sub, model.K_nav, model.K_ins, G_T_M={pl: G_T_M[pl]}, **common)
        _, _, _, _, R_M, t_M = prob.unpack(prob.solve("linear", 1.0))
        G_T_M[pl] = RigidTransform(R_M[0], t_M[0])
    prob = _Problem(prepared, model.K_nav, model.K_ins, G_T_M=G_T_M, **common)
    return prob, prob.x0()


def _finish(model, method, prepared, rejected, notes, skipped, prob=None, x=None, *, uncertainty=None,
            selection=None) -> CalibrationResult:
    if prob is None:
        prob, x = _fit_target_poses(prepared, model)
    rms_n, rms_i = prob.sample_rms(x)
    _, _, N_T_M = prob.transforms(x)
    return CalibrationResult(
        model=model, method=method, rms_px=prob.camera_rms(x), used=list(prob.names), rejected=list(rejected),
        notes=list(notes), N_T_M=N_T_M,
        sample_rms_px={n: {"nav": float(a), "ins": float(b)} for n, a, b in zip(prob.names, rms_n, rms_i)},
        skipped=list(skipped), uncertainty=uncertainty, selection=selection,
    )


# --- the paper's method -----------------------------------------------------------------------------------------

_NOTE_IDEAL = (
    "assumes the paper's ideal gimbal: the inspection camera on the gimbal axes (C_T_Gt = identity, no induced "
    "translation); a tilt zero-offset or a mounting misalignment cannot be represented and biases G_T_N"
)
_NOTE_PAN = (
    "a constant pan zero-offset is indistinguishable from a rotation of G_T_N about the pan axis "
    "(Rz(pan + b) = Rz(b) Rz(pan)); it is contained in G_T_N, not reported separately"
)


def _paper_estimates(prepared: list[_Prepared]) -> list[RigidTransform]:
    I_T_Gt = RigidTransform(I_R_C)  # Gt_T_I^-1: the re-axis only (paper's assumption)
    return [p.N_T_M @ p.I_T_M.inverse() @ I_T_Gt @ RigidTransform(p.sample.G_R_Gt.T) for p in prepared]


def _paper(prepared, outlier_mad):
    N_T_G_k = _paper_estimates(prepared)
    N_T_G, inlier, ang, dist, (thr_a, thr_d) = robust_mean(N_T_G_k, outlier_mad)
    rejected = []
    for p, ok, a, d in zip(prepared, inlier, ang, dist):
        if not ok:
            rejected.append((p.sample.name, (
                f"paper's method: its N_T_G lies {math.degrees(a):.2f} deg / {1000 * d:.0f} mm from the robust "
                f"centre of the others (limits {math.degrees(thr_a):.2f} deg / {1000 * thr_d:.0f} mm, "
                f"{outlier_mad:g} MAD)")))
    kept = [p for p, ok in zip(prepared, inlier) if ok]
    return N_T_G.inverse(), kept, rejected


def calibrate_paper(samples, K_nav: Intrinsics, K_ins: Intrinsics, target, *, outlier_mad: float = 3.5
                    ) -> CalibrationResult:
    """The paper's method with robust rejection of per-sample outliers (see the module docstring)."""
    samples = _validate(samples, K_nav, K_ins, target)
    _check_mad(outlier_mad)
    prepared, rejected = _prepare(samples, K_nav, K_ins, target)
    _require_enough(prepared, rejected, "paper's method")
    G_T_N, kept, rej = _paper(prepared, outlier_mad)
    _require_enough(kept, rejected + rej, "paper's method after outlier rejection")
    model = KinematicModel(K_nav, K_ins, G_T_N)
    return _finish(model, "paper", kept, rejected + rej, [_NOTE_IDEAL, _NOTE_PAN], [n for n, _ in rejected])


# --- joint refinement -------------------------------------------------------------------------------------------

def mounting_observable(samples: list[CalibrationSample], *, min_angle_deg: float = 0.2,
                        min_axis_spread_deg: float = 10.0) -> tuple[bool, str]:
    """Whether the gimbal orientations can determine the mounting (rotation and offset), and why not.

    The mounting is seen through how the inspection view changes while the gimbal turns at one placement
    (the hand-eye relation AX = XB): it needs relative rotations within placements about at least two axes at
    least ``min_axis_spread_deg`` apart. Across placements alone it rests on the navigation camera's own target
    pose, far too weak with a small target, so that does not count.
    """
    by_pl: dict[int, list[np.ndarray]] = {}
    for s in samples:
        by_pl.setdefault(s.placement, []).append(s.G_R_Gt)
    axes = []
    for Rs in by_pl.values():
        for i in range(len(Rs)):
            for j in range(i + 1, len(Rs)):
                rv = Rotation.from_matrix(Rs[j].T @ Rs[i]).as_rotvec()  # Gt(i) -> Gt(j), axis in G_t
                if np.linalg.norm(rv) >= math.radians(min_angle_deg):
                    axes.append(rv / np.linalg.norm(rv))
    single = sum(1 for Rs in by_pl.values() if len(Rs) < 2)
    if len(axes) >= 2:
        s = np.linalg.svd(np.asarray(axes), compute_uv=False)
        if s[1] / s[0] >= math.tan(math.radians(min_axis_spread_deg) / 2):
            return True, ""
    why = (
        "the mounting (C_R_Gt and the combined offset) cannot be observed from these samples: it needs at least "
        "2 gimbal orientations at a placement, and the changes between orientations must turn about two "
        f"different axes (vary both pan and tilt); {single} of {len(by_pl)} placement(s) have a single "
        "orientation. Add gimbal orientations that differ in pan and in tilt at each placement (4 per placement "
        "is a good protocol), or use method='joint'"
    )
    return False, why


def _check_mad(outlier_mad) -> None:
    if not (isinstance(outlier_mad, (int, float)) and math.isfinite(outlier_mad) and outlier_mad > 0):
        raise InputError(f"outlier_mad: expected a number > 0 (e.g. 3.5), got {outlier_mad!r}")


def _resection_G_T_N(prepared, model: KinematicModel) -> RigidTransform | None:
    """``G_T_N`` by one PnP of all navigation corners against their positions in G from the inspection poses."""
    G_T_M = _G_T_M_from_ins(prepared, model)
    X_G = np.concatenate([G_T_M[p.sample.placement] @ p.sample.nav.object_points for p in prepared])
    uv = np.concatenate([p.sample.nav.image_points for p in prepared])
    try:
        ok, rvec, tvec = cv2.solvePnP(X_G, uv, model.K_nav.K, np.zeros(5), flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return None
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    return RigidTransform(R, tvec.reshape(3)).inverse()


def _joint_solve(prepared, rejected, K_nav, K_ins, *, mask, loss, f_scale_px, outlier_mad, initial, max_rounds,
                 min_outlier_px, what):
    """The robust joint fit with outlier rounds: (problem, x, kept samples, rejected with the new ones)."""
    mask = _mounting_mask(mask)
    mounting = bool(mask.all())
    rejected = list(rejected)
    # Start: G_T_N from the given model, else the better of the paper's method and a resection.
    if initial is not None:
        G_T_N0 = initial.G_T_N
        C_T_Gt0 = RigidTransform(initial.C_T_Gt.R, initial.combined_offset_C) if mask.any() else RigidTransform()
        candidates = [G_T_N0]
    else:
        C_T_Gt0 = RigidTransform()
        candidates = [_paper(prepared, outlier_mad)[0]]
        ideal0 = KinematicModel(K_nav, K_ins, candidates[0])
        res = _resection_G_T_N(prepared, ideal0)
        if res is not None:
            candidates.append(res)
    best = None
    for G_T_N0 in candidates:
        model0 = KinematicModel(K_nav, K_ins, G_T_N0, np.zeros(3), C_T_Gt0)
        G_T_M0 = _G_T_M_from_ins(prepared, model0)
        prob = _Problem(prepared, K_nav, K_ins, G_T_N=G_T_N0, C_T_Gt=C_T_Gt0, G_T_M=G_T_M0,
                        estimate_extrinsic=True, mounting=mask)
        cost = float(np.sum(prob.residual(prob.x0()) ** 2))
        if best is None or cost < best[0]:
            best = (cost, G_T_N0)
    G_T_N0 = best[1]

    def make(kept_, G_T_N_, C_T_Gt_):
        model_ = KinematicModel(K_nav, K_ins, G_T_N_, np.zeros(3), C_T_Gt_)
        if mounting or not mask.any():
            ref = C_T_Gt_
        else:  # partial mounting: the fixed terms stay at zero, so the reference is the identity
            ref = RigidTransform()
        prob_ = _Problem(kept_, K_nav, K_ins, G_T_N=G_T_N_, C_T_Gt=ref, G_T_M=_G_T_M_from_ins(kept_, model_),
                         estimate_extrinsic=True, mounting=mask)
        x0_ = prob_.x0()
        if mask.any() and not mounting:
            x0_[prob_.o_mnt:prob_.o_pl] = np.concatenate([Rotation.from_matrix(C_T_Gt_.R).as_rotvec(),
                                                          C_T_Gt_.t])[mask]
        return prob_, x0_

    kept = list(prepared)
    for _round in range(max_rounds):
        prob, x0 = make(kept, G_T_N0, C_T_Gt0)
        x = prob.solve(loss, f_scale_px, x0)
        G_T_N0, C_T_Gt0, _ = prob.transforms(x)
        rms_n, rms_i = prob.sample_rms(x)
        # A marker sample has only 4 corners: its RMS is a chi variable with 8 degrees of freedom, whose right
        # tail reaches past median + 3.5 MAD a few times in a hundred. Twice the median keeps honest samples.
        thr_n = _mad_threshold(rms_n, outlier_mad, min_outlier_px, min_ratio=2.0)
        thr_i = _mad_threshold(rms_i, outlier_mad, min_outlier_px, min_ratio=2.0)
        score = np.maximum(rms_n / thr_n, rms_i / thr_i)
        # Worst first: a gross outlier drags its neighbours above the limit too; they are judged again after
        # the re-solve without it.
        bad = (score > 1.0) & (score >= 0.5 * score.max())
        if not np.any(bad):
            break
        for p, b, rn, ri in zip(kept, bad, rms_n, rms_i):
            if b:
                rejected.append((p.sample.name, (
                    f"joint refinement: reprojection RMS {rn:.2f} px (navigation) / {ri:.2f} px (inspection), "
                    f"above the limits {thr_n:.2f} / {thr_i:.2f} px ({outlier_mad:g} MAD over samples)")))
        kept = [p for p, b in zip(kept, bad) if not b]
        _require_enough(kept, rejected, f"{what} after outlier rejection")
        if mounting:
            ok, why = mounting_observable([p.sample for p in kept])
            if not ok:
                raise CalibrationError(f"after outlier rejection, {why}")
    else:
        # The last round rejected samples: solve once more on what is left.
        prob, x0 = make(kept, G_T_N0, C_T_Gt0)
        x = prob.solve(loss, f_scale_px, x0)
    return prob, x, kept, rejected


def _mounting_notes(C_T_Gt: RigidTransform, mask=None) -> list[str]:
    ang = mounting_angles_deg(C_T_Gt)
    notes = [
        "pan zero-offset: folded into G_T_N (a rotation about the pan axis; the data cannot separate them)",
        "tilt zero-offset: folded into the mounting rotation C_R_Gt (a rotation about y; the data cannot "
        "separate them), so the reported mounting pitch includes it",
        "induced translation Gt_t_G and mounting offset C_t_Gt: only C_R_Gt Gt_t_G + C_t_Gt is observable; "
        "estimated as one offset, stored as C_T_Gt.t with Gt_t_G = 0",
        "mounting estimate: roll {roll_deg:.3f} deg, pitch {pitch_deg:.3f} deg, yaw {yaw_deg:.3f} deg; "
        "combined offset ".format(**ang) + np.array2string(1000 * C_T_Gt.t, precision=1) + " mm (in C)",
    ]
    return notes


def _centred(prob: _Problem, x: np.ndarray, kept, mask) -> tuple[_Problem, np.ndarray]:
    """The same fit as a problem linearised at its solution: G_T_N and target poses as references, the mounting
    rotation as a rotation vector about the identity and the offset absolute (so a term at zero is "fixed")."""
    G_T_N, C_T_Gt, N_T_M = prob.transforms(x)
    G_T_M = {pl: G_T_N @ T for pl, T in N_T_M.items()}
    mask = _mounting_mask(mask)
    ref_C = RigidTransform(np.eye(3), np.where(mask[3:], 0.0, C_T_Gt.t))
    cp = _Problem(kept, prob.K_nav, prob.K_ins, G_T_N=G_T_N, C_T_Gt=ref_C, G_T_M=G_T_M, estimate_extrinsic=True,
                  mounting=mask)
    xc = cp.x0()
    m6 = np.concatenate([Rotation.from_matrix(C_T_Gt.R).as_rotvec(), C_T_Gt.t])
    if mask.any():
        xc[cp.o_mnt:cp.o_pl] = m6[mask]
    return cp, xc


def _uncertainty(prob: _Problem, x: np.ndarray, kept, mask, loss: str, f_scale_px: float, *, fixed_note=None):
    """The report of a joint fit's uncertainty (see :mod:`microinspect.calibration.evidence`) and its analysis."""
    from microinspect.calibration import evidence as ev

    cp, xc = _centred(prob, x, kept, mask)
    uv, d = ev.focus_points(prob.K_nav)
    an = ev.analyse(cp, xc, loss, f_scale_px, uv, d)
    G_T_N, C_T_Gt, _ = cp.transforms(xc)
    sig = ev.sigmas(an, G_T_N.R, np.eye(3))
    ps = math.degrees(an.pointing_sigma_rad())
    unc = {
        "sigma": {k: round(v, 5) for k, v in sig.items()},
        "units": {k: ("deg" if ev.is_angle(k) else "mm") for k in sig},
        "frames": "G_T_N rotation: small rotation about G's x/y/z; G_T_N t: in G; mount roll/pitch/yaw: about "
                  "C's x/y/z (x: the optical axis); offset: in C",
        "noise_px": {k: round(v, 4) for k, v in an.noise_px.items()},
        "pointing_sigma_deg": round(ps, 5),
        "pointing_sigma_over": "RMS over a 5x4 grid of the central 80 % of the navigation view at 4 depths "
                               "spread over 1.5-6 m",
        "predicted_mean_pointing_error_deg": round(math.degrees(an.predicted_mean_error_rad()), 5),
        "fixed": list(fixed_note or []),
    }
    return unc, an, cp, xc


def calibrate_joint(
    samples,
    K_nav: Intrinsics,
    K_ins: Intrinsics,
    target,
    *,
    mounting=True,
    loss: str = "soft_l1",
    outlier_mad: float = 3.5,
    initial: KinematicModel | None = None,
    f_scale_px: float = 1.0,
    max_rounds: int = 5,
    min_outlier_px: float = 1.0,
) -> CalibrationResult:
    """Joint refinement: one robust least-squares problem over all samples (see the module docstring).

    Args:
        mounting: also estimate the inspection camera's mounting rotation ``C_R_Gt`` and the combined offset
            (True), none of it (False), or six booleans naming which of :data:`MOUNTING_TERMS` to estimate (the
            others fixed at zero).
        loss: a ``scipy.optimize.least_squares`` loss; ``f_scale_px`` is where it turns robust (pixels).
        outlier_mad: after each solve, a sample whose RMS reprojection error in either image exceeds the median
            over samples by this many (normalised) MADs, twice the median and ``min_outlier_px`` is an outlier;
            the worst of them (within a factor 2 of the worst) are rejected and it re-solves, up to
            ``max_rounds`` times.
        initial: a starting model (its ``G_T_N`` and mounting); default: the paper's method or a resection of
            all navigation corners, whichever explains the corners better.

    Raises:
        CalibrationError: fewer than 3 usable samples, or (``mounting``) orientations that cannot determine it.
    """
    samples = _validate(samples, K_nav, K_ins, target)
    _check_mad(outlier_mad)
    if loss not in LOSSES:
        raise InputError(f"loss: expected one of {', '.join(LOSSES)}, got {loss!r}")
    if initial is not None and not isinstance(initial, KinematicModel):
        raise InputError(f"initial: expected a KinematicModel or None, got {type(initial).__name__}")
    mask = _mounting_mask(mounting)
    method = "joint-mounting" if mask.all() else ("joint" if not mask.any() else "joint-partial")
    prepared, rejected = _prepare(samples, K_nav, K_ins, target)
    skipped = [n for n, _ in rejected]
    _require_enough(prepared, rejected, f"joint refinement ({method})")
    if mask.all():
        ok, why = mounting_observable([p.sample for p in prepared])
        if not ok:
            raise CalibrationError(why)
    prob, x, kept, rejected = _joint_solve(
        prepared, rejected, K_nav, K_ins, mask=mask, loss=loss, f_scale_px=f_scale_px, outlier_mad=outlier_mad,
        initial=initial, max_rounds=max_rounds, min_outlier_px=min_outlier_px, what=f"joint refinement ({method})")
    G_T_N, C_T_Gt, _ = prob.transforms(x)
    if mask.any():
        model = KinematicModel(K_nav, K_ins, G_T_N, np.zeros(3), C_T_Gt)
        notes = _mounting_notes(C_T_Gt)
        if not mask.all():
            notes.append("fixed at zero (not estimated): " + ", ".join(
                n for n, m in zip(MOUNTING_TERMS, mask) if not m))
    else:
        model = KinematicModel(K_nav, K_ins, G_T_N)
        notes = [_NOTE_IDEAL, _NOTE_PAN]
    if not prob.converged:
        notes.append("the solver stopped at its evaluation limit before converging; check the result's "
                     "reprojection RMS, and the samples for gross errors")
    unc, _, _, _ = _uncertainty(prob, x, kept, mask, loss, f_scale_px)
    return _finish(model, method, kept, rejected, notes, skipped, prob, x, uncertainty=unc)


def calibrate_auto(
    samples,
    K_nav: Intrinsics,
    K_ins: Intrinsics,
    target,
    *,
    loss: str = "soft_l1",
    outlier_mad: float = 3.5,
    initial: KinematicModel | None = None,
    f_scale_px: float = 1.0,
) -> CalibrationResult:
    """Joint refinement with the mounting terms chosen by evidence (the default method, "auto").

    The outliers are found with the largest model the samples support (all six mounting terms when the
    orientations can determine them, else none); every nested model (each subset of the six terms fixed at zero)
    is then scored by its estimated mean squared pointing error over the navigation view
    (:func:`microinspect.calibration.evidence.select_mounting`), and the best is re-fitted. The result's
    ``selection`` names the chosen model, why, and every term fixed with its reason; ``uncertainty`` gives the
    1-sigma of every estimated parameter and the predicted pointing sigma.
    """
    from microinspect.calibration import evidence as ev

    samples = _validate(samples, K_nav, K_ins, target)
    _check_mad(outlier_mad)
    if loss not in LOSSES:
        raise InputError(f"loss: expected one of {', '.join(LOSSES)}, got {loss!r}")
    if initial is not None and not isinstance(initial, KinematicModel):
        raise InputError(f"initial: expected a KinematicModel or None, got {type(initial).__name__}")
    prepared, rejected = _prepare(samples, K_nav, K_ins, target)
    skipped = [n for n, _ in rejected]
    _require_enough(prepared, rejected, "joint refinement (auto)")
    common = dict(loss=loss, f_scale_px=f_scale_px, outlier_mad=outlier_mad, max_rounds=5, min_outlier_px=1.0)
    ok, why = mounting_observable([p.sample for p in prepared])
    selection: dict = {"criterion": "focused information criterion: estimated mean squared pointing error over "
                                    "the navigation view (bias of the fixed terms + variance of the estimated ones)"}
    if not ok:
        prob, x, kept, rejected = _joint_solve(prepared, rejected, K_nav, K_ins, mask=False, initial=initial,
                                               what="joint refinement (auto)", **common)
        free = (False,) * 6
        selection.update(chosen=ev.model_label(free), free_terms=[], reason=why,
                         fixed=[{"term": t, "value": 0.0, "reason": "the orientations cannot determine the mounting"}
                                for t in MOUNTING_TERMS], undetermined=list(MOUNTING_TERMS), fixed_with_offset=[],
                         candidates=[])
        unc, an, _, _ = _uncertainty(prob, x, kept, False, loss, f_scale_px)
    else:
        prob_f, x_f, kept, rejected = _joint_solve(prepared, rejected, K_nav, K_ins, mask=True, initial=initial,
                                                   what="joint refinement (auto)", **common)
        ref = [True] * 6
        unc_f, an_f, cp_f, xc_f = _uncertainty(prob_f, x_f, kept, ref, loss, f_scale_px)
        sig_all = dict(unc_f["sigma"])
        est_all = dict(zip(MOUNTING_TERMS, np.concatenate([np.degrees(xc_f[6:9]), 1000 * xc_f[9:12]])))
        undetermined = []
        with_offset = []  # offset components fixed because another component is undetermined
        while (i := ev.worst_undetermined(an_f, ref)) is not None:
            undetermined.append(i)
            ref[i] = False
            if i >= 3:  # the offset is one vector: a part of it fitted takes up the error of the fixed part
                with_offset += [j for j in range(3, 6) if ref[j]]
                ref[3:] = [False] * 3
            G_T_N, C_T_Gt, _ = prob_f.transforms(x_f)
            init = KinematicModel(K_nav, K_ins, G_T_N, np.zeros(3), C_T_Gt)
            prob_f, x_f, _, _ = _joint_solve(kept, [], K_nav, K_ins, mask=ref, initial=init,
                                             what="joint refinement (auto)", **{**common, "max_rounds": 1})
            unc_f, an_f, cp_f, xc_f = _uncertainty(prob_f, x_f, kept, ref, loss, f_scale_px)
        x_mount = xc_f[cp_f.o_mnt:cp_f.o_pl]
        best, cands = ev.select_mounting(an_f, x_mount, ref)
        free = best.free
        ref_sig = unc_f["sigma"]
        ref_est = dict(zip([t for t, f in zip(MOUNTING_TERMS, ref) if f],
                           [math.degrees(v) if k < 3 else 1000 * v for k, v in
                            zip([j for j in range(6) if ref[j]], x_mount)]))
        reference = next(c for c in cands if tuple(c.free) == tuple(ref))
        none = next((c for c in cands if not any(c.free)), None)
        fixed = []
        for i, term in enumerate(MOUNTING_TERMS):
            if free[i]:
                continue
            unit = "deg" if i < 3 else "mm"
            limit = math.degrees(ev.UNDETERMINED[i]) if i < 3 else 1000 * ev.UNDETERMINED[i]
            if i in with_offset:
                und_off = ", ".join(MOUNTING_TERMS[j] for j in undetermined if j >= 3)
                why_i = (f"fixed with the undetermined offset components ({und_off}): "
                         "the offset is one vector, and a part of it fitted would take up the error of the fixed "
                         f"part (it was {est_all[term]:+.3f} +- {sig_all[term]:.3f} {unit} with all six terms free); "
                         + _what_determines(i))
            elif i in undetermined:
                why_i = (f"cannot be determined by these samples: {est_all[term]:+.3f} +- {sig_all[term]:.3f} "
                         f"{unit} with all six terms free (a 1-sigma above {limit:g} {unit}, what is known of a "
                         "mounting without samples); " + _what_determines(i))
            else:
                why_i = (f"estimated {ref_est[term]:+.3f} +- {ref_sig[term]:.3f} {unit}: not worth estimating "
                         "(it would add more pointing variance than the bias it removes)")
            fixed.append({"term": term, "value": 0.0, "reason": why_i})
        reason = (f"lowest estimated pointing RMSE over the view, {best.rmse_deg:.4f} deg (bias "
                  f"{math.degrees(math.sqrt(best.bias2_rad2)):.4f}, sigma {math.degrees(math.sqrt(best.var_rad2)):.4f})"
                  f"; {reference.label()} (the reference): {reference.rmse_deg:.4f} deg")
        if none is not None and none is not reference:
            reason += f"; no mounting terms: {none.rmse_deg:.4f} deg"
        selection.update(
            chosen=best.label(), free_terms=[t for t, f in zip(MOUNTING_TERMS, free) if f], reason=reason,
            fixed=fixed, undetermined=[MOUNTING_TERMS[i] for i in undetermined],
            fixed_with_offset=[MOUNTING_TERMS[i] for i in with_offset],
            candidates=[{"model": c.label(), "pointing_rmse_deg": round(c.rmse_deg, 5),
                         "bias_deg": round(math.degrees(math.sqrt(c.bias2_rad2)), 5),
                         "sigma_deg": round(math.degrees(math.sqrt(c.var_rad2)), 5)} for c in cands[:8]],
        )
        if undetermined:
            G_T_N_f, C_T_Gt_f, _ = prob_f.transforms(x_f)
            sug = suggest_placement(KinematicModel(K_nav, K_ins, G_T_N_f, np.zeros(3), C_T_Gt_f), kept, target,
                                    sorted(undetermined))
            if sug is not None:
                selection["suggestion"] = sug
        if tuple(free) == tuple(ref):
            prob, x = prob_f, x_f
            unc, an = unc_f, an_f
        else:
            G_T_N, C_T_Gt, _ = prob_f.transforms(x_f)
            init = KinematicModel(K_nav, K_ins, G_T_N, np.zeros(3), C_T_Gt)
            prob, x, kept2, rej2 = _joint_solve(kept, [], K_nav, K_ins, mask=free, initial=init,
                                                what="joint refinement (auto)", **{**common, "max_rounds": 1})
            rejected = rejected + rej2
            kept = kept2
            unc, an, _, _ = _uncertainty(prob, x, kept, free, loss, f_scale_px)
    G_T_N, C_T_Gt, _ = prob.transforms(x)
    unc["fixed"] = [f["term"] for f in selection["fixed"]]
    if any(free):
        model = KinematicModel(K_nav, K_ins, G_T_N, np.zeros(3), C_T_Gt)
        notes = _mounting_notes(C_T_Gt)
    else:
        model = KinematicModel(K_nav, K_ins, G_T_N)
        notes = [_NOTE_PAN]
    notes.insert(0, f"model chosen by evidence: {selection['chosen']} ({selection['reason']})")
    for f in selection["fixed"]:
        notes.append(f"{f['term']} fixed at 0: {f['reason']}")
    sug = selection.get("suggestion")
    if sug is not None:
        now = ", ".join(f"{k} {v:g} -> {sug['sigma_with_it'][k]:g}" for k, v in sug["sigma_now"].items())
        notes.append(f"to determine {', '.join(sug['sigma_now'])}: add a placement at the {sug['nav_position']} of "
                     f"the navigation view, {sug['range_m']:g} m away, with {sug['orientations']} gimbal orientations "
                     f"(predicted 1-sigma, deg or mm, with all six terms free: {now})")
    if not prob.converged:
        notes.append("the solver stopped at its evaluation limit before converging; check the result's "
                     "reprojection RMS, and the samples for gross errors")
    return _finish(model, "auto", kept, rejected, notes, skipped, prob, x, uncertainty=unc, selection=selection)


def _what_determines(i: int) -> str:
    """What kind of sample would determine mounting term ``i``, in words."""
    if i == 0:
        return ("a roll about the optical axis separates from G_T_N only as the gimbal turns: add orientations "
                "with larger pan and tilt steps at a placement (as far as the marker stays in the inspection view) "
                "and placements far apart in the navigation view")
    if i in (1, 2):
        return ("separates from G_T_N only as the gimbal turns: add placements near the edges of the navigation "
                "view (large pan and tilt between placements) and larger steps at each")
    return ("an offset shows as parallax between placements at different ranges and gimbal angles: add "
            "placements nearer (as near as the marker still fits the inspection view) and farther, and at the "
            "edges of the navigation view")


# --- OpenCV's robot-world hand-eye -------------------------------------------------------------------------------

def calibrate_opencv_handeye(samples, K_nav: Intrinsics, K_ins: Intrinsics, target, *,
                             cv_method: int = cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH) -> CalibrationResult:
    """OpenCV's ``calibrateRobotWorldHandEye`` as a baseline on the same samples.

    Per placement (the target must stay put, so the target is the world only within one placement):
    world = target M, base = G, gripper = G_t, camera = I. OpenCV takes ``cam_T_world = I_T_M`` (PnP of the
    inspection image) and ``gripper_T_base = Gt_T_G = G_R_Gt^T`` (no translation: the gimbal reports a rotation)
    and returns ``world_T_base = M_T_G`` and ``cam_T_gripper = I_T_Gt``. Then every sample gives
    ``N_T_G = N_T_M M_T_G`` with its navigation PnP pose, averaged as the paper averages. It needs 3 or more
    orientations per placement; the others are rejected. No outlier rejection (a plain baseline).
    """
    samples = _validate(samples, K_nav, K_ins, target)
    prepared, rejected = _prepare(samples, K_nav, K_ins, target)
    skipped = [n for n, _ in rejected]
    _require_enough(prepared, rejected, "OpenCV hand-eye")
    by_pl: dict[int, list[_Prepared]] = {}
    for p in prepared:
        by_pl.setdefault(p.sample.placement, []).append(p)
    N_T_G_all, I_T_Gt_all, kept = [], [], []
    for pl, group in sorted(by_pl.items()):
        if len(group) < 3:
            rejected.extend((p.sample.name, (
                f"OpenCV hand-eye: placement {pl} has {len(group)} usable orientation(s); "
                "calibrateRobotWorldHandEye needs 3 or more")) for p in group)
            continue
        R_w2c = [p.I_T_M.R for p in group]
        t_w2c = [p.I_T_M.t.reshape(3, 1) for p in group]
        R_b2g = [np.ascontiguousarray(p.sample.G_R_Gt.T) for p in group]
        t_b2g = [np.zeros((3, 1)) for _ in group]
        try:
            R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(R_w2c, t_w2c, R_b2g, t_b2g, method=cv_method)
            M_T_G = RigidTransform(_orthonormal(R_b2w), np.asarray(t_b2w).reshape(3))
            I_T_Gt = RigidTransform(_orthonormal(R_g2c), np.asarray(t_g2c).reshape(3))
        except (cv2.error, InputError) as e:
            rejected.extend((p.sample.name, f"OpenCV hand-eye failed on placement {pl}: {e}") for p in group)
            continue
        I_T_Gt_all.append(I_T_Gt)
        for p in group:
            N_T_G_all.append(p.N_T_M @ M_T_G)
            kept.append(p)
    _require_enough(kept, rejected, "OpenCV hand-eye")
    G_T_N = mean_transform(N_T_G_all).inverse()
    I_T_Gt = mean_transform(I_T_Gt_all)
    C_T_Gt = RigidTransform(I_R_C).inverse() @ I_T_Gt
    model = KinematicModel(K_nav, K_ins, G_T_N, np.zeros(3), C_T_Gt)
    turns = [math.degrees(Rotation.from_matrix(a.sample.G_R_Gt.T @ b.sample.G_R_Gt).magnitude())
             for pl in by_pl.values() for i, a in enumerate(pl) for b in pl[i + 1:]]
    notes = [
        "OpenCV calibrateRobotWorldHandEye per placement (world = target, base = G, gripper = G_t, camera = I); "
        "G_T_N averaged over samples through the navigation camera's target poses; I_T_Gt averaged over placements "
        "and kept as the mounting (C_T_Gt)",
        _NOTE_PAN,
    ]
    if turns and float(np.median(turns)) < HANDEYE_MIN_TURN_DEG:
        notes.append(
            f"the gimbal turns by a median {float(np.median(turns)):.2f} deg between orientations of a placement: "
            "hand-eye solves AX = XB from those relative motions, and the inspection camera's own target rotation "
            "(PnP of a marker seen through a narrow lens) is uncertain by about as much, so this baseline is "
            f"unreliable here; it needs turns of {HANDEYE_MIN_TURN_DEG:g} deg or more (use the default method)")
    return _finish(model, "opencv-handeye", kept, rejected, notes, skipped)


def _orthonormal(R) -> np.ndarray:
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float).reshape(3, 3))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt


# --- drawing support ------------------------------------------------------------------------------------------------

def reproject(result: CalibrationResult, sample: CalibrationSample, target
              ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Where ``result`` puts a sample's corners in both images: (uv_nav (M, 2), uv_ins (K, 2)), either may be None.

    The corners predicted are those the sample observed in that image (in its order), or every target corner
    when the image saw none. The target pose is the placement's from ``result.N_T_M``; for a placement the
    result never solved (all its samples skipped or rejected), it is fitted to this sample with the model fixed,
    and both are None when the sample gives no pose. Inspection pixels behind the camera are NaN.
    """
    if not isinstance(result, CalibrationResult):
        raise InputError(f"result: expected a CalibrationResult, got {type(result).__name__}")
    model = result.model
    N_T_M = result.N_T_M.get(sample.placement)
    if N_T_M is None:
        prepared, _ = _prepare([sample], model.K_nav, model.K_ins, target)
        if not prepared:
            return None, None
        prob, x = _fit_target_poses(prepared, model)
        N_T_M = prob.transforms(x)[2][sample.placement]
    X_all = target.corner_points()
    X_nav = sample.nav.object_points if sample.nav is not None and len(sample.nav) else X_all
    X_ins = sample.ins.object_points if sample.ins is not None and len(sample.ins) else X_all
    uv_nav = model.K_nav.project(N_T_M @ X_nav)
    uv_ins = model.K_ins.project(model.I_T_N(sample.G_R_Gt) @ (N_T_M @ X_ins))
    return uv_nav, uv_ins


# --- entry point ---------------------------------------------------------------------------------------------------

def calibrate(
    samples,
    K_nav: Intrinsics,
    K_ins: Intrinsics,
    target,
    method: str = "auto",
    *,
    loss: str = "soft_l1",
    outlier_mad: float = 3.5,
    initial: KinematicModel | None = None,
) -> CalibrationResult:
    """Calibrate ``G_T_N`` (and, for "joint-mounting", the mounting) from samples with one of :data:`METHODS`.

    Args:
        samples: calibration samples (undistorted pixels, body-relative reported ``G_R_Gt``).
        K_nav, K_ins: the two cameras' intrinsics (distortion already removed from the pixels).
        target: the target the corners belong to.
        method: "paper", "joint", "joint-mounting" (default) or "opencv-handeye".
        loss, outlier_mad, initial: see :func:`calibrate_joint` (``outlier_mad`` also for the paper's method).

    Raises:
        InputError: unknown method or bad arguments.
        CalibrationError: when the samples cannot determine what was asked (the message names what to add).
    """
    if method not in METHODS:
        raise InputError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    from microinspect.calibration.folder import check_placements

    samples, flags = check_placements(_validate(samples, K_nav, K_ins, target))
    if method == "auto":
        res = calibrate_auto(samples, K_nav, K_ins, target, loss=loss, outlier_mad=outlier_mad, initial=initial)
    elif method == "paper":
        res = calibrate_paper(samples, K_nav, K_ins, target, outlier_mad=outlier_mad)
    elif method in ("joint", "joint-mounting"):
        res = calibrate_joint(samples, K_nav, K_ins, target, mounting=method == "joint-mounting", loss=loss,
                              outlier_mad=outlier_mad, initial=initial)
    else:
        res = calibrate_opencv_handeye(samples, K_nav, K_ins, target)
    if not flags:
        return res
    return replace(res, flags=flags, notes=[*res.notes, f"{len(flags)} sample(s) flagged for an inconsistent "
                                                        "placement id and solved as a placement of their own"])


# --- what would determine a fixed term ------------------------------------------------------------------------------

def suggest_placement(result_model: KinematicModel, kept, target, terms: list[int], *, orientations: int = 4,
                      noise_px: float = 0.5, seed: int = 0) -> dict | None:
    """The one extra placement (marker position in the navigation view and range) that would most lower the
    1-sigma of the mounting ``terms`` (indices into :data:`MOUNTING_TERMS`), predicted with the model.

    Candidates: a 3 x 3 grid over the central 80 % of the navigation view, each at the nearest range where the
    marker still fits the inspection view with room to step the gimbal and at 1.6 times that; each placement gets
    ``orientations`` gimbal orientations around the aim (as the protocol steps them), its corners predicted
    noise-free with ``result_model``. The information of the existing samples plus the candidate's gives the
    predicted sigma (``noise_px`` corner noise). Returns None when no candidate fits both views.
    """
    from microinspect.calibration import synthetic as syn

    prepared = [p for p in kept]
    if not prepared or not terms:
        return None
    K_nav, K_ins = result_model.K_nav, result_model.K_ins
    X_M = target.corner_points()
    extent = float(np.ptp(X_M[:, :2], axis=0).max())
    d_near = 1.25 * K_ins.fy * extent / (0.8 * K_ins.height)  # the marker at 80 % of the height, 1.25 for its tilt
    rng = np.random.default_rng(seed)

    def sigma_of(samples_extra):
        allp = prepared + samples_extra
        C_T_Gt = RigidTransform(np.eye(3), np.zeros(3))
        G_T_M = _G_T_M_from_ins(allp, result_model)
        prob = _Problem(allp, K_nav, K_ins, G_T_N=result_model.G_T_N, C_T_Gt=C_T_Gt, G_T_M=G_T_M,
                        estimate_extrinsic=True, mounting=True)
        x = prob.x0()
        x[6:12] = np.concatenate([Rotation.from_matrix(result_model.C_T_Gt.R).as_rotvec(),
                                  result_model.combined_offset_C])
        J = prob.jacobian(x)
        cov = np.linalg.pinv(J.T @ J, rcond=1e-12) * noise_px ** 2
        return np.sqrt(np.maximum(np.diag(cov)[6:12], 0.0))

    base = sigma_of([])
    best = None
    next_pl = max(p.sample.placement for p in prepared) + 1
    for fu in (0.2, 0.5, 0.8):
        for fv in (0.2, 0.5, 0.8):
            for d in (d_near, 1.6 * d_near):
                uv = np.array([fu * (K_nav.width - 1), fv * (K_nav.height - 1)])
                ray = K_nav.rays(uv)
                p_N = ray / np.linalg.norm(ray) * d
                N_T_M = syn._target_pose(rng, target, p_N, 0.0, 0.0)
                orients = syn._orientations(rng, result_model, target, N_T_M, X_M, orientations, len(X_M), 0.45)
                if orients is None:
                    continue
                extra = []
                for j, (pan, tilt) in enumerate(orients):
                    R = gimbal_rotation(pan, tilt)
                    nav = MarkerObservation(K_nav.project(N_T_M @ X_M), X_M, np.arange(len(X_M)))
                    ins = MarkerObservation(K_ins.project(result_model.I_T_N(R) @ (N_T_M @ X_M)), X_M,
                                            np.arange(len(X_M)))
                    s = CalibrationSample(f"candidate_{j}", next_pl, R, nav, ins)
                    ip = estimate_pose(ins, K_ins, target)
                    npose = estimate_pose(nav, K_nav, target)
                    if ip is None or npose is None:
                        break
                    extra.append(_Prepared(s, npose, ip))
                else:
                    sig = sigma_of(extra)
                    score = float(np.sum((sig[terms] / base[terms]) ** 2))
                    if best is None or score < best[0]:
                        best = (score, fu, fv, d, sig)
    if best is None:
        return None
    _, fu, fv, d, sig = best
    where = {0.2: ("upper", "left"), 0.5: ("middle", "centre"), 0.8: ("lower", "right")}
    return {"nav_position": f"{where[fv][0]} {where[fu][1]}".replace("middle centre", "centre"),
            "nav_fraction_uv": [fu, fv], "range_m": round(d, 2), "orientations": orientations,
            "sigma_now": {MOUNTING_TERMS[i]: _unit_value(i, base[i]) for i in terms},
            "sigma_with_it": {MOUNTING_TERMS[i]: _unit_value(i, sig[i]) for i in terms}}


def _unit_value(i: int, v: float) -> float:
    return round(float(math.degrees(v)), 4) if i < 3 else round(float(1000.0 * v), 2)
