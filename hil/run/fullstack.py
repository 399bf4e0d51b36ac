"""Full-stack HIL in one process (``[sensors] mode = "emulated"``): every robot's real
runtime (``firmware_py.onboard.runtime.Runtime``: drivers, navigation filter, modes and failsafes,
controller, actuator map, MAVLink, recorder), built from a robot configuration like the one
on the robot, against its devices' emulators (``firmware_py.hil.world.devices``) and the plant, on
simulated time: deterministic for a seed and faster than real time.

Each robot's configuration is generated from the scenario (``robot_config``) and read by the
same parser as ``deploy/robot.toml``; its devices are ``sim://`` URLs. The robots talk over
``firmware_py.hil.world.radio``'s channel (the scenario's ``[radio]``, or an ideal 20 Hz link without one) and,
with ``[gcs]``, to a base station.

Time: the plant, the radio, the faults and the metrics are on the world's time t (the
stack's ``clock``); each runtime reads its own monotonic clock (``clocks[name]``, a
``firmware_py.hil.world.clocks.RobotClock``: the scenario's ``[world]`` offset and drift; by
default the world's time itself), and its encoder's records are stamped on that clock.

Per control period: the devices emit what they send at the world's tick t (the MNAV packet,
the encoder's records, the GPS epochs due), every runtime runs at its own wakes between t and
the next tick (each robot boots at its own instant of the first period, so its deadlines have
their own phase behind the sensors' frames), and the Maestro emulators turn the PWM bytes
written into the plant's inputs from the instant they arrive (``FullStack``).
"""

from __future__ import annotations

import collections
import dataclasses
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from firmware_py.drivers.pwm.actuator import ActuatorMap
from firmware_py.drivers.transport import SimDevices
from firmware_py.onboard import config as robot_config_mod
from firmware_py.kernel.clock import SimClock
from firmware_py.onboard.recorder.writer import Recorder
from firmware_py.onboard.robot import Robot
from firmware_py.hil.data.importers import Truth
from firmware_py.onboard.runtime import Runtime
from firmware_py.hil.world.clocks import RobotClock, clocks_report, robot_clocks
from firmware_py.hil.world.devices import GPS_PERIOD_US, RobotDevices
from firmware_py.hil.run.fault_report import FaultWatcher
from firmware_py.hil.world.faults import FaultInjector
from firmware_py.hil.world.gcs import GcsBridge
from firmware_py.hil.world.gps_error import SharedGpsError, profile as gps_profile
from firmware_py.hil.world.radio import RadioNetwork, RadioSpec
from firmware_py.hil.world.wakes import LoopWakes
from firmware_py.hil.run import results
from firmware_py.hil.scenario import Scenario

if TYPE_CHECKING:
    from firmware_py.hil.run.sim import Tick

MAX_ACCEL_MPS2 = 15.0                          # 3/4 of the MNAV100CA's 2 g
SIM_EPOCH_UNIX_US = 1_767_225_600_000_000     # 2026-01-01: the wall clock of a simulated run


