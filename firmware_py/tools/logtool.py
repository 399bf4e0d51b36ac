"""Tools over a robot's recorder log (the black box of ``firmware_py.onboard.recorder``, read with its ``reader``), for
``python -m firmware_py log info|export|plot LOG``. Pure functions: nothing here prints.

A log is named by a directory (``robot`` names whose, when it holds the segments of several
robots) or by one segment file (``NAME.NNNNN.mcap``: every segment of NAME beside it is read);
``resolve`` turns either into (directory, robot).

* ``info``: what a log holds. Its segments (names, bytes), first and last ``t_us`` (the
  smallest and largest seen: after a reboot the clock may start again) and the duration, the
  wall-clock start (ISO 8601 UTC, from the first header's ``unix_us`` / ``open_t_us``; None when
  the recorder was given no wall-clock time, ``unix_us`` 0), the metadata keys and scenario,
  record counts by kind and by (kind, name), raw bytes per port and direction, the reader's
  ``ReadStats`` (corrupt records, skipped bytes, torn tail), and the events (at most
  ``MAX_EVENTS``; ``t_s`` from the log's first ``t_us``). ``format_info`` makes it readable text.
* ``export_csv``: one ``<Topic>.csv`` per topic name, ``events.csv`` and a ``raw.csv`` summary
  (see the function for the columns and the flattening of arrays and nested objects).
* ``export_tlog``: the MAVLink frames of the ``radio`` and ``gcs`` ports, both directions,
  decoded with the robot's own codec (``firmware_py.drivers.radio.mavlink.MavCodec``: CRC-checked, garbage
  skipped; signatures are not verified, no key being needed) and written as a telemetry log
  (``firmware_py.drivers.radio.tlog.TlogWriter``) that MAVProxy, ``mavlogdump.py`` and pymavlink read.
* ``plot``: PNGs of the estimated track, the commands and the speeds (matplotlib's Agg
  canvas on bare figures: no pyplot, no screen, the caller's backend untouched).

Bad input never escapes as an unexpected exception: a path that is not a log raises
``LogToolError`` (a ``ValueError``) with a message naming the problem; damage inside a log (a
torn tail, corrupt records, a payload that is not JSON) is counted and skipped, as the reader
does. Output files are written to a temporary name and renamed, so a failed export never
leaves a half-written file under the final name.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as _dt
import json
import math
import os
import re
import tempfile
from collections import Counter
from collections.abc import Iterator
from itertools import islice
from pathlib import Path
from typing import IO, Any

from firmware_py.onboard.recorder.format import EVENT, HEADER, RAW_IN, RAW_OUT, SUFFIX, TOPIC, Kind, log_names, segment_files, segment_name
from firmware_py.onboard.recorder.reader import ReadStats, Record, read_log

MAX_EVENTS = 200                 # events listed by ``info``
RAW_HEAD_BYTES = 32              # bytes of each raw record shown in raw.csv
TLOG_PORTS = ("radio", "gcs")    # the ports carrying MAVLink
MAX_EVENT_LINES = 200            # event markers drawn on the commands plot
TRUTH = "firmware_py.hil.data.importers.Truth"   # the true pose: a HIL run's NAME.truth log, an import's

_SAFE_RE = re.compile(r"[^A-Za-z0-9_.-]")


class LogToolError(ValueError):
    """A path that is not a recorder log, or an output that cannot be written."""


class NothingToPlot(LogToolError):
    """A log with none of the plotted topics."""


# --- finding and reading a log ------------------------------------------------------------


def resolve(path: str | os.PathLike[str], robot: str | None = None) -> tuple[Path, str]:
    """(directory, robot) of a log directory or segment file (see the module docstring)."""
    p = Path(path)
    try:
        if p.is_dir():
            names = log_names(p)
            if not names:
                raise LogToolError(f"{p}: no recorder log here (no NAME.NNNNN{SUFFIX} file)")
            if robot is None:
                if len(names) > 1:
                    raise LogToolError(f"{p}: holds the logs of several robots ({', '.join(names)}); "
                                       "name one")
                return p, names[0]
            if robot not in names:
                raise LogToolError(f"{p}: no log of robot {robot!r} (there are: {', '.join(names)})")
            return p, robot
        if p.is_file():
            name = segment_name(p)
            if name is None:
                raise LogToolError(f"{p}: not a recorder segment (a segment is named NAME.NNNNN{SUFFIX})")
            if robot is not None and robot != name:
                raise LogToolError(f"{p}: a segment of robot {name!r}, not {robot!r}")
            return p.parent, name
        if p.exists():
            raise LogToolError(f"{p}: neither a directory nor a segment file")
    except OSError as e:
        raise LogToolError(f"{p}: cannot read: {e.strerror or e}") from e
    raise LogToolError(f"{p}: no such file or directory")


def robots(path: str | os.PathLike[str], robot: str | None = None) -> list[tuple[Path, str]]:
    """Every (directory, robot) that ``path`` names: the one robot's (``resolve``), or, for a
    folder holding several robots' logs and no ``robot`` given, each of theirs (a fleet's log
    folder, as ``sim --record`` writes it)."""
    p = Path(path)
    if robot is None:
        try:
            names = log_names(p) if p.is_dir() else []
        except OSError as e:
            raise LogToolError(f"{p}: cannot read: {e.strerror or e}") from e
        if len(names) > 1:
            return [(p, name) for name in names]
    return [resolve(path, robot)]


def _records(directory: Path, robot: str, stats: ReadStats) -> Iterator[Record]:
    """The log's valid records; an I/O error (a segment removed or unreadable while read)
    becomes a LogToolError."""
    try:
        yield from read_log(directory, robot, stats)
    except OSError as e:
        raise LogToolError(f"{directory}: cannot read the log of {robot!r}: {e.strerror or e}") from e


def _readable(directory: Path, robot: str, stats: ReadStats, error: type[LogToolError] | None = None) -> None:
    """Refuse a log of which nothing could be read (an export of it would be empty)."""
    if stats.records == 0:
        raise (error or LogToolError)(f"{directory}: the log of {robot!r} has no readable record"
                           + (f" ({stats.damage()})" if stats.damaged else ""))


def _json(rec: Record) -> Any:
    """The record's JSON payload, or None if it is not JSON (counted by the callers)."""
    try:
        return rec.json()
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None


