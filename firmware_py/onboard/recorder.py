"""The robot's black box: every port's raw bytes, the decoded topics and the events, in
append-only, checksummed, size-rotated segment files that a crash cannot corrupt.

Writing
-------
Records are built in memory and written with one ``os.write`` (looped while partial) per
flush to a file opened ``O_APPEND | O_EXCL``; ``poll(t_us)``, called every loop iteration,
flushes once ``flush_interval_s`` has passed (by the injected ``t_us``; nothing here reads a
clock), fdatasyncs once ``fsync_interval_s`` has passed and rotates the segment after the
flush that took it to ``rotate_bytes`` or more. So:

* a record is on disk (in the kernel, safe from a crash of the process, ``kill -9``
  included) at most ``flush_interval_s`` after it was recorded, and safe from a power loss
  at most ``fsync_interval_s`` later (and when its segment is rotated or the recorder
  closed: both fsync). A flushed record is never touched again: a crash can only tear the
  record being written, which the reader detects and skips.
* an I/O error never raises into the caller: it is counted (``write_errors``), the records
  stay buffered and are retried at the next flush; beyond ``max_buffer_bytes`` the oldest
  are dropped (``dropped_records``). (A buffer that outgrows ``max_buffer_bytes`` while the
  writes succeed is flushed at once.) A write that failed part-way is truncated back to the
  last whole record (``ftruncate``); if even that fails, the reader skips the torn bytes.
* a segment holds at most ``rotate_bytes`` plus one flush (records are never split across
  segments); the next one is opened at the first flush after the rotation, so a segment
  never holds its header alone (a crash between creating a segment and its first write can
  leave an empty file: a segment without records).
* fsync blocks (tens of ms on an SD card): the periodic one runs on a background thread
  (``background_sync``, on by default: fdatasync releases the GIL, the loop goes on writing
  to the same file); the ones at rotation and close wait. ``fsync_interval_s = None`` syncs
  only at rotation and close.
* Invalid arguments (a name that is not 1-255 ASCII characters, a ``t_us`` that is not an
  int64, a topic that is not a dataclass instance, a use after ``close``) are programming
  errors and raise ``ValueError``/``TypeError``. A field value JSON cannot hold is written
  as its ``repr`` (see TOPIC); a payload JSON cannot encode at all (a dict with tuple keys)
  is written as ``{"__unencodable__": repr}``: recording never fails on data.
* Not thread-safe: one recorder per loop.

Cost, measured on the development machine (x86-64 VM, CPython 3.11, `time.perf_counter`
over 200 000 records of one kind, 10 a 20 ms tick, the flushes included; ``_bench`` in this
module): a raw 64-byte chunk 1.4-2 us per record, an event with three fields 3-4.5 us, a
``VehicleState`` topic 5.5-7 us, an ``ImuSample`` (15 fields) 9.5-11 us (JSON encoding of
the floats is most of it). A realistic 50 Hz tick (5 raw chunks, 4 topics, an event every
fifth tick, ``poll``) costs 32 us, 3.5 us per record, 0.16 % of the period; reading back
takes about 2.3 us per record.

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

Reading
-------
At a record boundary the reader checks sync, head_crc, payload_len <= MAX_PAYLOAD and crc.

* The file ends inside a record (fewer than 20 bytes left that start like a sync marker, or a
  valid header whose record runs past the end): a torn tail, a crash mid-write. The bytes are
  skipped (``skipped_bytes``), ``torn_tail`` is set, the segment ends.
* Any other failure: a corrupt record (``corrupt_records``). The reader scans forward for the
  next sync marker that starts a valid record (or a torn tail), skips the bytes in between and
  continues; if there is none, the rest of the segment is skipped. head_crc is why a corrupted length in the middle of a file is not mistaken for a
  torn tail (which would lose the rest of the segment) and never makes the reader trust a
  bogus length.

A raw payload that itself holds a complete valid record image can be mistaken for a record
only while resynchronising after a corrupt record in front of it.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import os
import re
import struct
import threading
import zlib
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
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
_KINDS = {int(k): k for k in Kind}

_HEAD = struct.Struct("<BBqI")          # kind, name_len, t_us, payload_len (bytes 2..15)
_FULL_HEAD = struct.Struct("<2sBBqII")  # sync .. head_crc
_U32 = struct.Struct("<I")
_crc32 = zlib.crc32
_os_write = os.write                    # one indirection, so that tests can make it fail
_fdatasync = getattr(os, "fdatasync", os.fsync)

_NAME_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")
_SEGMENT_RE = re.compile(r"(?P<name>[A-Za-z0-9_-][A-Za-z0-9_.-]*)\.(?P<index>\d{5,})" + re.escape(SUFFIX))
_MESSAGES_MODULE = "firmware_py.kernel.messages"


class RecorderError(OSError):
    """The recorder's directory or first segment cannot be created or opened."""


