"""The evaluation studies: GPS noise, a mid-sweep push, pointing error; a registry other modules add to.

Each study builds its :class:`~microinspect.evaluation.executors.Job` list, runs it through
:func:`~microinspect.evaluation.executors.run_jobs` (resume, progress, any executor), aggregates the rows into a
table and goal verdicts and writes ``DIR/<study>/``: rows.jsonl, results.csv (one flat row per run), study.json
(:meth:`StudyResult.to_json`) and, when :mod:`microinspect.evaluation.report` is importable, report.html.

A study is a function ``fn(opts: StudyOptions) -> StudyResult``; :func:`register_study` adds one (the
calibration study registers itself from :mod:`microinspect.evaluation.calibration_study`).
"""

from __future__ import annotations

import csv
import importlib
import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microinspect import __version__
from microinspect.errors import ConfigError, InputError
from microinspect.evaluation.executors import Job, run_jobs
from microinspect.evaluation.results import RunRow, StudyResult, jsonable
from microinspect.io.run_folder import write_json_atomic

log = logging.getLogger("microinspect.evaluate")

__all__ = [
    "DEFAULT_SIGMAS",
    "PAPER_PUSH_N",
    "STUDIES",
    "StudyOptions",
    "bias_study",
    "disturbance_study",
    "evaluate",
    "finish_study",
    "noise_study",
    "pointing_study",
    "recovery_time",
    "register_study",
    "write_results_csv",
]

DEFAULT_SIGMAS = (0.0, 0.25, 0.5, 1.0, 1.5)
PAPER_PUSH_N = (-50.0, -100.0, 0.0)  # the paper's push, newtons in the navigation frame N
# About half the sweep (simulated seconds after the start) per scene, where the push lands mid-sweep.
PUSH_START_S = {"car": 8.0, "tree": 8.0, "trap": 2.5}


@dataclass
class StudyOptions:
    """What the user asked for; None means the study's own default.

    Attributes:
        out_dir: the evaluation folder; a study writes ``out_dir/<name>/``.
        scenes: scenes to run (noise/disturbance default car; pointing tree, car, trap).
        seeds: seeds per configuration (0..seeds-1).
        sigmas: GPS noise sigmas, metres (noise study; the disturbance study uses the first, default 0).
        feedback: feedback values to compare (default both).
        executor, workers, address: how the jobs run (see executors.execute).
        max_time_s: simulated seconds per run (default the RunSpec's 240 s).
        push_start_s, push_duration_s, push_force_N: the disturbance study's push.
        run_folders: also write each run's full folder (captures, overview) under ``<study>/runs``.
        pipeline: the pipeline configuration every run starts from (a ``PipelineConfig`` as a JSON mapping, e.g.
            from ``evaluate --config``); a study's own settings (feedback, the bias study's refinement) go on top.
        calibration: a calibration file every run flies with (``evaluate --calibration``; None: the simulator's
            true calibration). The calibration study makes its own and ignores it.
        progress: tqdm progress bar.
        extra: study-specific options (e.g. the calibration study's).
    """

    out_dir: Path
    scenes: tuple[str, ...] | None = None
    seeds: int = 3
    sigmas: tuple[float, ...] | None = None
    feedback: tuple[bool, ...] = (True, False)
    executor: str = "serial"
    workers: int | None = None
    address: str | None = None
    max_time_s: float | None = None
    push_start_s: float | None = None
    push_duration_s: float = 0.004
    push_force_N: tuple[float, float, float] = PAPER_PUSH_N
    run_folders: bool = False
    pipeline: dict = field(default_factory=dict)
    calibration: str | None = None
    progress: bool = True
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.out_dir = Path(self.out_dir)
        if self.seeds < 1:
            raise InputError(f"seeds (--seeds): expected at least 1 seed, got {self.seeds}")
        if self.scenes is not None:
            from microinspect.sim.scenes import SCENES

            unknown = [s for s in self.scenes if s not in SCENES]
            if unknown or not self.scenes:
                raise InputError(f"scenes (--scenes): unknown {', '.join(map(repr, unknown)) or '(none given)'}; expected "
                                 f"some of {', '.join(SCENES)}")
        if self.sigmas is not None and any((not math.isfinite(s)) or s < 0 for s in self.sigmas):
            raise InputError(f"sigmas must be finite and >= 0 metres, got {self.sigmas}")
        if self.max_time_s is not None and not (math.isfinite(self.max_time_s) and self.max_time_s > 0):
            raise InputError(f"max_time_s (--max-time): expected simulated seconds > 0, got {self.max_time_s}")
        if not (math.isfinite(self.push_duration_s) and self.push_duration_s > 0):
            raise InputError(f"push_duration_s (--push-duration): expected seconds > 0, got {self.push_duration_s}")
        if self.push_start_s is not None and not (math.isfinite(self.push_start_s) and self.push_start_s >= 0):
            raise InputError(f"push_start_s (--push-start): expected simulated seconds >= 0, got {self.push_start_s}")
        wanted = self.extra.get("variants") if self.extra else None
        if wanted:
            known = bias_variant_labels(self.extra)
            unknown = [v for v in wanted if v not in known]
            if unknown:
                raise InputError(f"--variants: unknown {', '.join(map(repr, unknown))}; expected some of "
                                 f"{', '.join(known)}")
        if self.workers is not None and self.workers < 1:  # (before the study folder is made)
            raise InputError(f"--workers: expected at least 1 worker process, got {self.workers}")

    def study_dir(self, name: str) -> Path:
        return self.out_dir / name

    def job_kw(self, name: str) -> dict:
        kw = {"study_dir": str(self.study_dir(name)), "run_folder": self.run_folders}
        if self.max_time_s is not None:
            kw["max_time_s"] = float(self.max_time_s)
        if self.pipeline:
            kw["pipeline"] = dict(self.pipeline)
        if self.calibration:
            kw["calibration"] = str(self.calibration)
        return kw

    def run(self, name: str, jobs: list[Job]) -> list[RunRow]:
        return run_jobs(jobs, self.study_dir(name), self.executor, workers=self.workers, address=self.address,
                        progress=self.progress)

    def dump(self) -> dict:
        d = {k: getattr(self, k) for k in ("scenes", "seeds", "sigmas", "feedback", "executor", "workers",
                                            "max_time_s", "push_start_s", "push_duration_s", "push_force_N",
                                            "calibration")}
        d["config"] = "given" if self.pipeline else "defaults"
        d["out_dir"] = str(self.out_dir)
        d["extra"] = self.extra
        return jsonable(d)


