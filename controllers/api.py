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

Time between ticks (``tick_timing``). Every law takes its time step from the messages'
stamps, and every use of it -- a network's weight step, an integrator, a rate filter's
backward difference -- is bounded by one number, ``MAX_STEP_PERIODS`` nominal control
periods (``FollowerParams.max_dt_s``: 50 ms at 50 Hz):

* a tick at most ``max_dt_s`` after the last (regular 20 ms ticks, a few ms of jitter, one
  missed tick) steps with the real elapsed time;
* a later tick (a stalled process, a 300 ms gap) is a *gap*: learning and integrators step
  with ``max_dt_s``, not with the gap, since one sample's error integrated over the whole
  stall is not what the law was designed to learn; and every rate filter and numerical
  derivative restarts (its rate estimate back to zero, as on the first tick) instead of
  differentiating across the gap, which would give a rate stale by the gap's length;
* a tick stamped at or before the last one (a repeated or stepped-back clock) steps with
  ``dt = 0`` (nothing learnt or integrated) and restarts the rate filters too;
* the first tick steps with ``nominal_dt_s`` and starts the rate filters.

A tick after a single missed one comes 2 periods after the last; the bound, 2.5 periods, sits
half a period beyond it, so that such a tick is regular whatever the clocks' drift and
jitter, and two missed ticks (3 periods) are a gap.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Generic, Mapping, TypeVar

from firmware_py.controllers.geometry import Formation, law_formation
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.kernel.messages import DriveCommand

G = TypeVar("G")


@dataclass(frozen=True)
class FollowerParams(Generic[G]):
    model: VehicleModel
    gains: G
    formation: Formation = "thesis"
    input_noise_fraction: float = 0.0
    nominal_dt_s: float = 0.02   # the control period: the first tick's dt and the gap bound's unit

    @classmethod
    def configured(cls, model: VehicleModel, gains: G, formation: Formation, input_noise_fraction: float = 0.0,
                   nominal_dt_s: float = 0.02) -> "FollowerParams[G]":
        """What a law runs with for a follower configured with ``formation``: the law's own
        definition (``geometry.law_formation``: ``virtual_leader`` hands it a virtual car to
        follow with the thesis's)."""
        return cls(model, gains, law_formation(formation), input_noise_fraction, nominal_dt_s)

    @property
    def max_dt_s(self) -> float:
        """The longest step any learning law, integrator or rate filter takes (``tick_timing``)."""
        return max_step_s(self.nominal_dt_s)


@dataclass(frozen=True)
class StepResult:
    command: DriveCommand
    memory: Any
    internals: Mapping[str, float] = field(default_factory=dict)


# A tick more than this many nominal control periods after the last is a gap (module docstring).
MAX_STEP_PERIODS = 2.5


def max_step_s(nominal_dt_s: float) -> float:
    """The bound on every step: ``MAX_STEP_PERIODS`` nominal control periods."""
    return MAX_STEP_PERIODS * nominal_dt_s


@dataclass(frozen=True, slots=True)
class TickTiming:
    dt_s: float        # the step to learn and integrate with, in [0, max_step_s(nominal)]
    restart: bool      # rate filters and numerical derivatives start afresh on this tick


def tick_timing(t_us: int, last_t_us: int | None, nominal_dt_s: float) -> TickTiming:
    """The step since the last tick from the messages' own stamps, bounded, and whether the
    rate filters must restart (see the module docstring)."""
    if last_t_us is None:
        return TickTiming(nominal_dt_s, True)
    if t_us <= last_t_us:
        return TickTiming(0.0, True)
    dt = (t_us - last_t_us) * 1e-6
    bound = max_step_s(nominal_dt_s)
    if dt > bound:
        return TickTiming(bound, True)
    return TickTiming(dt, False)


def check_signs(gains: object, positive: tuple[str, ...] = (), non_negative: tuple[str, ...] = ()) -> None:
    """ValueError naming the first gain that is not positive (or is negative)."""
    for name in positive:
        if not getattr(gains, name) > 0.0:
            raise ValueError(f"gain {name} must be positive, got {getattr(gains, name)!r}")
    for name in non_negative:
        if not getattr(gains, name) >= 0.0:
            raise ValueError(f"gain {name} must not be negative, got {getattr(gains, name)!r}")
