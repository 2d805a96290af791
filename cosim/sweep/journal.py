"""The sweep folder's records: its plan, the journal of finished runs, the results table.

Layout of a sweep folder::

    sweep.toml       the sweep file as given (the folder is tied to it: see ``plan.json``)
    plan.json        every run: index, sample, grid cell, pair, seed, overrides
    runs.jsonl       journal, one line per finished run, appended and fsync'ed by the driver
    results.parquet  the table: one row per run, sorted by ``index``
    report.md        statistics, the paired benefit with its confidence interval, failures
    plots/*.png      benefit, distributions of cost and spacing error, failures by kind
    runs/NNNNNN/     per-run output folders, only with ``keep_runs``

Exactly once: only the driver writes the journal (one driver per folder, a lock file); a row
is keyed by its index, a duplicate completion is dropped, and only an ``error`` or ``lost``
row can be superseded (``retry_failed``).
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any

from cosim.sweep.spec import RunSpec, Sweep, SweepError, plan_digest

__all__ = ["EXEC_COLUMNS", "WALL_CLOCK_SUMMARY_KEYS", "comparable", "read_table"]


# Columns about how a run was executed, not what it computed; they differ between executors
# and between an interrupted and an uninterrupted sweep, so comparisons leave them out
# (:func:`comparable`). Summary figures measured on the wall clock are listed by name.
EXEC_COLUMNS = ("exec_attempts", "exec_wall_s", "exec_cpu_s", "exec_host", "exec_pid")
WALL_CLOCK_SUMMARY_KEYS = ("wall_time_s", "realtime_factor", "max_behind_realtime_s",
                           "wall_breakdown_s", "advisor_compute_s")


def read_journal(path: Path) -> dict[int, dict]:
    """The rows of the journal ``path`` by run index (none if it does not exist)."""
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


def repair_journal(path: Path) -> None:
    """Cut a torn last line off the journal ``path``."""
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


def prepare_dir(sweep: Sweep, specs: list[RunSpec], out_dir: Path) -> None:
    """Create ``out_dir`` with sweep.toml and plan.json, or check that it holds this plan.

    Raises
    ------
    SweepError
        ``out_dir`` holds another sweep, or something that is not a sweep folder.
    """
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
    plan = {"digest": plan_digest(sweep, specs), "name": sweep.name, "base": sweep.base,
            "seed": sweep.seed, "samples": sweep.runs, "runs": runs}
    tmp = plan_file.with_suffix(".tmp")
    tmp.write_text(json.dumps(plan, indent=1), encoding="utf-8")
    os.replace(tmp, plan_file)


@contextlib.contextmanager
def locked(out_dir: Path):
    """Hold ``out_dir``'s lock file while the block runs (SweepError if another driver does)."""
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


def journal_row(spec: RunSpec, result: dict[str, Any], attempts: int) -> dict[str, Any]:
    """The journal (and table) row of a run: plan columns, ``result``'s, then exec columns."""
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


def to_table(rows: list[dict[str, Any]], sweep: Sweep):
    """The results table (pyarrow.Table) of journal rows, sorted by index, typed columns."""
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


def write_table(table, out_dir: Path) -> None:
    """Write ``out_dir/results.parquet`` atomically (a reader never sees half a file)."""
    import pyarrow.parquet as pq

    tmp = out_dir / "results.parquet.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, out_dir / "results.parquet")
