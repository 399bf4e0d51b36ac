"""The HIL: the simulated world (``world``), the runners (``run``), replay of recorder logs
(``replay``), real recordings (``data``) and the studies built on them (``studies``)."""

from pathlib import Path

SCENARIOS_DIR = Path(__file__).parent / "scenarios"
