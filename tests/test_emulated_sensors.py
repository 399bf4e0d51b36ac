"""HIL with emulated sensors: plant truth -> MNAV and encoder bytes -> drivers -> navigation
filter -> controllers, on the thesis scenario, for both GPS profiles."""

import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest

from firmware_py.hil import scenario
from firmware_py.hil.run import sim

THESIS = Path(__file__).resolve().parents[1] / "hil" / "scenarios" / "thesis-sec7.toml"


def thesis(gps_profile: str, duration_s: float, seed: int = 1) -> scenario.Scenario:
    raw = tomllib.loads(THESIS.read_text())
    raw.update(duration_s=duration_s, seed=seed)
    raw["sensors"] = {"mode": "emulated", "gps_profile": gps_profile}
    if gps_profile == "rtk":                     # the robots' config says what their receiver is
        raw["robot"] = {"estimator": {"gps_pos_sigma_m": 0.03, "gps_vel_sigma_mps": 0.05}}
    return scenario.from_dict(raw, "thesis-sec7 (emulated)")


def test_rtk_estimates_to_centimetres_and_the_formation_holds():
    run = sim.run(thesis("rtk", 30.0))
    est = run.result["estimation"]
    assert est["gps_profile"] == "rtk"
    for robot in ("leader", "f1"):
        e = est[robot]
        assert e["position_error_rms_m"] < 0.03 and e["heading_error_rms_deg"] < 0.2
        assert e["speed_error_rms_mps"] < 0.02 and e["steer_error_rms_rad"] < 0.005
    assert est["f1"]["relative_position_error_rms_m"] < 0.03
    f1 = run.result["followers"][0]
    assert f1["separation_error_rms_last_quarter_m"] < 0.05 and f1["nonfinite_commands"] == 0
    assert run.aborted is None


def test_standard_gps_shared_error_cancels_in_the_relative_position():
    """Each robot is metres off (the 3 m shared error) but relative to each other they are
    within the white part after filtering."""
    run = sim.run(thesis("standard", 40.0))
    est = run.result["estimation"]
    assert est["leader"]["position_error_rms_m"] > 1.0 and est["f1"]["position_error_rms_m"] > 1.0
    assert est["f1"]["relative_position_error_rms_m"] < 0.6
    f1 = run.result["followers"][0]
    assert f1["separation_error_rms_last_quarter_m"] < 0.5 and f1["nonfinite_commands"] == 0


def test_emulated_runs_are_deterministic_for_a_seed():
    a, b = (sim.run(thesis("standard", 5.0)) for _ in range(2))
    c = sim.run(thesis("standard", 5.0, seed=2))
    assert np.array_equal(a.positions["f1"], b.positions["f1"])
    assert not np.array_equal(a.positions["f1"], c.positions["f1"])


def test_gps_profile_without_emulated_sensors_is_an_error():
    with pytest.raises(scenario.ScenarioError, match="gps_profile"):
        scenario.from_dict({"sensors": {"gps_profile": "rtk"}, "followers": [{"name": "f1"}]}, "x.toml")


def test_wheel_slip_reaches_the_encoder_and_is_refused_where_there_is_none():
    """A slippery surface (slip stiffness 5 per unit load; kappa = tau / (r C F_z)): the drive
    wheels turn faster than the ground goes, and the distance the robots' encoders count runs
    ahead of the ground they covered by far more than on grip. In truth mode there is no
    encoder: refused."""
    def overcount(stiffness: float) -> list[float]:
        sc = thesis("rtk", 20.0)
        sc = dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, wheel_slip_stiffness=stiffness))
        seen = {}
        run = sim.run(sc, inject=lambda t_us, stack: seen.update(stack=stack))
        out = []
        for name in ("leader", "f1"):
            rt = seen["stack"].runtimes[name]
            counted_m = rt.speed.distance_per_count_m * rt.encoder.decoder.count
            xy = run.positions[name][:, :2]
            ground_m = float(np.hypot(*np.diff(xy, axis=0).T).sum())
            out.append(counted_m / ground_m - 1.0)
        return out
    grip, slip = overcount(0.0), overcount(5.0)
    assert all(s > 10.0 * abs(g) and s > 0.002 for g, s in zip(grip, slip)), (grip, slip)
    with pytest.raises(scenario.ScenarioError, match=r"\[plant\] wheel_slip_stiffness: .*full-stack"):
        scenario.from_dict({"plant": {"wheel_slip_stiffness": 5.0}, "followers": [{"name": "f1"}]}, "x.toml")
    with pytest.raises(scenario.ScenarioError, match=r"\[plant\] wheel_slip_stiffness = -1.0: out of range \(must be >= 0"):
        raw = tomllib.loads(THESIS.read_text())
        raw.update(sensors={"mode": "emulated"}, plant={"wheel_slip_stiffness": -1.0})
        scenario.from_dict(raw, "x.toml")
