"""The soak's machinery (``microinspect bench soak``) on a tiny budget: faults fire and are seen in the run's own
events, rows stream to soak.jsonl, folders are checked; and the verdict can fail."""

import json

from microinspect.evaluation.soak import check_run_folder, judge_flat, run_soak, summarise_jsonl


def test_a_tiny_soak_injects_every_fault_sees_them_and_checks_every_folder(tmp_path):
    lines = []
    f = run_soak(tmp_path, sim_hours=16.0 / 3600, max_time_s=16.0, link_drop_every_s=8.0, stall_every_s=3.0,
                 nav_stall_every_s=6.0, scenes=("car",), warmup=0, keep=True, echo=lines.append)
    rows = [json.loads(x) for x in (tmp_path / "soak.jsonl").read_text().splitlines()]
    assert f["inspections"] == len(rows) == len(lines) == 1
    row = rows[0]
    assert row["sim_s"] >= 15.9 and row["rss_kb"] > 0 and row["fds"] > 0 and row["threads"] >= 1
    assert 0 < row["rss_live_kb"] <= row["rss_kb"] and f["trimmed"]  # freed memory handed back, then sampled
    # Each fault kind was injected and the run's own events show it: the link lost, frames refused, a gap in the
    # navigation frames.
    for kind in ("link_drop", "camera_stall", "nav_stall"):
        assert f["faults_injected"][kind] >= 1 and f["faults_observed"][kind] >= 1, kind
    assert f["faults_never_observed"] == []
    assert row["events"]["paused"] >= 1 and row["events"]["no_inspection_frame"] >= 1 and row["events"]["nav_gap"] >= 1
    assert f["stalled_frames_refused"] >= row["events"]["no_inspection_frame"]
    assert f["spurious_link_losses"] == 0 and f["failed_runs"] == []
    assert row["folder_complete"] and f["incomplete_folders"] == []
    again = summarise_jsonl(tmp_path / "soak.jsonl")  # the figures of a soak from its rows (a partial one too)
    assert {k: again[k] for k in ("faults_injected", "faults_observed", "stalled_frames_refused", "rss_mib", "fds")} \
        == {k: f[k] for k in ("faults_injected", "faults_observed", "stalled_frames_refused", "rss_mib", "fds")}
    # The folder check can fail: a capture's image gone, the provisional summary back.
    run_dir = next((tmp_path / "runs").iterdir())
    assert check_run_folder(run_dir) == []
    assert row["captures"] >= 1
    next((run_dir / "captures").glob("*.png")).unlink()
    assert any("png missing" in p for p in check_run_folder(run_dir))
    (run_dir / "summary.json").write_text(json.dumps({"running": True, "finished": False, "captures": 0}))
    assert any("provisional" in p for p in check_run_folder(run_dir))


def _rows(rss_mib, fds=None, threads=None):
    n = len(rss_mib)
    fds = fds or [7] * n
    threads = threads or [1] * n
    return [{"rss_kb": int(r * 1024), "fds": f, "threads": t, "os_threads": 7}
            for r, f, t in zip(rss_mib, fds, threads)]


def test_the_flatness_verdict_fails_on_growth_and_passes_a_flat_series():
    flat = _rows([100, 400, 450, 470, 440, 480, 455, 490])  # warm-up 3: reference 450 MiB, all within 10 %
    assert judge_flat(flat, warmup=3)["verdict"] == "flat"
    growing = _rows([100, 400, 450] + [450 + 6 * k for k in range(1, 20)])  # 2.6 MB a capture, as in issue 21
    out = judge_flat(growing, warmup=3)
    assert out["verdict"] == "growing" and "RSS grew" in out["reasons"][0]
    leaking_fds = _rows([400] * 8, fds=[7, 7, 7, 8, 9, 10, 11, 12])
    assert judge_flat(leaking_fds, warmup=3)["verdict"] == "growing"
    leaking_threads = _rows([400] * 8, threads=[1, 1, 1, 1, 2, 2, 3, 3])
    assert "threads grew" in judge_flat(leaking_threads, warmup=3)["reasons"][0]
    assert judge_flat(_rows([100, 400, 450]), warmup=3)["verdict"] == "too short"
    live_leak = _rows([400] * 8)  # the RSS held steady by freed pages, the memory in use growing underneath
    for r, live in zip(live_leak, [200, 200, 200, 215, 230, 245, 260, 275]):
        r["rss_live_kb"] = live * 1024
    assert "RSS in use" in judge_flat(live_leak, warmup=3)["reasons"][0]
    # The RSS before the freed pages go back follows the largest recent inspection: noted, the memory in use judged.
    peaks = _rows([400, 450, 450, 520, 450, 530, 440, 460])
    for r in peaks:
        r["rss_live_kb"] = 300 * 1024
    out = judge_flat(peaks, warmup=3)
    assert out["verdict"] == "flat" and "RSS grew" in out["notes"][0]


def test_each_scene_is_judged_against_itself_after_two_cycles():
    def cycle_rows(levels):  # levels: per cycle, the RSS in use after tree, car, trap (MiB)
        rows = []
        for cyc in levels:
            for scene, live in zip(("tree", "car", "trap"), cyc):
                rows.append({"scene": scene, "rss_kb": 500 * 1024, "rss_live_kb": int(live * 1024), "fds": 7,
                             "threads": 1, "os_threads": 7})
        return rows

    # Steady levels that differ by scene (the tree's 12 % over the trap's) are flat; a single reference would not be.
    steady = cycle_rows([(300, 297, 313), (337, 304, 319)] + [(348, 312, 325)] * 6)
    out = judge_flat(steady)  # default warm-up: two cycles
    assert out["verdict"] == "flat", out["reasons"]
    assert out["per_scene"]["tree"]["reference_kb"] == 337 * 1024 and out["per_scene"]["trap"]["max_kb"] == 325 * 1024
    assert judge_flat(steady, warmup=3)["verdict"] == "growing"  # the first cycle had not settled
    # One scene growing cycle after cycle is caught, and named.
    leak = cycle_rows([(300, 297, 313), (337, 304, 319)] + [(345, 304 + 8 * k, 320) for k in range(1, 7)])
    out = judge_flat(leak)
    assert out["verdict"] == "growing" and len(out["reasons"]) == 1 and "after car" in out["reasons"][0]


def test_bad_soak_options_are_one_line_and_a_used_folder_is_refused(tmp_path, capsys):
    from microinspect.cli.main import main

    used = tmp_path / "used"
    used.mkdir()
    (used / "keep.txt").write_text("an earlier soak")
    for argv, what in ((["--scenes", "tree,forest"], "--scenes"), (["--sim-hours", "0"], "--sim-hours"),
                       (["--stall-every", "nan"], "--stall-every"), (["--nav-rate", "0"], "--nav-rate"),
                       (["--seed", "-1"], "--seed"), ([], "--force")):
        assert main(["bench", "soak", *argv, "--out", str(used)]) == 1, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and what in err, err
    assert (used / "keep.txt").read_text() == "an earlier soak"
