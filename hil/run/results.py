"""What a scenario run recorded and what it sums up to.

The runner (``firmware_py.hil.run.sim``) records per control tick each follower's formation
(``FollowerTrace``) and, with emulated sensors, each robot's navigation errors against the
truth (``record_navigation``); ``SimRun`` holds the run. ``summarise`` is its result: each
follower's formation error from the true poses (``formation_figures``), the non-finite
commands, the closest two robots came, the loop's timing, the radio's load and the
estimation errors. ``summary_table`` and ``compare_table`` are the terminal tables of the
``sim`` and ``compare`` commands.

The formation error, one definition everywhere (``formation_figures``):

* the settling rule: a follower has *settled* at the first tick after which its separation
  error stays below ``SETTLING_SEPARATION_M`` (5 cm) and its bearing error below
  ``SETTLING_BEARING_DEG`` (1 deg) to the run's end; it has *converged* when it settled at
  least ``CONVERGED_DWELL_S`` (10 s) before the end;
* ``separation_error_rms_settled_m`` / ``bearing_error_rms_settled_deg``: the RMS over the
  settled window, from the settling time to the run's end; None when the follower has not
  converged (or the run was stopped);
* ``separation_error_rms_last_quarter_m`` / ``bearing_error_rms_last_quarter_deg``: the RMS
  over the last 25 % of the run, whatever happened before.

Tables show the settled-window RMS, and say "not settled" (with the last-quarter figure)
where there is none.
"""

from __future__ import annotations

import math
import signal
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import FormationSetpoint, VehicleState
from firmware_py.hil.scenario import FollowerSpec, Scenario

if TYPE_CHECKING:
    from firmware_py.onboard.robot import Robot
    from firmware_py.hil.world.radio import RadioNetwork

SETTLING_SEPARATION_M = 0.05
SETTLING_BEARING_DEG = 1.0
CONVERGED_DWELL_S = 10.0         # converged: settled at least this long before the run's end
ESTIMATION_SETTLE_S = 10.0      # estimation errors are reported after the filters' first 10 s
MODEM_BYTES_PER_S = 11_520      # 115200 baud, 8N1
ESTIMATION_KEYS = ("t", "pos", "head", "speed", "steer", "rel")


@dataclass
class FollowerTrace:
    """Per-tick record of one follower (lists of floats; arrays after the run)."""

    name: str
    controller: str
    formation: str
    follows: str
    setpoint: FormationSetpoint
    columns: dict[str, list[float]] = field(default_factory=dict)

    def append(self, tick: int, **values: float) -> None:
        """Values of control tick ``tick``; ticks a column missed (no estimate yet, nothing
        heard from the leader) read NaN."""
        for key, value in values.items():
            column = self.columns.setdefault(key, [])
            column.extend([math.nan] * (tick - len(column)))
            column.append(value)

    def array(self, key: str) -> np.ndarray:
        column = self.columns[key]
        length = max(len(c) for c in self.columns.values())
        return np.asarray(column + [math.nan] * (length - len(column)), dtype=float)


@dataclass
class SimRun:
    scenario: Scenario
    t_s: np.ndarray
    positions: dict[str, np.ndarray]          # robot -> (ticks, 3): x, y, heading
    followers: list[FollowerTrace]
    nonfinite: dict[str, int]
    tick_us: np.ndarray
    wall_s: float
    result: dict[str, Any]
    aborted: dict[str, Any] | None = None   # why the run stopped early, if it did
    radio: dict[str, dict[str, Any]] = field(default_factory=dict)
    estimation: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)   # emulated sensors only
    robots: dict[str, dict[str, Any]] = field(default_factory=dict)   # each runtime's final mode and changes


# -- per tick ----------------------------------------------------------------------------------

def record_navigation(estimation: dict[str, dict[str, list[float]]], estimates: dict[str, Any] | None, t_s: float,
                      truth: dict[str, VehicleState], followers: Sequence[FollowerSpec]) -> None:
    """Into ``estimation`` (per robot, its errors at the ticks it had an estimate): each
    robot's navigation estimate at ``t_s`` against its true state, and each follower's
    estimated position relative to the robot it follows. ``estimates`` per robot (None before
    its filter is ready); None instead: the robots observe the truth, nothing to record."""
    if estimates is None:
        return
    believed = {}
    for name, est in estimates.items():
        believed[name] = None if est is None else est.state
        _record_estimate(estimation.setdefault(name, {k: [] for k in ESTIMATION_KEYS}), t_s, est, truth[name])
    for f in followers:
        _record_relative(estimation[f.name], believed[f.name], believed[f.follows], truth[f.name], truth[f.follows])


