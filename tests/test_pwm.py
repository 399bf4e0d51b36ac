"""PWM motor controller: Maestro, SSC-32 and MNAV 'SS' codecs on byte fixtures laid out from the
documented formats, round trips, resync and split frames, properties; the actuator map and its
output shell; the Maestro emulator in-process and through a real pseudo-terminal."""

import math
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.drivers.pwm import PwmRangeError, ServoCodec
from firmware_py.drivers.pwm import maestro as m
from firmware_py.drivers.pwm import mnav_ss, ssc32
from firmware_py.drivers.pwm.actuator import ActuatorMap, ActuatorOutput, CalibrationError, ChannelCalibration, OutputClosedError
from firmware_py.drivers.transport import open_transport, register_sim, unregister_sim
from firmware_py.kernel.messages import DriveCommand, PulseTargets
from firmware_py.hil.world.emulators.maestro import MaestroChannelSettings, MaestroEmulator


def encode_movement_reply(moving: bool) -> bytes:
    """What the board answers to ``Q`` (the board's side)."""
    return b"+" if moving else b"."


ROOT = Path(__file__).resolve().parents[1]
VEHICLE = VehicleModel()
DRIVE = ChannelCalibration(channel=0, centre_us=1500.0, min_us=1000.0, max_us=2000.0)
STEER = ChannelCalibration(channel=1, centre_us=1520.0, min_us=1100.0, max_us=1900.0, direction=-1)


def make_map(drive: ChannelCalibration = DRIVE, steer: ChannelCalibration = STEER) -> ActuatorMap:
    return ActuatorMap.for_vehicle(VEHICLE, drive, steer)


def feed_split(decoder_factory, data: bytes, cut: int):
    dec = decoder_factory()
    out = dec.feed(data[:cut], 7) + dec.feed(data[cut:], 7)
    return out, dec.counters


def feed_whole(decoder_factory, data: bytes):
    dec = decoder_factory()
    return dec.feed(data, 7), dec.counters


# --- Maestro: fixtures from the guide's byte layouts ---------------------------------------


def test_maestro_set_target_fixtures_compact_and_pololu():
    # 1500 us = 6000 quarter-us = 0b0101110_1110000: low 7 bits 0x70, high 7 bits 0x2E
    assert m.MaestroCodec().set_target(2, 1500.0) == bytes([0x84, 0x02, 0x70, 0x2E])
    assert m.MaestroCodec(protocol="pololu").set_target(2, 1500.0) == bytes([0xAA, 12, 0x04, 0x02, 0x70, 0x2E])
    assert m.MaestroCodec(protocol="pololu", device_number=5).set_target(0, 1500.0) == \
        bytes([0xAA, 5, 0x04, 0x00, 0x70, 0x2E])
    targets = PulseTargets(0, ((0, 1000.0), (1, 2000.0)))
    assert m.MaestroCodec().encode_targets(targets) == bytes([0x84, 0, 0x20, 0x1F, 0x84, 1, 0x40, 0x3E])
    assert m.MaestroCodec().off(3) == bytes([0x84, 3, 0, 0])


def test_maestro_other_command_fixtures():
    codec = m.MaestroCodec()
    assert codec.set_speed(5, 140) == bytes([0x87, 0x05, 0x0C, 0x01])        # the guide's example
    assert codec.set_acceleration(1, 255) == bytes([0x89, 0x01, 0x7F, 0x01])
    assert codec.get_position(4) == bytes([0x90, 0x04])
    assert codec.get_errors() == bytes([0xA1])
    assert codec.get_moving_state() == bytes([0x93])
    assert codec.go_home() == bytes([0xA2])
    pololu = m.MaestroCodec(protocol="pololu")
    assert pololu.set_speed(5, 140) == bytes([0xAA, 12, 0x07, 0x05, 0x0C, 0x01])
    assert pololu.set_acceleration(1, 3) == bytes([0xAA, 12, 0x09, 0x01, 0x03, 0x00])
    assert pololu.get_position(4) == bytes([0xAA, 12, 0x10, 0x04])
    assert pololu.get_errors() == bytes([0xAA, 12, 0x21])
    # the guide's Set Multiple Targets example: channel 3 off, channel 4 at 6000
    assert m.encode_set_multiple_targets(3, [0, 6000]) == bytes([0x9F, 0x02, 0x03, 0x00, 0x00, 0x70, 0x2E])
    grouped = m.MaestroCodec(multiple_targets=True).encode_targets(PulseTargets(0, ((4, 1500.0), (3, 1000.0),
                                                                                    (7, 1500.0))))
    assert grouped == bytes([0x9F, 2, 3, 0x20, 0x1F, 0x70, 0x2E, 0x84, 7, 0x70, 0x2E])
    assert m.encode_mini_ssc(1, 127) == bytes([0xFF, 1, 127])
    # replies: two bytes little-endian
    assert m.encode_position_reply(6000) == bytes([0x70, 0x17])
    assert m.encode_errors_reply(m.ERROR_SERIAL_PROTOCOL) == bytes([0x10, 0x00])
    assert m.encode_moving_state_reply(True) == b"\x01"


