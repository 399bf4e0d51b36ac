"""A robot whose loop stalls comes back with its estimate: the full stack (the thesis's
``thesis-fullstack`` world: own clocks, jitter, RTK fixes) with f1's loop stalled 0.3 s (and
0.5 s) every 5 s from 10 s, 30 s in all. Its MNAV's packets pile up meanwhile and are read at
once at the wake; each is timed as sent (``firmware_py.drivers.mnav.timing``), so the filter
takes the backlog as it would have on time: every IMU sample used, no fix refused or
reacquired, no jump, and the formation back within its bound after each stall. The frame
clock's and the filter's own backlog tests are in tests/test_mnav.py and
tests/test_nav_filter.py.

Measured (the driver stamping every frame with the poll's time instead, in brackets): 0.3 s
stalls: position jumps at the wakes 1.8-6.3 mm (19-36 mm), fixes refused 0 (one per stall),
samples dropped 0 (60); 0.5 s: 2.3-10.9 mm (54-142 mm), 0 (2-3 per stall), 0 (100). The
formation 1-2 s after the wakes: below."""

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from firmware_py.hil import scenario
from firmware_py.hil.run import sim

SCENARIOS = Path(__file__).resolve().parents[1] / "hil" / "scenarios"
DURATION_S, FIRST_S, PERIOD_S = 30.0, 10.0, 5.0
# the formation 1-2 s after each wake (its largest errors), 0.3 s stalls: 28, 26, 9, 9 mm and
# 0.20, 0.17, 0.06, 0.02 deg as measured; 26, 27, 7, 5 mm and 0.09, 0.10, 0.06, 0.12 deg without
# stalls (still settling at 10-17 s); 0.5 s stalls: 28, 18, 14, 2 mm and 0.42, 0.61, 0.16, 0.48 deg
SEPARATION_BOUND_M, BEARING_BOUND_DEG = 0.05, 0.75


def wakes_s(stall_s: float) -> list[float]:
    return [FIRST_S + k * PERIOD_S + stall_s for k in range(4)]


@pytest.fixture(scope="module", params=[0.3, 0.5])
def stalled_run(request):
    stall_s = request.param
    raw = tomllib.loads((SCENARIOS / "thesis-fullstack.toml").read_text())
    raw.update(duration_s=DURATION_S, faults=[{"kind": "loop_stall", "target": "f1", "start_s": FIRST_S,
                                                "duration_s": stall_s, "period_s": PERIOD_S}])
    sc = scenario.from_dict(raw, "stall.toml")
    seen = {"ticks": [], "wheel": []}

    def inject(t_us, stack):
        nav = stack.runtimes["f1"].nav
        if "stack" not in seen:
            seen["stack"] = stack
            wheel_speed = nav.wheel_speed

            def timed(speed_mps, sigma_mps=None, age_s=0.0):
                seen["wheel"].append((stack.clock.now_us(), age_s))
                return wheel_speed(speed_mps, sigma_mps, age_s)
            nav.wheel_speed = timed
        est = nav.estimate() if nav.ready else None
        c = nav.counters
        seen["ticks"].append((t_us, None if est is None else (est.state.x_m, est.state.y_m),
                              c.rejected.get("gps_position", 0), c.rejected.get("wheel_speed", 0), c.reacquisitions))
    run = sim.run(sc, inject=inject)
    assert run.aborted is None
    return run, seen, stall_s


def test_every_stall_was_applied_and_every_sample_used(stalled_run):
    run, seen, stall_s = stalled_run
    row = next(f for f in run.result["faults"] if f["kind"] == "loop_stall")
    # each stall holds the first wake inside it to its end: up to a control period less than the stall
    assert row["injected"]["stalls"] == 4
    assert 4 * (stall_s - 0.02) <= row["injected"]["stalled_s"] <= 4 * stall_s
    assert row["effect_problem"] is None
    c = seen["stack"].runtimes["f1"].nav.counters
    frames = round(DURATION_S * run.scenario.control_rate_hz)
    assert c.imu == frames - 1                         # every sample but the first (it starts the state)
    assert c.out_of_order == 0 and c.imu_gaps == 0 and c.late == 0


def test_no_fix_is_refused_for_a_stall_and_nothing_is_reacquired(stalled_run):
    _, seen, stall_s = stalled_run
    ticks = seen["ticks"]
    for wake_s in wakes_s(stall_s):
        inside = [t for t in ticks if (wake_s - stall_s) * 1e6 <= t[0] <= (wake_s + 1.0) * 1e6]
        assert inside[-1][2] == inside[0][2], f"gps positions refused around the stall ending at {wake_s} s"
        assert inside[-1][3] == inside[0][3], f"wheel speeds refused around the stall ending at {wake_s} s"
    assert ticks[-1][4] == 0


def test_the_estimate_does_not_jump_and_the_wheel_reading_is_dated(stalled_run):
    """At each wake, the position error (estimate minus truth) is within 2 cm of what it was
    before the stall (measured: 1.1 cm at most); the wheel reading taken then spans the stall
    and goes to the filter dated its span's centre (0.16 s, 0.26 s old), not as the speed now."""
    run, seen, stall_s = stalled_run
    truth = run.positions["f1"]
    ticks = seen["ticks"]
    index = {t[0]: k for k, t in enumerate(ticks)}
    tick_us = round(1e6 / run.scenario.control_rate_hz)
    for wake_s in wakes_s(stall_s):
        before = index[round((wake_s - stall_s) * 1e6)]     # the estimate after the last run before
        after = index[round(wake_s * 1e6) + tick_us]        # ... and after the wake's
        e0 = np.subtract(ticks[before][1], truth[before - 1][:2])
        e1 = np.subtract(ticks[after][1], truth[after - 1][:2])
        assert math.hypot(*(e1 - e0)) < 0.02, (wake_s, e0, e1)
        ages = [age for t, age in seen["wheel"] if abs(t - wake_s * 1e6) < 1.0]
        assert len(ages) == 1 and 0.4 * stall_s < ages[0] < 0.6 * stall_s


def test_the_formation_is_back_within_its_bound_after_each_stall(stalled_run):
    run, _, stall_s = stalled_run
    f1 = next(f for f in run.followers if f.name == "f1")
    sep = np.abs(np.asarray(f1.columns["separation_m"]) - f1.setpoint.separation_m)
    bearing = np.degrees(np.abs(np.asarray(f1.columns["bearing_rad"]) - f1.setpoint.bearing_rad))
    for wake_s in wakes_s(stall_s):
        span = (run.t_s >= wake_s + 1.0) & (run.t_s < wake_s + 2.0)
        assert np.nanmax(sep[span]) < SEPARATION_BOUND_M, wake_s
        assert np.nanmax(bearing[span]) < BEARING_BOUND_DEG, wake_s
