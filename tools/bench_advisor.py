"""Benchmark: wall time of one Advisor.update (phase 2) for N = 3, 5, 10, 20 vehicles.

Each N, two cases: "steady" (leader 1 in front on a long straight 22 m/s path: no switch pays
off) and "active" (the path ends 20 s ahead, so every candidate's optimal switch lies inside
the window). The advisor is solved once (cold start), then ``--updates`` on-line updates run at
10 Hz while the planar truth moves. Prints the median and p99 of the update time and ratios
against the N = 3 update and against one engine evaluation (cost + gradient + Hessian) of one
candidate measured in the same run: the baseline that says what the advisor adds on top.

    python tools/bench_advisor.py                      # window 30 s, step 0.05 s
    python tools/bench_advisor.py --n 3 --window 20    # the issue's target case variants
    python tools/bench_advisor.py --speed-limit 30     # the saturated model
    python tools/bench_advisor.py --speed-limit 25.5 --feed-forward 0.6 --min-airspeed 19
                                                       # the JSBSim runner's

Analyses quoted in docs/advisor.md (not timings):

    python tools/bench_advisor.py --gains          # steady formation for the default gains
    python tools/bench_advisor.py --saturation     # how much the speed saturation changes things
    python tools/bench_advisor.py --survey         # behaviour 4: advice followed vs never switch
    python tools/bench_advisor.py --kernels        # formation kernels vs cosim.timing's reference
    python tools/bench_advisor.py --python-share   # update time outside the nogil calls
    python tools/bench_advisor.py --kernel-calls --n 3   # ns per formation kernel call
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
    """Leader in front, followers on rings of 60 m steps behind it (m).

    Compact on purpose: the follower law's pull grows with distance squared, so a wide start
    of 10-20 vehicles is stiff enough to blow up the settling integration.
    """
    pos = [(0.0, 0.0)]
    r = 1
    while len(pos) < n:
        for k in range(6 * r):
            if len(pos) >= n:
                break
            a = 2.0 * math.pi * k / (6 * r)
            pos.append((-30.0 * r * (1.0 - math.cos(a)) - 30.0 * r, 60.0 * r * math.sin(a)))
        r += 1
    return np.array(pos)


def _percentile(a: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(a), q))


def bench(n: int, updates: int, window: float, step: float, active: bool,
          speed_limit: float | None = None, feed_forward: float = 0.0,
          costate_step: float | None = 0.2, min_airspeed: float | None = None) -> dict:
    """Time ``updates`` phase-2 updates; ``active``: every candidate's optimum in the window."""
    params = FormationParams(speed_limit=speed_limit, feed_forward=feed_forward,
                             min_airspeed=min_airspeed)
    # "steady": a long straight path, no switch pays off, every candidate rests at the window
    # end (they share one stay evaluation). "active": the path ends 20 s after the formation
    # settled, so switching to a follower pays off and every candidate takes a Newton step.
    length = 22.0 * 80.0 if active else 100000.0
    path = MissionPath.from_waypoints([(0.0, 0.0), (length, 0.0)], speed=22.0)
    fleet = PlanarFleet(params, path, _start_positions(n), max_step=0.005)
    for _ in range(600):  # 60 s to settle
        fleet.step(0.1, 1)
    adv = Advisor(params, path, AdvisorConfig(window=window, step=step, rate=10.0,
                                              costate_step=costate_step))
    adv.solve(fleet.t, fleet.positions, 1)  # compiles / loads the kernels, enters phase 2
    for _ in range(3):  # warm-up
        fleet.step(0.1, 1)
        adv.update(fleet.t, fleet.positions, 1)
    times = []
    inside = []
    restarts = 0   # updates out of phase 2: a blown-up prediction restarted phase 1
    for _ in range(updates):
        fleet.step(0.1, 1)
        t0 = time.perf_counter()
        s = adv.update(fleet.t, fleet.positions, 1)
        times.append(time.perf_counter() - t0)
        restarts += s.phase != 2
        inside.append(sum(1 for j in s.tau if s.tau[j] < s.window[1] - 1e-9))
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
        "stride": "exact" if costate_step is None else f"{costate_step:g}",
        "case": "active" if active else "steady",
        "candidates": n - 1,
        "inside": float(np.mean(inside)),
        "median": float(np.median(times)),
        "p99": _percentile(times, 99),
        "eval": float(np.median(base)),
        "restarts": restarts,
    }


