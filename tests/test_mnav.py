"""MNAV100CA codec on byte fixtures built from the documented layout, split frames, garbage,
round trips, properties; the driver against the emulator through a real pseudo-terminal."""

import math
import struct
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py.drivers.mnav import codec
from firmware_py.drivers.mnav.driver import MnavDriver
from firmware_py.drivers.mnav.timing import FrameClock
from firmware_py.drivers.transport import open_transport
from firmware_py.kernel.messages import AttitudeSample, GpsFix, ImuSample, RcInput
from firmware_py.hil.world.emulators.mnav import MnavEmulator, Truth

IMU_COUNTS = (1000, -2000, -16384, 100, -200, 300, 3000, -1000, 7000, 4096, 4100, 4200, 984, 0)
CHANNELS = (32768, 30000, 20000, 10000, 8000, 32768, 1, 65535)


def hand_frame(kind: str, manual: bool = False, gps_ok: bool = True, itow: int = 0x1234) -> bytes:
    """A frame laid out byte by byte from protocols.md (not with the codec's encoder)."""
    length = {"S": 51, "s": 51, "N": 86, "n": 86, "I": 93}[kind]
    f = bytearray(length)
    f[0:2] = b"\x55\x55"
    f[2] = ord(kind)
    for i, v in enumerate(IMU_COUNTS):                      # [3..30] int16 BE
        f[3 + 2 * i:5 + 2 * i] = struct.pack(">h", v)
    channels = list(CHANNELS)
    channels[4] = 12001 if manual else 12000
    if kind.upper() == "S":
        f[31] = ord("F")
        f[32] = 0x5A
        f[33:49] = struct.pack(">8H", *channels)
    else:
        f[31:33] = b"\x55\x55"
        f[33] = ord("G")
        for off, v in ((34, 150), (38, -250), (42, 5), (46, -917713000), (50, 379514000), (54, 300500)):
            f[off:off + 4] = struct.pack("<i", v)            # int32 LE
        f[58:60] = struct.pack("<H", itow)                  # ITOW uint16 LE
        sub = sum(f[33:64]) & 0xFFFF
        f[64:66] = struct.pack(">H", sub if gps_ok else (sub + 1) & 0xFFFF)
        tail = 66
        if kind == "I":
            f[66] = ord("A")
            f[67:73] = struct.pack(">3h", 1000, -2000, 30000)
            tail = 73
        f[tail] = ord("F")
        f[tail + 1] = 0x5A
        f[tail + 2:tail + 18] = struct.pack(">8H", *channels)
    f[-2:] = struct.pack(">H", sum(f[2:-2]) & 0xFFFF)
    return bytes(f)


def test_the_three_documented_commands_and_their_checksums():
    assert codec.CMD_SCALED_MODE == bytes.fromhex("55 55 53 46 01 00 03 00 53 00 F0")
    assert codec.CMD_CHANGE_BAUD == bytes.fromhex("55 55 57 46 01 00 02 00 03 00 A3")
    assert codec.CMD_SAMPLE_RATE == bytes.fromhex("55 55 53 46 01 00 01 00 02 00 9D")


@pytest.mark.parametrize("kind", ["S", "s", "N", "n", "I"])
def test_decoding_documented_frames(kind):
    d = codec.MnavDecoder()
    out = d.feed(hand_frame(kind), 123)
    imu = next(m for m in out if isinstance(m, ImuSample))
    assert imu.t_us == 123
    assert imu.accel_x_mps2 == pytest.approx(1000 * 5.98755e-4)
    assert imu.accel_z_mps2 == pytest.approx(-16384 * 5.98755e-4)       # about -1 g
    assert imu.gyro_y_radps == pytest.approx(-200 * 1.06526e-4)
    assert imu.mag_z_t == pytest.approx(7000 * 6.10352e-5 * 1e-4)
    assert imu.temp_x_degc == pytest.approx(4096 * 6.10352e-3)
    assert imu.pressure_alt_m == pytest.approx(984 * 0.305176)
    rc = next(m for m in out if isinstance(m, RcInput))
    assert rc.servo_status == 0x5A and rc.channels[0] == 32768 and rc.channels[7] == 65535
    assert rc.manual_override is False
    if kind.upper() != "S":
        gps = next(m for m in out if isinstance(m, GpsFix))
        assert (gps.vel_n_mps, gps.vel_e_mps, gps.vel_d_mps) == pytest.approx((1.5, -2.5, 0.05))
        assert (gps.lat_deg, gps.lon_deg, gps.alt_m) == pytest.approx((37.9514, -91.7713, 300.5))
        assert gps.itow_ms == 0x1234 and gps.fresh
    if kind == "I":
        att = next(m for m in out if isinstance(m, AttitudeSample))
        assert att.yaw_rad == pytest.approx(30000 * 1.06526e-4)
    assert d.counters.frames == 1 and d.counters.checksum_errors == 0


