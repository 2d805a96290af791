"""Benchmark of `cosim sweep`: runs per minute, scaling with workers, executor overhead.

For each backend (planar, jsbsim) the same N runs are flown

* directly: :func:`cosim.sweep.fly` called in this process, one run after the other (the
  baseline: what the runner costs without any executor);
* by :func:`cosim.sweep.run_sweep` with the local process pool and with a Dask LocalCluster,
  1 and 2 workers each (executor start-up included, as a user sees it).

Reported per configuration: wall time, runs/minute, scaling efficiency
``rpm(2 workers) / (2 rpm(1 worker))``, and the executor's overhead per run against the
direct calls, ``(wall(1 worker) - wall(direct)) / N``, which includes starting the workers.

The executor's own costs are also measured with a no-op run function (it returns a fixed row
at once): the start-up (a 1-run sweep) and the dispatch cost per run
``(wall(M runs) - wall(1 run)) / (M - 1)`` (journal write and fsync included).

Numbers are ratios within one invocation; the machine's load average is printed with them
since other processes share the cores.

Usage::

    python tools/bench_sweep.py                       # both backends
    python tools/bench_sweep.py --backend planar --runs 8
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from cosim.sweep import RunTask, fly, load_sweep, plan_runs, run_sweep

# Short flights of the survey with randomised start positions; the advisor unthreaded (the
# workers are the parallelism; threaded and unthreaded runs give identical results).
SWEEP = """
name = "bench-{backend}"
base = "survey"
runs = {runs}
seed = 5

[set]
fdm = "{backend}"
duration = {duration}
"advisor.threaded" = false
"rates.advisor_hz" = {advisor_hz}

[vary."aircraft.1.north_m"]
dist = "uniform"
low = 10.0
high = 50.0

[vary."aircraft.2.north_m"]
dist = "uniform"
low = -50.0
high = -10.0
"""

DEFAULTS = {"planar": {"runs": 8, "duration": 300.0, "advisor_hz": 2.0},
            "jsbsim": {"runs": 4, "duration": 60.0, "advisor_hz": 2.0}}


def noop(task: RunTask) -> dict:
    """A run function that flies nothing: isolates the executor's own costs."""
    return {"status": "ok", "failure_kind": None, "message": None, "cost_integral_m2s": 0.0,
            "exec_wall_s": 0.0, "exec_host": "", "exec_pid": os.getpid()}


def bench_overhead(tmp: Path, many: int) -> list:
    import bench_sweep  # this module by name, so the workers can import noop()

    def one(label: str, dask, workers: int, n: int) -> float:
        path = tmp / f"noop-{label}-{workers}-{n}.toml"
        path.write_text(SWEEP.format(backend="planar", runs=n, duration=1.0, advisor_hz=2.0))
        out = tmp / f"noop-{label}-{workers}-{n}"
        t0 = time.perf_counter()
        res = run_sweep(load_sweep(path), out, dask=dask, workers=workers, report=False,
                        task=bench_sweep.noop)
        wall = time.perf_counter() - t0
        assert res.success, res.message
        shutil.rmtree(out)
        return wall

    # The pool's forkserver starts once per driver process (it imports the runner); a user's
    # sweep pays it once. Measured apart, then the pool numbers are with it running.
    cold = one("pool", None, 1, 1)
    warm = one("pool", None, 1, 1)
    rows = [("forkserver", 1, cold - warm, float("nan"))]
    for label, dask in (("pool", None), ("dask", "local")):
        for workers in (1, 2):
            walls = []
            for n in (1, many):
                walls.append(one(label, dask, workers, n))
            rows.append((label, workers, walls[0], (walls[1] - walls[0]) / (many - 1)))
    return rows


WARMUP = """
import sys, time
from cosim.sweep import RunTask, fly
task = RunTask(0, sys.stdin.read())
walls = []
for _ in range(3):
    t0 = time.perf_counter()
    fly(task)
    walls.append(time.perf_counter() - t0)
print(walls[0] - min(walls[1:]))
"""


def worker_warmup(task: RunTask) -> float:
    """Extra wall time of the first run in a fresh process (numba cache loads, imports)."""
    import subprocess

    out = subprocess.run([sys.executable, "-c", WARMUP], input=task.scenario_toml,
                         check=True, capture_output=True, text=True).stdout
    return float(out.split()[-1])


