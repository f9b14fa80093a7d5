"""``microinspect bench soak``: inspection after inspection in one process, under faults, until a simulated budget.

The soak runs the simulator's public entry (:func:`microinspect.sim.session.run_inspection`) again and again in
one process, cycling the scenes (tree, car, trap) and the seeds, until the inspections' simulated time adds up to
``--sim-hours``. Every inspection flies the MAVLink gimbal link with:

* GPS noise: a sigma drawn from 0.5-1.5 m per inspection;
* wind: a mean of 0.5-2 m/s in a random horizontal direction with gusts of 0.3-1 m/s (``SimConfig.wind``);
* link drops: every ``--link-drop-every`` simulated seconds of the soak, the simulator's MAVLink endpoint goes
  silent both ways for 2-4 s (``SimMavlinkEndpoint.pause``);
* camera stalls: every ``--stall-every`` simulated seconds, the inspection camera delivers no frame for 2-4 s
  from the next time the executor asks for one (its capture function returns None, as a camera that stopped
  answering does);
* navigation-camera stalls: every ``--nav-stall-every`` simulated seconds, the navigation camera delivers no frame
  for 2-4 s while the simulation goes on (``SimFrameSource.stall_nav``).

Faults are due on the soak's clock (the summed simulated time) and fire at the first navigation frame of a
running sweep at or after their time, never during another fault, so each one meets an inspection in progress.
Each run's own events prove that it happened: a link drop is *observed* when the executor reports the link lost
(``paused``) after it, an inspection-camera stall when the executor reports ``no_inspection_frame`` during it, a
navigation-camera stall when the executor reports the gap in its frames (``nav_gap``) when they come back. A fault that was
injected but never observed is counted as such (``unobserved``); a kind that was never observed at all fails the
soak.

After every inspection the process's resident memory (``VmRSS``), open file descriptors and threads are sampled
(after a garbage collection); then the freed heap goes back to the system (:func:`release_freed_memory`, glibc's
``malloc_trim``, as a loop of inspections should do between them; ``--no-trim`` leaves it) and the RSS is sampled
again (the memory in use, ``rss_live_kb``). The run folder is checked (:func:`check_run_folder`); one JSON row per
inspection is appended to ``OUT/soak.jsonl`` as it goes (a partial soak keeps its figures). The folder is deleted
after the check unless ``--keep``. At the end a table and one JSON line (also ``OUT/soak.json``) give the figures,
and the verdict (:func:`judge_flat`): after a warm-up of the first ``--warmup`` inspections (two cycles of the scenes),
each scene's RSS in use (the RSS with ``--no-trim``) stays within 10 % of that scene's value at the end of the
warm-up, and the descriptors and threads end no higher than after the warm-up. The exit status is 1 when the soak is not flat, a folder is incomplete, a run
failed or a fault kind never fired.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import click
import numpy as np

from microinspect.errors import InputError
from microinspect.interfaces.values import json_text
from microinspect.io.process import release_freed_memory, sample_process

SCENES = ("tree", "car", "trap")
FAULT_KINDS = ("link_drop", "camera_stall", "nav_stall")
#: The run events the soak counts per inspection (what shows a fault's effect).
EVENT_KINDS = ("paused", "resumed", "no_inspection_frame", "nav_gap")




# --- the run folder -------------------------------------------------------------------------------------------

def check_run_folder(run_dir) -> list[str]:
    """What is missing or inconsistent in a finished run folder (an empty list: complete).

    Complete: ``summary.json`` is the run's final summary (not the provisional ``"running"`` one) and has a
    ``finished`` flag; the captures it counts are all on disk (``captures/NNNN_wTTT.json`` and ``.png`` for
    NNNN = 0 .. captures-1, each JSON readable, nothing beyond); ``events.jsonl`` is readable line by line and
    holds exactly the events the summary counts by kind; ``report.html`` is there when the run captured anything;
    ``overview.png`` when it partitioned.
    """
    out = Path(run_dir)
    problems: list[str] = []
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError) as e:
        return [f"summary.json unreadable: {type(e).__name__}: {e}"]
    if s.get("running"):
        problems.append("summary.json is the provisional one (the run did not write its own)")
    if not isinstance(s.get("finished"), bool):
        problems.append("summary.json has no finished flag")
    n = s.get("captures")
    caps = out / "captures"
    jsons = sorted(caps.glob("*.json")) if caps.is_dir() else []
    pngs = {p.stem for p in caps.glob("*.png")} if caps.is_dir() else set()
    if not isinstance(n, int):
        problems.append("summary.json does not count its captures")
    else:
        index = sorted(int(p.stem.split("_", 1)[0]) for p in jsons)
        if index != list(range(n)):
            problems.append(f"summary counts {n} captures; captures/ holds {len(jsons)} ({index[:3]}...)")
        for p in jsons:
            if p.stem not in pngs:
                problems.append(f"captures/{p.stem}.png missing")
            try:
                json.loads(p.read_text())
            except (OSError, ValueError):
                problems.append(f"captures/{p.name} unreadable")
    kinds: dict[str, int] = {}
    try:
        with (out / "events.jsonl").open() as f:
            for line in f:
                kind = json.loads(line)["kind"]
                kinds[kind] = kinds.get(kind, 0) + 1
    except (OSError, ValueError, KeyError, TypeError) as e:
        problems.append(f"events.jsonl unreadable: {type(e).__name__}: {e}")
    else:
        if isinstance(s.get("events"), dict) and kinds != s["events"]:
            problems.append(f"events.jsonl holds {sum(kinds.values())} events, the summary counts "
                            f"{sum(s['events'].values())}")
    if isinstance(n, int) and n > 0 and not (out / "report.html").is_file():
        problems.append("report.html missing")
    if s.get("partitions") and not (out / "overview.png").is_file():
        problems.append("overview.png missing")
    return problems


# --- faults ---------------------------------------------------------------------------------------------------

@dataclass
class Fault:
    kind: str
    soak_s: float          # when it fired, on the soak's clock
    run: int
    t_s: float             # when it fired, on the run's clock
    duration_s: float
    observed: bool = False
    resumed: bool = False  # link drops: the executor reported the link back


@dataclass
class FaultInjector:
    """The ``record`` hook of every soak inspection: fires link drops and inspection-camera stalls on the soak's
    clock and watches the run's events for their effect (see the module docstring).

    Args:
        link_drop_every_s, stall_every_s, nav_stall_every_s: soak seconds between one fault of the kind and the
            next one's due time (link drops, inspection-camera stalls, navigation-camera stalls).
        rng: draws each fault's duration (2-4 s).
    """

    link_drop_every_s: float
    stall_every_s: float
    rng: np.random.Generator
    nav_stall_every_s: float = 210.0
    faults: list[Fault] = field(default_factory=list)
    spurious_link_losses: int = 0
    refused_frames: int = 0

    def __post_init__(self):
        self.next_due = {"link_drop": self.link_drop_every_s / 3.0, "camera_stall": 2.0 * self.stall_every_s / 3.0,
                         "nav_stall": self.nav_stall_every_s / 2.0}
        self.soak_t0 = 0.0
        self.run = -1

    def start_run(self, run: int, soak_t0: float) -> None:
        self.run, self.soak_t0 = run, soak_t0

    def bind(self, ctx) -> None:
        if ctx.endpoint is None:
            raise InputError("the soak injects link drops through the simulator's MAVLink endpoint: run with "
                             "gimbal='mavlink'")
        self.ex, self.endpoint, self.source = ctx.executor, ctx.endpoint, ctx.source
        self._nav_stall: Fault | None = None
        self._busy_until = -math.inf  # run time until which a fault is under way (plus a second)
        self._stall_until = -math.inf
        self._stall: Fault | None = None
        self._armed = False  # a stall is due: it starts at the next frame the executor asks for
        self._drop: Fault | None = None
        self._seen = 0
        capture = self.ex.capture_fn

        def stalled_capture():
            now = self.endpoint.now_s()
            if self._armed:  # the camera stops answering when it is next asked, for 2-4 s
                self._armed = False
                duration = float(self.rng.uniform(2.0, 4.0))
                self._stall = Fault("camera_stall", round(self.soak_t0 + now, 3), self.run, round(now, 3),
                                    round(duration, 3))
                self.faults.append(self._stall)
                self._stall_until = now + duration
                self._busy_until = now + duration + 1.0
                self.next_due["camera_stall"] = self.soak_t0 + now + self.stall_every_s
            if self._stall is not None and now < self._stall_until:
                self.refused_frames += 1
                return None
            return capture()

        self.ex.capture_fn = stalled_capture

    def __call__(self, out, obs) -> None:
        t = obs.t_s
        for e in self.ex.events[self._seen:]:
            if e.kind == "paused":
                if self._drop is not None and not self._drop.observed:
                    self._drop.observed = True
                else:
                    self.spurious_link_losses += 1
            elif e.kind == "resumed" and self._drop is not None:
                self._drop.resumed = True
            elif e.kind == "no_inspection_frame" and self._stall is not None and t <= self._stall_until + 0.5:
                self._stall.observed = True
            elif e.kind == "nav_gap" and self._nav_stall is not None and not self._nav_stall.observed:
                self._nav_stall.observed = True
        self._seen = len(self.ex.events)
        if self.ex.partitions == 0 or self.ex.done or t < self._busy_until or self._armed:
            return
        soak_t = self.soak_t0 + t
        for kind in sorted(FAULT_KINDS, key=self.next_due.get):  # the longest overdue first
            if soak_t < self.next_due[kind]:
                continue
            if kind == "camera_stall":
                self._armed = True  # fired (and recorded) by the capture function: see bind
                break
            duration = float(self.rng.uniform(2.0, 4.0))
            fault = Fault(kind, round(soak_t, 3), self.run, round(t, 3), round(duration, 3))
            self.faults.append(fault)
            if kind == "nav_stall":
                self._nav_stall = fault
                self.source.stall_nav(duration)
                self.next_due[kind] = soak_t + self.nav_stall_every_s
            else:
                self._drop = fault
                self.endpoint.pause(duration)
                self.next_due[kind] = soak_t + self.link_drop_every_s
            self._busy_until = t + duration + 1.0
            break  # one fault at a time


# --- the verdict ----------------------------------------------------------------------------------------------

def judge_flat(rows: list[dict], *, warmup: int = 6, rss_tolerance: float = 0.10) -> dict:
    """Whether memory, descriptors and threads stayed flat over the inspections' samples.

    The RSS after an inspection depends on the inspection just run: the scenes differ in what their simulator,
    renders and captures leave in the allocator's pages (an hour-long soak held tree / car / trap at about 345 /
    310 / 325 MiB in use, each flat), so each scene is judged against itself. After the first ``warmup``
    inspections (by default two cycles of the scenes: the first soak's RSS in use rose over two cycles, then held),
    each scene's reference is its RSS at its last warm-up inspection (its first inspection after the warm-up where
    the warm-up had none of it), and every later RSS of that scene must lie within ``rss_tolerance`` of it. Rows
    without a scene are one group. Where the rows carry the RSS in use (``rss_live_kb``, sampled once the freed heap
    went back to the system), that is the RSS judged, and the RSS before (``rss_kb``, which follows the largest
    recent inspection's peak) is only noted. The last descriptor and thread counts must not exceed their values at
    the end of the warm-up. Fewer than ``warmup + 1`` samples cannot show a trend: the verdict is then "too short".

    Returns:
        ``{"verdict": "flat" | "growing" | "too short", "reasons": [...], "notes": [...], "rss_warmup_kb",
        "rss_max_after_warmup_kb", "per_scene": {scene: {"reference_kb", "max_kb", "last_kb", "key"}}}``.
    """
    samples = [r for r in rows if r.get("rss_kb") is not None]
    if len(samples) < warmup + 1:
        return {"verdict": "too short", "reasons": [f"{len(samples)} samples; at least {warmup + 1} are needed "
                                                    f"after a warm-up of {warmup}"]}
    ref = samples[warmup - 1] if warmup > 0 else samples[0]
    after = samples[warmup:]
    live = all(r.get("rss_live_kb") is not None for r in samples)
    reasons, notes, per_scene = [], [], {}
    for key, what in (("rss_kb", "RSS"), ("rss_live_kb", "RSS in use (after returning freed memory)")):
        if any(r.get(key) is None for r in samples):
            continue
        # With the RSS in use sampled, it is the one judged: the RSS before the freed pages go back follows the
        # largest recent inspection's peak (the allocator keeps its freed pages), which is no leak; it is noted.
        noted = key == "rss_kb" and live
        out = notes if noted else reasons
        groups = [None] if noted else list(dict.fromkeys(r.get("scene") for r in samples))
        for scene in groups:  # the noted RSS as one series; the judged one per scene
            before = [r for r in samples[:warmup] if noted or r.get("scene") == scene]
            later = [r for r in after if noted or r.get("scene") == scene]
            if not before:
                before, later = later[:1], later[1:]
            if not later:
                continue
            base = before[-1][key]
            top, low = max(r[key] for r in later), min(r[key] for r in later)
            label = f"{what}{'' if scene is None else ' after ' + scene}"
            if key == ("rss_live_kb" if live else "rss_kb"):
                per_scene[scene or "all"] = {"key": key, "reference_kb": base, "max_kb": top,
                                             "last_kb": later[-1][key]}
            if top > base * (1 + rss_tolerance):
                out.append(f"{label} grew to {top / 1024:.1f} MiB, {100 * (top / base - 1):.1f} % over its "
                           f"{base / 1024:.1f} MiB after the warm-up (tolerance {100 * rss_tolerance:g} %)")
            if low < base * (1 - rss_tolerance):
                out.append(f"{label} fell to {low / 1024:.1f} MiB, more than {100 * rss_tolerance:g} % under its "
                           f"{base / 1024:.1f} MiB after the warm-up (the warm-up did not settle)")
    for key, what in (("fds", "open file descriptors"), ("threads", "threads"), ("os_threads", "OS threads")):
        if ref.get(key) is not None and after[-1].get(key) is not None and after[-1][key] > ref[key]:
            reasons.append(f"{what} grew from {ref[key]} after the warm-up to {after[-1][key]}")
    return {"verdict": "growing" if reasons else "flat", "reasons": reasons, "notes": notes,
            "rss_warmup_kb": ref["rss_kb"], "rss_max_after_warmup_kb": max(r["rss_kb"] for r in after),
            "per_scene": per_scene}


# --- the soak -------------------------------------------------------------------------------------------------

def _spec(i: int, rng: np.random.Generator, max_time_s: float, nav_rate_hz: float, scenes=SCENES):
    from microinspect.sim.session import RunSpec

    scene = scenes[i % len(scenes)]
    heading = float(rng.uniform(0.0, 2.0 * math.pi))
    speed = float(rng.uniform(0.5, 2.0))
    wind = {"mean_mps": (round(speed * math.cos(heading), 3), round(speed * math.sin(heading), 3), 0.0),
            "gust_std_mps": round(float(rng.uniform(0.3, 1.0)), 3)}
    return RunSpec(scene=scene, gps_noise_m=round(float(rng.uniform(0.5, 1.5)), 3), seed=i // len(scenes),
                   gimbal="mavlink", max_time_s=max_time_s, nav_rate_hz=nav_rate_hz, sim={"wind": wind})


def check_options(sim_hours, max_time_s, link_drop_every_s, stall_every_s, warmup, scenes, nav_rate_hz=15.0,
                  seed=0, nav_stall_every_s=210.0) -> tuple[str, ...]:
    """The soak's options, checked (one line naming the option on a bad one); the scenes as a tuple."""
    if not (math.isfinite(nav_rate_hz) and 0 < nav_rate_hz <= 120):
        raise InputError(f"--nav-rate: expected a frame rate of more than 0 and at most 120 Hz, got {nav_rate_hz}")
    if seed < 0:
        raise InputError(f"--seed: expected a seed >= 0, got {seed}")
    for name, v in (("--sim-hours", sim_hours), ("--max-time", max_time_s), ("--link-drop-every", link_drop_every_s),
                    ("--stall-every", stall_every_s), ("--nav-stall-every", nav_stall_every_s)):
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"{name}: expected a positive number, got {v}")
    scenes = tuple(scenes)
    if not scenes or any(sc not in SCENES for sc in scenes):
        raise InputError(f"--scenes: expected a comma-separated list of {', '.join(SCENES)}, got {','.join(scenes)!r}")
    if warmup is not None and warmup < 0:
        raise InputError(f"--warmup: expected a number of inspections >= 0, got {warmup}")
    return scenes


