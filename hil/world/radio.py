"""The radio network of HIL: the robots' shared modem channel, carrying the real MAVLink
frames each robot's runtime writes.

Every write is one frame on the air (the runtime writes frame by frame). It reaches every
other robot's port ``latency_s`` later plus a random extra (``jitter_s``), unless lost; each
link (a sender -> listener pair) has its own loss process and its own delivery order, and a
link never reorders its frames. The channel model is ``RadioSpec``'s. All randomness comes
from the seeded generator the network is given. An outsider can put frames or garbage on
the channel (``inject``): a spoofer, a modem banner. Bytes are counted per sender, for the
link budget. How often a robot broadcasts its state is its own configuration's (``[link]
broadcast_rate_hz``, ``BCAST_RATE_HZ``), not the channel's; with ``signing`` the fleet's
frames are signed with a key drawn from the scenario seed and unsigned ones are refused.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from firmware_py.drivers.counters import LinkCounters
from firmware_py.drivers.transport import TransportAsDevice
from firmware_py.kernel.tables import ranged


@dataclass(frozen=True)
class RadioSpec:
    """The ``[radio]`` table: the modem channel, per link (sender -> listener).

    - ``latency_s`` (0 s): the fixed one-way latency of every frame.
    - ``jitter_s`` (0 s): the mean of a random extra latency per frame and link, drawn from
      an exponential distribution (rate ``1 / jitter_s``); 0 draws nothing. The modem
      delivers in order: a frame is delivered at ``max(previous delivery on its link,
      send + latency_s + extra)``, so it never overtakes an earlier frame of its link (the
      mean extra seen is therefore a little above ``jitter_s`` when frames follow each other
      closer than the jitter).
    - ``loss_fraction`` (0, in [0, 1)): the long-run fraction of frames a link loses.
    - ``loss_burst_frames`` (1 frame, >= 1): the mean length of a loss burst. 1 loses each
      frame independently with probability ``loss_fraction`` (one draw per frame and link).
      Above 1 each link is a Gilbert-Elliott channel: a two-state Markov chain, stepped once
      per frame, whose bad state loses every frame and good state none, with
      ``P(bad -> good) = 1 / B`` and ``P(good -> bad) = p / (B (1 - p))`` for
      ``B = loss_burst_frames``, ``p = loss_fraction``: its stationary loss fraction is
      ``p`` and its bursts are geometric with mean ``B``. The chain starts in its stationary
      distribution. It needs ``P(good -> bad) <= 1``, i.e. ``p <= B / (1 + B)``. Independent
      loss has mean burst ``1 / (1 - p)``; a ``B`` between 1 and that spreads the losses
      more evenly than independent loss, a larger one clusters them.
    - ``signing`` (off): sign the fleet's frames with a key drawn from the scenario seed.
    """

    latency_s: float = ranged(0.0, 0.0, 10.0)
    loss_fraction: float = ranged(0.0, 0.0, 1.0, high_open=True)
    signing: bool = False
    jitter_s: float = ranged(0.0, 0.0, 10.0)
    loss_burst_frames: float = ranged(1.0, 1.0, 1e6)


def burst_transitions(loss_fraction: float, loss_burst_frames: float) -> tuple[float, float]:
    """The Gilbert-Elliott chain's ``(P(good -> bad), P(bad -> good))`` per frame for a
    stationary loss fraction ``p`` and mean burst length ``B``: ``(p / (B (1 - p)), 1 / B)``.
    ValueError, naming the key, when no such chain exists."""
    p, b = loss_fraction, loss_burst_frames
    if not 0.0 <= p < 1.0:
        raise ValueError(f"loss_fraction: must be in [0, 1), got {p!r}")
    if not b >= 1.0:
        raise ValueError(f"loss_burst_frames: must be at least 1, got {b!r}")
    good_bad = p / (b * (1.0 - p))
    if good_bad > 1.0:
        raise ValueError(f"loss_burst_frames: a mean burst of {b!r} frames cannot lose {p!r} of them "
                         f"(loss_fraction must be at most B / (1 + B) = {b / (1.0 + b):.4g})")
    return good_bad, 1.0 / b


class RadioPort(TransportAsDevice):         # also a sim:// device for the full-stack runtime
    """One robot's modem, as a transport (read what has arrived by now, write a frame)."""

    def __init__(self, network: "RadioNetwork", name: str) -> None:
        self.url = f"hil-radio:{name}"
        self.name = name
        self.counters = LinkCounters()
        self._network = network
        self._inbox: deque[tuple[int, bytes]] = deque()
        # what acts on this modem beyond the channel (a fault: deaf, late, lossy): each takes a
        # frame's arrival time and the frame and gives its new arrival time, or None (never heard)
        self.impairments: list[Callable[[int, bytes], int | None]] = []

    def impair(self, arrival_us: int, frame: bytes) -> int | None:
        """When ``frame``, due at ``arrival_us``, is heard by this modem (None: never)."""
        for impairment in self.impairments:
            arrival_us = impairment(arrival_us, frame)
            if arrival_us is None:
                return None
        return arrival_us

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

    def _deliver(self, arrival_us: int, frame: bytes) -> None:
        """Queue ``frame`` to be read from ``arrival_us`` on, after every queued frame due no
        later (the inbox stays in arrival order; frames due at the same time keep their
        order)."""
        inbox = self._inbox
        if not inbox or inbox[-1][0] <= arrival_us:
            inbox.append((arrival_us, frame))
            return
        j = len(inbox)
        while j > 0 and inbox[j - 1][0] > arrival_us:
            j -= 1
        inbox.insert(j, (arrival_us, frame))

    def write(self, data: bytes) -> bool:
        self.counters.bytes_out += len(data)
        self._network.send(self.name, bytes(data))
        return True

    def close(self) -> None:
        return None


