"""The log tools (hil/logtool.py) on a real recorder log of a short full-stack HIL run."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shutil
from collections import Counter
from pathlib import Path

import pytest

from firmware_py.onboard.recorder.format import EVENT, HEADER, RAW_IN, RAW_OUT, TOPIC, log_names
from firmware_py.onboard.recorder.reader import ReadStats, read_log
from firmware_py.onboard.recorder.writer import Recorder
from firmware_py.kernel.messages import DriveCommand, VehicleState
from firmware_py.tools import logtool
from firmware_py.hil import scenario
from firmware_py.hil.run import sim
from firmware_py.hil.run.fullstack import TRUTH_SUFFIX

DURATION_S = 3.0
ROBOTS = ("f1", "f2", "leader")


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, float]:
    """(log directory, control rate) of a 3 s run of the full-stack scenario."""
    log = tmp_path_factory.mktemp("run") / "log"
    sc = scenario.load(Path(__file__).parent.parent / "hil/scenarios/thesis-fullstack.toml")
    sim.run(dataclasses.replace(sc, duration_s=DURATION_S), record_dir=log)
    return log, sc.control_rate_hz


@pytest.fixture()
def leader_copy(run, tmp_path) -> Path:
    """The leader's segment alone in a fresh directory (to damage it)."""
    log, _ = run
    d = tmp_path / "one"
    d.mkdir()
    shutil.copy(log / "leader.00000.mcap", d)
    return d / "leader.00000.mcap"


def direct_counts(path, name=None) -> tuple[Counter, ReadStats]:
    stats = ReadStats()
    c = Counter((logtool._kind_name(r.kind), r.name) for r in read_log(path, name, stats))
    return c, stats


def header_t_us(log) -> int:
    return json.loads(next(read_log(log, "leader")).payload)["open_t_us"]


def test_info_agrees_with_the_run(run):
    log, rate_hz = run
    # every robot's log, and beside each the HIL's record of its truth
    assert sorted(log_names(log)) == sorted([*ROBOTS, *(f"{r}{TRUTH_SUFFIX}" for r in ROBOTS)])
    d = logtool.info(log, "leader")
    assert d["robot"] == "leader"
    assert d["segments"]["count"] == 1 and d["segments"]["files"][0]["name"] == "leader.00000.mcap"
    assert d["segments"]["bytes"] == (log / "leader.00000.mcap").stat().st_size
    by_name = d["records"]["by_name"]
    # every control tick, on the robot's own (drifting) clock
    assert abs(by_name["topic"]["DriveCommand"] - round(rate_hz * DURATION_S)) <= 1
    assert by_name["header"] == {"header": 1}
    want, stats = direct_counts(log, "leader")
    assert {(k, n): c for k, names in by_name.items() for n, c in names.items()} == dict(want)
    assert d["records"]["by_kind"]["topic"] == sum(c for (k, _), c in want.items() if k == "topic")
    assert d["read"] == stats.as_dict()
    assert d["read"]["torn_tail"] is False and d["read"]["corrupt_records"] == 0
    # the header opens the log at the robot's own clock's time (not 0)
    assert d["first_t_us"] == header_t_us(log) and d["duration_s"] == pytest.approx(DURATION_S, abs=0.05)
    header = json.loads(next(read_log(log, "leader")).payload)
    assert d["unix_us"] == header["unix_us"] > 0
    assert d["wall_clock_start"].startswith(logtool._iso_utc(header["unix_us"])[:19])
    assert d["scenario"] == "thesis-fullstack"
    assert {"config", "scenario", "loop_t0_us"} <= set(d["metadata_keys"])
    radio_out = sum(len(r.payload) for r in read_log(log, "leader")
                    if r.kind == RAW_OUT and r.name == "radio")
    assert d["raw_bytes"]["radio"]["out"] == radio_out > 0
    assert d["events_total"] == len(d["events"]) == sum(c for (k, _), c in want.items() if k == "event")
    assert d["events"][0]["kind"] == "runtime_start" and "loop_t0_us" in d["events"][0]["fields"]
    assert all(e["t_s"] >= 0 for e in d["events"])
    json.dumps(d, allow_nan=False)                              # JSON-ready
    text = logtool.format_info(d)
    assert "leader" in text and "DriveCommand" in text and "thesis-fullstack" in text and "clean" in text