StudyFn = Callable[[StudyOptions], StudyResult]
STUDIES: dict[str, StudyFn] = {}
# Studies defined elsewhere, imported on demand so that they register themselves.
_PLUGIN_MODULES = ("microinspect.evaluation.calibration_study",)


def register_study(name: str, fn: StudyFn) -> StudyFn:
    """Add (or replace) a study ``fn(opts: StudyOptions) -> StudyResult`` under ``name``."""
    if not name or not name.isidentifier():
        raise InputError(f"study name must be an identifier, got {name!r}")
    STUDIES[name] = fn
    return fn


def _load_plugins() -> None:
    for mod in _PLUGIN_MODULES:
        try:
            importlib.import_module(mod)
        except ImportError as e:
            log.debug("study module %s not importable: %s", mod, e)


# --- statistics helpers ---------------------------------------------------------------------------------------
def _stats(values) -> dict:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0, "n": int(v.size)}


def _est(row: RunRow, key: str):
    e = (row.summary or {}).get("estimator") or {}
    return e.get(key)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, f"{name}."))
        elif isinstance(v, (list, tuple)):
            out[name] = json.dumps(jsonable(v))
        else:
            out[name] = v
    return out


def write_results_csv(rows: list[RunRow], path) -> Path:
    """One flat row per run: the job's parameters, its error and its summary (nested keys joined with '.')."""
    path = Path(path)
    flat = []
    for r in rows:
        d = {"key": r.key, "study": r.study, "scene": r.scene, "seed": r.seed, "gps_noise_m": r.gps_noise_m,
             "feedback": r.feedback, "label": r.params.get("label", ""), "wall_s": r.wall_s,
             "error": (r.error or "").splitlines()[0] if r.error else "", "traces_file": r.traces_file or ""}
        d.update(_flat(jsonable(r.summary or {})))
        flat.append(d)
    cols: list[str] = []
    for d in flat:
        cols.extend(k for k in d if k not in cols)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for d in flat:
            w.writerow({k: ("" if d.get(k) is None else d.get(k)) for k in cols})
    return path


