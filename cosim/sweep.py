"""Monte-Carlo sweeps of scenarios (``cosim sweep``), on one machine or a Dask cluster.

A sweep file (TOML, validated strictly) names a base scenario, fixed overrides, the keys to vary
(grid values, or random draws from named distributions) and optional pairing (each draw flown
once per pair member, for example with the advice followed and ignored). Every run is a pure
function of its resolved scenario, so the executor (a local process pool, a Dask
``LocalCluster`` or a running Dask scheduler) does not change the results table.

Layout of a sweep folder::

    sweep.toml       the sweep file as given (the folder is tied to it: see ``plan.json``)
    plan.json        every run: index, sample, grid cell, pair, seed, overrides
    runs.jsonl       journal, one line per finished run, appended and fsync'ed by the driver
    results.parquet  the table: one row per run, sorted by ``index``
    report.md        statistics, the paired benefit with its confidence interval, failures
    plots/*.png      benefit, distributions of cost and spacing error, failures by kind
    runs/NNNNNN/     per-run output folders, only with ``keep_runs``

Seeds: sample ``s`` gets the scenario seed ``SeedSequence(sweep_seed, spawn_key=(s,))`` and
each random key its own stream ``SeedSequence(sweep_seed, spawn_key=(s, crc32(key)))``, so
adding a varied key leaves the others' draws unchanged. Rows that differ only by grid cell or
pair member share the sample's seed and draws on purpose (common random numbers: a paired
comparison is flown in the same wind and turbulence). Any row can be re-flown alone with the
``rerun`` command stored in the table.

Exactly once: only the driver writes the journal (one driver per folder, a lock file); a row
is keyed by its index, a duplicate completion is dropped, and only an ``error`` or ``lost``
row can be superseded (``retry_failed``). A run whose worker process dies is resubmitted up
to ``max_retries`` times, then recorded with status ``lost``. Rerunning the same sweep into
the same folder skips every run already in the journal; a sweep with more samples extends it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import time
import tomllib
import zlib
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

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

# Columns about how a run was executed, not what it computed; they differ between executors
# and between an interrupted and an uninterrupted sweep, so comparisons leave them out
# (:func:`comparable`). Summary figures measured on the wall clock are listed by name.
EXEC_COLUMNS = ("exec_attempts", "exec_wall_s", "exec_cpu_s", "exec_host", "exec_pid")
WALL_CLOCK_SUMMARY_KEYS = ("wall_time_s", "realtime_factor", "max_behind_realtime_s",
                           "wall_breakdown_s", "advisor_compute_s")

_STATUS = ("ok", "failed", "error", "lost")

# The summary figures report.md discusses (those present in the table), in this order.
REPORT_METRICS = ("cost_integral_m2s", "cost_max_m2", "spacing_error_mean_m",
                  "spacing_error_max_m", "suggestions", "suggestions_accepted",
                  "acceptance_delay_s.mean", "leader_changes", "duration_flown_s",
                  "realtime_factor")


class SweepError(ValueError):
    """A sweep file (or a sweep folder) is invalid; the message is one line."""


# ------------------------------------------------------------------------------------------
# Distributions


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Uniform(_Strict):
    """Uniform on [low, high)."""

    dist: Literal["uniform"]
    low: float
    high: float

    @model_validator(mode="after")
    def _order(self) -> Uniform:
        if not self.high > self.low:
            raise ValueError(f"high ({self.high:g}) must be > low ({self.low:g})")
        return self

    def draw(self, rng) -> float:
        return float(rng.uniform(self.low, self.high))


class LogUniform(_Strict):
    """Log-uniform on [low, high), 0 < low < high (scale parameters such as gains)."""

    dist: Literal["loguniform"]
    low: float = Field(gt=0.0)
    high: float = Field(gt=0.0)

    @model_validator(mode="after")
    def _order(self) -> LogUniform:
        if not self.high > self.low:
            raise ValueError(f"high ({self.high:g}) must be > low ({self.low:g})")
        return self

    def draw(self, rng) -> float:
        return float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))


class Normal(_Strict):
    """Normal(mean, std), optionally truncated to [low, high] (exact inverse-CDF draw)."""

    dist: Literal["normal"]
    mean: float
    std: float = Field(gt=0.0)
    low: float | None = None
    high: float | None = None

    @model_validator(mode="after")
    def _order(self) -> Normal:
        if self.low is not None and self.high is not None and not self.high > self.low:
            raise ValueError(f"high ({self.high:g}) must be > low ({self.low:g})")
        return self

    def draw(self, rng) -> float:
        if self.low is None and self.high is None:
            return float(rng.normal(self.mean, self.std))
        from scipy.stats import truncnorm

        a = -math.inf if self.low is None else (self.low - self.mean) / self.std
        b = math.inf if self.high is None else (self.high - self.mean) / self.std
        return float(truncnorm.ppf(rng.uniform(), a, b, loc=self.mean, scale=self.std))


class LogNormal(_Strict):
    """exp(Normal(mu, sigma)): positive, right-skewed."""

    dist: Literal["lognormal"]
    mu: float
    sigma: float = Field(gt=0.0)

    def draw(self, rng) -> float:
        return float(rng.lognormal(self.mu, self.sigma))


class Triangular(_Strict):
    """Triangular on [low, high] with its peak at mode."""

    dist: Literal["triangular"]
    low: float
    mode: float
    high: float

    @model_validator(mode="after")
    def _order(self) -> Triangular:
        if not (self.low <= self.mode <= self.high and self.high > self.low):
            raise ValueError("need low <= mode <= high and high > low")
        return self

    def draw(self, rng) -> float:
        return float(rng.triangular(self.low, self.mode, self.high))


class Integers(_Strict):
    """Uniform integers low..high, both included."""

    dist: Literal["integers"]
    low: int
    high: int

    @model_validator(mode="after")
    def _order(self) -> Integers:
        if self.high < self.low:
            raise ValueError(f"high ({self.high}) must be >= low ({self.low})")
        return self

    def draw(self, rng) -> int:
        return int(rng.integers(self.low, self.high, endpoint=True))


class Choice(_Strict):
    """One of ``values`` (any TOML scalars), with optional relative ``weights``."""

    dist: Literal["choice"]
    values: list[bool | int | float | str] = Field(min_length=1)
    weights: list[float] | None = None

    @model_validator(mode="after")
    def _weights(self) -> Choice:
        if self.weights is not None:
            if len(self.weights) != len(self.values):
                raise ValueError(f"weights has {len(self.weights)} entries, values "
                                 f"{len(self.values)}")
            if any(w < 0 for w in self.weights) or not sum(self.weights) > 0:
                raise ValueError("weights must be >= 0 with a positive sum")
        return self

    def draw(self, rng):
        p = None
        if self.weights is not None:
            total = sum(self.weights)
            p = [w / total for w in self.weights]
        return self.values[int(rng.choice(len(self.values), p=p))]


DISTRIBUTIONS: dict[str, type[_Strict]] = {
    "uniform": Uniform, "loguniform": LogUniform, "normal": Normal, "lognormal": LogNormal,
    "triangular": Triangular, "integers": Integers, "choice": Choice,
}


class Grid(_Strict):
    """Grid values: every run of a sample is flown once per value (crossed with other grids)."""

    values: list[bool | int | float | str] = Field(min_length=1)


# ------------------------------------------------------------------------------------------
# The sweep file


class _SweepFile(_Strict):
    name: str | None = Field(None, min_length=1, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    description: str = ""
    base: str = Field("survey", min_length=1)
    runs: int = Field(gt=0, le=10_000_000)
    seed: int = Field(ge=0, le=2**63 - 1)
    set: dict[str, Any] = Field(default_factory=dict)
    vary: dict[str, Any] = Field(default_factory=dict)
    pair: dict[str, dict[str, Any]] = Field(default_factory=dict)


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file.

    Attributes
    ----------
    name : str
        Sweep name (the file stem unless the file sets ``name``).
    base : str
        The base scenario: a built-in name or an absolute path.
    runs : int
        Number of samples; total runs = runs * grid cells * pair members.
    seed : int
        The sweep seed.
    fixed : tuple of (str, value)
        Overrides applied to every run.
    grid : tuple of (str, tuple)
        Grid keys and their values (crossed with each other).
    random : tuple of (str, distribution)
        Keys drawn per sample.
    pairs : tuple of (str, tuple of (str, value))
        Pair members: label and its overrides (empty when the sweep is unpaired).
    source : str
        Where the sweep came from (for messages).
    text : str
        The sweep file's text.
    """

    name: str
    base: str
    runs: int
    seed: int
    fixed: tuple[tuple[str, Any], ...] = ()
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    random: tuple[tuple[str, Any], ...] = ()
    pairs: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    description: str = ""
    source: str = "<sweep>"
    text: str = ""

    @property
    def n_cells(self) -> int:
        """Number of grid cells (1 without grid keys)."""
        return math.prod(len(v) for _, v in self.grid)

    @property
    def n_pairs(self) -> int:
        """Number of pair members (1 when unpaired)."""
        return max(1, len(self.pairs))

    @property
    def n_runs(self) -> int:
        """Total number of runs."""
        return self.runs * self.n_cells * self.n_pairs

    @property
    def varied_keys(self) -> tuple[str, ...]:
        """Grid and random keys, in file order: the varied-value columns of the table."""
        return tuple(k for k, _ in self.grid) + tuple(k for k, _ in self.random)