def _record_estimate(rec: dict[str, list[float]], t_s: float, est, truth: VehicleState) -> None:
    if est is None:
        return
    s = est.state
    rec["t"].append(t_s)
    rec["pos"].append(math.hypot(s.x_m - truth.x_m, s.y_m - truth.y_m))
    rec["head"].append(wrap_angle(s.heading_rad - truth.heading_rad))
    rec["speed"].append(s.speed_mps - truth.speed_mps)
    rec["steer"].append(s.steer_rad - truth.steer_rad)


def _record_relative(rec: dict[str, list[float]], own: VehicleState | None, lead: VehicleState | None,
                     own_truth: VehicleState, lead_truth: VehicleState) -> None:
    if own is None or lead is None or len(rec["rel"]) >= len(rec["t"]):
        return
    rec["rel"].append(math.hypot((own.x_m - lead.x_m) - (own_truth.x_m - lead_truth.x_m),
                                 (own.y_m - lead.y_m) - (own_truth.y_m - lead_truth.y_m)))


# -- what a run sums up to ---------------------------------------------------------------------

def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else 0.0


def settling_time(t_s: np.ndarray, sep_err_m: np.ndarray, bearing_err_deg: np.ndarray) -> float | None:
    """First time after which |separation error| < 5 cm and |bearing error| < 1 deg hold to the end."""
    outside = (np.abs(sep_err_m) >= SETTLING_SEPARATION_M) | (np.abs(bearing_err_deg) >= SETTLING_BEARING_DEG)
    if not outside.any():
        return float(t_s[0])
    last = int(np.flatnonzero(outside)[-1])
    return None if last + 1 >= t_s.size else float(t_s[last + 1])


def converged(t_s: np.ndarray, settle_s: float | None, dwell_s: float = CONVERGED_DWELL_S) -> bool:
    """Settled (``settling_time``) and held so for at least ``dwell_s`` to the run's end."""
    return settle_s is not None and t_s.size > 0 and float(t_s[-1]) - settle_s >= dwell_s


def formation_figures(t_s: np.ndarray, sep_err_m: np.ndarray, bearing_err_deg: np.ndarray,
                      stopped: bool = False) -> dict[str, Any]:
    """A follower's formation error over a run (the module docstring's definitions): the
    settling time, whether it converged, the settled-window and the last-quarter RMS and the
    last quarter's largest errors. ``stopped``: the run was cut short (nothing settled)."""
    t_s, sep, bearing = np.asarray(t_s, float), np.asarray(sep_err_m, float), np.asarray(bearing_err_deg, float)
    n = min(t_s.size, sep.size, bearing.size)
    t_s, sep, bearing = t_s[:n], sep[:n], bearing[:n]
    settle = None if stopped or n == 0 else settling_time(t_s, sep, bearing)
    done = converged(t_s, settle)
    tail = slice(int(math.floor(0.75 * n)), n)
    window = t_s >= settle if done else None
    return {"settling_time_s": settle, "converged": done,
            "separation_error_rms_settled_m": _rms(sep[window]) if done else None,
            "bearing_error_rms_settled_deg": _rms(bearing[window]) if done else None,
            "separation_error_rms_last_quarter_m": _rms(sep[tail]) if n else None,
            "bearing_error_rms_last_quarter_deg": _rms(bearing[tail]) if n else None,
            "separation_error_max_last_quarter_m": float(np.max(np.abs(sep[tail]))) if n else None,
            "bearing_error_max_last_quarter_deg": float(np.max(np.abs(bearing[tail]))) if n else None}


def formation_rms(f: dict[str, Any]) -> tuple[float | None, float | None]:
    """A result's (separation m, bearing deg) settled-window RMS: None, None if it did not settle."""
    return f.get("separation_error_rms_settled_m"), f.get("bearing_error_rms_settled_deg")


def worst_rms(f: dict[str, Any]) -> float:
    """The separation figure a verdict ranks followers by: the settled-window RMS, infinite
    for a follower that did not settle."""
    sep = f.get("separation_error_rms_settled_m")
    return math.inf if sep is None else sep


