"""Run data in Python: RunResult's tables, load_run, typed overrides, the docs' example."""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import pyarrow.parquet as pq
import pytest

import cosim
from cosim.scenario import ScenarioError, load_scenario, resolved
from cosim.sinks.tables import (
    advisor_schema,
    events_schema,
    events_table,
    tables_identical,
    telemetry_schema,
)

DOCS = Path(__file__).resolve().parents[2] / "docs" / "python.md"
#: A short planar flight with advice followed: a scripted selection at 40 s, advisor updates,
#: leader changes from the advice.
# the paper's cost (no price on switching): the advice changes the leader within the minute
OVERRIDES = {"fdm": "planar", "duration": 60.0, "rates.advisor_hz": 2.0,
             "advisor.switch_cost_m2s": 0.0}


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """The same run twice: written to a folder, and in memory only."""
    sc = load_scenario("advice-followed")
    out = tmp_path_factory.mktemp("rundata") / "run"
    on_disk = cosim.run(sc, overrides=OVERRIDES, out_dir=out, plot=False)
    in_memory = cosim.run(sc, overrides=OVERRIDES)
    return on_disk, in_memory, out


def test_the_tables_are_typed_by_the_one_schema(flown):
    on_disk, in_memory, _ = flown
    ids = (1, 2, 3)
    for r in (on_disk, in_memory):
        assert r.telemetry.schema.equals(telemetry_schema())
        assert r.advisor.schema.equals(advisor_schema(ids))
        assert r.events.schema.equals(events_schema())


def test_the_tables_in_memory_are_the_run_folders_files(flown):
    on_disk, _, out = flown
    for name in ("telemetry", "advisor"):
        file = pq.read_table(out / f"{name}.parquet")
        assert file.schema.equals(getattr(on_disk, name).schema)
        same, why = tables_identical(getattr(on_disk, name), file)
        assert same, f"{name}: {why}"
    lines = (out / "events.jsonl").read_text(encoding="utf-8").splitlines()
    same, why = tables_identical(on_disk.events, events_table(lines))
    assert same, why


def test_a_run_without_a_folder_holds_the_same_tables(flown):
    on_disk, in_memory, _ = flown
    assert in_memory.out_dir is None and in_memory.success
    same, why = tables_identical(on_disk.telemetry, in_memory.telemetry)
    assert same, why
    # compute_time_s is the advisor's wall time, the one column that is not the flight's
    same, why = tables_identical(on_disk.advisor.drop_columns(["compute_time_s"]),
                                 in_memory.advisor.drop_columns(["compute_time_s"]))
    assert same, why
    assert _flight_events(on_disk.events) == _flight_events(in_memory.events)


def _flight_events(events) -> list[tuple]:
    """The events less their wall-clock figures (a warning's lag_s)."""
    rows = zip(*(events[c].to_pylist() for c in ("t_s", "kind", "vehicle", "message", "data")))
    return [(t, k, v, m, None if d is None else
             {a: b for a, b in json.loads(d).items() if a != "lag_s"})
            for t, k, v, m, d in rows]


def test_the_tables_hold_the_flight(flown):
    r, _, _ = flown
    tel, adv, ev = r.telemetry, r.advisor, r.events
    # 10 Hz output over 60 s, both ends included, one row per vehicle
    assert tel.num_rows == 601 * 3
    assert tel["id"].to_pylist()[:6] == [1, 2, 3, 1, 2, 3]
    assert tel["t_s"].to_pylist()[-1] == pytest.approx(60.0)
    # the advisor at 2 Hz: one update per period, published one period later
    assert adv.num_rows == r.summary["advisor_updates"] > 100
    changes = [v for k, v in zip(ev["kind"].to_pylist(), ev["vehicle"].to_pylist())
               if k == "leader_change"]
    assert len(changes) == r.summary["leader_changes"] >= 2
    assert changes[0] == 3                      # the script's select_leader at 40 s
    assert r.summary["final_leader"] == changes[-1]
    leaders = tel["leader"].to_pylist()
    assert leaders[0] == 1 and leaders[-1] == changes[-1]
    # numeric columns reach numpy without a copy
    tel.column("east_m").chunk(0).to_numpy(zero_copy_only=True)
    adv.column("merit_2").chunk(0).to_numpy(zero_copy_only=True)


def test_load_run_reads_the_folder_into_the_same_result(flown):
    on_disk, _, out = flown
    back = cosim.load_run(out)
    assert (back.status, back.exit_code, back.message) == (
        on_disk.status, on_disk.exit_code, on_disk.message)
    # scenario.toml spells out every default: the same scenario, resolved
    assert back.out_dir == out and resolved(back.scenario) == resolved(on_disk.scenario)
    assert back.summary["cost_integral_m2s"] == on_disk.summary["cost_integral_m2s"]
    for name in ("telemetry", "advisor", "events"):
        same, why = tables_identical(getattr(back, name), getattr(on_disk, name))
        assert same, f"{name}: {why}"


