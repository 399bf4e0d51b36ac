"""The gain tuner (CMA-ES) and the robustness campaigns (process pool and Dask)."""

import dataclasses
import json
import math
import pickle
from pathlib import Path

import pytest

from firmware_py.hil.studies import campaign, tune
from firmware_py.hil import scenario
from firmware_py.hil.run import sim

ROOT = Path(__file__).resolve().parents[1]


def quadratic(gains):
    """A known optimum: a = 2, b = 0.05 (log-scale distances)."""
    return math.log(gains["a"] / 2.0) ** 2 + 3.0 * math.log(gains["b"] / 0.05) ** 2


SPACE = (tune.Param("a", 0.1, 100.0), tune.Param("b", 1e-3, 1.0))


def test_param_mapping_is_log_scaled_and_bounded():
    p = tune.Param("k", 0.1, 1000.0)
    assert p.from_unit(p.to_unit(3.7)) == pytest.approx(3.7)
    assert p.to_unit(1.0) == pytest.approx(2.5)                 # 1 decade of 4
    assert p.from_unit(-5.0) == 0.1 and p.from_unit(50.0) == 1000.0
    assert p.to_unit(1e9) == tune.SCALE


def test_tuner_finds_a_known_optimum():
    res = tune.optimize(quadratic, SPACE, {"a": 50.0, "b": 0.5}, seed=3, generations=40)
    assert res.best["a"] == pytest.approx(2.0, rel=1e-3)
    assert res.best["b"] == pytest.approx(0.05, rel=1e-3)
    assert res.history == sorted(res.history, reverse=True)      # best-so-far never worsens


def test_tuner_respects_bounds():
    def wants_out(g):                                             # optimum far outside: a -> 1e6
        return -math.log(g["a"]) + (math.log(g["b"]) + 3.0) ** 2
    seen = []

    def recorder(g):
        seen.append(g)
        return wants_out(g)
    res = tune.optimize(recorder, SPACE, {"a": 1.0, "b": 0.01}, seed=1, generations=25)
    assert all(0.1 <= g["a"] <= 100.0 and 1e-3 <= g["b"] <= 1.0 for g in seen)
    assert res.best["a"] == pytest.approx(100.0, rel=1e-3)


def test_tuner_resumes_to_the_same_result(tmp_path):
    straight = tune.optimize(quadratic, SPACE, {"a": 50.0, "b": 0.5}, seed=5, generations=12)
    state = tmp_path / "tune.state"
    first = tune.optimize(quadratic, SPACE, {"a": 50.0, "b": 0.5}, seed=5, generations=5, state_path=state)
    assert first.generations == 5 and pickle.loads(state.read_bytes())["history"] == first.history
    resumed = tune.optimize(quadratic, SPACE, {"a": 50.0, "b": 0.5}, seed=5, generations=12, state_path=state)
    assert resumed.history == straight.history
    assert resumed.best == straight.best
    with pytest.raises(ValueError, match="another search"):
        tune.optimize(quadratic, SPACE, {"a": 50.0, "b": 0.5}, seed=6, generations=12, state_path=state)


def test_tuner_parallel_equals_serial():
    serial = tune.optimize(quadratic, SPACE, {"a": 50.0, "b": 0.5}, seed=2, generations=4)
    parallel = tune.optimize(quadratic, SPACE, {"a": 50.0, "b": 0.5}, seed=2, generations=4, workers=2)
    assert serial.history == parallel.history


def test_tune_command_writes_an_includable_gains_file(tmp_path):
    sc = tmp_path / "s.toml"
    sc.write_text('duration_s = 8.0\n[[followers]]\nname = "f1"\ncontroller = "offset_p"\n')
    out = tmp_path / "gains.toml"
    res = tune.tune([sc], "offset_p", out, seed=1, generations=2, popsize=4)
    text = out.read_text()
    assert "pos_p_per_s" in text and "heading_p_per_s" in text and f"{res.best_cost:.4f}" in text
    with_file = tmp_path / "with.toml"
    with_file.write_text('[[followers]]\nname = "f1"\ncontroller = "offset_p"\ngains_file = "gains.toml"\n'
                         'gains = { heading_p_per_s = 3.0 }\n')
    g = scenario.load(with_file).followers[0].gains
    assert g.pos_p_per_s == pytest.approx(res.best["pos_p_per_s"], rel=1e-5)
    assert g.heading_p_per_s == 3.0                               # explicit keys win over the file


