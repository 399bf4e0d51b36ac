"""The recorder on real files: every kind round-trips, segments continue and rotate, a torn
tail and a corrupt record are skipped, flushed records survive kill -9, and I/O errors are
counted, bounded and never raised into the loop."""

import dataclasses
import errno
import math
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py.kernel.messages import DriveCommand, GpsFix, ImuSample, LeaderState, PulseTargets, RcInput, VehicleState, WheelSpeed
from firmware_py.onboard.recorder import format as fmt, writer
from firmware_py.onboard.recorder.format import EVENT, HEADER, RAW_IN, RAW_OUT, TOPIC
from firmware_py.onboard.recorder.reader import ReadStats, read_log, read_segment
from firmware_py.onboard.recorder.writer import Recorder, RecorderError

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class Custom:
    t_us: int
    label: str
    values: tuple[float, ...]


MESSAGES = [
    VehicleState(10, 1.25, -2.5, 0.3, 4.0, 0.01, 0.05),
    LeaderState(11, 100.0, 200.0, -3.0, 5.0, -0.2, 0.0833),
    ImuSample(12, *(0.1 * i - 0.7 for i in range(14))),
    GpsFix(13, 47.123456789, 8.987654321, 410.5, 0.1, -0.2, 0.0, 123456789, True),
    RcInput(14, (1000, 12001, 3, 4, 5, 6, 7, 8), 2, True),
    WheelSpeed(15, 1.5, 10.25, 0.98),
    PulseTargets(16, ((0, 1500.0), (1, 1612.5))),
    DriveCommand(17, 4.344, -0.6),
]


def body(records):
    """The records that are not segment headers, as comparable tuples."""
    return [(r.kind, r.t_us, r.name, r.payload) for r in records if r.kind != HEADER]


def events(records, kind=None):
    return [r.json() for r in records if r.kind == EVENT and (kind is None or r.name == kind)]


def write_sample(directory, name="car", **kw):
    """A log of every kind, flushed after each record: one chunk per record."""
    with Recorder(directory, name, flush_interval_s=0.0, **kw) as rec:
        rec.raw_in(1, "mnav", b"\x5a\xa5\x00" * 7)
        rec.poll(1)
        rec.raw_out(2, "radio", b"\xfd\x09hello")
        rec.poll(2)
        for m in MESSAGES:
            rec.topic(m.t_us, m)
            rec.poll(m.t_us)
        rec.event(20, "mode", old="manual", new="auto")
        rec.poll(20)
        rec.event(21, "failsafe", reason="radio lost", cmd=[math.nan, 0.0])
        rec.poll(21)
        rec.raw_in(22, "encoder", bytes(range(256)))
    return rec


# --- round trip, segments, rotation -----------------------------------------------------


