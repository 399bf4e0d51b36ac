"""One robot's runtime over a real MAVLink link: parameters that change the controller,
commands and their acks, mode needs, persistence, telemetry."""

import dataclasses
import math

import numpy as np
import pytest

from firmware_py.controllers import FORMATION_CONTROLLERS
from firmware_py.controllers.trajectories import build
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.onboard.link import commands as cmd
from firmware_py.onboard.link import leader as leader_msgs
from firmware_py.drivers.radio.mavlink import MAV, MavCodec
from firmware_py.onboard.link.telemetry import TelemetryRates
from firmware_py.kernel.messages import LeaderState, VehicleState
from firmware_py.onboard.modes import MODES
from firmware_py.onboard.robot import ORIGIN, Robot, RobotSpec
from firmware_py.hil.world.radio import RadioNetwork, RadioSpec

MODEL = VehicleModel()


class Gcs:
    """A base station on the same channel as the robot."""

    def __init__(self, network):
        self.port = network.port("gcs")
        self.codec = MavCodec(255, 190)
        self.heard = []

    def send(self, msg):
        self.port.write(self.codec.encode(msg))

    def poll(self):
        self.heard += self.codec.feed(self.port.read())
        return self.heard

    def of(self, kind):
        return [m for m in self.poll() if m.get_type() == kind]


def follower(tmp_path=None, **kw):
    net = RadioNetwork(RadioSpec(), np.random.default_rng(0))
    kw.setdefault("controller", "sdre")
    spec = RobotSpec("f1", 2, "follower", MODEL, follows_system_id=1,
                     params_file=None if tmp_path is None else tmp_path / "params.toml", **kw)
    robot = Robot(spec, {"radio": net.port("f1")})
    return robot, Gcs(net), net


def own(t_us=0):
    return VehicleState(t_us, -1.0, 4.0, 0.0, 5.0, 0.013, 0.083)


def tick(robot, net, t_us):
    net.advance(t_us)
    robot.observe(own(t_us))
    robot.broadcast(t_us, 0)
    robot.receive(t_us, 0)
    out = robot.control(t_us)
    robot.report(t_us, 0)
    return out


def command(target, command, p1=0.0, p2=0.0):
    return MAV.MAVLink_command_long_message(target, 1, command, 0, p1, p2, 0, 0, 0, 0, 0)


def test_a_gain_set_over_mavlink_reaches_the_running_controller():
    robot, gcs, net = follower()
    gcs.send(MAV.MAVLink_param_set_message(2, 1, b"SDRE_ALPHA", 2.5, MAV.MAV_PARAM_TYPE_REAL32))
    tick(robot, net, 0)
    assert robot._follower_params.gains.alpha == 2.5
    values = [m for m in gcs.of("PARAM_VALUE") if m.param_id == "SDRE_ALPHA"]
    assert values and values[-1].param_value == 2.5


