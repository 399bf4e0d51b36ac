"""Reading a recorder log (the layout in ``firmware_py.onboard.recorder.format``): its
segments' records in order, damage counted and skipped. Used by the replay, the log tool and
the tests; it never writes.

Each segment is read as an MCAP stream, record by record (opcode and length; the records'
contents parsed by the ``mcap`` library's record classes), so a segment without its footer
(a crash) reads up to where it ends:

* The file ends inside a record: a torn tail, a crash mid-write. The bytes are skipped
  (``skipped_bytes``), ``torn_tail`` is set, the segment ends.
* A chunk whose CRC does not match, or a record that does not parse: a corrupt record
  (``corrupt_records``), skipped by its length; the reader goes on with the next record.
  A length that runs past the end of the file reads as a torn tail. (MCAP has no sync marker
  to look for: a damaged length ends the segment.)
* A file that does not start with the MCAP magic: every byte skipped, one corrupt record.

Records come out as the writer was given them: the header (from the ``firmware_py.log``
metadata), raw bytes, topics (their JSON without the Foxglove fields the writer added) and
events (their fields' JSON), each with the robot's own ``t_us``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import struct
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Metadata, Schema

from firmware_py.onboard.recorder.format import (EVENT, FOXGLOVE_KEYS, HEADER, KIND_KEY, KINDS_BY_NAME, LOG_METADATA,
                                                 MAGIC, MESSAGES_MODULE, NAME_KEY, RAW_IN, RAW_OUT, SEGMENT_RE,
                                                 T_OFFSET, TOPIC, restore_nonfinite, segment_files, to_json)

_OPLEN = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")


def _tuples(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_tuples(x) for x in v)
    if isinstance(v, dict):
        return {k: _tuples(x) for k, x in v.items()}
    return restore_nonfinite(v)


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
    offset: int         # of the MCAP record (a chunk, for the messages in one) in the segment

    def json(self) -> Any:
        """The payload's JSON, non-finite floats (written as strings) restored."""
        if self.kind in (RAW_IN, RAW_OUT):
            raise ValueError(f"a raw record ({self.name}) has no JSON payload")
        obj = json.loads(self.payload)
        if b'"NaN"' in self.payload or b'Infinity"' in self.payload:
            obj = restore_nonfinite(obj)
        return obj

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
            init = {f.name for f in dataclasses.fields(cls) if f.init}
            return cls(**{k: _tuples(v) for k, v in obj.items() if k in init})
        except (TypeError, ValueError, AttributeError):
            return None


@dataclass
class ReadStats:
    records: int = 0
    corrupt_records: int = 0    # damaged records or chunks, each skipped
    skipped_bytes: int = 0      # bytes not in a valid record (corrupt or torn)
    torn_tail: bool = False     # some segment ended inside a record
    segments: int = 0
    empty_segments: int = 0     # segment files of 0 bytes (a crash between creating one and its first write)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def damaged(self) -> bool:
        """Whether anything was left out: a damaged record, a torn tail, an empty segment."""
        return bool(self.corrupt_records or self.skipped_bytes or self.torn_tail or self.empty_segments)

    def damage(self) -> str | None:
        """What was left out, as a phrase (None: nothing)."""
        parts = []
        if self.corrupt_records:
            parts.append(f"{self.corrupt_records} damaged record(s) skipped")
        if self.torn_tail:
            parts.append("a torn tail")
        if self.empty_segments:
            parts.append(f"{self.empty_segments} empty segment(s)")
        if not parts and not self.skipped_bytes:
            return None
        return ", ".join(parts or ["bytes outside any record"]) + f" ({self.skipped_bytes} bytes skipped)"


def _strip_foxglove(payload: bytes) -> bytes:
    obj = json.loads(payload)
    return to_json({k: v for k, v in obj.items() if k not in FOXGLOVE_KEYS})


