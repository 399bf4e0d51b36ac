"""The recorder's log format: MCAP (https://mcap.dev), the files' names, the channels, the
schemas and the payloads' JSON. Pure: shared by the writer and the reader.

Files
-----
``DIR/NAME.NNNNN.mcap``: NAME the recorder's name (``[A-Za-z0-9_-][A-Za-z0-9_.-]*``), NNNNN
the segment index in decimal, zero-padded to at least 5 digits, from 00000. A new recorder on
a directory takes the index after the highest one present (and the next free one if another
recorder creates it first): an existing segment is never written again. The segments of NAME,
in index order, are its log; each recorder's run starts with a new segment, and ``t_us`` may
start again from a lower value there (a reboot). Every segment is a complete MCAP file on its
own: any MCAP reader (the ``mcap`` library and CLI, Foxglove, PlotJuggler) opens it.

Layout of a segment
-------------------
Magic; a Header record (profile ``firmware_py``); Metadata records:

* ``firmware_py.log``: ``{"header": JSON}``, the JSON object ``{"format": 2, "robot": NAME,
  "segment": index, "first_segment": the first segment of this recorder's run, "unix_us":
  the wall-clock time given at open, "open_t_us": the monotonic time given at open, "t_us":
  the monotonic time this segment was opened, "metadata": the caller's object}``;
* one record per table of the caller's metadata that is itself an object (``config``,
  ``parameters``), its keys flattened (``loop.control_rate_hz``) and values as JSON text: what a
  third-party tool shows as the robot's configuration and the parameters in force;

then the Schema and Channel records of every channel known so far (again in each segment),
and one Chunk per flush (uncompressed, its CRC-32 set: a damaged chunk is detected and
skipped), the Schema and Channel records of channels first used in that flush just before
it. A segment closed cleanly (rotated or at the recorder's close) ends with DataEnd, the
summary (every Schema and Channel again, a ChunkIndex per chunk, a MetadataIndex per Metadata
record, the Statistics, their SummaryOffsets), a Footer pointing at it with its CRC, and the
magic: an indexed MCAP file that any reader seeks in. A crash leaves it without them: readers
read it as a stream up to the tear, and ``reader.rebuild_segment`` (``log recover``) writes it
again whole and indexed.

Channels (the channel's metadata ``firmware_py.kind`` and ``firmware_py.name`` say which),
each under ``/NAME`` (the robot's name: the logs of a fleet opened together keep apart):

* raw bytes: ``/NAME/raw/PORT/in`` and ``/NAME/raw/PORT/out``, message encoding
  ``application/octet-stream``, no schema: the bytes as read from / written to the port,
  never empty, a chunk longer than ``MAX_PAYLOAD`` split into messages with the same time;
* topics: ``/NAME/CLASS`` (the dataclass's name; the channel's ``firmware_py.name`` is the
  topic's record name: the class name if it is defined in ``firmware_py.kernel.messages``,
  else ``module.QualifiedName``), JSON with a JSON Schema
  made from the dataclass's fields. A topic with a pose (``x_m``, ``y_m``, ``heading_rad``:
  the estimate, the truth, the leader's state) is a ``foxglove.PoseInFrame`` in frame
  ``enu`` (the local east-north-up frame at the config's origin), one with a position
  (``lat_deg``, ``lon_deg``, ``alt_m``: GPS fixes) a ``foxglove.LocationFix``; their JSON has
  the Foxglove fields beside ours (``timestamp``, ``frame_id``, ``pose`` or ``latitude``...);
* events: ``/NAME/events``, a ``foxglove.Log`` (``name`` the event's kind, ``message`` a line of
  text, ``fields`` its fields, ``level`` its MAVLink severity's where it has one: a failsafe
  a warning, as its STATUSTEXT says it; else the kind's, ``event_level``).

Times. A message's ``log_time`` is wall-clock nanoseconds (``unix_us`` at open plus the
monotonic time since, what Foxglove's timeline shows); its ``publish_time`` the robot's
monotonic ``t_us`` exactly, offset by 2**63 (``T_OFFSET``) so that a signed time fits the
unsigned field. JSON is compact UTF-8 with every non-ASCII character escaped; a non-finite
float (a black box keeps the NaN command that tripped a failsafe) is written as the string
``"NaN"``, ``"Infinity"`` or ``"-Infinity"``: JSON has no such numbers and the tools that
read MCAP parse strict JSON.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import re
import struct
import types
import typing
import zlib
from pathlib import Path
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Header, Metadata, MetadataIndex, Schema, Statistics,
                          SummaryOffset)

FORMAT_VERSION = 2
SUFFIX = ".mcap"
PROFILE = "firmware_py"
MAGIC = b"\x89MCAP0\r\n"
MAX_PAYLOAD = 2**24             # a raw message's bytes at most (longer reads are split)
T_OFFSET = 2**63                # publish_time = t_us + T_OFFSET
RAW_ENCODING = "application/octet-stream"
LOG_METADATA = "firmware_py.log"
EVENTS_TOPIC = "/events"
ENU_FRAME = "enu"
KIND_KEY, NAME_KEY = "firmware_py.kind", "firmware_py.name"


class Kind(enum.IntEnum):
    HEADER = 0
    RAW_IN = 1
    RAW_OUT = 2
    TOPIC = 3
    EVENT = 4


HEADER, RAW_IN, RAW_OUT, TOPIC, EVENT = Kind
KIND_NAMES = {RAW_IN: "raw_in", RAW_OUT: "raw_out", TOPIC: "topic", EVENT: "event"}
KINDS_BY_NAME = {v: k for k, v in KIND_NAMES.items()}

NAME_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")
SEGMENT_RE = re.compile(r"(?P<name>[A-Za-z0-9_-][A-Za-z0-9_.-]*)\.(?P<index>\d{5,})" + re.escape(SUFFIX))
MESSAGES_MODULE = "firmware_py.kernel.messages"

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")    # opcode, record length, channel, sequence, log and publish time
MESSAGE_HEAD_SIZE = _MESSAGE_HEAD.size      # 31
_crc32 = zlib.crc32


# -- JSON ---------------------------------------------------------------------------------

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


_ENCODER = json.JSONEncoder(separators=(",", ":"), default=_json_default, allow_nan=False)
NONFINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def _finite(o: Any) -> Any:
    """``o`` with every non-finite float as its string (the slow path: only when one occurs)."""
    if isinstance(o, float) and not math.isfinite(o):
        return "NaN" if o != o else ("Infinity" if o > 0 else "-Infinity")
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return {f.name: _finite(getattr(o, f.name)) for f in dataclasses.fields(o)}
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    tolist = getattr(o, "tolist", None)
    if callable(tolist) and not isinstance(o, (str, bytes)):
        try:
            return _finite(tolist())
        except Exception:                       # noqa: BLE001
            return o
    return o


def to_json(obj: Any) -> bytes:
    """A payload's compact JSON (see the module docstring); never fails on data."""
    try:
        return _ENCODER.encode(obj).encode()
    except ValueError:
        try:
            return _ENCODER.encode(_finite(obj)).encode()
        except (TypeError, ValueError, RecursionError):
            pass
    except (TypeError, RecursionError):
        pass
    return _ENCODER.encode({"__unencodable__": repr(obj)}).encode()