def _flatten(d: dict[str, Any], prefix: str = "", stop: Callable[[dict], bool] | None = None
             ) -> dict[str, Any]:
    # `[set]` accepts both `"wind.east_mps" = 3` and nested `[set.wind] east_mps = 3`.
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and not (stop is not None and stop(v)):
            out.update(_flatten(v, f"{key}.", stop))
        else:
            out[key] = v
    return out


def _is_spec(v: dict) -> bool:
    return "dist" in v or "values" in v


def _pyd_line(err: ValidationError) -> str:
    msgs = []
    for e in err.errors(include_url=False):
        loc = ".".join(str(x) for x in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "missing":
            msg = "required key is missing"
        inp = e.get("input")
        got = "" if e["type"] in ("missing", "extra_forbidden") or isinstance(
            inp, dict | list) else f" (got {inp!r})"
        msgs.append(f"{loc}: {msg}{got}" if loc else msg + got)
    return "; ".join(msgs)


def _toml_literal(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest repr: round-trips exactly
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_literal(x) for x in v) + "]"
    if isinstance(v, dict):  # an inline table, e.g. one pilot action
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_literal(x)}"
                               for k, x in v.items()) + "}"
    raise SweepError(f"cannot pass a {type(v).__name__} ({v!r}) as a scenario override")


def _override_strings(items) -> list[str]:
    return [f"{k}={_toml_literal(v)}" for k, v in items]


def builtin_sweeps() -> dict[str, Path]:
    """Built-in sweep names mapped to their files (shipped in ``cosim/sweeps/``)."""
    d = Path(__file__).resolve().parent / "sweeps"
    return {p.stem: p for p in sorted(d.glob("*.toml"))} if d.is_dir() else {}


