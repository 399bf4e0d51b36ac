"""How each robot of a fleet differs from the nominal one: the scenario's ``[fleet]``.

No two robots are the robot their configuration describes: a heavier battery, worn bearings,
a slower servo, a longer path from the computer to the wheels, other tyres, another GPS
receiver. ``[plant]`` is the nominal robot; each robot draws its own body from the ranges of
``[fleet]``, uniformly and from the scenario's seed (one stream per robot, in fleet order), so
a run is the same every time and each robot keeps its body however the run is split up (its
commissioning run and the formation after it). A key left out keeps the nominal value.

| key | range of | acts on |
|---|---|---|
| ``mass_scale`` | a factor | the plant's mass |
| ``resistance_scale`` | a factor | the rolling resistance (``friction_rear_n``, ``friction_front_n``) |
| ``viscous_n_per_mps`` | N s/m | the viscous resistance (``friction_viscous_n_per_mps``) |
| ``steer_tau_s`` | s | the servo's time constant |
| ``actuation_delay_s`` | s | from the robot's PWM write to the ESC and servo acting on it (beyond the servo's own frame) |
| ``wheel_radius_scale`` | a factor | the wheels' radius: the drive's lever, and what the encoder counts per metre |
| ``gps_latency_s`` | s | how old a GPS fix is when the MNAV sends it (nominal: the MNAV's 0.1 s) |

The robots are told none of it: what a robot knows of itself is its configuration's, or what
it measured (commissioning). The ESC's and servo's errors against their calibration are
``[actuators]``' (``firmware_py.hil.world.actuators``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from firmware_py.hil.world.plant import PlantParams
from firmware_py.kernel.tables import Rule, positive, ranged

NOMINAL_GPS_LATENCY_S = 0.1        # the MNAV100CA's fix, as its emulator sends it without a [fleet] range


@dataclass(frozen=True)
class FleetSpread:
    """The ``[fleet]`` table: each key a ``[low, high]`` range (empty: the nominal value)."""

    mass_scale: tuple[float, ...] = positive((), 10.0)
    resistance_scale: tuple[float, ...] = positive((), 10.0)
    viscous_n_per_mps: tuple[float, ...] = ranged((), 0.0, 1e6)
    steer_tau_s: tuple[float, ...] = positive((), 5.0)
    actuation_delay_s: tuple[float, ...] = ranged((), 0.0, 0.5)
    wheel_radius_scale: tuple[float, ...] = positive((), 2.0)
    gps_latency_s: tuple[float, ...] = ranged((), 0.0, 1.0)

    RULES: ClassVar[tuple[Rule, ...]] = tuple(
        Rule(key, "expected [low, high] with low <= high",
             lambda s, key=key: len(getattr(s, key)) in (0, 2) and tuple(sorted(getattr(s, key))) == getattr(s, key))
        for key in ("mass_scale", "resistance_scale", "viscous_n_per_mps", "steer_tau_s", "actuation_delay_s",
                    "wheel_radius_scale", "gps_latency_s"))

    def keys_set(self) -> list[str]:
        return [f.name for f in dataclasses.fields(self) if getattr(self, f.name)]


@dataclass(frozen=True)
class RobotBody:
    """One robot as the world has it: its plant, its actuation delay and its GPS latency."""

    plant: PlantParams
    actuation_delay_s: float = 0.0
    gps_latency_s: float = NOMINAL_GPS_LATENCY_S


def draw(spread: FleetSpread, nominal: PlantParams, seed: int, index: int) -> RobotBody:
    """Robot ``index``'s body: the nominal plant with ``spread``'s draws (from ``(seed, 16, index)``;
    nothing drawn where the spread has no range, so the nominal robot is the plant itself)."""
    rng = np.random.default_rng((seed, 16, index))

    def pick(key: str, nominal_value: float) -> float:
        r = getattr(spread, key)
        return float(rng.uniform(r[0], r[1])) if r else nominal_value
    mass = pick("mass_scale", 1.0) * nominal.mass_kg
    resistance = pick("resistance_scale", 1.0)
    plant = dataclasses.replace(
        nominal, mass_kg=mass, friction_rear_n=resistance * nominal.friction_rear_n,
        friction_front_n=resistance * nominal.friction_front_n,
        friction_viscous_n_per_mps=pick("viscous_n_per_mps", nominal.friction_viscous_n_per_mps),
        steer_tau_s=pick("steer_tau_s", nominal.steer_tau_s),
        wheel_radius_m=pick("wheel_radius_scale", 1.0) * nominal.wheel_radius_m)
    return RobotBody(plant, pick("actuation_delay_s", 0.0), pick("gps_latency_s", NOMINAL_GPS_LATENCY_S))
