"""The `cosim` command: subcommands, help, exit codes, the run folder, optional sinks."""

from __future__ import annotations

import json
import sys
import tomllib

import pyarrow.parquet as pq
import pytest
from runner_helpers import cli, summary

from cosim.cli import build_parser
from cosim.scenario import builtin_scenarios


def test_no_command_prints_help_and_exits_2(capsys):
    code, _, err = cli(capsys)
    assert code == 2 and "usage: cosim" in err


def test_output_to_a_closed_pipe_ends_quietly():
    """`cosim list | head -1`: the reader goes away; no traceback, SIGPIPE's exit status."""
    import os
    import subprocess

    r, w = os.pipe()
    os.close(r)   # every write to w now fails (EPIPE)
    try:
        proc = subprocess.run([sys.executable, "-c",
                               "import sys; from cosim.cli import main; sys.exit(main(['list']))"],
                              stdout=w, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(w)
    assert proc.returncode == 141 and proc.stderr == ""


@pytest.mark.parametrize("cmd", ["run", "list", "show", "validate", "replay", "view", "report",
                                 "sweep"])
def test_help_everywhere(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([cmd, "--help"])
    assert exc.value.code == 0
    assert f"cosim {cmd}" in capsys.readouterr().out


def test_list_names_scenarios_paths_and_aircraft(capsys):
    code, out, _ = cli(capsys, "list")
    assert code == 0
    for name in builtin_scenarios():
        assert name in out
    assert "survey" in out and "aerosonde" in out and "racetrack" in out


def test_show_prints_a_loadable_scenario(capsys, tmp_path):
    code, out, _ = cli(capsys, "show", "fig4-leader-switch")
    assert code == 0
    assert tomllib.loads(out)["name"] == "fig4-leader-switch"
    code, _, err = cli(capsys, "show", "nope")
    assert code == 2 and "nope" in err and "survey" in err


def test_validate_ok_and_overrides(capsys):
    code, out, _ = cli(capsys, "validate", "survey")
    assert code == 0 and out.startswith("OK: survey: 3 UAVs")
    code, _, err = cli(capsys, "validate", "survey", "--set", "rates.guidance_hz=7")
    assert code == 2 and "rates.guidance_hz" in err


def test_report_on_broken_tables_is_one_line_exit_2(capsys, tmp_path):
    (tmp_path / "garbage").mkdir()
    (tmp_path / "garbage" / "telemetry.parquet").write_text("not parquet")
    code, _, err = cli(capsys, "report", tmp_path / "garbage")
    assert code == 2 and "telemetry.parquet" in err and len(err.strip().splitlines()) == 1
    import pyarrow as pa

    (tmp_path / "empty").mkdir()
    pq.write_table(pa.table({"t_s": pa.array([], pa.float64()), "id": pa.array([], pa.int32())}),
                   tmp_path / "empty" / "telemetry.parquet")
    code, _, err = cli(capsys, "report", tmp_path / "empty")
    assert code == 2 and "not a cosim telemetry table" in err and "role" in err
    assert len(err.strip().splitlines()) == 1


def test_unknown_scenario_exit_2(capsys, tmp_path):
    code, _, err = cli(capsys, "run", "no-such-scenario", "--out", tmp_path / "x")
    assert code == 2 and "no-such-scenario" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_run_writes_a_complete_folder(capsys, tmp_path):
    out = tmp_path / "run"
    code, stdout, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar",
                            "--set", "duration=35", "--set", "advisor.enabled=false",
                            "--out", out, "--no-rrd")
    assert code == 0, err
    assert "completed" in stdout and str(out) in stdout
    for f in ("telemetry.parquet", "advisor.parquet", "events.jsonl", "pilot_commands.jsonl",
              "scenario.toml", "summary.json", "summary.png"):
        assert (out / f).is_file(), f
    s = summary(out)
    for key in ("status", "duration_flown_s", "cost_integral_m2s", "spacing_error_mean_m",
                "spacing_error_max_m", "suggestions", "suggestions_accepted",
                "acceptance_delay_s", "leader_changes", "realtime_factor",
                "advisor_compute_s", "wall_breakdown_s"):
        assert key in s, key
    assert s["status"] == "completed" and s["leader_changes"] == 1 and s["fdm"] == "planar"
    tel = pq.read_table(out / "telemetry.parquet")
    for col in ("t_s", "id", "role", "east_m", "north_m", "up_m", "lat_deg", "lon_deg", "alt_m",
                "groundspeed_mps", "airspeed_mps", "heading_rad", "roll_rad", "pitch_rad",
                "cmd_heading_rad", "cmd_airspeed_mps", "cmd_altitude_m"):
        assert col in tel.column_names, col
    assert set(tel.column("role").to_pylist()) == {"leader", "follower"}
    # the summary's cost integral agrees with L(t) in the telemetry (trapezoid at 10 Hz vs
    # the runner's 20 Hz integral)
    import numpy as np
    import pyarrow.compute as pc

    t1 = tel.filter(pc.equal(tel["id"], 1))
    integral = np.trapezoid(t1.column("cost_m2").to_numpy(), t1.column("t_s").to_numpy())
    assert abs(integral - s["cost_integral_m2s"]) <= 0.01 * s["cost_integral_m2s"]
    # the same folder again is refused (it holds a run)
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar", "--out", out,
                       "--no-rrd")
    assert code == 2 and "holds a previous run's files" in err