def test_manual_override_threshold_on_channel_4():
    d = codec.MnavDecoder()
    assert next(m for m in d.feed(hand_frame("S", manual=True), 0) if isinstance(m, RcInput)).manual_override
    assert not next(m for m in d.feed(hand_frame("S", manual=False), 0) if isinstance(m, RcInput)).manual_override


def test_gps_is_stale_when_unchanged_and_fresh_when_it_changes():
    d = codec.MnavDecoder()
    fixes = [m for f in (hand_frame("N"), hand_frame("N"), hand_frame("N", itow=0x1235)) for m in d.feed(f, 0)
             if isinstance(m, GpsFix)]
    assert [g.fresh for g in fixes] == [True, False, True]


def test_a_bad_gps_sub_checksum_drops_only_the_gps_fields():
    d = codec.MnavDecoder()
    out = d.feed(hand_frame("N", gps_ok=False), 0)
    assert any(isinstance(m, ImuSample) for m in out) and any(isinstance(m, RcInput) for m in out)
    assert not any(isinstance(m, GpsFix) for m in out)
    assert d.gps_checksum_errors == 1


def test_itow_as_uint32_option():
    frame = bytearray(hand_frame("N", itow=0x5678))
    frame[60:62] = b"\x02\x00"                                 # high half of a uint32 ITOW
    frame[64:66] = struct.pack(">H", sum(frame[33:64]) & 0xFFFF)
    frame[-2:] = struct.pack(">H", sum(frame[2:-2]) & 0xFFFF)
    gps = next(m for m in codec.MnavDecoder(itow_bytes=4).feed(bytes(frame), 0) if isinstance(m, GpsFix))
    assert gps.itow_ms == 0x00025678


def test_every_split_point_and_interleaved_garbage():
    frames = hand_frame("S") + hand_frame("N") + hand_frame("I")
    for cut in range(1, len(frames)):
        d = codec.MnavDecoder()
        out = d.feed(frames[:cut], 1) + d.feed(frames[cut:], 2)
        assert d.counters.frames == 3, cut
        assert sum(isinstance(m, ImuSample) for m in out) == 3
    d = codec.MnavDecoder()
    stream = b"\x00\x55garbage\x55\x55\x49xx" + hand_frame("S") + bytes(range(256)) + hand_frame("I") + b"\x55"
    out = d.feed(stream, 0)
    assert d.counters.frames == 2 and d.counters.resyncs > 0
    assert sum(isinstance(m, AttitudeSample) for m in out) == 1


def test_a_frame_ending_in_0x55_at_a_read_boundary_is_not_resynced():
    """A frame whose checksum's last byte is 0x55, read to its end, was kept as a possible
    sync start: the next frame then cost a spurious resync and a 'garbage' byte (1 frame in
    ~230 at the real-time demo's read sizes). No data was lost, only the counters lied."""
    for itow in range(4096):
        frame = hand_frame("N", itow=itow)
        if frame[-1] == 0x55:
            break
    else:
        pytest.fail("no itow gives a checksum ending in 0x55")
    dec = codec.MnavDecoder()
    got = dec.feed(frame, 0) + dec.feed(hand_frame("N"), 1) + dec.feed(frame + hand_frame("S"), 2)
    assert sum(isinstance(m, ImuSample) for m in got) == 4
    assert dec.counters.frames == 4 and dec.counters.resyncs == 0 and dec.counters.garbage_bytes == 0