def _plain(value: Any) -> Any:
    """A dataclass's values as TOML-able data (tuples -> lists, nested dataclasses -> tables)."""
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def robot_config(scenario: Scenario, name: str, system_id: int, urls: dict[str, str], *, follows_system_id: int = 1,
                 broadcast_rate_hz: float = 20.0, signing_key_file: str = "", record_dir: str | Path | None = None,
                 tlog_dir: str | Path | None = None) -> dict[str, Any]:
    """The robot's configuration (the ``deploy/robot.toml`` layout) for HIL: the shipped
    defaults, the scenario's ``[robot]`` tables, and what the HIL itself decides (identity,
    devices, mission, controller, recorder). Nothing of the world -- plant, radio channel,
    sensors' errors, clocks, actuators -- reaches it."""
    leader = scenario.leader
    follower = next((f for f in scenario.followers if f.name == name), None)
    own = scenario.robot.tables
    raw: dict[str, Any] = {
        "robot": {"name": name, "system_id": system_id, "role": "follower" if follower else "leader",
                  "start_mode": "follower" if follower else "leader", "start_armed": True},
        "devices": {"mnav": urls["mnav"], "mnav_startup": True, "encoder": urls["encoder"], "pwm": urls["pwm"],
                    "pwm_protocol": "maestro", "radio": urls["radio"], "gcs": urls.get("gcs", "")},
        "vehicle": dict(own.get("vehicle", {})),
        "calibration": dict(own.get("calibration", {})),
        "estimator": dict(own.get("estimator", {})),
        "leader": {"trajectory": leader.trajectory, "speed_mps": leader.speed_mps, "radius_m": leader.radius_m,
                   "turn": leader.turn, "start": _plain(leader.start), "waypoints": _plain(leader.waypoints),
                   "amplitude_m": leader.amplitude_m, "period_s": leader.period_s,
                   "stop_decel_mps2": leader.stop_decel_mps2, "gains": _plain(leader.gains)},
        "link": {**own.get("link", {}), "broadcast_rate_hz": broadcast_rate_hz, "signing_key_file": signing_key_file,
                 "tlog_dir": str(tlog_dir) if tlog_dir else ""},
        "loop": {"control_rate_hz": scenario.control_rate_hz},
        # as deploy/robot.toml: no faster than the MNAV's accelerometers (+-2 g) can follow
        "failsafe": {"max_accel_mps2": MAX_ACCEL_MPS2, **own.get("failsafe", {})},
        "recorder": {"enabled": record_dir is not None, "directory": str(record_dir or ""), "flush_interval_s": 1.0},
        "params": {"file": "", "mission_file": ""},
        "commissioning": {**own.get("commissioning", {}), "fragment": ""},
    }
    if follower is not None:
        raw["controller"] = {"name": follower.controller, "formation": follower.formation,
                             "follows_system_id": follows_system_id, "separation_m": follower.separation_m,
                             "bearing_deg": follower.bearing_deg, "leash_m": follower.leash_m,
                             "gains": _plain(follower.gains)}
    for table, values in scenario.robot_overrides.get(name, {}).items():    # the HIL's own, per robot
        raw[table] = {**raw.get(table, {}), **values}
    return raw


TRUTH_SUFFIX = ".truth"        # NAME.truth: the HIL's log of robot NAME's truth (``Fleet.record_truth``)


