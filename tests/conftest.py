"""Shared fixtures: the simulation rig's cameras and a plausible G_T_N."""

from __future__ import annotations

import numpy as np
import pytest

from microinspect.geometry import I_R_C, Intrinsics, KinematicModel, RigidTransform
from microinspect.geometry.kinematics import misalignment


@pytest.fixture
def K_nav() -> Intrinsics:
    return Intrinsics.from_hfov(640, 480, 120.0)


@pytest.fixture
def K_ins() -> Intrinsics:
    return Intrinsics.from_hfov(1280, 720, 12.0)


@pytest.fixture
def G_T_N() -> RigidTransform:
    # The navigation camera 10 cm ahead of and 25 cm above the gimbal centre, axes re-ordered FRD -> optical,
    # with a small rotation so that no test passes by symmetry.
    R = RigidTransform.from_rotvec([0.01, -0.02, 0.015]).R @ I_R_C.T
    return RigidTransform(R, [0.10, 0.02, -0.25])


@pytest.fixture
def ideal_model(K_nav, K_ins, G_T_N) -> KinematicModel:
    return KinematicModel(K_nav, K_ins, G_T_N)


@pytest.fixture
def real_model(K_nav, K_ins, G_T_N) -> KinematicModel:
    return KinematicModel(
        K_nav, K_ins, G_T_N,
        Gt_t_G=np.array([0.02, -0.015, 0.03]),
        C_T_Gt=misalignment(np.radians(0.8), [0.3, 1.0, -0.5], [0.01, 0.005, -0.01]),
    )


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True)
def _signal_handlers_as_found():
    """Every test leaves SIGINT and SIGTERM as it found them (a handler left behind would change how later tests,
    and the subprocesses they start, react to Ctrl-C)."""
    import signal

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in before.items():
        if signal.getsignal(s) is not h and h is not None:
            signal.signal(s, h)
