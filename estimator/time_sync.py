"""Two-way clock synchronisation with another robot: its clock's offset from ours, and the
drift of that offset, from MAVLink TIMESYNC round trips.

Pure and time-injected: ``update(state, ts1_ns, tc1_ns, now_ns)`` takes one exchange (a
request sent at our ``ts1_ns``, answered with the other's ``tc1_ns``, the answer arriving at
our ``now_ns``), ``offset_us(state, local_now_us)`` answers; no clock is ever read.

One exchange is a *sample*: round trip ``rtt = now - ts1``, and the other's clock minus ours
at the round trip's midpoint

    offset = tc1 - (ts1 + now) / 2

Assumption: the latency is symmetric (the request took as long as the answer). The error of
one sample is half the asymmetry, ``(d_out - d_back) / 2``, never more than ``rtt / 2``. The
samples with the smallest round trip bound that error most tightly, so the estimate is fitted
over the ``fit_samples`` lowest-RTT samples of the last ``window_samples``, leaving out any
whose round trip exceeds the best one's by more than ``max_excess_rtt_s`` (25 ms, about one
50 Hz tick: the spread that stamping each end at its receive tick gives; a request or answer
that waited longer did so on one leg, in a buffer while the other robot started or behind a
busy machine's other processes, and its offset errs by half the wait: one sample of a second's
round trip would move a mean of five by 0.1 s, two of 50 ms a mean of five by 10 ms): a least-squares
line (offset and drift) when those samples span at least ``drift_span_s``, else their mean
offset with no drift. ``error_bound_us`` is half the largest round trip among the samples used:
each of them is within it of the truth whatever the asymmetry, and so is their mean (the fit at
their mean time); in practice the error is far smaller (with 20 ms each way plus an exponential
5 ms jitter per direction, under 3 ms: tests/test_time_sync.py). The drift is clamped to
``max_drift_ppm`` (real crystals: tens of ppm); a drift error shows as ``drift x`` the time
since the fitted samples' mean, so the window is kept to about a minute, and an estimate whose
newest sample is ``max_age_s`` (120 s) old is dropped: the other robot stopped answering.

Refused and counted: non-finite samples and round trips that are negative or longer than
``max_rtt_s`` (``refused``). A sample whose offset leaves the band ``estimate +- clock_jump_s``
is *suspect* and held: ``jump_confirm_samples`` consecutive suspects that agree with each other
mean a clock jumped, and the window is re-learnt from them (``clock_resets``); a suspect
followed by a normal sample was a corrupt stamp (``outliers``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace


class TimeSyncConfigError(ValueError):
    """A time-sync setting out of its range."""


@dataclass(frozen=True, slots=True)
class TimeSyncConfig:
    """How the estimator works; validated on construction.

    ``window_samples``: samples kept (at 1 Hz, the last 64 s). ``fit_samples``: the lowest-RTT
    ones the estimate is fitted over. ``min_samples``: samples needed before the first
    estimate. ``drift_span_s``: the time the fitted samples must span before a drift is fitted.
    ``max_drift_ppm``: the drift's clamp. ``max_rtt_s``: longer round trips are refused.
    ``max_excess_rtt_s``: samples whose round trip exceeds the best one's by more are not fitted.
    ``clock_jump_s`` and ``jump_confirm_samples``: the jump band and its confirmation.
    """

    window_samples: int = 64
    fit_samples: int = 16
    min_samples: int = 3
    drift_span_s: float = 20.0
    max_drift_ppm: float = 500.0
    max_rtt_s: float = 2.0
    max_excess_rtt_s: float = 0.025
    clock_jump_s: float = 0.5
    jump_confirm_samples: int = 3
    max_age_s: float = 120.0        # no answer for this long: no estimate (the caller falls back)

    def __post_init__(self) -> None:
        for name in ("window_samples", "fit_samples", "min_samples", "jump_confirm_samples"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise TimeSyncConfigError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("drift_span_s", "max_drift_ppm", "max_rtt_s", "max_excess_rtt_s", "clock_jump_s", "max_age_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise TimeSyncConfigError(f"{name} must be finite and > 0, got {value!r}")
        if self.fit_samples > self.window_samples or self.min_samples > self.window_samples:
            raise TimeSyncConfigError("fit_samples and min_samples must not exceed window_samples")


@dataclass(frozen=True, slots=True)
class Sample:
    """One exchange: its midpoint on our clock, the other's clock minus ours there, its round trip (us)."""

    local_us: float
    offset_us: float
    rtt_us: float


@dataclass(frozen=True, slots=True)
class Estimate:
    """The other's clock minus ours: ``offset_us`` at our ``local_us``, changing by
    ``drift_ppm`` (us per s); its error is within ``error_bound_us`` under any asymmetry."""

    local_us: float
    offset_us: float
    drift_ppm: float
    error_bound_us: float
    samples: int

    def at(self, local_now_us: float) -> float:
        return self.offset_us + self.drift_ppm * 1e-6 * (local_now_us - self.local_us)


