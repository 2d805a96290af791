"""The sweep file: its format, validation, and the plan of runs it makes.

A sweep file (TOML, validated strictly) names a base scenario, fixed overrides, the keys to vary
(grid values, or random draws from the distributions of :mod:`cosim.sweep.distributions`) and
optional pairing (each draw flown once per pair member, for example with the advice followed and
ignored). :func:`load_sweep` checks it whole; :func:`plan_runs` makes one :class:`RunSpec` per
run, a function of the file only.

Seeds: sample ``s`` gets the scenario seed ``SeedSequence(sweep_seed, spawn_key=(s,))`` and
each random key its own stream ``SeedSequence(sweep_seed, spawn_key=(s, crc32(key)))``, so
adding a varied key leaves the others' draws unchanged. Rows that differ only by grid cell or
pair member share the sample's seed and draws on purpose (common random numbers: a paired
comparison is flown in the same wind and turbulence). Any row can be re-flown alone with the
``rerun`` command stored in the table.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import Field, ValidationError

from cosim.sweep.distributions import DISTRIBUTIONS, Grid, StrictModel

if TYPE_CHECKING:
    from cosim.sweep.execute import RunTask

__all__ = ["RunSpec", "Sweep", "SweepError", "builtin_sweeps", "load_sweep", "plan_runs"]


class SweepError(ValueError):
    """A sweep file (or a sweep folder) is invalid; the message is one line."""


# ------------------------------------------------------------------------------------------
# The sweep file


class _SweepFile(StrictModel):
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


def flatten_keys(d: dict[str, Any], prefix: str = "", stop: Callable[[dict], bool] | None = None
                 ) -> dict[str, Any]:
    """Nested tables as dotted keys, ``{"wind": {"east_mps": 3}}`` -> ``{"wind.east_mps": 3}``;
    a table for which ``stop`` is true stays one value."""
    # `[set]` accepts both `"wind.east_mps" = 3` and nested `[set.wind] east_mps = 3`.
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and not (stop is not None and stop(v)):
            out.update(flatten_keys(v, f"{key}.", stop))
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
    d = Path(__file__).resolve().parent.parent / "sweeps"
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
    except RecursionError:
        raise SweepError(f"{where}: not valid TOML: nested too deeply") from None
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

    fixed = tuple(flatten_keys(raw.set).items())
    grid: list[tuple[str, tuple]] = []
    random: list[tuple[str, Any]] = []
    vary = flatten_keys(raw.vary, stop=_is_spec)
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
        pairs.append((label, tuple(flatten_keys(members).items())))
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
        from cosim.sweep.execute import RunTask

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


def plan_digest(sweep: Sweep, specs: list[RunSpec]) -> str:
    """SHA-256 (hex) of the base and every run's overrides: names one plan."""
    h = hashlib.sha256(sweep.base.encode())
    for sp in specs:
        h.update(repr((sp.index, sp.overrides)).encode())
    return h.hexdigest()
