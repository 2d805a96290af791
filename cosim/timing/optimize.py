"""Projected Newton steps (Algorithm 1), the offline solver and the receding-horizon tracker."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cosim.timing.system import Evaluation, SwitchedSystem, _new_frozen

__all__ = [
    "NewtonStep",
    "OptimizeResult",
    "RecedingHorizonTracker",
    "TrackerUpdate",
    "newton_direction",
    "newton_step",
    "optimize",
]


def _constraints(M: int):
    """Rows a_k of the feasible set's constraints a_k . tau >= b_k, k = 0..M."""
    A = np.zeros((M + 1, M))
    if M == 0:
        return A
    A[0, 0] = 1.0
    for k in range(1, M):
        A[k, k] = 1.0
        A[k, k - 1] = -1.0
    A[M, M - 1] = -1.0
    return A


def _slacks(tau, lo, hi):
    M = tau.size
    s = np.empty(M + 1)
    s[0] = tau[0] - lo
    s[1:M] = tau[1:] - tau[:-1]
    s[M] = hi - tau[-1]
    return s


def newton_direction(gradient, hessian, tau, lo, hi, *, tight_tol=None):
    """Projected Newton direction on {lo <= tau_1 <= ... <= tau_M <= hi} (Algorithm 1, step 1).

    Constraints that hold with equality and that the step would push outward are kept active
    (switching times merged with each other or frozen at a bound); on the remaining free subspace
    the Newton system is solved with the Hessian's eigenvalues floored at a positive value when
    it is not positive definite, so the direction is always a descent direction.

    Parameters
    ----------
    gradient : (M,)
    hessian : (M, M)
    tau : (M,) feasible switching times, s
    lo, hi : float
        Bounds of the window, s.

    Returns
    -------
    direction : (M,)
        The projected Newton direction h~ (s).
    gamma : float
        Largest c <= 1 with tau + c h~ feasible (Algorithm 1, step 2).
    regularized : bool
        True when the Hessian on the free subspace was not positive definite.
    active : tuple of int
        Active constraints: 0 is tau_1 >= lo, k is tau_{k+1} >= tau_k, M is tau_M <= hi.
    """
    g = np.asarray(gradient, dtype=float)
    H = np.asarray(hessian, dtype=float)
    tau = np.asarray(tau, dtype=float)
    M = tau.size
    if M == 0:
        return np.zeros(0), 1.0, False, ()
    if tight_tol is None:
        tight_tol = 1e-12 * max(1.0, abs(hi - lo), abs(hi), abs(lo))
    if M == 1 and g.shape == (1,) and H.shape == (1, 1):
        got = _direction_1(float(g[0]), float(H[0, 0]), float(tau[0]), lo, hi, tight_tol)
        if got is not None:
            return np.array([got[0]]), got[1], got[2], got[3]
    H = 0.5 * (H + H.T)
    slack = _slacks(tau, lo, hi)
    tight = [k for k, s in enumerate(slack.tolist()) if s <= tight_tol]
    if not tight:
        return _free_newton(g, H, slack, M)
    A = _constraints(M)
    work = list(tight)

    def solve(work):
        """Newton direction on the null space of the working rows (floored eigenvalues)."""
        if work:
            # Null space of the active rows (orthonormal, via SVD).
            _, sv, vt = np.linalg.svd(A[work])
            Z = vt[int(np.sum(sv > 1e-10)) :].T
        else:
            Z = np.eye(M)
        if Z.shape[1] == 0:
            return np.zeros(M), False
        B = Z.T @ H @ Z
        w, V = np.linalg.eigh(0.5 * (B + B.T))
        floor = 1e-8 * max(1.0, float(np.max(np.abs(w))))
        reg = bool(np.any(w <= floor))
        return -Z @ (V @ ((V.T @ (Z.T @ g)) / np.maximum(np.abs(w), floor))), reg

    seen = set()
    settled = False
    for _ in range(4 * (M + 2)):
        key = frozenset(work)
        if key in seen:
            break  # cycling between working sets (possible with a modified Hessian)
        seen.add(key)
        d, regularized = solve(work)
        # A tight constraint left out of the working set must not be crossed.
        viol = [(float(A[k] @ d), k) for k in tight if k not in work and A[k] @ d < -1e-14]
        if viol:
            work.append(min(viol)[1])
            continue
        if work:
            mu, *_ = np.linalg.lstsq(A[work].T, g + H @ d, rcond=None)
            kmin = int(np.argmin(mu))
            if mu[kmin] < -1e-12 * max(1.0, float(np.max(np.abs(g)))):
                work.pop(kmin)
                continue
        settled = True
        break
    if not settled:
        # Fall back to keeping every tight constraint: feasible and still a descent direction.
        work = list(tight)
        d, regularized = solve(work)
    ad = A @ d
    gamma = 1.0
    for k in range(M + 1):
        if ad[k] < 0.0 and k not in work:
            gamma = min(gamma, max(slack[k], 0.0) / -ad[k])
    return d, float(gamma), regularized, tuple(sorted(work))


