"""Formation geometry, the formation controllers, the neural network and the leader's law.

The one list of formation controllers. Each controller module declares its own ``NAME``
(the scenario's and the config's ``controller``), ``PARAM_PREFIX`` (its MAVLink parameters)
and ``WIRE_INDEX`` (the number ``FOLL_CTRL`` and the select-controller command carry), and
``N_NOISE_INPUTS``, ``Gains``, ``check``, ``init`` and ``step`` (see ``controllers.api``).
Everything else -- the config's choices, the parameter table, the MAVLink command, the base
station, the studies -- derives from ``FORMATION_CONTROLLERS``.
"""

from __future__ import annotations

from types import ModuleType

from firmware_py.controllers import backstepping_nn, leader, lyapunov_nn, mpc, offset_p, sdre, sdre_nn


class RegistryError(RuntimeError):
    """Two controllers declare the same name, prefix or wire number (a programming error)."""


def _registry(modules: tuple[ModuleType, ...]) -> dict[str, ModuleType]:
    ordered = sorted(modules, key=lambda m: m.WIRE_INDEX)
    if [m.WIRE_INDEX for m in ordered] != list(range(len(ordered))):
        raise RegistryError(f"wire indices must be 0..{len(ordered) - 1}: "
                            + ", ".join(f"{m.NAME}={m.WIRE_INDEX}" for m in ordered))
    for attr in ("NAME", "PARAM_PREFIX"):
        values = [getattr(m, attr) for m in (*ordered, leader)]
        if len(set(values)) != len(values):
            raise RegistryError(f"controllers share a {attr}: {values}")
    return {m.NAME: m for m in ordered}


# name -> module, in wire order (FOLL_CTRL = 0, 1, ...)
FORMATION_CONTROLLERS: dict[str, ModuleType] = _registry((backstepping_nn, sdre, sdre_nn, lyapunov_nn, offset_p, mpc))
CONTROLLER_NAMES: tuple[str, ...] = tuple(FORMATION_CONTROLLERS)

# every law with parameters, the leader's included: name -> parameter prefix
PARAM_PREFIXES: dict[str, str] = {m.NAME: m.PARAM_PREFIX for m in (*FORMATION_CONTROLLERS.values(), leader)}


def by_wire_index(index: int) -> str | None:
    """The controller a wire number names, or None for a number no controller has."""
    return CONTROLLER_NAMES[index] if 0 <= index < len(CONTROLLER_NAMES) else None
