"""microinspect: dual-camera aerial micro-inspection.

A body-fixed wide-FOV RGB-D navigation camera (frame N) finds a target surface and cuts it into windows the size
of a zoomed gimbal camera's footprint (frame I); the gimbal visits the windows one by one while a tracker keeps
them on the surface as the drone wobbles.

The package root imports nothing heavy: the math core (``microinspect.geometry``, ``microinspect.planning``) needs
only numpy and scipy.
"""

__version__ = "0.1.0"

from microinspect.errors import (  # noqa: F401
    CalibrationError,
    ConfigError,
    InputError,
    LinkError,
    MicroInspectError,
    MissingDependencyError,
    SimError,
)
