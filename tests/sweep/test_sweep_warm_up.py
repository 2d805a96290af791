"""A sweep warms numba's cache once, on one worker, before its workers fly."""

from __future__ import annotations

import tomllib
from pathlib import Path

from sweep_helpers import OrderLog

from cosim.sweep.execute import WARM_UP_S, RunTask, run_sweep, warm_up
from cosim.sweep.spec import load_sweep, plan_runs

SMALL = Path(__file__).resolve().parent / "small.toml"


def _order(d: Path) -> list[str]:
    return (d / "order.log").read_text().splitlines()


def test_warm_up_runs_once_before_any_run(tmp_path):
    res = run_sweep(SMALL, tmp_path / "sweep", workers=2, task=OrderLog(str(tmp_path)),
                    warm=OrderLog(str(tmp_path), warm_up=True), report=False)
    assert res.success, res.message
    order = _order(tmp_path)
    first = min(s.index for s in plan_runs(load_sweep(SMALL)))
    assert order[0] == f"warm {first}"      # the driver waited for it before the fan-out
    assert sorted(order[1:]) == sorted(f"run {i}" for i in range(8))


def test_no_warm_up_for_one_worker_or_one_run_left(tmp_path):
    out = tmp_path / "sweep"
    res = run_sweep(SMALL, out, workers=1, task=OrderLog(str(tmp_path)),
                    warm=OrderLog(str(tmp_path), warm_up=True), report=False)
    assert res.success, res.message
    assert not any(line.startswith("warm") for line in _order(tmp_path))
    # a resumed sweep with one run left: that worker compiles what it needs as it flies
    runs = out / "runs.jsonl"
    lines = runs.read_text().splitlines()
    runs.write_text("\n".join(lines[:-1]) + "\n")
    (tmp_path / "order.log").unlink()
    res = run_sweep(SMALL, out, workers=2, task=OrderLog(str(tmp_path)),
                    warm=OrderLog(str(tmp_path), warm_up=True), report=False)
    assert res.success and res.n_new == 1, res.message
    assert [line.split()[0] for line in _order(tmp_path)] == ["run"]


def test_warm_up_flies_the_run_shortened_and_writes_nothing(tmp_path, monkeypatch):
    import cosim.runner

    spec = plan_runs(load_sweep(SMALL))[0]
    task = spec.task(None)
    assert tomllib.loads(task.scenario_toml)["duration"] > WARM_UP_S
    seen = []
    monkeypatch.setattr(cosim.runner, "run", lambda sc, **kw: seen.append((sc, kw)))
    warm_up(task)
    (sc, kw), = seen
    assert sc.duration == WARM_UP_S and kw == {"out_dir": None, "plot": False}
    # a failure is the runs' to report, not the warm-up's
    warm_up(RunTask(index=0, scenario_toml="duration = -1\n"))
