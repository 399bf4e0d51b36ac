"""Does the closed-loop replay reproduce what was recorded? (a script)

    python -m firmware_py.hil.studies.replay_fidelity RUN_DIR... [--json OUT] [--controller C --live LIVE_DIR]

Each RUN_DIR is a HIL run's report folder (``sim ... --report DIR``: ``result.json`` and
``log/``) or a soak's output folder (``soak.json`` and ``log/``). Every follower of the run is
replayed through the simulated plant (``firmware_py.hil.replay.through_plant``, the last run
of its log) with the controller it flew. The replay *reproduces* the run
(``through_plant.reproduces``) when the replayed plant's position and heading keep within
``REPRODUCE_POSITION_M`` and ``REPRODUCE_HEADING_DEG`` (RMS over the run) of the recorded
truth; its formation figures (settled-window RMS, against the followed robot's truth) stand
beside the live run's, with their ratio, as a second column.

``--controller C`` replays every follower with C instead: a what-if (what a user trying a new
law on a field day's logs sees), set beside ``--live LIVE_DIR``, a live run of the same
scenario with every follower on C. Such a row is never "reproduced": it shows how far the
replayed plant went from the recorded truth and how its formation compares with the live C
run's. Prints a markdown table; exit status 0 when every same-controller follower is
reproduced.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from firmware_py.hil.replay import open_loop, through_plant
from firmware_py.hil.run import results


def live_result(run_dir: Path) -> dict[str, Any]:
    for name in ("result.json", "soak.json"):
        path = run_dir / name
        if path.is_file():
            return json.loads(path.read_text())
    raise open_loop.ReplayError(f"{run_dir}: neither result.json nor soak.json (a sim --report or soak folder)")


def rows_of(run_dir: Path, controller: str | None = None, live_dir: Path | None = None) -> list[dict[str, Any]]:
    flew = {f["name"]: f["controller"] for f in live_result(run_dir)["followers"]}
    live = live_result(live_dir or run_dir)
    rows = []
    for f in live["followers"]:
        replayed = through_plant.run(open_loop.load(run_dir / "log", f["name"]), controller)
        replayed.pop("trace")
        same = replayed["controller"] == flew.get(f["name"])
        live_sep, _ = results.formation_rms(f)
        replay_sep, _ = results.formation_rms(replayed)
        rows.append({"run": str(run_dir), "live_run": str(live_dir or run_dir), "follower": f["name"],
                     "controller": replayed["controller"], "flew": flew.get(f["name"]), "what_if": not same,
                     "live": {k: f[k] for k in FIGURES}, "replayed": {k: replayed[k] for k in FIGURES},
                     "separation_ratio": None if live_sep is None or replay_sep is None or live_sep == 0
                     else replay_sep / live_sep,
                     "scored_against": replayed["formation_scored_against"],
                     "pose_error_vs_truth_rms_m": replayed["pose_error_vs_truth_rms_m"],
                     "heading_error_vs_truth_rms_deg": replayed["heading_error_vs_truth_rms_deg"],
                     "aborted": replayed["aborted"],
                     "reproduced": None if not same else through_plant.reproduces(replayed)})
    return rows


FIGURES = ("separation_error_rms_settled_m", "bearing_error_rms_settled_deg", "separation_error_rms_last_quarter_m",
           "bearing_error_rms_last_quarter_deg", "settling_time_s", "converged")


def table(rows: list[dict[str, Any]]) -> str:
    def mm(x):
        return "—" if x is None else f"{1000 * x:.1f} mm"

    def deg(x):
        return "—" if x is None else f"{x:.3f}°"
    what_if = any(r["what_if"] for r in rows)
    head = ("| run | follower | replayed plant vs recorded truth (position / heading RMS, the run) | "
            + ("live run of the replayed controller" if what_if else "live") + " | replayed through the plant | "
            "replayed / live separation | " + ("what-if |" if what_if else "reproduced |"))
    lines = [head, "|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        name = r["controller"] if not r["what_if"] else f"{r['controller']} (flew {r['flew']})"
        ratio = "—" if r["separation_ratio"] is None else f"{r['separation_ratio']:.2f}"
        if r["what_if"]:
            verdict = "lost" if r["aborted"] else "what-if"
        else:
            verdict = {True: "yes", False: "NO", None: "no truth"}[r["reproduced"]]
        lines.append(f"| {r['run']} | {r['follower']} `{name}` | "
                     f"{mm(r['pose_error_vs_truth_rms_m'])} / {deg(r['heading_error_vs_truth_rms_deg'])} | "
                     f"{results.formation_cell(r['live'])} | {results.formation_cell(r['replayed'])} | {ratio} | "
                     f"{verdict} |")
    lines += ["", f"Reproduced: the replayed plant within {1000 * through_plant.REPRODUCE_POSITION_M:.0f} mm and "
              f"{through_plant.REPRODUCE_HEADING_DEG:g}° (RMS over the run) of the recorded truth. Formation cells: "
              f"separation / bearing RMS over the settled window."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m firmware_py.hil.studies.replay_fidelity", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="sim --report folders or soak folders")
    p.add_argument("--controller", help="replay every follower with this controller instead")
    p.add_argument("--live", type=Path, help="with --controller: the live run (every follower on it) to compare with")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    try:
        rows = [row for run in args.runs for row in rows_of(run, args.controller, args.live)]
    except open_loop.ReplayError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(table(rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if all(r["reproduced"] for r in rows if not r["what_if"]) else 1


if __name__ == "__main__":
    sys.exit(main())
