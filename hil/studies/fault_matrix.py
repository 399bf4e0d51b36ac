"""The fault matrix (``python -m firmware_py faults``): every shipped fault on the full-stack
thesis fleet for every controller, one table, and a verdict.

Each case is ``hil/scenarios/thesis-fullstack.toml`` with both followers on the controller and
one ``[[faults]]`` entry at 20 s (on every follower), run for the fault, then ``AFTER_S`` more
(a lap of the leader's circle more where the followers wait for the leader to come round). An
operator watches: a follower still stopped ``OPERATOR_AFTER_S`` after the fault's end, its
mode set to stop (a failsafe that does not resume by itself: ``resume_imu``, ``resume_gps``,
``resume_actuator`` off), is commanded back to follow, once a second, as a base station would
(a MAVLink SET_MODE over the radio, signed where the fleet signs). A case fails on

* a non-finite command, or a collision (two robots' centres closer than one vehicle length,
  at any time);
* a behaviour other than the documented one (``firmware_py.hil.run.fault_report``);
* a fault whose effect, measured at the robot, is not the configured one (its report's
  ``effect_problem``);
* a formation not back within ``RECOVER_WITHIN_S`` of the moment every follower runs again
  after the fault (at its end, or when it resumed by itself or on the operator's command):
  *back* is the first instant from which ``BACK_WINDOW_S`` of every follower's separation and
  bearing errors have an RMS within the bound: the margins the docs claim for the honest world
  (``firmware_py.hil.studies.margins``: 2 cm and 0.5 deg), or, where the same fleet without the
  fault holds looser than that over the same window (``offset_p`` on its way to its 1.7 m
  offset), 1.25 times that fault-free RMS (``fault_free``: the case without its fault). A
  follower that never runs again within the run is not back.

The worst commands are taken over the fault and the 5 s after it, not the start-up. The
command exits 1 if any case failed. ``--quick`` runs the rows CI runs.
"""

from __future__ import annotations

import os
import tomllib
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
from firmware_py.controllers import CONTROLLER_NAMES, FORMATION_CONTROLLERS
from firmware_py.hil import SCENARIOS_DIR
from firmware_py.hil.run import results
from firmware_py.hil.studies.margins import BEARING_DEG as MARGIN_BEARING_DEG, SEPARATION_M as MARGIN_SEPARATION_M

SCENARIO = SCENARIOS_DIR / "thesis-fullstack.toml"
START_S, AFTER_S = 20.0, 40.0
LAP_S = 80.0                     # the leader's 60 m circle at 5 m/s takes 75 s: a follower left behind waits this long
OPERATOR_AFTER_S = 2.0
RECOVER_WITHIN_S = 30.0
BACK_WINDOW_S = 5.0
OWN_LEVEL = 1.25                 # a follower looser than the margins before the fault: back within this times its level
# "after_s": the case runs on this long after the fault (default AFTER_S)
SUITE: list[dict[str, Any]] = [
    {"kind": "radio_blackout", "duration_s": 1.0},
    {"kind": "radio_blackout", "duration_s": 5.0},
    {"kind": "radio_blackout", "duration_s": 30.0, "after_s": AFTER_S + LAP_S},
    {"kind": "latency_spike", "duration_s": 0.5, "latency_s": 0.5},
    {"kind": "radio_loss", "duration_s": 20.0, "loss_fraction": 0.3},
    {"kind": "leader_spoof", "duration_s": 10.0},
    {"kind": "gps_loss", "duration_s": 10.0},
    {"kind": "gps_loss", "duration_s": 60.0, "after_s": AFTER_S + LAP_S},
    {"kind": "imu_loss", "duration_s": 2.0},
    {"kind": "encoder_stuck", "duration_s": 5.0},
    {"kind": "encoder_glitch", "duration_s": 5.0},
    {"kind": "actuator_link_loss", "duration_s": 2.0},
    {"kind": "mnav_garbage", "duration_s": 5.0},
    {"kind": "manual_override", "duration_s": 3.0},
]
QUICK = [(0, "sdre"), (1, "sdre"), (4, "sdre"), (5, "sdre"), (6, "sdre"), (9, "sdre"), (11, "sdre")]
CONTROLLERS = CONTROLLER_NAMES


