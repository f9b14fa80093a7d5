"""``microinspect evaluate``: the evaluation studies (noise, disturbance, pointing, calibration, all)."""

from __future__ import annotations

import logging

import click

from microinspect.errors import ConfigError, MicroInspectError


class StudyFailed(MicroInspectError):
    """Some runs of a study failed: the study was written, and the command exits non-zero."""


def _floats(text: str | None, what: str) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"{what}: expected comma-separated numbers such as 0,0.5,1.0, got {text!r}") from None
    if not vals:
        raise ConfigError(f"{what}: expected at least one number, got {text!r}")
    return vals


def format_table(rows: list[dict]) -> str:
    """A plain-text table of dict rows (floats to 4 significant digits)."""
    if not rows:
        return "(no rows)"
    cols: list[str] = []
    for r in rows:
        cols.extend(k for k in r if k not in cols)

    def cell(v):
        if v is None:
            return "-"
        if isinstance(v, bool):
            return "on" if v else "off"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    cells = [[cell(r.get(c)) for c in cols] for r in rows]
    w = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(cols))]
    lines.append("  ".join("-" * x for x in w))
    lines += ["  ".join(v.ljust(w[i]) for i, v in enumerate(row)) for row in cells]
    return "\n".join(lines)


def format_verdicts(verdicts: list[dict]) -> str:
    out = []
    for v in verdicts:
        if v.get("no_data"):  # the event the verdict is about never happened: say so rather than judge
            out.append(f"[NO DATA] {v['name']}: {v['no_data']}")
            continue
        mark = {True: "MET", False: "NOT MET", None: "n/a"}[v.get("met")]
        val = v.get("value")
        val = f"{val:.4g}" if isinstance(val, float) else val
        out.append(f"[{mark}] {v['name']}: {val} (goal {v['goal']})")
    return "\n".join(out) if out else "(no verdicts)"


@click.command("evaluate")
@click.option("--study", default="noise", show_default=True,
              help="noise, disturbance, pointing, bias, calibration or all")
@click.option("--scenes", help="comma-separated scenes (default per study: car; pointing: tree,car,trap)")
@click.option("--seeds", type=int, default=3, show_default=True, help="seeds per configuration")
@click.option("--sigmas", help="GPS noise sigmas, m, comma-separated (default 0,0.25,0.5,1.0,1.5)")
@click.option("--feedback", type=click.Choice(["both", "on", "off"]), default="both", show_default=True)
@click.option("--executor", type=click.Choice(["serial", "process", "ray"]), default=None,
              help="default: process when --workers > 1, else serial")
@click.option("--workers", type=int, default=None, help="worker processes (default os.cpu_count())")
@click.option("--address", help="Ray cluster address (with --executor ray; default a local instance)")
@click.option("--max-time", "max_time_s", type=float, help="simulated seconds per run (default 240)")
@click.option("--push-start", "push_start_s", type=float, help="disturbance: push start, sim s (default mid-sweep)")
@click.option("--push-duration", "push_duration_s", type=float, default=0.004, show_default=True,
              help="disturbance: how long the paper's push acts, s")
@click.option("--run-folders", is_flag=True, help="also write every run's folder (captures, overview)")
@click.option("--variants", help="bias study: comma-separated variants to run (default all; e.g. "
                                "unbiased,biased,biased+refine)")
@click.option("--no-zoom", is_flag=True, help="bias study: skip the zoomed (3.7 deg) variants")
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="pipeline configuration YAML every run starts from (default: the defaults)")
@click.option("--calibration", "calibration_path", type=click.Path(dir_okay=False),
              help="calibration file every run flies with (default: the simulator's true calibration; the "
                   "calibration study makes its own)")
@click.option("--quiet", is_flag=True, help="no progress bar and no per-run lines: the tables, verdicts and warnings")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="runs/eval", show_default=True)
def evaluate(study, scenes, seeds, sigmas, feedback, executor, workers, address, max_time_s, push_start_s,
             push_duration_s, run_folders, variants, no_zoom, config_path, calibration_path, quiet, out_dir):
    """Run evaluation studies over many simulated inspections; resumes from DIR/<study>/rows.jsonl (runs recorded
    with other options run again). Exit status 1 when a run failed; Ctrl-C or SIGTERM stops the workers too."""
    import os
    import signal

    from microinspect.evaluation.studies import StudyOptions
    from microinspect.evaluation.studies import evaluate as run_studies
    from microinspect.io.run_folder import check_dir_creatable

    if address and executor != "ray":
        raise click.BadParameter("a Ray cluster's address goes with --executor ray", param_hint="--address")
    check_dir_creatable(out_dir)
    pipeline = {}
    if config_path:
        from microinspect.io.config import load_config

        pipeline = load_config(config_path).model_dump(mode="json")
    if calibration_path:
        from pathlib import Path

        from microinspect.io.calibration_file import load_calibration

        load_calibration(calibration_path)  # a bad file is refused here, not in every run
        calibration_path = str(Path(calibration_path).resolve())
    # The study's own lines (per-run outcomes, resume notes) at INFO; the pipeline's events only as warnings.
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("microinspect.evaluate").setLevel(logging.WARNING if quiet else logging.INFO)

    terminated = []

    def _terminate(signum, frame):  # SIGTERM unwinds like Ctrl-C: the process pool's workers are ended too
        terminated.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    if executor is None:
        n = workers if workers is not None else (os.cpu_count() or 1)
        executor = "process" if n > 1 else "serial"
    fb = {"both": (True, False), "on": (True,), "off": (False,)}[feedback]
    opts = StudyOptions(out_dir=out_dir, scenes=tuple(s.strip() for s in scenes.split(",") if s.strip())
                        if scenes is not None else None,
                        seeds=seeds, sigmas=_floats(sigmas, "--sigmas"), feedback=fb, executor=executor,
                        workers=workers, address=address, max_time_s=max_time_s, push_start_s=push_start_s,
                        push_duration_s=push_duration_s, run_folders=run_folders, pipeline=pipeline,
                        calibration=calibration_path, progress=not quiet,
                        extra={"variants": [v.strip() for v in variants.split(",")] if variants else None,
                               "skip_zoom": no_zoom})
    if executor == "ray" and address:  # before the study folder and the progress bar
        from microinspect.evaluation.executors import check_ray_address

        check_ray_address(address)
    failed, total = 0, 0
    try:
        for res in run_studies(study, opts):
            click.echo(f"\n== {res.name} ==")
            click.echo(format_table(res.table))
            click.echo(format_verdicts(res.verdicts))
            for n in res.notes:
                click.echo(f"note: {n}")
            click.echo(f"study folder: {opts.study_dir(res.name)}")
            failed += sum(1 for r in res.rows if r.error)
            total += len(res.rows)
    except KeyboardInterrupt:  # the workers are ended; every finished run is a line of its study's rows.jsonl
        import sys

        name = "SIGTERM" if terminated else "SIGINT"
        click.echo(f"\nstopped by {name}: the runs finished so far are kept in {out_dir}/<study>/rows.jsonl; rerun "
                   "the same command to resume (they are skipped)", err=True)
        sys.exit(143 if terminated else 130)
    if failed:
        raise StudyFailed(f"{failed} of {total} runs failed (the reasons are in the notes above and in "
                          "results.csv); fix the cause and rerun the command: the runs that succeeded are kept")