def load_sweep(source: str | Path, runs: int | None = None) -> Sweep:
    """Load and validate a sweep file (or a built-in sweep by name).

    ``runs``, when given, replaces the file's number of samples.

    Every varied key, fixed override and pair member is checked against the base scenario's
    schema with the scenario module's own override mechanism, and every planned run is
    resolved once, so a sweep that loads flies without input errors.

    Raises
    ------
    SweepError
        One line naming the file, the key and what was expected.
    """
    from cosim import scenario as scn

    s = str(source)
    builtins = builtin_sweeps()
    path = builtins[s] if s in builtins else Path(s).expanduser()
    where = f"{s} ({path.name})" if s in builtins else str(path)
    if not path.is_file():
        raise SweepError(f"{s}: no such sweep file and not a built-in sweep (built-in: "
                         f"{', '.join(builtins) or 'none'})")
    try:
        text = path.read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except (OSError, UnicodeDecodeError) as exc:
        raise SweepError(f"{where}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{where}: not valid TOML: {exc}") from None
    if runs is not None:
        data["runs"] = runs
    try:
        raw = _SweepFile.model_validate(data)
    except ValidationError as err:
        raise SweepError(f"{where}: {_pyd_line(err)}") from None

    # The base: a built-in scenario name, else a file relative to the sweep file.
    base = raw.base
    if base not in scn.builtin_scenarios():
        p = Path(base).expanduser()
        if not p.is_absolute():
            p = (path.parent / p).resolve()
        if not p.is_file():
            raise SweepError(f"{where}: base: {raw.base!r} is neither a built-in scenario "
                             f"({', '.join(scn.builtin_scenarios()) or 'none'}) nor a file")
        base = str(p)

    fixed = tuple(_flatten(raw.set).items())
    grid: list[tuple[str, tuple]] = []
    random: list[tuple[str, Any]] = []
    vary = _flatten(raw.vary, stop=_is_spec)
    for key, spec in vary.items():
        here = f"vary.{key}"
        if not isinstance(spec, dict):
            raise SweepError(f"{where}: {here}: expected a table with `values = [...]` (grid) "
                             f"or `dist = \"...\"` (random draw), got {spec!r}")
        if key == "seed":
            raise SweepError(f"{where}: {here}: the scenario seed is set per run by the sweep "
                             "(from the sweep seed and the sample); vary something else")
        try:
            if "dist" in spec:
                kind = spec["dist"]
                if not isinstance(kind, str) or kind not in DISTRIBUTIONS:
                    raise SweepError(f"{where}: {here}.dist: unknown distribution {kind!r} "
                                     f"(known: {', '.join(DISTRIBUTIONS)})")
                random.append((key, DISTRIBUTIONS[kind].model_validate(spec)))
            else:
                grid.append((key, tuple(Grid.model_validate(spec).values)))
        except ValidationError as err:
            raise SweepError(f"{where}: {here}: {_pyd_line(err)}") from None
    pairs = []
    for label, members in raw.pair.items():
        if not label.replace("-", "").replace("_", "").isalnum():
            raise SweepError(f"{where}: pair.{label}: labels are letters, digits, - and _")
        pairs.append((label, tuple(_flatten(members).items())))
    if len(pairs) == 1:
        raise SweepError(f"{where}: pair: needs at least 2 members (got only {pairs[0][0]!r})")
    keys_seen: dict[str, str] = {}
    for section, items in (("set", fixed), ("vary", [(k, None) for k in vary]),
                           *((f"pair.{lab}", m) for lab, m in pairs)):
        for k, _ in items:
            if k == "seed":
                raise SweepError(f"{where}: {section}.seed: the scenario seed is set per run "
                                 "by the sweep")
            prev = keys_seen.get(k)
            if prev is not None and not (prev.startswith("pair.") and
                                         section.startswith("pair.")):
                raise SweepError(f"{where}: {section}.{k}: already set in [{prev}]")
            keys_seen[k] = section

    sweep = Sweep(name=raw.name or path.stem, base=base, runs=raw.runs, seed=raw.seed,
                  fixed=fixed, grid=tuple(grid), random=tuple(random), pairs=tuple(pairs),
                  description=raw.description, source=where, text=text)

    # Each key alone against the base (errors name the sweep section), then every run.
    def check(section: str, items) -> None:
        ov = _override_strings(list(fixed) + list(items))
        try:
            scn.load_scenario(sweep.base, ov)
        except scn.ScenarioError as exc:
            raise SweepError(f"{where}: {section}: {_scenario_msg(exc, sweep.base, ov)}"
                             ) from None

    check("set", [])
    for key, values in grid:
        for v in values:
            check(f"vary.{key}", [(key, v)])
    for lab, members in pairs:
        check(f"pair.{lab}", members)
    for spec in plan_runs(sweep):
        try:
            spec.scenario()
        except scn.ScenarioError as exc:
            msg = _scenario_msg(exc, spec.base, list(spec.overrides))
            raise SweepError(f"{where}: run {spec.index} (sample {spec.sample}): {msg}"
                             ) from None
    return sweep


def _scenario_msg(exc: Exception, base: str, overrides: list[str]) -> str:
    # The scenario module prefixes its messages with its own source and the overrides
    # ("survey (survey.toml) (with --set ...): key: message"); the sweep message says where
    # instead, so keep only "key: message".
    from cosim import scenario as scn

    msg = str(exc)
    try:
        path = scn.resolve_scenario_source(base)
    except ValueError:
        return msg
    where = f"{base} ({path.name})" if base in scn.builtin_scenarios() else str(path)
    for prefix in (f"{where} (with --set {' '.join(overrides)}): ", f"{where}: "):
        if msg.startswith(prefix):
            return msg[len(prefix):]
    return msg


# ------------------------------------------------------------------------------------------
# The plan: one RunSpec per run


@dataclass(frozen=True)
class RunSpec:
    """One planned run.

    Attributes
    ----------
    index : int
        Row index, ``(sample * n_cells + cell) * n_pairs + pair_index``.
    sample, cell : int
        Random-draw sample and grid cell.
    pair : str
        Pair label ("" when unpaired).
    seed : int
        The scenario seed (shared by the rows of one sample).
    values : tuple of (str, value)
        The varied keys' values (grid and random), in sweep-file order.
    overrides : tuple of str
        Every ``key=value`` override of this run (seed, fixed, varied, pair), TOML literals.
    base : str
        The base scenario.
    """

    index: int
    sample: int
    cell: int
    pair: str
    seed: int
    values: tuple[tuple[str, Any], ...]
    overrides: tuple[str, ...]
    base: str

    def scenario(self):
        """The resolved, validated :class:`cosim.scenario.Scenario` of this run."""
        from cosim.scenario import load_scenario

        return load_scenario(self.base, list(self.overrides))

    def task(self, out_dir: str | None = None) -> RunTask:
        """The :class:`RunTask` that flies this run (its scenario resolved here)."""
        from cosim.scenario import dump_toml

        return RunTask(index=self.index, scenario_toml=dump_toml(self.scenario()),
                       out_dir=out_dir)

    @property
    def rerun(self) -> str:
        """A shell command that flies this run alone with ``cosim run``."""
        import shlex

        return "cosim run " + " ".join(
            [shlex.quote(self.base)] + [f"--set {shlex.quote(o)}" for o in self.overrides])


def _sample_seed(sweep_seed: int, sample: int) -> int:
    import numpy as np

    return int(np.random.SeedSequence(sweep_seed, spawn_key=(sample,)).generate_state(
        1, np.uint32)[0])


def _draw(sweep_seed: int, sample: int, key: str, dist) -> Any:
    import numpy as np

    ss = np.random.SeedSequence(sweep_seed, spawn_key=(sample, zlib.crc32(key.encode())))
    return dist.draw(np.random.default_rng(ss))


def plan_runs(sweep: Sweep) -> list[RunSpec]:
    """Every run of ``sweep``, in index order (deterministic: a function of the file only)."""
    import itertools

    cells = list(itertools.product(*(v for _, v in sweep.grid))) or [()]
    pairs = sweep.pairs or (("", ()),)
    specs = []
    index = 0
    for s in range(sweep.runs):
        seed = _sample_seed(sweep.seed, s)
        drawn = tuple((k, _draw(sweep.seed, s, k, d)) for k, d in sweep.random)
        for c, cell in enumerate(cells):
            values = tuple(zip((k for k, _ in sweep.grid), cell)) + drawn
            for label, members in pairs:
                ov = [f"seed={seed}", *_override_strings(sweep.fixed),
                      *_override_strings(values), *_override_strings(members)]
                specs.append(RunSpec(index=index, sample=s, cell=c, pair=label, seed=seed,
                                     values=values, overrides=tuple(ov), base=sweep.base))
                index += 1
    return specs


