"""The radio network of HIL: the robots' shared modem channel, carrying the real MAVLink
frames each robot's runtime writes.

Every write is one frame on the air (the runtime writes frame by frame). It reaches every
other robot's port ``latency_s`` later, unless lost, with probability ``loss_fraction``
independently per listener, from a seeded generator; delivery keeps the send order. An
outsider can put frames or garbage on the channel (``inject``): a spoofer, a modem banner.
Bytes are counted per sender, for the link budget. The robots broadcast their state at
``rate_hz`` (their ``BCAST_RATE_HZ``); with ``signing`` the fleet's frames are signed with a
key drawn from the scenario seed and unsigned ones are refused.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from firmware_py.drivers.counters import LinkCounters
from firmware_py.drivers.transport import TransportAsDevice


@dataclass(frozen=True)
class RadioSpec:
    rate_hz: float = 20.0
    latency_s: float = 0.0
    loss_fraction: float = 0.0
    signing: bool = False


class RadioPort(TransportAsDevice):         # also a sim:// device for the full-stack runtime
    """One robot's modem, as a transport (read what has arrived by now, write a frame)."""

    def __init__(self, network: "RadioNetwork", name: str) -> None:
        self.url = f"hil-radio:{name}"
        self.name = name
        self.counters = LinkCounters()
        self._network = network
        self._inbox: deque[tuple[int, bytes]] = deque()

    @property
    def connected(self) -> bool:
        return True

    def read(self) -> bytes:
        now = self._network.t_us
        out = []
        while self._inbox and self._inbox[0][0] <= now:
            out.append(self._inbox.popleft()[1])
        data = b"".join(out)
        self.counters.bytes_in += len(data)
        return data

    def write(self, data: bytes) -> bool:
        self.counters.bytes_out += len(data)
        self._network.send(self.name, bytes(data))
        return True

    def close(self) -> None:
        return None


class RadioNetwork:
    def __init__(self, spec: RadioSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self._rng = rng
        self._latency_us = int(round(spec.latency_s * 1e6))
        self.ports: dict[str, RadioPort] = {}
        self.t_us = 0
        self.frames_sent: dict[str, int] = {}
        self.frames_lost: dict[str, int] = {}

    def port(self, name: str) -> RadioPort:
        self.ports[name] = RadioPort(self, name)
        self.frames_sent[name] = self.frames_lost[name] = 0
        return self.ports[name]

    def advance(self, t_us: int) -> None:
        self.t_us = t_us

    def send(self, sender: str, frame: bytes) -> None:
        self.frames_sent[sender] = self.frames_sent.get(sender, 0) + 1
        arrival = self.t_us + self._latency_us
        for name, port in self.ports.items():
            if name == sender:
                continue
            if self._rng.random() < self.spec.loss_fraction:
                self.frames_lost[sender] = self.frames_lost.get(sender, 0) + 1
                continue
            port._inbox.append((arrival, frame))

    def inject(self, data: bytes, to: str | None = None) -> None:
        """Bytes from outside the fleet (no latency, no loss), to one robot or all."""
        for name, port in self.ports.items():
            if to is None or name == to:
                port._inbox.append((self.t_us, bytes(data)))

    def bytes_sent(self) -> dict[str, int]:
        return {name: port.counters.bytes_out for name, port in self.ports.items()}