def test_every_kind_round_trips(tmp_path):
    rec = Recorder(tmp_path, "car", unix_us=1_700_000_000_000_000, t_us=5,
                   metadata={"config": "f1.toml", "gains": [1, 2]})
    rec.raw_in(1, "mnav", b"\x5a\xa5\x00\xff" * 10)           # the sync marker inside data
    rec.raw_in(2, "mnav", b"")                                  # skipped
    rec.raw_out(3, "radio", bytearray(b"\x01\x02"))
    rec.raw_out(4, "pwm", memoryview(b"abc"))
    for m in MESSAGES:
        rec.topic(m.t_us, m)
    rec.topic(30, Custom(30, "x", (1.0, 2.5)))
    rec.event(40, "mode", old="manual", new="auto")
    rec.event(41, "failsafe", kind="radio", t_us=7, cmd=DriveCommand(41, math.nan, 0.0))
    rec.event(-5, "clock", offset_us=-5)                        # t_us is signed
    rec.close()
    rec.close()                                                 # idempotent
    assert rec.counters.records == 3 + len(MESSAGES) + 1 + 3
    assert rec.counters.write_errors == rec.counters.dropped_records == 0

    stats = ReadStats()
    got = list(read_log(tmp_path, "car", stats))
    assert stats.records == len(got) and stats.corrupt_records == 0 and not stats.torn_tail
    assert stats.skipped_bytes == 0 and stats.segments == 1
    assert rec.paths == [tmp_path / "car.00000.mcap"]
    assert rec.paths[0].stat().st_size == rec.counters.bytes_written

    header, *rest = got
    assert header.kind == HEADER and header.name == "header" and header.t_us == 5
    assert header.json() == {"format": 2, "robot": "car", "segment": 0, "first_segment": 0,
                             "unix_us": 1_700_000_000_000_000, "open_t_us": 5, "t_us": 5,
                             "metadata": {"config": "f1.toml", "gains": [1, 2]}}
    raw = [(r.kind, r.t_us, r.name, r.payload) for r in rest if r.kind in (RAW_IN, RAW_OUT)]
    assert raw == [(RAW_IN, 1, "mnav", b"\x5a\xa5\x00\xff" * 10), (RAW_OUT, 3, "radio", b"\x01\x02"),
                   (RAW_OUT, 4, "pwm", b"abc")]
    topics = [r for r in rest if r.kind == TOPIC]
    rebuilt = [r.message() for r in topics[:len(MESSAGES)]]
    assert rebuilt == MESSAGES
    assert [type(m) for m in rebuilt] == [type(m) for m in MESSAGES]
    assert [r.t_us for r in topics[:len(MESSAGES)]] == [m.t_us for m in MESSAGES]
    assert [r.name for r in topics[:2]] == ["VehicleState", "LeaderState"]
    custom = topics[-1]
    assert custom.name == f"{Custom.__module__}.Custom"
    assert custom.message() is None                             # not in firmware_py.kernel.messages
    assert custom.json() == {"t_us": 30, "label": "x", "values": [1.0, 2.5]}
    assert custom.message({custom.name: Custom}) == Custom(30, "x", (1.0, 2.5))
    ev = [r for r in rest if r.kind == EVENT]
    assert [(r.name, r.t_us) for r in ev] == [("mode", 40), ("failsafe", 41), ("clock", -5)]
    assert ev[0].json() == {"old": "manual", "new": "auto"}
    fs = ev[1].json()
    assert fs["kind"] == "radio" and fs["t_us"] == 7
    assert fs["cmd"]["t_us"] == 41 and math.isnan(fs["cmd"]["tau_drive_n_m"])
    assert ev[0].message() is None
    with pytest.raises(ValueError):
        rest[0].json()                                          # a raw record


def test_a_third_party_reads_it_with_the_mcap_library_alone(tmp_path):
    """What Foxglove, PlotJuggler or the mcap CLI see: the mcap library's own reader (none of
    our code) finds the channels, their schemas, the metadata and the messages in order."""
    import json as json_
    from mcap.reader import make_reader
    rec = write_sample(tmp_path, unix_us=1_700_000_000_000_000,
                       metadata={"config": {"robot": {"name": "car"}, "loop": {"control_rate_hz": 50.0}},
                                 "parameters": {"FOLL_CTRL": 1.0}})
    with open(rec.paths[0], "rb") as f:
        assert f.read(8) == b"\x89MCAP0\r\n"
        f.seek(0)
        reader = make_reader(f)
        header = reader.get_header()
        messages = list(reader.iter_messages(log_time_order=False))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == "firmware_py"
    topics = [ch.topic.removeprefix("/car") for _, ch, _ in messages]       # under the robot's name
    assert topics == ["/raw/mnav/in", "/raw/radio/out", *(f"/{type(m).__name__}" for m in MESSAGES),
                      "/events", "/events", "/raw/encoder/in"]
    assert all(ch.topic.startswith("/car/") for _, ch, _ in messages)
    schemas = {ch.topic.removeprefix("/car"): (schema.name if schema else None, ch.message_encoding)
               for schema, ch, _ in messages}
    assert schemas["/raw/mnav/in"] == (None, "application/octet-stream")
    assert schemas["/VehicleState"] == ("foxglove.PoseInFrame", "json")
    assert schemas["/LeaderState"] == ("foxglove.PoseInFrame", "json")
    assert schemas["/GpsFix"] == ("foxglove.LocationFix", "json")
    assert schemas["/events"] == ("foxglove.Log", "json")
    assert schemas["/ImuSample"] == ("firmware_py.ImuSample", "json")
    by_topic = {ch.topic.removeprefix("/car"): (schema, m) for schema, ch, m in messages}
    pose = json_.loads(by_topic["/VehicleState"][1].data)           # strict JSON
    assert pose["frame_id"] == "enu" and pose["pose"]["position"] == {"x": 1.25, "y": -2.5, "z": 0.0}
    assert pose["pose"]["orientation"]["z"] == pytest.approx(math.sin(0.15))
    assert pose["timestamp"] == {"sec": 1_700_000_000, "nsec": 10_000}   # 10 us after the open
    fix = json_.loads(by_topic["/GpsFix"][1].data)
    assert (fix["latitude"], fix["longitude"], fix["altitude"]) == (47.123456789, 8.987654321, 410.5)
    log = json_.loads(messages[-2][2].data)
    assert log["name"] == "failsafe" and log["level"] == 4 and log["fields"]["cmd"] == ["NaN", 0.0]
    schema = json_.loads(by_topic["/ImuSample"][0].data)
    assert schema["properties"]["gyro_z_radps"]["type"] == ["number", "string"]
    assert schema["properties"]["t_us"] == {"type": "integer"}
    assert by_topic["/raw/encoder/in"][1].data == bytes(range(256))
    assert [m.log_time for _, _, m in messages] == sorted(m.log_time for _, _, m in messages)
    assert json_.loads(metadata["firmware_py.log"]["header"])["robot"] == "car"
    assert metadata["firmware_py.config"] == {"robot.name": '"car"', "loop.control_rate_hz": "50.0"}
    assert metadata["firmware_py.parameters"] == {"FOLL_CTRL": "1.0"}


