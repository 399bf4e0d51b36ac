"""A recorded vehicle as the leader of simulated followers (``replay LOG --lead``): the
log's robot (an imported real recording, the comma2k19 car) is replayed through its own
runtime, which estimates its state from the recorded bytes and broadcasts it over the HIL
radio as on the fleet; two full-stack followers (thesis robots with their own runtimes,
emulated devices and simulated plants, ``firmware_py.hil.run.fullstack``) keep formation on either side of
it. The formation is scored against the recording's reference (its ``Truth`` topic): what
the leader really did, not what it estimated.

The followers start at their desired poses about the leader's first reference pose, moving
with it; they wait (controlled stop) until its first broadcast reaches them.
"""

from __future__ import annotations

import math
import time
import tomllib
from typing import Any

import numpy as np

from firmware_py.hil import SCENARIOS_DIR
from firmware_py.kernel.angles import wrap_angle
from firmware_py.controllers.geometry import desired_pose, formation_errors
from firmware_py.drivers.transport import SimDevices
from firmware_py.onboard import config as config_mod
from firmware_py.kernel.clock import SimClock
from firmware_py.hil.world import plant as plant_model
from firmware_py.hil.run.fullstack import SIM_EPOCH_UNIX_US, Fleet
from firmware_py.hil.replay.open_loop import Log, RecordedPort, ReplayError, _runtime_config
from firmware_py.hil.scenario import from_dict as scenario_from_dict
from firmware_py.hil.run.results import formation_figures

SCENARIO = SCENARIOS_DIR / "thesis-fullstack.toml"


def _truth(log: Log):
    if "Truth" not in log.topics:
        raise ReplayError(f"{log.robot}: no Truth topic (an imported recording leads; see `import`)")
    rows = log.topics["Truth"]
    t = np.array([r[0] for r in rows], float)
    cols = {k: np.array([r[1][k] for r in rows]) for k in ("x_m", "y_m", "speed_mps")}
    cols["heading_rad"] = np.unwrap([r[1]["heading_rad"] for r in rows])
    return t, cols