def test_resolve_a_segment_file_reads_its_robots_segments(run):
    log, _ = run
    assert logtool.resolve(log / "f1.00000.mcap") == (log, "f1")
    assert logtool.info(log / "f2.00000.mcap")["robot"] == "f2"


def _chunk_records(path):
    """The records of a segment by the offset of the chunk that holds them."""
    by_chunk = {}
    for r in read_log(path):
        by_chunk.setdefault(r.offset, []).append(r)
    return by_chunk


def test_torn_tail_is_reported_and_the_rest_counted(leader_copy):
    whole, whole_stats = direct_counts(leader_copy)
    chunks = _chunk_records(leader_copy)
    last = max(chunks)
    with open(leader_copy, "r+b") as f:
        f.truncate(last + 100)                                   # the last chunk torn
    d = logtool.info(leader_copy)
    assert d["read"]["torn_tail"] is True
    assert d["read"]["records"] == whole_stats.records - len(chunks[last])
    assert d["read"]["skipped_bytes"] == 100 and d["read"]["corrupt_records"] == 0
    assert sum(d["records"]["by_kind"].values()) == d["read"]["records"]
    assert "DAMAGED" in logtool.format_info(d)
    out = leader_copy.parent.parent / "out"                      # every tool still works
    assert logtool.export_csv(leader_copy, None, out / "csv")
    assert logtool.export_tlog(leader_copy, None, out / "x.tlog")["frames_out"] > 0
    assert logtool.plot(leader_copy, None, out / "plots")