def test_commands_are_acked_and_applied():
    robot, gcs, net = follower()
    robot.hear_direct(LeaderState.from_vehicle(own()))
    gcs.send(command(2, cmd.CMD_SET_FORMATION, 6.0, -45.0))
    gcs.send(command(2, cmd.CMD_SELECT_CONTROLLER, FORMATION_CONTROLLERS["lyapunov_nn"].WIRE_INDEX))
    gcs.send(command(2, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    gcs.send(command(2, 12345))
    tick(robot, net, 0)
    acks = [(a.command, a.result) for a in gcs.of("COMMAND_ACK")]
    assert acks == [(cmd.CMD_SET_FORMATION, MAV.MAV_RESULT_ACCEPTED), (cmd.CMD_SELECT_CONTROLLER, MAV.MAV_RESULT_ACCEPTED),
                    (MAV.MAV_CMD_COMPONENT_ARM_DISARM, MAV.MAV_RESULT_ACCEPTED), (12345, MAV.MAV_RESULT_UNSUPPORTED)]
    assert robot.setpoint.separation_m == 6.0 and robot.setpoint.bearing_rad == pytest.approx(math.radians(-45))
    assert robot.controller == "lyapunov_nn" and robot.params.get("FOLL_CTRL") == FORMATION_CONTROLLERS["lyapunov_nn"].WIRE_INDEX
    assert not robot.armed and (robot.command.tau_drive_n_m, robot.command.steer_cmd_rad) == (0.0, 0.0)   # disarmed: the safe stop
    texts = [t.text for t in gcs.of("STATUSTEXT")]
    assert "f1: controller lyapunov_nn" in texts and "f1: disarmed" in texts


def test_the_sdre_designs_refuse_the_front_point_formation_and_the_parameter_reverts():
    robot, gcs, net = follower(formation="front_point", controller="backstepping_nn")
    gcs.send(command(2, cmd.CMD_SELECT_CONTROLLER, FORMATION_CONTROLLERS["sdre"].WIRE_INDEX))
    gcs.send(MAV.MAVLink_param_set_message(2, 1, b"FOLL_CTRL", 2.0, MAV.MAV_PARAM_TYPE_INT32))
    tick(robot, net, 0)
    assert [a.result for a in gcs.of("COMMAND_ACK")] == [MAV.MAV_RESULT_DENIED]
    assert robot.controller == "backstepping_nn" and robot.params.get("FOLL_CTRL") == 0


def test_follower_mode_needs_the_followed_robot():
    robot, gcs, net = follower(start_mode="stop")
    gcs.send(command(2, MAV.MAV_CMD_DO_SET_MODE, 1, MODES["follower"].rover_number))
    tick(robot, net, 0)
    assert robot.mode == "stop" and gcs.of("COMMAND_ACK")[-1].result == MAV.MAV_RESULT_DENIED
    leader = MavCodec(1)
    net.ports["gcs"].write(leader.encode(leader_msgs.follow_target(LeaderState.from_vehicle(own()), ORIGIN, 0.395)))
    gcs.send(command(2, MAV.MAV_CMD_DO_SET_MODE, 1, MODES["follower"].rover_number))
    tick(robot, net, 20_000)
    assert robot.mode == "follower" and gcs.of("COMMAND_ACK")[-1].result == MAV.MAV_RESULT_ACCEPTED
    assert robot.link.received == 1 and robot.predictor.last is not None


def test_states_from_other_systems_are_ignored():
    robot, gcs, net = follower()
    stranger = MavCodec(7)
    net.ports["gcs"].write(stranger.encode(leader_msgs.follow_target(LeaderState.from_vehicle(own()), ORIGIN, 0.395)))
    tick(robot, net, 0)
    assert robot.link.received == 0 and robot.predictor.last is None


def test_changed_parameters_persist_and_come_back(tmp_path):
    robot, gcs, net = follower(tmp_path)
    gcs.send(MAV.MAVLink_param_set_message(2, 1, b"FORM_SEP_M", 7.5, MAV.MAV_PARAM_TYPE_REAL32))
    gcs.send(MAV.MAVLink_param_set_message(2, 1, b"SDRE_ALPHA", 1e9, MAV.MAV_PARAM_TYPE_REAL32))   # out of range
    tick(robot, net, 0)
    assert "FORM_SEP_M = 7.5" in (tmp_path / "params.toml").read_text()
    again, _, _ = follower(tmp_path)
    assert again.setpoint.separation_m == 7.5 and again.params.get("SDRE_ALPHA") == 1.0


def test_leader_state_goes_out_at_the_broadcast_rate_and_telemetry_at_its_rates():
    traj = build("circle", 0.0, 0.0, 0.0, 5.0, 60.0, "left")
    net = RadioNetwork(RadioSpec(), np.random.default_rng(0))
    leader = Robot(RobotSpec("leader", 1, "leader", MODEL, trajectory=traj, leader_rate_hz=20.0,
                             telemetry=TelemetryRates()), {"radio": net.port("leader")})
    gcs = Gcs(net)
    for k in range(250):                                        # 5 s at 50 Hz
        tick(leader, net, k * 20_000)
    counts = {}
    for m in gcs.poll():
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    assert counts["FOLLOW_TARGET"] == 100 and counts["HEARTBEAT"] == 5 and counts["GLOBAL_POSITION_INT"] == 10
    hb = gcs.of("HEARTBEAT")[-1]
    assert hb.custom_mode == MODES["leader"].rover_number and hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.type == MAV.MAV_TYPE_GROUND_ROVER and hb.system_status == MAV.MAV_STATE_ACTIVE


# found by tests/fuzz_codecs.py --codec robot (input 749,773): damaged bytes ending in the start
# of a FOLLOW_TARGET frame, followed by a genuine one; the decoder took the damaged start plus
# the genuine frame's first bytes as one frame whose CRC-16 matched by chance
FORGING_PREFIX = bytes.fromhex(
    "fd5d0000000101900000e8030000000000000000000000000100ceea9e160ad44cc9000096438ff6c13ff57a98400000"
    "0000000000000000005644351fc2e5bf48328681f8c1000000fd5d0000000101900000e8030000000000000000000000"
    "000000ceea9e160ad44c0000b2094e3f00000000000000007cef173f0000000000f9a558e854990304bde904c72eba9a"
    "00000000")


def test_a_frame_forged_by_a_crc_collision_is_refused_by_its_content():
    robot, gcs, net = follower()
    genuine = leader_msgs.follow_target(LeaderState(1_000_000, 10.0, -5.0, 0.3, 5.0, 0.05, 0.1),
                                        (37.9514, -91.7713, 300.0), 0.395)
    frame = MavCodec(1).encode(genuine)
    forged = MavCodec(250).feed(FORGING_PREFIX + frame)
    assert len(forged) == 1 and forged[0].get_type() == "FOLLOW_TARGET" and bytes(forged[0].get_msgbuf()) != frame
    net.ports["gcs"].write(FORGING_PREFIX + frame + frame)
    out = tick(robot, net, 0)
    assert robot.link.rejected == 1 and robot.link.received == 1      # the forged one refused, the next taken
    assert out.is_finite()


def test_the_speed_limit_also_trusts_the_gps_ground_speed():
    """The estimate says 5 m/s, a fresh GPS fix says 18 (a filter fooled by bad wheel data,
    as in the first soak's leader): no law may push; braking still passes."""
    from firmware_py.kernel.messages import DriveCommand
    robot, _, _ = follower()
    robot.observe(own(), ground_speed_mps=18.0)
    assert robot._guard(0, DriveCommand(0, 5.0, 0.0)).tau_drive_n_m == 0.0 and robot.overspeed == 1
    assert robot._guard(20_000, DriveCommand(20_000, -5.0, 0.0)).tau_drive_n_m == -5.0
    robot.observe(own(), ground_speed_mps=10.0)
    assert robot._guard(40_000, DriveCommand(40_000, 5.0, 0.0)).tau_drive_n_m == 5.0
    robot.observe(own(), None)                    # no fresh fix: the estimate alone
    assert robot._guard(60_000, DriveCommand(60_000, 5.0, 0.0)).tau_drive_n_m == 5.0 and robot.overspeed == 1


# -- the acting instant -------------------------------------------------------------------------

def test_predict_state_follows_an_arc_and_the_steering_lag():
    from firmware_py.controllers.vehicle import predict_state
    phi = math.atan(MODEL.length_m / 60.0)                   # a 60 m circle at 5 m/s
    start = VehicleState(1_000, 0.0, 0.0, 0.0, 5.0, phi, 5.0 / 60.0)
    p = predict_state(start, 0.2, phi, MODEL)
    assert p.t_us == 201_000
    assert (p.x_m, p.y_m) == pytest.approx((60.0 * math.sin(1.0 / 60.0), 60.0 * (1.0 - math.cos(1.0 / 60.0))), abs=1e-6)
    # a step of the command: the wheels follow through the lag, the later command acts later
    straight = VehicleState(0, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0)
    now = predict_state(straight, 0.1, 0.2, MODEL)
    late = predict_state(straight, 0.1, ((0.05, 0.0), (0.05, 0.2)), MODEL)
    assert now.steer_rad == pytest.approx(0.2 * (1.0 - math.exp(-0.1 / MODEL.steer_tau_s)), rel=1e-9)
    assert late.steer_rad == pytest.approx(0.2 * (1.0 - math.exp(-0.05 / MODEL.steer_tau_s)), rel=1e-9)
    assert 0.0 < late.y_m < now.y_m
    assert predict_state(straight, 0.0, 0.2, MODEL) is straight


def test_predict_state_carries_the_speed_through_a_scheduled_acceleration():
    from firmware_py.controllers.vehicle import predict_state
    straight = VehicleState(0, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0)
    p = predict_state(straight, 0.1, ((0.05, 0.0, 2.0), (0.05, 0.0, 0.0)), MODEL)
    assert p.speed_mps == pytest.approx(5.1, abs=1e-9)
    assert p.x_m == pytest.approx(5.0 * 0.1 + 0.5 * 2.0 * 0.05**2 + 0.1 * 0.05, abs=1e-9)
    assert predict_state(straight, 0.1, ((0.1, 0.0),), MODEL).speed_mps == 5.0     # (duration, rad): speed held


def test_the_torques_on_their_way_carry_the_speed_to_the_acting_instant_and_this_ticks_does_not():
    """[vehicle] actuation_latency_s = 0.1: a torque step sent in the last 100 ms has not yet
    acted; the own state is carried to the acting instant through it, as its departure from
    the torque that held the speed before, divided by m r; after this tick's command acts
    (at +0.1 s) nothing more, so a law's own command never feeds back into its prediction."""
    from firmware_py.kernel.messages import DriveCommand
    robot, _, _ = follower(actuation_latency_s=0.1)
    robot.observe(own(0))
    for k in range(200):                                          # 4 s of 4 N m: what holds the speed
        robot._guard(k * 20_000, DriveCommand(k * 20_000, 4.0, 0.013))
    for k in range(200, 205):                                     # then 5 ticks of 4.5 N m
        robot._guard(k * 20_000, DriveCommand(k * 20_000, 4.5, 0.013))
    t = 205 * 20_000
    robot.observe(own(t))
    lead = robot.lead_s()
    schedule = robot._in_flight(t, lead)
    assert sum(d for d, _, _ in schedule) == pytest.approx(lead)
    hold = robot._hold_torque_n_m
    assert 4.0 < hold < 4.1
    per = 1.0 / (MODEL.mass_kg * MODEL.wheel_radius_m)
    gain = sum(d * a for d, _, a in schedule)                      # what the in-flight torques add
    # the five 4.5 N m commands, sent 100 .. 20 ms before t, act from t to t + 100 ms
    assert gain == pytest.approx(0.1 * (4.5 - hold) * per, rel=0.01)
    assert schedule[-1][2] == 0.0 and schedule[-1][0] == pytest.approx(lead - 0.1)
    from firmware_py.controllers.vehicle import predict_state
    assert predict_state(own(t), lead, schedule, MODEL).speed_mps == pytest.approx(5.0 + gain, abs=1e-9)
    # every torque the same as the one that holds the speed: the speed held
    steady, _, _ = follower(actuation_latency_s=0.1)
    steady.observe(own(0))
    for k in range(206):
        steady._guard(k * 20_000, DriveCommand(k * 20_000, 4.0, 0.013))
    steady.observe(own(t))
    assert all(a == pytest.approx(0.0, abs=1e-12) for _, _, a in steady._in_flight(t, lead))


def test_the_formation_law_is_given_both_robots_as_they_will_be_when_its_command_acts():
    lead_state = LeaderState(0, 0.0, 0.0, 0.0, 5.0, 0.013, 0.083)
    seen = {}
    for latency in (0.0, 0.1):
        robot, _, _ = follower(actuation_latency_s=latency)
        for k in range(60):                                   # 50 Hz ticks
            t = k * 20_000
            robot.observe(own(t))
            robot.hear_direct(dataclasses.replace(lead_state, t_us=t, x_m=5.0 * t * 1e-6))
            robot.control(t)
        seen[latency] = (robot.lead_s(), robot.followed, robot._sent)
    lead0, followed0, _ = seen[0.0]
    assert lead0 == 0.0 and followed0.t_us == 59 * 20_000           # as they are now
    lead1, followed1, sent = seen[0.1]
    assert lead1 == pytest.approx(0.1 + 0.01)                          # latency plus half the 20 ms tick
    assert followed1.t_us == 59 * 20_000 + 110_000
    assert followed1.x_m == pytest.approx(followed0.x_m + 5.0 * 0.11, abs=0.01)
    assert len(sent) <= 7                                               # only the commands still on their way


def test_a_command_that_changes_parameters_sends_their_values_and_an_event_is_one_statustext():
    """The formation and controller commands change FORM_SEP_M, FORM_BEAR_DEG and FOLL_CTRL:
    their PARAM_VALUEs follow unasked; a mode change is one STATUSTEXT, not two."""
    robot, gcs, net = follower(start_mode="stop")
    robot.hear_direct(LeaderState.from_vehicle(own()))
    tick(robot, net, 0)
    gcs.send(command(2, cmd.CMD_SET_FORMATION, 6.0, -45.0))
    gcs.send(command(2, cmd.CMD_SELECT_CONTROLLER, FORMATION_CONTROLLERS["lyapunov_nn"].WIRE_INDEX))
    gcs.send(command(2, MAV.MAV_CMD_DO_SET_MODE, 1, MODES["follower"].rover_number))
    for i in range(1, 4):
        tick(robot, net, 20_000 * i)
    values = {m.param_id: m.param_value for m in gcs.of("PARAM_VALUE")}
    assert values == {"FORM_SEP_M": 6.0, "FORM_BEAR_DEG": -45.0,
                      "FOLL_CTRL": float(FORMATION_CONTROLLERS["lyapunov_nn"].WIRE_INDEX)}, values
    texts = [t.text for t in gcs.of("STATUSTEXT")]
    assert texts.count("f1: mode stop -> follower") == 1, texts


def test_gps_raw_int_and_the_home_from_the_first_fix_and_on_request():
    from firmware_py.kernel.messages import GpsFix
    robot, gcs, net = follower()
    gcs.send(command(2, MAV.MAV_CMD_GET_HOME_POSITION))
    tick(robot, net, 0)
    assert [a.result for a in gcs.of("COMMAND_ACK")] == [MAV.MAV_RESULT_FAILED]        # no fix yet
    robot.gps_fix(GpsFix(10_000, 30.61, -96.34, 100.0, 3.0, 4.0, 0.0, 1000, True))
    tick(robot, net, 1_000_000)
    homes = gcs.of("HOME_POSITION")
    assert len(homes) == 1 and (homes[0].latitude, homes[0].longitude) == (306100000, -963400000)
    gps = gcs.of("GPS_RAW_INT")
    assert gps and gps[-1].lat == 306100000 and gps[-1].vel == 500 and gps[-1].cog == 5313     # 3 m/s north, 4 east
    gcs.send(command(2, MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_HOME_POSITION))
    gcs.send(MAV.MAVLink_command_long_message(2, 1, MAV.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, 30.5, -96.3, 90.0))
    tick(robot, net, 1_020_000)
    assert [a.result for a in gcs.of("COMMAND_ACK")][-2:] == [MAV.MAV_RESULT_ACCEPTED] * 2
    homes = gcs.of("HOME_POSITION")
    assert len(homes) == 3 and homes[-1].latitude == 305000000 and robot.home == pytest.approx((30.5, -96.3, 90.0), abs=1e-5)
    gcs.send(MAV.MAVLink_command_int_message(2, 1, MAV.MAV_FRAME_GLOBAL, MAV.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, 0,
                                             305123457, -963123457, 91.0))     # COMMAND_INT: to 1e-7 deg
    gcs.send(MAV.MAVLink_command_int_message(2, 1, MAV.MAV_FRAME_GLOBAL, MAV.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, 0, 0,
                                             0, 0, 0.0))
    tick(robot, net, 1_040_000)
    assert [a.result for a in gcs.of("COMMAND_ACK")][-2:] == [MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_UNSUPPORTED]
    assert gcs.of("HOME_POSITION")[-1].latitude == 305123457 and robot.home == pytest.approx((30.5123457, -96.3123457, 91.0), abs=1e-9)


def test_message_rates_are_set_within_the_telemetry_budget():
    """SET_MESSAGE_INTERVAL ATTITUDE at 10 Hz: accepted, SR0_ATTITUDE follows (its PARAM_VALUE
    unasked) and ATTITUDE comes at 10 Hz; GET_MESSAGE_INTERVAL says so; a rate beyond the
    budget is DENIED with the reason; REQUEST_DATA_STREAM of every stream at 20 Hz is refused
    once (a ground station repeats it), at 2 Hz it is taken."""
    robot, gcs, net = follower()
    att = MAV.MAVLINK_MSG_ID_ATTITUDE
    gcs.send(command(2, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, att, 100_000))
    gcs.send(command(2, MAV.MAV_CMD_GET_MESSAGE_INTERVAL, att))
    for i in range(50):
        tick(robot, net, 20_000 * i)
    acks = [a.result for a in gcs.of("COMMAND_ACK")]
    assert acks == [MAV.MAV_RESULT_ACCEPTED] * 2
    assert robot.params.get("SR0_ATTITUDE") == 10.0
    assert [(m.message_id, m.interval_us) for m in gcs.of("MESSAGE_INTERVAL")] == [(att, 100_000)]
    assert {m.param_id: m.param_value for m in gcs.of("PARAM_VALUE")}.get("SR0_ATTITUDE") == 10.0
    assert 9 <= len(gcs.of("ATTITUDE")) <= 11                       # 1 s of ticks at 10 Hz
    gcs.send(command(2, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_GPS_RAW_INT, 20_000))     # 50 Hz
    for _ in range(2):
        gcs.send(MAV.MAVLink_request_data_stream_message(2, 1, MAV.MAV_DATA_STREAM_ALL, 20, 1))
    tick(robot, net, 1_000_000)
    assert [a.result for a in gcs.of("COMMAND_ACK")][-1] == MAV.MAV_RESULT_DENIED
    texts = [t.text for t in gcs.of("STATUSTEXT")]
    assert any(t.startswith("MSG_INTERVAL refused: over budget") for t in texts), texts
    assert sum(t.startswith("STREAM 0 @20Hz refused: over budget ") for t in texts) == 1, texts
    assert robot.params.get("SR0_GPS_RAW") == 1.0 and robot.params.get("SR0_POSITION") == 2.0
    gcs.send(MAV.MAVLink_request_data_stream_message(2, 1, MAV.MAV_DATA_STREAM_POSITION, 4, 1))
    tick(robot, net, 1_020_000)
    assert robot.params.get("SR0_POSITION") == 4.0 and robot.params.get("SR0_LOCAL_POS") == 4.0


def test_a_mission_uploaded_is_flown_reported_read_back_and_kept(tmp_path):
    """The leader's route as a Rover's mission over MAVLink: MISSION_COUNT, each item asked for
    with MISSION_REQUEST_INT, MISSION_ACK accepted; MISSION_REQUEST_LIST reads it back; AUTO
    flies it from where the leader stands (MISSION_CURRENT, MISSION_ITEM_REACHED of each
    waypoint in turn); a restart loads it from its file. A follower refuses one."""
    from firmware_py.controllers.trajectories import TrajectorySpec
    from firmware_py.kernel import geodesy
    from firmware_py.onboard.link.mission import MISSION_TYPE

    def item(seq, x, y):
        lat, lon, _ = geodesy.enu2geodetic(x, y, 0.0, *ORIGIN)
        return MAV.MAVLink_mission_item_int_message(1, 1, seq, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                    MAV.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                                    int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0, MISSION_TYPE)

    net = RadioNetwork(RadioSpec(), np.random.default_rng(0))
    spec = RobotSpec("leader", 1, "leader", MODEL, trajectory=build("line", 0.0, 0.0, 0.0, 5.0),
                     route_spec=TrajectorySpec(speed_mps=10.0, radius_m=5.0), mission_file=tmp_path / "mission.json")
    robot, gcs = Robot(spec, {"radio": net.port("leader")}), Gcs(net)
    state = VehicleState(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def step(t_us):
        net.advance(t_us)
        robot.observe(dataclasses.replace(state, t_us=t_us))
        robot.receive(t_us, 0)
        robot.control(t_us)
        robot.report(t_us, 0)

    mission = [item(0, 0.0, 0.0), item(1, 30.0, 0.0), item(2, 30.0, 20.0), item(3, 0.0, 20.0)]
    gcs.send(MAV.MAVLink_mission_count_message(1, 1, len(mission), MISSION_TYPE))
    t = 0
    for _ in range(8):
        step(t)
        t += 20_000
        for req in [m for m in gcs.poll() if m.get_type() == "MISSION_REQUEST_INT"][-1:]:
            gcs.heard.remove(req)
            gcs.send(mission[req.seq])
    assert [a.type for a in gcs.of("MISSION_ACK")] == [MAV.MAV_MISSION_ACCEPTED]
    assert (tmp_path / "mission.json").is_file()
    gcs.send(MAV.MAVLink_mission_request_list_message(1, 1, MISSION_TYPE))
    gcs.send(MAV.MAVLink_mission_request_int_message(1, 1, 2, MISSION_TYPE))
    step(t)
    assert [m.count for m in gcs.of("MISSION_COUNT")] == [4]
    back = [m for m in gcs.of("MISSION_ITEM_INT") if m.seq == 2]
    assert back and (back[0].x, back[0].y) == (mission[2].x, mission[2].y)
    for _ in range(int(14.0 / 0.02)):                     # 30 + 20 + 30 m, corners rounded, at 10 m/s
        t += 20_000
        step(t)
    assert [m.seq for m in gcs.of("MISSION_ITEM_REACHED")] == [1, 2, 3]
    assert gcs.of("MISSION_CURRENT")[-1].seq == 3 and gcs.of("MISSION_CURRENT")[-1].total == 4
    assert robot.spec.trajectory.reference(1e3).speed_mps == 0.0           # it stops at the last one
    again = Robot(spec, {"radio": net.port("leader")})
    assert len(again.session.mission.items) == 4 and again._route_pending

    f, fgcs, fnet = follower()
    fgcs.send(MAV.MAVLink_mission_count_message(2, 1, 0, MISSION_TYPE))
    tick(f, fnet, 0)
    assert [a.type for a in fgcs.of("MISSION_ACK")] == [MAV.MAV_MISSION_DENIED]


def test_a_one_waypoint_mission_is_taken_before_the_robot_has_an_estimate():
    """At start (no estimate yet, as when a kept mission loads) a route of one waypoint has no
    leg to check: it is taken, and flown from where the robot stands once it knows."""
    from firmware_py.onboard.link.mission import MissionItem
    robot = Robot(RobotSpec("leader", 1, "leader", MODEL, trajectory=build("line", 0.0, 0.0, 0.0, 5.0)))
    home = MissionItem(0, MAV.MAV_FRAME_GLOBAL, MAV.MAV_CMD_NAV_WAYPOINT, 1, 1, (0.0,) * 4,
                       int(ORIGIN[0] * 1e7), int(ORIGIN[1] * 1e7), 0.0)
    wp = dataclasses.replace(home, seq=1, current=0, x=int((ORIGIN[0] + 0.001) * 1e7))
    assert robot.own is None and robot._accept_mission((home, wp), persist=False) == MAV.MAV_MISSION_ACCEPTED
    assert robot._route_pending