def test_maestro_refuses_targets_and_channels_it_cannot_take():
    codec = m.MaestroCodec()
    for bad in (991.75, 2000.25, math.nan, math.inf, -1500.0):
        with pytest.raises(PwmRangeError):
            codec.set_target(0, bad)
    with pytest.raises(ValueError):                  # the typed error is a ValueError
        codec.encode_targets(PulseTargets(0, ((0, 2500.0),)))
    with pytest.raises(PwmRangeError):
        codec.encode_targets(PulseTargets(0, ((24, 1500.0),)))
    with pytest.raises(PwmRangeError):
        codec.encode_targets(PulseTargets(0, ((1, 1500.0), (1, 1600.0))))
    with pytest.raises(PwmRangeError):
        m.MaestroCodec(channel_count=6).get_position(6)
    assert m.MaestroCodec(min_us=500.0, max_us=2500.0).set_target(0, 2500.0) == bytes([0x84, 0, 0x10, 0x4E])
    with pytest.raises(PwmRangeError):
        m.MaestroCodec(min_us=10.0)
    with pytest.raises(PwmRangeError):
        m.MaestroCodec(protocol="binary")
    for encode, value in ((m.encode_set_target, 0x4000), (m.encode_set_speed, -1), (m.encode_set_acceleration, 256)):
        with pytest.raises(PwmRangeError):
            encode(0, value)
    with pytest.raises(PwmRangeError):
        m.encode_set_target(0, 6000, device=128)
    with pytest.raises(PwmRangeError):
        m.encode_mini_ssc(0, 255)


def every_maestro_command(t_us: int = 7, device: int | None = None) -> list:
    cmds = [m.SetTarget(t_us, 0, 6000, device), m.SetTarget(t_us, 23, 0, device),
            m.SetMultipleTargets(t_us, 3, (0, 6000, 16383), device), m.SetSpeed(t_us, 5, 140, device),
            m.SetAcceleration(t_us, 1, 255, device), m.GetPosition(t_us, 4, device),
            m.GetMovingState(t_us, device), m.GetErrors(t_us, device), m.GoHome(t_us, device)]
    return cmds


maestro_commands = st.one_of(
    st.builds(m.SetTarget, st.just(7), st.integers(0, 127), st.integers(0, 0x3FFF)),
    st.builds(m.SetMultipleTargets, st.just(7), st.integers(0, 100),
              st.lists(st.integers(0, 0x3FFF), min_size=1, max_size=27).map(tuple)),
    st.builds(m.SetSpeed, st.just(7), st.integers(0, 127), st.integers(0, 0x3FFF)),
    st.builds(m.SetAcceleration, st.just(7), st.integers(0, 127), st.integers(0, 255)),
    st.builds(m.GetPosition, st.just(7), st.integers(0, 127)),
    st.builds(m.GetMovingState, st.just(7)), st.builds(m.GetErrors, st.just(7)), st.builds(m.GoHome, st.just(7)),
)


@st.composite
def maestro_command_any_protocol(draw):
    cmd = draw(maestro_commands)
    device = draw(st.one_of(st.none(), st.integers(0, 127)))
    return type(cmd)(*[getattr(cmd, f) for f in cmd.__slots__][:-1], device)


@pytest.mark.parametrize("device", [None, 12, 0, 127])
def test_maestro_round_trip_of_every_command_type(device):
    cmds = every_maestro_command(device=device)
    data = b"".join(m.encode_command(c) for c in cmds)
    dec = m.MaestroCommandDecoder()
    assert dec.feed(data, 7) == cmds
    assert dec.counters.frames == len(cmds) and dec.counters.resyncs == 0 and dec.counters.garbage_bytes == 0
    mini = m.MiniSscSetTarget(7, 200, 254)                 # data bytes with bit 7 set
    assert m.MaestroCommandDecoder(mini_ssc=True).feed(m.encode_command(mini), 7) == [mini]


@given(st.lists(maestro_command_any_protocol(), min_size=1, max_size=8))
@settings(max_examples=200, deadline=None)
def test_maestro_round_trip_property(cmds):
    data = b"".join(m.encode_command(c) for c in cmds)
    assert m.MaestroCommandDecoder().feed(data, 7) == cmds


