"""Commissioning in the HIL: every robot of a scenario drives its commissioning in its own world
first (its own body, devices and clock: the scenario's), then the formation flies with what each
robot found (``sim SCENARIO --commission``, or a scenario's ``[commissioning]`` table).

The commissioning run is the scenario's fleet, each robot standing in its own area (the areas
side by side, ``AREA_SPACING`` radii apart, so no two overlap), configured as the formation run
will configure it but started in the ``commission`` mode with the scenario's area and speed cap,
its results written into the run directory. Each robot's fragment is then its configuration's
``[commissioning] fragment`` in the formation run, loaded at its start as a robot loads its own.
Nothing of the world reaches a robot on the way: what it is told is what it measured.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path
from typing import Any

from firmware_py.hil.scenario import CommissioningSpec, Scenario
from firmware_py.hil.world import plant as plant_model
from firmware_py.hil.world.radio import RadioSpec

AREA_SPACING = 2.5            # the areas' centres, in area radii


def fragment_path(run_dir: Path, name: str) -> Path:
    return Path(run_dir) / f"{name}-commissioned.toml"


def commissioning_scenario(scenario: Scenario, run_dir: Path, spec: CommissioningSpec) -> Scenario:
    """The scenario's fleet at a stand, each robot in its own area, in the commission mode, on a
    quiet radio channel."""
    names = scenario.robot_names()
    starts = {n: plant_model.start_state(i * AREA_SPACING * spec.radius_m, 0.0, 0.0, 0.0, 0.0, scenario.plant)
              for i, n in enumerate(names)}
    overrides = {n: {"robot": {"start_mode": "commission", "start_armed": True},
                     "commissioning": {"radius_m": spec.radius_m, "speed_mps": spec.speed_mps,
                                       "fragment": str(fragment_path(run_dir, n))}} for n in names}
    # each robot drives alone: a quiet channel (its commissioning does not depend on the radio)
    return dataclasses.replace(scenario, name=f"{scenario.name}-commissioning", duration_s=spec.duration_s,
                               faults=(), start_states=starts, robot_overrides=overrides, commissioning=None,
                               radio=RadioSpec(), gcs=None)


def commission(scenario: Scenario, run_dir: str | Path, progress: bool = False) -> dict[str, dict[str, Any]]:
    """Run every robot's commissioning (``scenario.commissioning``, else the defaults); each
    robot's report (``firmware_py.onboard.commissioning``) by name, and under ``"world"`` what
    the world measured of it meanwhile (its servo's mean frame wait: part of the latency the
    robot should find). A robot whose drive did not end within the run's duration is reported
    as such."""
    from firmware_py.hil.run import sim
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    spec = scenario.commissioning or CommissioningSpec()
    sc = commissioning_scenario(scenario, run_dir, spec)

    seen = {}

    def all_done(stack) -> bool:
        seen["stack"] = stack
        return all(r.commissioned is not None for r in stack.runtimes.values())
    run = sim.run(sc, progress=progress, until=all_done)
    waits: dict[str, list[tuple[int, int]]] = {}
    if "stack" in seen:
        stack = seen["stack"]
        for name, dev in stack.fleet.devices.items():       # on the robot's own clock, as its phases are
            clock = stack.clocks[name]
            waits[name] = [(clock.local_us(t), w) for t, w in dev.actuators.frame_waits]
    reports = {}
    for name in sc.robot_names():
        path = fragment_path(run_dir, name)
        report = path.with_name(path.stem + "-report.json")
        if report.is_file():
            reports[name] = json.loads(report.read_text())
        else:
            reports[name] = {"robot": name, "outcome": "unfinished",
                             "reason": f"the drive had not ended after {run.t[-1] + 1.0 / sc.control_rate_hz:.0f} s"}
        reports[name]["world"] = {"servo_frame_wait_s": _waits_per_phase(waits.get(name, []),
                                                                         reports[name].get("phases_t_us", []))}
    return reports


def _waits_per_phase(waits: list[tuple[int, int]], phases: list[list]) -> dict[str, float | None]:
    """The servo's mean frame wait over each phase of the drive, s (None: no frame read a new pulse)."""
    out: dict[str, float | None] = {}
    for i, (phase, start) in enumerate(phases):
        end = phases[i + 1][1] if i + 1 < len(phases) else float("inf")
        inside = [w for t, w in waits if start <= t < end]
        out[phase] = sum(inside) / len(inside) * 1e-6 if inside else None
    return out


def commissioned(scenario: Scenario, run_dir: str | Path) -> Scenario:
    """The scenario with each robot loading its commissioning fragment (those that have one),
    its fleet commissioned (no ``[commissioning]`` left to do)."""
    overrides = {}
    for name in scenario.robot_names():
        path = fragment_path(Path(run_dir), name)
        if path.is_file():
            overrides[name] = {"commissioning": {"fragment": str(path)}}
    return dataclasses.replace(scenario, robot_overrides=overrides, commissioning=None)


