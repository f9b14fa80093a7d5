"""``microinspect calibrate``: dual-camera extrinsic calibration, ``calibrate synth`` for synthetic samples, and
``calibrate refine`` for the gimbal zero-offset measured in a flight.

Thin wrappers: :func:`microinspect.calibration.tool.run_calibration`,
:func:`microinspect.calibration.tool.write_synthetic_folder` and :func:`microinspect.pipeline.offset_fit.fit_offsets`
do the work; these commands parse options and print.
"""

from __future__ import annotations

import click

from microinspect.errors import InputError

_METHODS = ("auto", "joint-mounting", "joint", "paper", "opencv-handeye")


def _target(marker: str | None, charuco: str | None):
    from microinspect.calibration.targets import MarkerTarget
    from microinspect.calibration.tool import parse_charuco_spec, parse_marker_spec

    if marker and charuco:
        raise click.UsageError("give either --marker or --charuco, not both")
    if charuco:
        return parse_charuco_spec(charuco)
    if marker:
        return parse_marker_spec(marker)
    return MarkerTarget()


def _range(text: str, what: str) -> tuple[float, float]:
    parts = text.split(":")
    try:
        lo, hi = (float(parts[0]), float(parts[-1])) if len(parts) in (1, 2) else (None, None)
    except ValueError:
        lo = hi = None
    if lo is None:
        raise InputError(f"{what}: expected MIN:MAX or one number, got {text!r}")
    return lo, hi


_TARGET_OPTIONS = [
    click.option("--marker", metavar="DICT:ID:SIDE", help="Single ArUco marker, side in metres "
                 "[default: DICT_4X4_50:23:0.185]."),
    click.option("--charuco", metavar="SX:SY:SQUARE:MARKER:DICT",
                 help="ChArUco board: squares across and down, square and marker size in metres, dictionary "
                      "(e.g. 5:4:0.08:0.06:DICT_4X4_50)."),
]


def _with_target_options(f):
    for opt in reversed(_TARGET_OPTIONS):
        f = opt(f)
    return f


@click.group(invoke_without_command=True, context_settings={"max_content_width": 110})
@click.option("--samples", "samples_path", type=click.Path(), metavar="DIR|BAG",
              help="Sample folder (images + samples.csv) or rosbag2 directory.")
@click.option("--nav-info", type=click.Path(), help="camera_info YAML of the navigation camera.")
@click.option("--ins-info", type=click.Path(), help="camera_info YAML of the inspection camera.")
@_with_target_options
@click.option("--method", type=click.Choice(_METHODS), default="auto", show_default=True,
              help="auto: joint refinement with the mounting terms the samples can determine (chosen by the "
                   "estimated pointing error, each fixed term named); joint-mounting: with all six mounting "
                   "terms; joint: without them; paper: the "
                   "paper's averaging; opencv-handeye: OpenCV's robot-world hand-eye solver.")
@click.option("-o", "--output", type=click.Path(), help="Calibration file to write (YAML).")
@click.option("--force", is_flag=True, help="Overwrite an existing calibration file.")
@click.option("--accept-poor", is_flag=True,
              help="Write the result even when it is implausible (reprojection RMS above 5 px, or the navigation "
                   "camera more than 1 m from the gimbal); it is refused otherwise.")
@click.option("--report", "report_dir", type=click.Path(), metavar="DIR",
              help="Write PNGs of rejected and a few accepted samples (detected and reprojected corners).")
@click.option("--nav-topic", help="rosbag2: navigation image topic (Image or CompressedImage).")
@click.option("--ins-topic", help="rosbag2: inspection image topic (Image or CompressedImage).")
@click.option("--gimbal-topic", help="rosbag2: gimbal attitude (QuaternionStamped or Vector3Stamped roll/pitch/yaw).")
@click.option("--vehicle-topic", help="rosbag2: vehicle attitude (QuaternionStamped, PoseStamped or Imu).")
@click.option("--placement-topic", help="rosbag2: integer placement id (std_msgs Int32, ...); default: found "
                                        "from the target's position in the navigation image.")
@click.option("--gimbal-reference", type=click.Choice(["auto", "body", "horizon", "earth"]), default="auto",
              show_default=True, help="rosbag2: frame the gimbal attitude is relative to (auto: horizon when a "
                                      "vehicle topic is given, else body).")