def test_maestro_decoder_resynchronises_after_garbage():
    good = m.MaestroCodec().set_target(1, 1500.0)
    cases = [
        bytes([0x01, 0x70, 0x2E]) + good,                   # stray data bytes
        bytes([0x85, 0x8A, 0xA4]) + good,                   # unknown / unsupported command bytes
        bytes([0x84, 0x01, 0x70]) + good,                   # a command cut short by the next one
        bytes([0xAA, 12]) + good,                           # a Pololu header cut short
        bytes([0x9F, 0x03, 0x00, 0x10]) + good,             # Set Multiple Targets cut short
        bytes([0xFF, 0x00, 0x10]) + good,                   # Mini SSC when it is not accepted
    ]
    for data in cases:
        dec = m.MaestroCommandDecoder()
        assert dec.feed(data, 7) == [m.SetTarget(7, 1, 6000)], data.hex()
        assert dec.counters.resyncs == 1 and dec.counters.garbage_bytes == len(data) - len(good)
    dec = m.MaestroCommandDecoder()
    assert dec.feed(bytes([0xAA]) + good, 7) == [m.SetTarget(7, 1, 6000)]      # baud-rate indication
    assert dec.baud_indications == 1 and dec.counters.resyncs == 0
    dec = m.MaestroCommandDecoder()
    bad = dec.feed(bytes([0x89, 0, 0x00, 0x02, 0x9F, 0x00, 0x03]) + good, 7)   # accel 256; zero targets
    assert bad == [m.SetTarget(7, 1, 6000)] and dec.counters.malformed == 2


def test_maestro_decoder_split_at_every_point():
    data = b"\x05" + b"".join(m.encode_command(c) for c in every_maestro_command()) + \
        b"".join(m.encode_command(c) for c in every_maestro_command(device=12)) + b"\xaa\x84\x10\x20\x01"
    whole, counters = feed_whole(m.MaestroCommandDecoder, data)
    assert len(whole) == 2 * len(every_maestro_command()) + 1
    for cut in range(len(data) + 1):
        out, c = feed_split(m.MaestroCommandDecoder, data, cut)
        assert out == whole and c == counters, cut


def chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({min(c, len(data)) for c in cuts})
    out, prev = [], 0
    for p in points + [len(data)]:
        out.append(data[prev:p])
        prev = p
    return out


DECODERS = {
    "maestro": m.MaestroCommandDecoder,
    "maestro-mini-ssc": lambda: m.MaestroCommandDecoder(mini_ssc=True),
    "maestro-replies": lambda: _questioned_reply_decoder(),
    "ssc32": ssc32.Ssc32CommandDecoder,
    "ssc32-replies": ssc32.Ssc32ReplyDecoder,
    "mnav-ss": mnav_ss.SsDecoder,
}


def _questioned_reply_decoder() -> m.MaestroReplyDecoder:
    dec = m.MaestroReplyDecoder()
    for i in range(3):
        dec.expect_position(i, 0)
        dec.expect_moving_state(0)
        dec.expect_errors(0)
    return dec


@pytest.mark.parametrize("name", sorted(DECODERS))
@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(0, 600), max_size=12))
@settings(max_examples=150, deadline=None)
def test_no_exception_escapes_any_decoder_and_splits_do_not_matter(name, data, cuts):
    whole, counters = feed_whole(DECODERS[name], data)
    dec = DECODERS[name]()
    pieces = [msg for piece in chunks(data, cuts) for msg in dec.feed(piece, 7)]
    assert pieces == whole and dec.counters == counters
    assert counters.bytes_in == len(data)


@given(garbage=st.binary(max_size=200), cmd=maestro_command_any_protocol())
@settings(max_examples=200, deadline=None)
def test_maestro_decoder_is_back_in_sync_after_any_garbage(garbage, cmd):
    out = m.MaestroCommandDecoder().feed(garbage + m.encode_command(cmd), 7)
    assert out and out[-1] == cmd


def test_maestro_reply_decoder():
    dec = m.MaestroReplyDecoder(timeout_us=50_000)
    dec.expect_position(3, 1000)
    dec.expect_errors(1000)
    dec.expect_moving_state(1000)
    assert dec.feed(bytes([0x70]), 2000) == []
    assert dec.feed(bytes([0x17, 0x10, 0x01, 0x01]), 3000) == [
        m.PositionReply(3000, 3, 6000), m.ErrorsReply(3000, 0x0110), m.MovingStateReply(3000, True)]
    assert m.PositionReply(0, 3, 6000).position_us == 1500.0
    assert dec.feed(b"\x55", 4000) == [] and dec.counters.garbage_bytes == 1    # nothing was asked
    assert dec.feed(b"\x56", 4001) == [] and dec.counters.resyncs == 1          # the same run of garbage
    dec.expect_position(0, 10_000)
    dec.feed(b"\x70", 20_000)                                                     # half an answer, then silence
    assert dec.feed(b"\x17", 70_001) == [] and dec.timeouts == 1 and dec.pending == 0
    dec.expect_moving_state(0)
    assert dec.feed(b"\x07", 1) == [] and dec.counters.malformed == 1


