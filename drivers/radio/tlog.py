"""Telemetry logs (.tlog), the format MAVProxy writes and ``mavlogdump.py`` reads: for each
MAVLink frame, an 8-byte big-endian uint64 Unix time in microseconds, then the raw frame.

The time is injected (the runtime's wall clock; in HIL the simulated one, from a fixed
epoch). Frames are buffered and flushed at least every ``flush_interval_s`` of that time and
on close, so a crash loses at most that much of the log and never corrupts what was flushed
(``mavlogdump`` stops cleanly at a torn last frame).

``write(..., sent=...)`` marks the direction as MAVProxy does, in the low 2 bits of the
time: 3 for a frame sent, 0 for one received. Without ``sent`` the time is written as given
(the robot's and the log tool's tlogs).
"""

from __future__ import annotations

import struct
from pathlib import Path

_STAMP = struct.Struct(">Q")
# a robot's tlog per port: what its modem sent and received, and its base-station link apart
TLOG_SUFFIXES = {"radio": ".tlog", "gcs": ".gcs.tlog"}
LINK_SENT = 3           # MAVProxy's convention: the low 2 bits of the time say which link
LINK_RECEIVED = 0


def stamp(unix_us: int, sent: bool | None = None) -> int:
    """The record's time field: ``unix_us``, with its low 2 bits replaced by the direction
    when ``sent`` is given."""
    if sent is None:
        return int(unix_us)
    return (int(unix_us) & ~3) | (LINK_SENT if sent else LINK_RECEIVED)


class TlogWriter:
    """Appends frames to ``path`` (``append=False``: starts the file afresh)."""

    def __init__(self, path: str | Path, flush_interval_s: float = 1.0, append: bool = True) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("ab" if append else "wb")
        self._flush_us = int(flush_interval_s * 1e6)
        self._last_flush_us: int | None = None
        self.frames = 0

    def write(self, unix_us: int, frame: bytes, sent: bool | None = None) -> None:
        self._fh.write(_STAMP.pack(stamp(unix_us, sent)) + frame)
        self.frames += 1
        if self._last_flush_us is None:
            self._last_flush_us = unix_us
        elif unix_us - self._last_flush_us >= self._flush_us:
            self._fh.flush()
            self._last_flush_us = unix_us

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            self._fh.close()
