"""How much actuation delay each controller takes (a study, not CI):

    python -m firmware_py.hil.studies.delay_margin [--delays-ms 0,20,40,60,100] [--duration 60]
        [--told | --identified | --commissioned] [--json F]

Each case is ``hil/scenarios/thesis-fullstack.toml`` (one process, every robot's runtime at the
bytes of its device emulators) with both followers on the controller and the robots the
thesis's bodies except that every command reaches the wheels ``[fleet] actuation_delay_s``
later. A real servo adds its 20 ms pulse frame, a loaded computer its wake lateness; this asks
which laws survive how much. The robots are not told of the delay (their config at its default
10 ms of actuation latency) and keep that (``--configured``, the default), or measure it as they
drive (``--identified``: ``[vehicle] identify_actuation``, ``estimator.actuator_id``), or are
told (``--told``: ``[robot.vehicle] actuation_latency_s`` is the delay plus those 10 ms), or
commission themselves in their world first (``--commissioned``: ``docs/commissioning.md``; the
fleet commissioned once per delay). A case *holds* when no plant ran away and both followers
settled (``firmware_py.hil.run.results``: within 5 cm / 1 deg from some time on, at least 10 s
before the run's end); a cell is the worst follower's separation RMS over its settled window,
or "not settled" with its RMS over the last quarter of the run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from firmware_py.controllers import CONTROLLER_NAMES
from firmware_py.hil import SCENARIOS_DIR

SCENARIO = SCENARIOS_DIR / "thesis-fullstack.toml"
CONTROLLERS = CONTROLLER_NAMES


MODES = ("configured", "identified", "told", "commissioned")


def case(args: tuple[str, float, float] | tuple[str, float, float, str]) -> dict[str, Any]:
    from firmware_py.hil import scenario
    from firmware_py.hil.run import sim

    from firmware_py.kernel.thesis_robot import ACTUATION_LATENCY_S
    controller, delay_s, duration_s, mode = (*args, "configured")[:4]
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    raw = tomllib.loads(SCENARIO.read_text())
    raw.update(name=f"delay-{controller}-{1000 * delay_s:g}ms", duration_s=duration_s)
    raw["fleet"] = {"actuation_delay_s": [delay_s, delay_s]}      # the thesis's bodies, this late
    if mode != "commissioned":
        raw.pop("commissioning", None)
    vehicle = raw.setdefault("robot", {}).setdefault("vehicle", {})
    vehicle["identify_actuation"] = mode == "identified"
    if mode == "told":
        vehicle["actuation_latency_s"] = delay_s + ACTUATION_LATENCY_S
    for f in raw["followers"]:
        f["controller"] = controller
    from firmware_py.hil.run import results
    run = sim.run(scenario.from_dict(raw, str(SCENARIO)))
    followers = run.result["followers"]
    worst = max(followers, key=lambda f: (results.worst_rms(f), f["separation_error_rms_last_quarter_m"] or 0.0))
    return {"controller": controller, "delay_s": delay_s, "mode": mode, "duration_s": duration_s,
            **{k: worst[k] for k in ("separation_error_rms_settled_m", "bearing_error_rms_settled_deg",
                                     "separation_error_rms_last_quarter_m", "bearing_error_rms_last_quarter_deg",
                                     "settling_time_s", "converged")},
            "worst_follower": worst["name"], "aborted": run.aborted["reason"] if run.aborted else None,
            "holds": run.aborted is None and all(f["converged"] for f in followers)}


def _length(x: float) -> str:
    return f"{1000 * x:.0f} mm" if x < 1 else f"{x:.1f} m"


def table(rows: list[dict[str, Any]]) -> str:
    delays = sorted({r["delay_s"] for r in rows})
    head = "| controller | " + " | ".join(f"{1000 * d:g} ms" for d in delays) + " |"
    lines = [head, "|---|" + "---:|" * len(delays)]
    for c in dict.fromkeys(r["controller"] for r in rows):
        cells = []
        for d in delays:
            r = next(x for x in rows if x["controller"] == c and x["delay_s"] == d)
            if r["aborted"]:
                text = "ran away"
            elif r["holds"]:
                text = _length(r["separation_error_rms_settled_m"])
            else:
                text = f"not settled ({_length(r['separation_error_rms_last_quarter_m'])})"
            cells.append(text if r["holds"] else f"**{text}**")
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--delays-ms", default="0,20,40,60,100")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--controller", action="append", choices=CONTROLLERS)
    told = ap.add_mutually_exclusive_group()
    told.add_argument("--told", action="store_true", help="the robots' config says the delay")
    told.add_argument("--identified", action="store_true", help="the robots measure their actuators as they drive")
    told.add_argument("--commissioned", action="store_true", help="the robots commission themselves first")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    delays = [float(x) / 1000.0 for x in args.delays_ms.split(",")]
    mode = ("told" if args.told else "identified" if args.identified else "commissioned" if args.commissioned
            else "configured")
    controllers = args.controller or CONTROLLERS
    # a delay's cases in one worker: its fleet is commissioned once there
    cases = [(c, d, args.duration, mode) for d in delays for c in controllers]
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        rows = list(pool.map(case, cases, chunksize=len(controllers)))
    print(table(rows))
    print(f"\nworst follower's separation RMS over its settled window, {args.duration:g} s runs; bold: not settled "
          f"(its RMS over the last quarter) or ran away")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    from firmware_py.kernel.process import limit_blas_threads
    limit_blas_threads()
    sys.exit(main())
