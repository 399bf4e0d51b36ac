"""HEDS-5500 wheel encoder: x4 decoding, counter unwrapping, the evdev codec, the count
sources, and the M/T speed estimator driven through the HIL emulator."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.drivers.counters import CodecCounters
from firmware_py.drivers.encoder import evdev
from firmware_py.drivers.encoder.evdev import EvdevDecoder, InputEvent, encode_events, event_size, step_events
from firmware_py.drivers.encoder.quadrature import EncoderError, QuadratureDecoder
from firmware_py.drivers.encoder.sources import EvdevSource, SampledLinesSource, SysfsCounterSource
from firmware_py.drivers.transport import EvdevDeviceTransport
from firmware_py.drivers.encoder.speed import SpeedError, SpeedEstimator
from firmware_py.drivers.encoder.unwrap import Unwrapper, UnwrapError
from firmware_py.drivers.transport import open_transport, register_sim, unregister_sim
from firmware_py.kernel.clock import SimClock
from firmware_py.kernel.messages import WheelTicks
from firmware_py.hil.world.emulators.encoder import EvdevSimDevice, WheelEncoderEmulator


def decode_event(record: bytes) -> InputEvent:
    """One 24-byte record as an ``InputEvent`` (no plausibility check)."""
    if len(record) != evdev.event_size:
        raise evdev.EvdevError(f"an input event is {evdev.event_size} bytes, got {len(record)}")
    return InputEvent(*evdev._EVENT.unpack(record))


DPC_M = 2 * math.pi * 0.142875 / 2000          # distance per x4 count
GRAY = [(0, 0), (0, 1), (1, 1), (1, 0)]         # +1 per step, left to right


# --- quadrature ---------------------------------------------------------------------------

def feed_states(decoder, states, t0=0):
    for i, (a, b) in enumerate(states):
        decoder.feed(t0 + 10 * i, a, b)


def test_distance_per_count_is_the_documented_figure():
    assert SpeedEstimator().distance_per_count_m == pytest.approx(DPC_M)
    assert DPC_M == pytest.approx(0.4488e-3, abs=1e-7)


def test_gray_sequence_counts_up_forward_and_down_backward():
    dec = QuadratureDecoder()
    feed_states(dec, GRAY * 5 + [GRAY[0]])                    # five whole cycles
    assert (dec.count, dec.errors, dec.transitions, dec.quality) == (20, 0, 20, 1.0)
    dec2 = QuadratureDecoder()
    feed_states(dec2, list(reversed(GRAY)) * 3 + [GRAY[3]])
    assert dec2.count == -12 and dec2.errors == 0
    inverted = QuadratureDecoder(invert=True)
    feed_states(inverted, GRAY * 2 + [GRAY[0]])
    assert inverted.count == -8


def test_each_step_returns_its_delta_and_times_the_edge():
    dec = QuadratureDecoder()
    assert dec.feed(0, 0, 0) == 0 and dec.last_edge_t_us is None      # first sample: the start state
    assert dec.feed(100, 0, 0) == 0                                    # no change
    assert dec.feed(200, 0, 1) == 1 and dec.last_edge_t_us == 200
    assert dec.feed(300, 0, 0) == -1 and dec.last_edge_t_us == 300


def test_illegal_transition_is_counted_and_leaves_the_count():
    dec = QuadratureDecoder()
    feed_states(dec, [(0, 0), (0, 1), (1, 0), (1, 1), (0, 1), (0, 0)])
    # 00->01 +1; 01->10 illegal; 10->11 -1; 11->01 -1; 01->00 -1
    assert dec.errors == 1 and dec.transitions == 5
    assert dec.count == 1 - 3
    assert dec.quality == pytest.approx(1 - 1 / 5)
    assert QuadratureDecoder().quality == 1.0


def test_samples_out_of_time_order_are_refused():
    dec = QuadratureDecoder()
    dec.feed(1000, 0, 0)
    with pytest.raises(EncoderError):
        dec.feed(999, 0, 1)
    assert issubclass(EncoderError, ValueError)


@given(st.lists(st.sampled_from([-1, 0, 1]), max_size=300), st.integers(0, 3))
def test_any_legal_walk_decodes_to_its_sum(steps, start_phase):
    dec = QuadratureDecoder()
    phase = start_phase
    dec.feed(0, *GRAY[phase])
    for i, step in enumerate(steps, start=1):
        phase = (phase + step) % 4
        dec.feed(i, *GRAY[phase])
    assert dec.count == sum(steps) and dec.errors == 0


def test_emulated_glitches_are_counted_exactly():
    emu = WheelEncoderEmulator(lambda t: 0.05 * t, t_end_us=2_000_000, seed=3)
    lines = emu.lines(20_000, glitch_prob=2e-3)
    g = np.flatnonzero(lines.glitch)
    assert len(g) > 40
    # each glitch here is isolated and the wheel does not step next to it: exactly two illegal jumps
    assert np.all(np.diff(g) > 1) and g[0] > 0 and g[-1] < len(lines.t_us) - 1
    assert np.all(lines.count[g - 1] == lines.count[g + 1])
    dec = QuadratureDecoder()
    dec.feed_samples(lines.t_us, lines.a, lines.b)
    true_steps = int(np.count_nonzero(np.diff(lines.count)))
    assert dec.errors == 2 * len(g)
    assert dec.transitions == true_steps + 2 * len(g)
    assert dec.count == lines.count[-1] - lines.count[0]
    assert dec.quality == pytest.approx(1 - 2 * len(g) / (true_steps + 2 * len(g)))


def test_lines_sampled_too_slowly_show_as_errors():
    emu = WheelEncoderEmulator(lambda t: 5.0 * t, t_end_us=200_000)     # 11.1 kcount/s
    lines = emu.lines(5_000)                                           # 2.2 counts per sample
    dec = QuadratureDecoder()
    dec.feed_samples(lines.t_us, lines.a, lines.b)
    assert dec.errors > 0 and dec.quality < 0.9


# --- unwrapping ---------------------------------------------------------------------------

@pytest.mark.parametrize("bits", [24, 32])
def test_unwrap_across_the_wrap_in_both_directions(bits):
    top = (1 << bits) - 1
    up = Unwrapper(bits)
    assert [up.feed(r) for r in (top - 2, top, 1, 5)] == [-3, -1, 1, 5]       # up through the wrap
    assert [up.feed(r) for r in (top, top - 10, 3)] == [-1, -11, 3]          # down through it and up again
    # a counter that started high (two's complement: just below zero) and counts up through zero
    v = Unwrapper(bits)
    assert v.feed(top - 1000) == -1001
    assert v.feed(500) == 500                       # crossed 0 upwards by 1501 counts
    assert v.feed(top - 200) == -201                # and back down by 701


@pytest.mark.parametrize("bits", [24, 32])
def test_unwrap_rejects_out_of_range_readings(bits):
    u = Unwrapper(bits)
    u.feed(7)
    for bad in (-1, 1 << bits, 1 << 40):
        with pytest.raises(UnwrapError):
            u.feed(bad)
    assert u.feed(8) == 8                           # a rejected reading changes nothing
    assert issubclass(UnwrapError, ValueError)
    with pytest.raises(UnwrapError):
        Unwrapper(1)
    with pytest.raises(UnwrapError):
        Unwrapper()


@given(bits=st.sampled_from([24, 32]), start=st.integers(-(1 << 22), 1 << 22),
       steps=st.lists(st.integers(-(1 << 22), 1 << 22), max_size=60))
def test_unwrap_follows_any_walk_slower_than_half_the_range(bits, start, steps):
    u = Unwrapper(bits)
    true = start
    assert u.feed(true % (1 << bits)) == true
    for step in steps:
        true += step
        assert u.feed(true % (1 << bits)) == true


def test_unwrap_with_a_non_power_of_two_modulus():
    u = Unwrapper(modulus=24)
    assert [u.feed(r) for r in (22, 23, 0, 1, 0, 23)] == [-2, -1, 0, 1, 0, -1]


# --- evdev codec ----------------------------------------------------------------------------

def record(sec, usec, type_, code, value):
    """One struct input_event by its documented layout, not by the codec's format string."""
    return (sec.to_bytes(8, "little", signed=True) + usec.to_bytes(8, "little", signed=True)
            + type_.to_bytes(2, "little") + code.to_bytes(2, "little") + value.to_bytes(4, "little", signed=True))


