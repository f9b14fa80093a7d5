"""The rate feed-forward's default: on wherever the link's setpoints carry a rate (in-process, PX4), off for
ArduPilot, whose AP_Mount drops a setpoint carrying both angles and rates; an explicit setting wins."""

from __future__ import annotations

import pytest

from microinspect.gimbal.links import InprocGimbalLink
from microinspect.gimbal.mavlink_messages import MavlinkMessages
from microinspect.interfaces.config import PipelineConfig
from microinspect.pipeline.sweep import SweepExecutor


class _Profile(MavlinkMessages):
    """The profile logic of the MAVLink client alone (no socket)."""

    def __init__(self, profile: str, setpoint_message: str = "auto"):
        self._profile_setting = profile
        self._setpoint_setting = setpoint_message
        self._autopilot_kind = None


@pytest.mark.parametrize("profile, message, carries", [
    ("px4", "auto", True), ("px4", "command", True), ("px4", "set_pitchyaw", False),
    ("ardupilot", "auto", False), ("ardupilot", "set_attitude", False),
])
def test_mavlink_profiles_say_whether_their_setpoints_carry_a_rate(profile, message, carries):
    assert _Profile(profile, message).carries_rate is carries


def test_inproc_link_carries_a_rate():
    assert InprocGimbalLink.carries_rate.fget(object.__new__(InprocGimbalLink)) is True


class _Link:
    def __init__(self, carries=None):
        if carries is not None:
            self.carries_rate = carries


def _feedforward(setting, link) -> bool:
    ex = object.__new__(SweepExecutor)  # the property reads the config and the link only
    ex.config = PipelineConfig() if setting == "unset" else PipelineConfig(feedforward=setting)
    ex.link = link
    return ex._feedforward


def test_default_follows_the_link_and_an_explicit_setting_wins():
    assert PipelineConfig().feedforward is None
    assert _feedforward("unset", _Link(True)) is True
    assert _feedforward("unset", _Link(False)) is False
    assert _feedforward("unset", _Link()) is False  # a link that does not say: no feed-forward
    assert _feedforward(False, _Link(True)) is False
    assert _feedforward(True, _Link(False)) is True