def python_share(n: int, updates: int, window: float, step: float, active: bool,
                 speed_limit: float | None = None, feed_forward: float = 0.0) -> dict:
    """Median time per update spent outside the compiled (nogil) calls: the engine's
    evaluations (exact and coarse) and coarse costates, the fused insertion gradients and the
    stiffness bound (timed with their thin Python wrappers). What remains holds the GIL: what
    a worker-thread advisor contends for with the main thread."""
    params = FormationParams(speed_limit=speed_limit, feed_forward=feed_forward)
    length = 22.0 * 80.0 if active else 100000.0
    path = MissionPath.from_waypoints([(0.0, 0.0), (length, 0.0)], speed=22.0)
    fleet = PlanarFleet(params, path, _start_positions(n), max_step=0.005)
    for _ in range(600):
        fleet.step(0.1, 1)
    adv = Advisor(params, path, AdvisorConfig(window=window, step=step, rate=10.0))
    adv.solve(fleet.t, fleet.positions, 1)
    eng = adv._system._engine(2 * n)
    inner = [0.0, 0]
    model = adv.model
    engine_calls = ("evaluate", "evaluate_coarse", "costate_coarse")
    plain = {name: getattr(eng, name) for name in engine_calls}
    wrapped = {name: getattr(model, name) for name in ("insertion_gradients", "stiffness")}

    def timing(fn):
        def call(*args):
            t0 = time.perf_counter()
            got = fn(*args)
            inner[0] += time.perf_counter() - t0
            inner[1] += 1
            return got
        return call

    for name, fn in wrapped.items():
        setattr(model, name, timing(fn))
    for name, fn in plain.items():
        setattr(eng, name, timing(fn))
    total, outside, calls = [], [], []
    try:
        for _ in range(updates):
            fleet.step(0.1, 1)
            inner[0] = 0.0
            inner[1] = 0
            t0 = time.perf_counter()
            adv.update(fleet.t, fleet.positions, 1)
            total.append(time.perf_counter() - t0)
            outside.append(total[-1] - inner[0])
            calls.append(inner[1])
    finally:
        for name, fn in plain.items():
            setattr(eng, name, fn)
        for name in wrapped:
            delattr(model, name)
    return {"n": n, "case": "active" if active else "steady", "total": float(np.median(total)),
            "outside": float(np.median(outside)), "calls": float(np.mean(calls))}


def gains() -> None:
    """Steady formation of the default gains on a straight path at 20, 22 and 25 m/s."""
    import itertools

    params = FormationParams()
    print(f"default gains: k = {params.k:g} m, k_p = {params.k_p:g} 1/s, "
          f"k_c = {params.k_c:g} 1/(m s); 3 vehicles, 200 s on a straight path")
    print(f"{'V m/s':>6} {'pair distances m':>22} {'worst |d-k|/k':>14} {'leader lag m':>13} "
          f"{'centroid lag m':>15} {'max |eig| s^-1':>15} {'h|eig| (h=0.05)':>16}")
    for v in (20.0, 22.0, 25.0):
        path = MissionPath.from_waypoints([(0.0, 0.0), (100000.0, 0.0)], speed=v)
        fleet = PlanarFleet(params, path, _start_positions(3), max_step=0.005)
        for _ in range(2000):
            fleet.step(0.1, 1)
        pos = fleet.positions
        d = sorted(float(np.linalg.norm(pos[i] - pos[j]))
                   for i, j in itertools.combinations(range(3), 2))
        p = path.position(fleet.t)
        eig = np.abs(np.linalg.eigvals(fleet.model.dfdx(0, pos.ravel(), fleet.t))).max()
        worst = max(abs(di - params.k) / params.k for di in d)
        print(f"{v:>6.1f} {', '.join(f'{di:.1f}' for di in d):>22} {worst:>14.3f} "
              f"{np.linalg.norm(pos[0] - p):>13.1f} {np.linalg.norm(pos.mean(0) - p):>15.1f} "
              f"{eig:>15.2f} {0.05 * eig:>16.3f}")


