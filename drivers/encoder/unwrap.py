"""Unwrapping of a wrapping hardware counter into a cumulative signed count.

Hardware quadrature counters are a few bytes wide -- the ACCES 104-QUAD-8 counts in 24 bits,
many SoC counters in 32 -- and wrap: counting up past ``2**bits - 1`` gives 0, counting down
past 0 gives ``2**bits - 1``. Between two readings the true change is the modular difference
taken in ``[-range/2, range/2)``, which is right as long as the counter moved less than half
its range between reads (24 bits: 8.4 million counts, 4194 wheel revolutions, 3.8 km of the
0.142875 m wheel -- far more than any robot drives between two 50 Hz reads).
"""

from __future__ import annotations

import operator

from firmware_py.drivers.encoder.quadrature import EncoderError


class UnwrapError(EncoderError):
    """A raw counter reading outside the counter's range, or an unusable counter width."""


class Unwrapper:
    """Feed raw readings of a counter that wraps at ``2**bits`` (or at ``modulus``, for
    counters whose range is not a power of two, like the evdev rotary-encoder's ``steps``);
    ``feed`` returns the cumulative signed count.

    The first reading is taken as a two's-complement value (readings in the upper half of the
    range are negative): a counter that starts at 0 and first moves backwards reads
    ``2**bits - 1``, which is -1, not +16 million.
    """

    __slots__ = ("bits", "modulus", "value", "_half", "_last_raw")

    def __init__(self, bits: int | None = None, *, modulus: int | None = None) -> None:
        if (bits is None) == (modulus is None):
            raise UnwrapError("give exactly one of bits or modulus")
        if bits is not None:
            bits = operator.index(bits)
            if not 2 <= bits <= 64:
                raise UnwrapError(f"counter width must be 2..64 bits, got {bits}")
            modulus = 1 << bits
        else:
            modulus = operator.index(modulus)
            if modulus < 2:
                raise UnwrapError(f"counter modulus must be at least 2, got {modulus}")
        self.bits = bits
        self.modulus = modulus
        self._half = modulus // 2
        self.value = 0
        self._last_raw: int | None = None

    def reset(self) -> None:
        """Forget the history: the next reading starts a new cumulative count."""
        self.value = 0
        self._last_raw = None

    def feed(self, raw: int) -> int:
        """Take one raw reading in ``[0, modulus)``; return the cumulative signed count.

        Raises ``UnwrapError`` (a ``ValueError``) for a reading outside the range and leaves
        the state unchanged, so the caller can count the bad reading and carry on.
        """
        raw = operator.index(raw)
        if not 0 <= raw < self.modulus:
            raise UnwrapError(f"raw counter value {raw} is outside [0, {self.modulus})")
        if self._last_raw is None:
            self.value = raw - self.modulus if raw >= self._half else raw
        else:
            step = (raw - self._last_raw) % self.modulus
            if step >= self._half:
                step -= self.modulus
            self.value += step
        self._last_raw = raw
        return self.value
