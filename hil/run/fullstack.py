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

Per control tick: the devices emit what they send at t (the MNAV packet, the encoder's
records), every runtime runs its tasks due by its own clock at t (leader first, so its
broadcast is on the air for the followers at zero latency), and the Maestro emulators turn
the PWM bytes written into the plant's inputs for the next control period. A runtime whose
clock has passed two deadlines of a task since the last tick (a fast clock, now and then)
runs the earlier one at its deadline and then the rest at its time now: it ticks as often as
its clock says, never skipping a period the world's tick granularity hid from it.
"""

from __future__ import annotations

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
from firmware_py.hil.world.faults import FaultInjector
from firmware_py.hil.world.gcs import GcsBridge
from firmware_py.hil.world.gps_error import SharedGpsError, profile as gps_profile
from firmware_py.hil.world.radio import RadioNetwork, RadioSpec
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
        "loop": {"control_rate_hz": scenario.control_rate_hz, "sensor_rate_hz": scenario.control_rate_hz},
        # as deploy/robot.toml: no faster than the MNAV's accelerometers (+-2 g) can follow
        "failsafe": {"max_accel_mps2": MAX_ACCEL_MPS2, **own.get("failsafe", {})},
        "recorder": {"enabled": record_dir is not None, "directory": str(record_dir or ""), "flush_interval_s": 1.0},
        "params": {"file": ""},
    }
    if follower is not None:
        raw["controller"] = {"name": follower.controller, "formation": follower.formation,
                             "follows_system_id": follows_system_id, "separation_m": follower.separation_m,
                             "bearing_deg": follower.bearing_deg, "leash_m": follower.leash_m,
                             "gains": _plain(follower.gains)}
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
        body = scenario.plant.nominal_model()
        self.devices: dict[str, RobotDevices] = {}
        self.configs: dict[str, dict[str, Any]] = {}
        for idx, (name, sysid) in enumerate(system_ids.items()):
            phase_us = 0                             # "shared": every receiver fixes at the same instants
            if scenario.sensors.gps_epochs == "own":     # each receiver at its own phase of the 4 Hz period
                phase_us = int(np.random.default_rng((scenario.seed, 9, idx)).integers(0, GPS_PERIOD_US))
            dev = self.devices[name] = RobotDevices((scenario.seed, 5, idx), prof, shared, origin,
                                                    body.wheel_radius_m,
                                                    ActuatorMap.for_vehicle(body, cal.drive, cal.steering),
                                                    gps_phase_us=phase_us,
                                                    actuator_errors=scenario.actuators.draw(
                                                        np.random.default_rng((scenario.seed, 10, idx))),
                                                    wheel_slip_per_n_m=scenario.plant.wheel_slip_per_n_m())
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

    def record_truth(self, t_us: int, states: dict[str, tuple], local_us: dict[str, int]) -> None:
        """With a record directory: each robot's truth at the plant tick ``t_us``, a ``Truth``
        topic (pose, speed, steering, ``t_us`` as the world's time and what the devices sensed
        of the plant's motion at ``t_us``: after ``sense``) stamped ``local_us``,
        the tick's instant on that robot's clock (the clock its log is on), into
        ``NAME.truth`` beside its log. Its metadata: the world's plant and this robot's ESC
        and servo as they are. A replay of the robot's log is scored against it and rebuilds
        that world (``firmware_py.hil.replay.through_plant``)."""
        if self._record_dir is None:
            return
        for name, state in states.items():
            x, y, heading, speed, steer = state[:5]
            t = local_us[name]
            felt = self.devices[name].truth
            rec = self._truth.get(name)
            if rec is None:
                world = {"plant": dataclasses.asdict(self.scenario.plant),
                         "actuator_errors": dataclasses.asdict(self.devices[name].actuators.errors)}
                rec = self._truth[name] = Recorder(self._record_dir, f"{name}{TRUTH_SUFFIX}", flush_interval_s=1.0,
                                                   fsync_interval_s=None, t_us=t,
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
    other attribute is the device's own."""

    def __init__(self, device, spent: DevicesTime) -> None:
        self._device, self._spent = device, spent

    def device_output(self) -> bytes:
        t0 = time.perf_counter_ns()
        try:
            return self._device.device_output()
        finally:
            self._spent.ns += time.perf_counter_ns() - t0

    def device_input(self, data: bytes) -> None:
        t0 = time.perf_counter_ns()
        try:
            self._device.device_input(data)
        finally:
            self._spent.ns += time.perf_counter_ns() - t0

    @property
    def connected(self) -> bool:        # read by the transport at every call: not through __getattr__
        return getattr(self._device, "connected", True)

    def __getattr__(self, name: str):
        return getattr(self._device, name)


def run_due_local(loop, local_us: int) -> None:
    """Run ``loop``'s tasks due by ``local_us`` (its robot's clock now). A task with more than
    one deadline passed runs first at its earliest (nothing else due later runs before it),
    so that every deadline is run once; the last run is at ``local_us``. A loop that does not
    move on past the deadline it was run at (a stopped robot) is left there."""
    while True:
        due = [(loop.deadline_us(t), loop.period_us[t.name]) for t in loop.tasks if loop.deadline_us(t) <= local_us]
        if not due:
            return
        if all(deadline + period > local_us for deadline, period in due):
            loop.run_due(local_us)
            return
        earliest = min(deadline for deadline, _ in due)
        if loop.run_due(earliest) <= earliest:
            return


class FullStack(OneProcessStack):
    """Every runtime in this process on simulated time, each on its own clock (``clocks``),
    its devices as ``sim://`` (a ``firmware_py.hil.run.sim.Stack``). The scenario's faults
    (``firmware_py.hil.world.faults``) act on its devices and radio; ``run``'s inject hook
    gets the stack itself.

    With a timing fault (``loop_stall``, ``tick_jitter``, ``sensor_latency``,
    ``actuation_delay``) the world also acts between the ticks: the plants read their inputs
    at every plant step (``plant_reads``), and before each read -- and before each tick's
    sensing, for what falls just before it -- the stack runs, in world-time order, the late
    wakes of the robots whose loop a fault times (the world's clock and the radio's set to the
    wake; the runtime called once, ``loop.run_due`` at its local time) and hands the Maestros
    the delayed PWM bytes due. Such a robot's loop runs at the ticks as without faults
    whenever its wake is not late. Without a timing fault every runtime runs at the ticks
    only (``run_due_local``)."""

    plant_reads = 1

    def __init__(self, scenario: Scenario, system_ids: dict[str, int], *,
                 signing_key: bytes | None = None, record_dir: str | Path | None = None,
                 tlog_dir: str | Path | None = None) -> None:
        self.scenario = scenario
        self.clock = SimClock(0)                    # the world's time
        w = scenario.world
        self.clocks: dict[str, RobotClock] = robot_clocks(self.clock, system_ids, scenario.seed,
                                                          w.clock_offset_s, w.clock_drift_ppm)
        self._sims = SimDevices("hil")
        self._devices_time = DevicesTime()
        self._lever_m = scenario.plant.length_m / 2.0
        self.runtimes: dict[str, Runtime] = {}
        self.robots: dict[str, Robot] = {}          # the robot cores the run started with
        self.fleet: Fleet | None = None
        self.network: RadioNetwork | None = None
        self.faults: FaultInjector | None = None
        self._timed = False                         # a timing fault: the world acts between the ticks
        self._motion: dict[str, tuple[int, float, float]] = {}   # each plant at the last tick: t, v, dv/dt
        try:
            self.fleet = Fleet(scenario, system_ids, self._register, tag=self._sims.tag, signing_key=signing_key,
                               record_dir=record_dir, tlog_dir=tlog_dir)
            self.network = self.fleet.network
            for name, raw in self.fleet.configs.items():
                cfg = robot_config_mod.from_dict(raw, f"<hil {name}>")
                self.fleet.devices[name].encoder.reader_clock = self.clocks[name]
                runtime = Runtime(cfg, self.clocks[name], self._wall_us,
                                  recorder_metadata={"scenario": scenario.name, "hil": True},
                                  cost_ns=self._devices_time.robot_ns)
                self.runtimes[name] = runtime
            self.robots = {name: runtime.robot for name, runtime in self.runtimes.items()}
            if scenario.faults:
                self.faults = FaultInjector(scenario, self)
            self._timed = self.faults is not None and self.faults.timing
            if self._timed:
                self.plant_reads = int(round(1.0 / (scenario.control_rate_hz * scenario.plant_step_s)))
        except BaseException:
            self.close()
            raise

    def _register(self, name: str, kind: str, device) -> str:
        return self._sims.add(f"{name}-{kind}", TimedDevice(device, self._devices_time))

    def _wall_us(self) -> int:
        return SIM_EPOCH_UNIX_US + self.clock.now_us()

    def wait_until(self, wall_deadline_s: float, wall0_s: float) -> None:
        """Never waits: this stack runs on simulated time only (in real time the robots are
        processes, ``firmware_py.hil.run.processes``)."""
        return None

    def prepare(self, tick: Tick) -> FullStack:
        return self

    def step(self, tick: Tick) -> dict[str, tuple[float, float]]:
        """One control period's start: the devices sense, every runtime runs its due tasks;
        the plants' inputs."""
        t_us = tick.t_us
        if self._timed:
            self._between_ticks(t_us, inclusive=False)
        self.clock.set_us(t_us)
        self.fleet.sense(t_us, tick.states, tick.rates, self._lever_m)
        self.fleet.record_truth(t_us, tick.states, {n: c.local_us(t_us) for n, c in self.clocks.items()})
        if not self._timed:
            for name, runtime in self.runtimes.items():
                run_due_local(runtime.loop, self.clocks[name].now_us())
            return self.fleet.plant_inputs(t_us)
        self._motion = {n: (t_us, tick.states[n][3], tick.rates[n][3]) for n in tick.states}
        self.faults.after_sense(t_us)
        self._between_ticks(t_us, inclusive=True)
        loops = self.faults.loops
        for name, runtime in self.runtimes.items():
            timing = loops.get(name)
            if timing is None:
                run_due_local(runtime.loop, self.clocks[name].now_us())
            elif timing.schedule(t_us):
                run_due_local(runtime.loop, self.clocks[name].now_us())
                timing.plan()
        return self.fleet.plant_inputs(t_us)

    def plant_inputs(self, t_us: int) -> dict[str, tuple[float, float]]:
        if self._timed:
            self._between_ticks(t_us, inclusive=True)
        return self.fleet.plant_inputs(t_us)

    def _between_ticks(self, t_us: int, inclusive: bool) -> None:
        """Run the late wakes due before ``t_us`` (``inclusive``: or at it) in world-time order
        (robots in fleet order at the same instant), each after the delayed PWM bytes due by
        then; then the PWM bytes due by ``t_us``."""
        faults = self.faults
        order = list(self.runtimes)
        while True:
            due = [(timing.pending_us, order.index(name), name) for name, timing in faults.loops.items()
                   if timing.pending_us is not None
                   and (timing.pending_us < t_us or (inclusive and timing.pending_us == t_us))]
            if not due:
                break
            wake_us, _, name = min(due)
            faults.deliver(wake_us)
            self._edges_until(name, wake_us)
            self.clock.set_us(wake_us)
            self.network.advance(wake_us)
            timing = faults.loops[name]
            self.runtimes[name].loop.run_due(timing.wake())
            timing.plan()
        faults.deliver(t_us)

    def _edges_until(self, name: str, t_us: int) -> None:
        """A wheel encoder reports its edges as they happen, not at the plant's ticks: before a
        late wake, the robot's encoder counts up to the wake at the speed extrapolated from the
        last tick (the plant's own acceleration), as the real-time stack's encoders do."""
        if name not in self._motion:
            return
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
        out: dict[str, Any] = {"robot_clocks": clocks_report(self.clocks)}
        if self.faults is not None:
            out["faults"] = self.faults.report()
        return out

    def close(self) -> None:
        for runtime in self.runtimes.values():
            runtime.close()
        self._sims.close()
        if self.fleet is not None:
            self.fleet.close()
