"""Replay of a recorder log through the robot's own runtime (``python -m firmware_py replay``).

Open loop: the runtime is rebuilt from the configuration and start-up parameters the log
holds, its devices are the recorded streams (``sim://`` devices that hand each port's
recorded bytes back at their recorded times), and its loop is run on a simulated clock at the
recorded task times. Its commands are compared with the recorded ones: with the same code and
parameters they are bit-identical; after a change (``--param NAME=VALUE``, a code change) the
report names the first tick that differs and by how much (ArduPilot's ``check_replay`` in
spirit). Why the times are the recorded ones: the runtime stamps what it records with the
time its task was given, so every task run that read a byte or wrote a command is in the log
at the time it ran; a run that left nothing behind read nothing and changed nothing.

Logs without commands (the importers' logs of real vehicles) are run on the loop's own
deadlines instead, and scored against their ``Truth`` topic.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from firmware_py.drivers.transport import SimDevices
from firmware_py.onboard import config as config_mod
from firmware_py.onboard.recorder.format import EVENT, HEADER, RAW_IN, SUFFIX, TOPIC, log_names, segment_name
from firmware_py.onboard.recorder.reader import ReadStats, read_log
from firmware_py.kernel.clock import SimClock
from firmware_py.kernel.messages import DriveCommand

PORTS = ("mnav", "encoder", "pwm", "radio", "gcs")


class ReplayError(ValueError):
    """A log that cannot be replayed (no configuration, unknown robot, a missing key file)."""


@dataclass
class Log:
    robot: str
    header: dict[str, Any]
    config_raw: dict[str, Any]
    loop_t0_us: int
    params: dict[str, float]
    raw_in: dict[str, list[tuple[int, bytes]]]
    commands: list[DriveCommand]
    times: list[int]                                  # every record time from the start, in order
    topics: dict[str, list[tuple[int, dict[str, Any]]]]
    stats: ReadStats
    end_us: int = 0
    directory: Path | None = None                     # where the log is (its robot's other logs beside it)
    runs: int = 1                                     # the runs the robot's log holds (this is one)

    @property
    def duration_s(self) -> float:
        return max(self.end_us - self.loop_t0_us, 0) * 1e-6


def load(path: str | Path, robot: str | None = None, run: int = -1) -> Log:
    """A robot's log: a segment file (the robot's other segments beside it are read too) or a
    directory (``robot`` names whose, when it holds several). A robot's log holds every run of
    its runtime (each boot, each restart after a kill): ``run`` picks one, as a Python index
    (default the last)."""
    path = Path(path)
    if path.is_file():
        name = segment_name(path)
        if name is None:
            raise ReplayError(f"{path}: not a recorder segment (NAME.NNNNN{SUFFIX})")
        directory, robot = path.parent, robot or name
    elif path.is_dir():
        directory = path
        names = log_names(path)
        if robot is None:
            if len(names) != 1:
                raise ReplayError(f"{path}: holds the logs of {names or 'no robot'}; name one with --robot")
            robot = names[0]
        elif robot not in names:
            raise ReplayError(f"{path}: no log of robot {robot!r} (there are {names})")
    else:
        raise ReplayError(f"{path}: no such log")
    stats = ReadStats()
    header: dict[str, Any] | None = None
    runs: list[_Run] = [_Run()]          # the records before the first runtime_start: a run without one
    last_header: dict[str, Any] | None = None
    for rec in read_log(directory, robot, stats):
        if rec.kind == HEADER:
            last_header = rec.json()
            header = header or last_header
            continue
        if rec.kind == EVENT and rec.name == "runtime_start":
            fields = rec.json()
            if runs[-1].started or runs[-1].times:
                runs.append(_Run())
            runs[-1].started, runs[-1].header = True, last_header
            runs[-1].loop_t0, runs[-1].params = int(fields["loop_t0_us"]), dict(fields.get("params", {}))
            runs[-1].end = max(runs[-1].end, rec.t_us)
            continue
        runs[-1].add(rec)
    if header is None:
        raise ReplayError(f"{directory}: no readable header for robot {robot!r}")
    runs = [r for r in runs if r.started or r.times]
    if not isinstance((header.get("metadata") or {}).get("config"), dict):
        raise ReplayError(f"{directory}: the log of {robot!r} holds no configuration (recorded before replay "
                          f"existed?); it cannot be replayed")
    try:
        chosen = runs[run]
    except IndexError:
        raise ReplayError(f"{directory}: the log of {robot!r} holds {len(runs)} run(s); there is no run {run}") from None
    header = chosen.header or header              # the run's own (its boot's configuration)
    meta = header.get("metadata") or {}
    if not isinstance(meta.get("config"), dict):
        raise ReplayError(f"{directory}: run {run} of the log of {robot!r} holds no configuration; it cannot be "
                          f"replayed")
    loop_t0 = chosen.loop_t0
    if loop_t0 is None:
        loop_t0 = int(meta.get("loop_t0_us", header.get("open_t_us", 0)))
    chosen.times.sort()
    return Log(robot, header, meta["config"], loop_t0, chosen.params, chosen.raw_in, chosen.commands, chosen.times,
               chosen.topics, stats, chosen.end, directory, len(runs))


@dataclass
class _Run:
    """One run's records of a robot's log (``load``)."""

    started: bool = False
    header: dict[str, Any] | None = None
    loop_t0: int | None = None
    params: dict[str, float] = field(default_factory=dict)
    raw_in: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)
    commands: list[DriveCommand] = field(default_factory=list)
    topics: dict[str, list[tuple[int, dict[str, Any]]]] = field(default_factory=dict)
    times: list[int] = field(default_factory=list)
    end: int = 0

    def add(self, rec) -> None:
        self.end = max(self.end, rec.t_us)
        raw_in, commands, topics, times = self.raw_in, self.commands, self.topics, self.times
        if rec.kind == RAW_IN:
            raw_in.setdefault(rec.name, []).append((rec.t_us, rec.payload))
        elif rec.kind == TOPIC:
            fields = rec.json()
            if rec.name == "DriveCommand":
                commands.append(DriveCommand(int(fields["t_us"]), float(fields["tau_drive_n_m"]),
                                             float(fields["steer_cmd_rad"])))
            else:                          # by class name ("firmware_py.hil.data.importers.Truth" -> "Truth")
                topics.setdefault(rec.name.rsplit(".", 1)[-1], []).append((rec.t_us, fields))
        if rec.kind != EVENT and (not times or times[-1] != rec.t_us):
            times.append(rec.t_us)


class RecordedPort:
    """A device that gives back what the port read, at the times it read it, and keeps
    what the runtime writes (compared by nobody: the commands are the result)."""

    def __init__(self, chunks: list[tuple[int, bytes]], clock: SimClock) -> None:
        self._chunks, self._i, self._clock = chunks, 0, clock
        self.written = 0

    def device_output(self) -> bytes:
        now, out = self._clock.now_us(), []
        while self._i < len(self._chunks) and self._chunks[self._i][0] <= now:
            out.append(self._chunks[self._i][1])
            self._i += 1
        return b"".join(out)

    def device_input(self, data: bytes) -> None:
        self.written += len(data)


def parse_overrides(items: list[str]) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise ReplayError(f"--param {item!r}: expected NAME=VALUE with a number")
    return out


@dataclass
class Divergence:
    index: int
    t_s: float
    recorded: tuple[float | None, float | None]
    replayed: tuple[float | None, float | None]


@dataclass
class ReplayRun:
    log: Log
    commands: list[DriveCommand] = field(default_factory=list)
    wall_s: float = 0.0
    runtime_summary: dict[str, Any] = field(default_factory=dict)
    estimates: list[tuple[int, Any]] = field(default_factory=list)


def _runtime_config(log: Log, key_file: str | None) -> config_mod.RobotConfig:
    raw = copy.deepcopy(log.config_raw)
    raw.setdefault("devices", {})
    raw["recorder"] = {**raw.get("recorder", {}), "enabled": False}
    raw["params"] = {"file": ""}
    raw.setdefault("link", {})["tlog_dir"] = ""
    if key_file is not None:
        raw["link"]["signing_key_file"] = key_file
    loop = raw.setdefault("loop", {})
    loop.update(realtime_priority=0, cpus=[], lock_memory=False)
    try:
        return config_mod.from_dict(raw, f"<replay of {log.robot}>")
    except config_mod.ConfigError as exc:
        if "signing_key_file" in str(exc):
            raise ReplayError(f"{exc} (the fleet key of the recorded run: give it with --key-file)") from None
        raise


def run(log: Log, overrides: dict[str, float] | None = None, key_file: str | None = None,
        progress: Callable[[int, int], None] | None = None) -> ReplayRun:
    """The runtime over the log's streams on a simulated clock; its commands."""
    from firmware_py.onboard.runtime import Runtime
    clock = SimClock(log.loop_t0_us)
    sims = SimDevices("replay")
    cfg = _runtime_config(log, key_file)
    devices = {}
    try:
        raw_devices = {}
        for port in PORTS:
            if port == "gcs" and not cfg.devices.gcs:
                continue
            devices[port] = RecordedPort(log.raw_in.get(port, []), clock)
            raw_devices[port] = sims.add(port, devices[port])
        cfg = config_mod.from_dict({**cfg.raw, "devices": {**cfg.raw["devices"], **raw_devices}}, cfg.source)
        unix0 = int(log.header.get("unix_us", 0)) - int(log.header.get("open_t_us", log.loop_t0_us))
        out = ReplayRun(log)
        runtime = Runtime(cfg, clock, lambda: unix0 + clock.now_us(), on_command=out.commands.append)
        for name, value in {**log.params, **(overrides or {})}.items():
            try:
                runtime.robot.params.set(name, value)
            except (KeyError, ValueError) as exc:
                raise ReplayError(f"parameter {name}={value}: {exc}") from None
        schedule = log.times if log.commands else _deadlines(runtime, log)
        wall0 = time.perf_counter()
        n = len(schedule)
        for i, t in enumerate(schedule):
            if t < clock.now_us():
                continue
            clock.set_us(t)
            runtime.loop.run_due(t)
            if runtime.nav.ready and "Truth" in log.topics:
                est = runtime.nav.estimate()
                if est is not None:
                    out.estimates.append((t, est))
            if progress is not None and i % 500 == 0:
                progress(i, n)
        out.wall_s = time.perf_counter() - wall0
        out.runtime_summary = runtime.summary()
        runtime.close()
        return out
    finally:
        sims.close()


