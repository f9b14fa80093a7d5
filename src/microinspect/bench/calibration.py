"""``microinspect bench calibration``: accuracy of the calibration solvers on synthetic samples with a known truth.

Part 1 (accuracy): the simulation rig's cameras (640x480 at 120 deg, 1280x720 at 12 deg), its G_T_N, 5 target
placements x 4 gimbal orientations at 2-3 m across the navigation view, 0.5 px corner noise, seeded trials, for
the single 0.185 m marker and the ChArUco board (about 0.4 x 0.3 m, partly outside the inspection view). Rotation
(deg) and translation (mm) error of G_T_N against the scenario's identifiable truth, median and 95th percentile,
for the paper's method, the joint refinement without and with mounting terms, and OpenCV's
``calibrateRobotWorldHandEye``. The paper's method is the reference in the same run.

Part 2 (pointing): the same protocol with a 1.3 deg pan and -1.0 deg tilt zero-offset and a 0.5 deg mounting roll
injected. Each calibration then points the gimbal (``solve_pan_tilt`` with its model, commanded angles = reported
angles) at held-out navigation-view targets at 2-6 m; the truth (actual angle = commanded + offset, full model)
decides where the inspection camera really looks. The error is the angle between the true optical axis and the
direction from the camera to the target point.

Part 3 (protocol, issue 18): the fixed protocol of :mod:`microinspect.calibration.protocol` on the real rig (ZED 2
VGA navigation, Sony at 4x) beside the simulation rig: 5 placements x 4 orientations of about +-1 deg, 0.5 px
corner noise, 0.3 deg mounting misalignment with a 1 cm offset, gimbal zero-offsets, one mis-read sample per
trial; G_T_N rotation (deg) and translation (mm) error and the mean pointing error over 50 fresh points at
1.5-6 m, medians over the trials, for every method side by side and for the nested models the default chooses
among (none, the mounting pitch alone, the three mounting rotations, all six terms). The goal: the default's
median pointing error at most 10 % above the best nested model's.

Goals (from the calibration issue) are reported as met or not; nothing here is tuned to meet them.
"""

from __future__ import annotations

import json
import math
import time

import click
import numpy as np

from microinspect.bench import FiniteFloatRange
from microinspect.calibration.joint import calibrate_joint
from microinspect.calibration.protocol import make_trial, pointing_errors_rad
from microinspect.calibration.protocol import rig_cameras as _rig_cameras
from microinspect.calibration.solve import calibrate
from microinspect.calibration.synthetic import make_scenario, observe
from microinspect.calibration.targets import CharucoTarget, MarkerTarget
from microinspect.errors import CalibrationError
from microinspect.geometry.camera import Intrinsics

ACCURACY_METHODS = ("paper", "joint", "joint-mounting", "opencv-handeye")
POINTING_METHODS = ("paper", "joint", "joint-mounting")
GOALS = {  # joint refinement medians (issue 3)
    "marker": {"rot_deg": 0.2, "trans_mm": 10.0},
    "charuco": {"rot_deg": 0.08, "trans_mm": 4.0},
}
POINTING_GOAL_DEG = 0.1  # with mounting terms, ChArUco, median
IMPROVEMENT_GOAL = 10.0


def rig_cameras() -> tuple[Intrinsics, Intrinsics]:
    """The simulation rig's navigation and inspection intrinsics (facts file)."""
    return _rig_cameras("sim")


#: Part 3: the methods side by side, then the nested models the default chooses among (mounting terms free).
PROTOCOL_METHODS = ("auto", "paper", "joint", "joint-mounting", "opencv-handeye")
NESTED = {"joint": (False,) * 6, "joint+pitch": (False, True, False, False, False, False),
          "joint+rotation": (True, True, True, False, False, False), "joint-mounting": (True,) * 6}
PROTOCOL_GOAL_RATIO = 1.10