def saturation() -> None:
    """Predictions and merits of the paper model against the saturated one (V = 30 m/s)."""
    paper = FormationParams()
    sat = FormationParams(speed_limit=30.0)
    path = MissionPath.from_waypoints([(0.0, 0.0), (100000.0, 0.0)], speed=22.0)
    cfg = AdvisorConfig(window=30.0, step=0.05)
    fleet = PlanarFleet(paper, path, _start_positions(3))
    for _ in range(600):
        fleet.step(0.1, 1)
    steady = fleet.positions
    t = fleet.t
    excursion = steady + 22.0 * 40.0 * np.array([-0.6, 0.8])  # 40 s flown north-west
    excursion[1:] += [[-8.0, -60.0], [40.0, -30.0]]
    cases = [("steady, leader 1", steady, 1), ("Fig. 4: leader 2 behind", steady, 2),
             ("Fig. 5: released 880 m NW", excursion, 1)]
    print("stay prediction over 30 s and advisor merits, paper model vs speed_limit = 30 m/s")
    print(f"{'state':>26} {'max |dx| m':>11} {'stay paper':>11} {'stay sat':>11} "
          f"{'best merit/stay paper':>22} {'sat':>6} {'best':>6}")
    for name, pos, leader in cases:
        a = Advisor(paper, path, cfg).solve(t, pos, leader)
        b = Advisor(sat, path, cfg).solve(t, pos, leader)
        dx = np.abs(a.predictions[leader].positions - b.predictions[leader].positions).max()
        ra = max(a.merits.values()) / a.stay_cost
        rb = max(b.merits.values()) / b.stay_cost
        print(f"{name:>26} {dx:>11.1f} {a.stay_cost:>11.4g} {b.stay_cost:>11.4g} "
              f"{ra:>22.3f} {rb:>6.3f} {a.best!s:>3}/{b.best!s:<3}")


def survey() -> None:
    """Behaviour 4: integral of L on the survey, advice-following pilot vs never switching."""
    import importlib.util
    from pathlib import Path

    here = Path(__file__).resolve().parent.parent / "tests" / "advisor"
    spec = importlib.util.spec_from_file_location("_behaviour",
                                                  here / "test_advisor_behaviour.py")
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    never, _ = mod._survey_cost(False)
    follow, log = mod._survey_cost(True)
    print("survey (mission_paths/survey.toml), speed_limit 30 m/s, pilot selects 2 at 60 s, "
          "flies north-west 150-190 s; advisor 2 Hz, window 30 s; advice accepted after 1 s")
    print(f"never switches:   integral of L = {never:.6g} m^2 s")
    print(f"follows advice:   integral of L = {follow:.6g} m^2 s  ({follow / never - 1:+.2%}); "
          f"switches (t, new leader): {log}")


def kernels(repeats: int = 30) -> None:
    """One engine evaluation (order 0, 1, 2) of the formation model against the reference
    formation-like problem of cosim.timing.problems, same size, horizon and step."""
    from cosim.timing import problems

    path = MissionPath.from_waypoints([(0.0, 0.0), (5000.0, 0.0), (5000.0, 3000.0)], speed=22.0,
                                      turn_radius=200.0)
    print("one evaluation, sequence (1, 2), switch at 10 s, horizon 30 s, step 0.05 s; best of "
          f"{repeats}, ms")
    print(f"{'N':>3} {'system':>24} {'order 0':>8} {'order 1':>8} {'order 2':>8}")
    for n in (3, 5):
        x0 = problems.formation_x0(n) * 4.0
        systems = [("formation (paper)", FormationModel(FormationParams(), path, n).system()),
                   ("formation (sat 30 m/s)",
                    FormationModel(FormationParams(speed_limit=30.0), path, n).system()),
                   ("timing.problems", problems.formation(n))]
        for name, system in systems:
            system.evaluate([0, 1], [10.0], x0, 0.0, 30.0, 0.05, order=2)
            best = []
            for order in (0, 1, 2):
                ts = []
                for k in range(repeats):
                    t0 = time.perf_counter()
                    system.evaluate([0, 1], [10.0 + 1e-6 * k], x0, 0.0, 30.0, 0.05, order=order)
                    ts.append(time.perf_counter() - t0)
                best.append(min(ts))
            print(f"{n:>3} {name:>24} " + " ".join(f"{b * 1e3:>8.3f}" for b in best))


