"""The advisor's workers (cosim.workers): inline, thread and child process: hand-over,
identical runs, failures, endings; and the atomics they hand over with (cosim._atomics)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
from runner_helpers import (
    BigReplyAdvisor,
    CompilingAdvisor,
    DyingAdvisor,
    FakeAdvisor,
    FlakyAdvisor,
    HangingAdvisor,
    SlowAdvisor,
    StampAdvisor,
    events,
    summary,
)

import cosim._atomics as ca
import cosim.advisor
import cosim.runner as cr
import cosim.workers as cw
from cosim.runner.truth import JsbsimTruth
from cosim.scenario import load_scenario
from cosim.sinks import Sink
from cosim.sinks.tables import tables_identical


def _advisor_threads() -> list[threading.Thread]:
    return [th for th in threading.enumerate() if th.name == "cosim-advisor"]


def test_replies_travel_as_marshal_or_pickle_and_come_back_equal():
    from cosim.advice import Prediction, Suggestion, _from_plain, _to_plain

    def reply(**kw):
        base = dict(t=1.5, leader=2, pilot_flown=False, best=3, switch_in=0.25,
                    switch_now=False, merits={1: 4.0, 3: 9.5}, tau={3: 1.75},
                    stay_cost=1e5, candidate_costs={3: 9e4}, phase=2, iterations=3,
                    compute_time=4e-4, window=(1.5, 16.5), sequences={3: (2, 3)},
                    converged=True, step=0.1)
        return Suggestion(**{**base, **kw})

    def roundtrip(value):
        data = cw._encode_reply(("ok", value), _to_plain)
        buf = np.frombuffer(data, dtype=np.uint8).copy()   # as the reply buffer holds it
        kind, back = cw._decode_reply(buf, _from_plain)
        buf[:] = 0                                         # the next reply overwrites it
        assert kind == "ok" and type(back) is Suggestion
        return data[:1], back

    rng = np.random.default_rng(1)
    drawn = {k: Prediction(np.arange(61.0) * 0.25, rng.normal(size=(61, 3, 2)))
             for k in (1, 3)}
    cases = [(reply(), b"M"), (reply(predictions=drawn), b"M"),
             # marshal would give these back as bytes: a pickle
             (reply(stay_cost=np.ones(1)), b"P"), (reply(merits={1: np.float64(2.0)}), b"P"),
             (reply(predictions={1: Prediction(np.arange(3), np.ones((3, 3, 2)))}), b"P")]
    for value, tag in cases:
        got, back = roundtrip(value)
        assert got == tag
        for f in ("t", "leader", "best", "switch_in", "merits", "tau", "stay_cost",
                  "candidate_costs", "window", "sequences", "step"):
            a, b = getattr(back, f), getattr(value, f)
            assert type(a) is type(b)
            if not isinstance(a, np.ndarray):
                assert a == b
        assert type(back.merits[1]) is type(value.merits[1])
        assert back.predictions.keys() == value.predictions.keys()
        for k, p in value.predictions.items():
            np.testing.assert_array_equal(back.predictions[k].times, p.times)
            np.testing.assert_array_equal(back.predictions[k].positions, p.positions)
            assert back.predictions[k].positions.dtype == p.positions.dtype
    kind, exc = cw._decode_reply(cw._encode_reply(("err", ValueError("bad")), _to_plain),
                                 _from_plain)
    assert kind == "err" and isinstance(exc, ValueError) and str(exc) == "bad"
    kind, exc = cw._decode_reply(cw._encode_reply(("ok", lambda: 0), _to_plain), _from_plain)
    assert kind == "err" and "not picklable" in str(exc)


def test_a_result_due_before_an_interruption_is_published(monkeypatch):
    # The result due at an advisor tick is published after that tick's physics: a Ctrl-C in
    # the physics must not lose it (the run had reached its time).
    calls = [0]
    step_fdm = JsbsimTruth.step_fdm

    def interrupted(self, n):
        calls[0] += 1
        if calls[0] == 101:   # the physics after the guidance tick at t = 5.0 s
            raise KeyboardInterrupt
        step_fdm(self, n)

    monkeypatch.setattr(JsbsimTruth, "step_fdm", interrupted)

    class Advice(Sink):
        rate_hz = 10.0

        def __init__(self):
            self.t = []

        def on_advice(self, t, suggestion):
            self.t.append(t)

    rec = Advice()
    res = cr.build(load_scenario("survey", ["duration=8", "advisor.threaded=false"]),
                   sinks=[rec]).run()
    assert res.status == "interrupted" and "t = 5.00 s" in res.message
    assert rec.t[-1] == 5.0 and len(rec.t) == 50   # 0.1 .. 5.0 s


def test_poll_sees_a_set_flag_and_gives_up_after_its_polls():
    flags = np.zeros(4, dtype=np.int64)
    assert not ca.poll(flags, 0, 1, 1000, 3, 7)
    assert flags[3] == 7                                     # stored before polling
    flags[0] = 2
    assert ca.poll(flags, 0, 2, 1, -1, 0)
    assert not ca.poll(flags, 0, 3, 1000, -1, 0)


def test_poll_sees_a_flag_set_by_another_thread():
    # the flag is read by an atomic load: a plain load could be hoisted out of the loop
    flags = np.zeros(1, dtype=np.int64)
    threading.Timer(0.01, flags.__setitem__, (0, 1)).start()
    # a safety net of 120 s of polls (a busy machine may hold the timer's thread for long);
    # the poll returns as soon as it sees the flag
    assert ca.poll(flags, 0, 1, int(120.0 * ca.polls_per_s()), -1, 0)


@pytest.mark.parametrize("poll_s", [None, 0.0])
def test_updates_run_in_order_with_polls_and_with_events_only(monkeypatch, poll_s):
    if poll_s is not None:
        monkeypatch.setattr(cw, "_POLL_S", {k: poll_s for k in cw._POLL_S})
    calls = []

    def update(t, positions, leader, pilot_velocity=None, wind=None):
        calls.append((t, leader, pilot_velocity))
        if t % 3 == 0:
            time.sleep(2e-3)   # longer than every poll: the Event hand-over
        return (t, float(positions.sum()), threading.current_thread().name)

    w = cw.AdvisorThread(update)
    try:
        for i in range(50):
            pv = np.array([1.0, 2.0]) if i % 2 else None
            h = w.submit(float(i), np.full((3, 2), float(i)), 1 + i % 3, pv)
            if i % 5 == 0:
                time.sleep(3e-3)   # the worker is past its poll and sleeps
            assert h.result() == (float(i), 6.0 * i, "cosim-advisor")
    finally:
        w.close()
    assert [c[0] for c in calls] == [float(i) for i in range(50)]
    assert [c[1] for c in calls] == [1 + i % 3 for i in range(50)]
    assert calls[1][2].tolist() == [1.0, 2.0] and calls[0][2] is None
    assert not w._thread.is_alive()


@pytest.mark.parametrize("kind", ["inline", "thread"])
def test_a_failing_update_raises_from_its_ticket_and_the_worker_goes_on(kind):
    def update(t, positions, leader, pilot_velocity=None, wind=None):
        if t == 1.0:
            raise ValueError("boom")
        if t == 2.0 and kind == "thread":
            raise SystemExit(3)   # not an Exception: the thread must survive it too
        return t

    w = (cw.AdvisorThread if kind == "thread" else cw.InlineWorker)(update)
    out = []
    try:
        for i in range(4):
            ticket = w.submit(float(i), np.zeros((2, 2)), 1, None)
            try:
                out.append(ticket.result())
            except BaseException as exc:
                out.append(exc)
    finally:
        w.close()
    assert out[0] == 0.0 and out[3] == 3.0
    assert isinstance(out[1], ValueError) and str(out[1]) == "boom"
    if kind == "thread":
        assert isinstance(out[2], SystemExit)


def test_close_waits_for_the_update_in_flight():
    done = []

    def update(t, positions, leader, pilot_velocity=None, wind=None):
        time.sleep(0.05)
        done.append(t)
        return t

    w = cw.AdvisorThread(update)
    w.submit(0.0, np.zeros((2, 2)), 1, None)
    w.close()
    assert done == [0.0] and not w._thread.is_alive()


@pytest.mark.parametrize("kind", ["thread", "process"])
def test_two_updates_in_flight_answer_in_order(kind):
    """The runner submits the next update before it collects the last one's result: both
    answer in order, each exactly once; a third, or a result out of turn, is refused. The
    child process starts the second update at once, the thread once the first is collected
    (its GIL hand-overs stay those of one update at a time)."""
    if kind == "thread":
        w = cw.AdvisorThread(StampAdvisor().update)
    else:
        w = cw.AdvisorProcess(StampAdvisor(), 2, (0.0, np.zeros((2, 2)), 1))
        w.wait_ready()
    try:
        a = w.submit(1.0, np.zeros((2, 2)), 1, None)
        b = w.submit(2.0, np.ones((2, 2)), 2, np.array([3.0, 4.0]), np.array([-1.5, 2.5]))
        with pytest.raises(RuntimeError, match="more than two"):
            w.submit(3.0, np.zeros((2, 2)), 1, None)
        with pytest.raises(RuntimeError, match="out of turn"):
            b.result()
        time.sleep(0.25)   # 20 ms per update: both would be done by now if both ran
        t_collect = time.perf_counter()
        ra, rb = a.result(), b.result()
        c = w.submit(4.0, np.zeros((2, 2)), 3, None)
        rc = c.result()
    finally:
        w.close()
    assert ra[:4] == (1.0, 1, None, 0.0)
    assert rb[:4] == (2.0, 2, [3.0, 4.0], 4.0)
    assert ra[5] is None and rb[5] == [-1.5, 2.5]   # the wind estimate travels too
    assert rc[:2] == (4.0, 3)
    if kind == "process":
        assert rb[4] < t_collect          # went on without waiting for the collection
    else:
        assert rb[4] >= t_collect         # handed over when the first was collected
    assert ra[4] < rb[4] < rc[4]
    assert _no_children()


def test_a_reply_larger_than_its_slot_goes_through_the_pipe_without_a_hang():
    # the child used to write it into the pipe (which holds far less) before raising the
    # flag the simulation waits for before reading: both waited for good
    w = cw.AdvisorProcess(BigReplyAdvisor(), 2, (0.0, np.zeros((2, 2)), 1))
    w.wait_ready()
    got = []
    try:
        tickets = [w.submit(float(i), np.zeros((2, 2)), 1, None) for i in (1, 2)]
        th = threading.Thread(target=lambda: got.extend(t.result() for t in tickets),
                              daemon=True)
        th.start()
        th.join(30.0)
        assert not th.is_alive(), "hung"
    finally:
        w.close()
    assert [g[0] for g in got] == [1.0, 2.0]
    assert all(g[1] == bytes(range(256)) * 8192 for g in got)
    assert _no_children()


def test_the_child_ends_when_the_simulation_is_killed(tmp_path):
    import os
    import subprocess
    import sys

    script = tmp_path / "killed.py"
    script.write_text(
        "import os, signal, numpy as np\n"
        "import cosim.workers as cw\n"
        "class A:\n"
        "    def update(self, t, positions, leader, pilot_velocity=None, wind=None):\n"
        "        return t\n"
        "w = cw.AdvisorProcess(A(), 2, (0.0, np.zeros((2, 2)), 1))\n"
        "w.wait_ready()\n"
        "print(w._proc.pid, cw.start_method(), flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n", encoding="utf-8")
    # (not subprocess.run: a surviving child keeps the output pipe open)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    pid, method = proc.stdout.readline().split()
    proc.wait(timeout=60)
    proc.stdout.close()
    assert method == "fork"   # the case where the child holds the wake pipe's other end

    def alive() -> bool:
        try:
            with open(f"/proc/{pid}/stat", encoding="ascii") as f:
                return f.read().rsplit(")", 1)[1].split()[0] != "Z"
        except FileNotFoundError:
            return False

    t_end = time.monotonic() + 10.0
    while alive() and time.monotonic() < t_end:
        time.sleep(0.05)
    if alive():
        os.kill(int(pid), 9)
        pytest.fail("the advisor's child outlived the killed simulation")


def _fig4(*extra: str):
    return load_scenario("fig4-leader-switch", ["fdm=planar", *extra])


@pytest.mark.parametrize("poll_s", [None, 0.0])
def test_threaded_runs_with_and_without_polls_equal_inline(tmp_path, monkeypatch, poll_s):
    class Slow(FakeAdvisor):   # answers after a while, so results wait for the worker
        def update(self, t, positions, leader, pilot_velocity=None, wind=None):
            time.sleep(1.5e-3 if round(10 * t) % 4 == 0 else 0.0)
            return super().update(t, positions, leader, pilot_velocity)

    monkeypatch.setattr(cosim.advisor, "Advisor", Slow)
    FakeAdvisor.target, FakeAdvisor.t_on = 2, 8.0
    if poll_s is not None:
        monkeypatch.setattr(cw, "_POLL_S", {k: poll_s for k in cw._POLL_S})
    base = ["duration=20", "pilot.advice.reaction_delay_s=1.5"]
    cr.run(_fig4(*base, "advisor.threaded=true"), out_dir=tmp_path / "a", plot=False)
    cr.run(_fig4(*base, "advisor.threaded=false"), out_dir=tmp_path / "b", plot=False)
    for name in ("telemetry.parquet", "advisor.parquet"):
        same, why = tables_identical(pq.read_table(tmp_path / "a" / name),
                                     pq.read_table(tmp_path / "b" / name))
        assert same, f"{name}: {why}"
    assert summary(tmp_path / "a")["leader_changes"] == 1
    assert not _advisor_threads()


class _InterruptAt(Sink):
    """A sink that raises KeyboardInterrupt (as Ctrl-C would) at its first tick at or after
    ``t``."""

    rate_hz = 10.0

    def __init__(self, t: float):
        self.t = t

    def on_tick(self, snap):
        if snap.t >= self.t:
            raise KeyboardInterrupt


def test_ctrl_c_while_an_update_is_in_flight_ends_the_worker(tmp_path, monkeypatch):
    class Slow(FakeAdvisor):
        def update(self, t, positions, leader, pilot_velocity=None, wind=None):
            time.sleep(0.02)
            return super().update(t, positions, leader, pilot_velocity)

    monkeypatch.setattr(cosim.advisor, "Advisor", Slow)
    FakeAdvisor.target, FakeAdvisor.t_on = 2, 100.0
    res = cr.run(_fig4("duration=10"), out_dir=tmp_path, sinks=[_InterruptAt(2.0)],
                 plot=False)
    assert res.status == "interrupted" and res.exit_code == cr.EXIT_INTERRUPTED
    assert summary(tmp_path)["advisor_updates"] >= 15
    assert not _advisor_threads()


# -- the advisor in a child process (advisor.threaded = "process") --------------------------


def _no_children() -> bool:
    import multiprocessing

    return not multiprocessing.active_children()


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_process_worker_runs_equal_inline(tmp_path, monkeypatch, method):
    # a spawned child imports a fresh runner_helpers: its FakeAdvisor has the class defaults
    monkeypatch.setattr(cw, "start_method", lambda: method)
    monkeypatch.setattr(cosim.advisor, "Advisor", SlowAdvisor)
    monkeypatch.setattr(FakeAdvisor, "target", 2)
    monkeypatch.setattr(FakeAdvisor, "t_on", 10.0)
    base = ["duration=20", "pilot.advice.reaction_delay_s=1.5"]
    res = cr.run(_fig4(*base, 'advisor.threaded="process"'), out_dir=tmp_path / "a",
                 plot=False)
    cr.run(_fig4(*base, "advisor.threaded=false"), out_dir=tmp_path / "b", plot=False)
    for name in ("telemetry.parquet", "advisor.parquet"):
        same, why = tables_identical(pq.read_table(tmp_path / "a" / name),
                                     pq.read_table(tmp_path / "b" / name))
        assert same, f"{name}: {why}"
    s = summary(tmp_path / "a")
    assert res.success and s["leader_changes"] == 1 and s["advisor_updates"] == 200
    assert s["wall_breakdown_s"]["advisor_start_s"] > 0.0
    assert _no_children()


def test_the_child_is_forked_only_from_a_single_threaded_process():
    assert cw.start_method() == ("fork" if threading.active_count() == 1 else "spawn")
    ready, stop = threading.Event(), threading.Event()
    th = threading.Thread(target=lambda: (ready.set(), stop.wait()))
    th.start()
    try:
        ready.wait()
        assert cw.start_method() == "spawn"
    finally:
        stop.set()
        th.join()


@pytest.mark.slow
def test_process_worker_with_the_real_advisor_equals_inline(tmp_path):
    base = ["duration=45", "pilot.advice.reaction_delay_s=1.5"]
    cr.run(_fig4(*base, "advisor.threaded=process"), out_dir=tmp_path / "a", plot=False)
    cr.run(_fig4(*base, "advisor.threaded=false"), out_dir=tmp_path / "b", plot=False)
    for name, drop in (("telemetry.parquet", []), ("advisor.parquet", ["compute_time_s"])):
        a = pq.read_table(tmp_path / "a" / name).drop_columns(drop)
        b = pq.read_table(tmp_path / "b" / name).drop_columns(drop)
        same, why = tables_identical(a, b)
        assert same, f"{name}: {why}"
    assert summary(tmp_path / "a")["suggestions_accepted"] >= 1


def test_process_worker_failing_update_is_logged_and_the_flight_goes_on(tmp_path,
                                                                         monkeypatch):
    monkeypatch.setattr(cosim.advisor, "Advisor", FlakyAdvisor)
    res = cr.run(_fig4("duration=10", "advisor.threaded=process"), out_dir=tmp_path)
    assert res.status == "degraded" and res.exit_code == 1
    s = summary(tmp_path)
    assert s["advisor_errors"] == 3 and "non-finite" in s["advisor_first_error"]
    assert s["advice_missing_s"] == pytest.approx(0.3)
    warn = [e for e in events(tmp_path) if e["kind"] == "warning" and "advisor" in e["message"]]
    # one episode: its start (the first failure, published at 5.1 s) and its end
    assert [round(e["t"], 6) for e in warn] == [5.1, 5.4]
    assert "3 failed updates" in warn[1]["message"]
    assert _no_children()


@pytest.mark.parametrize("advisor", [DyingAdvisor, HangingAdvisor], ids=["dies", "hangs"])
def test_a_lost_advisor_process_falls_back_to_the_simulations_thread(tmp_path, monkeypatch,
                                                                      advisor):
    # the child exits, or stops (SIGSTOP), at its update on the state at 3.0 s: that update
    # and the one already handed over fail; from the next on the advisor runs inline (a
    # fresh one: phase 1 again), the run says so and does not call itself a success
    import cosim.runner.loop as loop

    monkeypatch.setattr(loop, "ADVISOR_DEADLINE_S", {False: 3.0, True: 3.0})
    monkeypatch.setattr(cosim.advisor, "Advisor", advisor)
    res = cr.run(_fig4("duration=6", "advisor.threaded=process"), out_dir=tmp_path)
    assert res.status == "degraded" and res.exit_code == 1
    assert "lost at 3 s" in res.message
    s = summary(tmp_path)
    assert s["advisor_updates"] == 60 - 2 and s["advisor_errors"] == 2
    assert "advisor process gone" in s["advisor_first_error"]
    warn = [e for e in events(tmp_path) if e["kind"] == "warning" and "advisor" in e["message"]]
    assert [round(e["t"], 6) for e in warn] == [3.1, 3.3]
    assert _no_children()


def test_a_child_compiling_past_its_deadline_is_waited_for(tmp_path, monkeypatch):
    # a kernel compiled mid-flight (a fresh cache, a busy machine) is slow, not hung: the
    # deadline (1 s here) waits for the compile (4 s), and the run completes with every update
    import cosim.runner.loop as loop

    monkeypatch.setattr(loop, "ADVISOR_DEADLINE_S", {False: 1.0, True: 1.0})
    monkeypatch.setattr(cosim.advisor, "Advisor", CompilingAdvisor)
    res = cr.run(_fig4("duration=6", "advisor.threaded=process"), out_dir=tmp_path)
    assert res.status == "completed" and res.exit_code == 0, res.message
    s = summary(tmp_path)
    assert s["advisor_updates"] == 60 and s["advisor_errors"] == 0
    assert _no_children()


def test_process_worker_needs_a_picklable_advisor(monkeypatch):
    sim = cr.build(_fig4("duration=2", "advisor.threaded=process"))
    sim.advisor.unpicklable = lambda: None
    with pytest.raises(ValueError, match="picklable"):
        sim.run()
    assert _no_children()


def test_ctrl_c_while_a_process_update_is_in_flight(tmp_path, monkeypatch):
    monkeypatch.setattr(cosim.advisor, "Advisor", SlowAdvisor)
    monkeypatch.setattr(SlowAdvisor, "slow_from", 0.0)
    res = cr.run(_fig4("duration=10", "advisor.threaded=process"), out_dir=tmp_path,
                 sinks=[_InterruptAt(2.0)], plot=False)
    assert res.status == "interrupted" and res.exit_code == cr.EXIT_INTERRUPTED
    assert summary(tmp_path)["advisor_updates"] >= 15
    assert _no_children()


def test_process_worker_refused_in_a_daemonic_process(monkeypatch):
    # e.g. a pool's worker process: multiprocessing lets it start no children
    import multiprocessing

    sim = cr.build(_fig4("duration=2", "advisor.threaded=process"))
    monkeypatch.setitem(multiprocessing.current_process()._config, "daemon", True)
    with pytest.raises(ValueError, match="cannot start the advisor's process"):
        sim.run()


def test_auto_picks_a_child_process_on_two_cores_else_inline(monkeypatch):
    """advisor.threaded = "auto" (the default): a child process with two or more usable
    cores, inline on one core or where the process may not start children (a pool's worker)."""
    import multiprocessing
    import os

    sc = _fig4("duration=2")
    assert sc.advisor.threaded == "auto"
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert cr.build(sc).worker == "process"
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert cr.build(sc).worker == "inline"
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(multiprocessing.current_process(), "daemon", True, raising=False)
    assert cr.build(sc).worker == "inline"
    monkeypatch.undo()
    for value, worker in (("true", "thread"), ("false", "inline"), ("process", "process")):
        assert cr.build(_fig4("duration=2", f"advisor.threaded={value}")).worker == worker