def test_corrupt_frame_is_counted_and_the_next_one_decoded():
    bad = bytearray(hand_frame("N"))
    bad[40] ^= 0xFF
    d = codec.MnavDecoder()
    out = d.feed(bytes(bad) + hand_frame("S"), 0)
    assert d.counters.checksum_errors == 1 and d.counters.frames == 1
    assert sum(isinstance(m, ImuSample) for m in out) == 1


def test_wrong_markers_are_malformed():
    f = bytearray(hand_frame("S"))
    f[31] = ord("X")
    f[-2:] = struct.pack(">H", sum(f[2:-2]) & 0xFFFF)
    d = codec.MnavDecoder()
    assert d.feed(bytes(f), 0) == [] and d.counters.malformed == 1


@pytest.mark.parametrize("kind", ["S", "s", "N", "n", "I"])
def test_round_trip_encode_decode(kind):
    gps = codec.GpsFields(123, -456, 7, -917713000, 379514000, 300250, 4321)
    frame = codec.encode_frame(kind, IMU_COUNTS, CHANNELS, 3, gps if kind.upper() != "S" else None,
                               (1, -2, 3) if kind == "I" else None)
    d = codec.MnavDecoder()
    out = d.feed(frame, 0)
    imu = next(m for m in out if isinstance(m, ImuSample))
    assert codec.imu_counts(imu) == IMU_COUNTS
    if kind.upper() != "S":
        fix = next(m for m in out if isinstance(m, GpsFix))
        assert codec.gps_fields(fix) == gps


def test_encoder_reproduces_the_documented_layout():
    gps = codec.GpsFields(150, -250, 5, -917713000, 379514000, 300500, 0x1234)
    channels = list(CHANNELS)
    channels[4] = 12000
    assert codec.encode_frame("N", IMU_COUNTS, tuple(channels), 0x5A, gps) == hand_frame("N")
    assert codec.encode_frame("I", IMU_COUNTS, tuple(channels), 0x5A, gps, (1000, -2000, 30000)) == hand_frame("I")
    assert codec.encode_frame("S", IMU_COUNTS, tuple(channels), 0x5A) == hand_frame("S")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=8))
def test_no_exception_escapes_the_decoder(data, cuts):
    d = codec.MnavDecoder()
    points = sorted({min(c, len(data)) for c in cuts} | {0, len(data)})
    for a, b in zip(points[:-1], points[1:]):
        d.feed(data[a:b], a)
    assert d.counters.bytes_in == len(data)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_back_in_sync_after_any_garbage(garbage):
    """Garbage then two frames: no valid frame is lost (the first may wait for the second)."""
    d = codec.MnavDecoder()
    out = d.feed(garbage, 0) + d.feed(hand_frame("N") + hand_frame("I"), 1)
    assert sum(isinstance(m, RcInput) for m in out) >= 2


def truth_at(t_s: float) -> Truth:
    w = 5.0 / 60.0
    th = w * t_s
    return Truth(int(round(t_s * 1e6)), 60 * math.sin(th), 60 * (1 - math.cos(th)), th, 5.0, 0.0, w,
                 5.0 * math.cos(th), 5.0 * math.sin(th))


def test_emulator_bytes_decode_to_the_truth():
    emu = MnavEmulator(seed=1, packet="N")
    d = codec.MnavDecoder()
    imus, fixes = [], []
    for k in range(100):                                     # 2 s at 50 Hz
        out = d.feed(emu.frame(truth_at(k * 0.02)), k * 20_000)
        imus += [m for m in out if isinstance(m, ImuSample)]
        fixes += [m for m in out if isinstance(m, GpsFix)]
    assert len(imus) == 100 and d.counters.checksum_errors == 0
    assert sum(f.fresh for f in fixes) == pytest.approx(8, abs=1)          # 4 Hz inside 50 Hz
    gz = sum(m.gyro_z_radps for m in imus) / len(imus)
    assert gz == pytest.approx(-5.0 / 60.0, abs=0.01)                    # yaw rate about z-down
    az = sum(m.accel_z_mps2 for m in imus) / len(imus)
    assert az == pytest.approx(-9.80665, abs=0.1)


