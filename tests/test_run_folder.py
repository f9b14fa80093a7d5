"""Run folders are never mixed and never lost: a used --out is refused (or emptied with --force), captures and
events go to disk as they happen, and SIGTERM ends a run with its folder complete."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from interrupting import interrupt_when
from microinspect.cli.main import main
from microinspect.errors import InputError
from microinspect.io.run_folder import GracefulStop, prepare_out_dir

SRC = Path(__file__).resolve().parents[1] / "src"


def test_prepare_out_dir_refuses_a_used_folder_and_force_empties_it(tmp_path):
    out = tmp_path / "run"
    assert prepare_out_dir(out) == out and out.is_dir()
    (out / "captures").mkdir()
    (out / "captures" / "0000_w000.png").write_bytes(b"old")
    (out / "summary.json").write_text("{}")
    with pytest.raises(InputError, match=r"already holds files.*--force"):
        prepare_out_dir(out)
    prepare_out_dir(out, force=True)
    assert list(out.iterdir()) == []


def test_prepare_out_dir_one_line_for_files_and_unwritable_paths(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match="is a file, not a folder"):
        prepare_out_dir(f)
    with pytest.raises(InputError, match="cannot write there"):
        prepare_out_dir(f / "sub")


def test_force_never_empties_the_current_folder(tmp_path, monkeypatch):
    (tmp_path / "keep.txt").write_text("x")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match="will not empty it"):
        prepare_out_dir(".", force=True)
    assert (tmp_path / "keep.txt").exists()


def test_graceful_stop_turns_the_first_signal_into_a_request():
    with GracefulStop() as stop:
        assert not stop()
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert stop() and stop.signal_name == "SIGTERM" and stop.exit_code == 143
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)


@pytest.mark.parametrize("argv", [
    ["run", "--scene", "tree", "--quiet"],
    ["sim", "--scene", "tree", "--seconds", "1"],
    ["calibrate", "synth"],
])
def test_a_used_out_is_refused_before_any_work(tmp_path, capsys, argv):
    out = tmp_path / "used"
    out.mkdir()
    (out / "summary.json").write_text('{"captures": 23}')
    t0 = time.perf_counter()
    assert main([*argv, "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already holds files" in err[0] and "--force" in err[0]
    assert json.loads((out / "summary.json").read_text()) == {"captures": 23}  # untouched
    assert time.perf_counter() - t0 < 10


def test_fly_refuses_a_used_session_folder_before_readiness(tmp_path, capsys):
    out = tmp_path / "flight"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    cfg = Path(__file__).resolve().parents[1] / "examples" / "drone.yaml"
    assert main(["fly", "--config", str(cfg), "--dry-run", "--out", str(out)]) == 1
    captured = capsys.readouterr()
    assert "already holds files" in captured.err and "--force" in captured.err
    assert "readiness" not in captured.out.lower()


def test_images_are_on_disk_as_captured_and_not_held(tmp_path):
    """Bounded memory: at every frame at most the newest capture still holds its image in the executor, and
    every capture taken so far but the few the folder's writer thread holds (one being written, at most
    WRITE_PENDING waiting) is already in the run folder (PNG + JSON); at the end all are, as is every event."""
    from microinspect.pipeline.record import WRITE_PENDING
    from microinspect.sim.session import RunSpec, run_inspection

    out = tmp_path / "run"
    seen = {"frames": 0, "max_held": 0, "max_captures": 0}

    class Probe:
        def bind(self, ctx):
            self.ex = ctx.executor

        def __call__(self, step, obs):
            caps = self.ex.captures
            held = sum(c.image is not None for c in caps)
            seen["max_held"] = max(seen["max_held"], held)
            seen["max_captures"] = max(seen["max_captures"], len(caps))
            on_disk = len(list((out / "captures").glob("*.json")))
            # this frame's capture is handed to the writer after the recorders have seen it
            assert on_disk >= len(caps) - len(step.captures) - WRITE_PENDING - 1
            seen["frames"] += 1

    r = run_inspection(RunSpec(scene="tree", max_time_s=6.0), out, record=Probe())
    # (more captures than the writer may hold: a folder written only at the end would fail the check above)
    assert seen["max_captures"] >= WRITE_PENDING + 4 and seen["max_held"] <= 1
    assert all(c.image is None for c in r.captures)
    assert len(list((out / "captures").glob("*.png"))) == r.summary["captures"]
    events = (out / "events.jsonl").read_text().splitlines()
    assert len(events) == len(r.events)
    s = json.loads((out / "summary.json").read_text())
    assert s["captures"] == r.summary["captures"] and s["interrupted"] is None


def test_sigterm_mid_run_leaves_a_complete_folder_and_a_closed_bag(tmp_path):
    """SIGTERM to ``microinspect run --record bag`` once captures are on disk: exit 143, the folder has the
    captures, events and a summary with "finished": false, and the bag has its metadata and an MCAP footer."""
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(SRC), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "microinspect.cli.main", "run", "--scene", "tree",
                             "--max-time", "60", "--quiet", "--record", "bag", "--out", str(out)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def provisional():  # the summary mid-run
        s0 = json.loads((out / "summary.json").read_text())
        assert s0["finished"] is False and s0["running"] is True

    _, stderr = interrupt_when(proc, lambda: bool(list((out / "captures").glob("*.png"))), signal.SIGTERM,
                               "capture on disk", check=provisional)
    assert proc.returncode == 143, stderr
    assert "stopped by SIGTERM" in stderr and "Traceback" not in stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["finished"] is False and s["interrupted"] == "SIGTERM" and s["captures"] >= 1
    assert len(list((out / "captures").glob("*.png"))) == s["captures"]
    assert (out / "events.jsonl").read_text().strip()
    bag = out / "flight.mcap"
    assert (bag / "metadata.yaml").is_file()
    mcap = next(bag.glob("*.mcap"))
    assert mcap.read_bytes()[-8:] == b"\x89MCAP0\r\n"  # the closing magic follows the footer
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        assert reader.message_count > 0


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/statm").is_file(), reason="reads the resident set size from /proc")
def test_resident_memory_stays_flat_as_captures_pile_up(tmp_path):
    """Bounded memory, measured: at a 4 deg zoom the tree needs hundreds of windows; the resident set size at
    capture 100 is within 10 % of the one at capture 20 (before streaming it grew by ~2.8 MB a capture)."""
    from microinspect.sim.session import RunSpec, run_inspection

    def rss_mb():
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6

    marks = {}

    class Probe:
        def bind(self, ctx):
            self.ex = ctx.executor

        def __call__(self, step, obs):
            n = len(self.ex.captures)
            if step.capture is not None and n in (20, 100):
                marks[n] = rss_mb()
            if n >= 100:
                raise _Enough

    with pytest.raises(_Enough):
        run_inspection(RunSpec(scene="tree", ins_hfov_deg=4.0, max_time_s=120.0), tmp_path / "run", record=Probe())
    assert set(marks) == {20, 100}
    assert marks[100] < 1.10 * marks[20], marks


class _Enough(Exception):
    """Ends the memory test's run once it has its captures."""
