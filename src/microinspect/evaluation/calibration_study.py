"""The calibration study: a user's calibration done inside the simulator, and what its error costs.

The procedure, as a user does it (docs/calibration.md):

1. **Samples.** For each of K placements the marker (default DICT_4X4_50 id 23, 0.185 m, white quiet zone, on a
   post: :mod:`microinspect.sim.scenes.calibration_target`) stands 2.3-3 m from the navigation camera (near and far
   placements alternating), where the simulation rig's 120 deg navigation camera sees it at 11-15 px and the 12 deg
   inspection camera sees it whole. Placements spread across the navigation view (centre, then the four quadrants at
   +-25 deg azimuth and +-10 deg elevation, jittered by the seed), the print turned to face the drone. Each
   placement is a new :class:`~microinspect.sim.env.SimEnv` on a scene with the marker moved (the simplest way: an
   env builds in a fraction of a second). The drone hovers at its start (GPS noise 0). For J orientations the gimbal
   is commanded body-relative to the pan/tilt that centres the marker through the simulator's TRUE model, plus
   offsets of a few degrees that move the marker around the inspection view, varying both pan and tilt (the mounting
   is observable only then). The env steps until the reported gimbal angles hold still, then the navigation RGB
   frame and ``render_inspection()`` (the same physics state) are written as PNGs and the gimbal's REPORTED attitude
   (GIMBAL_DEVICE_ATTITUDE_STATUS: horizon-relative pitch/roll, heading-relative yaw) with the vehicle's ATTITUDE
   roll/pitch go into ``samples.csv`` (the folder format's horizon-relative columns).
2. **Tool.** ``nav.yaml`` / ``ins.yaml`` (the simulator's intrinsics, ROS camera_info) are written and
   :func:`microinspect.calibration.tool.run_calibration` runs on the folder once per method.
3. **Against truth.** Each estimate is compared with ``env.true_model()`` (zero-offsets folded, as the tool
   folds them): rotation error of ``G_R_N`` (degrees), translation error of ``G_t_N`` (millimetres), the tool's
   reprojection RMS, and the static pointing error: for points across the navigation view at 2-4 m, the angle
   between the true inspection axis and the point when the gimbal is aimed with the estimate.
4. **Sweeps** (optional, minutes each): one inspection run (:func:`microinspect.sim.session.run_inspection`,
   no noise) flown with the default method's estimate and one with the true model, on the same simulator
   (non-idealities included): captured coverage and true pointing error side by side; ``sweep_methods`` adds a
   sweep per further method (what a worse calibration costs).

Variant: ``gimbal={"zero_offset_deg": (1.3, 0.0, -1.0)}`` (any :class:`~microinspect.sim.config.GimbalConfig`
fields) gives the gimbal a boot zero-offset; the samples record what the gimbal reports, so the offset is
estimated (folded into ``G_T_N`` and the mounting) and the refinement's value shows against ``paper``/``joint``.

    from microinspect.evaluation.calibration_study import run_calibration_study
    res = run_calibration_study("out/calib", seed=0, placements=5, orientations=4, sweeps=False)
    res["rows"]        # one row per method: rot_err_deg, trans_err_mm, nav_rms_px, ins_rms_px, ...
    res["sweep_rows"]  # calibration "true" / "estimated": captured_coverage, true_error_mean_deg, ...
    res["verdicts"]    # [{name, passed, detail}]

Files written under ``out_dir``: ``samples/`` (the folder the tool reads: PNGs, samples.csv, nav.yaml,
ins.yaml, truth.yaml), ``calib_<method>.yaml``, ``calibration_rows.csv``, ``sweep_rows.csv``,
``calibration_study.json``, and ``sweep_true/``, ``sweep_estimated/`` (and ``sweep_estimated_<method>/``) run folders.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from microinspect.errors import CalibrationError, InputError
from microinspect.interfaces.values import deg_or_none, json_text


def _deg(x) -> float | None:
    return deg_or_none(x, 5)

#: The tool's methods, the default first.
STUDY_METHODS = ("auto", "joint-mounting", "joint", "paper", "opencv-handeye")

#: Placement directions (azimuth right-positive, elevation up-positive, degrees) from the navigation camera.
_DIRECTIONS_DEG = ((0.0, 0.0), (25.0, 10.0), (-25.0, 10.0), (25.0, -10.0), (-25.0, -10.0),
                   (12.0, 0.0), (-12.0, 0.0), (0.0, 8.0))
#: Gimbal offsets (pan, tilt) about the marker-centring orientation, as fractions of the largest offset that keeps
#: the whole marker in the inspection view at the placement's distance; both axes vary within a placement.
_OFFSETS = ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (0.0, 0.0), (0.0, 1.0), (1.0, 0.0),
            (-1.0, 0.0))

#: Verdict bounds for the default method (auto) on noiseless renders.
ROT_BOUND_DEG = 0.25
TRANS_BOUND_MM = 25.0
POINT_BOUND_DEG = 0.1
#: How much the mean true pointing error of a sweep flown with the estimate may exceed the true model's.
SWEEP_POINT_MARGIN_DEG = 0.05


def _rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def static_pointing_error_deg(est, true, rng: np.random.Generator, n: int = 60) -> tuple[float, float]:
    """Mean and max angle (degrees) by which the true inspection axis misses points aimed at with ``est``.

    Points: ``n`` navigation pixels drawn uniformly in the central 80 % of the view at depths 2-4 m (the
    paper's working range). The gimbal is solved with the estimate; the true model then says where that
    point lands in the inspection image, and the angle from the principal point is the error.
    """
    from microinspect.geometry.pointing import point_at
    from microinspect.geometry.transforms import gimbal_rotation

    K = true.K_nav
    uv = np.column_stack([rng.uniform(0.1, 0.9, n) * K.width, rng.uniform(0.1, 0.9, n) * K.height])
    depth = rng.uniform(2.0, 4.0, n)
    Ki = true.K_ins
    errs = []
    for k in range(n):
        ang = point_at(est, uv[k], float(depth[k]))
        uv_I = np.asarray(true.nav_to_ins(uv[k][None], np.array([depth[k]]), gimbal_rotation(ang.pan_rad,
                                                                                                 ang.tilt_rad)))
        uv_I = uv_I.reshape(-1, 2)[0]
        dx, dy = (uv_I[0] - Ki.cx) / Ki.fx, (uv_I[1] - Ki.cy) / Ki.fy
        errs.append(math.degrees(math.atan(math.hypot(dx, dy))))
    e = np.array(errs)
    return float(e.mean()), float(e.max())


def settle_gimbal(env, command, *, tol_deg: float = 0.002, min_steps: int = 3, max_steps: int = 40):
    """Step with ``command`` until the reported gimbal angles change less than ``tol_deg`` between steps."""
    prev = None
    obs = None
    for k in range(max_steps):
        obs = env.step(command)
        g = obs.gimbal
        cur = np.degrees([g.yaw_rad, g.pitch_rad, g.roll_rad])
        if prev is not None and k + 1 >= min_steps and np.max(np.abs(cur - prev)) < tol_deg and obs.nav is not None:
            return obs
        prev = cur
    return obs


def collect_samples(folder, *, rng: np.random.Generator, target=None, placements: int = 5,
                    orientations: int = 4, distance_m=(2.3, 3.0), gimbal: dict | None = None,
                    height_m: float = 1.5) -> dict:
    """Steps 1-2 of the procedure: render the sample folder; returns the truth and what was written.

    Returns:
        {"folder": Path, "true_model": KinematicModel, "samples": int, "placements": [W_T_M as 4x4 lists],
        "nav_info": Path, "ins_info": Path}
    """
    import cv2

    from microinspect.calibration.targets import MarkerTarget
    from microinspect.geometry.transforms import rot_z
    from microinspect.io.calibration_file import file_from_model, save_calibration
    from microinspect.io.camera_info import save_camera_info
    from microinspect.sim.config import SimConfig
    from microinspect.sim.env import SimEnv
    from microinspect.sim.gimbal import GimbalCommand
    from microinspect.sim.scenes.calibration_target import (
        calibration_scene,
        marker_pose_facing,
    )
    from microinspect.sim.world import RigGeometry

    target = MarkerTarget() if target is None else target
    if not isinstance(target, MarkerTarget):
        raise InputError(f"target: the simulated study renders a MarkerTarget, got {type(target).__name__}")
    if not 1 <= placements <= len(_DIRECTIONS_DEG):
        raise InputError(f"placements: expected 1..{len(_DIRECTIONS_DEG)}, got {placements}")
    if not 1 <= orientations <= len(_OFFSETS):
        raise InputError(f"orientations: expected 1..{len(_OFFSETS)}, got {orientations}")
    if placements * orientations < 3:
        raise InputError("placements x orientations: the tool needs at least 3 samples")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cfg = SimConfig.build(step_s=0.2, nav_rate_hz=5.0, gps_noise_m=0.0, gimbal=dict(gimbal or {}))
    start = np.array([0.0, 0.0, height_m])
    # The navigation camera's centre in W at the start (yaw 0: FRD body x = W x, y = -W y, z = -W z).
    W_R_B = rot_z(0.0) @ np.diag([1.0, -1.0, -1.0])
    p_N_W = start + W_R_B @ RigGeometry().B_t_N
    rows = []
    poses = []
    true_model = None
    for k in range(placements):
        az, el = _DIRECTIONS_DEG[k]
        az = math.radians(az + rng.uniform(-3.0, 3.0))
        el = math.radians(el + rng.uniform(-2.0, 2.0))
        # Near and far placements alternate: the navigation camera's 12-15 px view of the marker gives its
        # depth only to a few millimetres, so the rotation/translation trade-off of G_T_N (a sideways shift looks
        # like a turn at one distance) is resolved by distance variety, not by more samples at one distance.
        lo, hi = distance_m
        frac = 0.5 if placements == 1 else (k % 2) * 0.8 + 0.1
        dist = lo + (hi - lo) * float(np.clip(frac + rng.uniform(-0.1, 0.1), 0.0, 1.0))
        # Azimuth positive to the right is towards -y in W for a drone facing +x.
        d_W = np.array([math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), math.sin(el)])
        centre = p_N_W + dist * d_W
        W_T_M = marker_pose_facing(centre, p_N_W)
        poses.append(W_T_M.matrix.tolist())
        env = SimEnv(cfg, scene=calibration_scene(W_T_M, target=target, start_position_W=start))
        try:
            env.reset()
            true_model = env.true_model()
            if k == 0:
                save_camera_info(env.K_nav, folder / "nav.yaml", "nav")
                save_camera_info(env.K_ins, folder / "ins.yaml", "ins")
            aim = env.pointing_angles(centre)
            # Largest offsets that keep the printed marker (quiet zone included) inside the inspection view, with
            # a 30 % margin: half the field of view minus half the marker's angular size, per axis.
            Ki = env.K_ins
            half_marker = math.atan(0.5 * target.side_m * 8.0 / 6.0 / dist)
            pan_max = 0.7 * (math.atan(0.5 * Ki.width / Ki.fx) - half_marker)
            tilt_max = 0.7 * (math.atan(0.5 * Ki.height / Ki.fy) - half_marker)
            if tilt_max <= 0:
                raise InputError(f"distance {dist:.2f} m: the marker does not fit the inspection view; move it further")
            for j in range(orientations):
                fp, ft = _OFFSETS[j]
                dp = math.degrees(pan_max) * float(np.clip(fp + rng.uniform(-0.1, 0.1), -1, 1))
                dt = math.degrees(tilt_max) * float(np.clip(ft + rng.uniform(-0.1, 0.1), -1, 1))
                cmd = GimbalCommand.body(aim.yaw_rad + math.radians(dp), aim.pitch_rad + math.radians(dt))
                obs = settle_gimbal(env, cmd)
                if obs.nav is None:
                    raise CalibrationError(f"placement {k}, orientation {j}: no navigation frame after settling")
                ins = env.render_inspection()
                nav_name, ins_name = f"nav_p{k}_o{j}.png", f"ins_p{k}_o{j}.png"
                cv2.imwrite(str(folder / nav_name), cv2.cvtColor(obs.nav.rgb, cv2.COLOR_RGB2BGR))
                cv2.imwrite(str(folder / ins_name), cv2.cvtColor(ins, cv2.COLOR_RGB2BGR))
                g, a = obs.gimbal, obs.attitude
                rows.append([nav_name, ins_name, k, f"{math.degrees(g.yaw_rad):.6f}",
                             f"{math.degrees(g.pitch_rad):.6f}", f"{math.degrees(g.roll_rad):.6f}",
                             f"{math.degrees(a.roll_rad):.6f}", f"{math.degrees(a.pitch_rad):.6f}",
                             f"{100.0 * k + obs.t_s:.3f}"])
        finally:
            env.close()
    with open(folder / "samples.csv", "w", newline="") as f:
        f.write("# rendered by microinspect.evaluation.calibration_study: reported gimbal attitude "
                "(horizon-relative) and vehicle attitude\n")
        w = csv.writer(f)
        w.writerow(["nav_image", "ins_image", "placement", "pan_deg", "tilt_deg", "roll_deg",
                    "vehicle_roll_deg", "vehicle_pitch_deg", "stamp"])
        w.writerows(rows)
    save_calibration(file_from_model(true_model, "simulator-truth"), folder / "truth.yaml", force=True)
    return {"folder": folder, "true_model": true_model, "samples": len(rows), "placements": poses,
            "nav_info": folder / "nav.yaml", "ins_info": folder / "ins.yaml"}


def compare_models(est, true) -> dict:
    """Rotation error of ``G_R_N`` (deg), translation error of ``G_t_N`` (mm) and its components, and the
    mounting rotation error (deg) of an estimate against the truth."""
    dt = (est.G_T_N.t - true.G_T_N.t) * 1000.0
    return {
        "rot_err_deg": _rotation_error_deg(est.G_T_N.R, true.G_T_N.R),
        "trans_err_mm": float(np.linalg.norm(dt)),
        "trans_err_xyz_mm": [float(v) for v in dt],
        "mount_rot_err_deg": _rotation_error_deg(est.C_T_Gt.R, true.C_T_Gt.R),
    }


def run_calibration_study(out_dir, *, seed: int = 0, target: str = "marker", placements: int = 5,
                          orientations: int = 4, scene: str = "car", methods=STUDY_METHODS,
                          gimbal: dict | None = None, sweeps: bool = True, max_time_s: float = 240.0,
                          sweep_methods=(), progress=None) -> dict:
    """Run the whole study (see the module docstring) and write its CSV/JSON under ``out_dir``.

    Args:
        out_dir: output folder (created).
        seed: seed of the placement and orientation jitter and of the sweeps.
        target: "marker" (the paper's; a ChArUco board cannot be read by the simulation rig's navigation
            camera at a distance where it fits the inspection view, docs/calibration.md).
        placements, orientations: K and J of the protocol.
        scene: the sweep scene ("car", "tree" or "trap").
        methods: the tool's methods to compare; the first one's estimate flies the sweep.
        gimbal: GimbalConfig fields for the simulator (e.g. ``{"zero_offset_deg": (1.3, 0.0, -1.0)}``), used
            for the samples and both sweeps.
        sweeps: fly the two sweeps (minutes); False for the calibration part alone.
        max_time_s: simulated-time limit of each sweep.
        sweep_methods: further methods whose estimates also fly a sweep (rows "estimated (<method>)"), to show
            what a worse calibration costs.
        progress: optional callable(str) told what is happening.

    Returns:
        {"name": "calibration", "params": {...}, "rows": [per method], "sweep_rows": [true, estimated],
        "verdicts": [{name, passed, detail}], "files": {...}}
    """
    from microinspect.calibration.tool import run_calibration

    if target != "marker":
        raise InputError(f"target: only 'marker' is supported by the simulated study, got {target!r} "
                         "(the rig's navigation camera cannot read a ChArUco board's small markers)")
    methods = tuple(methods)
    if not methods:
        raise InputError("methods: expected at least one calibration method")
    say = progress or (lambda s: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    say(f"rendering {placements} x {orientations} samples")
    col = collect_samples(out / "samples", rng=rng, placements=placements, orientations=orientations,
                          gimbal=gimbal)
    true = col["true_model"]
    rows, models = [], {}
    for method in methods:
        say(f"calibrating: {method}")
        try:
            tool = run_calibration(col["folder"], col["nav_info"], col["ins_info"], None,
                                   output=out / f"calib_{method}.yaml", method=method, force=True)
        except CalibrationError as e:  # one method failing is a result, not the end of the study
            rows.append({"method": method, "error": str(e), "rot_err_deg": None, "trans_err_mm": None,
                         "nav_rms_px": None, "ins_rms_px": None})
            continue
        models[method] = tool.model
        cmp = compare_models(tool.model, true)
        pm, px = static_pointing_error_deg(tool.model, true, np.random.default_rng(seed + 1))
        rows.append({"method": method, "rot_err_deg": round(cmp["rot_err_deg"], 5),
                     "trans_err_mm": round(cmp["trans_err_mm"], 3),
                     "trans_err_xyz_mm": [round(v, 3) for v in cmp["trans_err_xyz_mm"]],
                     "mount_rot_err_deg": round(cmp["mount_rot_err_deg"], 5),
                     "nav_rms_px": round(float(tool.result.rms_px["nav"]), 4),
                     "ins_rms_px": round(float(tool.result.rms_px["ins"]), 4),
                     "pointing_err_mean_deg": round(pm, 5), "pointing_err_max_deg": round(px, 5),
                     "samples_used": len(tool.result.used), "samples_rejected": len(tool.result.rejected),
                     # what the tool says of itself: the model it chose and its predicted pointing sigma
                     "model": (tool.result.selection or {}).get("chosen", method),
                     "pointing_sigma_deg": (tool.result.uncertainty or {}).get("pointing_sigma_deg")})
    verdicts = []
    main = next((r for r in rows if r["method"] == methods[0]), None)
    if main is not None and main.get("rot_err_deg") is not None:
        verdicts.append({"name": f"{methods[0]} G_T_N rotation within {ROT_BOUND_DEG} deg",
                         "passed": main["rot_err_deg"] <= ROT_BOUND_DEG, "detail": f"{main['rot_err_deg']:.4f} deg"})
        verdicts.append({"name": f"{methods[0]} G_T_N translation within {TRANS_BOUND_MM} mm",
                         "passed": main["trans_err_mm"] <= TRANS_BOUND_MM,
                         "detail": f"{main['trans_err_mm']:.2f} mm"})
        verdicts.append({"name": f"{methods[0]} static pointing error within {POINT_BOUND_DEG} deg",
                         "passed": main["pointing_err_mean_deg"] <= POINT_BOUND_DEG,
                         "detail": f"mean {main['pointing_err_mean_deg']:.4f} deg"})
    else:
        verdicts.append({"name": f"{methods[0]} calibration succeeded", "passed": False,
                         "detail": main.get("error", "not run") if main else "not run"})
    sweep_rows = []
    sweep_captures: dict = {}
    if sweeps and methods[0] in models:
        from microinspect.sim.session import RunSpec, run_inspection

        sim_extra = {"gimbal": dict(gimbal)} if gimbal else {}
        flights = [("true", None, None), ("estimated", methods[0], models[methods[0]])]
        flights += [(f"estimated ({m})", m, models[m]) for m in sweep_methods if m != methods[0] and m in models]
        for label, method, model in flights:
            say(f"sweep on {scene} with the {label} calibration")
            spec = RunSpec(scene=scene, gps_noise_m=0.0, seed=seed, calibration=model, max_time_s=max_time_s,
                           sim=sim_extra)
            run = run_inspection(spec, out / ("sweep_" + label.replace(" (", "_").rstrip(")")))
            s = run.summary
            captures = [{"task": int(rec.task), "est_error_deg": _deg(rec.est_error_rad),
                         "true_error_deg": _deg(tr.true_error_rad), "sharp": bool(tr.sharp)}
                        for rec, tr in zip(run.captures, run.truth)]
            sweep_captures[label] = (s, captures)
            sweep_rows.append({"calibration": label, "method": method,
                               "scene": scene, "captured_coverage": s["captured_coverage"],
                               "footprint_coverage": s["footprint_coverage"],
                               "true_error_mean_deg": s["true_error_mean_deg"],
                               "true_error_max_deg": s["true_error_max_deg"], "captures": s["captures"],
                               "finished": s["finished"], "collisions": s["collisions"]})
        t, e = sweep_rows[:2]
        verdicts.append({"name": "estimated calibration captures within 2 points of the true one",
                         "passed": e["captured_coverage"] >= t["captured_coverage"] - 0.02,
                         "detail": f"{e['captured_coverage']:.3f} vs {t['captured_coverage']:.3f}"})
        et, ee = t["true_error_mean_deg"], e["true_error_mean_deg"]
        verdicts.append({"name": f"estimated calibration's true pointing error within {SWEEP_POINT_MARGIN_DEG} deg "
                                 "of the true one's",
                         "passed": et is not None and ee is not None and ee <= et + SWEEP_POINT_MARGIN_DEG,
                         "detail": f"{ee} vs {et} deg (mean over captures)"})
    result = {
        "name": "calibration",
        "params": {"seed": seed, "target": target, "placements": placements, "orientations": orientations,
                   "scene": scene, "methods": list(methods), "gimbal": gimbal or {}, "sweeps": sweeps,
                   "sweep_methods": list(sweep_methods),
                   "samples": col["samples"], "marker_poses_W": col["placements"]},
        "truth": {"G_T_N": true.G_T_N.matrix.tolist(), "C_T_Gt": true.C_T_Gt.matrix.tolist()},
        "rows": rows, "sweep_rows": sweep_rows, "verdicts": verdicts,
        "files": {"samples": str(col["folder"]), "json": str(out / "calibration_study.json")},
    }
    _write_csv(out / "calibration_rows.csv", rows)
    if sweep_rows:
        _write_csv(out / "sweep_rows.csv", sweep_rows)
    (out / "calibration_study.json").write_text(json_text(result, indent=2))
    # Not in the JSON (the run folders hold them): the sweeps' summaries and per-capture errors for reports.
    result["sweep_runs"] = sweep_captures
    return result



def _write_csv(path: Path, rows: list[dict]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def table_lines(result: dict) -> list[str]:
    """The study's tables as text lines (for CLIs and reports)."""
    lines = [f"{'method':16s} {'rot deg':>9s} {'trans mm':>9s} {'nav px':>7s} {'ins px':>7s} {'point deg':>9s}"]
    for r in result["rows"]:
        if r.get("rot_err_deg") is None:
            lines.append(f"{r['method']:16s} failed: {r.get('error', '')}")
            continue
        lines.append(f"{r['method']:16s} {r['rot_err_deg']:9.4f} {r['trans_err_mm']:9.2f} {r['nav_rms_px']:7.3f} "
                     f"{r['ins_rms_px']:7.3f} {r['pointing_err_mean_deg']:9.4f}")
    for s in result["sweep_rows"]:
        err = s["true_error_mean_deg"]
        lines.append(f"sweep {s['calibration']:10s} captured {s['captured_coverage']:.3f} footprint "
                     f"{s['footprint_coverage']:.3f} true error {'-' if err is None else f'{err:.3f}'} deg")
    for v in result["verdicts"]:
        lines.append(f"{'PASS' if v['passed'] else 'FAIL'}  {v['name']}: {v['detail']}")
    return lines


# --- the evaluation suite's entry -------------------------------------------------------------------------------
def calibration_study(opts):
    """``microinspect evaluate --study calibration``: :func:`run_calibration_study` as a registered study.

    Reads from ``opts``: ``scenes`` (the sweep scene is the first, default car), ``max_time_s``, ``progress``;
    from ``opts.extra``: ``seed`` (0), ``placements`` (5), ``orientations`` (4), ``methods``, ``gimbal``
    (GimbalConfig fields), ``sweeps`` (True), ``sweep_methods`` (()). Returns a
    :class:`~microinspect.evaluation.results.StudyResult`
    whose table holds one row per method (method, rot_err_deg, trans_err_mm, nav_rms_px, ins_rms_px, ...) and
    one per sweep (calibration "true" / "estimated", captured_coverage, true_error_mean_deg, ...), and whose
    rows are the two sweep runs.
    """
    from microinspect.evaluation.results import RunRow, StudyResult
    from microinspect.evaluation.studies import _base_params, finish_study

    NOTE = ("samples, calibration files and sweep run folders are under this folder; the true G_T_N folds the "
            "gimbal's zero-offsets as the tool does")
    name = "calibration"
    ex = dict(opts.extra or {})
    scene = (opts.scenes or ("car",))[0]
    seed = int(ex.get("seed", 0))
    study_dir = opts.study_dir(name)
    kw = {"max_time_s": float(opts.max_time_s)} if opts.max_time_s is not None else {}
    res = run_calibration_study(
        study_dir, seed=seed, placements=int(ex.get("placements", 5)), orientations=int(ex.get("orientations", 4)),
        scene=scene, methods=tuple(ex.get("methods", STUDY_METHODS)), gimbal=ex.get("gimbal"),
        sweeps=bool(ex.get("sweeps", True)), sweep_methods=tuple(ex.get("sweep_methods", ())),
        progress=(print if opts.progress else None), **kw)
    rows = []
    for label, (summary, captures) in res["sweep_runs"].items():
        rows.append(RunRow(key=f"{name}/{scene}/{label}/seed{seed}", study=name, scene=scene, seed=seed,
                           gps_noise_m=0.0, feedback=True, params={"calibration": label}, summary=summary,
                           captures=captures))
    verdicts = [{"name": v["name"], "goal": v["name"], "value": v["detail"], "met": bool(v["passed"])}
                for v in res["verdicts"]]
    params = _base_params(opts, **res["params"])
    params["truth"] = res["truth"]
    result = StudyResult(name, params, rows=rows, table=res["rows"] + res["sweep_rows"], verdicts=verdicts,
                         notes=[NOTE])
    return finish_study(result, study_dir)


try:  # register with the evaluation suite when it is there (it imports this module on demand)
    from microinspect.evaluation.studies import register_study
except ImportError:  # pragma: no cover - the suite is optional for the study itself
    pass
else:
    register_study("calibration", calibration_study)