def test_bad_arguments_raise_and_io_is_not_needed_for_it(tmp_path):
    with Recorder(tmp_path, "car") as rec:
        with pytest.raises(ValueError):
            rec.event(0, "")
        with pytest.raises(ValueError):
            rec.event(0, "é")
        with pytest.raises(ValueError):
            rec.raw_in(0, "x" * 256, b"1")
        with pytest.raises(ValueError):
            rec.event(2**63, "big")
        with pytest.raises(TypeError):
            rec.topic(0, {"not": "a dataclass"})
        with pytest.raises(TypeError):
            rec.topic(0, VehicleState)                          # the class, not an instance
        rec.event(0, "odd", key={(1, 2): "tuple keys"})         # unencodable: its repr
    assert rec.counters.records == 1
    odd = [r for r in read_log(tmp_path) if r.kind == EVENT][0]
    assert "__unencodable__" in odd.json()
    with pytest.raises(ValueError):
        rec.event(1, "after close")
    for bad in ("", ".hidden", "a/b", "ü"):
        with pytest.raises(ValueError):
            Recorder(tmp_path, bad)


def test_init_raises_recorder_error_when_the_directory_cannot_be_made(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(RecorderError) as info:
        Recorder(blocker / "sub", "car")
    assert isinstance(info.value, OSError) and info.value.errno == errno.ENOTDIR


def test_segments_continue_across_recorders_and_never_reopen_old_ones(tmp_path):
    first = write_sample(tmp_path, metadata={"run": 1})
    snapshot = {p: p.read_bytes() for p in first.paths}
    second = write_sample(tmp_path, metadata={"run": 2})
    assert [p.name for p in first.paths] == ["car.00000.mcap"]
    assert [p.name for p in second.paths] == ["car.00001.mcap"]
    assert {p: p.read_bytes() for p in first.paths} == snapshot
    (tmp_path / "car.00041.mcap").write_bytes(b"")           # a gap: continue after the highest
    with Recorder(tmp_path, "car") as third, Recorder(tmp_path, "car") as fourth:
        third.event(1, "a")
        fourth.event(1, "b")
    assert [p.name for p in third.paths + fourth.paths] == ["car.00042.mcap", "car.00043.mcap"]
    with Recorder(tmp_path, "other") as other:                 # another robot's log beside it
        other.event(1, "c")
    assert other.paths[0].name == "other.00000.mcap"

    stats = ReadStats()
    got = list(read_log(tmp_path, "car", stats))
    assert stats.segments == 5 and stats.corrupt_records == 0 and not stats.torn_tail
    headers = [r.json() for r in got if r.kind == HEADER]
    assert [(h["segment"], h["first_segment"]) for h in headers] == [(0, 0), (1, 1), (42, 42), (43, 43)]
    assert [h["metadata"] for h in headers[:2]] == [{"run": 1}, {"run": 2}]
    one = body(read_segment(first.paths[0]))
    assert body(got)[:2 * len(one)] == one + one
    assert [r.name for r in got if r.kind == EVENT][-2:] == ["a", "b"]
    with pytest.raises(ValueError, match="give a name"):
        read_log(tmp_path)
    assert body(read_log(second.paths[0])) == one               # one file


def test_rotation_at_the_size_bound(tmp_path):
    rotate = 4096
    rec = Recorder(tmp_path, "car", flush_interval_s=0.02, rotate_bytes=rotate, fsync_interval_s=None)
    expected, tick_bytes = [], 0
    for tick in range(300):                                     # 6 s at 50 Hz, 10 records a tick
        t = tick * 20_000
        before = rec.counters.bytes_written + rec.buffered_bytes
        for k in range(5):
            rec.raw_in(t, "mnav", bytes([tick % 256, k]) * (3 + k))
            expected.append((RAW_IN, t, "mnav", bytes([tick % 256, k]) * (3 + k)))
        for m in MESSAGES[:4]:
            rec.topic(t, m)
            expected.append((TOPIC, t, type(m).__name__, None))
        rec.event(t, "tick", n=tick)
        expected.append((EVENT, t, "tick", b'{"n":%d}' % tick))
        tick_bytes = max(tick_bytes, rec.counters.bytes_written + rec.buffered_bytes - before)
        rec.poll(t)
    rec.close()
    assert len(rec.paths) > 10 and rec.counters.rotations == len(rec.paths) - 1
    assert [p.name for p in rec.paths] == [f"car.{i:05d}.mcap" for i in range(len(rec.paths))]
    records = []
    for i, path in enumerate(rec.paths):
        stats = ReadStats()
        seg = list(read_segment(path, stats))
        assert stats.corrupt_records == 0 and not stats.torn_tail and stats.skipped_bytes == 0
        assert seg[0].kind == HEADER
        assert seg[0].json()["segment"] == i and seg[0].json()["first_segment"] == 0
        assert all(r.kind != HEADER for r in seg[1:])
        size = path.stat().st_size
        # the segment's start (header, metadata, every definition: up to its first chunk),
        # one flush past the bound (a tick's messages in a chunk, 49 bytes of chunk record),
        # then the segment's end (DataEnd, its summary)
        start_bytes = seg[1].offset
        data_end = next(p for op, p, _ in _chunk_spans(path.read_bytes()) if op == 0x0F)   # DataEnd
        assert data_end < rotate + tick_bytes + 49 + start_bytes, (path, data_end)
        if path != rec.paths[-1]:
            assert size >= rotate
        records += seg[1:]
    got = [(r.kind, r.t_us, r.name, r.payload if r.kind != TOPIC else None) for r in records]
    assert got == expected


# --- reading damaged files ---------------------------------------------------------------


def test_a_torn_tail_at_every_offset_of_the_last_chunk(tmp_path):
    """A crash mid-write: the file ends inside the last chunk or inside the segment's end
    (DataEnd, the summary, Footer, magic); every record before the tear is read."""
    rec = write_sample(tmp_path / "log")
    data = rec.paths[0].read_bytes()
    originals = list(read_segment(rec.paths[0]))
    last = originals[-1].offset                                 # the last chunk
    spans = _chunk_spans(data)
    end = next(p for op, p, _ in spans if op == 0x0F)           # where the segment's end begins (DataEnd)
    footer_end = next(e for op, _, e in spans if op == 0x02)
    boundaries = [p for _, p, _ in spans if p >= end] + [footer_end]
    cut_file = tmp_path / "cut.mcap"
    for cut in range(last, len(data)):
        cut_file.write_bytes(data[:cut])
        stats = ReadStats()
        got = list(read_segment(cut_file, stats))
        if cut < end:
            assert body(got) == body(originals[:-1]), cut
            assert stats.torn_tail == (cut > last) and stats.skipped_bytes == cut - last, cut
        else:                               # in the segment's end: each of its records whole or torn
            assert body(got) == body(originals), cut
            boundary = max(b for b in boundaries if b <= cut)
            torn = boundary < footer_end and cut > boundary        # after the footer nothing is read
            assert stats.torn_tail == torn and stats.skipped_bytes == (cut - boundary if torn else 0), cut
        assert stats.corrupt_records == 0, cut


def _chunk_spans(data):
    """(offset, end) of every top-level MCAP record of a segment."""
    spans, p = [], 8
    while p + 9 <= len(data):
        length = int.from_bytes(data[p + 1:p + 9], "little")
        spans.append((data[p], p, p + 9 + length))
        p += 9 + length
    return spans


def test_a_damaged_chunk_is_detected_by_its_crc_and_skipped(tmp_path):
    rec = write_sample(tmp_path / "log")
    data = rec.paths[0].read_bytes()
    originals = list(read_segment(rec.paths[0]))
    victim = originals[5]                                       # a topic in the middle
    start, end = next((p, e) for op, p, e in _chunk_spans(data) if p == victim.offset)
    bad = tmp_path / "bad.mcap"
    time_range = range(start + 9, start + 9 + 16)              # the chunk's message time range: unchecked
    for pos in range(start + 9, end):                           # every byte after opcode and length
        damaged = bytearray(data)
        damaged[pos] ^= 0x40
        bad.write_bytes(damaged)
        stats = ReadStats()
        got = list(read_segment(bad, stats))
        if pos in time_range:
            assert body(got) == body(originals) and stats.corrupt_records == 0, pos
            continue
        assert body(got) == body([r for r in originals if r.offset != start]), pos
        assert stats.corrupt_records == 1 and stats.skipped_bytes == end - start, pos
        assert not stats.torn_tail
    # a length field damaged: MCAP has no sync marker, the segment ends there, nothing before
    # it is lost and nothing is invented
    for pos in range(start + 1, start + 9):
        damaged = bytearray(data)
        damaged[pos] ^= 0x80
        bad.write_bytes(damaged)
        got = list(read_segment(bad, ReadStats()))
        before = [r for r in originals if r.offset < start]
        assert body(got)[:len(body(before))] == body(before), pos


def _fuzz_sample():
    with tempfile.TemporaryDirectory() as d:
        rec = write_sample(d)
        return rec.paths[0].read_bytes(), list(read_segment(rec.paths[0]))


_FUZZ_DATA, _FUZZ_RECORDS = _fuzz_sample()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flips=st.lists(st.tuples(st.integers(0, len(_FUZZ_DATA) - 1), st.integers(1, 255)), max_size=6),
       cut=st.one_of(st.none(), st.integers(0, len(_FUZZ_DATA))),
       garbage=st.binary(max_size=40))
