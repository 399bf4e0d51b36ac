"""Full-stack HIL in real time, one OS process per robot (``sim --realtime`` with
``[sensors] mode = "emulated"``): as on the robot.

This process (the orchestrator) owns the plant, every robot's device emulators, the radio
channel and the base-station bridge (``firmware_py.hil.run.fullstack.Fleet``). Each device is the master end
of a pseudo-terminal; each robot is the process the systemd unit starts (``firmware_py.onboard.service``,
here through ``firmware_py.hil.run.robot_process``, which gives it its own clock: the host's
CLOCK_MONOTONIC with the robot's offset and drift from ``[world]``), whose config names the
ptys' slave ends as its serial ports.
Nothing else passes between them: bytes on ptys, and systemd's notify protocol (each robot's
``$NOTIFY_SOCKET`` is a datagram socket here) for READY and the watchdog pings.

The plant starts when every robot has reported READY (its first control tick). Between the
50 Hz plant ticks the orchestrator pumps the ptys every millisecond, so a robot's PWM bytes
reach its Maestro emulator and its radio frames the channel as soon as they are written.
On close each robot gets SIGTERM, leaves its actuators at neutral, writes its summary (loop
statistics: overruns, p50/p99 tick time, wake lateness) and exits.

With a record directory the orchestrator records each robot's truth beside its log
(``Fleet.record_truth``), each plant tick stamped with the tick's instant on the robot's clock:
the plant's time on the monotonic clock, as the encoders stamp their edges.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import tomli_w

from firmware_py.drivers.transport import PtyTransport
from firmware_py.kernel.clock import MonotonicClock
from firmware_py.onboard.loop import RealtimeSettings, apply_realtime
from firmware_py.hil.world.clocks import clocks_report, robot_clocks
from firmware_py.hil.world.radio import RadioNetwork
from firmware_py.hil.run import results
from firmware_py.hil.run.fullstack import Fleet
from firmware_py.hil.scenario import TIMING_FAULT_KINDS, FaultSpec, Scenario

if TYPE_CHECKING:
    from firmware_py.hil.run.sim import Tick

READY_TIMEOUT_S = 60.0
PUMP_INTERVAL_S = 0.001
ROBOT_PRIORITY = 20             # SCHED_FIFO for the robots where permitted (root, or RLIMIT_RTPRIO)
DEVICE_PRIORITY = 30            # and above them the orchestrator: the devices never wait for a robot
PTY_BAUD = {"mnav": 38400, "encoder": 115200, "pwm": 115200, "radio": 115200, "gcs": 115200}
PLANT_READS = 4                 # per control period: the plant reads the pulses every 5 ms at 50 Hz
# the devices that send on their own (the Maestro only answers the robot's requests)
STREAMING_KINDS = ("mnav", "encoder", "radio", "gcs")
PR_SET_PDEATHSIG = 1                # prctl(2)


def _die_with_parent() -> None:
    """In a robot's child process before it runs: SIGTERM when the orchestrator ends, however it
    ends (killed with SIGKILL, no robot process is left running at real-time priority)."""
    import ctypes
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


class ProcessFaults:
    """The scenario's faults a real-time run injects, at the plant's ticks: ``process_kill``
    (the target's process killed and restarted when due) and ``loop_stall`` (the target's
    process stopped, SIGSTOP, at each stall's first tick and continued, SIGCONT, at the first
    tick from its end: what a stalled board is; its ptys keep the devices' bytes meanwhile).
    ``stalls``: a report row per loop_stall and target, ``injected`` the stalls and the wall
    time the process was stopped."""

    def __init__(self, stack: ProcessStack, faults: list[FaultSpec], run_s: float) -> None:
        self._stack = stack
        self._pending = [f for f in faults if f.kind == "process_kill"]
        self._windows: list[list[Any]] = []                 # [from_us, to_us, robot, row, stopped at (wall s)]
        self.stalls: list[dict[str, Any]] = []
        followers = [f.name for f in stack.scenario.followers]
        for fault in faults:
            if fault.kind != "loop_stall":
                continue
            for target in [fault.target] if fault.target else followers:
                row = {"kind": "loop_stall", "target": target, "start_s": fault.start_s,
                       "duration_s": fault.duration_s, "injected": {"stalls": 0, "stalled_s": 0.0}}
                self.stalls.append(row)
                self._windows += [[int(round(a * 1e6)), int(round(b * 1e6)), target, row, None]
                                  for a, b in fault.windows_s(run_s)]

    def before_tick(self, t_us: int) -> None:
        for fault in self._pending[:]:
            if t_us >= fault.start_s * 1e6:
                self._pending.remove(fault)
                self._stack.kill_and_restart(fault.target, fault.start_s)
        for window in self._windows:
            begin, end, name, row, stopped = window
            if stopped is None and begin <= t_us < end:
                self._stack.signal(name, signal.SIGSTOP)
                window[4] = time.perf_counter()
                row["injected"]["stalls"] += 1
            elif stopped is not None and t_us >= end:
                self._continue(window)

    def _continue(self, window: list[Any]) -> None:
        self._stack.signal(window[2], signal.SIGCONT)
        window[3]["injected"]["stalled_s"] += time.perf_counter() - window[4]
        window[0] = window[1] = -1                          # done
        window[4] = None

    def release(self) -> None:
        """Continue every stopped process (before it is asked to stop)."""
        for window in self._windows:
            if window[4] is not None:
                self._continue(window)

    def after_tick(self, t_us: int) -> None:
        return None


def process_config(raw: dict[str, Any], run_dir: Path, name: str) -> dict[str, Any]:
    """A robot process's configuration: the fleet's one for the robot (``Fleet.configs``), with
    what a robot process sets as a robot does (its parameter file, the unit's real-time
    priority); nothing of the world."""
    raw["params"]["file"] = str(run_dir / f"{name}-params.toml")
    raw["loop"]["realtime_priority"] = ROBOT_PRIORITY       # as the unit allows; refused politely
    return raw


class ProcessStack:
    """A robot process each, the orchestrator's devices between them over ptys (a
    ``firmware_py.hil.run.sim.Stack``; see the module docstring). Its configs, logs and the
    robots' summaries are in ``run_dir`` (default a fresh temporary directory); of the
    scenario's faults it runs ``process_kill`` and ``loop_stall`` (``ProcessFaults``): the
    other timing faults are the machine's own timing here, and are refused."""

    plant_reads = PLANT_READS

    def __init__(self, scenario: Scenario, system_ids: dict[str, int], run_dir: str | Path | None = None, *,
                 signing_key: bytes | None = None, record_dir: str | Path | None = None,
                 tlog_dir: str | Path | None = None, launch: Mapping[str, Sequence[str]] | None = None) -> None:
        unknown = sorted(set(launch or ()) - set(system_ids))
        if unknown:
            raise ValueError(f"launch: no robot {', '.join(unknown)} in {scenario.source}")
        self._launch = {name: list(prefix) for name, prefix in (launch or {}).items()}
        for i, f in enumerate(scenario.faults):
            if f.kind in TIMING_FAULT_KINDS and f.kind != "loop_stall":
                raise ValueError(f"{scenario.source} [[faults]] #{i + 1} kind: {f.kind} is refused in real time "
                                 f"(--realtime): there the machine's own timing is the real thing; it acts in "
                                 f"one-process full-stack runs only")
            if f.kind not in ("process_kill", "loop_stall"):
                raise ValueError(f"{scenario.source}: [[faults]] other than process_kill and loop_stall are "
                                 f"injected in one-process full-stack HIL, not with --realtime")
        self.scenario = scenario
        self._system_ids = dict(system_ids)
        # $NOTIFY_SOCKET must be an absolute path
        self.run_dir = Path(run_dir or tempfile.mkdtemp(prefix="firmware-py-rt-")).resolve()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.robots: dict[str, Any] = {}           # no robot core in this process
        self.summaries: dict[str, dict[str, Any]] = {}
        self._pairs: list[tuple[str, str, PtyTransport, Any]] = []     # robot, kind, pty, device
        self._closed_ports: set[str] = set()         # robots killed whose new process is not READY yet
        self._procs: dict[str, subprocess.Popen] = {}
        self._notify: dict[str, socket.socket] = {}
        self.ready: dict[str, bool] = {}
        self.ready_after_s: dict[str, float] = {}    # process start -> READY (its first control tick)
        self._started: dict[str, float] = {}
        self._baseline: subprocess.Popen | None = None
        self.baseline: dict[str, Any] | None = None   # the bare loop's timing (firmware_py.hil.run.bare_loop)
        self.watchdog_pings: dict[str, int] = {}
        self.fleet: Fleet | None = None
        self.network: RadioNetwork | None = None
        self._epoch_us: int | None = None
        self.kills: list[dict[str, Any]] = []
        self.faults = ProcessFaults(self, list(scenario.faults), scenario.duration_s) if scenario.faults else None
        self._motion: dict[str, tuple[int, float, float]] = {}
        self._lever_m = scenario.plant.length_m / 2.0
        w = scenario.world
        # each robot's own clock over the host's (the encoder stamps its events on it)
        self.clocks = robot_clocks(MonotonicClock(), system_ids, scenario.seed, w.clock_offset_s, w.clock_drift_ppm)
        apply_realtime(RealtimeSettings(priority=DEVICE_PRIORITY))
        _children_start_unprioritised()
        try:
            self.fleet = Fleet(scenario, system_ids, self._connect, tag="rt", signing_key=signing_key,
                               record_dir=record_dir, tlog_dir=tlog_dir, key_dir=self.run_dir)
            self.network = self.fleet.network
            for name, dev in self.fleet.devices.items():
                dev.encoder.reader_clock = self.clocks[name]
            self._start_baseline()
            for name, raw in self.fleet.configs.items():
                path = self.run_dir / f"{name}.toml"
                path.write_bytes(tomli_w.dumps(_toml_ready(process_config(raw, self.run_dir, name))).encode())
                self._start(name, path)
        except BaseException:
            self.close()
            raise

    def _connect(self, name: str, kind: str, device) -> str:
        link = self.run_dir / f"{name}-{kind}"
        pty = PtyTransport(f"pty://?link={link}", str(link), PTY_BAUD[kind])
        self._pairs.append((name, kind, pty, device))
        return f"serial://{link}?baud={PTY_BAUD[kind]}&reconnect_s=0.2"

    def kill_and_restart(self, name: str, t_s: float) -> None:
        """kill -9 the robot's process and start it again at once (as systemd's Restart= would,
        without its delay): it boots while its plant is moving. The kill's record (``kills``,
        ``results.kill_report``) holds what was seen: the old process's exit status
        (``-SIGKILL`` if the signal killed it; another status if it had exited already), the
        wall time from the kill to the new process's READY (None while it has sent none) and,
        if the new process exited before the run's end without READY, its exit status."""
        proc = self._procs[name]
        running = proc.poll() is None
        if running:
            proc.send_signal(signal.SIGKILL)
        status = proc.wait()
        self._notify.pop(name).close()
        t_kill = time.perf_counter()
        # its ports closed with it: what the devices sent and it never read is gone, and what
        # they send until the new process runs (READY) is lost (kernel buffers that hold seconds
        # of data and an input-event stream cut mid-record are the pty's, not a robot's)
        for robot, _, pty, _ in self._pairs:
            if robot == name:
                pty.reopen()
        self._closed_ports.add(name)
        self._start(name, self.run_dir / f"{name}.toml", append_log=True)
        self.kills.append({"robot": name, "t_s": t_s, "_t_kill": t_kill, "_proc": self._procs[name],
                           "was_running": running, "exit_status": status, "ready_after_s": None,
                           "restart_exit_status": None})

    def signal(self, name: str, signum: int) -> None:
        """Send the robot's process ``signum`` (if it is running)."""
        proc = self._procs.get(name)
        if proc is not None and proc.poll() is None:
            proc.send_signal(signum)

    def _start(self, name: str, config: Path, append_log: bool = False) -> None:
        sock_path = self.run_dir / f"{name}.notify"
        sock_path.unlink(missing_ok=True)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(str(sock_path))
        sock.setblocking(False)
        self._notify[name] = sock
        self.ready[name] = False
        self.watchdog_pings[name] = 0
        env = self._env(sock_path)
        log = open(self.run_dir / f"{name}.log", "ab" if append_log else "wb")
        self._started[name] = time.perf_counter()
        self._procs[name] = subprocess.Popen(
            [*self._launch.get(name, ()), sys.executable, "-m", "firmware_py.hil.run.robot_process", "--config", str(config),
             "--summary", str(self.run_dir / f"{name}-summary.json"),
             "--offset-us", str(self.clocks[name].offset_us), "--drift-ppm", repr(self.clocks[name].drift_ppm)],
            stdout=log, stderr=subprocess.STDOUT, env=env, preexec_fn=_die_with_parent)
        log.close()

    def _start_baseline(self) -> None:
        """A bare loop beside the robots (``firmware_py.hil.run.bare_loop``): the machine's own timing."""
        self._baseline = subprocess.Popen([sys.executable, "-m", "firmware_py.hil.run.bare_loop", str(self.run_dir / "baseline.json"),
                                           str(ROBOT_PRIORITY)], env=self._env(None), preexec_fn=_die_with_parent)

    def _env(self, notify: Path | None) -> dict[str, str]:
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
        if notify is not None:
            env["NOTIFY_SOCKET"] = str(notify)
        return env

    # -- the bytes between the emulators and the robots --------------------------------------

    def pump(self) -> None:
        for name, kind, pty, device in self._pairs:
            data = pty.read()
            if data:
                device.device_input(data)
            out = device.device_output()
            if name in self._closed_ports and kind in STREAMING_KINDS:
                continue                        # lost, as on a port no process has open
            if out:
                pty.write(out)
            elif pty.pending_bytes:
                pty.flush()
        for name, sock in self._notify.items():
            while True:
                try:
                    msg = sock.recv(4096).decode(errors="replace")
                except BlockingIOError:
                    break
                fields = dict(line.split("=", 1) for line in msg.splitlines() if "=" in line)
                if fields.get("READY") == "1" and not self.ready[name]:
                    self.ready[name] = True
                    self.ready_after_s.setdefault(name, time.perf_counter() - self._started[name])
                    kill = next((k for k in reversed(self.kills) if k["robot"] == name), None)
                    if kill is not None and kill["ready_after_s"] is None:     # READY of the latest restart
                        kill["ready_after_s"] = time.perf_counter() - kill["_t_kill"]
                    self._closed_ports.discard(name)
                if fields.get("WATCHDOG") == "1":
                    self.watchdog_pings[name] += 1

    def start(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Pump until every robot has sent READY."""
        t0 = time.perf_counter()
        while not all(self.ready.values()):
            for name, proc in self._procs.items():
                if proc.poll() is not None:
                    raise RuntimeError(f"robot {name} exited with {proc.returncode} before it was ready; "
                                       f"see {self.run_dir / (name + '.log')}")
            if time.perf_counter() - t0 > timeout_s:
                late = [n for n, r in self.ready.items() if not r]
                raise RuntimeError(f"robots {late} not ready after {timeout_s:.0f} s")
            self.pump()
            time.sleep(PUMP_INTERVAL_S)

    def wait_until(self, wall_deadline_s: float, wall0_s: float) -> None:
        """Pump the ptys (and advance the radio channel's time) until the deadline."""
        while True:
            now = time.perf_counter()
            if now >= wall_deadline_s:
                return
            t_us = int((now - wall0_s) * 1e6)
            self.network.advance(t_us)
            self._encoders(t_us)
            self.pump()
            time.sleep(min(PUMP_INTERVAL_S, max(wall_deadline_s - time.perf_counter(), 0.0)))

    def _encoders(self, t_us: int) -> None:
        """A wheel encoder reports its edges as they happen, not at the plant's ticks: between
        ticks its counts follow the speed extrapolated from the last tick (the plant's own
        acceleration), so a reader never sees the wheel stand still between two ticks."""
        for name, (t0_us, v, a) in self._motion.items():
            if t_us > t0_us:
                self.fleet.devices[name].encoder.update(t_us, v + a * (t_us - t0_us) * 1e-6)

    def prepare(self, tick: Tick) -> ProcessStack:
        return self

    def step(self, tick: Tick) -> dict[str, tuple[float, float]]:
        """The devices sense the plants at the tick (the robots run at their own time)."""
        t_us, states, rates = tick.t_us, tick.states, tick.rates
        if self._epoch_us is None:              # the input device stamps events on the robots' monotonic clock
            self._epoch_us = time.monotonic_ns() // 1000 - t_us
            for dev in self.fleet.devices.values():
                dev.encoder.epoch_us = self._epoch_us
        self.fleet.sense(t_us, states, rates, self._lever_m)
        self._motion = {n: (t_us, states[n][3], rates[n][3]) for n in states}
        # the tick on the host's wall clock (the robots' processes log on it)
        unix_us = time.time_ns() // 1000 - (time.monotonic_ns() // 1000 - self._epoch_us - t_us)
        self.fleet.record_truth(t_us, states, {n: c.local_us(self._epoch_us + t_us) for n, c in self.clocks.items()},
                                unix_us)
        self.pump()
        return self.fleet.plant_inputs(t_us)

    def plant_inputs(self, t_us: int) -> dict[str, tuple[float, float]]:
        return self.fleet.plant_inputs(t_us)

    def estimates(self) -> dict[str, None]:
        """None each: the robots' filters run in their processes."""
        return {name: None for name in self.fleet.devices}

    def finals(self) -> tuple[dict[str, dict[str, Any]], dict[str, int]]:
        """From the summary each robot process wrote as it exited."""
        finals = {name: {"system_id": self._system_ids[name], "mode": summary.get("final_mode"),
                         "runtime": {**summary, "ready_after_s": self.ready_after_s.get(name)},
                         "watchdog_pings": self.watchdog_pings.get(name, 0)}
                  for name, summary in self.summaries.items()}
        return finals, {name: summary.get("nonfinite_commands", 0) for name, summary in self.summaries.items()}

    def report(self, run: results.SimRun) -> dict[str, Any]:
        """The bare loop's timing beside the robot processes, and the kills' outcomes."""
        out: dict[str, Any] = {"robot_clocks": clocks_report(self.clocks)}
        if self.baseline is not None:
            out["machine_baseline"] = self.baseline
        if self.kills:
            dt_c = 1.0 / self.scenario.control_rate_hz
            out["faults"] = [results.kill_report(kill, run.followers, dt_c) for kill in self.kills]
        if self.faults is not None and self.faults.stalls:
            out["faults"] = out.get("faults", []) + self.faults.stalls
        return out

    def close(self, timeout_s: float = 15.0) -> None:
        if self.faults is not None:
            self.faults.release()
        for kill in self.kills:             # a restarted process that exited on its own without READY
            if kill["ready_after_s"] is None:
                kill["restart_exit_status"] = kill["_proc"].poll()
        for proc in self._procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.perf_counter() + timeout_s
        for name, proc in self._procs.items():
            while proc.poll() is None and time.perf_counter() < deadline:
                self.pump()                     # the neutral commands on the way out
                time.sleep(0.005)
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            path = self.run_dir / f"{name}-summary.json"
            if path.is_file():
                self.summaries[name] = json.loads(path.read_text())
        self._procs.clear()
        if self._baseline is not None:
            self._baseline.send_signal(signal.SIGTERM)
            try:
                self._baseline.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._baseline.kill()
            path = self.run_dir / "baseline.json"
            self.baseline = json.loads(path.read_text()) if path.is_file() else None
            self._baseline = None
        for _, _, pty, _ in self._pairs:
            pty.close()
        self._pairs.clear()
        for sock in self._notify.values():
            sock.close()
        self._notify.clear()
        if self.fleet is not None:
            self.fleet.close()


def _children_start_unprioritised() -> None:
    """With this process under SCHED_FIFO or SCHED_RR, its children start under the normal
    policy (SCHED_RESET_ON_FORK). A robot process boots through a second of imports before
    its runtime sets its own ``[loop] realtime_priority``, as under systemd; inheriting the
    devices' priority it would, booting after a kill, run above the other robots and beside
    this process on their shared cores (the leader's loop measured woken up to 0.8 s late)."""
    try:
        policy = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
        if policy in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, policy | os.SCHED_RESET_ON_FORK, os.sched_getparam(0))
    except (AttributeError, OSError):       # no such policy here, or not permitted: nothing to reset
        pass


def _toml_ready(value: Any) -> Any:
    """TOML has no null: drop None values (the config's defaults apply)."""
    if isinstance(value, dict):
        return {k: _toml_ready(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_toml_ready(v) for v in value]
    return value
