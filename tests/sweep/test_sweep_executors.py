"""Executors, exactly-once under killed workers, resume: real planar runs of small.toml."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from sweep_helpers import KillingFly, flown

from cosim.sweep import SweepError, comparable, load_sweep, read_table, run_sweep

HERE = Path(__file__).resolve().parent
SMALL = HERE / "small.toml"


@pytest.fixture(scope="module")
def reference(small_sweep):
    """The 8-run sweep flown on the local process pool with two workers (conftest)."""
    return small_sweep


def journal_indices(out: Path) -> list[int]:
    return [json.loads(x)["index"] for x in (out / "runs.jsonl").read_text().splitlines()]


def assert_same(out: Path, reference: Path) -> None:
    a, b = comparable(read_table(out)), comparable(read_table(reference))
    assert a.column_names == b.column_names
    assert a.equals(b), "tables differ"


def test_table_shape(reference):
    t = read_table(reference)
    d = t.to_pydict()
    assert d["index"] == list(range(8))
    assert d["pair"] == ["gentle", "firm"] * 4
    assert d["formation.k"] == [50.0, 50.0, 70.0, 70.0] * 2
    assert set(d["status"]) == {"ok"}
    assert all(c > 0 for c in d["cost_integral_m2s"])
    assert all(a == 1 for a in d["exec_attempts"])
    # the paired comparison is in the report, with numbers
    report = (reference / "report.md").read_text()
    assert "| `cost_integral_m2s` | firm | 4 |" in report
    assert "| 50.0 | gentle | 2 / 2 |" in report  # the per-grid-cell table
    for png in ("benefit.png", "parameters.png", "distributions.png"):
        assert (reference / "plots" / png).stat().st_size > 5000
    assert not (reference / "plots" / "failures.png").exists()   # every run finished ok


def test_dask_local_cluster_same_table_despite_a_killed_worker(tmp_path, reference):
    # Two-worker LocalCluster; the worker flying run 3 is SIGKILLed on its first attempt.
    # The nanny restarts it, the scheduler reschedules the run; the table is the pool's.
    out = tmp_path / "dask"
    res = run_sweep(SMALL, out, dask="local", workers=2,
                    task=KillingFly(str(tmp_path), kill=(3,)))
    assert res.success, res.message
    assert (tmp_path / "killed-3").exists()
    assert flown(tmp_path).count(3) == 2
    assert sorted(journal_indices(out)) == list(range(8))
    assert_same(out, reference)


def test_killed_pool_worker_run_is_retried_exactly_once_in_table(tmp_path, reference):
    out = tmp_path / "pool"
    res = run_sweep(SMALL, out, workers=2, task=KillingFly(str(tmp_path), kill=(2, 5)))
    assert res.success, res.message
    assert sorted(journal_indices(out)) == list(range(8))
    assert flown(tmp_path).count(2) == 2 and flown(tmp_path).count(5) == 2
    attempts = read_table(out).column("exec_attempts").to_pylist()
    assert attempts[2] == 2 and attempts[5] == 2
    assert_same(out, reference)


def test_run_that_always_kills_its_worker_is_lost_after_bounded_retries(tmp_path, reference):
    out = tmp_path / "lost"
    res = run_sweep(SMALL, out, workers=2, max_retries=1,
                    task=KillingFly(str(tmp_path), kill=(3,), always=True))
    assert not res.success
    assert res.counts == {"ok": 7, "lost": 1} and res.failures == {"worker_lost": 1}
    assert flown(tmp_path).count(3) == 2  # 1 + max_retries
    d = read_table(out).to_pydict()
    assert d["status"][3] == "lost" and d["exec_attempts"][3] == 2
    assert d["cost_integral_m2s"][3] is None
    # the innocent runs that shared the pool with it were flown again alone, not lost
    ref = read_table(reference).to_pydict()
    for i in range(8):
        if i != 3:
            assert d["status"][i] == "ok"
            assert d["cost_integral_m2s"][i] == ref["cost_integral_m2s"][i]
    assert "| lost | 1 |" in (out / "report.md").read_text()
    # --retry-failed flies the lost run again; now it stays up
    res2 = run_sweep(SMALL, out, workers=2, retry_failed=True, task=KillingFly(str(tmp_path)))
    assert res2.success and res2.n_new == 1
    assert_same(out, reference)
    # the journal keeps both lines of run 3; the ok one supersedes the lost one for good
    assert journal_indices(out).count(3) == 2
    res3 = run_sweep(SMALL, out, workers=2, task=KillingFly(str(tmp_path)))
    assert res3.success and res3.n_new == 0
    assert_same(out, reference)


def test_resume_flies_only_what_is_missing(tmp_path, reference):
    out = tmp_path / "resume"
    shutil.copytree(reference, out)
    lines = (out / "runs.jsonl").read_text().splitlines()
    keep = [x for x in lines if json.loads(x)["index"] in (0, 1, 4, 6)]
    # a line torn by a crash of the driver in the middle of a write
    (out / "runs.jsonl").write_text("\n".join(keep) + "\n" + lines[2][: len(lines[2]) // 2])
    (out / "results.parquet").unlink()
    res = run_sweep(SMALL, out, workers=2, task=KillingFly(str(tmp_path)))
    assert res.success and res.n_new == 4 and res.n_skipped == 4
    assert sorted(flown(tmp_path)) == [2, 3, 5, 7]
    assert_same(out, reference)
    # a third run has nothing to do
    res = run_sweep(SMALL, out, workers=2, task=KillingFly(str(tmp_path)))
    assert res.n_new == 0 and sorted(flown(tmp_path)) == [2, 3, 5, 7]


def test_interrupted_sweep_resumes(tmp_path, reference):
    out = tmp_path / "sigint"
    code = (
        "import sys\n"
        f"sys.path.insert(0, {str(HERE)!r})\n"
        "from sweep_helpers import SlowFly\n"
        "from cosim.sweep import run_sweep\n"
        "try:\n"
        f"    run_sweep({str(SMALL)!r}, {str(out)!r}, workers=1,\n"
        "              task=SlowFly(0.4, long_index=2, long_s=120.0))\n"
        "except KeyboardInterrupt:\n"
        "    sys.exit(130)\n")
    proc = subprocess.Popen([sys.executable, "-c", code])
    journal = out / "runs.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if journal.is_file() and len(journal.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    # run 2 (120 s) is in flight: the driver stops its worker instead of waiting for it
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    done = journal_indices(out)
    assert sorted(done) == [0, 1]
    # the partial table is readable
    assert pq.read_table(out / "results.parquet").num_rows == len(done)
    res = run_sweep(SMALL, out, workers=2, task=KillingFly(str(tmp_path)))
    assert res.success and res.n_skipped == len(done)
    assert sorted(flown(tmp_path)) == sorted(set(range(8)) - set(done))
    assert_same(out, reference)


def test_folder_of_another_sweep_is_refused(tmp_path, reference):
    other = tmp_path / "other.toml"
    other.write_text(SMALL.read_text().replace("seed = 7", "seed = 8").replace(
        '"planar_base.toml"', f'"{HERE / "planar_base.toml"}"'))
    shutil.copytree(reference, tmp_path / "out")
    with pytest.raises(SweepError, match="holds a different sweep"):
        run_sweep(load_sweep(other), tmp_path / "out")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    with pytest.raises(SweepError, match="not a sweep folder"):
        run_sweep(SMALL, tmp_path / "junk")


def test_keep_runs_writes_run_folders(tmp_path):
    sweep = tmp_path / "two.toml"
    sweep.write_text(f'base = "{HERE / "planar_base.toml"}"\nruns = 2\nseed = 1\n'
                     '[set]\nduration = 4.0\n')
    res = run_sweep(sweep, tmp_path / "out", workers=1, keep_runs=True, report=False)
    assert res.success, res.message
    for i in range(2):
        run_dir = tmp_path / "out" / "runs" / f"{i:06d}"
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["status"] == "completed"
        assert summary["seed"] == read_table(tmp_path / "out").column("seed")[i].as_py()
        assert (run_dir / "telemetry.parquet").is_file()
    assert not (tmp_path / "out" / "report.md").exists()


def test_remote_scheduler_unreachable_is_bad_input(tmp_path):
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}), \
            pytest.raises(SweepError, match="cannot reach the scheduler"):
        run_sweep(SMALL, tmp_path / "out", dask="tcp://127.0.0.1:9")
    with pytest.raises(SweepError, match="--workers applies"):
        run_sweep(SMALL, tmp_path / "out2", dask="tcp://127.0.0.1:9", workers=2)
    with pytest.raises(SweepError, match="--max-retries applies"):   # not silently ignored
        run_sweep(SMALL, tmp_path / "out3", dask="tcp://127.0.0.1:9", max_retries=5)


@pytest.mark.skipif(os.name != "posix", reason="fcntl lock")
def test_two_drivers_on_one_folder_are_refused(tmp_path, reference):
    import fcntl

    out = tmp_path / "out"
    shutil.copytree(reference, out)
    with (out / ".lock").open("w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(SweepError, match="another sweep is writing"):
            run_sweep(SMALL, out)


def test_more_samples_extend_a_sweep_folder(tmp_path, reference):
    out = tmp_path / "grow"
    res = run_sweep(load_sweep(SMALL, runs=1), out, workers=2, task=KillingFly(str(tmp_path)))
    assert res.success and res.n_runs == 4 and res.n_new == 4
    res = run_sweep(load_sweep(SMALL), out, workers=2, task=KillingFly(str(tmp_path)))
    assert res.success and res.n_new == 4 and res.n_skipped == 4
    assert sorted(flown(tmp_path)) == list(range(8))
    assert_same(out, reference)
    with pytest.raises(SweepError, match="only adding samples"):
        run_sweep(load_sweep(SMALL, runs=1), out)


@pytest.mark.slow
def test_dask_run_that_always_kills_its_worker_is_lost(tmp_path, reference):
    out = tmp_path / "dask-lost"
    res = run_sweep(SMALL, out, dask="local", workers=2, max_retries=1,
                    task=KillingFly(str(tmp_path), kill=(6,), always=True))
    assert not res.success
    assert res.counts.get("lost") == 1 and res.counts.get("ok") == 7
    d = read_table(out).to_pydict()
    assert d["status"][6] == "lost" and "dask" in d["message"][6]
    assert flown(tmp_path).count(6) == 2  # 1 + allowed-failures
    assert sorted(journal_indices(out)) == list(range(8))


@pytest.mark.slow
def test_running_dask_scheduler_over_tcp_gives_the_same_table(tmp_path, reference):
    # A scheduler and a two-process worker started the way docs/sweep.md says, as separate
    # programs; the sweep only gets the address.
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dask_cli = str(Path(sys.executable).with_name("dask"))
    addr = f"tcp://127.0.0.1:{port}"
    # The workers import sweep_helpers from here; the PYTHONPATH kept, the same cosim as us.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(HERE), *filter(None, [os.environ.get("PYTHONPATH")])])}
    procs = [subprocess.Popen([dask_cli, "scheduler", "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([dask_cli, "worker", addr, "--nworkers", "2",
                                       "--nthreads", "1", "--no-dashboard"], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        import dask

        with dask.config.set({"distributed.comm.timeouts.connect": "30s"}):
            res = run_sweep(SMALL, tmp_path / "remote", dask=addr)
        assert res.success, res.message
        assert_same(tmp_path / "remote", reference)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def test_rerun_column_reflies_the_row_with_cosim_run(tmp_path, reference):
    import shlex

    from cosim.cli import main as cosim_main

    row = {k: v[0] for k, v in read_table(reference).slice(5, 1).to_pydict().items()}
    words = shlex.split(row["rerun"])
    assert words[:2] == ["cosim", "run"]
    out = tmp_path / "again"
    code = cosim_main([*words[1:], "--out", str(out), "--no-rrd", "--no-png", "--quiet"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("cost_integral_m2s", "spacing_error_mean_m", "spacing_error_max_m",
                "leader_changes", "suggestions"):
        assert summary[key] == row[key], key  # bit-identical: same scenario, same seed
