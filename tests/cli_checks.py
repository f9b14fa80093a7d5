"""What a refused command line must look like, for the tests of the command-line errors."""

from __future__ import annotations


def one_line_error(capsys, argv) -> str:
    """Run ``microinspect argv``; it must exit 1 with one ``error:`` line (no traceback). Returns that line."""
    from microinspect.cli.main import main

    code = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert code == 1, err
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in err, err
    return err
