"""The MAVLink radio link: codec (framing after garbage, signing, replay), the leader's
state both ways, commands and the FTP refusal, and the robots' runtime over the HIL radio
channel: convergence with latency and loss, the link budget, a spoofed leader."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.onboard.link import commands as cmd
from firmware_py.onboard.link import leader as leader_msgs
from firmware_py.drivers.radio.mavlink import EPOCH_2015_UNIX_US, MAV, MavCodec, MavlinkError
from firmware_py.drivers.radio.stats import LinkStats
from firmware_py.drivers.transport import open_transport
from firmware_py.onboard import robot
from firmware_py.kernel.messages import LeaderState
from firmware_py.hil import scenario
from firmware_py.hil.run import sim

KEY = bytes(range(32))
ORIGIN = (37.9514, -91.7713, 300.0)
NOW_US = 1_765_000_000_000_000


def heartbeat():
    return MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_GROUND_ROVER, MAV.MAV_AUTOPILOT_GENERIC, 0, 0, 0, 3)


def keyed(system_id, key=KEY):
    codec = MavCodec(system_id, key=key)
    codec.set_time(NOW_US)
    return codec


# --- link statistics -------------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 60_000), min_size=1, max_size=400), st.integers(0, 3_000_000))
def test_the_followed_robots_link_rate_counts_the_2_s_window_and_the_100_newest(steps_us, after_us):
    """The robot's configuration: arrivals at most 2 s old (one exactly 2 s old included),
    the newest 100 at most, over the whole 2 s from the first arrival on."""
    link, t, arrivals = LinkStats(2.0, max_kept=100), 0, []
    for step in steps_us:
        t += step
        link.record(t)
        arrivals.append(t)
        now = t + after_us % 50_000
        assert link.rate_hz(now) == len([a for a in arrivals[-100:] if now - a <= 2_000_000]) / 2.0
    assert link.received == len(arrivals) and link.lost == 0 and link.streams == {}
    assert link.rate_hz(t + after_us) == len([a for a in arrivals[-100:] if t + after_us - a <= 2_000_000]) / 2.0
    assert LinkStats(2.0).rate_hz(0) == 0.0


# --- codec -----------------------------------------------------------------------------------

def test_frames_survive_banners_garbage_and_false_magic_bytes():
    a, b = MavCodec(1), MavCodec(2)
    frames = [a.encode(heartbeat()) for _ in range(3)]
    stream = (b"\r\nWIT2410 v2.1 ready\r\n" + frames[0] + b"\xfd\x40\x00junk" + frames[1]
              + b"\xfe\xff" + frames[2])
    got = []
    for i in range(0, len(stream), 7):                        # any split of the stream
        got += b.feed(stream[i:i + 7])
    got += b.feed(a.encode(heartbeat()))      # the false 0xFE 0xFF frame waits for 263 bytes, then gives way
    assert [m.get_seq() for m in got] == [0, 1, 2, 3]
    assert b.counters.frames == 4 and b.counters.resyncs >= 3 and b.counters.lost == 0


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400), st.integers(0, 3))
def test_random_bytes_never_raise_and_never_hide_a_following_frame(noise, n):
    a, b = MavCodec(1), MavCodec(2)
    b.feed(noise)
    tail = b"".join(a.encode(heartbeat()) for _ in range(n + 300 // 21))
    got = b.feed(tail)
    assert len(got) >= n          # frames after the noise are all found once the false ones give way


def test_signed_link_rejects_unsigned_bad_and_replayed_frames():
    leader, follower, spoofer = keyed(1), keyed(2), MavCodec(1)
    good = leader.encode(heartbeat())
    assert len(follower.feed(good)) == 1
    assert follower.feed(good) == [] and follower.counters.replayed == 1
    assert follower.feed(spoofer.encode(heartbeat())) == [] and follower.counters.unsigned_rejected == 1
    forged = bytearray(leader.encode(heartbeat()))
    forged[-1] ^= 0x55
    assert follower.feed(bytes(forged)) == [] and follower.counters.bad_signature == 1
    wrong_key = keyed(1, key=bytes(32)).encode(heartbeat())
    assert follower.feed(wrong_key) == [] and follower.counters.bad_signature == 2
    assert len(follower.feed(leader.encode(heartbeat()))) == 1


def test_a_forged_far_future_timestamp_does_not_lock_the_real_sender_out():
    """pymavlink's own check records a stream's timestamp before the signature is checked;
    ours checks first, so this forged frame changes nothing."""
    leader, follower = keyed(1), keyed(2)
    assert len(follower.feed(leader.encode(heartbeat()))) == 1
    future = keyed(1, key=bytes(32))
    future.set_time(NOW_US + 10 ** 12)                         # eleven days ahead, wrong key
    assert follower.feed(future.encode(heartbeat())) == []
    assert len(follower.feed(leader.encode(heartbeat()))) == 1


def test_signing_timestamp_follows_the_wall_clock_and_never_goes_back():
    codec = keyed(1)
    t0 = codec.signing_timestamp
    assert t0 == (NOW_US - EPOCH_2015_UNIX_US) // 10
    codec.encode(heartbeat())
    assert codec.signing_timestamp == t0 + 1
    codec.set_time(NOW_US - 10 ** 9)
    assert codec.signing_timestamp == t0 + 1
    with pytest.raises(MavlinkError):
        MavCodec(1, key=b"short")


def test_sequence_gaps_count_as_loss_per_source():
    a, b, c = MavCodec(1), MavCodec(3), MavCodec(2)
    for i in range(10):
        fa, fb = a.encode(heartbeat()), b.encode(heartbeat())
        if i not in (3, 4):
            c.feed(fa)
        c.feed(fb)
    assert c.streams[(1, 1)].lost == 2 and c.streams[(1, 1)].received == 8
    assert c.streams[(3, 1)].lost == 0 and c.counters.lost == 2


# --- the leader's state ---------------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(st.floats(-500, 500), st.floats(-500, 500), st.floats(-math.pi, math.pi), st.floats(-10, 10),
       st.floats(-1.5, 1.5), st.integers(0, 10 ** 9))
def test_follow_target_round_trip(x, y, heading, v, w, t_ms):
    state = LeaderState(t_ms * 1000, x, y, heading, v, 0.0, w)
    frame = MavCodec(1).encode(leader_msgs.follow_target(state, ORIGIN, 0.395))
    got = leader_msgs.from_follow_target(MavCodec(2).feed(frame)[0], ORIGIN, 0.790575)
    assert got.t_us == state.t_us
    assert math.hypot(got.x_m - x, got.y_m - y) < 0.01          # degE7: 1.1 cm
    assert abs(math.remainder(got.heading_rad - heading, 2 * math.pi)) < 1e-5
    assert got.speed_mps == pytest.approx(v, abs=1e-4) and got.yaw_rate_radps == pytest.approx(w, abs=1e-6)
    if abs(got.speed_mps) >= leader_msgs.MIN_SPEED_MPS:      # the rule applies to the speed as decoded
        assert got.steer_rad == pytest.approx(math.atan(0.790575 * w / v), abs=1e-4)
    else:
        assert got.steer_rad == 0.0


def test_a_follow_target_without_attitude_is_refused():
    msg = leader_msgs.follow_target(LeaderState(0, 0, 0, 0, 5.0, 0, 0), ORIGIN, 0.395)
    msg.est_capabilities = leader_msgs.EST_POS | leader_msgs.EST_VEL
    assert leader_msgs.from_follow_target(msg, ORIGIN, 0.79) is None


def test_an_ardupilot_rovers_global_position_gives_heading_speed_and_yaw_rate():
    tracker = leader_msgs.GlobalPositionTracker(ORIGIN, 0.79)
    w = 0.2
    states = []
    for k in range(5):
        hdg_deg = 90.0 - math.degrees(w * k * 0.2)          # turning left: the compass heading falls
        theta = math.radians(90.0 - hdg_deg)
        states.append(tracker.update(MAV.MAVLink_global_position_int_message(
            k * 200, int(ORIGIN[0] * 1e7), int(ORIGIN[1] * 1e7), int(ORIGIN[2] * 1000), 0,
            int(round(300 * math.sin(theta))), int(round(300 * math.cos(theta))), 0, int(round(hdg_deg * 100)) % 36000)))
    assert states[0].yaw_rate_radps == 0.0
    assert states[-1].yaw_rate_radps == pytest.approx(w, rel=0.01)
    assert states[-1].speed_mps == pytest.approx(3.0, abs=0.02)


# --- commands and FTP ----------------------------------------------------------------------------

def command_long(command, p1=0.0, p2=0.0, target=2):
    return MAV.MAVLink_command_long_message(target, 1, command, 0, p1, p2, 0, 0, 0, 0, 0)


def test_commands_decode_to_typed_requests():
    assert cmd.decode(command_long(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1), 2) == cmd.Arm(True)
    assert cmd.decode(command_long(MAV.MAV_CMD_DO_SET_MODE, 1, 6), 2) == cmd.SetMode("follower")
    assert cmd.decode(command_long(MAV.MAV_CMD_DO_SET_MODE, 1, 4), 2) == cmd.SetMode("stop")
    assert isinstance(cmd.decode(command_long(MAV.MAV_CMD_DO_SET_MODE, 1, 7), 2), cmd.Invalid)
    assert cmd.decode(command_long(cmd.CMD_SET_FORMATION, 5.0, -30.0), 2) == cmd.SetFormation(5.0, -30.0)
    assert isinstance(cmd.decode(command_long(cmd.CMD_SET_FORMATION, math.nan, 0), 2), cmd.Invalid)
    assert cmd.decode(command_long(cmd.CMD_SELECT_CONTROLLER, 1), 2) == cmd.SelectController("sdre")
    assert isinstance(cmd.decode(command_long(cmd.CMD_SELECT_CONTROLLER, 9), 2), cmd.Invalid)
    assert cmd.decode(command_long(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=3), 2) is None
    assert cmd.decode(MAV.MAVLink_set_mode_message(2, 1, 10), 2) == cmd.SetMode("leader")
    ack = cmd.ack(command_long(MAV.MAV_CMD_DO_SET_MODE, 1, 6), MAV.MAV_RESULT_ACCEPTED)
    assert (ack.command, ack.result) == (MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_RESULT_ACCEPTED)


def test_ftp_requests_get_a_nak_and_session_resets_an_ack():
    gcs, robot = MavCodec(255, 190), MavCodec(2)
    open_ro = bytes((7, 0, 3, 4, 12, 0, 0, 0, 0, 0, 0, 0)) + b"@PARAM/param.pck"
    request = robot.feed(gcs.encode(MAV.MAVLink_file_transfer_protocol_message(0, 2, 1, list(open_ro.ljust(251, b"\0")))))[0]
    reply = cmd.ftp_refusal(request, 2)
    payload = bytes(reply.payload)
    assert (payload[0], payload[2], payload[3], payload[5], payload[12]) == (8, 3, cmd.FTP_NAK, 4,
                                                                                 cmd.FTP_ERR_UNKNOWN_COMMAND)
    assert (reply.target_system, reply.target_component) == (255, 190)
    reset = MAV.MAVLink_file_transfer_protocol_message(0, 2, 1, list(bytes((9, 0, 3, 1)).ljust(251, b"\0")))
    assert bytes(cmd.ftp_refusal(reset, 2).payload)[3] == cmd.FTP_ACK
    assert cmd.ftp_refusal(reset, 5) is None


# --- the fleet over the HIL radio channel -----------------------------------------------------------

def fleet(n_followers=2, duration_s=60.0, signing=False, gcs_url=None, latency_s=0.1, loss=0.1, **followers):
    bearings = [78.8199, -78.8199, 150.0]
    raw = {"duration_s": duration_s, "radio": {"latency_s": latency_s, "loss_fraction": loss,
                                               "signing": signing},
           "followers": [{"name": f"f{i + 1}", "controller": "sdre", "bearing_deg": bearings[i],
                          **followers} for i in range(n_followers)]}
    if gcs_url:
        raw["gcs"] = {"url": gcs_url}
    return scenario.from_dict(raw)


def test_leader_and_two_followers_converge_through_the_link_with_latency_and_loss():
    run = sim.run(fleet())
    for f in run.result["followers"]:
        assert f["converged"] and f["separation_error_rms_last_quarter_m"] < 0.005
        link = f["radio"]
        assert 0.8 * 1200 < link["leader_states_received"] < 0.95 * 1200       # 20 Hz for 60 s, 10 % lost
        assert link["decoder"]["radio"]["lost"] > 0
    # without a [gcs] link the telemetry shares the modem (as on the robot); nobody follows f1,
    # so it sends telemetry only (~0.4 kB/s), the leader its state at 20 Hz too (~2.1 kB/s more)
    sent = {name: r["bytes_sent"]["radio"] / 60.0 for name, r in run.radio["robots"].items()}
    assert 300 < sent["f1"] < 500 and sent["leader"] > sent["f1"] + 1800


def test_link_budget_of_a_leader_and_three_followers_is_under_half_the_modem():
    base = open_transport("udpin:127.0.0.1:0")                                 # the base station
    try:
        run = sim.run(fleet(3, duration_s=30.0, signing=True, gcs_url=f"udpout:127.0.0.1:{base.local_port}"))
        heard = base.read()
    finally:
        base.close()
    radio = run.result["radio"]
    assert radio["modem_fraction"] < 0.5, radio
    assert radio["fleet_bytes_per_s"] > 3000                                   # measured, and not empty
    frames = MavCodec(255, key=sim.fleet_key(run.scenario))
    frames.set_time(sim.SIM_EPOCH_UNIX_US)
    kinds = {m.get_type() for m in frames.feed(heard)}
    assert {"HEARTBEAT", "SYS_STATUS", "GLOBAL_POSITION_INT", "NAMED_VALUE_FLOAT", "DEBUG_VECT"} <= kinds


def spoofer(start_s=20.0, offset_m=15.0):
    """Unsigned FOLLOW_TARGETs claiming to be the leader, 15 m north of where it is."""
    codec = MavCodec(1)

    def inject(t_us, network):
        if t_us < start_s * 1e6 or t_us % 100_000:       # 10 Hz
            return
        w = 5.0 / 60.0
        th = w * t_us * 1e-6
        fake = LeaderState(t_us + 10_000, 60 * math.sin(th), 60 * (1 - math.cos(th)) + offset_m, th, 5.0, 0.013, w)
        network.inject(codec.encode(leader_msgs.follow_target(fake, robot.ORIGIN, 0.395)))
    return inject


def test_with_signing_a_spoofed_leader_is_rejected_and_the_formation_holds():
    signed = sim.run(fleet(1, duration_s=40.0, signing=True, latency_s=0.0, loss=0.0), inject=spoofer())
    f1 = signed.result["followers"][0]
    assert f1["separation_error_rms_last_quarter_m"] < 0.005
    assert f1["radio"]["decoder"]["radio"]["unsigned_rejected"] == 10 * 20
    open_link = sim.run(fleet(1, duration_s=40.0, signing=False, latency_s=0.0, loss=0.0), inject=spoofer())
    assert open_link.result["followers"][0]["separation_error_rms_last_quarter_m"] > 1.0   # the same spoof, unsigned: driven off


def test_a_statustext_is_ascii_cut_to_50_characters():
    from firmware_py.onboard.link.telemetry import statustext
    got = MavCodec(2).feed(MavCodec(1).encode(statustext("GPS lost: 3° off " + "x" * 60)))[0]
    assert got.text == ("GPS lost: 3? off " + "x" * 60)[:50]
