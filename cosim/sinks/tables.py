"""The run's tables: telemetry, advisor updates and events, in memory and in the run folder.

:class:`TablesSink` implements the :class:`cosim.sinks.Sink` protocol. It builds the run's
three tables as pyarrow tables (the runner hands them to :class:`cosim.runner.RunResult`);
with a run folder it writes them there instead: telemetry.parquet, advisor.parquet,
events.jsonl, pilot_commands.jsonl, scenario.toml and summary.json. Events and pilot commands
are appended line by line (flushed, so they survive any ending). The Parquet tables are
streamed as the run goes, one row group per :data:`ROW_GROUP_ROWS` telemetry ticks (the
runner's TelemetryLog hands its rows over when full) or advisor updates, into a temporary
name that :meth:`~TablesSink.close` renames, so the run's memory does not grow with the
flight and a table is either complete or absent. summary.png follows, and summary.json is
written last: a folder with summary.json is a finished run (whatever its status), one without
it is not.

One schema: :func:`telemetry_schema`, :func:`advisor_schema` and :func:`events_schema` type the
tables in memory and in the files, and :func:`read_tables` reads a run folder back into
tables equal to those the run held in memory.

Columns
-------
telemetry, one row per output tick and vehicle:
    t_s, id, role, leader, pilot_flown, east_m, north_m, up_m, lat_deg, lon_deg, alt_m, ve_mps,
    vn_mps, vu_mps, groundspeed_mps, airspeed_mps, heading_rad, roll_rad, pitch_rad,
    cmd_heading_rad, cmd_airspeed_mps, cmd_altitude_m, cost_m2, path_east_m, path_north_m
advisor, one row per published advisor update:
    t_s (publication time), t_snapshot_s (state the update saw), leader, pilot_flown, phase,
    best (0 = stay), switch_in_s, switch_now, stay_cost, iterations, compute_time_s, and per
    vehicle ``merit_<id>`` and ``tau_<id>`` (absolute switching time, s; NaN for the leader)
events, one row per logged event (events.jsonl holds one JSON object per event):
    t_s, kind, vehicle (null when none), message, data (the event's data as JSON text, null
    when it has none)
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

__all__ = ["TablesSink", "advisor_schema", "events_schema", "events_table",
           "read_pilot_commands", "read_tables", "tables_identical", "telemetry_schema"]

#: Advisor updates kept before they are written as one row group of advisor.parquet (the
#: telemetry's row groups are the runner's TelemetryLog, cosim.runner.loop.LOG_ROWS ticks).
ROW_GROUP_ROWS = 2048

_TELEMETRY_FIELDS = (
    "east_m", "north_m", "up_m", "lat_deg", "lon_deg", "alt_m", "ve_mps", "vn_mps", "vu_mps",
    "groundspeed_mps", "airspeed_mps", "heading_rad", "roll_rad", "pitch_rad",
    "cmd_heading_rad", "cmd_airspeed_mps", "cmd_altitude_m",
)

_TELEMETRY_COLUMNS = ("t_s", "id", "role", "leader", "pilot_flown", *_TELEMETRY_FIELDS,
                      "cost_m2", "path_east_m", "path_north_m")
#: What on_advice keeps of a suggestion: (attribute, default when it has none).
_ADVICE_ATTRS = (("t", math.nan), ("leader", 0), ("pilot_flown", False), ("phase", 0),
                 ("best", None), ("switch_in", None), ("switch_now", False),
                 ("stay_cost", math.nan), ("iterations", 0), ("compute_time", math.nan),
                 ("merits", None), ("tau", None))


#: Columns that are not float64, and their pyarrow types (by name: pyarrow is imported on use).
_TYPES = {"id": "int32", "leader": "int32", "best": "int32", "phase": "int8",
          "iterations": "int32", "role": "string", "pilot_flown": "bool_",
          "switch_now": "bool_", "kind": "string", "vehicle": "int32", "message": "string",
          "data": "string"}
_ADVISOR_COLUMNS = ("t_s", "t_snapshot_s", "leader", "pilot_flown", "phase", "best",
                    "switch_in_s", "switch_now", "stay_cost", "iterations", "compute_time_s")
_EVENT_COLUMNS = ("t_s", "kind", "vehicle", "message", "data")


def _schema(names):
    import pyarrow as pa

    return pa.schema([(n, getattr(pa, _TYPES.get(n, "float64"))()) for n in names])


def telemetry_schema():
    """The telemetry table's pyarrow schema (in memory and telemetry.parquet)."""
    return _schema(_TELEMETRY_COLUMNS)


