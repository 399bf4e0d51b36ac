"""Benchmark of the scenario runner: ``python -m firmware_py bench sim``.

Machines here are noisy, so every speed is reported beside a baseline measured in the same
process, interleaved with it: the *plant alone* -- the same robots integrated over the same
duration with the same RK4 step and a held command, no controllers, no bookkeeping. The
ratio (full simulation time / plant-alone time) says what the controllers and the runner
cost on top of the physics, independently of how fast this machine happens to be today.

It also reports what sizes the robot's computer: each controller's CPU time per step
(median over repeated steps on a state from the run, and in units of one RK4 plant step
measured alongside, which travels between machines better than microseconds), the whole
tick's controller time in the run (p50 / p99), and the process's peak resident memory.
"""

from __future__ import annotations

import resource
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.hil import SCENARIOS_DIR
from firmware_py.controllers import CONTROLLER_NAMES, FORMATION_CONTROLLERS, leader as leader_law
from firmware_py.controllers.api import FollowerParams
from firmware_py.kernel.messages import FormationSetpoint, LeaderState, VehicleState
from firmware_py.hil.world import plant as plant_model
from firmware_py.hil import scenario as scenario_mod
from firmware_py.hil.run import sim

DEFAULT_SCENARIO = SCENARIOS_DIR / "thesis-sec5.toml"


def plant_alone_s(sc: scenario_mod.Scenario) -> float:
    """Wall time to integrate every robot of ``sc`` over its duration, command held."""
    robots = 1 + len(sc.followers)
    substeps = int(round(1.0 / sc.control_rate_hz / sc.plant_step_s))
    ticks = int(round(sc.duration_s * sc.control_rate_hz))
    state = (0.0, 0.0, 0.0, 5.0, 0.0141)
    t0 = time.perf_counter()
    for _ in range(ticks):
        for _ in range(robots):
            state = plant_model.integrate(state, 4.344, 0.0141, sc.plant, sc.plant_step_s, substeps)
    return time.perf_counter() - t0


def _median_call_us(fn, calls: int = 2000, rounds: int = 5) -> float:
    best = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(best)


def step_costs(sc: scenario_mod.Scenario) -> dict[str, Any]:
    """Median CPU time of one controller step, and of one RK4 plant step as the baseline."""
    model = sc.controller_model()
    leader = LeaderState(1_000_000, 0.0, 0.0, 0.3, 5.0, 0.0132, 5.0 / 60.0)
    own = VehicleState(1_000_000, -0.9, 4.0, 0.32, 4.6, 0.0141, 0.083)
    setpoint = FormationSetpoint.from_degrees(4.0774, 78.8199)
    out: dict[str, Any] = {}
    plant_step_us = _median_call_us(lambda: plant_model.integrate(
        (0.0, 0.0, 0.3, 4.6, 0.0141), 4.3, 0.0141, sc.plant, 0.001, 1))
    out["plant_rk4_step_us"] = plant_step_us
    for name, module in sorted(FORMATION_CONTROLLERS.items()):
        params = FollowerParams(model, module.Gains())
        memory = module.init(params, 0)
        us = _median_call_us(lambda: module.step(own, leader, setpoint, params, memory))
        out[f"{name}_step_us"] = us
        out[f"{name}_step_in_plant_steps"] = us / plant_step_us
    traj = sim.build_trajectory(sc)
    ref = traj.reference(1.0, model.steer_tau_s)
    lmem = leader_law.LeaderMemory()
    us = _median_call_us(lambda: leader_law.step(own, ref, model, sc.leader.gains, lmem))
    out["leader_step_us"] = us
    out["leader_step_in_plant_steps"] = us / plant_step_us
    return out


