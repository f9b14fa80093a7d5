"""``microinspect demo``: partition a synthetic tree trunk and point the gimbal at every window.

Everything runs on the simulation rig (navigation 640x480, fx 184.75; inspection 1280x720, fx 6089.19), with no
simulator, hardware or files needed: :func:`run_demo` builds the trunk's mask and depth analytically, partitions
it (coverage-complete by default, and the paper's Algorithm 1 for comparison), takes each window's robust depth,
solves pan/tilt with the kinematic model, and draws the navigation view with the windows numbered in visit order.
The click command only formats the :class:`DemoResult`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import I_R_C, KinematicModel
from microinspect.geometry.pointing import solve_pan_tilt
from microinspect.geometry.transforms import RigidTransform
from microinspect.planning.depth import WindowDepth, window_depths
from microinspect.planning.partition import (
    VISIT_ORDERS,
    Window,
    WindowSize,
    gimbal_travel_rad,
    mask_coverage,
    partition_complete,
    partition_fast,
    visit_order,
    window_boxes,
    window_centers_uv,
    window_size,
)
from microinspect.planning.synthetic import SyntheticView, trunk_view

PARTITIONERS = ("complete", "paper")

#: The simulated gimbal's pitch range (original implementation's rig); yaw is unlimited.
SIM_TILT_LIMITS_DEG = (-135.0, 45.0)


def simulation_rig() -> KinematicModel:
    """The simulated rig's cameras and a G_T_N like its calibration's.

    The original simulated rig stores N_T_G with rotation [[0,1,0],[0,0,1],[1,0,0]] (x_N = y_G, y_N = z_G,
    z_N = x_G: the FRD gimbal base re-axed to optical axes, i.e. I_R_C), so G_R_N = I_R_C^T. Its translation
    (0, 0.25, 0.1) m has no documented frame; here the offset is given in G (FRD, metres): the navigation camera
    sits 0.10 m ahead of and 0.25 m above the gimbal's rotation centre, G_t_N = (0.10, 0, -0.25). In N that puts
    the gimbal centre at N_t_G = (0, 0.25, -0.10): 0.25 m below the camera and 0.10 m behind it.
    """
    K_nav = Intrinsics.from_hfov(640, 480, 120.0)
    K_ins = Intrinsics.from_hfov(1280, 720, 12.0)
    G_T_N = RigidTransform(I_R_C.T, [0.10, 0.0, -0.25])
    return KinematicModel(K_nav, K_ins, G_T_N)


@dataclass(frozen=True)
class DemoWindow:
    """One window of the sweep, in visit order.

    Attributes:
        index: position in the visit order (0 = first visited).
        window: the window (navigation pixels).
        depth: its robust depth.
        pan_rad, tilt_rad: the gimbal setpoint (body-relative), None without depth.
        residual_px: distance of the window centre's image from the inspection principal point through f at
            that setpoint, None without depth.
    """

    index: int
    window: Window
    depth: WindowDepth
    pan_rad: float | None
    tilt_rad: float | None
    residual_px: float | None


@dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` computed.

    Attributes:
        description: the synthetic view.
        size: the window size in navigation pixels.
        partitioner, order, overlap, occupancy: the configuration.
        windows: the swept windows in visit order.
        windows_paper, windows_complete: how many windows each variant accepts.
        coverage_paper, coverage_complete: share of mask pixels inside each variant's windows.
        travel_paper_rad, travel_serpentine_rad: total gimbal angle over the swept windows in each order.
        png_path: the drawing of the navigation view.
        elapsed_s: wall time of the computation and drawing.
    """

    description: str
    size: WindowSize
    partitioner: str
    order: str
    overlap: float
    occupancy: float
    windows: tuple[DemoWindow, ...]
    windows_paper: int
    windows_complete: int
    coverage_paper: float
    coverage_complete: float
    travel_paper_rad: float
    travel_serpentine_rad: float
    png_path: Path
    elapsed_s: float


def _pointing(model: KinematicModel, windows: list[Window], view: SyntheticView):
    """Depth and pan/tilt for each window: (WindowDepths, pan (N,), tilt (N,), residual (N,)), NaN without depth."""
    depths = window_depths(view.depth_m, window_boxes(windows), view.mask)
    n = len(windows)
    pan, tilt, res = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    ok = depths.ok
    if np.any(ok):
        sol = solve_pan_tilt(model, window_centers_uv(windows)[ok], depths.depth_m[ok])
        pan[ok], tilt[ok], res[ok] = sol.pan_rad, sol.tilt_rad, sol.residual_px
    return depths, pan, tilt, res