def restore_nonfinite(value: Any) -> Any:
    """The inverse of ``to_json``'s strings for non-finite floats, on one decoded value."""
    if isinstance(value, str):
        return NONFINITE.get(value, value)
    if isinstance(value, list):
        return [restore_nonfinite(v) for v in value]
    if isinstance(value, dict):
        return {k: restore_nonfinite(v) for k, v in value.items()}
    return value


def encode_name(name: str) -> str:
    """A port or event name, checked: 1 to 255 ASCII characters (else TypeError/ValueError)."""
    if not isinstance(name, str):
        raise TypeError(f"a record name is a str, got {type(name).__name__}")
    if not 1 <= len(name) <= 255 or not name.isascii():
        raise ValueError(f"a record name is 1 to 255 ASCII characters, got {name!r}")
    return name


def topic_name(cls: type) -> str:
    """The record name of a topic of class ``cls``."""
    if cls.__module__ == MESSAGES_MODULE:
        return cls.__name__
    return f"{cls.__module__}.{cls.__qualname__}"


# -- channels and schemas -----------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class ChannelSpec:
    """What a channel is: its kind and name (a port, a topic or ``events``), MCAP topic,
    message encoding and schema (name, JSON Schema bytes; empty for raw bytes)."""

    kind: Kind
    name: str
    topic: str
    encoding: str
    schema_name: str = ""
    schema: bytes = b""


def raw_channel(kind: Kind, port: str) -> ChannelSpec:
    return ChannelSpec(kind, port, f"/raw/{port}/{'in' if kind == RAW_IN else 'out'}", RAW_ENCODING)


