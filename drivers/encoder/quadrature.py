"""x4 quadrature decoding of the HEDS-5500's A/B lines, from sampled line levels.

A pure state machine: it is given each sample's time and the two line levels and keeps the
cumulative signed count. No I/O and no clock reads; whoever samples the lines (a DIO port
polled at tens of kHz, an emulator in HIL) passes ``t_us`` in.

Direction convention. The four line states, written ``AB``, form the Gray sequence

    phase 0: 00   phase 1: 01   phase 2: 11   phase 3: 10

and each step 00 -> 01 -> 11 -> 10 -> 00 counts +1 (B leads A by a quarter cycle); the
reverse sequence counts -1. Which way the wheel turns for "+1" depends on how the encoder
is mounted, so a decoder made with ``invert=True`` negates every step (the mirrored wheel
of a pair, or A/B wired the other way round) instead of asking for rewiring.

Illegal transitions. Between two samples only one line may change. When both change, the
step is ambiguous (+2 or -2 -- the lines were sampled too slowly, or a glitch): it is
counted in ``errors``, the count is left unchanged, and the decoder adopts the new state so
that the next legal step is counted from where the lines really are. ArduPilot's
AP_WheelEncoder_Quadrature counts the same errors and its quality figure is the same
``1 - errors / transitions``; unlike it, this decoder resynchronises on the new state (ArduPilot
keeps the old phase, which suits its edge interrupts but would make every following sample of
a polled line count as another error).
"""

from __future__ import annotations

from typing import Iterable

CYCLES_PER_REV = 500                  # HEDS-5500 code wheel
COUNTS_PER_REV = 4 * CYCLES_PER_REV   # x4 decoding: every edge of A and B


class EncoderError(ValueError):
    """A wheel-encoder value or argument that cannot be used (base of the encoder errors)."""


# phase of the line state, indexed by (a << 1) | b: 00 -> 0, 01 -> 1, 10 -> 3, 11 -> 2
_PHASE_OF_AB = (0, 1, 3, 2)
# line levels (a, b) of each phase, the inverse of the table above
LINES_OF_PHASE: tuple[tuple[bool, bool], ...] = ((False, False), (False, True), (True, True), (True, False))


class QuadratureDecoder:
    """x4 decoder fed with sampled A/B levels.

    ``count``: cumulative signed count (2000 per HEDS-5500 revolution);
    ``errors``: illegal transitions (A and B changed between two samples);
    ``transitions``: every sample-to-sample change of state, legal or not;
    ``quality``: ``1 - errors / transitions`` (1.0 before any transition);
    ``last_edge_t_us``: time of the sample that showed the last counted edge (None before the
    first). The edge really happened between that sample and the previous one, so edge times
    are late by less than one sampling period -- the same for every edge, which is why an
    edge-to-edge speed measurement is insensitive to it.
    """

    __slots__ = ("count", "errors", "transitions", "last_edge_t_us", "_invert", "_phase", "_t_us")

    def __init__(self, *, invert: bool = False) -> None:
        self._invert = bool(invert)
        self.count = 0
        self.errors = 0
        self.transitions = 0
        self.last_edge_t_us: int | None = None
        self._phase: int | None = None
        self._t_us: int | None = None

    @property
    def quality(self) -> float:
        return 1.0 if self.transitions == 0 else 1.0 - self.errors / self.transitions

    def feed(self, t_us: int, a: bool, b: bool) -> int:
        """Take one sample of the lines; return the count change it caused (-1, 0 or +1).

        The first sample only sets the starting state. Samples must come in time order: a
        sample older than the previous one raises ``EncoderError`` (a broken sampler; edge
        times going backwards would corrupt every speed computed from them).
        """
        phase = _PHASE_OF_AB[(2 if a else 0) | (1 if b else 0)]
        if self._t_us is not None and t_us < self._t_us:
            raise EncoderError(f"sample at {t_us} us is older than the previous one at {self._t_us} us")
        self._t_us = t_us
        if self._phase is None:
            self._phase = phase
            return 0
        step = (phase - self._phase) & 3
        if step == 0:
            return 0
        self.transitions += 1
        self._phase = phase
        if step == 2:
            self.errors += 1
            return 0
        delta = 1 if step == 1 else -1
        if self._invert:
            delta = -delta
        self.count += delta
        self.last_edge_t_us = t_us
        return delta

    def feed_samples(self, t_us: Iterable[int], a: Iterable[bool], b: Iterable[bool]) -> int:
        """Feed a batch of samples (three equally long sequences); return the net count change."""
        before = self.count
        for t, line_a, line_b in zip(t_us, a, b, strict=True):
            self.feed(int(t), bool(line_a), bool(line_b))
        return self.count - before
