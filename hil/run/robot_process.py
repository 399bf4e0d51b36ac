"""``python -m firmware_py.hil.run.robot_process --config C [--summary S] [--offset-us N]
[--drift-ppm P]``: a robot's process in real-time HIL, on its own clock.

The same process as ``python -m firmware_py run`` (``firmware_py.onboard.service.run``: the
whole runtime, unchanged), given the clock a robot's board would have: the host's
CLOCK_MONOTONIC with the robot's own offset and drift (``firmware_py.hil.world.clocks``,
the scenario's ``[world]``). The devices' time stamps (the wheel encoder's events) are taken
on the same clock by the orchestrator.
"""

from __future__ import annotations

from firmware_py.kernel.process import limit_blas_threads

limit_blas_threads()

import argparse  # noqa: E402

from firmware_py.kernel.clock import MonotonicClock  # noqa: E402
from firmware_py.hil.world.clocks import RobotClock  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m firmware_py.hil.run.robot_process")
    parser.add_argument("--config", required=True)
    parser.add_argument("--summary")
    parser.add_argument("--offset-us", type=int, default=0)
    parser.add_argument("--drift-ppm", type=float, default=0.0)
    args = parser.parse_args(argv)
    from firmware_py.onboard import service
    return service.run(args.config, summary_path=args.summary,
                       clock=RobotClock(MonotonicClock(), args.offset_us, args.drift_ppm))


if __name__ == "__main__":
    raise SystemExit(main())
