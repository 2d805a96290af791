"""Scenario files: built-ins, overrides, the resolved dump, the broken-file corpus, the docs."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from runner_helpers import cli

from cosim.assemble import build_mission
from cosim.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    builtin_scenarios,
    dump_toml,
    load_scenario,
    resolved,
    schema_reference,
)

HERE = Path(__file__).parent
BAD = sorted((HERE / "bad_scenarios").glob("*.toml"))
DOCS = HERE.parents[1] / "docs" / "scenarios.md"
REQUIRED = {"survey", "fig4-leader-switch", "fig5-manual-explore", "advice-followed",
            "advice-ignored", "windy", "team-of-5"}


def test_builtins_are_shipped_and_valid():
    names = set(builtin_scenarios())
    assert REQUIRED <= names
    for name in names:
        sc = load_scenario(name)
        assert sc.name == name
        # the README quickstart flies `survey` end to end: keep built-ins short
        assert sc.duration <= 600.0
    assert load_scenario("team-of-5").n_vehicles == 5
    assert load_scenario("advice-followed").pilot.advice is not None
    assert load_scenario("advice-ignored").pilot.advice is None
    # the pair differs only in the advice policy
    a = load_scenario("advice-followed").model_dump()
    b = load_scenario("advice-ignored").model_dump()
    for d in (a, b):
        d.pop("name"), d.pop("description"), d["pilot"].pop("advice")
    assert a == b


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_resolved_dump_loads_back_to_the_same_run(name, tmp_path):
    sc = load_scenario(name)
    f = tmp_path / "scenario.toml"
    f.write_text(dump_toml(sc))
    again = load_scenario(f)
    # equal once the defaults that depend on other keys are worked out (resolved)
    assert resolved(again) == resolved(sc) and dump_toml(again) == dump_toml(sc)


def test_overrides_are_typed_and_validated():
    sc = load_scenario("survey", ["duration=60", "fdm=planar", "aircraft.1.east_m=-60",
                                  "formation.k=55.5", "advisor.threaded=false"])
    assert sc.duration == 60.0 and sc.fdm == "planar"
    assert sc.aircraft[1].east_m == -60.0 and sc.formation.k == 55.5
    assert sc.advisor.threaded is False
    with pytest.raises(ScenarioError, match=r"formation\.kk: unknown key"):
        load_scenario("survey", ["formation.kk=3"])
    with pytest.raises(ScenarioError, match=r"--set 'duration': expected key\.path=value"):
        load_scenario("survey", ["duration"])
    with pytest.raises(ScenarioError, match=r"aircraft\.7 is not an index"):
        load_scenario("survey", ["aircraft.7.east_m=0"])
    with pytest.raises(ScenarioError, match=r"duration: Input should be a valid number"):
        load_scenario("survey", ["duration=sixty"])
    # NaN/inf in a field without bounds would fly silently as NaN
    with pytest.raises(ScenarioError, match=r"aircraft\.0\.east_m: Input should be a finite"):
        load_scenario("survey", ["aircraft.0.east_m=nan"])
    with pytest.raises(ScenarioError, match=r"aircraft\.2\.north_m: Input should be a finite"):
        load_scenario("survey", ["aircraft.2.north_m=-inf"])


def test_apply_overrides_does_not_touch_its_input():
    raw = {"a": {"b": 1}, "c": [{"d": 2}]}
    out = apply_overrides(raw, ["a.b=3", "c.0.d=4", "e.f='x'"])
    assert raw == {"a": {"b": 1}, "c": [{"d": 2}]}
    assert out == {"a": {"b": 3}, "c": [{"d": 4}], "e": {"f": "x"}}


def test_scenario_is_frozen():
    sc = load_scenario("survey")
    with pytest.raises(Exception, match="frozen"):
        sc.duration = 3.0  # type: ignore[misc]


def test_mission_file_relative_to_the_scenario(tmp_path):
    (tmp_path / "paths").mkdir()
    (tmp_path / "paths" / "line.toml").write_text(
        'speed = 20.0\nturn_radius = 0.0\nwaypoints = [[0.0, 0.0], [1000.0, 0.0]]\n')
    text = builtin_scenarios()["fig4-leader-switch"].read_text()
    text = text.replace("waypoints = [[0.0, 0.0], [6000.0, 0.0]]\nspeed_mps = 22.0",
                        'path = "paths/line.toml"')
    assert 'path = "paths/line.toml"' in text
    f = tmp_path / "s.toml"
    f.write_text(text)
    sc = load_scenario(f)
    # resolved to an absolute file, so the copy in the run folder still finds it
    assert Path(sc.mission.path) == (tmp_path / "paths" / "line.toml").resolve()
    again = load_scenario(_write(tmp_path / "again.toml", dump_toml(sc)))
    assert again.mission == sc.mission and dump_toml(again) == dump_toml(sc)


@pytest.mark.parametrize("fdm", ["jsbsim", "planar"])
def test_the_resolved_scenario_spells_out_every_default(tmp_path, fdm):
    from cosim.assemble import assemble

    sc = load_scenario("survey", [f"fdm={fdm}"])
    text = dump_toml(sc)
    data = tomllib.loads(text)
    assert data["formation"]["feed_forward"] == (0.6 if fdm == "jsbsim" else 0.0)
    assert data["formation"]["speed_limit_mps"] == "auto"
    assert data["advisor"]["min_window_s"] == 0.5 * sc.advisor.window_s
    assert data["advisor"]["far_step_s"] == sc.advisor.far_step_s
    # every key of the schema is written (the optional mission sources aside)
    for section in ("origin", "formation", "advisor", "rates", "wind"):
        model = type(getattr(sc, section))
        assert set(data[section]) == set(model.model_fields), section
    again = load_scenario(_write(tmp_path / "again.toml", text))
    assert dump_toml(again) == text                    # a fixed point
    a, b = assemble(sc), assemble(again)               # the same law, truth and advisor
    assert (a.params, a.law_params, a.advisor_params) == (b.params, b.law_params,
                                                          b.advisor_params)


def test_the_resolved_scenario_flies_the_same(tmp_path):
    from cosim.runner import run
    from cosim.sinks.tables import tables_identical

    sc = load_scenario("fig4-leader-switch", ["fdm=planar", "duration=8",
                                              "advisor.threaded=false"])
    again = load_scenario(_write(tmp_path / "again.toml", dump_toml(sc)))
    assert sc.advisor.min_window_s is None and again.advisor.min_window_s is not None
    for name, s in (("a", sc), ("b", again)):
        assert run(s, out_dir=tmp_path / name, plot=False).success
    for table in ("telemetry.parquet", "advisor.parquet"):
        x, y = (pq.read_table(tmp_path / n / table) for n in "ab")
        cols = [c for c in x.column_names if c != "compute_time_s"]
        same, why = tables_identical(x.select(cols), y.select(cols))
        assert same, f"{table}: {why}"


def test_inline_waypoints_take_turn_radius_and_loop(tmp_path):
    text = builtin_scenarios()["fig4-leader-switch"].read_text()
    square = ("waypoints = [[0.0, 0.0], [2000.0, 0.0], [2000.0, 2000.0], [0.0, 2000.0]]\n"
              "speed_mps = 22.0\nturn_radius_m = 200.0\nloop = true")
    text = text.replace("waypoints = [[0.0, 0.0], [6000.0, 0.0]]\nspeed_mps = 22.0", square)
    path = build_mission(load_scenario(_write(tmp_path / "sq.toml", text)))
    assert path.turn_radius == 200.0 and path.loop
    # a loop of 4 legs of 2 km, each corner cut by a 90-degree fillet: 8 km - 4 (2 r - r pi/2)
    assert path.length == pytest.approx(8000.0 - 4.0 * 200.0 * (2.0 - math.pi / 2.0))
    # the loop repeats: p(t) comes back to its start after one lap
    lap = path.length / 22.0
    assert np.allclose(path.position(lap + 10.0), path.position(10.0), atol=1e-6)
    # a shipped path file's turn radius is overridden the same way
    base = build_mission(load_scenario("survey"))
    tighter = build_mission(load_scenario("survey", ["mission.turn_radius_m=60"]))
    assert tighter.turn_radius == 60.0 != base.turn_radius
    assert tighter.speed == base.speed and tighter.loop == base.loop


def _write(p: Path, text: str) -> Path:
    p.write_text(text)
    return p


def test_the_corpus_is_big_enough():
    assert len(BAD) >= 20


@pytest.mark.parametrize("bad", BAD, ids=[p.stem for p in BAD])
def test_broken_file_gives_exit_2_and_one_line_naming_the_key(bad, tmp_path, capsys):
    expect = bad.read_text().splitlines()[0].removeprefix("# expect:").strip()
    code, _out, err = cli(capsys, "validate", bad)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert str(bad) in lines[0] and expect in lines[0], lines[0]
    assert "Traceback" not in err
    # `cosim run` refuses it before anything is written
    out_dir = tmp_path / "run"
    code, _, err = cli(capsys, "run", bad, "--out", out_dir, "--no-rrd", "-q")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert not out_dir.exists()


def test_docs_reference_is_in_step_with_the_schema():
    text = DOCS.read_text(encoding="utf-8")
    start = "<!-- schema-reference:start -->\n"
    end = "<!-- schema-reference:end -->"
    assert start in text and end in text
    embedded = text[text.index(start) + len(start):text.index(end)]
    assert embedded == schema_reference(), (
        "docs/scenarios.md is out of date: paste the output of "
        "`python -c 'from cosim.scenario import schema_reference; print(schema_reference(), "
        "end=\"\")'` between the markers")
    for name in Scenario.model_fields:
        assert f"`{name}`" in embedded


def test_the_paper_law_advisor_baseline_predicts_with_the_papers_model():
    from cosim.assemble import assemble
    from cosim.formation import FormationParams

    fleet = assemble(load_scenario("advice-followed"))
    assert fleet.advisor_params.feed_forward > 0 and fleet.advisor_params.speed_limit
    paper = assemble(load_scenario("advice-followed", ['advisor.model="paper"']))
    assert paper.advisor_params == FormationParams(k=60.0, k_p=0.5, k_c=0.03)
    assert paper.params == fleet.params          # the vehicles fly the same law


def test_the_advisors_minimum_airspeed_is_the_aircrafts_and_resolved_spells_it_out():
    from cosim.assemble import assemble
    from cosim.guidance import GuidanceConfig

    sc = load_scenario("advice-followed")
    fleet = assemble(sc)
    v_min = GuidanceConfig(model="aerosonde").v_min
    assert fleet.advisor_params.min_airspeed == v_min == 19.0
    assert fleet.params.min_airspeed is None     # the law the vehicles fly is unchanged
    assert resolved(sc)["advisor"]["min_airspeed_mps"] == v_min
    assert "min_airspeed_mps = 19.0" in dump_toml(sc)
    # off: explicitly, on the planar backend (no aircraft), and in the paper-law baseline
    assert assemble(load_scenario("advice-followed", ["advisor.min_airspeed_mps=0"])
                    ).advisor_params.min_airspeed is None
    planar = load_scenario("advice-followed", ["fdm=planar"])
    assert assemble(planar).advisor_params.min_airspeed is None
    assert resolved(planar)["advisor"]["min_airspeed_mps"] == 0.0
    assert assemble(load_scenario("advice-followed", ['advisor.model="paper"'])
                    ).advisor_params.min_airspeed is None
    assert assemble(load_scenario("advice-followed", ["advisor.min_airspeed_mps=20.5"])
                    ).advisor_params.min_airspeed == 20.5
    with pytest.raises(ValueError, match=r"advisor\.min_airspeed_mps = 19 needs a speed limit"):
        assemble(load_scenario("advice-followed", ["fdm=planar", "advisor.min_airspeed_mps=19"]))


# -- bounds ---------------------------------------------------------------------------------------

def _fig4_planar(*extra):
    return load_scenario("fig4-leader-switch", ["fdm=planar", *extra])


def test_start_positions_within_the_mission_area_plus_a_margin():
    from cosim.scenario import START_MARGIN_M

    # fig4's path runs east from 0 to 6000 m: the margin is START_MARGIN_M
    assert START_MARGIN_M == 10_000.0
    _fig4_planar("aircraft.0.east_m=-9999", "aircraft.1.north_m=10000")
    with pytest.raises(ScenarioError, match=r"aircraft\.1\.north_m = 10001 must be within"):
        _fig4_planar("aircraft.1.north_m=10001")
    # a longer path grows the margin to its own extent
    wp = "mission.waypoints=[[0.0, 0.0], [30000.0, 0.0]]"
    _fig4_planar(wp, "aircraft.0.east_m=-29000")
    with pytest.raises(ScenarioError, match=r"a 30000 m margin: \[-30000, 60000\]"):
        _fig4_planar(wp, "aircraft.0.east_m=-31000")
    # an area of interest is part of the mission's area
    aoi = "areas_of_interest=[{vertices=[[0.0, 20000.0], [500.0, 20000.0], [0.0, 20500.0]]}]"
    _fig4_planar(aoi, "aircraft.2.north_m=25000")


def test_team_size_the_advisor_serves():
    from cosim.scenario import ADVISOR_MAX_VEHICLES, MAX_VEHICLES

    def team(n, *extra):
        ac = ", ".join(f"{{id = {i + 1}, east_m = {-30.0 * i}, north_m = 0.0, altitude_m = "
                       f"{100.0 + 10 * i}}}" for i in range(n))
        return _fig4_planar(f"aircraft=[{ac}]", "pilot.actions=[]", *extra)

    assert team(ADVISOR_MAX_VEHICLES).n_vehicles == ADVISOR_MAX_VEHICLES
    with pytest.raises(ScenarioError, match="the advisor serves at most"):
        team(ADVISOR_MAX_VEHICLES + 1)
    assert team(MAX_VEHICLES, "advisor.enabled=false").n_vehicles == MAX_VEHICLES
    with pytest.raises(ScenarioError, match=f"a team has at most {MAX_VEHICLES}"):
        team(MAX_VEHICLES + 1, "advisor.enabled=false")


@pytest.mark.parametrize("override, key", [
    ("formation.k_p=1e-300", "formation.k_p"), ("formation.k_c=1e-300", "formation.k_c"),
    ("formation.k_c=1e300", "formation.k_c"), ("rates.output_hz=1e-300", "rates.output_hz"),
    ("advisor.window_s=1e-300", "advisor.window_s"), ("mission.speed_mps=1e-300",
                                                      "mission.speed_mps"),
    ("aircraft.0.airspeed_mps=1e-300", "aircraft.0.airspeed_mps"),
    ("mission.waypoints=[[0.0, 0.0], [1e308, 0.0]]", "mission.waypoints.1"),
])
def test_numbers_have_physical_ranges(override, key):
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")) as info:
        _fig4_planar(override)
    assert "\n" not in str(info.value)


def test_vehicles_are_addressed_by_their_id_or_by_their_place():
    # aircraft.N counts places from 0 (as error messages and sweep files do); aircraft.uavN
    # names the vehicle whose id is N, whatever its place in the file
    raw = tomllib.loads(builtin_scenarios()["fig4-leader-switch"].read_text())
    raw["aircraft"].reverse()                        # ids 3, 2, 1 in the file
    out = apply_overrides(raw, ["aircraft.uav1.east_m=-70", "aircraft.0.north_m=5"])
    assert [a["id"] for a in out["aircraft"]] == [3, 2, 1]
    assert out["aircraft"][2]["east_m"] == -70 and out["aircraft"][0]["north_m"] == 5
    sc = load_scenario("fig4-leader-switch", ["aircraft.uav2.east_m=-70"])
    assert sc.vehicle(2).east_m == -70 and sc.aircraft[1].east_m == -70
    with pytest.raises(ScenarioError, match=r"aircraft\.uav4: no single vehicle with id 4 "
                                            r"\(ids: 1, 2, 3\)"):
        load_scenario("fig4-leader-switch", ["aircraft.uav4.east_m=0"])
    with pytest.raises(ScenarioError, match=r"aircraft\.3 is not an index of an array of "
                                            r"length 3 \(indices count from 0; or uavN"):
        load_scenario("fig4-leader-switch", ["aircraft.3.east_m=0"])
    # uavN only where the tables have ids: elsewhere it is an ordinary bad index
    with pytest.raises(ScenarioError, match=r"pilot\.actions\.uav1 is not an index .*from 0\)"):
        load_scenario("fig4-leader-switch", ["pilot.actions.uav1.t=3"])


@pytest.mark.parametrize("override, said", [
    ("aircraft.1.east_m=nan", "aircraft.1.east_m: Input should be a finite number (got nan) "
                              "(aircraft.1 is vehicle 2)"),
    ("aircraft.uav3.east_m=-90000", "aircraft.2 is vehicle 3)"),
    ("aircraft.uav1.model=nope", "aircraft.0.model: unknown aircraft model 'nope'"),
])
def test_errors_about_an_aircraft_name_its_place_and_its_vehicle_id(override, said):
    with pytest.raises(ScenarioError) as info:
        load_scenario("fig4-leader-switch", [override])
    msg = str(info.value)
    assert said in msg and msg.count("\n") == 0
    assert "is vehicle" in msg


def test_id_addressing_in_sweeps_and_typed_overrides(tmp_path):
    from cosim.runner import build
    from cosim.sweep import builtin_sweeps, load_sweep, plan_runs

    sim = build(load_scenario("fig4-leader-switch", ["fdm=planar", "advisor.enabled=false"]),
                overrides={"aircraft.uav3.north_m": 12.5})
    assert sim.scenario.vehicle(3).north_m == 12.5
    for name in ("advice-benefit", "gains-grid"):   # built-in sweeps, positional keys
        assert load_sweep(builtin_sweeps()[name], runs=1).n_runs >= 1
    f = tmp_path / "by-id.toml"
    f.write_text('base = "fig4-leader-switch"\nruns = 1\nseed = 1\n'
                 '[vary."aircraft.uav2.east_m"]\nvalues = [-70.0, -50.0]\n')
    sweep = load_sweep(f)
    assert sweep.n_runs == 2 and len(plan_runs(sweep)) == 2