def test_any_damage_never_raises_and_invents_no_data(tmp_path, flips, cut, garbage):
    """Whatever the damage: reading never raises; every record before the first damaged
    byte is read as written; and every message read is one that was written (its time and
    bytes: a chunk's CRC guards them; a damaged definition can only lose its channel or
    rename it)."""
    damaged = bytearray(_FUZZ_DATA)
    for pos, x in flips:
        damaged[pos] ^= x
    first_damage = min([pos for pos, _ in flips] + ([cut] if cut is not None else []), default=len(damaged))
    if cut is not None:
        damaged = damaged[:cut] + garbage                       # a torn end, maybe with junk
    damaged = bytes(damaged)
    with tempfile.NamedTemporaryFile(dir=tmp_path, suffix=".mcap", delete=False) as f:
        f.write(damaged)
    stats = ReadStats()
    got = list(read_segment(f.name, stats))
    os.unlink(f.name)
    spans = {p: e for _, p, e in _chunk_spans(_FUZZ_DATA)}
    clean = [r for r in _FUZZ_RECORDS if spans.get(r.offset, len(_FUZZ_DATA)) <= first_damage]
    assert body(got)[:len(body(clean))] == body(clean)
    def plain(r):               # a topic read through a damaged schema keeps its Foxglove fields
        if r.kind == TOPIC:
            return r.t_us, fmt.to_json({k: v for k, v in r.json().items() if k not in fmt.FOXGLOVE_KEYS})
        return r.t_us, r.payload
    written = {plain(r) for r in _FUZZ_RECORDS}
    assert all(plain(r) in written for r in got if r.kind != HEADER)


