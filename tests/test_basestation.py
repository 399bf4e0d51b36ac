"""The base-station tool: its pure parts, then ``main`` against fake rovers speaking real
MAVLink 2 over loopback UDP (pymavlink on both ends, nothing of the tool mocked)."""

import json
import os
import socket
import struct
import threading
import time

os.environ["MAVLINK20"] = "1"          # the fake rovers' connections: MAVLink 2 like the tool's

import pytest
from hypothesis import given, strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from firmware_py.drivers.radio import stats
from firmware_py.drivers.radio.tlog import TlogWriter
from firmware_py.kernel import files
from firmware_py.tools.basestation import actions, fleet, session

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


# --- pure parts -------------------------------------------------------------------------

def test_parse_actions():
    p = actions.parse_action("--param", "2:SEP_KP=1.5")
    assert (p.sysid, p.name, p.value, p.label) == (2, "SEP_KP", 1.5, "--param 2:SEP_KP=1.5")
    m = actions.parse_action("--mode", "3:follow")
    assert (m.sysid, m.command, m.params[:2]) == (3, mav2.MAV_CMD_DO_SET_MODE,
                                                 (mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6))
    assert actions.parse_action("--mode", "3:10").params[1] == 10
    assert actions.parse_action("--arm", "4").params[0] == 1 and actions.parse_action("--disarm", "4").params[0] == 0
    f = actions.parse_action("--formation", "2:1.5,-30")
    assert (f.command, f.params[:2]) == (31010, (1.5, -30.0))
    c = actions.parse_action("--controller", "2:sdre_nn")
    assert (c.command, c.params[0]) == (31011, 2.0)
    assert len(c.params) == 7
    k = actions.parse_action("--commission", "2:40,4.5")
    assert (k.command, k.params[:2], k.finishes[:2]) == (31012, (40.0, 4.5), ("commissioning done", "commissioning aborted"))


@pytest.mark.parametrize("option,text,needle", [
    ("--param", "2:SEP_KP", "SYS:NAME=VALUE"),
    ("--param", "SEP_KP=1", "SYS:NAME=VALUE"),
    ("--param", "0:SEP_KP=1", "1 to 254"),
    ("--param", "2:SEP_KP=nan", "finite"),
    ("--param", "2:A_NAME_LONGER_THAN_16=1", "16"),
    ("--mode", "2:warp", "unknown mode"),
    ("--mode", "x:HOLD", "system id"),
    ("--arm", "two", "system id"),
    ("--formation", "2:1.5", "SEP_M,BEARING_DEG"),
    ("--formation", "2:-1,0", "separation -1 m is out of range (must be >= 0.5 and <= 100)"),
    ("--formation", "2:0.2,0", "separation 0.2 m is out of range"),
    ("--formation", "2:1,200", "bearing 200 deg is out of range (must be >= -180 and <= 180)"),
    ("--controller", "2:pid", "unknown controller"),
    ("--commission", "2:40", "SYS:RADIUS_M,SPEED_MPS"),
    ("--commission", "2:-40,4", "positive"),
    ("--commission", "2:40,inf", "finite"),
])
def test_bad_actions_name_the_option(option, text, needle):
    with pytest.raises(actions.ActionSyntaxError) as exc:
        actions.parse_action(option, text)
    assert str(exc.value).startswith(option) and needle in str(exc.value)


def test_mode_names_and_numbers():
    assert [actions.mode_number(n) for n in ("manual", "HOLD", "Follow", "auto", "stop", "leader", "16")] == \
        [0, 4, 6, 10, 4, 10, 16]
    flag = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    rover = mav2.MAV_TYPE_GROUND_ROVER
    assert [fleet.mode_name(rover, flag, n) for n in (0, 4, 6, 10, 77)] == ["MANUAL", "HOLD", "FOLLOW", "AUTO", "Mode(77)"]
    assert fleet.mode_name(rover, 0, 6) == "Mode(0x00)"
    with pytest.raises(ValueError):
        actions.mode_number("warp")


def test_sequence_gaps_per_stream_modulo_256():
    assert stats.seq_gap(None, 17) == 0
    assert stats.seq_gap(4, 5) == 0 and stats.seq_gap(4, 8) == 3
    assert stats.seq_gap(255, 0) == 0 and stats.seq_gap(254, 2) == 3
    link = fleet.link_stats()
    for compid, seq in [(1, 250), (1, 251), (191, 7), (1, 254), (1, 255), (191, 8), (1, 1)]:
        link.record(0, compid, seq)
    assert (link.received, link.lost) == (7, 3)
    assert link.streams[1]["lost"] == 3 and link.streams[191]["lost"] == 0
    assert link.loss_pct() == pytest.approx(30.0)