def formation_cell(f: dict[str, Any], digits: int = 1) -> str:
    """A table cell: the settled-window separation and bearing RMS, or "not settled" with the
    last quarter's figures."""
    sep, bearing = formation_rms(f)
    if sep is not None:
        return f"{_length(sep, digits)} / {bearing:.{max(digits + 1, 2)}f}°"
    last_sep, last_bearing = f.get("separation_error_rms_last_quarter_m"), f.get("bearing_error_rms_last_quarter_deg")
    if last_sep is None:
        return "—"
    return f"not settled (last quarter {_length(last_sep, digits)} / {last_bearing:.{max(digits + 1, 2)}f}°)"


def _length(x: float, digits: int = 1) -> str:
    """Millimetres below a metre, metres above."""
    return f"{1000 * x:.{digits}f} mm" if abs(x) < 1.0 else f"{x:.2f} m"


def along_track_error(trace: FollowerTrace) -> np.ndarray:
    """How far ahead of its formation point the follower is along the leader's heading (m):
    for an abreast follower, what its bearing error is made of."""
    hd = trace.array("heading_d_rad")
    return (trace.array("x_m") - trace.array("x_d_m")) * np.cos(hd) + (trace.array("y_m") - trace.array("y_d_m")) * np.sin(hd)


def follower_errors(trace: FollowerTrace) -> tuple[np.ndarray, np.ndarray]:
    """Separation error (m) and bearing error (deg) per tick, from the true poses."""
    sep = trace.array("separation_m") - trace.setpoint.separation_m
    bearing = np.degrees(np.angle(np.exp(1j * (trace.array("bearing_rad") - trace.setpoint.bearing_rad))))
    return sep, bearing


def estimation_summary(est: dict[str, np.ndarray]) -> dict[str, float | None]:
    keep = est["t"] >= ESTIMATION_SETTLE_S
    if not keep.any():
        return {}
    out: dict[str, float | None] = {
        "position_error_rms_m": _rms(est["pos"][keep]),
        "heading_error_rms_deg": math.degrees(_rms(est["head"][keep])),
        "speed_error_rms_mps": _rms(est["speed"][keep]),
        "steer_error_rms_rad": _rms(est["steer"][keep]),
    }
    if est["rel"].size == est["t"].size:
        out["relative_position_error_rms_m"] = _rms(est["rel"][keep])
    return out


def link_report(robots: dict[str, Robot], network: RadioNetwork, duration_s: float) -> dict[str, Any]:
    """What went over the radio: per robot frames and bytes sent (radio and base-station
    link), the followers' view of the robot they follow, and the fleet's share of one modem."""
    robots_out: dict[str, Any] = {}
    total = 0
    for name, robot in robots.items():
        sent = {port: transport.counters.bytes_out for port, transport in robot.session.ports.items()}
        total += sum(sent.values())
        entry: dict[str, Any] = {"bytes_sent": sent, "frames_sent": network.frames_sent.get(name, 0),
                                 "decoder": {port: dec.counters.as_dict() for port, dec in robot.session.decoders.items()}}
        if robot.spec.role == "follower":
            entry["leader_states_received"] = robot.link.received
            entry["leader_states_rejected"] = robot.link.rejected
        robots_out[name] = entry
    return {"robots": robots_out, "fleet_bytes_per_s": total / duration_s,
            "modem_fraction": total / duration_s / MODEM_BYTES_PER_S}


def robot_final(robot: Robot) -> dict[str, Any]:
    """A robot core's state at the end of the run (the result's ``robots``)."""
    return {"system_id": robot.spec.system_id, "mode": robot.mode, "armed": robot.armed,
            "controller": robot.controller, "params_changed": robot.params.changed()}


KILL_DEADLINE_S = 18.0          # a killed robot is expected back (READY and, a follower, in formation) this soon
FORMATION_BACK_SEPARATION_M = 0.1
FORMATION_BACK_BEARING_DEG = 2.0
FORMATION_BACK_DWELL_S = 2.0


