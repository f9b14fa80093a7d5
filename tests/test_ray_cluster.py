"""The Ray executor against a real two-node Ray cluster on this machine.

The test starts a head (``ray start --head``) and a second node (``ray start --address``), each with
``--node-ip-address=127.0.0.1``, explicit ports, its own temp dir and no dashboard, and a token of its own
(Ray's token authentication). The study's recordings come back through Ray. While a run executes on the second
node, that node's raylet is killed by its PID (never ``ray stop``, which would stop both nodes): Ray runs the
task again on the head and the rows are those of the serial executor. Every process the test starts is stopped
by PID and the temp dirs are removed.

Ray replaces ``--node-ip-address=127.0.0.1`` by the machine's own address when it has one (ray-project/ray#26293),
so the nodes and the driver run in a network namespace of the test's own (``ip netns``) that has only the loopback
interface: there Ray keeps 127.0.0.1, and no traffic can reach any other address.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from microinspect.errors import ConfigError
from microinspect.evaluation.executors import Job, load_rows, run_jobs

RAY_CLI = Path(sys.executable).with_name("ray")
SRC = Path(__file__).resolve().parents[1] / "src"


def test_a_bad_address_is_refused_before_any_connection(tmp_path):
    pytest.importorskip("ray")
    with pytest.raises(ConfigError, match="HOST:PORT"):
        run_jobs([Job("noise", "trap", 0, max_time_s=1.0)], tmp_path, "ray", address="nowhere", progress=False)


def test_an_address_where_no_cluster_answers_is_one_line_at_once_and_no_study_folder(tmp_path, capsys):
    """'evaluate --executor ray --address 127.0.0.1:PORT' with nothing there drew its progress bar and waited
    on Ray for over two minutes (stopped by hand then)."""
    pytest.importorskip("ray")
    from microinspect.cli.main import main

    port = _free_ports(1)[0]  # free a moment ago: nothing listens there
    t0 = time.monotonic()
    code = main(["evaluate", "--study", "noise", "--executor", "ray", "--address", f"127.0.0.1:{port}",
                 "--seeds", "1", "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and time.monotonic() - t0 < 30
    assert len(err) == 1 and f"no Ray cluster answers at 127.0.0.1:{port}" in err[0], err
    assert not (tmp_path / "ev").exists()


# --- a cluster started and stopped by the test ---------------------------------------------------------------
def _free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _free_range(n: int) -> tuple[int, int]:
    """A run of ``n`` consecutive free TCP ports (Ray's worker port range)."""
    rng = np.random.default_rng()
    for _ in range(200):
        base = int(rng.integers(20000, 60000 - n))
        try:
            socks = []
            for p in range(base, base + n):
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return base, base + n - 1
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")


def _children(pid: int) -> list[int]:
    """Direct children of ``pid`` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _descendants(pid: int) -> list[int]:
    todo, seen = [pid], []
    while todo:
        for c in _children(todo.pop()):
            seen.append(c)
            todo.append(c)
    return seen


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


class _Node:
    """One ``ray start --block`` process (its children are the node's processes)."""

    def __init__(self, args: list[str], env: dict, log: Path, prefix: list[str]):
        self.log = log
        self.proc = subprocess.Popen([*prefix, str(RAY_CLI), "start", "--block", *args], env=env, stdout=log.open("wb"),
                                     stderr=subprocess.STDOUT, start_new_session=True)
        self.pids: set[int] = set()

    def wait_started(self, timeout_s: float = 90.0) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ray start exited {self.proc.returncode}:\n{self.log.read_text()[-3000:]}")
            if "Ray runtime started" in self.log.read_text() or "block forever" in self.log.read_text():
                self.pids |= set(_descendants(self.proc.pid))
                return
            time.sleep(0.5)
        raise RuntimeError(f"ray start did not come up in {timeout_s} s:\n{self.log.read_text()[-3000:]}")

    def raylet_pid(self) -> int:
        for p in _descendants(self.proc.pid):
            if "/raylet/raylet" in _cmdline(p):
                return p
        raise RuntimeError("no raylet under this node")

    def running(self, name: str) -> bool:
        return any(name in _cmdline(p) for p in _descendants(self.proc.pid))

    def stop(self) -> None:
        """SIGTERM the ``ray start`` process (it stops its children), then SIGKILL whatever of the node is left,
        each by its PID."""
        self.pids |= set(_descendants(self.proc.pid))
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        for p in self.pids:
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _node_args(temp_dir: str) -> list[str]:
    nm, om, dal, dag, rta, mex = _free_ports(6)
    lo, hi = _free_range(12)
    return ["--node-ip-address=127.0.0.1", f"--temp-dir={temp_dir}", "--num-cpus=1",
            "--object-store-memory=80000000", f"--node-manager-port={nm}", f"--object-manager-port={om}",
            f"--min-worker-port={lo}", f"--max-worker-port={hi}", f"--dashboard-agent-listen-port={dal}",
            f"--dashboard-agent-grpc-port={dag}", f"--runtime-env-agent-port={rta}", f"--metrics-export-port={mex}",
            "--disable-usage-stats"]


@pytest.fixture
def cluster():
    """(head address, environment with the cluster's token, head node, second node): two Ray nodes on 127.0.0.1, stopped and cleaned after."""
    pytest.importorskip("ray", reason="the Ray executor needs the 'ray' extra: pip install 'microinspect[ray]'")
    if not RAY_CLI.exists():
        pytest.skip(f"no ray command beside {sys.executable}")
    token = secrets.token_hex(32)
    env = {**os.environ, "RAY_AUTH_TOKEN": token, "RAY_USAGE_STATS_ENABLED": "0",
           "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
           "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    dirs = [tempfile.mkdtemp(prefix="mi-ray-", dir="/tmp") for _ in range(2)]  # short: Ray's socket paths
    nodes: list[_Node] = []
    netns = f"mi-ray-{secrets.token_hex(4)}"
    made = subprocess.run(["ip", "netns", "add", netns], capture_output=True, text=True)
    assert made.returncode == 0, (f"the cluster test needs a network namespace of its own (root and iproute2: "
                                  f"apt-get install iproute2): {made.stderr.strip()}")
    prefix = ["ip", "netns", "exec", netns]
    subprocess.run([*prefix, "ip", "link", "set", "lo", "up"], check=True)
    try:
        gcs, dash = _free_ports(2)
        head = _Node(["--head", f"--port={gcs}", "--include-dashboard=false", f"--dashboard-port={dash}",
                      *_node_args(dirs[0])], env, Path(dirs[0]) / "start.log", prefix)
        nodes.append(head)
        head.wait_started()
        address = f"127.0.0.1:{gcs}"
        second = _Node([f"--address={address}", *_node_args(dirs[1])], env, Path(dirs[1]) / "start.log", prefix)
        nodes.append(second)
        second.wait_started()
        yield address, {**env, "MI_NETNS_PREFIX": " ".join(prefix)}, head, second
    finally:
        for n in reversed(nodes):
            n.stop()
        for d in dirs:
            shutil.rmtree(d, ignore_errors=True)
        subprocess.run(["ip", "netns", "delete", netns], capture_output=True)


def _rows(study_dir: Path) -> dict:
    """The rows of a study folder by key, without their wall times."""
    out = {}
    for key, row in load_rows(study_dir / "rows.jsonl").items():
        d = row.to_dict()
        d.pop("wall_s")
        if d["summary"]:
            d["summary"].pop("wall_time_s")
        out[key] = d
    return out


def _evaluate(out: Path, env: dict, *extra: str) -> subprocess.CompletedProcess:
    """``microinspect evaluate`` on a tiny noise study (trap, 2 seeds, 1.5 s each), in its own process."""
    prefix = env.get("MI_NETNS_PREFIX", "").split()  # the cluster's network namespace
    cmd = [*prefix, sys.executable, "-m", "microinspect.cli.main", "evaluate", "--study", "noise", "--scenes", "trap",
           "--seeds", "2", "--sigmas", "0.5", "--feedback", "on", "--max-time", "1.5", "--quiet", "--out", str(out),
           *extra]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=150, check=False)


@pytest.mark.slow
def test_cluster_study_matches_serial_and_survives_a_killed_node(cluster, tmp_path):
    address, env, head, second = cluster
    killed = {}
    stop = threading.Event()

    def kill_second_node_mid_run():
        t0 = time.monotonic()
        while time.monotonic() - t0 < 150 and not stop.is_set():
            if second.running("ray::run_job_shipped"):
                time.sleep(0.5)  # well inside the run
                pid = second.raylet_pid()
                if second.running("ray::run_job_shipped"):  # still running: it dies with its node
                    os.kill(pid, signal.SIGKILL)
                    killed["raylet"] = pid
                    return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_second_node_mid_run, daemon=True)
    killer.start()
    try:
        ray_run = _evaluate(tmp_path / "ray", env, "--executor", "ray", "--address", address)
    finally:
        stop.set()
        killer.join(timeout=10)
    assert ray_run.returncode == 0, ray_run.stderr[-3000:]
    assert "raylet" in killed, "no run was seen on the second node, so none could be lost with it"
    assert head.running("/raylet/raylet")  # the head lived on; the second node's raylet is gone
    serial = _evaluate(tmp_path / "serial", env, "--executor", "serial")
    assert serial.returncode == 0, serial.stderr[-3000:]
    rows_ray, rows_serial = _rows(tmp_path / "ray" / "noise"), _rows(tmp_path / "serial" / "noise")
    assert len(rows_serial) == 2 and all(r["error"] is None for r in rows_ray.values())
    assert rows_ray == rows_serial
    # The traces came back with the rows (each node wrote them in a temp dir of its own) and match the serial ones.
    for key, row in rows_serial.items():
        with np.load(tmp_path / "serial" / "noise" / row["traces_file"]) as za, \
                np.load(tmp_path / "ray" / "noise" / rows_ray[key]["traces_file"]) as zb:
            assert set(za.files) == set(zb.files) and len(za.files) > 0
            for k in za.files:
                np.testing.assert_array_equal(za[k], zb[k])
