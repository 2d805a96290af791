"""The run's tables streamed to disk in row groups as the run goes: the same tables as one
block, the log's memory bounded, an interrupted run's tables complete, a failed write said."""

from __future__ import annotations

import signal

import pyarrow.parquet as pq
import pytest

import cosim.runner.loop as loop
import cosim.sinks.tables as tables
from cosim.interrupts import Interrupted
from cosim.runner import build, load_run
from cosim.scenario import load_scenario
from cosim.sinks import Sink

#: advisor.parquet's wall-clock column, different in every run
_WALL = "compute_time_s"


def _sc(duration=6):
    return load_scenario("fig4-leader-switch", [f"duration={duration}", "fdm=planar",
                                                "advisor.threaded=false"])


def _fly(out, *, sinks=(), duration=6):
    return build(_sc(duration), out_dir=out, sinks=list(sinks), plot=False).run()


def _same(a, b):
    """Equal bit for bit (NaN equal to NaN), the wall-clock column aside."""
    assert a.schema.equals(b.schema)
    if _WALL in a.column_names:
        a, b = a.drop_columns([_WALL]), b.drop_columns([_WALL])
    same, why = tables.tables_identical(a, b)
    assert same, why


@pytest.fixture
def small_groups(monkeypatch):
    """Row groups of 7 telemetry ticks and 5 advisor updates (61 and 60 in the flight)."""
    monkeypatch.setattr(loop, "LOG_ROWS", 7)
    monkeypatch.setattr(tables, "ROW_GROUP_ROWS", 5)


def test_row_groups_make_the_tables_of_one_block(tmp_path, monkeypatch):
    whole = _fly(tmp_path / "whole")
    monkeypatch.setattr(loop, "LOG_ROWS", 7)
    monkeypatch.setattr(tables, "ROW_GROUP_ROWS", 5)
    parts, memory = _fly(tmp_path / "parts"), _fly(None)
    f = tmp_path / "parts" / "telemetry.parquet"
    assert pq.ParquetFile(f).metadata.num_row_groups == 9          # 61 ticks, 7 per group
    assert pq.ParquetFile(tmp_path / "parts" / "advisor.parquet").metadata.num_row_groups == 12
    for res in (parts, memory):
        _same(res.telemetry, whole.telemetry)
        _same(res.advisor, whole.advisor)
        assert res.events.column("message").to_pylist() == \
            whole.events.column("message").to_pylist()
    assert whole.telemetry.num_rows == 61 * 3 and whole.advisor.num_rows == 60
    # the result's tables are its folder's files, read back
    again = load_run(tmp_path / "parts")
    _same(again.telemetry, parts.telemetry)
    _same(again.advisor, parts.advisor)
    assert again.events.equals(parts.events)
    assert not list((tmp_path / "parts").glob("*.tmp"))


def test_the_log_stays_bounded_in_the_flights_length(tmp_path, small_groups):
    seen = []

    class Watch(Sink):        # shares the tables' log (same rate), reads its length
        rate_hz = 10.0
        telemetry_log = True

        def on_log(self, log):
            self.log = log

        def on_advice(self, t, suggestion):     # 10 times per simulated second
            seen.append(len(self.log))

    res = _fly(tmp_path, sinks=[Watch()], duration=20)
    assert res.status == "completed" and len(seen) == 200
    assert max(seen) == 7 and res.telemetry.num_rows == 201 * 3


def test_an_interrupted_run_leaves_complete_tables(tmp_path, small_groups):
    class Stop(Sink):
        rate_hz = 10.0

        def on_tick(self, snap):
            if snap.t >= 3.3:
                raise Interrupted(signal.SIGTERM)

    whole = _fly(tmp_path / "whole")
    res = _fly(tmp_path / "cut", sinks=[Stop()])
    assert res.status == "interrupted"
    tel = pq.read_table(tmp_path / "cut" / "telemetry.parquet")
    adv = pq.read_table(tmp_path / "cut" / "advisor.parquet")
    assert max(tel.column("t_s").to_pylist()) == 3.3 and tel.num_rows == 34 * 3
    _same(tel, whole.telemetry.slice(0, tel.num_rows))
    _same(adv, whole.advisor.slice(0, adv.num_rows))
    assert adv.num_rows >= 30
    assert not list((tmp_path / "cut").glob("*.tmp"))


def test_a_row_group_that_cannot_be_written_is_said_and_leaves_no_file(tmp_path, small_groups,
                                                                         monkeypatch):
    real = pq.ParquetWriter.write_table
    calls = {"telemetry": 0}

    def full_disk(self, table, *a, **k):
        if "t_snapshot_s" not in table.column_names:        # telemetry's
            calls["telemetry"] += 1
            if calls["telemetry"] == 3:
                raise OSError(28, "No space left on device")
        return real(self, table, *a, **k)

    monkeypatch.setattr(pq.ParquetWriter, "write_table", full_disk)
    res = _fly(tmp_path)
    assert calls["telemetry"] == 3          # no more rows offered to a table that failed
    assert res.summary["output_errors"] == ["tables: OSError: [Errno 28] No space left on "
                                            "device"]
    assert res.telemetry is None and res.advisor.num_rows == 60
    assert not (tmp_path / "telemetry.parquet").exists()
    assert not list(tmp_path.glob("*.tmp"))
    assert (tmp_path / "advisor.parquet").is_file()


def test_a_signal_while_a_row_group_is_built_waits_until_it_is_taken(tmp_path, small_groups,
                                                                     monkeypatch):
    import os

    from cosim.interrupts import ending_signals

    whole = _fly(tmp_path / "whole")
    real, calls = tables.TablesSink._advisor_table, []

    def signalled(self):     # SIGTERM arrives while the second row group is built
        calls.append(len(self._adv))
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(self)

    monkeypatch.setattr(tables.TablesSink, "_advisor_table", signalled)
    with ending_signals():
        res = _fly(tmp_path / "cut")
    assert res.status == "interrupted" and calls[:2] == [5, 5]
    adv = pq.read_table(tmp_path / "cut" / "advisor.parquet")
    assert adv.num_rows >= 10                       # both groups, none lost or doubled
    _same(adv, whole.advisor.slice(0, adv.num_rows))