@click.option("--gimbal-angles", "gimbal_unit", type=click.Choice(["deg", "rad"]), default="deg", show_default=True,
              help="rosbag2: unit of Vector3Stamped gimbal angles.")
@click.option("--vehicle-frame", type=click.Choice(["ned", "enu"]), default="ned", show_default=True,
              help="rosbag2: vehicle attitude convention (ned: PX4 FRD-in-NED; enu: ROS FLU-in-ENU).")
@click.option("--slop", "slop_s", type=float, default=0.05, show_default=True,
              help="rosbag2: largest time difference between the two images of a sample, seconds.")
@click.option("--steady", "steady_s", type=float, default=0.5, show_default=True,
              help="rosbag2: how long the gimbal must have held still before a sample, seconds.")
@click.option("--steady-tol", "steady_tol_deg", type=float, default=0.1, show_default=True,
              help="rosbag2: how much the gimbal reading may wander while holding still, degrees.")
@click.pass_context
def calibrate(ctx, samples_path, nav_info, ins_info, marker, charuco, method, output, force, accept_poor, report_dir,
              nav_topic, ins_topic, gimbal_topic, vehicle_topic, placement_topic, gimbal_reference, gimbal_unit,
              vehicle_frame, slop_s, steady_s, steady_tol_deg):
    """Calibrate G_T_N (and the inspection camera's mounting) from target samples.

    The protocol: place the marker (or board) in several positions across the navigation view; at each, step
    the gimbal through a few orientations (vary pan and tilt) while marker and drone stay still. Record images
    and gimbal angles into a folder with samples.csv, or into a rosbag2. See docs/calibration.md.

    \b
    Example:
      microinspect calibrate --samples calib/ --nav-info nav.yaml --ins-info ins.yaml -o calib.yaml
      microinspect calibrate synth --out synth/   # a synthetic sample folder to try it on
      microinspect calibrate refine --from runs/tree-0 -o calib-refined.yaml   # zero-offset from a flight
    """
    if ctx.invoked_subcommand is not None:
        return
    missing = [flag for flag, v in (("--samples", samples_path), ("--nav-info", nav_info),
                                    ("--ins-info", ins_info), ("-o/--output", output)) if not v]
    if missing:
        raise click.UsageError(f"missing {', '.join(missing)} (or use a subcommand: collect, synth, refine)")
    from microinspect.calibration.tool import BagOptions, looks_like_bag, run_calibration, summary_lines
    from microinspect.io.run_folder import check_writable_file

    check_writable_file(output, option="-o/--output")  # before minutes of detection, not after
    if report_dir:
        from microinspect.io.run_folder import check_dir_creatable

        check_dir_creatable(report_dir, option="--report")
    target = _target(marker, charuco)
    bag_topics = None
    if looks_like_bag(samples_path):
        need = [f for f, v in (("--nav-topic", nav_topic), ("--ins-topic", ins_topic),
                               ("--gimbal-topic", gimbal_topic)) if not v]
        if need:
            raise click.UsageError(f"{samples_path} is a rosbag2: name its topics ({', '.join(need)})")
        from microinspect.calibration.bag_samples import BagTopics

        bag_topics = BagTopics(nav_image=nav_topic, ins_image=ins_topic, gimbal=gimbal_topic, vehicle=vehicle_topic,
                               placement=placement_topic, gimbal_reference=gimbal_reference,
                               gimbal_angles_unit=gimbal_unit, vehicle_frame=vehicle_frame)
    tool = run_calibration(
        samples_path, nav_info, ins_info, target, output=output, method=method, force=force,
        report_dir=report_dir, bag_topics=bag_topics,
        bag_options=BagOptions(slop_s=slop_s, steady_s=steady_s, steady_tol_deg=steady_tol_deg), progress=True,
        accept_poor=accept_poor,
    )
    for line in summary_lines(tool):
        click.echo(line)
    if tool.report_files:
        click.echo(f"report    {len(tool.report_files)} PNG(s) in {report_dir}")
    click.echo(f"written   {tool.output}")