_TIME_SCHEMA = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VECTOR = {"type": "object", "properties": {k: {"type": "number"} for k in ("x", "y", "z")}}
_QUATERNION = {"type": "object", "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")}}
POSE_FIELDS = ("x_m", "y_m", "heading_rad")
FIX_FIELDS = ("lat_deg", "lon_deg", "alt_m")
FOXGLOVE_POSE = ("foxglove.PoseInFrame", {
    "timestamp": _TIME_SCHEMA, "frame_id": {"type": "string"},
    "pose": {"type": "object", "properties": {"position": _VECTOR, "orientation": _QUATERNION}}})
FOXGLOVE_FIX = ("foxglove.LocationFix", {
    "timestamp": _TIME_SCHEMA, "frame_id": {"type": "string"}, "latitude": {"type": "number"},
    "longitude": {"type": "number"}, "altitude": {"type": "number"},
    "position_covariance": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
    "position_covariance_type": {"type": "integer", "description": "0 unknown, 1 approximated, 2 diagonal known, 3 known"}})
FOXGLOVE_LOG = ("foxglove.Log", {
    "timestamp": _TIME_SCHEMA, "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
    "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
    "line": {"type": "integer", "minimum": 0},
    "fields": {"type": "object", "description": "the event's own fields (firmware_py)"}})
FOXGLOVE_KEYS = frozenset({*FOXGLOVE_POSE[1], *FOXGLOVE_FIX[1]})   # removed again by the reader
_NUMBER = {"type": ["number", "string"], "description": "a non-finite value as \"NaN\", \"Infinity\" or \"-Infinity\""}


def _field_schema(tp: Any) -> dict[str, Any]:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is float:
        return dict(_NUMBER)
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is str:
        return {"type": "string"}
    if origin in (tuple, list):
        items = [a for a in args if a is not Ellipsis]
        return {"type": "array", "items": _field_schema(items[0]) if len(set(items)) == 1 else {}}
    if origin in (typing.Union, types.UnionType):
        parts = [_field_schema(a) for a in args if a is not type(None)]
        schema = parts[0] if len(parts) == 1 else {"anyOf": parts}
        return {"anyOf": [schema, {"type": "null"}]} if type(None) in args else schema
    return {}


def _json_schema(cls: type, title: str, extra: dict[str, Any]) -> bytes:
    try:
        hints = typing.get_type_hints(cls)
    except Exception:                           # noqa: BLE001 - an unresolvable hint: any value
        hints = {}
    props = {f.name: _field_schema(hints.get(f.name)) for f in dataclasses.fields(cls)}
    doc = (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
              "description": doc, "properties": {**extra, **props}}
    return json.dumps(schema, separators=(",", ":")).encode()


def foxglove_view(cls: type) -> str | None:
    """``"pose"``, ``"fix"`` or None: the Foxglove schema a topic class is recorded as."""
    names = {f.name for f in dataclasses.fields(cls)}
    if names.issuperset(POSE_FIELDS):
        return "pose"
    if names.issuperset(FIX_FIELDS):
        return "fix"
    return None


def topic_channel(cls: type) -> ChannelSpec:
    name = topic_name(cls)
    view = foxglove_view(cls)
    schema_name, extra = {"pose": FOXGLOVE_POSE, "fix": FOXGLOVE_FIX}.get(view, (f"firmware_py.{name}", {}))
    return ChannelSpec(TOPIC, name, f"/{cls.__qualname__}", "json", schema_name, _json_schema(cls, schema_name, extra))


EVENT_CHANNEL = ChannelSpec(EVENT, "events", EVENTS_TOPIC, "json", FOXGLOVE_LOG[0], json.dumps(
    {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": FOXGLOVE_LOG[0], "type": "object",
     "properties": FOXGLOVE_LOG[1]}, separators=(",", ":")).encode())


