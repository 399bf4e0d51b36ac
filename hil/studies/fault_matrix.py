"""The fault matrix (``python -m firmware_py faults``): every shipped fault on the full-stack
thesis fleet for every controller, one table, and a verdict.

Each case is ``hil/scenarios/thesis-fullstack.toml`` with both followers on the controller and
one ``[[faults]]`` entry at 20 s (on every follower), run for the fault, then 20 s more. A
case fails on a non-finite command, a collision (two robots' centres closer than one vehicle
length, at any time) or a behaviour other than the documented one (``firmware_py.hil.world.faults``); the
command exits 1 if any case failed. ``--quick`` runs the rows CI runs.
"""

from __future__ import annotations

import os
import tomllib
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from firmware_py.hil import SCENARIOS_DIR
from firmware_py.controllers import CONTROLLER_NAMES, FORMATION_CONTROLLERS

SCENARIO = SCENARIOS_DIR / "thesis-fullstack.toml"
START_S, AFTER_S = 20.0, 20.0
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
QUICK = [(0, "sdre"), (1, "sdre"), (5, "sdre"), (6, "sdre"), (9, "sdre"), (11, "sdre")]
CONTROLLERS = CONTROLLER_NAMES


def case_scenario(fault: dict[str, Any], controller: str):
    from firmware_py.hil import scenario
    raw = tomllib.loads(SCENARIO.read_text())
    raw["name"] = f"fault-{fault['kind']}-{fault['duration_s']:g}s-{controller}"
    raw["duration_s"] = START_S + fault["duration_s"] + AFTER_S
    for f in raw["followers"]:
        f["controller"] = controller
    raw["faults"] = [{"start_s": START_S, **fault}]
    if fault["kind"] == "leader_spoof":
        raw["radio"]["signing"] = True          # the fleet signs; the attacker has no key
    return scenario.from_dict(raw, str(SCENARIO))


def run_case(args: tuple[int, str]) -> dict[str, Any]:
    from firmware_py.hil.run import sim
    index, controller = args
    fault = SUITE[index]
    run = sim.run(case_scenario(fault, controller))
    res = run.result
    length = run.scenario.plant.length_m
    followers = res["followers"]
    faults = res.get("faults", [])
    nonfinite = sum(f["nonfinite_commands"] or 0 for f in followers)
    behaviours = sorted({f["action"] for f in faults})
    as_expected = all(f["as_expected"] for f in faults)
    det = [f["detected_after_s"] for f in faults if f["detected_after_s"] is not None]
    rec = [f["recovered_after_s"] for f in faults if f["recovered_after_s"] is not None]
    min_sep = res["min_separation_between_robots_m"]
    problems = []
    if nonfinite:
        problems.append(f"{nonfinite} non-finite commands")
    if min_sep < length:
        problems.append(f"collision: {min_sep:.2f} m between centres")
    if not as_expected:
        problems.append(f"behaviour {behaviours}, documented {faults[0]['expected'] if faults else '?'}")
    if run.aborted:
        problems.append(run.aborted["reason"])
    return {"fault": fault["kind"], "duration_s": fault["duration_s"], "controller": controller,
            "behaviour": "/".join(behaviours), "expected": "/".join(faults[0]["expected"]) if faults else "",
            "detected_after_s": max(det) if det else None, "recovered_after_s": max(rec) if rec else None,
            "min_separation_m": min_sep, "worst_command_n_m": max(f["drive_torque_max_abs_n_m"] for f in followers),
            "worst_steer_rad": max(f["steer_command_max_abs_rad"] for f in followers),
            "separation_error_rms_m": max(f["separation_error_rms_m"] for f in followers),
            "nonfinite_commands": nonfinite, "passed": not problems, "problems": problems}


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
    lines = ["| fault | controller | behaviour (documented) | detected after (s) | recovered after (s) | "
             "min separation (m) | worst torque (N m) / steering (rad) | non-finite | verdict |",
             "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['fault']} {r['duration_s']:g} s | {r['controller']} | {r['behaviour']} ({r['expected']}) | "
                     f"{s(r['detected_after_s'])} | {s(r['recovered_after_s'])} | {r['min_separation_m']:.2f} | "
                     f"{r['worst_command_n_m']:.1f} / {r['worst_steer_rad']:.2f} | {r['nonfinite_commands']} | "
                     f"{'pass' if r['passed'] else 'FAIL: ' + '; '.join(r['problems'])} |")
    return "\n".join(lines)