def test_default_folder_is_runs_name_timestamp(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar", "--set",
                       "duration=2", "--set", "advisor.enabled=false", "--no-rrd", "--no-png",
                       "-q")
    assert code == 0, err
    runs = list((tmp_path / "runs").iterdir())
    assert len(runs) == 1 and runs[0].name.startswith("fig4-leader-switch-")
    assert json.loads((runs[0] / "summary.json").read_text())["status"] == "completed"


@pytest.mark.parametrize("flags, module", [
    (["--mavlink"], "cosim.sinks.mavlink"),
    (["--mavlink", "udpout:127.0.0.1:14551", "--gcs-sysid", "200"], "cosim.sinks.mavlink"),
    (["--rrd", "x.rrd"], "cosim.sinks.rerun"),
    (["--spawn"], "cosim.sinks.rerun"),
])
def test_missing_sink_module_fails_cleanly(flags, module, capsys, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, module, None)     # import raises ImportError
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar",
                       "--out", tmp_path / "r", *flags)
    assert code == 2 and "not available" in err and "Traceback" not in err
    assert not (tmp_path / "r" / "summary.json").exists()


def test_recording_by_default_is_skipped_with_a_note_when_rerun_is_missing(
        capsys, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "cosim.sinks.rerun", None)
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar", "--set",
                       "duration=2", "--set", "advisor.enabled=false", "--out", tmp_path / "r",
                       "--no-png")
    assert code == 0 and "no Rerun recording" in err


def test_contradicting_and_orphan_flags(capsys, tmp_path):
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar", "--out",
                       tmp_path / "a", "--rrd", tmp_path / "a.rrd", "--no-rrd")
    assert code == 2 and "contradict" in err
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar", "--out",
                       tmp_path / "b", "--no-rrd", "--gcs-sysid", "7")
    assert code == 2 and "need --mavlink" in err


def test_replay_of_something_that_is_not_a_run(capsys, tmp_path):
    code, _, err = cli(capsys, "replay", tmp_path)
    assert code == 2 and "not a cosim run folder" in err


def test_a_sink_that_cannot_start_is_bad_input(capsys, tmp_path, monkeypatch):
    import cosim.sinks.tables as tables

    class Broken:
        rate_hz = 10.0

        def __init__(self, *a, **k):
            pass

        def start(self, run, q):
            raise OSError("address already in use")

    monkeypatch.setattr("cosim.cli._sinks", lambda *a, **k: ([Broken()], []))
    started = []
    real_start = tables.TablesSink.start
    monkeypatch.setattr(tables.TablesSink, "start",
                        lambda self, r, q: started.append(1) or real_start(self, r, q))
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar", "--out",
                       tmp_path / "r")
    assert code == 2 and "Broken could not start: address already in use" in err
    assert not started and not (tmp_path / "r" / "summary.json").exists()


# -- the command line itself -------------------------------------------------------------------

def test_mavlink_without_a_url_keeps_the_scenario(capsys, tmp_path):
    from cosim.cli import DEFAULT_MAVLINK_URL, _mavlink_url_attached

    def parsed(*argv):
        return build_parser().parse_args(_mavlink_url_attached(list(argv)))

    a = parsed("run", "--mavlink", "fig4-leader-switch")
    assert a.scenario == "fig4-leader-switch" and a.mavlink == [DEFAULT_MAVLINK_URL]
    a = parsed("run", "--mavlink", "udpin:0.0.0.0:14551", "--mavlink", "fig4-leader-switch")
    assert a.scenario == "fig4-leader-switch"
    assert a.mavlink == ["udpin:0.0.0.0:14551", DEFAULT_MAVLINK_URL]
    a = parsed("run", "--mavlink=udpout:127.0.0.1:14552", "survey")
    assert a.scenario == "survey" and a.mavlink == ["udpout:127.0.0.1:14552"]
    a = parsed("run", "--mavlink")
    assert a.scenario == "survey" and a.mavlink == [DEFAULT_MAVLINK_URL]
    # and a real run flies the scenario named after the flag
    out = tmp_path / "r"
    code, _, err = cli(capsys, "run", "--mavlink", "udpout:127.0.0.1:14553", "--mavlink",
                       "fig4-leader-switch", "--fdm", "planar", "--duration", "1",
                       "--set", "advisor.enabled=false", "--out", out, "--no-rrd", "--no-png",
                       "-q")
    assert code == 0, err
    assert tomllib.loads((out / "scenario.toml").read_text())["name"] == "fig4-leader-switch"