def finish_study(result: StudyResult, study_dir) -> StudyResult:
    """Write results.csv and study.json, then the HTML report when the report module is there."""
    study_dir = Path(study_dir)
    study_dir.mkdir(parents=True, exist_ok=True)
    failed = [r for r in result.rows if r.error]
    if failed:
        result.notes.append(f"{len(failed)} of {len(result.rows)} runs failed: "
                            + "; ".join(f"{r.key} ({r.error.splitlines()[0]})" for r in failed[:5]))
    write_results_csv(result.rows, study_dir / "results.csv")
    write_json_atomic(study_dir / "study.json", result.to_json(), indent=1)
    try:
        from microinspect.evaluation.report import write_study_report
    except ImportError as e:
        log.info("report skipped for %s: %s", result.name, e)
        return result
    try:
        write_study_report(result, study_dir)
    except Exception as e:  # a broken figure must not lose the numbers already written
        log.warning("report for %s failed: %s: %s", result.name, type(e).__name__, e)
        result.notes.append(f"report failed: {type(e).__name__}: {e}")
    write_json_atomic(study_dir / "study.json", result.to_json(), indent=1)
    return result


def _base_params(opts: StudyOptions, **kw) -> dict:
    from microinspect.interfaces.config import PipelineConfig

    cfg = PipelineConfig.model_validate(opts.pipeline) if opts.pipeline else PipelineConfig()
    return {"version": __version__, "options": opts.dump(), "pipeline_config": cfg.model_dump(mode="json"),
            "calibration": opts.calibration or "simulator truth", **jsonable(kw)}


# --- noise ----------------------------------------------------------------------------------------------------
def noise_study(opts: StudyOptions) -> StudyResult:
    """Captured and footprint coverage against GPS noise sigma, with and without feedback."""
    name = "noise"
    scenes = opts.scenes or ("car",)
    sigmas = tuple(opts.sigmas) if opts.sigmas is not None else DEFAULT_SIGMAS
    jobs = [Job(name, scene, seed, gps_noise_m=float(s), feedback=fb, **opts.job_kw(name))
            for scene in scenes for s in sigmas for fb in opts.feedback for seed in range(opts.seeds)]
    rows = opts.run(name, jobs)
    result = StudyResult(name, _base_params(opts, scenes=scenes, sigmas=sigmas, seeds=opts.seeds,
                                            feedback=opts.feedback), rows)
    result.table = noise_table(rows)
    result.verdicts = noise_verdicts(result.table, scenes)
    return finish_study(result, opts.study_dir(name))


def noise_table(rows: list[RunRow]) -> list[dict]:
    groups: dict[tuple, list[RunRow]] = {}
    for r in rows:
        groups.setdefault((r.scene, r.gps_noise_m, r.feedback), []).append(r)
    table = []
    for (scene, sigma, fb), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], not kv[0][2])):
        ok = [r for r in rs if r.ok]
        cap = _stats(r.summary["captured_coverage"] for r in ok)
        foot = _stats(r.summary["footprint_coverage"] for r in ok)
        table.append({
            "scene": scene, "gps_noise_m": sigma, "feedback": fb,
            "captured_mean": cap["mean"], "captured_std": cap["std"],
            "footprint_mean": foot["mean"], "footprint_std": foot["std"], "n": cap["n"],
            "failed": len(rs) - len(ok),
            "est_err_rms_m": _stats(_est(r, "pos_err_rms_m") for r in ok)["mean"],
            "wobble_rms_m": _stats(_est(r, "wobble_rms_m") for r in ok)["mean"],
            "true_error_mean_deg": _stats(r.summary.get("true_error_mean_deg") for r in ok)["mean"],
            "collisions": int(sum(r.summary.get("collisions", 0) for r in ok)),
        })
    return table


def noise_verdicts(table: list[dict], scenes) -> list[dict]:
    out = []
    for scene in scenes:
        rows = {(t["gps_noise_m"], t["feedback"]): t for t in table if t["scene"] == scene}
        pairs = [(s, rows[(s, True)]["captured_mean"], rows[(s, False)]["captured_mean"])
                 for s in sorted({k[0] for k in rows}) if s > 0 and (s, True) in rows and (s, False) in rows]
        pairs = [p for p in pairs if p[1] is not None and p[2] is not None]
        out.append({
            "name": f"{scene}: feedback above open loop",
            "goal": "captured coverage with feedback > open loop at every sigma > 0",
            "value": ", ".join(f"{s:g} m: {a:.3f} vs {b:.3f}" for s, a, b in pairs) or "no data",
            "met": all(a > b for _, a, b in pairs) if pairs else None,
        })
        t = rows.get((1.0, True))
        v = None if t is None else t["captured_mean"]
        out.append({"name": f"{scene}: captured coverage at 1 m with feedback", "goal": ">= 0.9",
                    "value": v, "met": None if v is None else bool(v >= 0.9)})
    return out