def test_the_shipped_lyapunov_defaults_are_the_tuner_output():
    """The corrected variant's defaults are what the tuner found (hil/tuning/lyapunov_nn.toml)."""
    import tomllib
    from firmware_py.controllers.lyapunov_nn import Gains
    tuned = tomllib.loads((ROOT / "hil" / "tuning" / "lyapunov_nn.toml").read_text())
    defaults = Gains()
    for name, value in tuned.items():
        assert getattr(defaults, name) == pytest.approx(value, rel=1e-5), name


def test_every_shipped_tuning_file_is_a_scenario_or_a_gains_file_of_its_controller():
    """hil/tuning holds the tuner's scenarios (they load, every follower on the controller the
    file is named for) and its outputs (gains files a follower includes with gains_file)."""
    import tomllib
    from firmware_py.controllers import FORMATION_CONTROLLERS
    files = sorted((ROOT / "hil" / "tuning").glob("*.toml"))
    assert len(files) >= 5
    for path in files:
        controller = path.stem.split("-")[0]
        raw = tomllib.loads(path.read_text())
        if "followers" in raw:
            sc = scenario.load(path)
            assert {f.controller for f in sc.followers} == {controller}, path.name
        else:
            fields = {f.name for f in dataclasses.fields(FORMATION_CONTROLLERS[controller].Gains)}
            assert raw and set(raw) <= fields, path.name


SMALL = """
name = "small"
seed = 3
base = "{base}"
controllers = ["backstepping_nn", "offset_p"]
runs = 3
duration_s = 6.0
[vary]
friction_scale = {{ uniform = [0.5, 3.0] }}
radio_latency_s = {{ uniform = [0.0, 0.3] }}
radio_loss_fraction = {{ uniform = [0.0, 0.3] }}
mass_scale = {{ uniform = [0.7, 1.3] }}
"""


def small_campaign(tmp_path, text=SMALL):
    path = tmp_path / "small.toml"
    path.write_text(text.format(base=ROOT / "hil" / "scenarios" / "thesis-sec5.toml"))
    return path


def test_campaign_samples_are_reproducible_and_paired(tmp_path):
    path = small_campaign(tmp_path)
    a, b = campaign.load(path), campaign.load(path)
    assert a.samples == b.samples and len(a.jobs()) == 6
    jobs = a.jobs()
    assert jobs[0][3] == jobs[1][3]                                # every controller flies the same sample
    sc = campaign.build_scenario(a, "offset_p", a.samples[0], 0)
    assert sc.plant.mass_kg == pytest.approx(7.0 * a.samples[0]["mass_scale"])
    assert sc.controller_model().mass_kg == 7.0                     # the controllers keep the nominal body
    assert sc.radio.latency_s == pytest.approx(a.samples[0]["radio_latency_s"])


def test_campaign_rows_match_direct_runs_and_pool_sizes(tmp_path):
    camp = campaign.load(small_campaign(tmp_path))
    rows1, untold = campaign.run(camp, workers=1)
    rows2, _ = campaign.run(camp, workers=2)
    assert rows1 == rows2 and untold is None
    direct = sim.run(campaign.build_scenario(camp, "backstepping_nn", camp.samples[1], 1)).result["followers"][0]
    assert rows1[2]["separation_rms_m"] == direct["separation_error_rms_settled_m"]
    assert rows1[2]["separation_rms_last_quarter_m"] == direct["separation_error_rms_last_quarter_m"]
    summary = campaign.summarise(camp, rows1)
    assert [t["rank"] for t in summary] == [1, 2]
    assert {t["controller"] for t in summary} == {"backstepping_nn", "offset_p"}


