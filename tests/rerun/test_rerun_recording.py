"""A recording written by RerunSink verifies and, read back through Rerun, shows the run."""

from __future__ import annotations

import numpy as np
import pytest
from rerun_fakes import Script, read_chunks, rrd_verify, run_info

from cosim.sinks import ROLE_FOLLOWER, ROLE_LEADER, ROLE_PILOT
from cosim.sinks.rerun import ROLE_COLORS, RerunSink

DURATION = 60.0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from rerun_fakes import fly

    out = tmp_path_factory.mktemp("run")
    sink = RerunSink(out / "recording.rrd")
    sent = fly(sink, run_info(out, DURATION))
    sink.close({"status": "completed"})
    assert sink.close_error is None
    return out / "recording.rrd", sent, read_chunks(out / "recording.rrd")


def _temporal(chunks, entity, column):
    """(times, values) of ``column`` at ``entity`` over all its temporal chunks, time-sorted."""
    ts, vs = [], []
    for static, d in chunks.get(entity, []):
        if static or column not in d:
            continue
        for t, v in zip(d["sim_time"], d[column]):
            ts.append(t.total_seconds() if hasattr(t, "total_seconds") else t * 1e-9)
            vs.append(v)
    order = np.argsort(ts, kind="stable")
    return np.asarray(ts)[order], [vs[i] for i in order]


def test_recording_verifies(recorded):
    path, _, _ = recorded
    res = rrd_verify(path)
    assert res.returncode == 0, res.stderr


def test_entity_paths_and_blueprint(recorded):
    path, _, chunks = recorded
    expected = ["/world", "/world/mission_path", "/world/target", "/world/centroid",
                "/world/areas_of_interest", "/events", "/map/mission_path",
                "/plots/cost/L", "/plots/cost/stay", "/plots/advisor/iterations",
                "/plots/spacing/k", "/world/advice/path_window",
                "/world/advice/ghost/stay", "/world/advice/centroid/stay"]
    for vid in (1, 2, 3):
        expected += [f"/world/uav/{vid}", f"/world/uav/{vid}/body", f"/world/uav/{vid}/suggested",
                     f"/world/trails/{vid}", f"/map/uav/{vid}", f"/map/track/{vid}",
                     f"/plots/airspeed/{vid}", f"/plots/altitude/{vid}", f"/plots/merit/{vid}",
                     f"/plots/time_to_switch/{vid}", f"/world/advice/ghost/switch_to_{vid}"]
    expected += ["/plots/spacing/1-2", "/plots/spacing/1-3", "/plots/spacing/2-3"]
    missing = [e for e in expected if e not in chunks]
    assert not missing, missing
    # Wall-clock compute time is plotted live only: a replay could not reproduce it.
    assert "/plots/advisor/compute_time_ms" not in chunks
    from rerun.chunk import RrdReader

    assert RrdReader(str(path)).blueprints(), "the blueprint is stored with the recording"


def test_timeline_covers_run(recorded):
    _, sent, chunks = recorded
    for entity in ("/world/uav/1", "/plots/cost/L", "/plots/airspeed/3", "/world/target"):
        col = ("Transform3D:translation" if entity.startswith("/world/uav")
               else "Points3D:positions" if entity == "/world/target" else "Scalars:scalars")
        t, _ = _temporal(chunks, entity, col)
        np.testing.assert_allclose(t, sent["ticks"], atol=1e-6)
    assert sent["ticks"][0] == 0.0 and abs(sent["ticks"][-1] - DURATION) < 1e-9


def test_transforms_follow_vehicles(recorded):
    _, _, chunks = recorded
    t, tr = _temporal(chunks, "/world/uav/2", "Transform3D:translation")
    xyz = np.array([v[0] if np.ndim(v) == 2 else v for v in tr], dtype=float).reshape(len(t), 3)
    # Vehicle 2 flies at its altitude layer, on the circle of radius 600 m about the origin.
    np.testing.assert_allclose(xyz[:, 2], 120.0, atol=1e-3)
    np.testing.assert_allclose(np.hypot(xyz[:, 0], xyz[:, 1]), 600.0, rtol=1e-5)