def _plan_digest(sweep: Sweep, specs: list[RunSpec]) -> str:
    h = hashlib.sha256(sweep.base.encode())
    for sp in specs:
        h.update(repr((sp.index, sp.overrides)).encode())
    return h.hexdigest()


# ------------------------------------------------------------------------------------------
# Flying one run (executes on a worker)


@dataclass(frozen=True)
class RunTask:
    """What a worker needs to fly one run: self-contained, picklable.

    The scenario travels resolved, as TOML text (:func:`cosim.scenario.dump_toml`, which
    loads back to the identical scenario), so a remote worker needs neither the sweep file
    nor the base scenario file; only a mission path given as a file must exist there.

    Attributes
    ----------
    index : int
        Row index.
    scenario_toml : str
        The run's resolved scenario.
    out_dir : str or None
        Per-run output folder (``keep_runs``), else None: nothing is written by the run.
    """

    index: int
    scenario_toml: str
    out_dir: str | None = None


def _flatten_summary(summary: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in _flatten(summary).items():
        if isinstance(v, list | tuple):
            # Lists (e.g. per-vehicle figures) become JSON text: one cell per run.
            out[k] = json.dumps(v)
        elif v is None or isinstance(v, bool | int | float | str):
            out[k] = v
        else:
            out[k] = str(v)
    return out


def _one_line_msg(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return (text[:497] + "...") if len(text) > 500 else text


def fly(task: RunTask) -> dict[str, Any]:
    """Fly one run and return its table row (without the plan columns).

    A Python exception inside the run is a result (status ``error``, its type in
    ``failure_kind``), so it neither kills the worker nor triggers executor retries; only a
    dying process does.
    """
    import platform

    t0, c0 = time.perf_counter(), time.process_time()
    row: dict[str, Any] = {}
    try:
        from cosim.runner import run
        from cosim.scenario import parse_scenario

        sc = parse_scenario(tomllib.loads(task.scenario_toml), where=f"run {task.index}")
        out = Path(task.out_dir) if task.out_dir else None
        result = run(sc, out_dir=out, plot=out is not None)
        head, summary = _classify(result)
        row.update(_flatten_summary(summary))
        row.update(head)
    except Exception as exc:
        row.update(status="error", failure_kind=type(exc).__name__, message=_one_line_msg(exc))
    # CPU time of the whole worker process (the advisor thread included): what the run
    # cost, whatever else shared the cores.
    row.update(exec_wall_s=time.perf_counter() - t0, exec_cpu_s=time.process_time() - c0,
               exec_host=platform.node(), exec_pid=os.getpid())
    return row


def _classify(result: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    # (status columns, summary figures) of a cosim.runner.RunResult.
    summary = dict(result.summary)
    status = summary.pop("status", result.status)
    message = summary.pop("message", result.message)
    summary.pop("seed", None)  # the row has it already
    if status == "completed":
        return {"status": "ok", "failure_kind": None, "message": None}, summary
    if status == "failed":
        fails = summary.get("failures") or [{}]
        kind = str(fails[0].get("kind") or "failure")
        return {"status": "failed", "failure_kind": kind, "message": message}, summary
    # "error" (an exception inside the runner, which it reports as "Type: text") or
    # "interrupted" (the run saw a KeyboardInterrupt): not a flight result; --retry-failed
    # flies it again.
    kind = "interrupted" if status == "interrupted" else message.partition(":")[0] or "error"
    return {"status": "error", "failure_kind": kind, "message": message}, summary


# ------------------------------------------------------------------------------------------
# Executors: each yields (index, row) as runs finish


def _pool_init() -> None:
    import signal

    # Ctrl-C (sent to the whole process group by a terminal) belongs to the driver, which
    # stops the pool; a worker must not record a run cut short by it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _lost_row(why: str) -> dict[str, Any]:
    return {"status": "lost", "failure_kind": "worker_lost", "message": why}


def _drive_pool(tasks: list[RunTask], task_fn, workers: int, max_retries: int,
                attempts: Counter) -> Iterator[tuple[int, dict]]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    if "forkserver" in mp.get_all_start_methods():
        # Fork-safe (no threads of this process are copied) and cheap: workers fork from a
        # server that has imported the runner once, instead of importing it each.
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["cosim.sweep", "cosim.runner", "cosim.formation"])
    else:
        ctx = mp.get_context("spawn")
    pending = deque(tasks)
    # A dead worker breaks the whole pool and fails every in-flight run with it, so the
    # pool cannot say whose run killed it. Those runs become suspects and are flown again
    # one at a time: a run that kills its worker then only charges attempts to itself.
    suspects: set[int] = set()
    idle_breaks = 0  # pools that broke before flying anything: workers cannot start
    while pending:
        if idle_breaks > 3:
            raise RuntimeError("the local process pool breaks before running anything "
                               "(its workers cannot start)")
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_pool_init)
        inflight: dict[Any, RunTask] = {}
        broken = False
        try:
            while (pending and not broken) or inflight:
                # At most `workers` submitted: each in-flight run is really running, so a
                # broken pool charges an attempt only to runs that were on a worker.
                while pending and not broken and len(inflight) < workers:
                    if inflight and (pending[0].index in suspects or
                                     any(t.index in suspects for t in inflight.values())):
                        break
                    t = pending[0]
                    try:
                        fut = pool.submit(task_fn, t)
                    except BrokenProcessPool:
                        broken = True  # a worker died since the last wait(); t never ran
                        idle_breaks += not inflight
                        break
                    pending.popleft()
                    attempts[t.index] += 1
                    inflight[fut] = t
                done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for f in done:
                    t = inflight.pop(f)
                    try:
                        row = f.result()
                    except BrokenProcessPool:
                        broken = True
                        suspects.add(t.index)
                        idle_breaks = 0
                        if attempts[t.index] > max_retries:
                            yield t.index, _lost_row(
                                f"its worker process died on all {attempts[t.index]} attempts")
                        else:
                            pending.appendleft(t)
                        continue
                    except Exception as exc:  # e.g. an unpicklable result
                        row = {"status": "error", "failure_kind": type(exc).__name__,
                               "message": _one_line_msg(exc)}
                    yield t.index, row
        except BaseException:
            # Interrupted (Ctrl-C, or the driver stopped reading): do not wait minutes for
            # the runs in flight; they are not journaled and will be flown on resume.
            # (ProcessPoolExecutor has no public terminate before Python 3.14.)
            for proc in list(getattr(pool, "_processes", {}).values()):
                with contextlib.suppress(Exception):
                    proc.terminate()
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _drive_dask(tasks: list[RunTask], task_fn, address: str, workers: int, max_retries: int,
                attempts: Counter, tag: str) -> Iterator[tuple[int, dict]]:
    import logging

    import dask
    from distributed import Client, KilledWorker, LocalCluster, as_completed

    with contextlib.ExitStack() as stack:
        if address == "local":
            # The scheduler of a LocalCluster lives in this process: its allowed-failures is
            # the retry bound (a remote scheduler applies its own settings). A dying worker
            # charges a failure to every task assigned to it; worker-saturation 1.0 assigns
            # a single-threaded worker one task at a time, so only the run that was flying
            # is charged (no prefetch lost: runs take seconds, dispatch milliseconds).
            stack.enter_context(dask.config.set({
                "distributed.scheduler.allowed-failures": max_retries,
                "distributed.scheduler.worker-saturation": 1.0}))
            cluster = stack.enter_context(LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True,
                dashboard_address=None, silence_logs=logging.ERROR))
            client = stack.enter_context(Client(cluster))
        else:
            try:
                # Connection timeout: dask's `distributed.comm.timeouts.connect` (30 s).
                client = stack.enter_context(Client(address))
            except (OSError, TimeoutError) as exc:
                raise SweepError(f"--dask {address}: cannot reach the scheduler: "
                                 f"{_one_line_msg(exc)}") from None
        by_key = {}
        futures = []
        for t in tasks:
            attempts[t.index] += 1
            key = f"cosim-sweep-{tag}-{t.index:07d}"
            fut = client.submit(task_fn, t, key=key, pure=False)
            by_key[fut.key] = t
            futures.append(fut)
        try:
            for fut in as_completed(futures):
                t = by_key[fut.key]
                try:
                    row = fut.result()
                except KilledWorker as exc:
                    row = _lost_row(f"dask: {_one_line_msg(exc)}")
                except Exception as exc:
                    row = {"status": "error", "failure_kind": type(exc).__name__,
                           "message": _one_line_msg(exc)}
                fut.release()
                yield t.index, row
        finally:
            client.cancel(futures)


