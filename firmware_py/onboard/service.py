"""``python -m firmware_py run --config robot.toml``: the robot's process, as systemd starts it
(``deploy/firmware-py.service``) and as realtime HIL starts one per robot.

Reads and validates the config (an error names the key and exits 2 before any device is
opened), builds the runtime on the monotonic clock, tells systemd it is ready at the first
control tick and pings the watchdog from the loop, and runs until SIGTERM/SIGINT (or
``--duration``). However it ends (a signal, an exception), the actuators are left at neutral,
the recorder is flushed and closed, and ``--summary`` gets the loop statistics.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

from firmware_py import ERROR_PREFIX
from firmware_py.kernel.clock import Clock, MonotonicClock
from firmware_py.onboard.config import ConfigError, from_dict, load
from firmware_py.kernel.files import write_atomic
from firmware_py.onboard.sdnotify import Notifier


def _line(summary: dict) -> str:
    c = summary["loop"]["control"]
    return (f"control: {c['runs']} ticks, {c['overruns']} overruns, {c['skipped']} skipped, "
            f"p50 {c['run_us_p50'] or 0:.0f} us, p99 {c['run_us_p99'] or 0:.0f} us, "
            f"wake lateness p99 {c['late_us_p99'] or 0:.0f} us")


def _cpus() -> set[int]:
    """The CPUs this process may run on."""
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return set(range(os.cpu_count() or 1))


def run(config_path: str | Path, duration_s: float | None = None, summary_path: str | Path | None = None,
        clock: Clock | None = None, commission: tuple[float, float] | None = None) -> int:
    """The robot's process on ``clock`` (default the operating system's monotonic clock); the
    exit status. ``commission``: (area radius m, speed cap m/s): start in the commissioning
    mode, armed, and end when the drive has ended (exit 1 if it was aborted)."""
    from firmware_py.onboard.runtime import Runtime
    t_start = time.perf_counter()
    try:
        cfg = load(config_path)
        if commission is not None:
            raw = dict(cfg.raw)
            raw["robot"] = {**raw.get("robot", {}), "start_mode": "commission", "start_armed": True}
            raw["commissioning"] = {**raw.get("commissioning", {}), "radius_m": commission[0],
                                    "speed_mps": commission[1]}
            cfg = from_dict(raw, f"{cfg.source} (--radius {commission[0]:g} --speed {commission[1]:g})")
    except ConfigError as exc:
        print(f"{ERROR_PREFIX} {exc}", file=sys.stderr)
        return 2
    missing = sorted(set(cfg.loop.cpus) - _cpus())
    if missing:                         # an affinity this machine cannot give: refused, not a warning
        print(f"{ERROR_PREFIX} {cfg.source} [loop] cpus = {list(cfg.loop.cpus)}: this machine has no CPU "
              f"{', '.join(map(str, missing))} (it has {', '.join(map(str, sorted(_cpus())))})", file=sys.stderr)
        return 2
    clock = clock or MonotonicClock()
    stopping = {"signal": None}

    def on_signal(signum, _frame) -> None:
        stopping["signal"] = signal.Signals(signum).name

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    runtime = Runtime(cfg, clock, notifier=Notifier())
    end_us = None if duration_s is None else clock.now_us() + int(duration_s * 1e6)
    print(f"firmware_py: {cfg.robot.name} (system id {cfg.robot.system_id}, {cfg.robot.role}) from {cfg.source}",
          file=sys.stderr)
    profile_path = os.environ.get("FIRMWARE_PY_PROFILE")      # a diagnostic: cProfile the whole loop
    profiler = None
    if profile_path:
        import cProfile
        profiler = cProfile.Profile()
        profiler.enable()
    try:
        runtime.run(lambda: stopping["signal"] is not None or (end_us is not None and clock.now_us() >= end_us)
                    or (commission is not None and runtime.commissioned is not None))
    finally:
        if profiler is not None:
            profiler.disable()
            profiler.dump_stats(profile_path)
        summary = runtime.summary()
        summary.update(robot=cfg.robot.name, stopped_by=stopping["signal"] or "duration",
                       process_s=time.perf_counter() - t_start, final_mode=runtime.robot.supervisor.decision.mode,
                       commissioning=None if runtime.commissioned is None else {
                           k: runtime.commissioned.get(k) for k in ("outcome", "reason", "files")},
                       notes=runtime.notes, max_rss_kib=_max_rss_kib(), imported=_imported())
        if summary_path:
            write_atomic(summary_path, json.dumps(summary, indent=2, default=str) + "\n")
        print(f"firmware_py: {cfg.robot.name} stopped ({summary['stopped_by']}); {_line(summary)}", file=sys.stderr)
    if commission is not None:
        return _commissioned(runtime.commissioned)
    return 0


def _commissioned(report: dict | None) -> int:
    """What a commissioning run found, on stderr; 0 when its drive was done, else 1."""
    if report is None:
        print("firmware_py: commissioning did not end", file=sys.stderr)
        return 1
    if report["outcome"] != "done":
        print(f"firmware_py: commissioning aborted: {report['reason']}", file=sys.stderr)
        return 1
    for key, verdict in report["verdict"].items():
        e = report["estimates"].get(key, {})
        value = "refused" if e.get("value") is None else f"{e['value']:.4g} [{e['low']:.4g}, {e['high']:.4g}]"
        print(f"  {key:30s} {value:32s} {verdict}", file=sys.stderr)
    files = report.get("files", {})
    print(f"firmware_py: commissioning done: {files.get('fragment', 'nothing written')} "
          f"(report {files.get('report', '-')}), in force at the next start", file=sys.stderr)
    return 0


ROBOT_SUBPACKAGES = ("kernel", "onboard", "controllers", "drivers", "estimator")


def _imported() -> dict[str, list[str]]:
    """What this process has imported: the packages outside the standard library, and the
    project's modules outside the robot's own subpackages (``ROBOT_SUBPACKAGES``; under HIL
    the wrapper that gives the process its clock, else none)."""
    names = list(sys.modules)
    tops = {name.partition(".")[0] for name in names}
    robot = tuple(f"firmware_py.{p}" for p in ROBOT_SUBPACKAGES)
    other = [n for n in names if n.startswith("firmware_py.") and not n.startswith(robot)]
    installed = (t for t in tops - set(sys.stdlib_module_names)
                 if getattr(sys.modules.get(t), "__file__", None) and not t.startswith("_"))   # not Cython's built-ins
    return {"packages": sorted(installed),
            "other_firmware_py": sorted(other)}


def _max_rss_kib() -> int:
    """The process's peak resident memory. VmHWM, not getrusage's ru_maxrss: a process
    started by fork + exec inherits its parent's ru_maxrss (Linux keeps it across exec)."""
    from firmware_py.onboard.runtime import proc_status_kib
    peak = proc_status_kib("VmHWM")
    if peak is not None:
        return peak
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