def test_suggested_marks_exactly_at_suggestions(recorded):
    _, sent, chunks = recorded
    for vid in (1, 2, 3):
        t, boxes = _temporal(chunks, f"/world/uav/{vid}/suggested", "Boxes3D:half_sizes")
        t_mark = [tt for tt, b in zip(t, boxes) if len(b) == 1]
        want = [t for t, best in sent["suggestions"] if best == vid]
        np.testing.assert_allclose(t_mark, want, atol=1e-6)
        # Each run of suggestions ends with an empty row (no box) at the first update without.
        t_clear = [tt for tt, b in zip(t, boxes) if len(b) == 0]
        ends = [t for (t, b), (_, b0) in zip(sent["suggestions"][1:], sent["suggestions"][:-1])
                if b0 == vid and b != vid]
        np.testing.assert_allclose(t_clear, ends, atol=1e-6)
        assert len(t) == len(t_mark) + len(t_clear)
        _, labels = _temporal(chunks, f"/world/uav/{vid}/suggested", "Boxes3D:labels")
        assert all(x == [] or x[0].startswith(f"switch to {vid}") for x in labels)
    assert any(best == 2 for _, best in sent["suggestions"])
    assert any(best == 3 for _, best in sent["suggestions"])


def _rgba(u32) -> tuple[int, int, int, int]:
    u = int(u32[0] if isinstance(u32, list) else u32)
    return (u >> 24) & 255, (u >> 16) & 255, (u >> 8) & 255, u & 255


def test_role_colours_change_with_leader(recorded):
    _, sent, chunks = recorded
    for i, vid in enumerate((1, 2, 3)):
        t, cols = _temporal(chunks, f"/world/uav/{vid}/body", "Boxes3D:colors")
        got = [(round(tt, 6), _rgba(c)) for tt, c in zip(t, cols)]
        # Expected: one colour entry at the start and at every change of this vehicle's role.
        want, prev = [], None
        for tt, roles in sent["roles"]:
            if roles[i] != prev:
                want.append((round(tt, 6), ROLE_COLORS[roles[i]]))
                prev = roles[i]
        assert got == want, (vid, got, want)
    # The script: 1 leads, then 2 leads, is flown by the pilot, then leads autonomously again.
    t2, c2 = _temporal(chunks, "/world/uav/2/body", "Boxes3D:colors")
    assert [_rgba(c) for c in c2] == [ROLE_COLORS[ROLE_FOLLOWER], ROLE_COLORS[ROLE_LEADER],
                                      ROLE_COLORS[ROLE_PILOT], ROLE_COLORS[ROLE_LEADER]]
    np.testing.assert_allclose(t2, [0.0, 20.0, 30.0, 40.0], atol=1e-6)


def test_events_and_advice_series(recorded):
    _, sent, chunks = recorded
    _, texts = _temporal(chunks, "/events", "TextLog:text")
    flat = [x[0] if isinstance(x, list) else x for x in texts]
    assert any("leader_change" in x for x in flat)
    assert any(x.startswith("switch_now") for x in flat)
    assert flat[-1] == "run: ended (completed)"
    # time_to_switch = tau - t = 4 s in the script, for every non-leader candidate.
    t, v = _temporal(chunks, "/plots/time_to_switch/3", "Scalars:scalars")
    vals = np.array([x[0] if isinstance(x, list) else x for x in v])
    assert len(t) == len(sent["suggestions"])
    np.testing.assert_allclose(vals, 4.0, atol=1e-9)


def test_short_script_without_map(tmp_path):
    """No geodetic origin: no map entities; a run shorter than one flush still lands whole."""
    from rerun_fakes import fly

    run = run_info(tmp_path, 3.0)
    run = type(run)(**{**run.__dict__, "origin_lat_deg": float("nan"),
                       "origin_lon_deg": float("nan"), "areas_of_interest": ()})
    sink = RerunSink(tmp_path / "r.rrd")
    sent = fly(sink, run, Script(leaders=((0.0, 1, False),), suggest=(), switch_now_at=()))
    sink.close({})
    assert rrd_verify(tmp_path / "r.rrd").returncode == 0
    chunks = read_chunks(tmp_path / "r.rrd")
    assert not any(k.startswith("/map") for k in chunks)
    t, _ = _temporal(chunks, "/plots/cost/L", "Scalars:scalars")
    np.testing.assert_allclose(t, sent["ticks"], atol=1e-6)
