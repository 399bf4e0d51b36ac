"""The scenario runner: a leader and N followers, each a simulated plant driven by its own
robot runtime (``firmware_py.onboard.robot.Robot``: parameters, modes, controller, leader link,
telemetry).

In truth mode, every control tick (default 50 Hz) each robot observes its own true state,
broadcasts it (MAVLink over ``firmware_py.hil.world.radio``'s channel when the scenario has a
``[radio]`` table; otherwise the followed robot's state is handed over directly, the thesis's
ideal link), reads its ports, computes its guarded command (a non-finite command is replaced
by a safe stop and counted) and reports to the base station (``[gcs]``). Each plant is then
integrated over the control period with the command held (RK4 at ``plant_step_s``).
``realtime`` paces the ticks to the wall clock, so that MAVProxy or QGroundControl can watch
and tune a run.

With ``[sensors] mode = "emulated"`` the run is full-stack HIL (``firmware_py.hil.run.fullstack``): each
robot's whole runtime (``firmware_py.onboard.runtime``: drivers, navigation filter, robot core,
actuator map, recorder) runs against the device emulators at the bytes on a simulated clock.

The scenario's ``noise_fraction`` is the thesis's robustness test (section 5.4), truth mode
only: Gaussian noise of that fraction of each neural-network input's magnitude, drawn from
the scenario seed.

The result follows the contract of ``../shared/design/scenario-format.md``: errors over the
last 25 % of the run from the true poses.
"""

from __future__ import annotations

import collections
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.controllers import trajectories
from firmware_py.controllers.api import FollowerParams
from firmware_py.controllers.geometry import desired_pose, formation_errors, rear_point
from firmware_py.kernel.angles import wrap_angle
from firmware_py.estimator import leader_predictor
from firmware_py.drivers.radio.tlog import TlogWriter
from firmware_py.kernel.messages import FormationSetpoint, LeaderState, VehicleState
from firmware_py.onboard.robot import Robot, RobotSpec
from firmware_py.hil.world import plant as plant_model
from firmware_py.hil.world.gcs import GcsBridge
from firmware_py.hil.world.radio import RadioNetwork
from firmware_py.hil.run.fullstack import SIM_EPOCH_UNIX_US, FullStack
from firmware_py.hil.scenario import Scenario

SETTLING_SEPARATION_M = 0.05
SETTLING_BEARING_DEG = 1.0
RUNAWAY_SPEED_MPS = 50.0   # a 7 kg robot this fast means the simulated plant has run away


def _kill_report(kill: dict[str, Any], traces: list[FollowerTrace], dt_c: float) -> dict[str, Any]:
    """A killed and restarted robot process: how long it was gone, and when (a follower) it
    was back in formation (|separation error| < 0.1 m and |bearing error| < 2 deg for 2 s)."""
    out = {"kind": "process_kill", "target": kill["robot"], "start_s": kill["t_s"],
           "restart_ready_after_s": kill.get("ready_after_s"), "action": "restart", "expected": ["restart"]}
    trace = next((t for t in traces if t.name == kill["robot"]), None)
    recovered = None
    if trace is not None and kill.get("ready_after_s") is not None:
        sep, bearing = follower_errors(trace)
        good = (abs(sep) < 0.1) & (abs(bearing) < 2.0)
        k0 = int((kill["t_s"] + kill["ready_after_s"]) / dt_c)
        need = int(2.0 / dt_c)
        run = 0
        for k in range(k0, good.size):
            run = run + 1 if good[k] else 0
            if run >= need:
                recovered = (k - need + 1) * dt_c - kill["t_s"]
                break
    out.update(recovered_after_s=recovered, as_expected=kill.get("ready_after_s") is not None)
    return out


PLANT_CHUNKS = 4               # realtime robot processes: the plant reads the pulses every 5 ms at 50 Hz

