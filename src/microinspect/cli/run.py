"""``microinspect run``: a whole inspection on the embedded simulator, written to a run folder."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import click

from microinspect.errors import ConfigError


def _parse_disturbance(text: str, default_start: float):
    """``FX,FY,FZ[@START[:DURATION]][/FRAME]`` or ``paper[@START]`` -> DisturbanceConfig."""
    from pydantic import ValidationError

    from microinspect.sim.config import DisturbanceConfig

    form = "expected 'FX,FY,FZ[@START[:DURATION]][/FRAME]' or 'paper[@START]' (e.g. paper@8 or 0,-80,0@5:0.1/body)"
    original = text
    frame = "nav"
    if "/" in text:
        text, frame = text.split("/", 1)
    start, duration = default_start, 0.004

    def number(s: str, what: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise ConfigError(f"--disturbance {original!r}: {what} must be a number of seconds, got {s!r}; "
                              f"{form}") from None
        if not math.isfinite(v) or v < 0:
            raise ConfigError(f"--disturbance {original!r}: {what} must be a finite number of seconds >= 0, "
                              f"got {s!r}")
        return v

    if "@" in text:
        text, when = text.split("@", 1)
        if ":" in when:
            when, dur = when.split(":", 1)
            duration = number(dur, "the duration")
        start = number(when, "the start")
    if text == "paper":
        force = (-50.0, -100.0, 0.0)
    else:
        try:
            force = tuple(float(x) for x in text.split(","))
        except ValueError:
            force = ()
        if len(force) != 3:
            raise ConfigError(f"--disturbance: expected 'FX,FY,FZ[@START[:DURATION]][/FRAME]' or 'paper[@START]', "
                              f"got {text!r}")
    try:
        return DisturbanceConfig(force_N=force, frame=frame, start_s=start, duration_s=duration)
    except ValidationError as e:  # one line naming the field, not pydantic's dump
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"]) or "value"
        raise ConfigError(f"--disturbance {original!r}: {where}: {first['msg']}; {form}") from None


@click.command("run")
@click.option("--scene", default="tree", show_default=True, help="simulated scene: tree, car or trap")
@click.option("--gps-noise", "gps_noise_m", type=float, default=0.0, show_default=True, help="GPS noise sigma, m")
@click.option("--disturbance", "disturbances", multiple=True,
              help="a push: 'paper[@START]' (the paper's [-50,-100,0] N in N) or 'FX,FY,FZ[@START[:DUR]][/FRAME]'")
@click.option("--no-feedback", is_flag=True, help="the paper's open-loop baseline (no surface tracking)")
@click.option("--gimbal", type=click.Choice(["inproc", "mavlink"]), default="inproc", show_default=True,
              help="how the pipeline reaches the simulated gimbal")
@click.option("--mavlink-profile", type=click.Choice(["px4", "ardupilot"]), default="px4", show_default=True,
              help="with --gimbal mavlink: the autopilot whose gimbal manager the simulator plays")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="pipeline configuration YAML")
@click.option("--calibration", type=click.Path(dir_okay=False),
              help="calibration file to fly with (default: the simulator's true calibration)")
@click.option("--seed", type=int, default=0, show_default=True, help="noise seed (GPS, wind, sensors)")
@click.option("--scene-seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="seed of the scene's layout: where the micro-targets sit, the trunk's shape, the car's paint "
                   "(another seed is another tree, car or trap of the same kind)")
@click.option("--max-time", "max_time_s", type=float, default=240.0, show_default=True, help="simulated seconds")
@click.option("--nav-rate", "nav_rate_hz", type=float, default=15.0, show_default=True, help="navigation frame rate")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="runs/run", show_default=True)
@click.option("--force", is_flag=True, help="empty --out first when it already holds files (else a used folder "
              "is refused)")
@click.option("--quiet", is_flag=True, help="no progress bar")
@click.option("--record", "record_kind", type=click.Choice(["bag", "rerun"]),
              help="record the run: a ROS 2 bag (OUT/flight.mcap) or a Rerun recording (OUT/flight.rrd, extra 'viz')")
@click.option("--record-path", type=click.Path(), help="where to write the recording (default in the run folder)")
@click.option("--record-images", type=click.Choice(["raw", "png"]), default="raw", show_default=True,
              help="--record bag: inspection images as raw rgb8 (/ins/image) or lossless PNG (/ins/image/compressed); "
                   "the bag's chunks are zstd-compressed either way")
@click.option("--replay", "replay_path", type=click.Path(exists=True),
              help="run the pipeline on a recorded bag instead of the simulator (scene options are ignored)")
@click.option("--zero-offset", "zero_offset", metavar="PAN,TILT",
              help="drift of the simulated gimbal's zero reference since calibration, degrees (e.g. 1.3,-1.0)")
@click.option("--refine/--no-refine", default=None,
              help="estimate the gimbal's zero-offset online from cross-camera registration and correct the "
                   "pointing (default: the config's refine.enabled)")
@click.option("--ins-hfov", "ins_hfov_deg", type=float, default=12.0, show_default=True,
              help="inspection camera field of view (zoom), degrees")
@click.option("--register-hfov", "register_hfov_deg", type=float,
              help="register and estimate the zero-offset at this wider zoom first, then zoom to --ins-hfov "
                   "(implies --refine)")
@click.option("--segmentor", "segmentor_name", help="surface segmentor backend (color, yolo-onnx, ultralytics); "
              "yolo-onnx without --segmentor-checkpoint uses the shipped models/yolo11n-seg-surface.onnx")
@click.option("--segmentor-checkpoint", type=click.Path(dir_okay=False), help="the segmentor's checkpoint")
@click.option("--detector", "detector_name", help="micro detector backend (blob, yolo-onnx); yolo-onnx without "
              "--detector-checkpoint uses the shipped models/yolo11n-microtargets.onnx")
@click.option("--detector-checkpoint", type=click.Path(dir_okay=False), help="the detector's checkpoint")
@click.option("--day", type=int, default=0, show_default=True,
              help="the scene N days later: about 20% of its micro-targets gone, 20% new, half the rest moved "
                   "1-3 mm, the drone starting up to 0.5 m and 10 deg away (seeded; truth in truth.json)")
@click.option("--plan-from", "plan_from", type=click.Path(file_okay=False),
              help="fly the windows of an earlier run folder again, re-found by registration against its "
                   "partition frame (a fresh partition, with a plan_from_failed event, when none is usable)")
def run(scene, gps_noise_m, disturbances, no_feedback, gimbal, mavlink_profile, config_path, calibration, seed,
        max_time_s, nav_rate_hz, out_dir, force, quiet, record_kind, record_path, record_images, replay_path,
        zero_offset, refine, ins_hfov_deg, register_hfov_deg, segmentor_name, segmentor_checkpoint, detector_name,
        detector_checkpoint, day, plan_from, scene_seed):
    """Inspect a simulated scene: segment, partition, track, point, capture, detect; score against truth.

    With --replay BAG, run the pipeline on a recorded flight instead (no simulator, no ground truth).
    Captures and events are written as they happen; Ctrl-C or SIGTERM ends the run early with its folder
    complete (summary.json "finished": false, the recording closed) and exit status 130 / 143."""
    from tqdm import tqdm

    from microinspect.io.calibration_file import load_calibration
    from microinspect.io.config import load_config
    from microinspect.io.run_folder import GracefulStop, check_dir_creatable, prepare_out_dir
    from microinspect.sim.session import RunSpec, run_inspection, sim_config

    given = click.get_current_context().get_parameter_source
    if refine is False and register_hfov_deg is not None:
        raise ConfigError("--register-hfov estimates the zero-offset at a wider zoom first: it needs the online "
                          "refinement that --no-refine turns off; drop one of them")
    if register_hfov_deg is not None and not register_hfov_deg > ins_hfov_deg:
        raise ConfigError(f"--register-hfov {register_hfov_deg:g} deg: registration is done at a wider zoom than "
                          f"--ins-hfov {ins_hfov_deg:g} deg (the paper registers at 12 deg, then zooms in); give "
                          f"one above {ins_hfov_deg:g}")
    if gimbal != "mavlink" and given("mavlink_profile") is not click.core.ParameterSource.DEFAULT:
        raise ConfigError("--mavlink-profile sets the autopilot the simulator plays over MAVLink: it needs "
                          "--gimbal mavlink")
    overrides = {"feedback": False} if no_feedback else {}
    if refine is not None or register_hfov_deg is not None:
        overrides["refine.enabled"] = bool(refine or register_hfov_deg is not None)
    components = {"segmentor": (segmentor_name, segmentor_checkpoint), "detector": (detector_name, detector_checkpoint)}
    images_given = given("record_images") is not click.core.ParameterSource.DEFAULT
    _check_option_pairs(record_kind, record_path, images_given, replay_path, plan_from)
    if replay_path is not None:
        _replay(replay_path, config_path, overrides, calibration, out_dir, force, components)
        return
    cfg = _with_components(load_config(config_path, overrides), components)
    from microinspect.io.calibration_file import zero_offset_from_file

    used = _calibration_read(cfg, config_path, calibration)
    model, doc = load_calibration(used[1]) if used else (None, None)
    start_offset = None
    if doc is not None and doc.gimbal_zero_offset_deg is not None:
        z = zero_offset_from_file(doc)
        start_offset = (z.pan_deg, z.tilt_deg)
    pushes = tuple(_parse_disturbance(d, 10.0) for d in disturbances)
    _check_day_and_plan(day, plan_from, out_dir, scene, scene_seed)
    if force:  # before anything is emptied: --force must not delete what the run reads
        _refuse_inputs_in_out(out_dir, _inputs(cfg, config_path, calibration, plan_from=plan_from))
    spec = RunSpec(scene=scene, gps_noise_m=gps_noise_m, seed=seed, disturbances=pushes, pipeline=cfg,
                   gimbal=gimbal, mavlink_profile=mavlink_profile, calibration=model, nav_rate_hz=nav_rate_hz, max_time_s=max_time_s,
                   zero_offset_deg=_parse_pair(zero_offset, "--zero-offset"), ins_hfov_deg=ins_hfov_deg,
                   register_hfov_deg=register_hfov_deg, calibration_zero_offset_deg=start_offset, day=day,
                   plan_from=plan_from, sim={"scene_seed": scene_seed})
    sim_config(spec)  # an unknown scene, a negative seed or a rate out of range: refused before the folder is touched
    from microinspect.sim.render import import_mujoco

    import_mujoco()  # the simulator's extra, before anything is started or emptied
    check_dir_creatable(out_dir)  # creating nothing: a file in the way, no permission
    if not force and Path(out_dir).is_dir() and any(Path(out_dir).iterdir()):
        prepare_out_dir(out_dir)  # refuses a used folder at once (without --force it empties nothing)
    recorder = _recorder(record_kind, record_path, out_dir, force, record_images)
    bar = None if quiet else tqdm(total=int(max_time_s), unit="sim s", mininterval=1.0, leave=False,
                                  desc=f"{scene} run", bar_format="{desc}: {n_fmt}/{total_fmt} sim s [{elapsed}]")

    def progress(t, total):
        if bar is not None and int(t) > bar.n:
            bar.update(int(min(t, total)) - bar.n)

    with GracefulStop() as stop:
        try:
            # the folder is made or emptied once the run has checked every input (calibration, components, plan)
            result = run_inspection(spec, out_dir, progress=progress, record=recorder, stop=stop,
                                    prepare=lambda: prepare_out_dir(out_dir, force=force))
        finally:
            if bar is not None:
                bar.close()
            if recorder is not None:
                recorder.close()
    s = result.summary
    stats = getattr(recorder, "stats", None)
    if callable(stats) and stats() is not None:  # the recording's size and rate, in the run's summary too
        from microinspect.io.run_folder import write_json_atomic

        s["recording"] = stats()
        write_json_atomic(Path(out_dir) / "summary.json", s, indent=1, default=str)
    click.echo(format_summary(s))
    click.echo(f"run folder: {Path(out_dir)}")
    click.echo(report_line(out_dir))
    if recorder is not None:
        r = s.get("recording") or {}
        rate = "" if not r.get("bytes_per_s") else (f" ({r['bytes'] / 1e6:.1f} MB, {r['bytes_per_s'] / 1e6:.2f} MB "
                                                    f"per recorded second, {r['compression']})")
        click.echo(f"recording: {recorder.path}{rate}")
    click.echo(json.dumps({k: s[k] for k in ("scene", "seed", "gps_noise_m", "feedback", "captured_coverage",
                                             "footprint_coverage", "true_error_mean_deg", "measured_error_mean_deg",
                                             "micro_targets_found", "micro_targets_present")}))
    if stop.signal_name is not None:
        click.echo(stopped_line(stop.signal_name, s, f"up to {s['sim_time_s']:.1f} s sim"), err=True)
        sys.exit(stop.exit_code)


def stopped_line(signal_name: str, summary: dict, progress: str) -> str:
    """What the run says on stderr after SIGINT/SIGTERM, as its summary has it: stopped early (``progress``, e.g.
    ``up to 10.7 s sim``), or, where the signal came after the run had ended (its summary says
    ``"interrupted": null``), that the run had ended and its folder was finished all the same."""
    if summary.get("interrupted") is None:
        finished = "true" if summary.get("finished") else "false"
        return (f"{signal_name} came after the run had ended: its folder was finished all the same (summary.json "
                f"\"finished\": {finished}, \"interrupted\": null)")
    return f"stopped by {signal_name}: the run folder is complete {progress} (summary.json \"finished\": false)"


def _check_option_pairs(record_kind, record_path, images_given: bool, replay_path, plan_from) -> None:
    """Refuse options that would be silently ignored with the others given."""
    if replay_path is not None:
        for given, option in ((record_kind is not None, "--record"), (record_path is not None, "--record-path"),
                              (images_given, "--record-images")):
            if given:
                raise ConfigError(f"{option} and --replay do not go together: a replay reads a recording")
        if plan_from is not None:
            raise ConfigError(f"--plan-from {plan_from} and --replay do not go together: a replay runs on the "
                              "recorded flight, which made its own partition; drop --plan-from (or fly the plan "
                              "again with 'run --plan-from' on the simulator)")
        return
    if record_kind is None and record_path is not None:
        raise ConfigError("--record-path needs --record bag or --record rerun")
    if record_kind != "bag" and images_given:
        raise ConfigError("--record-images needs --record bag (it sets how the bag stores the inspection images)"
                          + ("" if record_kind is None else f", not --record {record_kind}"))


def _calibration_read(cfg, config_path, calibration, *, replay=False) -> tuple[str, str] | None:
    """(what, path) of the calibration file the run reads: --calibration, else the configuration's (a replay
    reads that from a --config only; without either it takes the bag's); None when it reads none."""
    if calibration:
        return "--calibration file", calibration
    if cfg is not None and cfg.calibration and (not replay or config_path):
        return "calibration file of the configuration", cfg.calibration
    return None


