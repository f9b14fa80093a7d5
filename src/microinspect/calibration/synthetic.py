"""Synthetic calibration scenarios with a known truth, and their corner observations.

A scenario follows the user's protocol: K marker placements across the navigation view at 2-3 m, and at each
placement J gimbal orientations aimed near the target, while target and drone stay still. The truth is a full
:class:`~microinspect.geometry.kinematics.KinematicModel` (induced translation and mounting misalignment included)
plus the gimbal's zero-offsets: the gimbal *reports* an angle while it actually sits at ``reported + offset``.

:func:`observe` projects the target corners through the true model (navigation: ``K_nav N_T_M``; inspection:
``K_ins I_T_N(actual G_R_Gt) N_T_M``), adds Gaussian pixel noise and drops corners outside the images; the samples
carry the *reported* gimbal orientation, as a real gimbal would give them.

What a calibration can recover is :meth:`SyntheticScenario.identifiable_truth`: the truth with the zero-offsets
folded the way the kinematics module's docstring says (pan into ``G_T_N``, tilt into ``C_R_Gt``) and the two
offsets combined into one vector.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from microinspect.calibration.samples import CalibrationSample, MarkerObservation
from microinspect.calibration.targets import CharucoTarget, MarkerTarget
from microinspect.errors import InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import I_R_C, KinematicModel
from microinspect.geometry.pointing import solve_pan_tilt
from microinspect.geometry.transforms import RigidTransform, gimbal_rotation, rot_y, rot_z


def simulation_rig_G_T_N() -> RigidTransform:
    """The simulated rig's extrinsic: ``N_T_G`` with rotation ``[[0,1,0],[0,0,1],[1,0,0]]`` and (0, 0.25, 0.1) m.

    Read as the facts file gives it (``N_T_G``): the gimbal centre is 0.25 m below and 0.1 m ahead of the
    navigation camera, i.e. N sits at (-0.1, 0, -0.25) m in G.
    """
    return RigidTransform(I_R_C, [0.0, 0.25, 0.1]).inverse()


@dataclass(frozen=True, eq=False)
class SyntheticScenario:
    """A calibration scene with its truth.

    Attributes:
        truth: the full true model (incl. ``Gt_t_G`` and ``C_T_Gt``) with the true ``G_T_N``.
        pan_offset_rad, tilt_offset_rad: gimbal zero-offsets: actual angle = reported angle + offset.
        target: the target that was placed.
        N_T_M: per placement, the target pose in the navigation optical frame.
        reported: per placement, the J reported ``G_R_Gt`` (3, 3): what the gimbal says.
        actual: per placement, the J actual ``G_R_Gt`` (3, 3): where the gimbal really is.
    """

    truth: KinematicModel
    pan_offset_rad: float
    tilt_offset_rad: float
    target: MarkerTarget | CharucoTarget
    N_T_M: list[RigidTransform]
    reported: list[list[np.ndarray]]
    actual: list[list[np.ndarray]]

    @property
    def placements(self) -> int:
        return len(self.N_T_M)

    def identifiable_truth(self) -> KinematicModel:
        """The truth as a calibration can know it, in terms of *reported* gimbal orientations.

        With actual ``G_R_Gt = Rz(pan + b_pan) Ry(tilt + b_tilt) = Rz(b_pan) G_R_Gt_reported Ry(b_tilt)``:
        ``G_T_N <- Rz(-b_pan) G_T_N``, ``C_R_Gt <- C_R_Gt Ry(-b_tilt)``, and the induced translation and the
        mounting offset become the one offset ``C_R_Gt Gt_t_G + C_t_Gt`` carried in ``C_T_Gt.t`` (``Gt_t_G = 0``).
        For every reported orientation, ``identifiable_truth().I_T_N(reported) == truth.I_T_N(actual)``.
        """
        t = self.truth
        G_T_N = RigidTransform(rot_z(-self.pan_offset_rad)) @ t.G_T_N
        C_T_Gt = RigidTransform(t.C_T_Gt.R @ rot_y(-self.tilt_offset_rad), t.combined_offset_C)
        return KinematicModel(t.K_nav, t.K_ins, G_T_N, np.zeros(3), C_T_Gt)


# --- scene construction ----------------------------------------------------------------------------------------

def _front_normal_M(target) -> np.ndarray:
    """The printed face's outward normal in M: +z for a marker, -z for a ChArUco board (OpenCV's board frame)."""
    return np.array([0.0, 0.0, 1.0]) if target.is_square_marker else np.array([0.0, 0.0, -1.0])


def _faces(cam_T_M: RigidTransform, target) -> bool:
    """Whether the printed face turns towards the camera (the camera centre is on the face's side of the plane)."""
    c_M = cam_T_M.inverse().t
    return bool(_front_normal_M(target) @ c_M > 0)


def _target_pose(rng, target, p_N: np.ndarray, max_tilt_rad: float, max_roll_rad: float) -> RigidTransform:
    """A target pose ``N_T_M`` centred at ``p_N``, facing the navigation camera with a random tilt and roll."""
    z_F = -p_N / np.linalg.norm(p_N)  # the face normal points back at the camera
    x_N = np.array([1.0, 0.0, 0.0])
    x_F = x_N - (x_N @ z_F) * z_F
    x_F /= np.linalg.norm(x_F)
    y_F = np.cross(z_F, x_F)  # "up" in the image (N's y points down)
    N_R_F = np.stack([x_F, y_F, z_F], axis=1)
    phi = rng.uniform(0, 2 * np.pi)
    tilt = RigidTransform.from_rotvec(rng.uniform(0, max_tilt_rad) * np.array([np.cos(phi), np.sin(phi), 0.0])).R
    roll = rot_z(rng.uniform(-max_roll_rad, max_roll_rad))
    N_R_F = N_R_F @ tilt @ roll
    if target.is_square_marker:
        return RigidTransform(N_R_F, p_N)
    # Board frame: x right, y down the board, z into it; its origin is the top-left outer corner.
    N_R_M = N_R_F @ np.diag([1.0, -1.0, -1.0])
    w, h = target.extent_m
    return RigidTransform(N_R_M, p_N - N_R_M @ np.array([w / 2, h / 2, 0.0]))


def _visible(K: Intrinsics, cam_T_M: RigidTransform, target, X_M: np.ndarray, margin_px: float) -> np.ndarray:
    """Which target points (M, 3) project inside the image with ``margin_px`` to spare, the face turned to it."""
    if not _faces(cam_T_M, target):
        return np.zeros(len(X_M), dtype=bool)
    uv = K.project(cam_T_M @ X_M)
    ok = np.all(np.isfinite(uv), axis=1)
    ok[ok] = K.contains(uv[ok], margin=margin_px)
    return ok


def _check_rng(rng) -> None:
    if not isinstance(rng, np.random.Generator):
        raise InputError(
            f"rng: expected a numpy.random.Generator (np.random.default_rng(seed)), got {type(rng).__name__}")


def make_scenario(
    rng: np.random.Generator,
    target: MarkerTarget | CharucoTarget,
    K_nav: Intrinsics,
    K_ins: Intrinsics,
    *,
    G_T_N: RigidTransform | None = None,
    placements: int = 5,
    orientations: int = 4,
    distance_m=(2.0, 3.0),
    pan_offset_deg: float = 0.0,
    tilt_offset_deg: float = 0.0,
    mounting_rotvec_deg=(0.0, 0.0, 0.0),
    mounting_offset_m=(0.0, 0.0, 0.0),
    induced_translation_m=(0.0, 0.0, 0.0),
    max_target_tilt_deg: float = 25.0,
    nav_region=(0.2, 0.8),
    board_overhang: float = 0.45,
    max_step_deg: float | None = None,
) -> SyntheticScenario:
    """A random calibration scene following the user's protocol.

    Placements are stratified across the central ``nav_region`` (fraction of width and height) of the navigation
    view, at a range drawn from ``distance_m`` along the viewing ray, the target facing the navigation camera
    with up to ``max_target_tilt_deg`` of tilt and +-10 deg of roll. At each placement the gimbal is first aimed
    (with the true model and actual angles) at the target's centre, then J orientations are spread on an
    ellipse around that aim: a single marker stays wholly inside the inspection view; a board is swept further,
    by ``board_overhang`` of its angular half-size, so that parts of it leave the view (at least 6 corners stay).

    Args:
        rng: the only source of randomness.
        target: a single marker or a ChArUco board.
        K_nav, K_ins: intrinsics of the two cameras (undistorted).
        G_T_N: the true extrinsic; default :func:`simulation_rig_G_T_N`.
        placements, orientations: K and J.
        distance_m: (min, max) target range from the navigation camera, metres.
        pan_offset_deg, tilt_offset_deg: gimbal zero-offsets (actual = reported + offset).
        mounting_rotvec_deg: the true mounting rotation ``C_R_Gt`` as a rotation vector, degrees
            (x: roll about the camera's forward axis).
        mounting_offset_m: the true mounting offset ``C_t_Gt`` (3,), metres.
        induced_translation_m: the true induced translation ``Gt_t_G`` (3,), metres.
        max_step_deg: at most this far (pan and tilt, degrees) from the aim at the target centre; None: as far
            as the target stays in the inspection view.

    Raises:
        InputError: on bad arguments, or when the target cannot be fitted into both views at these distances.
    """
    _check_rng(rng)
    if not isinstance(target, (MarkerTarget, CharucoTarget)):
        raise InputError(f"target: expected MarkerTarget or CharucoTarget, got {type(target).__name__}")
    for name, K in (("K_nav", K_nav), ("K_ins", K_ins)):
        if not isinstance(K, Intrinsics):
            raise InputError(f"{name}: expected Intrinsics, got {type(K).__name__}")
    if int(placements) != placements or placements < 1 or int(orientations) != orientations or orientations < 1:
        raise InputError(f"placements and orientations: expected integers >= 1, got {placements}, {orientations}")
    d_lo, d_hi = (float(v) for v in distance_m)
    if not 0 < d_lo <= d_hi:
        raise InputError(f"distance_m: expected 0 < min <= max, got {distance_m}")
    r_lo, r_hi = (float(v) for v in nav_region)
    if not 0 <= r_lo < r_hi <= 1:
        raise InputError(f"nav_region: expected 0 <= lo < hi <= 1, got {nav_region}")
    if max_step_deg is not None and not (math.isfinite(max_step_deg) and max_step_deg > 0):
        raise InputError(f"max_step_deg: expected a number > 0 or None, got {max_step_deg!r}")
    max_step = math.inf if max_step_deg is None else math.radians(max_step_deg)
    G_T_N = simulation_rig_G_T_N() if G_T_N is None else G_T_N
    if not isinstance(G_T_N, RigidTransform):
        raise InputError(f"G_T_N: expected a RigidTransform, got {type(G_T_N).__name__}")

    mounting = RigidTransform.from_rotvec(np.radians(np.asarray(mounting_rotvec_deg, dtype=float)), mounting_offset_m)
    truth = KinematicModel(K_nav, K_ins, G_T_N, np.asarray(induced_translation_m, dtype=float), mounting)
    b_pan, b_tilt = math.radians(pan_offset_deg), math.radians(tilt_offset_deg)
    X_M = target.corner_points()
    max_tilt = math.radians(max_target_tilt_deg)
    max_roll = math.radians(10.0)
    min_corners = len(X_M) if target.is_square_marker else min(len(X_M), 6)

    perm_u, perm_v = rng.permutation(placements), rng.permutation(placements)
    N_T_M, reported, actual = [], [], []
    for k in range(placements):
        for _attempt in range(50):
            fu = r_lo + (r_hi - r_lo) * (perm_u[k] + rng.uniform()) / placements
            fv = r_lo + (r_hi - r_lo) * (perm_v[k] + rng.uniform()) / placements
            uv_c = np.array([fu * (K_nav.width - 1), fv * (K_nav.height - 1)])
            ray = K_nav.rays(uv_c)
            p_N = ray / np.linalg.norm(ray) * rng.uniform(d_lo, d_hi)
            pose = _target_pose(rng, target, p_N, max_tilt, max_roll)
            if not np.all(_visible(K_nav, pose, target, X_M, 2.0)):
                continue
            orients = _orientations(rng, truth, target, pose, X_M, orientations, min_corners, board_overhang,
                                    max_step)
            if orients is not None:
                break
        else:
            raise InputError(
                f"could not fit the {target.kind} into both views at {d_lo:g}-{d_hi:g} m; "
                "increase distance_m (a 0.185 m marker needs about 2 m or more with a 12 deg inspection camera)"
            )
        N_T_M.append(pose)
        act = [gimbal_rotation(p, t) for p, t in orients]
        rep = [gimbal_rotation(p - b_pan, t - b_tilt) for p, t in orients]
        actual.append(act)
        reported.append(rep)
    return SyntheticScenario(truth, b_pan, b_tilt, target, N_T_M, reported, actual)


def _orientations(rng, truth, target, N_T_M, X_M, J, min_corners, overhang, max_step=math.inf
                  ) -> list[tuple[float, float]] | None:
    """J actual (pan, tilt) around the aim at the target centre, each seeing at least ``min_corners`` corners."""
    K_ins = truth.K_ins
    c_N = N_T_M @ X_M.mean(axis=0)
    uv_c = truth.K_nav.project(c_N)
    sol = solve_pan_tilt(truth, uv_c, c_N[2])
    if not sol.converged[0]:
        return None
    pan0, tilt0 = float(sol.pan_rad[0]), float(sol.tilt_rad[0])
    R0 = gimbal_rotation(pan0, tilt0)
    uv = K_ins.project(truth.I_T_N(R0) @ (N_T_M @ X_M))
    if not np.all(np.isfinite(uv)):
        return None
    half = np.abs(uv - K_ins.principal_point).max(axis=0)  # the target's half-size in the image, px
    margin = 8.0
    room = np.array([K_ins.width / 2.0, K_ins.height / 2.0]) - margin - half
    if target.is_square_marker:
        if np.any(room <= 0):
            return None
        amp_px = room
    else:
        amp_px = np.maximum(room, 0.0) + overhang * half
    # Image shift per radian: fx for tilt; for pan the image moves by fx cos(tilt).
    amp = np.minimum(amp_px / np.array([K_ins.fx * max(math.cos(tilt0), 0.2), K_ins.fy]), max_step)
    phi0 = rng.uniform(0, 2 * np.pi)
    out = []
    for j in range(J):
        phi = phi0 + 2 * np.pi * j / J
        r = rng.uniform(0.6, 1.0) if J > 1 else rng.uniform(0.0, 1.0)
        d = amp * r * np.array([math.cos(phi), math.sin(phi)])
        for _shrink in range(20):
            pan, tilt = pan0 + d[0], tilt0 + d[1]
            vis = _visible(K_ins, truth.I_T_N(gimbal_rotation(pan, tilt)) @ N_T_M, target, X_M, 3.0)
            if vis.sum() >= min_corners:
                break
            d *= 0.7
        else:
            return None
        out.append((pan, tilt))
    return out


# --- observation ----------------------------------------------------------------------------------------------

def _observe_one(rng, K, cam_T_M, target, X_M, ids, noise_px, require_full_view) -> MarkerObservation | None:
    if not _faces(cam_T_M, target):
        return None
    uv = K.project(cam_T_M @ X_M)
    if noise_px > 0:
        uv = uv + rng.normal(0.0, noise_px, size=uv.shape)
    keep = np.all(np.isfinite(uv), axis=1)
    keep[keep] = K.contains(uv[keep])
    if target.is_square_marker and require_full_view and not np.all(keep):
        return None  # a detector finds a single marker only when all four corners are in the image
    if not np.any(keep):
        return None
    return MarkerObservation(uv[keep], X_M[keep], ids[keep])


def observe(
    scenario: SyntheticScenario,
    rng: np.random.Generator,
    corner_noise_px: float = 0.5,
    *,
    require_full_view: bool = True,
) -> list[CalibrationSample]:
    """Corner observations of every (placement, orientation) of ``scenario``, as calibration samples.

    Each sample has its own navigation and inspection observation with independent Gaussian corner noise
    (standard deviation ``corner_noise_px`` per axis), corners outside an image dropped, and the *reported*
    gimbal orientation. Names are ``p{k}_o{j}``.

    Args:
        require_full_view: a single marker is reported only when all four corners lie inside the image (as a
            detector behaves); False keeps the visible corners of a partly visible marker. A board keeps its
            visible corners either way (ChArUco corners are found one by one). An image with no corner gives None.
    """
    _check_rng(rng)
    if not isinstance(scenario, SyntheticScenario):
        raise InputError(f"scenario: expected a SyntheticScenario, got {type(scenario).__name__}")
    noise = float(corner_noise_px)
    if not (math.isfinite(noise) and noise >= 0):
        raise InputError(f"corner_noise_px: expected a finite value >= 0, got {corner_noise_px}")
    truth, target = scenario.truth, scenario.target
    X_M = target.corner_points()
    ids = np.arange(len(X_M))
    samples = []
    for k, N_T_M in enumerate(scenario.N_T_M):
        for j, (R_rep, R_act) in enumerate(zip(scenario.reported[k], scenario.actual[k])):
            nav = _observe_one(rng, truth.K_nav, N_T_M, target, X_M, ids, noise, require_full_view)
            ins = _observe_one(rng, truth.K_ins, truth.I_T_N(R_act) @ N_T_M, target, X_M, ids, noise,
                               require_full_view)
            samples.append(CalibrationSample(
                name=f"p{k}_o{j}", placement=k, G_R_Gt=R_rep, nav=nav, ins=ins, stamp=float(10 * k + j),
                meta={"synthetic": True, "corner_noise_px": noise},
            ))
    return samples