@given(st.integers(0, 255), st.lists(st.integers(0, 40), max_size=30))
def test_loss_counts_exactly_what_was_skipped(first, skips):
    link, seq = fleet.link_stats(), first
    link.record(0, 1, seq)
    for k in skips:
        seq = (seq + 1 + k) % 256
        link.record(0, 1, seq)
    assert (link.received, link.lost) == (len(skips) + 1, sum(skips))


def test_receive_rate_and_age():
    link = fleet.link_stats()
    for i in range(100):                    # 10 Hz for 10 s
        link.record(i * 100_000, 1, i)
    assert link.rate_hz(9_900_000) == pytest.approx(10.0, abs=0.3)
    assert link.age_s(10_400_000) == pytest.approx(0.5)
    young = fleet.link_stats()
    for i in range(5):
        young.record(500_000 * i, 1, i)     # 2 Hz for 2 s: not diluted by the 5 s window
    assert young.rate_hz(2_000_000) == pytest.approx(2.5)


def test_fleet_table():
    vehicle = {"sysid": 2, "mode": "FOLLOW", "armed": True, "system_status": "ACTIVE",
               "position": {"lat_deg": 48.1234567, "lon_deg": 11.5, "speed_mps": 0.52},
               "named_values": {"SEP_ERR": 0.0314, "BEAR_ERR": -1.25},
               "link": {"rx_per_s": 18.04, "loss_pct": 2.0, "age_s": 0.12}}
    blank = {"sysid": 3, "link": {"rx_per_s": 0.0, "loss_pct": 0.0, "age_s": None}}
    header, row, row2 = fleet.format_fleet_table([vehicle, blank]).splitlines()
    assert header.split() == ["sys", "mode", "armed", "status", "lat", "lon", "m/s", "SEP_ERR",
                              "BEAR_ERR", "rx/s", "loss%", "age", "s"]
    assert row.split() == ["2", "FOLLOW", "yes", "ACTIVE", "48.1234567", "11.5000000", "0.52", "0.031",
                           "-1.25", "18.0", "2.0", "0.1"]
    assert row2.split() == ["3", "-", "-", "-", "-", "-", "-", "-", "-", "0.0", "0.0", "-"]


def test_signing_timestamp_logic(tmp_path):
    assert session.mavlink_time(session.MAVLINK_EPOCH_UNIX_S + 1.5) == 150_000
    assert session.start_timestamp(None, 1000) == 1000
    assert session.start_timestamp(500, 1000) == 1000
    assert session.start_timestamp(5000, 1000) == 5001          # the clock went back: never reuse
    path = tmp_path / "fleet.key.timestamp"
    assert session.read_timestamp(path) is None
    session.write_timestamp(path, 123456789)
    assert session.read_timestamp(path) == 123456789 and path.read_text() == "123456789\n"
    assert list(tmp_path.iterdir()) == [path]               # no temporary left behind
    path.write_text("12x\n")
    with pytest.raises(files.KeyFileError, match=str(path)):
        session.read_timestamp(path)


def test_key_file(tmp_path):
    key = tmp_path / "fleet.key"
    key.write_text(KEY.hex() + "\n")
    assert files.read_key(key) == KEY
    for bad in (KEY.hex()[:-1], "zz" + KEY.hex()[2:], KEY.hex()[:32] + "\n" + KEY.hex()[32:]):
        key.write_text(bad)
        with pytest.raises(files.KeyFileError, match=str(key)):
            files.read_key(key)
    with pytest.raises(files.KeyFileError, match="missing.key"):
        files.read_key(tmp_path / "missing.key")
    key.write_text(" ".join(KEY.hex()[i:i + 2] for i in range(0, 64, 2)))     # the pairs spaced out
    with pytest.raises(files.KeyFileError, match="64 hex characters"):
        files.read_key(key)
    key.write_bytes(KEY.hex()[:-1].encode() + "\u00e9".encode())                # not ASCII
    with pytest.raises(files.KeyFileError, match=str(key)):
        files.read_key(key)
    with pytest.raises(files.KeyFileError, match="fleet.*key"):
        files.read_key(str(tmp_path / "fleet\x00.key"))                      # a NUL byte