def stamp(log_ns: int) -> dict[str, int]:
    return {"sec": log_ns // 1_000_000_000, "nsec": log_ns % 1_000_000_000}


def pose_fields(message: Any, log_ns: int) -> dict[str, Any]:
    """The ``foxglove.PoseInFrame`` fields of a message with a pose (yaw about +z, ENU)."""
    half = 0.5 * message.heading_rad
    return {"timestamp": stamp(log_ns), "frame_id": ENU_FRAME,
            "pose": {"position": {"x": message.x_m, "y": message.y_m, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}}}


_POSE_JSON = (',"timestamp":{"sec":%d,"nsec":%d},"frame_id":"' + ENU_FRAME + '","pose":{"position":'
              '{"x":%r,"y":%r,"z":0.0},"orientation":{"x":0.0,"y":0.0,"z":%r,"w":%r}}}')


def with_pose(payload: bytes, message: Any, log_ns: int) -> bytes:
    """A topic's JSON object with ``pose_fields`` added (formatted here: it is every tick's;
    ``%r`` of a float is what ``json`` writes for it)."""
    x, y, heading = message.x_m, message.y_m, message.heading_rad
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(heading)):
        return with_fields(payload, pose_fields(message, log_ns))
    half = 0.5 * heading
    return payload[:-1] + (_POSE_JSON % (log_ns // 1_000_000_000, log_ns % 1_000_000_000, float(x), float(y),
                                         math.sin(half), math.cos(half))).encode()


def with_fields(payload: bytes, extra: dict[str, Any]) -> bytes:
    """A JSON object with ``extra``'s keys appended."""
    return payload[:-1] + b"," + to_json(extra)[1:]


def fix_fields(message: Any, log_ns: int) -> dict[str, Any]:
    """The ``foxglove.LocationFix`` fields of a message with a position."""
    return {"timestamp": stamp(log_ns), "frame_id": "gps", "latitude": message.lat_deg,
            "longitude": message.lon_deg, "altitude": message.alt_m,
            "position_covariance": [0.0] * 9, "position_covariance_type": 0}


EVENT_LEVELS = {"failsafe": 4, "fault": 4, "error": 4, "warning": 3}      # others: 2, info
# a MAVLink severity (MAV_SEVERITY_*: 0 emergency .. 7 debug) as a foxglove.Log level
SEVERITY_LEVELS = {0: 5, 1: 5, 2: 5, 3: 4, 4: 3, 5: 2, 6: 2, 7: 1}


def event_level(kind: str, severity: int | None = None) -> int:
    """The ``foxglove.Log`` level of an event: its MAVLink severity's where it has one (the
    robot's events, as its STATUSTEXT says them), else its kind's."""
    if severity is not None and severity in SEVERITY_LEVELS:
        return SEVERITY_LEVELS[severity]
    return EVENT_LEVELS.get(kind, 2)


def event_payload(kind: str, fields_json: bytes, log_ns: int, level: int = 2) -> bytes:
    """A ``foxglove.Log`` message for an event (``fields_json``: its fields' JSON object)."""
    text = fields_json.decode()
    head = to_json({"timestamp": stamp(log_ns), "level": level,
                    "message": f"{kind} {text}", "name": kind, "file": "", "line": 0})
    return head[:-1] + b',"fields":' + fields_json + b"}"


# -- records ------------------------------------------------------------------------------

def message_record(channel_id: int, sequence: int, log_ns: int, t_us: int, data: bytes) -> bytes:
    """One MCAP Message record (packed here: the hot path of the recorder)."""
    try:
        head = _MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence & 0xFFFFFFFF,
                                  log_ns, t_us + T_OFFSET)
    except struct.error:
        raise ValueError(f"t_us must be an int64, got {t_us!r}") from None
    return head + data


def message_log_ns(record: bytes) -> int:
    """The ``log_time`` of a record made by ``message_record``."""
    return struct.unpack_from("<Q", record, 15)[0]


def _build(*records: Any) -> bytes:
    builder = RecordBuilder()
    for r in records:
        r.write(builder)
    return builder.end()


