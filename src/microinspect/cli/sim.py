"""``microinspect sim``: a short simulated flight at the stand-off, written as PNGs and a contact sheet.

A thin wrapper around :func:`microinspect.sim.env.record_preview`.
"""

from __future__ import annotations

import click


@click.command(context_settings={"max_content_width": 110})
@click.option("--scene", default="tree", show_default=True, metavar="tree|car|trap",
              help="Scene to fly in ('probe' is a plain wall for camera checks).")
@click.option("--seconds", type=float, default=4.0, show_default=True, help="Simulated seconds.")
@click.option("--gps-noise", "gps_noise", type=float, default=0.0, show_default=True,
              help="GPS noise sigma per axis, metres.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Output folder.")
@click.option("--force", is_flag=True, help="Empty --out first when it already holds files (else it is refused).")
@click.option("--seed", type=int, default=0, show_default=True, help="Noise seed.")
@click.option("--scene-seed", type=int, default=0, show_default=True, help="Scene layout seed.")
@click.option("--gimbal-mode", type=click.Choice(["lock", "follow"]), default="lock", show_default=True,
              help="lock: horizon-stabilised; follow: body-relative.")
@click.option("--targets", "n_targets", type=click.IntRange(0, 12), default=4, show_default=True,
              help="Micro-targets to point the inspection camera at.")
@click.option("--nav-every", type=float, default=0.5, show_default=True, help="Save a navigation frame every S s.")
def sim(scene, seconds, gps_noise, out_dir, force, seed, scene_seed, gimbal_mode, n_targets, nav_every):
    """Fly the simulated drone for SECONDS at the scene's stand-off, point the gimbal at a few micro-targets, and
    write navigation/inspection PNGs, contact_sheet.png, calibration.yaml (the true rig) and summary.json."""
    from tqdm import tqdm

    from microinspect.errors import InputError
    from microinspect.sim.env import SimConfig, record_preview

    if not seconds > 0 or seconds > 600:
        raise InputError(f"--seconds: expected 0 < S <= 600, got {seconds}")
    import math

    if not (math.isfinite(gps_noise) and 0.0 <= gps_noise <= 10.0):
        raise InputError(f"--gps-noise: expected a GPS noise sigma of 0 to 10 m (a finite number), got {gps_noise}")
    if not nav_every > 0:
        raise InputError(f"--nav-every: expected > 0, got {nav_every}")
    cfg = SimConfig.build(scene=scene, gps_noise_m=gps_noise, seed=seed, scene_seed=scene_seed,
                          gimbal={"mode": gimbal_mode})
    from microinspect.io.run_folder import prepare_out_dir

    prepare_out_dir(out_dir, force=force)
    bar = tqdm(total=round(seconds, 2), unit="sim s", leave=False, disable=None)

    def progress(t, total):
        bar.n = round(min(t, total), 2)
        bar.refresh()

    try:
        result = record_preview(cfg, seconds, out_dir, n_targets=n_targets, nav_every_s=nav_every, progress=progress)
    finally:
        bar.close()
    s = result.summary
    est = s["estimator"]
    click.echo(f"scene {s['scene']}: {s['seconds']:.2f} s simulated, GPS sigma {s['gps_noise_m']} m, "
               f"estimate error rms {est['pos_err_rms_m']:.3f} m, wobble rms {est['wobble_rms_m']:.3f} m"
               + (" - COLLISION" if s["collision"] else ""))
    for c in s["captures"]:
        click.echo(f"  {c['file']}: {c['kind']} {c['size_m'] * 1000:.1f} mm, true pointing error "
                   f"{c['true_pointing_error_deg']:.3f} deg")
    click.echo(f"wrote {len(result.nav_frames)} navigation and {len(result.inspections)} inspection frames, "
               f"{result.contact_sheet}, {result.calibration}")