def _inputs(cfg, config_path, calibration, *, plan_from=None, replay=False) -> list[tuple[str, str]]:
    """(what, path) of every file or folder the run reads: the configuration, the calibration
    (:func:`_calibration_read`), the components' checkpoints and the --plan-from folder."""
    used = _calibration_read(cfg, config_path, calibration, replay=replay)
    found = [("--config file", config_path), *([used] if used else []), ("--plan-from folder", plan_from)]
    if cfg is not None:
        from microinspect.interfaces import registry

        for kind, comp, needed in registry.component_slots(cfg):
            ckpt = comp.params.get("checkpoint") if needed else None
            if isinstance(ckpt, str | Path) and str(ckpt):
                found.append((f"{kind} checkpoint", ckpt))
    return [(what, str(p)) for what, p in found if p is not None]


def _refuse_inputs_in_out(out_dir, inputs) -> None:
    """With --force: refuse, before anything is emptied, an input that lies in the --out folder (the emptying
    would delete it) or a --plan-from folder that holds --out (it would delete part of that run)."""
    import os

    out = Path(out_dir).resolve()
    for what, path in inputs:
        p = Path(path)
        where = {p.resolve(), Path(os.path.abspath(p)).parent.resolve() / p.name}  # the file, and its entry (a link)
        if any(out == q or out in q.parents for q in where):
            raise ConfigError(f"--out {out_dir} holds the {what} {path}: --force would delete it; move it out of "
                              f"{out_dir} or choose another --out")
        if what == "--plan-from folder" and p.resolve() in out.parents:
            raise ConfigError(f"--out {out_dir} lies in the --plan-from folder {path}: --force would delete part "
                              "of that run; choose an --out outside it")


