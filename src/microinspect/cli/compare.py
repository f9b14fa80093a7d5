"""``microinspect compare RUN_A RUN_B --out DIR``: two inspections of one surface, findings new / gone / persisting."""

from __future__ import annotations

import click

from microinspect.interfaces.values import json_text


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
    click.echo(f"{r.out}/compare.html: persisting {len(r.persisting)}, gone {len(r.gone)}, new {len(r.new)}, "
               f"unchanged {len(r.unchanged_a) + len(r.unchanged_b)}, unseen {len(r.unseen_a) + len(r.unseen_b)} "
               f"(alignment score {r.score:.2f}, {r.inliers} inliers)")
    if r.truth is not None:
        t = r.truth
        click.echo(f"against the simulator's truth (day {t['day_a']} -> {t['day_b']}): precision {t['precision']} "
                   f"({t['claims_right']}/{t['claims']} change claims right), recall {t['recall']} "
                   f"({t['changes_caught']}/{t['true_changes']} changes caught)")
    if r.resolution and r.resolution["note"]:
        click.echo(f"warning: {r.resolution['note']}")
    click.echo(json_text({"compare": str(r.out), **r.counts()}))