@calibrate.command("synth")
@click.option("--out", "out_dir", type=click.Path(), required=True, help="Folder to write the samples into.")
@_with_target_options
@click.option("--placements", type=int, default=5, show_default=True, help="Target placements.")
@click.option("--orientations", type=int, default=4, show_default=True, help="Gimbal orientations per placement.")
@click.option("--distance-m", "distance", default="2:3", show_default=True, metavar="MIN:MAX",
              help="Target distance from the navigation camera, metres.")
@click.option("--noise-px", type=float, default=0.0, show_default=True,
              help="Random displacement (std, pixels) of the rendered target's outer corners in each image.")
@click.option("--image-noise", type=float, default=2.0, show_default=True, help="Image noise, grey levels (std).")
@click.option("--blur-px", type=float, default=0.5, show_default=True, help="Gaussian blur, pixels (std).")
@click.option("--pan-offset-deg", type=float, default=0.0, show_default=True, help="Gimbal pan zero-offset.")
@click.option("--tilt-offset-deg", type=float, default=0.0, show_default=True, help="Gimbal tilt zero-offset.")
@click.option("--mounting-roll-deg", type=float, default=0.0, show_default=True,
              help="Inspection camera roll on the gimbal (about its optical axis), as the summary reports it.")
@click.option("--vehicle-roll-deg", type=float, default=0.0, show_default=True,
              help="Vehicle roll on uneven ground: angles are then written horizon-relative.")
@click.option("--vehicle-pitch-deg", type=float, default=0.0, show_default=True,
              help="Vehicle pitch on uneven ground: angles are then written horizon-relative.")
@click.option("--nav-hfov-deg", type=float, default=120.0, show_default=True,
              help="Navigation camera horizontal FOV (640x480; the simulation rig).")
@click.option("--ins-hfov-deg", type=float, default=12.0, show_default=True,
              help="Inspection camera horizontal FOV (1280x720; the simulation rig).")
@click.option("--nav-info", type=click.Path(exists=True, dir_okay=False),
              help="Use this camera_info for the navigation camera instead (its distortion is rendered).")