def _check_recording_path(target: Path, out_dir) -> None:
    """Say in one line, before the run folder is made, when the recording's folder cannot be made or written
    (``--record-path /proc/nope/x``). A recording in the run folder is checked with it, creating nothing; one
    elsewhere by making its missing folders and a probe file there, all removed again."""
    import os

    from microinspect.io.run_folder import check_dir_creatable

    parent = Path(os.path.abspath(target)).parent
    out = Path(out_dir).resolve()
    if parent.resolve() == out or out in parent.resolve().parents:
        check_dir_creatable(parent, option="--record-path")
        return
    made = []
    try:
        base = parent
        while not base.exists() and base != base.parent:
            made.append(base)
            base = base.parent
        if not base.is_dir():
            raise NotADirectoryError(20, f"a file is in the way: {base}")
        for d in reversed(made):
            d.mkdir()
        probe = parent / ".microinspect-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ConfigError(f"--record-path {target}: cannot write the recording in {parent} ({e.strerror or e}); "
                          "choose a writable path") from None
    finally:
        for d in made:  # innermost first; only what this check made, and only while empty
            try:
                d.rmdir()
            except OSError:
                pass


def _check_day_and_plan(day: int, plan_from, out_dir, scene: str | None = None, scene_seed: int = 0) -> None:
    """``--day`` in range and a ``--plan-from`` folder that holds a plan, is not the folder to be written and, when
    the simulator flew it, is of the same scene and scene seed (another surface's plan cannot be re-found: the
    run would say so only in its events and partition afresh)."""
    from microinspect.sim.days import MAX_DAY

    if not 0 <= day <= MAX_DAY:
        raise ConfigError(f"--day: expected 0..{MAX_DAY} days after the scene as built, got {day}")
    if plan_from is None:
        return
    if Path(plan_from).resolve() == Path(out_dir).resolve():
        raise ConfigError(f"--plan-from {plan_from} is the --out folder: write the new run to another folder")
    from microinspect.pipeline.plan_from import load_plan

    load_plan(plan_from)  # before the simulator starts: a folder without a plan is refused with its version
    from microinspect.report.compare_truth import simulated_surface

    was = simulated_surface(plan_from)
    if was is not None and scene is not None:
        if was != (scene, int(scene_seed)):
            raise ConfigError(f"--plan-from {plan_from} is a run of the simulator's {was[0]} (scene seed {was[1]}), "
                              f"not of the {scene} (scene seed {scene_seed}): its windows are on another surface; "
                              f"fly --scene {was[0]} --scene-seed {was[1]}, or plan afresh without --plan-from")