def _flatten(obj: Any, prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in obj.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(_flatten(v, key + "."))
        else:
            out[key] = to_json(v).decode()
    return out


def segment_start(header: dict[str, Any], library: str) -> tuple[bytes, list[tuple[int, int, str]]]:
    """The magic, the Header and the Metadata records of a segment; and each Metadata record's
    (offset, length, name) in the file (the summary's index of them)."""
    records: list[Any] = [Header(profile=PROFILE, library=library),
                          Metadata(name=LOG_METADATA, metadata={"header": to_json(header).decode()})]
    for key, value in (header.get("metadata") or {}).items():
        if isinstance(value, dict) and value:
            records.append(Metadata(name=f"firmware_py.{key}", metadata=_flatten(value)))
    parts = [_build(r) for r in records]
    index, at = [], len(MAGIC) + len(parts[0])
    for r, b in zip(records[1:], parts[1:]):
        index.append((at, len(b), r.name))
        at += len(b)
    return MAGIC + b"".join(parts), index


def definitions(schema_id: int, channel_id: int, spec: ChannelSpec, robot: str) -> bytes:
    """The Schema (if any) and Channel records of a channel of robot ``robot``'s log (its
    topic under ``/ROBOT``: the logs of a fleet opened together keep their robots apart)."""
    records: list[Any] = []
    if spec.schema_name:
        records.append(Schema(id=schema_id, name=spec.schema_name, encoding="jsonschema", data=spec.schema))
    records.append(Channel(id=channel_id, topic=f"/{robot}{spec.topic}", message_encoding=spec.encoding,
                           metadata={KIND_KEY: KIND_NAMES[spec.kind], NAME_KEY: spec.name},
                           schema_id=schema_id if spec.schema_name else 0))
    return _build(*records)


def chunk(messages: list[bytes]) -> bytes:
    """One uncompressed Chunk of Message records, its CRC-32 set."""
    data = b"".join(messages)
    times = [message_log_ns(m) for m in messages]
    return _build(Chunk(message_start_time=min(times), message_end_time=max(times), uncompressed_size=len(data),
                        uncompressed_crc=_crc32(data), compression="", data=data))


def chunk_entry(offset: int, record: bytes) -> tuple[int, int, int, int, int]:
    """(offset, length, first and last log time, records' bytes) of a Chunk record made by
    ``chunk`` that starts at ``offset`` of its segment: its line in the summary."""
    start_ns, end_ns, size = struct.unpack_from("<QQQ", record, 9)
    return offset, len(record), start_ns, end_ns, size


def message_channel(record: bytes) -> int:
    """The channel id of a record made by ``message_record``."""
    return struct.unpack_from("<H", record, 9)[0]


def segment_end(offset: int = 0, definitions: bytes = b"", metadata: list[tuple[int, int, str]] = (),
                chunks: list[tuple[int, int, int, int, int]] = (), counts: dict[int, int] | None = None) -> bytes:
    """A segment's end when its data section ends at ``offset``: DataEnd (no data-section CRC:
    each chunk carries its own), the summary (every Schema and Channel, a ChunkIndex per chunk,
    a MetadataIndex per Metadata record, the Statistics, their SummaryOffsets), the Footer
    pointing at it with its CRC, the magic."""
    counts = counts or {}
    head = _build(DataEnd(data_section_crc=0))
    start = offset + len(head)
    groups: list[tuple[int, bytes]] = []
    if definitions:
        groups.append((0, definitions))     # Schemas and Channels interleaved: no one group
    if chunks:
        groups.append((Opcode.CHUNK_INDEX, _build(*(ChunkIndex(
            message_start_time=c[2], message_end_time=c[3], chunk_start_offset=c[0], chunk_length=c[1],
            message_index_offsets={}, message_index_length=0, compression="", compressed_size=c[4],
            uncompressed_size=c[4]) for c in chunks))))
    if metadata:
        groups.append((Opcode.METADATA_INDEX, _build(*(MetadataIndex(offset=o, length=n, name=name)
                                                       for o, n, name in metadata))))
    schemas = sum(1 for _ in _opcodes(definitions, Opcode.SCHEMA))
    channels = sum(1 for _ in _opcodes(definitions, Opcode.CHANNEL))
    groups.append((Opcode.STATISTICS, _build(Statistics(
        message_count=sum(counts.values()), schema_count=schemas, channel_count=channels, attachment_count=0,
        metadata_count=len(metadata), chunk_count=len(chunks), message_start_time=min((c[2] for c in chunks), default=0),
        message_end_time=max((c[3] for c in chunks), default=0), channel_message_counts=dict(counts)))))
    summary, offsets, at = b"", [], start
    for opcode, data in groups:
        if opcode:
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=at, group_length=len(data)))
        summary += data
        at += len(data)
    offset_bytes = _build(*offsets)
    footer_head = _OPLEN.pack(Opcode.FOOTER, 20) + struct.pack("<QQ", start, at)
    crc = zlib.crc32(summary + offset_bytes + footer_head)
    return head + summary + offset_bytes + footer_head + struct.pack("<I", crc) + MAGIC


_OPLEN = struct.Struct("<BQ")


def _opcodes(data: bytes, opcode: int):
    """The records of ``opcode`` among the records in ``data`` (their starts)."""
    p = 0
    while p + 9 <= len(data):
        op, length = _OPLEN.unpack_from(data, p)
        if op == opcode:
            yield p
        p += 9 + length


# -- files --------------------------------------------------------------------------------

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

