"""Reading the text files a user hands in (YAML, CSV) with a one-line error for bytes that are not UTF-8."""

from __future__ import annotations

from pathlib import Path

from microinspect.errors import ConfigError


def read_text(path, what: str = "file", error: type[Exception] = ConfigError) -> str:
    """The UTF-8 text of ``path``; ``error`` (one line, naming the file and the byte offset) when it is not
    UTF-8 text or cannot be read."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{p}: {what} is not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start}); "
                    "save it as UTF-8") from None
    except OSError as e:
        raise error(f"{p}: cannot read the {what} ({e.strerror or e})") from None
