"""``microinspect dataset``: YOLO training data with perfect labels from the simulator.

A thin wrapper around :func:`microinspect.learning.dataset.export_dataset` (layout, label conventions and classes are
documented there).
"""

from __future__ import annotations

import click


@click.command(context_settings={"max_content_width": 110})
@click.option("--scene", required=True, metavar="tree|car|trap", help="Scene to render.")
@click.option("--frames", type=int, required=True, help="Frames per set (navigation and/or inspection).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Output folder (nav/ and ins/ sets with data.yaml each); a re-run resumes it.")
@click.option("--seed", type=int, default=0, show_default=True, help="Export seed: frame i depends on (seed, i) only.")
@click.option("--val-fraction", type=float, default=0.2, show_default=True, help="Share of frames in the val split (1: a held-out test set).")
@click.option("--kind", type=click.Choice(["nav", "ins", "both"]), default="both", show_default=True,
              help="nav: surface segmentation set; ins: micro-target detection set.")
@click.option("--imgsz-nav", type=int, default=640, show_default=True,
              help="Width of the saved navigation images (640: the camera's; smaller is resized).")
@click.option("--frames-per-layout", type=int, default=50, show_default=True,
              help="Frames that share one randomly generated scene layout.")
@click.option("--force", is_flag=True, help="Write into a non-empty folder that is not this export; regenerate "
                                            "every frame.")
def dataset(scene, frames, out_dir, seed, val_fraction, kind, imgsz_nav, frames_per_layout, force):
    """Render FRAMES navigation frames with YOLO segmentation labels of the target surface and FRAMES inspection
    frames with YOLO boxes of the micro-targets, domain-randomised (light, materials, ground, clutter, pose,
    blur, noise, JPEG), split train/val by seed, with a data.yaml per set for the ultralytics trainer."""
    from microinspect.learning.dataset import (
        KINDS,
        DatasetSpec,
        export_dataset,
    )
    from microinspect.learning.labels import MICRO_CLASSES, SURFACE_CLASS

    kinds = KINDS if kind == "both" else (kind,)
    spec = DatasetSpec(scene=scene, frames=frames, seed=seed, val_fraction=val_fraction, kinds=kinds,
                       imgsz_nav=imgsz_nav, frames_per_layout=frames_per_layout)
    from microinspect.io.run_folder import check_dir_creatable

    check_dir_creatable(out_dir)
    try:
        res = export_dataset(spec, out_dir, force=force)
    except KeyboardInterrupt:  # every frame on disk is a complete pair: say so, and how to go on
        import sys

        click.echo(f"\ninterrupted: the frames written so far are kept in {out_dir}; rerun the same command to "
                   "resume (they are skipped)", err=True)
        sys.exit(130)
    for k in spec.kinds:
        c = res.counts[k]
        labels = "polygons" if k == "nav" else "boxes"
        click.echo(f"{k}: wrote {res.written[k]}, kept {res.skipped[k]}; train {c['train']}, val {c['val']}, "
                   f"{c[labels]} {labels}, {c['empty']} frames without any -> {res.out_dir / k / 'data.yaml'}")
    if "nav" in spec.kinds:
        click.echo(f"nav classes: 0 {SURFACE_CLASS[scene]}")
    if "ins" in spec.kinds:
        click.echo("ins classes: " + ", ".join(f"{i} {n}" for i, n in enumerate(MICRO_CLASSES)))
    click.echo(f"{res.seconds:.1f} s")
