"""The runner on the planar backend: clock, pilot commands, advisor plumbing, endings."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pyarrow.parquet as pq
import pytest
from runner_helpers import (
    FakeAdvisor,
    advisor_rows,
    cli,
    events,
    summary,
    telemetry,
    track,
)

import cosim.advisor
from cosim.runner import EXIT_FAILED, EXIT_INTERRUPTED, build, run
from cosim.scenario import load_scenario
from cosim.sinks import Sink
from cosim.sinks.tables import tables_identical


def _fig4(*extra: str):
    return load_scenario("fig4-leader-switch", ["fdm=planar", *extra])


def test_fig4_new_leader_moves_to_front(tmp_path):
    # Paper Fig. 4 (planar): vehicle 3, designated while behind, ends in front of vehicle 1
    # along the path direction (east), and vehicle 1 becomes a follower.
    res = run(_fig4("advisor.enabled=false"), out_dir=tmp_path)
    assert res.status == "completed" and res.exit_code == 0
    tel = telemetry(tmp_path)
    _, e1, _ = track(tel, 1)
    _, e3, _ = track(tel, 3)
    t, _, _ = track(tel, 1)
    i30 = t.index(30.0)
    assert e3[i30] < e1[i30] - 30.0          # behind when designated
    assert e3[-1] > e1[-1] + 30.0            # in front at the end
    roles = {(tel["t_s"][i], tel["id"][i]): tel["role"][i] for i in range(len(tel["t_s"]))}
    assert roles[(10.0, 1)] == "leader" and roles[(10.0, 3)] == "follower"
    assert roles[(100.0, 3)] == "leader" and roles[(100.0, 1)] == "follower"
    ev = [e for e in events(tmp_path) if e["kind"] == "leader_change"]
    assert [(e["t"], e["vehicle"], e["data"]["previous"]) for e in ev] == [(30.0, 3, 1)]
    s = summary(tmp_path)
    assert s["leader_changes"] == 1 and s["final_leader"] == 3 and s["status"] == "completed"


def test_fig4_advisor_suggests_the_vehicle_in_front(tmp_path):
    res = run(_fig4("duration=45"), out_dir=tmp_path)
    assert res.success
    adv = advisor_rows(tmp_path)
    after = [i for i, t in enumerate(adv["t_s"]) if 30.0 < t <= 45.0 and adv["leader"][i] == 3]
    assert after, "no advisor update after the designation"
    suggested = [i for i in after if adv["best"][i] == 1]
    assert suggested, "the advisor never suggested switching back to vehicle 1 (in front)"
    assert all(adv["merit_1"][i] > 0.0 for i in suggested)
    assert any(e["kind"] == "suggestion" and e["vehicle"] == 1 and e["t"] > 30.0
               for e in events(tmp_path))


def test_same_inputs_same_telemetry_and_advice(tmp_path):
    # The planar model has no random process: what could differ is the real advisor in its
    # worker thread (its result must take effect on the same tick whatever the wall clock).
    sc = _fig4("duration=40")
    run(sc, out_dir=tmp_path / "a", plot=False)
    run(sc, out_dir=tmp_path / "b", plot=False)
    a = pq.read_table(tmp_path / "a" / "telemetry.parquet")
    b = pq.read_table(tmp_path / "b" / "telemetry.parquet")
    same, why = tables_identical(a, b)
    assert same, why
    assert a.num_rows == 3 * (40 * 10 + 1)   # 10 Hz output including t = 0 and t = duration
    a, b = (pq.read_table(tmp_path / d / "advisor.parquet").drop_columns(["compute_time_s"])
            for d in ("a", "b"))
    same, why = tables_identical(a, b)
    assert same, why
    assert a.num_rows == 400 and max(a.column("best").to_pylist()) > 0   # it did advise


def test_replay_reproduces_a_run(tmp_path, capsys):
    out = tmp_path / "orig"
    code, _, err = cli(capsys, "run", "fig5-manual-explore", "--fdm", "planar", "--set",
                       "duration=80", "--set", "advisor.enabled=false", "--out", out,
                       "--no-rrd", "--no-png", "-q")
    assert code == 0, err
    cmds = (out / "pilot_commands.jsonl").read_text().splitlines()
    assert len(cmds) == 3     # take_manual, heading_speed, release
    code, stdout, err = cli(capsys, "replay", out, "--out", tmp_path / "rep", "--no-rrd",
                            "--no-png", "-q")
    assert code == 0, err
    assert "identical" in stdout
    # replay flew the recorded commands, not the scenario's timeline
    kinds = [e["data"]["command"]["command"] for e in events(tmp_path / "rep")
             if e["kind"] == "pilot"]
    assert kinds == ["TakeManual", "ManualHeadingSpeed", "Release"]


def test_ctrl_c_ends_cleanly(tmp_path):
    sc = _fig4("duration=60", "advisor.enabled=false")

    class CtrlC(Sink):                # Ctrl-C arrives while the loop runs (at t = 12 s)
        rate_hz = 10.0

        def on_tick(self, snap):
            if snap.t >= 12.0:
                raise KeyboardInterrupt

    sim = build(sc, out_dir=tmp_path, sinks=[CtrlC()])
    res = sim.run()
    assert res.status == "interrupted" and res.exit_code == EXIT_INTERRUPTED
    s = summary(tmp_path)
    assert s["status"] == "interrupted" and s["duration_flown_s"] == 12.0
    tel = telemetry(tmp_path)        # complete and readable
    assert max(tel["t_s"]) <= s["duration_flown_s"]
    assert events(tmp_path)[-1]["data"]["status"] == "interrupted"
    assert (tmp_path / "summary.png").is_file()


def test_flight_failure_ends_run_with_exit_1(tmp_path, monkeypatch):
    from cosim.runner.truth import PlanarTruth

    class Failure:
        def __init__(self, t):
            self.t, self.vehicle, self.kind, self.message = t, 2, "ground", "hit the ground"

    state = {"failed": False}

    def failures(self):
        pos = self.positions()
        if not state["failed"] and pos[1, 0] > 200.0:
            state["failed"] = True
            return [Failure(12.5)]
        return []

    monkeypatch.setattr(PlanarTruth, "failures", failures)
    monkeypatch.setattr(PlanarTruth, "terminated", lambda self: state["failed"])
    res = run(_fig4("advisor.enabled=false"), out_dir=tmp_path)
    assert res.status == "failed" and res.exit_code == EXIT_FAILED
    s = summary(tmp_path)
    assert s["failure_kind"] == "ground" and s["failures"][0]["vehicle"] == 2
    assert s["duration_flown_s"] < 30.0
    ev = [e for e in events(tmp_path) if e["kind"] == "failure"]
    assert len(ev) == 1 and ev[0]["vehicle"] == 2


def test_rates_must_divide_the_fdm_rate(tmp_path):
    class Sink:
        rate_hz = 7.0

    with pytest.raises(ValueError, match="must divide the guidance rate"):
        build(_fig4(), out_dir=None, sinks=[Sink()])


def test_pilot_inputs_without_manual_control_are_logged_and_ignored(tmp_path):
    sc = load_scenario("fig4-leader-switch", [
        "fdm=planar", "duration=20", "advisor.enabled=false",
        'pilot.actions=[{t = 5.0, action = "velocity", east_mps = 0.0, north_mps = 20.0}, '
        '{t = 6.0, action = "release"}, {t = 7.0, action = "select_leader", vehicle = 1}]'])
    run(sc, out_dir=tmp_path)
    ev = [e for e in events(tmp_path) if e["kind"] == "pilot"]
    assert [e["data"]["applied"] for e in ev] == [False, False, False]
    assert "take_manual first" in ev[0]["message"]
    assert "already leads" in ev[2]["message"]
    s = summary(tmp_path)
    assert s["leader_changes"] == 0


def _fake(monkeypatch, target=2, t_on=10.0):
    monkeypatch.setattr(cosim.advisor, "Advisor", FakeAdvisor)
    FakeAdvisor.target, FakeAdvisor.t_on = target, t_on
    FakeAdvisor.instances = []


def test_advisor_result_takes_effect_one_period_later(tmp_path, monkeypatch):
    _fake(monkeypatch)
    sc = _fig4("duration=20", "advisor.threaded=true")  # its calls are recorded here
    run(sc, out_dir=tmp_path)
    adv = advisor_rows(tmp_path)
    # published at t_k + 1 / advisor_hz, computed on the snapshot at t_k
    pub = np.array(adv["t_s"])
    snap = np.array(adv["t_snapshot_s"])
    np.testing.assert_allclose(pub - snap, 0.1, atol=1e-9)
    assert snap[0] == 0.0 and len(pub) == 200
    calls = FakeAdvisor.instances[0].calls  # the run's advisor (not the warm-up's)
    assert [round(c[0], 9) for c in calls[:3]] == [0.0, 0.1, 0.2]
    tel = telemetry(tmp_path)
    _, e1, n1 = track(tel, 1)
    np.testing.assert_allclose(calls[0][1][0], (e1[0], n1[0]))


def test_threaded_and_unthreaded_advisor_give_identical_runs(tmp_path, monkeypatch):
    _fake(monkeypatch, t_on=8.0)
    base = ["duration=25", "pilot.advice.reaction_delay_s=1.5"]
    run(_fig4(*base, "advisor.threaded=true"), out_dir=tmp_path / "a", plot=False)
    run(_fig4(*base, "advisor.threaded=false"), out_dir=tmp_path / "b", plot=False)
    for name in ("telemetry.parquet", "advisor.parquet"):
        a = pq.read_table(tmp_path / "a" / name)
        b = pq.read_table(tmp_path / "b" / name)
        same, why = tables_identical(a, b)
        assert same, f"{name}: {why}"
    assert summary(tmp_path / "a")["leader_changes"] == 1


def test_threaded_and_unthreaded_real_advisor_give_identical_runs(tmp_path):
    # The fake above answers at once; the real advisor takes milliseconds in its thread.
    base = ["duration=45", "pilot.advice.reaction_delay_s=1.5"]
    run(_fig4(*base, "advisor.threaded=true"), out_dir=tmp_path / "a", plot=False)
    run(_fig4(*base, "advisor.threaded=false"), out_dir=tmp_path / "b", plot=False)
    for name, drop in (("telemetry.parquet", []), ("advisor.parquet", ["compute_time_s"])):
        a = pq.read_table(tmp_path / "a" / name).drop_columns(drop)
        b = pq.read_table(tmp_path / "b" / name).drop_columns(drop)
        same, why = tables_identical(a, b)
        assert same, f"{name}: {why}"
    assert summary(tmp_path / "a")["suggestions_accepted"] >= 1   # the advice changed the flight


def test_advice_following_pilot_switches_after_its_reaction_delay(tmp_path, monkeypatch):
    _fake(monkeypatch, target=2, t_on=10.0)
    sc = _fig4("duration=25", "pilot.actions=[]", "pilot.advice.reaction_delay_s=1.5")
    run(sc, out_dir=tmp_path)
    ev = events(tmp_path)
    now = [e for e in ev if e["kind"] == "switch_now"]
    # the update on the snapshot at t = 10.0 is published at 10.1
    assert now and math.isclose(now[0]["t"], 10.1, abs_tol=1e-9) and now[0]["vehicle"] == 2
    change = [e for e in ev if e["kind"] == "leader_change"]
    assert len(change) == 1 and change[0]["vehicle"] == 2
    assert change[0]["data"]["source"] == "advice"
    # decided at 10.1, acted on at the first guidance tick (20 Hz) at or after 11.6
    assert math.isclose(change[0]["t"], 11.6, abs_tol=1e-9)
    s = summary(tmp_path)
    assert s["suggestions"] == 1 and s["suggestions_accepted"] == 1
    assert math.isclose(s["acceptance_delay_s"]["mean"], 1.5, abs_tol=1e-9)


def test_a_result_from_before_a_pilot_action_at_its_tick_is_stale(tmp_path, monkeypatch):
    """The pilot releases the leader at 12.0 s, an advisor tick. The result published then was
    computed while the leader was flown by hand (its snapshot at 11.9 s): stale, so no event
    and the advice pilot ignores it (it would switch at 13.5 s); the first fresh one (snapshot
    at 12.0 s) is published at 12.1 s and acted on 1.5 s later."""
    _fake(monkeypatch, target=2, t_on=11.0)
    sc = _fig4("duration=20", "pilot.advice.reaction_delay_s=1.5",
               'pilot.actions=[{t = 5.0, action = "take_manual"}, {t = 5.0, action = '
               '"velocity", east_mps = 20.0, north_mps = 0.0}, {t = 12.0, action = "release"}]')
    run(sc, out_dir=tmp_path)
    ev = events(tmp_path)
    # 11.1: said while the leader is flown by hand (not followed); none at 12.0
    assert [round(e["t"], 6) for e in ev if e["kind"] == "switch_now"] == [11.1, 12.1]
    assert not [e for e in ev if e["kind"] == "suggestion" and 11.95 < e["t"] < 12.05]
    change = [e for e in ev if e["kind"] == "leader_change"]
    assert len(change) == 1 and math.isclose(change[0]["t"], 13.6, abs_tol=1e-9)
    rows = advisor_rows(tmp_path)
    i = min(range(len(rows["t_s"])), key=lambda q: abs(rows["t_s"][q] - 12.0))
    assert rows["switch_now"][i]   # recorded all the same


def test_ignored_advice_is_counted_but_not_accepted(tmp_path, monkeypatch):
    _fake(monkeypatch, target=2, t_on=10.0)
    sc = _fig4("duration=40")     # the pilot designates 3 at 30 s, not the suggested 2
    run(sc, out_dir=tmp_path)
    s = summary(tmp_path)
    assert s["suggestions"] >= 1 and s["suggestions_accepted"] == 0
    assert s["leader_changes"] == 1 and s["final_leader"] == 3


def test_replay_of_an_advice_following_run(tmp_path, monkeypatch, capsys):
    # The advice pilot's switches are recorded like any pilot command; the replay flies them
    # from the record (its own advice pilot is off), so the leader changes once, not twice.
    _fake(monkeypatch, target=2, t_on=5.0)
    out = tmp_path / "orig"
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar", "--set",
                       "duration=20", "--set", "pilot.advice.reaction_delay_s=0.5",
                       "--out", out, "--no-rrd", "--no-png", "-q")
    assert code == 0, err
    code, stdout, err = cli(capsys, "replay", out, "--out", tmp_path / "rep", "--no-rrd",
                            "--no-png", "-q")
    assert code == 0 and "identical" in stdout, err
    rep = [e for e in events(tmp_path / "rep") if e["kind"] == "leader_change"]
    assert [(e["vehicle"], e["data"]["source"]) for e in rep] == [(2, "advice")]


def test_cost_and_spacing_against_numpy():
    from cosim.runner.kernels import _cost_and_spacing

    rng = np.random.default_rng(3)
    for n in (2, 3, 5, 8):
        pos = rng.normal(scale=80.0, size=(n, 2))
        p = rng.normal(scale=50.0, size=2)
        cost, mean, mx = _cost_and_spacing(pos, p[0], p[1], 60.0)
        ref_cost = 0.5 * np.sum((pos.mean(axis=0) - p) ** 2)
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        err = np.abs(d.min(axis=1) - 60.0)
        np.testing.assert_allclose([cost, mean, mx], [ref_cost, err.mean(), err.max()],
                                   rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("threaded", ["true", "false"])
def test_a_failing_advisor_update_is_logged_and_the_flight_goes_on(tmp_path, monkeypatch,
                                                                   threaded):
    class Flaky(FakeAdvisor):
        def update(self, t, positions, leader, pilot_velocity=None, wind=None):
            if 5.0 <= t < 5.25:
                raise ValueError("non-finite state during integration")
            return super().update(t, positions, leader, pilot_velocity)

    monkeypatch.setattr(cosim.advisor, "Advisor", Flaky)
    FakeAdvisor.target, FakeAdvisor.t_on = 2, 100.0
    res = run(_fig4("duration=10", f"advisor.threaded={threaded}"), out_dir=tmp_path)
    assert res.status == "degraded" and res.exit_code == 1
    assert "without fresh advice for 0.3 s (3 failed advisor updates" in res.message
    s = summary(tmp_path)
    assert s["advisor_errors"] == 3 and "non-finite" in s["advisor_first_error"]
    warn = [e for e in events(tmp_path) if e["kind"] == "warning" and "advisor" in e["message"]]
    # published one advisor period after the failing snapshots at 5.0, 5.1, 5.2 s: one
    # warning when the episode starts, one when the advisor is back
    assert [round(e["t"], 6) for e in warn] == [5.1, 5.4]
    adv = advisor_rows(tmp_path)
    assert len(adv["t_s"]) == 100 - 3


def test_realtime_paces_and_computes_what_fast_time_computes(tmp_path):
    import time

    sc = _fig4("duration=2")
    run(sc, out_dir=tmp_path / "fast", plot=False)
    w0 = time.perf_counter()
    res = run(sc, out_dir=tmp_path / "rt", plot=False, realtime=True)
    wall = time.perf_counter() - w0
    assert wall >= 2.0 and res.summary["realtime"] is True
    for name in ("telemetry.parquet", "advisor.parquet"):
        a = pq.read_table(tmp_path / "fast" / name).drop_columns(
            ["compute_time_s"] if name == "advisor.parquet" else [])
        b = pq.read_table(tmp_path / "rt" / name).drop_columns(
            ["compute_time_s"] if name == "advisor.parquet" else [])
        same, why = tables_identical(a, b)
        assert same, f"{name}: {why}"


def test_advice_nobody_follows_does_not_change_the_flight(tmp_path):
    # Nothing downstream reads the advisor except the pilot: without an advice-following
    # pilot the flight is the same with the advisor on or off.
    run(_fig4("duration=40"), out_dir=tmp_path / "on", plot=False)
    run(_fig4("duration=40", "advisor.enabled=false"), out_dir=tmp_path / "off", plot=False)
    same, why = tables_identical(pq.read_table(tmp_path / "on" / "telemetry.parquet"),
                                 pq.read_table(tmp_path / "off" / "telemetry.parquet"))
    assert same, why


@pytest.mark.parametrize("uses", [True, False])
def test_predictions_only_for_a_sink_that_draws_them(tmp_path, uses):
    # The predicted trajectories cost advisor time (and pickling from the advisor's process):
    # a run computes them only when a sink says it reads them (the Rerun sink does).
    sc = _fig4("duration=35", "advisor.threaded=process")
    got = []

    class Reader(Sink):
        rate_hz = 10.0
        uses_predictions = uses

        def on_advice(self, t, s):
            got.append(s.predictions)

    assert build(sc, out_dir=tmp_path, sinks=[Reader()]).run().success
    assert len(got) >= 300
    if uses:   # every vehicle's: the leader's "stay" and each candidate's
        assert all(set(p) == {1, 2, 3} for p in got)
        p = got[-1][1]
        assert p.positions.shape == (p.times.size, 3, 2) and p.times[-1] - p.times[0] > 20.0
    else:
        assert all(p == {} for p in got)


def test_a_change_after_the_suggestion_was_withdrawn_is_not_accepted():
    from cosim.runner.summary import Stats, _accepted

    st = Stats()
    st.episodes = [{"t": 10.0, "vehicle": 2, "leader": 1, "end": 12.0},
                   {"t": 30.0, "vehicle": 3, "leader": 1}]
    st.changes = [(15.0, 2, "script"), (31.5, 3, "advice")]
    # the change to 2 at 15 s came 3 s after "switch to 2 now" stood down at 12 s
    assert _accepted(st) == [1.5]
    st.episodes[0]["end"] = 13.0            # within the pilot's reaction time of it
    assert _accepted(st) == [5.0, 1.5]
    st.episodes[0]["end"] = 11.0
    st.changes[0] = (15.0, 2, "advice")     # the advice pilot's decision, carried out late
    assert _accepted(st) == [5.0, 1.5]
    st.changes = [(11.0, 3, "pilot"), (31.5, 3, "advice")]   # the pilot chose another vehicle
    assert _accepted(st) == [1.5]


def test_the_greedy_baseline_pilot_flies_without_the_advisor(tmp_path):
    # survey, planar, no advisor: the pilot designates the vehicle nearest p(t) after 30 s of
    # dwell; every change is recorded with its source
    sc = load_scenario("survey", ["fdm=planar", "duration=200", "advisor.enabled=false",
                                  'pilot.advice.policy="greedy"', "pilot.advice.dwell_s=30",
                                  "pilot.advice.reaction_delay_s=2"])
    res = run(sc, out_dir=tmp_path / "a")
    assert res.status == "completed"
    changes = [e for e in events(tmp_path / "a") if e["kind"] == "leader_change"]
    greedy = [e for e in changes if e["data"]["source"] == "greedy"]
    assert greedy, changes
    times = [e["t"] for e in changes]
    assert all(b - a >= 30.0 - 1e-9 for a, b in itertools.pairwise(times))
    tel = telemetry(tmp_path / "a")
    for e in greedy:     # the designated vehicle was the nearest to p(t) 2 s before
        t0 = round(e["t"] - 2.0, 1)
        rows = [i for i, t in enumerate(tel["t_s"]) if abs(t - t0) < 1e-6]
        d = {tel["id"][i]: math.hypot(tel["east_m"][i] - tel["path_east_m"][i],
                                      tel["north_m"][i] - tel["path_north_m"][i]) for i in rows}
        assert min(d, key=d.get) == e["vehicle"]


def test_stick_input_is_a_span_in_the_events_and_every_sample_in_the_commands(tmp_path,
                                                                             capsys):
    # 30 velocity samples at 10 Hz while the pilot flies the leader: one event when the
    # stick starts moving, one for the span; pilot_commands.jsonl keeps all 30 and the
    # replay flies the run again
    stick = ", ".join(f'{{t = {5.0 + 0.1 * i:.1f}, action = "velocity", east_mps = 20.0, '
                      f'north_mps = {0.2 * i:.1f}}}' for i in range(30))
    sc = _fig4("duration=12", "advisor.enabled=false",
               f'pilot.actions=[{{t = 5.0, action = "take_manual"}}, {stick}, '
               f'{{t = 10.0, action = "release"}}]')
    run(sc, out_dir=tmp_path / "a", plot=False)
    ev = [e for e in events(tmp_path / "a") if e["kind"] == "pilot"]
    assert [e["message"].split(" from ")[0] for e in ev] == [
        "TakeManual", "ManualVelocity", "stick input", "Release"]
    span = ev[2]["data"]["stick_span"]
    assert (span["n"], span["t0"], span["source"]) == (30, 5.0, "script")
    # said at the first guidance tick more than STICK_SPAN_GAP_S after the last sample
    assert span["t1"] == pytest.approx(7.9) and ev[2]["t"] == pytest.approx(8.95)
    lines = (tmp_path / "a" / "pilot_commands.jsonl").read_text().splitlines()
    assert len(lines) == 32
    code, _, err = cli(capsys, "replay", tmp_path / "a", "--out", tmp_path / "b")
    assert code == 0, err