@dataclass
class FollowerTrace:
    """Per-tick record of one follower (lists of floats; arrays after the run)."""

    name: str
    controller: str
    formation: str
    follows: str
    setpoint: FormationSetpoint
    columns: dict[str, list[float]] = field(default_factory=dict)

    def append(self, tick: int, **values: float) -> None:
        """Values of control tick ``tick``; ticks a column missed (no estimate yet, nothing
        heard from the leader) read NaN."""
        for key, value in values.items():
            column = self.columns.setdefault(key, [])
            column.extend([math.nan] * (tick - len(column)))
            column.append(value)

    def array(self, key: str) -> np.ndarray:
        column = self.columns[key]
        length = max(len(c) for c in self.columns.values())
        return np.asarray(column + [math.nan] * (length - len(column)), dtype=float)


@dataclass
class SimRun:
    scenario: Scenario
    t_s: np.ndarray
    positions: dict[str, np.ndarray]          # robot -> (ticks, 3): x, y, heading
    followers: list[FollowerTrace]
    nonfinite: dict[str, int]
    tick_us: np.ndarray
    wall_s: float
    result: dict[str, Any]
    aborted: dict[str, Any] | None = None   # why the run stopped early, if it did
    radio: dict[str, dict[str, Any]] = field(default_factory=dict)
    estimation: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)   # emulated sensors only
    robots: dict[str, dict[str, Any]] = field(default_factory=dict)   # each runtime's final mode and changes


def _state(t_us: int, s: plant_model.State, p: plant_model.PlantParams) -> VehicleState:
    return VehicleState(t_us, s[0], s[1], s[2], s[3], s[4], plant_model.yaw_rate(s, p))


def initial_states(scenario: Scenario, traj: trajectories.Trajectory) -> dict[str, plant_model.State]:
    """Leader on its reference at t = 0; each follower at its desired pose plus its initial error,
    moving with the rigid formation."""
    p = scenario.plant
    length, d = p.length_m, 0.5 * p.length_m
    ref = traj.reference(0.0)
    th0 = ref.heading_rad
    phi0 = max(-p.steer_limit_rad, min(p.steer_limit_rad, math.atan(length * ref.curvature_1pm)))
    states = {"leader": (ref.x_m + d * math.cos(th0), ref.y_m + d * math.sin(th0), th0, ref.speed_mps, phi0)}
    for f in scenario.followers:
        xl, yl, thl, vl, phil = states[f.follows]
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
        states[f.name] = (x, y, th, v, max(-p.steer_limit_rad, min(p.steer_limit_rad, phi)))
    return states


def build_trajectory(scenario: Scenario) -> trajectories.Trajectory:
    spec = scenario.leader
    d = 0.5 * scenario.plant.length_m
    heading = spec.start.heading_rad
    if spec.trajectory == "waypoints":
        first = spec.waypoints[0]
        heading = math.atan2(first[1] - spec.start.y_m, first[0] - spec.start.x_m)
    rx, ry = rear_point(spec.start.x_m, spec.start.y_m, heading, d)
    return trajectories.build(spec.trajectory, rx, ry, heading, spec.speed_mps, spec.radius_m, spec.turn,
                              spec.amplitude_m, spec.period_s, spec.waypoints, spec.stop_decel_mps2)