def _deadlines(runtime, log: Log) -> list[int]:
    """The loop's own deadlines over the log (and its record times), for logs without commands."""
    loop, out, t = runtime.loop, set(log.times), log.loop_t0_us
    periods = [round(p) for p in loop.period_us.values()]
    step = min(periods)
    while t <= log.end_us:
        out.add(t)
        t += step
    return sorted(out)


def compare(recorded: list[DriveCommand], replayed: list[DriveCommand], t0_us: int) -> dict[str, Any]:
    """Commands tick by tick: how many are bit-identical, the first that is not, the largest
    differences."""
    if not recorded:                       # an imported recording: nothing to compare with
        return {"commands_total": 0, "commands_replayed": len(replayed), "commands_identical": 0,
                "first_divergence_t_s": None}
    n = min(len(recorded), len(replayed))
    identical = 0
    first: Divergence | None = None
    max_tau = max_u = 0.0
    for i in range(n):
        a, b = recorded[i], replayed[i]
        same = a.t_us == b.t_us and _bits(a.tau_drive_n_m) == _bits(b.tau_drive_n_m) and \
            _bits(a.steer_cmd_rad) == _bits(b.steer_cmd_rad)
        if same:
            identical += 1
            continue
        max_tau = max(max_tau, abs(a.tau_drive_n_m - b.tau_drive_n_m))
        max_u = max(max_u, abs(a.steer_cmd_rad - b.steer_cmd_rad))
        if first is None:
            first = Divergence(i, (a.t_us - t0_us) * 1e-6, (a.tau_drive_n_m, a.steer_cmd_rad),
                               (b.tau_drive_n_m, b.steer_cmd_rad))
    report: dict[str, Any] = {"commands_total": len(recorded), "commands_replayed": len(replayed),
                              "commands_identical": identical,
                              "first_divergence_t_s": None if first is None else first.t_s}
    if len(recorded) != len(replayed) and first is None and n < max(len(recorded), len(replayed)):
        t = (recorded if len(recorded) > n else replayed)[n].t_us
        report["first_divergence_t_s"] = (t - t0_us) * 1e-6
        first = Divergence(n, (t - t0_us) * 1e-6, (None, None), (None, None))   # one list is longer
    if first is not None:
        report["first_divergence"] = {"tick": first.index, "t_s": first.t_s,
                                      "recorded": {"tau_drive_n_m": first.recorded[0], "steer_cmd_rad": first.recorded[1]},
                                      "replayed": {"tau_drive_n_m": first.replayed[0], "steer_cmd_rad": first.replayed[1]}}
        report["max_abs_difference"] = {"tau_drive_n_m": max_tau, "steer_cmd_rad": max_u}
    return report


