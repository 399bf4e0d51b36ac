"""Modes and failsafes: the supervisor's transitions, tick by tick."""

import math

import pytest

from firmware_py.controllers.trajectories import build
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.kernel.messages import DriveCommand, LeaderState, VehicleState
from firmware_py.onboard.modes import MODES, Decision, DeviceHealth, FailsafeConfig, Health, Supervisor
from firmware_py.onboard.robot import Robot, RobotSpec

OK = Health()


def run(sup, healths):
    return [sup.update(h) for h in healths]


def test_manual_override_wins_at_once_and_the_request_resumes_on_release():
    sup = Supervisor(requested="follower")
    assert sup.update(OK) == Decision("follower", "run")
    assert sup.update(Health(manual_override=True)) == Decision("manual", "stop", "rc_override")
    assert sup.update(OK) == Decision("follower", "run")
    assert sup.events == ["mode stop -> follower", "manual override (R/C)", "manual override cleared: follower"]


def test_leader_loss_predicts_then_stops_under_control_then_resumes():
    sup = Supervisor(FailsafeConfig(leader_stale_s=1.0, leader_timeout_s=3.0), requested="follower")
    ages = [0.0, 0.5, 1.5, 2.9, 3.1, 10.0, 0.1]
    got = [d.action for d in run(sup, [Health(leader_age_s=a) for a in ages])]
    assert got == ["run", "run", "predict", "predict", "controlled_stop", "controlled_stop", "run"]
    assert "failsafe leader: predicting" in sup.events and "failsafe leader: controlled stop" in sup.events
    assert sup.events[-1] == "leader cleared: follower"


def test_leader_loss_without_resume_is_still_resumed_only_when_configured():
    sup = Supervisor(FailsafeConfig(resume_leader=False), requested="follower")
    run(sup, [OK, Health(leader_age_s=5.0)])
    assert sup.update(OK) == Decision("follower", "run")     # the leader cause is not latched: no hard failsafe


def test_imu_loss_stops_and_stays_stopped_until_commanded():
    sup = Supervisor(requested="leader")
    assert [d.action for d in run(sup, [OK, Health(imu_age_s=0.5), OK])] == ["run", "stop", "stop"]
    assert sup.requested == "stop" and sup.decision == Decision("stop", "stop")
    assert "failsafe imu: stop" in sup.events and "imu recovered: staying stopped until commanded" in sup.events
    sup.request("leader")
    assert sup.update(OK) == Decision("leader", "run")


def test_gps_loss_dead_reckons_then_stops_when_the_position_goes_unhealthy():
    sup = Supervisor(FailsafeConfig(gps_timeout_s=1.0, resume_gps=True), requested="leader")
    decisions = run(sup, [OK, Health(gps_age_s=2.0), Health(gps_age_s=9.0), Health(gps_age_s=11.0, own_ok=False),
                          Health(gps_age_s=0.1)])
    assert [d.action for d in decisions] == ["run", "run", "run", "stop", "run"]
    assert decisions[3].cause == "gps"
    assert "gps lost 2.0 s: dead reckoning" in sup.events and "gps back" in sup.events


def test_actuator_link_loss_stops():
    sup = Supervisor(requested="follower")
    assert run(sup, [OK, Health(actuator_ok=False)])[-1] == Decision("stop", "stop", "actuator")


def test_start_up_waits_for_the_estimate_without_latching():
    sup = Supervisor(requested="follower")
    decisions = run(sup, [Health(own_ok=False, leader_age_s=None), Health(leader_age_s=None), OK])
    assert [d.action for d in decisions] == ["stop", "controlled_stop", "run"]
    assert sup.requested == "follower"


def test_stop_and_manual_requests_never_run():
    for mode in ("stop", "manual"):
        sup = Supervisor(requested=mode)
        assert sup.update(OK) == Decision(mode, "stop")
    with pytest.raises(ValueError):
        Supervisor().request("fly")


def robot(**kw):
    return Robot(RobotSpec("f1", 2, "follower", VehicleModel(), controller="sdre", **kw))


def test_an_out_of_range_command_is_replaced_by_the_safe_stop_and_counted(monkeypatch):
    r = robot()
    r.hear_direct(LeaderState(0, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0))
    r.observe(VehicleState(0, -1.0, 4.0, 0.0, 5.0, 0.0, 0.0))
    from firmware_py.controllers import sdre
    monkeypatch.setattr(sdre, "step", lambda *a, **k: type("S", (), {
        "command": DriveCommand(0, 1e6, 0.0), "memory": None, "internals": {}})())
    assert r.control(0) == DriveCommand(0, 0.0, 0.0) and r.out_of_range == 1
    assert any("out of range" in text for _, text in r.session.events)