def _kind_name(kind: int) -> str:
    try:
        return Kind(kind).name.lower()
    except ValueError:
        return f"kind_{int(kind)}"


def _iso_utc(unix_us: int) -> str | None:
    try:
        t = _dt.datetime.fromtimestamp(unix_us / 1e6, tz=_dt.timezone.utc)
    except (OverflowError, OSError, ValueError):
        return None
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


class _WallClock:
    """Maps the log's ``t_us`` to Unix microseconds with the latest header seen."""

    def __init__(self) -> None:
        self.offset_us: int | None = None          # unix_us - open_t_us

    def header(self, h: Any) -> bool:
        """Take a header's mapping; True when it starts a recorder run (a new clock)."""
        if not isinstance(h, dict):
            return False
        try:
            unix_us, open_t_us = int(h["unix_us"]), int(h["open_t_us"])
        except (KeyError, TypeError, ValueError):
            return False
        self.offset_us = unix_us - open_t_us
        return h.get("segment") == h.get("first_segment")

    def unix_us(self, t_us: int) -> int:
        return max(0, t_us + (self.offset_us or 0))


# --- info ---------------------------------------------------------------------------------


def info(path: str | os.PathLike[str], robot: str | None = None) -> dict[str, Any]:
    """A summary of the log (JSON-ready; see the module docstring)."""
    directory, robot = resolve(path, robot)
    try:
        files = [(p.name, p.stat().st_size) for _, p in segment_files(directory, robot)]
    except OSError as e:
        raise LogToolError(f"{directory}: cannot list the segments: {e.strerror or e}") from e
    stats = ReadStats()
    by_kind: Counter[str] = Counter()
    by_name: dict[str, Counter[str]] = {}
    raw_bytes: dict[str, dict[str, int]] = {}
    first: int | None = None
    last: int | None = None
    header: dict[str, Any] | None = None
    runs = 0
    bad_payloads = 0
    events: list[tuple[int, str, Any]] = []
    n_events = 0
    for rec in _records(directory, robot, stats):
        kind = _kind_name(rec.kind)
        by_kind[kind] += 1
        by_name.setdefault(kind, Counter())[rec.name] += 1
        first = rec.t_us if first is None else min(first, rec.t_us)
        last = rec.t_us if last is None else max(last, rec.t_us)
        if rec.kind in (RAW_IN, RAW_OUT):
            port = raw_bytes.setdefault(rec.name, {"in": 0, "out": 0})
            port["in" if rec.kind == RAW_IN else "out"] += len(rec.payload)
        elif rec.kind == HEADER:
            h = _json(rec)
            if not isinstance(h, dict):
                bad_payloads += 1
                continue
            if h.get("segment") == h.get("first_segment"):
                runs += 1
            if header is None:
                header = h
        elif rec.kind in (TOPIC, EVENT):
            fields = _json(rec)
            if fields is None:
                bad_payloads += 1
            if rec.kind == EVENT:
                n_events += 1
                if len(events) < MAX_EVENTS:
                    events.append((rec.t_us, rec.name, fields))
    metadata = header.get("metadata") if header else None
    metadata = metadata if isinstance(metadata, dict) else {}
    wall_start = None
    if header is not None and first is not None:
        clock = _WallClock()
        clock.header(header)
        if clock.offset_us is not None and int(header.get("unix_us") or 0) > 0:
            wall_start = _iso_utc(clock.unix_us(first))
    scenario = metadata.get("scenario")
    t0 = first or 0
    return {
        "robot": robot,
        "directory": str(directory),
        "segments": {"count": len(files), "files": [{"name": n, "bytes": b} for n, b in files],
                     "bytes": sum(b for _, b in files)},
        "runs": runs,
        "first_t_us": first,
        "last_t_us": last,
        "duration_s": None if first is None or last is None else (last - first) * 1e-6,
        "wall_clock_start": wall_start,
        "unix_us": header.get("unix_us") if header else None,
        "open_t_us": header.get("open_t_us") if header else None,
        "metadata_keys": sorted(metadata),
        "scenario": scenario if isinstance(scenario, str) else None,
        "records": {"by_kind": dict(by_kind), "by_name": {k: dict(c) for k, c in by_name.items()}},
        "raw_bytes": raw_bytes,
        "read": stats.as_dict(),
        "bad_payloads": bad_payloads,
        "events_total": n_events,
        "events": [{"t_s": (t - t0) * 1e-6, "kind": k, "fields": f} for t, k, f in events],
    }


