"""Reading a recorder log (the layout in ``firmware_py.onboard.recorder.format``): its
segments' valid records in order, damage counted and skipped. Used by the replay, the log
tool and the tests; it never writes.

At a record boundary the reader checks sync, head_crc, payload_len <= MAX_PAYLOAD and crc.

* The file ends inside a record (fewer than 20 bytes left that start like a sync marker, or a
  valid header whose record runs past the end): a torn tail, a crash mid-write. The bytes are
  skipped (``skipped_bytes``), ``torn_tail`` is set, the segment ends.
* Any other failure: a corrupt record (``corrupt_records``). The reader scans forward for the
  next sync marker that starts a valid record (or a torn tail), skips the bytes in between and
  continues; if there is none, the rest of the segment is skipped. head_crc is why a
  corrupted length in the middle of a file is not mistaken for a torn tail (which would lose
  the rest of the segment) and never makes the reader trust a bogus length.

A raw payload that itself holds a complete valid record image can be mistaken for a record
only while resynchronising after a corrupt record in front of it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_py.onboard.recorder.format import (FULL_HEAD, HEADER_SIZE, KINDS, MAX_PAYLOAD, MESSAGES_MODULE, RAW_IN,
                                                 RAW_OUT, SEGMENT_RE, SYNC, TOPIC, TRAILER_SIZE, U32, segment_files)

_crc32 = zlib.crc32


def _tuples(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_tuples(x) for x in v)
    if isinstance(v, dict):
        return {k: _tuples(x) for k, x in v.items()}
    return v


def _message_class(name: str) -> type | None:
    if not name.isidentifier() or name.startswith("_"):
        return None
    from firmware_py.kernel import messages
    cls = getattr(messages, name, None)
    if isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == MESSAGES_MODULE:
        return cls
    return None


@dataclass(frozen=True, slots=True)
class Record:
    kind: int           # a Kind member when known
    t_us: int
    name: str
    payload: bytes
    segment: str        # the segment file's path
    offset: int         # of the record's sync marker in the segment

    def json(self) -> Any:
        if self.kind in (RAW_IN, RAW_OUT):
            raise ValueError(f"a raw record ({self.name}) has no JSON payload")
        return json.loads(self.payload)

    def message(self, types: Mapping[str, type] | None = None) -> Any:
        """The dataclass of a TOPIC record, rebuilt from ``firmware_py.kernel.messages`` by name (or
        from ``types``, name -> class, for other classes); None if it is not a topic, the
        class is unknown or the record does not fit it."""
        if self.kind != TOPIC:
            return None
        cls = types.get(self.name) if types else None
        if cls is None:
            cls = _message_class(self.name)
        if cls is None:
            return None
        try:
            obj = self.json()
            derived = {f.name for f in dataclasses.fields(cls) if not f.init}
            return cls(**{k: _tuples(v) for k, v in obj.items() if k not in derived})
        except (TypeError, ValueError, AttributeError):
            return None


@dataclass
class ReadStats:
    records: int = 0
    corrupt_records: int = 0    # damaged regions in the middle of a segment, each skipped
    skipped_bytes: int = 0      # bytes not in a valid record (corrupt or torn)
    torn_tail: bool = False     # some segment ended inside a record
    segments: int = 0

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_OK, _TORN, _BAD = 0, 1, 2


def _check(data: bytes, p: int, n: int) -> tuple[int, int]:
    """(status, end) of the record expected at ``p``."""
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


def parse_segment(data: bytes, segment: str = "<bytes>", stats: ReadStats | None = None) -> Iterator[Record]:
    """The valid records in a segment's bytes, in order; ``segment`` names it in each Record."""
    stats = ReadStats() if stats is None else stats
    n = len(data)
    p = 0
    while p < n:
        status, end = _check(data, p, n)
        if status == _OK:
            _, kind, name_len, t_us, _, _ = FULL_HEAD.unpack_from(data, p)
            try:
                name = data[p + HEADER_SIZE:p + HEADER_SIZE + name_len].decode("ascii")
            except UnicodeDecodeError:
                name = data[p + HEADER_SIZE:p + HEADER_SIZE + name_len].decode("ascii", "replace")
            stats.records += 1
            yield Record(KINDS.get(kind, kind), t_us, name,
                         data[p + HEADER_SIZE + name_len:end - TRAILER_SIZE], segment, p)
            p = end
            continue
        if status == _TORN:
            stats.torn_tail = True
            stats.skipped_bytes += n - p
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
                stats.torn_tail = True
                stats.skipped_bytes += n - p
                return
            q += 1


def read_segment(path: str | os.PathLike[str], stats: ReadStats | None = None) -> Iterator[Record]:
    """The valid records of one segment file, in order (the file is read at the call)."""
    data = Path(path).read_bytes()
    stats = ReadStats() if stats is None else stats
    stats.segments += 1
    return parse_segment(data, str(path), stats)


def read_log(directory_or_file: str | os.PathLike[str], name: str | None = None,
             stats: ReadStats | None = None) -> Iterator[Record]:
    """All records of NAME's segments in index order, or of one segment file. Without a
    name, the directory must hold the segments of one name only."""
    path = Path(directory_or_file)
    stats = ReadStats() if stats is None else stats
    if not path.is_dir():
        if not path.exists():
            raise FileNotFoundError(f"no recorder log at {path}")
        return read_segment(path, stats)
    if name is None:
        names = sorted({m["name"] for e in os.scandir(path) if (m := SEGMENT_RE.fullmatch(e.name))})
        if len(names) > 1:
            raise ValueError(f"{path} holds the logs of {', '.join(names)}: give a name")
        if not names:
            return iter(())
        name = names[0]
    files = [p for _, p in segment_files(path, name)]

    def chain() -> Iterator[Record]:
        for f in files:
            yield from read_segment(f, stats)
    return chain()