# --- disturbance ----------------------------------------------------------------------------------------------
def capture_recovery(captures: list[dict], push_s: float, *, floor_deg: float = 0.2, window_s: float = 5.0) -> dict:
    """Recovery measured where it matters, at the captures: the true pointing error of the captures after the push.

    Back means two captures in a row below ``max(floor_deg, 2 x the pre-push median)``; recovery_s is the time from
    the push to the first of them (0.0 when the first capture after the push is already back), None when it never
    comes back. peak_deg is the largest true error among the captures within ``window_s`` after the push.
    """
    caps = sorted((c for c in captures if c.get("stamp_s") is not None and c.get("true_error_deg") is not None),
                  key=lambda c: c["stamp_s"])
    pre = [c["true_error_deg"] for c in caps if c["stamp_s"] < push_s]
    thr = max(floor_deg, 2.0 * float(np.median(pre))) if pre else floor_deg
    post = [c for c in caps if c["stamp_s"] >= push_s]
    peak = max((c["true_error_deg"] for c in post if c["stamp_s"] <= push_s + window_s), default=None)
    rec = None
    for i, c in enumerate(post):
        nxt = post[i + 1] if i + 1 < len(post) else None
        if c["true_error_deg"] <= thr and (nxt is None or nxt["true_error_deg"] <= thr):
            rec = 0.0 if i == 0 else float(c["stamp_s"] - push_s)
            break
    return {"recovery_s": rec, "peak_deg": peak, "threshold_deg": thr, "captures_after": len(post)}


def recovery_time(t_s, dist_m, push_s: float, *, target_W=None, threshold_m: float = 0.03, margin_m: float = 0.01,
                  hold_s: float = 0.5, baseline_s: float = 2.0, settle_s: float = 0.2, jump_m: float = 0.01) -> dict:
    """How long after a push the pointing is back on its target.

    Args:
        t_s: (T,) sample times, seconds, increasing.
        dist_m: (T,) distance between the true inspection-axis hit and the window's target point, metres: NaN where
            there is no target (ignored), +inf where there is a target but the axis meets nothing (off target).
        push_s: when the push starts.
        target_W: (T, 3) the target points, W; when given, the ``settle_s`` after each change of target (a jump
            over ``jump_m``: the sweep moving to its next window) are ignored, so that the sweep's own window
            switches are not taken for the push's effect.
        threshold_m, margin_m: back means below max(threshold_m, pre-push median + margin_m).
        hold_s: and staying there for this long.
        baseline_s: the pre-push window for the median.

    Returns:
        ``{"recovery_s", "peak_m", "threshold_m", "baseline_m", "off_target_samples"}``: recovery_s is None when
        it never recovers (or the trace ends within hold_s), 0.0 when it never left; peak_m is the largest finite
        distance until recovery (or the end).
    """
    t = np.asarray(t_s, dtype=float)
    d = np.asarray(dist_m, dtype=float)
    if t.shape != d.shape or t.ndim != 1:
        raise InputError(f"t_s and dist_m must be (T,) arrays of one length, got {t.shape} and {d.shape}")
    keep = np.isfinite(t) & ~np.isnan(d)
    if target_W is not None:
        P = np.asarray(target_W, dtype=float).reshape(-1, 3)
        if len(P) != len(t):
            raise InputError(f"target_W must be (T, 3) with T = {len(t)}, got {P.shape}")
        step = np.r_[0.0, np.linalg.norm(np.diff(P, axis=0), axis=1)]
        switch_t = t[np.nan_to_num(step, nan=0.0) > jump_m]
        if switch_t.size:
            since = t[:, None] - switch_t[None, :]
            settling = ((since >= 0) & (since < settle_s)).any(axis=1)
            keep &= ~settling
    t, d = t[keep], d[keep]
    pre = d[(t >= push_s - baseline_s) & (t < push_s) & np.isfinite(d)]
    baseline = float(np.median(pre)) if pre.size else None
    thr = max(threshold_m, baseline + margin_m) if baseline is not None else threshold_m
    after = t >= push_s
    ta, da = t[after], d[after]

    def peak(x):
        x = x[np.isfinite(x)]
        return float(x.max()) if x.size else None

    res = {"recovery_s": None, "peak_m": peak(da), "threshold_m": thr, "baseline_m": baseline,
           "off_target_samples": int(np.isinf(da).sum())}
    if not da.size:
        return res
    above = ~(da < thr)  # +inf (axis off the scene) counts as above
    for i in range(len(ta)):
        if above[i] or (i > 0 and not above[i - 1]):
            continue  # a candidate start is the first sample or one right after a sample above
        end = ta[i] + hold_s
        if ta[-1] < end:
            break  # not enough trace left to see it stay
        if not above[(ta >= ta[i]) & (ta <= end)].any():
            res["recovery_s"] = float(max(ta[i] - push_s, 0.0)) if i > 0 else 0.0
            res["peak_m"] = peak(da[:i + 1])
            return res
    return res