def format_info(d: dict[str, Any]) -> str:
    """``info``'s summary as readable text."""
    seg = d["segments"]
    lines = [f"robot      {d['robot']}   ({d['directory']})",
             f"segments   {seg['count']}, {seg['bytes']} bytes"
             + (f", {d['runs']} recorder runs" if d.get("runs", 1) > 1 else "")]
    lines += [f"           {f['name']}  {f['bytes']} bytes" for f in seg["files"]]
    if d["first_t_us"] is None:
        lines.append("time       no records")
    else:
        lines.append(f"time       t_us {d['first_t_us']} .. {d['last_t_us']}  ({d['duration_s']:.3f} s)")
    lines.append(f"wall clock {d['wall_clock_start'] or 'unknown'}")
    if d["scenario"]:
        lines.append(f"scenario   {d['scenario']}")
    lines.append(f"metadata   {', '.join(d['metadata_keys']) or '-'}")
    r = d["read"]
    health = "clean" if not (r["corrupt_records"] or r["skipped_bytes"] or r["torn_tail"]) else "DAMAGED"
    if r.get("empty_segments"):
        health += f"; {r['empty_segments']} empty segment(s)"
    lines.append(f"read       {r['records']} records, {r['corrupt_records']} corrupt, "
                 f"{r['skipped_bytes']} bytes skipped, torn tail: {'yes' if r['torn_tail'] else 'no'}  [{health}]")
    if d["bad_payloads"]:
        lines.append(f"           {d['bad_payloads']} payloads are not JSON")
    lines.append("records")
    for kind, names in d["records"]["by_name"].items():
        lines.append(f"  {kind:<8} {d['records']['by_kind'][kind]:>8}")
        for name, n in sorted(names.items(), key=lambda kv: (-kv[1], kv[0])):
            lines.append(f"    {name:<24} {n:>8}")
    if d["raw_bytes"]:
        lines.append("raw bytes  (in / out)")
        for port, b in sorted(d["raw_bytes"].items()):
            lines.append(f"    {port:<24} {b['in']:>10} / {b['out']}")
    shown = len(d["events"])
    lines.append(f"events     {d['events_total']}" + (f" (first {shown} shown)" if shown < d["events_total"] else ""))
    for e in d["events"]:
        fields = e["fields"]
        if isinstance(fields, dict):
            text = " ".join(f"{k}={json.dumps(v)}" for k, v in fields.items())
        else:
            text = "(payload not JSON)" if fields is None else json.dumps(fields)
        lines.append(f"  {e['t_s']:10.3f} s  {e['kind']:<16} {text}")
    return "\n".join(lines) + "\n"


# --- output helpers -------------------------------------------------------------------------


