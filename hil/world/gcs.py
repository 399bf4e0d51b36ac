"""The base-station link of HIL (``[gcs] url``): every robot's telemetry reaches the base
station through one shared socket, as all robots' modems reach the one at the base on the
real fleet, and what the base station sends reaches every robot (each keeps what is
addressed to it). So MAVProxy or QGroundControl on ``udpin:...:14550`` sees the whole fleet
on one link, with system ids 1 (leader), 2, 3, ... and can talk to each.
"""

from __future__ import annotations

from collections import deque

from firmware_py.drivers.counters import LinkCounters
from firmware_py.drivers.transport import TransportAsDevice, open_transport


class GcsPort(TransportAsDevice):
    def __init__(self, bridge: "GcsBridge", name: str) -> None:
        self.url = f"{bridge.url}#{name}"
        self.counters = LinkCounters()
        self._bridge = bridge
        self.inbox: deque[bytes] = deque()

    @property
    def connected(self) -> bool:
        return True

    def read(self) -> bytes:
        self._bridge.pump()
        data = b"".join(self.inbox)
        self.inbox.clear()
        self.counters.bytes_in += len(data)
        return data

    def write(self, data: bytes) -> bool:
        self.counters.bytes_out += len(data)
        return self._bridge.transport.write(data)

    def close(self) -> None:
        return None


class GcsBridge:
    def __init__(self, url: str) -> None:
        self.url = url
        self.transport = open_transport(url)
        self.ports: dict[str, GcsPort] = {}

    def port(self, name: str) -> GcsPort:
        self.ports[name] = GcsPort(self, name)
        return self.ports[name]

    def pump(self) -> None:
        data = self.transport.read()
        if data:
            for port in self.ports.values():
                port.inbox.append(data)

    def close(self) -> None:
        self.transport.close()