def run_protocol(trials: int = 12, seed: int = 0, rigs=("real", "sim")) -> dict:
    """Part 3 (see the module docstring); returns the JSON-able summary."""
    out = {"trials": trials, "seed": seed, "protocol": "5 placements x 4 orientations of about +-1 deg, 0.185 m "
           "marker, 0.5 px noise, 0.3 deg mounting + 1 cm offset, zero-offsets, 1 mis-read sample per trial",
           "rigs": {}, "goals": {}}
    for ri, rig in enumerate(rigs):
        names = list(PROTOCOL_METHODS) + [n for n in NESTED if n not in PROTOCOL_METHODS]
        rec = {m: {"rot_deg": [], "trans_mm": [], "point_deg": [], "failed": 0, "seconds": 0.0} for m in names}
        chosen: dict[str, int] = {}
        sig_pred = []
        for trial in range(trials):
            tr = make_trial(np.random.default_rng([seed, 18, ri, trial]), rig)
            sc = tr.scenario
            K_nav, K_ins = sc.truth.K_nav, sc.truth.K_ins
            ident = sc.identifiable_truth()
            for m in names:
                t0 = time.perf_counter()
                try:
                    if m in PROTOCOL_METHODS:
                        res = calibrate(tr.samples, K_nav, K_ins, sc.target, method=m)
                    else:
                        res = calibrate_joint(tr.samples, K_nav, K_ins, sc.target, mounting=NESTED[m])
                except CalibrationError:
                    rec[m]["failed"] += 1
                    continue
                finally:
                    rec[m]["seconds"] += time.perf_counter() - t0
                rec[m]["rot_deg"].append(math.degrees(res.model.G_T_N.angle_to(ident.G_T_N)))
                rec[m]["trans_mm"].append(1000.0 * float(np.linalg.norm(res.model.G_T_N.t - ident.G_T_N.t)))
                rec[m]["point_deg"].append(tr.pointing_error_deg(res.model))
                if m == "auto":
                    chosen[res.selection["chosen"]] = chosen.get(res.selection["chosen"], 0) + 1
                    sig_pred.append(res.uncertainty["predicted_mean_pointing_error_deg"])
        K_nav, K_ins = _rig_cameras(rig)
        out["rigs"][rig] = {
            "cameras": {"nav": [K_nav.width, K_nav.height, round(K_nav.fx, 2)],
                        "ins": [K_ins.width, K_ins.height, round(K_ins.fx, 1)]},
            "methods": {m: {"rot_deg": _stats(r["rot_deg"])["median"], "trans_mm": _stats(r["trans_mm"])["median"],
                            "point_deg": _stats(r["point_deg"])["median"],
                            "point_p95_deg": _stats(r["point_deg"])["p95"], "failed_trials": r["failed"],
                            "ms_per_solve": 1000.0 * r["seconds"] / max(trials, 1)} for m, r in rec.items()},
            "auto_chosen": chosen,
            "auto_predicted_mean_pointing_deg_median": _stats(sig_pred)["median"],
        }
        meth = out["rigs"][rig]["methods"]
        best = min((meth[n]["point_deg"], n) for n in NESTED if meth[n]["point_deg"] is not None)
        a = meth["auto"]["point_deg"]
        out["goals"][f"{rig}/auto_vs_best_nested"] = {"best": best[1], "ratio": None if a is None else a / best[0]}
        out["goals"][f"{rig}/auto_within_10pct_of_best_nested"] = bool(a is not None and
                                                                       a <= PROTOCOL_GOAL_RATIO * best[0])
    return out