class _Outputs:
    """Files written to temporary names in ``out_dir`` and renamed onto their final names at
    ``commit`` (each removed on failure)."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self._files: list[tuple[IO[Any], str, Path]] = []

    def open(self, name: str, mode: str = "w") -> IO[Any]:
        final = self.out_dir / name
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=self.out_dir)
        with contextlib.suppress(OSError):
            os.fchmod(fd, 0o644)                # mkstemp's 0600 is for secrets, not exports
        fh = os.fdopen(fd, mode, newline="") if "b" not in mode else os.fdopen(fd, mode)
        self._files.append((fh, tmp, final))
        return fh

    def temp_path(self, name: str) -> Path:
        """A reserved temporary path for a writer that opens the file itself."""
        fh = self.open(name, "wb")
        fh.close()
        return Path(self._files[-1][1])

    def commit(self) -> list[Path]:
        for fh, _, _ in self._files:
            fh.close()
        done = []
        for _, tmp, final in self._files:
            os.replace(tmp, final)
            done.append(final)
        self._files.clear()
        return done

    def discard(self) -> None:
        for fh, tmp, _ in self._files:
            with contextlib.suppress(OSError):
                fh.close()
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        self._files.clear()


@contextlib.contextmanager
def _outputs(out_dir: str | os.PathLike[str]) -> Iterator[_Outputs]:
    d = Path(out_dir)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise LogToolError(f"{d}: cannot create the output directory: {e.strerror or e}") from e
    outs = _Outputs(d)
    try:
        yield outs
    except OSError as e:
        outs.discard()
        raise LogToolError(f"{d}: cannot write: {e.strerror or e}") from e
    except BaseException:
        outs.discard()
        raise


def _file_name(name: str, taken: set[str]) -> str:
    base = _SAFE_RE.sub("_", name).lstrip(".") or "_"
    candidate, i = f"{base}.csv", 1
    while candidate in taken:
        candidate, i = f"{base}_{i}.csv", i + 1
    taken.add(candidate)
    return candidate


# --- CSV export ----------------------------------------------------------------------------


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, dict) and value:
        for k, v in value.items():
            _flatten(f"{prefix}.{k}", v, out)
    elif isinstance(value, list) and value:
        for i, v in enumerate(value):
            _flatten(f"{prefix}_{i}", v, out)
    elif isinstance(value, (dict, list)):
        out[prefix] = json.dumps(value)            # an empty array or object: "[]" / "{}"
    else:
        out[prefix] = value


def _topic_row(payload: Any) -> dict[str, Any]:
    """The CSV cells of a topic payload, keyed by column (``msg.t_us`` for a ``t_us`` field)."""
    out: dict[str, Any] = {}
    if not isinstance(payload, dict):
        return out
    for field, value in payload.items():
        _flatten("msg.t_us" if field == "t_us" else str(field), value, out)
    return out


def export_csv(path: str | os.PathLike[str], robot: str | None, out_dir: str | os.PathLike[str],
               stats: ReadStats | None = None) -> list[Path]:
    """Write the log as CSV files into ``out_dir``; returns their paths (topics in name order,
    then ``events.csv`` and ``raw.csv``).

    * ``<Topic>.csv`` (the topic name with characters other than ``[A-Za-z0-9_.-]`` made
      ``_``): ``t_us`` (the record's time), then the payload's fields in declaration order. A
      payload field ``t_us`` (the message's time of validity) is the column ``msg.t_us``. Arrays
      are flattened to one column per element, ``name_0, name_1, ...`` (nested arrays
      ``name_0_1``), nested objects to ``name.key``; an empty array or object is the text
      ``[]`` / ``{}``. The columns are the union over the log (a longer array adds columns;
      a record without a column leaves its cell empty). Cells: numbers as Python writes them
      (floats in the shortest form that reads back exactly, ``nan``, ``inf``, ``-inf``),
      booleans ``True`` / ``False``, null empty, strings as they are.
    * ``events.csv``: ``t_us, kind, fields`` (the event's fields as compact JSON, as recorded).
    * ``raw.csv``: ``t_us, direction (in/out), port, length, head_hex`` (the first 32 bytes).

    Topic records whose payload is not a JSON object are skipped. The log is read twice (the
    columns first); the second pass stops at the records the first one saw, so a log still
    being recorded gives a consistent export.
    """
    directory, robot = resolve(path, robot)
    columns: dict[str, dict[str, dict[str, None]]] = {}     # topic -> field -> ordered columns
    stats = ReadStats() if stats is None else stats
    for rec in _records(directory, robot, stats):
        if rec.kind == TOPIC:
            payload = _json(rec)
            if not isinstance(payload, dict):
                continue
            fields = columns.setdefault(rec.name, {})
            for field, value in payload.items():
                cells: dict[str, Any] = {}
                _flatten("msg.t_us" if field == "t_us" else str(field), value, cells)
                fields.setdefault(field, {}).update(dict.fromkeys(cells))
    n_records = stats.records
    _readable(directory, robot, stats)
    with _outputs(out_dir) as outs:
        taken = {"events.csv", "raw.csv"}
        writers: dict[str, csv.DictWriter] = {}
        for topic in sorted(columns):
            header = ["t_us"] + [c for cols in columns[topic].values() for c in cols]
            w = csv.DictWriter(outs.open(_file_name(topic, taken)), header, extrasaction="ignore")
            w.writeheader()
            writers[topic] = w
        events = csv.writer(outs.open("events.csv"))
        events.writerow(["t_us", "kind", "fields"])
        raw = csv.writer(outs.open("raw.csv"))
        raw.writerow(["t_us", "direction", "port", "length", "head_hex"])
        for rec in islice(_records(directory, robot, ReadStats()), n_records):
            if rec.kind == TOPIC:
                w = writers.get(rec.name)
                payload = _json(rec)
                if w is not None and isinstance(payload, dict):
                    row = _topic_row(payload)
                    row["t_us"] = rec.t_us
                    w.writerow(row)
            elif rec.kind == EVENT:
                events.writerow([rec.t_us, rec.name, rec.payload.decode("utf-8", "replace")])
            elif rec.kind in (RAW_IN, RAW_OUT):
                raw.writerow([rec.t_us, "in" if rec.kind == RAW_IN else "out", rec.name,
                              len(rec.payload), rec.payload[:RAW_HEAD_BYTES].hex()])
        return outs.commit()


# --- tlog export ---------------------------------------------------------------------------


def export_tlog(path: str | os.PathLike[str], robot: str | None, out_file: str | os.PathLike[str],
                ports: tuple[str, ...] = TLOG_PORTS, stats: ReadStats | None = None) -> dict[str, Any]:
    """Write the MAVLink frames of ``ports`` (both directions) as a telemetry log.

    Each port and direction has its own decoder (a frame split across reads is joined; a new
    recorder run, a reboot, starts fresh ones). A frame is stamped with the wall-clock time
    of the record that completed it: ``unix_us = header unix_us + (t_us - header open_t_us)``
    with the latest header (``t_us`` as is before any header). Returns ``frames_in``,
    ``frames_out``, ``bytes_in``, ``bytes_out``, ``unframed_bytes`` (bytes not in a decoded
    frame: garbage, a frame the dialect does not know or that fails its CRC, a frame torn at
    the end), ``messages_in`` / ``messages_out`` (count per message type), ``read`` (the log's ``ReadStats``) and ``file``."""
    from firmware_py.drivers.radio.mavlink import MavCodec
    from firmware_py.drivers.radio.tlog import TlogWriter

    directory, robot = resolve(path, robot)
    out = Path(out_file)
    counts: dict[str, Any] = {"frames_in": 0, "frames_out": 0, "bytes_in": 0, "bytes_out": 0,
                              "unframed_bytes": 0}
    messages: dict[str, Counter[str]] = {"in": Counter(), "out": Counter()}
    framed = 0
    clock = _WallClock()
    codecs: dict[tuple[str, str], MavCodec] = {}
    seen_run = False
    stats = ReadStats() if stats is None else stats
    with _outputs(out.parent) as outs:
        writer = TlogWriter(outs.temp_path(out.name))
        try:
            for rec in _records(directory, robot, stats):
                if rec.kind == HEADER:
                    if clock.header(_json(rec)):
                        if seen_run:
                            codecs.clear()      # a new run: no frame spans a reboot
                        seen_run = True
                    continue
                if rec.kind not in (RAW_IN, RAW_OUT) or rec.name not in ports:
                    continue
                direction = "in" if rec.kind == RAW_IN else "out"
                codec = codecs.get((direction, rec.name))
                if codec is None:
                    codec = codecs[(direction, rec.name)] = MavCodec(255)
                counts[f"bytes_{direction}"] += len(rec.payload)
                unix_us = clock.unix_us(rec.t_us)
                for msg in codec.feed(rec.payload, rec.t_us):
                    frame = bytes(msg.get_msgbuf())
                    writer.write(unix_us, frame)
                    framed += len(frame)
                    counts[f"frames_{direction}"] += 1
                    messages[direction][msg.get_type()] += 1
        finally:
            writer.close()
        _readable(directory, robot, stats)
        outs.commit()
    counts["unframed_bytes"] = counts["bytes_in"] + counts["bytes_out"] - framed
    counts["messages_in"] = dict(sorted(messages["in"].items()))
    counts["messages_out"] = dict(sorted(messages["out"].items()))
    counts["read"] = stats.as_dict()
    counts["file"] = str(out)
    return counts


# --- plots ---------------------------------------------------------------------------------


def export_raw(path: str | os.PathLike[str], robot: str | None, port: str, out_file: str | os.PathLike[str],
               direction: str = "in", stats: ReadStats | None = None) -> int:
    """The bytes of one port in one direction (``in``: what the device sent the robot, what
    ``dump --device`` decodes; ``out``: what the robot sent it), in the order recorded, as one
    file. Returns the byte count; refused if the log has no such port."""
    directory, robot = resolve(path, robot)
    kind = RAW_IN if direction == "in" else RAW_OUT
    stats = ReadStats() if stats is None else stats
    ports: set[str] = set()
    with _outputs(Path(out_file).parent) as outs:
        n = 0
        with outs.open(Path(out_file).name, "wb") as fh:
            for rec in _records(directory, robot, stats):
                if rec.kind in (RAW_IN, RAW_OUT):
                    ports.add(rec.name)
                    if rec.kind == kind and rec.name == port:
                        fh.write(rec.payload)
                        n += len(rec.payload)
        _readable(directory, robot, stats)
        if port not in ports:
            outs.discard()
            raise LogToolError(f"{directory}: robot {robot!r} recorded no port {port!r} "
                               f"(its ports: {', '.join(sorted(ports)) or 'none'})")
        outs.commit()
    return n


def _num(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


_PLOTTED = {"VehicleState": ("x_m", "y_m", "speed_mps"), "LeaderState": ("x_m", "y_m"),
            "DriveCommand": ("tau_drive_n_m", "steer_cmd_rad"), "WheelSpeed": ("speed_mps",),
            "GpsFix": ("vel_n_mps", "vel_e_mps"), "FormationError": ("separation_error_m", "bearing_error_deg"),
            TRUTH: ("x_m", "y_m", "speed_mps")}


def _plot_data(directory: Path, robot: str, stats: ReadStats) -> tuple[dict[str, dict[str, list[float]]], list[float], str | None]:
    """Per plotted topic, its time (``t_s``, from the log's first record) and fields; the
    event times; the scenario name."""
    data: dict[str, dict[str, list[float]]] = {}
    times: dict[str, list[int]] = {}
    events: list[int] = []
    first: int | None = None
    scenario = None
    for rec in _records(directory, robot, stats):
        first = rec.t_us if first is None else min(first, rec.t_us)
        if rec.kind == HEADER and scenario is None:
            h = _json(rec)
            meta = h.get("metadata") if isinstance(h, dict) else None
            if isinstance(meta, dict) and isinstance(meta.get("scenario"), str):
                scenario = meta["scenario"]
        elif rec.kind == EVENT:
            events.append(rec.t_us)
        elif rec.kind == TOPIC and rec.name in _PLOTTED:
            payload = _json(rec)
            if not isinstance(payload, dict):
                continue
            if rec.name == "GpsFix" and payload.get("fresh") is False:
                continue                        # a repeat of the last fix
            cols = data.setdefault(rec.name, {f: [] for f in _PLOTTED[rec.name]})
            for f in _PLOTTED[rec.name]:
                cols[f].append(_num(payload.get(f)))
            times.setdefault(rec.name, []).append(rec.t_us)
    t0 = first or 0
    for name, ts in times.items():
        data[name]["t_s"] = [(t - t0) * 1e-6 for t in ts]
    return data, [(t - t0) * 1e-6 for t in events], scenario


def _finite(*series: list[float]) -> bool:
    return any(math.isfinite(v) for s in series for v in s)


def plot(path: str | os.PathLike[str], robot: str | None, out_dir: str | os.PathLike[str],
         stats: ReadStats | None = None) -> list[Path]:
    """Write ``<robot>_track.png`` (the estimated x/y, VehicleState, and the followed robot's
    LeaderState when recorded), ``<robot>_commands.png`` (drive torque and steering command
    against time, events as vertical lines) and ``<robot>_speed.png`` (the estimated speed,
    the wheel speed and the GPS ground speed from the fresh GpsFix velocities, when recorded)
    and ``<robot>_formation.png`` (a follower's separation and bearing errors as it saw them,
    FormationError) into ``out_dir``; a plot without data is skipped, and a log with none of
    these topics (an imported recording holds its devices' bytes only) is refused. Returns the
    paths written."""
    # the Agg canvas on a bare Figure: no pyplot, so the caller's backend and figures are untouched
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    directory, robot = resolve(path, robot)
    stats = ReadStats() if stats is None else stats
    data, events, scenario = _plot_data(directory, robot, stats)
    _readable(directory, robot, stats, NothingToPlot)
    title = robot + (f" - {scenario}" if scenario else "")
    figures: list[tuple[str, Figure]] = []

    state, leader, truth = data.get("VehicleState"), data.get("LeaderState"), data.get(TRUTH)
    has_state = bool(state) and _finite(state["x_m"], state["y_m"])
    has_truth = bool(truth) and _finite(truth["x_m"], truth["y_m"])
    if has_state or has_truth:
        fig = Figure(figsize=(7, 6))
        ax = fig.subplots()
        for track, label, colour in ((state, "estimate", "C0"), (truth, "true pose", "C2")):
            if track and _finite(track["x_m"], track["y_m"]):
                ax.plot(track["x_m"], track["y_m"], color=colour, label=f"{robot} ({label})")
                ax.plot(track["x_m"][:1], track["y_m"][:1], "o", color=colour)
        if leader and _finite(leader["x_m"], leader["y_m"]):
            ax.plot(leader["x_m"], leader["y_m"], "--", color="C1", label="followed robot (received)")
        ax.set(xlabel="x (east), m", ylabel="y (north), m", title=f"{title}: track")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        figures.append(("track", fig))

    cmd = data.get("DriveCommand")
    if cmd and _finite(cmd["tau_drive_n_m"], cmd["steer_cmd_rad"]):
        fig = Figure(figsize=(8, 5.4))
        axes = fig.subplots(2, 1, sharex=True)
        axes[0].plot(cmd["t_s"], cmd["tau_drive_n_m"], color="C0")
        axes[0].set(ylabel="drive torque, N m", title=f"{title}: commands")
        axes[1].plot(cmd["t_s"], cmd["steer_cmd_rad"], color="C2")
        axes[1].set(ylabel="steering command, rad", xlabel="t, s")
        for ax in axes:
            for t in events[:MAX_EVENT_LINES]:
                ax.axvline(t, color="0.5", linestyle=":", linewidth=0.8)
            ax.grid(True, alpha=0.3)
        if events:
            axes[0].plot([], [], color="0.5", linestyle=":", label=f"events ({len(events)})")
            axes[0].legend(fontsize=8)
        figures.append(("commands", fig))

    wheel, gps = data.get("WheelSpeed"), data.get("GpsFix")
    has_gps = bool(gps) and _finite(gps["vel_n_mps"], gps["vel_e_mps"])
    if (state and _finite(state["speed_mps"])) or (wheel and _finite(wheel["speed_mps"])) or has_gps or \
            (truth and _finite(truth["speed_mps"])):
        fig = Figure(figsize=(8, 4))
        ax = fig.subplots()
        if state:
            ax.plot(state["t_s"], state["speed_mps"], label="estimate")
        if truth:
            ax.plot(truth["t_s"], truth["speed_mps"], label="true")
        if wheel:
            ax.plot(wheel["t_s"], wheel["speed_mps"], label="wheel encoder")
        if gps and has_gps:
            ground = [math.hypot(n, e) for n, e in zip(gps["vel_n_mps"], gps["vel_e_mps"])]
            ax.plot(gps["t_s"], ground, ".", markersize=4, label="GPS ground speed")
        ax.set(xlabel="t, s", ylabel="speed, m/s", title=f"{title}: speed")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        figures.append(("speed", fig))

    formation = data.get("FormationError")
    if formation and _finite(formation["separation_error_m"], formation["bearing_error_deg"]):
        fig = Figure(figsize=(8, 5.4))
        axes = fig.subplots(2, 1, sharex=True)
        axes[0].plot(formation["t_s"], [1e3 * v for v in formation["separation_error_m"]], color="C0")
        axes[0].set(ylabel="separation error, mm", title=f"{title}: formation error (own estimate)")
        axes[1].plot(formation["t_s"], formation["bearing_error_deg"], color="C3")
        axes[1].set(ylabel="bearing error, deg", xlabel="t, s")
        for ax in axes:
            ax.grid(True, alpha=0.3)
        figures.append(("formation", fig))

    if not figures:
        raise NothingToPlot(f"{directory}: robot {robot!r} has nothing to plot: none of the topics "
                           f"{', '.join(_PLOTTED)} is recorded (an imported recording holds its devices' "
                           f"bytes: `replay` runs them through the runtime, `log export --raw PORT` extracts them)")
    with _outputs(out_dir) as outs:
        for name, fig in figures:
            FigureCanvasAgg(fig)
            fig.tight_layout()
            with outs.open(f"{robot}_{name}.png", "wb") as fh:
                fig.savefig(fh, format="png", dpi=90)
        written = outs.commit()
    return written


def convert(src: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """Every robot's log in ``src`` written before the recorder moved to MCAP (version-1
    ``NAME.NNNNN.fwrec`` segments) as an MCAP log in ``out_dir``: each run (the segments from
    one header whose ``first_segment`` is itself) a recorder's run with its header's clocks and
    metadata, every record with its time. Topics of ``firmware_py.kernel.messages`` keep their
    schemas; others are written from their JSON. Counts per robot: ``records`` written,
    ``corrupt_records`` (damaged, torn or unreadable: skipped), ``skipped_bytes``,
    ``unknown_kinds`` (records of a kind the format does not define: skipped, by kind),
    ``runs``. A header that is not a JSON object is refused, naming its file and offset; a
    log with no readable record is refused (nothing would be written)."""
    from firmware_py.onboard.recorder import legacy
    from firmware_py.onboard.recorder.writer import Recorder
    src = Path(src)
    if not src.is_dir():
        raise LogToolError(f"{src}: not a directory holding a version-1 log (NAME.NNNNN{legacy.SUFFIX})")
    logs = legacy.segments(src)
    if not logs:
        raise LogToolError(f"{src}: no version-1 log here (no NAME.NNNNN{legacy.SUFFIX} file)")
    out = Path(out_dir)
    if out.is_dir() and any(n in log_names(out) for n in logs):
        raise LogToolError(f"{out}: already holds an MCAP log of {', '.join(n for n in logs if n in log_names(out))}")
    # read everything first: a log that cannot convert writes nothing
    parsed: dict[str, list[tuple[Path, list[Any], Any]]] = {}
    for robot, files in logs.items():
        parsed[robot] = []
        for path in files:
            stats = legacy.LegacyStats()
            try:
                records = list(legacy.parse_segment(path.read_bytes(), stats))
            except OSError as e:
                raise LogToolError(f"{path}: cannot read: {e.strerror or e}") from e
            for r in records:
                if r.kind == HEADER:
                    try:
                        h = json.loads(r.payload)
                    except (ValueError, UnicodeDecodeError) as e:
                        raise LogToolError(f"{path}: the header record at t_us {r.t_us} is not JSON ({e})") from None
                    if not isinstance(h, dict):
                        raise LogToolError(f"{path}: the header record at t_us {r.t_us} is a JSON "
                                           f"{type(h).__name__}, not an object")
            parsed[robot].append((path, records, stats))
        if not any(r.kind != HEADER for _, records, _ in parsed[robot] for r in records):
            damaged = sum(st.corrupt_records + int(st.torn_tail) for _, _, st in parsed[robot])
            raise LogToolError(f"{src}: the version-1 log of {robot!r} has no readable record "
                               f"({damaged} damaged, {sum(st.skipped_bytes for _, _, st in parsed[robot])} bytes "
                               f"skipped): nothing to convert")
    known = {HEADER, RAW_IN, RAW_OUT, TOPIC, EVENT}
    counts: dict[str, dict[str, Any]] = {}
    for robot, segs in parsed.items():
        c = counts[robot] = {"records": 0, "corrupt_records": 0, "skipped_bytes": 0, "unknown_kinds": {}, "runs": 0}
        rec: Recorder | None = None
        try:
            for path, records, stats in segs:
                for r in records:
                    if r.kind not in known:
                        c["unknown_kinds"][str(r.kind)] = c["unknown_kinds"].get(str(r.kind), 0) + 1
                        continue
                    if r.kind == HEADER:
                        h = json.loads(r.payload)
                        if rec is None or h.get("first_segment") == h.get("segment"):
                            if rec is not None:
                                rec.close()
                            rec = Recorder(out, robot, unix_us=int(h.get("unix_us", 0)), t_us=int(h.get("open_t_us", r.t_us)),
                                           metadata=h.get("metadata") or {}, flush_interval_s=1.0, fsync_interval_s=None)
                            c["runs"] += 1
                        continue
                    if rec is None:             # records before any header: a run of their own
                        rec = Recorder(out, robot, t_us=r.t_us, flush_interval_s=1.0, fsync_interval_s=None)
                        c["runs"] += 1
                    if r.kind == RAW_IN:
                        rec.raw_in(r.t_us, r.name, r.payload)
                    elif r.kind == RAW_OUT:
                        rec.raw_out(r.t_us, r.name, r.payload)
                    elif r.kind == TOPIC:
                        msg = Record(TOPIC, r.t_us, r.name, r.payload, str(path), 0).message()
                        if msg is not None:
                            rec.topic(r.t_us, msg)
                        else:
                            rec.topic_json(r.t_us, r.name, r.payload)
                    else:
                        try:
                            fields = json.loads(r.payload)
                        except (ValueError, UnicodeDecodeError):
                            c["corrupt_records"] += 1       # an event whose fields are not JSON: skipped
                            continue
                        rec.event(r.t_us, r.name, **(fields if isinstance(fields, dict) else {"value": fields}))
                    c["records"] += 1
                    rec.poll(r.t_us)
                c["corrupt_records"] += stats.corrupt_records + int(stats.torn_tail)
                c["skipped_bytes"] += stats.skipped_bytes
        except (OSError, ValueError, TypeError) as e:
            raise LogToolError(f"{out}: cannot write the converted log of {robot!r}: {getattr(e, 'strerror', None) or e}") from e
        finally:
            if rec is not None:
                rec.close()
    return counts


def recover(src: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Every segment of the log at ``src`` (a directory: every robot's; or one segment file)
    rebuilt whole and indexed in ``out_dir`` under its own name (as ``mcap recover`` does):
    each complete record kept byte for byte up to a tear, a damaged chunk left out, a new end
    with the summary written (``reader.rebuild_segment``). One row per segment: its name, the
    messages kept, the damaged records and bytes left out, whether its tail was torn, whether it
    was already whole (a clean end with its summary). The source is never written."""
    from firmware_py.onboard.recorder.reader import rebuild_segment
    src = Path(src)
    if src.is_dir():
        files = [p for name in log_names(src) for _, p in segment_files(src, name)]
        if not files:
            raise LogToolError(f"{src}: no recorder segment here (NAME.NNNNN{SUFFIX})")
    elif src.is_file():
        if segment_name(src) is None:
            raise LogToolError(f"{src}: not a recorder segment (NAME.NNNNN{SUFFIX})")
        files = [src]
    else:
        raise LogToolError(f"no recorder log at {src}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise LogToolError(f"{out}: not a directory")
    if out.resolve() == (src if src.is_dir() else src.parent).resolve():
        raise LogToolError(f"{out}: the log's own directory (recover writes its segments elsewhere)")
    taken = [p.name for p in files if (out / p.name).exists()]
    if taken:
        raise LogToolError(f"{out}: already holds {', '.join(taken[:3])}{' ...' if len(taken) > 3 else ''}")
    rows = []
    for path in files:
        data = path.read_bytes()
        stats = ReadStats()
        rebuilt = rebuild_segment(data, stats)
        row = {"segment": path.name, "messages": stats.records, "corrupt_records": stats.corrupt_records,
               "skipped_bytes": stats.skipped_bytes, "torn_tail": stats.torn_tail, "written": rebuilt is not None,
               "was_whole": rebuilt is not None and _has_summary(data)}
        if rebuilt is not None:
            with _outputs(out) as outs:
                outs.open(path.name, "wb").write(rebuilt)
                outs.commit()
        rows.append(row)
    return rows


def _has_summary(data: bytes) -> bool:
    """Whether a segment ends cleanly with a Footer that points at a summary."""
    from firmware_py.onboard.recorder.format import MAGIC
    if len(data) < 37 or data[-8:] != MAGIC or data[-37] != 0x02:
        return False
    return int.from_bytes(data[-28:-20], "little") != 0
