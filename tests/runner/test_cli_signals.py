"""Real signals to a running `cosim run`: SIGINT (Ctrl-C), SIGTERM and SIGHUP, once or twice,
at varied times; each leaves a complete, readable folder and exits 128 + the signal."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from cosim.cli import main

#: A safety net only: the runs below end within seconds of their signal.
_SAFETY_S = 300.0


def _wait_until_flying(out, extra_s=1.5):
    """Until the run's first event is written, then ``extra_s`` more (realtime: still
    flying)."""
    deadline = time.monotonic() + _SAFETY_S
    while time.monotonic() < deadline:
        ev = out / "events.jsonl"
        if ev.is_file() and ev.read_text().count("\n") >= 1:
            break
        time.sleep(0.1)
    time.sleep(extra_s)


def test_sigint_mid_flight(tmp_path, capsys):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cosim", "run", "survey", "--fdm", "planar", "--realtime",
         "--set", "advisor.enabled=false",
         "--out", str(out), "--no-rrd", "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        _wait_until_flying(out)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=_SAFETY_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err.decode()
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and 0.5 < s["duration_flown_s"] < 60.0
    tel = pq.read_table(out / "telemetry.parquet")
    assert tel.num_rows > 0 and max(tel.column("t_s").to_pylist()) <= s["duration_flown_s"]
    last = json.loads((out / "events.jsonl").read_text().splitlines()[-1])
    assert last["kind"] == "run" and last["data"]["status"] == "interrupted"
    assert (out / "summary.png").is_file()
    # the interrupted run replays up to where it stopped, identically (not to its planned end)
    code = main(["replay", str(out), "--out", str(tmp_path / "replay"), "--no-rrd", "--no-png"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "interrupted at t = " in err
    r = json.loads((tmp_path / "replay" / "summary.json").read_text())
    assert r["status"] == "completed" and r["duration_flown_s"] == s["duration_flown_s"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_a_signal_to_the_process_group_with_the_advisor_in_a_process(tmp_path, sig):
    # A terminal's Ctrl-C (or its hang-up, or systemd's SIGTERM to the whole unit) goes to
    # every process of the group: the advisor's child ignores SIGINT and dies quietly of the
    # others (no traceback from it), the run ends "interrupted" and the child with it.
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cosim", "run", "fig4-leader-switch", "--fdm", "planar",
         "--realtime", "--set", "advisor.threaded=process", "--out", str(out), "--no-rrd",
         "--no-png", "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, start_new_session=True)
    try:
        _wait_until_flying(out)
        os.killpg(proc.pid, sig)
        _, err = proc.communicate(timeout=_SAFETY_S)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 128 + sig, err.decode()
    assert "Traceback" not in err.decode()
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["advisor_updates"] >= 5
    assert s["signal"] == sig.name
    # a child killed by SIGTERM / SIGHUP may leave the update it was computing unanswered,
    # if the simulation was waiting for it when the signal came
    assert s["advisor_errors"] <= (0 if sig == signal.SIGINT else 1)
    # no process of the group is left
    time.sleep(0.5)
    try:
        os.killpg(proc.pid, 0)
        alive = True
    except ProcessLookupError:
        alive = False
    assert not alive


def _rrd_verify(path: Path) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("rerun")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "rerun"]
    return subprocess.run([*cmd, "rrd", "verify", str(path)], capture_output=True, text=True,
                          timeout=_SAFETY_S)


def _fly_and_signal(out, signals, seed):
    """Start a real-time planar run, send ``signals`` at seeded random moments mid-flight
    (the later ones within half a second of the first: while the outputs are written), and
    return (exit code, stderr)."""
    rng = random.Random(seed)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_TELEMETRY_ENABLED": "false"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cosim", "run", "fig4-leader-switch", "--fdm", "planar",
         "--realtime", "--set", "advisor.threaded=false", "--out", str(out), "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        _wait_until_flying(out, extra_s=rng.uniform(0.5, 2.5))
        for i, sig in enumerate(signals):
            if i:
                time.sleep(rng.uniform(0.0, 0.5))
            if proc.poll() is None:
                proc.send_signal(sig)
        _, err = proc.communicate(timeout=_SAFETY_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, err.decode()


def _assert_complete(out, signal_name):
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["signal"] == signal_name
    assert s["exit_code"] == 128 + signal.Signals[signal_name].value
    assert "output_errors" not in s and "sink_errors" not in s
    tel = pq.read_table(out / "telemetry.parquet")
    assert tel.num_rows > 0 and max(tel.column("t_s").to_pylist()) <= s["duration_flown_s"]
    assert pq.read_table(out / "advisor.parquet").num_rows > 0
    assert (out / "summary.png").is_file()
    last = json.loads((out / "events.jsonl").read_text().splitlines()[-1])
    assert last["kind"] == "run" and last["data"]["status"] == "interrupted"
    res = _rrd_verify(out / "recording.rrd")
    assert res.returncode == 0, res.stderr
    return s


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_end_a_run_like_ctrl_c(tmp_path, sig):
    out = tmp_path / "run"
    code, err = _fly_and_signal(out, [sig], seed=int(sig))
    assert code == 128 + sig, err
    assert "Traceback" not in err
    assert f"interrupted ({sig.name})" not in err    # the run's own ending, not main's
    s = _assert_complete(out, sig.name)
    assert f"interrupted by {sig.name} at t = " in s["message"]


@pytest.mark.parametrize("first, second", [(signal.SIGINT, signal.SIGINT),
                                           (signal.SIGTERM, signal.SIGINT),
                                           (signal.SIGINT, signal.SIGHUP)])
def test_a_second_signal_does_not_cut_the_finishing_short(tmp_path, first, second):
    out = tmp_path / "run"
    code, err = _fly_and_signal(out, [first, second], seed=int(first) * 100 + int(second))
    # the first signal ended the run; the second, while its outputs were written, waited
    assert code == 128 + first, err
    assert "Traceback" not in err
    _assert_complete(out, first.name)