def run(log: Log, controller: str = "sdre", separation_m: float = 4.0774, bearing_deg: float = 78.8199,
        gps_profile: str = "rtk") -> dict[str, Any]:
    """Two followers (``controller``) at +-``bearing_deg`` around the log's robot."""
    from firmware_py.onboard.runtime import Runtime
    raw = tomllib.loads(SCENARIO.read_text())
    raw.update(name=f"{log.robot}-led", duration_s=log.duration_s)
    raw["sensors"]["gps_profile"] = gps_profile
    for f, sign in zip(raw["followers"], (1.0, -1.0)):
        f.update(controller=controller, bearing_deg=sign * bearing_deg, separation_m=separation_m)
        f.pop("initial_error", None)
    sc = scenario_from_dict(raw, "<replay formation>")
    if sc.commissioning is not None:            # the followers are the demo's robots: commissioned first
        from firmware_py.hil.run import commission
        sc, _ = commission.once(sc)
    lead_cfg = _runtime_config(log, None)
    if lead_cfg.link.broadcast_rate_hz <= 0:
        raise ReplayError(f"{log.robot}: its configuration broadcasts nothing ([link] broadcast_rate_hz = 0)")
    tt, truth = _truth(log)
    clock = SimClock(log.loop_t0_us)
    sims = SimDevices("lead")

    def connect(name: str, kind: str, device) -> str:
        return sims.add(f"{name}-{kind}", device)
    wall = lambda: SIM_EPOCH_UNIX_US + clock.now_us()            # noqa: E731
    runtimes = {}
    try:
        fleet = Fleet(sc, {"f1": 2, "f2": 3}, connect, tag=sims.tag, origin=lead_cfg.robot.origin)
        lead_ports = {p: RecordedPort(log.raw_in.get(p, []), clock) for p in ("mnav", "encoder", "pwm")}
        urls = {p: connect("leader", p, dev) for p, dev in lead_ports.items()}
        urls["radio"] = connect("leader", "radio", fleet.network.port("leader"))
        lead_cfg = config_mod.from_dict({**lead_cfg.raw, "devices": {**lead_cfg.raw["devices"], **urls, "gcs": ""},
                                         "robot": {**lead_cfg.raw["robot"], "system_id": 1}}, lead_cfg.source)
        leader = Runtime(lead_cfg, clock, wall)
        runtimes["leader"] = leader
        vmax = max(15.0, 1.5 * float(truth["speed_mps"].max()))
        for name, cfg_raw in fleet.configs.items():
            cfg_raw.setdefault("failsafe", {})["max_speed_mps"] = vmax     # keep up with a car on a highway
            runtimes[name] = Runtime(config_mod.at_start(cfg_raw, f"<follower {name}>"), clock, wall)
        p = sc.plant
        d = 0.5 * p.length_m
        t0 = int(tt[0])
        states = {}
        for f in sc.followers:
            xd, yd, thd = desired_pose(truth["x_m"][0], truth["y_m"][0], truth["heading_rad"][0], f.separation_m,
                                       math.radians(f.bearing_deg), d)
            states[f.name] = plant_model.start_state(xd, yd, thd, float(truth["speed_mps"][0]), 0.0, p)
        dt_us = int(round(1e6 / sc.control_rate_hz))
        substeps = int(round(dt_us * 1e-6 / sc.plant_step_s))
        schedule = sorted(set(t for t in log.times if t >= log.loop_t0_us))
        i_sched = 0
        trace = {n: {"t": [], "sep": [], "bear": [], "tau": [], "sep_est": []} for n in states}
        last_cmd = {n: (0.0, 0.0) for n in states}
        aborted = None
        wall0 = time.perf_counter()
        t = t0
        while t <= int(tt[-1]):
            # the leader: every task time of its log up to now, then its loop's own deadlines
            while i_sched < len(schedule) and schedule[i_sched] <= t:
                clock.set_us(max(clock.now_us(), schedule[i_sched]))
                fleet.network.advance(clock.now_us())
                leader.loop.run_due(clock.now_us())
                i_sched += 1
            clock.set_us(t)
            rates = {n: plant_model.derivative(s, *plant_model.clip_inputs(*last_cmd[n], p), p) for n, s in states.items()}
            fleet.sense(t, states, rates, d)
            leader.loop.run_due(t)
            for name, rt in runtimes.items():
                if name != "leader":
                    rt.loop.run_due(t)
            commands = fleet.plant_inputs(t)
            lx, ly, lh = (float(np.interp(t, tt, truth[k])) for k in ("x_m", "y_m", "heading_rad"))
            lead_est = leader.nav.estimate() if leader.nav.ready else None
            for f in sc.followers:
                own = states[f.name]
                err = formation_errors(lx, ly, lh, own[0], own[1], own[2], f.separation_m, math.radians(f.bearing_deg),
                                       d, f.formation)
                tr = trace[f.name]
                if lead_est is not None:         # against what the leader broadcast of itself
                    e2 = formation_errors(lead_est.state.x_m, lead_est.state.y_m, lead_est.state.heading_rad, own[0],
                                          own[1], own[2], f.separation_m, math.radians(f.bearing_deg), d, f.formation)
                    tr["sep_est"].append(e2.separation_m - f.separation_m)
                tr["t"].append((t - t0) * 1e-6)
                tr["sep"].append(err.separation_m - f.separation_m)
                tr["bear"].append(math.degrees(wrap_angle(err.bearing_rad - math.radians(f.bearing_deg))))
                tr["tau"].append(commands[f.name][0])
                nxt = plant_model.integrate(own, *commands[f.name], p, sc.plant_step_s, substeps)
                if not all(math.isfinite(c) for c in nxt) or abs(nxt[3]) > 60.0:
                    aborted = {"robot": f.name, "t_s": (t - t0) * 1e-6, "reason": "the simulated plant ran away"}
                states[f.name] = nxt
                last_cmd[f.name] = commands[f.name]
            if aborted:
                break
            t += dt_us
        wall_s = time.perf_counter() - wall0
        followers = []
        for f in sc.followers:
            tr = {k: np.asarray(v) for k, v in trace[f.name].items()}
            summary = runtimes[f.name].summary()
            followers.append({
                "name": f.name, "controller": f.controller, "bearing_deg": f.bearing_deg,
                **formation_figures(tr["t"], tr["sep"], tr["bear"], stopped=aborted is not None),
                "separation_error_vs_leader_estimate_rms_last_quarter_m":
                    float(np.sqrt(np.mean(tr["sep_est"][int(0.75 * tr["sep_est"].size):] ** 2))) if tr["sep_est"].size else None,
                "nonfinite_commands": summary["nonfinite_commands"],
                "drive_torque_max_abs_n_m": float(np.max(np.abs(tr["tau"]))),
                "decision": summary["decision"], "events": summary["events"][:20]})
        speed = truth["speed_mps"]
        return {"leader_log": log.robot, "duration_s": (t - t0) * 1e-6, "wall_s": wall_s,
                "leader_speed_mps": {"min": float(speed.min()), "max": float(speed.max()), "mean": float(speed.mean())},
                "leader_estimate": leader.summary()["nav"], "gps_profile": gps_profile,
                "followers": followers, "aborted": aborted}
    finally:
        for rt in runtimes.values():
            rt.close()
        sims.close()