def run(scenario_path: str | Path = DEFAULT_SCENARIO, repeat: int = 3) -> dict[str, Any]:
    sc = scenario_mod.load(scenario_path)
    sim_walls, plant_walls, p50s, p99s = [], [], [], []
    result: dict[str, Any] = {}
    for _ in range(repeat):
        plant_walls.append(plant_alone_s(sc))
        out = sim.run(sc)
        sim_walls.append(out.wall_s)
        p50s.append(out.result["loop"]["tick_us_p50"])
        p99s.append(out.result["loop"]["tick_us_p99"])
        result = out.result
    sim_wall = statistics.median(sim_walls)
    plant_wall = statistics.median(plant_walls)
    ratios = [s / p for s, p in zip(sim_walls, plant_walls)]
    return {
        "scenario": sc.name,
        "duration_s": sc.duration_s,
        "robots": 1 + len(sc.followers),
        "controllers": sorted({f.controller for f in sc.followers}),
        "repeat": repeat,
        "sim_wall_s_median": sim_wall,
        "realtime_factor_median": sc.duration_s / sim_wall,
        "plant_alone_wall_s_median": plant_wall,
        "sim_over_plant_alone_ratio_median": statistics.median(ratios),
        "controller_tick_us_p50_median": statistics.median(p50s),
        "controller_tick_us_p99_median": statistics.median(p99s),
        "step_costs": step_costs(sc),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "followers": [{k: f[k] for k in ("name", "separation_error_rms_settled_m", "bearing_error_rms_settled_deg")}
                      for f in result["followers"]],
    }


RICCATI_SCENARIO = SCENARIOS_DIR / "thesis-sec7.toml"


def riccati_sequence(scenario_path: str | Path = RICCATI_SCENARIO) -> tuple[list[tuple[Any, Any]], Any, Any]:
    """The (A(E), B) of every control tick of a closed-loop ``sdre`` run, rebuilt from its trace
    with the controller's own functions, and the controller's Q and R."""

    from firmware_py.controllers import sdc, sdre
    sc = scenario_mod.load(scenario_path)
    follower = sc.followers[0]
    if follower.controller != "sdre":
        sc = sc.with_controller("sdre")
        follower = sc.followers[0]
    out = sim.run(sc)
    tr = out.followers[0]
    g = follower.gains
    p = sdre.sdc_params(sc.controller_model(), g)
    b = sdc.b_matrix(p)
    cols = {k: tr.array(k) for k in ("e1_m", "e2_m", "e3_rad", "e_v_mps", "e_phi_rad", "leader_speed_mps",
                                      "leader_yaw_rate_radps", "separation_m", "bearing_rad", "v_fd_mps",
                                      "phi_fd_rad", "v_fd_rate_mps2", "phi_fd_rate_radps")}
    seq = []
    for i in range(out.t_s.size):
        e = np.array((cols["e1_m"][i], cols["e2_m"][i], cols["e3_rad"][i], cols["e_v_mps"][i],
                      cols["e_phi_rad"][i], g.z0))
        op = sdc.Operating(cols["leader_speed_mps"][i], cols["leader_yaw_rate_radps"][i], cols["separation_m"][i],
                           cols["bearing_rad"][i], cols["v_fd_mps"][i], cols["phi_fd_rad"][i],
                           cols["v_fd_rate_mps2"][i], cols["phi_fd_rate_radps"][i])
        seq.append((sdc.a_matrix(e, op, p, friction=True), b))
    return seq, np.diag(g.q_diag), np.diag(g.r_diag)


def riccati(scenario_path: str | Path = RICCATI_SCENARIO) -> dict[str, Any]:
    """scipy's solve_continuous_are against ours on the same sequence, tick by tick, alternating
    in one process (so each solver meets the caches the other left, as a solve in the robot's
    loop meets what the drivers and the estimator left); gains compared on every tick."""
    from scipy.linalg import solve_continuous_are

    from firmware_py.controllers import riccati as ours
    seq, q, r = riccati_sequence(scenario_path)
    problem = ours.BiasedProblem.of(seq[0][1], q, r)     # B, Q, R are the same every tick
    t_scipy, t_ours, errors, methods = [], [], [], {}
    warm = None
    for a, b in seq:
        t0 = time.perf_counter_ns()
        s = solve_continuous_are(a, b, q, r)
        k_ref = np.linalg.solve(r, b.T @ s)
        t1 = time.perf_counter_ns()
        k, sol = ours.gain_with_bias(problem, a, warm=warm)
        t2 = time.perf_counter_ns()
        warm = sol.s
        t_scipy.append((t1 - t0) / 1000.0)
        t_ours.append((t2 - t1) / 1000.0)
        errors.append(float(np.abs(k - k_ref).max() / np.abs(k_ref).max()))
        key = f"{sol.method}_{sol.newton_steps}"
        methods[key] = methods.get(key, 0) + 1
    scipy_med, ours_med = statistics.median(t_scipy), statistics.median(t_ours)
    return {
        "scenario": str(scenario_path),
        "ticks": len(seq),
        "scipy_us_median": scipy_med,
        "ours_us_median": ours_med,
        "speedup_median": scipy_med / ours_med,
        "scipy_us_p99": float(np.percentile(t_scipy, 99)),
        "ours_us_p99": float(np.percentile(t_ours, 99)),
        "max_rel_gain_error": max(errors),
        "methods": methods,
    }