def test_driver_reads_the_emulator_through_a_real_pty_and_survives_a_replug(tmp_path):
    """The emulator on a pty master paced at the device's 50 Hz; the driver on the slave via
    pyserial at 38400 then 57600 baud; the emulator closes and reopens its end mid-stream."""
    link = tmp_path / "mnav"
    device = open_transport(f"pty://?link={link}&baud=38400")
    host = open_transport(f"serial://{link}?baud=38400&reconnect_s=0.05")
    driver = MnavDriver(host)
    emu = MnavEmulator(seed=2, packet="N")
    received, t0 = [], time.monotonic()
    for k in range(60):                                      # 1.2 s of 50 Hz packets
        t_s = k * 0.02
        device.write(emu.frame(truth_at(t_s)))
        emu.receive(device.read())
        if k == 30:
            device.reopen()                                   # unplugged and plugged back
        time.sleep(max(0.0, t0 + t_s + 0.02 - time.monotonic()))
        received += driver.poll(int((time.monotonic() - t0) * 1e6))
    for _ in range(10):
        time.sleep(0.02)
        received += driver.poll(int((time.monotonic() - t0) * 1e6))
    imus = [m for m in received if isinstance(m, ImuSample)]
    assert driver.configured and emu.commands_seen[0] == codec.CMD_SCALED_MODE
    assert codec.CMD_CHANGE_BAUD in emu.commands_seen and emu.baud == 57600
    assert host.counters.reconnects >= 1
    assert len(imus) >= 45                                    # a few lost around the replug
    assert driver.decoder.counters.checksum_errors <= 2
    device.close()
    host.close()


# -- each frame's time: the frame count mapped to the host's clock ----------------------------

def device_reads(seconds, rate_error=0.0, offset_us=7_000_000, latency_us=15_000, jitter_us=2_000, poll_us=5_000,
                 stalls=(), silent=(), lose=(), seed=0):
    """The device sends a frame every 20 ms of its clock (20 ms (1 + ``rate_error``) of the
    host's), none in ``silent`` ([from, to) s); each is complete at the host ``latency_us`` +
    U(0, ``jitter_us``) after it was sent, the frames numbered in ``lose`` never are (lost in
    the stream). The host polls every ``poll_us`` except in ``stalls`` ([from, to) s: its
    loop does not run). Per poll: (time, [(frame number, sent us), ...])."""
    rng = np.random.default_rng(seed)
    period_us = 20_000 * (1.0 + rate_error)
    frames, n = [], 0
    while (sent := offset_us + n * period_us) <= offset_us + seconds * 1e6:
        if not any(a <= (sent - offset_us) * 1e-6 < b for a, b in silent) and n not in lose:
            frames.append((n, sent, sent + latency_us + rng.uniform(0.0, jitter_us)))
        n += 1
    polls, i, t = [], 0, offset_us
    while t <= offset_us + seconds * 1e6:
        if not any(a <= (t - offset_us) * 1e-6 < b for a, b in stalls):
            got = []
            while i < len(frames) and frames[i][2] <= t:
                got.append(frames[i][:2])
                i += 1
            polls.append((t, got))
        t += poll_us
    return polls


def clock_errors(polls, clock=None, reported=()):
    """Run a FrameClock over the polls, the frames numbered in ``reported`` reported lost
    before the next one (as the driver does for a corrupted frame's bytes): (frame number, sent
    us, stamp - sent us, read us) per frame."""
    clock = clock or FrameClock()
    out, last = [], None
    for t, got in polls:
        lost = []
        for n, _ in got:
            lost.append(0 if last is None else sum(1 for k in range(last + 1, n) if k in reported))
            last = n
        out += [(n, sent, stamp - sent, t) for (n, sent), stamp in zip(got, clock.stamps(t, lost))]
    return out, clock


