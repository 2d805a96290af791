"""What a run gives back: its result, and what a progress display is told."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["EXIT_BAD_INPUT", "EXIT_CODE_OF", "EXIT_FAILED", "EXIT_INTERRUPTED", "EXIT_OK",
           "Deferred", "Progress", "RunResult"]

from cosim.exitcodes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK

#: RunResult.exit_code (and summary.json's "exit_code") of each status; an interrupted run
#: has 128 + the signal's number (cosim.interrupts.exit_code_of): 130 is Ctrl-C's.
EXIT_CODE_OF = {"completed": EXIT_OK, "failed": EXIT_FAILED, "interrupted": EXIT_INTERRUPTED,
                "error": EXIT_FAILED, "degraded": EXIT_FAILED}


@dataclass(frozen=True)
class Progress:
    """What a progress display is told, a few times per wall-clock second."""

    t: float                 # simulation time, s
    duration: float          # planned duration, s
    realtime_factor: float   # simulated s per wall s so far
    leader: int
    pilot_flown: bool
    suggestion: str          # "switch to 2 in 4.1 s", "switch to 2 now", "stay", ""
    stage: str = "flying"    # "flying", then "writing outputs" once, when the flight is over


class Deferred:
    """A table a :class:`RunResult` reads when it is first asked for: ``load()`` reads it
    from the run folder, where the run streamed it as it flew (cosim.sinks.tables), so the
    run's memory holds no table it wrote."""

    __slots__ = ("load",)

    def __init__(self, load):
        self.load = load


@dataclass(frozen=True)
class RunResult:
    """How a run ended (SciPy-like: ``success``, ``status``, ``message``), its summary and
    its tables.

    The same object whether the run wrote a folder or not; :func:`cosim.load_run` reads a run
    folder back into one. The tables are pyarrow tables (``.to_pandas()``, ``polars.from_arrow``;
    the numeric columns convert without copies), typed by the schemas of
    :mod:`cosim.sinks.tables`, where their columns are listed.

    Attributes
    ----------
    status : str
        "completed", "failed" (a flight failure), "interrupted" (Ctrl-C, SIGTERM, SIGHUP),
        "error", or "degraded" (flown to the end, but advisor updates failed: the pilot was
        without fresh advice for ``summary["advice_missing_s"]``).
    exit_code : int
        0, 1 (failed, error or degraded), 130 / 143 / 129 (interrupted by SIGINT / SIGTERM /
        SIGHUP).
    message : str
    summary : dict
        The content of summary.json.
    out_dir : Path or None
    telemetry : pyarrow.Table or None
        One row per output tick and vehicle (telemetry.parquet).
    advisor : pyarrow.Table or None
        One row per published advisor update (advisor.parquet).
    events : pyarrow.Table or None
        One row per logged event (events.jsonl).
    scenario : cosim.scenario.Scenario or None
        The resolved scenario that was flown (scenario.toml).

    A table is None only when it could not be built (the run folder's summary.json then
    lists the reason under ``output_errors``). A run with a folder streamed its tables there:
    each is read from its file when first used (and kept), so a long flight's result holds
    none in memory until then.
    """

    status: str
    exit_code: int
    message: str
    summary: dict[str, Any]
    out_dir: Path | None
    telemetry: Any = field(default=None, repr=False)
    advisor: Any = field(default=None, repr=False)
    events: Any = field(default=None, repr=False)
    scenario: Any = field(default=None, repr=False)

    def __getattribute__(self, name: str):
        value = object.__getattribute__(self, name)
        if type(value) is Deferred:    # a table in the run folder: read it now, once
            value = value.load()
            object.__setattr__(self, name, value)
        return value

    @property
    def success(self) -> bool:
        return self.status == "completed"
