"""``drivecast retrain`` that pauses at named step boundaries of its cycle, for a test to kill.

    python tests/helpers/paused_retrain.py POINT[,POINT...] [retrain's arguments]

At each POINT (a step boundary of retraining/cycle.py: ``gate``, ``trained:lightgbm``,
``promote:pending``, ...) it prints ``paused at POINT (run RUN, pid PID)`` on stderr and waits
(300 s, or until a stop request), through ``run_cycle``'s ``on_boundary`` argument; otherwise
it is the CLI's own ``main``.
"""

from __future__ import annotations

import functools
import os
import sys

PAUSE_S = 300.0


def pause_at(points: set[str], seconds: float = PAUSE_S):
    """An ``on_boundary`` that announces each point of ``points`` and waits there."""

    def on_boundary(point: str, run, stop) -> None:
        if point in points:
            print(f"paused at {point} (run {run.run_id}, pid {os.getpid()})", file=sys.stderr,
                  flush=True)  # fmt: skip
            stop.wait(seconds)

    return on_boundary


def main(argv: list[str]) -> int:
    from drivecast.cli import main as drivecast
    from retraining import cycle

    points = {p for p in argv[0].split(",") if p}
    # retraining/cli.py imports run_cycle when the verb runs, so it gets this one.
    cycle.run_cycle = functools.partial(cycle.run_cycle, on_boundary=pause_at(points))
    return drivecast(["retrain", *argv[1:]])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