# --- SSC-32 ---------------------------------------------------------------------------------


def test_ssc32_fixtures_and_group_move():
    codec = ssc32.Ssc32Codec()
    assert codec.encode_targets(PulseTargets(0, ((0, 1500.0),))) == b"#0P1500\r"
    group = ssc32.Ssc32Codec(speed_us_per_s=750, time_ms=1000).encode_targets(
        PulseTargets(0, ((5, 1600.4), (12, 1000.0))))
    assert group == b"#5P1600S750#12P1000S750T1000\r"
    assert codec.query_movement() == b"Q\r"
    assert encode_movement_reply(False) == b"." and encode_movement_reply(True) == b"+"
    replies = ssc32.Ssc32ReplyDecoder()
    assert replies.feed(b".x+", 9) == [ssc32.MovementStatus(9, False), ssc32.MovementStatus(9, True)]
    assert replies.counters.garbage_bytes == 1
    for bad in (PulseTargets(0, ((0, 499.0),)), PulseTargets(0, ((32, 1500.0),)), PulseTargets(0, ((0, math.nan),)),
                PulseTargets(0, ((1, 1500.0), (1, 1500.0)))):
        with pytest.raises(PwmRangeError):
            codec.encode_targets(bad)
    with pytest.raises(PwmRangeError):
        ssc32.Ssc32Codec(time_ms=70000)


def test_ssc32_round_trip_resync_and_split():
    cmds = [ssc32.Ssc32GroupMove(7, (ssc32.Ssc32Move(0, 1500), ssc32.Ssc32Move(31, 2500, 100)), 1000),
            ssc32.Ssc32QueryMovement(7), ssc32.Ssc32GroupMove(7, (ssc32.Ssc32Move(3, 500),), None)]
    data = b"".join(ssc32.encode_command(c) for c in cmds)
    assert ssc32.Ssc32CommandDecoder().feed(data, 7) == cmds
    assert ssc32.Ssc32CommandDecoder().feed(b"#1 P1500 T20\r\n", 7) == \
        [ssc32.Ssc32GroupMove(7, (ssc32.Ssc32Move(1, 1500),), 20)]
    dec = ssc32.Ssc32CommandDecoder()
    noisy = b"\x00\xffzz" + ssc32.encode_command(cmds[0]) + b"#99P1500\r" + b"x" * 300 + b"\r" + data
    assert dec.feed(noisy, 7) == [cmds[0]] + cmds
    assert dec.counters.malformed == 1 and dec.counters.resyncs == 2
    for cut in range(len(noisy) + 1):
        assert feed_split(ssc32.Ssc32CommandDecoder, noisy, cut) == feed_whole(ssc32.Ssc32CommandDecoder, noisy)
    # garbage that looks like the start of a move does not hide the move after it
    assert ssc32.Ssc32CommandDecoder().feed(b"#1P1" + ssc32.encode_command(cmds[2]), 7) == [cmds[2]]


@given(garbage=st.binary(max_size=300))
@settings(max_examples=200, deadline=None)
def test_ssc32_and_ss_decoders_are_back_in_sync_after_any_garbage(garbage):
    move = ssc32.Ssc32GroupMove(7, (ssc32.Ssc32Move(0, 1500),), 100)
    assert ssc32.Ssc32CommandDecoder().feed(garbage + ssc32.encode_command(move) * 2, 7)[-1] == move
    pkt = mnav_ss.encode_counts(tuple(range(9)))
    assert mnav_ss.SsDecoder().feed(garbage + pkt * 2, 7)[-1] == mnav_ss.SsPacket(7, tuple(range(9)))


# --- MNAV 'SS' servo packet --------------------------------------------------------------------


def hand_ss(values: tuple[int, ...]) -> bytes:
    """The packet laid out from protocols.md, not with the codec."""
    body = b"".join(struct.pack(">H", v) for v in values)
    return b"\x55\x55\x53\x53" + body + struct.pack(">H", (0xA6 + sum(body)) & 0xFFFF)


