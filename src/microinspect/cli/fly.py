"""``microinspect fly --config drone.yaml``: readiness table, sweeps on a trigger, clean shutdown.

Exit status: 0 after a normal end, 2 when a readiness check failed (nothing was commanded), 130 after Ctrl-C, 143
after SIGTERM (the shutdown still ran), 1 for another known error.
"""

from __future__ import annotations

import json
import logging
import sys

import click


def _parse_set(values) -> dict:
    import yaml

    out = {}
    for item in values:
        if "=" not in item:
            raise click.BadParameter(f"expected KEY=VALUE (e.g. mavlink.baud=57600), got {item!r}", param_hint="--set")
        k, v = item.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


@click.command("fly")
@click.option("--config", "config_path", required=True, type=click.Path(dir_okay=False),
              help="drone configuration YAML (see examples/drone.yaml)")
@click.option("--dry-run", is_flag=True,
              help="the simulator's gimbal over MAVLink on 127.0.0.1 and the simulator's cameras; starts by itself")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="override a config field (dotted), repeatable")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), help="session folder (default: out_dir)")
@click.option("--force", is_flag=True, help="empty the session folder first when it already holds files (else a "
              "used folder is refused before anything is checked or commanded)")
@click.option("--plan-from", "plan_from", type=click.Path(file_okay=False),
              help="fly the windows of an earlier run folder (an inspection_NNN/ or a 'run' folder) again, re-found "
                   "by registration against its partition frame (a fresh partition, with a plan_from_failed event, "
                   "when none is usable)")
@click.option("--check-only", is_flag=True, help="print the readiness table and exit (releases the gimbal)")
@click.option("-v", "--verbose", is_flag=True, help="log at INFO")
def fly(config_path, dry_run, sets, out_dir, force, plan_from, check_only, verbose):
    """Fly the pipeline: check the rig, then sweep when Enter is pressed or MAV_CMD_USER_1 arrives.

    The pipeline never commands the vehicle's motion; it points the gimbal and captures. 'q' + Enter or Ctrl-C
    stops; the gimbal goes to neutral and control is released on every exit."""
    from microinspect.fly.config import load_fly_config
    from microinspect.fly.dry_run import prepare_dry_rig
    from microinspect.fly.readiness import NotReadyError, prepare_rig
    from microinspect.fly.runner import FlyRunner, KeyTrigger, MavlinkTrigger

    if verbose:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    overrides = _parse_set(sets)
    if out_dir:
        overrides["out_dir"] = out_dir
    cfg = load_fly_config(config_path, overrides)
    plan = None
    if plan_from is not None:  # before anything is checked or commanded: a folder without a plan is refused
        from microinspect.pipeline.plan_from import load_plan

        plan = load_plan(plan_from)
    option = "--out" if out_dir else "out_dir"
    if not check_only:  # a check writes nothing; a session refuses a used folder before it takes the gimbal
        from pathlib import Path

        from microinspect.io.run_folder import check_dir_creatable, prepare_out_dir

        check_dir_creatable(cfg.out_dir, option=option)  # creating nothing yet: the rig may still be refused
        if not force and Path(cfg.out_dir).is_dir() and any(Path(cfg.out_dir).iterdir()):
            prepare_out_dir(cfg.out_dir, option=option)  # refuses a used folder (without --force it empties nothing)
    if dry_run:
        click.echo("dry run: starting the simulator and its MAVLink gimbal on 127.0.0.1, then the readiness checks",
                   err=True)
    try:
        rig, ready = prepare_dry_rig(cfg) if dry_run else prepare_rig(cfg)
    except NotReadyError as e:
        click.echo(e.readiness.table())
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    click.echo(ready.table())
    if check_only:
        rig.close(neutral=False)
        click.echo("ready (check only; gimbal released, nothing commanded)")
        return
    try:  # the rig is ready: now the session folder is made, or emptied with --force
        prepare_out_dir(cfg.out_dir, force=force, option=option)
    except BaseException:
        rig.close(neutral=False)
        raise
    triggers = []
    bar = None
    if dry_run and rig.sim is not None:  # simulated seconds of the dry run, as `run` shows them
        from tqdm import tqdm

        bar = tqdm(total=int(rig.sim.max_time_s), unit="sim s", mininterval=1.0, leave=False, desc="dry run",
                   bar_format="{desc}: {n_fmt}/{total_fmt} sim s [{elapsed}]")
    runner = FlyRunner(cfg, rig, cfg.out_dir, auto_start=dry_run, readiness=ready,
                       max_inspections=1 if dry_run else None, echo=bar.write if bar is not None else click.echo)
    runner.plan = plan
    if bar is not None:
        def progress(t_s):
            if int(t_s) > bar.n:
                bar.update(min(int(t_s), bar.total) - bar.n)

        runner.progress = progress
    if not dry_run:
        if cfg.trigger.key:
            key = KeyTrigger()
            if key.enabled:
                triggers.append(key)
                click.echo("press Enter (or s + Enter) to start a sweep, q + Enter to stop")
            else:
                click.echo("stdin is not a terminal: key trigger off")
        if cfg.trigger.mavlink:
            triggers.append(MavlinkTrigger(rig.link, runner))
            click.echo(f"MAVLink trigger: MAV_CMD_USER_1 (31010) to {cfg.mavlink.source_system}/"
                       f"{cfg.mavlink.source_component}, param1 = 1 start, 0 stop")
        if not triggers:
            rig.close(neutral=False)
            raise click.UsageError("no trigger available: enable trigger.key on a terminal or trigger.mavlink")
    runner.triggers = triggers
    try:
        summary = runner.run()
    finally:
        if bar is not None:
            bar.close()
    click.echo(json.dumps({k: summary[k] for k in ("dry_run", "stopped")} | {
        "inspections": len(summary["inspections"]),
        "captures": sum(s["captures"] for s in summary["inspections"]), "shutdown": summary["shutdown"]}))
    click.echo(f"session folder: {cfg.out_dir}")
    if summary["stopped"] == "interrupted":
        sys.exit(runner.exit_code or 130)