# ------------------------------------------------------------------------------------------
# The driver


@dataclass(frozen=True)
class SweepResult:
    """Outcome of :func:`run_sweep` (shaped like SciPy's results).

    Attributes
    ----------
    success : bool
        Every run has a row and none is ``error`` or ``lost`` (flight failures are results).
    message : str
        One line for people.
    out_dir : Path
        The sweep folder.
    table : pyarrow.Table
        results.parquet, sorted by index.
    n_runs, n_new, n_skipped : int
        Planned runs, runs flown now, runs already done before (resume).
    counts : dict
        Rows per status (ok, failed, error, lost).
    failures : dict
        Rows per failure kind.
    """

    success: bool
    message: str
    out_dir: Path
    table: Any
    n_runs: int
    n_new: int
    n_skipped: int
    counts: dict[str, int] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)


def _read_journal(path: Path) -> dict[int, dict]:
    rows: dict[int, dict] = {}
    if not path.is_file():
        return rows
    with path.open("r", encoding="utf-8") as fh:
        for line in fh:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line torn by a crash of the driver: that run is flown again
            if isinstance(row, dict) and isinstance(row.get("index"), int):
                # Exactly once: the first final row (ok, failed) of an index stands; an
                # `error` or `lost` row is superseded by a later row (--retry-failed).
                prev = rows.get(row["index"])
                if prev is None or prev.get("status") in ("error", "lost"):
                    rows[row["index"]] = row
    return rows


def _repair_journal(path: Path) -> None:
    # A driver killed in the middle of a write leaves a torn last line; cut it off so the
    # next appended row starts on a line of its own (the torn run is simply flown again).
    if not path.is_file():
        return
    with path.open("rb+") as fh:
        data = fh.read()
        if data and not data.endswith(b"\n"):
            fh.truncate(data.rfind(b"\n") + 1)


def _plan_runs_json(specs: list[RunSpec]) -> list[dict[str, Any]]:
    return [{"index": s.index, "sample": s.sample, "cell": s.cell, "pair": s.pair,
             "seed": s.seed, "overrides": list(s.overrides)} for s in specs]


def _prepare_dir(sweep: Sweep, specs: list[RunSpec], out_dir: Path) -> None:
    # plan.json ties the folder to one plan. Runs are numbered sample-major, so a sweep with
    # more samples (a larger `runs`, the rest unchanged) extends the plan: its first runs are
    # the old ones, and the folder accepts it (more samples for an existing study).
    plan_file = out_dir / "plan.json"
    runs = _plan_runs_json(specs)
    if plan_file.is_file():
        try:
            old = json.loads(plan_file.read_text(encoding="utf-8"))
            old_runs = old["runs"]
            same_base = old["base"] == sweep.base
        except (OSError, ValueError, KeyError, TypeError):
            raise SweepError(f"{plan_file}: unreadable; not a sweep folder") from None
        if not same_base or len(old_runs) > len(runs) or runs[:len(old_runs)] != old_runs:
            raise SweepError(f"{out_dir}: holds a different sweep (its plan.json does not "
                             "match this sweep file; only adding samples is allowed); choose "
                             "another --out")
        if len(old_runs) == len(runs):
            return
    elif out_dir.exists() and any(p.name != "sweep.toml" for p in out_dir.iterdir()):
        # (a folder with only sweep.toml is one whose first start died before the plan)
        raise SweepError(f"{out_dir}: exists and is not a sweep folder; choose another --out")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "sweep.toml").write_text(sweep.text, encoding="utf-8")
    plan = {"digest": _plan_digest(sweep, specs), "name": sweep.name, "base": sweep.base,
            "seed": sweep.seed, "samples": sweep.runs, "runs": runs}
    tmp = plan_file.with_suffix(".tmp")
    tmp.write_text(json.dumps(plan, indent=1), encoding="utf-8")
    os.replace(tmp, plan_file)


