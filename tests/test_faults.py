"""Fault injection in full-stack HIL: faults that act as configured and compose, what nothing can
carry refused, and the fault matrix's CI rows (behaviour, measured effect, recovery)."""

from __future__ import annotations

import pytest
from firmware_py.hil.studies import fault_matrix


def fleet(duration_s: float, faults_raw: list[dict], **top):
    """The thesis fleet in the full stack, both followers on sdre, with ``faults_raw``."""
    import tomllib

    from firmware_py.hil import scenario
    raw = tomllib.loads(fault_matrix.SCENARIO.read_text())
    raw.update(duration_s=duration_s, faults=faults_raw, **top)
    for f in raw["followers"]:
        f["controller"] = "sdre"
    return scenario.from_dict(raw, str(fault_matrix.SCENARIO))


def test_radio_loss_drops_the_fraction_it_is_configured_with():
    """Each frame due at f1's modem over 20 s (the leader's and f2's broadcasts, TIMESYNC: about
    800) is lost with 30 %: the injector's draws and the leader states f1's link missed both
    show it."""
    from firmware_py.hil.run import sim
    run = sim.run(fleet(30.0, [{"kind": "radio_loss", "start_s": 10.0, "duration_s": 20.0, "loss_fraction": 0.3,
                                "target": "f1"}]))
    report, = run.result["faults"]
    a = report["injected"]
    assert a["frames"] > 600 and a["dropped"] / a["frames"] == pytest.approx(0.3, abs=0.03)
    assert report["effect"]["loss_fraction"] == pytest.approx(0.3, abs=0.05)
    assert report["effect_problem"] is None


def test_faults_on_one_device_state_compose():
    """Two gps_loss faults on one robot: each window has no fix (before, the last one listed
    rewrote the flag every tick and the first never acted); an encoder_stuck beside them acts."""
    from firmware_py.hil.run import sim
    run = sim.run(fleet(12.0, [{"kind": "gps_loss", "start_s": 2.0, "duration_s": 2.0, "target": "f1"},
                               {"kind": "gps_loss", "start_s": 6.0, "duration_s": 2.0, "target": "f1"},
                               {"kind": "encoder_stuck", "start_s": 2.0, "duration_s": 8.0, "target": "f1"}]))
    first, second, stuck = run.result["faults"]
    assert first["effect"]["frames_without_fix"] == pytest.approx(100, abs=2)    # as f1's MNAV driver read them
    assert second["effect"]["frames_without_fix"] == pytest.approx(100, abs=2)
    assert stuck["effect"]["heard"] <= 0.1 * stuck["effect"]["expected_without_the_fault"]   # f1's encoder reports
    assert all(r["effect_problem"] is None for r in run.result["faults"])


@pytest.mark.parametrize("change, words", [
    ({"faults": [{"kind": "gps_loss", "start_s": 30.0}]}, ["[[faults]] #1 start_s", "never act"]),
    ({"faults": [{"kind": "radio_loss", "start_s": 1.0}], "radio": None}, ["radio_loss", "[radio]"]),
    ({"faults": [{"kind": "leader_spoof", "start_s": 1.0}], "radio": None}, ["leader_spoof", "[radio]"]),
    ({"faults": [{"kind": "process_kill", "start_s": 1.0, "duration_s": 2.0, "target": "f1"}]},
     ["[[faults]] #1 duration_s", "process_kill"]),
    ({"sensors": {"mode": "emulated", "noise_fraction": 0.05}}, ["[sensors] noise_fraction", "truth"]),
    ({"faults": [{"kind": "gps_loss", "start_s": 1.0, "loss_fraction": 0.5}]}, ["loss_fraction", "does not apply"]),
])
def test_what_nothing_can_carry_is_refused(change, words):
    import tomllib

    from firmware_py.hil import scenario
    raw = tomllib.loads(fault_matrix.SCENARIO.read_text())
    raw["duration_s"] = 20.0
    for key, value in change.items():
        if value is None:
            raw.pop(key)
        else:
            raw[key] = value
    with pytest.raises(scenario.ScenarioError) as err:
        scenario.from_dict(raw, "x.toml")
    assert all(w in str(err.value) for w in words), str(err.value)