def trace_distance_m(traces: dict) -> tuple[np.ndarray, np.ndarray]:
    """(t (T,), distance (T,) m) between where the true inspection axis meets the scene and the window's target
    point, both in W (both lie on the surface, so this is the in-surface miss for a locally flat surface). NaN
    where there is no target; +inf where there is one but the axis meets nothing."""
    t = np.asarray(traces["t"], dtype=float)
    a = np.asarray(traces["axis_W"], dtype=float).reshape(-1, 3)
    b = np.asarray(traces["target_W"], dtype=float).reshape(-1, 3)
    d = np.linalg.norm(a - b, axis=1)
    has_target = np.isfinite(b).all(axis=1)
    d[has_target & ~np.isfinite(a).all(axis=1)] = np.inf
    d[~has_target] = np.nan
    return t, d


def disturbance_study(opts: StudyOptions) -> StudyResult:
    """The paper's push mid-sweep, with and without feedback: peak deviation and recovery time."""
    name = "disturbance"
    scenes = opts.scenes or ("car",)
    sigma = float(opts.sigmas[0]) if opts.sigmas else 0.0
    jobs = []
    for scene in scenes:
        start = opts.push_start_s if opts.push_start_s is not None else PUSH_START_S.get(scene, 8.0)
        push = (tuple(float(x) for x in opts.push_force_N), "nav", float(start), float(opts.push_duration_s))
        for fb in opts.feedback:
            for seed in range(opts.seeds):
                jobs.append(Job(name, scene, seed, gps_noise_m=sigma, feedback=fb, disturbances=(push,),
                                label=f"push{opts.push_duration_s:g}s", params={"push_start_s": start},
                                **opts.job_kw(name)))
    rows = opts.run(name, jobs)
    study_dir = opts.study_dir(name)
    per_run = []
    missed: dict[str, list[float]] = {}  # scene -> end times of runs that ended before their push
    for r in rows:
        if not r.ok:
            continue
        end_s = float(r.summary.get("sim_time_s") or 0.0)
        if end_s <= r.params["push_start_s"]:  # the run was over before the push: nothing to score
            missed.setdefault(r.scene, []).append(end_s)
            r.params["recovery"] = None
            continue
        if not r.traces_file:
            continue
        with np.load(study_dir / r.traces_file) as z:
            z = dict(z)
        t, dist = trace_distance_m(z)
        rec = recovery_time(t, dist, r.params["push_start_s"], target_W=z["target_W"])
        rec["capture"] = capture_recovery(r.captures, r.params["push_start_s"])
        r.params["recovery"] = rec
        per_run.append((r, rec))
    table = []
    for scene in scenes:
        for fb in opts.feedback:
            sel = [(r, rec) for r, rec in per_run if r.scene == scene and r.feedback == fb]
            recs = [rec["recovery_s"] for _, rec in sel]
            table.append({
                "scene": scene, "feedback": fb, "n": len(sel),
                "peak_deviation_m": _stats(rec["peak_m"] for _, rec in sel)["mean"],
                "recovery_s_mean": _stats(recs)["mean"], "recovery_s_max": max((x for x in recs if x is not None),
                                                                                default=None),
                "not_recovered": sum(x is None for x in recs),
                "threshold_m": _stats(rec["threshold_m"] for _, rec in sel)["mean"],
                "capture_peak_error_deg": _stats(rec["capture"]["peak_deg"] for _, rec in sel)["mean"],
                "capture_recovery_s": _stats(rec["capture"]["recovery_s"] for _, rec in sel)["mean"],
                "capture_not_recovered": sum(rec["capture"]["recovery_s"] is None for _, rec in sel),
                "captured_mean": _stats(r.summary["captured_coverage"] for r, _ in sel)["mean"],
                "collisions": int(sum(r.summary.get("collisions", 0) for r, _ in sel)),
            })
    for t in table:
        t["push_after_end"] = sum(1 for r in rows if r.ok and r.scene == t["scene"] and r.feedback == t["feedback"]
                                  and r.params.get("recovery", 0) is None)
    verdicts = []
    for scene in scenes:
        on = next((t for t in table if t["scene"] == scene and t["feedback"]), None)
        off = next((t for t in table if t["scene"] == scene and not t["feedback"]), None)
        starts = sorted({r.params["push_start_s"] for r in rows if r.scene == scene})
        if on and off and (not on["n"] or not off["n"]) and missed.get(scene):
            ends = missed[scene]
            why = (f"the push at {', '.join(f'{s:g}' for s in starts)} s came after {len(ends)} run(s) had ended "
                   f"(at {min(ends):.1f}-{max(ends):.1f} s sim): no push happened to recover from; set "
                   f"--push-start below {min(ends):.1f}")
            for what in ("feedback recovers from the push", "captures back on target sooner with feedback"):
                verdicts.append({"name": f"{scene}: {what}", "goal": "a push during the sweep", "value": None,
                                 "met": None, "no_data": why})
            continue
        if on and off:
            a, b = on["recovery_s_mean"], off["recovery_s_mean"]
            met = None
            if on["n"] and off["n"] and on["not_recovered"] + off["not_recovered"] < on["n"] + off["n"]:
                # Not recovering at all counts as the slowest.
                met = (on["not_recovered"] < off["not_recovered"]) or (
                    on["not_recovered"] == off["not_recovered"] and a is not None and b is not None and a <= b)
            verdicts.append({"name": f"{scene}: feedback recovers from the push", "goal":
                             "recovery with feedback no slower than open loop", "value": f"{a} s vs {b} s",
                             "met": met})
            ca, cb = on["capture_recovery_s"], off["capture_recovery_s"]
            cmet = None
            if on["n"] and off["n"]:
                cmet = (on["capture_not_recovered"] < off["capture_not_recovered"]) or (
                    on["capture_not_recovered"] == off["capture_not_recovered"] and ca is not None and cb is not None
                    and ca <= cb)
            verdicts.append({"name": f"{scene}: captures back on target sooner with feedback",
                             "goal": "capture recovery with feedback no slower than open loop",
                             "value": f"{ca} s vs {cb} s (peak {on['capture_peak_error_deg']} vs "
                                      f"{off['capture_peak_error_deg']} deg)", "met": cmet})
    notes = [f"push: {list(opts.push_force_N)} N in N for {opts.push_duration_s:g} s from "
             f"{', '.join(str(opts.push_start_s if opts.push_start_s is not None else PUSH_START_S.get(s, 8.0)) for s in scenes)} s"
             " (the paper's 4 ms push moves the simulated drone only about 5 cm; see --push-duration)",
             "recovery: axis-to-target distance (W, m) below max(3 cm, pre-push median + 1 cm) for 0.5 s, ignoring "
             "the 0.2 s after each switch to the next window; the axis missing the scene counts as off target",
             "capture recovery: the true pointing error of the captures after the push back below max(0.2 deg, 2x the "
             "pre-push median) for two captures in a row (what the inspection images see; the trace distance above "
             "also counts the gimbal's slews between windows)"]
    result = StudyResult(name, _base_params(opts, scenes=scenes, gps_noise_m=sigma, push_force_N=opts.push_force_N,
                                            push_duration_s=opts.push_duration_s, push_start_s=opts.push_start_s),
                         rows, table, verdicts, {}, notes)
    return finish_study(result, study_dir)