def kill_report(kill: dict[str, Any], traces: list[FollowerTrace], dt_c: float,
                deadline_s: float = KILL_DEADLINE_S) -> dict[str, Any]:
    """A robot process killed with SIGKILL and restarted (a record of
    ``ProcessStack.kill_and_restart``), as measured:

    * ``action``: ``"restart"`` if the process was seen to die of SIGKILL (its exit status
      ``-9``) and a new process reached READY; ``"dead"`` if no new process reached READY
      (``restart_exit_status``: its exit status if it exited on its own, None if it was still
      starting at the run's end); ``"not_killed"`` if the process had already exited before the
      kill (``exit_status`` says how);
    * ``restart_ready_after_s``: wall time from the kill to the new process's READY;
    * ``recovered_after_s`` (a follower): time from the kill to the first tick from the new
      process's READY on of the first 2 s in which |separation error| < 0.1 m and |bearing
      error| < 2 deg held throughout (None: not within the run);
    * ``as_expected``: the restart happened and the robot was back within ``deadline_s`` of
      the kill (18 s: 8-13 s measured on a 2-core machine, with room for a busier host): a
      follower in formation (``recovered_after_s``), the leader READY.
    """
    ready = kill.get("ready_after_s")
    status = kill.get("exit_status")
    killed = bool(kill.get("was_running", True)) and status == -signal.SIGKILL
    if not killed:
        action = "not_killed"
    elif ready is None:
        action = "dead"
    else:
        action = "restart"
    out = {"kind": "process_kill", "target": kill["robot"], "start_s": kill["t_s"], "exit_status": status,
           "killed_by": signal.Signals(-status).name if isinstance(status, int) and status < 0 else None,
           "restart_ready_after_s": ready, "restart_exit_status": kill.get("restart_exit_status"),
           "action": action, "expected": ["restart"], "deadline_s": deadline_s}
    trace = next((t for t in traces if t.name == kill["robot"]), None)
    recovered = None
    if trace is not None and ready is not None:
        sep, bearing = follower_errors(trace)
        good = (abs(sep) < FORMATION_BACK_SEPARATION_M) & (abs(bearing) < FORMATION_BACK_BEARING_DEG)
        k0 = int(math.ceil((kill["t_s"] + ready) / dt_c - 1e-9))
        need = int(round(FORMATION_BACK_DWELL_S / dt_c))
        streak = 0
        for k in range(k0, good.size):
            streak = streak + 1 if good[k] else 0
            if streak >= need:
                recovered = (k - need + 1) * dt_c - kill["t_s"]
                break
    back_s = recovered if trace is not None else ready
    out.update(recovered_after_s=recovered,
               as_expected=action == "restart" and back_s is not None and back_s <= deadline_s)
    return out


def summarise(sim: SimRun) -> dict[str, Any]:
    """The run's result (the JSON of ``sim --result``)."""
    sc = sim.scenario
    n = sim.t_s.size
    tail = slice(int(math.floor(0.75 * n)), n)
    followers = []
    for trace in sim.followers:
        sep, bearing = follower_errors(trace)
        body = [trace.array(k)[tail] for k in ("body_e1_m", "body_e2_m", "body_e3_rad")]
        along = along_track_error(trace)[tail]
        followers.append({
            "name": trace.name,
            "controller": trace.controller,
            "formation": trace.formation,
            "follows": trace.follows,
            **formation_figures(sim.t_s, sep, bearing, stopped=sim.aborted is not None),
            "body_error_rms": [_rms(b) for b in body],
            "body_error_mean": [float(np.mean(b)) for b in body],
            "along_track_error_rms_m": _rms(along),
            "along_track_error_mean_m": float(np.mean(along)),
            "drive_torque_max_abs_n_m": float(np.max(np.abs(trace.array("tau_n_m")))),
            "steer_command_max_abs_rad": float(np.max(np.abs(trace.array("steer_cmd_rad")))),
            "nonfinite_commands": sim.nonfinite.get(trace.name),   # None: the robot reported nothing
        })
        if sim.radio:
            followers[-1]["radio"] = sim.radio["robots"][trace.name]
    names = list(sim.positions)
    min_sep = math.inf
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            dist = np.hypot(*(sim.positions[a][:, :2] - sim.positions[b][:, :2]).T)
            min_sep = min(min_sep, float(dist.min()))
    budget_us = 1e6 / sc.control_rate_hz
    result = {
        "scenario": sc.name,
        "duration_s": sc.duration_s,
        "wall_s": sim.wall_s,
        "realtime_factor": sc.duration_s / sim.wall_s if sim.wall_s > 0 else math.inf,
        "followers": followers,
        "min_separation_between_robots_m": min_sep,
        "faults": [],
        "loop": {
            "ticks": int(n),
            "overruns": int(np.count_nonzero(sim.tick_us > budget_us)),
            "tick_us_p50": float(np.percentile(sim.tick_us, 50)),
            "tick_us_p99": float(np.percentile(sim.tick_us, 99)),
        },
    }
    if sim.robots:
        result["robots"] = sim.robots
    if sim.radio:
        result["radio"] = {k: v for k, v in sim.radio.items() if k != "robots"}
    if sim.estimation:
        result["estimation"] = {"gps_profile": sc.sensors.gps_profile, "after_s": ESTIMATION_SETTLE_S,
                                **{n: estimation_summary(e) for n, e in sim.estimation.items()}}
    if sim.aborted:
        result["aborted"] = sim.aborted
    return result


