"""systemd's notify protocol (sd_notify(3)), written by hand.

A service with ``Type=notify`` tells systemd it is ready (``READY=1``), what it is doing
(``STATUS=``), that it is alive (``WATCHDOG=1``, before ``WatchdogSec=`` runs out) and that it
is stopping (``STOPPING=1``), by sending newline-separated ``KEY=VALUE`` lines as one datagram
to the AF_UNIX socket named in ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract
namespace). Why not a library: python-systemd needs the libsystemd headers and a compiler to
build (not on the robot), the ``sdnotify`` PyPI package is unmaintained since 2017, and the
protocol is one ``sendto``.

Outside systemd (no ``$NOTIFY_SOCKET``) every call is a no-op, so HIL runs and tests need no
branches. A send never raises and never blocks (``MSG_DONTWAIT``): a failure is counted in
``errors`` and the call returns False; the watchdog pings simply stop arriving.
"""

from __future__ import annotations

import os
import socket
from typing import Mapping


class Notifier:
    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        # '@name' is the abstract namespace (a leading NUL byte); other forms (vsock:) unsupported
        self._address = "\0" + path[1:] if path.startswith("@") else path if path.startswith("/") else None
        self.enabled = self._address is not None
        self.errors = 0
        self._sock: socket.socket | None = None
        self.watchdog_interval_s: float | None = None
        pid = env.get("WATCHDOG_PID", "")
        try:
            usec = int(env.get("WATCHDOG_USEC", ""))
            if usec > 0 and (not pid or int(pid) == os.getpid()):   # the watchdog is for that pid
                self.watchdog_interval_s = usec / 1e6
        except ValueError:
            pass

    def notify(self, **fields: object) -> bool:
        """Send ``KEY=VALUE`` lines in the order given; True if the datagram was sent."""
        if not self.enabled or not fields:
            return False
        # a newline inside a value would start a new (forged) field: flatten it
        msg = "\n".join(f"{k}={str(v).replace(chr(10), ' ')}" for k, v in fields.items())
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(msg.encode(), socket.MSG_DONTWAIT, self._address)
            return True
        except OSError:
            self.errors += 1
            return False

    def ready(self, status: str = "") -> None:
        if status:
            self.notify(READY=1, STATUS=status)
        else:
            self.notify(READY=1)

    def status(self, text: str) -> None:
        self.notify(STATUS=text)

    def watchdog(self) -> None:
        self.notify(WATCHDOG=1)

    def stopping(self) -> None:
        self.notify(STOPPING=1)
