"""Benchmark of cosim.timing against SciPy (finite differences) and CasADi + IPOPT.

Same problems, same RK4 grid (fixed nodes t0 + k*step with every switching time inserted as a
node), same start. Problems:

* formation-1: 3 vehicles (6 states), sequence [0, 1] (one switch), 20 s, step 0.05 s;
* formation-2: the same with [0, 1, 2] (two switches);
* fishing-4: Lotka-Volterra fishing (Sager), [0, 1, 0, 1, 0] (four switches), 12 s, step 0.02 s.

Methods: this engine's cold ``optimize``; one warm Algorithm-2 update (the window slid by dt =
0.1 s from the optimum: one projected Newton step); ``scipy.optimize.minimize`` (SLSQP, ordering
constraints, 2-point finite-difference gradients of this engine's compiled cost); CasADi 3 + IPOPT
single shooting (exact derivatives by AD of the same RK4 grid, cold and warm-started on the slid
window). Times are medians of CPU time over repeats, taken after a warm-up (compilation and
CasADi graph construction excluded; the latter is reported separately).

Run:  python tools/bench_timing.py            (about a minute)
      python tools/bench_timing.py --quick    (fewer repeats)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from cosim.timing import newton_step, optimize
from cosim.timing import problems as P


def _median_time(fn, repeats):
    """Median CPU time (process time: robust on a shared machine; wall time equals it when idle,
    all the solvers here being single-threaded)."""
    times = []
    out = None
    for _ in range(repeats):
        t = time.process_time()
        out = fn()
        times.append(time.process_time() - t)
    return statistics.median(times), out


# -- CasADi models (the same equations as cosim.timing.problems) ----------------------------


def _casadi_formation(ca, data, n_vehicles):
    kp, kc, k, v, a, w = (float(d) for d in data)

    def path(t):
        return v * t, a * ca.sin(w * t)

    def f(mode, x, t):
        pe, pn = path(t)
        out = []
        for i in range(n_vehicles):
            if i == mode:
                out += [kp * (pe - x[2 * i]), kp * (pn - x[2 * i + 1])]
                continue
            se = 0
            sn = 0
            for j in range(n_vehicles):
                if j == i:
                    continue
                de = x[2 * j] - x[2 * i]
                dn = x[2 * j + 1] - x[2 * i + 1]
                r = ca.sqrt(de * de + dn * dn)
                se += (r - k) * de
                sn += (r - k) * dn
            out += [kc * se, kc * sn]
        return ca.vertcat(*out)

    def L(x, t):
        pe, pn = path(t)
        ce = sum(x[2 * i] for i in range(n_vehicles)) / n_vehicles - pe
        cn = sum(x[2 * i + 1] for i in range(n_vehicles)) / n_vehicles - pn
        return 0.5 * (ce * ce + cn * cn)

    return f, L


def _casadi_fishing(ca):
    def f(mode, x, t):
        u = float(mode)
        return ca.vertcat(
            x[0] - x[0] * x[1] - 0.4 * x[0] * u,
            -x[1] + x[0] * x[1] - 0.2 * x[1] * u,
        )

    def L(x, t):
        return (x[0] - 1) ** 2 + (x[1] - 1) ** 2

    return f, L


class CasadiShooting:
    """Single shooting on this engine's grid; parameters x0 and t0 (the horizon length fixed)."""

    def __init__(self, ca, f, L, n, seq, horizon, step):
        self.ca = ca
        M = len(seq) - 1
        x = ca.SX.sym("x", n)
        t = ca.SX.sym("t")
        h = ca.SX.sym("h")
        steps = {}
        for m in sorted(set(seq)):
            k1 = f(m, x, t)
            l1 = L(x, t)
            k2 = f(m, x + 0.5 * h * k1, t + 0.5 * h)
            l2 = L(x + 0.5 * h * k1, t + 0.5 * h)
            k3 = f(m, x + 0.5 * h * k2, t + 0.5 * h)
            l3 = L(x + 0.5 * h * k2, t + 0.5 * h)
            k4 = f(m, x + h * k3, t + h)
            l4 = L(x + h * k3, t + h)
            xn = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            dc = h / 6 * (l1 + 2 * l2 + 2 * l3 + l4)
            steps[m] = ca.Function(f"rk4_{m}", [x, t, h], [xn, dc])
        tau = ca.MX.sym("tau", M)
        x0 = ca.MX.sym("x0", n)
        t0 = ca.MX.sym("t0")
        n_base = horizon / step
        K = max(int(np.ceil(n_base - 1e-9 * n_base)), 1)
        xs = x0
        J = 0
        for kk in range(K):
            a = t0 + kk * step
            b = t0 + (kk + 1) * step if kk + 1 < K else t0 + horizon
            # Sub-step boundaries: the switching times clipped into [a, b] (zero-length
            # sub-steps are the identity), exactly the engine's grid.
            bounds = [a] + [ca.fmin(ca.fmax(tau[i], a), b) for i in range(M)] + [b]
            for i in range(M + 1):
                xs, dc = steps[seq[i]](xs, bounds[i], bounds[i + 1] - bounds[i])
                J += dc
        g = ca.vertcat(*[tau[i + 1] - tau[i] for i in range(M - 1)]) if M > 1 else ca.MX()
        nlp = {"x": tau, "p": ca.vertcat(x0, t0), "f": J, "g": g}
        opts = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.tol": 1e-12,
            "ipopt.acceptable_tol": 1e-12,
            "ipopt.sb": "yes",
        }
        self.solver = ca.nlpsol("shoot", "ipopt", nlp, opts)
        self.M = M
        self.horizon = horizon

    def solve(self, x0, t0, tau0):
        M = self.M
        r = self.solver(
            x0=tau0,
            p=np.concatenate([x0, [t0]]),
            lbx=[t0] * M,
            ubx=[t0 + self.horizon] * M,
            lbg=[0.0] * (M - 1),
            ubg=[np.inf] * (M - 1),
        )
        stats = self.solver.stats()
        return np.array(r["x"]).reshape(-1), float(r["f"]), stats["success"], stats["iter_count"]


