"""Does the closed-loop replay reproduce what was recorded? (a script)

    python -m firmware_py.hil.studies.replay_fidelity RUN_DIR... [--json OUT] [--controller C --live LIVE_DIR]

Each RUN_DIR is a HIL run's report folder (``sim ... --report DIR``: ``result.json`` and
``log/``) or a soak's output folder (``soak.json`` and ``log/``). Every follower of the run is
replayed through the simulated plant (``firmware_py.hil.replay.through_plant``, the last run
of its log) and its separation and bearing RMS (last quarter, against the followed robot's
truth) set beside the live run's (the same figures, from the true poses). A follower is
reproduced (``through_plant.reproduces``) when each figure is within a factor
``REPRODUCE_FACTOR`` of the live one or within ``REPRODUCE_SEPARATION_M`` /
``REPRODUCE_BEARING_DEG`` of it, whichever is looser, and the replay did not lose a follower
that converged live. ``--controller C`` replays every follower with C instead, set beside
``--live LIVE_DIR``, a live run of the same scenario with every follower on C: what a user
trying a new law on a field day's logs relies on. Prints a markdown table; exit status 0 when
every follower is reproduced.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from firmware_py.hil.replay import open_loop, through_plant


def live_result(run_dir: Path) -> dict[str, Any]:
    for name in ("result.json", "soak.json"):
        path = run_dir / name
        if path.is_file():
            return json.loads(path.read_text())
    raise open_loop.ReplayError(f"{run_dir}: neither result.json nor soak.json (a sim --report or soak folder)")


def rows_of(run_dir: Path, controller: str | None = None, live_dir: Path | None = None) -> list[dict[str, Any]]:
    live = live_result(live_dir or run_dir)
    rows = []
    for f in live["followers"]:
        replayed = through_plant.run(open_loop.load(run_dir / "log", f["name"]), controller)
        replayed.pop("trace")
        rows.append({"run": str(run_dir) if live_dir is None else f"{run_dir} (live: {live_dir})", "follower": f["name"], "controller": replayed["controller"],
                     "live_controller": f["controller"],
                     "live_separation_rms_m": f["separation_error_rms_m"], "live_bearing_rms_deg": f["bearing_error_rms_deg"],
                     "live_converged": f["converged"],
                     "replay_separation_rms_m": replayed["separation_error_rms_m"],
                     "replay_bearing_rms_deg": replayed["bearing_error_rms_deg"],
                     "replay_converged": replayed["converged"], "scored_against": replayed["formation_scored_against"],
                     "pose_error_vs_truth_rms_m": replayed["pose_error_vs_truth_rms_m"],
                     "heading_error_vs_truth_rms_deg": replayed["heading_error_vs_truth_rms_deg"],
                     "aborted": replayed["aborted"],
                     "reproduced": through_plant.reproduces(f, replayed)})
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    def mm(x):
        return "—" if x is None else f"{1000 * x:.1f} mm"

    def deg(x):
        return "—" if x is None else f"{x:.3f}°"
    lines = ["| run | follower | live | replayed through the plant | plant vs recorded truth (position / heading RMS) | reproduced |",
             "|---|---|---:|---:|---:|---|"]
    for r in rows:
        name = r["controller"] if r["controller"] == r["live_controller"] else f"{r['controller']} (live {r['live_controller']})"
        lines.append(f"| {r['run']} | {r['follower']} `{name}` | "
                     f"{mm(r['live_separation_rms_m'])} / {deg(r['live_bearing_rms_deg'])} | "
                     f"{mm(r['replay_separation_rms_m'])} / {deg(r['replay_bearing_rms_deg'])} | "
                     f"{mm(r['pose_error_vs_truth_rms_m'])} / {deg(r['heading_error_vs_truth_rms_deg'])} | "
                     f"{'yes' if r['reproduced'] else 'NO'} |")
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
    return 0 if all(r["reproduced"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