@click.option("--ins-info", type=click.Path(exists=True, dir_okay=False),
              help="Use this camera_info for the inspection camera instead.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option("--force", is_flag=True, help="Empty --out first when it already holds files (else it is refused).")
def synth(out_dir, marker, charuco, placements, orientations, distance, noise_px, image_noise, blur_px,
          pan_offset_deg, tilt_offset_deg, mounting_roll_deg, vehicle_roll_deg, vehicle_pitch_deg, nav_hfov_deg,
          ins_hfov_deg, nav_info, ins_info, seed, force):
    """Write a synthetic sample folder with a known truth (truth.yaml) to try the tool on.

    \b
    Then:  microinspect calibrate --samples OUT --nav-info OUT/nav.yaml --ins-info OUT/ins.yaml -o calib.yaml
    and compare calib.yaml with OUT/truth.yaml.
    """
    from pathlib import Path

    import numpy as np

    from microinspect.calibration.tool import nav_attitude_deg, write_synthetic_folder
    from microinspect.geometry.camera import Intrinsics
    from microinspect.io.camera_info import load_camera_info
    from microinspect.io.run_folder import check_dir_creatable, prepare_out_dir

    target = _target(marker, charuco)
    K_nav = load_camera_info(nav_info) if nav_info else Intrinsics.from_hfov(640, 480, nav_hfov_deg)
    K_ins = load_camera_info(ins_info) if ins_info else Intrinsics.from_hfov(1280, 720, ins_hfov_deg)
    check_dir_creatable(out_dir)  # creating nothing: a file in the way, no permission
    if not force and Path(out_dir).is_dir() and any(Path(out_dir).iterdir()):
        prepare_out_dir(out_dir)  # refuses a used folder at once (without --force it empties nothing)
    res = write_synthetic_folder(
        out_dir, np.random.default_rng(seed), target, K_nav, K_ins, placements=placements,
        orientations=orientations, distance_m=_range(distance, "--distance-m"), corner_noise_px=noise_px,
        image_noise_sigma=image_noise, blur_sigma_px=blur_px, pan_offset_deg=pan_offset_deg,
        tilt_offset_deg=tilt_offset_deg, mounting_roll_deg=mounting_roll_deg, vehicle_roll_deg=vehicle_roll_deg,
        vehicle_pitch_deg=vehicle_pitch_deg, force=force, progress=True,
        prepare=lambda: prepare_out_dir(out_dir, force=force),  # once the scenario has checked the arguments
    )
    att = nav_attitude_deg(res.truth.G_T_N)
    t_mm = res.truth.G_T_N.t * 1000.0
    click.echo(f"wrote     {res.samples} samples to {res.folder} ({res.detected_both} with the {target.kind} "
               "found in both images)")
    click.echo(f"truth     G_T_N roll {att['roll_deg']:+.3f} pitch {att['pitch_deg']:+.3f} "
               f"yaw {att['yaw_deg']:+.3f} deg, x {t_mm[0]:+.1f} y {t_mm[1]:+.1f} z {t_mm[2]:+.1f} mm (truth.yaml)")
    for w in res.warnings:
        click.echo(f"warning   {w}")
    click.echo(f"next      microinspect calibrate --samples {res.folder} --nav-info {res.folder}/nav.yaml "
               f"--ins-info {res.folder}/ins.yaml -o calib.yaml")


@calibrate.command("refine")
@click.option("--from", "run_dir", type=click.Path(), required=True, metavar="RUN_DIR",
              help="Run folder with measurements.jsonl (registered captures) and calibration.yaml.")
@click.option("--calibration", "calibration_path", type=click.Path(), metavar="FILE",
              help="The calibration the run used [default: RUN_DIR/calibration.yaml].")
@click.option("-o", "--out", "output", type=click.Path(), required=True, help="Calibration file to write (YAML).")
@click.option("--force", is_flag=True, help="Overwrite an existing calibration file.")
@click.option("--mounting", is_flag=True,
              help="Also estimate a small mounting rotation of the inspection camera (needs widely varied tilt).")
def refine(run_dir, calibration_path, output, force, mounting):
    """Refine the gimbal zero-offset (and optionally the camera mounting) from a flight's registered captures.

    Fits the pan/tilt zero-offset to every registered capture of the run (robust least squares) and writes a
    copy of the calibration with gimbal_zero_offset_deg updated. See docs/calibration.md.

    \b
    Example:
      microinspect calibrate refine --from runs/tree-0 -o calib-refined.yaml
    """
    import math
    from pathlib import Path

    from microinspect.errors import CalibrationError
    from microinspect.io.calibration_file import (
        load_calibration,
        save_calibration,
        with_zero_offset,
        zero_offset_from_file,
    )
    from microinspect.pipeline.bias_measurements import load_measurements
    from microinspect.pipeline.offset_fit import fit_offsets

    run = Path(run_dir)
    if not run.is_dir():
        raise InputError(f"run folder not found: {run}")
    from microinspect.io.run_folder import refuse_fly_session

    refuse_fly_session(run, needs="measurements.jsonl", what="--from ")  # its inspections are the run folders
    cal_path = Path(calibration_path) if calibration_path else run / "calibration.yaml"
    if not cal_path.is_file():
        raise CalibrationError(f"calibration file not found: {cal_path}; pass the one the run used with --calibration")
    from microinspect.io.run_folder import check_writable_file

    out = check_writable_file(output, option="-o/--out")
    if out.exists() and not force:
        raise CalibrationError(f"{out} exists; pass --force to overwrite it or choose another output path")
    model, doc = load_calibration(cal_path)
    before = zero_offset_from_file(doc)
    torn: list[str] = []  # a last line cut short (a killed run) is skipped: said, not silently
    measurements = load_measurements(run / "measurements.jsonl", warnings=torn)
    for w in torn:
        click.echo(f"warning: {w}", err=True)
    fit = fit_offsets(model, measurements, initial=before, estimate_mounting=mounting)
    after = fit.offset
    note = (f"refined from {run}: {fit.n_measurements} measurements, {fit.n_inliers} inliers, rms "
            f"{fit.residual_rms_px:.2f} px; zero-offset pan {after.pan_deg:+.3f} tilt {after.tilt_deg:+.3f} deg")
    C_T_Gt = None
    if mounting:
        C_T_Gt = fit.apply_to(model).C_T_Gt
        m = fit.mounting_deg
        note += f"; mounting rotation yaw {m['yaw_deg']:+.3f} pitch {m['pitch_deg']:+.3f} deg folded into C_T_Gt"
    new_doc = with_zero_offset(doc, after, C_T_Gt=C_T_Gt, note=note, base_dir=cal_path.parent)
    written = save_calibration(new_doc, out, force=force)

    def std(name):
        v = fit.std_deg[name]
        return f"{v:9.3f}" if math.isfinite(v) else "    fixed" if name in fit.fixed else "        -"

    click.echo(f"captures  {fit.n_measurements} registered, {fit.n_inliers} inliers; rms {fit.residual_rms_px:.2f} px "
               f"(before {fit.initial_rms_px:.2f} px)")
    click.echo(f"{'':14s}{'before':>9s}{'after':>9s}{'std':>9s}  (deg)")
    click.echo(f"{'pan offset':14s}{before.pan_deg:+9.3f}{after.pan_deg:+9.3f}{std('pan')}")
    click.echo(f"{'tilt offset':14s}{before.tilt_deg:+9.3f}{after.tilt_deg:+9.3f}{std('tilt')}")
    if mounting:
        for name, key in (("mount_yaw", "yaw_deg"), ("mount_pitch", "pitch_deg"), ("mount_roll", "roll_deg")):
            click.echo(f"{name.replace('_', ' '):14s}{0.0:+9.3f}{fit.mounting_deg[key]:+9.3f}{std(name)}")
    for n in fit.notes:
        click.echo(f"note      {n}")
    click.echo(f"written   {written}")


@calibrate.command("collect")
@click.option("--out", "out_dir", type=click.Path(), required=True, help="Samples folder to write.")
@click.option("--sim", "scene", metavar="SCENE", help="Collect in the simulator, hovering in SCENE (car, tree, "
              "trap); the tool places the marker.")
@click.option("--fly-config", type=click.Path(exists=True, dir_okay=False),
              help="Collect on the drone with this fly configuration's gimbal link and cameras.")
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Also calibrate from the folder at the end and write this calibration file.")
@click.option("--goal-deg", type=float, default=0.05, show_default=True,
              help="Stop when the predicted pointing sigma over the navigation view reaches this.")
@click.option("--max-placements", type=int, default=8, show_default=True, help="Placements at most.")
@click.option("--min-placements", type=int, default=4, show_default=True,
              help="Placements at least before the goal may stop the collection.")
@click.option("--orientations", type=int, default=5, show_default=True, help="Gimbal orientations per placement "
              "at most.")
@click.option("--step-deg", type=float, default=1.0, show_default=True, help="Gimbal step around the aim.")
@click.option("--rig", type=click.Choice(["sim", "real"]), default="sim", show_default=True,
              help="--sim: camera numbers (sim: the simulator's; real: ZED 2 VGA 672x376 and Sony 1280x720 fx 8070).")
@click.option("--gimbal", type=click.Choice(["inproc", "mavlink"]), default="inproc", show_default=True,
              help="--sim: the gimbal link (mavlink: through the simulator's MAVLink endpoint on 127.0.0.1).")
@click.option("--mount-deg", type=float, default=0.0, show_default=True,
              help="--sim: true mounting misalignment of the inspection camera (about a random axis).")
@click.option("--offset-mm", type=float, default=0.0, show_default=True,
              help="--sim: true mounting offset (in a random direction).")
@click.option("--zero-offset-deg", type=float, default=0.0, show_default=True,
              help="--sim: true gimbal pan and tilt zero-offsets (random, up to this).")
@click.option("--seed", type=int, default=0, show_default=True, help="--sim: seed of the truth and the noise.")
@click.option("--force", is_flag=True, help="Overwrite samples already in --out (and the -o file).")
def collect_cmd(out_dir, scene, fly_config, output, goal_deg, max_placements, min_placements, orientations, step_deg, rig, gimbal,
                mount_deg, offset_mm, zero_offset_deg, seed, force):
    """Drive the gimbal to the samples a calibration needs and write the samples folder.

    The marker must be in view of both cameras; the tool picks each placement and gimbal orientation to lower the
    predicted pointing sigma most, checks every sample (detected in both, sharp, still), shows which part of the
    navigation view lacks a placement, and stops at the goal or says what to add. The gimbal goes to neutral and
    control is released on every exit.

    \b
      microinspect calibrate collect --sim car --out calib-samples/ -o calib.yaml
      microinspect calibrate collect --fly-config fly.yaml --out calib-samples/ -o calib.yaml
    """
    import numpy as np

    from microinspect.calibration.collect import (
        CollectSettings,
        DroneCollectRig,
        collect,
    )
    from microinspect.calibration.protocol import pointing_errors_rad
    from microinspect.calibration.tool import run_calibration, summary_lines
    from microinspect.io.calibration_file import file_from_model, save_calibration
    from microinspect.sim.collect_rig import SimCollectRig

    if bool(scene) == bool(fly_config):
        raise click.UsageError("give either --sim SCENE (the simulator) or --fly-config FILE (the drone)")
    settings = CollectSettings(goal_deg=goal_deg, max_placements=max_placements, min_placements=min_placements,
                               orientations=orientations,
                               step_deg=step_deg)
    if scene:
        rng = np.random.default_rng(seed)

        def unit():
            v = rng.normal(size=3)
            return v / np.linalg.norm(v)

        gc = {}
        if zero_offset_deg:
            gc["zero_offset_deg"] = (float(rng.uniform(-1, 1) * zero_offset_deg), 0.0,
                                     float(rng.uniform(-1, 1) * zero_offset_deg))
        if mount_deg or offset_mm:
            gc["mount_rotvec_deg"] = tuple(float(v) for v in mount_deg * unit())
            gc["mount_offset_m"] = tuple(float(v) for v in offset_mm / 1000.0 * unit())
        crig = SimCollectRig(scene, rig=rig, gimbal=gimbal, gimbal_config=gc, seed=seed)
        truth = crig.truth()
    else:
        from microinspect.fly.config import load_fly_config
        from microinspect.fly.readiness import prepare_rig

        frig, ready = prepare_rig(load_fly_config(fly_config))
        click.echo(ready.table())
        crig, truth = DroneCollectRig(frig), None
    try:
        rep = collect(crig, out_dir, settings=settings, echo=click.echo, force=force)
    except KeyboardInterrupt:  # the gimbal is at neutral and released; samples.csv holds every finished placement
        import sys

        click.echo(f"\ninterrupted: the samples of the finished placements are kept in {out_dir}; calibrate from "
                   f"them with 'microinspect calibrate --samples {out_dir} --nav-info {out_dir}/nav.yaml --ins-info "
                   f"{out_dir}/ins.yaml -o calib.yaml', or rerun with --force to collect afresh", err=True)
        sys.exit(130)
    click.echo(f"wrote     {rep.samples} samples in {rep.placements} placements to {rep.folder}"
               + (f" ({len(rep.skipped)} skipped)" if rep.skipped else ""))
    click.echo(f"gimbal    {rep.closed}")
    if rep.goal_reached:
        click.echo(f"goal      reached: predicted pointing sigma {rep.sigma_deg[-1]:.4f} deg <= {goal_deg:g}")
    else:
        click.echo(f"goal      {rep.advice}")
    if truth is not None:
        save_calibration(file_from_model(truth, "simulator-truth", notes=[
            "the simulator's true model for reported gimbal angles"]),
                         rep.folder / "truth.yaml", force=True)
    if output and rep.samples:
        tool = run_calibration(rep.folder, rep.folder / "nav.yaml", rep.folder / "ins.yaml", output=output,
                               force=force)
        for line in summary_lines(tool):
            click.echo(line)
        click.echo(f"wrote     {tool.output}")
        if truth is not None:
            prng = np.random.default_rng(seed + 7)
            K = truth.K_nav
            uv = np.stack([prng.uniform(0.1, 0.9, 50) * (K.width - 1), prng.uniform(0.1, 0.9, 50) * (K.height - 1)],
                          axis=1)
            err = pointing_errors_rad(tool.model, truth, 0.0, 0.0, uv, prng.uniform(1.5, 6.0, 50))
            click.echo(f"sim truth mean pointing error {np.degrees(err.mean()):.4f} deg over 50 points at 1.5-6 m "
                       "(aimed with the file, through the simulator's true chain)")
