"""Durability of the recorder under kill -9, with a robot that drives (a script; five kills of
it run in CI, ``tests/test_reliability.py``):

    python tests/durability.py [--kills 100] [--seed 1] [--json OUT] [--keep DIR]

Each round is a real-time full-stack run (``firmware_py.hil.run.processes.ProcessStack``) of
the thesis leader and f1 (``sdre``): each robot its own process on ptys against the HIL's
device emulators, the plant closing the loop, every robot recording with its recorder
flushing every 0.1 s and fdatasyncing every 1 s (the HIL's robot configs,
``fullstack.robot_config``, with these two values), into one log directory for all rounds (as
a robot's log grows over its reboots). A random 1.0-2.5 s after the plant has started, f1 is
driving -- its MNAV, encoder and radio data coming in, its commands moving its plant -- and
its process is killed with SIGKILL; the run ends there.

Then the killed process's log is read (the segments of its recorder's run: the headers'
``first_segment``; the run is the one opened last before the kill). A round is ``ok`` when

* every segment reads with no corrupt record (a torn tail is allowed, and must be detected:
  ``torn_tail``, ``skipped_bytes``), and
* the newest readable record is no older than the flush interval plus ``SLACK_S`` before the
  kill (every record before the last flush is on disk), and
* every segment, rebuilt as ``log recover`` does, opens in the mcap library's default reader
  with its summary and gives every message the project's reader reads of it (``mcap_recovered``);

and ``driving`` when the log holds DriveCommand records with a non-zero drive torque, the
newest of them non-zero, and both the newest DriveCommand and the newest ``ImuSample`` (the
decoded MNAV data) are no older than the flush interval plus ``SLACK_S`` before the kill. All
times are on f1's own clock (its offset and drift from the scenario's ``[world]``, the same in
every round; the kill's time read on it just before the signal). After the last round the
whole log, every round's segments, is read again (``log``). The exit status is 0 when every
round is ok and driving and the whole log has no corrupt record, 1 otherwise; ``--json``
writes every round's figures and the summary.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import random
import signal
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from firmware_py.hil import SCENARIOS_DIR
from firmware_py.onboard.recorder.format import HEADER, segment_files
from firmware_py.onboard.recorder.reader import ReadStats, read_log, read_segment, rebuild_segment

ROBOT = "f1"
FLUSH_S = 0.1
FSYNC_S = 1.0
SLACK_S = 0.35          # the loop's own wake-up lateness on this machine, and the kill's
ALIVE_S = (1.0, 2.5)    # the kill this long after the plant's start (uniform)
SENSOR_TOPIC = "ImuSample"
TORQUE_EPS_N_M = 1e-6


class _Killed(Exception):
    """Raised from the run's inject hook right after the kill: the round's run is over."""


@contextlib.contextmanager
def recorder_flushing(flush_s: float, fsync_s: float):
    """The HIL's robot configs with the recorder flushing every ``flush_s`` and fdatasyncing
    every ``fsync_s`` (the HIL flushes every second), while the block runs."""
    from firmware_py.hil.run import fullstack
    original = fullstack.robot_config

    def robot_config(*args: Any, **kwargs: Any) -> dict[str, Any]:
        raw = original(*args, **kwargs)
        raw["recorder"].update(flush_interval_s=flush_s, fsync_interval_s=fsync_s)
        return raw
    fullstack.robot_config = robot_config
    try:
        yield
    finally:
        fullstack.robot_config = original


def scenario(alive_s: float):
    """thesis-fullstack.toml with its leader and f1 only, a little longer than ``alive_s``."""
    from firmware_py.hil import scenario as scenario_mod
    raw = tomllib.loads((SCENARIOS_DIR / "thesis-fullstack.toml").read_text())
    raw["followers"] = [f for f in raw["followers"] if f["name"] == ROBOT]
    raw.update(name="durability", duration_s=alive_s + 3.0)
    return scenario_mod.from_dict(raw, "<durability>")


class Killer:
    """The run's inject hook: ``alive_s`` after the plant's first tick, notes the time on the
    robot's clock, kills ``ROBOT``'s process with SIGKILL and raises ``_Killed``."""

    def __init__(self, alive_s: float) -> None:
        self.alive_s = alive_s
        self.killed_us: int | None = None
        self.alive_wall_s: float | None = None
        self._t0: float | None = None

    def __call__(self, t_us: int, stack) -> None:
        now = time.perf_counter()
        if self._t0 is None:
            self._t0 = now
        if now - self._t0 < self.alive_s or not stack.ready[ROBOT]:
            return
        self.killed_us = stack.clocks[ROBOT].now_us()
        stack.signal(ROBOT, signal.SIGKILL)
        self.alive_wall_s = now - self._t0
        raise _Killed


def recorder_runs(log_dir: Path, name: str) -> list[dict[str, Any]]:
    """The recorder runs in ``name``'s log, in order: each run's segment paths and the robot's
    clock when it opened (its header's ``open_t_us``). A segment without a header (created
    just before a crash) belongs to the run before it."""
    runs: list[dict[str, Any]] = []
    for _, path in segment_files(log_dir, name):
        header = next(iter(read_segment(path)), None)
        if header is not None and header.kind == HEADER:
            head = header.json()
            if not runs or head["first_segment"] != runs[-1]["first_segment"]:
                runs.append({"first_segment": head["first_segment"], "open_t_us": head["open_t_us"], "paths": []})
        if runs:
            runs[-1]["paths"].append(path)
    return runs


def check_round(paths: list[Path], killed_us: int, flush_s: float = FLUSH_S, slack_s: float = SLACK_S) -> dict[str, Any]:
    """One killed process's log (its recorder run's ``paths``) against the kill at
    ``killed_us`` (the robot's clock): the checks of the module docstring."""
    stats = ReadStats()
    newest = {"record": None, "command": None, "sensor": None}
    records = commands = driving_commands = sensors = 0
    last_tau = None
    for path in paths:
        for rec in read_segment(path, stats):
            records += 1
            if rec.kind == HEADER:
                continue
            newest["record"] = rec.t_us if newest["record"] is None else max(newest["record"], rec.t_us)
            if rec.name == "DriveCommand":
                commands += 1
                tau = float(rec.json()["tau_drive_n_m"])
                driving_commands += abs(tau) > TORQUE_EPS_N_M
                if newest["command"] is None or rec.t_us >= newest["command"]:
                    newest["command"], last_tau = rec.t_us, tau
            elif rec.name == SENSOR_TOPIC:
                sensors += 1
                newest["sensor"] = rec.t_us if newest["sensor"] is None else max(newest["sensor"], rec.t_us)
    age = {k: None if v is None else (killed_us - v) * 1e-6 for k, v in newest.items()}
    bound = flush_s + slack_s

    def fresh(key: str) -> bool:
        return age[key] is not None and age[key] <= bound
    recovered = mcap_recovered(paths)
    ok = stats.corrupt_records == 0 and fresh("record") and recovered["matches"]
    driving = (driving_commands > 0 and last_tau is not None and abs(last_tau) > TORQUE_EPS_N_M
               and fresh("command") and fresh("sensor"))
    return {"segments": len(paths), "records": records, "commands": commands, "driving_commands": driving_commands,
            "last_torque_n_m": last_tau, "sensor_records": sensors, "corrupt": stats.corrupt_records,
            "torn_tail": stats.torn_tail, "skipped_bytes": stats.skipped_bytes,
            "newest_record_age_s": age["record"], "newest_command_age_s": age["command"],
            "newest_sensor_age_s": age["sensor"], "mcap_recovered": recovered, "ok": ok, "driving": driving}


def mcap_recovered(paths: list[Path]) -> dict[str, Any]:
    """The killed run's segments rebuilt (``log recover``) and read back with the mcap library's
    default reader, CRCs checked, through their summary: ``matches`` when every one has its
    summary and gives as many messages as the project's reader reads of the torn original."""
    import io
    from mcap.reader import make_reader
    messages = ours = 0
    matches = True
    for path in paths:
        data = path.read_bytes()
        own = sum(1 for r in read_segment(path) if r.kind != HEADER)
        rebuilt = rebuild_segment(data)
        if rebuilt is None:
            matches = False
            continue
        reader = make_reader(io.BytesIO(rebuilt), validate_crcs=True)
        summary = reader.get_summary()
        n = sum(1 for _ in reader.iter_messages())
        matches = matches and summary is not None and n == own == summary.statistics.message_count
        messages += n
        ours += own
    return {"messages": messages, "reader_messages": ours, "matches": matches}


def one_round(i: int, alive_s: float, work: Path) -> dict[str, Any]:
    """Round ``i``: its run in ``work/run-i``, f1 killed ``alive_s`` after the plant's start,
    its log (in ``work/log``) checked."""
    from firmware_py.hil.run import sim
    killer = Killer(alive_s)
    t0 = time.perf_counter()
    with recorder_flushing(FLUSH_S, FSYNC_S):
        try:
            sim.run(scenario(alive_s), realtime=True, run_dir=work / f"run-{i}", record_dir=work / "log", inject=killer)
        except _Killed:
            pass
    row: dict[str, Any] = {"round": i, "alive_s": killer.alive_wall_s, "wall_s": time.perf_counter() - t0}
    if killer.killed_us is None:
        return {**row, "ok": False, "driving": False, "error": "the run ended before the kill"}
    opened = [r for r in recorder_runs(work / "log", ROBOT) if r["open_t_us"] < killer.killed_us]
    if not opened:
        return {**row, "ok": False, "driving": False, "error": "no recorder run opened before the kill"}
    return {**row, **check_round(opened[-1]["paths"], killer.killed_us)}


def run(kills: int, seed: int, work: Path) -> dict[str, Any]:
    """``kills`` rounds in ``work``; the summary with every round."""
    rng = random.Random(seed)
    t0 = time.perf_counter()
    rounds = []
    for i in range(1, kills + 1):
        rounds.append(one_round(i, rng.uniform(*ALIVE_S), work))
        r = rounds[-1]
        print(f"{i:3d}: alive {_fmt(r['alive_s'], '.2f')} s, {r.get('records', 0)} records, "
              f"{r.get('driving_commands', 0)} commands with torque, newest record "
              f"{_fmt(r.get('newest_record_age_s'))} s before the kill, ok {r['ok']}, driving {r['driving']}"
              + (f", {r['error']}" if "error" in r else ""), flush=True)
    stats = ReadStats()
    log_records = sum(1 for _ in read_log(work / "log", ROBOT, stats))

    def largest(key: str) -> float | None:
        values = [r[key] for r in rounds if r.get(key) is not None]
        return max(values) if values else None
    return {"kills_asked": kills, "kills": sum("error" not in r for r in rounds), "ok": sum(r["ok"] for r in rounds),
            "driving": sum(r["driving"] for r in rounds),
            "torn_tails": sum(bool(r.get("torn_tail")) for r in rounds),
            "corrupt_records": sum(r.get("corrupt", 0) for r in rounds),
            "newest_record_age_s_max": largest("newest_record_age_s"),
            "newest_command_age_s_max": largest("newest_command_age_s"),
            "newest_sensor_age_s_max": largest("newest_sensor_age_s"),
            "log": {"records": log_records, **stats.as_dict()},
            "flush_interval_s": FLUSH_S, "fsync_interval_s": FSYNC_S, "slack_s": SLACK_S, "alive_s": list(ALIVE_S),
            "seed": seed, "wall_s": time.perf_counter() - t0, "rounds": rounds}


def _fmt(x: float | None, spec: str = ".3f") -> str:
    return "-" if x is None else format(x, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", "--out", dest="json", help="write the rounds and the summary to this file")
    ap.add_argument("--keep", help="run in this directory (kept) instead of a temporary one")
    args = ap.parse_args(argv)
    if args.kills < 1:
        ap.error("--kills: at least 1")
    if args.keep:
        work = Path(args.keep)
        work.mkdir(parents=True, exist_ok=True)
        summary = run(args.kills, args.seed, work)
    else:
        with tempfile.TemporaryDirectory(prefix="firmware-py-kill-") as tmp:
            summary = run(args.kills, args.seed, Path(tmp))
    print()
    print("| round | alive (s) | records | commands (torque != 0) | last torque (N m) | newest record / command / "
          "IMU before the kill (s) | torn tail | ok | driving |")
    print("|---:|---:|---:|---:|---:|---:|---|---|---|")
    for r in summary["rounds"]:
        print(f"| {r['round']} | {_fmt(r['alive_s'], '.2f')} | {r.get('records', 0)} | {r.get('commands', 0)} "
              f"({r.get('driving_commands', 0)}) | {_fmt(r.get('last_torque_n_m'), '.2f')} | "
              f"{_fmt(r.get('newest_record_age_s'))} / {_fmt(r.get('newest_command_age_s'))} / "
              f"{_fmt(r.get('newest_sensor_age_s'))} | {r.get('torn_tail')} | {r['ok']} | {r['driving']} |")
    n = summary["kills"]
    log = summary["log"]
    print(f"{summary['ok']}/{n} kills left readable logs with records up to the last flush, {summary['driving']}/{n} "
          f"while driving ({summary['kills_asked']} asked); {summary['torn_tails']} torn tails detected; "
          f"{summary['corrupt_records']} corrupt records; newest record at most "
          f"{_fmt(summary['newest_record_age_s_max'])} s before the kill (flush interval {FLUSH_S} s + slack {SLACK_S} s); "
          f"the whole log: {log['segments']} segments, {log['records']} records, {log['corrupt_records']} corrupt; "
          f"{summary['wall_s']:.0f} s wall")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    good = n == args.kills and summary["ok"] == n and summary["driving"] == n and log["corrupt_records"] == 0
    return 0 if good else 1


if __name__ == "__main__":
    from firmware_py.kernel.process import limit_blas_threads
    limit_blas_threads()
    sys.exit(main())
