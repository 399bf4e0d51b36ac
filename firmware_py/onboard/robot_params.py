"""A robot's parameters: every tunable of its runtime, built from its spec (the robot's
config; the scenario in HIL), with the parameters file's overrides on top.

| parameters | what |
|---|---|
| each formation controller's prefix (``controllers.PARAM_PREFIXES``) | its gains, so any controller can be tuned before it is switched to |
| the leader law's prefix (``LEADER_PREFIX``) | the leader law's gains |
| ``FORM_SEP_M``, ``FORM_BEAR_DEG`` | the formation setpoint |
| ``FORM_LEASH_M`` | how far from the follower the point it is asked to reach may be (0: no leash) |
| ``FOLL_CTRL`` | the formation controller, its index in ``controllers.CONTROLLER_NAMES`` |
| ``FOLL_SYSID`` | the system id of the robot followed |
| ``ARMING_CHECK`` | the pre-arm checks: 1 refuses to arm during a failsafe or a failing health check |
| ``BCAST_RATE_HZ`` | the own-state broadcast rate |
| ``SR0_<STREAM>`` | each telemetry stream's rate to the base station (``link.telemetry.STREAMS``) |

A gain's parameters start from the spec's gains for the spec's controller, from the
controller's defaults for every other one. What a change of a parameter does to the running
robot is the robot core's (``firmware_py.onboard.robot.Robot``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from firmware_py.controllers import CONTROLLER_NAMES, FORMATION_CONTROLLERS, PARAM_PREFIXES, leader as leader_law
from firmware_py.kernel.messages import FormationSetpoint
from firmware_py.onboard.link import telemetry as tm
from firmware_py.onboard.params import ParamRegistry, ParamSpec, gains_from_params, gains_params

if TYPE_CHECKING:
    from firmware_py.onboard.robot import RobotSpec

LEADER_PREFIX = leader_law.PARAM_PREFIX
FOLLOW_ITSELF = "would follow itself"     # the rule of FOLL_SYSID and of the config's follows_system_id (fits a STATUSTEXT)
# the ranges of the values a configuration, a scenario and a parameter all set: declared here once
LEASH_RANGE_M = (0.0, 100.0)              # FORM_LEASH_M, [controller] leash_m, a follower's leash_m
BROADCAST_RANGE_HZ = (0.0, 50.0)          # BCAST_RATE_HZ, [link] broadcast_rate_hz
SYSTEM_ID_RANGE = (1, 255)                # FOLL_SYSID, [controller] follows_system_id


def gains_template(spec: RobotSpec, controller: str) -> Any:
    """The gains ``controller``'s parameters start from (and are completed by)."""
    if controller == spec.controller and spec.gains is not None:
        return spec.gains
    return FORMATION_CONTROLLERS[controller].Gains()


def build_params(spec: RobotSpec) -> ParamRegistry:
    """Every tunable of the robot, at the spec's values (see the module docstring)."""
    specs: list[ParamSpec] = []
    for name in FORMATION_CONTROLLERS:
        specs += gains_params(PARAM_PREFIXES[name], gains_template(spec, name))
    specs += gains_params(LEADER_PREFIX, spec.leader_gains)
    specs += [
        ParamSpec("FORM_SEP_M", spec.setpoint.separation_m, *FormationSetpoint.SEPARATION_RANGE_M, "m",
                  "desired separation L_LFD"),
        ParamSpec("FORM_BEAR_DEG", math.degrees(spec.setpoint.bearing_rad), *FormationSetpoint.BEARING_RANGE_DEG, "deg",
                  "desired bearing psi_LFD, counter-clockwise from the followed robot's heading"),
        ParamSpec("FORM_LEASH_M", spec.leash_m, *LEASH_RANGE_M, "m",
                  "a follower farther than this from its place chases the point this far on the way; 0: off"),
        ParamSpec("FOLL_CTRL", controller_index(spec.controller), 0, len(CONTROLLER_NAMES) - 1, "",
                  "formation controller: " + ", ".join(f"{i}={n}" for i, n in enumerate(CONTROLLER_NAMES)),
                  integer=True),
        ParamSpec("FOLL_SYSID", float(spec.follows_system_id), *SYSTEM_ID_RANGE, "", "system id of the robot followed",
                  integer=True, excluded=(float(spec.system_id),), excluded_why=FOLLOW_ITSELF),
        ParamSpec("ARMING_CHECK", 1, 0, 1, "",
                  "pre-arm checks: 1 refuses to arm during a failsafe or a failing health check (the reason "
                  "as STATUSTEXT, PreArm: ...); 0 arms regardless", integer=True),
        ParamSpec("BCAST_RATE_HZ", spec.leader_rate_hz, *BROADCAST_RANGE_HZ, "Hz",
                  "own-state broadcast rate (FOLLOW_TARGET); 0: off (nobody follows this robot)"),
    ]
    specs += [ParamSpec(tm.stream_param(stream), getattr(spec.telemetry, stream), 0.0, tm.MAX_RATE_HZ, "Hz",
                        f"telemetry to the base station: the {stream} stream's rate; 0: off (SET_MESSAGE_INTERVAL "
                        f"and REQUEST_DATA_STREAM set it too, within [link] telemetry_budget_bytes_per_s)")
              for stream in tm.STREAMS]
    return ParamRegistry(specs)


def load_params(spec: RobotSpec) -> ParamRegistry:
    """The robot's parameters with the parameters file's overrides (if the spec names one)."""
    params = build_params(spec)
    if spec.params_file is not None:
        params.load_overrides(spec.params_file)
    return params


def save_params(params: ParamRegistry, spec: RobotSpec) -> None:
    """The values that differ from the spec's to the parameters file (if the spec names one)."""
    if spec.params_file is not None:
        params.save_overrides(spec.params_file)


def controller_index(controller: str) -> float:
    """``FOLL_CTRL``'s value for ``controller``."""
    return float(CONTROLLER_NAMES.index(controller))


def controller_named(value: float) -> str:
    """The controller ``FOLL_CTRL`` = ``value`` selects."""
    return CONTROLLER_NAMES[int(value)]


def gains_owner(name: str) -> str | None:
    """The formation controller whose gain the parameter ``name`` is (None: none's)."""
    for controller in FORMATION_CONTROLLERS:
        if name.startswith(PARAM_PREFIXES[controller]):
            return controller
    return None


def controller_gains(params: ParamRegistry, spec: RobotSpec, controller: str) -> Any:
    """``controller``'s gains as the parameters hold them."""
    return gains_from_params(params, PARAM_PREFIXES[controller], gains_template(spec, controller))


def leader_gains(params: ParamRegistry, spec: RobotSpec) -> leader_law.LeaderGains:
    """The leader law's gains as the parameters hold them."""
    return gains_from_params(params, LEADER_PREFIX, spec.leader_gains)


def setpoint(params: ParamRegistry) -> FormationSetpoint:
    """The formation setpoint as the parameters hold it."""
    return FormationSetpoint.from_degrees(params.get("FORM_SEP_M"), params.get("FORM_BEAR_DEG"))