def test_corrupt_chunk_is_counted_and_skipped(leader_copy):
    _, whole_stats = direct_counts(leader_copy)
    chunks = _chunk_records(leader_copy)
    data = bytearray(leader_copy.read_bytes())
    victim = sorted(chunks)[len(chunks) // 2]                    # a chunk in the middle
    data[victim + 200] ^= 0xFF                                   # inside its messages
    leader_copy.write_bytes(bytes(data))
    d = logtool.info(leader_copy)
    assert d["read"]["corrupt_records"] == 1 and d["read"]["torn_tail"] is False
    assert d["read"]["records"] == whole_stats.records - len(chunks[victim])


def test_csv_round_trip(run, tmp_path):
    log, _ = run
    paths = logtool.export_csv(log, "f1", tmp_path / "csv")
    names = [p.name for p in paths]
    assert names[-2:] == ["events.csv", "raw.csv"]
    assert {"DriveCommand.csv", "VehicleState.csv", "GpsFix.csv", "ImuSample.csv"} <= set(names)
    assert not list((tmp_path / "csv").glob(".*"))               # no temporary file left
    recs = list(read_log(log, "f1"))
    commands = [(r.t_us, r.message()) for r in recs if r.kind == TOPIC and r.name == "DriveCommand"]
    with open(tmp_path / "csv/DriveCommand.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["t_us", "msg.t_us", "tau_drive_n_m", "steer_cmd_rad"]
    got = [(int(r["t_us"]), DriveCommand(int(r["msg.t_us"]), float(r["tau_drive_n_m"]), float(r["steer_cmd_rad"])))
           for r in rows]
    assert got == commands and abs(len(got) - 150) <= 1
    assert any(c.tau_drive_n_m != 0.0 for _, c in got)
    with open(tmp_path / "csv/events.csv", newline="") as f:
        events = list(csv.DictReader(f))
    want = [(r.t_us, r.name, r.json()) for r in recs if r.kind == EVENT]
    assert [(int(e["t_us"]), e["kind"], json.loads(e["fields"])) for e in events] == want
    with open(tmp_path / "csv/raw.csv", newline="") as f:
        raw = list(csv.DictReader(f))
    want_raw = [r for r in recs if r.kind in (RAW_IN, RAW_OUT)]
    assert len(raw) == len(want_raw)
    assert all(int(a["length"]) == len(b.payload) and bytes.fromhex(a["head_hex"]) == b.payload[:32]
               and a["direction"] == ("in" if b.kind == RAW_IN else "out") and a["port"] == b.name
               for a, b in zip(raw, want_raw))


def test_csv_flattens_arrays_and_nested_objects(tmp_path):
    @dataclasses.dataclass
    class Odd:
        t_us: int
        channels: tuple
        inner: dict
        empty: tuple

    with Recorder(tmp_path / "log", "odd") as rec:
        rec.topic(10, Odd(10, (1, 2), {"a": 1.5, "b": [True, None]}, ()))
        rec.topic(20, Odd(20, (3, 4, 5), {"a": float("nan"), "b": [False, "x"]}, ()))
    paths = logtool.export_csv(tmp_path / "log", None, tmp_path / "csv")
    topic = next(p for p in paths if p.name.endswith("Odd.csv"))
    with open(topic, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["t_us", "msg.t_us", "channels_0", "channels_1", "channels_2", "inner.a",
                       "inner.b_0", "inner.b_1", "empty"]
    assert rows[1] == ["10", "10", "1", "2", "", "1.5", "True", "", "[]"]
    assert rows[2] == ["20", "20", "3", "4", "5", "nan", "False", "x", "[]"]   # NaN restored


def test_tlog_is_readable_by_pymavlink(run, tmp_path):
    from pymavlink import mavutil
    log, _ = run
    out = tmp_path / "leader.tlog"
    counts = logtool.export_tlog(log, "leader", out)
    assert counts["frames_out"] > 0 and counts["frames_in"] > 0 and counts["unframed_bytes"] == 0
    assert counts["messages_out"]["FOLLOW_TARGET"] >= 2 * DURATION_S     # the leader's broadcast
    header = json.loads(next(read_log(log, "leader")).payload)
    conn = mavutil.mavlink_connection(str(out))
    got: Counter = Counter()
    stamps = []
    try:
        while (msg := conn.recv_match()) is not None:
            got[(msg.get_type(), msg.get_srcSystem())] += 1
            stamps.append(msg._timestamp)
    finally:
        conn.close()
    assert sum(got.values()) == counts["frames_in"] + counts["frames_out"]
    assert got[("FOLLOW_TARGET", 1)] == counts["messages_out"]["FOLLOW_TARGET"]
    start = header["unix_us"] * 1e-6
    assert start <= min(stamps) and max(stamps) <= start + DURATION_S
    assert stamps == sorted(stamps)


def test_plots_are_written(run, tmp_path):
    log, _ = run
    paths = logtool.plot(log, "f1", tmp_path / "plots")
    assert [p.name for p in paths] == ["f1_track.png", "f1_commands.png", "f1_speed.png", "f1_formation.png"]
    for p in paths:
        data = p.read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 5000


def test_a_log_without_data_skips_plots_and_exports_empty(tmp_path):
    with Recorder(tmp_path / "log", "bare") as rec:
        rec.event(5, "event", severity=6, text="hello")
    with pytest.raises(logtool.NothingToPlot, match="'bare' has nothing to plot"):
        logtool.plot(tmp_path / "log", None, tmp_path / "plots")
    assert not (tmp_path / "plots").exists() or not list((tmp_path / "plots").iterdir())
    paths = logtool.export_csv(tmp_path / "log", None, tmp_path / "csv")
    assert [p.name for p in paths] == ["events.csv", "raw.csv"]
    counts = logtool.export_tlog(tmp_path / "log", None, tmp_path / "bare.tlog")
    assert counts["frames_in"] == counts["frames_out"] == 0 and (tmp_path / "bare.tlog").stat().st_size == 0
    assert logtool.info(tmp_path / "log")["events"][0]["fields"] == {"severity": 6, "text": "hello"}
    assert logtool.info(tmp_path / "log")["wall_clock_start"] is None        # no unix_us given


def test_errors(run, tmp_path):
    log, _ = run
    with pytest.raises(logtool.LogToolError, match="no such file"):
        logtool.info(tmp_path / "missing")
    with pytest.raises(logtool.LogToolError, match="f1, f1.truth, f2, f2.truth, leader, leader.truth"):
        logtool.info(log)
    with pytest.raises(logtool.LogToolError, match="no log of robot 'f9'"):
        logtool.export_csv(log, "f9", tmp_path / "csv")
    with pytest.raises(logtool.LogToolError, match="not 'f2'"):
        logtool.resolve(log / "f1.00000.mcap", "f2")
    (tmp_path / "empty").mkdir()
    with pytest.raises(logtool.LogToolError, match="no recorder log"):
        logtool.plot(tmp_path / "empty", None, tmp_path / "plots")
    other = tmp_path / "notes.txt"
    other.write_text("not a log")
    with pytest.raises(logtool.LogToolError, match="not a recorder segment"):
        logtool.export_tlog(other, None, tmp_path / "x.tlog")
    assert issubclass(logtool.LogToolError, ValueError)


def test_garbage_and_empty_segments_are_counted_not_raised(tmp_path):
    d = tmp_path / "log"
    d.mkdir()
    (d / "junk.00000.mcap").write_bytes(b"\x00garbage" * 50)
    (d / "junk.00001.mcap").write_bytes(b"")                   # a crash before the first write
    i = logtool.info(d)
    assert i["read"]["records"] == 0 and i["read"]["corrupt_records"] == 1
    assert i["read"]["skipped_bytes"] == 400 and i["segments"]["count"] == 2
    assert i["first_t_us"] is None and i["duration_s"] is None
    assert "no records" in logtool.format_info(i)
    assert "1 empty segment" in logtool.format_info(i)          # not [clean]
    with pytest.raises(logtool.NothingToPlot, match="no readable record"):   # garbage: counted, nothing to draw
        logtool.plot(d, None, tmp_path / "plots")
    for export in (lambda: logtool.export_csv(d, None, tmp_path / "csv"),
                   lambda: logtool.export_tlog(d, None, tmp_path / "j.tlog"),
                   lambda: logtool.export_raw(d, None, "mnav", tmp_path / "m.bin")):
        with pytest.raises(logtool.LogToolError, match=r"no readable record \(1 damaged record\(s\) skipped, "
                                                        r"1 empty segment"):
            export()                                            # refused: an empty export would read as whole
    assert not (tmp_path / "csv").exists() or not list((tmp_path / "csv").iterdir())
    assert not (tmp_path / "j.tlog").exists() and not (tmp_path / "m.bin").exists()


def test_a_fleet_folder_is_every_robot(run, tmp_path, capsys):
    """``log info|export|plot`` on a fleet's log folder (no --robot): each robot in turn."""
    from firmware_py.tools.cli import main
    log, _ = run
    assert main(["log", "info", str(log), "--json", str(tmp_path / "info.json")]) == 0
    out = capsys.readouterr().out
    names = log_names(log)
    assert all(f"== {name} ==" in out for name in names)
    assert sorted(json.loads((tmp_path / "info.json").read_text())) == names
    assert main(["log", "export", str(log), "--to", "tlog", "--out", str(tmp_path / "tlogs")]) == 0
    assert sorted(p.name for p in (tmp_path / "tlogs").iterdir()) == sorted(f"{n}.tlog" for n in names)
    assert main(["log", "plot", str(log), "--out", str(tmp_path / "plots")]) == 0
    plots = {p.name for p in (tmp_path / "plots").iterdir()}
    assert {"f1_formation.png", "f2_formation.png", "leader_track.png", "f1.truth_track.png"} <= plots
    assert "leader_formation.png" not in plots                  # a leader follows nobody
    capsys.readouterr()
    assert main(["log", "info", str(log), "--robot", "f1"]) == 0   # one robot of it, as before
    assert "== " not in capsys.readouterr().out


def test_every_follower_records_its_formation_error_from_its_own_estimate(run):
    log, rate = run
    for robot in ROBOTS:
        errors = [json.loads(r.payload) for r in read_log(log / f"{robot}.00000.mcap")
                  if r.kind == TOPIC and r.name == "FormationError"]
        if robot == "leader":
            assert errors == []
            continue
        assert len(errors) > 0.8 * DURATION_S * rate           # every tick the law ran
        assert set(errors[0]) == {"t_us", "separation_error_m", "bearing_error_deg", "e1_m", "e2_m", "e3_rad"}
        assert all(abs(e["bearing_error_deg"]) <= 180.0 for e in errors)
        assert abs(errors[-1]["separation_error_m"]) < abs(errors[0]["separation_error_m"])   # it converges


def test_export_raw_gives_one_ports_bytes_for_dump(run, tmp_path, capsys):
    from firmware_py.tools.cli import main
    log, _ = run
    sent = b"".join(r.payload for r in read_log(log / "f1.00000.mcap") if r.kind == RAW_IN and r.name == "mnav")
    assert main(["log", "export", str(log), "--robot", "f1", "--raw", "mnav", "--out", str(tmp_path / "m.bin")]) == 0
    assert (tmp_path / "m.bin").read_bytes() == sent and len(sent) > 1000
    capsys.readouterr()
    assert main(["dump", str(tmp_path / "m.bin"), "--device", "mnav"]) == 0
    counters = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert counters["frames"] > 100 and counters["checksum_errors"] == counters["garbage_bytes"] == 0
    assert main(["log", "export", str(log), "--robot", "f1", "--raw", "can0", "--out", str(tmp_path / "c.bin")]) == 2
    assert "no port 'can0' (its ports: encoder, mnav, pwm, radio)" in capsys.readouterr().err
    assert not (tmp_path / "c.bin").exists()


def _v1_record(kind, name, t_us, payload):
    """One record of the version-1 layout (firmware_py/onboard/recorder/legacy.py)."""
    import struct
    import zlib
    name = name.encode()
    head = struct.pack("<BBqI", kind, len(name), t_us, len(payload))
    hc = struct.pack("<I", zlib.crc32(head))
    return b"\x5a\xa5" + head + hc + name + payload + struct.pack("<I", zlib.crc32(head + hc + name + payload))


def test_a_version_1_log_converts_to_mcap(tmp_path, capsys):
    from firmware_py.tools import cli
    old = tmp_path / "old"
    old.mkdir()
    header = json.dumps({"format": 1, "robot": "f1", "segment": 0, "first_segment": 0, "unix_us": 1_700_000_000_000_000,
                         "open_t_us": 100, "metadata": {"config": {"robot": {"name": "f1"}}}}).encode()
    state = VehicleState(200, 1.0, 2.0, 0.3, 4.0, 0.0, 0.1)
    records = [_v1_record(0, "header", 100, header), _v1_record(1, "mnav", 150, b"\x01\x02\x03"),
               _v1_record(3, "VehicleState", 200, json.dumps(dataclasses.asdict(state)).encode()),
               _v1_record(3, "some.module.Thing", 210, b'{"t_us":210,"v":1}'),
               _v1_record(4, "failsafe", 220, b'{"cmd":NaN}'), _v1_record(2, "pwm", 230, b"\xff")]
    (old / "f1.00000.fwrec").write_bytes(b"".join(records) + b"\x5a\xa5\x03")   # and a torn tail
    assert cli.main(["log", "convert", str(old), "--out", str(tmp_path / "new")]) == 0
    assert "f1: 5 records in 1 run(s)" in capsys.readouterr().out
    got = [r for r in read_log(tmp_path / "new", "f1") if r.kind != HEADER]
    assert [(r.kind, r.t_us, r.name) for r in got] == [(RAW_IN, 150, "mnav"), (TOPIC, 200, "VehicleState"),
                                                      (TOPIC, 210, "some.module.Thing"), (EVENT, 220, "failsafe"),
                                                      (RAW_OUT, 230, "pwm")]
    assert got[0].payload == b"\x01\x02\x03" and got[1].message() == state
    assert got[2].json() == {"t_us": 210, "v": 1} and math.isnan(got[3].json()["cmd"])
    head = next(r for r in read_log(tmp_path / "new", "f1") if r.kind == HEADER).json()
    assert head["unix_us"] == 1_700_000_000_000_000 and head["open_t_us"] == 100
    assert head["metadata"] == {"config": {"robot": {"name": "f1"}}}
    # converting into a folder that has that robot's MCAP log already is refused
    assert cli.main(["log", "convert", str(old), "--out", str(tmp_path / "new")]) == 2
    assert "already holds" in capsys.readouterr().err


@pytest.mark.parametrize("case, payload, message", [
    ("a header that is a list", b"[1, 2]", "is a JSON list, not an object"),
    ("a header that is not JSON", b"{nope", "is not JSON"),
])
def test_log_convert_refuses_a_header_it_cannot_read_naming_the_file(tmp_path, capsys, case, payload, message):
    from firmware_py.tools import cli
    old = tmp_path / "old"
    old.mkdir()
    (old / "f1.00000.fwrec").write_bytes(_v1_record(0, "header", 100, payload) + _v1_record(1, "mnav", 150, b"\x01"))
    assert cli.main(["log", "convert", str(old), "--out", str(tmp_path / "new")]) == 2, case
    err = capsys.readouterr().err
    assert message in err and "f1.00000.fwrec" in err and "Traceback" not in err, err
    assert not (tmp_path / "new").exists() or not any((tmp_path / "new").iterdir())


def test_log_convert_refuses_garbage_and_says_what_it_skipped(tmp_path, capsys):
    from firmware_py.tools import cli
    old = tmp_path / "old"
    old.mkdir()
    (old / "f1.00000.fwrec").write_bytes(bytes(range(256)) * 4)              # no record at all
    assert cli.main(["log", "convert", str(old), "--out", str(tmp_path / "new")]) == 2
    assert "no readable record" in capsys.readouterr().err
    header = json.dumps({"format": 1, "robot": "f1", "segment": 0, "first_segment": 0, "unix_us": 0,
                         "open_t_us": 100}).encode()
    (old / "f1.00000.fwrec").write_bytes(_v1_record(0, "header", 100, header) + _v1_record(1, "mnav", 150, b"\x01")
                                         + _v1_record(9, "mystery", 160, b"?") + b"\x00garbage"
                                         + _v1_record(2, "pwm", 170, b"\xff"))
    assert cli.main(["log", "convert", str(old), "--out", str(tmp_path / "new")]) == 0
    out = capsys.readouterr().out
    assert "f1: 2 records" in out and "1 record(s) of unknown kind 9 skipped" in out and "1 damaged record(s)" in out


# --- indexed segments and their recovery ---------------------------------------------------


def _mcap_default(data: bytes) -> tuple[object, int]:
    """(summary, messages) of a segment through the mcap library's default reader, CRCs checked."""
    import io
    from mcap.reader import make_reader
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    summary = reader.get_summary()
    return summary, sum(1 for _ in reader.iter_messages())


def test_every_segment_opens_with_its_summary_in_the_mcap_library(run):
    log, _ = run
    for name in log_names(log):
        for path in sorted(log.glob(f"{name}.*.mcap")):
            summary, messages = _mcap_default(path.read_bytes())
            ours = sum(1 for r in read_log(path) if r.kind != HEADER)
            assert summary is not None and summary.chunk_indexes, path
            assert messages == ours == summary.statistics.message_count > 0, path
            assert "firmware_py.log" in {m.name for m in summary.metadata_indexes}, path


def test_a_segment_cut_in_half_is_rebuilt_by_log_recover(leader_copy, tmp_path, capsys):
    from firmware_py.tools.cli import main
    chunks = _chunk_records(leader_copy)
    whole, _ = direct_counts(leader_copy)
    data = leader_copy.read_bytes()
    leader_copy.write_bytes(data[:len(data) // 2])                 # a power cut
    torn = [r for r in read_log(leader_copy) if r.kind != HEADER]
    assert torn and len(torn) < sum(whole.values())
    out = tmp_path / "recovered"
    assert main(["log", "recover", str(leader_copy.parent), "--out", str(out), "--json", str(tmp_path / "r.json")]) == 0
    assert "rebuilt" in capsys.readouterr().out
    row, = json.loads((tmp_path / "r.json").read_text())
    assert row["torn_tail"] and not row["was_whole"] and row["messages"] == len(torn)
    rebuilt = out / leader_copy.name
    summary, messages = _mcap_default(rebuilt.read_bytes())
    assert summary is not None and messages == len(torn) == summary.statistics.message_count
    again = [r for r in read_log(rebuilt) if r.kind != HEADER]
    assert [(r.kind, r.t_us, r.name, r.payload) for r in again] == [(r.kind, r.t_us, r.name, r.payload) for r in torn]
    assert logtool.info(rebuilt)["read"]["torn_tail"] is False
    # a damaged chunk is left out and said
    bad = bytearray(data)
    victim = sorted(chunks)[len(chunks) // 2]
    bad[victim + 200] ^= 0xFF
    leader_copy.write_bytes(bytes(bad))
    rows = logtool.recover(leader_copy, tmp_path / "recovered2")
    assert rows[0]["corrupt_records"] == 1 and rows[0]["messages"] == sum(whole.values()) - whole[("header", "header")] - len(chunks[victim])
    summary, messages = _mcap_default((tmp_path / "recovered2" / leader_copy.name).read_bytes())
    assert messages == rows[0]["messages"]
    # never over the source, never over a segment already there
    with pytest.raises(logtool.LogToolError, match="own directory"):
        logtool.recover(leader_copy.parent, leader_copy.parent)
    with pytest.raises(logtool.LogToolError, match="already holds"):
        logtool.recover(leader_copy, tmp_path / "recovered2")


@pytest.mark.parametrize("cut", [False, True])
def test_every_export_and_plot_says_what_it_left_out(leader_copy, tmp_path, capsys, cut):
    from firmware_py.tools.cli import main
    data = bytearray(leader_copy.read_bytes())
    if cut:
        data = data[:len(data) * 2 // 3]                        # a torn tail
        said = "a torn tail"
    else:
        chunks = _chunk_records(leader_copy)
        data[sorted(chunks)[len(chunks) // 2] + 200] ^= 0xFF    # one flipped byte
        said = "1 damaged record(s) skipped"
    leader_copy.write_bytes(bytes(data))
    log = str(leader_copy)
    for argv in (["log", "export", log, "--out", str(tmp_path / "csv")],
                 ["log", "export", log, "--to", "tlog", "--out", str(tmp_path / "x.tlog")],
                 ["log", "export", log, "--raw", "radio", "--out", str(tmp_path / "radio.bin")],
                 ["log", "plot", log, "--out", str(tmp_path / "plots")]):
        assert main(argv) == 0, argv
        err = capsys.readouterr().err
        assert f"leader: the log is damaged: {said}" in err, (argv, err)
    assert main(["log", "info", log]) == 0 and "DAMAGED" in capsys.readouterr().out


def test_truth_and_robot_logs_are_on_one_timeline(run):
    """A robot's log and its truth log: the same instant of the robot's clock (``publish_time``)
    at the same wall-clock ``log_time``, within a millisecond (its clock's drift over the run),
    so Foxglove overlays the estimate and the truth."""
    import io
    from mcap.reader import make_reader
    from firmware_py.hil.run.fullstack import SIM_EPOCH_UNIX_US
    log, _ = run

    def offsets(name: str) -> dict[int, int]:
        out = {}
        for path in sorted(log.glob(f"{name}.*.mcap")):
            for _, _, m in make_reader(io.BytesIO(path.read_bytes())).iter_messages():
                out[m.publish_time] = m.log_time - 1000 * (m.publish_time - 2**63)      # log_time - t_us, ns
        return out
    for robot in ROBOTS:
        own, truth = offsets(robot), offsets(f"{robot}{TRUTH_SUFFIX}")
        assert own and truth
        spread = max(max(own.values()), max(truth.values())) - min(min(own.values()), min(truth.values()))
        assert spread < 1_000_000, (robot, spread)           # < 1 ms between any two records' offsets
        # and the wall clock is the run's: 2026-01-01 plus the run's time
        t_first = next(m.log_time for path in sorted(log.glob(f"{robot}{TRUTH_SUFFIX}.*.mcap"))
                       for _, _, m in make_reader(io.BytesIO(path.read_bytes())).iter_messages())
        assert 0 <= t_first - SIM_EPOCH_UNIX_US * 1000 < 60 * 10**9, t_first


def test_every_segment_holds_the_parameters_in_force_at_start(run):
    """docs/logs.md: a firmware_py.parameters Metadata record, every parameter flattened."""
    import io
    from mcap.reader import make_reader
    log, _ = run
    path = sorted(log.glob("f1.*.mcap"))[0]
    meta = {m.name: m.metadata for m in make_reader(io.BytesIO(path.read_bytes())).iter_metadata()}
    params = meta["firmware_py.parameters"]
    header = json.loads(meta["firmware_py.log"]["header"])
    in_force = header["metadata"]["parameters"]
    assert sorted(params) == sorted(in_force) and len(params) > 100
    assert all(json.loads(params[k]) == v for k, v in in_force.items())
    assert in_force["FOLL_SYSID"] == header["metadata"]["config"]["controller"]["follows_system_id"]