@dataclass(frozen=True, slots=True)
class TimeSyncState:
    """Everything the estimator knows, frozen; ``update`` returns a new one. ``samples``: the
    accepted samples in the window, oldest first; ``estimate``: fitted over them (None before
    ``min_samples``); ``suspects``: pending samples outside the band."""

    config: TimeSyncConfig = TimeSyncConfig()
    samples: tuple[Sample, ...] = ()
    estimate: Estimate | None = None
    suspects: tuple[Sample, ...] = ()
    accepted: int = 0
    refused: int = 0
    outliers: int = 0
    clock_resets: int = 0


def sample(ts1_ns: float, tc1_ns: float, now_ns: float) -> Sample:
    """The sample of one exchange (times in ns: ours at the request and the answer, the other's)."""
    return Sample(0.5 * (ts1_ns + now_ns) * 1e-3, (tc1_ns - 0.5 * (ts1_ns + now_ns)) * 1e-3, (now_ns - ts1_ns) * 1e-3)


def fit(samples: tuple[Sample, ...], config: TimeSyncConfig) -> Estimate | None:
    """The estimate over ``samples`` (None if fewer than ``min_samples``)."""
    if len(samples) < config.min_samples:
        return None
    best = sorted(samples, key=lambda s: s.rtt_us)[:config.fit_samples]
    best = [s for s in best if s.rtt_us <= best[0].rtt_us + config.max_excess_rtt_s * 1e6]
    n = len(best)
    t_mean = sum(s.local_us for s in best) / n
    o_mean = sum(s.offset_us for s in best) / n
    span_us = max(s.local_us for s in best) - min(s.local_us for s in best)
    drift = 0.0
    if span_us >= config.drift_span_s * 1e6:
        stt = sum((s.local_us - t_mean) ** 2 for s in best)
        sto = sum((s.local_us - t_mean) * (s.offset_us - o_mean) for s in best)
        drift = max(-config.max_drift_ppm, min(config.max_drift_ppm, 1e6 * sto / stt))
    return Estimate(t_mean, o_mean, drift, 0.5 * max(s.rtt_us for s in best), n)


def _accept(state: TimeSyncState, samples: tuple[Sample, ...], **counts) -> TimeSyncState:
    samples = samples[-state.config.window_samples:]
    return replace(state, samples=samples, estimate=fit(samples, state.config), **counts)


def update(state: TimeSyncState, ts1_ns: float, tc1_ns: float, now_ns: float) -> TimeSyncState:
    """Take one exchange; return the new state (see the module docstring for what is refused)."""
    if not all(math.isfinite(v) for v in (ts1_ns, tc1_ns, now_ns)):
        return replace(state, refused=state.refused + 1)
    new = sample(ts1_ns, tc1_ns, now_ns)
    cfg = state.config
    if not 0.0 <= new.rtt_us <= cfg.max_rtt_s * 1e6:
        return replace(state, refused=state.refused + 1)
    band_us = cfg.clock_jump_s * 1e6
    if state.estimate is not None and abs(new.offset_us - state.estimate.at(new.local_us)) > band_us:
        suspects = state.suspects
        if suspects and abs(new.offset_us - suspects[0].offset_us) > band_us:
            suspects = ()                            # the earlier suspects disagree: start afresh
        suspects = suspects + (new,)
        outliers = state.outliers + len(state.suspects) + 1 - len(suspects)
        if len(suspects) < cfg.jump_confirm_samples:
            return replace(state, suspects=suspects, outliers=outliers)
        return _accept(state, suspects, suspects=(), outliers=outliers, accepted=state.accepted + len(suspects),
                       clock_resets=state.clock_resets + 1)
    return _accept(state, state.samples + (new,), suspects=(), outliers=state.outliers + len(state.suspects),
                   accepted=state.accepted + 1)


def offset_us(state: TimeSyncState, local_now_us: float) -> float | None:
    """The other's clock minus ours at our ``local_now_us`` (None before ``min_samples``, and
    once the newest sample is ``max_age_s`` old: the other has stopped answering, and the
    drift's error grows with the time since)."""
    e = state.estimate
    if e is None or local_now_us - state.samples[-1].local_us > state.config.max_age_s * 1e6:
        return None
    return e.at(local_now_us)


def report(state: TimeSyncState) -> dict:
    """The estimator's record for a summary: its counters, the estimate, and the samples in the
    window (our clock's time, offset and round trip, us) with which were fitted."""
    e = state.estimate
    return {"accepted": state.accepted, "refused": state.refused, "outliers": state.outliers,
            "clock_resets": state.clock_resets,
            "estimate": None if e is None else {"offset_us": e.offset_us, "drift_ppm": e.drift_ppm,
                                                "error_bound_us": e.error_bound_us, "samples": e.samples},
            "samples": [[s.local_us, s.offset_us, s.rtt_us] for s in state.samples]}
