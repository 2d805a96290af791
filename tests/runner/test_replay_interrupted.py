"""`cosim replay` of a run interrupted anywhere in a tick: identical up to where it stopped.

The interrupt is raised at a chosen tick from inside the run (a sink's output, the physics
step, the guidance tick), not by a signal at a wall-clock time, so every case is the same on
any machine.
"""

from __future__ import annotations

import signal

import pytest
from runner_helpers import cli, summary, telemetry

from cosim.exitcodes import EXIT_TERMINATED
from cosim.interrupts import Interrupted
from cosim.runner import build
from cosim.scenario import load_scenario
from cosim.sinks import Sink


class _InterruptOnOutput(Sink):
    """SIGTERM's interrupt while the outputs of the tick at ``at`` are written."""

    rate_hz = 10.0

    def __init__(self, at):
        self.at = at

    def on_tick(self, snap):
        if snap.t >= self.at:
            raise Interrupted(signal.SIGTERM)


def _interrupt_in(sim, method, at):
    """The truth's ``method`` ("tick": guidance, before the outputs; "step_fdm": physics,
    after them) raises SIGTERM's interrupt from the tick at ``at`` on."""
    orig = getattr(sim.truth, method)

    def interrupted(*args, **kwargs):
        if sim._t >= at:
            raise Interrupted(signal.SIGTERM)
        return orig(*args, **kwargs)

    setattr(sim.truth, method, interrupted)


def _interrupted_run(out, fdm, where, at):
    sc = load_scenario("fig4-leader-switch", ["duration=8", f"fdm={fdm}",
                                              "advisor.threaded=false"])
    sinks = [_InterruptOnOutput(at)] if where == "outputs" else []
    sim = build(sc, out_dir=out, sinks=sinks, plot=False)
    if where != "outputs":
        _interrupt_in(sim, {"guidance": "tick", "physics": "step_fdm"}[where], at)
    res = sim.run()
    assert res.status == "interrupted" and res.exit_code == EXIT_TERMINATED
    assert summary(out)["duration_flown_s"] == at
    return telemetry(out)


@pytest.mark.parametrize("fdm", ["jsbsim", "planar"])
@pytest.mark.parametrize("where, at", [("outputs", 3.0), ("physics", 3.0), ("guidance", 3.0),
                                       ("physics", 3.05)])
def test_replay_of_a_run_interrupted_in_a_tick_is_identical(tmp_path, capsys, fdm, where, at):
    # 3.0 s is an output tick (10 Hz), 3.05 s a guidance tick between two (20 Hz)
    run = tmp_path / "run"
    tel = _interrupted_run(run, fdm, where, at)
    # the outputs of the interrupt's tick are in the table once they were written
    assert max(tel["t_s"]) == (3.0 if where != "guidance" else 2.9)
    code, stdout, err = cli(capsys, "replay", run, "--out", tmp_path / "rep", "--no-rrd",
                            "--no-png")
    assert code == 0, err
    assert f"interrupted at t = {at:g} s" in err
    assert "telemetry identical" in stdout and "DIFFERS" not in err
    rep = summary(tmp_path / "rep")
    assert rep["status"] == "completed" and rep["duration_flown_s"] == at
    assert rep["duration_planned_s"] == 8.0   # the scenario as recorded, stopped at the tick


def test_stop_at_ends_after_that_ticks_outputs(tmp_path):
    sc = load_scenario("fig4-leader-switch", ["duration=4", "fdm=planar",
                                              "advisor.enabled=false"])
    res = build(sc, out_dir=tmp_path, plot=False, stop_at_s=2.5).run()
    assert res.status == "completed" and "flew 2.5 s of 4 s" in res.message
    assert max(telemetry(tmp_path)["t_s"]) == 2.5 and summary(tmp_path)["duration_flown_s"] == 2.5


@pytest.mark.parametrize("stop", [2.51, 4.5, -1.0, float("nan"), "soon"])
def test_stop_at_off_the_guidance_ticks_is_refused(stop):
    sc = load_scenario("fig4-leader-switch", ["duration=4", "fdm=planar",
                                              "advisor.enabled=false"])
    with pytest.raises(ValueError, match="stop_at_s"):
        build(sc, stop_at_s=stop)