# -- the terminal tables -----------------------------------------------------------------------

def summary_table(result: dict[str, Any]) -> str:
    """The terminal summary of a run: the formation per follower, then each runtime's loop."""
    lines = [f"{result['scenario']}: {result['duration_s']:.0f} s simulated in {result['wall_s']:.2f} s "
             f"({result['realtime_factor']:.1f}x real time)", "",
             "| follower | controller | separation / bearing RMS, settled window | along-track mean (mm) | settled (s) "
             "| non-finite |",
             "|---|---|---|---|---|---|"]
    for f in result["followers"]:
        settle = f["settling_time_s"]
        lines.append(f"| {f['name']} | {f['controller']} | {formation_cell(f, 2)} | "
                     f"{1000 * f['along_track_error_mean_m']:+.1f} | "
                     f"{'never' if settle is None else f'{settle:.1f}'} | {f['nonfinite_commands']} |")
    robots = {n: r for n, r in result.get("robots", {}).items() if "runtime" in r}
    if robots:
        est = result.get("estimation", {})
        lines += ["", "| robot | mode (action) | control p50 / p99 (us) | overruns | IMU sample's age at control p50 (ms) "
                  "| position error RMS (m) | events |",
                  "|---|---|---|---|---|---|---|"]
        for name, r in robots.items():
            rt = r["runtime"]
            c = rt["loop"]["control"]
            d = rt["decision"]
            pos = est.get(name, {}).get("position_error_rms_m")
            age = (rt.get("imu_age_at_control_us") or {}).get("p50")
            lines.append(f"| {name} | {d['mode']} ({d['action']}) | {c['run_us_p50'] or 0:.0f} / {c['run_us_p99'] or 0:.0f} "
                         f"| {c['overruns']} | {'-' if age is None else f'{age / 1000:.1f}'} "
                         f"| {'-' if pos is None else f'{pos:.3f}'} | {len(rt['events'])} |")
    return "\n".join(lines)


def compare_cell(follower: dict[str, Any], aborted: dict[str, Any] | None = None) -> str:
    """One follower's cell of ``compare_table``, from its entry in a run's result; a run the
    runner stopped (a plant that ran away: ``aborted``) is "lost", with who and when."""
    if aborted:
        return f"lost ({aborted.get('robot', '?')} ran away at {aborted.get('t_s', math.nan):.1f} s)"
    sep, bearing = formation_rms(follower)
    if sep is None:
        return (f"not settled ({1000 * follower['separation_error_rms_last_quarter_m']:.1f} / "
                f"{follower['bearing_error_rms_last_quarter_deg']:.3f} last quarter) / "
                f"{follower['drive_torque_max_abs_n_m']:.1f}")
    return f"{1000 * sep:.3f} / {bearing:.4f} / {follower['drive_torque_max_abs_n_m']:.1f}"


def compare_rows(records: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, str]]:
    """``compare``'s records (one per scenario, follower and column: a run's follower entry
    with ``aborted``, or ``refused``) as ``compare_table``'s rows, in the records' order."""
    rows: dict[tuple[str, str], dict[str, str]] = {}
    for r in records:
        cells = rows.setdefault((r["scenario"], r["name"]), {"formation": r["formation"]})
        cells[r["column"]] = "n/a" if "refused" in r else compare_cell(r, r.get("aborted"))
    return rows


def compare_table(rows: dict[tuple[str, str], dict[str, str]], controllers: list[str]) -> str:
    """The ``compare`` command's markdown table: per (scenario, follower) its formation and
    one cell per controller (``compare_cell``, or "n/a" where the controller refused)."""
    lines = ["cells: separation RMS (mm) / bearing RMS (deg) over the settled window / peak drive torque (N m)", "",
             "| scenario | follower | formation | " + " | ".join(controllers) + " |",
             "|---|---|---|" + "---:|" * len(controllers)]
    for (name, follower), cells in rows.items():
        lines.append(f"| {name} | {follower} | {cells['formation']} | "
                     + " | ".join(cells.get(c, "") for c in controllers) + " |")
    return "\n".join(lines)
