"""The recorder's on-board writer: records every port's raw bytes, the decoded topics and the
events into MCAP segment files, size-rotated (the layout in ``firmware_py.onboard.recorder.format``).

Writing
-------
Each record is built in memory as an MCAP Message; ``poll(t_us)``, called every loop iteration,
flushes once ``flush_interval_s`` has passed (by the injected ``t_us``; nothing here reads a
clock): the messages recorded since the last flush go out as one Chunk (with its CRC), after
the definitions of channels first used among them, in one ``os.write`` (looped while partial)
to a file opened ``O_APPEND | O_EXCL``. It fdatasyncs once ``fsync_interval_s`` has passed and
rotates the segment after the flush that took it to ``rotate_bytes`` or more (the segment is
closed with DataEnd, Footer and magic: a complete MCAP file). So:

* a record is on disk (in the kernel, safe from a crash of the process, ``kill -9``
  included) at most ``flush_interval_s`` after it was recorded, and safe from a power loss
  at most ``fsync_interval_s`` later (and when its segment is rotated or the recorder
  closed: both fsync). A flushed chunk is never touched again: a crash can only tear the
  chunk being written, which the reader detects (it ends the segment there).
* an I/O error never raises into the caller: it is counted (``write_errors``), the records
  stay buffered and are retried at the next flush; beyond ``max_buffer_bytes`` the oldest
  are dropped (``dropped_records``; a channel's definition is never dropped). (A buffer that
  outgrows ``max_buffer_bytes`` while the writes succeed is flushed at once.) A write that
  failed part-way is truncated back to where the flush began (``ftruncate``) and retried
  whole; if even that fails the segment is given up and the next flush opens a new one.
* a segment holds at most ``rotate_bytes`` plus one flush (a chunk is never split across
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
  as its ``repr``; a payload JSON cannot encode at all (a dict with tuple keys) is written as
  ``{"__unencodable__": repr}``: recording never fails on data.
* Not thread-safe: one recorder per loop.

The cost of recording is measured by ``tests/bench_recorder.py`` and, per control period, by
``python -m firmware_py bench runtime`` (its ``recorder`` phase).
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_py.onboard.recorder import format as fmt
from firmware_py.onboard.recorder.format import (EVENT_CHANNEL, FORMAT_VERSION, MAX_PAYLOAD, NAME_RE, RAW_IN, RAW_OUT,
                                                 SUFFIX, ChannelSpec, Kind, encode_name, segment_files, to_json)

_os_write = os.write                    # every write goes through this name (tests make it fail)
_message_record = fmt.message_record
_message_channel = fmt.message_channel
_fdatasync = getattr(os, "fdatasync", os.fsync)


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


class Recorder:
    """Records into ``DIRECTORY/NAME.NNNNN.mcap`` (see the module docstring and ``format``)."""

    def __init__(self, directory: str | os.PathLike[str], name: str, *,
                 flush_interval_s: float = 0.5, fsync_interval_s: float | None = 5.0,
                 rotate_bytes: int = 64 * 2**20, max_buffer_bytes: int = 4 * 2**20,
                 unix_us: int = 0, metadata: dict | None = None, t_us: int = 0,
                 background_sync: bool = True) -> None:
        if not isinstance(name, str) or not NAME_RE.fullmatch(name):
            raise ValueError(f"a recorder name matches {NAME_RE.pattern}, got {name!r}")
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
        # log_time = (unix_us + t_us - open_t_us) * 1000: wall-clock ns (format's "Times")
        self._log_base_ns = (self._unix_us - self._open_t_us) * 1000
        self._metadata = json.loads(to_json({} if metadata is None else metadata))  # a snapshot
        self._now_us = self._open_t_us          # the last t_us given to poll
        self._last_flush_us = self._open_t_us
        self._last_fsync_us = self._open_t_us
        self._pending: deque[bytes] = deque()   # Message records not yet written
        self._pending_bytes = 0
        self._failing = False                   # the last write failed
        self._unsynced = False                  # bytes written since the last fsync
        self.background_sync = background_sync
        self._syncing: threading.Thread | None = None
        self._closed = False
        self._fd: int | None = None
        self._head = b""                        # the current segment's unwritten start
        self._segment_bytes = 0
        self._paths: list[Path] = []
        self._defs: list[bytes] = []            # every channel's definition, for each new segment
        self._new_defs: list[bytes] = []        # definitions not yet in the current segment
        self._channels: dict[Any, list[int]] = {}   # key -> [channel id, next sequence]
        self._topics: dict[type, tuple[list[int], tuple[str, ...], str | None]] = {}
        self._library = f"firmware_py {_version()}; mcap {_mcap_version()}"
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
        channel, fields, view = codec
        log_ns = self._log_ns(t_us)
        payload = to_json({f: getattr(message, f) for f in fields})
        if view == "pose":
            payload = fmt.with_pose(payload, message, log_ns)
        elif view == "fix":
            payload = fmt.with_fields(payload, fmt.fix_fields(message, log_ns))
        self._message(channel, t_us, log_ns, payload)

    def topic_json(self, t_us: int, name: str, payload: bytes) -> None:
        """A topic given as its name and JSON (``log convert``: a class no longer at hand);
        its channel has a schema without properties."""
        key = ("topic-json", name)
        channel = self._channels.get(key)
        if channel is None:
            spec = ChannelSpec(fmt.TOPIC, encode_name(name), f"/{name}", "json", f"firmware_py.{name}",
                               b'{"type":"object"}')
            channel = self._channel(spec, key)
        self._message(channel, t_us, self._log_ns(t_us), bytes(payload))

    def event(self, t_us: int, kind: str, /, **fields: Any) -> None:
        encode_name(kind)
        log_ns = self._log_ns(t_us)
        self._message(self._channel(EVENT_CHANNEL, ("event",)), t_us, log_ns,
                      fmt.event_payload(kind, to_json(fields), log_ns,
                                        fmt.event_level(kind, fields.get("severity"))))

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
        if self._pending or self._new_defs:
            self._write_pending()

    def close(self) -> None:
        """Flush, close the segment (DataEnd, Footer), fsync and close; records that could not
        be written count as dropped. Idempotent; never raises on an I/O error."""
        if self._closed:
            return
        self._closed = True
        if self._pending or self._new_defs:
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

    def _log_ns(self, t_us: int) -> int:
        if not isinstance(t_us, int):
            raise ValueError(f"t_us must be an int64, got {t_us!r}")
        log_ns = self._log_base_ns + t_us * 1000
        return log_ns if log_ns >= 0 else 0

    def _channel(self, spec: ChannelSpec, key: Any) -> list[int]:
        """The [id, next sequence] of a channel, defined at its first use."""
        entry = self._channels.get(key)
        if entry is None:
            channel_id = len(self._channels) + 1
            definition = fmt.definitions(channel_id, channel_id, spec, self.name)
            self._defs.append(definition)
            self._new_defs.append(definition)
            entry = self._channels[key] = [channel_id, 0]
        return entry

    def _topic_codec(self, cls: type) -> tuple[list[int], tuple[str, ...], str | None]:
        if not dataclasses.is_dataclass(cls):
            raise TypeError(f"a topic is a dataclass instance, got {cls.__name__}")
        codec = (self._channel(fmt.topic_channel(cls), cls), tuple(f.name for f in dataclasses.fields(cls)),
                 fmt.foxglove_view(cls))
        self._topics[cls] = codec
        return codec

    def _raw(self, kind: Kind, t_us: int, port: str, data: bytes) -> None:
        channel = self._channels.get((kind, port))
        if channel is None:
            channel = self._channel(fmt.raw_channel(kind, encode_name(port)), (kind, port))
        if type(data) is not bytes:
            data = bytes(data)
        log_ns = self._log_ns(t_us)
        if len(data) <= MAX_PAYLOAD:
            self._message(channel, t_us, log_ns, data)
            return
        for i in range(0, len(data), MAX_PAYLOAD):
            self._message(channel, t_us, log_ns, data[i:i + MAX_PAYLOAD])

    def _message(self, channel: list[int], t_us: int, log_ns: int, data: bytes) -> None:
        self._check_open()
        record = _message_record(channel[0], channel[1], log_ns, t_us, data)
        channel[1] += 1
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
        """Create the next segment (O_EXCL: never an existing file) and build its start."""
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
                  "open_t_us": self._open_t_us, "t_us": int(self._now_us), "metadata": self._metadata}
        # every channel known so far is defined again: each segment is a file on its own
        start, self._seg_metadata = fmt.segment_start(header, self._library)
        self._head = start + b"".join(self._defs)
        self._new_defs = []
        self._seg_chunks: list[tuple[int, int, int, int, int]] = []     # the summary's index of the segment
        self._seg_counts: dict[int, int] = {}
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
        chunk = fmt.chunk(list(pending)) if pending else b""
        data = b"".join((self._head, *self._new_defs, chunk))
        view = memoryview(data)
        done = 0
        try:
            while done < len(data):
                done += _os_write(fd, view[done:])
        except OSError:
            pass
        if done == len(data):
            if chunk:
                self._seg_chunks.append(fmt.chunk_entry(self._segment_bytes + len(data) - len(chunk), chunk))
                counts = self._seg_counts
                for record in pending:
                    cid = _message_channel(record)
                    counts[cid] = counts.get(cid, 0) + 1
            self._segment_bytes += done
            self.counters.bytes_written += done
            self._unsynced = True
            pending.clear()
            self._pending_bytes = 0
            self._head = b""
            self._new_defs = []
            self._failing = False
            self.counters.flushes += 1
            if self._segment_bytes >= self._rotate_bytes:
                self._close_segment()           # the next flush opens the next segment
            return
        # failed part-way: cut the segment back to where this flush began and retry it whole
        self.counters.write_errors += 1
        self._failing = True
        if done:
            try:
                os.ftruncate(fd, self._segment_bytes)
            except OSError:
                # the torn bytes stay: this segment ends there, the next flush opens a new one
                # (which carries the header and every definition again)
                self.counters.write_errors += 1
                self._segment_bytes += done
                self.counters.bytes_written += done
                self._unsynced = True
                self._give_up_segment()
        self._drop_oldest()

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
        """End the segment as a complete, indexed MCAP file (DataEnd, the summary, Footer,
        magic), sync, close."""
        if self._fd is None:
            return
        end = fmt.segment_end(self._segment_bytes, b"".join(self._defs), self._seg_metadata, self._seg_chunks,
                              self._seg_counts)
        try:
            self._write_all(self._fd, end)
            self._segment_bytes += len(end)
            self.counters.bytes_written += len(end)
            self._unsynced = True
        except OSError:
            self.counters.write_errors += 1
        self._give_up_segment()

    def _give_up_segment(self) -> None:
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


def _version() -> str:
    from firmware_py import __version__
    return __version__


def _mcap_version() -> str:
    import mcap
    return getattr(mcap, "__version__", "?")
