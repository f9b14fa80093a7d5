"""A small synthetic run folder with known truth, to test and demonstrate the report without the simulator.

A textured plane fronto-parallel to the navigation camera at ``depth_m``, cut into a grid of windows; for
each window the gimbal is pointed by the model (:func:`~microinspect.geometry.pointing.point_at`) and the
inspection image is rendered exactly (the plane's homography into a metric texture). Round dark targets of
known size sit on the plane; each capture that sees one carries its box as a detection. One capture can be
marked as refused by the registration, to show its seam. Everything the real writers put in a run folder that
the report reads is written: captures (PNG + JSON), calibration.yaml, summary.json, events.jsonl, overview.png.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from microinspect import __version__
from microinspect.geometry import I_R_C, Intrinsics, KinematicModel, RigidTransform
from microinspect.geometry.pointing import point_at


@dataclass(frozen=True)
class SyntheticRun:
    """What :func:`write_synthetic_run` wrote and the truth behind it.

    Attributes:
        path: the run folder.
        model: the kinematic model (also in calibration.yaml).
        targets_N_m: (T, 3) target centres in N, metres.
        target_mm: their diameter, millimetres.
        centers_uv: (K, 2) where each capture's principal point truly lies in the navigation image.
    """

    path: Path
    model: KinematicModel
    targets_N_m: np.ndarray
    target_mm: float
    centers_uv: np.ndarray


def write_synthetic_run(out_dir, rng: np.random.Generator, *, rows: int = 2, cols: int = 3, depth_m: float = 3.0,
                        ins_size: tuple[int, int] = (320, 180), refused: tuple[int, ...] = (1,),
                        target_mm: float = 12.0, step: float = 0.8, offset_uv: tuple[float, float] = (0.0, 0.0),
                        targets_N_m: np.ndarray | None = None, plan: bool = False) -> SyntheticRun:
    """Write the synthetic run folder (module docstring) and return its truth.

    Args:
        out_dir: the folder to write.
        rng: texture and target placement.
        rows, cols: the window grid; neighbouring captures overlap by ``1 - step`` of a footprint.
        depth_m: the plane's depth, metres.
        ins_size: inspection image (width, height); 12 deg horizontal field of view.
        refused: capture indices whose registration is written as refused.
        target_mm: the targets' diameter.
        offset_uv: the window grid moved by this many navigation pixels over the same textured plane (another
            day's flight that framed the surface differently); the texture stays where it is.
        targets_N_m: (T, 3) the targets to draw instead of the generated ones (their z is the plane's depth).
        plan: also write ``plan/`` (the partition frame: the navigation view of the plane, and its mask).
    """
    from microinspect.io.calibration_file import file_from_model, save_calibration

    out = Path(out_dir)
    (out / "captures").mkdir(parents=True, exist_ok=True)
    K_nav = Intrinsics.from_hfov(640, 480, 120.0)
    K_ins = Intrinsics.from_hfov(ins_size[0], ins_size[1], 12.0)
    G_T_N = RigidTransform(I_R_C.T, [0.10, 0.0, -0.25])
    model = KinematicModel(K_nav, K_ins, G_T_N)
    # Footprint of one capture in nav pixels at the plane (inspection FOV over the nav focal length).
    fw = K_ins.width / K_ins.fx * K_nav.fx
    fh = K_ins.height / K_ins.fy * K_nav.fy
    c0 = np.array([K_nav.cx, K_nav.cy]) - np.array([(cols - 1) * step * fw, (rows - 1) * step * fh]) / 2
    centres = [c0 + np.array([c * step * fw, r * step * fh]) for r in range(rows) for c in range(cols)]
    # The texture: metric, 0.5 mm per texel, over the captures' extent plus a margin.
    mm_px = 0.5
    lo_m = K_nav.backproject(c0 - np.array([2 * fw, 2 * fh]), depth_m)[:2]
    hi_m = K_nav.backproject(centres[-1] + np.array([2 * fw, 2 * fh]), depth_m)[:2]
    size = np.ceil((hi_m - lo_m) * 1000 / mm_px).astype(int)
    noise = rng.random((size[1] // 8 + 2, size[0] // 8 + 2)).astype(np.float32)
    tex = cv2.resize(noise, (size[0], size[1]), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.random((size[1], size[0])).astype(np.float32), (0, 0), 2.0)
    tex = 60 + 120 * tex + 60 * (fine - 0.5) * 4
    if plan:  # texture the navigation camera resolves too (a few navigation pixels across: ~100 texels)
        coarse = rng.random((size[1] // 96 + 2, size[0] // 96 + 2)).astype(np.float32)
        tex = 0.6 * tex + 100 * (cv2.resize(coarse, (size[0], size[1]), interpolation=cv2.INTER_CUBIC) - 0.2)
    tex = np.clip(tex, 0, 255)
    tex = np.dstack([tex * 0.9, tex * 0.75, tex * 0.5]).astype(np.uint8)
    # Targets: between neighbouring captures, so that most are seen twice.
    targets = []
    for k in range(len(centres) - 1):
        if (k + 1) % cols == 0:
            continue
        mid = 0.5 * (centres[k] + centres[k + 1]) + rng.uniform(-0.2, 0.2, 2) * np.array([fw * 0.1, fh])
        targets.append(K_nav.backproject(mid, depth_m))
    targets = np.array(targets).reshape(-1, 3)
    if targets_N_m is not None:
        targets = np.asarray(targets_N_m, float).reshape(-1, 3)
    # Another framing of the same plane: the windows move, the texture and the targets stay.
    centres = [c + np.asarray(offset_uv, float) for c in centres]
    r_px = target_mm / 2 / mm_px
    for p in targets:
        t = (p[:2] - lo_m) * 1000 / mm_px
        cv2.circle(tex, (int(round(t[0] * 16)), int(round(t[1] * 16))), int(round(r_px * 16)), (20, 15, 10), -1,
                   cv2.LINE_AA, 4)

    def tex_H_ins(R):
        # Inspection pixel -> ray -> plane z = depth -> texture pixel, for a 3 x 3 grid; one homography.
        w, h = K_ins.width, K_ins.height
        gu, gv = np.meshgrid([0.0, (w - 1) / 2, w - 1.0], [0.0, (h - 1) / 2, h - 1.0])
        uv = np.column_stack([gu.ravel(), gv.ravel()])
        o, d = model.ins_rays_in_N(uv, R)
        s = (depth_m - o[2]) / d[:, 2]
        P = o + s[:, None] * d
        t = (P[:, :2] - lo_m) * 1000 / mm_px - 0.5 + 0.5  # texel centres at integers
        H, _ = cv2.findHomography(uv, t, 0)
        return H

    true_centres = []
    for k, c in enumerate(centres):
        ang = point_at(model, uv_N=tuple(c), depth_m=depth_m)
        R = ang.rotation()
        H = tex_H_ins(R)
        img = cv2.warpPerspective(tex, np.linalg.inv(H), (K_ins.width, K_ins.height), flags=cv2.INTER_LINEAR)
        cv2.imwrite(str(out / "captures" / f"{k:04d}_w{k:03d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        o, d = model.ins_rays_in_N(np.array([[(K_ins.width - 1) / 2, (K_ins.height - 1) / 2]]), R)
        pc = o + (depth_m - o[2]) / d[0, 2] * d[0]
        centre_uv = K_nav.project(pc[None])[0]
        true_centres.append(centre_uv)
        # Detections: each target whose centre projects inside the frame, with its box.
        dets = []
        Hinv = np.linalg.inv(H)
        for p in targets:
            t = (p[:2] - lo_m) * 1000 / mm_px
            ring = np.array([[t[0] + r_px * np.cos(a), t[1] + r_px * np.sin(a)] for a in np.linspace(0, 2 * np.pi, 16)])
            uv = cv2.perspectiveTransform(ring[None], Hinv)[0]
            x0, y0 = uv.min(axis=0)
            x1, y1 = uv.max(axis=0)
            if x0 >= 0 and y0 >= 0 and x1 < K_ins.width and y1 < K_ins.height:
                dets.append({"bbox": [float(x0), float(y0), float(x1), float(y1)], "score": 0.9, "label": "target"})
        x0, y0 = int(round(c[0] - fw / 2)), int(round(c[1] - fh / 2))
        reg_ok = k not in refused
        doc = {
            "task": k, "sweep": 0, "attempt": 1, "stamp_s": 0.5 * k,
            "window": {"x0": x0, "y0": y0, "x1": x0 + int(round(fw)), "y1": y0 + int(round(fh)),
                       "row": k // cols, "col": k % cols, "occupancy": 1.0},
            # The window centre as the tracker saw it: no motion, so the partition's pixels themselves.
            "center_uv": [(2 * x0 + int(round(fw)) - 1) / 2.0, (2 * y0 + int(round(fh)) - 1) / 2.0],
            "depth_m": depth_m, "depth_I_m": float(np.linalg.norm(pc - o)),
            "reported_G_R_Gt": R.tolist(), "zero_offset_deg": None, "sharp": True, "detections": dets,
            "registration": {"ok": reg_ok, "reason": None if reg_ok else "no measurement: synthetic refusal",
                             "predicted_center_uv": centre_uv.tolist(),
                             "measured_center_uv": centre_uv.tolist() if reg_ok else None,
                             "residual_px": [0.0, 0.0] if reg_ok else None},
            "true_center_uv": centre_uv.tolist(),
        }
        (out / "captures" / f"{k:04d}_w{k:03d}.json").write_text(json.dumps(doc, indent=1))
    save_calibration(file_from_model(model, "synthetic"), out / "calibration.yaml", force=True)
    (out / "summary.json").write_text(json.dumps({"microinspect_version": __version__, "scene": "synthetic",
                                                  "captures": len(centres), "windows_planned": len(centres)}))
    (out / "events.jsonl").write_text(json.dumps({"t": 0.0, "kind": "partition", "message": "synthetic"}) + "\n")
    ov = np.full((240, 320, 3), 90, np.uint8)
    cv2.imwrite(str(out / "overview.png"), ov)
    if plan:
        # The navigation view: the texture box-filtered to about a navigation pixel, then the plane's homography.
        f = depth_m / K_nav.fx * 1000 / mm_px  # texels per navigation pixel
        small = cv2.resize(tex, (max(round(size[0] / f), 2), max(round(size[1] / f), 2)), interpolation=cv2.INTER_AREA)
        sx, sy = small.shape[1] / size[0], small.shape[0] / size[1]
        g = np.array([[u, v] for u in (0.0, K_nav.width - 1.0) for v in (0.0, K_nav.height - 1.0)])
        t = (K_nav.backproject(g, depth_m)[:, :2] - lo_m) * 1000 / mm_px
        ts = np.column_stack([(t[:, 0] + 0.5) * sx - 0.5, (t[:, 1] + 0.5) * sy - 0.5])
        M, _ = cv2.findHomography(g, ts, 0)
        nav = cv2.warpPerspective(small, M, (K_nav.width, K_nav.height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        (out / "plan").mkdir(exist_ok=True)
        cv2.imwrite(str(out / "plan" / "nav.png"), cv2.cvtColor(nav, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / "plan" / "mask.png"), np.full((K_nav.height, K_nav.width), 255, np.uint8))
        from microinspect.pipeline.plan_from import DEPTH_FILE, depth_to_png

        cv2.imwrite(str(out / "plan" / DEPTH_FILE), depth_to_png(np.full((K_nav.height, K_nav.width), depth_m)))
    return SyntheticRun(out, model, targets, target_mm, np.array(true_centres))