@pytest.mark.parametrize("rate_error", [0.0, 5e-5, 1e-3, -1e-3])
def test_a_backlog_read_at_once_gets_the_times_its_frames_were_sent(rate_error):
    """A reader polling every 5 ms that stalls 0.3 s and 0.5 s, the device's clock off the
    host's by ``rate_error``: every frame, those of the two backlogs too, is stamped its send
    time plus one constant (the link's latency as the earliest reads see it) to within the
    reads' resolution, a poll period (5 ms, exactly with no rate error), and the rate is found
    where the reads resolve it (0.1 %: the offsets move by a poll period in 5 s). Stamped with
    the read time, a backlog's oldest frame would be 0.5 s late."""
    polls = device_reads(150.0, rate_error, stalls=((100.0, 100.3), (125.0, 125.5)))
    frames, clock = clock_errors(polls)
    fitted = [e for n, sent, e, t in frames if t - 7e6 >= 5e6]
    backlog = [(e, t - sent) for n, sent, e, t in frames if 100.3e6 <= t - 7e6 < 100.31e6 or 125.5e6 <= t - 7e6 < 125.51e6]
    assert len(backlog) >= 38                                  # 15 + 25 frames read at the two wakes
    assert max(read for _, read in backlog) > 0.48e6          # read up to 0.5 s after they were sent
    median = float(np.median(fitted))
    assert 15_000 <= median <= 15_000 + 2_000 + 5_000          # the latency, the jitter, the poll period
    assert all(abs(e - median) <= 5_000 for e in fitted)
    assert all(abs(e - median) <= 5_000 for e, _ in backlog)
    if rate_error == 0.0:
        assert max(fitted) == min(fitted)
    if abs(rate_error) >= 1e-3:
        assert clock.rate_error == pytest.approx(rate_error, rel=0.02)
    assert clock.gaps == 0 and clock.restarts == 0
    stamps = [sent + e for _, sent, e, _ in frames]
    assert all(b - a > 10_000 for a, b in zip(stamps, stamps[1:]))     # in order, about a period apart


def test_a_silent_device_restarts_the_map_and_a_lost_frame_is_counted_in():
    """The device silent 1 s (unplugged): the count misses 50 frames; the first frame after
    would be stamped before the previous poll, so the map restarts from the reads after it
    (a gap) and those frames are timed within a poll period and the jitter of their send time
    plus the latency -- not a second early. A frame lost in the stream (reported as lost
    before the next) keeps the next ones' times; not counted, they are a period early (a period
    is within the jitter allowed: no gap is seen) until the reads before the loss leave the
    offset's 2 s window, the rate unmoved by the step. Two lost uncounted are a gap."""
    polls = device_reads(20.0, stalls=((15.0, 15.3),), silent=((8.0, 9.0),), lose=(600,))
    frames, clock = clock_errors(polls, reported=(600,))
    assert clock.gaps == 1 and clock.lost == 1
    after = [e for n, sent, e, t in frames if sent - 7e6 >= 9.0e6]
    assert len(after) > 500 and all(15_000 - 1_000 <= e <= 15_000 + 2_000 + 5_000 + 1_000 for e in after)
    frames, clock = clock_errors(polls)
    assert clock.gaps == 1 and clock.lost == 0
    early = [e for n, sent, e, t in frames if 12.0e6 <= sent - 7e6 < 13.9e6]
    assert len(early) > 90 and max(early) < 15_000 - 10_000                 # a period early
    assert all(15_000 - 1_000 <= e <= 15_000 + 2_000 + 5_000 + 1_000 for n, sent, e, t in frames
               if sent - 7e6 >= 14.3e6)
    assert clock.rate_error == 0.0
    frames, clock = clock_errors(device_reads(20.0, lose=(600, 601)))
    assert clock.gaps == 1
    assert all(15_000 - 1_000 <= e <= 15_000 + 2_000 + 5_000 + 1_000 for n, sent, e, t in frames if n > 601)