def test_the_shipped_campaign_on_a_local_dask_cluster_equals_the_process_pool():
    """The shipped campaign (its first 3 samples x every controller, to fit CI): a Dask
    scheduler and two worker processes on loopback, started here, give the very same rows."""
    distributed = pytest.importorskip("distributed")
    camp = campaign.load(ROOT / "hil" / "campaigns" / "robustness.toml", max_samples=3)
    assert camp.commission                                  # as shipped; here its robots are flown untold, to fit CI
    camp = dataclasses.replace(camp, base=dataclasses.replace(camp.base, duration_s=5.0), commission=False)
    assert len(camp.jobs()) == 3 * len(camp.controllers) == 18
    local, _ = campaign.run(camp, workers=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote, _ = campaign.run(camp, scheduler=cluster.scheduler_address)
    assert remote == local


def test_grid_campaign_and_errors(tmp_path):
    grid = small_campaign(tmp_path, SMALL.replace("uniform = [0.5, 3.0]", "grid = [0.5, 3.0]")
                          .replace("radio_latency_s = {{ uniform = [0.0, 0.3] }}\n", "")
                          .replace("radio_loss_fraction = {{ uniform = [0.0, 0.3] }}\n", "")
                          .replace("mass_scale = {{ uniform = [0.7, 1.3] }}", "mass_scale = {{ grid = [0.7, 1.0, 1.3] }}"))
    camp = campaign.load(grid)
    assert camp.mode == "grid" and len(camp.samples) == 6
    for bad, words in ((SMALL.replace("friction_scale", "frction_scale"), "frction_scale"),
                       (SMALL.replace('"offset_p"', '"pid"'), "'pid'"),
                       (SMALL.replace("mass_scale = {{ uniform = [0.7, 1.3] }}", "mass_scale = {{ grid = [1.0] }}"),
                        "not both"),
                       (SMALL.replace("runs = 3", "runs = 3\nrun = 4"), "'run'")):
        with pytest.raises(campaign.CampaignError, match=words):
            campaign.load(small_campaign(tmp_path, bad))


def test_timing_dimensions_act_in_the_full_stack_only(tmp_path):
    fullstack = ROOT / "hil" / "scenarios" / "thesis-fullstack.toml"
    timing = SMALL.replace("mass_scale = {{ uniform = [0.7, 1.3] }}", "tick_jitter_s = {{ uniform = [0.005, 0.008] }}")
    with pytest.raises(campaign.CampaignError, match=r"\[vary\] tick_jitter_s: .*full-stack"):
        campaign.load(small_campaign(tmp_path, timing))               # thesis-sec5: truth mode
    path = tmp_path / "timing.toml"
    path.write_text(timing.format(base=fullstack))
    camp = campaign.load(path)
    sc = campaign.build_scenario(camp, "sdre", camp.samples[0], 0)
    kinds = {f.kind: f for f in sc.faults}
    assert kinds["tick_jitter"].jitter_s == camp.samples[0]["tick_jitter_s"]
    assert all(f.duration_s == sc.duration_s and f.target == "" for f in kinds.values())
    delay = SMALL.replace("mass_scale = {{ uniform = [0.7, 1.3] }}", "actuation_delay_s = {{ uniform = [0.0, 0.06] }}")
    path.write_text(delay.format(base=fullstack))
    with pytest.raises(campaign.CampaignError, match=r"\[vary\] 'actuation_delay_s': unknown"):
        campaign.load(path)                                # each robot's own: the campaign's [fleet]
    noisy = SMALL.replace("mass_scale", "noise_fraction")
    path.write_text(noisy.format(base=fullstack))
    with pytest.raises(campaign.CampaignError, match=r"\[vary\] noise_fraction: .*does not act"):
        campaign.load(path)


def test_campaign_command_writes_json_and_plots(tmp_path):
    from firmware_py.tools.cli import main
    path = small_campaign(tmp_path)
    out = tmp_path / "c.json"
    assert main(["campaign", str(path), "--workers", "2", "--json", str(out), "--plots", str(tmp_path / "p"),
                 "--no-progress"]) == 0
    data = json.loads(out.read_text())
    assert len(data["rows"]) == 6 and data["summary"][0]["rank"] == 1
    assert (tmp_path / "p" / "separation_rms.png").exists()


def test_every_margins_case_is_a_valid_scenario_with_its_condition():
    from firmware_py.hil import scenario as scenario_mod
    from firmware_py.hil.studies import margins
    for condition, spec in margins.CONDITIONS.items():
        sc = scenario_mod.from_dict(margins.scenario_raw("lyapunov_nn", condition, 30.0), condition)
        assert all(f.controller == "lyapunov_nn" for f in sc.followers)
        assert [f.kind for f in sc.faults] == [f["kind"] for f in spec.get("faults", [])]
        assert all(f.start_s + f.duration_s <= 30.0 for f in sc.faults)
        assert sc.controller_model() == scenario_mod.load(margins.SCENARIO).controller_model()
        if "robot_vehicle" in spec:
            assert sc.robot.vehicle.actuation_latency_s == spec["robot_vehicle"]["actuation_latency_s"]


def test_the_plant_model_is_a_varied_dimension_that_acts(tmp_path):
    text = SMALL.replace("runs = 3", "runs = 8") + 'plant_model = {{ choice = ["thesis", "single_track"] }}\n'
    camp = campaign.load(small_campaign(tmp_path, text))
    drawn = [s["plant_model"] for s in camp.samples]
    assert set(drawn) == {"thesis", "single_track"}
    i = drawn.index("single_track")
    sc = campaign.build_scenario(camp, "backstepping_nn", camp.samples[i], i)
    assert sc.plant.model == "single_track" and sc.controller_model().mass_kg == 7.0
    same_world = dict(camp.samples[i], plant_model="thesis")
    on = sim.run(sc).result["followers"][0]
    off = sim.run(campaign.build_scenario(camp, "backstepping_nn", same_world, i)).result["followers"][0]
    assert on["separation_error_rms_last_quarter_m"] != off["separation_error_rms_last_quarter_m"]     # the plant acted
    rows = [campaign.run_job(camp, job) for job in camp.jobs()[:4]]
    by_plant = campaign.summarise(camp, rows)[0]["success_by_plant"]
    assert set(by_plant) == {s["plant_model"] for s in camp.samples[:2]}
    for bad, words in (('plant_model = {{ choice = ["thesis", "bicycle"] }}', "bicycle"),
                       ('plant_model = {{ uniform = [0.0, 1.0] }}', "unknown key 'uniform'"),
                       ('friction_scale = {{ choice = ["thesis"] }}', "choice is for plant_model")):
        with pytest.raises(campaign.CampaignError, match=words):
            campaign.load(small_campaign(tmp_path, SMALL.replace("friction_scale = {{ uniform = [0.5, 3.0] }}", bad)))


def test_a_campaign_sets_every_robots_config_from_the_command_line():
    """``campaign FILE --robot vehicle.identify_actuation=true``: every robot of every run gets
    it (the base's [robot] tables and the key); a key the robot's config has not, or a value
    of the wrong type, is refused naming it."""
    path = Path(__file__).resolve().parents[1] / "hil" / "campaigns" / "robustness.toml"
    camp = campaign.load(path, 1, ["vehicle.identify_actuation=true"])
    assert camp.base.robot.vehicle.identify_actuation is True
    assert campaign.load(path, 1).base.robot.vehicle.identify_actuation is False
    sc = campaign.build_scenario(camp, "sdre", camp.samples[0], 0)
    assert sc.robot.tables["vehicle"]["identify_actuation"] is True
    assert sc.robot.tables["estimator"] == campaign.load(path, 1).base.robot.tables["estimator"]
    with pytest.raises(campaign.CampaignError, match="identify_actuation"):
        campaign.load(path, 1, ["vehicle.identify_actuation=3"])
    with pytest.raises(campaign.CampaignError, match="no_such_key"):
        campaign.load(path, 1, ["vehicle.no_such_key=1.0"])
    with pytest.raises(campaign.CampaignError, match="TABLE.KEY=VALUE"):
        campaign.load(path, 1, ["identify"])
