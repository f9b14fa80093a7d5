"""Build the report of a finished run folder: mosaic tiles, findings with crops, the resolution map, one
``report.json`` and ``report.html`` (what :func:`build_report` returns is the summary of what it wrote)."""

from __future__ import annotations

import logging
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from microinspect.interfaces.values import json_text
from microinspect.report.findings import locate_findings, partition_depth, partition_mask, write_crops
from microinspect.report.folder import RunFolder, load_run_folder
from microinspect.report.gsd import DEFAULT_PX_ACROSS, check_budget, map_image, resolution_map
from microinspect.report.html import render_html
from microinspect.report.mosaic import ImageCache, layout_mosaic, render_pyramid

log = logging.getLogger(__name__)

REPORT_DIR = "report"
#: What report.json holds, numbered: 2 since detections off the surface's mask are listed apart (``off_surface``),
#: not findings. ``compare`` rebuilds a report of an older format rather than read its findings.
REPORT_FORMAT = 2


@dataclass(frozen=True)
class ReportResult:
    """What :func:`build_report` wrote.

    Attributes:
        html: the ``report.html`` path.
        folder: the ``report/`` folder (tiles, crops, maps, report.json).
        captures, placed: captures in the run and placed in the mosaic.
        findings: findings after deduplication (detections: before, ``off_surface`` of them off the surface's
            mask and not findings).
        mosaic_px: (width, height) of the mosaic at full resolution.
        tiles: tiles written over all levels.
        coverage_at_resolution: share of the surface captured sharp at or below ``budget_mm``.
        budget_mm: the GSD budget, mm per pixel.
        build_s: wall time, seconds.
    """

    html: Path
    folder: Path
    captures: int
    placed: int
    findings: int
    detections: int
    mosaic_px: tuple[int, int]
    tiles: int
    coverage_at_resolution: float
    budget_mm: float
    build_s: float
    off_surface: int = 0


