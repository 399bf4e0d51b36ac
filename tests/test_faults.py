"""Fault injection in full-stack HIL: the documented behaviours, and the fault matrix's CI rows."""

from __future__ import annotations

import pytest

from firmware_py.hil.studies import fault_matrix
from firmware_py.hil.world import faults
from firmware_py.hil.scenario import FaultSpec


@pytest.mark.parametrize("kind, duration, want", [
    ("radio_blackout", 1.0, {"continue", "predict"}),
    ("radio_blackout", 5.0, {"controlled_stop"}),
    ("gps_loss", 10.0, {"continue"}),
    ("gps_loss", 60.0, {"stop"}),
    ("imu_loss", 2.0, {"stop"}),
    ("leader_spoof", 10.0, {"reject"}),
    ("manual_override", 3.0, {"manual"}),
])
def test_the_documented_behaviours(kind, duration, want):
    assert faults.expected(FaultSpec(kind, 20.0, duration)) == want


@pytest.mark.parametrize("case", fault_matrix.QUICK, ids=lambda c: f"{fault_matrix.SUITE[c[0]]['kind']}-"
                                                                  f"{fault_matrix.SUITE[c[0]]['duration_s']:g}s-{c[1]}")
def test_fault_matrix_ci_rows(case):
    row = fault_matrix.run_case(case)
    assert row["passed"], row["problems"]
    assert row["nonfinite_commands"] == 0 and row["min_separation_m"] > 0.79
    if row["behaviour"] != "continue":
        assert row["detected_after_s"] is not None and row["detected_after_s"] < 1.5


def test_a_long_blackout_does_not_send_the_followers_chasing():
    """After 30 s without the leader it is ~150 m ahead: the followers wait (leader_far)
    instead of flooring it (which ran a plant away at 57 m/s before the rejoin bound)."""
    row = fault_matrix.run_case((2, "backstepping_nn"))
    assert row["passed"], row["problems"]
    assert row["worst_command_n_m"] <= 100.0 and row["min_separation_m"] > 0.79


def test_faults_are_refused_in_realtime(tmp_path):
    from firmware_py.hil.run import sim
    sc = fault_matrix.case_scenario(fault_matrix.SUITE[0], "sdre")
    with pytest.raises(ValueError, match="realtime"):
        sim.run(sc, realtime=True, run_dir=tmp_path)


@pytest.mark.parametrize("controller, delay_s", [("backstepping_nn", 0.04), ("sdre", 0.06)])
def test_the_delay_margins_the_readme_reports(controller, delay_s):
    """firmware_py.hil.studies.delay_margin's table: a command 40 ms late (backstepping_nn, since K_wF = 0.25; with
    1.0 it lost the formation at 20 ms) and 60 ms late (sdre) still holds the formation."""
    from firmware_py.hil.studies import delay_margin
    row = delay_margin.case((controller, delay_s, 40.0))
    assert row["holds"] and row["separation_error_rms_m"] < 0.05, row
