"""``microinspect bench report``: the report's accuracy against the simulator's truth, and its build time.

For each scene (default: tree, the ``make demo`` run: 39 captures at 12 deg), one simulated inspection is run
and written; then:

* **mosaic registration error**: each capture's principal point in the mosaic against where its true ray met the
  surface (projected into the partition's navigation view with its true pose and scaled to mosaic pixels =
  inspection resolution). Where the principal point looks past the surface's edge (the car's ends: the ray meets
  the background metres behind, and the parallax between the two cameras puts that point 150 px away from any
  surface point) the capture is measured at the nearest of a 9 x 9 grid of its pixels whose true ray meets the
  surface ("off axis"); one that sees no surface is not measured. Reported for the placement alone (model +
  plane + registration + tracked shift) and after the pairwise refinement, as the median and 95th percentile;
  also per capture the median over its grid points on the surface (the "footprint": how its whole frame lies,
  curvature and tilt included), and the error of the relative placement of each pair the refinement tied (what a
  seam shows). Goal: median <= 1 inspection px. The error after the refinement is also split
  (:func:`placement_parts`, a second table): what the whole mosaic shares (the median error vector over the
  captures: a shift no pair can see) against what is left per capture, and the placement's two parts, the
  capture's footprint in its own navigation frame (the kinematic model's prediction or the registration) and the
  link from that frame to the partition's (the navigation images matched, or the tracked shift), each against
  the navigation camera's true pose at the capture.
* **finding localisation error**: each finding's metric position (partition N) against the nearest true
  micro-target centre (the scene's, moved into N with the partition's camera pose, recovered from the trace's
  exact 3D-2D pairs by PnP), for findings within 30 mm of one; findings farther are counted as unmatched (the
  detector's false detections). Also split into the part across the navigation ray (on the surface) and along
  it (the range: the window's navigation depth sets it, and a trunk's curvature within a window biases it).
* **coverage at resolution** with the scene's default budget (6 px across its smallest micro-target).
* with ``--days``: **change detection** between day 0 and day 1 (:mod:`microinspect.sim.days`): day 1 is flown
  with ``--plan-from`` the day-0 run, the two are compared, and the change claims scored against the truth
  (precision, recall; goal >= 0.9 each).
* **build time** of the whole report (mosaic, tiles, findings, map, page) for the run folder, timed again after
  the run so that it is the report alone.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import click
import cv2
import numpy as np

from microinspect.interfaces.values import json_text

GOAL_MOSAIC_PX = 1.0
GOAL_CHANGE = 0.9
MATCH_MM = 30.0


@dataclass(frozen=True)
class ReportBenchRow:
    scene: str
    captures: int
    placed: int
    mosaic_err_placement_median_px: float
    mosaic_err_placement_p95_px: float
    mosaic_err_median_px: float
    mosaic_err_p95_px: float
    footprint_err_median_px: float
    footprint_err_p95_px: float
    measured: int
    measured_off_axis: int
    pair_err_median_px: float
    pair_err_p95_px: float
    pairs: int
    common_err_px: float
    residual_err_median_px: float
    own_err_median_px: float
    link_err_median_px: float
    untied: int
    findings: int
    findings_matched: int
    targets_present: int
    targets_located: int
    loc_err_median_mm: float
    loc_err_p95_mm: float
    loc_err_surface_median_mm: float
    loc_err_range_median_mm: float
    coverage_at_resolution: float
    budget_mm: float
    build_s: float


class _Grab:
    """A recorder that keeps the simulator's scene and, per capture, where a grid of its inspection pixels truly
    meets the scene (ground truth only): the measure of the mosaic (:func:`surface_truth`)."""

    def __init__(self):
        self.scene = None
        self.env = None
        self.executor = None
        self.W_T_N0 = None  # the true navigation pose at the first partition (frame P)
        self.hits: dict[tuple[float, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.navs: dict = {}  # the true navigation pose at each capture (the frame it was taken in)

    def bind(self, ctx):
        self.env, self.executor = ctx.env, ctx.executor
        self.scene = ctx.env.scene

    def __call__(self, step, obs):
        if self.W_T_N0 is None and self.executor is not None and self.executor.partitions >= 1:
            self.W_T_N0 = self.env.ground_truth(segmentation=False).W_T_N
        for rec in step.captures:
            self.hits[_capture_key(rec.stamp_s, rec.task)] = surface_truth(self.env)
            self.navs[_capture_key(rec.stamp_s, rec.task)] = self.env.ground_truth(segmentation=False).W_T_N


def _capture_key(stamp_s: float, task: int) -> tuple[float, int]:
    return round(float(stamp_s), 6), int(task)


#: The grid of inspection pixels whose true ray hits measure a capture's placement (odd: its middle is the
#: principal point).
TRUTH_GRID = 9
#: How far in front of the target surface a part may stand and still count as drawn on it, metres.
SURFACE_LAYER_M = 0.03


def surface_truth(env, grid: int = TRUTH_GRID) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where a ``grid`` x ``grid`` lattice of inspection pixels (corners to corners) truly meets the scene now:
    (uv_I (G, 2), hit_W (G, 3) NaN where no hit, on_surface (G,) bool: the hit is on the target surface, a
    micro-target on it, or a part within :data:`SURFACE_LAYER_M` in front of it). A capture whose principal point looks past the surface's edge (the car's ends) is
    measured where it does see the surface, never at the background behind (its parallax between the cameras
    is no error of the mosaic)."""
    from microinspect.sim.render import import_mujoco

    mj = import_mujoco()
    K = env.K_ins
    W_T_I = env.ground_truth(segmentation=False).W_T_I
    gu, gv = np.meshgrid(np.linspace(0, K.width - 1, grid), np.linspace(0, K.height - 1, grid))
    uv = np.column_stack([gu.ravel(), gv.ravel()])
    d_I = np.column_stack([(uv[:, 0] - K.cx) / K.fx, (uv[:, 1] - K.cy) / K.fy, np.ones(len(uv))])
    d_W = d_I @ W_T_I.R.T
    d_W /= np.linalg.norm(d_W, axis=1, keepdims=True)
    w = env.world
    o = np.ascontiguousarray(W_T_I.t, dtype=np.float64)
    groups = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # the scene's groups, never the drone
    gid = np.zeros(1, dtype=np.int32)
    hit = np.full((len(uv), 3), np.nan)
    on = np.zeros(len(uv), bool)
    def target(g: int) -> bool:
        return g >= 0 and bool(w.target_geom[g] or w.micro_index[g] >= 0)

    for k, d in enumerate(d_W):
        d = np.ascontiguousarray(d)
        dist = mj.mj_ray(w.model, w.data, o, d, groups, 1, -1, gid)
        if dist < 0:
            continue
        hit[k] = o + dist * d
        on[k] = target(int(gid[0]))
        # A thin part lying on the surface (a window pane, a door seam, a handle, a wheel arch: not the target
        # geoms, but drawn where the surface is) counts as the surface when the target lies just behind it.
        p = hit[k]
        for _ in range(3):
            if on[k]:
                break
            p = p + 1e-4 * d
            more = mj.mj_ray(w.model, w.data, p, d, groups, 1, -1, gid)
            if more < 0 or np.linalg.norm(p + more * d - hit[k]) > SURFACE_LAYER_M:
                break
            p = p + more * d
            on[k] = target(int(gid[0]))
    return uv, hit, on


