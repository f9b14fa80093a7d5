"""``microinspect compare RUN_A RUN_B --out DIR``: two inspections of one surface, findings new / gone / persisting."""

from __future__ import annotations

import json

import click


@click.command()
@click.argument("run_a", type=click.Path(file_okay=False))
@click.argument("run_b", type=click.Path(file_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Folder to write.")
@click.option("--match-mm", type=float, default=5.0, show_default=True,
              help="A finding persists when one of its class lies within this distance on the surface.")
def compare(run_a, run_b, out_dir, match_mm):
    """Align RUN_B's mosaic to RUN_A's and sort the findings: persisting, gone (in A only), new (in B only).

    Writes DIR/compare.html (crops side by side) and DIR/compare.json; prints one JSON line of counts."""
    from microinspect.report.compare import compare_runs

    r = compare_runs(run_a, run_b, out_dir, match_mm=match_mm)
    click.echo(f"{r.out}/compare.html: persisting {len(r.persisting)}, gone {len(r.gone)}, new {len(r.new)} "
               f"(alignment score {r.score:.2f}, {r.inliers} inliers)")
    click.echo(json.dumps({"compare": str(r.out), **r.counts()}))
