"""``microinspect sim``: a short simulated flight at the stand-off, written as PNGs and a contact sheet;
``microinspect sim serve``: the simulator in real time behind its MAVLink endpoint, like a SITL.

Thin wrappers around :func:`microinspect.sim.preview.record_preview` and :func:`microinspect.sim.serve.serve`.
"""

from __future__ import annotations

import click


@click.group(invoke_without_command=True, context_settings={"max_content_width": 110})
@click.option("--scene", default="tree", show_default=True, metavar="tree|car|trap",
              help="Scene to fly in ('probe' is a plain wall for camera checks).")
@click.option("--seconds", type=float, default=4.0, show_default=True, help="Simulated seconds.")
@click.option("--gps-noise", "gps_noise", type=float, default=0.0, show_default=True,
              help="GPS noise sigma per axis, metres.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), help="Output folder (required without a command).")
@click.option("--force", is_flag=True, help="Empty --out first when it already holds files (else it is refused).")
@click.option("--seed", type=int, default=0, show_default=True, help="Noise seed.")
@click.option("--scene-seed", type=int, default=0, show_default=True, help="Scene layout seed.")
@click.option("--gimbal-mode", type=click.Choice(["lock", "follow"]), default="lock", show_default=True,
              help="lock: horizon-stabilised; follow: body-relative.")
@click.option("--targets", "n_targets", type=click.IntRange(0, 12), default=4, show_default=True,
              help="Micro-targets to point the inspection camera at.")
@click.option("--nav-every", type=float, default=0.5, show_default=True, help="Save a navigation frame every S s.")
@click.pass_context
def sim(ctx, scene, seconds, gps_noise, out_dir, force, seed, scene_seed, gimbal_mode, n_targets, nav_every):
    """Fly the simulated drone for SECONDS at the scene's stand-off, point the gimbal at a few micro-targets, and
    write navigation/inspection PNGs, contact_sheet.png, calibration.yaml (the true rig) and summary.json.
    Ctrl-C or SIGTERM ends the flight early with the folder complete (summary.json "finished": false) and exit
    status 130 / 143.

    With the command ``serve``: serve the simulator over MAVLink in real time (see ``sim serve --help``)."""
    if ctx.invoked_subcommand is not None:
        return
    if out_dir is None:
        raise click.UsageError("Missing option '--out' (the output folder).", ctx=ctx)
    from tqdm import tqdm

    from microinspect.errors import InputError
    from microinspect.sim.config import SimConfig
    from microinspect.sim.preview import record_preview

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
    from microinspect.sim.render import import_mujoco

    import_mujoco()  # the simulator's extra, before the folder is touched
    prepare_out_dir(out_dir, force=force)
    bar = tqdm(total=round(seconds, 2), unit="sim s", leave=False, disable=None)

    def progress(t, total):
        bar.n = round(min(t, total), 2)
        bar.refresh()

    from microinspect.io.run_folder import GracefulStop

    with GracefulStop() as stop:
        try:
            result = record_preview(cfg, seconds, out_dir, n_targets=n_targets, nav_every_s=nav_every,
                                    progress=progress, stop=stop)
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
    if stop.signal_name is not None:
        import sys

        click.echo(f"stopped by {stop.signal_name}: the folder is complete up to {s['seconds']:.1f} s sim "
                   "(summary.json \"finished\": false)", err=True)
        sys.exit(stop.exit_code)


@sim.command("serve", context_settings={"max_content_width": 110})
@click.option("--scene", default="tree", show_default=True, metavar="tree|car|trap", help="Scene to hover in.")
@click.option("--mavlink", "url", default="udpout:127.0.0.1:14540", show_default=True, metavar="URL",
              help="udpout:HOST:PORT sends to a client listening there (PX4 SITL's way; 14540 is its onboard port), "
                   "udpin:HOST:PORT listens for a client that sends first.")
@click.option("--profile", type=click.Choice(["px4", "ardupilot"]), default="px4", show_default=True,
              help="The autopilot whose gimbal manager the endpoint plays.")
@click.option("--seconds", type=float, default=None, help="Simulated seconds to serve (default: until Ctrl-C).")
@click.option("--gps-noise", "gps_noise", type=float, default=0.0, show_default=True,
              help="GPS noise sigma per axis, metres.")
@click.option("--seed", type=int, default=0, show_default=True, help="Noise seed.")
def serve_command(scene, url, profile, seconds, gps_noise, seed):
    """Serve the simulator over MAVLink in real time, like a SITL: the drone hovers at the scene's stand-off and
    the gimbal does what MAVLink clients (a ground station, MAVSDK, ``microinspect fly``) command. Ctrl-C or
    SIGTERM stops it: the socket is closed and one summary line printed."""
    import signal
    import threading

    from microinspect.sim.serve import serve

    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    def on_start(endpoint):
        until = f"for {seconds:g} s" if seconds is not None else "until Ctrl-C"
        click.echo(f"serving scene {scene} ({profile}) on {url} at {1.0 / endpoint.env.step_s:.0f} Hz {until}",
                   err=True)

    handled = (signal.SIGINT, signal.SIGTERM)
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {s: signal.signal(s, on_signal) for s in handled}
    try:
        result = serve(scene, url, profile=profile, seconds=seconds, gps_noise_m=gps_noise, seed=seed, stop=stop,
                       on_start=on_start)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    click.echo(result.summary_line())