def _with_components(cfg, components: dict):
    """``--segmentor/--detector NAME`` replace the configured backend whole (its parameters belong to it);
    a checkpoint option alone sets the configured backend's checkpoint."""
    from microinspect.interfaces import registry
    from microinspect.interfaces.config import ComponentConfig

    update = {}
    for kind, (name, ckpt) in components.items():
        if name is not None:
            update[kind] = ComponentConfig(name=name, params={"checkpoint": ckpt} if ckpt else {})
        elif ckpt is not None:
            old = getattr(cfg, kind)
            update[kind] = ComponentConfig(name=old.name, params={**old.params, "checkpoint": ckpt})
        if kind in update:  # before the simulator starts: a checkpoint the backend cannot load, an unknown name
            registry.check_params(kind, update[kind].name, update[kind].params)
    return cfg.model_copy(update=update) if update else cfg


def _parse_pair(text: str | None, option: str) -> tuple[float, float]:
    if not text:
        return (0.0, 0.0)
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{option}: expected two numbers PAN,TILT in degrees (e.g. 1.3,-1.0), got {text!r}") from None
    return (a, b)


def _recorder(kind, path, out_dir, force=False, images="raw"):
    """The ``record`` hook for ``--record`` (None without it); it fails before the run when it cannot record
    (a recording inside ``out_dir`` goes with the folder that ``--force`` empties; one elsewhere is never
    overwritten). The recording opens with the run, once the folder is ready."""
    if kind is None:  # (--record-path alone is refused with the other option pairs)
        return None
    target = Path(path) if path else Path(out_dir) / ("flight.mcap" if kind == "bag" else "flight.rrd")
    inside = Path(out_dir).resolve() in target.resolve().parents
    _check_recording_path(target, out_dir)  # before the run folder is made: the recording opens with the run
    if kind == "bag":
        from microinspect.sim.recording import BagRunRecorder

        return BagRunRecorder(target, overwrite=force and inside, ins_compression="png" if images == "png" else None)
    from microinspect.io.rerun_log import RerunRunRecorder

    return RerunRunRecorder(target, overwrite=force and inside)


