"""The HIL GPS error model: what the emulated receivers get wrong, per axis (east, north).

Formation control needs the followers' positions relative to the leader, and GPS errors are
mostly common to nearby receivers (the same satellites, the same atmosphere, the same orbit
and clock errors). So a robot's position error here is

    error = shared(t) + own(t) + white

* ``shared(t)``: one slowly varying error for the whole scenario, the same for every robot,
  a first-order Gauss-Markov process per axis with standard deviation ``shared_sigma_m`` and
  correlation time ``shared_tau_s``; stepped exactly for any interval,
  ``x_{k+1} = exp(-dt/T) x_k + sigma sqrt(1 - exp(-2 dt/T)) n_k``, so its statistics do not
  depend on the sampling rate, and it starts from its stationary distribution.
* ``own(t)``: each receiver's own slowly varying error (multipath, its tracking loops and
  antenna), a Gauss-Markov process per axis with ``own_sigma_m`` and ``own_tau_s``, independent
  between receivers. It is why nearby receivers' errors are strongly correlated but not
  identical: the correlation of two receivers' errors on an axis is
  ``shared_sigma^2 / (shared_sigma^2 + own_sigma^2 + white_sigma^2)``.
* ``white``: each receiver's own noise, independent per fix and per axis.

Each receiver samples the shared process at its own fix times (``MnavEmulator``'s
``gps_phase_us``): receivers that fix at different epochs see it at different instants.
Differencing two robots' fixes cancels the shared part up to its change between their epochs;
what is left is both receivers' own and white errors.

Profiles (per horizontal axis, 1 sigma):

* ``standard`` (a single-frequency code receiver such as the MNAV100CA's): 1.0 m white per
  fix; 0.15 m of its own, 30 s correlation (multipath at its antenna, its tracking loops);
  3 m shared, 60 s correlation (orbits, satellite clocks, the ionosphere: common to receivers
  a few metres apart); velocity 0.1 m/s. Correlation between two robots' errors: 0.90; their
  relative position error is the own and white parts of both: per axis about 1.4 m per fix
  before any filtering, 0.21 m for the slow part that no filter removes (0.3 m in the plane).
* ``rtk`` (a carrier-phase fix against one base station a short baseline away): a rover's
  error against its base is what a datasheet gives, e.g. u-blox ZED-F9P's "0.01 m + 1 ppm
  CEP": a 1 cm CEP is 0.85 cm per axis, split as 0.5 cm white and 0.7 cm of its own with 30 s
  correlation (multipath); on top of it 2 cm shared, 600 s correlation (the base station's
  own position error, common to every rover on it); velocity 0.02 m/s. Correlation 0.84; two
  rovers' relative error 1.2 cm per axis.

Time is injected (``t_us`` of the simulated clock), randomness comes from generators the
scenario seeds, so a HIL run is repeatable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class GpsProfileError(ValueError):
    """An unknown profile name, a profile with out-of-range figures, or a robot model whose
    profile differs from the shared process it is given."""


class QueryTimeError(ValueError):
    """A query earlier than the previous one: the processes only move forward in time."""


@dataclass(frozen=True, slots=True)
class GpsProfile:
    """One receiver class's error figures (1-sigma, per horizontal axis)."""

    name: str
    white_sigma_m: float
    shared_sigma_m: float
    shared_tau_s: float
    velocity_sigma_mps: float
    own_sigma_m: float = 0.0
    own_tau_s: float = 10.0

    def __post_init__(self) -> None:
        for field in ("white_sigma_m", "shared_sigma_m", "velocity_sigma_mps", "own_sigma_m"):
            value = getattr(self, field)
            if not (math.isfinite(value) and value >= 0.0):
                raise GpsProfileError(f"{self.name}: {field} must be finite and >= 0, got {value!r}")
        for field in ("shared_tau_s", "own_tau_s"):
            value = getattr(self, field)
            if not (math.isfinite(value) and value > 0.0):
                raise GpsProfileError(f"{self.name}: {field} must be finite and > 0, got {value!r}")

    def correlation(self) -> float:
        """The correlation of two receivers' position errors on one axis (same instant)."""
        shared = self.shared_sigma_m ** 2
        total = shared + self.own_sigma_m ** 2 + self.white_sigma_m ** 2
        return shared / total if total > 0.0 else 0.0