def run_soak(out_dir, *, sim_hours: float = 1.0, max_time_s: float = 240.0, nav_rate_hz: float = 15.0,
             link_drop_every_s: float = 90.0, stall_every_s: float = 150.0, nav_stall_every_s: float = 210.0,
             warmup: int | None = None, keep: bool = False,
             seed: int = 0, scenes=SCENES, trim: bool = True, stop=None, echo=None) -> dict:
    """Run the soak into ``out_dir`` (an empty folder) and return its figures (see the module docstring).

    ``trim``: after each inspection's samples, return the freed heap to the system (:func:`release_freed_memory`)
    and sample the RSS again (``rss_live_kb``), as a loop of inspections should; the next inspection then starts
    from there. ``stop``: polled between and inside inspections (a
    :class:`~microinspect.io.run_folder.GracefulStop`): the soak ends after the inspection under way, with its
    figures. ``echo``: called with one line per inspection.
    """
    from microinspect.sim.session import run_inspection

    warmup = 2 * len(tuple(scenes)) if warmup is None else warmup
    scenes = check_options(sim_hours, max_time_s, link_drop_every_s, stall_every_s, warmup, scenes, nav_rate_hz, seed,
                           nav_stall_every_s)
    out = Path(out_dir)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    faults = FaultInjector(link_drop_every_s, stall_every_s, np.random.default_rng(seed + 1), nav_stall_every_s)
    budget_s = sim_hours * 3600.0
    rows: list[dict] = []
    if trim:
        release_freed_memory()
    first = sample_process()
    (out / "soak_start.json").write_text(json_text({"first": first, "sim_budget_s": budget_s, "warmup": warmup}))
    wall0 = time.perf_counter()
    sim_total = 0.0
    i = 0
    with (out / "soak.jsonl").open("w") as jsonl:
        while sim_total < budget_s and not (stop is not None and stop()):
            spec = _spec(i, rng, max_time_s, nav_rate_hz, scenes)
            run_dir = runs_dir / f"{i:04d}_{spec.scene}_s{spec.seed}"
            faults.start_run(i, sim_total)
            n_before = len(faults.faults)
            spurious0, refused0 = faults.spurious_link_losses, faults.refused_frames
            t0 = time.perf_counter()
            error = None
            try:
                result = run_inspection(spec, run_dir, record=faults, stop=stop)
                s = result.summary
                del result
            except Exception as e:  # noqa: BLE001 - a failed run is a soak figure, not the end of the soak
                error, s = f"{type(e).__name__}: {e}", {}
            wall = time.perf_counter() - t0
            sim_s = float(s.get("sim_time_s") or 0.0)
            sim_total += sim_s
            problems = check_run_folder(run_dir) if error is None else [f"run failed: {error}"]
            mine = faults.faults[n_before:]
            spurious, refused = faults.spurious_link_losses - spurious0, faults.refused_frames - refused0
            events = s.get("events") or {}
            row = {
                "inspection": i, "scene": spec.scene, "seed": spec.seed, "gps_noise_m": spec.gps_noise_m,
                "wind": spec.sim["wind"], "sim_s": round(sim_s, 3), "soak_sim_s": round(sim_total, 3),
                "wall_s": round(wall, 2), "error": error, "finished": s.get("finished"),
                "cut_at_max_time": bool(s) and not s.get("finished") and sim_s >= max_time_s - 1e-6,
                "captures": s.get("captures"), "captured_coverage": s.get("captured_coverage"),
                "collisions": s.get("collisions"),
                "faults": {k: sum(f.kind == k for f in mine) for k in FAULT_KINDS},
                "observed": {k: sum(f.kind == k and f.observed for f in mine) for k in FAULT_KINDS},
                "link_drops_resumed": sum(f.kind == "link_drop" and f.resumed for f in mine),
                "spurious_link_losses": spurious, "stalled_frames_refused": refused,
                "events": {k: int(events.get(k, 0)) for k in EVENT_KINDS},
                "folder_complete": not problems, "folder_problems": problems,
                **sample_process(),
            }
            if trim:  # what the process holds after the inspection, then what is in use once freed pages go back
                release_freed_memory()
                row["rss_live_kb"] = sample_process()["rss_kb"]
            rows.append(row)
            jsonl.write(json_text(row) + "\n")
            jsonl.flush()
            if not keep:
                shutil.rmtree(run_dir, ignore_errors=True)
            if echo is not None:
                live = "" if "rss_live_kb" not in row else f" ({row['rss_live_kb'] / 1024:.0f} live)"
                echo(f"[{i:3d}] {spec.scene:<4} seed {spec.seed:<3} {sim_s:6.1f} s sim {wall:6.1f} s wall  "
                     f"soak {sim_total / 60:5.1f}/{budget_s / 60:.0f} min  faults {row['faults']}  "
                     f"RSS {row['rss_kb'] / 1024:.0f} MiB{live}  fds {row['fds']}  threads {row['threads']}"
                     f"{'' if not problems else '  INCOMPLETE: ' + '; '.join(problems)}")
            i += 1
    return summarise(rows, first=first, wall_s=time.perf_counter() - wall0, budget_s=budget_s,
                     warmup=warmup, stopped=stop is not None and stop())


