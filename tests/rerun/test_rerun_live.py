"""Live streaming: --connect sends the same recording to a running Rerun server."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rerun_fakes import fly, read_chunks, run_info

from cosim.sinks.rerun import RerunSink

pytestmark = [pytest.mark.slow,
              pytest.mark.filterwarnings("ignore:RRD file has no footer")]  # the server's file


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_streams_to_a_running_server(tmp_path):
    port = _free_port()
    saved = tmp_path / "received.rrd"
    exe = Path(sys.executable).with_name("rerun")
    # `rerun --save FILE` listens for SDK connections and writes what arrives to FILE.
    server = subprocess.Popen([str(exe), "--save", str(saved), "--port", str(port)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        sink = RerunSink(tmp_path / "local.rrd",
                         connect_url=f"rerun+http://127.0.0.1:{port}/proxy")
        sent = fly(sink, run_info(tmp_path, 5.0))
        sink.close({"status": "completed"})
        assert sink.close_error is None
        time.sleep(1.0)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
    local, remote = read_chunks(tmp_path / "local.rrd"), read_chunks(saved)
    for entity in ("/plots/cost/L", "/world/uav/1", "/events"):
        assert entity in remote, entity
    n_local = sum(len(d["sim_time"]) for st, d in local["/plots/cost/L"] if not st)
    n_remote = sum(len(d["sim_time"]) for st, d in remote["/plots/cost/L"] if not st)
    assert n_local == n_remote == len(sent["ticks"])
