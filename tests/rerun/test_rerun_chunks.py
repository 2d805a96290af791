"""A recording's chunks: one per entity, decided by the simulated data alone."""

from __future__ import annotations

import time

import numpy as np
from rerun_fakes import fly, optimization_check, read_chunks, rerun_rrd, run_info

import cosim.sinks.rerun as rerun_sink
from cosim.sinks.rerun import RerunSink

DURATION = 60.0


def _record(path, run, pause_every: int = 0) -> dict:
    """Fly the synthetic script into ``path``; ``pause_every`` > 0 sleeps 20 ms every that many
    ticks, so the wall-clock pacing differs while the simulated data does not."""
    sink = RerunSink(path)
    if pause_every:
        tick, count = sink.on_tick, [0]

        def slow_tick(snapshot):
            count[0] += 1
            if count[0] % pause_every == 0:
                time.sleep(0.02)
            tick(snapshot)

        sink.on_tick = slow_tick
    sent = fly(sink, run)
    sink.close({"status": "completed"})
    assert sink.close_error is None
    return sent


def test_one_chunk_per_entity_and_no_warning(tmp_path):
    path = tmp_path / "r.rrd"
    _record(path, run_info(tmp_path, DURATION))
    low, eff, out = optimization_check(path)
    assert eff == low, out[-2000:]
    assert "unoptimized" not in out
    temporal = {}
    for entity, chunks in read_chunks(path).items():
        n = sum(not static for static, _ in chunks)
        if n:
            temporal[entity] = n
    assert temporal and set(temporal.values()) == {1}, temporal
    for entity in ("/events", "/world/uav/2/body", "/plots/cost/L", "/world/trails/1"):
        assert entity in temporal, entity


def test_same_flight_at_another_pace_writes_an_equal_recording(tmp_path):
    run = run_info(tmp_path, DURATION)
    _record(tmp_path / "a.rrd", run)
    _record(tmp_path / "b.rrd", run, pause_every=25)
    res = rerun_rrd("compare", tmp_path / "a.rrd", tmp_path / "b.rrd")
    assert res.returncode == 0, res.stderr[-3000:]


def test_large_entities_split_at_chunk_bytes(tmp_path, monkeypatch):
    # Rows are converted every _FLUSH_S of simulated time; an entity's pending chunk is sent
    # when a conversion takes it past _CHUNK_BYTES.
    monkeypatch.setattr(rerun_sink, "_FLUSH_S", 5.0)
    monkeypatch.setattr(rerun_sink, "_CHUNK_BYTES", 20_000)
    run = run_info(tmp_path, DURATION)
    sent = _record(tmp_path / "a.rrd", run)
    chunks = read_chunks(tmp_path / "a.rrd")
    trails = [d for static, d in chunks["/world/trails/1"] if not static]
    assert len(trails) > 2, len(trails)
    # Split in time order, nothing lost: the chunks' times run through every trail row.
    t = np.concatenate([[x.total_seconds() for x in d["sim_time"]] for d in trails])
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(t, np.arange(0.0, DURATION + 1e-9, 1.0 / rerun_sink._TRAIL_HZ),
                               atol=1e-6)
    cost = [d for static, d in chunks["/plots/cost/L"] if not static]
    tc = np.concatenate([[x.total_seconds() for x in d["sim_time"]] for d in cost])
    np.testing.assert_allclose(tc, sent["ticks"], atol=1e-6)
    # The split depends on the data only: a second recording of the same flight is equal.
    _record(tmp_path / "b.rrd", run, pause_every=25)
    res = rerun_rrd("compare", tmp_path / "a.rrd", tmp_path / "b.rrd")
    assert res.returncode == 0, res.stderr[-3000:]
