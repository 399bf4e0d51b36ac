"""Formation geometry, the formation controllers, the neural network and the leader's law.

``FORMATION_CONTROLLERS`` maps a scenario's ``controller`` name to its module; every module
has ``NAME``, ``N_NOISE_INPUTS``, ``Gains``, ``check``, ``init`` and ``step`` (see
``firmware_py.controllers.api``).
"""

from __future__ import annotations

from types import ModuleType

from firmware_py.controllers import backstepping_nn, lyapunov_nn, offset_p, sdre, sdre_nn

FORMATION_CONTROLLERS: dict[str, ModuleType] = {
    backstepping_nn.NAME: backstepping_nn,
    offset_p.NAME: offset_p,
    sdre.NAME: sdre,
    sdre_nn.NAME: sdre_nn,
    lyapunov_nn.NAME: lyapunov_nn,
}

# Named in the scenario format; they arrive with later issues.
PLANNED_CONTROLLERS: tuple[str, ...] = ()
