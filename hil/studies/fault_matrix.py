"""The fault matrix (``python -m firmware_py faults``): every shipped fault on the full-stack
thesis fleet for every controller, one table, and a verdict.

Each case is ``hil/scenarios/thesis-fullstack.toml`` with both followers on the controller and
one ``[[faults]]`` entry at 20 s (on every follower), run for the fault, then 20 s more. A
case fails on

* a non-finite command, or a collision (two robots' centres closer than one vehicle length,
  at any time);
* a behaviour other than the documented one (``firmware_py.hil.world.faults``);
* a fault whose measured effect is not the configured one (its report's ``effect_problem``);
* for the behaviours after which the formation should come back by itself (continue,
  predict, reject, manual), a formation not back within ``RECOVER_WITHIN_S`` of the fault's
  end: every follower within ``SEPARATION_BACK_M`` and ``BEARING_BACK_DEG`` of its place for
  ``HOLD_S``. It is judged where the formation held those bounds through the 10 s before the
  fault (a law still settling then, as ``offset_p`` on its way to its 1.7 m offset, has no
  formation to come back to: its row says "not held before"). After a stop the robot waits
  for its operator (or, after a blackout's controlled stop, for a leader now far ahead), so
  the time back is reported, not required.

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

SCENARIO = SCENARIOS_DIR / "thesis-fullstack.toml"
START_S, AFTER_S = 20.0, 20.0
# "back in formation": the bounds the kill -9 report uses (firmware_py.hil.run.results)
SEPARATION_BACK_M = results.FORMATION_BACK_SEPARATION_M
BEARING_BACK_DEG = results.FORMATION_BACK_BEARING_DEG
HOLD_S = results.FORMATION_BACK_DWELL_S
RECOVER_WITHIN_S = 15.0
RECOVERING = {"continue", "predict", "reject", "manual"}
SUITE: list[dict[str, Any]] = [
    {"kind": "radio_blackout", "duration_s": 1.0},
    {"kind": "radio_blackout", "duration_s": 5.0},
    {"kind": "radio_blackout", "duration_s": 30.0},
    {"kind": "latency_spike", "duration_s": 0.5, "latency_s": 0.5},
    {"kind": "radio_loss", "duration_s": 20.0, "loss_fraction": 0.3},
    {"kind": "leader_spoof", "duration_s": 10.0},
    {"kind": "gps_loss", "duration_s": 10.0},
    {"kind": "gps_loss", "duration_s": 60.0},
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
    raw["duration_s"] = START_S + fault["duration_s"] + AFTER_S
    for f in raw["followers"]:
        f.update(controller=controller, **follower_keys)
    raw["faults"] = [{"start_s": START_S, **fault}]
    if fault["kind"] == "leader_spoof":
        raw["radio"]["signing"] = True          # the fleet signs; the attacker has no key
    return scenario.from_dict(raw, str(SCENARIO))


def formation_ok(run) -> np.ndarray:
    """Per tick: every follower within ``SEPARATION_BACK_M`` and ``BEARING_BACK_DEG``."""
    t = np.asarray(run.t_s)
    ok = np.ones(t.size, dtype=bool)
    for trace in run.followers:
        sep, bearing = results.follower_errors(trace)
        n = min(t.size, sep.size)
        ok[:n] &= (np.abs(sep[:n]) <= SEPARATION_BACK_M) & (np.abs(bearing[:n]) <= BEARING_BACK_DEG)
        ok[n:] = False
    return ok


def back_in_formation_after_s(t: np.ndarray, ok: np.ndarray, end_s: float) -> float | None:
    """From ``end_s``, how long until ``ok`` holds for ``HOLD_S`` (None: not within the run)."""
    since = None
    for i in np.nonzero(t >= end_s)[0]:
        if not ok[i]:
            since = None
        elif since is None:
            since = t[i]
        if since is not None and t[i] - since >= HOLD_S:
            return float(since - end_s)
    return None


def run_case(args: tuple[int, str] | tuple[int, str, dict[str, Any]]) -> dict[str, Any]:
    """One row: ``(index in SUITE, controller)``, or with more follower keys (``case_scenario``)."""
    from firmware_py.hil.run import sim
    from firmware_py.hil.world.faults import WATCH_AFTER_S
    index, controller, *keys = args
    fault = SUITE[index]
    run = sim.run(case_scenario(fault, controller, **(keys[0] if keys else {})))
    res = run.result
    length = run.scenario.plant.length_m
    followers = res["followers"]
    faults = res.get("faults", [])
    nonfinite = sum(f["nonfinite_commands"] or 0 for f in followers)
    behaviours = sorted({f["action"] for f in faults})
    as_expected = all(f["as_expected"] for f in faults)
    det = [f["detected_after_s"] for f in faults if f["detected_after_s"] is not None]
    end_s = START_S + fault["duration_s"]
    t = np.asarray(run.t_s)
    ok = formation_ok(run)
    held_before = bool(ok[(t >= START_S - 10.0) & (t < START_S)].all())
    back = back_in_formation_after_s(t, ok, end_s)
    window = (np.asarray(run.t_s) >= START_S) & (np.asarray(run.t_s) <= end_s + WATCH_AFTER_S)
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
    if held_before and set(behaviours) <= RECOVERING and (back is None or back > RECOVER_WITHIN_S):
        problems.append(f"formation not back within {SEPARATION_BACK_M:g} m / {BEARING_BACK_DEG:g} deg "
                        f"{RECOVER_WITHIN_S:g} s after the fault")
    if run.aborted:
        problems.append(run.aborted["reason"])
    return {"fault": fault["kind"], "duration_s": fault["duration_s"], "controller": controller,
            "behaviour": "/".join(behaviours), "expected": "/".join(faults[0]["expected"]) if faults else "",
            "effect": effect_text(faults[0]) if faults else "",
            "detected_after_s": max(det) if det else None, "back_after_s": back, "held_before": held_before,
            "min_separation_m": min_sep, "worst_command_n_m": worst_tau, "worst_steer_rad": worst_steer,
            "separation_error_rms_last_quarter_m": max(f["separation_error_rms_last_quarter_m"] for f in followers),
            "nonfinite_commands": nonfinite, "passed": not problems, "problems": problems}


def _worst_in(values: np.ndarray, window: np.ndarray) -> float:
    """The largest magnitude of ``values`` at the ticks ``window`` selects (0 if none)."""
    return float(np.nanmax(np.abs(values[window[:values.size]]), initial=0.0))


def effect_text(report: dict[str, Any]) -> str:
    """A fault report's measured effect, short (the first target's)."""
    a = report["applied"]
    if "loss_fraction" in a:
        share = "—" if a["loss_fraction"] is None else f"{a['loss_fraction']:.2f}"
        return f"{a['dropped']}/{a['frames']} frames dropped ({share})"
    parts = []
    for key, value in a.items():
        if key == "by_device" or value is None:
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
    workers = workers or os.cpu_count() or 1
    if workers == 1:
        return [run_case(c) for c in cases]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        rows = []
        for row in pool.map(run_case, cases):
            rows.append(row)
            if progress:
                print(f"  {row['fault']} {row['duration_s']:g} s, {row['controller']}: {row['behaviour']}"
                      f"{'' if row['passed'] else '  FAILED: ' + '; '.join(row['problems'])}", flush=True)
        return rows


def table(rows: list[dict[str, Any]]) -> str:
    def s(x, fmt="{:.2f}"):
        return "—" if x is None else fmt.format(x)
    lines = ["| fault | controller | measured effect | behaviour (documented) | detected after (s) | "
             "formation back after (s) | min separation (m) | worst torque (N m) / steering (rad) | non-finite | verdict |",
             "|---|---|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['fault']} {r['duration_s']:g} s | {r['controller']} | {r['effect']} | "
                     f"{r['behaviour']} ({r['expected']}) | "
                     f"{s(r['detected_after_s'])} | {s(r['back_after_s']) if r['held_before'] else 'not held before'} | "
                     f"{r['min_separation_m']:.2f} | "
                     f"{r['worst_command_n_m']:.1f} / {r['worst_steer_rad']:.2f} | {r['nonfinite_commands']} | "
                     f"{'pass' if r['passed'] else 'FAIL: ' + '; '.join(r['problems'])} |")
    return "\n".join(lines)
