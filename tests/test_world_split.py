"""The world apart from the robots: a HIL robot is configured with the shipped defaults and
the scenario's ``[robot]`` tables, never with a value of the simulated world. Changing every
world figure of a scenario -- plant, radio channel, GPS errors, clocks, actuators, the
plant's start -- leaves every robot's configuration and its start-up state unchanged."""

import tomllib
from pathlib import Path

import pytest

from firmware_py.hil import scenario
from firmware_py.hil.run import fullstack, sim
from firmware_py.onboard import config as robot_config

SCENARIOS = Path(__file__).resolve().parents[1] / "hil" / "scenarios"

OTHER_WORLD = {
    "plant": {"mass_kg": 9.5, "length_m": 0.85, "wheel_radius_m": 0.15, "steer_tau_s": 0.4,
              "friction_rear_n": 14.0, "friction_front_n": 25.0, "friction_lateral_n": 41.0,
              "steer_limit_rad": 0.55, "drive_torque_limit_n_m": 80.0, "steer_rate_limit_radps": 5.0,
              "actuation_delay_s": 0.04},
    "radio": {"latency_s": 0.15, "loss_fraction": 0.2, "jitter_s": 0.03, "loss_burst_frames": 4.0},
    "sensors": {"mode": "emulated", "gps_profile": "standard", "gps_epochs": "own"},
    "world": {"clock_offset_s": 3.0, "clock_drift_ppm": 80.0},
    "actuators": {"steer_trim_rad": 0.02, "steer_gain_error": 0.1, "drive_gain_error": 0.2,
                  "drive_deadband": 0.05, "servo_frame_s": 0.02},
}


def base_raw() -> dict:
    raw = tomllib.loads((SCENARIOS / "thesis-fullstack.toml").read_text())
    raw["duration_s"] = 1.0
    return raw


def other_world(raw: dict) -> dict:
    out = dict(raw)
    for table, values in OTHER_WORLD.items():
        out[table] = {**raw.get(table, {}), **values}
    out["radio"]["rate_hz"] = raw["radio"]["rate_hz"]      # the robots' broadcast rate: their setting
    for f in out["followers"]:                              # where the plants start
        f["initial_error"] = {"along_m": 1.0, "across_m": -0.3, "heading_rad": 0.2}
    out["leader"] = {**raw["leader"], "radius_m": 20.0}     # a tighter turn: another start steering
    return out


def fleet_configs(sc: scenario.Scenario) -> dict[str, dict]:
    fleet = fullstack.Fleet(sc, sim.system_ids(sc), lambda name, kind, device: f"sim://split/{name}-{kind}",
                            tag="split")
    try:
        return fleet.configs
    finally:
        fleet.close()


def without_mission(configs: dict[str, dict]) -> dict[str, dict]:
    """The configs less the leader's mission (the leader's path is the scenario's)."""
    return {name: {k: v for k, v in raw.items() if k != "leader"} for name, raw in configs.items()}


def test_no_robot_config_value_comes_from_the_world():
    kind = scenario.from_dict(base_raw(), "base")
    other = scenario.from_dict(other_world(base_raw()), "other world")
    assert other.plant != kind.plant and other.radio != kind.radio and other.world != kind.world
    a, b = fleet_configs(kind), fleet_configs(other)
    assert without_mission(a) == without_mission(b)
    robot_tables = base_raw()["robot"]
    for raw in a.values():
        cfg = robot_config.from_dict(raw, "hil robot")
        # the shipped defaults and the scenario's [robot] tables, not the world's channel or receiver
        assert cfg.link.latency_floor_s == robot_config.LinkTable().latency_floor_s
        assert cfg.estimator.gps_pos_sigma_m == robot_tables["estimator"]["gps_pos_sigma_m"]
        assert cfg.vehicle == robot_config.VehicleTable()
    assert kind.controller_model() == other.controller_model()


def test_robot_tables_reach_every_robot_and_nothing_else():
    raw = base_raw()
    raw["robot"] = {"vehicle": {"mass_kg": 8.0}, "estimator": {"gps_pos_sigma_m": 0.05},
                    "link": {"leader_timing": "timesync", "latency_floor_s": 0.0}}
    sc = scenario.from_dict(raw, "robot tables")
    assert sc.controller_model().mass_kg == 8.0 and sc.plant.mass_kg == 7.0
    for cfg_raw in fleet_configs(sc).values():
        cfg = robot_config.from_dict(cfg_raw, "hil robot")
        assert cfg.vehicle.mass_kg == 8.0 and cfg.estimator.gps_pos_sigma_m == 0.05
        assert cfg.link.leader_timing == "timesync" and cfg.link.latency_floor_s == 0.0


@pytest.mark.parametrize("world", ["base", "other"])
def test_robots_start_with_what_they_know_not_the_plants_state(world):
    raw = base_raw() if world == "base" else other_world(base_raw())
    sc = scenario.from_dict(raw, world)
    traj = sim.build_trajectory(sc)
    states = sim.initial_states(sc, traj)
    assert any(abs(s[4]) > 1e-3 for s in states.values())          # the plants' wheels are turned
    stack = fullstack.FullStack(sc, sim.system_ids(sc))
    try:
        for robot in stack.robots.values():
            assert robot._applied_steer is None                   # no start steering given: the servo's own
    finally:
        stack.close()


def test_world_tables_are_refused_as_robot_tables():
    raw = base_raw()
    raw["robot"] = {"radio": {"latency_s": 0.02}}
    with pytest.raises(scenario.ScenarioError, match=r"\[robot\] radio"):
        scenario.from_dict(raw, "leak")
    raw["robot"] = {"link": {"broadcast_rate_hz": 5.0}}
    with pytest.raises(scenario.ScenarioError, match=r"\[robot\] link broadcast_rate_hz"):
        scenario.from_dict(raw, "leak")