def test_a_controlled_stop_brakes_with_the_wheels_straight():
    r = robot()
    r.observe(VehicleState(0, 0.0, 0.0, 0.0, 4.0, 0.1, 0.0))
    out = r.control(0)                            # nothing heard from the followed robot
    tau, u = out.tau_drive_n_m, out.steer_cmd_rad
    m = VehicleModel()
    assert tau == pytest.approx(-m.mass_kg * m.wheel_radius_m * 1.0) and abs(u) <= 0.6
    assert r.supervisor.decision == Decision("follower", "controlled_stop", "leader")
    assert math.isfinite(tau)


def test_only_the_modes_that_need_a_leader_get_the_leader_failsafes():
    assert [m.name for m in MODES.values() if m.needs_leader] == ["follower"]
    sup = Supervisor(requested="leader")
    assert sup.update(Health(leader_age_s=None)) == Decision("leader", "run")


def test_the_robot_completes_the_device_health_with_its_own_leader_terms():
    r = robot()
    r.observe(VehicleState(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    r.hear_direct(LeaderState(0, 30.0, 0.0, 0.0, 0.0, 0.0, 0.0))        # 30 m off: beyond the rejoin distance
    r.control(0, DeviceHealth())
    assert r.supervisor.decision == Decision("follower", "controlled_stop", "leader_far")
    r.hear_direct(LeaderState(20_000, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    r.control(20_000, DeviceHealth())
    assert r.supervisor.decision == Decision("follower", "run") and r.followed is not None
    r.control(40_000, DeviceHealth(imu_age_s=1.0))
    assert r.supervisor.decision == Decision("stop", "stop", "imu")


def test_the_trajectory_time_runs_only_while_the_leader_mode_drives():
    traj = build("circle", 0.0, 0.0, 0.0, 5.0, 60.0, "left")
    r = Robot(RobotSpec("leader", 1, "leader", VehicleModel(), trajectory=traj))
    r.observe(VehicleState(0, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0))
    for k, armed in enumerate([True, True, True, False, False, True, True]):
        r.armed = armed
        r.control(1_000_000 + 20_000 * k)
    assert r._trajectory_us == 3 * 20_000              # two steps, then paused, then one step again


def test_arming_is_refused_while_a_failsafe_or_a_health_check_fails_and_says_why():
    """ArduPilot's pre-arm checks: ARMING_CHECK = 1 (the default) refuses to arm during the IMU
    failsafe, with the reason as a STATUSTEXT; once healthy, or with ARMING_CHECK = 0, it arms."""
    from firmware_py.drivers.radio.mavlink import MAV
    from firmware_py.onboard.link import commands as cmd
    r = robot(start_armed=False)
    r.observe(VehicleState(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    r.hear_direct(LeaderState(0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert r.request(cmd.Arm(True)) == MAV.MAV_RESULT_DENIED and not r.armed       # no health seen yet
    r.control(0, DeviceHealth(imu_age_s=1.0))                                       # the IMU failsafe
    assert r.request(cmd.Arm(True)) == MAV.MAV_RESULT_DENIED and not r.armed
    assert any(text.endswith("PreArm: IMU stale") for _, text in r.session.events)
    r.control(20_000, DeviceHealth(manual_override=True))
    assert r.request(cmd.Arm(True)) == MAV.MAV_RESULT_DENIED
    assert any(text.endswith("PreArm: R/C override active") for _, text in r.session.events)
    r.control(40_000, DeviceHealth(own_ok=False, gps_age_s=5.0))
    assert r.request(cmd.Arm(True)) == MAV.MAV_RESULT_DENIED
    r.control(60_000, DeviceHealth())
    assert r.request(cmd.Arm(True)) == MAV.MAV_RESULT_ACCEPTED and r.armed
    # ARMING_CHECK = 0: arms whatever the health
    r2 = robot(start_armed=False)
    r2.params.set("ARMING_CHECK", 0)
    r2.control(0, DeviceHealth(imu_age_s=1.0))
    assert r2.request(cmd.Arm(True)) == MAV.MAV_RESULT_ACCEPTED and r2.armed
    # disarming is never refused
    r2.control(20_000, DeviceHealth(imu_age_s=1.0))
    r2.params.set("ARMING_CHECK", 1)
    assert r2.request(cmd.Arm(False)) == MAV.MAV_RESULT_ACCEPTED and not r2.armed
