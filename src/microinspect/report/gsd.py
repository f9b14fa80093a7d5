"""Resolution certified: ground sampling distance and incidence per capture and per surface cell, and the
share of the surface captured sharp at or below a GSD budget ("coverage at resolution").

The budget is set as pixels across the smallest target of interest: ``budget_mm = target_mm / px_across``
(default 6 px across the scene's smallest target: a 1.5 mm whitefly needs <= 0.25 mm/px). A capture's GSD is
the larger side of its central pixel on the window's plane (range / f / cos incidence); within a 12 deg frame
it varies by well under 1 %, so each capture's footprint carries its central value. The surface is the union
of the partition's windows (the segmented surface the windows were cut from); a cell counts when a sharp
capture covers its centre, and takes the best (smallest) GSD among them.

Where the budget is missed the map also says what would meet it: GSD grows with range (at a fixed focal length
and incidence), so a capture at range ``r`` and GSD ``g`` meets a budget ``b`` from ``r * b / g``; the smallest of
these over the sharp captures is the range (about the stand-off) at which the whole plan would meet the budget.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from microinspect.report.folder import RunFolder
from microinspect.report.mosaic import MosaicLayout
from microinspect.report.surface import Sampling, sampling_at

log = logging.getLogger(__name__)

DEFAULT_PX_ACROSS = 6.0
DEFAULT_TARGET_MM = 1.5  # a whitefly, when the run does not say what it looked for
CELL_NAV_PX = 2.0


def smallest_target_mm(summary: dict) -> tuple[float, str]:
    """The smallest micro-target the run looked for, as its summary records it (``smallest_target``: a simulated
    scene's, or a replayed simulator recording's), else the default: (mm, where from)."""
    t = summary.get("smallest_target")
    if isinstance(t, dict) and t.get("mm"):
        where = f"scene {summary.get('scene')}" if summary.get("scene") else "the run"
        return float(t["mm"]), f"{where}: smallest micro-target ({t.get('kind')})"
    return DEFAULT_TARGET_MM, "default (a 1.5 mm whitefly)"


@dataclass
class ResolutionMap:
    """Per capture and per surface cell sampling.

    Attributes:
        budget_mm: the GSD budget, mm per pixel.
        target_mm, px_across, target_source: how the budget was set.
        per_capture: {capture index: Sampling} at the principal point.
        cell_nav_px: the cell side, partition navigation pixels.
        origin_uv: (2,) partition navigation pixel of cell (0, 0)'s corner.
        gsd_mm: (rows, cols) best sharp GSD per cell (NaN: not captured sharp).
        incidence_deg: (rows, cols) the incidence of that best capture.
        surface: (rows, cols) bool, the cells on the surface.
        coverage_at_resolution: share of surface cells with gsd_mm <= budget.
        coverage_sharp: share of surface cells captured sharp at any GSD.
        range_m: (min, max) range of the sharp captures, metres (NaN: none).
        range_for_budget_m: the range at which every sharp capture would meet the budget, metres (NaN: none).
        over_budget: the number of sharp captures coarser than the budget.
    """

    budget_mm: float
    target_mm: float
    px_across: float
    target_source: str
    per_capture: dict[int, Sampling]
    cell_nav_px: float
    origin_uv: np.ndarray
    gsd_mm: np.ndarray
    incidence_deg: np.ndarray
    surface: np.ndarray
    coverage_at_resolution: float
    coverage_sharp: float
    range_m: tuple[float, float] = (math.nan, math.nan)
    range_for_budget_m: float = math.nan
    over_budget: int = 0

    def advice(self) -> str | None:
        """One line for a user whose captures miss the budget: how many, and the range that would meet it; None
        when every sharp capture meets it (or none was taken)."""
        if self.over_budget == 0 or not math.isfinite(self.range_for_budget_m):
            return None
        return (f"{self.over_budget} sharp capture(s) resolve coarser than {self.budget_mm:.4f} mm/px "
                f"({self.px_across:g} px across {self.target_mm:.2f} mm); they were taken at "
                f"{self.range_m[0]:.2f}-{self.range_m[1]:.2f} m: fly at <= {self.range_for_budget_m:.2f} m "
                "(or zoom in) to meet it")


def check_budget(target_mm: float | None, px_across: float) -> None:
    """The resolution budget's numbers, or one line naming the one that is not a size (``--px-across`` from
    0.1 to 1000 pixels, ``--target-mm`` above 0 and at most 10 m)."""
    from microinspect.errors import InputError

    if not (math.isfinite(px_across) and 0.1 <= px_across <= 1000.0):
        raise InputError(f"px_across (--px-across): expected pixels > 0 (0.1 to 1000), got {px_across}")
    if target_mm is not None and not (math.isfinite(target_mm) and 0 < target_mm <= 10000.0):
        raise InputError(f"target_mm (--target-mm): expected a size > 0 mm (at most 10000), got {target_mm}")


def resolution_map(run: RunFolder, layout: MosaicLayout, *, target_mm: float | None = None,
                   px_across: float = DEFAULT_PX_ACROSS, cell_nav_px: float = CELL_NAV_PX) -> ResolutionMap:
    """GSD and incidence per capture and per cell; coverage at resolution (module docstring)."""
    check_budget(target_mm, px_across)
    if target_mm is None:
        target_mm, source = smallest_target_mm(run.summary)
    else:
        source = "given"
    budget = target_mm / px_across
    model = run.model
    w, h = layout.ins_size
    pp = ((w - 1) / 2, (h - 1) / 2)
    per = {p.capture.index: sampling_at(model, p.capture, p.plane, pp) for p in layout.placed}
    wins = np.array([c.window_uv for c in run.captures if run.partition_of(c) == 0]).reshape(-1, 4)
    if len(wins) == 0:
        z = np.zeros((0, 0))
        return ResolutionMap(budget, target_mm, px_across, source, per, cell_nav_px, np.zeros(2), z, z,
                             z.astype(bool), math.nan, math.nan)
    lo = wins[:, :2].min(axis=0) - cell_nav_px
    hi = wins[:, 2:].max(axis=0) + cell_nav_px
    cols, rows = (np.ceil((hi - lo) / cell_nav_px)).astype(int)
    surface = np.zeros((rows, cols), np.uint8)
    for x0, y0, x1, y1 in wins:
        a = np.floor((np.array([x0, y0]) - 0.5 - lo) / cell_nav_px).astype(int)
        b = np.ceil((np.array([x1, y1]) - 0.5 - lo) / cell_nav_px).astype(int)
        surface[max(a[1], 0):b[1], max(a[0], 0):b[0]] = 1
    gsd = np.full((rows, cols), np.inf, np.float32)
    inc = np.full((rows, cols), np.nan, np.float32)
    for p in layout.placed:
        s = per[p.capture.index]
        if p.capture.sharp is False or not np.isfinite(s.gsd_mm):
            continue
        poly = (layout.mosaic_to_nav(p.corners_M(w, h)) - lo) / cell_nav_px - 0.5  # cell centres at integers
        m = np.zeros((rows, cols), np.uint8)
        cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
        better = (m > 0) & (s.gsd_mm < gsd)
        gsd[better] = s.gsd_mm
        inc[better] = s.incidence_deg
    gsd[~np.isfinite(gsd)] = np.nan
    surf = surface.astype(bool)
    n = max(int(surf.sum()), 1)
    cov_res = float(((gsd <= budget) & surf).sum()) / n
    cov_sharp = float((np.isfinite(gsd) & surf).sum()) / n
    sharp = [per[p.capture.index] for p in layout.placed if p.capture.sharp is not False]
    sharp = [s for s in sharp if np.isfinite(s.gsd_mm) and np.isfinite(s.range_m)]
    ranges = (min(s.range_m for s in sharp), max(s.range_m for s in sharp)) if sharp else (math.nan, math.nan)
    reach = min((s.range_m * budget / s.gsd_mm for s in sharp), default=math.nan)
    over = sum(s.gsd_mm > budget for s in sharp)
    return ResolutionMap(budget, target_mm, px_across, source, per, cell_nav_px, lo, gsd, inc, surf,
                         cov_res, cov_sharp, ranges, reach, over)


def map_image(r: ResolutionMap, px_per_cell: int = 6) -> np.ndarray:
    """The map as RGB: green at or below the budget, amber up to twice it, red above, grey on the surface but
    not captured sharp, dark off the surface; the grid the cells make, scaled up."""
    rows, cols = r.gsd_mm.shape
    img = np.zeros((rows, cols, 3), np.uint8)
    img[:] = (30, 30, 30)
    g = r.gsd_mm
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(g)
        img[r.surface & ~ok] = (120, 120, 120)
        img[ok & (g <= r.budget_mm)] = (40, 180, 70)
        img[ok & (g > r.budget_mm) & (g <= 2 * r.budget_mm)] = (230, 170, 30)
        img[ok & (g > 2 * r.budget_mm)] = (210, 50, 40)
    img[~r.surface & ok] = img[~r.surface & ok] // 2 + 15  # captured but off the windows: dimmed
    return cv2.resize(img, (cols * px_per_cell, rows * px_per_cell), interpolation=cv2.INTER_NEAREST)
