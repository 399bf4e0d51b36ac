"""Transports chosen by URL: serial over a real pty, pty, sim, replay; errors and reconnect."""

import time

import pytest

from firmware_py.drivers.mnav.codec import MnavDecoder
from firmware_py.drivers.transport import TransportError, open_transport, register_sim, unregister_sim
from firmware_py.kernel.clock import SimClock


def wait_read(t, tries=50):
    for _ in range(tries):
        data = t.read()
        if data:
            return data
        time.sleep(0.01)
    return b""


def test_serial_over_a_pty_both_ways(tmp_path):
    dev = open_transport(f"pty://?link={tmp_path / 'dev'}&baud=115200")
    host = open_transport(f"serial://{tmp_path / 'dev'}?baud=115200")
    assert dev.write(b"\x55\x55hello") and wait_read(host) == b"\x55\x55hello"
    assert host.write(b"cmd") and wait_read(dev) == b"cmd"
    assert host.counters.bytes_in == 7 and host.counters.bytes_out == 3
    dev.close(), host.close()


def test_a_complete_write_is_never_reported_as_a_timeout(tmp_path):
    """pyserial's own write raises its timeout after a complete write when the call took
    longer than write_timeout (a descheduled process; pyserial issue #281): with a 1 us
    timeout it fails nearly every time. The transport's write must not."""
    dev = open_transport(f"pty://?link={tmp_path / 'dev'}")
    host = open_transport(f"serial://{tmp_path / 'dev'}?write_timeout_s=0.000001")
    for i in range(200):
        assert host.write(b"\x84\x00\x70\x2e")
        dev.read()
    assert host.counters.write_timeouts == 0 and host.counters.bytes_out == 800
    dev.close(), host.close()


def test_a_serial_write_the_device_does_not_drain_times_out(tmp_path):
    dev = open_transport(f"pty://?link={tmp_path / 'dev'}")
    host = open_transport(f"serial://{tmp_path / 'dev'}?write_timeout_s=0.01")
    ok, t0 = True, time.perf_counter()
    for _ in range(1000):
        ok = host.write(b"x" * 4096)              # nobody reads the device end
        if not ok:
            break
    assert not ok and host.counters.write_timeouts == 1 and host.connected
    assert time.perf_counter() - t0 < 5.0
    dev.close(), host.close()


def test_reconnect_after_the_device_vanishes_honours_the_backoff(tmp_path):
    clock = SimClock(0)
    dev = open_transport(f"pty://?link={tmp_path / 'dev'}")
    host = open_transport(f"serial://{tmp_path / 'dev'}?reconnect_s=1.0", clock)
    dev.close()                                   # unplugged: the link points at a dead pty
    (tmp_path / "dev").unlink()
    for _ in range(5):
        assert host.read() == b""
    assert not host.connected and host.counters.errors >= 1
    dev.reopen()                                  # plugged back (a new pty behind the link)
    assert host.read() == b""                     # still inside the back-off
    clock.advance_us(1_100_000)
    assert host.read() == b"" and host.connected  # reopened (pyserial flushes input on open)
    dev.write(b"back")
    assert wait_read(host) == b"back" and host.counters.reconnects == 1


def test_a_full_pty_write_is_refused_whole_and_counted():
    dev = open_transport("pty://")
    ok = True
    for _ in range(10_000):
        ok = dev.write(b"x" * 4096)
        if not ok:
            break
    assert not ok and dev.counters.write_timeouts == 1
    assert dev.pending_bytes <= dev.max_pending


def test_a_slow_reader_gets_whole_records_late_never_cut(tmp_path):
    """The emulators write whole records (24-byte input events); a reader that stalls while
    they fill the pty must see the same records, in order, none cut (a cut stays misaligned)."""
    dev = open_transport(f"pty://?link={tmp_path / 'dev'}")
    host = open_transport(f"serial://{tmp_path / 'dev'}")
    records = [i.to_bytes(4, "little") * 6 for i in range(2000)]     # 48 KB: far over the pty buffer
    for r in records:
        assert dev.write(r)
    assert dev.pending_bytes > 0                  # the pty took only part of it
    got = bytearray()
    for _ in range(500):
        got += host.read()
        dev.flush()
        if len(got) >= 24 * len(records):
            break
        time.sleep(0.002)
    assert bytes(got) == b"".join(records)
    dev.close(), host.close()


def test_replay_delivers_a_capture_in_chunks(tmp_path):
    cap = tmp_path / "cap.bin"
    cap.write_bytes(bytes(range(256)) * 4)
    t = open_transport(f"replay://{cap}?chunk=100")
    got = b""
    while not t.exhausted:
        got += t.read()
    assert got == cap.read_bytes() and t.read() == b"" and t.counters.bytes_in == 1024


def test_sim_device_in_process():
    class Echo:
        def __init__(self):
            self.pending = b""

        def device_output(self):
            out, self.pending = self.pending, b""
            return out

        def device_input(self, data):
            self.pending += data.upper()

    register_sim("echo", Echo())
    try:
        t = open_transport("sim://echo")
        assert t.write(b"abc") and t.read() == b"ABC" and t.read() == b""
    finally:
        unregister_sim("echo")


@pytest.mark.parametrize("url, words", [
    ("tcp://localhost:1", "unknown transport"),
    ("serial://?baud=57600", "no device path"),
    ("serial:///dev/null?baudrate=1", "unknown option 'baudrate'"),
    ("serial:///dev/null?baud=fast", "not valid"),
    ("sim://nothing", "no simulated device"),
    ("replay:///nonexistent/capture.bin", "cannot read"),
])
def test_bad_urls_are_clear_errors(url, words):
    with pytest.raises(TransportError, match=words):
        open_transport(url)


def test_a_missing_serial_device_is_retried_not_raised(tmp_path):
    t = open_transport(f"serial://{tmp_path / 'nothing'}?reconnect_s=0")
    assert not t.connected and t.read() == b"" and t.write(b"x") is False


def test_replay_of_a_capture_through_the_mnav_decoder(tmp_path):
    from firmware_py.hil.world.emulators.mnav import MnavEmulator, Truth
    emu = MnavEmulator(seed=3, packet="I")
    frames = b"".join(emu.frame(Truth(k * 20_000, 0, 0, 0, 0, 0, 0, 0, 0)) for k in range(50))
    cap = tmp_path / "mnav.bin"
    cap.write_bytes(frames)
    t = open_transport(f"replay://{cap}?chunk=37")
    dec = MnavDecoder()
    while not t.exhausted:
        dec.feed(t.read(), 0)
    assert dec.counters.frames == 50 and dec.counters.checksum_errors == 0