# --- flushing, crashes, errors -----------------------------------------------------------


def test_poll_flushes_once_the_interval_has_passed(tmp_path):
    t0 = 1_000_000
    rec = Recorder(tmp_path, "car", flush_interval_s=0.5, t_us=t0)

    def on_disk():
        stats = ReadStats()
        got = body(read_log(tmp_path, "car", stats))           # another file handle
        assert stats.corrupt_records == 0 and not stats.torn_tail
        return got

    for i in range(20):
        t = t0 + i * 20_000
        rec.event(t, "tick", n=i)
        rec.raw_in(t, "mnav", b"\x01" * i or b"\x00")
        rec.poll(t)
    assert on_disk() == []                                      # 0.38 s: still buffered
    rec.event(t0 + 499_999, "late")
    rec.poll(t0 + 499_999)
    assert on_disk() == []
    rec.poll(t0 + 500_000)
    got = on_disk()
    assert len(got) == 41 and got[-1][2] == "late" and rec.buffered_bytes == 0
    rec.event(t0 + 600_000, "next")
    rec.poll(t0 + 999_999)
    assert len(on_disk()) == 41
    rec.poll(t0 + 1_000_000)
    assert len(on_disk()) == 42
    rec.event(t0 + 1_100_000, "after a clock step back")
    rec.poll(5)                                                 # time went back: flush
    assert len(on_disk()) == 43
    rec.close()
    assert rec.counters.fsyncs >= 2                             # at open, and at close


