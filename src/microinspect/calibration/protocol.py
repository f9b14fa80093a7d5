"""The fixed calibration protocol of the calibration issue, on either rig, with its truth and its pointing test.

One trial: the 0.185 m marker at K placements across the navigation view, J gimbal orientations of about
+-``step_deg`` around the aim at the marker at each, ``noise_px`` corner noise, a mounting misalignment of
``mounting_deg`` about a random axis with an offset of ``offset_m`` in a random direction, random gimbal
zero-offsets, and ``misread`` samples per trial that are grossly wrong (a stale gimbal reading, a marker decoded
a quarter turn off in the inspection image, or a shifted navigation detection).

The score is the pointing error: the gimbal is aimed with the estimate at fresh surface points over the
navigation view at 1.5-6 m, and the true chain (zero-offsets, mounting, offset) says by how much the inspection
camera's optical axis misses each point (:func:`pointing_errors_rad`); a trial's score is the mean over its points.

Rigs (reference facts): ``"real"``: ZED 2 VGA navigation camera 672x376, fx 263.29; Sony at 4x digital zoom
1280x720, fx ~8070. ``"sim"``: 640x480 at 120 deg and 1280x720 at 12 deg.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from microinspect.calibration.samples import CalibrationSample, MarkerObservation
from microinspect.calibration.synthetic import SyntheticScenario, make_scenario, observe
from microinspect.calibration.targets import MarkerTarget
from microinspect.errors import InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import I_R_C, KinematicModel
from microinspect.geometry.metrics import angle_between
from microinspect.geometry.pointing import solve_pan_tilt
from microinspect.geometry.transforms import gimbal_rotation

RIGS = ("real", "sim")
MISREAD_KINDS = ("gimbal", "ins-rotated", "nav-shifted")


def rig_cameras(rig: str = "real") -> tuple[Intrinsics, Intrinsics]:
    """(navigation, inspection) intrinsics of the real rig or the simulation rig."""
    if rig == "real":
        return (Intrinsics(263.29, 263.29, 335.5, 187.5, 672, 376),
                Intrinsics(8070.0, 8070.0, 639.5, 359.5, 1280, 720))
    if rig == "sim":
        return Intrinsics.from_hfov(640, 480, 120.0), Intrinsics.from_hfov(1280, 720, 12.0)
    raise InputError(f"rig: expected one of {', '.join(RIGS)}, got {rig!r}")


#: Marker range from the navigation camera per rig: the marker with +-1 deg steps must stay in the inspection view
#: (about 4 m at fx 8070, 3 m at fx 6089).
RIG_DISTANCE_M = {"real": (4.0, 5.5), "sim": (3.0, 4.5)}


@dataclass(frozen=True, eq=False)
class ProtocolTrial:
    """One trial: the scenario (truth), its samples (with the mis-read ones) and the fresh pointing points."""

    scenario: SyntheticScenario
    samples: list[CalibrationSample]
    misread: list[tuple[str, str]]  # (sample name, kind)
    uv_N: np.ndarray  # (P, 2) navigation pixels of the fresh surface points
    depth_m: np.ndarray  # (P,)

    def pointing_error_deg(self, estimate: KinematicModel) -> float:
        """Mean true pointing error (degrees) over the trial's fresh points when aimed with ``estimate``."""
        sc = self.scenario
        err = pointing_errors_rad(estimate, sc.truth, sc.pan_offset_rad, sc.tilt_offset_rad, self.uv_N, self.depth_m)
        return float(np.degrees(np.mean(err)))