def _num(v):
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def build_report(run_dir, *, target_mm: float | None = None, px_across: float = DEFAULT_PX_ACROSS,
                 run: RunFolder | None = None) -> ReportResult:
    """Build ``report.html`` (and ``report/``) in a finished run folder.

    Args:
        run_dir: the run folder.
        target_mm: the smallest target of interest, mm (None: the scene's smallest micro-target, else 1.5 mm).
        px_across: pixels the budget asks across that target (default 6).
        run: the folder already read (else it is read here).

    Raises:
        InputError: not a run folder, damaged files, an unsupported version (see :func:`load_run_folder`).
    """
    from microinspect import __version__

    t0 = time.perf_counter()
    check_budget(target_mm, px_across)  # before the mosaic's work
    run = run or load_run_folder(run_dir)
    root = run.path
    for i, why in run.unreadable:
        log.warning("%s: capture %d left out of the report: %s", root, i, why)
    out = root / REPORT_DIR
    tmp = root / (REPORT_DIR + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    images = ImageCache()
    layout = layout_mosaic(run, images=images)
    pyr = render_pyramid(layout, tmp / "tiles", images=images) if layout.placed else None
    off_surface: list[dict] = []
    mask = partition_mask(run)
    findings = locate_findings(layout, run.model, depth=partition_depth(run, mask), mask=mask,
                               off_surface=off_surface)
    write_crops(findings, layout, tmp / "findings", tmp, images)
    res = resolution_map(run, layout, target_mm=target_mm, px_across=px_across)
    advice = res.advice()
    if advice:
        log.warning("%s: coverage at resolution %.3f: %s", root, res.coverage_at_resolution, advice)
    if res.gsd_mm.size:
        cv2.imwrite(str(tmp / "gsd_map.png"), cv2.cvtColor(map_image(res), cv2.COLOR_RGB2BGR))
    per = res.per_capture
    for f in findings:
        g = per.get(f.best_capture)
        f.extra["radius_px"] = round(0.5 * f.size_mm / g.gsd_normal_mm, 1) if g and g.gsd_normal_mm > 0 else 8.0
    gsds = [s.gsd_mm for s in per.values() if np.isfinite(s.gsd_mm)]
    caps = []
    for p in layout.placed:
        s = per[p.capture.index]
        reg = {True: "measured", False: "refused: " + str(p.capture.registration_reason or ""),
               None: "off"}[p.capture.registration_ok]
        caps.append({"index": p.capture.index, "task": p.capture.task, "gsd_mm": _num(s.gsd_mm),
                     "gsd_normal_mm": _num(s.gsd_normal_mm), "incidence_deg": _num(s.incidence_deg),
                     "range_m": _num(s.range_m), "sharp": p.capture.sharp, "registration": reg,
                     "tied": p.tied, "shift_px": _num(float(np.linalg.norm(p.shift_px))),
                     "corners_M": np.round(p.corners_M(*layout.ins_size), 1).tolist()})
    # Move the finished folder into place (a half-written report never replaces a whole one).
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    figures = [n for n in ("overview.png",) if (root / n).is_file()]
    doc = {
        "title": f"{run.summary.get('scene', root.name)} ({root.name})", "version": __version__,
        "format": REPORT_FORMAT,
        "summary": run.summary, "build_s": None,
        "mosaic": {"width": layout.width, "height": layout.height, "scale": layout.scale,
                   "origin_uv": np.round(layout.origin_uv, 3).tolist(), "placed": len(layout.placed),
                   "refused": sum(p.refused for p in layout.placed), "pairs": len({(i, j) for i, j, _, _ in layout.pairs}),
                   "untied": sum(p.tied == 0 for p in layout.placed), "skipped": layout.skipped},
        "pyramid": pyr.to_json() if pyr else {"tile": 512, "ext": "jpg", "levels": [
            {"width": 0, "height": 0, "cols": 0, "rows": 0, "tiles": []}]},
        "tiles_dir": f"{REPORT_DIR}/tiles",
        "findings": [f.to_json() | {"crop": f"{REPORT_DIR}/{f.crop}" if f.crop else None} for f in findings],
        "detections": sum(len(p.capture.detections) for p in layout.placed),
        "off_surface": off_surface,
        "resolution": {"budget_mm": res.budget_mm, "target_mm": res.target_mm, "px_across": res.px_across,
                       "target_source": res.target_source, "coverage_at_resolution": _num(res.coverage_at_resolution),
                       "coverage_sharp": _num(res.coverage_sharp), "cell_nav_px": res.cell_nav_px,
                       "gsd_median_mm": _num(np.median(gsds)) if gsds else None,
                       "gsd_min_mm": _num(min(gsds)) if gsds else None, "gsd_max_mm": _num(max(gsds)) if gsds else None,
                       "range_m": [_num(x) for x in res.range_m], "range_for_budget_m": _num(res.range_for_budget_m),
                       "over_budget": res.over_budget, "advice": advice},
        "gsd_map": f"{REPORT_DIR}/gsd_map.png" if (out / "gsd_map.png").is_file() else None,
        "captures": caps, "figures": figures,
    }
    build_s = time.perf_counter() - t0
    doc["build_s"] = round(build_s, 2)
    (out / "report.json").write_text(json_text(doc, indent=1, default=_jsonable))
    html_path = root / "report.html"
    part = root / "report.html.partial"
    part.write_text(render_html(doc))
    part.replace(html_path)
    tiles = sum(len(lv["tiles"]) for lv in doc["pyramid"]["levels"])
    return ReportResult(html=html_path, folder=out, captures=len(run.captures) + len(run.unreadable), placed=len(layout.placed),
                        findings=len(findings), detections=doc["detections"], mosaic_px=(layout.width, layout.height),
                        tiles=tiles, coverage_at_resolution=res.coverage_at_resolution, budget_mm=res.budget_mm,
                        build_s=build_s, off_surface=len(off_surface))


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return str(x)


def attach_report(run_dir) -> ReportResult | None:
    """:func:`build_report` for a run folder writer's last line: a report that cannot be built is logged as a
    warning naming why, and the run folder stays as written.

    Any exception is caught here on purpose: the writers run inside a flight (``fly`` writes each inspection's
    folder between sweeps), where a report's failure must never stop the drone's loop or its shutdown."""
    try:
        return build_report(run_dir)
    except Exception as e:  # noqa: BLE001 - see the docstring
        log.warning("report.html not written for %s: %s: %s (build it later with 'microinspect report %s')",
                    run_dir, type(e).__name__, e, run_dir)
        return None
