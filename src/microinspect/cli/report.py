"""``microinspect report RUN_DIR``: (re)build a run folder's report.html."""

from __future__ import annotations

import click

from microinspect.interfaces.values import json_text


@click.command()
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--target-mm", type=float, default=None,
              help="Smallest target of interest, mm (default: the scene's smallest micro-target, else 1.5).")
@click.option("--px-across", type=float, default=6.0, show_default=True,
              help="Pixels the GSD budget asks across that target.")
def report(run_dir, target_mm, px_across):
    """Build RUN_DIR/report.html: the surface mosaic, the findings with crops, the resolution map.

    Runs already get one when they finish; this rebuilds it (another budget, a folder copied from a drone)."""
    from microinspect.report import build_report

    r = build_report(run_dir, target_mm=target_mm, px_across=px_across)
    click.echo(f"{r.html}: {r.placed}/{r.captures} captures placed, mosaic {r.mosaic_px[0]} x {r.mosaic_px[1]} px "
               f"({r.tiles} tiles), {r.findings} findings from {r.detections} detections"
               f"{f' ({r.off_surface} off the surface)' if r.off_surface else ''}, coverage at resolution "
               f"{r.coverage_at_resolution:.3f} (<= {r.budget_mm:.3f} mm/px), {r.build_s:.1f} s")
    click.echo(json_text({"report": str(r.html), "captures": r.captures, "placed": r.placed,
                           "findings": r.findings, "detections": r.detections, "off_surface": r.off_surface,
                           "tiles": r.tiles,
                           "coverage_at_resolution": (round(r.coverage_at_resolution, 4)
                                                      if r.coverage_at_resolution == r.coverage_at_resolution else None),
                           "budget_mm": round(r.budget_mm, 4), "build_s": round(r.build_s, 2)}))
