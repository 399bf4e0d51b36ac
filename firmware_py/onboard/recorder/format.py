"""The recorder's log format: the segment files' names, the record layout, its kinds, its
CRCs and the payloads' JSON encoding. Pure: shared by the writer and the reader.

Files
-----
``DIR/NAME.NNNNN.fwrec``: NAME the recorder's name (``[A-Za-z0-9_-][A-Za-z0-9_.-]*``),
NNNNN the segment index in decimal, zero-padded to at least 5 digits, from 00000. A new
recorder on a directory takes the index after the highest one present (and the next free one
if another recorder creates it first): an existing segment is never written again. The
segments of NAME, in index order, are its log; each recorder's run starts with a new
segment, and ``t_us`` may start again from a lower value there (a reboot).

Byte format (version 1)
-----------------------
A segment is a sequence of records and nothing else; the first is a header record. Every
integer is little-endian::

    offset    size  field
    0         2     sync         0xA55A (bytes 5A A5)
    2         1     kind         u8: 0 header, 1 raw_in, 2 raw_out, 3 topic, 4 event
                                 (others reserved: a reader yields or ignores them)
    3         1     name_len     u8: N, 1..255 (writers; readers accept 0)
    4         8     t_us         i64: microseconds on the robot's monotonic clock (signed,
                                 so that a time on another, offset clock fits too)
    12        4     payload_len  u32: P, at most 2**24 (MAX_PAYLOAD)
    16        4     head_crc     u32: CRC-32 of bytes 2..15 (kind .. payload_len)
    20        N     name         ASCII
    20+N      P     payload
    20+N+P    4     crc          u32: CRC-32 of bytes 2 .. 20+N+P-1 (kind through the end
                                 of the payload, head_crc included)

A record is 24 + N + P bytes. CRC-32 is zlib's (ISO-HDLC: reflected polynomial
0xEDB88320, initial value and final xor 0xFFFFFFFF; CRC-32("123456789") = 0xCBF43926).

Payloads by kind (JSON is compact, UTF-8 with every non-ASCII character escaped; it uses
the tokens ``NaN``, ``Infinity`` and ``-Infinity`` for non-finite floats, as Python's
``json`` does, because a black box must keep the NaN command that tripped a failsafe):

* 0 header, name ``header``: JSON object ``{"format": 1, "robot": NAME, "segment": index,
  "first_segment": index of the first segment of this recorder's run, "unix_us": the
  wall-clock time given at open, "open_t_us": the monotonic time given at open (the pair
  maps the log's ``t_us`` to wall-clock time), "metadata": the caller's object}``. Its
  ``t_us``: the monotonic time the segment was opened (the last ``t_us`` given to
  ``poll``, ``open_t_us`` for the first segment).
* 1 raw_in / 2 raw_out, name the port (``mnav``, ``radio``): the bytes as read / written.
  Never empty; a chunk longer than MAX_PAYLOAD is split into consecutive records with the
  same ``t_us``.
* 3 topic: name the dataclass's class name if it is defined in ``firmware_py.kernel.messages``,
  else ``module.QualifiedName``; payload the JSON object of its fields in declaration order
  (what ``dataclasses.asdict`` gives): tuples as arrays, nested dataclasses as objects,
  enums as their value, numpy values as numbers/arrays, bytes as a hex string, anything else
  as its ``repr``. The reader rebuilds a message by name with every array made a tuple.
* 4 event, name the event kind (``mode``, ``failsafe``, ``command``): the JSON object of
  its fields.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import os
import re
import struct
import zlib
from pathlib import Path
from typing import Any

FORMAT_VERSION = 1
SYNC = b"\x5a\xa5"              # 0xA55A little-endian
HEADER_SIZE = 20                # sync .. head_crc
TRAILER_SIZE = 4
MAX_PAYLOAD = 2**24
SUFFIX = ".fwrec"


class Kind(enum.IntEnum):
    HEADER = 0
    RAW_IN = 1
    RAW_OUT = 2
    TOPIC = 3
    EVENT = 4


HEADER, RAW_IN, RAW_OUT, TOPIC, EVENT = Kind
KINDS = {int(k): k for k in Kind}           # a record's kind byte -> its Kind

_HEAD = struct.Struct("<BBqI")          # kind, name_len, t_us, payload_len (bytes 2..15)
FULL_HEAD = struct.Struct("<2sBBqII")   # sync .. head_crc
U32 = struct.Struct("<I")
_crc32 = zlib.crc32

NAME_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")
SEGMENT_RE = re.compile(r"(?P<name>[A-Za-z0-9_-][A-Za-z0-9_.-]*)\.(?P<index>\d{5,})" + re.escape(SUFFIX))
MESSAGES_MODULE = "firmware_py.kernel.messages"


def _json_default(o: Any) -> Any:
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return {f.name: getattr(o, f.name) for f in dataclasses.fields(o)}
    if isinstance(o, enum.Enum):
        return o.value
    if isinstance(o, (bytes, bytearray, memoryview)):
        return bytes(o).hex()
    if isinstance(o, (set, frozenset)):
        return list(o)
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    tolist = getattr(o, "tolist", None)         # numpy scalars and arrays
    if callable(tolist):
        try:
            return tolist()
        except Exception:                       # noqa: BLE001 - fall back to the repr
            pass
    return repr(o)


_ENCODER = json.JSONEncoder(separators=(",", ":"), default=_json_default)


def to_json(obj: Any) -> bytes:
    """A payload's compact JSON (see the payloads above); never fails on data."""
    try:
        return _ENCODER.encode(obj).encode()
    except (TypeError, ValueError, RecursionError):
        return _ENCODER.encode({"__unencodable__": repr(obj)}).encode()