class _Segment:
    """The state of reading one segment: its channels (id -> kind, name, Foxglove-adapted)."""

    def __init__(self, segment: str, stats: ReadStats) -> None:
        self.segment, self.stats = segment, stats
        self.channels: dict[int, tuple[int, str, bool]] = {}
        self.schemas: dict[int, str] = {}

    def channel(self, body: bytes) -> None:
        ch = Channel.read(ReadDataStream(BytesIO(body)))
        kind = KINDS_BY_NAME.get(ch.metadata.get(KIND_KEY, ""))
        if kind is None:            # a channel of another writer: its messages are not ours
            return
        adapted = kind == TOPIC and self.schemas.get(ch.schema_id, "").startswith("foxglove.")
        self.channels[ch.id] = (kind, ch.metadata.get(NAME_KEY, ch.topic), adapted)

    def message(self, body: bytes, offset: int) -> Record | None:
        channel_id, _, _, publish = _MSG.unpack_from(body, 0)
        known = self.channels.get(channel_id)
        if known is None:
            return None
        kind, name, adapted = known
        data = bytes(body[_MSG.size:])
        if kind == EVENT:
            obj = json.loads(data)
            name, data = obj.get("name", "event"), to_json(obj.get("fields", {}))
        elif adapted:
            data = _strip_foxglove(data)
        self.stats.records += 1
        return Record(kind, publish - T_OFFSET, name, data, self.segment, offset)

    def spans(self, data: bytes, start: int, end: int) -> Iterator[tuple[int, int, int, int]]:
        """(start, opcode, body start, body length) of each whole record in ``data[start:end]``;
        a record the data ends inside is a torn tail (counted) and ends them."""
        p = start
        while p < end:
            if end - p < _OPLEN.size:
                self._torn(end - p)
                return
            opcode, length = _OPLEN.unpack_from(data, p)
            body_start = p + _OPLEN.size
            if length > end - body_start:
                self._torn(end - p)
                return
            yield p, opcode, body_start, length
            p = body_start + length

    def records(self, data: bytes, start: int, end: int, offset: int | None) -> Iterator[Record]:
        """The records in ``data[start:end]`` (a segment's or a chunk's); ``offset``: the
        chunk's offset for the messages in it (None: each record's own)."""
        for p, opcode, body_start, length in self.spans(data, start, end):
            body = memoryview(data)[body_start:body_start + length]
            at = p if offset is None else offset
            try:
                if opcode == Opcode.MESSAGE:
                    record = self.message(body, at)
                    if record is not None:
                        yield record
                elif opcode == Opcode.CHANNEL:
                    self.channel(bytes(body))
                elif opcode == Opcode.SCHEMA:
                    schema = Schema.read(ReadDataStream(BytesIO(bytes(body))))
                    self.schemas[schema.id] = schema.name
                elif opcode == Opcode.CHUNK:
                    yield from self.chunk(bytes(body), p)
                elif opcode == Opcode.METADATA:
                    record = self.metadata(bytes(body), at)
                    if record is not None:
                        yield record
                elif opcode == Opcode.FOOTER:
                    return
            except Exception:                   # noqa: BLE001 - any damage: counted, skipped by its length
                self.stats.corrupt_records += 1
                self.stats.skipped_bytes += _OPLEN.size + length

    def chunk(self, body: bytes, offset: int) -> Iterator[Record]:
        c = Chunk.read(ReadDataStream(BytesIO(body)))
        # the layout: times (16), size (8), CRC (4), compression (4 + its bytes), records (8 + theirs)
        fixed = 40 + len(c.compression.encode())
        declared = int.from_bytes(body[fixed - 8:fixed], "little")
        if c.compression != "" or not c.uncompressed_size == declared == len(c.data) == len(body) - fixed or \
                (c.uncompressed_crc and zlib.crc32(c.data) != c.uncompressed_crc):
            raise ValueError("a damaged (or compressed) chunk")
        records = list(self.records(c.data, 0, len(c.data), offset))   # a chunk is whole or not at all
        yield from records

    def metadata(self, body: bytes, offset: int) -> Record | None:
        m = Metadata.read(ReadDataStream(BytesIO(body)))
        if m.name != LOG_METADATA:
            return None
        header = m.metadata["header"]
        obj = json.loads(header)
        self.stats.records += 1
        return Record(HEADER, int(obj.get("t_us", obj.get("open_t_us", 0))), "header", header.encode(),
                      self.segment, offset)

    def _torn(self, n: int) -> None:
        self.stats.torn_tail = True
        self.stats.skipped_bytes += n


