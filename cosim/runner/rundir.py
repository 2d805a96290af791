"""A run folder read back into the :class:`~cosim.runner.result.RunResult` its run returned."""

from __future__ import annotations

import json
from pathlib import Path

from cosim.runner.result import EXIT_CODE_OF, RunResult

__all__ = ["load_run"]


def load_run(run_dir: str | Path) -> RunResult:
    """Read a finished run folder (``cosim run --out DIR``, ``build(..., out_dir=DIR)``).

    Returns
    -------
    RunResult
        Status, message and summary from summary.json, the telemetry, advisor and event
        tables (equal to those the run held in memory) and the scenario from scenario.toml.

    Raises
    ------
    ValueError
        Not a finished run folder (no summary.json: not a run, or one still flying or
        killed), or a file of it that is missing or unreadable; the message names the file.
    """
    from cosim.scenario import load_scenario
    from cosim.sinks.tables import read_tables

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"{run_dir}: no such run folder")
    f = run_dir / "summary.json"
    if not f.is_file():
        raise ValueError(f"{f}: missing (not a finished cosim run folder: not a run, or one "
                         f"still flying or killed)")
    try:
        summary = json.loads(f.read_text(encoding="utf-8"))
        status = summary["status"]
        exit_code = EXIT_CODE_OF[status]
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{f}: not a cosim run summary: {type(exc).__name__}: {exc}") from None
    scenario = load_scenario(run_dir / "scenario.toml")
    telemetry, advisor, events = read_tables(run_dir, range(1, scenario.n_vehicles + 1))
    return RunResult(status=status, exit_code=int(summary.get("exit_code", exit_code)),
                     message=str(summary.get("message", "")), summary=summary,
                     out_dir=run_dir, telemetry=telemetry, advisor=advisor, events=events,
                     scenario=scenario)
