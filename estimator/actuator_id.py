"""The robot's own steering actuator, identified from its own sensors: how late a steering
command reaches the wheels and how fast the servo follows it.

A configuration carries a nominal servo time constant (``[vehicle] steer_tau_s``) and
actuation latency (``actuation_latency_s``); a real servo, ESC and PWM frame differ from both,
and the laws' steering loops are fast enough (several rad/s of bandwidth) that tens of
milliseconds of latency they do not know about, or a servo twice as fast as they think, turn
them into a limit cycle. So the robot measures both while it drives.

Model: the wheels' angle is the first-order lag (23) of the commanded angle ``latency_s``
late, phi = lag_tau(u)(t - D), and the yaw rate the car-like w = g v tan(phi) / L + c (g and
c absorb an understeering body, the steering's gain error and trim, and the gyro's bias).
The commands are held for a control period (zero-order hold), so each candidate tau's lag is
run exactly on the commands as they are sent, each tick, one vector update for all
candidates; delay and lag commute, so each candidate D is that output read D before the
time each yaw rate was measured (its IMU sample's own time, not the tick's: a sample up to a
packet period old would otherwise add its age to the latency; linear interpolation between
ticks). Every ``every_s`` the candidates (tau x D grid) are
fitted to the measured yaw rate over the last ``window_s`` (least squares in g and c, one
closed form per candidate) and the best one is taken when the window excites the steering
(yaw-rate spread above ``min_yaw_rate_std_radps``, speed above ``min_speed_mps`` throughout)
and explains the yaw rate (R^2 above ``min_r2``) and pins the latency down (the best servo's
fit ``SHARPNESS_S`` earlier and later leaves at least ``SHARPNESS_RATIO`` times its
unexplained variance: the exponential tail of a lone step fits any latency, with another
gain). The identified values are the median of
the last ``median_of`` accepted fits: a circle at constant steering says nothing about a
delay and changes nothing; a steering loop that starts to oscillate is the strongest
excitation there is, and is identified within seconds.

Pure: ticks in (time, command, speed, yaw rate), estimates out; no clock read.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

SHARPNESS_S = 0.02        # a fit must be clearly better than the ones this much earlier and later
SHARPNESS_RATIO = 2.0     # by this factor in unexplained variance


@dataclass(frozen=True)
class ActuatorIdConfig:
    latency_max_s: float = 0.12           # candidates 0 .. this, every latency_step_s
    latency_step_s: float = 0.005
    taus_s: tuple[float, ...] = (0.05, 0.065, 0.08, 0.1, 0.125, 0.16, 0.2, 0.25, 0.32, 0.4, 0.5, 0.63)
    window_s: float = 3.0
    every_s: float = 1.0
    min_speed_mps: float = 1.0
    min_yaw_rate_std_radps: float = 0.02
    min_r2: float = 0.9
    median_of: int = 5

    def validate(self, where: str = "actuator identification") -> None:
        if not (0.0 < self.latency_step_s <= self.latency_max_s <= 0.5):
            raise ValueError(f"{where}: need 0 < latency_step_s <= latency_max_s <= 0.5 s")
        if not self.taus_s or min(self.taus_s) <= 0.0:
            raise ValueError(f"{where}: taus_s must be positive")
        if not (self.every_s > 0.0 and self.window_s >= 2.0 * self.every_s):
            raise ValueError(f"{where}: need every_s > 0 and window_s >= 2 every_s")
        if not (0.0 < self.min_r2 < 1.0 and self.median_of >= 1):
            raise ValueError(f"{where}: need 0 < min_r2 < 1 and median_of >= 1")


@dataclass(frozen=True)
class ActuatorEstimate:
    latency_s: float
    steer_tau_s: float
    r2: float                 # of the last accepted fit
    fits: int                 # accepted fits so far


@dataclass
class ActuatorIdentifier:
    config: ActuatorIdConfig
    length_m: float
    fits: int = 0
    rejected: int = 0          # windows evaluated and not taken (no excitation, poor fit)
    _taus: np.ndarray = field(init=False)
    _phi: np.ndarray = field(init=False)
    _rows: deque = field(init=False)       # per tick: (t_us, v, w, phi per tau, when v and w were measured)
    _last_u: float | None = None
    _last_t_us: int | None = None
    _last_fit_us: int | None = None
    _accepted: deque = field(init=False)
    estimate: ActuatorEstimate | None = None

    def __post_init__(self) -> None:
        self.config.validate()
        self._taus = np.asarray(self.config.taus_s, dtype=float)
        self._phi = np.zeros(self._taus.size)
        self._rows = deque()
        self._accepted = deque(maxlen=self.config.median_of)

    def tick(self, t_us: int, steer_cmd_rad: float, speed_mps: float | None, yaw_rate_radps: float | None,
             measured_us: int | None = None) -> bool:
        """One control tick at ``t_us``: the steering just commanded (held until the next tick)
        and the robot's speed and measured yaw rate as of ``measured_us`` (the sample's own
        time, at or before the tick; default the tick's). True when a new estimate was taken."""
        if self._last_t_us is not None and self._last_u is not None:
            dt = (t_us - self._last_t_us) * 1e-6
            if not 0.0 < dt <= 0.2:
                self._rows.clear()                 # a gap: the lags' history no longer holds
                self._phi = np.full(self._taus.size, self._last_u)
            else:
                a = np.exp(-dt / self._taus)
                self._phi = a * self._phi + (1.0 - a) * self._last_u
        if math.isfinite(steer_cmd_rad):
            self._last_u = steer_cmd_rad
        self._last_t_us = t_us
        if speed_mps is None or yaw_rate_radps is None or not (math.isfinite(speed_mps) and math.isfinite(yaw_rate_radps)):
            self._rows.clear()
            return False
        c = self.config
        self._rows.append((t_us, speed_mps, yaw_rate_radps, self._phi, t_us if measured_us is None else measured_us))
        while self._rows and t_us - self._rows[0][0] > c.window_s * 1e6 + c.latency_max_s * 1e6:
            self._rows.popleft()
        if self._last_fit_us is not None and t_us - self._last_fit_us < c.every_s * 1e6:
            return False
        if self._rows[-1][0] - self._rows[0][0] < (c.window_s + c.latency_max_s) * 1e6 * 0.999:
            return False
        self._last_fit_us = t_us
        return self._fit()

    def _fit(self) -> bool:
        c = self.config
        t = np.array([r[0] for r in self._rows], dtype=float) * 1e-6
        v = np.array([r[1] for r in self._rows])
        w = np.array([r[2] for r in self._rows])
        phi = np.array([r[3] for r in self._rows])            # (n, taus), at the ticks
        tm = np.array([r[4] for r in self._rows], dtype=float) * 1e-6   # when each yaw rate was measured
        keep = tm >= t[-1] - c.window_s
        if np.abs(v[keep]).min() < c.min_speed_mps or w[keep].std() < c.min_yaw_rate_std_radps:
            self.rejected += 1
            return False
        delays = np.arange(0.0, c.latency_max_s + 1e-9, c.latency_step_s)
        tk, vk, wk = tm[keep], v[keep], w[keep]
        # phi read D earlier: interpolate every candidate lag at t - D
        wc = wk - wk.mean()
        sst = float(wc @ wc)
        r2 = np.zeros((delays.size, self._taus.size))
        for i, d in enumerate(delays):
            at = tk - d
            idx = np.clip(np.searchsorted(t, at) - 1, 0, t.size - 2)
            frac = ((at - t[idx]) / (t[idx + 1] - t[idx]))[:, None]
            ph = phi[idx] * (1.0 - frac) + phi[idx + 1] * frac          # (m, taus)
            m = vk[:, None] * np.tan(ph) / self.length_m
            mc = m - m.mean(axis=0)
            sxx = np.einsum("ij,ij->j", mc, mc)
            sxy = mc.T @ wc
            with np.errstate(divide="ignore", invalid="ignore"):
                r2[i] = np.where((sxx > 0.0) & (sxy > 0.0), sxy * sxy / (sxx * sst), 0.0)
        i, j = np.unravel_index(int(np.argmax(r2)), r2.shape)
        best = float(r2[i, j])
        # identifiable: the fit is clearly worse SHARPNESS_S away in latency, where the grid
        # reaches (a lone step's exponential tail fits any latency with another gain)
        k = int(round(SHARPNESS_S / c.latency_step_s))
        around = [r2[n, j] for n in (i - k, i + k) if 0 <= n < delays.size]
        if not best >= c.min_r2 or any(1.0 - a < SHARPNESS_RATIO * (1.0 - best) for a in around):
            self.rejected += 1
            return False
        d, tau, r2 = float(delays[i]), float(self._taus[j]), best
        self._accepted.append((d, tau))
        self.fits += 1
        ds = sorted(a[0] for a in self._accepted)
        taus = sorted(a[1] for a in self._accepted)
        self.estimate = ActuatorEstimate(ds[len(ds) // 2], taus[len(taus) // 2], r2, self.fits)
        return True