def bench(backend: str, runs: int, duration: float, advisor_hz: float, tmp: Path) -> list:
    path = tmp / f"bench-{backend}.toml"
    path.write_text(SWEEP.format(backend=backend, runs=runs, duration=duration,
                                 advisor_hz=advisor_hz))
    sweep = load_sweep(path)
    tasks = [s.task() for s in plan_runs(sweep)]
    fly(tasks[0])  # warm this process's numba caches and imports, as a worker is warm
    # One throw-away pool sweep so that no measured executor pays a one-off numba compile
    # (the on-disk cache is shared; a kernel changed since the last run compiles once).
    run_sweep(load_sweep(path, runs=1), tmp / f"warm-{backend}", workers=1, report=False)
    rows = []
    t0 = time.perf_counter()
    cpu = 0.0
    for t in tasks:
        r = fly(t)
        if r["status"] != "ok":
            raise SystemExit(f"run {t.index} did not complete: {r}")
        cpu += r["exec_cpu_s"]
    direct = time.perf_counter() - t0
    rows.append(("direct", 1, direct, cpu))
    for label, dask in (("pool", None), ("dask", "local")):
        for workers in (1, 2):
            out = tmp / f"{backend}-{label}-{workers}"
            t0 = time.perf_counter()
            res = run_sweep(sweep, out, dask=dask, workers=workers, report=False)
            wall = time.perf_counter() - t0
            if not res.success:
                raise SystemExit(f"{label} x{workers}: {res.message}")
            cpu = sum(res.table.column("exec_cpu_s").to_pylist())
            rows.append((label, workers, wall, cpu))
            shutil.rmtree(out)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=["planar", "jsbsim", "both", "none"],
                    help="backends to fly ('none': only the executor costs)", default="both")
    ap.add_argument("--runs", type=int, help="runs per configuration")
    ap.add_argument("--duration", type=float, help="simulated seconds per run")
    args = ap.parse_args(argv)
    backends = {"both": ["planar", "jsbsim"], "none": []}.get(args.backend, [args.backend])
    print(f"cores: {os.cpu_count()}, load average before: "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as d:
        for backend in backends:
            cfg = dict(DEFAULTS[backend])
            if args.runs:
                cfg["runs"] = args.runs
            if args.duration:
                cfg["duration"] = args.duration
            rows = bench(backend, cfg["runs"], cfg["duration"], cfg["advisor_hz"], Path(d))
            n = cfg["runs"]
            direct = rows[0][2]
            print(f"\n{backend}: {n} runs of {cfg['duration']:g} s simulated "
                  f"(advisor at {cfg['advisor_hz']:g} Hz)")
            print(f"{'executor':10s} {'workers':>7s} {'wall s':>8s} {'runs/min':>9s} "
                  f"{'CPU s/run':>10s} {'cores busy':>11s} {'overhead/run s':>15s}")
            rpm = {}
            for label, w, wall, cpu in rows:
                rpm[(label, w)] = 60.0 * n / wall
                over = "" if label == "direct" or w == 2 else f"{(wall - direct) / n:15.3f}"
                # cores busy = run CPU time / (workers x wall): below 1 means the workers
                # waited (start-up, dispatch, or other processes on the machine).
                print(f"{label:10s} {w:7d} {wall:8.2f} {rpm[(label, w)]:9.1f} "
                      f"{cpu / n:10.2f} {cpu / (w * wall):11.2f} {over}")
            for label in ("pool", "dask"):
                eff = rpm[(label, 2)] / (2 * rpm[(label, 1)])
                print(f"scaling efficiency {label}: {eff:.2f} (2 workers vs 1)")
            first = plan_runs(load_sweep(Path(d) / f"bench-{backend}.toml"))[0].task()
            print(f"first run in a fresh worker process: +{worker_warmup(first):.2f} s "
                  "(imports, numba cache loads; once per worker)")
        many = 50
        print(f"\nexecutor costs (no-op runs; start-up = 1-run sweep, dispatch = per run "
              f"over {many} runs)")
        print(f"{'executor':10s} {'workers':>7s} {'start-up s':>11s} {'dispatch ms/run':>16s}")
        for label, w, start, per in bench_overhead(Path(d), many):
            print(f"{label:10s} {w:7d} {start:11.2f} {1000 * per:16.1f}")
    print(f"\nload average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