def placement_errors(layout, hits: dict, W_T_N0, K_nav) -> tuple[np.ndarray, np.ndarray, int]:
    """Each placed capture's error against the truth, mosaic pixels: at its principal point where that looks at
    the surface, else at the surface point of the truth grid nearest it (K, 2: placed minus true), NaN where no
    grid point meets the surface; and the median over its grid points on the surface (K,) (how its whole footprint lies). Also how
    many were measured off their principal point."""
    N_T_W = W_T_N0.inverse()
    centre, foot, moved = [], [], 0
    for p in layout.placed:
        h = hits.get(_capture_key(p.capture.stamp_s, p.capture.task))
        if h is None or not h[2].any():
            centre.append(np.full(2, np.nan))
            foot.append(np.nan)
            continue
        uv, hit_W, on = h
        true_M = layout.nav_to_mosaic(K_nav.project(N_T_W.apply(hit_W[on])))
        v = p.to_mosaic(uv[on]) - true_M
        mid = len(uv) // 2
        k = int(np.argmin(np.linalg.norm(uv[on] - uv[mid], axis=1)))
        moved += int(not on[mid])
        centre.append(v[k])
        foot.append(float(np.median(np.linalg.norm(v, axis=1))))
    return np.array(centre).reshape(-1, 2), np.array(foot), moved


