"""Every formation controller's margins in the honest world (a study, not CI):

    python -m firmware_py.hil.studies.margins [--duration 120] [--controller C ...] [--json F]

Each case is ``hil/scenarios/thesis-fullstack.toml`` (one process, every robot's whole runtime
at the bytes of its device emulators, the world as the scenario makes it: own clocks, radio
jitter and bursty loss, own GPS epochs, actuator errors) with both followers on the controller,
under one of these conditions:

* ``honest``: the scenario as shipped (robots that are not the thesis's, each commissioned in
  its world first: ``docs/commissioning.md``);
* ``delay 100 ms``: every robot's commands reach its wheels 100 ms later than its drawn body's
  (``[fleet] actuation_delay_s`` + 0.1), found by its commissioning;
* ``delay 100 ms, unknown``: every PWM write reaches the Maestro 100 ms late from the start of
  the formation run (an ``actuation_delay`` fault: after the commissioning, which did not see it);
* ``radio 50 ms, 5 % loss``: the radio's latency 50 ms (its jitter and bursts as shipped) and
  5 % of its frames lost, the robots on their shipped defaults (the followed robot's clock found
  by TIMESYNC, the default);
* ``jitter 8 ms``: each wake of each follower's loop is late by a draw of mean 8 ms, up to a
  control period (``tick_jitter``: an exponential truncated at 20 ms);
* ``stall 300 ms / 5 s``: each follower's runtime stops for 300 ms every 5 s from 5 s
  (``loop_stall``) while its devices stream.

A case *meets* the margins when no plant ran away and both followers settled
(``firmware_py.hil.run.results``: within 5 cm / 1 deg from some time on, at least 10 s before
the run's end) with a separation RMS of at most 2 cm and a bearing RMS of at most 0.5 deg over
their settled window.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from firmware_py.hil import SCENARIOS_DIR

SCENARIO = SCENARIOS_DIR / "thesis-fullstack.toml"
CONTROLLERS = ("sdre", "backstepping_nn", "sdre_nn", "lyapunov_nn", "mpc")
SEPARATION_M, BEARING_DEG = 0.02, 0.5
CONDITIONS: dict[str, dict[str, Any]] = {
    "honest": {},
    "delay 100 ms": {"fleet_delay_s": 0.1},
    "delay 100 ms, unknown": {"faults": [{"kind": "actuation_delay", "start_s": 0.0, "latency_s": 0.1}]},
    "radio 50 ms, 5 % loss": {"radio": {"latency_s": 0.05, "loss_fraction": 0.05}},
    "jitter 8 ms": {"faults": [{"kind": "tick_jitter", "start_s": 0.0, "jitter_s": 0.008}]},
    "stall 300 ms / 5 s": {"faults": [{"kind": "loop_stall", "start_s": 5.0, "duration_s": 0.3, "period_s": 5.0}]},
}


def scenario_raw(controller: str, condition: str, duration_s: float) -> dict[str, Any]:
    """The case's scenario, as a TOML document."""
    raw = tomllib.loads(SCENARIO.read_text())
    cond = CONDITIONS[condition]
    raw.update(name=re.sub(r"[^A-Za-z0-9_.-]+", "_", f"margins-{controller}-{condition}"), duration_s=duration_s)
    for f in raw["followers"]:
        f["controller"] = controller
    faults = [dict(f) for f in cond.get("faults", [])]
    for f in faults:
        if f["kind"] != "loop_stall":
            f["duration_s"] = duration_s - f["start_s"]
    if faults:
        raw["faults"] = faults
    if "radio" in cond:
        raw.setdefault("radio", {}).update(cond["radio"])
    if "fleet_delay_s" in cond:
        fleet = raw.setdefault("fleet", {})
        fleet["actuation_delay_s"] = [x + cond["fleet_delay_s"] for x in fleet.get("actuation_delay_s", [0.0, 0.0])]
    return raw


def case(args: tuple[str, str, float]) -> dict[str, Any]:
    from firmware_py.hil import scenario
    from firmware_py.hil.run import sim
    controller, condition, duration_s = args
    run = sim.run(scenario.from_dict(scenario_raw(controller, condition, duration_s), str(SCENARIO)))
    followers = [{"name": f["name"], **{k: f[k] for k in FIGURES}, "along_track_mean_m": f["along_track_error_mean_m"]}
                 for f in run.result["followers"]]
    reacquisitions = {name: r["runtime"]["nav"]["reacquisitions"] for name, r in run.result["robots"].items()}
    meets = run.aborted is None and all(f["converged"] and f["separation_error_rms_settled_m"] <= SEPARATION_M
                                        and f["bearing_error_rms_settled_deg"] <= BEARING_DEG for f in followers)
    return {"controller": controller, "condition": condition, "duration_s": duration_s, "followers": followers,
            "reacquisitions": reacquisitions, "aborted": run.aborted["reason"] if run.aborted else None,
            "meets": meets}


FIGURES = ("separation_error_rms_settled_m", "bearing_error_rms_settled_deg", "separation_error_rms_last_quarter_m",
           "bearing_error_rms_last_quarter_deg", "settling_time_s", "converged")


def _cell(f: dict[str, Any]) -> str:
    if f["converged"]:
        return f"{_length(f['separation_error_rms_settled_m'])} {f['bearing_error_rms_settled_deg']:.2f}°"
    return (f"not settled ({_length(f['separation_error_rms_last_quarter_m'])} "
            f"{f['bearing_error_rms_last_quarter_deg']:.2f}° last quarter)")


def _length(m: float) -> str:
    return f"{1000 * m:.1f} mm" if m < 1.0 else f"{m:.1f} m"


def table(rows: list[dict[str, Any]]) -> str:
    conditions = list(dict.fromkeys(r["condition"] for r in rows))
    lines = ["| controller | " + " | ".join(conditions) + " |", "|---|" + "---|" * len(conditions)]
    for c in dict.fromkeys(r["controller"] for r in rows):
        cells = []
        for cond in conditions:
            r = next(x for x in rows if x["controller"] == c and x["condition"] == cond)
            if r["aborted"]:
                cells.append("**ran away**")
                continue
            text = " / ".join(_cell(f) for f in r["followers"])
            cells.append(text if r["meets"] else f"**{text}**")
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--controller", action="append", choices=CONTROLLERS)
    ap.add_argument("--condition", action="append", choices=list(CONDITIONS))
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    cases = [(c, cond, args.duration) for c in (args.controller or CONTROLLERS)
             for cond in (args.condition or CONDITIONS)]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows = list(pool.map(case, cases))
    print(table(rows))
    print(f"\nf1 / f2 separation and bearing RMS over their settled window, {args.duration:g} s runs, one process, "
          f"the honest world; bold: misses {1000 * SEPARATION_M:g} mm or {BEARING_DEG:g} deg, or did not settle")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    from firmware_py.kernel.process import limit_blas_threads
    limit_blas_threads()
    sys.exit(main())