def _has_magic(data: bytes, stats: ReadStats) -> bool:
    """Whether the bytes start as a segment does; if not, all of them counted as skipped (a
    start of the magic alone: a torn tail; anything else: one corrupt record)."""
    if data[:len(MAGIC)] == MAGIC:
        return True
    if len(data) < len(MAGIC) and MAGIC.startswith(data):
        stats.torn_tail = bool(data)
    else:
        stats.corrupt_records += 1
    stats.skipped_bytes += len(data)
    return False


def parse_segment(data: bytes, segment: str = "<bytes>", stats: ReadStats | None = None) -> Iterator[Record]:
    """The valid records in a segment's bytes, in order; ``segment`` names it in each Record."""
    stats = ReadStats() if stats is None else stats
    if not _has_magic(data, stats):
        return iter(())
    return _Segment(segment, stats).records(data, len(MAGIC), len(data), None)


def read_segment(path: str | os.PathLike[str], stats: ReadStats | None = None) -> Iterator[Record]:
    """The valid records of one segment file, in order (the file is read at the call)."""
    data = Path(path).read_bytes()
    stats = ReadStats() if stats is None else stats
    stats.segments += 1
    stats.empty_segments += not data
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


def rebuild_segment(data: bytes, stats: ReadStats | None = None) -> bytes | None:
    """A segment's bytes made whole and indexed again (``log recover``): every complete record
    up to a tear or the segment's end kept byte for byte (its header and metadata, the channel
    definitions, each chunk whose CRC holds), a damaged chunk left out, and a new end written
    after them (DataEnd, the summary indexing what was kept, Footer, magic). None when the
    bytes are not a segment (no MCAP magic). ``stats`` counts what was left out as the reader
    does."""
    from firmware_py.onboard.recorder import format as fmt
    stats = ReadStats() if stats is None else stats
    if not _has_magic(data, stats):
        return None
    kept = bytearray(MAGIC)
    definitions = bytearray()
    metadata: list[tuple[int, int, str]] = []
    chunks: list[tuple[int, int, int, int, int]] = []
    counts: dict[int, int] = {}
    reader = _Segment("<rebuild>", stats)
    for p, opcode, body_start, length in reader.spans(data, len(MAGIC), len(data)):
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            break
        record, body = data[p:body_start + length], bytes(data[body_start:body_start + length])
        try:
            if opcode == Opcode.CHUNK:
                for _ in reader.chunk(body, p):      # raises on a damaged chunk (counts its messages)
                    pass
                chunks.append(fmt.chunk_entry(len(kept), record))
                inner = Chunk.read(ReadDataStream(BytesIO(body))).data
                for q, op, _, _ in _Segment("<chunk>", ReadStats()).spans(inner, 0, len(inner)):
                    if op == Opcode.MESSAGE:
                        cid = int.from_bytes(inner[q + 9:q + 11], "little")
                        counts[cid] = counts.get(cid, 0) + 1
            elif opcode == Opcode.CHANNEL:
                reader.channel(body)
                definitions += record
            elif opcode == Opcode.SCHEMA:
                Schema.read(ReadDataStream(BytesIO(body)))
                definitions += record
            elif opcode == Opcode.METADATA:
                metadata.append((len(kept), len(record), Metadata.read(ReadDataStream(BytesIO(body))).name))
            elif opcode != Opcode.HEADER:
                continue                    # not a record of ours: left out
        except Exception:                   # noqa: BLE001 - damage: counted, left out
            stats.corrupt_records += 1
            stats.skipped_bytes += len(record)
            continue
        kept += record
    return bytes(kept) + fmt.segment_end(len(kept), bytes(definitions), metadata, chunks, counts)