def test_ss_packet_layout_and_checksum():
    pkt = mnav_ss.SsCodec().encode_targets(PulseTargets(0, ((0, 1500.0), (1, 2000.0), (2, 1000.0))))
    values = (32768, 65535, 1) + (32768,) * 6
    assert pkt == hand_ss(values) and len(pkt) == mnav_ss.PACKET_LENGTH == 24
    assert pkt[22:24] == ((0xA6 + sum(pkt[4:22])) & 0xFFFF).to_bytes(2, "big")
    neutral = mnav_ss.encode_counts((32768,) * 9)
    assert neutral[-2:] == bytes([0x05, 0x26])             # 0xA6 + 9 * 0x80 = 0x0526
    assert mnav_ss.decode_packet(pkt) == pytest.approx((1500.0, 2000.0, 1000.0) + (1500.0,) * 6)
    assert mnav_ss.decode_packet(pkt[:-1] + bytes([pkt[-1] ^ 1])) is None
    scale = mnav_ss.SsScale(neutral_us=1520.0, counts_per_us=40.0)
    assert mnav_ss.SsCodec(scale).encode_targets(PulseTargets(0, ((0, 1530.0),)))[4:6] == (32768 + 400).to_bytes(2, "big")
    for bad in (PulseTargets(0, ((0, 999.0),)), PulseTargets(0, ((0, 2001.0),)), PulseTargets(0, ((9, 1500.0),))):
        with pytest.raises(PwmRangeError):
            mnav_ss.SsCodec().encode_targets(bad)


def test_ss_decoder_round_trip_resync_checksum_and_split():
    a, b = hand_ss((1, 2, 3, 4, 5, 6, 7, 8, 9)), hand_ss((65535,) * 9)
    broken = bytearray(a)
    broken[10] ^= 0x40
    data = b"\x55\x55\x53" + b"\x00garbage" + bytes(broken) + a + b"\x55" + b + b"\x55\x55\x53\x46\x01\x00\x03\x00\x53\x00\xf0"
    dec = mnav_ss.SsDecoder()
    out = dec.feed(data, 7)
    assert out == [mnav_ss.SsPacket(7, (1, 2, 3, 4, 5, 6, 7, 8, 9)), mnav_ss.SsPacket(7, (65535,) * 9)]
    assert dec.counters.checksum_errors == 1 and dec.counters.frames == 2 and dec.counters.resyncs == 3
    for cut in range(len(data) + 1):
        assert feed_split(mnav_ss.SsDecoder, data, cut) == feed_whole(mnav_ss.SsDecoder, data)
    codec = mnav_ss.SsCodec()
    targets = codec.targets(out[1])
    assert targets.pulses_us[0][1] == pytest.approx(2000.0) and len(targets.pulses_us) == 9


def test_every_board_codec_is_a_servo_codec():
    for codec in (m.MaestroCodec(), m.MaestroCodec(protocol="pololu"), ssc32.Ssc32Codec(), mnav_ss.SsCodec()):
        assert isinstance(codec, ServoCodec)
        assert codec.encode_targets(PulseTargets(0, ((1, 1500.0),)))


# --- actuator map -------------------------------------------------------------------------------


def pulses(targets: PulseTargets) -> tuple[float, float]:
    widths = dict(targets.pulses_us)
    return widths[0], widths[1]


def test_map_centre_end_points_and_direction():
    amap = make_map()
    assert pulses(amap.to_pulses(DriveCommand(0, 0.0, 0.0))) == (1500.0, 1520.0)
    amap.reset()
    assert pulses(amap.to_pulses(DriveCommand(0, 100.0, 0.6))) == (2000.0, 1100.0)     # steer direction -1
    amap.reset()
    assert pulses(amap.to_pulses(DriveCommand(0, -100.0, -0.6))) == (1000.0, 1900.0)
    amap.reset()
    # asymmetric end points: half the command goes half way to each end point
    assert pulses(amap.to_pulses(DriveCommand(0, 50.0, 0.3))) == (1750.0, pytest.approx(1310.0))
    amap.reset()
    assert pulses(amap.to_pulses(DriveCommand(0, -50.0, -0.3))) == (1250.0, pytest.approx(1710.0))
    assert amap.counters.clipped == 0 and amap.counters.commands == 5


def test_map_hard_limits_and_clipping():
    amap = make_map()
    for tau, steer in ((1e9, 1e9), (-1e9, -1e9), (101.0, -0.61)):
        amap.reset()
        p = pulses(amap.to_pulses(DriveCommand(0, tau, steer)))
        assert 1000.0 <= p[0] <= 2000.0 and 1100.0 <= p[1] <= 1900.0
        assert p[0] in (1000.0, 2000.0) and p[1] in (1100.0, 1900.0)
    assert amap.counters.clipped == 3


def test_map_dead_band_is_jumped_over_and_modelled_in_the_inverse():
    esc = ChannelCalibration(0, 1500.0, 1000.0, 2000.0, dead_band_us=40.0)
    amap = make_map(drive=esc)
    assert pulses(amap.to_pulses(DriveCommand(0, 0.0, 0.0)))[0] == 1500.0
    small = pulses(amap.to_pulses(DriveCommand(0, 1.0, 0.0)))[0]               # 1 % of the torque limit
    assert small == pytest.approx(1540.0 + 0.01 * 460.0)
    assert pulses(amap.to_pulses(DriveCommand(0, -100.0, 0.0)))[0] == 1000.0
    assert esc.normalised(1539.0) == 0.0 and esc.normalised(1461.0) == 0.0
    assert amap.to_command(PulseTargets(0, ((0, small), (1, 1520.0)))).tau_drive_n_m == pytest.approx(1.0)