# -- runs ------------------------------------------------------------------------------------


def _problems():
    data = P.formation_data()
    x3 = P.formation_x0(3)
    return [
        ("formation-1", P.formation(3, data=data), [0, 1], x3, 20.0, 0.05, ("formation", data)),
        ("formation-2", P.formation(3, data=data), [0, 1, 2], x3, 20.0, 0.05, ("formation", data)),
        ("fishing-4", P.fishing(), [0, 1, 0, 1, 0], np.array([0.5, 0.7]), 12.0, 0.02, ("fish",)),
    ]


def _flow(system, mode, x, t, dt, step):
    return system.evaluate([mode], [], x, t, t + dt, step, order=0).states[-1]


def _bench_problem(name, system, seq, x0, T, step, model, repeats, with_casadi):
    from scipy.optimize import minimize

    rows = []
    dt = 0.1
    M = len(seq) - 1
    tau0 = T * np.arange(1, M + 1) / (M + 1)
    optimize(system, seq, x0, 0.0, T, step=step)  # compile / load the cache

    def cold():
        system.clear_cache()  # no reuse of the previous run's last pass
        return optimize(system, seq, x0, 0.0, T, step=step)

    t_cold, sol = _median_time(cold, repeats)
    # Warm Algorithm-2 update: slide the window by dt, one projected Newton step from tau*.
    x1 = _flow(system, seq[0], x0, 0.0, dt, step)
    tau_w = np.clip(sol.tau, dt, T + dt)

    def warm():
        system.clear_cache()  # the on-line step always meets a new state and window
        return newton_step(system, seq, tau_w, x1, dt, T + dt, step)

    t_warm, st = _median_time(warm, repeats * 20)
    ref_w = optimize(system, seq, x1, dt, T + dt, tau0=tau_w, step=step, tol=1e-10)
    cold_ref = (sol.tau, sol.cost)
    warm_ref = (ref_w.tau, ref_w.cost)
    rows.append((name, "cosim optimize (cold)", sol.tau, sol.cost, t_cold, sol.nfev,
                 sol.converged, cold_ref))  # fmt: skip
    rows.append((name, "cosim Alg.2 update (warm)", st.tau, ref_w.cost, t_warm, 1, True,
                 warm_ref))  # fmt: skip

    def J(tau):
        tau = np.clip(np.sort(tau), 0.0, T)
        return system.evaluate(seq, tau, x0, 0.0, T, step, order=0).cost

    cons = [{"type": "ineq", "fun": (lambda tau, i=i: tau[i + 1] - tau[i])} for i in range(M - 1)]

    def run_scipy():
        return minimize(J, tau0, method="SLSQP", bounds=[(0.0, T)] * M, constraints=cons,
                        options={"ftol": 1e-14, "maxiter": 500})  # fmt: skip

    t_sp, rs = _median_time(run_scipy, max(1, repeats // 2))
    rows.append((name, "scipy SLSQP + FD", rs.x, rs.fun, t_sp, rs.nfev, rs.success, cold_ref))
    if with_casadi:
        import casadi as ca

        if model[0] == "formation":
            f, L = _casadi_formation(ca, model[1], 3)
        else:
            f, L = _casadi_fishing(ca)
        tb = time.perf_counter()
        cs = CasadiShooting(ca, f, L, x0.size, seq, T, step)
        t_build = time.perf_counter() - tb
        t_ca, (ctau, cJ, cok, cit) = _median_time(
            lambda: cs.solve(x0, 0.0, tau0), max(1, repeats // 2)
        )
        rows.append((name, f"casadi+ipopt (cold; build {t_build:.1f} s)", ctau, cJ, t_ca, cit,
                     cok, cold_ref))  # fmt: skip
        t_caw, (wtau, wJ, wok, wit) = _median_time(
            lambda: cs.solve(x1, dt, tau_w), max(1, repeats // 2)
        )
        rows.append((name, "casadi+ipopt (warm, slid window)", wtau, wJ, t_caw, wit, wok,
                     warm_ref))  # fmt: skip
    return rows


def run(repeats: int, with_casadi: bool, out=sys.stdout):
    rows = []
    for prob in _problems():
        rows += _bench_problem(*prob, repeats=repeats, with_casadi=with_casadi)
    _print(rows, out)
    if with_casadi:
        print("\ntargets (issue 2): CasADi cold solve / our warm update >= 50x, "
              "/ our cold solve >= 10x:", file=out)  # fmt: skip
        for name in dict.fromkeys(r[0] for r in rows):
            t = {r[1].split(" (")[0] + (" warm" if "warm" in r[1] else ""): r[4]
                 for r in rows if r[0] == name}  # fmt: skip
            ca_cold = t["casadi+ipopt"]
            print(f"  {name:<12} warm: {ca_cold / t['cosim Alg.2 update warm']:7.0f}x   "
                  f"cold: {ca_cold / t['cosim optimize']:6.0f}x", file=out)  # fmt: skip
    return rows


def _print(rows, out):
    print(
        f"{'problem':<12} {'method':<38} {'tau*':<34} {'J*':>17} {'time':>11} {'ratio':>8} "
        f"{'evals/it':>8}  agreement",
        file=out,
    )
    base = {r[0]: r[4] for r in rows if r[1].startswith("cosim optimize")}
    warm = {r[0]: r[4] for r in rows if r[1].startswith("cosim Alg.2")}
    for name, method, tau, J, t, ev, ok, (rtau, rJ) in rows:
        taus = "[" + ", ".join(f"{v:.6f}" for v in tau) + "]"
        if len(taus) > 34:
            taus = taus[:31] + "..]"
        ratio = t / (warm[name] if "warm" in method else base[name])
        dtau = float(np.max(np.abs(np.asarray(tau) - rtau) / np.maximum(np.abs(rtau), 1.0)))
        if method.startswith("cosim Alg.2"):
            info = f"vs full re-solve: dtau={np.max(np.abs(np.asarray(tau) - rtau)):.1e} s"
        else:
            info = f"ok={bool(ok)} dtau_rel={dtau:.1e} dJ_rel={abs(J - rJ) / abs(rJ):.1e}"
        unit = f"{t * 1e3:8.3f} ms"
        print(
            f"{name:<12} {method:<38} {taus:<34} {J:17.10f} {unit:>11} {ratio:7.1f}x "
            f"{ev:>8}  {info}",
            file=out,
        )


def bench_evaluate(out=sys.stdout, repeats=2000):
    """Per-evaluation cost of the compiled path (the advisor's per-tick work).

    Two switching times: 13.9 s (near the optimum) and 2 s. The costate sweep runs from tf back
    to the first switching time only (the rest is filled when ``costate`` is read), so the
    gradient and the Hessian cost more the earlier the switch. "tick" is the advisor's work per
    10 Hz tick with three vehicles: a Newton step for each of two candidates plus a stay
    evaluation (order 0).
    """
    print("\nCPU time per call (process time; the machine may be shared), compiled path:", file=out)
    for N in (3, 20):
        system = P.formation(N)
        x0 = P.formation_x0(N)
        seq = [0, 1]
        system.evaluate(seq, [13.9], x0, 0.0, 20.0, 0.05)
        reps = repeats if N == 3 else repeats // 10
        for tau in ([13.9], [2.0]):
            res = {}
            for order in (0, 1, 2):
                ts = []
                for r in range(reps):
                    tt = [tau[0] + 1e-9 * (r % 7 + 1)]  # a new point: no cached pass
                    t = time.process_time()
                    system.evaluate(seq, tt, x0, 0.0, 20.0, 0.05, order=order)
                    ts.append(time.process_time() - t)
                res[order] = statistics.median(ts)
            ts = []
            tick = []
            for r in range(reps):
                tt = [tau[0] + 1e-9 * (r % 7 + 1)]
                t = time.process_time()
                newton_step(system, seq, tt, x0, 0.0, 20.0, 0.05)
                t1 = time.process_time()
                newton_step(system, [0, 2], tt, x0, 0.0, 20.0, 0.05)
                system.evaluate([0], [], x0, 0.0, 20.0 + 1e-9 * (r % 7 + 1), 0.05, order=0)
                t2 = time.process_time()
                ts.append(t1 - t)
                tick.append(t2 - t)
            step_t = statistics.median(ts)
            print(
                f"  N={N:2d} (n={2 * N:2d}), 1 switch at {tau[0]:4.1f} s, 20 s, step 0.05 s: "
                f"cost {res[0] * 1e6:7.1f} us, +gradient {res[1] * 1e6:7.1f} us, "
                f"+Hessian {res[2] * 1e6:7.1f} us, Newton step {step_t * 1e6:7.1f} us, "
                f"tick (2 steps + stay) {statistics.median(tick) * 1e3:.3f} ms",
                file=out,
            )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    ap.add_argument("--no-casadi", action="store_true", help="skip CasADi + IPOPT")
    args = ap.parse_args(argv)
    repeats = 3 if args.quick else 7
    run(repeats, not args.no_casadi)
    bench_evaluate(repeats=300 if args.quick else 2000)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