def test_tlog_marks_the_direction_in_the_low_bits(tmp_path):
    """MAVProxy's convention (3 sent, 0 received); without a direction the time is kept as given."""
    path = tmp_path / "run.tlog"
    path.write_bytes(b"old")
    tlog = TlogWriter(path, append=False)
    tlog.write(1_700_000_000_123_457, b"\xfd\x01", sent=True)
    tlog.write(1_700_000_000_123_457, b"\xfd\x02", sent=False)
    tlog.write(1_700_000_000_123_457, b"\xfd\x03")
    tlog.close()
    assert path.read_bytes() == (struct.pack(">Q", 1_700_000_000_123_459) + b"\xfd\x01"
                                 + struct.pack(">Q", 1_700_000_000_123_456) + b"\xfd\x02"
                                 + struct.pack(">Q", 1_700_000_000_123_457) + b"\xfd\x03")


# --- a fake rover -----------------------------------------------------------------------

def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeRover(threading.Thread):
    """A rover at ``udpout:127.0.0.1:PORT``: HEARTBEAT (custom mode 4), GLOBAL_POSITION_INT and
    SEP_ERR every 0.1 s; answers PARAM_SET (refusing values > 100 with the old value and a
    STATUSTEXT) and COMMAND_LONG (mode 10 DENIED, everything else ACCEPTED, a new mode shown in
    a HEARTBEAT before the ACK). It skips sequence numbers on purpose: 3 at the first frame
    from the GCS, 2 before its first PARAM_VALUE, 1 before its first COMMAND_ACK; ``skipped``
    says how many in all."""

    def __init__(self, port, sysid=2, key=None):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                               source_component=1, dialect="ardupilotmega")
        assert isinstance(self.conn.mav, mav2.MAVLink)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.sysid = sysid
        self.mode, self.armed = 4, False
        self.params = {"SEP_KP": 1.0}
        self.formation = self.controller = self.commissioned = None
        self.skipped = 0
        self._pending_skips = {"first": 3, "PARAM_SET": 2, "COMMAND_LONG": 1}
        self.stop = threading.Event()
        self.start()

    def skip(self, event):
        n = self._pending_skips.pop(event, 0)
        self.conn.mav.seq = (self.conn.mav.seq + n) % 256
        self.skipped += n

    def heartbeat(self):
        base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.conn.mav.heartbeat_send(mav2.MAV_TYPE_GROUND_ROVER, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                     self.mode, mav2.MAV_STATE_ACTIVE if self.armed else mav2.MAV_STATE_STANDBY)

    def run(self):
        next_s = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_s:
                self.heartbeat()
                self.conn.mav.global_position_int_send(int(now * 1000) & 0xFFFFFFFF, 481234567, 115000000,
                                                       520000, 1000, 30, 40, 0, 9000)
                self.conn.mav.named_value_float_send(0, b"SEP_ERR", 0.031)
                next_s = now + 0.1
            while (msg := self.conn.recv_msg()) is not None:
                if msg.get_type() != "BAD_DATA" and msg.get_srcSystem() == 255:
                    self.skip("first")
                    self.handle(msg)
            self.stop.wait(0.005)
        self.conn.close()

    def handle(self, msg):
        kind = msg.get_type()
        if kind == "PARAM_SET" and msg.target_system == self.sysid:
            self.skip("PARAM_SET")
            if msg.param_value > 100:
                self.conn.mav.statustext_send(mav2.MAV_SEVERITY_WARNING,
                                              f"{msg.param_id} {msg.param_value:g} out of range".encode())
            else:
                self.params[msg.param_id] = msg.param_value
            self.conn.mav.param_value_send(msg.param_id.encode(), self.params.get(msg.param_id, 0.0),
                                           mav2.MAV_PARAM_TYPE_REAL32, len(self.params), 0)
        elif kind == "COMMAND_LONG" and msg.target_system == self.sysid:
            self.skip("COMMAND_LONG")
            result = mav2.MAV_RESULT_ACCEPTED
            if msg.command == mav2.MAV_CMD_DO_SET_MODE:
                if int(msg.param2) == 10:
                    result = mav2.MAV_RESULT_DENIED
                else:
                    self.mode = int(msg.param2)
                    self.heartbeat()
            elif msg.command == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = msg.param1 == 1
            elif msg.command == 31010:
                self.formation = (msg.param1, msg.param2)
            elif msg.command == 31011:
                self.controller = int(msg.param1)
            elif msg.command == 31012:                 # commissioning: accepted, then done a moment later
                self.commissioned = (msg.param1, msg.param2)
            self.conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
            if msg.command == 31012:
                self.stop.wait(0.5)
                self.conn.mav.statustext_send(mav2.MAV_SEVERITY_INFO, b"f1: commissioning done")

    def close(self):
        self.stop.set()
        self.join(2)