class Fleet:
    """The robots' devices, radio channel, base-station bridge and configurations, whoever
    runs the runtimes: ``connect(name, kind, device)`` makes a device reachable and returns
    the URL the robot's config names it by (``sim://`` in one process, a pty's slave for
    robot processes)."""

    def __init__(self, scenario: Scenario, system_ids: dict[str, int], connect, *, tag: str,
                 signing_key: bytes | None = None, record_dir: str | Path | None = None,
                 tlog_dir: str | Path | None = None, key_dir: str | Path | None = None,
                 origin: tuple[float, float, float] = robot_config_mod.ORIGIN) -> None:
        self.scenario = scenario
        radio = scenario.radio or RadioSpec()
        self.network = RadioNetwork(radio, np.random.default_rng((scenario.seed, 3)))
        self.bridge = GcsBridge(scenario.gcs.url) if scenario.gcs else None
        prof = gps_profile(scenario.sensors.gps_profile)
        shared = SharedGpsError(prof, np.random.default_rng((scenario.seed, 4)))
        followed = {f.follows for f in scenario.followers}
        follows = {f.name: f.follows for f in scenario.followers}
        broadcast_hz = scenario.robot.broadcast_rate_hz()          # the robots' own setting
        key_file = ""
        if signing_key is not None:
            key_path = Path(key_dir or record_dir or tlog_dir or tempfile.gettempdir()) / f".{tag}-fleet.key"
            key_path.parent.mkdir(parents=True, exist_ok=True)
            key_path.write_text(signing_key.hex() + "\n")
            key_file = str(key_path)
        # the ESC and servo as built: the plant's limits on the shipped calibration (what a
        # robot believes of them is its config's; the difference is a calibration error)
        cal = robot_config_mod.CalibrationTable()
        self.bodies = scenario.bodies()             # each robot's own plant, delay and GPS latency
        self.devices: dict[str, RobotDevices] = {}
        self.configs: dict[str, dict[str, Any]] = {}
        for idx, (name, sysid) in enumerate(system_ids.items()):
            phase_us = 0                             # "shared": every receiver fixes at the same instants
            if scenario.sensors.gps_epochs == "own":     # each receiver at its own phase of the 4 Hz period
                phase_us = int(np.random.default_rng((scenario.seed, 9, idx)).integers(0, GPS_PERIOD_US))
            plant = self.bodies[name].plant
            body = plant.nominal_model()
            dev = self.devices[name] = RobotDevices((scenario.seed, 5, idx), prof, shared, origin,
                                                    body.wheel_radius_m,
                                                    ActuatorMap.for_vehicle(body, cal.drive, cal.steering),
                                                    gps_phase_us=phase_us,
                                                    actuator_errors=scenario.actuators.draw(
                                                        np.random.default_rng((scenario.seed, 10, idx))),
                                                    wheel_slip_per_n_m=plant.wheel_slip_per_n_m(),
                                                    gps_latency_s=self.bodies[name].gps_latency_s)
            urls = {kind: connect(name, kind, device)
                    for kind, device in (("mnav", dev.mnav), ("encoder", dev.encoder), ("pwm", dev.maestro),
                                         ("radio", self.network.port(name)))}
            if self.bridge is not None:
                urls["gcs"] = connect(name, "gcs", self.bridge.port(name))
            self.configs[name] = robot_config(scenario, name, sysid, urls,
                                              follows_system_id=system_ids.get(follows.get(name, "leader"), 1),
                                              broadcast_rate_hz=broadcast_hz if name in followed else 0.0,
                                              signing_key_file=key_file, record_dir=record_dir, tlog_dir=tlog_dir)
            self.configs[name]["robot"]["origin"] = list(origin)

        self._record_dir = record_dir
        self._truth: dict[str, Recorder] = {}

    def record_truth(self, t_us: int, states: dict[str, tuple], local_us: dict[str, int], unix_us: int) -> None:
        """With a record directory: each robot's truth at the plant tick ``t_us``, a ``Truth``
        topic (pose, speed, steering, ``t_us`` as the world's time and what the devices sensed
        of the plant's motion at ``t_us``: after ``sense``) stamped ``local_us``,
        the tick's instant on that robot's clock (the clock its log is on), into
        ``NAME.truth`` beside its log. Its metadata: the world's plant and this robot's ESC
        and servo as they are. A replay of the robot's log is scored against it and rebuilds
        that world (``firmware_py.hil.replay.through_plant``). ``unix_us``: the tick's instant
        on the run's wall clock, the one the robots' logs are on (each truth log's ``log_time``
        from it: truth and estimate on one timeline)."""
        if self._record_dir is None:
            return
        for name, state in states.items():
            x, y, heading, speed, steer = state[:5]
            t = local_us[name]
            felt = self.devices[name].truth
            rec = self._truth.get(name)
            if rec is None:
                body = self.bodies[name]
                world = {"plant": dataclasses.asdict(body.plant), "actuation_delay_s": body.actuation_delay_s,
                         "gps_latency_s": body.gps_latency_s,
                         "actuator_errors": dataclasses.asdict(self.devices[name].actuators.errors)}
                rec = self._truth[name] = Recorder(self._record_dir, f"{name}{TRUTH_SUFFIX}", flush_interval_s=1.0,
                                                   fsync_interval_s=None, t_us=t, unix_us=unix_us,
                                                   metadata={"truth_of": name, "world": world})
            rec.topic(t, Truth(t, x, y, heading, speed, t_us, steer, felt.accel_mps2, felt.yaw_rate_radps,
                               felt.yaw_accel_radps2, state[6] if len(state) > 6 else 0.0))
            rec.poll(t)

    def sense(self, t_us: int, states: dict[str, tuple], rates: dict[str, tuple], lever_m: float) -> None:
        self.network.advance(t_us)
        length = self.scenario.plant.length_m
        for name, dev in self.devices.items():
            dev.sense(t_us, states[name], rates[name], lever_m, length)

    def plant_inputs(self, t_us: int) -> dict[str, tuple[float, float]]:
        out = {}
        for name, dev in self.devices.items():
            cmd = dev.plant_inputs(t_us)
            out[name] = (cmd.tau_drive_n_m, cmd.steer_cmd_rad)
        return out

    def close(self) -> None:
        if self.bridge is not None:
            self.bridge.close()
        for rec in self._truth.values():
            rec.close()
        self._truth.clear()


