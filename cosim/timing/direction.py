"""The projected Newton direction on the ordered switching times (Algorithm 1, steps 1-2).

The feasible set {lo <= tau_1 <= ... <= tau_M <= hi}: its constraints, the active-set
direction, the step length that keeps it, and the projection onto it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["newton_direction"]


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



def _project(tau, lo, hi):
    """Nearest point of the feasible set in the max-norm sense used here: sort, then clip."""
    tau = np.asarray(tau, dtype=float)
    if tau.ndim == 1 and tau.size <= 8:
        # The on-line case (a few switching times): plain Python, the same values as NumPy's.
        tl = tau.tolist()
        if all(v == v for v in tl):  # NaN: NumPy's semantics below
            return np.array([min(max(v, lo), hi) for v in sorted(tl)], dtype=float)
    return np.clip(np.sort(tau), lo, hi)

