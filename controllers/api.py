"""The shape every formation controller shares.

A controller is a module with a frozen ``Gains`` dataclass, ``init(params, seed) -> memory``
and a pure ``step(follower, leader, setpoint, params, memory, noise=None) -> StepResult``:
no clock reads, no I/O, no randomness of its own; whatever it learns (neural-network
weights, integrators) lives in the memory it returns. That makes every run replayable to
the last bit.

``noise`` exists for one purpose: the thesis's robustness test adds Gaussian noise to the
neural networks' inputs (section 5.4). The HIL runner passes standard-normal draws and the
controller scales them by ``params.input_noise_fraction`` times each input's magnitude.
On the robot it is ``None``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Generic, Mapping, TypeVar

from firmware_py.controllers.geometry import Formation
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.kernel.messages import DriveCommand

G = TypeVar("G")


@dataclass(frozen=True)
class FollowerParams(Generic[G]):
    model: VehicleModel
    gains: G
    formation: Formation = "thesis"
    input_noise_fraction: float = 0.0
    nominal_dt_s: float = 0.02   # the first tick's dt
    max_dt_s: float = 0.1        # dt is clamped to (0, max_dt_s]


@dataclass(frozen=True)
class StepResult:
    command: DriveCommand
    memory: Any
    internals: Mapping[str, float] = field(default_factory=dict)


def tick_dt(t_us: int, last_t_us: int | None, nominal_dt_s: float, max_dt_s: float) -> float:
    """The time since the last tick from the messages' own stamps, clamped (PX4-style)."""
    if last_t_us is None:
        return nominal_dt_s
    dt = (t_us - last_t_us) * 1e-6
    if dt <= 0.0:
        return 1e-6
    return min(dt, max_dt_s)


def check_signs(gains: object, positive: tuple[str, ...] = (), non_negative: tuple[str, ...] = ()) -> None:
    """ValueError naming the first gain that is not positive (or is negative)."""
    for name in positive:
        if not getattr(gains, name) > 0.0:
            raise ValueError(f"gain {name} must be positive, got {getattr(gains, name)!r}")
    for name in non_negative:
        if not getattr(gains, name) >= 0.0:
            raise ValueError(f"gain {name} must not be negative, got {getattr(gains, name)!r}")
