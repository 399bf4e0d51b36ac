"""The robot's parameters from a commissioning drive, each with a 95 % interval and a fit quality.

A commissioning drive is a set of designed manoeuvres in an open area, recorded at every control
tick: what the robot commanded and what its navigation filter estimated. Each function here
turns such a record into parameters (an :class:`Estimate` each: value, 95 % interval, quality,
the samples used) or refuses a parameter, with the reason, where the data cannot support it.
Pure: numpy arrays in, frozen dataclasses out. Inputs of the wrong shape or with non-finite
values raise ValueError naming the argument; no value is ever NaN.

Grid intervals. Where a parameter is found by a search over a grid of candidates (latencies,
time constants, dead bands), the interval is a likelihood-ratio (profile) interval: every
candidate whose residual sum of squares is at most ``SS_min * (1 + 3.84 / (n - p))`` is inside
(n residuals, p parameters in all, 3.84 the 95 % point of chi-square with one degree of
freedom), and the interval is [min, max] of those candidates, widened by a grid step at each end
(the grid's resolution: a parameter is not known finer than it; not below zero for a grid that
starts at zero or above). An interval that reaches
both ends of its grid means the data do not pin the parameter down, and it is refused. The
intervals of the parameters fitted linearly (gain, trim, mass, resistances) are taken at the best
grid candidate and so hold when the grid parameters are well pinned down, as a designed
manoeuvre makes them. Residuals correlated in time widen every interval (the end of this docstring).

Steering (:func:`fit_steering`). Each command u acts from its sample's time until the next one
(zero-order hold). The wheels' angle is ``phi(t) = g * lag(u)(t - D) + trim``, ``lag`` the
first-order lag of time constant tau (``dphi/dt = (u - phi) / tau``, at rest at the first
command before it), D the actuation latency. The measured angle is
``psi = atan(yaw_rate * L / speed)`` at the samples with speed >= ``min_speed_mps``. For every
(D, tau) on the grids the lag is run exactly for the held commands (``y[k+1] = a y[k] +
(1 - a) u[k]``, ``a = exp(-dt / tau)``), read D earlier by linear interpolation between
samples (at the first command before the record starts), and g and trim follow by linear least
squares; the candidate with the least residual sum of squares is the estimate. g and trim: +-1.96
standard errors from the least-squares covariance at that candidate, with sigma^2 = SS / (n - 4).
D and tau: grid intervals (p = 4). Quality: R^2 of the best fit. All four are refused when fewer
than 50 samples have the speed, the command's spread over them is below ``min_excitation_rad``,
or R^2 < 0.5; D or tau alone when its interval spans its whole grid.

Drive (:func:`fit_drive`). Driving forward (speed >= ``min_speed_mps``),
``m a = dz(tau) / r - F - c v`` with ``dz(tau) = sign(tau) max(|tau| - b T, 0) / (1 - b)``, the
ESC's dead band b a fraction of the torque limit T, tau the command acting then: each command
held from its sample until the next, acting a latency D later (the ESC's own, which need not be
the steering's: no servo frame). Written as ``a = k dz(tau) - F/m - (c/m) v`` with
``k = 1 / (m r)``, it is linear least squares in (k, F/m, c/m) for each (D, b) candidate: D on
its grid, b on its grid refined tenfold about each D's best b (the operating torques lie far
above a band of a few % of the limit, so one step of b's grid moves the mass and resistances by
more than their own intervals). The least residual sum of squares wins, and ``m = 1 / (k r)``,
``F = (F/m) m``, ``c = (c/m) m``. Each candidate's intervals come from its least-squares
covariance, with sigma^2 = SS / (n - p) and p = 4 (k, F/m, c/m and b; 5 with a latency grid):
m from the 95 % interval of k, ``k +- 1.96 sigma_k``, mapped through ``1 / (k r)`` (asymmetric);
F and c +-1.96 standard errors by the delta method (their gradients in (k, F/m, c/m) through
the full covariance). The stated interval of each is the union of the intervals of every
(D, b) candidate inside the profile threshold: what the data leave open of D and b widens the
mass and resistances (a torque ramp read 10 ms late moves the mass by about 1 %). b: the
extent of the candidates inside, widened by the fine step. Quality: R^2 of the acceleration
fit. All are refused when fewer than 50 samples drive forward, the torque spread is below 5 % of
the limit, R^2 < 0.5, or the torque's effect is not resolved (``k - 1.96 sigma_k <= 0``) at any
candidate inside. When the speed's spread is below 0.3 m/s the viscous term cannot be told from
the constant one: c is refused and F is fitted with c = 0 (F then holds the whole resistance at
the speed driven; p = 3). b is refused when the candidates inside span its whole grid or when no
sample's |tau| lies within 3 grid steps (``3 * step * T``, the larger grid step next to b) of
the dead band's edge ``b T``: the edge was never driven near, and b would rest on the model's
form alone.

Wheel radius (:func:`fit_wheel_radius`). Over each stretch the radius is ``r0 * gps / wheel``
(the configured radius times the GPS distance over the encoder's distance); the stretches are
combined weighted by wheel distance, which is ``r0 * sum(gps) / sum(wheel)``. Each stretch's GPS
distance has an error of sigma ``sqrt(2) * gps_sigma_m`` (its two end points), independent
between stretches, so the combined ratio has sigma ``sqrt(2 N) gps_sigma_m / sum(wheel)`` for N
stretches. With two stretches or more, the standard error of the weighted mean from the
stretches' own scatter, ``sqrt(N / (N - 1) sum(w_i^2 (q_i - q)^2)) / sum(w)`` (q_i = gps_i /
wheel_i, w_i = wheel_i, q the combined ratio), replaces it when it is larger (an error the GPS
does not explain: slip, a bad stretch). The interval is +-1.96 of that, times r0. Quality: the
GPS's sigma over the one used (1 when the stretches agree as well as the GPS allows, less when
they scatter more). Refused when the wheel distance is under 20 m in total or any distance is
not positive.

GPS latency (:func:`fit_gps_latency`). A fix stamped at t carries the velocity the robot had at
``t - latency``. Its speed (the velocity's magnitude) is compared with the robot's own speed
(the wheels') read each candidate latency earlier (linear interpolation), times a scale fitted
with it (the wheels' radius may still be off); the least residual sum of squares wins. Only
the fixes whose shifted times lie within the track for every candidate are used. The speed's
changes time it (a robot at one speed shows no latency: refused when the track's speed changes
by less than 0.5 m/s over the fixes); positions are not used, so the dead reckoning's drift
does not enter. Interval: a grid interval with p = 2, the residuals' correlation counted over
10 fixes. Quality: R^2 of the speed fit. Refused when fewer than 20 fixes are usable, or the
interval spans the whole grid.

Correlated residuals. Every interval above is widened by the residuals' correlation in time
(``_inflation``: the long-run variance over the variance, Bartlett's weights over 50 lags):
the variances of the linear parameters are multiplied by it and the grid thresholds' 3.84 too,
so residuals that are smoothed, drift or carry a small misfit of the model count as the fewer
independent samples they are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

_Z95 = 1.96               # two-sided 95 % point of the normal distribution
_CHI2_95 = 3.84           # 95 % point of chi-square, one degree of freedom
_MIN_SAMPLES = 50         # steering and drive fits
_MIN_R2 = 0.5
_MIN_TORQUE_SPREAD = 0.05          # of the torque limit
_MIN_SPEED_SPREAD_MPS = 0.3
_EDGE_STEPS = 3                    # dead band grid steps around the edge that must hold a sample
_MIN_WHEEL_DISTANCE_M = 20.0
_MIN_FIXES = 20
_MIN_SPEED_CHANGE_MPS = 0.5
_INFLATION_LAGS = 50               # residual autocorrelation lags counted (1 s of 50 Hz samples)


@dataclass(frozen=True)
class Estimate:
    """One parameter: its value and 95 % interval, or the reason the data cannot support it."""

    value: float | None            # None when refused
    low: float | None              # the 95 % interval
    high: float | None
    quality: float | None          # R^2 of the fit it comes from (see the module's docstring)
    samples: int                   # the samples the fit used
    refused: str | None = None     # why the data cannot support it (None: an estimate)

    @property
    def ok(self) -> bool:
        """True when this is an estimate (not refused)."""
        return self.refused is None

    def contains(self, x: float) -> bool:
        """Whether x lies in the 95 % interval (False when refused)."""
        if not self.ok or self.low is None or self.high is None:
            return False
        return self.low <= x <= self.high


# ---------------------------------------------------------------------------------------------
# input checks and shared pieces

def _vector(name: str, x: object, like: tuple[str, int] | None = None) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {a.shape}")
    if like is not None and a.size != like[1]:
        raise ValueError(f"{name}: expected {like[1]} values (as many as {like[0]}), got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return a


def _times(name: str, x: object) -> np.ndarray:
    t = _vector(name, x)
    if t.size >= 2 and not np.all(np.diff(t) > 0.0):
        raise ValueError(f"{name}: times must be strictly increasing")
    return t


def _grid(name: str, x: object, *, positive: bool = False, below_one: bool = False) -> np.ndarray:
    g = _vector(name, x)
    if g.size == 0:
        raise ValueError(f"{name}: the grid is empty")
    if g.size >= 2 and not np.all(np.diff(g) > 0.0):
        raise ValueError(f"{name}: the grid must be strictly increasing")
    if positive and g[0] <= 0.0:
        raise ValueError(f"{name}: the grid must be positive")
    if below_one and (g[0] < 0.0 or g[-1] >= 1.0):
        raise ValueError(f"{name}: the grid must lie in [0, 1)")
    return g


def _scalar(name: str, x: object, *, positive: bool = False, nonnegative: bool = False) -> float:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {x!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name}: must be finite, got {v}")
    if positive and v <= 0.0:
        raise ValueError(f"{name}: must be positive, got {v}")
    if nonnegative and v < 0.0:
        raise ValueError(f"{name}: must not be negative, got {v}")
    return v


def _refused(reason: str, samples: int, quality: float | None = None) -> Estimate:
    return Estimate(None, None, None, quality, samples, reason)


def _estimate(value: float, low: float, high: float, quality: float, samples: int) -> Estimate:
    if not all(math.isfinite(v) for v in (value, low, high, quality)):
        return _refused("the fit is numerically degenerate", samples)
    return Estimate(float(value), float(low), float(high), float(quality), samples)


def _profile_threshold(ss_min: float, n: int, p: int, inflation: float = 1.0) -> float:
    return ss_min * (1.0 + _CHI2_95 * inflation / (n - p))


def _inflation(resid: np.ndarray, lags: int = _INFLATION_LAGS) -> float:
    """How much more the residuals' mean wanders than white noise's would: the long-run variance
    over the variance, ``1 + 2 sum_k (1 - k / (L + 1)) rho_k`` over lags 1..L (Bartlett's
    weights; at least 1). Residuals correlated in time (a smoothed signal, a drifting GPS
    error, a model's small misfit) carry fewer independent samples than they number: every
    interval is widened by it."""
    r = np.asarray(resid, float) - float(np.mean(resid))
    n = r.size
    var = float(r @ r) / n if n else 0.0
    if n < 4 or var <= 0.0:
        return 1.0
    total = 1.0
    for k in range(1, min(lags, n // 2) + 1):
        rho = float(r[:-k] @ r[k:]) / (n * var)
        total += 2.0 * (1.0 - k / (lags + 1.0)) * rho
    return max(total, 1.0)


def _grid_interval(grid: np.ndarray, inside: np.ndarray) -> tuple[float, float, bool]:
    """[min, max] of the grid points inside, widened by a grid step at each end (not below zero
    for a non-negative grid); and whether the inside points reach both ends of the grid."""
    idx = np.flatnonzero(inside)
    lo, hi = int(idx[0]), int(idx[-1])
    if grid.size == 1:
        return float(grid[0]), float(grid[0]), True
    step_lo = grid[lo] - grid[lo - 1] if lo > 0 else grid[1] - grid[0]
    step_hi = grid[hi + 1] - grid[hi] if hi < grid.size - 1 else grid[-1] - grid[-2]
    low = float(grid[lo] - step_lo)
    high = float(grid[hi] + step_hi)
    if grid[0] >= 0.0:
        low = max(low, 0.0)
    return low, high, lo == 0 and hi == grid.size - 1


def _step_at(grid: np.ndarray, i: int) -> float:
    """The larger of the grid's steps next to point i (0 for a single point)."""
    if grid.size < 2:
        return 0.0
    return float(max(grid[i] - grid[i - 1] if i > 0 else 0.0, grid[i + 1] - grid[i] if i < grid.size - 1 else 0.0))


def _r2(ss: float, ss_tot: float) -> float:
    """1 - SS / SS_tot, within [0, 1] (0 when there is no variation to explain)."""
    return min(max(1.0 - ss / ss_tot, 0.0), 1.0) if ss_tot > 0.0 else 0.0


# ---------------------------------------------------------------------------------------------
# steering

def _lag_all(t: np.ndarray, u: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """The first-order lag of the held commands at the sample times, one row per tau, exact for
    the zero-order hold; at rest at the first command."""
    a = np.exp(-np.diff(t)[None, :] / taus[:, None])        # (taus, n - 1)
    b = (1.0 - a) * u[None, :-1]
    y = np.empty((taus.size, t.size))
    y[:, 0] = u[0]
    prev = y[:, 0]
    for k in range(t.size - 1):
        prev = a[:, k] * prev + b[:, k]
        y[:, k + 1] = prev
    return y


def _read_earlier(t: np.ndarray, y: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Rows of y (sampled at t) read at the times ``at`` by linear interpolation; before t[0]
    the first value, after t[-1] the last."""
    idx = np.clip(np.searchsorted(t, at, side="right") - 1, 0, t.size - 2)
    frac = np.clip((at - t[idx]) / (t[idx + 1] - t[idx]), 0.0, 1.0)
    return y[:, idx] * (1.0 - frac) + y[:, idx + 1] * frac


def steering_prediction(t_s: np.ndarray, steer_cmd_rad: np.ndarray, gain: float, trim_rad: float, tau_s: float,
                        latency_s: float) -> np.ndarray:
    """The steering angle the fitted model gives at ``t_s``: the commands held, lagged by
    ``tau_s``, ``latency_s`` late, times ``gain`` plus ``trim_rad``."""
    t, u = np.asarray(t_s, float), np.asarray(steer_cmd_rad, float)
    return gain * _read_earlier(t, _lag_all(t, u, np.asarray([tau_s])), t - latency_s)[0] + trim_rad


def fit_steering(t_s: np.ndarray, steer_cmd_rad: np.ndarray, speed_mps: np.ndarray, yaw_rate_radps: np.ndarray,
                 length_m: float, *, latencies_s: np.ndarray = np.arange(0.0, 0.1205, 0.001),
                 taus_s: np.ndarray = np.geomspace(0.05, 0.8, 160), min_speed_mps: float = 0.5,
                 min_excitation_rad: float = 0.01) -> dict[str, Estimate]:
    """Steering gain, trim, servo time constant and actuation latency from commanded steering,
    speed and yaw rate (keys ``steer_gain``, ``steer_trim_rad``, ``steer_tau_s``,
    ``actuation_latency_s``); the model and intervals are in the module's docstring."""
    t = _times("t_s", t_s)
    u = _vector("steer_cmd_rad", steer_cmd_rad, ("t_s", t.size))
    v = _vector("speed_mps", speed_mps, ("t_s", t.size))
    w = _vector("yaw_rate_radps", yaw_rate_radps, ("t_s", t.size))
    wheelbase_m = _scalar("length_m", length_m, positive=True)
    delays = _grid("latencies_s", latencies_s)
    taus = _grid("taus_s", taus_s, positive=True)
    v_min = _scalar("min_speed_mps", min_speed_mps, positive=True)
    excitation = _scalar("min_excitation_rad", min_excitation_rad, nonnegative=True)
    keys = ("steer_gain", "steer_trim_rad", "steer_tau_s", "actuation_latency_s")

    sel = v >= v_min
    n = int(np.count_nonzero(sel))

    def refuse_all(reason: str, quality: float | None = None) -> dict[str, Estimate]:
        return {k: _refused(reason, n, quality) for k in keys}

    if n < _MIN_SAMPLES:
        return refuse_all(f"only {n} samples at speed >= {v_min:g} m/s (need {_MIN_SAMPLES})")
    spread = float(np.ptp(u[sel]))
    if spread < excitation:
        return refuse_all(f"the steering command spans {spread:.4g} rad at speed (need {excitation:g} rad): "
                          "no excitation")
    psi = np.arctan(w[sel] * wheelbase_m / v[sel])
    psi_c = psi - psi.mean()
    ss_tot = float(psi_c @ psi_c)

    y = _lag_all(t, u, taus)                                 # (taus, n_all)
    ts = t[sel]
    ss = np.empty((delays.size, taus.size))
    for i, d in enumerate(delays):
        x = _read_earlier(t, y, ts - d)                      # (taus, n)
        xc = x - x.mean(axis=1, keepdims=True)
        sxx = np.einsum("ij,ij->i", xc, xc)
        sxy = xc @ psi_c
        with np.errstate(divide="ignore", invalid="ignore"):
            explained = np.where(sxx > 0.0, sxy * sxy / sxx, 0.0)
        ss[i] = np.maximum(ss_tot - explained, 0.0)
    i_best, j_best = np.unravel_index(int(np.argmin(ss)), ss.shape)

    x = _read_earlier(t, y[j_best:j_best + 1], ts - delays[i_best])[0]
    design = np.column_stack([x, np.ones(n)])
    coef, *_ = np.linalg.lstsq(design, psi, rcond=None)
    resid = psi - design @ coef
    ss_min = float(resid @ resid)
    r2 = _r2(ss_min, ss_tot)
    if not r2 >= _MIN_R2:
        return refuse_all(f"the model explains too little of the steering angle (R^2 = {r2:.3f} < {_MIN_R2})",
                          r2 if math.isfinite(r2) else None)
    p = 4
    inflation = _inflation(resid)
    sigma2 = ss_min / (n - p) * inflation
    try:
        cov = sigma2 * np.linalg.inv(design.T @ design)
    except np.linalg.LinAlgError:
        return refuse_all("the lagged command is constant over the samples: no excitation")
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    out = {
        "steer_gain": _estimate(coef[0], coef[0] - _Z95 * se[0], coef[0] + _Z95 * se[0], r2, n),
        "steer_trim_rad": _estimate(coef[1], coef[1] - _Z95 * se[1], coef[1] + _Z95 * se[1], r2, n),
    }
    inside = ss <= max(_profile_threshold(ss_min, n, p, inflation), float(ss[i_best, j_best]))
    for key, grid, mask, best, unit in (("steer_tau_s", taus, inside.any(axis=0), taus[j_best], "s"),
                                        ("actuation_latency_s", delays, inside.any(axis=1), delays[i_best], "s")):
        low, high, both = _grid_interval(grid, mask)
        if both:
            out[key] = _refused(f"not pinned down: fits within the 95 % threshold span the whole grid "
                                f"{grid[0]:g}..{grid[-1]:g} {unit}", n, r2)
        else:
            out[key] = _estimate(best, low, high, r2, n)
    return {k: out[k] for k in keys}


# ---------------------------------------------------------------------------------------------
# drive

def _dead_zone(tau: np.ndarray, band_n_m: float, b: float) -> np.ndarray:
    return np.sign(tau) * np.maximum(np.abs(tau) - band_n_m, 0.0) / (1.0 - b)


def fit_drive(t_s: np.ndarray, torque_cmd_n_m: np.ndarray, speed_mps: np.ndarray, accel_mps2: np.ndarray,
              wheel_radius_m: float, torque_limit_n_m: float, *, deadbands: np.ndarray = np.linspace(0.0, 0.1, 41),
              latencies_s: np.ndarray = np.zeros(1), use: np.ndarray | None = None,
              min_speed_mps: float = 0.2) -> dict[str, Estimate]:
    """Effective mass, rolling and viscous resistance and the ESC's dead band (a fraction of the
    torque limit) from commanded torque, speed and acceleration driving forward (keys
    ``effective_mass_kg``, ``rolling_resistance_n``, ``viscous_resistance_n_per_mps``,
    ``drive_deadband``); each command acts, held, one of ``latencies_s`` after its sample (the
    ESC's latency, profiled with the dead band); ``use``: the samples to fit (all by default).
    The model and intervals are in the module's docstring."""
    t = _times("t_s", t_s)
    cmd = _vector("torque_cmd_n_m", torque_cmd_n_m, ("t_s", t.size))
    v = _vector("speed_mps", speed_mps, ("t_s", t.size))
    a = _vector("accel_mps2", accel_mps2, ("t_s", t.size))
    r = _scalar("wheel_radius_m", wheel_radius_m, positive=True)
    limit = _scalar("torque_limit_n_m", torque_limit_n_m, positive=True)
    bands = _grid("deadbands", deadbands, below_one=True)
    lags = _grid("latencies_s", latencies_s)
    if lags[0] < 0.0:
        raise ValueError("latencies_s: the grid must not be negative")
    v_min = _scalar("min_speed_mps", min_speed_mps, nonnegative=True)
    keys = ("effective_mass_kg", "rolling_resistance_n", "viscous_resistance_n_per_mps", "drive_deadband")
    if use is None:
        use = np.ones(t.size, bool)
    use = np.asarray(use, bool)
    if use.shape != t.shape:
        raise ValueError(f"use: expected {t.size} flags (as many as t_s), got shape {use.shape}")

    sel = use & (v >= v_min)
    n = int(np.count_nonzero(sel))

    def refuse_all(reason: str, quality: float | None = None) -> dict[str, Estimate]:
        return {k: _refused(reason, n, quality) for k in keys}

    if n < _MIN_SAMPLES:
        return refuse_all(f"only {n} samples driving forward at >= {v_min:g} m/s (need {_MIN_SAMPLES})")
    # the torque acting at each sample for each latency: the last command sent that long before
    # (held; before the record's start, its first)
    acting = [cmd[np.clip(np.searchsorted(t, t - d, side="right") - 1, 0, t.size - 1)][sel] for d in lags]
    v, a = v[sel], a[sel]
    torque_spread = float(np.ptp(acting[0]))
    if torque_spread < _MIN_TORQUE_SPREAD * limit:
        return refuse_all(f"the torque spans {torque_spread:.3g} N m (need {_MIN_TORQUE_SPREAD:.0%} of the "
                          f"{limit:g} N m limit): fewer than two clearly different levels")
    speed_spread = float(np.ptp(v))
    viscous = speed_spread >= _MIN_SPEED_SPREAD_MPS

    columns = [np.zeros(n), -np.ones(n)] + ([-v] if viscous else [])
    design = np.column_stack(columns)
    a_c = a - a.mean()
    ss_tot = float(a_c @ a_c)
    p = design.shape[1] + 1 + (lags.size > 1)

    def at(j: int, b: float) -> tuple[np.ndarray, float, np.ndarray]:
        """The linear fit at latency j and dead band b: coefficients, residual sum of squares, residuals."""
        design[:, 0] = _dead_zone(acting[j], b * limit, b)
        coef, *_ = np.linalg.lstsq(design, a, rcond=None)
        res = a - design @ coef
        return coef, float(res @ res), res

    # every (latency, band) candidate: the band's grid, refined about each latency's best (the
    # operating torques lie far above a band of a few % of the limit, so one step of the grid
    # moves the mass and resistances by more than their own intervals)
    cands: list[tuple[int, float]] = []
    fits = []
    for j in range(lags.size):
        coarse = [at(j, float(b)) for b in bands]
        i = int(np.argmin([f[1] for f in coarse]))
        step = _step_at(bands, i)
        fine = np.linspace(max(bands[i] - step, bands[0]), min(bands[i] + step, bands[-1]), 21)
        extra = np.setdiff1d(fine, bands)
        cands += [(j, float(b)) for b in bands] + [(j, float(b)) for b in extra]
        fits += coarse + [at(j, float(b)) for b in extra]
    ss = np.array([f[1] for f in fits])
    i_best = int(np.argmin(ss))
    j_best, b_best = cands[i_best]
    coef, ss_min, res = fits[i_best]
    r2 = _r2(ss_min, ss_tot)
    if not r2 >= _MIN_R2:
        return refuse_all(f"the model explains too little of the acceleration (R^2 = {r2:.3f} < {_MIN_R2})",
                          r2 if math.isfinite(r2) else None)
    inflation = _inflation(res)
    inside = ss <= max(_profile_threshold(ss_min, n, p, inflation), ss_min)

    def intervals(i: int) -> dict[str, tuple[float, float, float]] | str:
        """(value, low, high) of the mass and resistances at candidate i, or why they fail."""
        c, ss_i, _ = fits[i]
        j, b = cands[i]
        design[:, 0] = _dead_zone(acting[j], b * limit, b)
        try:
            cov = ss_i / (n - p) * inflation * np.linalg.inv(design.T @ design)
        except np.linalg.LinAlgError:
            return "the regressors are degenerate (torque above the dead band never varies)"
        k = float(c[0])
        sk = math.sqrt(max(float(cov[0, 0]), 0.0))
        k_lo, k_hi = k - _Z95 * sk, k + _Z95 * sk
        if not k_lo > 0.0:
            return (f"the torque's effect on the acceleration is not resolved (k = {k:.3g} +- "
                    f"{_Z95 * sk:.2g} per N m s^2)")
        mass_kg = 1.0 / (k * r)

        def through_mass(col: int) -> tuple[float, float, float]:
            """coef[col] * mass and its 1.96-sigma interval by the delta method."""
            grad = np.zeros(len(c))
            grad[0] = -c[col] / (k * k * r)
            grad[col] = 1.0 / (k * r)
            value, half = float(c[col]) * mass_kg, _Z95 * math.sqrt(max(float(grad @ cov @ grad), 0.0))
            return value, value - half, value + half

        found = {"effective_mass_kg": (mass_kg, 1.0 / (k_hi * r), 1.0 / (k_lo * r)),
                 "rolling_resistance_n": through_mass(1)}
        if viscous:
            found["viscous_resistance_n_per_mps"] = through_mass(2)
        return found

    best = intervals(i_best)
    if isinstance(best, str):
        return refuse_all(best, r2)
    spans = {key: [lo, hi] for key, (_, lo, hi) in best.items()}
    for i in np.flatnonzero(inside):
        other = intervals(int(i))
        if isinstance(other, str):
            return refuse_all(f"{other} at a latency and dead band inside their intervals", r2)
        for key, (_, lo, hi) in other.items():
            spans[key] = [min(spans[key][0], lo), max(spans[key][1], hi)]
    out = {key: _estimate(best[key][0], *spans[key], r2, n) for key in best}
    if not viscous:
        out["viscous_resistance_n_per_mps"] = _refused(
            f"the speed spans only {speed_spread:.3g} m/s (need {_MIN_SPEED_SPREAD_MPS:g} m/s): viscous and "
            "rolling resistance cannot be told apart (rolling resistance fitted with none)", n, r2)

    # the band's interval: the bands of every candidate inside, widened by the fine step
    inside_b = np.array([cands[i][1] for i in np.flatnonzero(inside)])
    step = _step_at(bands, int(np.argmin(np.abs(bands - b_best))))
    fine_step = step / 10.0
    low, high = max(float(inside_b.min()) - fine_step, 0.0), float(inside_b.max()) + fine_step
    both = inside_b.min() <= bands[0] and inside_b.max() >= bands[-1]
    near_edge = int(np.count_nonzero(np.abs(np.abs(acting[j_best]) - b_best * limit) <= _EDGE_STEPS * step * limit))
    if both:
        out["drive_deadband"] = _refused(f"not pinned down: fits within the 95 % threshold span the whole grid "
                                         f"{bands[0]:g}..{bands[-1]:g}", n, r2)
    elif near_edge == 0:
        out["drive_deadband"] = _refused(f"no torque command within {_EDGE_STEPS} grid steps of the dead band's "
                                         f"edge ({b_best * limit:.3g} N m): the edge was not driven near", n, r2)
    else:
        out["drive_deadband"] = _estimate(b_best, low, high, r2, n)
    return {key: out[key] for key in keys}


# ---------------------------------------------------------------------------------------------
# wheel radius

def fit_wheel_radius(segments: Sequence[tuple[float, float]], configured_radius_m: float,
                     gps_sigma_m: float) -> Estimate:
    """The wheel radius from stretches of ``(wheel_distance_m, gps_distance_m)``, the encoder's
    distance at ``configured_radius_m`` and the GPS's over the same stretch."""
    try:
        seg = np.asarray(segments, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("segments: expected a sequence of (wheel_distance_m, gps_distance_m) pairs") from None
    if seg.size == 0:
        seg = seg.reshape(0, 2)
    if seg.ndim != 2 or seg.shape[1] != 2:
        raise ValueError(f"segments: expected (wheel_distance_m, gps_distance_m) pairs, got shape {seg.shape}")
    if not np.all(np.isfinite(seg)):
        raise ValueError("segments: contains non-finite values")
    r0 = _scalar("configured_radius_m", configured_radius_m, positive=True)
    sigma = _scalar("gps_sigma_m", gps_sigma_m, nonnegative=True)
    count = int(seg.shape[0])
    if np.any(seg <= 0.0):
        return _refused("a stretch's wheel or GPS distance is not positive", count)
    wheel, gps = seg[:, 0], seg[:, 1]
    total = float(wheel.sum())
    if total < _MIN_WHEEL_DISTANCE_M:
        return _refused(f"only {total:.3g} m of wheel distance (need {_MIN_WHEEL_DISTANCE_M:g} m)", count)
    q = float(gps.sum()) / total
    sigma_gps = math.sqrt(2.0 * count) * sigma / total
    sigma_spread = 0.0
    if count >= 2:
        ratios = gps / wheel
        sigma_spread = math.sqrt(count / (count - 1) * float(np.sum((wheel * (ratios - q)) ** 2))) / total
    used = max(sigma_gps, sigma_spread)
    quality = sigma_gps / used if used > 0.0 else 1.0
    half = _Z95 * used * r0
    return _estimate(r0 * q, r0 * q - half, r0 * q + half, quality, count)


# ---------------------------------------------------------------------------------------------
# GPS latency

def fit_gps_latency(t_fix_s: np.ndarray, fix_speed_mps: np.ndarray, t_track_s: np.ndarray,
                    track_speed_mps: np.ndarray, *, latencies_s: np.ndarray = np.arange(0.0, 0.3001, 0.0025)) -> Estimate:
    """The GPS's latency: how long before its time stamp a fix's velocity was the robot's,
    against the robot's own speed (the wheels')."""
    tf = _times("t_fix_s", t_fix_s)
    fs = _vector("fix_speed_mps", fix_speed_mps, ("t_fix_s", tf.size))
    tt = _times("t_track_s", t_track_s)
    ts = _vector("track_speed_mps", track_speed_mps, ("t_track_s", tt.size))
    lats = _grid("latencies_s", latencies_s)

    if tt.size < 2:
        return _refused(f"the track has {tt.size} samples (need 2 or more)", 0)
    use = (tf - lats[-1] >= tt[0]) & (tf - lats[0] <= tt[-1])
    n = int(np.count_nonzero(use))
    if n < _MIN_FIXES:
        return _refused(f"only {n} fixes within the track's time span (need {_MIN_FIXES})", n)
    tf, fs = tf[use], fs[use]
    span = (tt >= tf[0] - lats[-1]) & (tt <= tf[-1] - lats[0])
    change = float(np.ptp(ts[span])) if np.any(span) else 0.0
    if change < _MIN_SPEED_CHANGE_MPS:
        return _refused(f"the speed changed by {change:.3g} m/s over the fixes (need {_MIN_SPEED_CHANGE_MPS:g}): "
                        "nothing to time", n)
    at = tf[None, :] - lats[:, None]                          # (lats, n)
    x = np.interp(at.ravel(), tt, ts).reshape(at.shape)
    sxx = np.einsum("ln,ln->l", x, x)
    sxy = x @ fs
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(sxx > 0.0, sxy / sxx, 0.0)
    ss = np.maximum(float(fs @ fs) - scale * sxy, 0.0)
    i_best = int(np.argmin(ss))
    ss_min = float(ss[i_best])
    fs_c = fs - fs.mean()
    r2 = _r2(ss_min, float(fs_c @ fs_c))
    p = 2
    inflation = _inflation(fs - scale[i_best] * x[i_best], _INFLATION_LAGS // 5)
    inside = ss <= max(_profile_threshold(ss_min, n, p, inflation), ss_min)
    low, high, both = _grid_interval(lats, inside)
    if both:
        return _refused(f"not pinned down: fits within the 95 % threshold span the whole grid "
                        f"{lats[0]:g}..{lats[-1]:g} s", n, r2)
    return _estimate(float(lats[i_best]), low, high, r2, n)