def case_scenario(fault: dict[str, Any], controller: str, **follower_keys: Any):
    """The case's scenario; ``follower_keys``: more ``[[followers]]`` keys for every follower."""
    from firmware_py.hil import scenario
    raw = tomllib.loads(SCENARIO.read_text())
    raw["name"] = f"fault-{fault['kind']}-{fault['duration_s']:g}s-{controller}"
    raw["duration_s"] = START_S + fault["duration_s"] + after_s(fault)
    fault = {k: v for k, v in fault.items() if k != "after_s"}
    for f in raw["followers"]:
        f.update(controller=controller, **follower_keys)
    raw["faults"] = [{"start_s": START_S, **fault}]
    if fault["kind"] == "leader_spoof":
        raw["radio"]["signing"] = True          # the fleet signs; the attacker has no key
    return scenario.from_dict(raw, str(SCENARIO))


def after_s(fault: dict[str, Any]) -> float:
    return fault.get("after_s", AFTER_S)


class Operator:
    """``sim.run``'s inject hook: every tick, each follower's supervisor decision noted; from
    ``OPERATOR_AFTER_S`` after ``end_s``, a follower stopped with its mode at stop commanded
    back to follow, once a second (SET_MODE, Rover's FOLLOW), from a base station (system 255)
    over the radio, signed with ``key`` where the fleet signs."""

    def __init__(self, end_s: float, followers: list[str], system_ids: dict[str, int], key: bytes | None) -> None:
        from firmware_py.drivers.radio.mavlink import MavCodec
        from firmware_py.hil.run.fullstack import SIM_EPOCH_UNIX_US
        self.end_us, self.followers, self.ids = int(end_s * 1e6), followers, system_ids
        self._codec = MavCodec(255, 190, key=key)
        self._epoch_us = SIM_EPOCH_UNIX_US
        self._last_sent: dict[str, int] = {}
        self.commanded: dict[str, float] = {}          # follower -> when first commanded (s)
        self.running: dict[str, list[bool]] = {f: [] for f in followers}

    def __call__(self, t_us: int, stack) -> None:
        from firmware_py.drivers.radio.mavlink import MAV
        from firmware_py.onboard.modes import MODES
        for name in self.followers:
            robot = stack.runtimes[name].robot
            d = robot.supervisor.decision
            self.running[name].append(d.action == "run" and d.mode == "follower")
            if t_us < self.end_us + int(OPERATOR_AFTER_S * 1e6) or robot.supervisor.requested != "stop":
                continue
            if t_us - self._last_sent.get(name, -10**9) < 1_000_000:
                continue
            self._last_sent[name] = t_us
            self.commanded.setdefault(name, t_us * 1e-6)
            self._codec.set_time(self._epoch_us + t_us)
            msg = MAV.MAVLink_set_mode_message(self.ids[name], MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                               MODES["follower"].rover_number)
            stack.network.inject(self._codec.encode(msg), to=name)


def error_rms_windows(t: np.ndarray, err: np.ndarray, window_s: float) -> np.ndarray:
    """Per tick, the RMS of ``err`` over the ``window_s`` from it on (NaN where the run ends first)."""
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    n = int(round(window_s / dt))
    sq = np.concatenate(([0.0], np.cumsum(np.nan_to_num(np.square(err), nan=np.inf))))
    out = np.full(t.size, np.nan)
    if t.size >= n:
        out[:t.size - n + 1] = np.sqrt((sq[n:] - sq[:-n]) / n)
    return out


Errors = dict[str, tuple[np.ndarray, np.ndarray]]     # follower -> (separation error m, bearing error deg) per tick


def errors(run) -> Errors:
    n = np.asarray(run.t_s).size
    return {tr.name: tuple(e[:n] for e in results.follower_errors(tr)) for tr in run.followers}


def fault_free(controller: str, duration_s: float, keys: dict[str, Any] | None = None) -> Errors:
    """The fleet of the cases without a fault, on ``controller``, for ``duration_s``: what a
    follower's recovery is set against."""
    import dataclasses

    from firmware_py.hil.run import sim
    sc = case_scenario(SUITE[0], controller, **(keys or {}))
    return errors(sim.run(dataclasses.replace(sc, faults=(), duration_s=duration_s, name=f"fault-free-{controller}")))