def summarise(rows: list[dict], *, first: dict, wall_s: float, budget_s: float, warmup: int,
              stopped: bool = False) -> dict:
    """The soak's figures and verdict from its rows (those of ``soak.jsonl``)."""
    judged = judge_flat(rows, warmup=warmup)
    fired = {k: sum(r["faults"].get(k, 0) for r in rows) for k in FAULT_KINDS}
    observed = {k: sum(r["observed"].get(k, 0) for r in rows) for k in FAULT_KINDS}
    incomplete = [r["inspection"] for r in rows if not r["folder_complete"]]
    failed = [r["inspection"] for r in rows if r["error"]]
    never = [k for k in FAULT_KINDS if observed[k] == 0]
    ref = rows[warmup - 1] if 0 < warmup <= len(rows) else (rows[0] if rows else {})

    def total(key):
        return sum(r["events"].get(key, 0) for r in rows)

    sim_s = sum(r["sim_s"] for r in rows)
    trimmed = bool(rows) and all(r.get("rss_live_kb") is not None for r in rows)
    verdict = judged["verdict"]
    ok = verdict == "flat" and not incomplete and not failed and not never
    return {
        "inspections": len(rows), "sim_s": round(sim_s, 1), "sim_budget_s": budget_s, "wall_s": round(wall_s, 1),
        "complete": sim_s >= budget_s and not stopped,
        "scenes": {sc: sum(r["scene"] == sc for r in rows) for sc in SCENES},
        "faults_injected": fired, "faults_observed": observed,
        **{key: _total(rows, key) for key in ("link_drops_resumed", "spurious_link_losses", "stalled_frames_refused")},
        "events": {k: total(k) for k in EVENT_KINDS},
        "captures": sum(r["captures"] or 0 for r in rows),
        "cut_at_max_time": sum(bool(r["cut_at_max_time"]) for r in rows),
        "collisions": sum(r["collisions"] or 0 for r in rows),
        "rss_mib": {"first": _mib(first.get("rss_kb")), "after_warmup": _mib(ref.get("rss_kb")),
                    "last": _mib(rows[-1]["rss_kb"]) if rows else None,
                    "max": _mib(max(r["rss_kb"] for r in rows)) if rows else None},
        "rss_live_mib": {"first": _mib(first.get("rss_kb")) if trimmed else None,
                         "after_warmup": _mib(ref.get("rss_live_kb")) if trimmed else None,
                         "last": _mib(rows[-1]["rss_live_kb"]) if trimmed else None,
                         "max": _mib(max(r["rss_live_kb"] for r in rows)) if trimmed else None},
        "trimmed": trimmed,
        "fds": {"first": first.get("fds"), "after_warmup": ref.get("fds"), "last": rows[-1]["fds"] if rows else None},
        "threads": {"first": first.get("threads"), "after_warmup": ref.get("threads"),
                    "last": rows[-1]["threads"] if rows else None},
        "os_threads": {"first": first.get("os_threads"), "after_warmup": ref.get("os_threads"),
                       "last": rows[-1]["os_threads"] if rows else None},
        "incomplete_folders": incomplete, "failed_runs": failed, "faults_never_observed": never,
        "per_scene_rss_mib": {sc: {"after_warmup": _mib(v["reference_kb"]), "max": _mib(v["max_kb"]),
                                   "last": _mib(v["last_kb"]), "judged": v["key"]}
                              for sc, v in judged.get("per_scene", {}).items()},
        "warmup": warmup, "verdict": verdict, "reasons": judged["reasons"], "notes": judged.get("notes", []),
        "ok": ok,
    }