@given(tau=st.floats(-100, 100), steer=st.floats(-0.6, 0.6), band=st.floats(0, 100))
@settings(max_examples=200, deadline=None)
def test_map_inverse_recovers_the_command(tau, steer, band):
    amap = make_map(drive=ChannelCalibration(0, 1480.0, 1000.0, 2000.0, dead_band_us=band))
    back = amap.to_command(amap.to_pulses(DriveCommand(5, tau, steer)))
    assert back.t_us == 5
    assert back.tau_drive_n_m == pytest.approx(tau, abs=1e-9) and back.steer_cmd_rad == pytest.approx(steer, abs=1e-12)


def test_map_rate_limits_use_the_commands_time():
    esc = ChannelCalibration(0, 1500.0, 1000.0, 2000.0, rate_limit_us_per_s=1000.0)
    servo = ChannelCalibration(1, 1500.0, 1000.0, 2000.0, rate_limit_us_per_s=5000.0)
    amap = make_map(esc, servo)
    assert pulses(amap.to_pulses(DriveCommand(1_000_000, 0.0, 0.0))) == (1500.0, 1500.0)   # first: no limit
    assert pulses(amap.to_pulses(DriveCommand(1_020_000, 100.0, 0.6))) == pytest.approx((1520.0, 1600.0))
    assert pulses(amap.to_pulses(DriveCommand(1_040_000, 100.0, 0.6))) == pytest.approx((1540.0, 1700.0))
    assert pulses(amap.to_pulses(DriveCommand(1_030_000, -100.0, 0.0))) == pytest.approx((1540.0, 1700.0))
    assert amap.counters.time_reversals == 1
    assert pulses(amap.to_pulses(DriveCommand(2_040_000, 0.0, 0.0))) == pytest.approx((1500.0, 1500.0))
    assert amap.counters.rate_limited == 2


def test_map_non_finite_command_gives_neutral_and_is_counted():
    amap = make_map(drive=ChannelCalibration(0, 1500.0, 1000.0, 2000.0, rate_limit_us_per_s=10.0))
    amap.to_pulses(DriveCommand(0, 100.0, 0.6))
    for bad in (DriveCommand(20_000, math.nan, 0.1), DriveCommand(40_000, 1.0, math.inf),
                DriveCommand(60_000, -math.inf, math.nan)):
        assert pulses(amap.to_pulses(bad)) == (1500.0, 1520.0)
    assert amap.counters.non_finite == 3
    # the rate limiter continues from neutral
    assert pulses(amap.to_pulses(DriveCommand(160_000, 100.0, 0.0)))[0] == pytest.approx(1501.0)


def test_calibrations_are_validated():
    for kwargs in (dict(centre_us=900.0), dict(direction=0), dict(dead_band_us=500.0), dict(dead_band_us=-1.0),
                   dict(rate_limit_us_per_s=0.0), dict(min_us=math.nan), dict(channel=-1)):
        args = dict(channel=0, centre_us=1500.0, min_us=1000.0, max_us=2000.0) | kwargs
        with pytest.raises(CalibrationError):
            ChannelCalibration(**args)
    with pytest.raises(CalibrationError):
        make_map(steer=ChannelCalibration(0, 1500.0, 1000.0, 2000.0))
    with pytest.raises(ValueError):
        ActuatorMap(DRIVE, STEER, 0.0, 0.6)


# --- the output shell, on a real transport to the emulator ------------------------------------------


@pytest.fixture
def sim_maestro():
    emulator = MaestroEmulator(make_map(), channel_count=6, settings={0: MaestroChannelSettings(min_us=1000.0)})
    register_sim("test-pwm-maestro", emulator)
    yield emulator, open_transport("sim://test-pwm-maestro")
    unregister_sim("test-pwm-maestro")


def test_output_sends_commands_and_neutral_on_stop_and_close(sim_maestro):
    emulator, transport = sim_maestro
    out = ActuatorOutput(transport, m.MaestroCodec(channel_count=6), make_map())
    assert out.send(DriveCommand(1000, 50.0, 0.3))
    assert (emulator.target_qus(0), emulator.target_qus(1)) == (7000, 5240)
    assert emulator.plant_inputs(1000) == DriveCommand(1000, pytest.approx(50.0), pytest.approx(0.3))
    assert out.stop()
    assert (emulator.target_qus(0), emulator.target_qus(1)) == (6000, 6080)
    out.send(DriveCommand(2000, -20.0, -0.1))
    out.close()
    assert (emulator.target_qus(0), emulator.target_qus(1)) == (6000, 6080)
    assert out.closed and out.counters.neutral_sent == 2 and out.counters.commands_sent == 2
    out.close()                                         # idempotent
    with pytest.raises(OutputClosedError):
        out.send(DriveCommand(3000, 1.0, 0.0))


