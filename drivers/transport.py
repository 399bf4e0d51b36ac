"""Byte transports shared by every driver, chosen by URL.

    serial:///dev/ttyS1?baud=57600          a real port, or the slave end of a pseudo-terminal
    serial:///dev/serial/by-id/...?baud=38400&reconnect_s=0.5
    pty://?link=/tmp/fw/mnav                create a pseudo-terminal pair and be its master
                                            (the device end: emulators, tests); the slave's
                                            path is ``slave_path`` and, with ``link``, a symlink
    sim://NAME                              an in-process device registered with ``register_sim``
    replay:///path/capture.bin?chunk=256    a recorded byte stream, ``chunk`` bytes per read
    evdev:///dev/input/event0               an input device (the GPIO rotary-encoder), read only
    udpout:127.0.0.1:14550                  UDP to a listening peer (MAVLink to a base station);
                                            replies come back on the same socket
    udpin:0.0.0.0:14550                     UDP, listening; writes go to the last peer heard

Every transport: ``read()`` is non-blocking (whatever has arrived, b"" if nothing), ``write()``
gives up after its timeout and says so, and neither raises when the device disappears: the
transport closes, counts the error and reopens (at most every ``reconnect_s``) until the
device is back -- a USB-serial adapter unplugged and plugged again, or an emulator that
closed and reopened its end. Time for the back-off comes from an injected clock.

No framing here: that is the codecs' job (architecture principle 1).
"""

from __future__ import annotations

import errno
import fcntl
import itertools
import os
import select
import socket
import struct
import termios
import time                     # only the CLOCK_MONOTONIC id; no clock is read here
from pathlib import Path
from typing import Callable, Protocol
from urllib.parse import parse_qs, urlparse

from firmware_py.drivers.counters import LinkCounters
from firmware_py.kernel.clock import Clock, MonotonicClock


class TransportError(OSError):
    """A transport URL or option that cannot be used."""


class Transport(Protocol):
    url: str
    counters: LinkCounters

    def read(self) -> bytes: ...
    def write(self, data: bytes) -> bool: ...
    def close(self) -> None: ...
    @property
    def connected(self) -> bool: ...


class _Reconnecting:
    """Open / lost / reopen bookkeeping common to the OS-backed transports."""

    def __init__(self, url: str, clock: Clock, reconnect_s: float) -> None:
        self.url = url
        self.counters = LinkCounters()
        self._clock = clock
        self._reconnect_us = int(reconnect_s * 1e6)
        self._next_try_us = 0
        self._was_open = False

    def _lost(self, exc: BaseException | None) -> None:
        self.counters.errors += 1
        self._close_handle()
        self._next_try_us = self._clock.now_us() + self._reconnect_us

    def _ensure_open(self) -> bool:
        if self.connected:
            return True
        now = self._clock.now_us()
        if now < self._next_try_us:
            return False
        try:
            self._open_handle()
        except OSError:
            self._next_try_us = now + self._reconnect_us
            return False
        if self._was_open:
            self.counters.reconnects += 1
        self._was_open = True
        return True

    # subclasses
    def _open_handle(self) -> None: raise NotImplementedError
    def _close_handle(self) -> None: raise NotImplementedError
    @property
    def connected(self) -> bool: raise NotImplementedError


class SerialTransport(_Reconnecting):
    """A serial port through pyserial (real hardware or a pty slave)."""

    def __init__(self, url: str, path: str, baud: int, write_timeout_s: float, reconnect_s: float,
                 clock: Clock) -> None:
        super().__init__(url, clock, reconnect_s)
        self.path, self.baud, self.write_timeout_s = path, baud, write_timeout_s
        self._port = None
        self._ensure_open()

    def _open_handle(self) -> None:
        import serial
        try:
            self._port = serial.Serial(self.path, self.baud, timeout=0, write_timeout=self.write_timeout_s,
                                       exclusive=True)
        except serial.SerialException as exc:
            raise OSError(str(exc)) from exc

    def _close_handle(self) -> None:
        import serial
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                self.counters.errors += 1      # a vanished device may refuse even to close

    @property
    def connected(self) -> bool:
        return self._port is not None

    def reconfigure(self, baud: int) -> None:
        """Change the host side's baud rate (after the device was told to switch): what was
        written goes out at the old rate first."""
        import serial
        self.baud = baud
        if self._port is not None:
            try:
                self._port.flush()
                self._port.baudrate = baud
            except (serial.SerialException, OSError) as exc:
                self._lost(exc)

    def read(self) -> bytes:
        import serial
        if not self._ensure_open():
            return b""
        try:
            waiting = self._port.in_waiting
            data = self._port.read(waiting) if waiting else b""
        except (serial.SerialException, OSError) as exc:
            self._lost(exc)
            return b""
        self.counters.bytes_in += len(data)
        return data

    def write(self, data: bytes) -> bool:
        """Write it all; False (``write_timeouts``) once the port has taken nothing for
        ``write_timeout_s``. Written on the port's descriptor, not with pyserial's
        ``write``: that raises its timeout after a complete write whenever the process was
        descheduled for ``write_timeout`` during the call (pyserial issue #281), which on a
        busy machine turned delivered commands into actuator-link failures."""
        if not self._ensure_open():
            return False
        try:
            fd = self._port.fileno()
            view = memoryview(data)
            while view:
                try:
                    view = view[os.write(fd, view):]
                    continue
                except BlockingIOError:
                    pass
                if not select.select([], [fd], [], self.write_timeout_s)[1]:
                    self.counters.write_timeouts += 1
                    self.counters.bytes_out += len(data) - len(view)
                    return False
        except OSError as exc:
            self._lost(exc)
            return False
        self.counters.bytes_out += len(data)
        return True

    def close(self) -> None:
        self._close_handle()