def _total(rows: list[dict], key: str) -> int | None:
    """The sum of a per-inspection counter (None when a row does not carry it)."""
    values = [r.get(key) for r in rows]
    return None if any(v is None for v in values) else int(sum(values))


def summarise_jsonl(path, *, warmup: int | None = None) -> dict:
    """The figures of a soak from its ``soak.jsonl`` so far (a soak still running, or one that was stopped): the
    wall time is the inspections' own; ``soak_start.json`` beside it gives the first sample and the budget."""
    path = Path(path)
    try:
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as e:
        raise InputError(f"--from-jsonl {path}: cannot read the soak's rows ({e}); give a soak's soak.jsonl") from None
    try:
        start = json.loads((path.parent / "soak_start.json").read_text())
    except (OSError, ValueError):
        start = {}
    w = start.get("warmup", 6) if warmup is None else warmup
    return summarise(rows, first=start.get("first", {}), wall_s=sum(r["wall_s"] for r in rows),
                     budget_s=start.get("sim_budget_s", 3600.0), warmup=w)


def _mib(kb) -> float | None:
    return None if kb is None else round(kb / 1024.0, 1)


def _dash(v) -> str:
    return "-" if v is None else str(v)


def format_table(f: dict) -> str:
    rows = [
        ("inspections (tree / car / trap)",
         f"{f['inspections']} ({f['scenes']['tree']} / {f['scenes']['car']} / {f['scenes']['trap']})"),
        ("simulated time", f"{f['sim_s']:.0f} s of {f['sim_budget_s']:.0f} s{'' if f['complete'] else ' (partial)'}"),
        ("wall time", f"{f['wall_s']:.0f} s"),
        ("link drops injected / seen lost / back", f"{f['faults_injected']['link_drop']} / "
                                                   f"{f['faults_observed']['link_drop']} / "
                                                   f"{_dash(f['link_drops_resumed'])}"),
        ("camera stalls injected / seen", f"{f['faults_injected']['camera_stall']} / "
                                          f"{f['faults_observed']['camera_stall']} "
                                          f"({_dash(f['stalled_frames_refused'])} "
                                          "frames refused)"),
        ("navigation stalls injected / seen", f"{f['faults_injected']['nav_stall']} / "
                                              f"{f['faults_observed']['nav_stall']}"),
        ("link losses not injected", _dash(f["spurious_link_losses"])),
        ("captures / cut at max-time / collisions", f"{f['captures']} / {f['cut_at_max_time']} / {f['collisions']}"),
        ("RSS first / after warm-up / last / max",
         " / ".join("-" if v is None else f"{v:.1f}" for v in f["rss_mib"].values()) + " MiB"),
        ("RSS in use (freed memory returned)",
         " / ".join("-" if v is None else f"{v:.1f}" for v in f["rss_live_mib"].values()) + " MiB"),
        ("per scene: after warm-up / max / last",
         "; ".join(f"{sc} {v['after_warmup']:.1f} / {v['max']:.1f} / {v['last']:.1f}"
                   for sc, v in f.get("per_scene_rss_mib", {}).items()) + " MiB" if f.get("per_scene_rss_mib") else "-"),
        ("fds first / after warm-up / last", " / ".join(_dash(v) for v in f["fds"].values())),
        ("threads first / after warm-up / last", " / ".join(_dash(v) for v in f["threads"].values())
         + f" (OS: {' / '.join(_dash(v) for v in f['os_threads'].values())})"),
        ("incomplete folders / failed runs", f"{len(f['incomplete_folders'])} / {len(f['failed_runs'])}"),
        ("verdict", f["verdict"] + ("" if not f["reasons"] else ": " + "; ".join(f["reasons"]))),
    ]
    if f.get("notes"):
        rows.append(("note", "; ".join(f["notes"])))
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