def advisor_schema(vehicle_ids):
    """The advisor table's pyarrow schema for a run of ``vehicle_ids`` (in memory and
    advisor.parquet): the fixed columns, then ``merit_<id>``, ``tau_<id>`` per vehicle."""
    per_vehicle = [f"{c}_{int(v)}" for v in vehicle_ids for c in ("merit", "tau")]
    return _schema((*_ADVISOR_COLUMNS, *per_vehicle))


def events_schema():
    """The events table's pyarrow schema (events.jsonl read back by :func:`events_table`)."""
    return _schema(_EVENT_COLUMNS)


def events_table(lines, where: str = "events"):
    """The events table of events.jsonl's lines (JSON objects ``{"t", "kind", "vehicle",
    "message"[, "data"]}``); blank lines are skipped.

    Raises
    ------
    ValueError
        A line that is not such an object (names ``where`` and the line).
    """
    import pyarrow as pa

    cols: dict[str, list] = {c: [] for c in _EVENT_COLUMNS}
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            cols["t_s"].append(float(rec["t"]))
            cols["kind"].append(str(rec["kind"]))
            v = rec.get("vehicle")
            cols["vehicle"].append(None if v is None else int(v))
            cols["message"].append(str(rec.get("message", "")))
            data = rec.get("data")
            cols["data"].append(None if data is None else json.dumps(data))
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{where}:{i}: bad event record: {exc}") from None
    return pa.Table.from_pydict(cols, schema=events_schema())


def read_tables(run_dir: Path, vehicle_ids):
    """A run folder's (telemetry, advisor, events) tables, as the run of ``vehicle_ids`` held
    them in memory.

    Raises
    ------
    ValueError
        A table file is missing, unreadable or not of this schema (names the file).
    """
    import pyarrow.parquet as pq

    run_dir = Path(run_dir)
    out = []
    for name, schema in (("telemetry.parquet", telemetry_schema()),
                         ("advisor.parquet", advisor_schema(vehicle_ids))):
        f = run_dir / name
        if not f.is_file():
            raise ValueError(f"{f}: missing (not a finished cosim run folder?)")
        try:
            table = pq.read_table(f)
        except Exception as exc:
            raise ValueError(f"{f}: unreadable: {type(exc).__name__}: {exc}") from None
        if not table.schema.equals(schema):
            got = {fl.name: str(fl.type) for fl in table.schema}
            want = {fl.name: str(fl.type) for fl in schema}
            diff = sorted(set(got.items()) ^ set(want.items()))
            raise ValueError(f"{f}: not the table this cosim writes (written by another "
                             f"version?): columns differ: {diff[:4]}")
        out.append(table)
    f = run_dir / "events.jsonl"
    if not f.is_file():
        raise ValueError(f"{f}: missing (not a finished cosim run folder?)")
    out.append(events_table(f.read_text(encoding="utf-8").splitlines(), where=str(f)))
    return tuple(out)


def _json_default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(o, Path):
        return str(o)
    return repr(o)


def _finite_or_none(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_or_none(v) for v in x]
    return x


def _per_vehicle(value: Any, vid: int) -> float:
    """``value`` may be a {id: x} mapping or a sequence indexed by id - 1."""
    if value is None:
        return math.nan
    try:
        if isinstance(value, dict):
            v = value.get(vid, value.get(str(vid)))
        else:
            v = value[vid - 1]
        return math.nan if v is None else float(v)
    except (IndexError, KeyError, TypeError, ValueError):
        return math.nan