class OneProcessStack:
    """What the stacks that run in this process share: nothing to start, and a run asked to
    keep to the wall clock sleeps until each tick's deadline."""

    def start(self) -> None:
        return None

    def wait_until(self, wall_deadline_s: float, wall0_s: float) -> None:
        ahead = wall_deadline_s - time.perf_counter()
        if ahead > 0:
            time.sleep(ahead)


class DevicesTime:
    """The time the in-process device emulators take when a robot reads or writes them.

    A robot's ``sim://`` write runs the emulator at once, inside the robot's phase (the PWM
    controller's emulator parses and answers a command within the actuators phase). On the
    robot that work is the device's own processor's; so the runtimes' costs are measured by
    ``robot_ns``, the process's clock less this time: what the robot itself spends."""

    def __init__(self) -> None:
        self.ns = 0

    def robot_ns(self) -> int:
        return time.perf_counter_ns() - self.ns


class TimedDevice:
    """A device whose ``device_input``/``device_output`` time goes to a ``DevicesTime``; every
    other attribute is the device's own. ``now``: the world's clock, to note when the robot
    wrote to the device (``written_us``: the robot's end of the wire)."""

    def __init__(self, device, spent: DevicesTime, now=None) -> None:
        self._device, self._spent, self._now = device, spent, now
        self.written_us: collections.deque[int] = collections.deque(maxlen=1024)
        self.writes = 0

    def device_output(self) -> bytes:
        t0 = time.perf_counter_ns()
        try:
            return self._device.device_output()
        finally:
            self._spent.ns += time.perf_counter_ns() - t0

    def device_input(self, data: bytes) -> None:
        t0 = time.perf_counter_ns()
        if self._now is not None:
            self.written_us.append(self._now())
            self.writes += 1
        try:
            self._device.device_input(data)
        finally:
            self._spent.ns += time.perf_counter_ns() - t0

    @property
    def connected(self) -> bool:        # read by the transport at every call: not through __getattr__
        return getattr(self._device, "connected", True)

    def __getattr__(self, name: str):
        return getattr(self._device, name)


Segments = dict[str, list[tuple[int, float, float]]]   # robot -> [(from t_us, drive torque, steering command)]


def boot_phases(seed: int, names: list[str], period_us: int) -> dict[str, int]:
    """When each robot boots in the world's first control period (world us, from the seed):
    the phase of its loop's deadlines behind the sensors' frames."""
    rng = np.random.default_rng((seed, 14))
    return {name: int(rng.integers(0, period_us)) for name in names}


class Faults:
    """A one-process run's faults: injected (``firmware_py.hil.world.faults``) and watched at
    the robots (``firmware_py.hil.run.fault_report``); ``run``'s ``Faults``."""

    def __init__(self, injector: FaultInjector, watcher: FaultWatcher) -> None:
        self.injector, self.watcher = injector, watcher

    def before_tick(self, t_us: int) -> None:
        self.injector.before_tick(t_us)

    def after_tick(self, t_us: int) -> None:
        self.watcher.after_tick(t_us)

    def report(self) -> list[dict[str, Any]]:
        return self.watcher.report(self.injector.injected())


