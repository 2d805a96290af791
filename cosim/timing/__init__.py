"""Switching-time optimisation for switched systems (paper §III, Algorithms 1 and 2).

Generic: nothing here knows about UAVs. Full notes: docs/timing.md.

Plain callables::

    from cosim.timing import Mode, SwitchedSystem, optimize
    # f(x, t) -> (n,), dfdx(x, t) -> (n, n); L(x, t) -> float, Lx -> (n,), Lxx -> (n, n)
    system = SwitchedSystem(modes=[Mode(f, dfdx), Mode(g, dgdx)],
                            cost=L, cost_grad=Lx, cost_hess=Lxx,   # cost_hess optional
                            n_states=None)                         # optional size check
    # Mode(f, dfdx, fxx=None, ft=None, vjp=None): fxx(x, t, lam, u, v) -> lam . f_xx[u, v];
    #   ft(x, t) -> (n,); vjp(x, t, v) -> (n,) = v . dfdx(x, t)
    ev = system.evaluate(sequence, tau, x0, t0, tf, step=1e-3)      # order=2 by default
    ev = system.evaluate(sequence, tau, x0, t0, tf, step, prefix=stay)  # stay: the single mode
    #   sequence[0] from the same x0, t0, step: its forward pass up to tau_1 is shared
    ev.cost, ev.gradient, ev.hessian          # float, (M,), (M, M)
    ev.times, ev.states, ev.costate, ev.modes # (K+1,), (K+1, n), (K+1, n), (K,): the trajectory
    ev.insertion_gradient(j)                  # (K+1,) d(s) = lam(s) (f_j - f_c)(x(s), s)
    ev.best_insertion(j)                      # (s, d(s)) at the minimum over the horizon
    sol = optimize(system, sequence, x0, t0, tf, tau0=None, step=1e-3, tol=1e-8)
    sol.tau, sol.cost, sol.gradient, sol.iterations, sol.converged   # + success, status, message,
                                                                     #   nit, nfev, njev, nhev

Compiled fast path (numba ``@njit(cache=True, nogil=True)`` kernels; ``data`` a 1-D float64 array
the caller owns and may change in place between evaluations)::

    system = SwitchedSystem.from_kernels(n_states, n_modes, rhs=rhs, jac=jac, cost=cost,
                                         cost_grad=cost_grad, cost_hess=cost_hess,
                                         fxx=None, ft=None, vjp=None, data=data)
    rhs(mode: int64, x: f8[:], t: f8, data: f8[:], out: f8[:]) -> None       # out[:] = f_mode(x, t)
    jac(mode: int64, x: f8[:], t: f8, data: f8[:], out: f8[:, :]) -> None    # out = df_mode/dx
    cost(x: f8[:], t: f8, data: f8[:]) -> f8                                 # L(x, t)
    cost_grad(x: f8[:], t: f8, data: f8[:], out: f8[:]) -> None              # L_x
    cost_hess(x: f8[:], t: f8, data: f8[:], out: f8[:, :]) -> None           # L_xx
    fxx(mode, x, t, data, lam: f8[:], u: f8[:], v: f8[:]) -> f8  # lam . f_xx[u, v] (optional)
    ft(mode, x, t, data, out: f8[:]) -> None                     # partial f / partial t (optional)
    vjp(mode, x, t, data, v: f8[:], out: f8[:]) -> None          # out[:] = v . df/dx (optional)

Both paths run the same algorithm source (cosim/timing/_engine.py): jitted for kernels, plain
Python for callables. ``system.nfev/njev/nhev`` count passes; ``system.clear_cache()`` forgets the
kept forward pass. One SwitchedSystem per thread (it owns its work buffers).

On-line use (Algorithms 1 and 2)::

    st = newton_step(system, sequence, tau, x0, t0, tf, step, prefix=None)  # one Newton step
    st.tau, st.direction, st.gamma, st.step_norm, st.evaluation
    d, gamma, regularized, active = newton_direction(g, H, tau, lo, hi)
    trk = RecedingHorizonTracker(system, sequence, horizon=T, step=0.05, tol=1e-6)
    trk.reset(t, tau0=None)              # phase 1 on [t, t + T] (pilot action: call again)
    up = trk.update(t, x)                # one step; up.tau, up.phase, up.switch_due, up.window,
                                         # up.evaluation (predicted trajectory on the window)
    trk.switch_taken()                   # the pilot switched: drop the first switching time

Errors: bad input (unsorted or out-of-range tau, wrong lengths, unknown mode index, step <= 0,
non-finite numbers) and non-finite state/cost/costate during integration (the message names the
time) raise ValueError. Non-convergence is reported in the result, not raised.
"""

from cosim.timing.direction import newton_direction
from cosim.timing.optimize import NewtonStep, OptimizeResult, newton_step, optimize
from cosim.timing.system import Evaluation, Mode, SwitchedSystem
from cosim.timing.tracker import RecedingHorizonTracker, TrackerUpdate

__all__ = [
    "Evaluation",
    "Mode",
    "NewtonStep",
    "OptimizeResult",
    "RecedingHorizonTracker",
    "SwitchedSystem",
    "TrackerUpdate",
    "newton_direction",
    "newton_step",
    "optimize",
]