def _replay(bag, config_path, overrides, calibration, out_dir, force, components=None) -> None:
    from microinspect.io.calibration_file import load_calibration
    from microinspect.io.config import load_config
    from microinspect.io.run_folder import check_dir_creatable, prepare_out_dir
    from microinspect.pipeline.replay import recorded_config, replay_bag

    cfg = load_config(config_path, overrides) if config_path else None
    if cfg is None:  # the configuration the bag was recorded with, else the defaults
        rec = recorded_config(bag)
        cfg = load_config(None, overrides) if rec is None else rec.model_copy(update=overrides)
    cfg = _with_components(cfg, components or {})  # --segmentor/--detector apply to a replay too
    used = _calibration_read(cfg, config_path, calibration, replay=True)
    model = load_calibration(used[1])[0] if used else None
    if force:
        _refuse_inputs_in_out(out_dir, [("recording", str(bag)), *_inputs(cfg, config_path, calibration, replay=True)])
    from microinspect.interfaces import registry

    # Built here once, before the bag is opened and the folder made, so that a backend its parameters cannot build
    # is refused first; replay_bag builds them again from the configuration tuned to the bag's scene.
    registry.make_components(cfg)
    check_dir_creatable(out_dir)  # creating nothing yet: what the bag records is checked first
    if not force and Path(out_dir).is_dir() and any(Path(out_dir).iterdir()):
        prepare_out_dir(out_dir)  # refuses a used folder at once (without --force it empties nothing)
    from microinspect.io.run_folder import GracefulStop
    from microinspect.report import attach_report

    with GracefulStop() as stop:  # Ctrl-C or SIGTERM ends the replay with its folder complete
        s = replay_bag(bag, out_dir, config=cfg, model=model, on_written=attach_report,
                       prepare=lambda: prepare_out_dir(out_dir, force=force), stop=stop)
    click.echo(format_replay_summary(s))
    click.echo(format_angular_error_table(Path(out_dir) / "angular_errors.csv"))
    click.echo(f"run folder: {Path(out_dir)}")
    click.echo(report_line(out_dir))
    click.echo(json.dumps({k: s[k] for k in ("source", "captures", "windows_planned", "revisits",
                                             "est_error_mean_deg", "same_captures_as_recorded")}))
    if stop.signal_name is not None:
        click.echo(stopped_line(stop.signal_name, s, f"after {s.get('frames', 0)} of the bag's navigation frames"),
                   err=True)
        sys.exit(stop.exit_code)