@click.command("soak")
@click.option("--sim-hours", type=float, default=1.0, show_default=True,
              help="simulated time the inspections add up to")
@click.option("--max-time", "max_time_s", type=float, default=240.0, show_default=True,
              help="simulated seconds after which one inspection stops")
@click.option("--nav-rate", "nav_rate_hz", type=float, default=15.0, show_default=True, help="navigation frame rate")
@click.option("--link-drop-every", "link_drop_every_s", type=float, default=90.0, show_default=True,
              help="simulated seconds of the soak between MAVLink link drops (2-4 s each)")
@click.option("--stall-every", "stall_every_s", type=float, default=150.0, show_default=True,
              help="simulated seconds of the soak between inspection-camera stalls (2-4 s each)")
@click.option("--nav-stall-every", "nav_stall_every_s", type=float, default=210.0, show_default=True,
              help="simulated seconds of the soak between navigation-camera stalls (2-4 s each)")
@click.option("--scenes", default=",".join(SCENES), show_default=True, help="scenes to cycle, comma-separated")
@click.option("--warmup", type=int, help="inspections before the memory references [default: two cycles of the "
              "scenes; with --from-jsonl, the soak's own]")
@click.option("--seed", type=int, default=0, show_default=True, help="seed of the faults, noise and wind draws")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="runs/soak", show_default=True)
@click.option("--force", is_flag=True, help="empty --out first when it already holds files")
@click.option("--keep", is_flag=True, help="keep every inspection's run folder (else each is deleted once checked)")
@click.option("--no-trim", "no_trim", is_flag=True,
              help="never return freed heap memory to the system between inspections (the RSS then climbs to the "
                   "allocator's high-water mark)")
