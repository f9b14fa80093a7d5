"""The ``microinspect`` command: a thin group whose subcommands are imported only when used.

Each subcommand lives in its own module under ``microinspect.cli`` and calls one library function. Known errors
(:class:`microinspect.errors.MicroInspectError`) print as one line and exit with status 1.
"""

from __future__ import annotations

import importlib
import sys

import click

from microinspect import __version__
from microinspect.errors import MicroInspectError


class LazyGroup(click.Group):
    """A click group whose subcommands are ``name -> ("module:attribute", short help)``, imported on first use.

    ``--help`` lists them from the short help without importing anything, so a subcommand's heavy dependencies
    (MuJoCo, onnxruntime) cost nothing until it runs.
    """

    def __init__(self, *args, lazy_subcommands: dict[str, tuple[str, str]] | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.lazy_subcommands = dict(lazy_subcommands or {})

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(self.lazy_subcommands))

    def get_command(self, ctx, cmd_name):
        if cmd_name in self.lazy_subcommands:
            module_name, attr = self.lazy_subcommands[cmd_name][0].split(":")
            return getattr(importlib.import_module(module_name), attr)
        return super().get_command(ctx, cmd_name)

    def format_commands(self, ctx, formatter):
        rows = [(name, self.lazy_subcommands[name][1]) for name in sorted(self.lazy_subcommands)]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


@click.group(
    cls=LazyGroup,
    lazy_subcommands={
        "demo": ("microinspect.cli.demo:demo", "Partition a synthetic tree trunk and point the gimbal at every window."),
        "bench": ("microinspect.cli.bench:bench", "Speed and accuracy benchmarks (table + JSON line)."),
        "calibrate": ("microinspect.cli.calibrate:calibrate", "Dual-camera extrinsic calibration from ArUco samples."),
        "sim": ("microinspect.cli.sim:sim", "Run the embedded MuJoCo simulator and write frames to check by eye."),
        "run": ("microinspect.cli.run:run", "A whole inspection on the simulator, scored against ground truth."),
        "report": ("microinspect.cli.report:report", "Build report.html (mosaic, findings, resolution) in a run folder."),
        "compare": ("microinspect.cli.compare:compare", "Two inspections of one surface: findings new, gone, persisting."),
        "evaluate": ("microinspect.cli.evaluate:evaluate", "Evaluation studies: GPS noise, push recovery, pointing."),
        "dataset": ("microinspect.cli.dataset:dataset", "YOLO training data with perfect labels from the simulator."),
        "fly": ("microinspect.cli.fly:fly", "Fly the pipeline on a drone: readiness checks, triggered sweeps (--dry-run: simulator)."),
        "ros2": ("microinspect.cli.ros2:ros2", "ROS 2 (extra 'ros2'): the pipeline as a node, the simulator on topics."),
        "train": ("microinspect.cli.train:train", "Train the YOLO surface/micro-target models (extra 'train'), export ONNX."),
    },
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 110},
)
@click.version_option(__version__, prog_name="microinspect")
def cli():
    """microinspect: dual-camera aerial micro-inspection (segment, partition, point, sweep)."""


def main(argv=None) -> int:
    """Console entry point: known errors become one line on stderr and exit status 1."""
    try:
        cli.main(args=argv, prog_name="microinspect", standalone_mode=False)
    except click.exceptions.Abort:  # a second Ctrl-C (the first one stops a run and lets it finish its folder)
        click.echo("aborted: what was written stays on disk; a run folder cut short of its report.html gets it "
                   "with 'microinspect report RUN_DIR'", err=True)
        return 130
    except click.exceptions.NoArgsIsHelpError as e:  # a command group without its command: its help
        click.echo(e.ctx.get_help())
        return 0
    except click.UsageError as e:  # a command line that does not parse: one line, as every other error
        msg = " ".join(e.format_message().split()).rstrip(".")
        hint = f"; see '{e.ctx.command_path} --help'" if e.ctx is not None else ""
        click.echo(f"error: {msg}{hint}", err=True)
        return 1
    except click.ClickException as e:
        e.show()
        return e.exit_code
    except click.exceptions.Exit as e:
        return e.exit_code
    except MicroInspectError as e:
        click.echo(f"error: {' '.join(str(e).splitlines())}", err=True)
        return 1
    except OSError as e:  # a file the command had to write or read: the system's reason, on one line
        if e.filename is None:
            raise
        where = e.filename if e.filename2 is None else f"{e.filename} -> {e.filename2}"
        click.echo(f"error: {where}: {e.strerror or e}; check the path and its permissions", err=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
