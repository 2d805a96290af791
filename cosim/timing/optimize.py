"""Projected Newton steps (Algorithm 1) and the offline solver with its line search."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cosim.timing.direction import (
    _constraints,
    _direction_1,
    _project,
    _slacks,
    newton_direction,
)
from cosim.timing.system import Evaluation, SwitchedSystem, _new_frozen

__all__ = ["NewtonStep", "OptimizeResult", "newton_direction", "newton_step", "optimize"]


@dataclass(frozen=True)
class NewtonStep:
    """One projected Newton step (Algorithm 1, steps 1-3).

    Attributes
    ----------
    tau : (M,) the new switching times tau + gamma h~, s.
    direction : (M,) the projected Newton direction h~, s.
    gamma : float, the step length taken (largest feasible <= 1).
    step_norm : float, max |gamma h~|, s.
    regularized : bool, the Hessian was not positive definite on the free set.
    active : tuple of int, active constraints (see ``newton_direction``).
    evaluation : Evaluation at the old tau (cost, gradient, Hessian, trajectory).
    """

    tau: np.ndarray
    direction: np.ndarray
    gamma: float
    step_norm: float
    regularized: bool
    active: tuple[int, ...]
    evaluation: Evaluation



def newton_step(
    system: SwitchedSystem,
    sequence: Sequence[int],
    tau,
    x0,
    t0: float,
    tf: float,
    step: float = 1e-3,
    *,
    prefix: Evaluation | None = None,
    coarse: int = 0,
    hessian=None,
) -> NewtonStep:
    """One on-line step of Algorithm 1 on the horizon [t0, tf] (no line search).

    ``tau`` must be feasible (sorted, inside [t0, tf]); an on-line caller whose window moved
    past a switching time clips it first (``RecedingHorizonTracker`` does). The evaluation at
    the old tau is returned with the step, so cost and trajectory come for free. ``prefix``:
    a single-mode evaluation sharing the forward pass up to tau_1; ``coarse``: derivatives from
    the coarse costate (both as in ``SwitchedSystem.evaluate``). ``hessian``: an (M, M) matrix
    to step with instead of evaluating one (a chord step: an earlier step's Hessian, which an
    on-line tracker may reuse while the problem drifts slowly; the evaluation then has
    ``hessian`` None).
    """
    order = 2 if hessian is None else 1
    ev = system.evaluate(sequence, tau, x0, t0, tf, step, order=order, prefix=prefix,
                         coarse=coarse)
    H = ev.hessian if hessian is None else np.asarray(hessian, dtype=float)
    M = ev.tau.size
    if H.shape != (M, M):
        raise ValueError(f"hessian must be ({M}, {M}), got {H.shape}")
    lo, hi = ev.t0, ev.tf
    got = None
    if M == 1:  # the on-line case, in floats (the same IEEE operations as the array code)
        got = _direction_1(float(ev.gradient[0]), float(H[0, 0]), float(ev.tau[0]), lo, hi)
    if got is not None:
        d1, gamma, reg, active = got
        s1 = gamma * d1
        v = float(ev.tau[0]) + s1
        d = np.array([d1])
        new = np.array([min(max(v, lo), hi)]) if v == v else _project(np.array([v]), lo, hi)
        norm = abs(s1) if s1 == s1 else math.nan
    else:
        d, gamma, reg, active = newton_direction(ev.gradient, H, ev.tau, lo, hi)
        new = ev.tau + gamma * d
        new = _project(new, lo, hi)  # removes rounding outside the set
        steps = [abs(v) for v in (gamma * d).tolist()]
        norm = (max(steps) if all(v == v for v in steps) else math.nan) if steps else 0.0
    return _new_frozen(NewtonStep, {
        "tau": new, "direction": d, "gamma": gamma, "step_norm": norm, "regularized": reg,
        "active": active, "evaluation": ev,
    })  # fmt: skip


@dataclass(frozen=True)
class OptimizeResult:
    """Result of :func:`optimize` (shaped like ``scipy.optimize.OptimizeResult``).

    Attributes
    ----------
    tau : (M,) optimal switching times, s.
    cost : float, J(tau).
    gradient : (M,) dJ/dtau at tau.
    hessian : (M, M) d2J/dtau2 at tau.
    iterations : int, Newton iterations (also ``nit``).
    converged : bool (also ``success``).
    status : int, 0 converged, 1 iteration limit, 2 line search failed.
    message : str
    nfev, njev, nhev : int, forward, costate and Hessian passes used.
    evaluation : Evaluation at tau.
    """

    tau: np.ndarray
    cost: float
    gradient: np.ndarray
    hessian: np.ndarray
    iterations: int
    converged: bool
    status: int
    message: str
    nfev: int
    njev: int
    nhev: int
    evaluation: Evaluation

    @property
    def success(self) -> bool:
        return self.converged

    @property
    def nit(self) -> int:
        return self.iterations

    @property
    def x(self) -> np.ndarray:
        return self.tau

    @property
    def fun(self) -> float:
        return self.cost


def optimize(
    system: SwitchedSystem,
    sequence: Sequence[int],
    x0,
    t0: float,
    tf: float,
    tau0=None,
    step: float = 1e-3,
    tol: float = 1e-8,
    *,
    max_iter: int = 100,
) -> OptimizeResult:
    """Optimal switching times by projected Newton with an Armijo line search (phase 1 offline).

    Parameters
    ----------
    system : SwitchedSystem
    sequence : sequence of int (M+1,)
    x0 : (n,) state at t0
    t0, tf : float, horizon, s
    tau0 : (M,), optional
        Start; default evenly spaced in (t0, tf). Unsorted or out-of-range starts are rejected.
    step : float or (step, near, far_step), RK4 step, s (SwitchedSystem.evaluate)
    tol : float
        Converged when the projected Newton step is below ``tol`` seconds (max-norm).
    max_iter : int

    Returns
    -------
    OptimizeResult
        Non-convergence is reported in ``status``/``message``, not raised.
    """
    if not (isinstance(tol, (int, float)) and tol > 0 and math.isfinite(tol)):
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 0):
        raise ValueError(f"max_iter must be a non-negative integer, got {max_iter!r}")
    M = len(sequence) - 1 if hasattr(sequence, "__len__") else -1
    if tau0 is None and M >= 0:
        tau0 = t0 + (tf - t0) * np.arange(1, M + 1) / (M + 1) if M > 0 else np.zeros(0)
    counts0 = (system.nfev, system.njev, system.nhev)
    ev = system.evaluate(sequence, tau0, x0, t0, tf, step, order=2)
    seq = ev.sequence
    tau = ev.tau
    status, message = 1, f"iteration limit ({max_iter}) reached"
    it = 0
    escapes = 0
    while True:
        d, gamma_max, _, _ = newton_direction(ev.gradient, ev.hessian, tau, t0, tf)
        slope = float(ev.gradient @ d) if d.size else 0.0
        # The step is below tol, or the model predicts no decrease beyond rounding of J.
        flat = -slope <= 1e-16 * max(1.0, abs(ev.cost))
        if d.size == 0 or float(np.max(np.abs(d))) <= tol or flat:
            if it < max_iter and escapes < 2 * len(seq) + 2:
                esc = _escape(system, ev, t0, tf, step)
                if esc is not None:
                    escapes += 1
                    it += 1
                    tau, ev = esc
                    continue
            status, message = 0, "converged: projected Newton step below tol"
            break
        if it >= max_iter:
            break
        it += 1
        got = _line_search(system, ev, d, gamma_max, slope, t0, tf, step, tol)
        if got is None and escapes < 2 * len(seq) + 2:
            got = _escape(system, ev, t0, tf, step)
            escapes += got is not None
        if got is None:
            # No decrease along d at a resolution finer than tol: at the optimum to within
            # rounding of the cost, or the model is inconsistent there.
            if float(np.max(np.abs(gamma_max * d))) <= 1e3 * tol:
                status, message = 0, "converged: no further decrease at the scale of tol"
            elif -slope <= 1e-10 * max(1.0, abs(ev.cost)):
                status = 0
                message = "converged: stationary, the predicted decrease is at rounding level"
            else:
                status, message = 2, "line search failed to decrease the cost"
            break
        tau, ev = got
    return OptimizeResult(
        tau=ev.tau.copy(),
        cost=ev.cost,
        gradient=ev.gradient,
        hessian=ev.hessian,
        iterations=it,
        converged=status == 0,
        status=status,
        message=message,
        nfev=system.nfev - counts0[0],
        njev=system.njev - counts0[1],
        nhev=system.nhev - counts0[2],
        evaluation=ev,
    )


def _line_search(system, ev, d, gamma, slope, t0, tf, step, tol):
    """Armijo backtracking from gamma; returns (tau, evaluation with Hessian) or None."""
    for _ in range(60):
        trial = _project(ev.tau + gamma * d, t0, tf)
        evt = system.evaluate(ev.sequence, trial, ev.x0, t0, tf, step, order=0)
        if evt.cost <= ev.cost + 1e-4 * gamma * slope and evt.cost < ev.cost:
            return trial, system.evaluate(ev.sequence, trial, ev.x0, t0, tf, step, order=2)
        if float(np.max(np.abs(gamma * d))) <= 0.01 * tol:
            return None
        gamma *= 0.5
    return None


def _escape(system, ev, t0, tf, step):
    """Leave a stationary point that is not a local minimum; returns (tau, evaluation) or None.

    Two cases the Newton iteration cannot leave by itself:

    * a mode squeezed to zero length between two equal modes (..., c, j, c, ...): the cost does
      not depend on where the empty interval sits, so it is moved to the minimum of the
      insertion gradient of j over the stretch where c runs, when that is negative (mode
      insertion, as the paper prescribes for restarts);
    * negative curvature along a feasible direction with no gradient along it (e.g. the last
      switching time at tf, where the costate and hence the gradient vanish).
    """
    seq, tau = ev.sequence, ev.tau
    M = tau.size
    if M == 0:
        return None
    tight = 1e-12 * max(1.0, abs(tf - t0), abs(tf))
    scale = max(1.0, abs(ev.cost))
    for i in range(M - 1):
        if tau[i + 1] - tau[i] > tight or seq[i] != seq[i + 2]:
            continue
        lo = tau[i - 1] if i > 0 else t0
        hi = tau[i + 2] if i + 2 < M else tf
        dins = ev.insertion_gradient(seq[i + 1])
        mask = (ev.times > lo) & (ev.times < hi)
        if not np.any(mask):
            continue
        k = int(np.argmin(np.where(mask, dins, np.inf)))
        if dins[k] < -1e-10 * scale / max(tf - t0, 1e-300):
            new = tau.copy()
            # Open the interval a little so the ordering is strict; the Newton steps take over.
            w = min(1e-6 * (tf - t0), 0.5 * (hi - lo))
            s = min(max(ev.times[k], lo + w), hi - w)
            new[i], new[i + 1] = s - 0.5 * w, s + 0.5 * w
            return new, system.evaluate(seq, new, ev.x0, t0, tf, step, order=2)
    H = 0.5 * (ev.hessian + ev.hessian.T)
    w, V = np.linalg.eigh(H)
    floor = 1e-8 * max(1.0, float(np.max(np.abs(w))))
    A = _constraints(M)
    slack = _slacks(tau, t0, tf)
    for kk in range(M):
        if w[kk] >= -floor:
            break
        v = V[:, kk]
        for sign in (1.0, -1.0) if float(ev.gradient @ V[:, kk]) <= 0 else (-1.0, 1.0):
            dvec = sign * v
            ad = A @ dvec
            if np.any((slack <= tight) & (ad < -1e-12)):
                continue
            room = [slack[c] / -ad[c] for c in range(M + 1) if ad[c] < -1e-12]
            gamma = min(room) if room else abs(tf - t0)
            if gamma <= tight:
                continue
            for _ in range(40):
                trial = _project(tau + gamma * dvec, t0, tf)
                evt = system.evaluate(seq, trial, ev.x0, t0, tf, step, order=0)
                if evt.cost < ev.cost - 1e-14 * scale:
                    return trial, system.evaluate(seq, trial, ev.x0, t0, tf, step, order=2)
                gamma *= 0.5
    return None