# --- pointing -------------------------------------------------------------------------------------------------
def pointing_study(opts: StudyOptions) -> StudyResult:
    """The paper's angular error per window and scene: estimated, measured by registration, and true."""
    name = "pointing"
    scenes = opts.scenes or ("tree", "car", "trap")
    sigma = float(opts.sigmas[0]) if opts.sigmas else 0.0
    jobs = [Job(name, scene, seed, gps_noise_m=sigma, feedback=True, **opts.job_kw(name))
            for scene in scenes for seed in range(opts.seeds)]
    rows = opts.run(name, jobs)
    table = [dict(scene=scene, **_pointing_row([r for r in rows if r.ok and r.scene == scene]))
             for scene in scenes]
    verdicts = [{"name": f"registration accuracy ({t['scene']})", "goal": "median <= 0.3 nav px",
                 "value": t["registration_error_median_px"],
                 "met": None if t["registration_error_median_px"] is None else t["registration_error_median_px"] <= 0.3}
                for t in table if t["scene"] in ("tree", "car")]
    result = StudyResult(name, _base_params(opts, scenes=scenes, gps_noise_m=sigma, seeds=opts.seeds), rows, table,
                         verdicts, {}, [
                             "est: the paper's metric on the estimated footprint (what the model predicts); "
                             "measured: on the footprint found by cross-camera registration (automatic, no hand "
                             "annotation); true: the true inspection axis against the window's surface point",
                             "registration error: measured footprint centre against the true one, navigation px; "
                             "'wrong' counts measurements more than 1 px off"])
    return finish_study(result, opts.study_dir(name))


