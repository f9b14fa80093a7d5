"""``microinspect ros2 node|sim``: the pipeline as a ROS 2 node, and the simulator on ROS 2 topics (extra ros2).

Exit status of ``node``: 0 after a normal end, 2 when a readiness check failed (nothing was commanded), 130 after
Ctrl-C, 143 after SIGTERM, 1 for another known error (a bad parameter names its field). ``sim`` exits
0 after a run, 130 / 143 when Ctrl-C / SIGTERM stopped it (the scored summary of the run so far printed first).
"""

from __future__ import annotations

import json
import logging
import sys

import click


@click.group("ros2")
def ros2():
    """ROS 2 (Jazzy): the pipeline as the node 'microinspect', the simulator on topics."""


@ros2.command("node", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="node configuration YAML (see examples/ros2_node.yaml); ROS parameters override it")
@click.option("-v", "--verbose", is_flag=True, help="log at INFO")
@click.argument("ros_args", nargs=-1, type=click.UNPROCESSED)
def node(config_path, verbose, ros_args):
    """Run the node 'microinspect': camera topics in, the gimbal over MAVLink, status and captures out.

    Everything after --ros-args goes to ROS (-p NAME:=VALUE, -r FROM:=TO, use_sim_time:=true). An inspection
    starts on /microinspect/start (std_srvs/Trigger), or at once with -p auto_start:=true."""
    from microinspect.ros2 import require_rclpy

    require_rclpy()
    from microinspect.fly.readiness import NotReadyError
    from microinspect.ros2.config import load_node_config
    from microinspect.ros2.node import run_node

    if verbose:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    args = list(ros_args)
    if args and args[0] == "--ros-args":
        args = args[1:]
    elif args:
        raise click.UsageError(f"unexpected arguments {' '.join(args)}: ROS arguments go after --ros-args")
    cfg = load_node_config(config_path)
    try:
        summary = run_node(cfg, args, echo=click.echo)
    except NotReadyError as e:
        click.echo(e.readiness.table())
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    click.echo(json.dumps({"stopped": summary["stopped"], "inspections": len(summary["inspections"]),
                           "captures": sum(s["captures"] for s in summary["inspections"]),
                           "shutdown": summary["shutdown"]}, default=str))
    if summary["stopped"] == "interrupted":
        sys.exit(143 if summary.get("interrupted") == "SIGTERM" else 130)


def _gap(text):
    if text is None:
        return None
    try:
        start, dur = (float(x) for x in text.split(":"))
    except ValueError:
        raise click.BadParameter(f"expected START:DURATION in simulated seconds (e.g. 8:3), got {text!r}",
                                 param_hint="--camera-gap") from None
    return (start, dur)


@ros2.command("sim")
@click.option("--scene", default="tree", show_default=True, help="simulated scene: tree, car or trap")
@click.option("--gps-noise", "gps_noise_m", type=float, default=0.0, show_default=True, help="GPS noise sigma, m")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--max-time", "max_time_s", type=float, default=240.0, show_default=True, help="simulated seconds")
@click.option("--nav-rate", "nav_rate_hz", type=float, default=15.0, show_default=True, help="navigation frame rate")
@click.option("--mavlink-port", type=int, default=14540, show_default=True,
              help="UDP port on 127.0.0.1 where the node listens (its mavlink.url udpin:127.0.0.1:PORT)")
@click.option("--calibration-out", type=click.Path(dir_okay=False),
              help="write the simulator's true calibration here, for the node's calibration parameter")
@click.option("--summary-out", type=click.Path(dir_okay=False), help="write the scored summary (JSON) here")
@click.option("--camera-gap", metavar="START:DURATION", help="stop the navigation camera for DURATION simulated "
              "seconds from START (the sweep must pause and resume)")
@click.option("--wait", "wait_timeout_s", type=float, default=60.0, show_default=True,
              help="wall seconds to wait for the node")
@click.option("--keep-running", is_flag=True, help="run to --max-time even after the node's sweep is done")
@click.option("--nav-input", type=click.Choice(["rgbd", "stereo"]), default="rgbd", show_default=True,
              help="the navigation camera: colour + registered depth, or a rectified stereo pair (ZED 2 at VGA, "
                   "0.12 m baseline) with both camera_infos, for a node with nav_input:=stereo")
@click.option("-v", "--verbose", is_flag=True, help="log at INFO")
def sim(scene, gps_noise_m, seed, max_time_s, nav_rate_hz, mavlink_port, calibration_out, summary_out, camera_gap,
        wait_timeout_s, keep_running, nav_input, verbose):
    """The simulator on ROS 2 topics (cameras, /clock) with its MAVLink endpoint, in lockstep with the node;
    prints the run scored against ground truth as 'microinspect run' does."""
    from microinspect.ros2 import require_rclpy

    require_rclpy()
    from microinspect.ros2.sim import Ros2SimSpec, run_sim

    if verbose:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    spec = Ros2SimSpec(scene=scene, gps_noise_m=gps_noise_m, seed=seed, nav_rate_hz=nav_rate_hz,
                       max_time_s=max_time_s, mavlink_port=mavlink_port, calibration_out=calibration_out,
                       summary_out=summary_out, camera_gap=_gap(camera_gap), wait_timeout_s=wait_timeout_s,
                       stop_when_done=not keep_running, nav_input=nav_input)
    s = run_sim(spec, echo=click.echo)
    rows = [("scene / seed", f"{s['scene']} / {s['seed']}"), ("GPS noise", f"{s['gps_noise_m']:g} m"),
            ("stopped", s["stopped"]), ("captured coverage", f"{100 * s['captured_coverage']:.1f}%"),
            ("footprint coverage", f"{100 * s['footprint_coverage']:.1f}%"),
            ("captures (sharp)", f"{s['captures']} ({s['sharp_captures']})"),
            ("true pointing error mean / max", f"{s['true_error_mean_deg']} deg / {s['true_error_max_deg']} deg"),
            ("micro-targets found / present", f"{s['micro_targets_found']} / {s['micro_targets_present']}"),
            ("frames stepped / paused / skipped / sent again / unacknowledged",
             f"{s['frames_stepped']} / {s['paused_frames']} / {s['skipped_frames']} / {s['resent_frames']} / "
             f"{s['unacknowledged_frames']}"),
            ("sim / wall time", f"{s['sim_time_s']} s / {s['wall_time_s']} s")]
    dc = s.get("stereo_depth_check")
    if dc and dc.get("frames"):
        rows.append(("stereo depth - RGB-D depth, median / p90",
                     f"{dc['median_abs_m']} m / {dc['p90_abs_m']} m ({dc['frames']} frames)"))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        click.echo(f"{k:<{width}}  {v}")
    click.echo(json.dumps({k: s[k] for k in ("scene", "seed", "gps_noise_m", "stopped", "finished",
                                              "captured_coverage", "footprint_coverage", "captures")}))
    if s.get("interrupted"):
        click.echo(f"stopped by {s['interrupted']} at {s['sim_time_s']:.1f} s sim: the summary above is the run so far",
                   err=True)
        sys.exit(143 if s["interrupted"] == "SIGTERM" else 130)
