"""Run folders that are never mixed and never lost: a used folder is refused, files are written as they happen,
and SIGINT/SIGTERM end a run early with its folder complete.

* :func:`prepare_out_dir` refuses a folder that already holds files unless ``force`` (which empties it first),
  and says so before any work when the folder cannot be written.
* :func:`write_json_atomic` replaces a file whole (a reader never sees half a summary).
* :class:`GracefulStop` turns the first SIGINT/SIGTERM into a request to stop that the run loop polls; a second
  one interrupts at once.
"""

from __future__ import annotations

import os
import shutil
import signal
import threading
from pathlib import Path

from microinspect.errors import InputError

#: The microinspect versions whose run folders this one reads (``X`` or ``X.*``): the report's, ``compare``'s and
#: ``--plan-from``'s refusals of another version's folder.
FOLDER_VERSIONS = ("0.1",)


def reads_version(version) -> bool:
    """Whether a run folder written by microinspect ``version`` is one this version reads."""
    return any(str(version) == v or str(version).startswith(v + ".") for v in FOLDER_VERSIONS)


def refuse_unread_version(version, where, reader: str, rerun: str) -> None:
    """Refuse (InputError) a run folder ``where`` written by a microinspect ``version`` this one does not read;
    ``reader`` names what reads it (``this report``), ``rerun`` what to do (``rerun the inspection``). A version
    not recorded (None) is let through: the files are checked as they are read."""
    if version is not None and not reads_version(version):
        raise InputError(f"{where}: run folder written by microinspect {version}; {reader} reads folders from "
                         f"version {', '.join(FOLDER_VERSIONS)}.x: {rerun} with this version")


def _refuse_to_empty(out: Path) -> str | None:
    """Why ``out`` must never be emptied by ``--force`` (None when it may be)."""
    r = out.resolve()
    cwd = Path.cwd().resolve()
    if r == Path(r.anchor) or r == Path.home().resolve():
        return "it is the root or home folder"
    if r == cwd or r in cwd.parents:
        return "it holds the current folder"
    if (r / ".git").exists():
        return "it is a git checkout"
    return None


def prepare_out_dir(path, *, force: bool = False, option: str = "--out") -> Path:
    """Make ``path`` an empty, writable folder for one run, or say in one line why not.

    Args:
        path: the folder.
        force: empty a folder that already holds files (never the root, home or current folder, or a checkout).
        option: the command-line option named in the messages.

    Returns:
        the folder, created and empty.

    Raises:
        InputError: the path is a file, the folder holds files and ``force`` is not set, or it cannot be written.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{option} {out} is a file, not a folder; give a folder path")
    try:
        used = out.is_dir() and any(out.iterdir())
    except OSError as e:
        raise InputError(f"{option} {out}: cannot read it ({e.strerror}); choose another folder") from None
    if used:
        if not force:
            raise InputError(f"{option} {out} already holds files (an earlier run?); choose a new folder, or pass "
                             f"--force to empty it first")
        why = _refuse_to_empty(out)
        if why is not None:
            raise InputError(f"{option} {out}: --force will not empty it ({why}); choose a folder of its own")
        for child in out.iterdir():
            try:
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)
                else:
                    child.unlink()
            except OSError as e:
                raise InputError(f"{option} {out}: cannot empty it ({child.name}: {e.strerror}); "
                                 "remove it by hand or choose another folder") from None
    return writable_dir(out, option=option)


def refuse_fly_session(path, *, needs: str, what: str = "") -> None:
    """Say in one line that ``path`` is a ``fly`` session folder (it lacks ``needs``; its ``inspection_NNN/``
    folders hold it) and name the run folders to pass instead; nothing when it is not one."""
    p = Path(path)
    if (p / needs).exists():
        return
    inspections = sorted(q.relative_to(p).parts[0] for q in p.glob(f"inspection_*/{needs}"))
    if inspections:
        raise InputError(f"{what}{p} is a 'fly' session folder; pass one of its inspections "
                         f"({', '.join(str(p / n) for n in inspections[:3])}{', ...' if len(inspections) > 3 else ''})")


def writable_dir(path, *, option: str = "--out") -> Path:
    """Create ``path`` (and its parents) and check a file can be written in it, or say in one line why not.

    Raises:
        InputError: a file is in the way, or the folder cannot be created or written.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{option} {out} is a file, not a folder; give a folder path")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".microinspect-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise InputError(f"{option} {out}: cannot write there ({e.strerror or e}); choose a writable folder") from None
    return out


def check_dir_creatable(path, *, option: str = "--out") -> Path:
    """Say in one line, creating nothing, when the folder ``path`` could not be created and written (a file in
    the way, no permission on the nearest folder that exists)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(f"{option} {p} is a file, not a folder; give a folder path")
    base = p
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise InputError(f"{option} {p}: cannot write there (a file is in the way: {base}); choose a writable folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise InputError(f"{option} {p}: cannot write there (permission denied in {base}); choose a writable folder")
    return p


def check_writable_file(path, *, option: str = "--out") -> Path:
    """Say in one line, before any work, when a file cannot be written at ``path`` (a folder there, no such
    parent, no permission)."""
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{option} {p} is a folder; give a file path (e.g. {p / 'calib.yaml'})")
    parent = p.parent if str(p.parent) else Path(".")
    try:
        if parent.exists() and not parent.is_dir():
            raise NotADirectoryError(20, "a file is in the way: " + str(parent))
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{option} {p}: cannot create its folder ({e.strerror or e}); choose a writable path") \
            from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{option} {p}: cannot write in {parent} (permission denied); choose a writable path")
    return p


def write_json_atomic(path: Path, doc, **dump_kwargs) -> None:
    """Write ``doc`` as standard JSON (:func:`~microinspect.interfaces.values.json_text`: NaN as null) to
    ``path`` through a temporary file and a rename: readers see the old or the new."""
    from microinspect.interfaces.values import json_text

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json_text(doc, **dump_kwargs))
    os.replace(tmp, path)


class GracefulStop:
    """A context manager: the first SIGINT or SIGTERM asks the run to stop (``stop()`` turns true, the signal's
    name is in ``signal_name``); a second one raises KeyboardInterrupt. Outside the main thread it does nothing
    (signals are delivered to the main thread only)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signal_name: str | None = None
        self._old: dict = {}

    def __call__(self) -> bool:
        return self.signal_name is not None

    @property
    def exit_code(self) -> int:
        """The shell's 128 + signal number for the signal that stopped the run (0 when none did)."""
        if self.signal_name is None:
            return 0
        return 128 + int(getattr(signal, self.signal_name))

    def _handle(self, signum, frame):
        if self.signal_name is not None:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}
        return False