PROFILES: dict[str, GpsProfile] = {
    "standard": GpsProfile("standard", white_sigma_m=1.0, shared_sigma_m=3.0, shared_tau_s=60.0,
                           velocity_sigma_mps=0.1, own_sigma_m=0.15, own_tau_s=30.0),
    "rtk": GpsProfile("rtk", white_sigma_m=0.005, shared_sigma_m=0.02, shared_tau_s=600.0,
                      velocity_sigma_mps=0.02, own_sigma_m=0.007, own_tau_s=30.0),
}


def profile(name: str) -> GpsProfile:
    """The profile called ``name``; an unknown name is a ``GpsProfileError``."""
    try:
        return PROFILES[name]
    except KeyError:
        raise GpsProfileError(f"unknown GPS profile {name!r}; known: {', '.join(PROFILES)}") from None


def gauss_markov_step(x: np.ndarray, dt_s: float, sigma: float, tau_s: float, n: np.ndarray) -> np.ndarray:
    """One exact step of a first-order Gauss-Markov process (stationary std ``sigma``,
    correlation time ``tau_s``) over ``dt_s`` with standard normal draws ``n``."""
    a = math.exp(-dt_s / tau_s)
    return a * x + sigma * math.sqrt(max(0.0, 1.0 - a * a)) * n


class SharedGpsError:
    """The error common to every robot of a scenario: one instance per scenario, queried by
    each robot's model at its fix times.

    Deterministic for a generator seed and a sequence of query times; the same time twice
    gives the same value (every robot fixing at that instant sees the same error); times must
    not decrease (``QueryTimeError``).
    """

    def __init__(self, profile: GpsProfile, rng: np.random.Generator) -> None:
        self.profile = profile
        self._rng = rng
        self._t_us: int | None = None
        self._x_m = np.zeros(2)

    def sample_m(self, t_us: int) -> tuple[float, float]:
        """The shared (east, north) error at ``t_us``."""
        p = self.profile
        if self._t_us is not None and t_us < self._t_us:
            raise QueryTimeError(f"shared GPS error asked at {t_us} us after {self._t_us} us")
        if p.shared_sigma_m > 0.0:
            if self._t_us is None:
                self._x_m = p.shared_sigma_m * self._rng.standard_normal(2)      # stationary start
            elif t_us > self._t_us:
                self._x_m = gauss_markov_step(self._x_m, (t_us - self._t_us) * 1e-6, p.shared_sigma_m,
                                              p.shared_tau_s, self._rng.standard_normal(2))
        self._t_us = t_us
        return float(self._x_m[0]), float(self._x_m[1])


class GpsErrorModel:
    """One robot's receiver: the scenario's shared error plus its own white noise.

    ``rng`` is the robot's own generator (seeded per robot by the scenario). Asking twice for
    the same time returns the same fix error; times must not decrease.
    """

    def __init__(self, profile: GpsProfile, shared: SharedGpsError, rng: np.random.Generator) -> None:
        if shared.profile != profile:
            raise GpsProfileError(f"robot profile {profile.name!r} differs from the shared process's "
                                  f"{shared.profile.name!r}")
        self.profile = profile
        self._shared = shared
        self._rng = rng
        self._last: tuple[int, tuple[float, float]] | None = None
        self._own_m = np.zeros(2)

    def error_m(self, t_us: int) -> tuple[float, float]:
        """The (east, north) position error of this robot's fix at ``t_us``."""
        if self._last is not None:
            if t_us < self._last[0]:
                raise QueryTimeError(f"GPS error asked at {t_us} us after {self._last[0]} us")
            if t_us == self._last[0]:
                return self._last[1]
        p = self.profile
        se, sn = self._shared.sample_m(t_us)
        if p.own_sigma_m > 0.0:
            if self._last is None:
                self._own_m = p.own_sigma_m * self._rng.standard_normal(2)       # stationary start
            else:
                self._own_m = gauss_markov_step(self._own_m, (t_us - self._last[0]) * 1e-6, p.own_sigma_m,
                                                p.own_tau_s, self._rng.standard_normal(2))
            se, sn = se + float(self._own_m[0]), sn + float(self._own_m[1])
        we, wn = p.white_sigma_m * self._rng.standard_normal(2)
        value = (se + float(we), sn + float(wn))
        self._last = (t_us, value)
        return value

    def velocity_error_mps(self) -> tuple[float, float]:
        """An (east, north) velocity error for one fix: white, ``velocity_sigma_mps`` per axis.
        A receiver's velocity comes from Doppler, which the slowly varying position error
        (atmosphere, orbits) does not enter, so the shared part is not differentiated into it."""
        ve, vn = self.profile.velocity_sigma_mps * self._rng.standard_normal(2)
        return float(ve), float(vn)
