"""A real base station: MAVProxy, headless, on loopback, against the robots' runtime in HIL
paced to real time. MAVProxy must see the rover, fetch the full parameter list (its FTP
probe refused, it falls back to the parameter protocol), set a controller gain (the
runtime applies it and answers PARAM_VALUE) and switch the mode by command; then
``mavlogdump.py`` decodes the robot's tlog."""

import json
import queue
import re
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

from firmware_py.onboard.robot import RobotSpec
from firmware_py.onboard.robot_params import build_params
from firmware_py.controllers.vehicle import VehicleModel

BIN = Path(sys.executable).parent
PARM = Path(__file__).resolve().parents[1] / "deploy" / "robot.parm"

DURATION_S = 30.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def gcs_scenario(tmp_path: Path, name: str, duration_s: float, port: int, signing: bool = False) -> Path:
    """A scenario of the leader and f1 (sdre) whose base-station link goes to ``port`` on loopback."""
    path = tmp_path / f"{name}.toml"
    path.write_text(f"""
name = "{name}"
duration_s = {duration_s}
[radio]
{"signing = true" if signing else ""}
[gcs]
url = "udpout:127.0.0.1:{port}"
[[followers]]
name = "f1"
controller = "sdre"
""")
    return path


def runtime_and_mavproxy(tmp_path: Path, scenario_file: Path, result: Path, port: int):
    """The HIL runtime of ``scenario_file`` in real time (tlogs in ``tmp_path / "tlogs"``) and
    MAVProxy, headless, on its base-station link at ``port``."""
    runtime = subprocess.Popen([sys.executable, "-m", "firmware_py", "sim", str(scenario_file), "--result", str(result),
                                "--realtime", "--tlogs", str(tmp_path / "tlogs"), "--no-progress"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    gcs = subprocess.Popen([str(BIN / "mavproxy.py"), f"--master=udpin:127.0.0.1:{port}", "--target-system=2",
                            "--no-state", "--nowait"],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           cwd=tmp_path)
    return runtime, gcs


class Lines:
    """A child's stdout, line by line, waited on with a deadline."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.q: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, args=(proc.stdout,), daemon=True).start()

    def _pump(self, stream) -> None:
        for line in stream:
            self.q.put(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            self.seen.append(line)
            m = re.search(pattern, line)
            if m:
                return m
        raise AssertionError(f"no line matching {pattern!r} within {timeout_s} s; saw:\n" + "\n".join(self.seen[-40:]))


def test_mavproxy_lists_sets_and_switches_mode_and_mavlogdump_reads_the_tlog(tmp_path):
    port = free_udp_port()
    scenario_file = gcs_scenario(tmp_path, "live", DURATION_S, port)
    registry = build_params(RobotSpec("f1", 2, "follower", VehicleModel(), controller="sdre"))
    n_params = len(registry)
    # the shipped defaults file (deploy/robot.toml's): every name one this robot has
    shipped = dict(line.split(",") for line in PARM.read_text().splitlines() if line and not line.startswith("#"))
    shipped = {name: float(value) for name, value in shipped.items()}
    assert set(shipped) == set(registry.names())
    result = tmp_path / "result.json"
    runtime, gcs = runtime_and_mavproxy(tmp_path, scenario_file, result, port)
    try:
        out = Lines(gcs)
        out.wait_for(r"Detected vehicle 2:1", 20)
        out.wait_for(rf"Received {n_params} parameters$", 20)        # not "(ftp)": the probe was refused
        gcs.stdin.write("param set SDRE_ALPHA 2.5\n")
        gcs.stdin.flush()
        time.sleep(1.0)
        gcs.stdin.write("param show SDRE_ALPHA\n")
        gcs.stdin.flush()
        out.wait_for(r"SDRE_ALPHA\s+2\.5\b", 10)
        gcs.stdin.write(f"param load {PARM}\n")
        gcs.stdin.flush()
        loaded = out.wait_for(r"Loaded (\d+) parameters from .*robot\.parm \(changed (\d+)\)", 10)
        time.sleep(1.0)
        gcs.stdin.write("mode HOLD\n")
        gcs.stdin.flush()
        out.wait_for(r"DO_SET_MODE: ACCEPTED", 10)
        out.wait_for(r"f1: mode follower -> stop", 10)                 # the runtime's STATUSTEXT
        gcs.stdin.write("exit\n")
        gcs.stdin.flush()
        assert runtime.wait(timeout=DURATION_S + 30) == 0, runtime.stdout.read()
    finally:
        for proc in (gcs, runtime):
            if proc.poll() is None:
                proc.kill()
                proc.wait()

    final = json.loads(result.read_text())["robots"]["f1"]
    assert final["mode"] == "stop"
    # param load read every line of the shipped file, knew every name, and set what differed on
    # this robot (the scenario's robot differs from the shipped config in a few values) to the
    # file's value, SDRE_ALPHA back from 2.5 among them
    assert int(loaded.group(1)) == n_params
    assert not [ln for ln in out.seen if "Unknown parameter" in ln or "Invalid line" in ln]
    sets = {m.group(1): float(m.group(2))
            for m in (re.search(r"changed (\w+) from \S+ to (\S+)$", ln) for ln in out.seen) if m}
    assert len(sets) == int(loaded.group(2)) and "SDRE_ALPHA" in sets
    for name, value in sets.items():
        assert abs(value - shipped[name]) <= 1e-6 * max(1.0, abs(shipped[name])), name
    changed = final["params_changed"]                     # the robot took them (as float32)
    assert set(changed) <= set(sets)
    for name, value in changed.items():
        assert abs(value - shipped[name]) <= 1e-6 * max(1.0, abs(shipped[name])), name
    dump = subprocess.run([str(BIN / "mavlogdump.py"), "--types", "PARAM_SET,PARAM_VALUE,COMMAND_LONG,COMMAND_ACK,"
                           "FILE_TRANSFER_PROTOCOL,HEARTBEAT", str(tmp_path / "tlogs" / "f1.gcs.tlog")],
                          capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    text = dump.stdout
    assert "PARAM_SET" in text and "SDRE_ALPHA" in text
    assert re.search(r"PARAM_VALUE \{param_id : SDRE_ALPHA, param_value : 2\.5", text)
    assert len(re.findall(r"PARAM_SET \{", text)) == 1 + len(sets)     # the set, then the load's
    assert re.search(r"COMMAND_ACK \{command : 176, result : 0", text)
    assert "FILE_TRANSFER_PROTOCOL" in text and "HEARTBEAT" in text
    # the robot's radio tlog holds what its modem carried (the leader's states), not the base station's link
    radio = subprocess.run([str(BIN / "mavlogdump.py"), "--types", "PARAM_SET,FOLLOW_TARGET",
                            str(tmp_path / "tlogs" / "f1.tlog")], capture_output=True, text=True, timeout=60)
    assert radio.returncode == 0 and "FOLLOW_TARGET" in radio.stdout and "PARAM_SET" not in radio.stdout


def test_our_base_station_tunes_a_signed_fleet_and_an_unsigned_one_is_refused(tmp_path):
    from firmware_py.tools import basestation
    from firmware_py.hil import scenario
    from firmware_py.hil.run import sim

    port = free_udp_port()
    scenario_file = gcs_scenario(tmp_path, "signed", 14.0, port, signing=True)
    key_file = tmp_path / "fleet.key"
    key_file.write_text(sim.fleet_key(scenario.load(scenario_file)).hex() + "\n")
    result = tmp_path / "result.json"
    runtime = subprocess.Popen([sys.executable, "-m", "firmware_py", "sim", str(scenario_file), "--result", str(result),
                                "--realtime", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        unsigned = basestation.main(["--url", f"udpin:127.0.0.1:{port}", "--quiet", "--param", "2:SDRE_ALPHA=7",
                                     "--json", str(tmp_path / "unsigned.json")])
        signed = basestation.main(["--url", f"udpin:127.0.0.1:{port}", "--quiet", "--key-file", str(key_file),
                                   "--param", "2:SDRE_ALPHA=3", "--formation", "2:5.0,60", "--mode", "2:HOLD",
                                   "--json", str(tmp_path / "signed.json"), "--tlog", str(tmp_path / "base.tlog")])
        assert runtime.wait(timeout=60) == 0, runtime.stdout.read()
    finally:
        if runtime.poll() is None:
            runtime.kill()
            runtime.wait()
    assert unsigned == 1                                   # the robots ignored the unsigned PARAM_SETs
    # signing authenticates, it does not hide: the unkeyed station still hears the fleet
    assert {"1", "2"} <= set(json.loads((tmp_path / "unsigned.json").read_text())["fleet"])
    assert signed == 0
    seen = json.loads((tmp_path / "signed.json").read_text())
    assert {"1", "2"} <= set(seen["fleet"]) and all(a["ok"] for a in seen["actions"]) and len(seen["actions"]) == 3
    final = json.loads(result.read_text())["robots"]["f1"]
    assert final["params_changed"] == {"FORM_SEP_M": 5.0, "FORM_BEAR_DEG": 60.0, "SDRE_ALPHA": 3.0}
    assert final["mode"] == "stop"


def test_a_robot_told_over_mavlink_to_follow_itself_refuses_and_keeps_its_value(tmp_path):
    """The file's rule on the radio's door: PARAM_SET FOLL_SYSID = the robot's own id is refused
    with a STATUSTEXT naming the rule and a PARAM_VALUE of the value in force (a real pymavlink
    peer against the runtime paced to real time)."""
    from pymavlink import mavutil
    port = free_udp_port()
    scenario_file = gcs_scenario(tmp_path, "self", 12.0, port)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    result = tmp_path / "result.json"
    runtime = subprocess.Popen([sys.executable, "-m", "firmware_py", "sim", str(scenario_file), "--result", str(result),
                                "--realtime", "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if hb is not None and hb.get_srcSystem() == 2:
                break
        else:
            raise AssertionError("no HEARTBEAT from f1 (system 2)")
        gcs.mav.param_set_send(2, 1, b"FOLL_SYSID", 2.0, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
        value = text = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (value is None or text is None):
            m = gcs.recv_match(type=["PARAM_VALUE", "STATUSTEXT"], blocking=True, timeout=1)
            if m is None or m.get_srcSystem() != 2:
                continue
            if m.get_type() == "PARAM_VALUE" and m.param_id == "FOLL_SYSID":
                value = m.param_value
            elif m.get_type() == "STATUSTEXT" and "FOLL_SYSID" in m.text:
                text = m.text
        assert value == 1.0, value                                  # the value in force: the leader's id
        assert text == "PARAM_SET FOLL_SYSID refused: would follow itself", text
        assert runtime.wait(timeout=60) == 0, runtime.stderr.read().decode(errors="replace")[-2000:]
    finally:
        if runtime.poll() is None:
            runtime.kill()
        gcs.close()
    follower = next(f for f in json.loads(result.read_text())["followers"] if f["name"] == "f1")
    assert follower["separation_error_rms_last_quarter_m"] < 0.5    # it kept following the leader


def test_mavproxy_sees_gps_home_and_no_false_alarm_and_the_tlog_gives_the_track(tmp_path):
    """A full-stack robot (its emulated MNAV's GPS) under MAVProxy: GPS_RAW_INT with a 3D fix
    and HOME_POSITION (the first fix's) reach it, the fence is never reported breached, a
    re-arm once the parameters are in raises no "Arming checks disabled" (ARMING_CHECK = 1);
    ``mavflighttime.py`` and ``mavtogpx.py`` read the robot's distance and track from its
    tlog. (Connected to a robot already armed, MAVProxy asks ARMING_CHECK before it has the
    parameters and says "Arming checks disabled" once: its own check, before the fetch.)"""
    import tomli_w
    from firmware_py.hil import SCENARIOS_DIR
    port = free_udp_port()
    raw = tomllib.loads((SCENARIOS_DIR / "thesis-fullstack.toml").read_text())     # the demo's fleet
    raw.update(name="gps", duration_s=30.0, gcs={"url": f"udpout:127.0.0.1:{port}"})
    path = tmp_path / "gps.toml"
    path.write_text(tomli_w.dumps(raw))
    result = tmp_path / "result.json"
    runtime, gcs = runtime_and_mavproxy(tmp_path, path, result, port)
    try:
        out = Lines(gcs)
        out.wait_for(r"Received \d+ parameters", 40)
        time.sleep(4.0)                                  # MAVProxy asks for the home every 2 s
        rearm_from = len(out.seen)
        for line in ("disarm force", "arm throttle"):
            gcs.stdin.write(line + "\n")
            gcs.stdin.flush()
            time.sleep(1.5)
        out.wait_for(r"ARM_DISARM: ACCEPTED", 10)
        time.sleep(3.0)
        while not out.q.empty():                         # what MAVProxy printed since
            out.seen.append(out.q.get())
        gcs.stdin.write("exit\n")
        gcs.stdin.flush()
        assert runtime.wait(timeout=90) == 0, runtime.stdout.read()
    finally:
        for proc in (gcs, runtime):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert not [ln for ln in out.seen if "fence breach" in ln.lower()], out.seen
    assert not [ln for ln in out.seen[rearm_from:] if "Arming checks disabled" in ln], out.seen[rearm_from:]
    tlog = tmp_path / "tlogs" / "f1.gcs.tlog"
    dump = subprocess.run([str(BIN / "mavlogdump.py"), "--types", "GPS_RAW_INT,HOME_POSITION", str(tlog)],
                          capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    assert re.search(r"GPS_RAW_INT \{time_usec : \d+, fix_type : 3,", dump.stdout), dump.stdout[:2000]
    assert "HOME_POSITION" in dump.stdout
    flight = subprocess.run([str(BIN / "mavflighttime.py"), str(tlog)], capture_output=True, text=True, timeout=60)
    travelled = re.search(r"Total distance travelled: ([\d.]+) meters", flight.stdout)
    assert flight.returncode == 0 and travelled and float(travelled.group(1)) > 50.0, flight.stdout
    gpx = subprocess.run([str(BIN / "mavtogpx.py"), str(tlog)], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    track = Path(str(tlog) + ".gpx")
    assert gpx.returncode == 0 and track.exists(), gpx.stdout + gpx.stderr
    assert track.read_text().count("<trkpt") > 10


def test_a_mission_loaded_with_mavproxy_is_read_back_flown_by_the_leader_and_followed(tmp_path):
    """MAVProxy's ``wp load`` of a three-waypoint mission (QGC WPL 110, item 0 the home) to the
    leader, ``wp list`` reads it back; the leader, stopped at the end of its configured route,
    flies it from where it stands (MISSION_ITEM_REACHED 1, 2, 3 in its tlog) and f1 follows."""
    from firmware_py.kernel import geodesy
    from firmware_py.onboard.robot import ORIGIN
    port = free_udp_port()
    path = tmp_path / "mission.toml"
    path.write_text(f"""
name = "mission"
duration_s = 32.0
[leader]
trajectory = "waypoints"
waypoints = [[20.0, 0.0]]
speed_mps = 8.0
radius_m = 5.0
stop_decel_mps2 = 3.0
[gcs]
url = "udpout:127.0.0.1:{port}"
[[followers]]
name = "f1"
controller = "sdre"
""")
    lines = ["QGC WPL 110"]
    for i, (x, y) in enumerate([(0.0, 0.0), (50.0, 0.0), (50.0, 25.0), (20.0, 25.0)]):
        lat, lon, _ = geodesy.enu2geodetic(x, y, 0.0, *ORIGIN)
        lines.append(f"{i}\t{int(i == 0)}\t{0 if i == 0 else 3}\t16\t0\t0\t0\t0\t{lat:.8f}\t{lon:.8f}\t0\t1")
    (tmp_path / "route.txt").write_text("\n".join(lines) + "\n")
    result = tmp_path / "result.json"
    runtime, gcs = runtime_and_mavproxy(tmp_path, path, result, port)
    try:
        out = Lines(gcs)
        out.wait_for(r"Received \d+ parameters", 30)
        for line in ("set target_system 1", "wp load route.txt"):
            gcs.stdin.write(line + "\n")
            gcs.stdin.flush()
        out.wait_for(r"Sent all 4 waypoints", 15)
        gcs.stdin.write("wp list\n")
        gcs.stdin.flush()
        out.wait_for(r"Requesting 4 waypoints", 15)
        out.wait_for(r"^16 3 ", 10)                                  # the items, as MAVProxy lists them
        out.wait_for(r"^waypoint 3$", 25)                           # MISSION_ITEM_REACHED, as MAVProxy says it
        gcs.stdin.write("exit\n")
        gcs.stdin.flush()
        assert runtime.wait(timeout=60) == 0, runtime.stdout.read()
    finally:
        for proc in (gcs, runtime):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    dump = subprocess.run([str(BIN / "mavlogdump.py"), "--types", "MISSION_ITEM_REACHED,MISSION_ACK",
                           str(tmp_path / "tlogs" / "leader.gcs.tlog")], capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    reached = [int(m) for m in re.findall(r"MISSION_ITEM_REACHED \{seq : (\d+)\}", dump.stdout)]
    assert reached == [1, 2, 3], dump.stdout
    assert re.search(r"MISSION_ACK \{target_system : 255, target_component : \d+, type : 0", dump.stdout)
    follower = next(f for f in json.loads(result.read_text())["followers"] if f["name"] == "f1")
    assert follower["separation_error_rms_last_quarter_m"] < 0.5, follower
