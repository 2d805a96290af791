"""A real run through the CLI: the recording agrees with the run's own tables."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from rerun_fakes import optimization_check, read_chunks, rerun_rrd, rrd_verify

from cosim.sinks.rerun import ROLE_COLORS

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("survey") / "run"
    res = subprocess.run([sys.executable, "-m", "cosim", "run", "survey", "--fdm", "planar",
                          "--set", "duration=60", "--out", str(out), "--quiet", "--no-png"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return out


def _times(chunks, entity, column, keep=lambda v: True):
    out = []
    for static, d in chunks.get(entity, []):
        if static or column not in d:
            continue
        out += [t.total_seconds() for t, v in zip(d["sim_time"], d[column]) if keep(v)]
    return np.sort(out)


def test_survey_recording_matches_tables(run_dir):
    pq = pytest.importorskip("pyarrow.parquet")
    rrd = run_dir / "recording.rrd"
    res = rrd_verify(rrd)
    assert res.returncode == 0, res.stderr
    chunks = read_chunks(rrd)
    summary = json.loads((run_dir / "summary.json").read_text())
    ids = range(1, summary["vehicles"] + 1)

    # The timeline covers the run: first and last telemetry samples are in the recording.
    tel = pq.read_table(run_dir / "telemetry.parquet").to_pydict()
    t_tel = np.unique(np.asarray(tel["t_s"], dtype=float))
    t_rec = _times(chunks, "/plots/cost/L", "Scalars:scalars")
    np.testing.assert_allclose(t_rec, t_tel, atol=1e-6)
    assert t_rec[-1] >= summary["duration_flown_s"] - 0.1 - 1e-6

    # Suggested-leader marks exactly where advisor.parquet has a suggestion for that vehicle.
    adv = pq.read_table(run_dir / "advisor.parquet").to_pydict()
    for vid in ids:
        want = [t for t, b in zip(adv["t_s"], adv["best"]) if b == vid]
        got = _times(chunks, f"/world/uav/{vid}/suggested", "Boxes3D:half_sizes",
                     keep=lambda v: len(v) == 1)
        np.testing.assert_allclose(got, want, atol=1e-6)
    assert any(b is not None for b in adv["best"]), "the survey run makes suggestions"

    # Role colours: per vehicle, the body colour changes exactly when its role does.
    t_all = np.asarray(tel["t_s"], dtype=float)
    changed = 0
    for vid in ids:
        rows = [i for i, v in enumerate(tel["id"]) if v == vid]
        want, prev = [], None
        for i in rows:
            if tel["role"][i] != prev:
                want.append((round(float(t_all[i]), 6), ROLE_COLORS[tel["role"][i]]))
                prev = tel["role"][i]
        got = []
        for static, d in chunks[f"/world/uav/{vid}/body"]:
            if not static and "Boxes3D:colors" in d:
                for t, c in zip(d["sim_time"], d["Boxes3D:colors"]):
                    u = int(c[0])
                    got.append((round(t.total_seconds(), 6),
                                ((u >> 24) & 255, (u >> 16) & 255, (u >> 8) & 255, u & 255)))
        assert sorted(got) == want, vid
        changed += len(want) - 1
    assert changed >= 2, "the survey's first minute has a leader change"

    # The advisor's predicted trajectories (drawn as ghost trails) reach the recording: the
    # runner asks the advisor for them because this sink draws them (uses_predictions).
    ghosts = [e for e in chunks if e.startswith("/world/advice/ghost/")]
    assert "/world/advice/ghost/stay" in ghosts and len(ghosts) >= 3, ghosts
    from cosim.sinks.rerun import _GHOST_HZ

    n = len(_times(chunks, "/world/advice/ghost/stay", "LineStrips3D:strips"))
    assert n >= 0.9 * _GHOST_HZ * summary["duration_flown_s"], n


def test_recording_is_optimal(run_dir):
    low, eff, out = optimization_check(run_dir / "recording.rrd")
    assert "unoptimized" not in out, out[-2000:]
    assert eff == low, out[-2000:]


def test_replay_writes_an_equal_recording(run_dir, tmp_path):
    rep = tmp_path / "replay"
    res = subprocess.run([sys.executable, "-m", "cosim", "replay", str(run_dir), "--out",
                          str(rep), "--quiet", "--no-png"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    cmp = rerun_rrd("compare", run_dir / "recording.rrd", rep / "recording.rrd")
    assert cmp.returncode == 0, (cmp.stdout + cmp.stderr)[-3000:]


def test_ctrl_c_during_cosim_run_leaves_verifying_recording(tmp_path):
    import os
    import signal
    import time

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "cosim", "run", "survey", "--fdm", "planar",
                             "--out", str(out), "--quiet", "--no-png"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ))
    try:
        deadline = time.monotonic() + 120
        while not (out / "recording.rrd").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(2.0)                    # well into the flight (400 s of planar survey)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] != "completed"
    assert summary["duration_flown_s"] < summary["duration_planned_s"]
    res = rrd_verify(out / "recording.rrd")
    assert res.returncode == 0, res.stderr
    chunks = read_chunks(out / "recording.rrd")
    t = _times(chunks, "/plots/cost/L", "Scalars:scalars")
    assert t[-1] >= summary["duration_flown_s"] - 0.2


def test_serve_keeps_the_web_viewer_up_after_the_run_until_ctrl_c(tmp_path):
    import os
    import signal
    import time
    import urllib.request

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "cosim", "run", "survey", "--fdm", "planar",
                             "--set", "duration=5", "--set", "advisor.enabled=false",
                             "--serve", "--out", str(out), "--quiet", "--no-png"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if "until Ctrl-C" in line:
                break
        assert any("until Ctrl-C" in ln for ln in lines), "".join(lines)
        # the run is over (its summary is written last) and the process still serves
        assert json.loads((out / "summary.json").read_text())["status"] == "completed"
        time.sleep(1.0)
        assert proc.poll() is None, "cosim exited instead of serving"
        url = next(ln for ln in lines if "until Ctrl-C" in ln).split(" at ")[1].split()[0]
        with urllib.request.urlopen(url.partition("?")[0], timeout=10) as r:
            assert r.status == 200
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err           # Ctrl-C ends the serving, not the run
    assert "Traceback" not in err, err
    res = rrd_verify(out / "recording.rrd")    # stopping the server finished the file
    assert res.returncode == 0, res.stderr