def recovery(t: np.ndarray, faulted: Errors, free: Errors, resumed_s: float | None) -> dict[str, Any]:
    """When the formation is back after the fault (see the module docstring): the bound each
    follower is held to, and the time from the resume to being back (None: not within the run)."""
    inside = np.ones(t.size, dtype=bool)
    loosest: dict[str, dict[str, float]] = {}
    for name, (sep, bearing) in faulted.items():
        ok = np.ones(t.size, dtype=bool)
        for err, free_err, margin, key in ((sep, free[name][0], MARGIN_SEPARATION_M, "separation_m"),
                                           (bearing, free[name][1], MARGIN_BEARING_DEG, "bearing_deg")):
            n = min(t.size, free_err.size)
            bound = np.full(t.size, np.nan)
            bound[:n] = np.maximum(margin, OWN_LEVEL * error_rms_windows(t[:n], free_err[:n], BACK_WINDOW_S))
            ok &= error_rms_windows(t, err, BACK_WINDOW_S) <= bound
            after = bound[t >= (resumed_s if resumed_s is not None else t[-1])]
            loosest.setdefault(name, {})[key] = float(np.nanmax(after)) if np.isfinite(after).any() else margin
        inside &= ok
    back = None
    if resumed_s is not None:
        idx = np.nonzero(inside & (t >= resumed_s))[0]
        back = float(t[idx[0]] - resumed_s) if idx.size else None
    return {"bounds": loosest, "back_after_resume_s": back}


def run_case(args: tuple[int, str] | tuple[int, str, dict[str, Any]], free: Errors | None = None) -> dict[str, Any]:
    """One row: ``(index in SUITE, controller)``, or with more follower keys (``case_scenario``);
    ``free``: the fault-free fleet's errors (``fault_free``; run here when not given)."""
    from firmware_py.hil.run import sim
    from firmware_py.hil.run.fault_report import WATCH_AFTER_S
    index, controller, *keys = args
    fault = SUITE[index]
    sc = case_scenario(fault, controller, **(keys[0] if keys else {}))
    if free is None:
        free = fault_free(controller, sc.duration_s, keys[0] if keys else None)
    end_s = START_S + fault["duration_s"]
    followers = [f.name for f in sc.followers]
    operator = Operator(end_s, followers, sim.system_ids(sc), sim.fleet_key(sc))
    run = sim.run(sc, inject=operator)
    res = run.result
    length = run.scenario.plant.length_m
    faults = res.get("faults", [])
    nonfinite = sum(f["nonfinite_commands"] or 0 for f in res["followers"])
    behaviours = sorted({f["action"] for f in faults})
    as_expected = all(f["as_expected"] for f in faults)
    det = [f["detected_after_s"] for f in faults if f["detected_after_s"] is not None]
    t = np.asarray(run.t_s)
    # every follower runs again: the first tick from the fault's end on at which all of them run
    running = np.all([np.asarray(operator.running[n][:t.size]) for n in followers], axis=0)
    again = np.nonzero(running & (t >= end_s))[0]
    resumed_s = float(t[again[0]]) if again.size else None
    how = "operator" if operator.commanded else ("automatic" if resumed_s is not None and resumed_s > end_s + 0.1 else "")
    rec = recovery(t, errors(run), free, resumed_s)
    back = rec["back_after_resume_s"]
    window = (t >= START_S) & (t <= end_s + WATCH_AFTER_S)
    worst_tau = max(_worst_in(tr.array("tau_n_m"), window) for tr in run.followers)
    worst_steer = max(_worst_in(tr.array("steer_cmd_rad"), window) for tr in run.followers)
    min_sep = res["min_separation_between_robots_m"]
    problems = []
    if nonfinite:
        problems.append(f"{nonfinite} non-finite commands")
    if min_sep < length:
        problems.append(f"collision: {min_sep:.2f} m between centres")
    if not as_expected:
        problems.append(f"behaviour {behaviours}, documented {faults[0]['expected'] if faults else '?'}")
    problems += sorted({f["effect_problem"] for f in faults if f["effect_problem"]})
    if resumed_s is None:
        problems.append("a follower never ran again after the fault")
    elif back is None or back > RECOVER_WITHIN_S:
        problems.append(f"formation not back within {RECOVER_WITHIN_S:g} s of the resume"
                        + ("" if back is None else f" ({back:.1f} s)"))
    if run.aborted:
        problems.append(run.aborted["reason"])
    return {"fault": fault["kind"], "duration_s": fault["duration_s"], "controller": controller,
            "behaviour": "/".join(behaviours), "expected": "/".join(faults[0]["expected"]) if faults else "",
            "effect": effect_text(faults[0]) if faults else "",
            "detected_after_s": max(det) if det else None,
            "resumed_after_s": None if resumed_s is None else resumed_s - end_s, "resumed_by": how,
            "back_after_s": back, "bounds": rec["bounds"],
            "min_separation_m": min_sep, "worst_command_n_m": worst_tau, "worst_steer_rad": worst_steer,
            "separation_error_rms_last_quarter_m": max(f["separation_error_rms_last_quarter_m"] for f in res["followers"]),
            "nonfinite_commands": nonfinite, "passed": not problems, "problems": problems}