def _bits(x: float) -> bytes:
    import struct
    return struct.pack("<d", x)


def report(out: ReplayRun) -> dict[str, Any]:
    log = out.log
    result: dict[str, Any] = {"robot": log.robot, "log_duration_s": log.duration_s, "wall_s": out.wall_s,
                              "realtime_factor": log.duration_s / out.wall_s if out.wall_s > 0 else None,
                              **compare(log.commands, out.commands, log.loop_t0_us),
                              "log": {"records": log.stats.records, "segments": log.stats.segments,
                                      "corrupt_records": log.stats.corrupt_records,
                                      "skipped_bytes": log.stats.skipped_bytes, "torn_tail": log.stats.torn_tail},
                              "runtime": {k: out.runtime_summary.get(k) for k in ("nav", "mnav", "encoder", "decision")}}
    if "Truth" in log.topics:
        result["estimation"] = score(out)
    return result


def score(out: ReplayRun) -> dict[str, Any]:
    """The replayed estimate against the log's ``Truth`` topic (imported real recordings)."""
    import numpy as np
    truth = out.log.topics["Truth"]
    tt = np.array([t for t, _ in truth], float)
    if not out.estimates or tt.size < 2:
        return {}
    te = np.array([t for t, _ in out.estimates], float)
    keep = (te >= tt[0]) & (te <= tt[-1])
    te = te[keep]
    est = [e for (t, e), k in zip(out.estimates, keep) if k]
    tx = np.interp(te, tt, [f["x_m"] for _, f in truth])
    ty = np.interp(te, tt, [f["y_m"] for _, f in truth])
    head = np.unwrap([f["heading_rad"] for _, f in truth])
    th = np.interp(te, tt, head)
    ex = np.array([e.state.x_m for e in est]) - tx
    ey = np.array([e.state.y_m for e in est]) - ty
    eh = np.angle(np.exp(1j * (np.array([e.state.heading_rad for e in est]) - th)))
    pos = np.hypot(ex, ey)
    return {"samples": int(te.size), "position_error_rms_m": float(np.sqrt(np.mean(pos ** 2))),
            "position_error_max_m": float(pos.max()), "heading_error_rms_deg": float(np.degrees(np.sqrt(np.mean(eh ** 2))))}