@dataclass
class RecorderCounters:
    records: int = 0            # records accepted (header records not included)
    bytes_written: int = 0      # bytes on disk, header records included
    flushes: int = 0            # successful flushes that wrote something
    fsyncs: int = 0
    rotations: int = 0          # segments opened after the first
    write_errors: int = 0       # failed writes, opens, syncs and closes
    dropped_records: int = 0    # records lost: buffer full while failing, or unwritten at close

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


# --- encoding ---------------------------------------------------------------------------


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


def _to_json(obj: Any) -> bytes:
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
    hc = _U32.pack(hcrc)
    crc = _crc32(payload, _crc32(name, _crc32(hc, hcrc)))
    return b"".join((SYNC, head, hc, name, payload, _U32.pack(crc)))


def _encode_name(name: str) -> bytes:
    if not isinstance(name, str):
        raise TypeError(f"a record name is a str, got {type(name).__name__}")
    if not 1 <= len(name) <= 255 or not name.isascii():
        raise ValueError(f"a record name is 1 to 255 ASCII characters, got {name!r}")
    return name.encode("ascii")


def _topic_name(cls: type) -> str:
    if cls.__module__ == _MESSAGES_MODULE:
        return cls.__name__
    return f"{cls.__module__}.{cls.__qualname__}"


def log_names(directory: str | os.PathLike[str]) -> list[str]:
    """The names whose segments are in DIRECTORY."""
    return sorted({m["name"] for e in os.scandir(directory) if (m := _SEGMENT_RE.fullmatch(e.name)) and e.is_file()})


def segment_name(path: str | os.PathLike[str]) -> str | None:
    """NAME of a segment file's path, or None if it is not one."""
    m = _SEGMENT_RE.fullmatch(Path(path).name)
    return None if m is None else m["name"]


def segment_files(directory: str | os.PathLike[str], name: str) -> list[tuple[int, Path]]:
    """The segments of NAME in DIRECTORY as (index, path), in index order."""
    found = []
    for entry in os.scandir(directory):
        m = _SEGMENT_RE.fullmatch(entry.name)
        if m and m["name"] == name and entry.is_file():
            found.append((int(m["index"]), Path(entry.path)))
    return sorted(found)


# --- writing ----------------------------------------------------------------------------