def _worst_in(values: np.ndarray, window: np.ndarray) -> float:
    """The largest magnitude of ``values`` at the ticks ``window`` selects (0 if none)."""
    return float(np.nanmax(np.abs(values[window[:values.size]]), initial=0.0))


def effect_text(report: dict[str, Any]) -> str:
    """A fault report's effect as the robot saw it, short (the first target's)."""
    parts = []
    for key, value in report["effect"].items():
        if value is None:
            continue
        parts.append(f"{key.replace('_', ' ')} {value:.3g}" if isinstance(value, float) else f"{key.replace('_', ' ')} {value}")
    return ", ".join(parts)


def run(controllers: tuple[str, ...] = CONTROLLERS, quick: bool = False, workers: int | None = None,
        progress: bool = False) -> list[dict[str, Any]]:
    for c in controllers:
        if c not in FORMATION_CONTROLLERS:
            raise ValueError(f"unknown controller {c!r}")
    cases = [c for c in QUICK if c[1] in controllers] if quick else \
        [(i, c) for i in range(len(SUITE)) for c in controllers]
    # each controller's fault-free fleet once, as long as its longest case
    longest = {c: max(START_S + SUITE[i]["duration_s"] + after_s(SUITE[i]) for i, k in cases if k == c)
               for c in dict.fromkeys(c for _, c in cases)}
    workers = workers or os.cpu_count() or 1
    if workers == 1:
        free = {c: fault_free(c, d) for c, d in longest.items()}
        return [run_case(c, free[c[1]]) for c in cases]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        free = dict(zip(longest, pool.map(fault_free, longest, longest.values())))
        rows = []
        for row in pool.map(run_case, cases, [free[c] for _, c in cases]):
            rows.append(row)
            if progress:
                print(f"  {row['fault']} {row['duration_s']:g} s, {row['controller']}: {row['behaviour']}"
                      f"{'' if row['passed'] else '  FAILED: ' + '; '.join(row['problems'])}", flush=True)
        return rows


def table(rows: list[dict[str, Any]]) -> str:
    def s(x, fmt="{:.2f}"):
        return "—" if x is None else fmt.format(x)
    lines = ["| fault | controller | effect at the robot | behaviour (documented) | detected after (s) | "
             "running again after (s) | formation back after (s) | min separation (m) | "
             "worst torque (N m) / steering (rad) | non-finite | verdict |",
             "|---|---|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        resumed = s(r["resumed_after_s"], "{:.1f}") + (f" ({r['resumed_by']})" if r["resumed_by"] else "")
        lines.append(f"| {r['fault']} {r['duration_s']:g} s | {r['controller']} | {r['effect']} | "
                     f"{r['behaviour']} ({r['expected']}) | "
                     f"{s(r['detected_after_s'])} | {resumed} | {s(r['back_after_s'], '{:.1f}')} | "
                     f"{r['min_separation_m']:.2f} | "
                     f"{r['worst_command_n_m']:.1f} / {r['worst_steer_rad']:.2f} | {r['nonfinite_commands']} | "
                     f"{'pass' if r['passed'] else 'FAIL: ' + '; '.join(r['problems'])} |")
    return "\n".join(lines)