FIXTURE = b"".join([
    record(12, 500_000, 2, 0, 1), record(12, 500_000, 0, 0, 0),     # +1 at 12.5 s
    record(12, 500_900, 2, 0, 1), record(12, 500_900, 0, 0, 0),     # +1
    record(12, 502_000, 2, 0, -1), record(12, 502_000, 0, 0, 0),    # -1
    record(13, 1, 2, 0, 3), record(13, 1, 0, 0, 0),                 # +3 in one report
])
FIXTURE_TICKS = [WheelTicks(12_500_000, 1, 0), WheelTicks(12_500_900, 2, 0),
                 WheelTicks(12_502_000, 1, 0), WheelTicks(13_000_001, 4, 0)]


def test_event_layout_is_24_bytes_little_endian():
    assert event_size == 24
    assert encode_events([InputEvent(12, 500_000, 2, 0, 1)]) == record(12, 500_000, 2, 0, 1)
    assert encode_events(step_events(12_500_000, -1)) == record(12, 500_000, 2, 0, -1) + record(12, 500_000, 0, 0, 0)
    assert decode_event(record(1, 2, 3, 0, -5)) == InputEvent(1, 2, 3, 0, -5)


def test_decoder_reads_the_fixture():
    dec = EvdevDecoder()
    assert dec.feed(FIXTURE, 20_000_000) == FIXTURE_TICKS
    assert dec.count == 4 and dec.last_edge_t_us == 13_000_001
    assert dec.counters == CodecCounters(bytes_in=len(FIXTURE), frames=8)


