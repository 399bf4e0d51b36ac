"""Every controller against tighter actuators, where constraints matter most (a study, not CI):

    python -m firmware_py.hil.studies.limits_sweep [--slew 8 5 3 2] [--steer 0.6 0.3 0.1 0.05]
                              [--scenario thesis-sec5 figure8 figure8-tight] [--workers N] [--json F]

Truth mode, 50 Hz: each shipped scenario named, each controller, with the steering's slew limit
(rad/s) and then its angle limit (rad) set lower, both in the plant and in the robots'
configuration (``[robot.vehicle]``: a robot knows its own actuators' limits; the guard and a
law that plans with them, ``mpc``, use them). The scenarios' settled steering is under
0.03 rad (figure8-tight's 30 m lobes): the angle limits of 0.1 and 0.05 rad bind in the
start-up transient and at every change of lobe. One cell per run: the worst follower's
separation RMS (mm) and bearing RMS (deg) over its settled window (``firmware_py.hil.run.results``),
or "not settled" with its RMS over the last quarter of the run, or "ran away" when the runner
stopped a plant that ran away.
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from firmware_py.controllers import CONTROLLER_NAMES
from firmware_py.hil import scenario as scenario_mod
from firmware_py.hil import studies
from firmware_py.hil.run import results, sim


def limited(sc: scenario_mod.Scenario, slew_radps: float | None = None, steer_rad: float | None = None
            ) -> scenario_mod.Scenario:
    """``sc`` with the plant's and the robots' steering limits lowered (None: as it is)."""
    plant, vehicle = sc.plant, sc.robot.vehicle
    if slew_radps is not None:
        plant = dataclasses.replace(plant, steer_rate_limit_radps=slew_radps)
        vehicle = dataclasses.replace(vehicle, steer_rate_limit_radps=slew_radps)
    if steer_rad is not None:
        plant = dataclasses.replace(plant, steer_limit_rad=steer_rad)
        vehicle = dataclasses.replace(vehicle, steer_limit_rad=steer_rad)
    return dataclasses.replace(sc, plant=plant, robot=dataclasses.replace(sc.robot, vehicle=vehicle))


def cell(result: dict[str, Any]) -> dict[str, Any]:
    if result.get("aborted"):
        return {"lost": True}
    followers = result["followers"]
    settled = all(f["converged"] for f in followers)
    worst = max(followers, key=lambda f: (results.worst_rms(f), f["separation_error_rms_last_quarter_m"]))
    return {"lost": False, "settled": settled,
            "separation_rms_mm": 1e3 * worst["separation_error_rms_settled_m"] if settled else None,
            "bearing_rms_deg": worst["bearing_error_rms_settled_deg"] if settled else None,
            "separation_rms_last_quarter_mm": 1e3 * max(f["separation_error_rms_last_quarter_m"] for f in followers),
            "bearing_rms_last_quarter_deg": max(f["bearing_error_rms_last_quarter_deg"] for f in followers)}


def _cell_of(sc: scenario_mod.Scenario) -> dict[str, Any]:
    return cell(sim.run(sc).result)


def run(scenarios: list[str], slews: list[float], steers: list[float], workers: int = 1) -> dict[str, Any]:
    rows: list[dict[str, Any]] = []
    jobs = []
    for name in scenarios:
        base = scenario_mod.load(scenario_mod.resolve(name))
        for kind, values in (("slew_radps", slews), ("steer_limit_rad", steers)):
            for value in values:
                sc = limited(base, slew_radps=value) if kind == "slew_radps" else limited(base, steer_rad=value)
                rows.append({"scenario": name, "limit": kind, "value": value})
                jobs.extend((rows[-1], c, sc.with_controller(c)) for c in CONTROLLER_NAMES)
    with ProcessPoolExecutor(max_workers=workers) as pool:       # each run deterministic: any order
        for (row, controller, _), out in zip(jobs, pool.map(_cell_of, [sc for _, _, sc in jobs])):
            row[controller] = out
    return {"controllers": list(CONTROLLER_NAMES), "rows": rows}


def _cell_text(c: dict[str, Any]) -> str:
    if c["lost"]:
        return "**ran away**"
    last = c["separation_rms_last_quarter_mm"]
    if last >= 1000.0:                            # off by a metre or more: the formation is lost
        return f"**not settled ({last / 1000:.1f} m)**"
    if not c["settled"]:
        return f"not settled ({last:.1f} / {c['bearing_rms_last_quarter_deg']:.3f})"
    return f"{c['separation_rms_mm']:.1f} / {c['bearing_rms_deg']:.3f}"


def markdown(out: dict[str, Any]) -> str:
    ctl = out["controllers"]
    lines = ["cells: worst follower's separation RMS (mm) / bearing RMS (deg) over the settled window, or \"not settled\" "
             "with the last 25 % of the run; bold: a metre or more off, or the plant ran away", "",
             "| scenario | limit | " + " | ".join(ctl) + " |", "|---|---|" + "---:|" * len(ctl)]
    for r in out["rows"]:
        unit = "rad/s slew" if r["limit"] == "slew_radps" else "rad steering"
        cells = [_cell_text(r[c]) for c in ctl]
        lines.append(f"| {r['scenario']} | {r['value']:g} {unit} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = studies.parser("firmware_py.hil.studies.limits_sweep", __doc__)
    parser.add_argument("--slew", type=float, nargs="+", default=[8.0, 5.0, 3.0, 2.0])
    parser.add_argument("--steer", type=float, nargs="+", default=[0.6, 0.3, 0.1, 0.05])
    parser.add_argument("--scenario", nargs="+", default=["thesis-sec5", "figure8", "figure8-tight"])
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    out = run(args.scenario, args.slew, args.steer, args.workers)
    return studies.finish(out, args.json, markdown(out))


if __name__ == "__main__":
    raise SystemExit(main())
