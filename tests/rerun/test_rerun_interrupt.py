"""Ctrl-C in the middle of a flight still leaves a recording that verifies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from rerun_fakes import read_chunks, rrd_verify

HERE = Path(__file__).parent

CHILD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {here!r})
    from rerun_fakes import fly, run_info
    from cosim.sinks.rerun import RerunSink

    class Slow(RerunSink):
        # Paced like a real-time run, so that the interrupt lands mid-flight.
        def on_tick(self, snapshot):
            super().on_tick(snapshot)
            if snapshot.t == 5.0:
                print("flying", flush=True)
            time.sleep(0.002)

    sink = Slow({out!r})
    try:
        fly(sink, run_info(None, 3600.0))
    finally:
        sink.close({{"status": "interrupted"}})
""")


def test_sigint_mid_flight_leaves_verifying_recording(tmp_path):
    out = tmp_path / "recording.rrd"
    env = dict(os.environ, RERUN_TELEMETRY_ENABLED="false")
    proc = subprocess.Popen([sys.executable, "-c", CHILD.format(here=str(HERE), out=str(out))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "flying", proc.stderr.read()
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "KeyboardInterrupt" in err           # it was really interrupted, mid-flight
    res = rrd_verify(out)
    assert res.returncode == 0, res.stderr
    chunks = read_chunks(out)
    texts = [t for static, d in chunks["/events"] if not static for t in d["TextLog:text"]]
    assert texts[-1] in ("run: ended (interrupted)", ["run: ended (interrupted)"])
    # Buffered samples up to the interrupt were flushed by close, not lost.
    times = [t.total_seconds() for static, d in chunks["/plots/cost/L"] if not static
             for t in d["sim_time"]]
    assert max(times) > 5.0
    assert max(times) < 3600.0
    assert len(times) == round(max(times) * 10) + 1