class RadioNetwork:
    """The channel between the robots' ports (see ``RadioSpec`` for its model), on the
    simulation clock ``t_us`` (``advance``)."""

    def __init__(self, spec: RadioSpec, rng: np.random.Generator) -> None:
        if not spec.jitter_s >= 0.0:
            raise ValueError(f"jitter_s: must not be negative, got {spec.jitter_s!r}")
        if not spec.loss_burst_frames >= 1.0:
            raise ValueError(f"loss_burst_frames: must be at least 1, got {spec.loss_burst_frames!r}")
        self._bursty = spec.loss_burst_frames > 1.0
        self._good_bad, self._bad_good = (burst_transitions(spec.loss_fraction, spec.loss_burst_frames)
                                          if self._bursty else (spec.loss_fraction, 1.0))
        self.spec = spec
        self._rng = rng
        # The extra latencies come from their own stream, so that jitter leaves the losses as
        # they are; spawning does not advance ``rng``.
        self._jitter_rng = rng.spawn(1)[0] if spec.jitter_s > 0.0 else None
        self._latency_us = int(round(spec.latency_s * 1e6))
        self._link_bad: dict[tuple[str, str], bool] = {}            # Gilbert-Elliott state per link
        self._link_last_us: dict[tuple[str, str], int] = {}         # last delivery time per link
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

    def _lost(self, link: tuple[str, str]) -> bool:
        """One frame on ``link``: whether the channel loses it (one draw per frame)."""
        if not self._bursty:
            return bool(self._rng.random() < self.spec.loss_fraction)
        bad = self._link_bad.get(link)
        u = self._rng.random()
        if bad is None:                                  # the link's first frame: stationary start
            bad = bool(u < self.spec.loss_fraction)
        elif bad:
            bad = not u < self._bad_good
        else:
            bad = bool(u < self._good_bad)
        self._link_bad[link] = bad
        return bad

    def send(self, sender: str, frame: bytes) -> None:
        self.frames_sent[sender] = self.frames_sent.get(sender, 0) + 1
        due_us = self.t_us + self._latency_us
        for name, port in self.ports.items():
            if name == sender:
                continue
            link = (sender, name)
            if self._lost(link):
                self.frames_lost[sender] = self.frames_lost.get(sender, 0) + 1
                continue
            if self._jitter_rng is None:               # every frame due ``latency_s`` after its send
                arrival = due_us
            else:
                arrival = due_us + int(round(self._jitter_rng.exponential(self.spec.jitter_s) * 1e6))
                arrival = max(arrival, self._link_last_us.get(link, arrival))
                self._link_last_us[link] = arrival
            if port.impairments:
                arrival = port.impair(arrival, frame)
                if arrival is None:
                    continue
            port._deliver(arrival, frame)             # may be due before another link's frame

    def inject(self, data: bytes, to: str | None = None) -> None:
        """Bytes from outside the fleet (no latency, no loss), to one robot or all: they arrive
        now, before the frames still on their way."""
        for name, port in self.ports.items():
            if to is None or name == to:
                arrival = port.impair(self.t_us, bytes(data)) if port.impairments else self.t_us
                if arrival is not None:
                    port._deliver(arrival, bytes(data))

    def bytes_sent(self) -> dict[str, int]:
        return {name: port.counters.bytes_out for name, port in self.ports.items()}