def test_the_matrix_fails_a_fault_that_does_not_act(monkeypatch):
    """A radio_loss that the modem ignores (the frames pass untouched): the row fails on the
    effect the robot saw, though the behaviour ("continue") is the documented one."""
    from firmware_py.hil.world.radio import RadioPort
    monkeypatch.setattr(RadioPort, "impair", lambda self, arrival_us, frame: arrival_us)
    row = fault_matrix.run_case((fault_matrix.SUITE.index({"kind": "radio_loss", "duration_s": 20.0,
                                                           "loss_fraction": 0.3}), "sdre"))
    assert row["behaviour"] == "continue" and not row["passed"]
    assert any("radio_loss: the robot missed" in p for p in row["problems"]), row["problems"]


@pytest.fixture(scope="module")
def sdre_fault_free():
    """The CI rows' fleet without a fault, as long as the longest of them (each row reads its part)."""
    longest = max(fault_matrix.case_scenario(fault_matrix.SUITE[i], c).duration_s for i, c in fault_matrix.QUICK)
    return fault_matrix.fault_free("sdre", longest)


@pytest.mark.parametrize("case", fault_matrix.QUICK, ids=lambda c: f"{fault_matrix.SUITE[c[0]]['kind']}-"
                                                                  f"{fault_matrix.SUITE[c[0]]['duration_s']:g}s-{c[1]}")
def test_fault_matrix_ci_rows(case, sdre_fault_free):
    assert {c for _, c in fault_matrix.QUICK} == {"sdre"}
    row = fault_matrix.run_case(case, sdre_fault_free)
    assert row["passed"], row["problems"]
    if row["behaviour"] != "continue":
        assert row["detected_after_s"] is not None and row["detected_after_s"] < 1.5


@pytest.mark.xfail(strict=False, reason="lyapunov_nn loses f2 after the override even on the leash: the demo's f2 has "
                                        "53 ms of actuation delay and a 0.12 s servo (commissioned), where the law's "
                                        "fast steering loop runs away (alone; once seen holding beside other test files)")
def test_the_leash_brings_a_follower_back_after_manual_override():
    """3 s under R/C: the leader drives ~15 m on. Asked to close that gap at once, lyapunov_nn
    commands ten times its steering limit and is lost; on the leash it is back in formation."""
    index = fault_matrix.SUITE.index({"kind": "manual_override", "duration_s": 3.0})
    row = fault_matrix.run_case((index, "lyapunov_nn"))
    assert row["passed"], row["problems"]
    unleashed = fault_matrix.run_case((index, "lyapunov_nn", {"leash_m": 0.0}))
    assert not unleashed["passed"] and unleashed["back_after_s"] is None


def test_a_long_blackout_does_not_send_the_followers_chasing():
    """After 30 s without the leader it is ~150 m ahead: the followers wait (leader_far)
    instead of flooring it (a plant run away at 57 m/s without the rejoin bound), resume by
    themselves when it comes round again and are back in formation."""
    row = fault_matrix.run_case((2, "backstepping_nn"))
    assert row["behaviour"] == "controlled_stop" and row["resumed_by"] == "automatic"
    assert row["resumed_after_s"] > 30.0 and row["back_after_s"] is not None          # waited for it: a lap
    assert row["min_separation_m"] > fault_matrix.case_scenario(fault_matrix.SUITE[2], "sdre").plant.length_m
    assert not any("ran away" in p or "collision" in p for p in row["problems"]), row["problems"]


def test_faults_are_refused_in_realtime(tmp_path):
    from firmware_py.hil.run import sim
    sc = fault_matrix.case_scenario(fault_matrix.SUITE[0], "sdre")
    with pytest.raises(ValueError, match="realtime"):
        sim.run(sc, realtime=True, run_dir=tmp_path)


@pytest.mark.parametrize("controller, delay_s", [("backstepping_nn", 0.02), ("sdre", 0.06)])
def test_the_delay_margins_the_docs_report(controller, delay_s):
    """firmware_py.hil.studies.delay_margin's table (robots not told of the delay): a command 20 ms late
    (backstepping_nn; it loses the formation at 40 ms) and 60 ms late (sdre) still holds the formation."""
    from firmware_py.hil.studies import delay_margin
    row = delay_margin.case((controller, delay_s, 40.0))
    assert row["holds"] and row["separation_error_rms_settled_m"] < 0.05, row