class Recorder:
    """Records into ``DIRECTORY/NAME.NNNNN.fwrec`` (see the module docstring)."""

    def __init__(self, directory: str | os.PathLike[str], name: str, *,
                 flush_interval_s: float = 0.5, fsync_interval_s: float | None = 5.0,
                 rotate_bytes: int = 64 * 2**20, max_buffer_bytes: int = 4 * 2**20,
                 unix_us: int = 0, metadata: dict | None = None, t_us: int = 0,
                 background_sync: bool = True) -> None:
        if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
            raise ValueError(f"a recorder name matches {_NAME_RE.pattern}, got {name!r}")
        if flush_interval_s < 0:
            raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s}")
        if fsync_interval_s is not None and fsync_interval_s < 0:
            raise ValueError(f"fsync_interval_s must be >= 0 or None, got {fsync_interval_s}")
        if rotate_bytes <= 0 or max_buffer_bytes <= 0:
            raise ValueError("rotate_bytes and max_buffer_bytes must be positive")
        self.directory = Path(directory)
        self.name = name
        self.counters = RecorderCounters()
        self._flush_us = round(flush_interval_s * 1e6)
        self._fsync_us = None if fsync_interval_s is None else round(fsync_interval_s * 1e6)
        self._rotate_bytes = int(rotate_bytes)
        self._max_buffer = int(max_buffer_bytes)
        self._unix_us = int(unix_us)
        self._open_t_us = int(t_us)
        self._metadata = json.loads(_to_json({} if metadata is None else metadata))  # a snapshot
        self._now_us = self._open_t_us          # the last t_us given to poll
        self._last_flush_us = self._open_t_us
        self._last_fsync_us = self._open_t_us
        self._pending: deque[bytes] = deque()   # encoded records not yet written
        self._pending_bytes = 0
        self._failing = False                   # the last write failed
        self._unsynced = False                  # bytes written since the last fsync
        self.background_sync = background_sync
        self._syncing: threading.Thread | None = None
        self._closed = False
        self._fd: int | None = None
        self._head = b""                        # the current segment's unwritten header
        self._segment_bytes = 0
        self._paths: list[Path] = []
        self._names: dict[str, bytes] = {}
        self._topics: dict[type, tuple[bytes, tuple[str, ...]]] = {}
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            existing = segment_files(self.directory, name)
            self._next_index = existing[-1][0] + 1 if existing else 0
            self._open_next()
            if self._fd is None:
                raise RecorderError(f"{self.directory}: no segment opened for {name!r}")
            self._write_all(self._fd, self._head)
        except OSError as e:
            self._abandon()
            raise RecorderError(e.errno, f"recorder {name!r}: cannot open a segment in "
                                f"{self.directory}: {e.strerror or e}", str(self.directory)) from e
        self.counters.bytes_written += len(self._head)
        self._segment_bytes = len(self._head)
        self._head = b""
        self._unsynced = True
        self._sync()

    # -- the API -----------------------------------------------------------------------

    @property
    def paths(self) -> list[Path]:
        """The segment files this recorder has written, in order."""
        return list(self._paths)

    @property
    def buffered_bytes(self) -> int:
        """Bytes of records recorded and not yet written."""
        return self._pending_bytes

    @property
    def closed(self) -> bool:
        return self._closed

    def raw_in(self, t_us: int, port: str, data: bytes) -> None:
        if data:
            self._raw(RAW_IN, t_us, port, data)

    def raw_out(self, t_us: int, port: str, data: bytes) -> None:
        if data:
            self._raw(RAW_OUT, t_us, port, data)

    def topic(self, t_us: int, message: Any) -> None:
        codec = self._topics.get(type(message))
        if codec is None:
            codec = self._topic_codec(type(message))
        name, fields = codec
        payload = _to_json({f: getattr(message, f) for f in fields})
        self._append(encode_record(TOPIC, name, t_us, payload))

    def event(self, t_us: int, kind: str, /, **fields: Any) -> None:
        self._append(encode_record(EVENT, self._name(kind), t_us, _to_json(fields)))

    def poll(self, t_us: int) -> None:
        """Flush, sync and rotate as due at ``t_us``; call it every loop iteration. A time
        that went back counts as an interval passed."""
        self._check_open()
        self._now_us = t_us
        since = t_us - self._last_flush_us
        if since >= self._flush_us or since < 0:
            self.flush()
        if self._fsync_us is not None:
            since = t_us - self._last_fsync_us
            if since >= self._fsync_us or since < 0:
                self._last_fsync_us = t_us
                self._sync(wait=False)

    def flush(self) -> None:
        """Write every buffered record now (never raises on an I/O error)."""
        self._check_open()
        self._last_flush_us = self._now_us
        if self._pending:
            self._write_pending()

    def close(self) -> None:
        """Flush, fsync and close; records that could not be written count as dropped.
        Idempotent; never raises on an I/O error."""
        if self._closed:
            return
        self._closed = True
        if self._pending:
            self._write_pending()
        if self._pending:
            self.counters.dropped_records += len(self._pending)
            self._pending.clear()
            self._pending_bytes = 0
        self._close_segment()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"recorder {self.name!r} is closed")

    def _name(self, name: str) -> bytes:
        b = self._names.get(name)
        if b is None:
            b = _encode_name(name)
            if len(self._names) < 4096:
                self._names[name] = b
        return b

    def _topic_codec(self, cls: type) -> tuple[bytes, tuple[str, ...]]:
        if not dataclasses.is_dataclass(cls):
            raise TypeError(f"a topic is a dataclass instance, got {cls.__name__}")
        codec = (_encode_name(_topic_name(cls)), tuple(f.name for f in dataclasses.fields(cls)))
        self._topics[cls] = codec
        return codec

    def _raw(self, kind: Kind, t_us: int, port: str, data: bytes) -> None:
        name = self._name(port)
        if not isinstance(data, (bytes, bytearray)):
            data = bytes(data)
        if len(data) <= MAX_PAYLOAD:
            self._append(encode_record(kind, name, t_us, data))
        else:
            for i in range(0, len(data), MAX_PAYLOAD):
                self._append(encode_record(kind, name, t_us, data[i:i + MAX_PAYLOAD]))

    def _append(self, record: bytes) -> None:
        self._check_open()
        self._pending.append(record)
        self._pending_bytes += len(record)
        self.counters.records += 1
        if self._pending_bytes > self._max_buffer:
            if not self._failing:
                self._last_flush_us = self._now_us
                self._write_pending()
            self._drop_oldest()

    def _drop_oldest(self) -> None:
        pending = self._pending
        while self._pending_bytes > self._max_buffer and pending:
            self._pending_bytes -= len(pending.popleft())
            self.counters.dropped_records += 1

    @staticmethod
    def _write_all(fd: int, data: bytes) -> None:
        view = memoryview(data)
        done = 0
        while done < len(data):
            done += _os_write(fd, view[done:])

    def _open_next(self) -> None:
        """Create the next segment (O_EXCL: never an existing file) and build its header."""
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND | getattr(os, "O_CLOEXEC", 0)
        for _ in range(10_000):
            index = self._next_index
            path = self.directory / f"{self.name}.{index:05d}{SUFFIX}"
            try:
                fd = os.open(path, flags, 0o644)
            except FileExistsError:
                self._next_index += 1
                continue
            self._next_index += 1
            break
        else:
            raise FileExistsError(f"no free segment index in {self.directory}")
        self._fd, self._segment_index, self._segment_bytes = fd, index, 0
        if self._paths:
            self.counters.rotations += 1
        else:
            self._first_segment = index
        self._paths.append(path)
        header = {"format": FORMAT_VERSION, "robot": self.name, "segment": index,
                  "first_segment": self._first_segment, "unix_us": self._unix_us,
                  "open_t_us": self._open_t_us, "metadata": self._metadata}
        self._head = encode_record(HEADER, b"header", int(self._now_us), _to_json(header))
        try:                                    # make the new directory entry durable
            dir_fd = os.open(self.directory, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except OSError:
            self.counters.write_errors += 1

    def _write_pending(self) -> None:
        pending = self._pending
        try:
            if self._fd is None:
                self._open_next()
            if self._fd is None:
                raise RecorderError(f"{self.directory}: no segment open to write to")
        except OSError:
            self.counters.write_errors += 1
            self._failing = True
            self._drop_oldest()
            return
        fd = self._fd
        head = self._head
        data = b"".join((head, *pending)) if head else b"".join(pending)
        view = memoryview(data)
        done = 0
        try:
            while done < len(data):
                done += _os_write(fd, view[done:])
        except OSError:
            pass
        self._segment_bytes += done
        self.counters.bytes_written += done
        if done:
            self._unsynced = True
        if done == len(data):
            pending.clear()
            self._pending_bytes = 0
            self._head = b""
            self._failing = False
            self.counters.flushes += 1
            if self._segment_bytes >= self._rotate_bytes:
                self._close_segment()           # the next flush opens the next segment
            return
        # failed part-way: forget what was written whole, cut back a torn record
        self.counters.write_errors += 1
        self._failing = True
        rest = done
        if head:
            if rest >= len(head):
                rest -= len(head)
                self._head = b""
            else:
                self._cut(fd, rest)
                rest = 0
        while rest and rest >= len(pending[0]):
            n = len(pending.popleft())
            rest -= n
            self._pending_bytes -= n
        if rest:
            self._cut(fd, rest)
        self._drop_oldest()

    def _cut(self, fd: int, torn: int) -> None:
        """Truncate the ``torn`` bytes of a record written in part (the reader would skip
        them anyway; this keeps the segment clean)."""
        try:
            os.ftruncate(fd, self._segment_bytes - torn)
        except OSError:
            self.counters.write_errors += 1
            return
        self._segment_bytes -= torn
        self.counters.bytes_written -= torn

    def _sync(self, wait: bool = True) -> None:
        """fdatasync the segment: here (``wait``: at rotation and close) or, from ``poll``, on
        a background thread with a duplicate of the descriptor, so the loop never blocks on
        the disk (an SD card takes tens of ms); a sync still running is not queued twice."""
        if wait:
            self._join_sync()                           # a background one first: its count, its errors
        if self._fd is None or not self._unsynced:
            return
        if not wait and self.background_sync:
            if self._syncing is not None and self._syncing.is_alive():
                return                                  # the previous one covers most of it
            try:
                fd = os.dup(self._fd)
            except OSError:
                self.counters.write_errors += 1
                return
            self._unsynced = False
            self._syncing = threading.Thread(target=self._sync_fd, args=(fd,), name="recorder-fsync", daemon=True)
            self._syncing.start()
            return
        try:
            _fdatasync(self._fd)
        except OSError:
            self.counters.write_errors += 1
            return
        self._unsynced = False
        self.counters.fsyncs += 1

    def _sync_fd(self, fd: int) -> None:
        try:
            _fdatasync(fd)
            self.counters.fsyncs += 1
        except OSError:
            self.counters.write_errors += 1
        finally:
            os.close(fd)

    def _join_sync(self) -> None:
        if self._syncing is not None:
            self._syncing.join()
            self._syncing = None

    def _close_segment(self) -> None:
        if self._fd is None:
            return
        self._sync()
        try:
            os.close(self._fd)
        except OSError:
            self.counters.write_errors += 1
        self._fd = None
        self._unsynced = False

    def _abandon(self) -> None:
        """__init__ failed: close and remove the segment it created, if any."""
        if self._fd is not None:
            try:
                os.close(self._fd)
                self._paths[-1].unlink()
            except OSError:
                pass
            self._fd = None


# --- reading ----------------------------------------------------------------------------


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
    if isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == _MESSAGES_MODULE:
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
    _, kind, name_len, t_us, payload_len, hcrc = _FULL_HEAD.unpack_from(data, p)
    if data[p:p + 2] != SYNC or _crc32(data[p + 2:p + 16]) != hcrc or payload_len > MAX_PAYLOAD:
        return _BAD, p
    end = p + HEADER_SIZE + name_len + payload_len + TRAILER_SIZE
    if end > n:
        return _TORN, n
    if _crc32(memoryview(data)[p + 2:end - 4]) != _U32.unpack_from(data, end - 4)[0]:
        return _BAD, p
    return _OK, end


def _records(data: bytes, segment: str, stats: ReadStats) -> Iterator[Record]:
    n = len(data)
    p = 0
    while p < n:
        status, end = _check(data, p, n)
        if status == _OK:
            _, kind, name_len, t_us, _, _ = _FULL_HEAD.unpack_from(data, p)
            try:
                name = data[p + HEADER_SIZE:p + HEADER_SIZE + name_len].decode("ascii")
            except UnicodeDecodeError:
                name = data[p + HEADER_SIZE:p + HEADER_SIZE + name_len].decode("ascii", "replace")
            stats.records += 1
            yield Record(_KINDS.get(kind, kind), t_us, name,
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
    return _records(data, str(path), stats)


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
        names = sorted({m["name"] for e in os.scandir(path) if (m := _SEGMENT_RE.fullmatch(e.name))})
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


def _bench(n: int = 200_000) -> dict[str, float]:
    """Microseconds per record of each kind (records flushed every 10, as at 50 Hz)."""
    import tempfile
    import time

    from firmware_py.kernel.messages import ImuSample, VehicleState
    imu = ImuSample(1, *(0.1 * i + 1e-3 for i in range(14)))
    state = VehicleState(1, 12.345678, -3.21, 0.7, 4.99, 0.02, 0.01)
    raw = bytes(range(64))
    cases = {
        "raw_in 64 B": lambda r, t: r.raw_in(t, "mnav", raw),
        "event 3 fields": lambda r, t: r.event(t, "mode", old="auto", new="hold", reason=3),
        "topic VehicleState": lambda r, t: r.topic(t, state),
        "topic ImuSample": lambda r, t: r.topic(t, imu),
    }
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for label, call in cases.items():
            with Recorder(d, "bench", flush_interval_s=0.02, fsync_interval_s=None) as rec:
                t0 = time.perf_counter()
                for i in range(n):                  # 10 records per 20 ms tick
                    t_us = i // 10 * 20_000
                    call(rec, t_us)
                    if i % 10 == 9:
                        rec.poll(t_us)
                out[label] = (time.perf_counter() - t0) / n * 1e6
    return out
