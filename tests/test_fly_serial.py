"""Serial MAVLink: the gimbal link over a pseudo-terminal pair, with a tiny autopilot + gimbal peer on the other end
(what /dev/ttyTHS1 to a Pixhawk is, without the cable)."""

from __future__ import annotations

import math
import os
import select
import time

import pytest

from microinspect.gimbal.mavlink import MavlinkGimbalLink, mavlink

pytest.importorskip("serial")


class PtyAutopilot:
    """PX4's side of the cable: heartbeat and ATTITUDE from 1/1, the gimbal manager in the autopilot (answers
    MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE and MAV_CMD_REQUEST_MESSAGE), GIMBAL_DEVICE_ATTITUDE_STATUS from 1/154."""

    def __init__(self, fd: int):
        self.fd = fd
        self.ap = mavlink.MAVLink(self, srcSystem=1, srcComponent=1)
        self.gimbal = mavlink.MAVLink(self, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_GIMBAL)
        self.parser = mavlink.MAVLink(None)
        self.received: list = []
        self.primary = (0, 0)

    def write(self, data: bytes) -> None:
        os.write(self.fd, data)

    def _ms(self) -> int:
        return int(time.monotonic() * 1000)  # the link's default clock is time.monotonic, clock offset 0

    def pump(self) -> None:
        while select.select([self.fd], [], [], 0)[0]:
            for msg in self.parser.parse_buffer(os.read(self.fd, 4096)) or []:
                self.received.append(msg)
                if msg.get_type() == "COMMAND_LONG":
                    self._command(msg)
        self.ap.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_ACTIVE)
        self.ap.attitude_send(self._ms(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.gimbal.gimbal_device_attitude_status_send(
            0, 0, self._ms(), mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0)

    def _command(self, msg) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.command == mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
            sysid = int(msg.param1)
            if sysid == -3:
                self.primary = (0, 0) if self.primary == src else self.primary
            elif sysid >= 0:
                self.primary = (sysid, int(msg.param2))
            self.ap.command_ack_send(msg.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, *src)
            self.ap.gimbal_manager_status_send(self._ms(), 0, mavlink.MAV_COMP_ID_GIMBAL, *self.primary, 0, 0)
        else:
            self.ap.command_ack_send(msg.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, *src)

    def types(self) -> list[str]:
        return [m.get_type() for m in self.received]


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("prefix", ["serial:", ""])
def test_gimbal_link_over_a_serial_device(pty_pair, prefix):
    master, device = pty_pair
    peer = PtyAutopilot(master)
    link = MavlinkGimbalLink(prefix + device, baud=921600, command_timeout_s=0.5)
    try:
        assert link._conn.port.baudrate == 921600  # pymavlink opened the device with our baud
        link.connect(timeout_s=3.0, pump=peer.pump)
        link.take_control(pump=peer.pump)
        assert peer.primary == (1, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER) and link.has_control
        deadline = time.monotonic() + 3.0
        state = None
        while state is None and time.monotonic() < deadline:
            peer.pump()
            time.sleep(0.01)
            state = link.state_at(time.monotonic() - 0.02)
        assert state is not None, link.last_reason
        link.command(math.radians(10.0), math.radians(-5.0), time.monotonic() - 0.02)
        assert link.last_setpoint.sent, link.last_setpoint.reason
    finally:
        link.close(pump=peer.pump)
    peer.pump()
    setpoints = [m for m in peer.received if m.get_type() == "GIMBAL_MANAGER_SET_ATTITUDE"]  # a PX4 heartbeat
    assert len(setpoints) >= 2
    assert not setpoints[0].flags & mavlink.GIMBAL_MANAGER_FLAGS_NEUTRAL
    w, x, y, z = setpoints[0].q
    assert abs(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) - math.radians(10.0)) < 1e-3
    assert setpoints[-1].flags & mavlink.GIMBAL_MANAGER_FLAGS_NEUTRAL  # neutral on close ...
    configures = [m for m in peer.received if m.get_type() == "COMMAND_LONG"
                  and m.command == mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE]
    assert int(configures[-1].param1) == -3 and peer.primary == (0, 0)  # ... then control released
    assert "HEARTBEAT" in peer.types()


def test_missing_serial_device_names_it(tmp_path):
    from microinspect.errors import LinkError

    with pytest.raises(LinkError, match=r"serial device .*ttyNOPE does not exist"):
        MavlinkGimbalLink(f"serial:{tmp_path}/ttyNOPE", baud=921600)
