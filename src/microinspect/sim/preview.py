"""A short recorded run to check the world by eye (``microinspect sim``): navigation, depth and segmentation tiles,
inspection captures of a few micro-targets, and a summary."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from microinspect.errors import InputError
from microinspect.sim.config import SimConfig
from microinspect.sim.env import SimEnv
from microinspect.sim.truth import GroundTruth


@dataclass(frozen=True)
class PreviewResult:
    """What :func:`record_preview` wrote.

    Attributes:
        out_dir: the run folder.
        nav_frames: navigation PNGs, in time order.
        inspections: inspection PNGs, one per micro-target visited.
        contact_sheet: the contact sheet PNG.
        calibration: the true calibration file (microinspect-calibration YAML, method "simulator-truth").
        summary: what summary.json holds (estimator spread, wobble, captures with their true pointing errors).
    """

    out_dir: object
    nav_frames: tuple
    inspections: tuple
    contact_sheet: object
    calibration: object
    summary: dict


def _pick_targets(env: SimEnv, gt: GroundTruth, k: int) -> list[int]:
    """Up to ``k`` micro-targets visible (unoccluded, inside the image) in the navigation view, spread out."""
    scene = env.scene
    N_T_W = gt.W_T_N.inverse()
    depth = gt.nav_depth_m
    cands, uvs = [], []
    for i, t in enumerate(scene.micro_targets):
        p_N = N_T_W @ np.asarray(t.position_W)
        if p_N[2] <= 0.2:
            continue
        uv = env.K_nav.project(p_N)
        if not env.K_nav.contains(uv[None, :], margin=20)[0]:
            continue
        u, v = int(round(uv[0])), int(round(uv[1]))
        d = depth[v - 1:v + 2, u - 1:u + 2]
        if not np.any(np.abs(d - p_N[2]) < max(0.05, 3 * t.size_m)):
            continue  # hidden behind something
        cands.append(i)
        uvs.append(uv)
    if not cands:
        return []
    uvs = np.array(uvs)
    chosen = [int(np.argmin(np.linalg.norm(uvs - uvs.mean(axis=0), axis=1)))]
    while len(chosen) < min(k, len(cands)):
        dist = np.min(np.linalg.norm(uvs[:, None, :] - uvs[chosen][None, :, :], axis=2), axis=1)
        chosen.append(int(np.argmax(dist)))
    return [cands[c] for c in chosen]


def _colour_depth(depth_m: np.ndarray, near: float, far: float) -> np.ndarray:
    import cv2

    d = np.asarray(depth_m, dtype=np.float32)
    ok = np.isfinite(d)
    x = np.zeros(d.shape, np.float32)
    x[ok] = (np.log(np.clip(d[ok], near, far)) - np.log(near)) / (np.log(far) - np.log(near))
    img = cv2.applyColorMap((255 * (1 - x)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    img[~ok] = 0
    return img


def _colour_segmentation(env: SimEnv, ids: np.ndarray) -> np.ndarray:
    import cv2

    target, micro = env.masks(ids)
    img = np.zeros(ids.shape + (3,), np.uint8)
    other = (ids >= 0) & ~target & (micro < 0)
    shade = (60 + (ids * 53) % 120).astype(np.uint8)
    img[other] = np.stack([shade[other]] * 3, axis=1)
    img[target] = (40, 190, 60)
    m = (micro >= 0).astype(np.uint8)
    img[cv2.dilate(m, np.ones((5, 5), np.uint8)) > 0] = (255, 40, 40)
    return img


def _tile(img: np.ndarray, label: str, size=(640, 480)) -> np.ndarray:
    import cv2

    W, H = size
    h, w = img.shape[:2]
    s = min(W / w, (H - 24) / h)
    small = cv2.resize(img, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_AREA)
    out = np.full((H, W, 3), 24, np.uint8)
    y0, x0 = 24 + (H - 24 - small.shape[0]) // 2, (W - small.shape[1]) // 2
    out[y0:y0 + small.shape[0], x0:x0 + small.shape[1]] = small
    cv2.putText(out, label, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (235, 235, 235), 1, cv2.LINE_AA)
    return out


def record_preview(config: SimConfig, seconds: float, out_dir, *, n_targets: int = 4, nav_every_s: float = 0.5,
                   scene=None, progress=None, stop=None) -> PreviewResult:
    """Fly ``seconds`` at the stand-off, point the gimbal (with the true model) at a few visible micro-targets in
    turn, and write navigation and inspection PNGs, a contact sheet, the true calibration and a summary.

    Args:
        config: the simulation (scene, GPS noise, gimbal ...).
        seconds: simulated time, > 0.
        out_dir: folder to write (created).
        n_targets: micro-targets to visit (each gets ``seconds / n_targets`` of dwell, at least 0.6 s).
        nav_every_s: save a navigation frame this often.
        scene: a scene object to use instead of ``config.scene``.
        progress: optional callable(t_s, seconds) for a progress bar.
        stop: polled every step; when it returns true the flight ends there and the folder is finished as it
            stands (contact sheet, calibration, summary with ``"finished": false`` and, from a
            :class:`~microinspect.io.run_folder.GracefulStop`, ``"interrupted"``: the signal's name).
    """
    import json
    from pathlib import Path

    import cv2

    from microinspect.io.calibration_file import file_from_model, save_calibration

    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and 0 < seconds <= 600):
        raise InputError(f"seconds: expected 0 < seconds <= 600, got {seconds!r}")
    if not (isinstance(n_targets, int) and 0 <= n_targets <= 12):
        raise InputError(f"n_targets: expected 0..12, got {n_targets!r}")
    if not nav_every_s > 0:
        raise InputError(f"nav_every_s: expected > 0, got {nav_every_s!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = config.model_copy(update={"render": config.render.model_copy(update={"nav": True, "segmentation": True})})
    env = SimEnv(cfg, scene=scene)
    try:
        obs = env.reset()
        gt0 = env.ground_truth()
        first_nav = obs.nav
        n_targets = min(n_targets, max(0, int(seconds / 0.6)))
        targets = _pick_targets(env, gt0, n_targets)
        dwell = seconds / max(len(targets), 1)
        nav_paths, ins_paths, captures, ins_imgs = [], [], [], []
        next_save = 0.0
        t_start = obs.t_s
        k = 0
        while True:
            if obs.nav is not None and obs.t_s >= next_save - 1e-9:
                p = out / f"nav_{len(nav_paths):04d}.png"
                cv2.imwrite(str(p), obs.nav.rgb[..., ::-1])
                nav_paths.append(p)
                next_save += nav_every_s
            stopped = stop is not None and stop()
            if obs.terminated or obs.t_s >= t_start + seconds - 1e-9 or stopped:
                break
            cmd = None
            if targets:
                k = min(int((obs.t_s - t_start) / dwell), len(targets) - 1)
                try:
                    cmd = env.pointing_angles(env.scene.micro_targets[targets[k]].position_W)
                except InputError:
                    cmd = None
            obs = env.step(cmd)
            if progress is not None:
                progress(obs.t_s, seconds)
            end_of_dwell = targets and (obs.t_s - t_start) >= (len(captures) + 1) * dwell - 1e-9
            if end_of_dwell and len(captures) < len(targets):
                i = targets[len(captures)]
                t = env.scene.micro_targets[i]
                img = env.render_inspection()
                gt = env.ground_truth()
                p_I = gt.W_T_I.inverse() @ np.asarray(t.position_W)
                uv_I = env.K_ins.project(p_I)
                err = math.degrees(math.atan2(math.hypot(p_I[0], p_I[1]), p_I[2]))
                p = out / f"ins_{len(captures):02d}_{t.name}.png"
                cv2.imwrite(str(p), img[..., ::-1])
                ins_paths.append(p)
                ins_imgs.append((img, t, uv_I))
                captures.append({"target": t.name, "kind": t.kind, "size_m": t.size_m, "t_s": obs.t_s,
                                 "true_pointing_error_deg": err, "uv_ins": [float(x) for x in uv_I],
                                 "gimbal_rate_rad_s": float(np.linalg.norm(obs.gimbal.angular_velocity_rad_s)),
                                 "file": p.name})
        # The contact sheet.
        tiles = []
        nav_img = first_nav.rgb.copy()
        model = env.true_model()
        for i in targets:
            uv = env.K_nav.project(gt0.W_T_N.inverse() @ np.asarray(env.scene.micro_targets[i].position_W))
            cv2.circle(nav_img, (int(round(uv[0])), int(round(uv[1]))), 6, (255, 0, 255), 1, cv2.LINE_AA)
        tiles.append(_tile(nav_img, f"navigation t=0 s ({len(targets)} targets circled)"))
        near, far = env.scene.depth_range_m if hasattr(env.scene, "depth_range_m") else (0.2, 19.0)
        tiles.append(_tile(_colour_depth(first_nav.depth_m, 0.2, max(far, 1.0)),
                           "depth (log 0.2 m red .. far blue; black: none)"))
        tiles.append(_tile(_colour_segmentation(env, gt0.nav_segmentation),
                           "segmentation (green target, red micro-targets)"))
        tiles.append(_tile(env.render_overview(), f"overview t={obs.t_s:.1f} s"))
        for img, t, uv_I in ins_imgs:
            tiles.append(_tile(img, f"inspection: {t.name} ({t.kind}, {t.size_m * 1000:.1f} mm)"))
            # A 4x crop around the target, so that it is resolved on the sheet.
            u, v = int(round(np.clip(uv_I[0], 80, 1199))), int(round(np.clip(uv_I[1], 60, 659)))
            crop = img[v - 60:v + 60, u - 80:u + 80]
            tiles.append(_tile(cv2.resize(crop, (640, 480), interpolation=cv2.INTER_NEAREST),
                               f"crop 160x120 px around {t.name}"))
        cols = 3
        while len(tiles) % cols:
            tiles.append(np.full_like(tiles[0], 24))
        rows = [np.hstack(tiles[r:r + cols]) for r in range(0, len(tiles), cols)]
        sheet = np.vstack(rows)
        sheet_path = out / "contact_sheet.png"
        cv2.imwrite(str(sheet_path), sheet[..., ::-1])
        # Truth for the pipeline: the calibration file and everything raw.
        doc = file_from_model(model, "simulator-truth", notes=[
            "true geometry of the simulated rig; pan zero-offset folded into G_T_N, tilt zero-offset into C_T_Gt",
            f"scene {env.scene.name}, gimbal mode {env.gimbal_params.mode}",
        ])
        cal_path = save_calibration(doc, out / "calibration.yaml", force=True)
        (out / "true_parameters.json").write_text(json.dumps(env.true_parameters().to_dict(), indent=2))
        summary = {
            "scene": env.scene.name, "seconds": obs.t_s, "seed": env.seed, "gps_noise_m": cfg.gps_noise_m,
            "gimbal_mode": env.gimbal_params.mode, "collision": obs.collision,
            "contacts": [list(c) for c in obs.info.get("contacts", [])],
            "estimator": env.estimator_stats(), "captures": captures,
            "nav_frames": [p.name for p in nav_paths], "contact_sheet": sheet_path.name,
            "finished": not stopped,
            "interrupted": (getattr(stop, "signal_name", None) or "stopped") if stopped else None,
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
        return PreviewResult(out, tuple(nav_paths), tuple(ins_paths), sheet_path, cal_path, summary)
    finally:
        env.close()