def _travel(pan: np.ndarray, tilt: np.ndarray) -> float:
    ok = np.isfinite(pan) & np.isfinite(tilt)
    return gimbal_travel_rad(np.stack([pan[ok], tilt[ok]], axis=1))


def run_demo(
    out_dir: Path | str,
    *,
    order: str = "serpentine",
    overlap: float = 0.0,
    occupancy: float = 0.5,
    partitioner: str = "complete",
) -> DemoResult:
    """Partition the synthetic trunk, point at every window and draw ``out_dir/demo.png``.

    Args:
        out_dir: folder for the PNG (created if missing).
        order: visit order, ``"serpentine"`` or ``"paper"``.
        overlap, occupancy: Algorithm 1's o and tau.
        partitioner: ``"complete"`` (coverage-complete, the default) or ``"paper"`` (Algorithm 1).

    Raises:
        InputError: on a bad order, partitioner, overlap or occupancy.
    """
    from microinspect.errors import InputError

    if partitioner not in PARTITIONERS:
        raise InputError(f"partitioner: expected one of {', '.join(PARTITIONERS)}, got {partitioner!r}")
    if order not in VISIT_ORDERS:
        raise InputError(f"order: expected one of {', '.join(VISIT_ORDERS)}, got {order!r}")
    t0 = time.perf_counter()
    model = simulation_rig()
    view = trunk_view(model.K_nav)
    size = window_size(model.K_nav, model.K_ins)
    complete = partition_complete(view.mask, size, overlap, occupancy)
    paper = partition_fast(view.mask, size, overlap, occupancy)
    chosen = complete if partitioner == "complete" else paper

    # Pointing does not depend on the order: solve once in the paper's order, then re-order for each travel sum.
    base = visit_order(chosen, "paper")
    depths, pan, tilt, res = _pointing(model, base, view)
    pos = {id(w): i for i, w in enumerate(base)}
    travel = {}
    for name in VISIT_ORDERS:
        idx = np.array([pos[id(w)] for w in visit_order(base, name)], dtype=int)
        travel[name] = _travel(pan[idx], tilt[idx]) if len(idx) else 0.0
    swept = visit_order(base, order)
    rows = []
    for k, win in enumerate(swept):
        i = pos[id(win)]
        has = bool(np.isfinite(pan[i]))
        rows.append(DemoWindow(
            k, win, depths[i], float(pan[i]) if has else None, float(tilt[i]) if has else None,
            float(res[i]) if has else None,
        ))

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png = out / "demo.png"
    cov_paper, cov_complete = mask_coverage(view.mask, paper), mask_coverage(view.mask, complete)
    caption = (f"{partitioner}: {len(chosen)} windows {size.width}x{size.height}px, {order} order | coverage "
               f"complete {100 * cov_complete:.1f}%, paper {100 * cov_paper:.1f}%")
    _draw(png, view, rows, caption)
    return DemoResult(
        view.description, size, partitioner, order, float(overlap), float(occupancy), tuple(rows),
        len(paper), len(complete), cov_paper, cov_complete, travel["paper"], travel["serpentine"], png,
        time.perf_counter() - t0,
    )