def _direction_1(g, h, t1, lo, hi, tight_tol=None):
    """newton_direction for one switching time (the on-line case), in plain floats (the same
    IEEE operations as the array code): (d, gamma, regularized, active) with d a float, or
    None when both bounds are tight (the general code decides)."""
    if tight_tol is None:
        tight_tol = 1e-12 * max(1.0, abs(hi - lo), abs(hi), abs(lo))
    s0 = t1 - lo
    s1 = hi - t1
    h = 0.5 * (h + h)
    free0 = s0 > tight_tol
    free1 = s1 > tight_tol
    if free0 and free1:
        return _free_newton_1(g, h, s0, s1)
    if free0 != free1:
        return _bound_newton_1(g, h, s0, s1, 1 if free0 else 0)
    return None


def _free_newton_1(g, h, s0, s1):
    """_free_newton for one switching time with slacks s0 = tau - lo, s1 = hi - tau, on
    floats (d a float)."""
    floor = 1e-8 * max(1.0, abs(h))
    d = -g / max(abs(h), floor)
    gamma = 1.0
    # constraint rows a_0 = +1 (tau >= lo) and a_1 = -1 (tau <= hi)
    if d < 0.0:
        gamma = min(gamma, max(float(s0), 0.0) / -d)
    elif -d < 0.0:
        gamma = min(gamma, max(float(s1), 0.0) / d)
    return d, float(gamma), bool(h <= floor), ()


def _bound_newton_1(g, h, s0, s1, k):
    """newton_direction for one switching time resting on bound k (0: tau = lo, 1: tau = hi),
    on floats: the working-set iteration below reduced to its two outcomes. The bound stays
    active (no step) unless its multiplier (g at lo, -g at hi) is negative, i.e. the cost
    falls moving inwards; then the free Newton step, kept inside the other bound."""
    mu = g if k == 0 else -g
    if not mu < -1e-12 * max(1.0, abs(g)):
        return 0.0, 1.0, False, (k,)
    d, gamma, reg, _ = _free_newton_1(g, h, s0, s1)
    if (d if k == 0 else -d) < -1e-14:  # a regularised step that still points outwards
        return 0.0, 1.0, False, (k,)
    return d, gamma, reg, ()


def _free_newton(g, H, slack, M):
    """newton_direction when no constraint is tight (the common on-line case): no projection."""
    if M == 1:
        d, gamma, reg, active = _free_newton_1(float(g[0]), float(H[0, 0]), slack[0], slack[1])
        return np.array([d]), gamma, reg, active
    else:
        w, V = np.linalg.eigh(H)
        floor = 1e-8 * max(1.0, float(np.max(np.abs(w))))
        reg = bool(np.any(w <= floor))
        d = -(V @ ((V.T @ g) / np.maximum(np.abs(w), floor)))
    gamma = 1.0
    # Constraint k: slack_k + (a_k . d) gamma >= 0, a_0 = e_0, a_k = e_k - e_{k-1}, a_M = -e_M.
    dd = d.tolist()
    ad = [dd[0]] + [dd[k] - dd[k - 1] for k in range(1, M)] + [-dd[M - 1]]
    for k in range(M + 1):
        if ad[k] < 0.0:
            gamma = min(gamma, max(float(slack[k]), 0.0) / -ad[k])
    return d, float(gamma), bool(reg), ()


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


def _project(tau, lo, hi):
    """Nearest point of the feasible set in the max-norm sense used here: sort, then clip."""
    tau = np.asarray(tau, dtype=float)
    if tau.ndim == 1 and tau.size <= 8:
        # The on-line case (a few switching times): plain Python, the same values as NumPy's.
        tl = tau.tolist()
        if all(v == v for v in tl):  # NaN: NumPy's semantics below
            return np.array([min(max(v, lo), hi) for v in sorted(tl)], dtype=float)
    return np.clip(np.sort(tau), lo, hi)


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


@dataclass(frozen=True)
class TrackerUpdate:
    """What one tracker update produced.

    Attributes
    ----------
    t : float, current time, s.
    tau : (M,) switching times after the update, s.
    phase : int, 1 (converging on [t, T]) or 2 (sliding window [t, t + T_s]).
    window : (float, float), the horizon used for this update, s.
    cost : float, predicted cost over the window at the old tau.
    step_norm : float, max |h| of the step taken, s.
    switch_due : bool, the first switching time has reached t (suggest switching now).
    entered_phase2 : bool, phase 1 converged at this update.
    restarted : bool, phase 1 ran out of horizon without converging and was restarted.
    evaluation : Evaluation over the window at the old tau (predicted trajectory, costate).
    """

    t: float
    tau: np.ndarray
    phase: int
    window: tuple[float, float]
    cost: float
    step_norm: float
    switch_due: bool
    entered_phase2: bool
    restarted: bool
    evaluation: Evaluation