def kernel_calls(n: int = 3, repeats: int = 200_000) -> None:
    """Each formation kernel called in a compiled loop (best of 5, ns per call), paper model and
    saturated with feed-forward: the per-step floor of the engine's passes."""
    from numba import njit

    def looped(kernel, kind):
        # one loop per argument pattern; t moves so that nothing is hoisted out
        if kind == "out":
            @njit
            def run(mode, x, data, a, b, reps):
                for r in range(reps):
                    kernel(mode, x, 100.0 + r * 1e-6, data, a)
        elif kind == "vjp":
            @njit
            def run(mode, x, data, a, b, reps):
                for r in range(reps):
                    kernel(mode, x, 100.0 + r * 1e-6, data, b, a)
        elif kind == "fxx":
            @njit
            def run(mode, x, data, a, b, reps):
                s = 0.0
                for r in range(reps):
                    s += kernel(mode, x, 100.0 + r * 1e-6, data, b, b, b)
                return s
        elif kind == "cost":
            @njit
            def run(mode, x, data, a, b, reps):
                s = 0.0
                for r in range(reps):
                    s += kernel(x, 100.0 + r * 1e-6, data)
                return s
        else:  # cost_grad / cost_hess: no mode
            @njit
            def run(mode, x, data, a, b, reps):
                for r in range(reps):
                    kernel(x, 100.0 + r * 1e-6, data, a)
        return run

    path = MissionPath.from_waypoints([(0.0, 0.0), (100000.0, 0.0)], speed=22.0)
    x = _start_positions(n).ravel().copy()
    v = np.ones(2 * n)
    vec = np.empty(2 * n)
    mat = np.empty((2 * n, 2 * n))
    print(f"formation kernels, N = {n}, ns per call (compiled loop, best of 5)")
    for label, params in (("paper", FormationParams()),
                          ("sat 25.5 + ff 0.6", FormationParams(speed_limit=25.5,
                                                                 feed_forward=0.6))):
        model = FormationModel(params, path, n)
        k = model.kernels()
        cells = []
        for name, kind, out in (("rhs", "out", vec), ("jac", "out", mat), ("vjp", "vjp", vec),
                                ("fxx", "fxx", vec), ("cost", "cost", vec),
                                ("cost_grad", "grad", vec), ("cost_hess", "grad", mat)):
            run = looped(k[name], kind)
            run(0, x, model.data, out, v, 10)
            best = math.inf
            for _ in range(5):
                t0 = time.perf_counter()
                run(0, x, model.data, out, v, repeats)
                best = min(best, (time.perf_counter() - t0) / repeats)
            cells.append(f"{name} {best * 1e9:.0f}")
        print(f"  {label:>18}: " + ", ".join(cells))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", action="store_true", help="print the default-gain analysis")
    ap.add_argument("--saturation", action="store_true", help="print the saturation analysis")
    ap.add_argument("--survey", action="store_true", help="print the behaviour-4 numbers")
    ap.add_argument("--kernels", action="store_true",
                    help="time engine evaluations of the formation vs the reference problem")
    ap.add_argument("--kernel-calls", action="store_true",
                    help="time each formation kernel in a compiled loop (N = first --n)")
    ap.add_argument("--python-share", action="store_true",
                    help="time per update outside the compiled nogil calls (GIL held)")
    ap.add_argument("--n", type=int, nargs="+", default=[3, 5, 10, 20])
    ap.add_argument("--updates", type=int, default=200,
                    help="timed updates for N = 3 (scaled down as 600 / N for larger N)")
    ap.add_argument("--window", type=float, default=30.0)
    ap.add_argument("--step", type=float, default=0.05)
    ap.add_argument("--speed-limit", type=float, default=None,
                    help="smooth speed saturation V, m/s (default: off, the paper's model)")
    ap.add_argument("--feed-forward", type=float, default=0.0,
                    help="leader feed-forward c in [0, 1] (default 0, the paper's model)")
    ap.add_argument("--min-airspeed", type=float, default=None,
                    help="minimum airspeed V_min, m/s, with --speed-limit (default: off)")
    ap.add_argument("--costate-step", type=float, nargs="+", default=[0.2],
                    help="AdvisorConfig.costate_step, s (0 = exact derivatives); several: "
                         "compared in the same run, case by case")
    a = ap.parse_args(argv)
    if a.gains or a.saturation or a.survey or a.kernels:
        for flag, fn in ((a.gains, gains), (a.saturation, saturation), (a.survey, survey),
                         (a.kernels, kernels)):
            if flag:
                fn()
        return
    if a.kernel_calls:
        kernel_calls(a.n[0])
        return
    if a.python_share:
        print(f"Advisor.update outside its compiled nogil calls, window {a.window:g} s, "
              f"step {a.step:g} s, saturation {a.speed_limit}, feed-forward {a.feed_forward:g}")
        print(f"{'N':>3} {'case':>7} {'update ms':>10} {'outside ms':>11} {'share':>6} "
              f"{'nogil calls':>12}")
        for n in a.n:
            m = a.updates if n <= 3 else max(20, min(a.updates, round(600 / n)))
            for active in (False, True):
                r = python_share(n, m, a.window, a.step, active, a.speed_limit, a.feed_forward)
                print(f"{r['n']:>3} {r['case']:>7} {r['total'] * 1e3:>10.3f} "
                      f"{r['outside'] * 1e3:>11.3f} {r['outside'] / r['total']:>6.0%} "
                      f"{r['calls']:>12.1f}")
        return
    rows = []
    for n in a.n:
        m = a.updates if n <= 3 else max(20, min(a.updates, round(600 / n)))
        for active in (False, True):
            for cs in a.costate_step:
                rows.append(bench(n, m, a.window, a.step, active, a.speed_limit,
                                  a.feed_forward, cs or None, a.min_airspeed))
    sat = "off" if a.speed_limit is None else f"{a.speed_limit:g} m/s"
    if a.min_airspeed is not None:
        sat += f", minimum airspeed {a.min_airspeed:g} m/s"
    print(f"Advisor.update, phase 2, window {a.window:g} s, step {a.step:g} s "
          f"({round(a.window / a.step)} RK4 steps), 1 switch per candidate, saturation {sat}, "
          f"feed-forward {a.feed_forward:g}")
    print(f"{'N':>3} {'lam dt':>6} {'case':>7} {'cand':>4} {'inside':>6} {'median ms':>10} "
          f"{'p99 ms':>8} {'x N=3':>6} {'eval ms':>8} {'update/eval':>11} {'phase 1':>7}")
    labels = list(dict.fromkeys(r["stride"] for r in rows))
    for case, cs in ((c, s) for c in ("steady", "active") for s in labels):
        sel = [r for r in rows if r["case"] == case and r["stride"] == cs]
        ref = next((r for r in sel if r["n"] == 3), sel[0])
        for r in sel:
            print(f"{r['n']:>3} {r['stride']:>6} {r['case']:>7} {r['candidates']:>4} "
                  f"{r['inside']:>6.1f} "
                  f"{r['median'] * 1e3:>10.3f} {r['p99'] * 1e3:>8.3f} "
                  f"{r['median'] / ref['median']:>6.1f} {r['eval'] * 1e3:>8.3f} "
                  f"{r['median'] / r['eval']:>11.2f} {r['restarts']:>7d}")
        if len(sel) >= 2:
            ns = np.array([r["n"] for r in sel], dtype=float)
            ts = np.array([r["median"] for r in sel])
            slope = np.polyfit(np.log(ns), np.log(ts), 1)[0]
            print(f"{case}, costate step {cs}: update time ~ N^{slope:.2f} over N = "
                  f"{int(ns[0])}..{int(ns[-1])}")
    print("inside = mean number of candidates whose optimum lies inside the window; phase 1 ="
          " updates out of phase 2 (a blown-up prediction restarted phase 1)")
    if not all(math.isfinite(r["median"]) for r in rows):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
