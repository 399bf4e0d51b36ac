"""What every process of the project does first, before it imports numpy.

Multi-threaded BLAS turns sub-millisecond solves into 10-100 ms stalls when the other core
is busy, so each process (the robot's service, the CLI, the HIL's robot processes, the
scripts) asks for one BLAS thread at its entry point. Importing a module never does it.
"""

from __future__ import annotations

import os
import sys


def limit_blas_threads() -> None:
    """One BLAS thread for this process: through the environment when numpy is not loaded
    yet (OpenBLAS reads it once), through threadpoolctl when it already is."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    if "numpy" in sys.modules:
        from threadpoolctl import threadpool_limits
        threadpool_limits(limits=1)