class TablesSink:
    """Builds a run's tables; with ``out_dir``, also writes them into the run folder.

    Parameters
    ----------
    out_dir : Path or None
        The run folder (created if missing); None: the tables are only kept in memory.
    rate_hz : float
        Telemetry rate, Hz (must divide the FDM rate; the runner checks).
    plot : bool
        Write summary.png (cosim.report) before summary.json (with ``out_dir``).

    Attributes
    ----------
    telemetry, advisor, events : pyarrow.Table, cosim.runner.result.Deferred or None
        The run's tables (:func:`telemetry_schema`, :func:`advisor_schema`,
        :func:`events_schema`), set by :meth:`close`: the tables themselves without a run
        folder; with one, a Deferred that reads its file (the rows went to disk as the run
        flew); None before, or when they could not be built or written (the summary's
        ``output_errors`` says why).
    """

    #: Every file the sink writes into the run folder.
    FILES = ("scenario.toml", "events.jsonl", "pilot_commands.jsonl", "telemetry.parquet",
             "advisor.parquet", "summary.png", "summary.json")

    def __init__(self, out_dir: Path | None, rate_hz: float = 10.0, plot: bool = True):
        if not (isinstance(rate_hz, int | float) and rate_hz > 0):
            raise ValueError(f"TablesSink: rate_hz must be > 0, got {rate_hz!r}")
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.rate_hz = float(rate_hz)
        self.plot = bool(plot)
        self._log = None   # the runner's TelemetryLog at rate_hz (on_log)
        self._adv: list[tuple] = []   # the advisor rows not yet in a row group
        self._ids: tuple[int, ...] = ()
        self._event_lines: list[str] = []   # without a folder (events.jsonl holds them)
        #: Per Parquet table: the row groups so far (no folder), or the open ParquetWriter
        #: on its temporary file (a folder); and the tables that failed, with the error.
        self._groups: dict[str, list] = {n: [] for n in _PARQUET}
        self._schemas = {"telemetry.parquet": telemetry_schema(),
                         "advisor.parquet": advisor_schema(())}
        self._writers: dict[str, Any] = {}
        self._failed: dict[str, str] = {}
        self._events = None
        self._commands = None
        self._info = None
        self.telemetry = self.advisor = self.events = None
        #: What could not be built or written at close (summary.json's ``output_errors``).
        self.errors: list[str] = []

    # -- Sink protocol -----------------------------------------------------------------------
    def start(self, run: Any, pilot_queue: Any) -> None:
        self._info = run
        self._ids = tuple(run.vehicle_ids)
        self._log = None
        self._schemas = {"telemetry.parquet": telemetry_schema(),
                         "advisor.parquet": advisor_schema(self._ids)}
        if self.out_dir is None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for stale in ("summary.json", "summary.png"):
            (self.out_dir / stale).unlink(missing_ok=True)
        if run.scenario is not None:
            from cosim.scenario import dump_toml

            (self.out_dir / "scenario.toml").write_text(dump_toml(run.scenario),
                                                        encoding="utf-8")
        self._events = open(self.out_dir / "events.jsonl", "w", encoding="utf-8")
        self._commands = open(self.out_dir / "pilot_commands.jsonl", "w",
                              encoding="utf-8")

    #: The telemetry comes from the runner's TelemetryLog (cosim.sinks.Sink.telemetry_log):
    #: its rows become a row group each time the log is full (and the rest at close), and no
    #: Snapshot is built for it at every output tick.
    telemetry_log = True

    def on_log(self, log: Any) -> None:
        self._log = log
        log.on_full(self._take_telemetry)

    def _take_telemetry(self, log: Any) -> None:
        """The log's rows so far, as one row group (the log forgets them after this)."""
        if len(log):
            self._put("telemetry.parquet", lambda: self._telemetry_table(log))

    def _put(self, name: str, build) -> None:
        """Add the table ``build()`` makes to the Parquet table ``name``: in memory, or
        written to its file as a row group. A failure is recorded once (``output_errors``);
        the table then takes no more rows, and its file is not written."""
        if name in self._failed:
            return
        try:
            table = build()
            if self.out_dir is None:
                self._groups[name].append(table)
            else:
                self._writer(name).write_table(table)
        except Exception as exc:
            self._fail(name, exc)

    def _writer(self, name: str):
        w = self._writers.get(name)
        if w is None:
            import pyarrow.parquet as pq

            w = self._writers[name] = pq.ParquetWriter(self.out_dir / (name + ".tmp"),
                                                       self._schemas[name])
        return w

    def _fail(self, name: str, exc: BaseException) -> None:
        self._failed[name] = f"tables: {type(exc).__name__}: {exc}"
        w = self._writers.pop(name, None)
        if w is not None:
            try:
                w.close()
            except Exception:
                pass
            (self.out_dir / (name + ".tmp")).unlink(missing_ok=True)
        self._groups[name] = []

    def _telemetry_table(self, log: Any):
        """The telemetry rows of ``log`` (a TelemetryLog) as a table."""
        import numpy as np
        import pyarrow as pa

        n_veh = len(log.vehicle_ids)

        def per_tick(name):
            return np.repeat(log.ticks(name), n_veh)

        cols: dict[str, Any] = {
            "t_s": per_tick("t"),
            "id": np.tile(np.array(log.vehicle_ids, dtype=np.int32), len(log)),
            "role": pa.array(log.roles().ravel(), type=pa.string()),
            "leader": per_tick("leader").astype(np.int32),
            "pilot_flown": per_tick("pilot_flown") != 0.0,
        }
        for f in _TELEMETRY_FIELDS:
            cols[f] = log.vehicles(f).ravel()
        cols["cost_m2"] = per_tick("cost")
        cols["path_east_m"] = per_tick("path_east_m")
        cols["path_north_m"] = per_tick("path_north_m")
        return pa.Table.from_pydict(cols, schema=telemetry_schema())

    def on_advice(self, t: float, suggestion: Any) -> None:
        # The suggestion's values are kept and the row is built at close, as the telemetry's
        # columns are: this runs at every advisor update inside the simulation loop. The
        # per-vehicle mappings or sequences are copied (an advisor may reuse its own).
        vals = [getattr(suggestion, name, default) for name, default in _ADVICE_ATTRS]
        for i in (-2, -1):
            v = vals[i]
            if isinstance(v, dict):
                vals[i] = dict(v)
            elif v is not None and not isinstance(v, str | tuple):
                try:
                    vals[i] = tuple(v)
                except TypeError:
                    pass   # not a sequence: NaN at close (_per_vehicle)
        self._adv.append((t, *vals))
        if len(self._adv) >= ROW_GROUP_ROWS:
            self._take_advisor()

    def _take_advisor(self) -> None:
        """The advisor rows so far, as one row group; ending signals wait until they are
        taken and forgotten, so none is lost or taken twice (cosim.interrupts.held)."""
        from cosim.interrupts import held

        with held():
            self._put("advisor.parquet", self._advisor_table)   # failures: _put's
            self._adv.clear()

    def _advisor_table(self):
        import pyarrow as pa

        schema = advisor_schema(self._ids)
        cols: dict[str, list] = {name: [] for name in schema.names}
        for (t, t_snap, leader, pilot_flown, phase, best, switch_in, switch_now, stay_cost,
             iterations, compute_time, merits, tau) in self._adv:
            row: dict[str, Any] = {
                "t_s": float(t),
                "t_snapshot_s": float(t_snap),
                "leader": int(leader or 0),
                "pilot_flown": bool(pilot_flown),
                "phase": int(phase or 0),
                "best": int(best) if best is not None else 0,
                "switch_in_s": _per_vehicle([switch_in], 1),
                "switch_now": bool(switch_now),
                "stay_cost": float(stay_cost),
                "iterations": int(iterations or 0),
                "compute_time_s": float(compute_time),
            }
            for vid in self._ids:
                row[f"merit_{vid}"] = _per_vehicle(merits, vid)
                row[f"tau_{vid}"] = _per_vehicle(tau, vid)
            for k, v in row.items():
                cols[k].append(v)
        return pa.Table.from_pydict(cols, schema=schema)

    def on_event(self, event: Any) -> None:
        rec = {"t": event.t, "kind": event.kind, "vehicle": event.vehicle,
               "message": event.message, **({"data": event.data} if event.data else {})}
        line = json.dumps(_finite_or_none(rec), default=_json_default)
        if self._events is not None:
            self._events.write(line + "\n")
            self._events.flush()
        elif self.out_dir is None:
            self._event_lines.append(line)

    def on_command(self, t: float, tick: int, record: dict[str, Any]) -> None:
        if self._commands is not None:
            cmd = {"t": t, "tick": tick, **record}
            self._commands.write(json.dumps(_finite_or_none(cmd), default=_json_default) + "\n")
            self._commands.flush()

    def close(self, summary: dict[str, Any]) -> None:
        from cosim.runner.result import Deferred

        for fh in (self._events, self._commands):
            if fh is not None:
                fh.close()
        self._events = self._commands = None
        if self._log is not None:
            self._take_telemetry(self._log)
        if self._adv:
            self._take_advisor()
        done = {}
        for name in _PARQUET:
            if name in self._failed:
                done[name] = None
            elif self.out_dir is None:
                done[name] = self._in_memory(name)
            else:
                try:   # a table without rows is a file with its schema
                    self._writer(name).close()
                    del self._writers[name]
                    os.replace(self.out_dir / (name + ".tmp"), self.out_dir / name)
                    done[name] = Deferred(_parquet_reader(self.out_dir / name))
                except Exception as exc:
                    self._fail(name, exc)
                    done[name] = None
        self.telemetry, self.advisor = done["telemetry.parquet"], done["advisor.parquet"]
        errors = list(self._failed.values())
        if self.out_dir is None:
            try:
                self.events = events_table(self._event_lines)
            except Exception as exc:
                errors.append(f"tables: {type(exc).__name__}: {exc}")
            self.errors = errors
            return
        # read back from events.jsonl when asked for, as load_run reads it: one table
        self.events = Deferred(_events_reader(self.out_dir / "events.jsonl"))
        self.errors = errors
        if self.plot:
            try:
                from cosim.report import summary_png

                summary_png(self.out_dir)
            except Exception as exc:
                errors.append(f"summary.png: {type(exc).__name__}: {exc}")
        if errors:
            summary = {**summary, "output_errors": errors}
        tmp = self.out_dir / "summary.json.tmp"
        tmp.write_text(json.dumps(_finite_or_none(summary), indent=2, default=_json_default)
                       + "\n", encoding="utf-8")
        os.replace(tmp, self.out_dir / "summary.json")

    # -----------------------------------------------------------------------------------------
    def _in_memory(self, name: str):
        """The row groups of ``name`` (no folder) as one table."""
        import pyarrow as pa

        groups, self._groups[name] = self._groups[name], []
        if not groups:
            return self._schemas[name].empty_table()
        return groups[0] if len(groups) == 1 else pa.concat_tables(groups)


