"""The recorder's version-1 format (``NAME.NNNNN.fwrec``), read only: what ``log convert``
turns into MCAP. Logs written before the recorder moved to MCAP are in it.

A segment is a sequence of records, the first a header record; every integer little-endian::

    offset    size  field
    0         2     sync         0xA55A (bytes 5A A5)
    2         1     kind         u8: 0 header, 1 raw_in, 2 raw_out, 3 topic, 4 event
    3         1     name_len     u8: N
    4         8     t_us         i64
    12        4     payload_len  u32: P, at most 2**24
    16        4     head_crc     u32: CRC-32 of bytes 2..15
    20        N     name         ASCII
    20+N      P     payload      (JSON for header, topic and event records; raw bytes else)
    20+N+P    4     crc          u32: CRC-32 of bytes 2 .. 20+N+P-1

A torn tail ends the segment; a corrupt record is skipped up to the next valid sync marker.
"""

from __future__ import annotations

import os
import re
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

SUFFIX = ".fwrec"
SYNC = b"\x5a\xa5"
HEADER_SIZE = 20
TRAILER_SIZE = 4
MAX_PAYLOAD = 2**24
FULL_HEAD = struct.Struct("<2sBBqII")   # sync .. head_crc
U32 = struct.Struct("<I")
SEGMENT_RE = re.compile(r"(?P<name>[A-Za-z0-9_-][A-Za-z0-9_.-]*)\.(?P<index>\d{5,})" + re.escape(SUFFIX))
_crc32 = zlib.crc32


@dataclass(frozen=True, slots=True)
class LegacyRecord:
    kind: int
    t_us: int
    name: str
    payload: bytes


@dataclass
class LegacyStats:
    records: int = 0
    corrupt_records: int = 0
    skipped_bytes: int = 0
    torn_tail: bool = False


_OK, _TORN, _BAD = 0, 1, 2


def _check(data: bytes, p: int, n: int) -> tuple[int, int]:
    left = n - p
    if left < HEADER_SIZE:
        return (_TORN if data[p:p + 2] == SYNC[:left] else _BAD), n
    _, kind, name_len, t_us, payload_len, hcrc = FULL_HEAD.unpack_from(data, p)
    if data[p:p + 2] != SYNC or _crc32(data[p + 2:p + 16]) != hcrc or payload_len > MAX_PAYLOAD:
        return _BAD, p
    end = p + HEADER_SIZE + name_len + payload_len + TRAILER_SIZE
    if end > n:
        return _TORN, n
    if _crc32(memoryview(data)[p + 2:end - 4]) != U32.unpack_from(data, end - 4)[0]:
        return _BAD, p
    return _OK, end


def _torn(stats: LegacyStats, skipped: int) -> None:
    stats.torn_tail = True
    stats.skipped_bytes += skipped


def parse_segment(data: bytes, stats: LegacyStats | None = None) -> Iterator[LegacyRecord]:
    """The valid records of a version-1 segment's bytes, in order."""
    stats = LegacyStats() if stats is None else stats
    n, p = len(data), 0
    while p < n:
        status, end = _check(data, p, n)
        if status == _OK:
            _, kind, name_len, t_us, _, _ = FULL_HEAD.unpack_from(data, p)
            name = data[p + HEADER_SIZE:p + HEADER_SIZE + name_len].decode("ascii", "replace")
            stats.records += 1
            yield LegacyRecord(kind, t_us, name, data[p + HEADER_SIZE + name_len:end - TRAILER_SIZE])
            p = end
            continue
        if status == _TORN:
            _torn(stats, n - p)
            return
        stats.corrupt_records += 1
        q = p + 1
        while True:
            q = data.find(SYNC, q)
            if q < 0:
                stats.skipped_bytes += n - p
                return
            status, _ = _check(data, q, n)
            if status == _OK:
                stats.skipped_bytes += q - p
                p = q
                break
            if status == _TORN:
                _torn(stats, n - p)
                return
            q += 1


def segments(directory: str | os.PathLike[str]) -> dict[str, list[Path]]:
    """NAME -> its version-1 segment files in DIRECTORY, in index order."""
    found: dict[str, list[tuple[int, Path]]] = {}
    for entry in os.scandir(directory):
        m = SEGMENT_RE.fullmatch(entry.name)
        if m and entry.is_file():
            found.setdefault(m["name"], []).append((int(m["index"]), Path(entry.path)))
    return {name: [p for _, p in sorted(files)] for name, files in sorted(found.items())}