def _draw(path: Path, view: SyntheticView, rows: list[DemoWindow], caption: str, scale: int = 2) -> None:
    """The navigation view (depth-shaded surface) with windows numbered in visit order and the visit path."""
    import cv2

    mask, depth = view.mask, view.depth_m
    img = np.full(mask.shape + (3,), 40, dtype=np.uint8)
    if mask.any():
        d = depth[mask]
        lo, hi = float(np.nanmin(d)), float(np.nanmax(d))
        shade = np.zeros(mask.shape, dtype=np.uint8)
        shade[mask] = np.clip(255 * (1 - (d - lo) / max(hi - lo, 1e-6)), 0, 255).astype(np.uint8)
        colored = cv2.applyColorMap(shade, cv2.COLORMAP_VIRIDIS)
        img[mask] = colored[mask]
    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)

    def px(u, v):  # pixel-centre coordinates -> scaled canvas coordinates
        return int(round((u + 0.5) * scale - 0.5)), int(round((v + 0.5) * scale - 0.5))

    for r in rows:
        w = r.window
        color = (0, 165, 255) if w.rescued else (255, 255, 255)
        cv2.rectangle(img, (w.x0 * scale, w.y0 * scale), (w.x1 * scale - 1, w.y1 * scale - 1), color, 1)
    path_pts = np.array([px(*r.window.center_uv) for r in rows], dtype=np.int32)
    if len(path_pts) > 1:
        cv2.polylines(img, [path_pts.reshape(-1, 1, 2)], False, (0, 255, 255), 1, cv2.LINE_AA)
    for r, (x, y) in zip(rows, path_pts):
        cv2.circle(img, (int(x), int(y)), 3, (0, 0, 255) if r.index == 0 else (0, 255, 255), -1)
        cv2.putText(img, str(r.index), (int(x) + 4, int(y) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(img, str(r.index), (int(x) + 4, int(y) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                    cv2.LINE_AA)
    legend = [caption, "white: occupancy >= threshold, orange: added by the coverage rule, red dot: first window,",
              "yellow: visit path; shading: depth along the optical axis (bright = near)"]
    strip = np.zeros((16 + 20 * len(legend), img.shape[1], 3), dtype=np.uint8)  # legend below the view
    for k, text in enumerate(legend):
        cv2.putText(strip, text, (10, 20 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    img = np.vstack([img, strip])
    if not cv2.imwrite(str(path), img):
        from microinspect.errors import InputError

        raise InputError(f"demo: could not write {path}; check that the folder is writable")


def format_result(result: DemoResult) -> str:
    """The table and summary the command prints."""
    lines = [result.description,
             f"window {result.size.width}x{result.size.height} px, {result.partitioner} partitioning, overlap "
             f"{result.overlap:g}, occupancy {result.occupancy:g}, {result.order} order",
             f"{'#':>3} {'row':>3} {'col':>3} {'u':>7} {'v':>7} {'depth m':>8} {'pan deg':>8} {'tilt deg':>8} "
             f"{'occ':>5}  note"]
    for r in result.windows:
        u, v = r.window.center_uv
        if r.pan_rad is None:
            angles = f"{'-':>8} {'-':>8} {'-':>8}"
        else:
            angles = f"{r.depth.depth_m:8.3f} {math.degrees(r.pan_rad):8.3f} {math.degrees(r.tilt_rad):8.3f}"
        notes = ["coverage rule"] if r.window.rescued else []
        if r.depth.reason:
            notes.append(r.depth.reason)
        if r.tilt_rad is not None and not SIM_TILT_LIMITS_DEG[0] <= math.degrees(r.tilt_rad) <= SIM_TILT_LIMITS_DEG[1]:
            notes.append(f"tilt beyond the simulated gimbal's {SIM_TILT_LIMITS_DEG[1]:+g} deg limit")
        note = "; ".join(notes)
        lines.append(f"{r.index:>3} {r.window.row:>3} {r.window.col:>3} {u:7.1f} {v:7.1f} {angles} "
                     f"{r.window.occupancy:5.2f}  {note}".rstrip())
    pointed = [r for r in result.windows if r.residual_px is not None]
    worst = max((r.residual_px for r in pointed), default=float("nan"))
    lines += [
        "",
        f"windows: {len(result.windows)} swept ({result.windows_complete} coverage-complete, "
        f"{result.windows_paper} paper), {len(pointed)} with depth and a setpoint (max residual through f "
        f"{worst:.2e} px)",
        f"mask pixels inside windows: coverage-complete {100 * result.coverage_complete:.2f}%, paper "
        f"{100 * result.coverage_paper:.2f}%",
        f"gimbal travel over the sweep: paper order {math.degrees(result.travel_paper_rad):.1f} deg, serpentine "
        f"{math.degrees(result.travel_serpentine_rad):.1f} deg",
        f"wrote {result.png_path} ({result.elapsed_s:.2f} s)",
    ]
    return "\n".join(lines)


@click.command("demo")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("demo-out"),
              show_default=True, help="Folder for demo.png.")
@click.option("--order", type=click.Choice(list(VISIT_ORDERS)), default="serpentine", show_default=True,
              help="Visit order of the windows.")
@click.option("--overlap", type=float, default=0.0, show_default=True, help="Window overlap o in [0, 1).")
@click.option("--occupancy", type=float, default=0.5, show_default=True,
              help="Occupancy threshold tau in (0, 1] (0.5 in simulation, 0.3 on the real rig).")
@click.option("--partition", "partitioner", type=click.Choice(list(PARTITIONERS)), default="complete",
              show_default=True, help="Coverage-complete partitioning or the paper's Algorithm 1.")
def demo(out_dir: Path, order: str, overlap: float, occupancy: float, partitioner: str):
    """Partition a synthetic tree trunk and point the gimbal at every window."""
    from microinspect.io.run_folder import check_dir_creatable

    check_dir_creatable(out_dir)
    result = run_demo(out_dir, order=order, overlap=overlap, occupancy=occupancy, partitioner=partitioner)
    click.echo(format_result(result))
