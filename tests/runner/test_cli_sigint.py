"""A real Ctrl-C (SIGINT) to a running `cosim run`: exit 130, a complete, readable folder."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq

from cosim.cli import main


def _wait_until_flying(out):
    """Until the run's first event is written, then 1.5 s more (realtime: still flying)."""
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        ev = out / "events.jsonl"
        if ev.is_file() and ev.read_text().count("\n") >= 1:
            break
        time.sleep(0.1)
    time.sleep(1.5)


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
        _, err = proc.communicate(timeout=60)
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


def test_sigint_to_the_process_group_with_the_advisor_in_a_process(tmp_path):
    # A terminal's Ctrl-C goes to every process of the group: the advisor's child ignores
    # it (no traceback from it), the run ends "interrupted" and the child with it.
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cosim", "run", "fig4-leader-switch", "--fdm", "planar",
         "--realtime", "--set", "advisor.threaded=process", "--out", str(out), "--no-rrd",
         "--no-png", "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, start_new_session=True)
    try:
        _wait_until_flying(out)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err.decode()
    assert "Traceback" not in err.decode()
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["advisor_updates"] >= 5
    assert s["advisor_errors"] == 0
    # no process of the group is left
    time.sleep(0.5)
    try:
        os.killpg(proc.pid, 0)
        alive = True
    except ProcessLookupError:
        alive = False
    assert not alive