def test_output_sends_neutral_when_an_exception_leaves_the_with_block(sim_maestro):
    emulator, transport = sim_maestro
    with pytest.raises(ZeroDivisionError):
        with ActuatorOutput(transport, m.MaestroCodec(), make_map()) as out:
            out.send(DriveCommand(1000, 100.0, 0.6))
            assert emulator.target_qus(0) == 8000
            _ = 1 / 0
    assert (emulator.target_qus(0), emulator.target_qus(1)) == (6000, 6080)
    assert out.closed


def test_output_counts_write_failures_and_checks_the_codec_range():
    transport = open_transport("serial:///nonexistent/pwm-port?reconnect_s=100")
    out = ActuatorOutput(transport, m.MaestroCodec(), make_map())
    assert not out.send(DriveCommand(0, 1.0, 0.0))
    assert not out.stop()
    assert out.counters.write_failures == 2
    out.close()
    wide = make_map(drive=ChannelCalibration(0, 1500.0, 900.0, 2100.0))
    with pytest.raises(CalibrationError):
        ActuatorOutput(open_transport("replay:///dev/null"), m.MaestroCodec(), wide)
    ActuatorOutput(open_transport("replay:///dev/null"), m.MaestroCodec(min_us=900.0, max_us=2100.0), wide).close()


