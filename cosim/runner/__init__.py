"""The co-simulation runner: one lockstep clock, every component at a declared rate.

* :mod:`cosim.runner.loop`: :func:`build`, :class:`CoSimulation` (the clock and the tick
  order), :func:`run`;
* :mod:`cosim.runner.truth`: what is flown (JSBSim aircraft or the planar model), behind one
  protocol;
* :mod:`cosim.runner.kernels`: the compiled guidance tick, cost and telemetry row;
* :mod:`cosim.runner.law`: the formation law with its model built once;
* :mod:`cosim.runner.publish`: the publication of advice;
* :mod:`cosim.runner.summary`: the run's statistics and summary.json;
* :mod:`cosim.runner.result`: :class:`RunResult`, :class:`Progress`, exit codes;
* :mod:`cosim.runner.rundir`: :func:`load_run`, a run folder read back into a RunResult.

A scenario becomes the run's components in :mod:`cosim.assemble`; the advisor's worker
(inline, thread, process) is :mod:`cosim.workers`.
"""

from cosim.assemble import build_mission, feed_forward_of, scripted_timeline
from cosim.runner.loop import CoSimulation, build, run
from cosim.runner.result import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    Progress,
    RunResult,
)
from cosim.runner.rundir import load_run

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "CoSimulation",
    "Progress",
    "RunResult",
    "build",
    "build_mission",
    "feed_forward_of",
    "load_run",
    "run",
    "scripted_timeline",
]