class FullStack(OneProcessStack):
    """Every runtime in this process on simulated time, each on its own clock (``clocks``),
    its devices as ``sim://`` (a ``firmware_py.hil.run.sim.Stack``). The scenario's faults
    (``firmware_py.hil.world.faults``) act on its devices and radio; ``run``'s inject hook
    gets the stack itself.

    Each robot boots at its own instant of the world's first control period (drawn from the
    seed: ``boot_us``), so its loop's deadlines fall at their own phase between the world's
    sensor frames, as a robot's do. A control period from the world's tick t: the devices
    sense the plants at t (the MNAV's frame, the encoder's edges, the GPS epochs due); then, in
    world-time order, every robot's wakes before t + period (``firmware_py.hil.world.wakes``:
    its deadlines on the world's time, moved by the timing faults): the world's clock and the
    radio set to the wake, the robot's encoder counted up to it (at the speed extrapolated from
    t with the plant's own acceleration, as its edges come as they happen), the Maestro
    advanced to it, and the runtime run once at its local time (``loop.run_due``); the delayed
    PWM bytes reach their Maestros at their due times. Each plant's inputs over the period are
    then piecewise constant (``step``'s segments): they change where its Maestro's pulses
    change (a write, a delivery) and where its servo reads a new pulse (its frames)."""

    segmented = True

    def __init__(self, scenario: Scenario, system_ids: dict[str, int], *,
                 signing_key: bytes | None = None, record_dir: str | Path | None = None,
                 tlog_dir: str | Path | None = None) -> None:
        self.scenario = scenario
        self.clock = SimClock(0)                    # the world's time
        w = scenario.world
        self.clocks: dict[str, RobotClock] = robot_clocks(self.clock, system_ids, scenario.seed,
                                                          w.clock_offset_s, w.clock_drift_ppm)
        self.period_us = int(round(1e6 / scenario.control_rate_hz))
        self.boot_us = boot_phases(scenario.seed, list(system_ids), self.period_us)
        self._sims = SimDevices("hil")
        self._devices_time = DevicesTime()
        self._lever_m = scenario.plant.length_m / 2.0
        self.runtimes: dict[str, Runtime] = {}
        self.robots: dict[str, Robot] = {}          # the robot cores the run started with
        self.wakes: dict[str, LoopWakes] = {}
        self.wires: dict[tuple[str, str], TimedDevice] = {}     # (robot, device kind): the robot's side of it
        self.fleet: Fleet | None = None
        self.network: RadioNetwork | None = None
        self.faults: Faults | None = None
        self._motion: dict[str, tuple[int, float, float]] = {}   # each plant at the last tick: t, v, dv/dt
        try:
            self.fleet = Fleet(scenario, system_ids, self._register, tag=self._sims.tag, signing_key=signing_key,
                               record_dir=record_dir, tlog_dir=tlog_dir)
            self.network = self.fleet.network
            for name, raw in self.fleet.configs.items():
                cfg = robot_config_mod.at_start(raw, f"<hil {name}>")
                clock = self.clocks[name]
                self.fleet.devices[name].encoder.reader_clock = clock
                runtime = Runtime(cfg, clock, self._wall_us,
                                  recorder_metadata={"scenario": scenario.name, "hil": True},
                                  cost_ns=self._devices_time.robot_ns, t0_us=clock.local_us(self.boot_us[name]))
                self.runtimes[name] = runtime
                self.wakes[name] = LoopWakes(runtime.loop, clock, self.period_us)
            self.robots = {name: runtime.robot for name, runtime in self.runtimes.items()}
            if scenario.faults:
                self.faults = Faults(FaultInjector(scenario, self), FaultWatcher(scenario, self))
        except BaseException:
            self.close()
            raise

    def _register(self, name: str, kind: str, device) -> str:
        timed = TimedDevice(device, self._devices_time, self.clock.now_us if kind == "pwm" else None)
        self.wires[name, kind] = timed
        return self._sims.add(f"{name}-{kind}", timed)

    def _wall_us(self) -> int:
        return SIM_EPOCH_UNIX_US + self.clock.now_us()

    def wait_until(self, wall_deadline_s: float, wall0_s: float) -> None:
        """Never waits: this stack runs on simulated time only (in real time the robots are
        processes, ``firmware_py.hil.run.processes``)."""
        return None

    def prepare(self, tick: Tick) -> FullStack:
        """The world's clock at the tick, for what ``run``'s inject hook does to the fleet."""
        self.clock.set_us(tick.t_us)
        return self

    def step(self, tick: Tick) -> Segments:
        """One control period from the world's tick: the devices sense, every robot runs at
        its wakes in the period; each plant's inputs over the period (see the class)."""
        t_us, end_us = tick.t_us, tick.t_us + self.period_us
        self.clock.set_us(t_us)
        fleet, devices = self.fleet, self.fleet.devices
        fleet.sense(t_us, tick.states, tick.rates, self._lever_m)
        fleet.record_truth(t_us, tick.states, {n: c.local_us(t_us) for n, c in self.clocks.items()},
                           SIM_EPOCH_UNIX_US + t_us)
        self._motion = {n: (t_us, tick.states[n][3], tick.rates[n][3]) for n in tick.states}
        faults = None if self.faults is None else self.faults.injector
        if faults is not None:
            faults.after_sense(t_us)
        segments: Segments = {}
        for name, dev in devices.items():
            cmd = dev.plant_inputs(t_us)
            segments[name] = [(t_us, cmd.tau_drive_n_m, cmd.steer_cmd_rad)]
        order = {name: i for i, name in enumerate(self.runtimes)}
        while True:
            # the next event before the period's end: a wake, a delayed PWM delivery, a servo frame
            best = None
            for name, wakes in self.wakes.items():
                if wakes.pending_us < end_us and (best is None or (wakes.pending_us, 2, order[name]) < best[:3]):
                    best = (wakes.pending_us, 2, order[name], name)
            for name, due in (faults.deliveries() if faults is not None else ()):
                if due < end_us and (best is None or (due, 0, order[name]) < best[:3]):
                    best = (due, 0, order[name], name)
            for name, dev in devices.items():
                frame = dev.actuators.next_frame_us
                if frame is not None and t_us < frame < end_us and (best is None or (frame, 1, order[name]) < best[:3]):
                    best = (frame, 1, order[name], name)
            if best is None:
                break
            at_us, kind, _, name = best
            at_us = max(at_us, t_us)                  # a wake due before the tick (a runtime started late) runs now
            dev = devices[name]
            if kind == 0:
                faults.deliver(name, at_us)
            elif kind == 2:
                wakes = self.wakes[name]
                loop = self.runtimes[name].loop
                if wakes.loop is not loop:                # a runtime started anew (a restart): its own deadlines
                    wakes.loop = loop
                    wakes.plan()
                    continue
                self._edges_until(name, at_us)
                self.clock.set_us(at_us)
                self.network.advance(at_us)
                dev.maestro.advance_to(at_us)
                loop.run_due(wakes.wake())
                wakes.plan()
                if wakes.pending_us <= at_us:             # a loop that does not move on (a dead runtime)
                    wakes.pending_us = end_us
            cmd = dev.plant_inputs(at_us)
            seg = segments[name]
            if (cmd.tau_drive_n_m, cmd.steer_cmd_rad) != seg[-1][1:]:
                if seg[-1][0] == at_us:
                    seg[-1] = (at_us, cmd.tau_drive_n_m, cmd.steer_cmd_rad)
                else:
                    seg.append((at_us, cmd.tau_drive_n_m, cmd.steer_cmd_rad))
        return segments

    def _edges_until(self, name: str, t_us: int) -> None:
        """A wheel encoder reports its edges as they happen, not at the plant's ticks: before a
        wake, the robot's encoder counts up to it at the speed extrapolated from the last tick
        (the plant's own acceleration), as the real-time stack's encoders do."""
        t0_us, v, a = self._motion[name]
        if t_us > t0_us:
            self.fleet.devices[name].encoder.update(t_us, v + a * (t_us - t0_us) * 1e-6)

    def estimates(self) -> dict[str, Any]:
        return {name: runtime.nav.estimate() if runtime.nav.ready else None for name, runtime in self.runtimes.items()}

    def finals(self) -> tuple[dict[str, dict[str, Any]], dict[str, int]]:
        finals = {name: results.robot_final(robot) for name, robot in self.robots.items()}
        for name, runtime in self.runtimes.items():
            finals[name]["runtime"] = runtime.summary()
        return finals, {name: robot.nonfinite for name, robot in self.robots.items()}

    def report(self, run: results.SimRun) -> dict[str, Any]:
        out: dict[str, Any] = {"robot_clocks": clocks_report(self.clocks),
                               "robot_boot_us": dict(self.boot_us)}
        if self.faults is not None:
            out["faults"] = self.faults.report()
        return out

    def close(self) -> None:
        for runtime in self.runtimes.values():
            runtime.close()
        self._sims.close()
        if self.fleet is not None:
            self.fleet.close()
