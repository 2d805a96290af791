"""cosim: one pilot supervising a team of fixed-wing UAVs.

A co-simulation of JSBSim 6-DOF aircraft in a leader-follower formation, with the receding-horizon
switching-time optimiser of Ding, Powers, Egerstedt and Young, "An Optimal Timing Approach to
Controlling Multiple UAVs", advising the pilot which UAV should lead and when.

Importing this package is cheap: submodules are imported on use, nothing is compiled, opened or
created at import time. The names a notebook needs are here, imported on first use
(docs/python.md):

* :func:`load_scenario` (cosim.scenario): a built-in scenario or a scenario file;
* :func:`build`, :func:`run` (cosim.runner): fly it, with typed ``overrides``;
* :class:`RunResult` (cosim.runner): status, summary and the run's tables;
* :func:`load_run` (cosim.runner.rundir): a run folder back into a RunResult.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

__all__ = ["RunResult", "build", "load_run", "load_scenario", "run"]

#: Each public name's module.
_HOME = {"RunResult": "cosim.runner.result", "build": "cosim.runner.loop",
         "run": "cosim.runner.loop", "load_run": "cosim.runner.rundir",
         "load_scenario": "cosim.scenario"}


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module 'cosim' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(home), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