def test_decoder_gives_the_same_at_every_split_point():
    for cut in range(len(FIXTURE) + 1):
        dec = EvdevDecoder()
        ticks = dec.feed(FIXTURE[:cut], 0) + dec.feed(FIXTURE[cut:], 0)
        assert ticks == FIXTURE_TICKS, cut
    dec = EvdevDecoder()
    assert [t for i in range(len(FIXTURE)) for t in dec.feed(FIXTURE[i:i + 1], 0)] == FIXTURE_TICKS


def test_impossible_records_are_counted_and_skipped():
    bad = b"".join([
        record(1, 1_000_000, 2, 0, 1),      # tv_usec out of range
        record(-1, 0, 2, 0, 1),             # negative seconds
        record(1, 0, 1, 30, 1),             # EV_KEY: not from an encoder
        record(1, 0, 2, 1, 1),              # REL_Y: not our axis
        record(1, 0, 2, 0, 100_000),        # an impossible step
        record(1, 0, 0, 9, 0),              # unknown SYN code
    ])
    dec = EvdevDecoder()
    assert dec.feed(bad + FIXTURE, 0) == FIXTURE_TICKS
    assert dec.counters.malformed == 6 and dec.counters.frames == 8


def test_syn_dropped_discards_the_packet_and_counts_an_error():
    data = (record(1, 0, 2, 0, 1) + record(1, 0, 0, 0, 0)
            + record(1, 10, 2, 0, 1) + record(1, 20, 0, 3, 0)           # lost: SYN_DROPPED
            + record(1, 30, 2, 0, 1) + record(1, 30, 0, 0, 0)           # discarded up to this report
            + record(1, 40, 2, 0, 1) + record(1, 40, 0, 0, 0))
    dec = EvdevDecoder()
    ticks = dec.feed(data, 0)
    assert [(t.count, t.errors) for t in ticks] == [(1, 0), (1, 1), (2, 1)]
    assert dec.quality == pytest.approx(1 - 1 / 3)