def format_protocol(out: dict) -> str:
    rigs = list(out["rigs"])
    head = f"{'method':16s}" + "".join(f" | {rig + ' rig':^30s}" for rig in rigs)
    lines = [f"Fixed protocol (issue 18): {out['trials']} trials, {out['protocol']}; medians", head]
    for rig in rigs:
        c = out["rigs"][rig]["cameras"]
        lines.append(f"  {rig}: navigation {c['nav'][0]}x{c['nav'][1]} fx {c['nav'][2]}, inspection "
                     f"{c['ins'][0]}x{c['ins'][1]} fx {c['ins'][2]}")
    lines.append(f"{'':16s}" + "".join(f" | {'rot deg':>8s} {'t mm':>7s} {'point deg':>9s} {'fail':>3s}"
                                       for _ in rigs))
    for m in out["rigs"][rigs[0]]["methods"]:
        row = f"{m:16s}"
        for rig in rigs:
            r = out["rigs"][rig]["methods"][m]
            row += (f" | {_fmt(r['rot_deg']):>8s} {_fmt(r['trans_mm'], 1):>7s} {_fmt(r['point_deg']):>9s} "
                    f"{r['failed_trials']:>3d}")
        lines.append(row)
    for rig in rigs:
        r = out["rigs"][rig]
        pred = _fmt(r["auto_predicted_mean_pointing_deg_median"])
        lines.append(f"  {rig}: auto chose " + ", ".join(f"{k} x{v}" for k, v in r["auto_chosen"].items())
                     + f"; its predicted mean pointing error (median) {pred} deg")
    for k, v in out["goals"].items():
        if isinstance(v, dict):
            lines.append(f"  {k}: best nested {v['best']}, ratio {_fmt(v['ratio'])}")
        else:
            lines.append(f"  {k}: {'met' if v else 'NOT met'}")
    return "\n".join(lines)