def report_line(out_dir) -> str:
    """Where the run's report is and what it found, in one line (or that none was written, and how to build it)."""
    html = Path(out_dir) / "report.html"
    try:
        doc = json.loads((Path(out_dir) / "report" / "report.json").read_text())
    except (OSError, ValueError):
        doc = None
    if not html.is_file() or not isinstance(doc, dict):
        return f"report: none in {out_dir} (a warning above says why, if the run wrote one); build it with " \
               f"'microinspect report {out_dir}'"
    off = len(doc.get("off_surface") or [])
    cov = (doc.get("resolution") or {}).get("coverage_at_resolution")
    return (f"report: {html} (open it in a browser): {len(doc.get('findings') or [])} findings"
            + (f" ({off} detections off the surface left out)" if off else "")
            + ("" if cov is None else f", coverage at resolution {cov:.3f}"))


def format_angular_error_table(csv_path: Path, limit: int = 40) -> str:
    """The automatic angular-error table of a run folder (the paper's metric per capture, no hand annotation)."""
    import csv

    if not csv_path.exists():
        return ""
    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    lines = ["automatic angular error per capture (deg): estimated from the model, measured by registration",
             f"{'task':>5} {'sweep':>5} {'stamp s':>9} {'estimated':>9} {'measured':>9}  note"]
    for r in rows[:limit]:
        note = "" if r["measured_error_deg"] else (r["reason"] or "").replace("no measurement: ", "")[:48]
        lines.append(f"{r['task']:>5} {r['sweep']:>5} {float(r['stamp_s']):9.3f} {r['est_error_deg'] or '-':>9} "
                     f"{r['measured_error_deg'] or '-':>9}  {note}")
    if len(rows) > limit:
        lines.append(f"... {len(rows) - limit} more in {csv_path}")
    return "\n".join(lines)