CHILD = r"""
import sys
from firmware_py.onboard.recorder.writer import Recorder
run = int(sys.argv[2])
rec = Recorder(sys.argv[1], "kill", flush_interval_s=0.001, fsync_interval_s=None,
               rotate_bytes=48 * 1024, metadata={"run": run})
out = sys.stdout
t = seq = 0
while True:
    seq += 1
    t += 100
    rec.event(t, "seq", run=run, n=seq)
    if seq % 7 == 0:
        rec.raw_in(t, "mnav", bytes(range(seq % 200)) + b"\x5a\xa5")
    flushes = rec.counters.flushes
    rec.poll(t)
    if rec.counters.flushes != flushes:
        out.write(f"{seq}\n")
        out.flush()
"""


def test_flushed_records_survive_kill_9(tmp_path):
    rng = random.Random(20240611)
    reported = {}
    for run in range(5):
        proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path), str(run)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
        try:
            lines = []
            for _ in range(rng.randint(30, 600)):               # kill after that many flushes
                line = proc.stdout.readline()
                assert line.endswith(b"\n"), proc.stderr.read().decode()
                lines.append(line)
            time.sleep(rng.uniform(0, 0.01))                    # ... and a bit
            proc.send_signal(signal.SIGKILL)
            lines += proc.stdout.read().splitlines(keepends=True)
        finally:
            proc.kill()
            proc.wait()
            proc.stdout.close()
            proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL
        reported[run] = max(int(x) for x in lines if x.endswith(b"\n"))   # whole lines only
    stats = ReadStats()
    got = list(read_log(tmp_path, "kill", stats))
    assert stats.corrupt_records == 0, stats
    runs = [r.json()["metadata"]["run"] for r in got if r.kind == HEADER]
    assert runs == sorted(runs) and set(runs) == set(range(5))
    for run in range(5):
        seqs = [e["n"] for e in events(got, "seq") if e["run"] == run]
        assert seqs == list(range(1, len(seqs) + 1)), run      # in order, no gap, intact
        assert len(seqs) >= reported[run], (run, reported[run], len(seqs))
    raws = [r for r in got if r.kind == RAW_IN]
    assert raws and all(r.payload.endswith(b"\x5a\xa5") for r in raws)


def test_write_errors_are_counted_bounded_and_never_raised(tmp_path):
    rec = Recorder(tmp_path, "car", flush_interval_s=0.01, max_buffer_bytes=3000)
    fd = rec._fd                                                # the segment's descriptor
    saved = os.dup(fd)
    read_only = os.open(os.devnull, os.O_RDONLY)
    os.dup2(read_only, fd)                                      # writes now fail with EBADF
    os.close(read_only)
    n = 400
    for i in range(n):
        t = i * 20_000
        rec.event(t, "tick", n=i)
        rec.topic(t, VehicleState(t, i, 0.0, 0.0, 0.0, 0.0, 0.0))
        rec.poll(t)
        assert rec.buffered_bytes <= 3000
    rec.flush()
    c = rec.counters
    assert c.write_errors >= n - 1 and c.dropped_records > 0 and c.flushes == 0
    os.dup2(saved, fd)                                          # the disk comes back
    os.close(saved)
    rec.event(n * 20_000, "recovered")
    rec.poll(n * 20_000 + 20_000)
    assert rec.counters.flushes == 1 and rec.buffered_bytes == 0
    rec.close()
    stats = ReadStats()
    got = [r for r in read_log(tmp_path, "car", stats) if r.kind != HEADER]
    assert stats.corrupt_records == 0 and not stats.torn_tail
    assert c.records == 2 * n + 1 == len(got) + c.dropped_records
    ticks = [e["n"] for e in events(got, "tick")]
    assert ticks == list(range(n - len(ticks), n))             # the newest kept, the oldest dropped
    assert got[-1].name == "recovered"