def _pointing_row(rows: list[RunRow]) -> dict:
    caps = [c for r in rows for c in r.captures]

    def vals(key):
        return [c[key] for c in caps if c.get(key) is not None]

    def mean(key):
        v = vals(key)
        return float(np.mean(v)) if v else None

    reg = vals("registration_error_px")
    tried = [c for c in caps if c.get("registered") is not None]
    return {
        "captures": len(caps), "windows": len({c["task"] for c in caps}), "runs": len(rows),
        "est_error_mean_deg": mean("est_error_deg"),
        "measured_error_mean_deg": mean("measured_error_deg"),
        "true_error_mean_deg": mean("true_error_deg"),
        "true_error_max_deg": max(vals("true_error_deg"), default=None),
        "registered_share": (sum(bool(c["registered"]) for c in tried) / len(tried)) if tried else None,
        "registration_error_median_px": float(np.median(reg)) if reg else None,
        "registration_error_p95_px": float(np.percentile(reg, 95)) if reg else None,
        "registration_wrong": int(sum(v > 1.0 for v in reg)),
    }


#: The paper's observed drift of the gimbal's zero reference between power cycles, as (pan, tilt) degrees.
PAPER_ZERO_OFFSET_DEG = (1.3, -1.0)
#: The paper's 10x zoom relative to its 55 mm lens (about 36 deg HFOV): about 3.7 deg.
PAPER_ZOOM_HFOV_DEG = 3.7


def _merged(base: dict, top: dict) -> dict:
    """``top`` over ``base``, nested mappings merged key by key."""
    out = dict(base)
    for k, v in top.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _bias_offset_zoom(extra: dict) -> tuple[tuple, float]:
    """The bias study's injected zero offset (pan, tilt degrees) and zoomed HFOV (degrees) from its options
    ``extra`` (the paper's by default)."""
    offset = tuple(extra.get("zero_offset_deg", PAPER_ZERO_OFFSET_DEG))
    return offset, float(extra.get("zoom_hfov_deg", PAPER_ZOOM_HFOV_DEG))


def _bias_variants(offset: tuple, zoom: float, skip_zoom: bool) -> list[tuple[str, dict, dict]]:
    """The bias study's variants (label, run fields, pipeline overrides) for its zero offset and zoomed HFOV
    (:func:`_bias_offset_zoom`); ``skip_zoom`` (``--no-zoom``) drops the zoomed ones."""
    refine_on, refine_off = {"refine": {"enabled": True}}, {"refine": {"enabled": False}}
    variants = [
        ("unbiased", {}, refine_off),
        ("biased", {"zero_offset_deg": offset}, refine_off),
        ("biased+refine", {"zero_offset_deg": offset}, refine_on),
    ]
    if zoom and not skip_zoom:
        variants += [
            (f"zoom{zoom:g}-unbiased", {"ins_hfov_deg": zoom}, refine_off),
            (f"zoom{zoom:g}-biased", {"ins_hfov_deg": zoom, "zero_offset_deg": offset}, refine_off),
            (f"zoom{zoom:g}-biased+refine@12", {"ins_hfov_deg": zoom, "zero_offset_deg": offset,
                                                "register_hfov_deg": 12.0}, refine_on),
        ]
    return variants


def bias_variant_labels(extra: dict) -> list[str]:
    """The labels ``--variants`` may name, with the bias study's options ``extra`` (``--no-zoom`` drops the
    zoomed ones)."""
    return [label for label, _, _ in _bias_variants(*_bias_offset_zoom(extra), extra.get("skip_zoom", False))]