def test_absolute_positions_with_rollover_are_unwrapped():
    steps = 2000                                               # rotary-encoder,steps = one revolution
    path = [(0, 0.0), (1_000_000, 0.3), (2_000_000, -0.2)]     # round the wrap and back past zero
    emu = WheelEncoderEmulator(path)
    dec = EvdevDecoder(abs_steps=steps)
    ticks = dec.feed(emu.evdev_bytes(-1, 2_000_000, mode="abs", abs_steps=steps), 0)
    assert dec.count == emu.count_at(2_000_000) and dec.counters.malformed == 0
    assert [t.count for t in ticks] == list(emu.edge_count)
    assert EvdevDecoder(abs_steps=24).feed(record(1, 0, 3, 0, 24) + record(1, 0, 0, 0, 0), 0) == []


@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=12), st.integers(-10**12, 10**12))
@settings(max_examples=300)
def test_no_exception_escapes_feed_on_any_bytes_and_splits(data, cuts, t_us):
    for dec in (EvdevDecoder(), EvdevDecoder(abs_steps=24, align_clock=True)):
        pieces = [data[a:b] for a, b in zip([0] + sorted(cuts), sorted(cuts) + [len(data)])]
        for piece in pieces:
            for tick in dec.feed(piece, t_us):
                assert isinstance(tick, WheelTicks)
        c = dec.counters
        assert c.bytes_in == len(data)
        assert c.frames + c.malformed == len(data) // event_size


@given(st.lists(st.tuples(st.integers(1, 5_000), st.integers(-3, 3).filter(bool)), min_size=1, max_size=80),
       st.lists(st.integers(0, 5_000), max_size=8))
def test_round_trip_encode_decode(gaps_and_steps, cuts):
    t, events, want = 1_700_000_000_000_000, [], []
    count = 0
    for gap, steps in gaps_and_steps:
        t += gap
        count += steps
        events += step_events(t, steps)
        want.append(WheelTicks(t, count, 0))
    data = encode_events(events)
    dec = EvdevDecoder()
    cuts = sorted(c % (len(data) + 1) for c in cuts)
    got = [tick for a, b in zip([0] + cuts, cuts + [len(data)]) for tick in dec.feed(data[a:b], 0)]
    assert got == want and dec.counters.malformed == 0


