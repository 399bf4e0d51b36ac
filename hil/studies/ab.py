"""This tree against an earlier commit, in one run (a study, not CI):

    python -m firmware_py.hil.studies.ab --base REV [--rounds 3] [--duration 60] [--json F]

Speed on these machines moves by 2x within an hour, so a figure is only worth its ratio to a
baseline measured beside it. The baseline is the commit ``REV`` checked out with ``git
worktree`` into a temporary folder and run from there by the same interpreter (a folder on
``PYTHONPATH`` that lays the worktree's top-level folders out as the installed namespace, so
its ``firmware_py`` is found before this tree's editable install; the environment must hold
the baseline's dependencies: the ``[hil]`` extra of that time had scipy and filterpy too).

Each round runs baseline and this tree, in a fresh process each, the first of the two
alternating from round to round (ABBA: a machine that slows as a run goes on favours neither), the full-stack
demo (``hil/scenarios/thesis-fullstack.toml``, one process, shortened to ``--duration``): its
speed (simulated over wall seconds), and every robot's control-period cost by phase (the
runtime's own accounting: drivers, estimator, controller, actuators, telemetry, recorder).
The table gives each figure's median over the rounds for both trees and their ratio.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from firmware_py.hil import studies

ROOT = Path(__file__).resolve().parents[2]
SUBPACKAGES = ("drivers", "estimator", "controllers", "hil")    # pyproject's package-dir
SCENARIO = "hil/scenarios/thesis-fullstack.toml"


def checkout(rev: str, into: Path) -> Path:
    """``rev`` as a worktree under ``into``, and the folder to put on PYTHONPATH for it."""
    tree = into / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(tree), rev], check=True)
    shim = into / "shim" / "firmware_py"
    shim.mkdir(parents=True)
    for entry in (tree / "firmware_py").iterdir():
        (shim / entry.name).symlink_to(entry)
    for name in SUBPACKAGES:
        if (tree / name).is_dir():
            (shim / name).symlink_to(tree / name)
    return into / "shim"


def demo(tree: Path, pythonpath: Path | None, duration_s: float, out: Path) -> dict[str, Any]:
    """The demo shortened to ``duration_s`` run by the tree at ``tree``; its speed and phases."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    # beside the shipped file: its relative paths are that folder's
    shipped = tree / SCENARIO
    text = shipped.read_text()
    local = shipped.with_name(f"_ab_{out.stem}.toml")
    local.write_text(text.replace(_duration_line(text), f"duration_s = {duration_s}", 1))
    try:
        # run from the shim's folder: ``-m`` puts the working directory first on sys.path, and
        # from the tree its bare firmware_py/ would be found without the subpackages beside it
        subprocess.run([sys.executable, "-m", "firmware_py", "sim", str(local), "--result", str(out), "--no-progress"],
                       env=env, cwd=pythonpath or tree, check=True, stdout=subprocess.DEVNULL)
    finally:
        local.unlink(missing_ok=True)
    result = json.loads(out.read_text())
    row = {"realtime_factor": result["realtime_factor"]}
    for name, robot in result["robots"].items():
        phases = robot["runtime"]["phase_us_per_tick"]
        row.update({f"{name} {p} (us)": v for p, v in phases.items()})
        row[f"{name} period mean (us)"] = sum(phases.values())
        if "period_us" in robot["runtime"]:           # the whole period's median (this tree's)
            row[f"{name} period p50 (us)"] = robot["runtime"]["period_us"]["p50"]
    # the last quarter's RMS: the one figure every tree's result has (older ones call it separation_error_rms_m)
    row.update({f"{f['name']} separation RMS, last quarter (mm)":
                1e3 * f.get("separation_error_rms_last_quarter_m", f.get("separation_error_rms_m")) for f in result["followers"]})
    return row


def _duration_line(text: str) -> str:
    return next(line for line in text.splitlines() if line.startswith("duration_s"))


def run(base: str, rounds: int, duration_s: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="firmware-py-ab-") as tmp:
        tmp_path = Path(tmp)
        shim = checkout(base, tmp_path)
        try:
            rows: dict[str, list[dict[str, Any]]] = {"base": [], "this": []}
            for k in range(rounds):
                order = ("base", "this") if k % 2 == 0 else ("this", "base")    # ABBA: no side always second
                for side in order:
                    tree, path = (tmp_path / "tree", shim) if side == "base" else (ROOT, None)
                    rows[side].append(demo(tree, path, duration_s, tmp_path / f"{side}{k}.json"))
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp_path / "tree")], check=False)
    base_rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", base], capture_output=True, text=True).stdout.strip()
    this_rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    # a figure the baseline does not report (measured since) has no ratio
    table = {k: {"base": statistics.median(r[k] for r in rows["base"]) if all(k in r for r in rows["base"]) else None,
                 "this": statistics.median(r[k] for r in rows["this"])} for k in rows["this"][0]}
    for v in table.values():
        v["ratio"] = v["this"] / v["base"] if v["base"] else None
    return {"base": base_rev, "this": this_rev, "rounds": rounds, "duration_s": duration_s, "median": table,
            "runs": rows}


def markdown(out: dict[str, Any]) -> str:
    lines = [f"| figure (median of {out['rounds']}) | {out['base']} | this ({out['this']}) | this / base |",
             "|---|---:|---:|---:|"]
    for key, v in out["median"].items():
        ratio = "" if v["ratio"] is None else f"{v['ratio']:.2f}"
        base = "" if v["base"] is None else f"{v['base']:.2f}"
        lines.append(f"| {key} | {base} | {v['this']:.2f} | {ratio} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = studies.parser("firmware_py.hil.studies.ab", __doc__)
    parser.add_argument("--base", required=True, help="the commit to compare against (any git revision)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds of the demo per run")
    parser.add_argument("--json", help="write the runs and the medians here")
    args = parser.parse_args(argv)
    if args.rounds < 1 or not args.duration > 0.0:
        print("ab: --rounds must be >= 1 and --duration > 0", file=sys.stderr)
        return 2
    out = run(args.base, args.rounds, args.duration)
    return studies.finish(out, args.json, markdown(out))


if __name__ == "__main__":
    raise SystemExit(main())