def test_load_run_refuses_a_folder_that_is_not_a_finished_run(tmp_path):
    with pytest.raises(ValueError, match=r"summary\.json: missing"):
        cosim.load_run(tmp_path)
    with pytest.raises(ValueError, match="no such run folder"):
        cosim.load_run(tmp_path / "nowhere")
    (tmp_path / "summary.json").write_text("{}", encoding="utf-8")
    with pytest.raises(ValueError, match="not a cosim run summary"):
        cosim.load_run(tmp_path)
    (tmp_path / "summary.json").write_text('{"status": "completed"}', encoding="utf-8")
    with pytest.raises(ValueError, match=r"scenario\.toml: no such scenario file"):
        cosim.load_run(tmp_path)


def test_load_run_refuses_tables_of_another_schema(flown, tmp_path):
    import shutil

    import pyarrow as pa

    _, _, out = flown
    run = tmp_path / "run"
    shutil.copytree(out, run)
    (run / "telemetry.parquet").unlink()
    with pytest.raises(ValueError, match=r"telemetry\.parquet: missing"):
        cosim.load_run(run)
    tel = pq.read_table(out / "telemetry.parquet")
    pq.write_table(tel.set_column(1, "id", tel["id"].cast(pa.int64())),
                   run / "telemetry.parquet")
    with pytest.raises(ValueError, match=r"telemetry\.parquet: not the table this cosim "
                                         r"writes .*'id', 'int64'"):
        cosim.load_run(run)
    (run / "events.jsonl").write_text('{"t": 0.0}\n', encoding="utf-8")
    shutil.copy(out / "telemetry.parquet", run / "telemetry.parquet")
    with pytest.raises(ValueError, match=r"events\.jsonl:1: bad event record"):
        cosim.load_run(run)


def test_typed_overrides_are_the_set_strings_of_the_cli():
    sc = load_scenario("advice-followed")
    typed = cosim.build(sc, overrides={"duration": 30.0, "aircraft.1.east_m": -70.0,
                                       "fdm": "planar", "advisor.enabled": False,
                                       "pilot.actions": [{"t": 5.0, "action": "select_leader",
                                                          "vehicle": 2}]}).scenario
    cli = load_scenario("advice-followed", ["duration=30", "aircraft.1.east_m=-70",
                                            "fdm=planar", "advisor.enabled=false",
                                            'pilot.actions=[{t = 5.0, action = '
                                            '"select_leader", vehicle = 2}]'])
    assert typed == cli
    assert typed.aircraft[1].east_m == -70.0 and typed.pilot.actions[0].vehicle == 2


@pytest.mark.parametrize("overrides, message", [
    ({"duration": -1.0}, r"\(with overrides duration=-1.0\): duration: .*greater than 0"),
    ({"formation.kk": 1.0}, "formation.kk: unknown key"),
    ({"aircraft.7.east_m": 1.0}, "aircraft.7 is not an index of an array of length 3"),
    ({"duration": object()}, "overrides: cannot pass a object"),
    (["duration=1"], "overrides: expected a mapping of key paths to values, got list"),
])
def test_a_bad_override_is_one_line_naming_the_key(overrides, message):
    with pytest.raises(ScenarioError, match=message) as err:
        cosim.build(load_scenario("advice-followed"), overrides=overrides)
    assert "\n" not in str(err.value)


def test_the_python_example_in_the_docs_runs(tmp_path, monkeypatch):
    blocks = re.findall(r"^```python\n(.*?)^```$", DOCS.read_text(encoding="utf-8"),
                        flags=re.S | re.M)
    assert len(blocks) == 2     # the example, then the overrides (using its `sc`)
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    namespace: dict = {}
    with contextlib.redirect_stdout(out):
        for code in blocks:
            exec(compile(code, str(DOCS), "exec"), namespace)
    printed = out.getvalue().splitlines()
    assert printed[0].startswith("completed flew 120 s ")
    assert printed[-1] == "completed True True"
    assert (tmp_path / "advice-120s.png").stat().st_size > 10_000
    assert (tmp_path / "runs" / "advice-120s" / "summary.json").is_file()
    assert namespace["result"].scenario.duration == 60.0    # the overrides' block
    # what the docs say it printed
    shown = re.search(r"It printed.*?```text\n(.*?)```", DOCS.read_text(encoding="utf-8"),
                      flags=re.S).group(1).splitlines()
    # the same lines; the cost to 9 digits (its last bits may differ on another platform)
    assert printed[1:] == shown[1:]
    head, cost = printed[0].rsplit(" ", 1)
    shown_head, shown_cost = shown[0].rsplit(" ", 1)
    assert head == shown_head and float(cost) == pytest.approx(float(shown_cost), rel=1e-9)


def test_a_table_that_cannot_be_built_is_none_and_said_in_the_summary(tmp_path, monkeypatch):
    from cosim.sinks.tables import TablesSink

    def broken(self):
        raise RuntimeError("no room")

    monkeypatch.setattr(TablesSink, "_advisor_table", broken)
    sc = load_scenario("fig4-leader-switch")
    for out in (None, tmp_path / "run"):
        r = cosim.run(sc, overrides={"fdm": "planar", "duration": 5.0}, out_dir=out,
                      plot=False)
        assert r.success and r.advisor is None and r.telemetry.num_rows == 51 * 3
        assert r.summary["output_errors"] == ["tables: RuntimeError: no room"]
    written = json.loads((tmp_path / "run" / "summary.json").read_text(encoding="utf-8"))
    assert written["output_errors"] == r.summary["output_errors"]
    assert not (tmp_path / "run" / "advisor.parquet").exists()