def _codec_streams() -> dict[str, tuple[bytes, int]]:
    """A long valid byte stream per decoder, and its number of frames."""
    import math as _math

    from firmware_py.drivers.mnav import codec as mnav_codec
    from firmware_py.hil.world.emulators.mnav import MnavEmulator, Truth
    emu = MnavEmulator(seed=1, packet="N")
    frames = []
    for k in range(5000):
        t = k * 0.02
        th = t / 12.0
        frames.append(emu.frame(Truth(int(t * 1e6), 60 * _math.sin(th), 60 * (1 - _math.cos(th)), th, 5.0, 0.0,
                                      1 / 12, 5 * _math.cos(th), 5 * _math.sin(th))))
    streams = {"mnav": (b"".join(frames), len(frames))}
    del mnav_codec
    streams.update(_device_streams())
    return streams


def _device_streams() -> dict[str, tuple[bytes, int]]:
    """Streams for the encoder (evdev) and PWM decoders: what the devices carry at speed."""
    from firmware_py.drivers.encoder.evdev import encode_events, step_events
    from firmware_py.drivers.pwm import maestro, mnav_ss
    n = 20000
    # evdev: one REL_X step and its SYN_REPORT per count (two records, one "frame" each)
    evdev = encode_events(e for k in range(n) for e in step_events(1_700_000_000_000_000 + 100 * k, 1))
    commands = b"".join(maestro.encode_set_target(k % 2, 4000 + k % 4000) for k in range(n))
    ss = b"".join(mnav_ss.encode_counts([32768 + k % 1000] * 9) for k in range(n))
    return {"encoder": (evdev, 2 * n), "maestro": (commands, n), "mnav-ss": (ss, n)}


def codecs(chunk: int = 4096, repeat: int = 5) -> dict[str, Any]:
    """Decode throughput per codec, frames/s, and its ratio to a baseline in the same process:
    one plain pass over the same bytes in the same chunks (``bytes.count``), the unavoidable
    cost of touching them."""
    from firmware_py.drivers.registry import decoder
    out: dict[str, Any] = {}
    for name, (stream, n_frames) in _codec_streams().items():
        decode_s, scan_s = [], []
        for _ in range(repeat):
            dec = decoder(name)
            t0 = time.perf_counter()
            for i in range(0, len(stream), chunk):
                dec.feed(stream[i:i + chunk], i)
            decode_s.append(time.perf_counter() - t0)
            if dec.counters.frames != n_frames:
                raise RuntimeError(f"{name}: decoded {dec.counters.frames} of {n_frames} frames")
            t0 = time.perf_counter()
            for i in range(0, len(stream), chunk):
                stream[i:i + chunk].count(b"\x55")
            scan_s.append(time.perf_counter() - t0)
        d, s = statistics.median(decode_s), statistics.median(scan_s)
        out[name] = {"frames": n_frames, "bytes": len(stream), "frames_per_s": n_frames / d,
                     "mbytes_per_s": len(stream) / d / 1e6, "decode_over_scan_ratio": d / s}
    if "mnav" in out:
        out["mnav"]["times_the_device_50hz_stream"] = out["mnav"]["frames_per_s"] / 50.0
    return out