@contextlib.contextmanager
def _locked(out_dir: Path):
    try:
        import fcntl
    except ImportError:  # not POSIX: no advisory locks; one driver per folder is on the user
        yield
        return
    with (out_dir / ".lock").open("w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise SweepError(f"{out_dir}: another sweep is writing to this folder") from None
        yield


def _row(spec: RunSpec, result: dict[str, Any], attempts: int) -> dict[str, Any]:
    row: dict[str, Any] = {"index": spec.index, "sample": spec.sample, "cell": spec.cell,
                           "pair": spec.pair, "seed": spec.seed}
    for k, v in spec.values:
        row[k] = v
    row["status"] = result.get("status")
    row["failure_kind"] = result.get("failure_kind")
    row["message"] = result.get("message")
    for k, v in result.items():
        if k in row or k in EXEC_COLUMNS:
            continue
        row[k if k not in row else f"summary.{k}"] = v
    row["rerun"] = spec.rerun
    row["exec_attempts"] = attempts
    for k in EXEC_COLUMNS[1:]:
        row[k] = result.get(k)
    return row


def _column_type(values: list[Any]):
    import pyarrow as pa

    kinds = {type(v) for v in values if v is not None}
    if not kinds:
        return pa.null()
    if kinds == {bool}:
        return pa.bool_()
    if kinds <= {int}:
        return pa.int64()
    if kinds <= {int, float}:
        return pa.float64()
    return pa.string()


def _to_table(rows: list[dict[str, Any]], sweep: Sweep):
    import pyarrow as pa

    rows = sorted(rows, key=lambda r: r["index"])
    head = ["index", "sample", "cell", "pair", "seed", *sweep.varied_keys, "status",
            "failure_kind", "message"]
    tail = ["rerun", *EXEC_COLUMNS]
    middle = sorted({k for r in rows for k in r} - set(head) - set(tail))
    text = {"pair", "status", "failure_kind", "message", "rerun", "exec_host"}
    cols = {}
    for name in head + middle + tail:
        vals = [r.get(name) for r in rows]
        typ = _column_type(vals)
        if typ == pa.null():
            # No value in any row (no failure, an advice never accepted): give the column
            # the type it has when it does have values, so tables of sweeps concatenate.
            typ = pa.string() if name in text else pa.float64()
        if typ == pa.string():
            vals = [v if v is None or isinstance(v, str) else json.dumps(v) for v in vals]
        elif typ == pa.float64():
            vals = [None if v is None else float(v) for v in vals]
        cols[name] = pa.array(vals, type=typ)
    return pa.table(cols)


def read_table(out_dir: str | Path):
    """The results table of a sweep folder (pyarrow.Table, sorted by index)."""
    import pyarrow.parquet as pq

    return pq.read_table(Path(out_dir) / "results.parquet")


def comparable(table):
    """``table`` without the columns that depend on how or how fast it was executed.

    Drops :data:`EXEC_COLUMNS` and summary figures measured on the wall clock (real-time
    factor, advisor compute times), so tables from different executors compare equal.
    """
    keep = [c for c in table.column_names
            if c not in EXEC_COLUMNS and not any(c == w or c.startswith(w + ".")
                                                 for w in WALL_CLOCK_SUMMARY_KEYS)]
    return table.select(keep)


def _write_table(table, out_dir: Path) -> None:
    import pyarrow.parquet as pq

    tmp = out_dir / "results.parquet.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, out_dir / "results.parquet")


class _Progress:
    """Runs done, failures and an ETA on a terminal; silent otherwise."""

    def __init__(self, total: int, done: int, enabled: bool, failed: int = 0):
        self._p = None
        self.failed = failed
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._p = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(),
                           TextColumn("{task.fields[fail]} failed"), TimeElapsedColumn(),
                           TextColumn("ETA"), TimeRemainingColumn(), transient=False,
                           console=Console(stderr=True))  # stdout stays for the results
        self._task = self._p.add_task("sweep", total=total, completed=done, fail=failed)
        self._p.start()

    def advance(self, failed: bool) -> None:
        self.failed += failed
        if self._p is not None:
            self._p.update(self._task, advance=1, fail=self.failed)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()