@pytest.fixture
def port():
    return free_udp_port()


@pytest.fixture
def rovers():
    made = []
    yield made
    for r in made:
        r.close()


def read_tlog(path):
    log = mavutil.mavlink_connection(str(path))
    out = []
    while (msg := log.recv_match()) is not None:
        out.append((msg.get_type(), msg.get_srcSystem(), msg._timestamp))
    log.close()
    return out


# --- the tool against the rovers --------------------------------------------------------

def test_actions_confirmed_fleet_loss_and_tlog(tmp_path, port, rovers, capsys):
    rover = FakeRover(port)
    rovers.append(rover)
    out, tlog = tmp_path / "run.json", tmp_path / "run.tlog"
    t0 = time.time()
    code = session.main(["--url", f"udpin:127.0.0.1:{port}", "--quiet", "--json", str(out), "--tlog", str(tlog),
                    "--param", "2:SEP_KP=2.5", "--mode", "2:follow", "--formation", "2:1.5,30",
                    "--controller", "2:sdre", "--arm", "2"])
    assert code == 0
    assert capsys.readouterr().out == ""                      # --quiet
    res = json.loads(out.read_text())
    assert [a["ok"] for a in res["actions"]] == [True] * 5
    assert res["actions"][0]["value"] == 2.5 and res["actions"][1]["result"] == "MAV_RESULT_ACCEPTED"
    assert (rover.params["SEP_KP"], rover.mode, rover.formation, rover.controller, rover.armed) == \
        (2.5, 6, (1.5, 30.0), 1, True)
    v = res["fleet"]["2"]
    assert (v["type"], v["mode"], v["custom_mode"]) == ("GROUND_ROVER", "FOLLOW", 6)
    assert v["position"]["lat_deg"] == pytest.approx(48.1234567) and v["position"]["speed_mps"] == pytest.approx(0.5)
    assert v["named_values"]["SEP_ERR"] == pytest.approx(0.031) and v["params"]["SEP_KP"] == 2.5
    assert rover.skipped == 6 and v["link"]["lost"] == 6 and v["link"]["frames"] > 0
    assert res["signing"]["enabled"] is False

    frames = read_tlog(tlog)
    kinds = {(kind, sysid) for kind, sysid, _ in frames}
    assert {("HEARTBEAT", 2), ("PARAM_VALUE", 2), ("COMMAND_ACK", 2), ("HEARTBEAT", 255),
            ("PARAM_SET", 255), ("COMMAND_LONG", 255)} <= kinds
    assert all(t0 - 1 < t < time.time() + 1 for _, _, t in frames)
    assert sum(1 for kind, sysid, _ in frames if sysid == 255) == res["link"]["frames_sent"]


def test_commissioning_waits_for_the_robot_to_say_it_is_done(tmp_path, port, rovers):
    rover = FakeRover(port)
    rovers.append(rover)
    out = tmp_path / "run.json"
    code = session.main(["--url", f"udpin:127.0.0.1:{port}", "--quiet", "--json", str(out),
                         "--commission", "2:40,4.5"])
    assert code == 0 and rover.commissioned == (40.0, 4.5)
    action, = json.loads(out.read_text())["actions"]
    assert action["ok"] is True and "commissioning done" in action["detail"], action


def test_refused_param_and_denied_mode_fail(tmp_path, port, rovers, capsys):
    rovers.extend([FakeRover(port, sysid=2), FakeRover(port, sysid=3)])
    out = tmp_path / "run.json"
    code = session.main(["--url", f"udpin:127.0.0.1:{port}", "--duration", "1.3", "--json", str(out),
                    "--param", "2:SEP_KP=150", "--mode", "2:FOLLOW", "--mode", "3:AUTO"])
    assert code == 1
    res = json.loads(out.read_text())
    param, skipped, denied = res["actions"]
    assert param["ok"] is False and param["value"] == 1.0 and "asked 150" in param["detail"]
    assert param["statustext"] == ["SEP_KP 150 out of range"] and "out of range" in param["detail"]
    assert skipped["ok"] is False and skipped["detail"].startswith("skipped") and skipped["attempts"] == 0
    assert denied["ok"] is False and denied["result"] == "MAV_RESULT_DENIED" and "DENIED" in denied["detail"]
    assert res["fleet"]["2"]["mode"] == "HOLD" and res["fleet"]["3"]["mode"] == "HOLD"
    assert rovers[0].mode == 4
    printed = capsys.readouterr()
    assert "[2] WARNING: SEP_KP 150 out of range" in printed.out
    assert " sys mode " in printed.out and "HOLD" in printed.out         # the fleet table
    assert "FAILED: --mode 3:AUTO" in printed.err