def format_replay_summary(s: dict) -> str:
    """The replay summary (no ground truth) as an aligned table."""
    def deg(x):
        return "-" if x is None else f"{x:.3f} deg"

    same = "-" if not s["recorded_captures"] else ("yes" if s["same_captures_as_recorded"] else "no")
    rows = [
        ("source", s["source"]),
        ("frames (unpaired images)", f"{s['frames']} ({s['unpaired_images']})"),
        ("feedback", "on" if s["feedback"] else "off (open loop)"),
        ("captures", str(s["captures"])),
        ("windows / failed / revisits", f"{s['windows_planned']} / {s['windows_failed']} / {s['revisits']}"),
        ("partitions / sweeps / track losses", f"{s['partitions']} / {s['sweeps']} / {s['track_losses']}"),
        ("estimated error mean / max", f"{deg(s['est_error_mean_deg'])} / {deg(s['est_error_max_deg'])}"),
        ("measured error mean / median / max",
         f"{deg(s['measured_error_mean_deg'])} / {deg(s['measured_error_median_deg'])} / "
         f"{deg(s['measured_error_max_deg'])} ({s['registered_captures']}/{s['registration_tried']} registered)"),
        ("same captures as recorded", f"{same} ({s['recorded_captures']} recorded)"),
        ("events", ", ".join(f"{k} {v}" for k, v in sorted(s["events"].items())) or "-"),
        ("wall time", f"{s['wall_time_s']:.1f} s"),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def _measured(s: dict) -> str:
    reg = s.get("registration") or {}
    if not reg.get("captures"):
        return "-"
    m = s.get("measured_error_mean_deg")
    med = reg.get("error_median_px")
    extra = "" if med is None else f", registration error median {med:.3f} nav px vs truth"
    return (f"{'-' if m is None else f'{m:.3f} deg'} ({reg['measured']}/{reg['captures']} captures measured"
            f"{extra})")


def _zero_offset_text(s: dict) -> str:
    z = s.get("zero_offset") or {}
    inj = z.get("injected_deg") or {}
    parts = []
    if inj.get("pan") or inj.get("tilt"):
        parts.append(f"injected {inj['pan']:+.2f}/{inj['tilt']:+.2f} deg")
    est = z.get("estimated_deg")
    if est:
        sd = z.get("sigma_deg") or [float("nan")] * 2
        parts.append(f"estimated {est['pan_deg']:+.3f}/{est['tilt_deg']:+.3f} deg (sigma {sd[0]:.3f}/{sd[1]:.3f}, "
                     f"{z.get('accepted')} used, {z.get('rejected')} rejected)")
    elif z.get("applied_deg"):
        a = z["applied_deg"]
        parts.append(f"applied {a['pan_deg']:+.3f}/{a['tilt_deg']:+.3f} deg (from the calibration)")
    return ", ".join(parts) or "-"


def _components_text(s: dict) -> str:
    """``name (checkpoint file)`` of the run's segmentor and detector."""
    comps = s.get("components") or {}

    def one(kind):
        c = comps.get(kind)
        if c is None:
            return "-"
        ck = (c.get("params") or {}).get("checkpoint")
        return c["name"] if not ck else f"{c['name']} ({Path(str(ck)).name})"

    return f"{one('segmentor')} / {one('detector')}"


def _plan_from_text(s: dict) -> str:
    r = s.get("plan_from_result")
    if r is None:
        return "not used (the run ended before it partitioned)"
    return r["message"] if r["kind"] == "plan_from" else f"NOT RE-FOUND: {r['message']}"


def format_summary(s: dict) -> str:
    def pct(x):
        return "-" if x is None else f"{100 * x:.1f}%"

    def deg(x):
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f} deg"

    rows = [
        ("scene / seed", f"{s['scene']} / {s['seed']}"),
        ("GPS noise", f"{s['gps_noise_m']:g} m"),
        ("feedback", "on" if s["feedback"] else "off (open loop)"),
        ("segmentor / detector", _components_text(s)),
        ("captured coverage", pct(s["captured_coverage"])),
        ("footprint coverage", pct(s["footprint_coverage"])),
        ("captures (sharp)", f"{s['captures']} ({s['sharp_captures']})"),
        ("windows / failed / revisits", f"{s['windows_planned']} / {s['windows_failed']} / {s['revisits']}"),
        ("partitions / sweeps / track losses", f"{s['partitions']} / {s['sweeps']} / {s['track_losses']}"),
        *([("plan from", _plan_from_text(s))] if s.get("plan_from") else []),
        ("true pointing error mean / max", f"{deg(s['true_error_mean_deg'])} / {deg(s['true_error_max_deg'])}"),
        ("estimated error mean / max", f"{deg(s['est_error_mean_deg'])} / {deg(s['est_error_max_deg'])}"),
        ("measured error mean (registered)", _measured(s)),
        ("zero-offset", _zero_offset_text(s)),
        ("micro-targets found / present", f"{s['micro_targets_found']} / {s['micro_targets_present']}"),
        ("false detections", str(s["false_detections"])),
        ("collisions", str(s["collisions"])),
        ("sweep time", "-" if s["sweep_time_s"] is None else f"{s['sweep_time_s']:.1f} s sim"),
        ("wall time", f"{s['wall_time_s']:.1f} s"),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)