def _drain(fd: int, size: int) -> tuple[bytes, OSError | None]:
    """Everything a non-blocking descriptor holds now, and the OSError that stopped it, if any."""
    chunks = []
    while True:
        try:
            data = os.read(fd, size)
        except BlockingIOError:
            return b"".join(chunks), None
        except OSError as exc:
            return b"".join(chunks), exc
        if not data:
            return b"".join(chunks), None
        chunks.append(data)


class PtyTransport:
    """The master end of a fresh pseudo-terminal pair; the other side opens ``slave_path``
    (or ``link``) as a serial port. ``reopen()`` makes a new pair and moves the link: the
    device went away and came back.

    A write is never torn. What does not fit in the pty's buffer (a few KiB: the peer has
    not read for a while) is kept and sent first by the next ``write`` or ``flush``; once
    ``max_pending`` bytes wait, a further write is refused whole (False) and counted in
    ``write_timeouts``. A device writes whole records (MNAV packets, input events, Maestro
    replies), so a slow reader sees them late or not at all, never cut: an input-event
    stream cut mid-record would stay misaligned, which no character device does."""

    max_pending = 64 * 1024

    def __init__(self, url: str, link: str | None = None, baud: int | None = None) -> None:
        self.url = url
        self.counters = LinkCounters()
        self.link = link
        self.baud = baud
        self._master = -1
        self._slave = -1
        self.slave_path = ""
        self._pending = bytearray()
        self.reopen()

    def reopen(self) -> None:
        import pty          # here: only the HIL's devices and the tests make pseudo-terminals
        import tty
        self.close()
        self._master, self._slave = pty.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        if self.baud:
            speed = getattr(termios, f"B{self.baud}", None)
            if speed is not None:
                attrs = termios.tcgetattr(self._slave)
                attrs[4] = attrs[5] = speed
                termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        os.set_blocking(self._master, False)
        self.slave_path = os.ttyname(self._slave)
        if self.link:
            tmp = f"{self.link}.tmp{os.getpid()}"
            Path(tmp).unlink(missing_ok=True)
            os.symlink(self.slave_path, tmp)
            os.replace(tmp, self.link)
        # keep our slave fd open until the peer has opened it, so early writes are not lost

    @property
    def connected(self) -> bool:
        return self._master >= 0

    def read(self) -> bytes:
        if self._master < 0:
            return b""
        out, error = _drain(self._master, 4096)
        if error is not None and error.errno != errno.EIO:    # EIO: no peer has the slave open
            raise error
        self.counters.bytes_in += len(out)
        return out

    def write(self, data: bytes) -> bool:
        if self._master < 0:
            return False
        if self._pending and len(self._pending) + len(data) > self.max_pending:
            self.flush()
            if len(self._pending) + len(data) > self.max_pending:
                self.counters.write_timeouts += 1
                return False
        self._pending += data
        self.counters.bytes_out += len(data)
        self.flush()
        return True

    def flush(self) -> None:
        """Send what waits, as much as the pty takes now."""
        while self._pending and self._master >= 0:
            try:
                n = os.write(self._master, self._pending)
            except BlockingIOError:
                return
            del self._pending[:n]

    @property
    def pending_bytes(self) -> int:
        return len(self._pending)

    def close(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1
        self._pending.clear()


class SimDevice(Protocol):
    """An in-process device: what it has sent since the last call, and what it is told."""

    def device_output(self) -> bytes: ...
    def device_input(self, data: bytes) -> None: ...


class TransportAsDevice:
    """Mixin: a transport-like object (``read``/``write``) that can also be registered as a
    ``sim://`` device -- what a robot writes is what it writes, what it reads is its output."""

    def device_output(self) -> bytes:
        return self.read()

    def device_input(self, data: bytes) -> None:
        self.write(data)


_SIM_DEVICES: dict[str, SimDevice] = {}


def register_sim(name: str, device: SimDevice) -> None:
    _SIM_DEVICES[name] = device


def unregister_sim(name: str) -> None:
    _SIM_DEVICES.pop(name, None)


class SimDevices:
    """The ``sim://`` devices of one run, registered under a tag unique in the process
    (``PREFIX`` + a count) and unregistered together by ``close()``."""

    _runs = itertools.count()

    def __init__(self, prefix: str) -> None:
        self.tag = f"{prefix}{next(SimDevices._runs)}"
        self._keys: list[str] = []

    def add(self, name: str, device: SimDevice) -> str:
        """Register ``device`` as ``TAG-NAME``; its URL."""
        key = f"{self.tag}-{name}"
        register_sim(key, device)
        self._keys.append(key)
        return f"sim://{key}"

    def close(self) -> None:
        for key in self._keys:
            unregister_sim(key)
        self._keys.clear()


class SimTransport:
    def __init__(self, url: str, name: str) -> None:
        if name not in _SIM_DEVICES:
            raise TransportError(f"{url}: no simulated device {name!r} is registered")
        self.url = url
        self.counters = LinkCounters()
        self._device = _SIM_DEVICES[name]

    @property
    def connected(self) -> bool:
        return getattr(self._device, "connected", True)     # a device may be unplugged (fault injection)

    def read(self) -> bytes:
        if not self.connected:
            return b""
        data = self._device.device_output()
        self.counters.bytes_in += len(data)
        return data

    def write(self, data: bytes) -> bool:
        if not self.connected:
            self.counters.write_timeouts += 1
            return False
        self._device.device_input(bytes(data))
        self.counters.bytes_out += len(data)
        return True

    def close(self) -> None:
        return None


class ReplayTransport:
    """A recorded byte stream, ``chunk`` bytes per read (0: all at once); writes are counted
    and dropped (nothing is listening)."""

    def __init__(self, url: str, path: str, chunk: int) -> None:
        self.url = url
        self.counters = LinkCounters()
        try:
            self._data = Path(path).read_bytes()
        except OSError as exc:
            raise TransportError(f"{url}: cannot read {path}: {exc.strerror}") from None
        self._pos = 0
        self._chunk = chunk

    @property
    def connected(self) -> bool:
        return True

    @property
    def exhausted(self) -> bool:
        return self._pos >= len(self._data)

    def read(self) -> bytes:
        end = len(self._data) if self._chunk <= 0 else self._pos + self._chunk
        out = self._data[self._pos:end]
        self._pos += len(out)
        self.counters.bytes_in += len(out)
        return out

    def write(self, data: bytes) -> bool:
        self.counters.bytes_out += len(data)
        return True

    def close(self) -> None:
        return None


class UdpTransport:
    """Datagrams as a byte stream (a read returns every datagram that has arrived, in order;
    MAVLink frames delimit themselves). ``udpout`` sends to ``address``; ``udpin`` binds it
    and sends to whoever spoke last (nothing is sent before someone has)."""

    def __init__(self, url: str, address: tuple[str, int], listen: bool) -> None:
        self.url = url
        self.counters = LinkCounters()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._peer: tuple[str, int] | None = None
        self._listen = listen
        if listen:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                self._sock.bind(address)
            except OSError as exc:
                self._sock.close()
                raise TransportError(f"{url}: cannot listen on {address[0]}:{address[1]}: {exc.strerror}") from None
        else:
            self._peer = address

    @property
    def connected(self) -> bool:
        return self._peer is not None

    @property
    def local_port(self) -> int:
        return self._sock.getsockname()[1]

    def read(self) -> bytes:
        chunks = []
        while True:
            try:
                data, peer = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:                  # e.g. ECONNREFUSED from a peer not listening yet
                self.counters.errors += 1
                break
            chunks.append(data)
            if self._listen:
                self._peer = peer
        out = b"".join(chunks)
        self.counters.bytes_in += len(out)
        return out

    def write(self, data: bytes) -> bool:
        if self._peer is None:
            return False
        try:
            self._sock.sendto(data, self._peer)
        except OSError:
            self.counters.errors += 1
            return False
        self.counters.bytes_out += len(data)
        return True

    def close(self) -> None:
        self._sock.close()


def _udp_address(url: str, parsed) -> tuple[str, int]:
    spec = parsed.netloc or parsed.path
    host, _, port = spec.rpartition(":")
    try:
        return host or "127.0.0.1", int(port)
    except ValueError:
        raise TransportError(f"{url}: expected HOST:PORT (udpout:127.0.0.1:14550)") from None


_EVDEV_EVENT_SIZE = 24          # a 64-bit struct input_event (firmware_py.drivers.encoder.evdev)

# EVIOCSCLOCKID = _IOW('E', 0xa0, int): stamp this reader's events on the given clock
EVIOCSCLOCKID = (1 << 30) | (struct.calcsize("i") << 16) | (ord("E") << 8) | 0xA0


class EvdevDeviceTransport:
    """A read-only, non-blocking transport for an input device node (``evdev://PATH``).

    On open it asks for CLOCK_MONOTONIC stamps (``EVIOCSCLOCKID``), so event times share the
    base of ``MonotonicClock``; ``monotonic_stamps`` says whether the kernel agreed (a
    regular file, e.g. a recording, refuses: decode it with ``align_clock=True``). When the
    device vanishes (ENODEV) the transport closes, counts the error and tries to reopen on
    each later ``read``; a missing node costs one failed ``open`` per read. Reads return
    whole events only, as the kernel does.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self.url = f"evdev://{self.path}"
        self.counters = LinkCounters()
        self.monotonic_stamps = False
        self._fd = -1
        self._was_open = False
        self._open()

    @property
    def connected(self) -> bool:
        return self._fd >= 0

    def _open(self) -> bool:
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError:
            return False
        try:
            fcntl.ioctl(fd, EVIOCSCLOCKID, struct.pack("i", time.CLOCK_MONOTONIC))
            self.monotonic_stamps = True
        except OSError:
            self.monotonic_stamps = False
        self._fd = fd
        if self._was_open:
            self.counters.reconnects += 1
        self._was_open = True
        return True

    def read(self) -> bytes:
        if self._fd < 0 and not self._open():
            return b""
        out, error = _drain(self._fd, 64 * _EVDEV_EVENT_SIZE)
        if error is not None:               # ENODEV: unplugged/unbound; any error: reopen later
            self.counters.errors += 1
            self.close()
        self.counters.bytes_in += len(out)
        return out

    def write(self, data: bytes) -> bool:
        """Nothing is sent to an encoder; the bytes are dropped and False says so."""
        return False

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            try:
                os.close(fd)
            except OSError:
                self.counters.errors += 1


def _options(url: str, query: str, allowed: dict[str, Callable[[str], object]]) -> dict[str, object]:
    out: dict[str, object] = {}
    for key, values in parse_qs(query, keep_blank_values=True).items():
        if key not in allowed:
            raise TransportError(f"{url}: unknown option {key!r}; allowed: {', '.join(sorted(allowed))}")
        try:
            out[key] = allowed[key](values[-1])
        except ValueError:
            raise TransportError(f"{url}: option {key}={values[-1]!r} is not valid") from None
    return out


def open_transport(url: str, clock: Clock | None = None) -> Transport:
    """The transport a URL names (see the module docstring)."""
    parsed = urlparse(url)
    clock = clock or MonotonicClock()
    if parsed.scheme == "serial":
        opts = _options(url, parsed.query, {"baud": int, "write_timeout_s": float, "reconnect_s": float})
        path = parsed.path or parsed.netloc
        if not path:
            raise TransportError(f"{url}: no device path (serial:///dev/ttyS1?baud=57600)")
        return SerialTransport(url, path, int(opts.get("baud", 57600)), float(opts.get("write_timeout_s", 0.05)),
                               float(opts.get("reconnect_s", 1.0)), clock)
    if parsed.scheme == "pty":
        opts = _options(url, parsed.query, {"link": str, "baud": int})
        return PtyTransport(url, opts.get("link"), opts.get("baud"))
    if parsed.scheme == "sim":
        _options(url, parsed.query, {})
        return SimTransport(url, parsed.netloc or parsed.path.lstrip("/"))
    if parsed.scheme == "evdev":
        _options(url, parsed.query, {})
        return EvdevDeviceTransport(parsed.path)
    if parsed.scheme == "replay":
        opts = _options(url, parsed.query, {"chunk": int})
        return ReplayTransport(url, parsed.path, int(opts.get("chunk", 256)))
    if parsed.scheme in ("udpout", "udpin"):
        return UdpTransport(url, _udp_address(url, parsed), listen=parsed.scheme == "udpin")
    raise TransportError(f"{url}: unknown transport {parsed.scheme!r}; expected serial, pty, sim, evdev, replay, "
                         f"udpout or udpin")
