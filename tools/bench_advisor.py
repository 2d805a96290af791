"""Benchmark: wall time of one Advisor.update (phase 2) for N = 3, 5, 10, 20 vehicles.

Each N: a formation settled behind leader 1 on a straight 22 m/s path, the advisor solved
once (cold start), then ``--updates`` on-line updates at 10 Hz while the planar truth moves.
Prints the median and p99 of the update time, the time per candidate, and ratios against the
N = 3 update and against one engine evaluation (cost + gradient + Hessian) of one candidate
measured in the same run: the baseline that says how much the advisor adds on top.

    python tools/bench_advisor.py                      # window 30 s, step 0.05 s
    python tools/bench_advisor.py --n 3 --window 20    # the issue's target case variants
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from cosim.advisor import Advisor, AdvisorConfig
from cosim.formation import FormationModel, FormationParams, PlanarFleet
from cosim.mission import MissionPath


def _start_positions(n: int) -> np.ndarray:
    """Leader in front, followers in a widening wedge behind it (m)."""
    pos = [(0.0, 0.0)]
    for i in range(1, n):
        row = (i + 1) // 2
        side = 1.0 if i % 2 else -1.0
        pos.append((-60.0 * row, side * 35.0 * row))
    return np.array(pos)


def _percentile(a: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(a), q))


def bench(n: int, updates: int, window: float, step: float) -> dict:
    params = FormationParams()
    path = MissionPath.from_waypoints([(0.0, 0.0), (100000.0, 0.0)], speed=22.0)
    fleet = PlanarFleet(params, path, _start_positions(n))
    for _ in range(600):  # 60 s to settle
        fleet.step(0.1, 1)
    adv = Advisor(params, path, AdvisorConfig(window=window, step=step, rate=10.0))
    adv.solve(fleet.t, fleet.positions, 1)  # compiles / loads the kernels, enters phase 2
    for _ in range(3):  # warm-up
        fleet.step(0.1, 1)
        adv.update(fleet.t, fleet.positions, 1)
    times = []
    for _ in range(updates):
        fleet.step(0.1, 1)
        t0 = time.perf_counter()
        s = adv.update(fleet.t, fleet.positions, 1)
        times.append(time.perf_counter() - t0)
        assert s.phase == 2
    # baseline: one cost+gradient+Hessian evaluation of one candidate on the same window
    model = FormationModel(params, path, n)
    system = model.system()
    x = fleet.positions.ravel()
    t = fleet.t
    base = []
    for k in range(max(20, updates // 4)):
        tau = [t + 0.5 * window + 1e-6 * k]  # a new point each time: no cached forward pass
        t0 = time.perf_counter()
        system.evaluate([0, 1], tau, x, t, t + window, step, order=2)
        base.append(time.perf_counter() - t0)
    return {
        "n": n,
        "candidates": n - 1,
        "median": float(np.median(times)),
        "p99": _percentile(times, 99),
        "eval": float(np.median(base)),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[3, 5, 10, 20])
    ap.add_argument("--updates", type=int, default=200,
                    help="timed updates for N = 3 (scaled down as 600 / N for larger N)")
    ap.add_argument("--window", type=float, default=30.0)
    ap.add_argument("--step", type=float, default=0.05)
    a = ap.parse_args(argv)
    rows = []
    for n in a.n:
        m = a.updates if n <= 3 else max(20, min(a.updates, round(600 / n)))
        rows.append(bench(n, m, a.window, a.step))
    ref = next((r for r in rows if r["n"] == 3), rows[0])
    print(f"Advisor.update, phase 2, window {a.window:g} s, step {a.step:g} s "
          f"({round(a.window / a.step)} RK4 steps), 1 switch per candidate")
    print(f"{'N':>3} {'cand':>4} {'median ms':>10} {'p99 ms':>8} {'ms/cand':>8} "
          f"{'x N=3':>6} {'eval ms':>8} {'update/eval':>11}")
    for r in rows:
        print(f"{r['n']:>3} {r['candidates']:>4} {r['median'] * 1e3:>10.3f} "
              f"{r['p99'] * 1e3:>8.3f} {r['median'] / r['candidates'] * 1e3:>8.3f} "
              f"{r['median'] / ref['median']:>6.1f} {r['eval'] * 1e3:>8.3f} "
              f"{r['median'] / r['eval']:>11.2f}")
    if len(rows) >= 2:
        ns = np.array([r["n"] for r in rows], dtype=float)
        ts = np.array([r["median"] for r in rows])
        slope = np.polyfit(np.log(ns), np.log(ts), 1)[0]
        print(f"growth: update time ~ N^{slope:.2f} over N = {int(ns[0])}..{int(ns[-1])} "
              f"(the paper claims linear; here N-1 candidates x O(N^2) dense Jacobians)")
    if not math.isfinite(ref["median"]):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