def test_clock_alignment_maps_realtime_stamps_onto_the_readers_clock():
    realtime_offset_us = 1_700_000_000_000_000
    emu = WheelEncoderEmulator(lambda t: 0.5 * t, t_end_us=1_000_000)
    dec = EvdevDecoder(align_clock=True)
    stamps = []
    for poll_us in range(20_000, 1_000_001, 20_000):
        data = emu.evdev_bytes(poll_us - 20_000, poll_us, clock_offset_us=realtime_offset_us)
        ticks = dec.feed(data, poll_us)
        assert all(t.t_us <= poll_us for t in ticks)            # never stamped after it arrived
        stamps += [t.t_us for t in ticks]
    truth = np.floor(emu.edge_t_us[emu.edge_t_us <= 1_000_000])
    error_us = np.asarray(stamps) - truth
    assert np.all(np.diff(stamps) >= 0)
    assert np.max(np.abs(error_us[len(error_us) // 2:])) <= 50     # after the first packets: edge time
    # a realtime step backwards (NTP) re-learns the offset instead of stamping an hour late
    back = encode_events(step_events(realtime_offset_us + 1_000_000 - 3_600_000_000, 1))
    tick, = dec.feed(back, 1_000_500)
    assert tick.t_us == 1_000_500


def test_encode_refuses_fields_outside_their_c_types():
    with pytest.raises(evdev.EvdevError):
        encode_events([InputEvent(0, 0, 70_000, 0, 0)])
    with pytest.raises(ValueError):
        encode_events([InputEvent(0, 0, 2, 0, 1 << 31)])


# --- sources --------------------------------------------------------------------------------

def test_sysfs_source_across_the_24_bit_wrap(tmp_path):
    path = tmp_path / "count"
    src = SysfsCounterSource(path, bits=24)
    top = (1 << 24) - 1
    readings = [top - 3, top - 1, 2, 40, top - 5, 10]
    want = [-4, -2, 2, 40, -6, 10]
    got = []
    for i, raw in enumerate(readings):
        path.write_text(f"{raw}\n")
        got.append(src.poll(i * 20_000).count)
    assert got == want and src.counters.frames == len(readings)


def test_sysfs_source_counts_and_skips_bad_reads(tmp_path):
    path = tmp_path / "count"
    src = SysfsCounterSource(path, bits=24)
    assert src.poll(0) is None and src.read_errors == 1                 # not there (yet)
    for content in ("", "garbage\n", "-5\n", f"{1 << 24}\n", "1e3\n", "\xff\n"):
        path.write_text(content, encoding="latin-1")
        assert src.poll(1) is None
    assert src.counters.malformed == 6
    path.write_text("16777215\n")
    assert src.poll(2) == WheelTicks(2, -1, 0)
    assert src.last_edge_t_us is None and src.quality == 1.0


def test_sysfs_source_follows_the_emulated_counter_through_the_wrap(tmp_path):
    path = tmp_path / "count"
    emu = WheelEncoderEmulator(lambda t: -1.0 * t, t_end_us=1_000_000)    # reverse: 2228 counts
    src = SysfsCounterSource(path, bits=24)
    preset = 1000                                                         # wraps below zero
    for t in range(0, 1_000_001, 20_000):
        emu.write_sysfs(path, t, bits=24, preset=preset)
        ticks = src.poll(t)
        assert ticks.count == emu.count_at(t) + preset
    assert ticks.count < 0


def test_evdev_source_over_a_replay_transport(tmp_path):
    path = tmp_path / "capture.bin"
    path.write_bytes(FIXTURE)
    src = EvdevSource(open_transport(f"replay://{path}?chunk=7"))
    seen = [src.poll(t).count for t in range(1, 40)]
    assert seen[-1] == 4 and src.last_edge_t_us == 13_000_001
    assert [t.count for t in src.ticks] == [] and src.counters.frames == 8


def test_evdev_device_transport_on_a_file_and_a_missing_node(tmp_path):
    node = tmp_path / "event0"
    transport = EvdevDeviceTransport(node)
    assert not transport.connected and transport.read() == b""
    node.write_bytes(FIXTURE)
    src = EvdevSource(transport, EvdevDecoder(align_clock=True))
    assert src.poll(5_000).count == 4 and transport.connected
    assert transport.monotonic_stamps is False           # a regular file refuses EVIOCSCLOCKID
    assert transport.write(b"x") is False
    transport.close()


def test_sampled_lines_source_counts_read_errors():
    levels = iter([(0, 0), OSError("dio gone"), (0, 1), (1, 1)])

    def read_lines():
        item = next(levels)
        if isinstance(item, Exception):
            raise item
        return item

    src = SampledLinesSource(read_lines)
    for t in range(4):
        src.sample(t * 20)
    assert src.read_errors == 1 and src.poll(100) == WheelTicks(100, 2, 0) and src.last_edge_t_us == 60


# --- speed ----------------------------------------------------------------------------------

RUN_END_US = 4_000_000
STOP_US = 3_000_000
TICK_US = 20_000                  # 50 Hz control


def drive(speed_mps, source, tmp_path, *, edge_offsets=(0, 0, 0, 0), **estimator_options):
    """Drive at ``speed_mps`` until 3 s then stand still until 4 s; the 50 Hz estimates
    through ``source`` as (t_us, estimate, truth)."""
    emu = WheelEncoderEmulator(lambda t: speed_mps * min(t, STOP_US * 1e-6), t_end_us=RUN_END_US,
                               edge_offsets_counts=edge_offsets, seed=3)
    est = SpeedEstimator(**estimator_options)
    ticks_times = range(TICK_US, RUN_END_US + 1, TICK_US)
    out = []
    if source in ("evdev", "evdev-realtime"):
        clock = SimClock()
        realtime = source == "evdev-realtime"
        options = {"irq_latency_us": 30.0, "clock_offset_us": 1_700_000_000_000_000 if realtime else 0}
        register_sim("encoder-test", EvdevSimDevice(emu, clock, **options))
        try:
            src = EvdevSource(open_transport("sim://encoder-test"), EvdevDecoder(align_clock=realtime))
            for t in ticks_times:
                clock.set_us(t)
                ticks = src.poll(t)
                out.append((t, est.update(t, ticks.count, src.last_edge_t_us, src.quality), emu.speed_mps(t - 1)))
        finally:
            unregister_sim("encoder-test")
    elif source == "lines":
        lines = emu.lines(50_000)
        src = SampledLinesSource()
        i = 0
        for t in ticks_times:
            j = np.searchsorted(lines.t_us, t, side="right")
            src.feed_samples(lines.t_us[i:j], lines.a[i:j], lines.b[i:j])
            i = j
            ticks = src.poll(t)
            out.append((t, est.update(t, ticks.count, src.last_edge_t_us, src.quality), emu.speed_mps(t - 1)))
    elif source == "sysfs":
        path = tmp_path / "count"
        src = SysfsCounterSource(path, bits=24)
        for t in ticks_times:
            emu.write_sysfs(path, t, bits=24, preset=(1 << 24) - 700)     # crosses the wrap
            ticks = src.poll(t)
            out.append((t, est.update(t, ticks.count, src.last_edge_t_us, src.quality), emu.speed_mps(t - 1)))
    else:
        raise ValueError(source)
    return emu, out


def worst_relative_error(out, speed_mps, t_from_us=1_000_000):
    return max(abs(ws.speed_mps - speed_mps) / abs(speed_mps) for t, ws, _ in out if t_from_us <= t <= STOP_US)


def seconds_to_read_zero(out):
    """Time from the stop until the estimate reads 0 and stays 0."""
    after = [(t, ws.speed_mps) for t, ws, _ in out if t > STOP_US]
    last_nonzero = max((t for t, v in after if v != 0.0), default=STOP_US)
    return (last_nonzero + TICK_US - STOP_US) * 1e-6


@pytest.mark.parametrize("source", ["evdev", "evdev-realtime", "lines", "sysfs"])
@pytest.mark.parametrize("speed_mps", [0.05, 0.5, 5.0, -0.5])
def test_speed_within_2_percent_and_zero_soon_after_stopping(speed_mps, source, tmp_path):
    emu, out = drive(speed_mps, source, tmp_path)
    assert worst_relative_error(out, speed_mps) < 0.02
    assert seconds_to_read_zero(out) <= 0.5
    assert all(ws.speed_mps == 0.0 for t, ws, _ in out if t >= STOP_US + 500_000)
    final = out[-1][1]
    zero_m = -700 * DPC_M if source == "sysfs" else 0.0            # the hardware counter's preset
    assert final.distance_m - zero_m == pytest.approx(emu.count_at(RUN_END_US) * DPC_M, abs=1e-12)
    assert final.distance_m - zero_m == pytest.approx(speed_mps * 3.0, abs=DPC_M)
    assert final.quality == 1.0


def test_edge_times_beat_the_plain_m_method_at_low_speed(tmp_path):
    _, mt = drive(0.05, "evdev", tmp_path)
    _, m = drive(0.05, "sysfs", tmp_path, min_counts=1)        # M-method with a fixed 0.1 s window
    assert worst_relative_error(mt, 0.05) < 0.005               # 30 us mean interrupt latency
    assert worst_relative_error(m, 0.05) > 0.05


def test_whole_cycle_spans_cancel_the_encoder_state_width_error(tmp_path):
    uneven = (0.0, 0.3, 0.0, -0.3)                             # states 1.3, 0.7, 0.7, 1.3 counts wide
    _, whole = drive(0.05, "evdev", tmp_path, edge_offsets=uneven)
    _, any_edge = drive(0.05, "evdev", tmp_path, edge_offsets=uneven, counts_per_cycle=1)
    assert worst_relative_error(whole, 0.05) < 0.002
    assert worst_relative_error(any_edge, 0.05) > 0.02


def test_stopped_wheel_bound_decays_as_one_count_over_elapsed_time():
    est = SpeedEstimator(stop_timeout_s=1.0, widest_state_counts=1.0, edge_latency_s=0.0)
    for i in range(0, 21):                                     # 1 count per ms: 0.4488 m/s
        est.update(i * 1000, i, i * 1000)
    readings = {t: est.update(t, 20, 20_000).speed_mps for t in (30_000, 120_000, 520_000, 1_020_000)}
    assert readings[30_000] == pytest.approx(DPC_M / 0.010)    # 10 ms without an edge: <= 1 count / 10 ms
    assert readings[120_000] == pytest.approx(DPC_M / 0.100)
    assert readings[520_000] == pytest.approx(DPC_M / 0.500)
    assert readings[1_020_000] == 0.0


def test_default_bound_allows_a_wide_state_and_a_late_stamp():
    est = SpeedEstimator()                                     # widest state 1.4 counts, 1 ms latency
    for i in range(0, 21):
        est.update(i * 1000, i, i * 1000)
    assert est.update(21_500, 20, 20_000).speed_mps == pytest.approx(1000 * DPC_M)    # not clipped
    assert est.update(120_000, 20, 20_000).speed_mps == pytest.approx(1.4 * DPC_M / 0.099)
    assert est.method == "M/T"


def test_estimator_refuses_bad_settings_and_time_going_back():
    for kwargs in ({"window_s": 0}, {"radius_m": -1}, {"counts_per_rev": 0}, {"window_s": 2, "max_window_s": 1},
                   {"stop_timeout_s": math.nan}, {"min_counts": 0}, {"widest_state_counts": 0.5},
                   {"edge_latency_s": -0.001}, {"edge_latency_s": 0.3}):
        with pytest.raises(SpeedError):
            SpeedEstimator(**kwargs)
    est = SpeedEstimator()
    est.update(1000, 0)
    with pytest.raises(SpeedError):
        est.update(999, 0)
    assert issubclass(SpeedError, ValueError)


@pytest.mark.parametrize("window_s", [0.02, 0.1])
def test_mean_age_says_when_the_reported_speed_was_true(window_s):
    """Accelerating at 3 m/s^2: the M/T speed is the mean over its span, so it is the speed
    ``mean_age_s`` ago (to within the edge quantisation), not the speed now."""
    v0, a = 1.0, 3.0
    est = SpeedEstimator(window_s=window_s)
    worst_then = worst_now = 0.0
    for k in range(1, 60):
        t = k * TICK_US * 1e-6
        count = math.floor((v0 * t + 0.5 * a * t * t) / DPC_M)
        # the edge of ``count``: solve the distance for its time
        edge_t = (-v0 + math.sqrt(v0 * v0 + 2.0 * a * count * DPC_M)) / a
        ws = est.update(k * TICK_US, count, int(round(edge_t * 1e6)))
        if k * TICK_US * 1e-6 > 2 * window_s + 0.05:
            worst_then = max(worst_then, abs(ws.speed_mps - (v0 + a * (t - ws.mean_age_s))))
            worst_now = max(worst_now, abs(ws.speed_mps - (v0 + a * t)))
            assert window_s / 2 <= ws.mean_age_s <= window_s + TICK_US * 1e-6
    assert worst_then < 0.005
    assert worst_now > a * window_s / 2 * 0.9
