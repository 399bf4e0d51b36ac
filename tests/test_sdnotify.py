"""firmware_py.onboard.sdnotify against real AF_UNIX datagram sockets (a path and the abstract namespace)."""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
import time
import uuid

import pytest

from firmware_py.onboard.sdnotify import Notifier


@pytest.fixture
def path_socket():
    # a short directory: AF_UNIX paths are limited to 107 bytes, pytest's tmp_path can be longer
    d = tempfile.mkdtemp(prefix="sdn", dir="/tmp")
    path = os.path.join(d, "notify")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    yield s, path
    s.close()
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def abstract_socket():
    name = f"fwpy-sdnotify-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    yield s, "@" + name
    s.close()


def _exchange(sock: socket.socket, n: Notifier) -> list[bytes]:
    n.ready("loop running")
    n.watchdog()
    n.stopping()
    return [sock.recv(4096) for _ in range(3)]


def test_path_socket_receives_exact_datagrams(path_socket):
    sock, path = path_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert _exchange(sock, n) == [b"READY=1\nSTATUS=loop running", b"WATCHDOG=1", b"STOPPING=1"]
    assert n.errors == 0


def test_abstract_socket_receives_exact_datagrams(abstract_socket):
    sock, address = abstract_socket
    n = Notifier({"NOTIFY_SOCKET": address})
    assert n.enabled
    assert _exchange(sock, n) == [b"READY=1\nSTATUS=loop running", b"WATCHDOG=1", b"STOPPING=1"]
    assert n.errors == 0


def test_ready_without_status_status_and_general_form(path_socket):
    sock, path = path_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    n.ready()
    assert sock.recv(4096) == b"READY=1"
    n.status("mode: auto")
    assert sock.recv(4096) == b"STATUS=mode: auto"
    assert n.notify(STATUS="two\nlines", EXTEND_TIMEOUT_USEC=5_000_000) is True
    # a newline in a value cannot forge a field
    assert sock.recv(4096) == b"STATUS=two lines\nEXTEND_TIMEOUT_USEC=5000000"
    assert n.notify() is False                       # nothing to send


@pytest.mark.parametrize("env, expected", [
    ({"WATCHDOG_USEC": "2000000"}, 2.0),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}, 2.0),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),   # another pid's
    ({"WATCHDOG_USEC": "0"}, None),
    ({"WATCHDOG_USEC": "soon"}, None),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "x"}, None),
    ({}, None),
])
def test_watchdog_interval(env, expected):
    n = Notifier({"NOTIFY_SOCKET": "/run/systemd/notify", **env})
    assert n.watchdog_interval_s == expected


def test_outside_systemd_everything_is_a_noop(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")   # without a socket there is nobody to ping
    for n in (Notifier(), Notifier({})):             # os.environ by default
        assert not n.enabled
        n.ready("x"), n.status("x"), n.watchdog(), n.stopping()
        assert n.notify(READY=1) is False
        assert n.errors == 0
    assert not Notifier({"NOTIFY_SOCKET": ""}).enabled
    assert not Notifier({"NOTIFY_SOCKET": "vsock:2:1234"}).enabled   # not supported: disabled


def test_default_environ_is_os_environ(monkeypatch, path_socket):
    sock, path = path_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "500000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    n = Notifier()
    assert n.enabled and n.watchdog_interval_s == 0.5
    n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"


def test_socket_that_disappears_counts_errors(path_socket):
    sock, path = path_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    sock.close()
    os.unlink(path)
    n.watchdog()                                     # no exception
    n.ready("again")
    assert n.notify(WATCHDOG=1) is False
    assert n.errors == 3


def test_abstract_socket_that_disappears_counts_errors(abstract_socket):
    sock, address = abstract_socket
    n = Notifier({"NOTIFY_SOCKET": address})
    sock.close()
    assert n.notify(WATCHDOG=1) is False
    n.stopping()
    assert n.errors == 2


def test_socket_path_that_never_existed():
    n = Notifier({"NOTIFY_SOCKET": "/nonexistent/notify"})
    assert n.enabled
    n.ready("x")
    assert n.errors == 1


def test_a_full_receiver_never_blocks_the_sender(path_socket):
    """Nobody reads (a stuck systemd): sends fail with EAGAIN and are counted, they never block
    the task that pings the watchdog."""
    sock, path = path_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    t0 = time.monotonic()
    sent = sum(n.notify(WATCHDOG=1) for _ in range(5000))
    assert time.monotonic() - t0 < 5.0
    assert sent > 0 and n.errors == 5000 - sent and n.errors > 0
    assert sock.recv(4096) == b"WATCHDOG=1"
