"""The exceptions of microinspect: one root, one subclass per area.

Every message says what was wrong and how to fix it. The CLI prints these as one line and exits non-zero;
anything else reaching the user is a bug.
"""

from __future__ import annotations


class MicroInspectError(Exception):
    """Root of every error microinspect raises on purpose."""


class InputError(MicroInspectError, ValueError):
    """An argument has the wrong shape, type or range (raised at public boundaries)."""


class ConfigError(MicroInspectError):
    """A configuration value or file is invalid."""


class CalibrationError(MicroInspectError):
    """Calibration data is missing, malformed or cannot determine what was asked."""


class LinkError(MicroInspectError):
    """The gimbal or autopilot link failed (no connection, timeout, refused command)."""


class SimError(MicroInspectError):
    """The simulator was asked for something it cannot do (unknown scene, bad parameter, renderer failure)."""


class MissingDependencyError(MicroInspectError, ImportError):
    """An optional dependency is not installed; the message carries the install command."""

    def __init__(self, package: str, extra: str, purpose: str):
        super().__init__(
            f"{purpose} needs the optional package '{package}', which is not installed. "
            f"Install it with: pip install 'microinspect[{extra}]'"
        )
        self.package = package
        self.extra = extra


def closest_name(name: str, names, cutoff: float = 0.6) -> str | None:
    """The known name ``name`` was most likely meant to be (a typo's "did you mean"), or None."""
    import difflib

    close = difflib.get_close_matches(str(name), list(names), n=1, cutoff=cutoff)
    return close[0] if close else None