def test_output_sends_neutral_at_interpreter_exit():
    """A process that never closes its output still leaves the actuators at neutral."""
    pty = open_transport("pty://")
    script = (
        "import sys\n"
        "from firmware_py.drivers.pwm.actuator import ActuatorMap, ActuatorOutput, ChannelCalibration\n"
        "from firmware_py.drivers.pwm.maestro import MaestroCodec\n"
        "from firmware_py.drivers.transport import open_transport\n"
        "from firmware_py.kernel.messages import DriveCommand\n"
        "amap = ActuatorMap(ChannelCalibration(0, 1500.0, 1000.0, 2000.0), "
        "ChannelCalibration(1, 1500.0, 1000.0, 2000.0), 100.0, 0.6)\n"
        "out = ActuatorOutput(open_transport(f'serial://{sys.argv[1]}?baud=115200'), MaestroCodec(), amap)\n"
        "out.send(DriveCommand(0, 100.0, 0.6))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    subprocess.run([sys.executable, "-c", script, pty.slave_path], check=True, env=env, timeout=60)
    got = m.MaestroCommandDecoder().feed(pty.read(), 0)
    pty.close()
    assert got == [m.SetTarget(0, 0, 8000), m.SetTarget(0, 1, 8000), m.SetTarget(0, 0, 6000), m.SetTarget(0, 1, 6000)]


# --- the Maestro emulator ---------------------------------------------------------------------------


def test_emulator_through_a_real_pseudo_terminal():
    device_side = open_transport("pty://")
    host = open_transport(f"serial://{device_side.slave_path}?baud=115200")
    emulator = MaestroEmulator(make_map())
    codec = m.MaestroCodec(protocol="pololu")
    replies = m.MaestroReplyDecoder(timeout_us=5_000_000)
    got: list = []

    def pump(until, t_us: int) -> None:
        deadline = time.monotonic() + 5.0
        while not until() and time.monotonic() < deadline:
            emulator.serve(device_side, t_us)
            got.extend(replies.feed(host.read(), t_us))
            time.sleep(0.002)
        assert until()

    with ActuatorOutput(host, codec, make_map()) as out:
        out.send(DriveCommand(20_000, 25.0, -0.15))
        pump(lambda: emulator.target_qus(0) != 0 and emulator.target_qus(1) != 0, 20_000)
        assert (emulator.target_qus(0), emulator.target_qus(1)) == (6500, 6460)   # 1625 us, 1615 us
        inputs = emulator.plant_inputs(20_000)
        assert inputs.tau_drive_n_m == pytest.approx(25.0) and inputs.steer_cmd_rad == pytest.approx(-0.15)
        assert host.write(codec.get_position(0) + codec.get_position(1) + codec.get_errors())
        replies.expect_position(0, 30_000)
        replies.expect_position(1, 30_000)
        replies.expect_errors(30_000)
        pump(lambda: len(got) == 3, 30_000)
        assert got == [m.PositionReply(30_000, 0, 6500), m.PositionReply(30_000, 1, 6460), m.ErrorsReply(30_000, 0)]
    pump(lambda: emulator.target_qus(0) == 6000, 40_000)                  # neutral when the block ends
    assert emulator.target_qus(1) == 6080
    assert emulator.plant_inputs(40_000) == DriveCommand(40_000, 0.0, 0.0)
    device_side.close()


def test_emulator_speed_limit_follows_the_guides_example():
    emulator = MaestroEmulator(make_map())
    codec = m.MaestroCodec()
    emulator.receive(codec.set_target(0, 1000.0) + codec.set_speed(0, 140), 0)
    emulator.receive(codec.set_target(0, 1350.0), 0)
    assert emulator.position_qus(0) == 4000 and emulator.target_qus(0) == 5400
    emulator.advance_to(50_000)
    assert emulator.position_qus(0) == 4000 + 5 * 140 and emulator.moving
    assert emulator.receive(codec.get_moving_state(), 50_000) == b"\x01"
    emulator.advance_to(99_999)
    assert emulator.position_qus(0) == 4000 + 9 * 140
    emulator.advance_to(100_000)                                          # 1000 -> 1350 us in 100 ms
    assert emulator.position_qus(0) == 5400 and not emulator.moving
    assert emulator.receive(codec.get_position(0) + codec.get_moving_state(), 100_000) == bytes([0x18, 0x15, 0x00])   # 5400 LE, not moving


def test_emulator_acceleration_ramps_up_and_arrives():
    emulator = MaestroEmulator(make_map())
    codec = m.MaestroCodec()
    emulator.receive(codec.set_target(1, 1000.0) + codec.set_acceleration(1, 8), 0)
    emulator.receive(codec.set_target(1, 2000.0), 0)
    steps, last = [], emulator.position_qus(1)
    t = 0
    while emulator.moving and t < 10_000_000:
        t += 10_000
        emulator.advance_to(t)
        steps.append(emulator.position_qus(1) - last)
        last = emulator.position_qus(1)
    assert emulator.position_qus(1) == 8000 and steps[0] == 1 and max(steps) > 10 * steps[0]
    assert steps[-1] < max(steps)                                         # slows down to arrive
    assert emulator.acceleration(1) == 8


def test_emulator_protocol_errors_send_channels_home_and_get_errors_clears():
    settings = {0: MaestroChannelSettings(home_us=1500.0), 1: MaestroChannelSettings(home_us=None)}
    emulator = MaestroEmulator(make_map(), settings=settings)
    codec = m.MaestroCodec()
    assert emulator.target_qus(0) == 6000 and emulator.target_qus(2) == 0
    emulator.receive(codec.encode_targets(PulseTargets(0, ((0, 1800.0), (1, 1800.0), (2, 1800.0)))), 0)
    emulator.receive(b"\x01" + codec.set_target(3, 1200.0), 0)          # garbage, then a good command
    assert [emulator.target_qus(ch) for ch in range(4)] == [6000, 7200, 0, 4800]
    assert emulator.receive(codec.get_errors(), 0) == bytes([0x10, 0x00])
    assert emulator.receive(codec.get_errors(), 0) == bytes([0x00, 0x00])
    emulator.receive(m.encode_set_target(12, 6000), 0)                  # no channel 12 on a Maestro 12
    assert emulator.error_bits == m.ERROR_SERIAL_PROTOCOL and emulator.protocol_errors == 2


def test_emulator_devices_clamping_mini_ssc_and_multiple_targets():
    emulator = MaestroEmulator(make_map(), channel_count=6, mini_ssc_offset=8)
    emulator.receive(m.encode_set_target(0, 6000, device=11), 0)        # another board on the chain
    assert emulator.target_qus(0) == 0
    emulator.receive(m.encode_set_target(0, 6000, device=12) + m.encode_set_target(1, 9000), 0)
    assert emulator.target_qus(0) == 6000 and emulator.target_qus(1) == 8000    # clamped to 2000 us
    emulator.receive(m.encode_mini_ssc(9, 254) + m.encode_mini_ssc(10, 127) + m.encode_mini_ssc(2, 0), 0)
    assert emulator.target_qus(1) == 7905 and emulator.target_qus(2) == 6000 and emulator.error_bits == 0
    emulator.receive(m.encode_go_home(), 0)
    assert emulator.target_qus(0) == 0 and not emulator.pulses().pulses_us
    emulator.receive(m.encode_set_multiple_targets(0, [6000, 6000]), 0)   # a Micro Maestro has no 0x9F
    assert emulator.error_bits == m.ERROR_SERIAL_PROTOCOL and emulator.target_qus(0) == 0
    mini = MaestroEmulator(make_map(), channel_count=12)
    mini.receive(m.MaestroCodec(multiple_targets=True).encode_targets(PulseTargets(0, ((0, 1200.0), (1, 1300.0)))), 0)
    assert (mini.target_qus(0), mini.target_qus(1)) == (4800, 5200) and mini.error_bits == 0
