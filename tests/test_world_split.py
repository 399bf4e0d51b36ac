"""The world apart from the robots: a HIL robot is configured with the shipped defaults and
the scenario's ``[robot]`` tables, never with a value of the simulated world. Changing every
world figure of a scenario -- plant, radio channel, GPS errors, clocks, actuators, the
plant's start -- leaves every robot's configuration and its start-up state unchanged, in
every run mode: one process, robot processes (the configuration each is started with) and
truth mode (the robot cores' specs)."""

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
              "friction_viscous_n_per_mps": 3.0},
    "fleet": {"mass_scale": [0.8, 1.3], "resistance_scale": [0.7, 2.0], "viscous_n_per_mps": [0.0, 6.0],
              "steer_tau_s": [0.1, 0.5], "actuation_delay_s": [0.0, 0.06], "wheel_radius_scale": [0.95, 1.05],
              "gps_latency_s": [0.04, 0.25]},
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


def process_configs(sc: scenario.Scenario, run_dir: Path) -> dict[str, dict]:
    """What each robot process of a real-time run is started with."""
    from firmware_py.hil.run import processes
    return {name: processes.process_config(raw, run_dir, name) for name, raw in fleet_configs(sc).items()}


def truth_world(raw: dict) -> dict:
    """``raw`` with robots driven by the true state: no sensors, clocks, ESC, servo or GPS receivers (and so
    no commissioning, which drives the robots' runtimes against their devices)."""
    raw = {k: v for k, v in raw.items() if k not in ("sensors", "world", "actuators", "commissioning")}
    raw["fleet"] = {k: v for k, v in raw.get("fleet", {}).items() if k != "gps_latency_s"}
    return raw


def truth_specs(raw: dict) -> dict[str, dict]:
    """The truth-mode robot cores' specs (less the leader's trajectory and the table of its
    route: the scenario's path, not its world)."""
    import dataclasses
    sc = scenario.from_dict(truth_world(raw), "truth")
    return {spec.name: {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)
                        if f.name not in ("trajectory", "route_spec")}
            for spec in sim.robot_specs(sc, sim.build_trajectory(sc))}


def test_no_robot_config_value_comes_from_the_world(tmp_path):
    kind = scenario.from_dict(base_raw(), "base")
    other = scenario.from_dict(other_world(base_raw()), "other world")
    assert other.plant != kind.plant and other.radio != kind.radio and other.world != kind.world
    a, b = fleet_configs(kind), fleet_configs(other)
    assert without_mission(a) == without_mission(b)
    assert without_mission(process_configs(kind, tmp_path)) == without_mission(process_configs(other, tmp_path))
    for raw in process_configs(kind, tmp_path).values():          # the encoder's latency: the robot measures it
        assert robot_config.from_dict(raw, "robot process").calibration == robot_config.CalibrationTable()
    robot_tables = base_raw()["robot"]
    for raw in a.values():
        cfg = robot_config.from_dict(raw, "hil robot")
        # the shipped defaults and the scenario's [robot] tables, not the world's channel or receiver
        assert cfg.link.latency_floor_s == robot_config.LinkTable().latency_floor_s
        assert cfg.estimator.gps_pos_sigma_m == robot_tables["estimator"]["gps_pos_sigma_m"]
        assert cfg.vehicle == robot_config.VehicleTable()
    assert kind.controller_model() == other.controller_model()


def test_truth_mode_robots_are_told_nothing_of_the_world():
    base = base_raw()
    assert truth_specs(base) == truth_specs(other_world(base))
    spec = truth_specs(base)["f1"]
    assert spec["steer_rate_limit_radps"] == robot_config.VehicleTable().steer_rate_limit_radps
    assert truth_specs(base)["leader"]["leader_rate_hz"] == robot_config.LinkTable().broadcast_rate_hz
    assert spec["leader_rate_hz"] == 0.0                                # nobody follows f1


def test_the_broadcast_rate_is_the_robots_own_setting(tmp_path):
    raw = base_raw()
    raw["robot"].setdefault("link", {})["broadcast_rate_hz"] = 10.0
    sc = scenario.from_dict(raw, "robot broadcast")
    configs = fleet_configs(sc)
    assert configs["leader"]["link"]["broadcast_rate_hz"] == 10.0      # followed: its configured rate
    assert configs["f2"]["link"]["broadcast_rate_hz"] == 0.0           # nobody follows f2
    raw = base_raw()
    raw["radio"]["rate_hz"] = 10.0                                     # not the channel's to say
    with pytest.raises(scenario.ScenarioError, match=r"\[radio\].*rate_hz"):
        scenario.from_dict(raw, "channel rate")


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
@pytest.mark.parametrize("mode", ["emulated", "truth"])
def test_robots_start_with_what_they_know_not_the_plants_state(world, mode):
    raw = base_raw() if world == "base" else other_world(base_raw())
    if mode == "truth":
        raw = truth_world(raw)
    sc = scenario.from_dict(raw, world)
    traj = sim.build_trajectory(sc)
    states = sim.initial_states(sc, traj)
    assert any(abs(s[4]) > 1e-3 for s in states.values())          # the plants' wheels are turned
    stack = sim.make_stack(sc, traj)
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
    raw["robot"] = {"link": {"tlog_dir": "/tmp"}}
    with pytest.raises(scenario.ScenarioError, match=r"\[robot\] link tlog_dir"):
        scenario.from_dict(raw, "leak")