class RecedingHorizonTracker:
    """Algorithm 2 with its phase-1 start (paper §III-A): tau(t) kept locally optimal on-line.

    Phase 1 (after :meth:`reset` at clock t_r): one projected Newton step per update on the
    horizon [t, T] with T = t_r + ``horizon``, until the step is below ``tol``. Then, at t0 =
    the current time, T_s = T - t0 and phase 2 takes one step per update on [t, t + T_s].

    ``update(t, x)`` takes the current time and state; the paper's step at t uses the window
    starting at t + dt with the predicted state there, which is this update called at t + dt
    with the state then. A switching time that the window start has passed is clipped to t;
    ``switch_due`` reports it.

    Parameters
    ----------
    system : SwitchedSystem
    sequence : sequence of int (M+1,), the first entry the running mode.
    horizon : float, T - t_r, s.
    step : float, RK4 step, s.
    tol : float, phase-1 convergence threshold on the Newton step, s.
    """

    def __init__(
        self,
        system: SwitchedSystem,
        sequence: Sequence[int],
        horizon: float,
        *,
        step: float = 1e-3,
        tol: float = 1e-6,
    ):
        if not (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0):
            raise ValueError(f"horizon must be a positive number of seconds, got {horizon!r}")
        if not (isinstance(step, (int, float)) and math.isfinite(step) and step > 0):
            raise ValueError(f"step must be > 0, got {step!r}")
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be > 0, got {tol!r}")
        seq = [int(s) for s in sequence]
        if not seq:
            raise ValueError("sequence must name at least one mode")
        self.system = system
        self.sequence = seq
        self.horizon = float(horizon)
        self.step = float(step)
        self.tol = float(tol)
        self.phase = 0
        self.tau = np.zeros(len(seq) - 1)
        self.T_end = math.nan
        self.T_s = math.nan
        self.t0 = math.nan
        self.t = math.nan

    def reset(self, t: float, tau0=None, sequence: Sequence[int] | None = None) -> None:
        """Restart phase 1 at clock ``t`` (pilot action), optionally with a new sequence/tau0."""
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        if sequence is not None:
            seq = [int(s) for s in sequence]
            if not seq:
                raise ValueError("sequence must name at least one mode")
            self.sequence = seq
        M = len(self.sequence) - 1
        self.T_end = float(t) + self.horizon
        if tau0 is None:
            tau0 = t + self.horizon * np.arange(1, M + 1) / (M + 1)
        tau0 = np.asarray(tau0, dtype=float).reshape(-1)
        if tau0.size != M:
            raise ValueError(f"tau0 has {tau0.size} entries, the sequence needs {M}")
        self.tau = _project(tau0, t, self.T_end)
        self.phase = 1
        self.t = float(t)
        self.t0 = math.nan
        self.T_s = math.nan

    def window(self, t: float) -> tuple[float, float]:
        """The horizon an update at time t uses, s."""
        if self.phase == 1:
            return float(t), self.T_end
        return float(t), float(t) + self.T_s

    def update(self, t: float, x) -> TrackerUpdate:
        """One step at time t with state x (n,); returns the new tau and whether a switch is due."""
        if self.phase == 0:
            raise ValueError("call reset(t) before update()")
        if not math.isfinite(t) or t < self.t:
            raise ValueError(f"t must be finite and not earlier than the last update {self.t}")
        restarted = False
        lo, hi = self.window(t)
        if self.phase == 1 and hi - lo < 2 * self.step:
            # Phase 1 used up its horizon without converging: start it again from here.
            self.T_end = float(t) + self.horizon
            lo, hi = self.window(t)
            restarted = True
        tau = _project(self.tau, lo, hi)
        st = newton_step(self.system, self.sequence, tau, x, lo, hi, self.step)
        self.tau = st.tau
        self.t = float(t)
        entered = False
        if self.phase == 1 and st.step_norm <= self.tol:
            self.phase = 2
            self.t0 = float(t)
            self.T_s = self.T_end - self.t0
            entered = True
        due = bool(self.tau.size and self.tau[0] - t <= max(self.tol, 1e-9))
        return TrackerUpdate(
            t=float(t),
            tau=self.tau.copy(),
            phase=1 if (self.phase == 1 or entered) else 2,
            window=(lo, hi),
            cost=st.evaluation.cost,
            step_norm=st.step_norm,
            switch_due=due,
            entered_phase2=entered,
            restarted=restarted,
            evaluation=st.evaluation,
        )

    def switch_taken(self) -> None:
        """The pilot switched to the next mode: drop the first switching time and mode."""
        if len(self.sequence) < 2:
            raise ValueError("no switching time left to take")
        self.sequence = self.sequence[1:]
        self.tau = self.tau[1:].copy()