def follower_params(scenario: Scenario, follower) -> FollowerParams:
    """What a follower's controller is given: the nominal model, its gains and formation."""
    return FollowerParams(scenario.controller_model(), follower.gains, follower.formation,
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
    p, model = scenario.plant, scenario.controller_model()
    ids = system_ids(scenario)
    common = dict(model=model, steer_rate_limit_radps=p.steer_rate_limit_radps,
                  control_rate_hz=scenario.control_rate_hz, signing_key=fleet_key(scenario),
                  predictor=leader_predictor.PredictorConfig(model.length_m, synchronised_clocks=True))  # one sim clock
    noisy = scenario.sensors.noise_fraction > 0.0 and scenario.sensors.mode == "truth"   # the thesis's test
    followed = {f.follows for f in scenario.followers}
    rate = {name: (scenario.radio.rate_hz if scenario.radio and name in followed else 0.0) for name in ids}
    specs = [RobotSpec("leader", 1, "leader", trajectory=traj, leader_gains=scenario.leader.gains,
                       leader_rate_hz=rate["leader"], **common)]
    for i, f in enumerate(scenario.followers):
        specs.append(RobotSpec(
            f.name, ids[f.name], "follower", controller=f.controller, gains=f.gains, formation=f.formation,
            setpoint=FormationSetpoint.from_degrees(f.separation_m, f.bearing_deg), follows_system_id=ids[f.follows],
            input_noise_fraction=scenario.sensors.noise_fraction, memory_seed=(scenario.seed, 1, i),
            noise_seed=(scenario.seed, 2, i) if noisy else None, leader_rate_hz=rate[f.name], **common))
    return specs


def run(scenario: Scenario, progress: bool = False, realtime: bool = False, tlog_dir: str | Path | None = None,
        inject=None, record_dir: str | Path | None = None, run_dir: str | Path | None = None) -> SimRun:
    """Run the scenario. ``realtime`` paces the ticks to the wall clock (for a live base
    station); ``tlog_dir`` gets each robot's telemetry log; ``inject(t_us, network)`` is called
    every tick before the robots read their radios (tests put spoofed frames on the air; in
    a full-stack run it gets the stack, whose ``network`` and ``fleet.devices`` it may touch);
    ``record_dir`` gets each robot's recorder log (full-stack runs only). A full-stack run in
    ``realtime`` runs each robot as its own process (``firmware_py.hil.run.processes``; its configs, logs and
    summaries in ``run_dir``, default a fresh temporary directory)."""
    p = scenario.plant
    d = p.length_m / 2.0
    dt_c = 1.0 / scenario.control_rate_hz
    substeps = int(round(dt_c / scenario.plant_step_s))
    n_ticks = int(round(scenario.duration_s * scenario.control_rate_hz))
    traj = build_trajectory(scenario)
    states = initial_states(scenario, traj)
    names = list(states)
    follows = {f.name: f.follows for f in scenario.followers}

    if realtime and p.actuation_delay_s > 0.0:          # refused before any robot process starts
        raise ValueError("[plant] actuation_delay_s is for one-process runs: in real time the delay is the machine's")
    emulated = scenario.sensors.mode == "emulated"
    stack: FullStack | None = None
    injector = None
    network = bridge = None
    if emulated and realtime:                          # a process per robot, over ptys
        if any(f.kind != "process_kill" for f in scenario.faults):
            raise ValueError(f"{scenario.source}: [[faults]] other than process_kill are injected in "
                             f"one-process full-stack HIL, not with --realtime")
        from firmware_py.hil.run.processes import ProcessStack
        stack = ProcessStack(scenario, system_ids(scenario), run_dir or tempfile.mkdtemp(prefix="firmware-py-rt-"),
                             signing_key=fleet_key(scenario), record_dir=record_dir, tlog_dir=tlog_dir)
        network = stack.network
        robots = {}
        try:
            stack.wait_ready()
        except BaseException:
            stack.close()
            raise
    elif emulated:                                     # every robot's whole runtime, at the bytes
        stack = FullStack(scenario, system_ids(scenario), {n: s[4] for n, s in states.items()},
                          signing_key=fleet_key(scenario), record_dir=record_dir, tlog_dir=tlog_dir,
                          realtime_wall_us=(lambda: time.time_ns() // 1000) if realtime else None)
        network = stack.network
        robots = {n: rt.robot for n, rt in stack.runtimes.items()}
        if scenario.faults:
            from firmware_py.hil.world.faults import FaultInjector
            injector = FaultInjector(scenario, stack)
    else:                                              # the robot cores on the true states
        network = RadioNetwork(scenario.radio, np.random.default_rng((scenario.seed, 3))) if scenario.radio else None
        bridge = GcsBridge(scenario.gcs.url) if scenario.gcs else None
        robots = {}
        for spec in robot_specs(scenario, traj):
            ports = {}
            if network is not None:
                ports["radio"] = network.port(spec.name)
            if bridge is not None:
                ports["gcs"] = bridge.port(spec.name)
            tlog = TlogWriter(Path(tlog_dir) / f"{spec.name}.tlog") if tlog_dir is not None else None
            robots[spec.name] = Robot(spec, ports, tlog)
            robots[spec.name].start_steer(states[spec.name][4])      # the servo starts where the wheels are
    estimation: dict[str, dict[str, list[float]]] = {n: {k: [] for k in ("t", "pos", "head", "speed", "steer", "rel")}
                                                     for n in names} if emulated else {}
    last_cmd = {n: (0.0, states[n][4]) for n in names}
    traces = [FollowerTrace(f.name, f.controller, f.formation, f.follows,
                            FormationSetpoint.from_degrees(f.separation_m, f.bearing_deg)) for f in scenario.followers]
    positions: dict[str, list[tuple[float, float, float]]] = {n: [] for n in names}
    tick_ns = np.empty(n_ticks, dtype=np.int64)
    t_axis = np.arange(n_ticks) * dt_c

    # the plant's inputs are re-read this many times per control period: once in one process
    # (the runtimes ran at the tick), PLANT_CHUNKS with robot processes writing at their own time
    chunks = PLANT_CHUNKS if hasattr(stack, "wait_until") and substeps % PLANT_CHUNKS == 0 else 1
    delay_ticks = int(round(p.actuation_delay_s * scenario.control_rate_hz))
    in_flight = {n: collections.deque([last_cmd[n]] * delay_ticks) for n in names}   # commands on their way
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_ticks, unit="tick", desc=scenario.name, mininterval=0.5, leave=False)

    aborted: dict[str, Any] | None = None
    wall0 = time.perf_counter()
    unix0_us = time.time_ns() // 1000 if realtime else SIM_EPOCH_UNIX_US
    try:
        for k in range(n_ticks):
            t_s = k * dt_c
            t_us = int(round(t_s * 1e6))
            unix_us = unix0_us + t_us
            if realtime:
                if hasattr(stack, "wait_until"):
                    stack.wait_until(wall0 + t_s, wall0)
                else:
                    ahead = wall0 + t_s - time.perf_counter()
                    if ahead > 0:
                        time.sleep(ahead)
            sampled = {n: _state(t_us, states[n], p) for n in names}
            tick0 = time.perf_counter_ns()
            believed: dict[str, VehicleState | None] = sampled          # what each robot knows of itself
            if stack is not None:
                rates = {n: plant_model.derivative(states[n], *plant_model.clip_inputs(*last_cmd[n], p), p) for n in names}
                if inject is not None:
                    inject(t_us, stack)
                if injector is not None:
                    injector.before_tick(t_us)
                commands = stack.tick(t_us, states, rates, d)
                if injector is not None:
                    injector.after_tick(t_us)
                believed = {}
                for n, runtime in stack.runtimes.items():
                    est = runtime.nav.estimate() if runtime.nav.ready else None
                    believed[n] = None if est is None else est.state
                    _record_estimate(estimation[n], t_s, est, sampled[n])
                for f in scenario.followers if stack.runtimes else ():
                    _record_relative(estimation[f.name], believed[f.name], believed[f.follows], sampled[f.name],
                                     sampled[f.follows])
            else:
                for n, robot in robots.items():
                    robot.observe(sampled[n])
                    if network is None and n in follows:          # the ideal link
                        robot.hear_direct(LeaderState.from_vehicle(sampled[follows[n]]))
                if network is not None:
                    network.advance(t_us)
                    for robot in robots.values():
                        robot.broadcast(t_us, unix_us)
                    if inject is not None:
                        inject(t_us, network)
                for robot in robots.values():
                    robot.receive(t_us, unix_us)
                commands = {n: robot.control(t_us) for n, robot in robots.items()}
                for robot in robots.values():
                    robot.report(t_us, unix_us)
            for i, f in enumerate(scenario.followers):
                if f.name in robots and robots[f.name].internals:
                    traces[i].append(k, **robots[f.name].internals)
            tick_ns[k] = time.perf_counter_ns() - tick0

            for n in names:
                s = sampled[n]
                positions[n].append((s.x_m, s.y_m, s.heading_rad))
            for i, f in enumerate(scenario.followers):
                own, lead, sp = sampled[f.name], sampled[f.follows], traces[i].setpoint
                err = formation_errors(lead.x_m, lead.y_m, lead.heading_rad, own.x_m, own.y_m, own.heading_rad,
                                       sp.separation_m, sp.bearing_rad, d, f.formation)
                xd, yd, thd = desired_pose(lead.x_m, lead.y_m, lead.heading_rad, sp.separation_m, sp.bearing_rad, d)
                tau, u = commands[f.name]
                traces[i].append(
                    k, separation_m=err.separation_m, bearing_rad=err.bearing_rad, gamma_rad=err.gamma_rad,
                    body_e1_m=err.e1_m, body_e2_m=err.e2_m, body_e3_rad=err.e3_rad,
                    x_m=own.x_m, y_m=own.y_m, heading_rad=own.heading_rad, x_d_m=xd, y_d_m=yd, heading_d_rad=thd,
                    speed_mps=own.speed_mps, steer_rad=own.steer_rad, yaw_rate_radps=own.yaw_rate_radps,
                    leader_speed_mps=lead.speed_mps, leader_yaw_rate_radps=lead.yaw_rate_radps,
                    tau_n_m=tau, steer_cmd_rad=u)
            chunk_us = int(round(dt_c * 1e6)) // chunks
            for j in range(1, chunks):               # robot processes: the plant follows their pulses
                stack.wait_until(wall0 + t_s + j * chunk_us * 1e-6, wall0)      # as they change
                now = stack.fleet.plant_inputs(t_us + j * chunk_us)
                for n in names:
                    states[n] = plant_model.integrate(states[n], *commands[n], p, scenario.plant_step_s,
                                                      substeps // chunks)
                    commands[n] = now[n]
            for n in names:
                tau, u = commands[n]
                if delay_ticks:
                    in_flight[n].append((tau, u))
                    tau, u = in_flight[n].popleft()
                last_cmd[n] = (tau, u)
                try:
                    nxt = plant_model.integrate(states[n], tau, u, p, scenario.plant_step_s, substeps // chunks)
                except (ValueError, OverflowError):
                    nxt = (math.nan,) * 5
                if not (math.isfinite(nxt[0]) and math.isfinite(nxt[1]) and abs(nxt[3]) < RUNAWAY_SPEED_MPS):
                    aborted = {"reason": f"the simulated plant of {n!r} ran away (speed {nxt[3]:.3g} m/s); "
                                         f"its controller lost it", "robot": n, "t_s": t_s + dt_c}
                    break
                states[n] = nxt
            if aborted:
                t_axis = t_axis[:k + 1]
                tick_ns = tick_ns[:k + 1]
                break
            if bar is not None and k % 50 == 49:
                bar.update(50)
    finally:
        if stack is not None:
            stack.close()
        for robot in robots.values():
            robot.close()
        if bridge is not None:
            bridge.close()
    wall = time.perf_counter() - wall0
    if bar is not None:
        bar.close()

    pos = {n: np.asarray(v, dtype=float).reshape(-1, 3) for n, v in positions.items()}
    duration = max(len(t_axis) * dt_c, dt_c)
    radio = {} if network is None or not robots else link_report(robots, network, duration)
    nonfinite = {n: r.nonfinite for n, r in robots.items()}
    if stack is not None and not stack.runtimes:           # robot processes: what each one reported
        nonfinite = {n: s.get("nonfinite_commands", 0) for n, s in stack.summaries.items()}
    finals = {n: {"system_id": r.spec.system_id, "mode": r.mode, "armed": r.armed, "controller": r.controller,
                  "params_changed": r.params.changed()} for n, r in robots.items()}
    if stack is not None:
        for n, runtime in stack.runtimes.items():
            finals[n]["runtime"] = runtime.summary()
        for n, summary in getattr(stack, "summaries", {}).items():
            finals[n] = {"system_id": system_ids(scenario)[n], "mode": summary.get("final_mode"),
                         "runtime": {**summary, "ready_after_s": stack.ready_after_s.get(n)},
                         "watchdog_pings": stack.watchdog_pings.get(n, 0)}
    sim = SimRun(scenario, t_axis, pos, traces, nonfinite, tick_ns / 1000.0, wall, {}, aborted, radio,
                 {n: {k: np.asarray(v) for k, v in e.items()} for n, e in estimation.items()}, finals)
    sim.result = summarise(sim)
    if injector is not None:
        sim.result["faults"] = injector.report()
    if getattr(stack, "baseline", None) is not None:
        sim.result["machine_baseline"] = stack.baseline      # a bare loop's timing beside the robot processes
    if getattr(stack, "kills", None):
        sim.result["faults"] = [_kill_report(k, traces, dt_c) for k in stack.kills]
    return sim


MODEM_BYTES_PER_S = 11_520      # 115200 baud, 8N1


def link_report(robots: dict[str, Robot], network: RadioNetwork, duration_s: float) -> dict[str, Any]:
    """What went over the radio: per robot frames and bytes sent (radio and base-station
    link), the followers' view of the robot they follow, and the fleet's share of one modem."""
    robots_out: dict[str, Any] = {}
    total = 0
    for name, robot in robots.items():
        sent = {port: transport.counters.bytes_out for port, transport in robot.ports.items()}
        total += sum(sent.values())
        entry: dict[str, Any] = {"bytes_sent": sent, "frames_sent": network.frames_sent.get(name, 0),
                                 "decoder": {port: dec.counters.as_dict() for port, dec in robot._decoders.items()}}
        if robot.spec.role == "follower":
            entry["leader_states_received"] = robot.link.received
            entry["leader_states_rejected"] = robot.link.rejected
        robots_out[name] = entry
    return {"robots": robots_out, "fleet_bytes_per_s": total / duration_s,
            "modem_fraction": total / duration_s / MODEM_BYTES_PER_S}


def _record_estimate(rec: dict[str, list[float]], t_s: float, est, truth: VehicleState) -> None:
    if est is None:
        return
    s = est.state
    rec["t"].append(t_s)
    rec["pos"].append(math.hypot(s.x_m - truth.x_m, s.y_m - truth.y_m))
    rec["head"].append(wrap_angle(s.heading_rad - truth.heading_rad))
    rec["speed"].append(s.speed_mps - truth.speed_mps)
    rec["steer"].append(s.steer_rad - truth.steer_rad)


def _record_relative(rec: dict[str, list[float]], own: VehicleState | None, lead: VehicleState | None,
                     own_truth: VehicleState, lead_truth: VehicleState) -> None:
    if own is None or lead is None or len(rec["rel"]) >= len(rec["t"]):
        return
    rec["rel"].append(math.hypot((own.x_m - lead.x_m) - (own_truth.x_m - lead_truth.x_m),
                                 (own.y_m - lead.y_m) - (own_truth.y_m - lead_truth.y_m)))


ESTIMATION_SETTLE_S = 10.0   # estimation errors are reported after the filters' first 10 s


def estimation_summary(est: dict[str, np.ndarray]) -> dict[str, float | None]:
    keep = est["t"] >= ESTIMATION_SETTLE_S
    if not keep.any():
        return {}
    out: dict[str, float | None] = {
        "position_error_rms_m": _rms(est["pos"][keep]),
        "heading_error_rms_deg": math.degrees(_rms(est["head"][keep])),
        "speed_error_rms_mps": _rms(est["speed"][keep]),
        "steer_error_rms_rad": _rms(est["steer"][keep]),
    }
    if est["rel"].size == est["t"].size:
        out["relative_position_error_rms_m"] = _rms(est["rel"][keep])
    return out


def settling_time(t_s: np.ndarray, sep_err_m: np.ndarray, bearing_err_deg: np.ndarray) -> float | None:
    """First time after which |separation error| < 5 cm and |bearing error| < 1 deg hold to the end."""
    outside = (np.abs(sep_err_m) >= SETTLING_SEPARATION_M) | (np.abs(bearing_err_deg) >= SETTLING_BEARING_DEG)
    if not outside.any():
        return float(t_s[0])
    last = int(np.flatnonzero(outside)[-1])
    return None if last + 1 >= t_s.size else float(t_s[last + 1])


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else 0.0


def follower_errors(trace: FollowerTrace) -> tuple[np.ndarray, np.ndarray]:
    """Separation error (m) and bearing error (deg) per tick, from the true poses."""
    sep = trace.array("separation_m") - trace.setpoint.separation_m
    bearing = np.degrees(np.angle(np.exp(1j * (trace.array("bearing_rad") - trace.setpoint.bearing_rad))))
    return sep, bearing


def summarise(sim: SimRun) -> dict[str, Any]:
    sc = sim.scenario
    n = sim.t_s.size
    tail = slice(int(math.floor(0.75 * n)), n)
    followers = []
    for trace in sim.followers:
        sep, bearing = follower_errors(trace)
        body = [trace.array(k)[tail] for k in ("body_e1_m", "body_e2_m", "body_e3_rad")]
        settle = None if sim.aborted else settling_time(sim.t_s, sep, bearing)
        followers.append({
            "name": trace.name,
            "controller": trace.controller,
            "formation": trace.formation,
            "follows": trace.follows,
            "separation_error_rms_m": _rms(sep[tail]),
            "separation_error_max_m": float(np.max(np.abs(sep[tail]))),
            "bearing_error_rms_deg": _rms(bearing[tail]),
            "bearing_error_max_deg": float(np.max(np.abs(bearing[tail]))),
            "body_error_rms": [_rms(b) for b in body],
            "body_error_mean": [float(np.mean(b)) for b in body],
            "settling_time_s": settle,
            "converged": settle is not None,
            "drive_torque_max_abs_n_m": float(np.max(np.abs(trace.array("tau_n_m")))),
            "steer_command_max_abs_rad": float(np.max(np.abs(trace.array("steer_cmd_rad")))),
            "nonfinite_commands": sim.nonfinite.get(trace.name),   # None: the robot reported nothing
        })
        if sim.radio:
            followers[-1]["radio"] = sim.radio["robots"][trace.name]
    names = list(sim.positions)
    min_sep = math.inf
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            dist = np.hypot(*(sim.positions[a][:, :2] - sim.positions[b][:, :2]).T)
            min_sep = min(min_sep, float(dist.min()))
    budget_us = 1e6 / sc.control_rate_hz
    result = {
        "scenario": sc.name,
        "duration_s": sc.duration_s,
        "wall_s": sim.wall_s,
        "realtime_factor": sc.duration_s / sim.wall_s if sim.wall_s > 0 else math.inf,
        "followers": followers,
        "min_separation_between_robots_m": min_sep,
        "faults": [],
        "loop": {
            "ticks": int(n),
            "overruns": int(np.count_nonzero(sim.tick_us > budget_us)),
            "tick_us_p50": float(np.percentile(sim.tick_us, 50)),
            "tick_us_p99": float(np.percentile(sim.tick_us, 99)),
        },
    }
    if sim.robots:
        result["robots"] = sim.robots
    if sim.radio:
        result["radio"] = {k: v for k, v in sim.radio.items() if k != "robots"}
    if sim.estimation:
        result["estimation"] = {"gps_profile": sc.sensors.gps_profile, "after_s": ESTIMATION_SETTLE_S,
                                **{n: estimation_summary(e) for n, e in sim.estimation.items()}}
    if sim.aborted:
        result["aborted"] = sim.aborted
    return result