@pytest.mark.parametrize("extra,needle", [
    (["--param", "2:SEP_KP"], "--param"),
    (["--formation", "2:1;30"], "--formation"),
    (["--controller", "2:pid"], "--controller"),
    (["--duration", "-1"], "--duration"),
    (["--bogus"], "--bogus"),
])
def test_bad_syntax_exits_2_before_connecting(port, capsys, extra, needle):
    t = time.monotonic()
    assert session.main(["--url", f"udpin:127.0.0.1:{port}", *extra]) == 2
    assert needle in capsys.readouterr().err and time.monotonic() - t < 0.5


def test_bad_key_file_exits_2(tmp_path, port, capsys):
    missing = tmp_path / "nope.key"
    assert session.main(["--url", f"udpin:127.0.0.1:{port}", "--key-file", str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err
    short = tmp_path / "short.key"
    short.write_text("abcd\n")
    assert session.main(["--url", f"udpin:127.0.0.1:{port}", "--key-file", str(short)]) == 2
    err = capsys.readouterr().err
    assert str(short) in err and "64 hex characters" in err


def test_signed_link_and_timestamp_persisted(tmp_path, port, rovers):
    key = tmp_path / "fleet.key"
    key.write_text(KEY.hex() + "\n")
    rover = FakeRover(port, key=KEY)
    rovers.append(rover)
    stamps = []
    for value in ("2", "3"):
        out = tmp_path / f"run{value}.json"
        before = session.mavlink_time(time.time())
        assert session.main(["--url", f"udpin:127.0.0.1:{port}", "--quiet", "--key-file", str(key),
                        "--json", str(out), "--param", f"2:SEP_KP={value}"]) == 0
        res = json.loads(out.read_text())
        assert res["fleet"]["2"]["params"]["SEP_KP"] == float(value)
        sig = res["signing"]
        assert sig["enabled"] and sig["goodsig_count"] > 0 and sig["badsig_count"] == sig["reject_count"] == 0
        stamps.append(session.read_timestamp(session.timestamp_path(key)))
        assert stamps[-1] >= before
    assert stamps[1] > stamps[0]
    assert rover.conn.mav.signing.goodsig_count > 0 and rover.conn.mav.signing.reject_count == 0

    # a persisted timestamp ahead of the clock (it went back 30 s) is still never reused
    ahead = session.mavlink_time(time.time()) + 30 * session.MAVLINK_TIME_PER_S
    session.write_timestamp(session.timestamp_path(key), ahead)
    assert session.main(["--url", f"udpin:127.0.0.1:{port}", "--quiet", "--key-file", str(key),
                    "--param", "2:SEP_KP=4"]) == 0
    assert session.read_timestamp(session.timestamp_path(key)) > ahead


def test_unsigned_and_wrongly_signed_rovers_are_rejected(tmp_path, port, rovers):
    key = tmp_path / "fleet.key"
    key.write_text(KEY.hex())
    rovers.extend([FakeRover(port, sysid=2), FakeRover(port, sysid=3, key=OTHER_KEY)])
    out, tlog = tmp_path / "run.json", tmp_path / "run.tlog"
    assert session.main(["--url", f"udpin:127.0.0.1:{port}", "--quiet", "--key-file", str(key),
                    "--duration", "0.6", "--json", str(out), "--tlog", str(tlog)]) == 0
    res = json.loads(out.read_text())
    assert res["fleet"] == {}
    sig = res["signing"]
    assert sig["badsig_count"] > 0 and sig["reject_count"] > sig["badsig_count"] and sig["goodsig_count"] == 0
    assert res["link"]["bad_frames"] == sig["reject_count"]
    assert session.read_timestamp(session.timestamp_path(key)) is not None
    assert {sysid for _, sysid, _ in read_tlog(tlog)} == {255}       # rejected frames are not logged
