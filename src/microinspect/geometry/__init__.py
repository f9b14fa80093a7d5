"""The math core: transforms, cameras, the paper's kinematic model, pointing and metrics (numpy + scipy only)."""

from microinspect.geometry.camera import Intrinsics  # noqa: F401
from microinspect.geometry.kinematics import I_R_C, KinematicModel  # noqa: F401
from microinspect.geometry.pointing import GimbalAngles, pan_tilt_from_point, solve_pan_tilt  # noqa: F401
from microinspect.geometry.transforms import RigidTransform, gimbal_rotation  # noqa: F401