_ONCE: dict[str, tuple[Path, dict[str, dict[str, Any]]]] = {}


def world_key(scenario: Scenario) -> str:
    """What a fleet's commissioning depends on: the robots' bodies, devices and clocks and what
    their configuration says of them. Not the run's name, length or faults, the radio (each
    robot drives alone) or the followers' controllers and formation: the same robots,
    commissioned once, fly every variant of those."""
    said = {k: v for k, v in scenario.robot.tables.items() if k in ("vehicle", "calibration", "estimator")}
    return repr((scenario.seed, scenario.control_rate_hz, scenario.plant_step_s, scenario.plant, scenario.sensors,
                 scenario.robot.vehicle, sorted(said.items()), scenario.world, scenario.actuators, scenario.fleet,
                 scenario.commissioning, tuple(scenario.robot_names()), scenario.robot_overrides))


CACHE_ENV = "FIRMWARE_PY_CACHE"     # where a world's commissioning is kept between runs ("": nowhere)


def cache_root() -> Path | None:
    """Where ``once`` keeps each world's commissioning between processes: ``$FIRMWARE_PY_CACHE``,
    else ``~/.cache/firmware_py/commissioning``; None when that variable is empty."""
    value = os.environ.get(CACHE_ENV)
    if value == "":
        return None
    return Path(value) if value else Path.home() / ".cache" / "firmware_py" / "commissioning"


@functools.cache
def code_digest() -> str:
    """A digest of the code a commissioning ran (every module of the package, Python's and
    numpy's versions): a kept commissioning is used only by the same code."""
    import hashlib
    import sys

    import numpy
    import firmware_py
    from firmware_py import controllers, drivers, estimator, hil
    digest = hashlib.sha256(f"{sys.version} {numpy.__version__}".encode())
    for package in (firmware_py, drivers, estimator, controllers, hil):
        root = Path(package.__file__).parent
        for path in sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts):
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def once(scenario: Scenario, progress: bool = False) -> tuple[Scenario, dict[str, dict[str, Any]]]:
    """``prepare`` for a scenario with a ``[commissioning]`` table, done once per world
    (``world_key``: studies and tests fly many runs of one commissioned fleet) and code: kept in
    ``cache_root()`` (a deterministic run gives the same fragments every time), else in a
    temporary directory for the process."""
    key = world_key(scenario)
    if key not in _ONCE:
        root = cache_root()
        if root is None:
            import atexit
            import shutil
            import tempfile
            run_dir = Path(tempfile.mkdtemp(prefix=f"{scenario.name}-commissioning-"))
            atexit.register(shutil.rmtree, run_dir, True)
            _ONCE[key] = (run_dir, commission(scenario, run_dir, progress))
        else:
            import hashlib
            from firmware_py.kernel.files import write_atomic
            run_dir = root / hashlib.sha256((key + code_digest()).encode()).hexdigest()[:24]
            done = run_dir / "reports.json"
            if done.is_file():
                reports = json.loads(done.read_text())
            else:
                run_dir.mkdir(parents=True, exist_ok=True)
                reports = commission(scenario, run_dir, progress)
                write_atomic(done, json.dumps(reports, indent=1) + "\n")
            _ONCE[key] = (run_dir, reports)
    run_dir, reports = _ONCE[key]
    return commissioned(scenario, run_dir), reports


def steering_truth(plant: plant_model.PlantParams, t_s, steer_cmd_rad, speed_mps, length_m: float) -> dict[str, float]:
    """What the steering fit finds of the plant itself driven by the drive's own commands at
    its own speeds, without noise, delay or servo frame: the servo's time constant, what the
    tires add (as latency and lag) and the gain (an understeering plant turns less than its
    wheels say). The thesis plant gives its servo's time constant, no latency and gain 1."""
    import numpy as np
    from firmware_py.estimator.commissioning_fit import fit_steering
    t, u, v_ref = (np.asarray(x, float) for x in (t_s, steer_cmd_rad, speed_mps))
    state = plant_model.start_state(0.0, 0.0, 0.0, float(v_ref[0]), 0.0, plant)
    hold = plant.wheel_radius_m * (plant.friction_rear_n + plant.friction_front_n)
    vs, ws = np.empty(t.size), np.empty(t.size)
    for k in range(t.size):
        vs[k], ws[k] = state[3], plant_model.yaw_rate(state, plant)
        if k + 1 < t.size:
            steps = max(1, int(round((t[k + 1] - t[k]) / 0.001)))
            tau = hold + plant.wheel_radius_m * (plant.friction_viscous_n_per_mps * state[3]
                                                 + plant.mass_kg * 3.0 * (v_ref[k] - state[3]))
            state = plant_model.integrate(state, tau, float(u[k]), plant, (t[k + 1] - t[k]) / steps, steps)
    e = fit_steering(t, u, vs, ws, length_m)
    return {k: e[k].value for k in ("steer_gain", "steer_tau_s", "actuation_latency_s") if e[k].ok}


