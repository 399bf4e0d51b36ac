"""One robot's process on a small board's share of this machine (a study, not CI; root, Linux
cgroups):

    python -m firmware_py.hil.studies.small_board [--robot f1] [--cpu 0.1] [--memory-mib 96]
        [--duration 60] [--json F]

The full-stack thesis fleet (``hil/scenarios/thesis-fullstack.toml``) in real time, a process
per robot, twice in a row: as shipped, then with ``--robot``'s process started inside a control
group that gives it ``--cpu`` of one core (CFS quota over a 100 ms period, and the same share
of real-time runtime: the robots run SCHED_FIFO, which a CFS quota does not limit) and
``--memory-mib`` of memory. The other robots and the device orchestrator stay unconfined. Per
run: that robot's formation errors, its control task's timing (runs, overruns, skipped
periods, p50/p99), its peak resident memory, and the group's own record (periods throttled,
the memory's high-water mark and how often the limit was hit).

The process is put in its groups by a shell that writes its own PID into them and then execs
the robot's command (``launch`` of ``firmware_py.hil.run.sim.run``): confined from its first
instruction, imports included. cgroup v1 (``/sys/fs/cgroup/cpu`` and ``/sys/fs/cgroup/memory``)
and v2 (``cpu.max`` and ``memory.max`` at ``/sys/fs/cgroup``) are supported; without either,
or without the right to create groups, the study refuses (exit 2). Run it alone on the machine.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any

from firmware_py.hil import studies

CGROUP = Path("/sys/fs/cgroup")
PERIOD_US = 100_000
# a shell that joins the groups named by its arguments, then becomes the robot's process
JOIN = 'for g in "$@"; do case "$g" in --) shift; break;; esac; echo $$ > "$g/cgroup.procs"; shift; done; exec "$@"'


class BoardError(RuntimeError):
    """The machine cannot confine a process (no cgroups, no right to make one)."""


class Board:
    """A CPU share and a memory limit, as cgroups made for one process (removed by ``close``)."""

    def __init__(self, cpu_fraction: float, memory_mib: float) -> None:
        tag = f"firmware-py-board-{os.getpid()}"
        quota = int(round(cpu_fraction * PERIOD_US))
        memory = int(memory_mib * 2 ** 20)
        self.groups: list[Path] = []
        self.v2 = (CGROUP / "cgroup.controllers").is_file()
        try:
            if self.v2:
                g = self._make(CGROUP / tag)
                (g / "cpu.max").write_text(f"{quota} {PERIOD_US}")
                (g / "memory.max").write_text(str(memory))
                if (g / "memory.swap.max").exists():              # no swapping past the limit
                    (g / "memory.swap.max").write_text("0")
            else:
                cpu, mem = self._make(CGROUP / "cpu" / tag), self._make(CGROUP / "memory" / tag)
                (cpu / "cpu.cfs_period_us").write_text(str(PERIOD_US))
                (cpu / "cpu.cfs_quota_us").write_text(str(quota))
                if (cpu / "cpu.rt_runtime_us").exists():   # SCHED_FIFO's share (RT group scheduling)
                    (cpu / "cpu.rt_period_us").write_text(str(PERIOD_US))
                    (cpu / "cpu.rt_runtime_us").write_text(str(quota))
                (mem / "memory.limit_in_bytes").write_text(str(memory))
                if (mem / "memory.memsw.limit_in_bytes").exists():   # no swapping past the limit
                    (mem / "memory.memsw.limit_in_bytes").write_text(str(memory))
        except OSError as exc:
            self.close()
            raise BoardError(f"cannot make the board's cgroups under {CGROUP}: {exc}") from exc

    def _make(self, path: Path) -> Path:
        path.mkdir()
        self.groups.append(path)
        return path

    def launch(self) -> list[str]:
        """The command prefix that starts a process inside the groups."""
        return ["sh", "-c", JOIN, "join", *map(str, self.groups), "--"]

    def record(self) -> dict[str, Any]:
        """What the groups saw: CPU periods throttled, memory high-water mark and limit hits."""
        out: dict[str, Any] = {}
        for g in self.groups:
            for name in ("cpu.stat", "memory.max_usage_in_bytes", "memory.failcnt", "memory.peak", "memory.events"):
                f = g / name
                if f.exists():
                    text = f.read_text().split()
                    out[name] = int(text[0]) if len(text) == 1 else dict(zip(text[::2], map(int, text[1::2])))
        return out

    def close(self) -> None:
        for g in reversed(self.groups):
            try:
                g.rmdir()
            except OSError:
                pass
        self.groups.clear()


def robot_row(result: dict[str, Any], robots: dict[str, Any], name: str) -> dict[str, Any]:
    rt = robots[name]["runtime"]
    control = rt["loop"]["control"]
    row = {"ready_after_s": rt.get("ready_after_s"), "max_rss_mib": rt["max_rss_kib"] / 1024.0,
           "control_runs": control["runs"], "overruns": control["overruns"], "skipped": control["skipped"],
           "run_us_p50": control["run_us_p50"], "run_us_p99": control["run_us_p99"],
           "late_us_p99": control["late_us_p99"], "final_mode": rt.get("final_mode"),
           "notes": rt.get("notes", [])}
    follower = next((f for f in result["followers"] if f["name"] == name), None)
    if follower is not None:
        sep, bearing = follower["separation_error_rms_settled_m"], follower["bearing_error_rms_settled_deg"]
        row.update(separation_rms_settled_mm=None if sep is None else 1e3 * sep, bearing_rms_settled_deg=bearing,
                   separation_rms_last_quarter_mm=1e3 * follower["separation_error_rms_last_quarter_m"])
    return row


def run(robot: str, cpu_fraction: float, memory_mib: float, duration_s: float) -> dict[str, Any]:
    from firmware_py.hil import scenario as scenario_mod
    from firmware_py.hil.studies.bench import REALTIME_SCENARIO, realtime_run
    sc = dataclasses.replace(scenario_mod.load(REALTIME_SCENARIO), duration_s=duration_s)
    if robot != "leader" and robot not in {f.name for f in sc.followers}:
        raise BoardError(f"no robot {robot!r} in {REALTIME_SCENARIO}")
    board = Board(cpu_fraction, memory_mib)         # refused before anything runs
    out: dict[str, Any] = {"robot": robot, "cpu_fraction": cpu_fraction, "memory_mib": memory_mib,
                           "duration_s": duration_s, "cgroup": "v2" if board.v2 else "v1"}
    try:
        for case, launch in (("unconfined", None), ("confined", {robot: board.launch()})):
            live = realtime_run(sc, launch)
            out[case] = robot_row(live.result, live.robots, robot)
        out["cgroup_record"] = board.record()
    finally:
        board.close()
    return out


def markdown(out: dict[str, Any]) -> str:
    keys = [k for k in out["unconfined"] if k != "notes"]
    lines = [f"{out['robot']}: {out['duration_s']:.0f} s real time; confined = {out['cpu_fraction']:.0%} of one core, "
             f"{out['memory_mib']:.0f} MiB (cgroup {out['cgroup']})", "",
             "| | unconfined | confined |", "|---|---:|---:|"]
    for k in keys:
        a, b = out["unconfined"][k], out["confined"][k]
        fmt = (lambda v: f"{v:.3f}" if isinstance(v, float) else str(v))
        lines.append(f"| {k} | {fmt(a)} | {fmt(b)} |")
    lines += ["", f"cgroup: {json.dumps(out['cgroup_record'])}"]
    if out["confined"]["notes"]:
        lines.append(f"confined process's notes: {'; '.join(out['confined']['notes'])}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = studies.parser("firmware_py.hil.studies.small_board", __doc__)
    parser.add_argument("--robot", default="f1")
    parser.add_argument("--cpu", type=float, default=0.1, help="share of one core (0.01-1)")
    parser.add_argument("--memory-mib", type=float, default=96.0)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    if not 0.01 <= args.cpu <= 1.0 or not args.memory_mib >= 16.0 or not args.duration > 0.0:
        print("small_board: --cpu must be in [0.01, 1], --memory-mib >= 16, --duration > 0", file=sys.stderr)
        return 2
    try:
        out = run(args.robot, args.cpu, args.memory_mib, args.duration)
    except BoardError as exc:
        print(f"small_board: {exc}", file=sys.stderr)
        return 2
    return studies.finish(out, args.json, markdown(out))


if __name__ == "__main__":
    raise SystemExit(main())
