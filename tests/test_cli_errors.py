"""What a user meets first: every command's help reads as written, and bad input is refused in one line with
nothing lost (no folder emptied, deleted or left half made)."""

from __future__ import annotations

import click
from click.testing import CliRunner

from microinspect.cli.main import cli


def _all_commands():
    """(path, command) of every command and subcommand of ``microinspect``."""
    ctx = click.Context(cli)
    todo = [((name,), cli.get_command(ctx, name)) for name in cli.list_commands(ctx)]
    while todo:
        path, cmd = todo.pop()
        yield path, cmd
        if isinstance(cmd, click.Group):
            sub = click.Context(cmd)
            todo += [((*path, n), cmd.get_command(sub, n)) for n in cmd.list_commands(sub)]


def test_every_help_prints_a_percent_sign_as_one():
    """Click does not %-format help texts: a '%%' in an option's help reaches the user as '%%'."""
    runner = CliRunner()
    seen = 0
    for path, _ in _all_commands():
        res = runner.invoke(cli, [*path, "--help"])
        assert res.exit_code == 0, (path, res.output)
        assert "%%" not in res.output, (path, [ln for ln in res.output.splitlines() if "%%" in ln])
        seen += 1
    assert seen > 20
    assert "about 20% of its" in runner.invoke(cli, ["run", "--help"]).output
