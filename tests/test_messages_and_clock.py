"""Messages are frozen and typed; clocks only move forwards; simulated time is injected."""

import dataclasses
import math

import pytest

from firmware_py.kernel.clock import MonotonicClock, SimClock
from firmware_py.kernel.messages import DriveCommand, FormationSetpoint, LeaderState, VehicleState


def test_messages_are_frozen():
    state = VehicleState(1, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.x_m = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        DriveCommand(0, 1.0, 0.0).tau_drive_n_m = 2.0


def test_leader_state_is_its_own_topic_with_the_vehicle_fields():
    state = VehicleState(5, 1.0, 2.0, 0.3, 4.0, 0.01, 0.05)
    leader = LeaderState.from_vehicle(state)
    assert type(leader) is LeaderState
    assert dataclasses.astuple(leader) == dataclasses.astuple(state)


def test_every_field_name_carries_its_unit():
    units = ("_us", "_m", "_rad", "_mps", "_radps", "_n_m")
    for cls in (VehicleState, LeaderState, FormationSetpoint, DriveCommand):
        for f in dataclasses.fields(cls):
            assert f.name.endswith(units), (cls.__name__, f.name)


def test_setpoint_from_degrees_and_command_finiteness():
    sp = FormationSetpoint.from_degrees(4.0774, 78.8199)
    assert sp.bearing_rad == pytest.approx(math.radians(78.8199))
    assert DriveCommand(0, 1.0, 0.1).is_finite()
    assert not DriveCommand(0, math.nan, 0.1).is_finite()
    assert not DriveCommand(0, 1.0, -math.inf).is_finite()


def test_sim_clock_moves_only_forwards():
    clock = SimClock(10)
    clock.advance_us(5)
    assert clock.now_us() == 15
    clock.set_us(20)
    assert clock.now_us() == 20
    with pytest.raises(ValueError):
        clock.advance_us(-1)
    with pytest.raises(ValueError):
        clock.set_us(19)


def test_monotonic_clock_is_monotonic():
    clock = MonotonicClock()
    a = clock.now_us()
    b = clock.now_us()
    assert b >= a > 0
