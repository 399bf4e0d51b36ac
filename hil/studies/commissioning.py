"""What commissioning finds against the world's truth (a study, not CI):

    python -m firmware_py.hil.studies.commissioning [--robots 20] [--plant thesis] [--plant single_track]
        [--workers 2] [--json F]

Each case is ``hil/scenarios/thesis-fullstack.toml`` (its ``[fleet]`` and ``[actuators]``
spreads: robots that are not the defaults) at a seed of its own, on a plant, every robot of it
commissioned in its world (``firmware_py.hil.run.commission``). Seeds 1, 2, ... give three new
robots each until ``--robots`` robots per plant. Each identified value is set against what the
world holds (``commission.truth``: the body and devices as drawn, the servo frame's wait as the
run measured it, what the tires add at the drive's speeds as the same fit finds it on the noise-
free plant) with its error and whether the truth lies inside the interval the robot stated.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from firmware_py.hil import SCENARIOS_DIR

SCENARIO = SCENARIOS_DIR / "thesis-fullstack.toml"
PLANTS = ("thesis", "single_track")
# the values the robot identifies and the world has a truth for, in the table's order
PARAMETERS = ("wheel_radius_m", "gps_latency_s", "steer_gain", "steer_trim_rad", "steer_tau_s", "actuation_latency_s",
              "cruise_steer_gain", "cruise_steer_tau_s", "cruise_actuation_latency_s", "effective_mass_kg",
              "rolling_resistance_n", "viscous_resistance_n_per_mps", "drive_deadband")
COVERAGE_GOAL = 0.9


def case(args: tuple[str, int]) -> list[dict[str, Any]]:
    """One seed's robots on one plant: every parameter of each, found and true."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from firmware_py.hil import scenario as scenario_mod
    from firmware_py.hil.run import commission
    plant, seed = args
    raw = tomllib.loads(SCENARIO.read_text())
    raw.update(name=f"commissioning-{plant}-{seed}", seed=seed)
    raw.setdefault("plant", {})["model"] = plant
    sc = scenario_mod.from_dict(raw, f"{SCENARIO} (seed {seed}, {plant})")
    with tempfile.TemporaryDirectory(prefix="commissioning-") as run_dir:
        reports = commission.commission(sc, run_dir)
        truth = commission.truth(sc, reports)
    rows = []
    for name, report in reports.items():
        row = {"plant": plant, "seed": seed, "robot": name, "outcome": report.get("outcome"),
               "reason": report.get("reason"), "phases_s": report.get("phases_s"), "parameters": {}}
        for key in PARAMETERS:
            e = report.get("estimates", {}).get(key)
            true = truth[name].get(key)
            if e is None:
                row["parameters"][key] = {"truth": true, "refused": "no drive"}
                continue
            inside = e["low"] is not None and e["low"] <= true <= e["high"]
            row["parameters"][key] = {"truth": true, "value": e["value"], "low": e["low"], "high": e["high"],
                                      "quality": e["quality"], "refused": e["refused"], "inside": inside,
                                      "verdict": report.get("verdict", {}).get(key)}
        rows.append(row)
    return rows


def study(robots: int, plants: tuple[str, ...], workers: int) -> dict[str, Any]:
    seeds = range(1, math.ceil(robots / 3) + 1)
    cases = [(p, s) for p in plants for s in seeds]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        found = [row for rows in pool.map(case, cases) for row in rows]
    kept = []
    for p in plants:
        kept += [r for r in found if r["plant"] == p][:robots]
    return {"scenario": str(SCENARIO.relative_to(SCENARIO.parents[2])), "robots_per_plant": robots,
            "rows": kept, "summary": summarise(kept, plants)}


def summarise(rows: list[dict[str, Any]], plants: tuple[str, ...]) -> list[dict[str, Any]]:
    """Per plant and parameter: robots, identified, written, truth inside, errors."""
    out = []
    for p in plants:
        mine = [r for r in rows if r["plant"] == p]
        for key in PARAMETERS:
            cells = [r["parameters"][key] for r in mine]
            ok = [c for c in cells if c.get("refused") is None]
            errors = [abs(c["value"] - c["truth"]) for c in ok]
            out.append({"plant": p, "parameter": key, "robots": len(cells), "identified": len(ok),
                        "written": sum(c.get("verdict") in ("written",) or str(c.get("verdict", "")).startswith(
                            "measured again") for c in cells),
                        "inside": sum(c["inside"] for c in ok),
                        "error_median": statistics.median(errors) if errors else None,
                        "error_max": max(errors) if errors else None,
                        "half_width_median": statistics.median(0.5 * (c["high"] - c["low"]) for c in ok) if ok else None,
                        "misses": [f"{r['robot']}@{r['seed']}" for r, c in zip(mine, cells)
                                   if c.get("refused") is None and not c["inside"]],
                        "refusals": sorted({c["refused"] for c in cells if c.get("refused")})})
    return out


def _g(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def table(result: dict[str, Any]) -> str:
    lines = ["| plant | parameter | robots | identified | written | truth inside | median error | largest error | "
             "median half-interval |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for s in result["summary"]:
        share = s["inside"] / s["identified"] if s["identified"] else 0.0
        mark = "" if share >= COVERAGE_GOAL else " **below 90 %**"
        lines.append(f"| {s['plant']} | `{s['parameter']}` | {s['robots']} | {s['identified']} | {s['written']} | "
                     f"{s['inside']} ({100 * share:.0f} %){mark} | {_g(s['error_median'])} | {_g(s['error_max'])} | "
                     f"{_g(s['half_width_median'])} |")
    refused = [(s["plant"], s["parameter"], r) for s in result["summary"] for r in s["refusals"]]
    if refused:
        lines += ["", "Refusals:", ""] + [f"- {p} `{k}`: {r}" for p, k, r in refused]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=20, help="robots per plant (three per seed)")
    ap.add_argument("--plant", action="append", choices=PLANTS, help="the plants (default: both)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", help="write the result here")
    args = ap.parse_args(argv)
    result = study(args.robots, tuple(args.plant or PLANTS), args.workers)
    print(table(result))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
