"""Run functions for the sweep tests: the real runner, with a worker that dies on purpose.

They live in a plain module (not a test file) so that pool and Dask workers can import them.
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass
from pathlib import Path

from cosim.sweep import RunTask, fly

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class KillingFly:
    """Fly the run with :func:`cosim.sweep.fly`, but SIGKILL the worker process first.

    ``kill`` holds run indices whose worker is killed: on the first attempt only (a marker
    file in ``marker_dir`` remembers it), or on every attempt with ``always``. Every call is
    logged to ``marker_dir/flown.log`` so tests can see which runs were flown.
    """

    marker_dir: str
    kill: tuple[int, ...] = ()
    always: bool = False

    def __call__(self, task: RunTask) -> dict:
        d = Path(self.marker_dir)
        with (d / "flown.log").open("a") as fh:
            fh.write(f"{task.index}\n")
        if task.index in self.kill:
            marker = d / f"killed-{task.index}"
            if self.always or not marker.exists():
                marker.touch()
                os.kill(os.getpid(), signal.SIGKILL)
        return fly(task)


def flown(marker_dir: Path) -> list[int]:
    """Indices flown so far (one entry per attempt)."""
    log = Path(marker_dir) / "flown.log"
    return [int(x) for x in log.read_text().split()] if log.is_file() else []


@dataclass(frozen=True)
class SlowFly:
    """Fly the run after ``delay_s`` of wall time, so a test can interrupt a sweep midway;
    run ``long_index`` waits ``long_s`` instead (a long run in flight at the interrupt)."""

    delay_s: float
    long_index: int = -1
    long_s: float = 0.0

    def __call__(self, task: RunTask) -> dict:
        import time

        time.sleep(self.long_s if task.index == self.long_index else self.delay_s)
        return fly(task)


@dataclass(frozen=True)
class OrderLog:
    """A run function and a warm-up that append to ``marker_dir/order.log`` as they start:
    ``run <index>`` (then fly it with :func:`cosim.sweep.fly`) or ``warm <index>`` (then
    nothing), so a test sees which came first."""

    marker_dir: str
    warm_up: bool = False

    def __call__(self, task: RunTask):
        with (Path(self.marker_dir) / "order.log").open("a") as fh:
            fh.write(f"{'warm' if self.warm_up else 'run'} {task.index}\n")
        return None if self.warm_up else fly(task)
