"""What `cosim run` tells the terminal: the progress line's ETA and its last step, where MAVLink
and the viewer are, each kind of warning once, a viewer that cannot open; `cosim view --web`
on loopback unless asked."""

from __future__ import annotations

import math

import pytest
from runner_helpers import FakeAdvisor, cli, events

import cosim.advisor
import cosim.cli as cc
from cosim.runner import Progress, build
from cosim.scenario import load_scenario
from cosim.sinks import Event

QUICK = ["fig4-leader-switch", "--fdm", "planar", "--duration", "3", "--no-rrd", "--no-png"]


def _pr(t=30.0, duration=90.0, rf=2.0, stage="flying"):
    return Progress(t=t, duration=duration, realtime_factor=rf, leader=2, pilot_flown=True,
                    suggestion="switch to 3 in 4.1 s", stage=stage)


def test_the_progress_line_has_an_eta_at_the_pace_so_far():
    text = cc._progress_text(_pr())
    assert "x  2.0 real time" in text and "ETA 00:30" in text   # 60 s left at x2
    assert "leader 2 (pilot)" in text and text.endswith("switch to 3 in 4.1 s")
    assert cc._eta(_pr(t=0.0, duration=7300.0, rf=1.0)) == "2:01:40"
    assert cc._eta(_pr(t=95.0)) == "00:00"                      # past the end: nothing left
    for rf in (math.inf, 0.0, math.nan):                        # the pace is not known yet
        assert cc._eta(_pr(rf=rf)) == "--:--"


def test_the_last_progress_step_is_writing_the_outputs(tmp_path):
    seen = []
    sc = load_scenario("fig4-leader-switch", ["duration=2", "fdm=planar",
                                              "advisor.enabled=false"])
    build(sc, out_dir=tmp_path, plot=False, progress=seen.append).run()
    assert [p.stage for p in seen].count("writing outputs") == 1
    assert seen[-1].stage == "writing outputs" and seen[-2].stage == "flying"
    assert seen[-1].t == 2.0
    assert cc._progress_text(seen[-1]) == "writing outputs..."


def test_each_kind_of_warning_shows_once():
    lines = []
    w = cc._TerminalWarnings(10.0, lines.append)
    for t in (1.0, 2.0, 3.0):
        w.on_event(Event(t, "warning", f"advisor update failed at {t}", data={"topic": "advisor"}))
        w.on_event(Event(t, "warning", "cannot keep up", data={"topic": "realtime"}))
        w.on_event(Event(t, "pilot", "a command"))               # not a warning: not shown
    w.on_event(Event(4.0, "warning", "something new"))           # no topic: its message is one
    assert len(lines) == 3
    assert lines[0].startswith("cosim: warning: t = 1.0 s: advisor update failed at 1.0")
    assert "events.jsonl" in lines[0]
    assert "cannot keep up" in lines[1] and "something new" in lines[2]


def test_a_run_shows_its_warnings_once_each(capsys, tmp_path, monkeypatch):
    class Flaky(FakeAdvisor):   # two episodes of failed updates
        def update(self, t, positions, leader, pilot_velocity=None, wind=None):
            if 1.0 <= t < 1.25 or 2.0 <= t < 2.25:
                raise ValueError("non-finite state during integration")
            return super().update(t, positions, leader, pilot_velocity)

    monkeypatch.setattr(cosim.advisor, "Advisor", Flaky)
    FakeAdvisor.target, FakeAdvisor.t_on = 2, 100.0
    out = tmp_path / "r"
    # fig4's pilot actions are at 30 s and later: every one is after this 3 s run's end
    code, _, err = cli(capsys, "run", *QUICK, "--set", "advisor.threaded=false", "--out", out)
    assert code == 1, err    # degraded
    warnings = [ln for ln in err.splitlines() if ln.startswith("cosim: warning:")]
    assert len(warnings) == 2, err
    assert "never happen" in warnings[0] and "pilot.actions.0" in warnings[0]
    assert "advisor update on the state at 1 s failed" in warnings[1]
    logged = [e for e in events(out) if e["kind"] == "warning"]
    assert [e["data"]["topic"] for e in logged] == ["pilot_actions"] + ["advisor"] * 4
    quiet = tmp_path / "q"
    code, _, err = cli(capsys, "run", *QUICK, "--set", "advisor.threaded=false", "--out", quiet,
                       "-q")
    assert "cosim: warning" not in err


def test_one_line_says_where_mavlink_goes_and_where_the_viewer_is(tmp_path):
    def where(*argv):
        return cc._where_line(cc.build_parser().parse_args(["run", *argv]), tmp_path)

    line = where("--mavlink=udpout:127.0.0.1:14550", "--mavlink=udpin:0.0.0.0:14560",
                 "--connect", "rerun+http://127.0.0.1:9876/proxy")
    assert line.count("\n") == 0 and line.startswith("cosim: ")
    assert "MAVLink udpout:127.0.0.1:14550 (sends to a ground station listening at " \
           "127.0.0.1:14550)" in line
    assert "MAVLink udpin:0.0.0.0:14560 (listens at 0.0.0.0:14560" in line
    assert "streaming to rerun+http://127.0.0.1:9876/proxy" in line
    assert f"recording -> {tmp_path / 'recording.rrd'}" in line
    assert "web viewer" in where("--serve", "--no-rrd") and "recording" not in where(
        "--serve", "--no-rrd")
    assert where() == "" and where("--rrd", "x.rrd") == ""    # nothing live: no line


def test_the_where_line_is_printed_before_the_flight(capsys, tmp_path):
    code, _, err = cli(capsys, "run", *QUICK, "--set", "advisor.enabled=false", "--mavlink",
                       "udpout:127.0.0.1:1", "--out", tmp_path / "r")
    assert code == 0, err
    assert "cosim: MAVLink udpout:127.0.0.1:1 (sends to" in err


def test_spawn_without_a_display_is_one_line_before_anything_flies(capsys, tmp_path,
                                                                   monkeypatch):
    monkeypatch.setattr(cc.sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "r"
    code, _, err = cli(capsys, "run", *QUICK, "--spawn", "--out", out)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert "--spawn: no display" in err and "--serve" in err
    assert not out.exists()


@pytest.mark.parametrize("extra, host", [([], "127.0.0.1"), (["--host", "0.0.0.0"], "0.0.0.0")])
def test_view_web_listens_on_loopback_unless_asked(capsys, tmp_path, monkeypatch, extra, host):
    import cosim.sinks.rerun as cr

    calls = []
    monkeypatch.setattr(cr.subprocess, "call", lambda cmd: calls.append(cmd) or 0)
    (tmp_path / "recording.rrd").write_bytes(b"")
    code, _, err = cli(capsys, "view", tmp_path, "--web", *extra)
    assert code == 0, err
    (cmd,) = calls
    assert "--web-viewer" in cmd and cmd[cmd.index("--bind") + 1] == host
    calls.clear()
    cli(capsys, "view", tmp_path)                     # the native viewer serves nothing
    assert "--bind" not in calls[0]
