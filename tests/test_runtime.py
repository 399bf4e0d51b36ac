"""The on-board runtime: its config, the robot process (`python -m firmware_py run`) with
systemd's notify protocol and watchdog over a real socket and its devices on real ptys, and
the full stack in HIL with failsafes (leader loss, manual override)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from firmware_py.drivers.pwm.actuator import ActuatorMap
from firmware_py.drivers.transport import PtyTransport
from firmware_py.onboard import config
from firmware_py.onboard.config import ConfigError
from firmware_py.hil import scenario
from firmware_py.hil.run import results, sim
from firmware_py.hil.world.emulators.maestro import MaestroEmulator

ROOT = Path(__file__).resolve().parents[1]
ROBOT_TOML = ROOT / "deploy" / "robot.toml"
FULLSTACK = ROOT / "hil" / "scenarios" / "thesis-fullstack.toml"


def robot_raw(tmp: Path) -> dict:
    """deploy/robot.toml with its key, log and params under ``tmp``."""
    raw = tomllib.loads(ROBOT_TOML.read_text())
    key = tmp / "fleet.key"
    key.write_text("ab" * 32 + "\n")
    raw["link"]["signing_key_file"] = str(key)
    raw["recorder"]["directory"] = str(tmp / "log")
    raw["params"]["file"] = str(tmp / "params.toml")
    return raw


# -- configuration ----------------------------------------------------------------------------

def test_the_thesis_robot_config_is_valid(tmp_path):
    cfg = config.from_dict(robot_raw(tmp_path), "robot.toml")
    assert cfg.robot.system_id == 2 and cfg.controller.name == "sdre" and cfg.loop.control_rate_hz == 50.0
    assert cfg.devices.encoder == "evdev:///dev/input/wheel_encoder"
    assert len(cfg.signing_key()) == 32
    spec = cfg.robot_spec()
    assert spec.role == "follower" and spec.follows_system_id == 1


@pytest.mark.parametrize("table, key, value, words", [
    ("loop", "realtime_priority", 120, "[loop] realtime_priority"),
    ("loop", "control_rate", 50.0, "'control_rate'"),                       # a typo: unknown key
    ("loop", "control_rate_hz", "fast", "control_rate_hz"),                 # wrong type
    ("devices", "mnav", "/dev/ttyS0", "[devices] mnav"),                     # not a URL
    ("robot", "system_id", 0, "[robot] system_id"),
    ("controller", "name", "pid", "name"),
    ("failsafe", "leader_timeout_s", 0.5, "[failsafe] leader_timeout_s"),   # shorter than stale
    ("vehicle", "mass_kg", -7.0, "[vehicle] mass_kg"),
    ("link", "signing_key_file", "/nonexistent/fleet.key", "[link] signing_key_file"),
    ("calibration", "drive", {"channel": 0, "centre_us": 0.0, "min_us": 1000.0, "max_us": 2000.0},
     "[calibration]"),                                               # found by the fuzzer: no file, no table
])
def test_config_errors_name_the_table_and_key(tmp_path, table, key, value, words):
    raw = robot_raw(tmp_path)
    raw[table][key] = value
    with pytest.raises(ConfigError) as err:
        config.from_dict(raw, "robot.toml")
    assert "robot.toml" in str(err.value) and words in str(err.value)


def test_the_run_command_refuses_a_bad_config_with_exit_2(tmp_path, capsys):
    from firmware_py.tools.cli import main
    raw = robot_raw(tmp_path)
    raw["estimator"]["wheelbase_m"] = 0.8
    path = tmp_path / "robot.toml"
    path.write_text(tomli_w.dumps(raw))
    assert main(["run", "--config", str(path), "--duration", "1"]) == 2
    assert "[estimator] wheelbase_m" in capsys.readouterr().err


# -- the robot process under a fake systemd ---------------------------------------------------

class FakeSystemd:
    """The notify socket systemd gives a Type=notify service: what the process sent, when."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setblocking(False)
        self.messages: list[tuple[float, dict[str, str]]] = []

    def poll(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096).decode()
            except BlockingIOError:
                return
            self.messages.append((time.monotonic(), dict(line.split("=", 1) for line in data.splitlines())))

    def wait_for(self, key: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.poll()
            if any(key in m for _, m in self.messages):
                return True
            time.sleep(0.01)
        return False

    def watch(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.poll()
            time.sleep(0.01)

    def pings(self, since: float, until: float) -> int:
        return sum(1 for t, m in self.messages if "WATCHDOG" in m and since <= t < until)


def _process_config(tmp: Path) -> tuple[Path, dict[str, PtyTransport]]:
    ptys = {k: PtyTransport(f"pty://{k}") for k in ("mnav", "encoder", "pwm", "radio")}
    raw = robot_raw(tmp)
    raw["devices"].update({k: f"serial://{p.slave_path}?baud=115200" for k, p in ptys.items()})
    raw["loop"]["realtime_priority"] = 0
    raw["loop"]["lock_memory"] = False
    path = tmp / "robot.toml"
    path.write_text(tomli_w.dumps(raw))
    return path, ptys


def test_the_robot_process_notifies_systemd_and_its_watchdog_stops_when_the_loop_stalls(tmp_path):
    cfg, ptys = _process_config(tmp_path)
    systemd = FakeSystemd(tmp_path / "notify")
    env = {**os.environ, "NOTIFY_SOCKET": str(systemd.path), "WATCHDOG_USEC": "2000000"}
    proc = subprocess.Popen([sys.executable, "-m", "firmware_py", "run", "--config", str(cfg),
                             "--summary", str(tmp_path / "summary.json")], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    pwm_bytes = bytearray()
    try:
        assert systemd.wait_for("READY", 60.0), "no READY=1 (the first control tick)"
        t0 = time.monotonic()
        while time.monotonic() < t0 + 1.5:                 # running: pings at 4 Hz
            systemd.poll()
            pwm_bytes += ptys["pwm"].read()
            time.sleep(0.02)
        assert systemd.pings(t0, t0 + 1.5) >= 4
        proc.send_signal(signal.SIGSTOP)                    # the loop stalls (as if stuck in a tick)
        stall = time.monotonic()
        systemd.watch(1.5)
        assert systemd.pings(stall + 0.1, stall + 1.5) == 0, "the watchdog kept being pinged by a stalled loop"
        proc.send_signal(signal.SIGCONT)
        resumed = time.monotonic()
        systemd.watch(1.0)
        assert systemd.pings(resumed, resumed + 1.0) >= 2
        ptys["pwm"].read()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20.0) == 0
        pwm_bytes = bytearray(ptys["pwm"].read())
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in ptys.values():
            p.close()
    systemd.poll()
    assert any("STOPPING" in m for _, m in systemd.messages)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["stopped_by"] == "SIGTERM" and summary["loop"]["control"]["runs"] > 50
    assert summary["decision"]["action"] == "stop"          # no data, never armed: it never drove
    # the last bytes on the PWM port leave both channels at neutral
    cal = config.CalibrationTable()
    maestro = MaestroEmulator(ActuatorMap.for_vehicle(config.from_dict(robot_raw(tmp_path)).model,
                                                      cal.drive, cal.steering))
    maestro.receive(bytes(pwm_bytes), 0)
    assert dict(maestro.pulses().pulses_us) == {0: 1500.0, 1: 1500.0}


# the robot process with its control task made to block for 1.5 s when ``trigger`` appears,
# and a second thread that keeps sending BEAT=1 while the loop is stuck
_LOOP_STALL = r'''
import os, socket, sys, threading, time
from firmware_py.kernel.process import limit_blas_threads
limit_blas_threads()
from firmware_py.onboard import runtime, service

config_path, trigger = sys.argv[1], sys.argv[2]
notify = os.environ["NOTIFY_SOCKET"]
control = runtime.Runtime.control
loop_sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)


def stalling_control(self, t_us):
    if os.path.exists(trigger):           # the loop's thread is stuck in the control task
        os.unlink(trigger)
        loop_sock.sendto(b"STALL=begin", notify)
        time.sleep(1.5)
        loop_sock.sendto(b"STALL=end", notify)
    control(self, t_us)


def other_thread():
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    while True:
        sock.sendto(b"BEAT=1", notify)
        time.sleep(0.05)


runtime.Runtime.control = stalling_control
threading.Thread(target=other_thread, daemon=True).start()
sys.exit(service.run(config_path))
'''


def test_the_watchdog_stops_while_only_the_control_task_is_stuck_and_other_threads_run(tmp_path):
    cfg, ptys = _process_config(tmp_path)
    systemd = FakeSystemd(tmp_path / "notify")
    trigger = tmp_path / "stall"
    env = {**os.environ, "NOTIFY_SOCKET": str(systemd.path), "WATCHDOG_USEC": "2000000"}
    proc = subprocess.Popen([sys.executable, "-c", _LOOP_STALL, str(cfg), str(trigger)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)

    def watch(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            systemd.poll()
            ptys["pwm"].read()
            time.sleep(0.01)

    def index(key: str, value: str) -> int | None:
        return next((i for i, (_, m) in enumerate(systemd.messages) if m.get(key) == value), None)

    try:
        assert systemd.wait_for("READY", 60.0), "no READY=1 (the first control tick)"
        t0 = time.monotonic()
        watch(1.0)
        assert systemd.pings(t0, t0 + 1.0) >= 3                 # running: pings at 4 Hz
        trigger.touch()
        deadline = time.monotonic() + 10.0
        while index("STALL", "end") is None and time.monotonic() < deadline:
            watch(0.05)
        begin, end = index("STALL", "begin"), index("STALL", "end")
        assert begin is not None and end is not None, "the control task never stalled"
        watch(1.0)
        during = [m for _, m in systemd.messages[begin + 1:end]]   # in the order they were sent
        assert sum("BEAT" in m for m in during) >= 10, "the other thread stopped too: not a loop-only stall"
        assert not any("WATCHDOG" in m for m in during), "the watchdog was pinged while the control task was stuck"
        resumed = systemd.messages[end][0]
        assert systemd.pings(resumed, resumed + 1.0) >= 2, "the pings did not resume after the stall"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in ptys.values():
            p.close()


# -- full-stack HIL: the whole fleet's runtimes, failsafes --------------------------------------

def fullstack(duration_s: float, gps_profile: str = "rtk") -> scenario.Scenario:
    sc = scenario.load(FULLSTACK)
    sc = dataclasses.replace(sc, duration_s=duration_s)
    return dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, gps_profile=gps_profile))


def test_the_fullstack_thesis_run_holds_formation_with_both_controllers():
    run = sim.run(fullstack(40.0))
    assert run.aborted is None
    for f in run.result["followers"]:
        assert f["nonfinite_commands"] == 0
        assert f["separation_error_rms_last_quarter_m"] < 0.05, f
    for name, robot in run.result["robots"].items():
        assert robot["runtime"]["decision"] == {"mode": "leader" if name == "leader" else "follower",
                                                "action": "run", "cause": None}


def _events(run, robot: str) -> list[tuple[float, str]]:
    return [(e["t_s"], e["text"]) for e in run.result["robots"][robot]["runtime"]["events"]]


def test_leader_loss_predicts_then_stops_then_resumes():
    def blackout(t_us, stack):               # f1 hears nothing from 10 s to 16 s
        if 10e6 <= t_us < 16e6:
            stack.network.ports["f1"]._inbox.clear()
    run = sim.run(fullstack(24.0), inject=blackout)
    events = _events(run, "f1")
    texts = [t for _, t in events]
    after = [(t, text) for t, text in events if t > 10.0]          # (the start-up has its own)
    predicting = next(t for t, text in after if text == "failsafe leader: predicting")
    stopping = next(t for t, text in after if text == "failsafe leader: controlled stop")
    resumed = next(t for t, text in after if text == "leader cleared: follower")
    assert 10.9 < predicting < 11.3 and 12.9 < stopping < 13.3 and 16.0 <= resumed < 16.5, texts
    assert run.result["robots"]["f1"]["runtime"]["decision"]["action"] == "run"
    assert run.aborted is None and run.result["followers"][0]["nonfinite_commands"] == 0
    assert run.result["robots"]["f2"]["runtime"]["decision"]["action"] == "run"      # f2 never lost it


def test_manual_override_wins_at_once_and_hands_back():
    def rc(t_us, stack):                     # the R/C override switch on from 10 s to 12 s
        stack.fleet.devices["f1"].mnav.emulator.manual_override = 10e6 <= t_us < 12e6
    run = sim.run(fullstack(16.0), inject=rc)
    events = _events(run, "f1")
    on = next(t for t, text in events if text == "manual override (R/C)")
    off = next(t for t, text in events if text == "manual override cleared: follower")
    assert 10.0 <= on <= 10.05 and 12.0 <= off <= 12.05, events
    assert run.result["robots"]["f1"]["runtime"]["decision"]["action"] == "run"


def _short_fullstack_file(tmp: Path, duration_s: float) -> Path:
    raw = tomllib.loads(FULLSTACK.read_text())
    raw["duration_s"] = duration_s
    path = tmp / "short.toml"
    path.write_text(tomli_w.dumps(raw))
    return path


def test_the_main_job_writes_a_report_folder(tmp_path, capsys):
    from firmware_py.onboard.recorder.reader import read_log
    from firmware_py.tools.cli import main
    report = tmp_path / "report"
    assert main(["sim", str(_short_fullstack_file(tmp_path, 6.0)), "--report", str(report), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "| f1 | sdre |" in out and "| f2 | backstepping_nn |" in out and "| leader | leader (run) |" in out
    result = json.loads((report / "result.json").read_text())
    assert [f["name"] for f in result["followers"]] == ["f1", "f2"]
    assert (report / "summary.md").read_text().strip() == out.split("\nreport:")[0].strip()
    assert list((report / "plots").glob("*.png"))
    assert sorted(p.name for p in (report / "tlogs").glob("*.tlog")) == ["f1.tlog", "f2.tlog", "leader.tlog"]
    for robot in ("leader", "f1", "f2"):
        records = list(read_log(next((report / "log").glob(f"{robot}.[0-9]*.mcap"))))
        commands = [r for r in records if r.name == "DriveCommand"]
        assert abs(len(commands) - 300) <= 1       # every control tick of 6 s at 50 Hz, on its own clock
        assert {r.name for r in records} >= {"mnav", "encoder", "pwm", "radio", "ImuSample", "GpsFix"}


# what a robot's process may import outside the standard library: its dependencies and theirs
# (pymavlink's fastcrc)
ROBOT_PACKAGES = {"firmware_py", "numpy", "serial", "pymavlink", "fastcrc", "mcap"}
# and of the project, beside the robot's own subpackages, only HIL's wrapper giving it its clock
HIL_WRAPPER = {"firmware_py.hil", "firmware_py.hil.run", "firmware_py.hil.run.robot_process",
               "firmware_py.hil.world", "firmware_py.hil.world.clocks"}


def test_realtime_runs_a_process_per_robot_over_ptys(tmp_path):
    run = sim.run(scenario.load(_short_fullstack_file(tmp_path, 5.0)), realtime=True, run_dir=tmp_path / "run")
    assert run.aborted is None
    assert set(run.result["robots"]) == {"leader", "f1", "f2"}
    for name, robot in run.result["robots"].items():
        rt = robot["runtime"]
        assert rt["stopped_by"] == "SIGTERM" and rt["loop"]["control"]["runs"] > 200
        assert rt["mnav"]["frames"] > 200 and rt["encoder"]["frames"] > 200 and rt["nonfinite_commands"] == 0
        assert robot["watchdog_pings"] >= 15 and 0.0 < rt["ready_after_s"] < 30.0
        assert (tmp_path / "run" / f"{name}.toml").is_file()
        # the robot's process runs on the robot's dependencies alone: no simulator, plots,
        # progress bars, tools, scipy or filterpy (pyproject's [project] dependencies)
        assert set(rt["imported"]["packages"]) <= ROBOT_PACKAGES, rt["imported"]["packages"]
        assert set(rt["imported"]["other_firmware_py"]) <= HIL_WRAPPER, rt["imported"]["other_firmware_py"]
    assert run.result["machine_baseline"]["runs"] > 200
    # each robot process on its own clock ([world]: 10 s of offsets, 50 ppm), the followers
    # finding the leader's by TIMESYNC within 15 ms: four or five exchanges over a jittery 20 ms
    # radio, each end stamped at its 50 Hz receive tick (up to 20 ms after the bytes came, so
    # one sample errs by up to 10 ms, more while the robots boot on a busy machine); a sample
    # that waited (the leader starting, a busy machine) more than a tick longer than the best
    # is not fitted (such samples moved it by 13-98 ms; with them left out, 4.5 ms at most
    # over four runs with both cores busy)
    rts = {name: robot["runtime"] for name, robot in run.result["robots"].items()}
    truth = run.result["robot_clocks"]
    for name in ("f1", "f2"):
        true_offset_us = truth["leader"]["offset_us"] - truth[name]["offset_us"]
        assert abs(true_offset_us) > 5_000 or truth["leader"]["drift_ppm"] != truth[name]["drift_ppm"]
        assert rts[name]["followed_clock_offset_us"] == pytest.approx(
            true_offset_us + drift_part_us(truth, name, rts[name]["clock_us"]), abs=15_000)


def drift_part_us(truth, name, local_us):
    """The part of the leader's clock minus ``name``'s that their drifts make, near ``name``'s
    ``local_us`` (the host's monotonic time is that less the offset, to a few ppm)."""
    host_us = local_us - truth[name]["offset_us"]
    return math.floor(host_us * truth["leader"]["drift_ppm"] / 1e6) - math.floor(host_us * truth[name]["drift_ppm"] / 1e6)


@pytest.mark.parametrize("key_file", ["\x00", "fleet\x00.key"])
def test_a_key_file_path_with_a_nul_byte_is_a_config_error(tmp_path, key_file):
    """Found by tests/fuzz_codecs.py --codec config: it raised a bare ValueError."""
    raw = robot_raw(tmp_path)
    raw["link"]["signing_key_file"] = key_file
    with pytest.raises(ConfigError, match=r"\[link\] signing_key_file"):
        config.from_dict(raw, "robot.toml")


@pytest.mark.parametrize("discard", [True, False])
def test_a_runtime_restarted_while_its_robot_moves(discard):
    """kill -9 and restart, in one process: f1's runtime dead for 1 s (the devices go on, the
    Maestro holds its last pulses), then a new one boots on the moving robot and takes over,
    whether it discards the stale input first (as ``run()`` does) or reads the second-old
    backlog (each MNAV frame timed as it was sent, the backlog's fixes are where the robot
    was then)."""
    from firmware_py.onboard.runtime import Runtime
    sc = dataclasses.replace(scenario.load(FULLSTACK), duration_s=45.0)
    st = {}

    def restart(t_us, stack):
        if t_us >= 15_000_000 and "old" not in st:
            st["old"] = old = stack.runtimes["f1"]
            old.robot.close()
            old.loop.run_due = lambda t: 0                      # nobody reads the devices now
        if t_us >= 16_000_000 and "new" not in st:
            cfg = config.from_dict(stack.fleet.configs["f1"], "<restart>")
            st["new"] = stack.runtimes["f1"] = Runtime(cfg, stack.clocks["f1"], st["old"].wall_us)   # its own clock
            if discard:
                assert st["new"].discard_stale_input()["mnav"] > 0
    run = sim.run(sc, inject=restart)
    f1 = run.result["followers"][0]
    assert run.aborted is None and f1["nonfinite_commands"] == 0
    assert f1["separation_error_rms_last_quarter_m"] < 0.03 and st["new"].summary()["decision"]["action"] == "run"


def test_a_runtime_restarted_while_its_robot_stands_drives_off_and_rejoins(monkeypatch):
    """kill -9 while f1 stands (held still for 3 s while its runtime is dead: the leader drives
    ~15 m on), then a new runtime boots on the standing robot: the GPS gives no course, so its
    heading comes from the magnetometer, it becomes healthy, drives off, and the leash brings
    it back into formation."""
    from firmware_py.onboard.runtime import Runtime
    sc = dataclasses.replace(scenario.load(FULLSTACK), duration_s=45.0)
    st = {}
    initial_states = sim.initial_states

    def keep(*args):
        st["states"] = states = initial_states(*args)
        return states
    monkeypatch.setattr(sim, "initial_states", keep)

    def restart(t_us, stack):
        if 15_000_000 <= t_us < 18_000_000:
            if "old" not in st:
                st["old"] = old = stack.runtimes["f1"]
                old.robot.close()
                old.loop.run_due = lambda t: 0
            x, y, th, _, phi = st["states"]["f1"]
            st["states"]["f1"] = (x, y, th, 0.0, phi)              # held still
        elif t_us >= 18_000_000 and "new" not in st:
            cfg = config.from_dict(stack.fleet.configs["f1"], "<restart>")
            st["new"] = stack.runtimes["f1"] = Runtime(cfg, stack.clocks["f1"], st["old"].wall_us)
            st["new"].discard_stale_input()
    run = sim.run(sc, inject=restart)
    summary = st["new"].summary()
    assert run.aborted is None and run.result["followers"][0]["nonfinite_commands"] == 0
    assert summary["nav"]["mag_alignments"] == 1 and summary["decision"]["action"] == "run"
    t = np.asarray(run.t_s)
    sep, bearing = results.follower_errors(run.followers[0])
    last = t[:sep.size] >= 40.0
    assert np.abs(sep[last]).max() < 0.1 and np.abs(bearing[last]).max() < 2.0


def test_the_filter_takes_each_steering_command_when_it_reaches_the_wheels():
    """[vehicle] actuation_latency_s = 0.1: the filter's steering model gets each command
    100 ms after it was sent (at the first IMU sample from then: five or six 50 Hz ticks
    later), not at once."""
    raw = tomllib.loads(FULLSTACK.read_text())
    raw["duration_s"] = 4.0
    raw.pop("commissioning")                    # the configured latency, not a measured one
    raw.setdefault("robot", {})["vehicle"] = {"actuation_latency_s": 0.1}
    sent, filtered = [], []

    def inject(t_us, stack):
        runtime = stack.runtimes["f1"]
        sent.append(runtime.robot.command.steer_cmd_rad)       # the command of the last tick
        filtered.append(runtime.nav.steer_cmd_rad)              # what the filter's model holds
    sim.run(scenario.from_dict(raw, "latency"), inject=inject)
    ticks = range(60, len(sent))
    assert sum(filtered[k] in (sent[k - 5], sent[k - 6]) for k in ticks) > 0.95 * len(ticks)
    assert sum(filtered[k] == sent[k] for k in ticks) < 0.2 * len(ticks)


def test_no_robot_keeps_more_commands_in_flight_than_its_latency_holds(tmp_path):
    """Every robot with an actuation latency keeps the commands it sent until they act (the
    followers' laws predict through them); the leader, whose law never predicts, once kept
    every command it ever sent (0.5 MiB a minute)."""
    lengths: dict[str, list[int]] = {}

    def inject(t_us, stack):
        for name, runtime in stack.runtimes.items():
            lengths.setdefault(name, []).append(len(runtime.robot._sent))
    sc = scenario.load(_short_fullstack_file(tmp_path, 10.0))
    stack_latency = {}

    def probe(t_us, stack):
        inject(t_us, stack)
        if not stack_latency:
            stack_latency.update({n: r.robot.spec.actuation_latency_s for n, r in stack.runtimes.items()})
    sim.run(sc, inject=probe)
    assert stack_latency["leader"] > 0.0
    for name, seen in lengths.items():
        bound = int(stack_latency[name] * sc.control_rate_hz) + 2
        assert max(seen) <= bound, (name, max(seen), bound)
