"""Full-stack HIL in real time, one OS process per robot (``sim --realtime`` with
``[sensors] mode = "emulated"``): as on the robot.

This process (the orchestrator) owns the plant, every robot's device emulators, the radio
channel and the base-station bridge (``firmware_py.hil.run.fullstack.Fleet``). Each device is the master end
of a pseudo-terminal; each robot is ``python -m firmware_py run --config ROBOT.toml``, the
command the systemd unit starts, whose config names the ptys' slave ends as its serial ports.
Nothing else passes between them: bytes on ptys, and systemd's notify protocol (each robot's
``$NOTIFY_SOCKET`` is a datagram socket here) for READY and the watchdog pings.

The plant starts when every robot has reported READY (its first control tick). Between the
50 Hz plant ticks the orchestrator pumps the ptys every millisecond, so a robot's PWM bytes
reach its Maestro emulator and its radio frames the channel as soon as they are written.
On close each robot gets SIGTERM, leaves its actuators at neutral, writes its summary (loop
statistics: overruns, p50/p99 tick time, wake lateness) and exits.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import tomli_w

from firmware_py.drivers.transport import PtyTransport
from firmware_py.onboard.loop import RealtimeSettings, apply_realtime
from firmware_py.hil.run.fullstack import Fleet
from firmware_py.hil.scenario import Scenario

READY_TIMEOUT_S = 60.0
PUMP_INTERVAL_S = 0.001
SENSOR_RATE_HZ = 200.0
# the emulated encoder is a process that writes its edges every millisecond (and later when the
# machine stalls), not a kernel driver stamping each edge at its interrupt: the robots allow it
ENCODER_EDGE_LATENCY_S = 0.01
ROBOT_PRIORITY = 20             # SCHED_FIFO for the robots where permitted (root, or RLIMIT_RTPRIO)
DEVICE_PRIORITY = 30            # and above them the orchestrator: the devices never wait for a robot
PTY_BAUD = {"mnav": 38400, "encoder": 115200, "pwm": 115200, "radio": 115200, "gcs": 115200}


class ProcessStack:
    def __init__(self, scenario: Scenario, system_ids: dict[str, int], run_dir: str | Path, *,
                 signing_key: bytes | None = None, record_dir: str | Path | None = None,
                 tlog_dir: str | Path | None = None) -> None:
        self.scenario = scenario
        self.run_dir = Path(run_dir).resolve()     # $NOTIFY_SOCKET must be an absolute path
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.runtimes: dict[str, Any] = {}          # none in this process
        self.summaries: dict[str, dict[str, Any]] = {}
        self._pairs: list[tuple[PtyTransport, Any]] = []
        self._procs: dict[str, subprocess.Popen] = {}
        self._notify: dict[str, socket.socket] = {}
        self.ready: dict[str, bool] = {}
        self.ready_after_s: dict[str, float] = {}    # process start -> READY (its first control tick)
        self._started: dict[str, float] = {}
        self._baseline: subprocess.Popen | None = None
        self.baseline: dict[str, Any] | None = None   # the bare loop's timing (firmware_py.hil.run.bare_loop)
        self.watchdog_pings: dict[str, int] = {}
        self.fleet: Fleet | None = None
        self._epoch_us: int | None = None
        self.kills: list[dict[str, Any]] = []
        self._pending_kills = [f for f in scenario.faults if f.kind == "process_kill"]
        self._motion: dict[str, tuple[int, float, float]] = {}
        self.notes = apply_realtime(RealtimeSettings(priority=DEVICE_PRIORITY))
        try:
            self.fleet = Fleet(scenario, system_ids, self._connect, tag="rt", signing_key=signing_key,
                               record_dir=record_dir, tlog_dir=tlog_dir, key_dir=self.run_dir)
            self.network = self.fleet.network
            self._start_baseline()
            for name, raw in self.fleet.configs.items():
                raw["params"]["file"] = str(self.run_dir / f"{name}-params.toml")
                raw["loop"]["sensor_rate_hz"] = SENSOR_RATE_HZ        # polled as on the robot
                raw["loop"]["realtime_priority"] = ROBOT_PRIORITY       # as the unit allows; refused politely
                raw["calibration"]["encoder_edge_latency_s"] = ENCODER_EDGE_LATENCY_S
                path = self.run_dir / f"{name}.toml"
                path.write_bytes(tomli_w.dumps(_toml_ready(raw)).encode())
                self._start(name, path)
        except BaseException:
            self.close()
            raise

    def _connect(self, name: str, kind: str, device) -> str:
        link = self.run_dir / f"{name}-{kind}"
        pty = PtyTransport(f"pty://?link={link}", str(link), PTY_BAUD[kind])
        self._pairs.append((pty, device))
        return f"serial://{link}?baud={PTY_BAUD[kind]}&reconnect_s=0.2"

    def kill_and_restart(self, name: str, t_s: float) -> None:
        """kill -9 the robot's process and start it again at once (as systemd's Restart= would,
        without its delay): it boots while its plant is moving."""
        proc = self._procs[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        self._notify.pop(name).close()
        self.kills.append({"robot": name, "t_s": t_s, "_t_kill": time.perf_counter(), "ready_after_s": None})
        self._start(name, self.run_dir / f"{name}.toml", append_log=True)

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
            [sys.executable, "-m", "firmware_py", "run", "--config", str(config),
             "--summary", str(self.run_dir / f"{name}-summary.json")], stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()

    def _start_baseline(self) -> None:
        """A bare loop beside the robots (``firmware_py.hil.run.bare_loop``): the machine's own timing."""
        self._baseline = subprocess.Popen([sys.executable, "-m", "firmware_py.hil.run.bare_loop", str(self.run_dir / "baseline.json"),
                                           str(ROBOT_PRIORITY)], env=self._env(None))

    def _env(self, notify: Path | None) -> dict[str, str]:
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
        if notify is not None:
            env["NOTIFY_SOCKET"] = str(notify)
        return env

    # -- the bytes between the emulators and the robots --------------------------------------

    def pump(self) -> None:
        for pty, device in self._pairs:
            data = pty.read()
            if data:
                device.device_input(data)
            out = device.device_output()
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
                    for kill in self.kills:
                        if kill["robot"] == name and kill["ready_after_s"] is None:
                            kill["ready_after_s"] = time.perf_counter() - kill.pop("_t_kill")
                if fields.get("WATCHDOG") == "1":
                    self.watchdog_pings[name] += 1

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> float:
        """Pump until every robot has sent READY; the seconds it took."""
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
        return time.perf_counter() - t0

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

    def tick(self, t_us: int, states: dict[str, tuple], rates: dict[str, tuple], lever_m: float) -> dict[str, tuple[float, float]]:
        for fault in self._pending_kills[:]:
            if t_us >= fault.start_s * 1e6:
                self._pending_kills.remove(fault)
                self.kill_and_restart(fault.target, fault.start_s)
        if self._epoch_us is None:              # the input device stamps events on the robots' monotonic clock
            self._epoch_us = time.monotonic_ns() // 1000 - t_us
            for dev in self.fleet.devices.values():
                dev.encoder.epoch_us = self._epoch_us
        self.fleet.sense(t_us, states, rates, lever_m)
        self._motion = {n: (t_us, states[n][3], rates[n][3]) for n in states}
        self.pump()
        return self.fleet.plant_inputs(t_us)

    def close(self, timeout_s: float = 15.0) -> None:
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
        for pty, _ in self._pairs:
            pty.close()
        self._pairs.clear()
        for sock in self._notify.values():
            sock.close()
        self._notify.clear()
        if self.fleet is not None:
            self.fleet.close()


def _toml_ready(value: Any) -> Any:
    """TOML has no null: drop None values (the config's defaults apply)."""
    if isinstance(value, dict):
        return {k: _toml_ready(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_toml_ready(v) for v in value]
    return value