def placement_parts(layout, hits: dict, navs: dict, W_T_N0, K_nav) -> tuple[np.ndarray, np.ndarray]:
    """Each placed capture's placement error (before the refinement; at the point :func:`placement_errors`
    measures) in its two parts, mosaic pixels (K, 2 each, NaN where not measured; they add up to that error):
    *own*, where the placement draws the point in the capture's own navigation frame (the model's prediction or
    the registration, through the window's plane) minus where the true ray lies in that frame; *link*, the
    shift the placement took from that frame to P (``PlacedCapture.link_nav``) minus the true one at the point
    (``navs``: the true navigation pose at each capture, keyed as ``hits``)."""
    N0_T_W = W_T_N0.inverse()
    own = np.full((len(layout.placed), 2), np.nan)
    link = np.full((len(layout.placed), 2), np.nan)
    for k, p in enumerate(layout.placed):
        key = _capture_key(p.capture.stamp_s, p.capture.task)
        h, W_T_N = hits.get(key), navs.get(key)
        if h is None or W_T_N is None or not h[2].any():
            continue
        uv, hit_W, on = h
        mid = len(uv) // 2
        g = np.flatnonzero(on)[int(np.argmin(np.linalg.norm(uv[on] - uv[mid], axis=1)))]
        true_N = K_nav.project(W_T_N.inverse().apply(hit_W[g]))
        true_P = K_nav.project(N0_T_W.apply(hit_W[g]))
        placed_P = cv2.perspectiveTransform(uv[g].reshape(1, 1, 2).astype(float), p.P_H_I)[0, 0]
        shift = np.asarray(p.link_nav, float)
        own[k] = layout.scale * (placed_P - shift - true_N)
        link[k] = layout.scale * (shift - (true_P - true_N))
    return own, link