def _targets(rng, K_nav: Intrinsics, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Held-out targets: navigation pixels over the central 80% of the view, depths 2-6 m."""
    uv = np.stack([rng.uniform(0.1, 0.9, n) * (K_nav.width - 1), rng.uniform(0.1, 0.9, n) * (K_nav.height - 1)], 1)
    return uv, rng.uniform(2.0, 6.0, n)


def _stats(values) -> dict[str, float | None]:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"median": None, "p95": None}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}


def run(trials: int = 20, seed: int = 0, noise_px: float = 0.5, pointing_targets: int = 200,
        progress=None) -> dict:
    """Both parts of the benchmark; returns the JSON-able summary. ``progress`` is called with (trials done,
    trials in all) after each trial."""
    K_nav, K_ins = rig_cameras()
    targets = {"marker": MarkerTarget(), "charuco": CharucoTarget()}
    acc = {t: {m: {"rot_deg": [], "trans_mm": [], "rejected": 0, "failed": 0, "seconds": 0.0}
               for m in ACCURACY_METHODS} for t in targets}
    pnt = {t: {m: {"err_deg": [], "failed": 0, "rot_deg": [], "trans_mm": []} for m in POINTING_METHODS}
           for t in targets}
    for ti, (tname, target) in enumerate(targets.items()):
        for trial in range(trials):
            if progress is not None:
                progress(ti * trials + trial, len(targets) * trials)
            # Part 1: ideal truth (the paper's assumptions hold), the rig's G_T_N.
            rng = np.random.default_rng([seed, ti, trial, 1])
            sc = make_scenario(rng, target, K_nav, K_ins)
            samples = observe(sc, rng, noise_px)
            truth_id = sc.identifiable_truth()
            for m in ACCURACY_METHODS:
                rec = acc[tname][m]
                t0 = time.perf_counter()
                try:
                    res = calibrate(samples, K_nav, K_ins, target, method=m)
                except CalibrationError:
                    rec["failed"] += 1
                    continue
                finally:
                    rec["seconds"] += time.perf_counter() - t0
                rec["rot_deg"].append(math.degrees(res.model.G_T_N.angle_to(truth_id.G_T_N)))
                rec["trans_mm"].append(1000.0 * float(np.linalg.norm(res.model.G_T_N.t - truth_id.G_T_N.t)))
                rec["rejected"] += len(res.rejected)
            # Part 2: zero-offsets and a mounting roll; pointing on held-out targets.
            rng = np.random.default_rng([seed, ti, trial, 2])
            sc = make_scenario(rng, target, K_nav, K_ins, pan_offset_deg=1.3, tilt_offset_deg=-1.0,
                               mounting_rotvec_deg=(0.5, 0.0, 0.0))
            samples = observe(sc, rng, noise_px)
            uv, depth = _targets(rng, K_nav, pointing_targets)
            truth_id = sc.identifiable_truth()
            for m in POINTING_METHODS:
                rec = pnt[tname][m]
                try:
                    res = calibrate(samples, K_nav, K_ins, target, method=m)
                except CalibrationError:
                    rec["failed"] += 1
                    continue
                err = pointing_errors_rad(res.model, sc.truth, sc.pan_offset_rad, sc.tilt_offset_rad, uv, depth)
                rec["err_deg"].extend(np.degrees(err).tolist())
                rec["rot_deg"].append(math.degrees(res.model.G_T_N.angle_to(truth_id.G_T_N)))
                rec["trans_mm"].append(1000.0 * float(np.linalg.norm(res.model.G_T_N.t - truth_id.G_T_N.t)))

    out = {"benchmark": "calibration", "trials": trials, "seed": seed, "noise_px": noise_px,
           "protocol": "5 placements x 4 orientations, 2-3 m", "accuracy": {}, "pointing": {}, "goals": {}}
    for tname in targets:
        out["accuracy"][tname] = {}
        for m in ACCURACY_METHODS:
            rec = acc[tname][m]
            out["accuracy"][tname][m] = {
                "rot_deg": _stats(rec["rot_deg"]), "trans_mm": _stats(rec["trans_mm"]),
                "rejected_samples": rec["rejected"], "failed_trials": rec["failed"],
                "ms_per_solve": 1000.0 * rec["seconds"] / max(trials, 1),
            }
        out["pointing"][tname] = {m: {"err_deg": _stats(pnt[tname][m]["err_deg"]),
                                      "G_T_N_rot_deg": _stats(pnt[tname][m]["rot_deg"]),
                                      "G_T_N_trans_mm": _stats(pnt[tname][m]["trans_mm"]),
                                      "failed_trials": pnt[tname][m]["failed"]} for m in POINTING_METHODS}
    # goals
    goals = {}
    for tname, g in GOALS.items():
        a = out["accuracy"][tname]
        for m in ("joint", "joint-mounting"):
            r, t = a[m]["rot_deg"]["median"], a[m]["trans_mm"]["median"]
            pr, pt = a["paper"]["rot_deg"]["median"], a["paper"]["trans_mm"]["median"]
            ok = r is not None and t is not None
            goals[f"{tname}/{m}/median_within"] = bool(ok and r <= g["rot_deg"] and t <= g["trans_mm"])
            ratio_r = pr / r if ok and pr is not None and r > 0 else None
            ratio_t = pt / t if ok and pt is not None and t > 0 else None
            goals[f"{tname}/{m}/vs_paper_rot_x"] = ratio_r
            goals[f"{tname}/{m}/vs_paper_trans_x"] = ratio_t
            goals[f"{tname}/{m}/10x_better_than_paper"] = bool(
                ratio_r is not None and ratio_t is not None and ratio_r >= IMPROVEMENT_GOAL
                and ratio_t >= IMPROVEMENT_GOAL)
    pm = out["pointing"]["charuco"]["joint-mounting"]["err_deg"]["median"]
    goals["charuco/joint-mounting/pointing_median_within_0.1deg"] = bool(pm is not None and pm <= POINTING_GOAL_DEG)
    out["goals"] = goals
    return out


def _fmt(v, digits=3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def format_table(out: dict) -> str:
    lines = [
        f"Calibration accuracy of G_T_N vs the identifiable truth: {out['trials']} trials, {out['protocol']}, "
        f"{out['noise_px']} px corner noise (simulation rig)",
        f"{'target':8s} {'method':15s} {'rot med':>8s} {'rot p95':>8s} {'t med':>8s} {'t p95':>8s} "
        f"{'rejected':>8s} {'failed':>6s} {'ms/solve':>8s}",
        f"{'':8s} {'':15s} {'(deg)':>8s} {'(deg)':>8s} {'(mm)':>8s} {'(mm)':>8s}",
    ]
    for tname, methods in out["accuracy"].items():
        for m, r in methods.items():
            lines.append(
                f"{tname:8s} {m:15s} {_fmt(r['rot_deg']['median']):>8s} {_fmt(r['rot_deg']['p95']):>8s} "
                f"{_fmt(r['trans_mm']['median'], 1):>8s} {_fmt(r['trans_mm']['p95'], 1):>8s} "
                f"{r['rejected_samples']:>8d} {r['failed_trials']:>6d} {r['ms_per_solve']:>8.0f}")
    lines += [
        "",
        "Pointing error with 1.3 deg pan / -1.0 deg tilt zero-offsets and 0.5 deg mounting roll "
        "(held-out targets at 2-6 m)",
        f"{'target':8s} {'method':15s} {'med (deg)':>10s} {'p95 (deg)':>10s} {'failed':>6s}   "
        f"G_T_N error (median): rotation, translation",
    ]
    for tname, methods in out["pointing"].items():
        for m, r in methods.items():
            lines.append(f"{tname:8s} {m:15s} {_fmt(r['err_deg']['median']):>10s} {_fmt(r['err_deg']['p95']):>10s} "
                         f"{r['failed_trials']:>6d}   {_fmt(r['G_T_N_rot_deg']['median'])} deg, "
                         f"{_fmt(r['G_T_N_trans_mm']['median'], 1)} mm")
    lines += ["", "Goals (issue 3):"]
    for k, v in out["goals"].items():
        if isinstance(v, bool):
            lines.append(f"  {k}: {'met' if v else 'NOT met'}")
        else:
            lines.append(f"  {k}: {_fmt(v, 1)}")
    return "\n".join(lines)


@click.command()
@click.option("--trials", default=20, show_default=True, type=click.IntRange(min=1), help="Seeded trials per target.")
@click.option("--seed", default=0, show_default=True, type=int, help="Base seed.")
@click.option("--noise-px", default=0.5, show_default=True, type=FiniteFloatRange(min=0.0),
              help="Corner noise (standard deviation per axis, pixels).")
@click.option("--part", type=click.Choice(["all", "accuracy", "protocol"]), default="all", show_default=True,
              help="accuracy: parts 1-2 (simulation rig); protocol: part 3, the real rig beside the simulation rig.")
@click.option("--protocol-trials", default=12, show_default=True, type=click.IntRange(min=1),
              help="Trials per rig in part 3.")
def cli(trials: int, seed: int, noise_px: float, part: str, protocol_trials: int):
    """Calibration accuracy (paper's method, joint refinement, OpenCV hand-eye), pointing error, and the fixed
    protocol on the real rig beside the simulation rig."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    out = {"benchmark": "calibration"}
    if part in ("all", "accuracy"):
        bar = tqdm(total=None, unit="trial", desc="calibration bench", leave=False, mininterval=0.5)

        def progress(done, total):
            bar.total = total
            bar.update(done - bar.n)

        try:
            out = run(trials=trials, seed=seed, noise_px=noise_px, progress=progress)
        finally:
            bar.close()
        click.echo(format_table(out))
    if part in ("all", "protocol"):
        prot = run_protocol(trials=protocol_trials, seed=seed)
        out["protocol_rigs"] = prot
        if part == "all":
            click.echo("")
        click.echo(format_protocol(prot))
    out["seconds"] = round(time.perf_counter() - t0, 1)
    click.echo(json.dumps(out, sort_keys=False))