def run_sweep(sweep: Sweep | str | Path, out_dir: str | Path, *, dask: str | None = None,
              workers: int | None = None, keep_runs: bool = False,
              max_retries: int | None = None,
              retry_failed: bool = False, progress: bool = False, report: bool = True,
              task: Callable[[RunTask], dict] | None = None) -> SweepResult:
    """Fly every run of a sweep that is not yet in ``out_dir``, then write the table.

    Parameters
    ----------
    sweep : Sweep or str or Path
        A loaded sweep, a sweep file or a built-in sweep name.
    out_dir : str or Path
        The sweep folder; rerunning into the same folder resumes.
    dask : str or None
        None: a local process pool. ``"local"``: a Dask ``LocalCluster``. ``"tcp://HOST:PORT"``
        (or any address ``distributed.Client`` accepts): a running scheduler, whose workers
        must have cosim installed.
    workers : int or None
        Worker processes for the pool or the LocalCluster (default: all cores). Not used
        with a remote scheduler (giving it is an error).
    keep_runs : bool
        Write a full run folder per run under ``out_dir/runs/``.
    max_retries : int or None
        How many times a run whose worker died is resubmitted before it is ``lost``
        (default 2). Not with a remote scheduler, whose ``allowed-failures`` setting rules
        (giving it is an error).
    retry_failed : bool
        On resume, fly again the runs recorded as ``error`` or ``lost``.
    progress : bool
        Show a progress bar (runs done, failures, ETA).
    report : bool
        Write report.md and plots/ when the sweep is complete.
    task : callable or None
        The function that flies one :class:`RunTask` and returns its row (default
        :func:`fly`); it must be importable by the workers.

    Raises
    ------
    SweepError
        Bad sweep file, folder holding another sweep, unreachable scheduler, bad options.
    """
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    if max_retries is not None and dask not in (None, "local"):
        raise SweepError("--max-retries applies to the local pool and --dask local; a remote "
                         "scheduler retries as its distributed.scheduler.allowed-failures "
                         "says")
    max_retries = 2 if max_retries is None else max_retries
    if max_retries < 0:
        raise SweepError(f"max_retries must be >= 0 (got {max_retries})")
    if workers is not None and workers < 1:
        raise SweepError(f"workers must be >= 1 (got {workers})")
    if workers is not None and dask not in (None, "local"):
        raise SweepError("--workers applies to the local pool and --dask local; a remote "
                         "scheduler has the workers it has")
    workers = workers or os.cpu_count() or 1
    out_dir = Path(out_dir)
    specs = plan_runs(sweep)
    _prepare_dir(sweep, specs, out_dir)
    task_fn = task or fly
    with _locked(out_dir):
        journal = out_dir / "runs.jsonl"
        _repair_journal(journal)
        done = _read_journal(journal)
        if retry_failed:
            done = {i: r for i, r in done.items() if r.get("status") not in ("error", "lost")}
        todo = [s for s in specs if s.index not in done]
        n_skipped = len(specs) - len(todo)
        by_index = {s.index: s for s in specs}
        tasks = [s.task(str((out_dir / "runs" / f"{s.index:06d}").resolve())
                        if keep_runs else None) for s in todo]
        attempts: Counter = Counter()
        bar = _Progress(len(specs), n_skipped, progress,
                        failed=sum(r.get("status") != "ok" for r in done.values()))
        n_new = 0
        try:
            if tasks:
                if dask is None:
                    stream = _drive_pool(tasks, task_fn, min(workers, len(tasks)),
                                         max_retries, attempts)
                else:
                    tag = _plan_digest(sweep, specs)[:10]
                    stream = _drive_dask(tasks, task_fn, dask, min(workers, len(tasks)),
                                         max_retries, attempts, tag)
                # closing(): an interrupt here stops the executor at once, not at GC.
                with contextlib.closing(stream), journal.open("a", encoding="utf-8") as fh:
                    for index, result in stream:
                        if index in done:
                            continue  # a duplicate completion: the first one stands
                        if index not in by_index:
                            continue  # not a run of this plan (cannot happen; be safe)
                        row = _row(by_index[index], result, attempts[index])
                        fh.write(json.dumps(row) + "\n")
                        fh.flush()
                        os.fsync(fh.fileno())
                        done[index] = row
                        n_new += 1
                        bar.advance(row["status"] != "ok")
        finally:
            bar.close()
            rows = [r for i, r in sorted(_read_journal(journal).items()) if i in by_index]
            table = _to_table(rows, sweep)
            if rows:
                _write_table(table, out_dir)
    counts = Counter(r["status"] for r in rows)
    failures = Counter(r["failure_kind"] for r in rows if r["status"] != "ok")
    if report and rows:
        write_report(table, sweep, out_dir)
    bad = counts.get("error", 0) + counts.get("lost", 0)
    complete = len(rows) == len(specs)
    success = complete and bad == 0
    msg = (f"{len(rows)}/{len(specs)} runs: {counts.get('ok', 0)} ok, "
           f"{counts.get('failed', 0)} flight failures, {counts.get('error', 0)} errors, "
           f"{counts.get('lost', 0)} lost; {n_new} flown now, {n_skipped} already done")
    return SweepResult(success=success, message=msg, out_dir=out_dir, table=table,
                       n_runs=len(specs), n_new=n_new, n_skipped=n_skipped,
                       counts=dict(counts), failures=dict(failures))


# ------------------------------------------------------------------------------------------
# Report


def _metric_columns(table) -> list[str]:
    import pyarrow as pa

    skip = {"index", "sample", "cell", "seed", *EXEC_COLUMNS}
    out = []
    for name in table.column_names:
        typ = table.schema.field(name).type
        if name in skip or not (pa.types.is_floating(typ) or pa.types.is_integer(typ)):
            continue
        out.append(name)
    return out


def _pick(cols: list[str], *words: str) -> str | None:
    for c in cols:
        if all(w in c for w in words):
            return c
    return None


def _ci(diff) -> tuple[float, float, float]:
    import numpy as np
    from scipy import stats

    n = len(diff)
    mean = float(np.mean(diff))
    if n < 2:
        return mean, math.nan, math.nan
    half = float(stats.t.ppf(0.975, n - 1) * np.std(diff, ddof=1) / math.sqrt(n))
    return mean, mean - half, mean + half


def paired_differences(table, sweep: Sweep, metric: str) -> dict[str, Any]:
    """Paired differences ``metric[other] - metric[first]`` per (sample, cell), ok rows only.

    The first pair member is the treatment, so a positive mean for a cost is a saving.

    Returns
    -------
    dict
        ``{label: {"diff": ndarray (n,), "mean", "lo", "hi" (95 % t interval),
        "base_mean"}}`` for every pair member after the first.
    """
    import numpy as np

    if not sweep.pairs:
        return {}
    d = table.to_pydict()
    first = sweep.pairs[0][0]
    vals: dict[tuple[int, int, str], float] = {}
    for s, c, p, st, v in zip(d["sample"], d["cell"], d["pair"], d["status"], d[metric]):
        if st == "ok" and v is not None and math.isfinite(v):
            vals[(s, c, p)] = float(v)
    out = {}
    for label, _ in sweep.pairs[1:]:
        keys = sorted({(s, c) for (s, c, p) in vals if p == first} &
                      {(s, c) for (s, c, p) in vals if p == label})
        diff = np.array([vals[(s, c, label)] - vals[(s, c, first)] for s, c in keys])
        base = np.array([vals[(s, c, label)] for s, c in keys])
        mean, lo, hi = _ci(diff) if len(diff) else (math.nan, math.nan, math.nan)
        out[label] = {"diff": diff, "mean": mean, "lo": lo, "hi": hi,
                      "base_mean": float(np.mean(base)) if len(base) else math.nan}
    return out