def _N_T_W(traces: dict, K_nav) -> tuple[np.ndarray, np.ndarray]:
    P = np.array(traces["axis_W"], float)
    uv = np.array(traces["axis_uv0"], float)
    ok = np.isfinite(P).all(axis=1) & np.isfinite(uv).all(axis=1) & (np.array(traces["partition"]) == 0)
    _, rvec, tvec = cv2.solvePnP(P[ok], uv[ok], K_nav.K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def _spec(scene: str, seed: int, scene_seed: int, **kw):
    from microinspect.sim.session import RunSpec

    return RunSpec(scene=scene, seed=seed, sim={"scene_seed": scene_seed}, **kw)


def bench_scene(scene: str, out_dir, seed: int = 0, scene_seed: int = 0) -> ReportBenchRow:
    from microinspect.report import build_report, load_run_folder
    from microinspect.report.mosaic import layout_mosaic
    from microinspect.sim.session import run_inspection

    grab = _Grab()
    run_inspection(_spec(scene, seed, scene_seed), out_dir, record=grab)
    t0 = time.perf_counter()
    rep = build_report(out_dir)
    build_s = time.perf_counter() - t0
    run = load_run_folder(out_dir)
    tr = run.traces

    def by_truth(layout):
        return placement_errors(layout, grab.hits, grab.W_T_N0, run.model.K_nav)

    v0, f0, _ = by_truth(layout_mosaic(run, refine=False))
    layout = layout_mosaic(run)
    v1, f1, off_axis = by_truth(layout)
    e0, e1 = (np.linalg.norm(v, axis=1) for v in (v0, v1))
    pairs = sorted({(i, j) for i, j, _, _ in layout.pairs})
    rel = np.array([np.linalg.norm(v1[j] - v1[i]) for i, j in pairs])
    own, link = placement_parts(layout, grab.hits, grab.navs, grab.W_T_N0, run.model.K_nav)
    ok = np.isfinite(v1).all(axis=1)
    common = np.median(v1[ok], axis=0) if ok.any() else np.full(2, np.nan)
    # Findings against the true micro-targets, in the partition's N.
    R, tv = _N_T_W(tr, run.model.K_nav)
    targets_N = np.array([R @ m.position_W + tv for m in grab.scene.micro_targets]).reshape(-1, 3)
    doc = json.loads((rep.folder / "report.json").read_text())
    errs, along, across, located = [], [], [], set()
    for f in doc["findings"]:
        p = np.array(f["p_N_m"])
        d = 1000 * np.linalg.norm(targets_N - p, axis=1)
        k = int(np.argmin(d)) if len(d) else -1
        if k >= 0 and d[k] <= MATCH_MM:
            errs.append(d[k])
            located.add(k)
            # Split along the navigation ray (the range the window's depth sets) and across it (on the surface).
            ray = targets_N[k] / np.linalg.norm(targets_N[k])
            e = 1000 * (p - targets_N[k])
            along.append(abs(float(e @ ray)))
            across.append(float(np.linalg.norm(e - (e @ ray) * ray)))
    errs = np.array(errs)

    def q(a, p):
        a = np.asarray(a, float)
        a = a[np.isfinite(a)]
        return round(float(np.percentile(a, p)), 3) if len(a) else float("nan")

    return ReportBenchRow(
        scene=scene, captures=rep.captures, placed=rep.placed,
        mosaic_err_placement_median_px=q(e0, 50), mosaic_err_placement_p95_px=q(e0, 95),
        mosaic_err_median_px=q(e1, 50), mosaic_err_p95_px=q(e1, 95),
        footprint_err_median_px=q(f1, 50), footprint_err_p95_px=q(f1, 95),
        measured=int(np.isfinite(e1).sum()), measured_off_axis=off_axis,
        pair_err_median_px=q(rel, 50), pair_err_p95_px=q(rel, 95), pairs=len(pairs),
        common_err_px=round(float(np.linalg.norm(common)), 3),
        residual_err_median_px=q(np.linalg.norm(v1 - common, axis=1), 50),
        own_err_median_px=q(np.linalg.norm(own, axis=1), 50), link_err_median_px=q(np.linalg.norm(link, axis=1), 50),
        untied=sum(p.tied == 0 for p in layout.placed),
        findings=rep.findings, findings_matched=len(errs), targets_present=len(targets_N),
        targets_located=len(located), loc_err_median_mm=q(errs, 50), loc_err_p95_mm=q(errs, 95),
        loc_err_surface_median_mm=q(np.array(across), 50), loc_err_range_median_mm=q(np.array(along), 50),
        coverage_at_resolution=round(rep.coverage_at_resolution, 4), budget_mm=round(rep.budget_mm, 4),
        build_s=round(build_s, 2))


@dataclass(frozen=True)
class DaysBenchRow:
    scene: str
    plan: str
    windows_refound: int
    alignment: str
    alignment_score: float
    persisting: int
    gone: int
    new: int
    unchanged: int
    unseen: int
    claims: int
    claims_right: int
    true_changes: int
    changes_caught: int
    precision: float | None
    recall: float | None
    compare_s: float


def bench_days(scene: str, day0_dir, out_dir, seed: int = 0, scene_seed: int = 0) -> DaysBenchRow:
    """Day 1 of ``scene`` flown with ``--plan-from`` the day-0 run folder, then compared with it against the
    simulator's truth (:mod:`microinspect.report.compare_truth`)."""
    import re

    from microinspect.report.compare import compare_runs
    from microinspect.sim.session import run_inspection

    out = Path(out_dir)
    day1 = out / f"{scene}-day1"
    res = run_inspection(_spec(scene, seed, scene_seed, day=1, plan_from=str(day0_dir)), day1)
    ev = next((e for e in res.events if e.kind in ("plan_from", "plan_from_failed")), None)
    m = re.match(r"(\d+)/\d+ windows", ev.message) if ev is not None and ev.kind == "plan_from" else None
    t0 = time.perf_counter()
    c = compare_runs(day0_dir, day1, out / f"{scene}-compare")
    compare_s = time.perf_counter() - t0
    how = json.loads((out / f"{scene}-compare" / "compare.json").read_text())["alignment"]
    t = c.truth or {}
    return DaysBenchRow(scene=scene, plan="none" if ev is None else ev.kind, windows_refound=int(m.group(1)) if m else 0,
                        alignment=how, alignment_score=round(c.score, 4), persisting=len(c.persisting),
                        gone=len(c.gone), new=len(c.new), unchanged=len(c.unchanged_a) + len(c.unchanged_b),
                        unseen=len(c.unseen_a) + len(c.unseen_b), claims=t.get("claims", 0),
                        claims_right=t.get("claims_right", 0), true_changes=t.get("true_changes", 0),
                        changes_caught=t.get("changes_caught", 0), precision=t.get("precision"),
                        recall=t.get("recall"), compare_s=round(compare_s, 2))


def _print_days(rows: list[DaysBenchRow]) -> None:
    def f(v):
        return "-" if v is None else f"{v:.3f}"

    hdr = (f"{'scene':6} | {'plan (windows)':>20} | {'persist':>7} {'gone':>4} {'new':>4} {'same':>4} {'unseen':>6} | "
           f"{'claims right/all':>16} | {'changes caught/all':>18} | {'precision':>9} {'recall':>6} | {'compare s':>9}")
    click.echo(hdr)
    click.echo("-" * len(hdr))
    for r in rows:
        click.echo(f"{r.scene:6} | {r.plan + f' ({r.windows_refound})':>20} | {r.persisting:>7} {r.gone:>4} "
                   f"{r.new:>4} {r.unchanged:>4} {r.unseen:>6} | {r.claims_right:>7} / {r.claims:<6} | "
                   f"{r.changes_caught:>8} / {r.true_changes:<7} | {f(r.precision):>9} {f(r.recall):>6} | "
                   f"{r.compare_s:>9.2f}")
    for r in rows:
        click.echo(f"  {r.scene}: aligned by {r.alignment} (score {r.alignment_score:.2f})")
    click.echo(f"goal: change detection precision and recall >= {GOAL_CHANGE} each, day 0 vs day 1")
    click.echo(json_text({"bench": "report-days", "goal": GOAL_CHANGE, "rows": [asdict(r) for r in rows]}))


def _prepare_folders(out: Path, names: list[str], days: bool, force: bool) -> None:
    """Before the first scene flies: the run folders this bench writes under ``out`` (one per scene, with
    ``days`` its day-1 run too) made empty, or one line saying why not (an earlier bench's folder without
    ``--force``; ``out`` itself a run folder). The comparisons' folders are ``compare``'s own to replace."""
    from microinspect.errors import InputError
    from microinspect.io.run_folder import prepare_out_dir

    if (out / "summary.json").is_file():
        raise InputError(f"--out {out} is a run folder; give a folder to hold the bench's run folders "
                         f"(e.g. runs/bench-report)")
    folders = [out / s for s in names] + ([out / f"{s}-day1" for s in names] if days else [])
    used = [f for f in folders if f.is_dir() and any(f.iterdir())]
    if used and not force:
        raise InputError(f"--out {out} already holds {', '.join(f.name for f in used)} (an earlier bench?); "
                         f"choose a new folder, or pass --force to empty them first")
    for f in folders:
        prepare_out_dir(f, force=force)


@click.command()
@click.option("--scenes", default="tree", show_default=True, help="Comma-separated scenes (tree, car, trap).")
@click.option("--seed", type=int, default=0, show_default=True, help="noise seed")
@click.option("--scene-seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="seed of the scenes' layout (another tree, car or trap of the same kind)")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="runs/bench-report", show_default=True,
              help="Where the run folders go (one per scene).")
@click.option("--days", is_flag=True, help="Also fly day 1 of each scene with --plan-from its day-0 run and "
              "compare the two: change detection precision and recall against the simulator's truth.")
@click.option("--force", is_flag=True, help="Empty the run folders of an earlier bench under --out first.")
def cli(scenes, seed, scene_seed, out_dir, days, force):
    """Mosaic registration error (inspection px) and finding localisation error (mm) against the simulator's
    truth, and the time to build the report; with --days, change detection between day 0 and day 1."""

    from microinspect.sim.scenes import SCENES

    names = [s.strip() for s in scenes.split(",") if s.strip()]
    bad = [s for s in names if s not in SCENES]
    if bad or not names:  # before the first scene flies: a typo in the last one cost the minutes of the others
        raise click.BadParameter(f"unknown scene(s) {', '.join(bad)}; expected some of {', '.join(SCENES)}" if bad
                                 else "give at least one scene, e.g. tree,car,trap", param_hint="--scenes")
    _prepare_folders(Path(out_dir), names, days, force)
    rows = [bench_scene(s, Path(out_dir) / s, seed, scene_seed) for s in names]
    hdr = (f"{'scene':6} {'caps':>4} {'placed':>6} | {'mosaic err px: placement med/p95':>33} | "
           f"{'refined med/p95':>15} | {'footprint med/p95':>17} | {'measured (off axis)':>19} | {'pairs med/p95 (n)':>18} | {'findings matched/all':>20} | "
           f"{'targets located':>15} | {'loc err mm med/p95':>18} | {'on surface / range':>18} | "
           f"{'cov@res (budget)':>16} | {'build s':>7}")
    click.echo(hdr)
    click.echo("-" * len(hdr))
    for r in rows:
        click.echo(f"{r.scene:6} {r.captures:>4} {r.placed:>6} | "
                   f"{r.mosaic_err_placement_median_px:>15.2f} / {r.mosaic_err_placement_p95_px:<15.2f} | "
                   f"{r.mosaic_err_median_px:>6.2f} / {r.mosaic_err_p95_px:<6.2f} | "
                   f"{r.footprint_err_median_px:>7.2f} / {r.footprint_err_p95_px:<7.2f} | "
                   f"{r.measured:>10} ({r.measured_off_axis:>2})     | "
                   f"{r.pair_err_median_px:>5.2f} / {r.pair_err_p95_px:<5.2f} ({r.pairs:>3}) | "
                   f"{r.findings_matched:>9} / {r.findings:<8} | {r.targets_located:>6} / {r.targets_present:<6} | "
                   f"{r.loc_err_median_mm:>7.2f} / {r.loc_err_p95_mm:<8.2f} | "
                   f"{r.loc_err_surface_median_mm:>7.2f} / {r.loc_err_range_median_mm:<8.2f} | "
                   f"{r.coverage_at_resolution:>6.3f} ({r.budget_mm:.2f} mm) | {r.build_s:>7.2f}")
    click.echo(f"goal: mosaic error median <= {GOAL_MOSAIC_PX} inspection px at 12 deg")
    click.echo(f"{'scene':6} | {'refined: common / rest med':>26} | {'placement: own / link med':>25} | {'untied':>6}")
    for r in rows:
        click.echo(f"{r.scene:6} | {r.common_err_px:>12.2f} / {r.residual_err_median_px:<11.2f} | "
                   f"{r.own_err_median_px:>11.2f} / {r.link_err_median_px:<11.2f} | {r.untied:>6}")
    click.echo(json_text({"bench": "report", "goal_mosaic_px": GOAL_MOSAIC_PX, "rows": [asdict(r) for r in rows]}))
    if days:
        _print_days([bench_days(s, Path(out_dir) / s, out_dir, seed, scene_seed) for s in names])