def bias_study(opts: StudyOptions) -> StudyResult:
    """Online zero-offset refinement: an injected 1.3/-1.0 deg drift, with and without refinement, at the rig's
    12 deg and, registering at 12 deg first, at the paper's 10x zoom (3.7 deg); against the unbiased run."""
    name = "bias"
    scenes = opts.scenes or ("tree", "car")
    sigma = float(opts.sigmas[0]) if opts.sigmas else 0.0
    offset, zoom = _bias_offset_zoom(opts.extra)
    variants = _bias_variants(offset, zoom, opts.extra.get("skip_zoom", False))
    wanted = opts.extra.get("variants")
    if wanted:
        variants = [v for v in variants if v[0] in wanted]
    kw = opts.job_kw(name)
    base = kw.pop("pipeline", {})
    jobs = [Job(name, scene, seed, gps_noise_m=sigma, feedback=True, label=label, run=run,
                pipeline=_merged(base, pipe), params={"variant": label}, **kw)
            for scene in scenes for label, run, pipe in variants for seed in range(opts.seeds)]
    rows = opts.run(name, jobs)
    table = []
    for scene in scenes:
        for label, _, _ in variants:
            rs = [r for r in rows if r.ok and r.scene == scene and r.params.get("variant") == label]
            if not rs:
                continue
            caps = [c for r in rs for c in r.captures]
            after5 = [c["true_error_deg"] for r in rs for c in r.captures[5:] if c.get("true_error_deg") is not None]
            est = [r.summary["zero_offset"].get("estimated_deg") for r in rs]
            est = [e for e in est if e]
            table.append({
                "scene": scene, "variant": label, "runs": len(rs), "captures": len(caps),
                "true_error_mean_deg": _mean([c.get("true_error_deg") for c in caps]),
                "true_error_mean_after5_deg": float(np.mean(after5)) if after5 else None,
                "measured_error_mean_deg": _mean([c.get("measured_error_deg") for c in caps]),
                "footprint_coverage": _mean([r.summary["footprint_coverage"] for r in rs]),
                "captured_coverage": _mean([r.summary["captured_coverage"] for r in rs]),
                "est_pan_deg": _mean([e["pan_deg"] for e in est]), "est_tilt_deg": _mean([e["tilt_deg"] for e in est]),
            })
    verdicts = []
    for scene in scenes:
        by = {t["variant"]: t for t in table if t["scene"] == scene}
        if "biased+refine" in by:
            v = by["biased+refine"]["true_error_mean_after5_deg"]
            verdicts.append({"name": f"refined pointing error after 5 windows ({scene})", "goal": "<= 0.15 deg",
                             "value": v, "met": None if v is None else v <= 0.15})
        if "biased+refine" in by and "unbiased" in by:
            a, b = by["biased+refine"]["footprint_coverage"], by["unbiased"]["footprint_coverage"]
            verdicts.append({"name": f"footprint coverage restored ({scene})", "goal": "within 1 point of unbiased",
                             "value": None if a is None or b is None else round(a - b, 5),
                             "met": None if a is None or b is None else a >= b - 0.01})
    result = StudyResult(name, _base_params(opts, scenes=scenes, gps_noise_m=sigma, seeds=opts.seeds,
                                            zero_offset_deg=list(offset), zoom_hfov_deg=zoom), rows, table,
                         verdicts, {}, [
                             "biased: the gimbal's zero reference drifted by zero_offset_deg since calibration; "
                             "refine: the online estimator corrects it from cross-camera registration",
                             f"zoom{zoom:g}: the inspection camera at {zoom:g} deg HFOV; '+refine@12' registers and "
                             "estimates at 12 deg first, then zooms in (scores count the zoomed inspection only)",
                             "coverage at overlap 0 (the default partition)"])
    return finish_study(result, opts.study_dir(name))


def _mean(values) -> float | None:
    v = [float(x) for x in values if x is not None and np.isfinite(x)]
    return float(np.mean(v)) if v else None


register_study("noise", noise_study)
register_study("disturbance", disturbance_study)
register_study("pointing", pointing_study)
register_study("bias", bias_study)


def evaluate(study: str | list[str], opts: StudyOptions) -> list[StudyResult]:
    """Run one study, several, or ``"all"`` registered ones, in order; returns their results."""
    _load_plugins()
    names = list(STUDIES) if study == "all" else ([study] if isinstance(study, str) else list(study))
    unknown = [n for n in names if n not in STUDIES]
    if unknown:
        raise ConfigError(f"study: unknown {', '.join(unknown)}; expected one of {', '.join(STUDIES)} or 'all'")
    return [STUDIES[n](opts) for n in names]