def truth(scenario: Scenario, reports: dict[str, dict[str, Any]] | None = None) -> dict[str, dict[str, float]]:
    """Each robot's world as commissioning should find it: the values its identified
    parameters estimate (what a robot's fragment would say if it were exact). The latency is
    the delay plus the mean wait of a new pulse for the servo's next frame as the run measured
    it over the phase (``reports``' world; else half a frame) plus what the tires add at the
    phase's speed (``steering_at_speed``, which gives the time constants and the gains' plant
    part too); the effective mass and the resistances are the plant's over the ESC's gain
    (what a torque command does); the trim is the servo's."""
    import numpy as np
    bodies = scenario.bodies()
    out = {}
    for i, name in enumerate(scenario.robot_names()):
        body = bodies[name]
        errors = scenario.actuators.draw(np.random.default_rng((scenario.seed, 10, i)))
        p = body.plant
        phases = _recorded_steering(reports, name, scenario.robot.vehicle.length_m, p)
        low, cruise = phases.get("low", {}), phases.get("cruise", {})
        delay = body.actuation_delay_s
        out[name] = {
            "wheel_radius_m": p.wheel_radius_m, "gps_latency_s": body.gps_latency_s,
            "steer_gain": errors.steer_gain * low.get("steer_gain", 1.0), "steer_trim_rad": errors.steer_trim_rad,
            "steer_tau_s": low.get("steer_tau_s", p.steer_tau_s),
            "actuation_latency_s": delay + low.get("actuation_latency_s", 0.0) + _frame_wait(
                reports, name, "low", errors.servo_frame_s),
            "cruise_steer_gain": errors.steer_gain * cruise.get("steer_gain", 1.0),
            "cruise_steer_tau_s": cruise.get("steer_tau_s", p.steer_tau_s),
            "cruise_actuation_latency_s": delay + cruise.get("actuation_latency_s", 0.0) + _frame_wait(
                reports, name, "cruise", errors.servo_frame_s),
            "effective_mass_kg": p.mass_kg / errors.drive_gain,
            "rolling_resistance_n": (p.friction_rear_n + p.friction_front_n) / errors.drive_gain,
            "viscous_resistance_n_per_mps": p.friction_viscous_n_per_mps / errors.drive_gain,
            "drive_deadband": errors.drive_deadband,
        }
    return out


def _recorded_steering(reports, name: str, length_m: float, plant) -> dict[str, dict[str, float]]:
    """``steering_truth`` for the low and cruise phases of robot ``name``'s recorded drive."""
    import numpy as np
    from firmware_py.onboard import commissioning as comm
    path = (reports or {}).get(name, {}).get("files", {}).get("record")
    if not path or not Path(path).is_file():
        return {}
    record = comm.Record.load(path)
    ticks = record.arrays()["ticks"]
    out = {}
    for phase in ("low", "cruise"):
        mask = comm._phase_mask(ticks[:, 0], record.phases, phase)
        if np.count_nonzero(mask) > 100:
            sel = ticks[mask]
            out[phase] = steering_truth(plant, (sel[:, 0] - sel[0, 0]) * 1e-6, sel[:, 3], sel[:, 7], length_m)
    return out


def _frame_wait(reports: dict[str, dict[str, Any]] | None, name: str, phase: str, frame_s: float) -> float:
    wait = (reports or {}).get(name, {}).get("world", {}).get("servo_frame_wait_s", {}).get(phase)
    return 0.5 * frame_s if wait is None else wait


def prepare(scenario: Scenario, run_dir: str | Path | None = None, progress: bool = False,
            force: bool = False) -> tuple[Scenario, dict[str, dict[str, Any]] | None]:
    """The scenario its formation flies: commissioned first where it asks for it (its
    ``[commissioning]`` table, or ``force``), its robots then loading what they found; and the
    robots' reports (None: not commissioned). ``run_dir``: where the fragments, reports and
    records go (default: ``once``'s, the kept commissioning of this world and code)."""
    if scenario.commissioning is None and not force:
        return scenario, None
    if run_dir is None:
        return once(dataclasses.replace(scenario, commissioning=scenario.commissioning or CommissioningSpec()), progress)
    reports = commission(scenario, run_dir, progress)
    from firmware_py.hil.run.commission_plots import write_plots
    for r in reports.values():
        if r.get("files", {}).get("report"):
            write_plots(r["files"]["report"], Path(run_dir) / "plots")
    return commissioned(scenario, run_dir), reports


def summary(reports: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per robot: how its drive ended, and what it wrote (the values) or why not."""
    out = {}
    for name, r in reports.items():
        verdict = r.get("verdict", {})
        out[name] = {"outcome": r.get("outcome"), "reason": r.get("reason") or None,
                     "values_written": sum(v == "written" or v.startswith("measured again") for v in verdict.values()),
                     "written": r.get("written", {}),
                     "not_written": {k: v for k, v in verdict.items()
                                     if v != "written" and not v.startswith(("measured again", "reported"))},
                     "files": r.get("files", {})}
    return out