def nav(repeat: int = 5) -> dict[str, Any]:
    """Navigation-filter cost per IMU sample on the comma2k19 recording (104 Hz IMU, 83 Hz wheel
    speed, 10 Hz GPS): the EKF in use, and filterpy's UKF on the same model and the same
    predict + one scalar update as the baseline in the same process."""
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    from firmware_py.estimator.nav_filter import NavFilter
    from firmware_py.kernel.messages import ImuSample
    from firmware_py.hil.data import datasets, estimate
    rec = datasets.load_comma2k19()
    cfg = estimate.config_for(rec)
    imus = [m for m in rec.events if isinstance(m, ImuSample)]
    # the whole recording, amortised: every prediction and update over the IMU samples
    totals = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        estimate.run(rec, cfg)
        totals.append((time.perf_counter() - t0) / len(imus) * 1e6)
    # per IMU sample: one prediction and one scalar update (the car-like constraint)
    ekf_us = []
    nav_f = NavFilter(cfg)
    nav_f.set_pose(0.0, 0.0, 1.5)
    nav_f.wheel_speed(15.0)
    for m in imus[:2000]:
        t0 = time.perf_counter_ns()
        nav_f.imu(m)
        nav_f.carlike()
        ekf_us.append((time.perf_counter_ns() - t0) / 1000.0)
    # the UKF: filterpy's, same transition and the same scalar measurement
    points = MerweScaledSigmaPoints(8, alpha=0.1, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(dim_x=8, dim_z=1, dt=0.01, fx=lambda x, dt, u=None: nav_f._fx(x, u),
                                hx=lambda x: np.array((x[3] * np.tan(x[4]) / cfg.wheelbase_m,)), points=points)
    ukf.x = nav_f.ekf.x.copy()
    ukf.P = nav_f.ekf.P.copy()
    ukf.Q = np.diag(nav_f._Q(0.01))
    ukf.R = np.array(((cfg.carlike_sigma_radps ** 2,),))
    ukf_us = []
    last = imus[0].t_us
    for m in imus[1:2001]:
        dt = (m.t_us - last) * 1e-6
        last = m.t_us
        t0 = time.perf_counter_ns()
        ukf.predict(dt=dt, u=(dt, -m.gyro_z_radps, m.accel_x_mps2))
        ukf.update(np.array((-m.gyro_z_radps - ukf.x[5],)))
        ukf_us.append((time.perf_counter_ns() - t0) / 1000.0)
    ekf_med, ukf_med = statistics.median(ekf_us), statistics.median(ukf_us)
    return {"imu_samples": len(imus), "ekf_predict_update_us_median": ekf_med,
            "ekf_predict_update_us_p99": float(np.percentile(ekf_us, 99)),
            "ekf_whole_recording_us_per_imu_sample": statistics.median(totals),
            "ukf_predict_update_us_median": ukf_med, "ukf_over_ekf_ratio": ukf_med / ekf_med}


def link(seconds: float = 30.0) -> dict[str, Any]:
    """The MAVLink link's cost. Decode: our codec against pymavlink's own parser on the same
    recorded stream (a fleet's signed radio traffic), in one process. Per tick: a leader and
    three followers (signing on, telemetry to a base-station socket), each robot's link
    phases (broadcast, receive, report) timed against its control step in the same run."""
    from firmware_py.drivers.radio.mavlink import MavCodec, mavlink2
    from firmware_py.drivers.transport import open_transport
    from firmware_py.onboard.robot import Robot
    from firmware_py.hil import scenario as sc_mod
    from firmware_py.hil.run import sim

    base = open_transport("udpin:127.0.0.1:0")
    raw = {"duration_s": seconds, "radio": {"signing": True},
           "gcs": {"url": f"udpout:127.0.0.1:{base.local_port}"},
           "followers": [{"name": f"f{i + 1}", "controller": "sdre", "bearing_deg": b}
                         for i, b in enumerate((78.8199, -78.8199, 150.0))]}
    timings: dict[str, list[int]] = {"link": [], "control": []}
    originals = {name: getattr(Robot, name) for name in ("broadcast", "receive", "report", "control")}

    def timed(name, bucket):
        def wrapper(self, *args, **kwargs):
            t0 = time.perf_counter_ns()
            out = originals[name](self, *args, **kwargs)
            timings[bucket].append(time.perf_counter_ns() - t0)
            return out
        return wrapper

    recorded = bytearray()
    original_write = None
    try:
        for name in ("broadcast", "receive", "report"):
            setattr(Robot, name, timed(name, "link"))
        Robot.control = timed("control", "control")
        from firmware_py.hil.world.radio import RadioPort
        original_write = RadioPort.write

        def record(self, data):
            recorded.extend(data)
            return original_write(self, data)
        RadioPort.write = record
        run = sim.run(sc_mod.from_dict(raw))
    finally:
        for name, fn in originals.items():
            setattr(Robot, name, fn)
        if original_write is not None:
            RadioPort.write = original_write
        base.close()
    robots = len(run.positions)
    ticks = len(run.t_s)
    # per tick: three link phases and one control step of every robot; the mean robot's share
    link_us = np.array(timings["link"]).reshape(ticks, 3 * robots).sum(axis=1) / robots / 1000.0
    control_us = np.array(timings["control"]).reshape(ticks, robots).sum(axis=1) / robots / 1000.0

    stream = bytes(recorded)
    key = sim.fleet_key(run.scenario)
    ours_s, theirs_s = [], []
    for _ in range(5):
        codec = MavCodec(250, key=key)
        codec.set_time(sim.SIM_EPOCH_UNIX_US)
        t0 = time.perf_counter()
        n_ours = len(codec.feed(stream))
        ours_s.append(time.perf_counter() - t0)
        mav = mavlink2.MAVLink(None, srcSystem=250)
        mav.signing.secret_key = key
        mav.signing.timestamp = (sim.SIM_EPOCH_UNIX_US - 1_420_070_400_000_000) // 10
        t0 = time.perf_counter()
        n_theirs = len(mav.parse_buffer(stream) or [])
        theirs_s.append(time.perf_counter() - t0)
    ours, theirs = statistics.median(ours_s), statistics.median(theirs_s)
    return {
        "robots": robots, "ticks": ticks, "fleet_bytes_per_s": run.result["radio"]["fleet_bytes_per_s"],
        "modem_fraction": run.result["radio"]["modem_fraction"],
        "link_us_per_robot_tick_mean": float(np.mean(link_us)), "link_us_per_robot_tick_p50": float(np.median(link_us)),
        "link_us_per_robot_tick_p99": float(np.percentile(link_us, 99)),
        "control_us_per_robot_tick_mean": float(np.mean(control_us)),
        "link_over_control_ratio": float(np.mean(link_us) / np.mean(control_us)),
        "decode_frames": n_ours, "decode_us_per_frame_ours": ours / n_ours * 1e6,
        "decode_us_per_frame_pymavlink": theirs / max(n_theirs, 1) * 1e6, "ours_over_pymavlink_ratio": ours / theirs,
    }


FULLSTACK_SCENARIO = SCENARIOS_DIR / "thesis-fullstack.toml"
REALTIME_SCENARIO = FULLSTACK_SCENARIO


# the on-board targets a bench figure is held to (docs/performance.md lists them all)
MPC_CONTROL_P99_TARGET_US = 2000.0       # mpc's control task, p99


def runtime(seconds: float = 30.0, startup_seconds: float = 5.0) -> dict[str, Any]:
    """The on-board runtime's cost: ``python -m firmware_py bench runtime``.

    Per controller (both followers of the full-stack thesis scenario running it, in one
    process on the simulated clock): each follower's control-tick cost split by phase
    (drivers, estimator, controller, actuators, telemetry, recorder; mean us per tick), the
    whole period's p50/p99 (the control tick and the sensor task's work since the one before),
    the control task's p50/p99 run time, the sensors task's mean, and the CPU share of one core
    the robot needs on this machine (the phases include the sensor task's share: they are
    everything done per control period). The ratio is each controller's whole control tick
    against ``offset_p``'s (the cheapest law) measured in the same process. Then the robot
    as a process (``thesis-fullstack`` in real time, a process per robot): start-up time from
    exec to READY (the first control tick) and peak resident memory."""
    import dataclasses
    import shutil
    import tempfile
    base = scenario_mod.load(FULLSTACK_SCENARIO)
    base = dataclasses.replace(base, duration_s=seconds)
    rows: dict[str, Any] = {}
    log_dir = Path(tempfile.mkdtemp(prefix="firmware-py-bench-log-"))
    for name in ("offset_p", *(n for n in CONTROLLER_NAMES if n != "offset_p")):   # offset_p first: the baseline
        run_ = sim.run(base.with_controller(name), record_dir=log_dir / name)      # the recorder included
        follower_rows = []
        for f in run_.result["followers"]:
            rt = run_.robots[f["name"]]["runtime"]
            loop = rt["loop"]
            phases = rt["phase_us_per_tick"]
            sensors_us = loop["sensors"]["run_us_mean"] or 0.0
            control_us = sum(phases.values())      # every phase per control period, the sensor task's reads included
            cpu = control_us * loop["control"]["runs"] / (seconds * 1e6)
            follower_rows.append({"phases_us": phases, "control_us_mean": control_us,
                                  "period_us_p50": rt["period_us"]["p50"], "period_us_p99": rt["period_us"]["p99"],
                                  "control_us_p50": loop["control"]["run_us_p50"],
                                  "control_us_p99": loop["control"]["run_us_p99"],
                                  "sensors_us_mean": sensors_us, "cpu_fraction": cpu,
                                  "separation_error_rms_settled_m": f["separation_error_rms_settled_m"]})
        rows[name] = {"followers": follower_rows,
                      "period_us_p50": float(np.mean([r["period_us_p50"] for r in follower_rows])),
                      "control_us_mean": float(np.mean([r["control_us_mean"] for r in follower_rows])),
                      "cpu_fraction": float(np.mean([r["cpu_fraction"] for r in follower_rows]))}
    ref = rows["offset_p"]["control_us_mean"]
    for row in rows.values():
        row["ratio_to_offset_p"] = row["control_us_mean"] / ref
    shutil.rmtree(log_dir, ignore_errors=True)
    rt_sc = dataclasses.replace(scenario_mod.load(REALTIME_SCENARIO), duration_s=startup_seconds)
    processes = {n: {"ready_after_s": r["runtime"].get("ready_after_s"), "max_rss_mib": r["runtime"]["max_rss_kib"] / 1024.0,
                     "startup_to_first_control_s": r["runtime"]["startup_to_first_control_s"]}
                 for n, r in realtime_run(rt_sc).robots.items()}
    # a robot's process as on its own board: the leader alone (no other robot starting beside it)
    alone = [realtime_run(dataclasses.replace(rt_sc, followers=())).robots["leader"]["runtime"]["ready_after_s"]
             for _ in range(ALONE_STARTS)]
    mpc_p99 = max(f["control_us_p99"] for f in rows["mpc"]["followers"]) if "mpc" in rows else None
    return {"simulated_s_per_controller": seconds, "controllers": rows, "robot_processes": processes,
            "mpc_control_p99_us": mpc_p99, "mpc_control_p99_target_us": MPC_CONTROL_P99_TARGET_US,
            "mpc_control_p99_met": None if mpc_p99 is None else mpc_p99 <= MPC_CONTROL_P99_TARGET_US,
            "ready_after_s_alone": alone,
            "in_process_peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "note": "phases: mean us per control period (the sensor task's reads included), followers of "
                    "thesis-fullstack in one process on the simulated clock, recorder on, the device emulators' "
                    "work left out (the world's, not the robot's); robot_processes: "
                    "the same fleet in real time, a process per robot (three starting together on this machine's "
                    "cores); ready_after_s_alone: exec to READY of the leader's process started alone, "
                    f"{ALONE_STARTS} times"}


ALONE_STARTS = 3


def realtime_run(sc: scenario_mod.Scenario, launch: dict[str, list[str]] | None = None) -> sim.SimRun:
    """``sc`` run in real time, a process per robot (``launch``: ``sim.run``'s), its run
    directory removed afterwards."""
    import tempfile
    with tempfile.TemporaryDirectory(prefix="firmware-py-rt-") as run_dir:
        return sim.run(sc, realtime=True, run_dir=run_dir, launch=launch)


def replay_speed(seconds: float = 60.0) -> dict[str, Any]:
    """Open-loop replay of each robot of a recorded full-stack run (``bench replay``): its
    real-time factor, and its wall time against the same process merely reading and decoding
    that robot's log (the baseline: what any replay must pay)."""
    import dataclasses
    import shutil
    import tempfile
    from firmware_py.onboard.recorder.format import TOPIC
    from firmware_py.onboard.recorder.reader import read_log
    from firmware_py.hil.replay import open_loop as replay_mod
    work = Path(tempfile.mkdtemp(prefix="firmware-py-bench-replay-"))
    try:
        sc = dataclasses.replace(scenario_mod.load(FULLSTACK_SCENARIO), duration_s=seconds)
        sim.run(sc, record_dir=work)
        rows = {}
        for robot in ("leader", "f1", "f2"):
            t0 = time.perf_counter()
            for rec in read_log(work, robot):
                if rec.kind == TOPIC:
                    _ = rec.payload.decode()
            read_s = time.perf_counter() - t0
            log = replay_mod.load(work, robot)
            load_s = time.perf_counter() - t0 - read_s
            out = replay_mod.run(log)
            res = replay_mod.report(out)
            rows[robot] = {"controller": log.config_raw.get("controller", {}).get("name") if robot != "leader" else "leader",
                           "log_s": log.duration_s, "replay_wall_s": out.wall_s, "realtime_factor": res["realtime_factor"],
                           "commands_identical": f"{res['commands_identical']}/{res['commands_total']}",
                           "read_log_s": read_s, "load_s": load_s, "ratio_to_reading": out.wall_s / read_s}
        return {"recorded_s": seconds, "robots": rows}
    finally:
        shutil.rmtree(work, ignore_errors=True)