#: The Parquet tables, in the order they are finished.
_PARQUET = ("telemetry.parquet", "advisor.parquet")


def _parquet_reader(f: Path):
    def read():
        import pyarrow.parquet as pq

        return pq.read_table(f)
    return read


def _events_reader(f: Path):
    def read():
        return events_table(f.read_text(encoding="utf-8").splitlines(), where=str(f))
    return read


def read_pilot_commands(run_dir: Path) -> list[tuple[float, Any]]:
    """The pilot commands a run recorded, as (t, PilotCommand) for replay.

    Raises
    ------
    ValueError
        Missing or malformed pilot_commands.jsonl (names the file and line).
    """
    from cosim.pilot import command_from_dict

    f = Path(run_dir) / "pilot_commands.jsonl"
    if not f.is_file():
        raise ValueError(f"{f}: no pilot_commands.jsonl (not a cosim run folder?)")
    out = []
    for i, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError(f"expected a JSON object, got {type(rec).__name__}")
            t = float(rec.pop("t"))
            if not (math.isfinite(t) and t >= 0.0):
                raise ValueError(f"t = {t!r} must be a finite time >= 0 s")
            rec.pop("tick", None)
            out.append((t, command_from_dict(rec)))
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{f}:{i}: bad pilot command record: {exc}") from None
    return out


def tables_identical(a: Any, b: Any) -> tuple[bool, str]:
    """Compare two telemetry tables column by column, bit for bit (NaN equals NaN).

    Returns
    -------
    (bool, str)
        Whether they are identical, and the first difference when not.
    """
    import numpy as np

    if a.column_names != b.column_names:
        return False, f"columns differ: {a.column_names} vs {b.column_names}"
    if a.num_rows != b.num_rows:
        return False, f"{a.num_rows} vs {b.num_rows} rows"
    for name in a.column_names:
        x = a.column(name).to_numpy(zero_copy_only=False)
        y = b.column(name).to_numpy(zero_copy_only=False)
        if x.dtype.kind == "f":
            same = np.array_equal(x, y, equal_nan=True)
        else:
            same = bool(np.all(x == y))
        if not same:
            bad = np.flatnonzero(~((x == y) | (x != x) & (y != y)))
            i = int(bad[0]) if bad.size else 0
            return False, f"column {name!r} differs first at row {i}: {x[i]!r} vs {y[i]!r}"
    return True, ""
