"""``microinspect sim serve``: the simulator in real time behind its MAVLink endpoint, seen by a raw pymavlink
client on 127.0.0.1; the stop event, the seconds limit, SIGTERM, bad URLs."""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("pymavlink")

from pymavlink import mavutil  # noqa: E402  (after the endpoint module set MAVLINK20)

from microinspect.cli.main import main  # noqa: E402
from microinspect.errors import InputError, LinkError  # noqa: E402
from microinspect.sim.mavlink_endpoint import mavlink  # noqa: E402
from microinspect.sim.serve import ServeResult, serve, serve_config  # noqa: E402

SRC = Path(__file__).resolve().parents[1] / "src"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Served:
    """``serve`` in a background thread; ``stop()`` sets the event and returns its result."""

    def __init__(self, **kw):
        self.event = threading.Event()
        self.started = threading.Event()
        self.result: ServeResult | None = None
        self.error: BaseException | None = None
        self.endpoint = None

        def on_start(ep):
            self.endpoint = ep
            self.started.set()

        def run():
            try:
                self.result = serve(stop=self.event, on_start=on_start, **kw)
            except BaseException as e:  # noqa: BLE001 - handed to the test thread
                self.error = e
                self.started.set()

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        assert self.started.wait(30.0), "serve did not start"
        if self.error is not None:
            raise self.error

    def stop(self, timeout_s: float = 5.0) -> ServeResult:
        self.event.set()
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "serve did not stop on the event"
        if self.error is not None:
            raise self.error
        return self.result


def test_a_pymavlink_client_hears_heartbeats_and_gimbal_status_in_real_time():
    port = free_port()
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245, source_component=190,
                                        dialect="common")
    try:
        srv = Served(scene="car", url=f"udpout:127.0.0.1:{port}")
        heard: set[tuple[str, int]] = set()
        status_ms: list[tuple[float, int]] = []  # (wall clock, time_boot_ms) of each GIMBAL_DEVICE_ATTITUDE_STATUS
        t_end = time.monotonic() + 3.0
        next_hb = 0.0
        while time.monotonic() < t_end:
            if time.monotonic() >= next_hb:
                client.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                next_hb = time.monotonic() + 1.0
            msg = client.recv_match(blocking=True, timeout=0.1)
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            heard.add((msg.get_type(), msg.get_srcComponent()))
            if msg.get_type() == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                status_ms.append((time.monotonic(), msg.time_boot_ms))
        result = srv.stop()
    finally:
        client.close()
    assert ("HEARTBEAT", mavlink.MAV_COMP_ID_AUTOPILOT1) in heard
    assert ("HEARTBEAT", mavlink.MAV_COMP_ID_GIMBAL) in heard
    assert ("GIMBAL_DEVICE_ATTITUDE_STATUS", mavlink.MAV_COMP_ID_GIMBAL) in heard
    # The stamps advance as the wall clock does (after the first second: the start-up is not paced yet).
    late = [(w, ms) for w, ms in status_ms if w > status_ms[0][0] + 1.0]
    assert len(late) > 50, len(late)  # ~100 Hz
    (w0, ms0), (w1, ms1) = late[0], late[-1]
    assert (ms1 - ms0) * 1e-3 / (w1 - w0) == pytest.approx(1.0, abs=0.1)
    assert result.stopped_by == "stop"
    assert 0.9 <= result.real_time_factor <= 1.02, result
    assert result.received().get("HEARTBEAT", 0) >= 2
    assert "received HEARTBEAT" in result.summary_line() and "real-time factor" in result.summary_line()


def test_seconds_limit_stops_at_that_simulated_time_and_closes_the_socket():
    port = free_port()
    t0 = time.monotonic()
    result = serve("car", f"udpin:127.0.0.1:{port}", profile="ardupilot", seconds=0.5)
    wall = time.monotonic() - t0
    assert result.stopped_by == "seconds" and result.profile == "ardupilot"
    assert result.sim_s == pytest.approx(0.5, abs=1e-9) and result.steps == 60  # 120 Hz control steps
    assert 0.45 < result.wall_s < 0.7 and wall < 10.0
    assert result.counts == {} and "received nothing" in result.summary_line()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # the endpoint let the port go
        s.bind(("127.0.0.1", port))


def test_serve_config_steps_one_control_period_and_renders_nothing():
    cfg = serve_config("tree", gps_noise_m=0.5, seed=2)
    assert cfg.step_s == pytest.approx(cfg.control_dt_s) and not cfg.render.nav
    assert cfg.gps_noise_m == 0.5 and cfg.seed == 2


@pytest.mark.parametrize("kw, error, message", [
    (dict(url="tcp:127.0.0.1:5760"), InputError, "expected 'udpin:HOST:PORT' or 'udpout:HOST:PORT'"),
    (dict(url="udpin:10.255.255.1:14550"), LinkError, "use an address of this machine and a free port"),
    (dict(profile="inav"), InputError, "profile: expected one of px4, ardupilot"),
    (dict(seconds=0.0), InputError, "seconds: expected a positive number"),
])
def test_bad_input_raises_with_the_fix(kw, error, message):
    with pytest.raises(error, match=message):
        serve("car", **{"url": f"udpout:127.0.0.1:{free_port()}", **kw})


def test_cli_serves_for_seconds_and_prints_one_summary_line(capsys):
    assert main(["sim", "serve", "--scene", "car", "--seconds", "0.3", "--mavlink",
                 f"udpout:127.0.0.1:{free_port()}"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("served 0.30 s of scene car (px4)") and "stopped by seconds" in out[0]


def test_cli_bad_url_is_one_line_and_exit_1(capsys):
    assert main(["sim", "serve", "--scene", "car", "--mavlink", "serial:/dev/ttyS0"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1 and "udpout:HOST:PORT" in err


def test_cli_sim_without_a_command_still_needs_out(capsys):
    assert main(["sim", "--scene", "car"]) == 1
    assert "--out" in capsys.readouterr().err


def test_sigterm_stops_the_cli_cleanly():
    env = dict(os.environ, PYTHONPATH=str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "microinspect.cli.main", "sim", "serve", "--scene", "car",
                             "--mavlink", f"udpin:127.0.0.1:{port}"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        # "serving ..." is printed once the endpoint is open and stepping; other lines (library warnings) may come
        # first. A reader thread and a deadline, so that a silent process fails the test instead of hanging it.
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(x) for x in iter(proc.stderr.readline, "")], daemon=True).start()
        seen, t_end = [], time.monotonic() + 30.0
        while not any(x.startswith("serving scene car (px4)") for x in seen) and time.monotonic() < t_end:
            try:
                seen.append(lines.get(timeout=max(0.01, t_end - time.monotonic())))
            except queue.Empty:
                break
        assert any(x.startswith("serving scene car (px4)") for x in seen), seen
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        # The loop stops at once; the interpreter's exit (GL contexts, modules) takes 0.5 s on a quiet machine and
        # took over 10 s on one loaded three times over: a hang still fails within 30 s.
        proc.wait(timeout=30)
        out, err = proc.stdout.read(), "".join(seen)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    printed = out.strip().splitlines()
    assert len(printed) == 1 and "stopped by stop" in printed[0] and "real-time factor" in printed[0]