def test_a_write_that_fails_part_way_is_cut_back_to_whole_records(tmp_path, monkeypatch):
    rec = Recorder(tmp_path, "car", flush_interval_s=0.01)
    real_write = os.write
    calls = []

    def disk_full(fd, data):                                    # half goes in, then ENOSPC
        calls.append(len(data))
        if len(calls) % 2:
            return real_write(fd, bytes(data[:max(1, len(data) // 2)]))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(writer, "_os_write", disk_full)
    for i in range(50):
        rec.event(i * 20_000, "tick", n=i, pad="x" * (i % 13))
        rec.poll(i * 20_000)
    assert rec.counters.write_errors > 0
    monkeypatch.setattr(writer, "_os_write", real_write)
    rec.close()
    assert rec.counters.dropped_records == 0
    stats = ReadStats()
    got = list(read_log(tmp_path, "car", stats))
    assert stats.corrupt_records == 0 and stats.skipped_bytes == 0 and not stats.torn_tail
    assert [e["n"] for e in events(got, "tick")] == list(range(50))   # each exactly once
    assert rec.paths[0].stat().st_size == rec.counters.bytes_written


def test_a_segment_that_cannot_be_opened_is_retried(tmp_path):
    log = tmp_path / "log"
    rec = Recorder(log, "car", flush_interval_s=0.01, rotate_bytes=1)
    rec.event(0, "tick", n=0)
    rec.poll(20_000)                        # rotated after every flush
    assert rec.counters.flushes == 1 and len(rec.paths) == 1
    log.rename(tmp_path / "away")           # the next segment cannot be created
    log.write_text("not a directory")
    for i in range(1, 10):
        rec.event(i * 20_000, "tick", n=i)
        rec.poll((i + 1) * 20_000)
    assert rec.counters.write_errors == 9 and len(rec.paths) == 1
    assert rec.counters.dropped_records == 0
    log.unlink()
    (tmp_path / "away").rename(log)
    rec.close()
    assert [p.name for p in rec.paths] == ["car.00000.mcap", "car.00001.mcap"]   # no gap
    stats = ReadStats()
    got = list(read_log(log, "car", stats))
    assert stats.corrupt_records == 0 and stats.segments == 2
    assert [e["n"] for e in events(got)] == list(range(10))
    assert [r.kind for r in got].count(HEADER) == 2


def test_the_periodic_fsync_does_not_block_the_loop(tmp_path, monkeypatch):
    import time as _time

    def slow_sync(fd):                  # an SD card having a bad moment
        _time.sleep(0.3)
    monkeypatch.setattr(writer, "_fdatasync", slow_sync)
    rec = Recorder(tmp_path, "car", flush_interval_s=0.0, fsync_interval_s=0.01)
    before = rec.counters.fsyncs
    rec.raw_in(1_000, "mnav", b"x" * 100)
    t0 = _time.perf_counter()
    rec.poll(20_000)                    # flush and a due fsync
    assert _time.perf_counter() - t0 < 0.1
    rec.raw_in(30_000, "mnav", b"y" * 100)
    rec.poll(40_000)                    # due again while the first still runs: not queued twice
    rec.close()                         # waits for it, then syncs the rest itself
    assert rec.counters.fsyncs == before + 2 and rec.counters.write_errors == 0
    assert [r.payload for r in read_log(tmp_path, "car") if r.kind == RAW_IN] == [b"x" * 100, b"y" * 100]


def test_an_events_foxglove_level_is_its_statustext_severity(tmp_path):
    """A robot's event carries its MAVLink severity: Foxglove's log panel shows a failsafe (a
    WARNING) as a warning and a mode change (INFO) as info, read back with the mcap library."""
    import json
    from mcap.reader import make_reader
    rec = Recorder(tmp_path, "r1", t_us=0, unix_us=1_700_000_000_000_000)
    rec.event(1_000, "event", severity=4, text="failsafe imu: stop")
    rec.event(2_000, "event", severity=6, text="mode stop -> follower")
    rec.event(3_000, "runtime_start")
    rec.close()
    levels = []
    for path in sorted(tmp_path.glob("r1.*.mcap")):
        with open(path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages():
                if schema.name == "foxglove.Log":
                    body = json.loads(message.data)
                    levels.append((body["fields"].get("text", body["name"]), body["level"]))
    assert levels == [("failsafe imu: stop", 3), ("mode stop -> follower", 2), ("runtime_start", 2)], levels