def pointing_errors_rad(estimate: KinematicModel, truth: KinematicModel, pan_offset_rad: float,
                        tilt_offset_rad: float, uv_N: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """True pointing error (N,) when the gimbal is aimed at navigation pixels ``uv_N`` (N, 2) with ``estimate``.

    The commanded (reported) angles come from ``solve_pan_tilt(estimate, ...)``; the gimbal actually sits at
    ``commanded + offset``; the true inspection optical axis (origin and direction in G, from ``truth``) is
    compared with the true target point ``truth.nav_to_G(uv_N, depth_m)``.
    """
    sol = solve_pan_tilt(estimate, uv_N, depth_m)
    G_R_Gt = gimbal_rotation(sol.pan_rad + pan_offset_rad, sol.tilt_rad + tilt_offset_rad)  # (N, 3, 3)
    C_R_Gt, C_t_Gt = truth.C_T_Gt.R, truth.C_T_Gt.t
    # The inspection optical frame's origin and z axis, carried back through C, G_t to G (truth's chain).
    o_Gt = -C_R_Gt.T @ C_t_Gt - truth.Gt_t_G
    z_Gt = C_R_Gt.T @ (I_R_C.T @ np.array([0.0, 0.0, 1.0]))
    o_G = G_R_Gt @ o_Gt
    z_G = G_R_Gt @ z_Gt
    p_G = truth.nav_to_G(uv_N, depth_m)
    return angle_between(z_G, p_G - o_G)


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def misread_sample(sample: CalibrationSample, kind: str, rng) -> CalibrationSample:
    """A grossly wrong copy of ``sample``: what a mis-read looks like (see the module docstring)."""
    if kind == "gimbal":  # a stale or garbled gimbal reading: 1-3 deg off about a random axis
        from scipy.spatial.transform import Rotation

        dR = Rotation.from_rotvec(math.radians(rng.uniform(1.0, 3.0)) * _unit(rng)).as_matrix()
        return replace(sample, G_R_Gt=dR @ sample.G_R_Gt)
    if kind == "ins-rotated":  # the inspection marker decoded a quarter turn off: corners paired one place round
        ins = sample.ins
        return replace(sample, ins=MarkerObservation(np.roll(ins.image_points, 1, axis=0), ins.object_points,
                                                     ins.corner_ids))
    if kind == "nav-shifted":  # a navigation detection in a smeared frame: all corners 3-6 px off
        nav = sample.nav
        shift = rng.uniform(3.0, 6.0) * np.array([math.cos(a := rng.uniform(0, 2 * np.pi)), math.sin(a)])
        return replace(sample, nav=MarkerObservation(nav.image_points + shift, nav.object_points, nav.corner_ids))
    raise InputError(f"misread kind: expected one of {', '.join(MISREAD_KINDS)}, got {kind!r}")


def make_trial(
    rng: np.random.Generator,
    rig: str = "real",
    *,
    placements: int = 5,
    orientations: int = 4,
    step_deg: float = 1.0,
    noise_px: float = 0.5,
    mounting_deg: float = 0.3,
    offset_m: float = 0.01,
    zero_offset_deg: float = 1.3,
    misread: int = 1,
    points: int = 50,
    distance_m: tuple[float, float] | None = None,
) -> ProtocolTrial:
    """One trial of the protocol (see the module docstring); ``rng`` is its only source of randomness."""
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    K_nav, K_ins = rig_cameras(rig)
    target = MarkerTarget()
    sc = make_scenario(
        rng, target, K_nav, K_ins, placements=placements, orientations=orientations,
        distance_m=RIG_DISTANCE_M[rig] if distance_m is None else distance_m, max_step_deg=step_deg,
        pan_offset_deg=rng.uniform(-zero_offset_deg, zero_offset_deg),
        tilt_offset_deg=rng.uniform(-zero_offset_deg, zero_offset_deg),
        mounting_rotvec_deg=mounting_deg * _unit(rng), mounting_offset_m=offset_m * _unit(rng),
        max_target_tilt_deg=20.0,
    )
    samples = observe(sc, rng, noise_px)
    bad = []
    usable = [i for i, s in enumerate(samples) if s.seen_by_both]
    for i in rng.choice(usable, size=min(misread, len(usable)), replace=False):
        kind = MISREAD_KINDS[int(rng.integers(len(MISREAD_KINDS)))]
        samples[i] = misread_sample(samples[i], kind, rng)
        bad.append((samples[i].name, kind))
    uv = np.stack([rng.uniform(0.1, 0.9, points) * (K_nav.width - 1),
                   rng.uniform(0.1, 0.9, points) * (K_nav.height - 1)], axis=1)
    return ProtocolTrial(sc, samples, bad, uv, rng.uniform(1.5, 6.0, points))