def test_the_frame_clock_refuses_what_cannot_work():
    for kwargs in ({"period_s": 0.0}, {"period_s": math.nan}, {"window_s": 0.2}, {"rate_window_s": 1.0},
                   {"jitter_s": -1.0}):
        with pytest.raises(ValueError):
            FrameClock(**kwargs)
    with pytest.raises(ValueError):
        MnavDriver(Pipe(), startup=(), frame_rate_hz=0.0)


def test_split_gives_each_frame_with_the_bytes_skipped_before_it():
    d = codec.MnavDecoder()
    bad = bytearray(hand_frame("N"))
    bad[40] ^= 0xFF
    frames = d.split(b"\x01\x02\x03" + hand_frame("S") + bytes(bad) + hand_frame("N")[:50])
    frames += d.split(hand_frame("N")[50:] + hand_frame("I"))
    assert [(len(f), skipped) for f, skipped in frames] == [(51, 3), (86, 86), (93, 0)]
    assert d.decode(frames[0][0], 5)[0].t_us == 5 and d.counters.frames == 1


class Pipe:
    """A transport holding what the device sent until the host reads it (a kernel buffer)."""

    connected = True

    def __init__(self) -> None:
        self.buf = bytearray()

    def read(self) -> bytes:
        out = bytes(self.buf)
        self.buf.clear()
        return out

    def write(self, data: bytes) -> bool:
        return True


def test_the_driver_stamps_a_backlog_with_each_frames_send_time():
    """The emulator's 50 Hz 'N' frames into a buffer; the host (its clock 12 s ahead and 40 ppm
    fast) reads each tick, but not for 0.3 s at 10 s, and one frame of that backlog is corrupted
    on the line. Every IMU sample, the backlog's too, is stamped the host's time of its frame
    (to 2 us once the clocks' rate is fitted); each fresh fix the time of the frame that first
    carried it; the corrupted frame is counted in, so the frames after it keep their times; 40
    bytes of line noise between two frames are not a frame."""
    emu, pipe = MnavEmulator(seed=3, packet="N"), Pipe()
    driver = MnavDriver(pipe, startup=())

    def host_us(world_us):
        return 12_000_000 + world_us + world_us * 40 // 1_000_000

    expected, received, reads = [], [], {}
    for k in range(750):                                        # 15 s
        world_us = k * 20_000
        frame = emu.frame(truth_at(world_us * 1e-6))
        if k == 505:
            frame = frame[:40] + bytes([frame[40] ^ 0xFF]) + frame[41:]
        else:
            expected.append(host_us(world_us))
        pipe.buf += frame
        if k == 200:
            pipe.buf += bytes(range(7, 47))                   # line noise between two frames: no frame lost
        if not 500 <= k < 515:
            reads[k] = driver.poll(host_us(world_us))
            received += reads[k]
    stamps = [m.t_us for m in received if isinstance(m, ImuSample)]
    assert len(stamps) == len(expected) == 749
    assert driver.decoder.counters.checksum_errors >= 1 and driver.clock.lost == 1
    assert driver.decoder.counters.garbage_bytes >= 86 + 40 and driver.clock.restarts == 1
    errors = [a - b for a, b in zip(stamps, expected)]
    assert max(map(abs, errors)) <= 100                         # 40 ppm over 2 s, before the rate is fitted
    assert max(map(abs, errors[150:])) <= 2
    assert driver.clock.rate_error == pytest.approx(40e-6, abs=1e-6)
    backlog = [m.t_us for m in reads[515] if isinstance(m, ImuSample)]
    assert len(backlog) == 15 and backlog[0] == pytest.approx(host_us(500 * 20_000), abs=2)
    fixes = 0
    for got in reads.values():
        imu_t = [m.t_us for m in got if isinstance(m, ImuSample)]
        fix_t = [m.t_us for m in got if isinstance(m, GpsFix) and m.fresh]
        fixes += len(fix_t)
        assert set(fix_t) <= set(imu_t)                          # a fix carries its frame's time
    assert fixes >= 55                                          # 4 Hz for 15 s
