"""Monte-Carlo sweeps of scenarios (``cosim sweep``), on one machine or a Dask cluster.

A sweep file (TOML, validated strictly) names a base scenario, fixed overrides, the keys to vary
(grid values, or random draws from named distributions) and optional pairing (each draw flown
once per pair member, for example with the advice followed and ignored). Every run is a pure
function of its resolved scenario, so the executor (a local process pool, a Dask
``LocalCluster`` or a running Dask scheduler) does not change the results table.

One job per module:

* :mod:`~cosim.sweep.distributions`: grid values and the named distributions of varied keys;
* :mod:`~cosim.sweep.spec`: the sweep file (:func:`load_sweep`, :class:`Sweep`), seeds and
  draws, the plan (:func:`plan_runs`, :class:`RunSpec`);
* :mod:`~cosim.sweep.execute`: one run on a worker (:class:`RunTask`, :func:`fly`), the process
  pool and Dask executors, the driver :func:`run_sweep` and its :class:`SweepResult`;
* :mod:`~cosim.sweep.journal`: the sweep folder (plan.json, the runs.jsonl journal, resume,
  results.parquet: :func:`read_table`, :func:`comparable`);
* :mod:`~cosim.sweep.report`: report.md and its plots (:func:`write_report`,
  :func:`paired_differences`).

The names below are imported from those modules on first use, so ``import cosim.sweep`` costs
nothing (pydantic, pyarrow and dask load with the modules that need them).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__all__ = [
    "DISTRIBUTIONS",
    "EXEC_COLUMNS",
    "RunSpec",
    "RunTask",
    "Sweep",
    "SweepError",
    "SweepResult",
    "builtin_sweeps",
    "comparable",
    "fly",
    "load_sweep",
    "paired_differences",
    "plan_runs",
    "read_table",
    "run_sweep",
    "write_report",
]

# Public name -> the submodule that defines it.
_HOME = {
    "DISTRIBUTIONS": "distributions",
    "EXEC_COLUMNS": "journal",
    "RunSpec": "spec",
    "RunTask": "execute",
    "Sweep": "spec",
    "SweepError": "spec",
    "SweepResult": "execute",
    "builtin_sweeps": "spec",
    "comparable": "journal",
    "fly": "execute",
    "load_sweep": "spec",
    "paired_differences": "report",
    "plan_runs": "spec",
    "read_table": "journal",
    "run_sweep": "execute",
    "write_report": "report",
}

if TYPE_CHECKING:
    from cosim.sweep.distributions import DISTRIBUTIONS
    from cosim.sweep.execute import RunTask, SweepResult, fly, run_sweep
    from cosim.sweep.journal import EXEC_COLUMNS, comparable, read_table
    from cosim.sweep.report import paired_differences, write_report
    from cosim.sweep.spec import RunSpec, Sweep, SweepError, builtin_sweeps, load_sweep, plan_runs


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