@click.option("--quiet", is_flag=True, help="no line per inspection")
@click.option("--from-jsonl", "from_jsonl", type=click.Path(dir_okay=False),
              help="run nothing: the figures of a soak's soak.jsonl so far (one still running, or stopped)")
def cli(sim_hours, max_time_s, nav_rate_hz, link_drop_every_s, stall_every_s, nav_stall_every_s, scenes, warmup, seed, out_dir, force,
        keep, no_trim, quiet, from_jsonl):
    """Soak: inspections in one process under GPS noise, wind, link drops and camera stalls until --sim-hours of
    simulated time; memory, open files and threads must stay flat and every run folder complete.

    Streams OUT/soak.jsonl (a row per inspection), prints a table and one JSON line (also OUT/soak.json); exits 1
    when not flat, a folder is incomplete, a run failed or an injected fault kind was never seen."""
    import logging

    from microinspect.io.run_folder import GracefulStop, prepare_out_dir, write_json_atomic

    if from_jsonl is not None:
        if warmup is not None and warmup < 0:
            raise InputError(f"--warmup: expected a number of inspections >= 0, got {warmup}")
        figures = summarise_jsonl(from_jsonl, warmup=warmup)
        click.echo(format_table(figures))
        click.echo(json_text(figures))
        return
    pkg_log = logging.getLogger("microinspect")
    level = pkg_log.level
    pkg_log.setLevel(logging.ERROR)  # link losses are the point: no warning per loss (restored on return)
    try:
        scene_list = check_options(sim_hours, max_time_s, link_drop_every_s, stall_every_s, warmup,
                                   tuple(s.strip() for s in scenes.split(",") if s.strip()), nav_rate_hz, seed,
                                   nav_stall_every_s)
        prepare_out_dir(out_dir, force=force)  # the options are good: empty the folder
        echo = None if quiet else (lambda line: click.echo(line, err=True))
        with GracefulStop() as stop:
            figures = run_soak(out_dir, sim_hours=sim_hours, max_time_s=max_time_s, nav_rate_hz=nav_rate_hz,
                               link_drop_every_s=link_drop_every_s, stall_every_s=stall_every_s,
                               nav_stall_every_s=nav_stall_every_s, warmup=warmup,
                               keep=keep, seed=seed, scenes=scene_list, trim=not no_trim, stop=stop, echo=echo)
        write_json_atomic(Path(out_dir) / "soak.json", figures, indent=1)
        click.echo(format_table(figures))
        click.echo(json_text(figures))
        if stop.signal_name is not None:
            click.echo(f"stopped by {stop.signal_name} after {figures['inspections']} inspections (partial)", err=True)
            sys.exit(stop.exit_code)
        if not figures["ok"]:
            sys.exit(1)
    finally:
        pkg_log.setLevel(level)
