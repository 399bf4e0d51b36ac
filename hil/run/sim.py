"""The scenario runner: a leader and N followers, each a simulated plant driven by its own
robot runtime (``firmware_py.onboard.robot.Robot``: parameters, modes, controller, leader link,
telemetry).

``run`` is one loop over the control ticks (default 50 Hz) whatever runs the robots (a
``Stack``): at each tick it hands the stack the true plant states, lets it run the robots,
and integrates each plant over the control period with the commands the stack returns held
(RK4 at ``plant_step_s``; ``[plant] actuation_delay_s`` holds them back whole ticks). It
applies the scenario's faults around the stack's step, records every follower's formation
and, with emulated sensors, every robot's navigation errors, and stops the run when a plant
runs away. ``realtime`` paces the ticks to the wall clock, so that MAVProxy or
QGroundControl can watch and tune a run. The stacks:

- truth mode (``TruthStack``): the robot cores in this process observe their own true
  states and broadcast them (MAVLink over ``firmware_py.hil.world.radio``'s channel when the
  scenario has a ``[radio]`` table; otherwise the followed robot's state is handed over
  directly, the thesis's ideal link), read their ports, compute their guarded commands (a
  non-finite command is replaced by a safe stop and counted) and report to the base station
  (``[gcs]``). The scenario's ``noise_fraction`` is the thesis's robustness test (section
  5.4), truth mode only: Gaussian noise of that fraction of each neural-network input's
  magnitude, drawn from the scenario seed.
- full-stack HIL (``[sensors] mode = "emulated"``, ``firmware_py.hil.run.fullstack.FullStack``):
  each robot's whole runtime (``firmware_py.onboard.runtime``: drivers, navigation filter,
  robot core, actuator map, recorder) runs in this process against the device emulators at
  the bytes, on a simulated clock.
- full-stack HIL in real time (``--realtime``, ``firmware_py.hil.run.processes.ProcessStack``):
  each robot's runtime is its own OS process, over pseudo-terminals.

The result is ``firmware_py.hil.run.results``'s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from firmware_py.controllers import trajectories
from firmware_py.controllers.api import FollowerParams
from firmware_py.controllers.geometry import desired_pose, formation_errors, rear_point
from firmware_py.kernel.angles import wrap_angle
from firmware_py.estimator import leader_predictor
from firmware_py.drivers.radio.tlog import TLOG_SUFFIXES, TlogWriter
from firmware_py.kernel.messages import FormationSetpoint, LeaderState, VehicleState
from firmware_py.onboard.robot import Robot, RobotSpec
from firmware_py.hil.world import plant as plant_model
from firmware_py.hil.world.gcs import GcsBridge
from firmware_py.hil.world.radio import RadioNetwork
from firmware_py.hil.run import results
from firmware_py.hil.run.fullstack import SIM_EPOCH_UNIX_US, FullStack, OneProcessStack
from firmware_py.hil.run.results import FollowerTrace, SimRun
from firmware_py.hil.scenario import Scenario, ScenarioError

RUNAWAY_SPEED_MPS = 50.0   # a 7 kg robot this fast means the simulated plant has run away
RUNAWAY_YAW_RATE_RADPS = 20.0   # ... or spinning this fast (the single-track plant's yaw rate state)

Commands = dict[str, tuple[float, float]]     # robot -> plant inputs (drive torque N m, steering command rad)


def _state(t_us: int, s: plant_model.State, p: plant_model.PlantParams) -> VehicleState:
    return VehicleState(t_us, s[0], s[1], s[2], s[3], s[4], plant_model.yaw_rate(s, p))


def initial_states(scenario: Scenario, traj: trajectories.Trajectory) -> dict[str, plant_model.State]:
    """Leader on its reference at t = 0; each follower at its desired pose plus its initial error,
    moving with the rigid formation (the scenario's ``start_states`` where the HIL set them)."""
    if scenario.start_states is not None:
        return {n: tuple(scenario.start_states[n]) for n in scenario.robot_names()}
    p = scenario.plant
    length, d = p.length_m, 0.5 * p.length_m
    ref = traj.reference(0.0)
    th0 = ref.heading_rad
    phi0 = max(-p.steer_limit_rad, min(p.steer_limit_rad, math.atan(length * ref.curvature_1pm)))
    states = {"leader": plant_model.start_state(ref.x_m + d * math.cos(th0), ref.y_m + d * math.sin(th0), th0,
                                                ref.speed_mps, phi0, p)}
    for f in scenario.followers:
        xl, yl, thl, vl, phil = states[f.follows][:5]
        wl = vl * math.tan(phil) / length
        xd, yd, thd = desired_pose(xl, yl, thl, f.separation_m, math.radians(f.bearing_deg), d)
        e = f.initial_error
        c, s = math.cos(thd), math.sin(thd)
        x, y = xd + c * e.along_m - s * e.across_m, yd + s * e.along_m + c * e.across_m
        th = wrap_angle(thd + e.heading_rad)
        # rigid-formation velocity of this robot's rear axle, along its heading
        bx, by = rear_point(xl, yl, thl, d)
        rx, ry = rear_point(x, y, th, d)
        vx = vl * math.cos(thl) - wl * (ry - by)
        vy = vl * math.sin(thl) + wl * (rx - bx)
        v = vx * math.cos(th) + vy * math.sin(th)
        phi = math.atan(length * wl / v) if abs(v) > 0.1 else 0.0
        states[f.name] = plant_model.start_state(x, y, th, v, max(-p.steer_limit_rad, min(p.steer_limit_rad, phi)), p)
    return states


def build_trajectory(scenario: Scenario) -> trajectories.Trajectory:
    return scenario.leader.build(scenario.plant.length_m)


def follower_params(scenario: Scenario, follower) -> FollowerParams:
    """What a follower's controller is given: the nominal model, its gains and formation."""
    return FollowerParams.configured(scenario.controller_model(), follower.gains, follower.formation,
                                     scenario.sensors.noise_fraction, nominal_dt_s=1.0 / scenario.control_rate_hz)


def system_ids(scenario: Scenario) -> dict[str, int]:
    """The leader is system 1, the followers 2, 3, ... in file order."""
    return {name: i + 1 for i, name in enumerate(["leader"] + [f.name for f in scenario.followers])}


def fleet_key(scenario: Scenario) -> bytes | None:
    """The fleet's signing key with ``[radio] signing`` (drawn from the seed: HIL only)."""
    if scenario.radio is None or not scenario.radio.signing:
        return None
    return np.random.default_rng((scenario.seed, 6)).bytes(32)


def robot_specs(scenario: Scenario, traj: trajectories.Trajectory) -> list[RobotSpec]:
    """Each robot's runtime configuration, from the scenario."""
    model = scenario.controller_model()
    ids = system_ids(scenario)
    common = dict(model=model, steer_rate_limit_radps=scenario.robot.vehicle.steer_rate_limit_radps,
                  control_rate_hz=scenario.control_rate_hz, signing_key=fleet_key(scenario),
                  predictor=leader_predictor.PredictorConfig(model.length_m, synchronised_clocks=True))  # one sim clock
    noisy = scenario.sensors.noise_fraction > 0.0 and scenario.sensors.mode == "truth"   # the thesis's test
    followed = {f.follows for f in scenario.followers}
    rate = {name: (scenario.robot.broadcast_rate_hz() if scenario.radio and name in followed else 0.0) for name in ids}
    specs = [RobotSpec("leader", 1, "leader", trajectory=traj, route_spec=scenario.leader, leader_gains=scenario.leader.gains,
                       leader_rate_hz=rate["leader"], **common)]
    for i, f in enumerate(scenario.followers):
        specs.append(RobotSpec(
            f.name, ids[f.name], "follower", controller=f.controller, gains=f.gains, formation=f.formation,
            setpoint=FormationSetpoint.from_degrees(f.separation_m, f.bearing_deg), leash_m=f.leash_m,
            follows_system_id=ids[f.follows], input_noise_fraction=scenario.sensors.noise_fraction, memory_seed=(scenario.seed, 1, i),
            noise_seed=(scenario.seed, 2, i) if noisy else None, leader_rate_hz=rate[f.name], **common))
    return specs



@dataclass(frozen=True)
class Tick:
    """The world at the start of a control tick, as ``run`` hands it to the stack."""

    t_us: int
    unix_us: int                                  # the run's wall clock (simulated unless in real time)
    states: dict[str, plant_model.State]          # each plant's true state
    rates: dict[str, plant_model.State]           # its derivative under the inputs it holds
    sampled: dict[str, VehicleState]              # the true states as the robots' messages


class Faults(Protocol):
    """A run's scheduled faults, applied around each tick's step."""

    def before_tick(self, t_us: int) -> None:
        """Apply what is due at ``t_us``, before the robots run."""

    def after_tick(self, t_us: int) -> None:
        """Watch what the robots made of it."""


class Stack(Protocol):
    """What runs a scenario's robots, for ``run``'s loop. Per tick: ``prepare``, then ``run``'s
    ``inject`` hook and the faults' ``before_tick``, then ``step``, whose commands the plants
    hold over the control period. With ``plant_reads`` > 1 the plants re-read their inputs
    (``plant_inputs``) that many times per period, at the wall clock (``wait_until``). A
    ``segmented`` stack (the one-process full stack) gives instead, per plant, its inputs over
    the whole period: ``[(from t_us, tau, u), ...]``, the first from the tick."""

    robots: dict[str, Robot]          # the robot cores in this process (their internals, the link report)
    network: RadioNetwork | None      # the robots' radio channel, if they have one
    faults: Faults | None             # the scenario's faults as this stack injects them
    plant_reads: int                  # reads of the plants' inputs per control period

    def start(self) -> None:
        """Ready for the first tick (robot processes: once every one has reported READY)."""

    def wait_until(self, wall_deadline_s: float, wall0_s: float) -> None:
        """In real time: return at ``wall_deadline_s`` (``time.perf_counter``; the run's
        first tick was at ``wall0_s``)."""

    def prepare(self, tick: Tick) -> Any:
        """The robots' part of the tick before bytes from outside the fleet reach them; what
        ``run``'s ``inject`` hook is handed (None: nothing to inject into)."""

    def step(self, tick: Tick) -> Commands:
        """Run the robots at the tick; each plant's inputs from now on."""

    def plant_inputs(self, t_us: int) -> Commands:
        """Each plant's inputs at ``t_us``, within the control period."""

    def estimates(self) -> dict[str, Any] | None:
        """Each robot's navigation estimate (None before its filter is ready); None: the
        robots observe the truth."""

    def finals(self) -> tuple[dict[str, dict[str, Any]], dict[str, int]]:
        """After ``close``: each robot's final state (the result's ``robots``) and its count
        of non-finite commands."""

    def report(self, run: SimRun) -> dict[str, Any]:
        """After ``close``: what the stack adds to the run's result (its faults' outcomes)."""

    def close(self) -> None:
        """Stop every robot and release the devices."""


class TruthStack(OneProcessStack):
    """The robot cores in this process, on the true states (truth mode): see the module
    docstring."""

    plant_reads = 1
    faults = None

    def __init__(self, scenario: Scenario, traj: trajectories.Trajectory, tlog_dir: str | Path | None = None) -> None:
        self.network = RadioNetwork(scenario.radio, np.random.default_rng((scenario.seed, 3))) if scenario.radio else None
        self._bridge = GcsBridge(scenario.gcs.url) if scenario.gcs else None
        self._follows = {f.name: f.follows for f in scenario.followers}
        self._commands: Commands = {}
        self.robots: dict[str, Robot] = {}
        for spec in robot_specs(scenario, traj):
            ports = {}
            if self.network is not None:
                ports["radio"] = self.network.port(spec.name)
            if self._bridge is not None:
                ports["gcs"] = self._bridge.port(spec.name)
            tlogs = {port: TlogWriter(Path(tlog_dir) / f"{spec.name}{TLOG_SUFFIXES[port]}")
                     for port in ports} if tlog_dir is not None else {}
            self.robots[spec.name] = Robot(spec, ports, tlogs)


    def prepare(self, tick: Tick) -> RadioNetwork | None:
        """Each robot observes its true state and (on the radio) broadcasts it; without a
        radio each follower is handed the followed robot's state (the ideal link)."""
        for n, robot in self.robots.items():
            robot.observe(tick.sampled[n])
            if self.network is None and n in self._follows:
                robot.hear_direct(LeaderState.from_vehicle(tick.sampled[self._follows[n]]))
        if self.network is None:
            return None
        self.network.advance(tick.t_us)
        for robot in self.robots.values():
            robot.broadcast(tick.t_us, tick.unix_us)
        return self.network

    def step(self, tick: Tick) -> Commands:
        """Each robot reads its ports, computes its guarded command and reports to the base station."""
        for robot in self.robots.values():
            robot.receive(tick.t_us, tick.unix_us)
        drives = {n: robot.control(tick.t_us) for n, robot in self.robots.items()}
        for robot in self.robots.values():
            robot.report(tick.t_us, tick.unix_us)
        self._commands = {n: (c.tau_drive_n_m, c.steer_cmd_rad) for n, c in drives.items()}
        return self._commands

    def plant_inputs(self, t_us: int) -> Commands:
        return self._commands

    def estimates(self) -> None:
        return None

    def finals(self) -> tuple[dict[str, dict[str, Any]], dict[str, int]]:
        return ({n: results.robot_final(r) for n, r in self.robots.items()},
                {n: r.nonfinite for n, r in self.robots.items()})

    def report(self, run: SimRun) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        for robot in self.robots.values():
            robot.close()
        if self._bridge is not None:
            self._bridge.close()


def make_stack(scenario: Scenario, traj: trajectories.Trajectory, *,
               realtime: bool = False, tlog_dir: str | Path | None = None, record_dir: str | Path | None = None,
               run_dir: str | Path | None = None, launch: Mapping[str, Sequence[str]] | None = None) -> Stack:
    """What runs the scenario's robots: the truth stack, or with emulated sensors every
    robot's runtime, in this process or (``realtime``) a process each (see ``run``). The
    robots' own clocks (``[world]`` clock keys) are refused where they do not act."""
    clock_keys = scenario.world.clock_keys()
    if clock_keys and scenario.sensors.mode != "emulated":
        raise ScenarioError(f"{scenario.source} [world] {', '.join(clock_keys)}: the robots' own clocks act only "
                            f"in full-stack runs ([sensors] mode = \"emulated\"), not in truth mode")
    if scenario.sensors.mode != "emulated":
        return TruthStack(scenario, traj, tlog_dir=tlog_dir)
    if realtime:
        from firmware_py.hil.run.processes import ProcessStack
        return ProcessStack(scenario, system_ids(scenario), run_dir, signing_key=fleet_key(scenario),
                            record_dir=record_dir, tlog_dir=tlog_dir, launch=launch)
    if launch:
        raise ValueError("launch: a robot's process is started only in real time (realtime=True)")
    return FullStack(scenario, system_ids(scenario),
                     signing_key=fleet_key(scenario), record_dir=record_dir, tlog_dir=tlog_dir)


def run(scenario: Scenario, progress: bool = False, realtime: bool = False, tlog_dir: str | Path | None = None,
        inject: Callable[[int, Any], None] | None = None, record_dir: str | Path | None = None,
        run_dir: str | Path | None = None, launch: Mapping[str, Sequence[str]] | None = None,
        live: Any = None, until: Callable[[Any], bool] | None = None) -> SimRun:
    """Run the scenario. ``realtime`` paces the ticks to the wall clock (for a live base
    station); ``tlog_dir`` gets each robot's telemetry log; ``inject(t_us, target)`` is called
    every tick before the robots read their radios: in truth mode with the radio channel
    (tests put spoofed frames on the air; not called without a ``[radio]``), in a full-stack
    run with the stack, whose ``network``, ``fleet.devices`` and ``runtimes`` it may touch.
    ``record_dir`` gets each robot's recorder log (full-stack runs only). A full-stack run in
    ``realtime`` runs each robot as its own process (``firmware_py.hil.run.processes``; its
    configs, logs and summaries in ``run_dir``, default a fresh temporary directory; ``launch``:
    a command each named robot's process is started through, its command line appended, e.g.
    one that puts it in a cgroup: ``hil/studies/small_board.py``). ``live``: a
    ``firmware_py.hil.run.live.LiveView`` given every tick's poses and formation errors (it paces
    the run). ``until(stack)``: asked every second of the run; True ends it there. A scenario
    with a ``[commissioning]`` table has its fleet commissioned first
    (``firmware_py.hil.run.commission.once``: once per world in a process), its robots then
    loading what they found; the reports' summary is the result's ``commissioning``."""
    commissioned = None
    if scenario.commissioning is not None:
        from firmware_py.hil.run import commission
        scenario, commissioned = commission.once(scenario, progress)
    p = scenario.plant
    d = p.length_m / 2.0
    dt_c = 1.0 / scenario.control_rate_hz
    substeps = int(round(dt_c / scenario.plant_step_s))
    n_ticks = int(round(scenario.duration_s * scenario.control_rate_hz))
    traj = build_trajectory(scenario)
    states = initial_states(scenario, traj)
    names = list(states)
    bodies = scenario.bodies()                    # each robot's own plant and delays ([fleet])
    plants = {n: bodies[n].plant for n in names}
    delay_us = {n: int(round(bodies[n].actuation_delay_s * 1e6)) for n in names}
    stack = make_stack(scenario, traj, realtime=realtime, tlog_dir=tlog_dir, record_dir=record_dir,
                       run_dir=run_dir, launch=launch)
    faults = stack.faults
    traces = [FollowerTrace(f.name, f.controller, f.formation, f.follows,
                            FormationSetpoint.from_degrees(f.separation_m, f.bearing_deg)) for f in scenario.followers]
    estimation: dict[str, dict[str, list[float]]] = {}
    positions: dict[str, list[tuple[float, float, float]]] = {n: [] for n in names}
    tick_ns = np.empty(n_ticks, dtype=np.int64)
    t_axis = np.arange(n_ticks) * dt_c

    last_cmd = {n: (0.0, states[n][4]) for n in names}
    segmented = getattr(stack, "segmented", False)      # step gives each plant's inputs over the period
    reads = 1 if segmented or substeps % stack.plant_reads else stack.plant_reads
    period_us = int(round(dt_c * 1e6))
    read_us = period_us // reads
    step_us = int(round(scenario.plant_step_s * 1e6))
    # each plant's inputs as its robot's hardware gives them, acting its actuation delay later
    inputs = {n: plant_model.DelayedInputs(*last_cmd[n], delay_us[n]) for n in names}

    def advance(n: str, state: plant_model.State, a_us: int, b_us: int) -> plant_model.State:
        """Robot ``n``'s plant from ``a_us`` to ``b_us``, each input from the first plant step
        that begins at or after it acts."""
        for start, end, tau, u in inputs[n].pieces(a_us, b_us, step_us):
            state = plant_model.integrate(state, tau, u, plants[n], scenario.plant_step_s, (end - start) // step_us)
        return state
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_ticks, unit="tick", desc=scenario.name, mininterval=0.5, leave=False)

    aborted: dict[str, Any] | None = None
    try:
        stack.start()
        wall0 = time.perf_counter()
        unix0_us = time.time_ns() // 1000 if realtime else SIM_EPOCH_UNIX_US
        for k in range(n_ticks):
            t_s = k * dt_c
            t_us = int(round(t_s * 1e6))
            if realtime:
                stack.wait_until(wall0 + t_s, wall0)
            sampled = {n: _state(t_us, states[n], plants[n]) for n in names}
            tick0 = time.perf_counter_ns()
            rates = {n: plant_model.derivative(states[n], *plant_model.clip_inputs(*last_cmd[n], plants[n]), plants[n])
                     for n in names}
            tick = Tick(t_us, unix0_us + t_us, states, rates, sampled)
            target = stack.prepare(tick)
            if inject is not None and target is not None:
                inject(t_us, target)
            if faults is not None:
                faults.before_tick(t_us)
            commands = stack.step(tick)
            if segmented:                        # the period's inputs, and the command each robot wrote
                for n in names:
                    for t_in, tau, u in commands[n]:
                        inputs[n].push(t_in, tau, u)
                commands = {n: commands[n][-1][1:] for n in names}
            else:
                for n in names:
                    inputs[n].push(t_us, *commands[n])
            if faults is not None:
                faults.after_tick(t_us)
            results.record_navigation(estimation, stack.estimates(), t_s, sampled, scenario.followers)
            robots = stack.robots
            for i, f in enumerate(scenario.followers):
                if f.name in robots and robots[f.name].internals:
                    traces[i].append(k, **robots[f.name].internals)
            tick_ns[k] = time.perf_counter_ns() - tick0

            for n in names:
                s = sampled[n]
                positions[n].append((s.x_m, s.y_m, s.heading_rad))
            live_rows = {} if live is not None else None
            for i, f in enumerate(scenario.followers):
                own, lead, sp = sampled[f.name], sampled[f.follows], traces[i].setpoint
                err = formation_errors(lead.x_m, lead.y_m, lead.heading_rad, own.x_m, own.y_m, own.heading_rad,
                                       sp.separation_m, sp.bearing_rad, d, f.formation)
                if live_rows is not None:
                    live_rows[f.name] = {"separation_error_m": err.separation_m - sp.separation_m,
                                         "bearing_error_deg": math.degrees(wrap_angle(err.bearing_rad - sp.bearing_rad)),
                                         "tau_n_m": commands[f.name][0], "steer_cmd_rad": commands[f.name][1],
                                         "speed_mps": own.speed_mps}
                xd, yd, thd = desired_pose(lead.x_m, lead.y_m, lead.heading_rad, sp.separation_m, sp.bearing_rad, d)
                tau, u = commands[f.name]
                traces[i].append(
                    k, separation_m=err.separation_m, bearing_rad=err.bearing_rad, gamma_rad=err.gamma_rad,
                    body_e1_m=err.e1_m, body_e2_m=err.e2_m, body_e3_rad=err.e3_rad,
                    x_m=own.x_m, y_m=own.y_m, heading_rad=own.heading_rad, x_d_m=xd, y_d_m=yd, heading_d_rad=thd,
                    speed_mps=own.speed_mps, steer_rad=own.steer_rad, yaw_rate_radps=own.yaw_rate_radps,
                    leader_speed_mps=lead.speed_mps, leader_yaw_rate_radps=lead.yaw_rate_radps,
                    tau_n_m=tau, steer_cmd_rad=u)

            if live is not None:
                live.tick(t_s, unix0_us + t_us, sampled, stack.estimates(), live_rows)
            for j in range(1, reads):                # the plants follow the inputs as they change
                stack.wait_until(wall0 + t_s + j * read_us * 1e-6, wall0)
                at_us = t_us + j * read_us
                now = stack.plant_inputs(at_us)
                for n in names:
                    states[n] = advance(n, states[n], at_us - read_us, at_us)
                    inputs[n].push(at_us, *now[n])
            end_us = t_us + period_us
            for n in names:
                try:
                    nxt = advance(n, states[n], end_us - read_us, end_us)
                    last_cmd[n] = inputs[n].acting(end_us)
                except (ValueError, OverflowError):
                    nxt = (math.nan,) * 5
                spin = abs(nxt[5]) if len(nxt) > 5 else 0.0
                if not (all(map(math.isfinite, nxt)) and abs(nxt[3]) < RUNAWAY_SPEED_MPS
                        and spin < RUNAWAY_YAW_RATE_RADPS):
                    aborted = {"reason": f"the simulated plant of {n!r} ran away (speed {nxt[3]:.3g} m/s, yaw rate "
                                         f"{spin:.3g} rad/s); its controller lost it", "robot": n, "t_s": t_s + dt_c}
                    break
                states[n] = nxt
            if aborted:
                t_axis = t_axis[:k + 1]
                tick_ns = tick_ns[:k + 1]
                break
            if bar is not None and k % 50 == 49:
                bar.update(50)
            if until is not None and k % 50 == 49 and until(stack):
                t_axis = t_axis[:k + 1]
                tick_ns = tick_ns[:k + 1]
                break
    finally:
        stack.close()
    wall = time.perf_counter() - wall0
    if bar is not None:
        bar.close()

    pos = {n: np.asarray(v, dtype=float).reshape(-1, 3) for n, v in positions.items()}
    duration = max(len(t_axis) * dt_c, dt_c)
    radio = {} if stack.network is None or not stack.robots else results.link_report(stack.robots, stack.network,
                                                                                    duration)
    finals, nonfinite = stack.finals()
    sim = SimRun(scenario, t_axis, pos, traces, nonfinite, tick_ns / 1000.0, wall, {}, aborted, radio,
                 {n: {k: np.asarray(v) for k, v in e.items()} for n, e in estimation.items()}, finals)
    sim.result = results.summarise(sim)
    sim.result.update(stack.report(sim))
    if commissioned is not None:
        sim.result["commissioning"] = commission.summary(commissioned)
    return sim
