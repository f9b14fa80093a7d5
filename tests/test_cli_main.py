"""The CLI entry point: help without heavy imports, known errors as one line."""

from __future__ import annotations

import subprocess
import sys

from microinspect.cli.main import main


def test_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("demo", "bench", "calibrate", "sim"):
        assert name in out


def test_unknown_command_is_a_usage_error_in_one_line(capsys):
    assert main(["no-such-command"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "error: No such command 'no-such-command'; see 'microinspect --help'"


def test_a_group_without_its_command_prints_its_help(capsys):
    assert main([]) == 0 and "Commands:" in capsys.readouterr().out
    assert main(["bench"]) == 0 and "report" in capsys.readouterr().out


def test_help_does_not_import_mujoco():
    code = "import sys; from microinspect.cli.main import main; main(['--help']); print('mujoco' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"
