"""Soak: real-time full-stack HIL for an hour with three followers (a script; a 30 s run of it
is in CI, ``tests/test_reliability.py``):

    python -m firmware_py.hil.studies.soak [--duration 3600] [--out out/soak] [--no-record]

The thesis fleet of ``thesis-fullstack.toml`` plus a third follower (``sdre_nn``, 8.15 m at the
inside bearing, beyond f1), each robot its own process (``firmware_py.hil.run.processes``). Every robot's
runtime keeps one-minute windows of its control task (run-time p50/p99, overruns, skipped
periods, resident memory: ``Runtime.windows``); from them, after a warm-up of
min(2 minutes, a quarter of the run) (``warmup_s``: 2 minutes in the hour, 7.5 s in a 30 s run):

* resident-memory drift: the median of the last 5 windows against the first 5, per robot
  (target <= 5 %);
* tick-time trend: the least-squares slope of the windows' p99 (us per hour) and the last
  10 minutes' median p99 against the first 10;
* overrun trend: the slope of overruns per window.

The robots record as on the robot (``OUT/log``, about 80 kB/s each; ``--no-record`` to
leave it out), so whatever happens in the hour can be replayed (``firmware_py replay``).
Writes ``OUT/soak.json`` (every robot's windows, trends and runtime summary, the followers'
formation, the bare loop's timing, and ``checks``, below) and ``OUT/soak.md``, and prints the
table. ``checks`` (``soak_checks``): every robot's process lived to the end (its summary
written on the SIGTERM that ends the run), ran at least 90 % of the run's control ticks,
commanded nothing non-finite, and reported at least one window per full minute of the run
(a run shorter than the runtime's window, ``WINDOW_S``, has none). Exit status: 0 when the run
went to its end and every check holds, 1 when a check failed, 3 when the run stopped early.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.hil import SCENARIOS_DIR
from firmware_py.hil.run import results
from firmware_py.onboard.runtime import WINDOW_S

SCENARIO = SCENARIOS_DIR / "thesis-fullstack.toml"
WARMUP_S = 120.0
MIN_TICK_FRACTION = 0.9         # of the run's control ticks each robot must have run


MIN_TREND_WINDOWS = 6         # a 10-minute soak has 8 after its 2-minute warm-up


def warmup_s(duration_s: float) -> float:
    """The windows before this are left out of the trends: 2 minutes, or a quarter of a
    shorter run (so that a short run still has windows to read)."""
    return min(WARMUP_S, duration_s / 4.0)


def scenario(duration_s: float):
    from firmware_py.hil import scenario as scenario_mod
    raw = tomllib.loads(SCENARIO.read_text())
    raw.update(name="soak", duration_s=duration_s)
    raw["followers"].append({"name": "f3", "controller": "sdre_nn", "separation_m": 8.1548, "bearing_deg": 78.8199,
                             "formation": "thesis"})
    return scenario_mod.from_dict(raw, "<soak>")


def trends(windows: list[dict[str, Any]], warmup: float = WARMUP_S) -> dict[str, Any]:
    """The trends of the windows from ``warmup`` s on (``{"windows": n}`` alone if fewer than
    ``MIN_TREND_WINDOWS``): memory, the median of the last 5 windows against the first 5 (of
    the last and first half, in a run of fewer than 10)."""
    w = [x for x in windows if x["t_s"] >= warmup and x["run_us_p99"] is not None]
    if len(w) < MIN_TREND_WINDOWS:
        return {"windows": len(w)}
    t_h = np.array([x["t_s"] for x in w]) / 3600.0
    p99 = np.array([x["run_us_p99"] for x in w])
    over = np.array([x["overruns"] for x in w], float)
    rss = np.array([x["rss_kib"] or 0 for x in w], float)
    half = min(5, len(w) // 2)
    first, last = np.median(rss[:half]), np.median(rss[-half:])
    k = max(1, min(10, len(w) // 3))
    return {"windows": len(w), "rss_first_mib": first / 1024, "rss_last_mib": last / 1024,
            "rss_drift_pct": 100.0 * (last - first) / first if first else None,
            "p99_us_first": float(np.median(p99[:k])), "p99_us_last": float(np.median(p99[-k:])),
            "p99_slope_us_per_h": float(np.polyfit(t_h, p99, 1)[0]),
            "overruns_per_min_first": float(np.mean(over[:k])), "overruns_per_min_last": float(np.mean(over[-k:])),
            "overrun_slope_per_min_per_h": float(np.polyfit(t_h, over, 1)[0]),
            "skipped_total": int(sum(x["skipped"] for x in w))}


def soak_checks(robots: dict[str, dict[str, Any]], expected: list[str], duration_s: float,
                control_rate_hz: float) -> dict[str, Any]:
    """The soak's pass/fail figures from each robot's runtime summary (``robots``: name ->
    the run's ``result["robots"]`` entry; a robot whose process died has none): ``died``,
    the robots without a summary or not stopped by the run's SIGTERM; ``short``, those that
    ran fewer than ``MIN_TICK_FRACTION`` of the run's control ticks; ``nonfinite_commands``,
    the sum over the robots (a robot that reported none counts as one); ``windows``, each
    robot's number of windows, and ``windows_missing``, the robots with fewer than one per
    full ``WINDOW_S`` of the run. ``ok`` when all of these are empty or zero."""
    died, short, windows, missing = [], [], {}, []
    nonfinite = 0
    need_runs = MIN_TICK_FRACTION * duration_s * control_rate_hz
    need_windows = int(duration_s // WINDOW_S)
    for name in expected:
        rt = robots.get(name, {}).get("runtime")
        if rt is None:
            died.append(name)
            nonfinite += 1
            missing.append(name)
            continue
        if rt.get("stopped_by") != "SIGTERM":
            died.append(name)
        if rt["loop"]["control"]["runs"] < need_runs:
            short.append(name)
        count = rt.get("nonfinite_commands")
        nonfinite += 1 if count is None else int(count)
        windows[name] = len(rt.get("windows", []))
        if windows[name] < need_windows:
            missing.append(name)
    return {"robots": list(expected), "died": died, "short": short, "nonfinite_commands": nonfinite,
            "windows": windows, "windows_expected_at_least": need_windows, "windows_missing": missing,
            "min_control_runs": need_runs,
            "ok": not (died or short or missing) and nonfinite == 0}


def table(report: dict[str, Any]) -> str:
    """Per robot: memory and tick-time trends over the soak; per follower its formation."""
    lines = ["| robot | windows | RSS first / last (MiB) | drift | tick p99 first / last (us) | p99 slope (us/h) | "
             "overruns/min first / last | skipped |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in report["robots"].items():
        t = r["trends"]
        if "rss_drift_pct" not in t:
            lines.append(f"| {name} | {t.get('windows', 0)} | too short | | | | | |")
            continue
        lines.append(f"| {name} | {t['windows']} | {t['rss_first_mib']:.1f} / {t['rss_last_mib']:.1f} | "
                     f"{t['rss_drift_pct']:+.2f} % | {t['p99_us_first']:.0f} / {t['p99_us_last']:.0f} | "
                     f"{t['p99_slope_us_per_h']:+.0f} | {t['overruns_per_min_first']:.1f} / {t['overruns_per_min_last']:.1f} | "
                     f"{t['skipped_total']} |")
    for f in report["followers"]:
        lines.append(f"\n{f['name']} ({f['controller']}): separation / bearing RMS {results.formation_cell(f)} over the "
                     f"settled window, non-finite {f['nonfinite_commands']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from firmware_py.hil.run import sim
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--out", default="out/soak")
    ap.add_argument("--no-record", action="store_true", help="the robots do not record")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sc = scenario(args.duration)
    warmup = warmup_s(args.duration)
    run = sim.run(sc, realtime=True, run_dir=out / "run", record_dir=None if args.no_record else out / "log")
    robots = {}
    for name, r in run.result.get("robots", {}).items():
        rt = r["runtime"]
        robots[name] = {"trends": trends(rt.get("windows", []), warmup), "windows": rt.get("windows", []),
                        "control": rt["loop"]["control"], "max_rss_kib": rt.get("max_rss_kib"),
                        "stopped_by": rt.get("stopped_by"), "nonfinite_commands": rt.get("nonfinite_commands"),
                        "runtime": rt}
    checks = soak_checks(run.result.get("robots", {}), ["leader", *(f.name for f in sc.followers)], args.duration,
                         sc.control_rate_hz)
    report = {"duration_s": args.duration, "warmup_s": warmup, "window_s": WINDOW_S, "aborted": run.aborted,
              "recorded": not args.no_record, "checks": checks, "followers": run.result["followers"],
              "machine_baseline": run.result.get("machine_baseline"), "robots": robots}
    (out / "soak.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    lines = [table(report)]
    for name, r in robots.items():
        events = r["runtime"].get("events", [])
        lines.append(f"\n{name}: {len(events)} events" + "".join(
            f"\n  {e['t_s']:8.1f} s  {e['text']}" for e in events[-12:]))
    lines.append(f"\nchecks: {'ok' if checks['ok'] else 'FAILED'}; died {checks['died'] or 'none'}, "
                 f"short {checks['short'] or 'none'}, non-finite commands {checks['nonfinite_commands']}, "
                 f"windows {checks['windows']} (at least {checks['windows_expected_at_least']} each), "
                 f"warm-up {warmup:g} s")
    if run.aborted:
        lines.append(f"\nstopped early: {run.aborted}")
    text = "\n".join(lines)
    (out / "soak.md").write_text(text + "\n")
    print(text)
    if run.aborted is not None:
        return 3
    return 0 if checks["ok"] else 1


if __name__ == "__main__":
    from firmware_py.kernel.process import limit_blas_threads
    limit_blas_threads()
    sys.exit(main())
