"""The machine's own timing, as a baseline for the robots' loop statistics: a bare 50 Hz
loop on the same absolute deadlines as ``firmware_py.onboard.loop`` doing a fixed piece of work
(small dense solves, ~0.5 ms) per tick, started beside the robot processes in realtime HIL
with their scheduling. Its wake lateness and run-time percentiles are what this machine
gives any loop; the robots' figures are read against them.

    python -m firmware_py.hil.run.bare_loop SUMMARY.json [PRIORITY]      (runs until SIGTERM)
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time

import numpy as np

PERIOD_S = 0.02


def work(a: np.ndarray, b: np.ndarray, n: int = 60) -> float:
    x = 0.0
    for _ in range(n):
        x += float(np.linalg.solve(a, b)[0])
    return x


def main(argv: list[str]) -> int:
    out, priority = argv[0], int(argv[1]) if len(argv) > 1 else 0
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError:
            pass
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((6, 6)) + 6 * np.eye(6), rng.standard_normal(6)
    late, run = [], []
    t0, k = time.monotonic(), 0
    while not stop:
        k += 1
        deadline = t0 + k * PERIOD_S
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        start = time.monotonic()
        late.append((start - deadline) * 1e6)
        work(a, b)
        run.append((time.monotonic() - start) * 1e6)
        if start - deadline > PERIOD_S:                      # skip what was missed, as the loop does
            k += int((start - deadline) // PERIOD_S)
    la, ru = np.asarray(late), np.asarray(run)
    summary = {"runs": len(run), "late_us_p50": float(np.percentile(la, 50)), "late_us_p99": float(np.percentile(la, 99)),
               "late_us_max": float(la.max()), "run_us_p50": float(np.percentile(ru, 50)),
               "run_us_p99": float(np.percentile(ru, 99)), "run_us_max": float(ru.max())}
    with open(out, "w") as fh:
        json.dump(summary, fh)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
