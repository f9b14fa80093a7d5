"""Reading MAVLink off a pymavlink connection without losing valid frames to garbage, and the socket details.

pymavlink's own receive path (``recv_match`` -> ``parse_char``) has two habits that matter on a real link:

* its parser trusts the length byte of whatever starts with a magic byte: a truncated or corrupted frame makes it
  consume the declared length, swallowing the valid frames that follow (one short partial frame on UDP cost up to
  8 of the next 20), and a partial frame left at the end of one datagram is completed with the next datagram's
  bytes;
* a datagram that holds no complete message makes ``recv_match`` return None, so a loop that stops at the first
  None leaves the rest of the socket's queue unread until the next frame.

:class:`MavlinkReader` reads every datagram (or every byte of a stream) that is waiting, splits it into frames
itself and lets pymavlink decode each candidate frame (CRC, signature): a frame that does not decode costs one
byte of resynchronisation, not the frames behind it. On UDP every datagram is parsed on its own (MAVLink sends
whole frames per datagram), so nothing carries over between datagrams. What could not be used is counted by reason
(:attr:`MavlinkReader.counts`).

:func:`bind_exactly` makes a ``udpout:`` socket bind the loopback address it was given instead of all interfaces,
and :func:`load_signing_key` reads a MAVLink 2 signing key for :func:`setup_signing`.
"""

from __future__ import annotations

import hashlib
import ipaddress
import os
import struct
from pathlib import Path

os.environ["MAVLINK20"] = "1"  # before pymavlink: it picks its v1 or v2 dialect modules from this variable

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from microinspect.errors import InputError  # noqa: E402

_STX_V1 = 0xFE
_STX_V2 = 0xFD
_HEADER_V1 = 6
_HEADER_V2 = 10
_SIGNATURE_LEN = 13
_UNKNOWN = getattr(mavlink, "MAVLink_unknown", ())  # pymavlink >= 2.4.41 decodes unknown ids to this


def frame_length(buf: bytes | bytearray, i: int) -> int | None:
    """The length of the frame that would start at ``buf[i]`` (a magic byte), or None when its header is not
    all there yet."""
    magic = buf[i]
    if magic == _STX_V2:
        if len(buf) - i < 3:
            return None
        n = _HEADER_V2 + buf[i + 1] + 2
        if buf[i + 2] & mavlink.MAVLINK_IFLAG_SIGNED:
            n += _SIGNATURE_LEN
        return n
    if len(buf) - i < 2:
        return None
    return _HEADER_V1 + buf[i + 1] + 2


class MavlinkReader:
    """Everything waiting on a pymavlink connection, as decoded messages, robust to garbage (module docstring).

    Args:
        conn: a pymavlink connection (``mavutil.mavlink_connection``): its ``recv()`` gives raw bytes and its
            ``mav.decode()`` checks a frame's CRC and signature.
        datagrams: True for UDP (each ``recv()`` is one datagram, parsed on its own); None: from the connection.

    Attributes:
        counts: frames that could not be used, by reason (``bad_crc_or_signature``, ``unknown_message``,
            ``truncated``, ``garbage_bytes``), and ``frames`` decoded.
    """

    def __init__(self, conn, *, datagrams: bool | None = None):
        self.conn = conn
        if datagrams is None:
            datagrams = type(conn).__name__ in ("mavudp", "mavmcast")
        self.datagrams = bool(datagrams)
        self._buf = bytearray()
        self.counts: dict[str, int] = {}

    def _count(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n

    def read(self, max_chunks: int = 10000) -> list:
        """Every message waiting (at most ``max_chunks`` datagrams or reads: a flood must not stall the caller).

        Raises:
            OSError: the connection failed (a pulled cable); what was read before is lost with it.
        """
        out = []
        for _ in range(max_chunks):
            data = self.conn.recv(65536) if not self.datagrams else self.conn.recv()
            if not data:
                break
            if isinstance(data, str):  # pymavlink returns "" for "nothing", bytes otherwise
                data = data.encode("latin-1")
            if self.datagrams:
                self._buf = bytearray(data)
                out.extend(self._parse(final=True))
            else:
                self._buf.extend(data)
                out.extend(self._parse(final=False))
        return out

    def _parse(self, *, final: bool) -> list:
        """Frames out of the buffer; with ``final`` (a whole datagram) nothing is kept for later."""
        buf = self._buf
        msgs = []
        i = 0
        mav = self.conn.mav
        while i < len(buf):
            if buf[i] not in (_STX_V1, _STX_V2):
                j = i + 1
                while j < len(buf) and buf[j] not in (_STX_V1, _STX_V2):
                    j += 1
                self._count("garbage_bytes", j - i)
                i = j
                continue
            n = frame_length(buf, i)
            if n is None or i + n > len(buf):
                if final:  # a frame cut short: nothing will complete it; look for another start inside it
                    self._count("truncated")
                    i += 1
                    continue
                break  # a stream: wait for the rest
            frame = bytearray(buf[i:i + n])
            try:
                msg = mav.decode(frame)
            except mavlink.MAVError as e:
                self._count("unknown_message" if "unknown MAVLink message" in str(e) else "bad_crc_or_signature")
                i += 1  # resynchronise on the next magic byte, not past the declared length
                continue
            except (struct.error, ValueError, IndexError):
                self._count("bad_crc_or_signature")
                i += 1
                continue
            if isinstance(msg, _UNKNOWN):  # an id this dialect lacks: its CRC cannot be checked, so not trusted
                self._count("unknown_message")
                i += 1
                continue
            self._count("frames")
            msgs.append(msg)
            i += n
        del buf[:i]
        if final:
            buf.clear()
        return msgs


def bind_exactly(conn, url: str) -> None:
    """Bind a ``udpout:`` socket to the loopback address it sends to, so that it listens on nothing else.

    pymavlink binds ``udpin:HOST:PORT`` to HOST itself; a ``udpout:`` socket is bound by the system on the first
    send, to every interface. For a loopback destination this binds it to that loopback address first (any port).
    """
    if not url.startswith("udpout:"):
        return
    host = url.split(":", 1)[1].rpartition(":")[0]
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = host == "localhost"
    if loopback:
        conn.port.bind(("127.0.0.1" if host == "localhost" else host, 0))


def load_signing_key(path) -> bytes:
    """A MAVLink 2 signing key from a file: 64 hex digits (32 bytes), or any other text, which is hashed to 32
    bytes with SHA-256 (as MAVProxy derives a key from a passphrase).

    Raises:
        InputError: the file cannot be read or is empty.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"MAVLink signing key {p}: cannot read it ({e}); give a file with 64 hex digits or a "
                         "passphrase") from None
    if not text:
        raise InputError(f"MAVLink signing key {p} is empty; write 64 hex digits or a passphrase into it")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode("utf-8")).digest()


def setup_signing(conn, key: bytes) -> None:
    """Sign everything sent on ``conn`` with ``key`` and refuse what arrives unsigned or wrongly signed (pymavlink's
    decode then raises, and :class:`MavlinkReader` counts it as ``bad_crc_or_signature``)."""
    if not isinstance(key, (bytes, bytearray)) or len(key) != 32:
        raise InputError(f"MAVLink signing key: expected 32 bytes, got {len(key) if key else 0}")
    conn.setup_signing(bytes(key), sign_outgoing=True, allow_unsigned_callback=None)


__all__ = ["MavlinkReader", "bind_exactly", "frame_length", "load_signing_key", "setup_signing"]