def write_report(table, sweep: Sweep, out_dir: str | Path) -> Path:
    """Write ``report.md`` and ``plots/*.png`` for a results table; returns report.md's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out_dir = Path(out_dir)
    plots = out_dir / "plots"
    plots.mkdir(exist_ok=True)
    d = table.to_pydict()
    n = table.num_rows
    status = Counter(d["status"])
    kinds = Counter(k for k, s in zip(d["failure_kind"], d["status"]) if s != "ok")
    numeric = set(_metric_columns(table))
    metrics = [m for m in REPORT_METRICS if m in numeric]
    results = [m for m in metrics if m not in WALL_CLOCK_SUMMARY_KEYS]
    ok = np.array([s == "ok" for s in d["status"]])
    lines = [f"# Sweep `{sweep.name}`", ""]
    if sweep.description:
        lines += [sweep.description, ""]
    lines += [f"Base scenario `{Path(sweep.base).name}`, sweep seed {sweep.seed}: "
              f"{sweep.runs} samples x {sweep.n_cells} grid cells x {sweep.n_pairs} pair "
              f"members = {sweep.n_runs} runs; {n} in the table.", "",
              "| status | runs |", "| --- | --- |"]
    lines += [f"| {s} | {status.get(s, 0)} |" for s in _STATUS]
    if kinds:
        lines += ["", "Failures by kind:", "", "| kind | runs |", "| --- | --- |"]
        lines += [f"| {k} | {v} |" for k, v in kinds.most_common()]
    if sweep.varied_keys:
        lines += ["", "Varied: " + ", ".join(f"`{k}`" for k in sweep.varied_keys) + "."]

    cost = _pick(metrics, "cost_integral") or _pick(metrics, "cost")
    spacing = _pick(metrics, "spacing", "mean") or _pick(metrics, "spacing")
    if sweep.pairs:
        first = sweep.pairs[0][0]
        lines += ["", f"## Paired comparison (treatment `{first}`)", "",
                  f"Per sample and grid cell, `other - {first}` over the runs where both "
                  "finished ok; 95 % t confidence interval of the mean. A positive cost "
                  f"difference is what `{first}` saves.", "",
                  "| metric | other | pairs | mean difference | 95 % CI | relative |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for m in results:
            for label, r in paired_differences(table, sweep, m).items():
                if not len(r["diff"]):
                    continue  # e.g. an acceptance delay where the advice was never taken
                rel = (f"{100 * r['mean'] / r['base_mean']:.1f} %"
                       if r["base_mean"] and math.isfinite(r["base_mean"]) else "")
                lines.append(f"| `{m}` | {label} | {len(r['diff'])} | {r['mean']:.6g} | "
                             f"[{r['lo']:.6g}, {r['hi']:.6g}] | {rel} |")
    if sweep.grid:
        import itertools

        gkeys = [k for k, _ in sweep.grid]
        cols = [c for c in (cost, spacing) if c]
        groups = [lab for lab, _ in sweep.pairs] or [""]
        lines += ["", "## By grid cell (mean over the runs that finished ok)", "",
                  "| " + " | ".join(f"`{k}`" for k in gkeys) +
                  (" | pair" if sweep.pairs else "") + " | ok / runs | " +
                  " | ".join(f"`{c}`" for c in cols) + " |",
                  "| " + " | ".join("---" for _ in range(len(gkeys) + len(cols) + 1 +
                                                        bool(sweep.pairs))) + " |"]
        for c, cell in enumerate(itertools.product(*(v for _, v in sweep.grid))):
            for g in groups:
                sel = [i for i in range(n) if d["cell"][i] == c and d["pair"][i] == g]
                oks = [i for i in sel if d["status"][i] == "ok"]
                means = []
                for m in cols:
                    v = np.array([d[m][i] for i in oks if d[m][i] is not None], dtype=float)
                    means.append(f"{v.mean():.6g}" if len(v) else "")
                lines.append("| " + " | ".join(str(x) for x in cell) +
                             (f" | {g}" if sweep.pairs else "") +
                             f" | {len(oks)} / {len(sel)} | " + " | ".join(means) + " |")
    lines += ["", "## Distributions (runs that finished ok)", "",
              "| metric | n | mean | std | p5 | median | p95 |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for m in metrics:
        v = np.array([x for x, o in zip(d[m], ok) if o and x is not None], dtype=float)
        v = v[np.isfinite(v)]
        if len(v) == 0:
            continue
        p5, p50, p95 = np.percentile(v, [5, 50, 95])
        std = v.std(ddof=1) if len(v) > 1 else 0.0
        lines.append(f"| `{m}` | {len(v)} | {v.mean():.6g} | {std:.6g} | {p5:.6g} | "
                     f"{p50:.6g} | {p95:.6g} |")

    # Plots: what a reader checks first.
    figs = []
    if sweep.pairs and cost:
        res = paired_differences(table, sweep, cost)
        fig, ax = plt.subplots(figsize=(7, 4))
        for i, (label, r) in enumerate(res.items()):
            if len(r["diff"]):
                ax.hist(r["diff"], bins=min(30, max(5, len(r["diff"]) // 3)), alpha=0.6,
                        label=f"{label} - {sweep.pairs[0][0]}")
                ax.axvline(r["mean"], color=f"C{i}", lw=2)
                if math.isfinite(r["lo"]):
                    ax.axvspan(r["lo"], r["hi"], color=f"C{i}", alpha=0.2)
        ax.axvline(0.0, color="k", lw=1)
        first = sweep.pairs[0][0]
        ax.set_xlabel(f"paired difference of {cost}: other - {first} "
                      f"(> 0: {first} saves)")
        ax.set_ylabel("pairs")
        head = "; ".join(f"{lab}: mean {r['mean']:.4g}, 95 % CI [{r['lo']:.4g}, {r['hi']:.4g}]"
                         for lab, r in res.items())
        ax.set_title(f"benefit of {first} (mean line, CI shaded)\n{head}", fontsize=9)
        ax.legend()
        figs.append(("benefit.png", fig))
    dist_cols = [c for c in (cost, spacing) if c]
    if dist_cols:
        fig, axes = plt.subplots(1, len(dist_cols), figsize=(5 * len(dist_cols), 4),
                                 squeeze=False)
        for ax, m in zip(axes[0], dist_cols):
            groups = [lab for lab, _ in sweep.pairs] or [""]
            allv = np.array([x for x, o in zip(d[m], ok) if o and x is not None], dtype=float)
            allv = allv[np.isfinite(allv)]
            if not len(allv):
                continue
            # One set of bins for every group, so their histograms compare.
            edges = np.histogram_bin_edges(allv, bins=min(30, max(5, len(allv) // 4)))
            for g in groups:
                v = np.array([x for x, o, p in zip(d[m], ok, d["pair"])
                              if o and p == g and x is not None], dtype=float)
                v = v[np.isfinite(v)]
                if len(v):
                    ax.hist(v, bins=edges, alpha=0.6, label=g or None)
            ax.set_xlabel(m)
            ax.set_ylabel("runs")
            if sweep.pairs:
                ax.legend()
        fig.suptitle("distributions over the runs that finished ok")
        figs.append(("distributions.png", fig))
    fig, ax = plt.subplots(figsize=(6, 3))
    labels = list(kinds) or ["none"]
    ax.bar(labels, [kinds.get(k, 0) for k in labels], color="C3")
    ax.set_ylabel("runs")
    ax.set_title(f"failures by kind ({sum(kinds.values())} of {n} runs)")
    figs.append(("failures.png", fig))
    lines += ["", "## Plots", ""]
    for name, fig in figs:
        fig.tight_layout()
        fig.savefig(plots / name, dpi=110)
        plt.close(fig)
        lines.append(f"![{name}](plots/{name})")
    lines += ["", "Re-fly any run alone with the command in its `rerun` column of "
              "results.parquet.", ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