@pytest.mark.parametrize("argv, prog", [(["run", "survey", "--bogus"], "cosim run"),
                                        (["replay", "x", "--nope", "1"], "cosim replay"),
                                        (["sweep", "--runs"], "cosim sweep"),
                                        (["validate"], "cosim validate")])
def test_a_subcommands_error_prints_its_usage(capsys, argv, prog):
    with pytest.raises(SystemExit) as exc:
        cli(capsys, *argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: {prog} ") and f"{prog}: error: " in err


def test_the_epilog_lists_every_exit_code(capsys):
    import cosim.exitcodes as ec

    codes = [v for k, v in vars(ec).items() if k.startswith("EXIT_")]
    assert {0, 1, 2, 129, 130, 141, 143} <= set(codes)
    for cmd in ([], ["run"], ["replay"], ["sweep"]):
        with pytest.raises(SystemExit):
            build_parser().parse_args([*cmd, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        for code in codes:
            assert f"{code} " in text.partition("Exit codes:")[2], (cmd, code)


def test_duration_and_seed_shortcuts(capsys, tmp_path):
    out = tmp_path / "r"
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar", "--duration",
                       "1.5", "--seed", "7", "--set", "advisor.enabled=false", "--out", out,
                       "--no-rrd", "--no-png", "-q")
    assert code == 0, err
    s = summary(out)
    assert s["duration_flown_s"] == 1.5 and s["seed"] == 7
    # the shortcut wins over a --set of the same key, and is validated like one
    code, stdout, _ = cli(capsys, "validate", "fig4-leader-switch", "--set", "duration=9",
                          "--duration", "4")
    assert code == 0 and ", 4 s," in stdout
    code, _, err = cli(capsys, "validate", "fig4-leader-switch", "--duration", "-1")
    assert code == 2 and "duration" in err and err.count("\n") == 1


@pytest.mark.parametrize("damage", ["missing", "truncated", "garbage", "empty"])
def test_replay_with_nothing_to_compare_stops_before_flying(capsys, tmp_path, damage):
    run = tmp_path / "r"
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--fdm", "planar", "--duration",
                       "2", "--set", "advisor.enabled=false", "--out", run, "--no-rrd",
                       "--no-png", "-q")
    assert code == 0, err
    tel = run / "telemetry.parquet"
    if damage == "missing":
        tel.unlink()
    elif damage == "truncated":
        data = tel.read_bytes()
        tel.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        tel.write_bytes(b"not parquet at all")
    else:     # as a run interrupted before its first output tick leaves it
        import pyarrow.parquet as pq

        pq.write_table(pq.read_table(tel).slice(0, 0), tel)
    code, _, err = cli(capsys, "replay", run, "--no-rrd", "--no-png")
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert {"missing": "no telemetry.parquet to compare", "empty": "no rows to compare"}.get(
        damage, "unreadable") in err
    assert not any(p.name.startswith("replay-") for p in run.iterdir())   # nothing flown


def test_the_terminal_says_when_kernels_are_loading(monkeypatch, capsys):
    import cosim.cli as cc
    from cosim.runner import Progress

    monkeypatch.setattr(cc, "_COMPILE_NOTICE_S", 0.0)
    with cc._ProgressBar(True, 10.0) as bar:
        bar._notice.join(30.0)            # not flying yet: the notice is due at once
    assert "first run after an install compiles them" in capsys.readouterr().err
    monkeypatch.setattr(cc, "_COMPILE_NOTICE_S", 60.0)
    with cc._ProgressBar(True, 10.0) as bar:
        bar(Progress(t=0.0, duration=10.0, realtime_factor=1.0, leader=1, pilot_flown=False,
                     suggestion=""))      # the first tick: loaded, nothing to say
        bar._notice.join(30.0)
    assert capsys.readouterr().err == ""
    assert cc._ProgressBar(False, 10.0)._notice is None   # --quiet says nothing