def encode_record(kind: int, name: bytes, t_us: int, payload: bytes) -> bytes:
    """One record's bytes (``name`` already ASCII-encoded, 1..255 bytes)."""
    try:
        head = _HEAD.pack(kind, len(name), t_us, len(payload))
    except struct.error:
        raise ValueError(f"t_us must be an int64, got {t_us!r}") from None
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"a record's payload is at most {MAX_PAYLOAD} bytes, got {len(payload)}")
    hcrc = _crc32(head)
    hc = U32.pack(hcrc)
    crc = _crc32(payload, _crc32(name, _crc32(hc, hcrc)))
    return b"".join((SYNC, head, hc, name, payload, U32.pack(crc)))


def encode_name(name: str) -> bytes:
    """A record name as its bytes; TypeError or ValueError if it is not 1 to 255 ASCII characters."""
    if not isinstance(name, str):
        raise TypeError(f"a record name is a str, got {type(name).__name__}")
    if not 1 <= len(name) <= 255 or not name.isascii():
        raise ValueError(f"a record name is 1 to 255 ASCII characters, got {name!r}")
    return name.encode("ascii")


def topic_name(cls: type) -> str:
    """The record name of a topic of class ``cls``."""
    if cls.__module__ == MESSAGES_MODULE:
        return cls.__name__
    return f"{cls.__module__}.{cls.__qualname__}"


def log_names(directory: str | os.PathLike[str]) -> list[str]:
    """The names whose segments are in DIRECTORY."""
    return sorted({m["name"] for e in os.scandir(directory) if (m := SEGMENT_RE.fullmatch(e.name)) and e.is_file()})


def segment_name(path: str | os.PathLike[str]) -> str | None:
    """NAME of a segment file's path, or None if it is not one."""
    m = SEGMENT_RE.fullmatch(Path(path).name)
    return None if m is None else m["name"]


def segment_files(directory: str | os.PathLike[str], name: str) -> list[tuple[int, Path]]:
    """The segments of NAME in DIRECTORY as (index, path), in index order."""
    found = []
    for entry in os.scandir(directory):
        m = SEGMENT_RE.fullmatch(entry.name)
        if m and m["name"] == name and entry.is_file():
            found.append((int(m["index"]), Path(entry.path)))
    return sorted(found)
