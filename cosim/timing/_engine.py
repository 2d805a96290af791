"""The numerical core: forward RK4, costate, Hessian, insertion gradient — written once.

Why one long file: the templates below are bound together, as one set (:func:`bind` copies
every template with one globals namespace), so they live in one module.

The functions below are *templates*: they call the model through the module-level names
``rhs, jac, cost, cost_grad, cost_hess, fxx, ft, vjp`` (kernel signatures in the package
docstring) and the flags ``HAS_FXX, HAS_FT, HAS_VJP``. :func:`bind` makes a copy of every template
whose globals point at one concrete kernel set:

* compiled kernels (numba dispatchers): the copies are jitted with ``cache=True, nogil=True``; the
  kernels are inlined like any global jitted callee, and the copies get a qualified name derived
  from the kernels' identity and source stamps, so numba's on-disk cache keeps one entry per kernel
  set and a second process loads instead of compiling;
* plain Python callables (wrapped in adapters with the same signatures): the copies run as plain
  Python — the same source, slower.

Why not pass the kernels as arguments: measured with numba 0.60-0.68, first-class function
arguments with an explicit signature cache across processes but cost 15-70 us per call to unbox,
and dispatcher-typed arguments are not found in the cache by a new process (it recompiles). Binding
globals costs under 1 us per call and caches.

Grid: the nodes ``t0 + k*step`` for k <= k1, then ``t1 + m*far`` with t1 = t0 + k1*step (a
grid that coarsens along the horizon; k1 = 0 and far = step: one step throughout), the last node
``tf``, merged with the switching times, so every ``tau_i`` is a node (zero-length steps where
switching times coincide with each other or a node).
Status codes returned by the templates: 0 ok, 1 non-finite state or cost, 2 non-finite costate,
3 non-finite Hessian; the accompanying time says where.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import sys
import types as _pytypes

import numpy as np

# Placeholders so the module imports and linters see the names; bind() replaces them.
rhs = jac = cost = cost_grad = cost_hess = fxx = ft = vjp = None
HAS_FXX = False
HAS_FT = False
HAS_VJP = False

# Relative steps of the central differences used when a model gives no f_xx or f_t: about the
# cube root of machine epsilon, which balances truncation and rounding error.
FD_REL = 6e-6


def _base_steps(t0, tf, step, k1, far):
    """(k_base, k1, t1) of _grid's base nodes on [t0, tf]: their number of steps, how many of
    them are fine steps (all of them where tf <= t0 + k1 step), and t1 = t0 + k1 step (k1 as
    given), where the far steps start. With :func:`_base_node` the grid's walk, which
    cosim.formation's path table takes its times from too."""
    t1 = t0 + k1 * step
    n_far = (tf - t1) / far
    tol = 1e-9 * (k1 + n_far)   # a last step shorter than this fraction of one is dropped
    if n_far > tol:
        k_base = k1 + math.ceil(n_far - tol)
    else:
        n_base = (tf - t0) / step
        k_base = math.ceil(n_base - 1e-9 * n_base)
        k1 = k_base
    if k_base < 1:
        k_base = 1
    return k_base, k1, t1


def _base_node(k, k_base, k1, t0, t1, tf, step, far):
    """Time of _grid's base node k, 1 <= k <= k_base ((k_base, k1, t1) of _base_steps):
    t0 + k step up to k1, then t1 + (k - k1) far, the last tf."""
    if k == k_base:
        return tf
    if k <= k1:
        return t0 + k * step
    return t1 + (k - k1) * far


def _grid(seq, tau, t0, tf, step, k1, far, T, modes, node_tau):
    """Fill the grid T (nodes), modes (per step) and node_tau; return the number of steps K.

    Base nodes t0 + k step up to k = k1, then t1 + m far (t1 = t0 + k1 step), the last tf
    (where tf <= t1: t0 + k step throughout). k1 = 0 and far = step give t0 + k step exactly.
    The walk is _base_steps and _base_node, shared with cosim.formation's path table."""
    M = tau.shape[0]
    k_base, k1, t1 = _base_steps(t0, tf, step, k1, far)
    K = 0
    i = 0
    seg = 0
    T[0] = t0
    for k in range(1, k_base + 1):
        b = _base_node(k, k_base, k1, t0, t1, tf, step, far)
        while i < M and tau[i] <= b:
            K += 1
            T[K] = tau[i]
            node_tau[i] = K
            modes[K - 1] = seq[seg]
            seg += 1
            i += 1
        K += 1
        T[K] = b
        modes[K - 1] = seq[seg]
    return K


def _forward(x0, data, T, modes, K, X, KS, JC, j0):
    """RK4 of the state and of the running cost (as an extra state). Returns (status, J, t_bad).

    Starts at step ``j0``: X[:j0 + 1] and JC[:j0 + 1] are given (a shared prefix, see
    :func:`_evaluate`); JC[j] is the running cost at node j (the partial sums of J).
    The hot loops copy rows into small work vectors instead of passing views of the big
    buffers: each numba view costs reference-count updates, which dominated at n = 6.
    """
    n = x0.shape[0]
    x = np.empty(n)
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    xs = np.empty(n)
    if j0 == 0:
        for i in range(n):
            x[i] = x0[i]
            X[0, i] = x0[i]
        J = 0.0
        JC[0] = 0.0
    else:
        for i in range(n):
            x[i] = X[j0, i]
        J = JC[j0]
    for j in range(j0, K):
        t = T[j]
        h = T[j + 1] - t
        m = modes[j]
        if h == 0.0:
            for i in range(n):
                X[j + 1, i] = x[i]
            JC[j + 1] = J
            continue
        rhs(m, x, t, data, k1)
        l1 = cost(x, t, data)
        for i in range(n):
            xs[i] = x[i] + 0.5 * h * k1[i]
        rhs(m, xs, t + 0.5 * h, data, k2)
        l2 = cost(xs, t + 0.5 * h, data)
        for i in range(n):
            xs[i] = x[i] + 0.5 * h * k2[i]
        rhs(m, xs, t + 0.5 * h, data, k3)
        l3 = cost(xs, t + 0.5 * h, data)
        for i in range(n):
            xs[i] = x[i] + h * k3[i]
        rhs(m, xs, t + h, data, k4)
        l4 = cost(xs, t + h, data)
        check = 0.0
        for i in range(n):
            # Stage derivatives kept for the backward pass (saves three rhs calls per step).
            KS[j, 0, i] = k1[i]
            KS[j, 1, i] = k2[i]
            KS[j, 2, i] = k3[i]
            x[i] = x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            X[j + 1, i] = x[i]
            check += x[i]
        dJ = h / 6.0 * (l1 + 2.0 * l2 + 2.0 * l3 + l4)
        J += dJ
        JC[j + 1] = J
        check += dJ
        if not math.isfinite(check):
            return 1, J, T[j + 1]
    return 0, J, 0.0


def _vecmat(v, A, out):
    """out = v A (v a row vector)."""
    n = v.shape[0]
    for k in range(n):
        out[k] = 0.0
    _vecmat_acc(v, A, out)


def _vecmat_acc(v, A, out):
    """out += v A, each out[k] summing v[i] A[i, k] in ascending i (the order of a plain column
    dot product, so results are bit-identical to it; no reassociation, no fastmath).

    Large n: a row-wise sweep, whose inner loop runs along contiguous rows and vectorises (2.5x
    at n = 40); small n: four columns at a time, four independent add chains (2x at n = 6).
    """
    n = v.shape[0]
    if n >= 16:
        for i in range(n):
            c = v[i]
            for k in range(n):
                out[k] += c * A[i, k]
        return
    k = 0
    while k + 4 <= n:
        s0 = out[k]
        s1 = out[k + 1]
        s2 = out[k + 2]
        s3 = out[k + 3]
        for i in range(n):
            c = v[i]
            s0 += c * A[i, k]
            s1 += c * A[i, k + 1]
            s2 += c * A[i, k + 2]
            s3 += c * A[i, k + 3]
        out[k] = s0
        out[k + 1] = s1
        out[k + 2] = s2
        out[k + 3] = s3
        k += 4
    while k < n:
        s = out[k]
        for i in range(n):
            s += v[i] * A[i, k]
        out[k] = s
        k += 1


def _cost_t(x, t, data):
    """Partial L / partial t by a central difference (no kernel gives it; used at switches only)."""
    d = FD_REL * max(1.0, abs(t))
    return (cost(x, t + d, data) - cost(x, t - d, data)) / (2.0 * d)


def _step_tangent(m, x, t, h, dt, dh, data, dx, w):
    """Derivative of one RK4 step (state and running cost) along a move (dt, dh) of its start
    time and length. Writes d x_next into dx and returns d c_next. w: (12, n) scratch."""
    n = x.shape[0]
    k1 = w[0]
    k2 = w[1]
    k3 = w[2]
    k4 = w[3]
    dk1 = w[4]
    dk2 = w[5]
    dk3 = w[6]
    dk4 = w[7]
    y = w[8]
    dy = w[9]
    r = w[10]
    r2 = w[11]
    A = np.empty((n, n))
    Lx = np.empty(n)
    cs = (0.0, 0.5, 0.5, 1.0)
    dc = 0.0
    c_sum = 0.0
    for s in range(4):
        ts = t + cs[s] * h
        dts = dt + cs[s] * dh
        if s == 0:
            for i in range(n):
                y[i] = x[i]
                dy[i] = 0.0
        else:
            kp = k1 if s == 1 else (k2 if s == 2 else k3)
            dkp = dk1 if s == 1 else (dk2 if s == 2 else dk3)
            for i in range(n):
                y[i] = x[i] + cs[s] * h * kp[i]
                dy[i] = cs[s] * (dh * kp[i] + h * dkp[i])
        ks = k1 if s == 0 else (k2 if s == 1 else (k3 if s == 2 else k4))
        dks = dk1 if s == 0 else (dk2 if s == 1 else (dk3 if s == 2 else dk4))
        rhs(m, y, ts, data, ks)
        jac(m, y, ts, data, A)
        _ft(m, y, ts, data, r, r2, dks)
        for i in range(n):
            acc = r[i] * dts
            for k in range(n):
                acc += A[i, k] * dy[k]
            dks[i] = acc
        cost_grad(y, ts, data, Lx)
        ls = cost(y, ts, data)
        dls = _cost_t(y, ts, data) * dts
        for i in range(n):
            dls += Lx[i] * dy[i]
        b = 1.0 if (s == 0 or s == 3) else 2.0
        c_sum += b * ls
        dc += b * dls
    for i in range(n):
        dx[i] = dh / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) + h / 6.0 * (
            dk1[i] + 2.0 * dk2[i] + 2.0 * dk3[i] + dk4[i]
        )
    return dh / 6.0 * c_sum + h / 6.0 * dc


def _adj_stage(kb, A, Lx, wl, yb, acc):
    """yb = kb A + wl L_x; acc += yb (one stage of the reverse sweep)."""
    n = kb.shape[0]
    for k in range(n):
        yb[k] = wl * Lx[k]
    _vecmat_acc(kb, A, yb)
    for k in range(n):
        acc[k] += yb[k]


def _adj_vjp(m, y, t, data, kb, Lx, wl, yb, acc):
    """yb = kb f_y + wl L_x; acc += yb (one stage of the reverse sweep, by the model's vjp)."""
    n = kb.shape[0]
    vjp(m, y, t, data, kb, yb)
    for k in range(n):
        yb[k] += wl * Lx[k]
        acc[k] += yb[k]


def _adj_step(m, x, t, h, k1, k2, k3, data, mu, A1, A2, A3, A4, L1, L2, L3, L4, y, kb, yb,
              acc, Y2, Y3, Y4, need_A1):
    """The discrete adjoint of one RK4 step from (t, x) with stage slopes k1..k3: the stage
    cost gradients L1..L4, and acc = the costate at the step's start given ``mu`` at its end
    (shared by the costate sweep and its head).

    With the model's vector-Jacobian product (HAS_VJP) the stages are swept by it and no
    Jacobian is formed, but A1 = f_x at the step's start when ``need_A1`` (the Hessian pass
    reuses it); without, the stage Jacobians A1..A4 are formed and multiplied. Below n = 10
    the Jacobian path is taken all the same: measured on the formation at n = 6, four small
    Jacobians and products cost the same as four vjps (order 1) or 4-7 % less than four vjps
    plus one Jacobian (order 2); at n = 10 the vjp sweep is 0.8-0.9x (order 1).
    """
    n = x.shape[0]
    th = t + 0.5 * h
    if HAS_VJP and n >= 10:
        for i in range(n):
            Y2[i] = x[i] + 0.5 * h * k1[i]
            Y3[i] = x[i] + 0.5 * h * k2[i]
            Y4[i] = x[i] + h * k3[i]
        if need_A1:
            jac(m, x, t, data, A1)
        cost_grad(x, t, data, L1)
        cost_grad(Y2, th, data, L2)
        cost_grad(Y3, th, data, L3)
        cost_grad(Y4, t + h, data, L4)
        for i in range(n):
            acc[i] = mu[i]
            kb[i] = h / 6.0 * mu[i]
        _adj_vjp(m, Y4, t + h, data, kb, L4, h / 6.0, yb, acc)
        for i in range(n):
            kb[i] = h / 3.0 * mu[i] + h * yb[i]
        _adj_vjp(m, Y3, th, data, kb, L3, h / 3.0, yb, acc)
        for i in range(n):
            kb[i] = h / 3.0 * mu[i] + 0.5 * h * yb[i]
        _adj_vjp(m, Y2, th, data, kb, L2, h / 3.0, yb, acc)
        for i in range(n):
            kb[i] = h / 6.0 * mu[i] + 0.5 * h * yb[i]
        _adj_vjp(m, x, t, data, kb, L1, h / 6.0, yb, acc)
        return
    jac(m, x, t, data, A1)
    cost_grad(x, t, data, L1)
    for i in range(n):
        y[i] = x[i] + 0.5 * h * k1[i]
    jac(m, y, th, data, A2)
    cost_grad(y, th, data, L2)
    for i in range(n):
        y[i] = x[i] + 0.5 * h * k2[i]
    jac(m, y, th, data, A3)
    cost_grad(y, th, data, L3)
    for i in range(n):
        y[i] = x[i] + h * k3[i]
    jac(m, y, t + h, data, A4)
    cost_grad(y, t + h, data, L4)
    # Reverse sweep through stages 4, 3, 2, 1; kb is the cotangent of k_s.
    for i in range(n):
        acc[i] = mu[i]
        kb[i] = h / 6.0 * mu[i]
    _adj_stage(kb, A4, L4, h / 6.0, yb, acc)
    for i in range(n):
        kb[i] = h / 3.0 * mu[i] + h * yb[i]
    _adj_stage(kb, A3, L3, h / 3.0, yb, acc)
    for i in range(n):
        kb[i] = h / 3.0 * mu[i] + 0.5 * h * yb[i]
    _adj_stage(kb, A2, L2, h / 3.0, yb, acc)
    for i in range(n):
        kb[i] = h / 6.0 * mu[i] + 0.5 * h * yb[i]
    _adj_stage(kb, A1, L1, h / 6.0, yb, acc)


def _backward(seq, data, T, modes, K, X, XM, LAM, node_tau, G, KS, AN, LN, store_A):
    """Discrete costate (the adjoint of the forward RK4 steps, with the running cost) and the
    exact gradient of the discrete cost; also the Hermite midpoints XM of the state.

    The costate at the nodes approximates the paper's lam (eq. 5) to the order of RK4, and
    dJ/dtau_i tends to lam(tau_i) D_i (eq. 6); being the derivative of the computed cost, it
    agrees with finite differences of it to rounding. Returns (status, t_bad).

    The sweep stops at the first switching time's node j_lo: the gradient and the Hessian need
    nothing earlier. :func:`_costate_head` fills LAM[:j_lo] with the same arithmetic on demand.
    """
    n = X.shape[1]
    M = G.shape[0]
    j_lo = node_tau[0] if M > 0 else 0
    A1 = np.empty((n, n))
    A2 = np.empty((n, n))
    A3 = np.empty((n, n))
    A4 = np.empty((n, n))
    L1 = np.empty(n)
    L2 = np.empty(n)
    L3 = np.empty(n)
    L4 = np.empty(n)
    x = np.empty(n)
    xn = np.empty(n)
    y = np.empty(n)
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    F1 = np.empty(n)
    mu = np.zeros(n)
    kb = np.empty(n)
    yb = np.empty(n)
    acc = np.empty(n)
    Y2 = np.empty(n)
    Y3 = np.empty(n)
    Y4 = np.empty(n)
    for i in range(n):
        LAM[K, i] = 0.0
        xn[i] = X[K, i]
    cost_grad(xn, T[K], data, L1)
    for i in range(n):
        LN[K, i] = L1[i]
    have_F1 = False
    next_mode = -1
    for j in range(K - 1, j_lo - 1, -1):
        t = T[j]
        h = T[j + 1] - t
        m = modes[j]
        for i in range(n):
            x[i] = X[j, i]
        if h == 0.0:
            for i in range(n):
                LAM[j, i] = mu[i]
                XM[j, i] = x[i]
                LN[j, i] = LN[j + 1, i]
            have_F1 = False
            continue
        for i in range(n):
            k1[i] = KS[j, 0, i]
            k2[i] = KS[j, 1, i]
            k3[i] = KS[j, 2, i]
        _adj_step(m, x, t, h, k1, k2, k3, data, mu, A1, A2, A3, A4, L1, L2, L3, L4, y, kb, yb,
                  acc, Y2, Y3, Y4, store_A)
        for i in range(n):
            LN[j, i] = L1[i]
        if store_A:
            for i in range(n):
                for k in range(n):
                    AN[j, i, k] = A1[i, k]
        if not (have_F1 and next_mode == m):
            rhs(m, xn, T[j + 1], data, F1)
        for i in range(n):
            XM[j, i] = 0.5 * (x[i] + xn[i]) + 0.125 * h * (k1[i] - F1[i])
            F1[i] = k1[i]
            xn[i] = x[i]
        have_F1 = True
        next_mode = m
        check = 0.0
        for i in range(n):
            mu[i] = acc[i]
            LAM[j, i] = acc[i]
            check += acc[i]
        if not math.isfinite(check):
            return 2, t
    w = np.empty((12, n))
    dx = np.empty(n)
    for s in range(M):
        k = node_tau[s]
        # Moving node k by dtau lengthens step k-1 and shifts/shortens step k.
        for i in range(n):
            x[i] = X[k - 1, i]
        dc = _step_tangent(modes[k - 1], x, T[k - 1], T[k] - T[k - 1], 0.0, 1.0, data, dx, w)
        g = dc
        for i in range(n):
            g += LAM[k, i] * dx[i]
        if k < K:
            for i in range(n):
                x[i] = X[k, i]
            dc = _step_tangent(modes[k], x, T[k], T[k + 1] - T[k], 1.0, -1.0, data, dx, w)
            g += dc
            for i in range(n):
                g += LAM[k + 1, i] * dx[i]
        G[s] = g
    return 0, 0.0


def _costate_head(data, T, modes, j_lo, X, LAM):
    """LAM[:j_lo] from LAM[j_lo]: the part of the costate sweep that :func:`_backward` skips.

    The stage derivatives are recomputed exactly as the forward pass computed them, so the
    result is bit-identical to a sweep over the whole horizon. Returns (status, t_bad).
    """
    n = X.shape[1]
    A1 = np.empty((n, n))
    A2 = np.empty((n, n))
    A3 = np.empty((n, n))
    A4 = np.empty((n, n))
    L1 = np.empty(n)
    L2 = np.empty(n)
    L3 = np.empty(n)
    L4 = np.empty(n)
    x = np.empty(n)
    xs = np.empty(n)
    y = np.empty(n)
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    mu = np.empty(n)
    kb = np.empty(n)
    yb = np.empty(n)
    acc = np.empty(n)
    Y2 = np.empty(n)
    Y3 = np.empty(n)
    Y4 = np.empty(n)
    for i in range(n):
        mu[i] = LAM[j_lo, i]
    for j in range(j_lo - 1, -1, -1):
        t = T[j]
        h = T[j + 1] - t
        m = modes[j]
        if h == 0.0:
            for i in range(n):
                LAM[j, i] = mu[i]
            continue
        for i in range(n):
            x[i] = X[j, i]
        # The forward pass's stages (same expressions, same rounding).
        rhs(m, x, t, data, k1)
        for i in range(n):
            xs[i] = x[i] + 0.5 * h * k1[i]
        rhs(m, xs, t + 0.5 * h, data, k2)
        for i in range(n):
            xs[i] = x[i] + 0.5 * h * k2[i]
        rhs(m, xs, t + 0.5 * h, data, k3)
        _adj_step(m, x, t, h, k1, k2, k3, data, mu, A1, A2, A3, A4, L1, L2, L3, L4, y, kb, yb,
                  acc, Y2, Y3, Y4, False)
        check = 0.0
        for i in range(n):
            mu[i] = acc[i]
            LAM[j, i] = acc[i]
            check += acc[i]
        if not math.isfinite(check):
            return 2, t
    return 0, 0.0


def _ft(m, x, t, data, out, w1, w2):
    """Partial f_m / partial t: the model's, or a central difference."""
    if HAS_FT:
        ft(m, x, t, data, out)
    else:
        d = FD_REL * max(1.0, abs(t))
        rhs(m, x, t + d, data, w1)
        rhs(m, x, t - d, data, w2)
        for i in range(x.shape[0]):
            out[i] = (w1[i] - w2[i]) / (2.0 * d)


def _phi(m, x, t, data, lam, S, na, P, Lxx, Jp, Jm, xp, Sa, Sb, LSb):
    """P[a, b] = S_a' L_xx S_b + lam f_xx[S_a, S_b] for a, b < na (both triangles)."""
    n = x.shape[0]
    cost_hess(x, t, data, Lxx)
    for b in range(na):
        for i in range(n):
            Sb[i] = S[b, i]
        if not HAS_FXX:
            # lam f_xx[u, v] = lam (d/de) A(x + e v) u, by a central difference along v = S_b.
            vmax = 0.0
            xmax = 1.0
            for i in range(n):
                vmax = max(vmax, abs(Sb[i]))
                xmax = max(xmax, abs(x[i]))
            if vmax > 0.0:
                e = FD_REL * xmax / vmax
                for i in range(n):
                    xp[i] = x[i] + e * Sb[i]
                jac(m, xp, t, data, Jp)
                for i in range(n):
                    xp[i] = x[i] - e * Sb[i]
                jac(m, xp, t, data, Jm)
                for i in range(n):
                    for k in range(n):
                        Jp[i, k] = (Jp[i, k] - Jm[i, k]) / (2.0 * e)
            else:
                for i in range(n):
                    for k in range(n):
                        Jp[i, k] = 0.0
        # Lxx S_b (each row summed in ascending k, as before: bit-identical, 4 rows at a time).
        _matvec(Lxx, Sb, LSb)
        for a in range(b + 1):
            for i in range(n):
                Sa[i] = S[a, i]
            s = 0.0
            for i in range(n):
                s += Sa[i] * LSb[i]
            if HAS_FXX:
                s += fxx(m, x, t, data, lam, Sa, Sb)
            else:
                for i in range(n):
                    r = 0.0
                    for k in range(n):
                        r += Jp[i, k] * Sa[k]
                    s += lam[i] * r
            P[a, b] = s
            P[b, a] = s


def _matvec(A, v, out):
    """out = A v (four rows at a time, as :func:`_matvec_rows`)."""
    n = A.shape[0]
    i = 0
    while i + 4 <= n:
        r0 = 0.0
        r1 = 0.0
        r2 = 0.0
        r3 = 0.0
        for k in range(n):
            c = v[k]
            r0 += A[i, k] * c
            r1 += A[i + 1, k] * c
            r2 += A[i + 2, k] * c
            r3 += A[i + 3, k] * c
        out[i] = r0
        out[i + 1] = r1
        out[i + 2] = r2
        out[i + 3] = r3
        i += 4
    while i < n:
        r = 0.0
        for k in range(n):
            r += A[i, k] * v[k]
        out[i] = r
        i += 1


def _matvec_rows(A, S, s, out):
    """out = A S[s] (S[s] a row of S, read in place).

    Four rows at a time: four independent add chains, each in ascending k as a plain row dot
    product (bit-identical to it), 1.5x faster at n = 6 and n = 40.
    """
    n = A.shape[0]
    i = 0
    while i + 4 <= n:
        r0 = 0.0
        r1 = 0.0
        r2 = 0.0
        r3 = 0.0
        for k in range(n):
            c = S[s, k]
            r0 += A[i, k] * c
            r1 += A[i + 1, k] * c
            r2 += A[i + 2, k] * c
            r3 += A[i + 3, k] * c
        out[i] = r0
        out[i + 1] = r1
        out[i + 2] = r2
        out[i + 3] = r3
        i += 4
    while i < n:
        r = 0.0
        for k in range(n):
            r += A[i, k] * S[s, k]
        out[i] = r
        i += 1


def _hessian(seq, data, T, modes, K, X, XM, LAM, LAMM, node_tau, H, AN, LN, store_A, NODES,
             nn, AMODE):  # fmt: skip
    """Hessian by forward sensitivities S_i (DESIGN.md, "Hessian"), on the forward grid.

    S_i is integrated by RK4 with the Jacobian at the step's ends and Hermite midpoint, the
    integrals by Simpson's rule; the costate is the discrete one. Returns (status, t_bad).

    nn = 0: over every grid step from the first switching time's node. nn > 0: over the
    coarse steps between the ascending nodes NODES[:nn] (the first one that node, every
    switching time's node among them), each step's midpoint state in XM[start node] and
    LAM, LN given at those nodes only, and f_x in AN where AMODE gives its mode
    (:func:`_derivs_coarse`).
    """
    n = X.shape[1]
    M = H.shape[0]
    for a in range(M):
        for b in range(M):
            H[a, b] = 0.0
    if M == 0:
        return 0, 0.0
    S = np.zeros((M, n))
    Snew = np.zeros((M, n))
    Smid = np.zeros((M, n))
    A0 = np.empty((n, n))
    Am = np.empty((n, n))
    A1 = np.empty((n, n))
    Ab = np.empty((n, n))
    Lxx = np.empty((n, n))
    Jp = np.empty((n, n))
    Jm = np.empty((n, n))
    P0 = np.zeros((M, M))
    Pm = np.zeros((M, M))
    P1 = np.zeros((M, M))
    fa = np.empty(n)
    fb = np.empty(n)
    w1 = np.empty(n)
    w2 = np.empty(n)
    w3 = np.empty(n)
    Lx0 = np.empty(n)
    Lx1 = np.empty(n)
    v = np.empty(n)
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    xp = np.empty(n)
    Sa = np.empty(n)
    Sb = np.empty(n)
    LSb = np.empty(n)
    x = np.empty(n)
    xm = np.empty(n)
    xn = np.empty(n)
    lam = np.empty(n)
    lamm = np.empty(n)
    lamn = np.empty(n)
    na = 0
    have_end = False  # A1, P1, Lx1 of the previous step valid as this step's A0, P0, Lx0
    prev_mode = -1
    j0 = node_tau[0]
    for i in range(n):
        xn[i] = X[j0, i]
        lamn[i] = LAM[j0, i]
    c_lo = j0 if nn == 0 else 0
    c_hi = K if nn == 0 else nn - 1
    for c in range(c_lo, c_hi):
        j = c if nn == 0 else NODES[c]
        jn = c + 1 if nn == 0 else NODES[c + 1]
        t = T[j]
        for i in range(n):
            x[i] = xn[i]
            lam[i] = lamn[i]
            xn[i] = X[jn, i]
            lamn[i] = LAM[jn, i]
        while na < M and node_tau[na] == j:
            # Switch na: boundary terms, then S_na(tau+) = D.
            a_ = seq[na]
            b_ = seq[na + 1]
            rhs(a_, x, t, data, fa)
            rhs(b_, x, t, data, fb)
            jac(a_, x, t, data, A0)
            jac(b_, x, t, data, Ab)
            for i in range(n):
                Lx0[i] = LN[j, i]
            _ft(a_, x, t, data, w1, w2, w3)
            _ft(b_, x, t, data, v, w2, w3)
            hii = 0.0
            for i in range(n):
                D = fa[i] - fb[i]
                r = Lx0[i]
                for k in range(n):
                    r += lam[k] * Ab[k, i]
                hii -= r * D
                q = w1[i] - v[i]
                for k in range(n):
                    q += (A0[i, k] - Ab[i, k]) * fa[k]
                hii += lam[i] * q
            H[na, na] += hii
            for s in range(na):
                hs = 0.0
                for i in range(n):
                    r = 0.0
                    for k in range(n):
                        r += (A0[i, k] - Ab[i, k]) * S[s, k]
                    hs += lam[i] * r
                H[s, na] += hs
            for i in range(n):
                S[na, i] = fa[i] - fb[i]
            na += 1
            have_end = False
        h = T[jn] - t
        m = modes[j]
        if h == 0.0:
            have_end = False
            continue
        if m != prev_mode:
            have_end = False
        tm = t + 0.5 * h
        for i in range(n):
            xm[i] = XM[j, i]
        if have_end:
            # The previous step's end values become this step's start: swap, not copy.
            Lx0, Lx1 = Lx1, Lx0
            A0, A1 = A1, A0
            P0, P1 = P1, P0
        else:
            if store_A or (nn > 0 and AMODE[j] == m):
                for i in range(n):
                    for k in range(n):
                        A0[i, k] = AN[j, i, k]
            else:
                jac(m, x, t, data, A0)
            for i in range(n):
                Lx0[i] = LN[j, i]
            _phi(m, x, t, data, lam, S, na, P0, Lxx, Jp, Jm, xp, Sa, Sb, LSb)
        jm = (j + jn) // 2
        if nn > 0 and jn - j >= 2 and AMODE[jm] == m:
            for i in range(n):
                for k in range(n):
                    Am[i, k] = AN[jm, i, k]
        else:
            jac(m, xm, tm, data, Am)
        if (store_A and j + 1 < K and modes[j + 1] == m and T[j + 2] > T[j + 1]) or (
                nn > 0 and AMODE[jn] == m):
            for i in range(n):
                for k in range(n):
                    A1[i, k] = AN[jn, i, k]
        else:
            jac(m, xn, T[jn], data, A1)
        for i in range(n):
            Lx1[i] = LN[jn, i]
        for s in range(na):
            _matvec_rows(A0, S, s, k1)
            for i in range(n):
                w1[i] = S[s, i] + 0.5 * h * k1[i]
            _matvec(Am, w1, k2)
            for i in range(n):
                w1[i] = S[s, i] + 0.5 * h * k2[i]
            _matvec(Am, w1, k3)
            for i in range(n):
                w1[i] = S[s, i] + h * k3[i]
            _matvec(A1, w1, k4)
            for i in range(n):
                Snew[s, i] = S[s, i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            _matvec_rows(A1, Snew, s, k4)
            for i in range(n):
                Smid[s, i] = 0.5 * (S[s, i] + Snew[s, i]) + 0.125 * h * (k1[i] - k4[i])
        # Hermite midpoint of the costate from lam' = -lam A - L_x at both nodes.
        _vecmat(lam, A0, k1)
        _vecmat(lamn, A1, k3)
        for i in range(n):
            lamm[i] = 0.5 * (lam[i] + lamn[i]) - 0.125 * h * (k1[i] + Lx0[i] - k3[i] - Lx1[i])
        _phi(m, xm, tm, data, lamm, Smid, na, Pm, Lxx, Jp, Jm, xp, Sa, Sb, LSb)
        _phi(m, xn, T[jn], data, lamn, Snew, na, P1, Lxx, Jp, Jm, xp, Sa, Sb, LSb)
        # Simpson on the step (same order as RK4).
        for a in range(na):
            for b in range(a, na):
                H[a, b] += h / 6.0 * (P0[a, b] + 4.0 * Pm[a, b] + P1[a, b])
        for s in range(na):
            for i in range(n):
                S[s, i] = Snew[s, i]
        have_end = True
        prev_mode = m
    check = 0.0
    for a in range(M):
        for b in range(a + 1, M):
            H[b, a] = H[a, b]
        for b in range(M):
            check += H[a, b]
    if not math.isfinite(check):
        return 3, T[node_tau[0]]
    return 0, 0.0


def _evaluate(level, seq, tau, x0, t0, tf, step, k1, far, data, T, modes, node_tau, X, XM,
              LAM, LAMM, G, H, KS, AN, LN, store_A, JC, PT, PX, PJ, npre, stride, IDX, LC,
              NODES, AMODE):  # fmt: skip
    """One call: grid, forward, and (level >= 1) costate + gradient, (level >= 2) Hessian.

    KS (K, 3, n) keeps the forward stage derivatives, LN (K+1, n) the node cost gradients,
    JC (K+1,) the running cost at the nodes and, when store_A, AN (K, n, n) the node Jacobians,
    for reuse by the later passes.

    Shared prefix: PT, PX, PJ (npre nodes: times, states, running costs) of an earlier
    forward pass from the same x0 in the first mode seq[0]. The nodes before the one ahead of
    the first switching time are the same computation, so they are copied where their times
    agree bit for bit, and the forward pass starts from there (the results are identical to a
    full pass). npre = 0: no prefix.
    The exact derivatives; :func:`_evaluate_coarse` (the same arguments) takes them from the
    coarse costate (stride, IDX, LC, NODES, AMODE are its). Two entry points, so a kernel set
    that never asks for coarse derivatives never compiles them.
    Returns (status, K, J, t_bad).
    """
    status, K, J, t_bad = _grid_forward(seq, tau, x0, t0, tf, step, k1, far, data, T, modes,
                                        node_tau, X, KS, JC, PT, PX, PJ, npre)
    if status != 0 or level < 1:
        return status, K, J, t_bad
    status, t_bad = _derivs(level, 1, seq, data, T, modes, K, X, XM, LAM, LAMM, node_tau, G,
                            H, KS, AN, LN, store_A, stride, IDX, LC, NODES, AMODE)
    return status, K, J, t_bad


def _evaluate_coarse(level, seq, tau, x0, t0, tf, step, k1, far, data, T, modes, node_tau,
                     X, XM, LAM, LAMM, G, H, KS, AN, LN, store_A, JC, PT, PX, PJ, npre, stride,
                     IDX, LC, NODES, AMODE):  # fmt: skip
    """:func:`_evaluate` with the derivatives from the coarse costate (:func:`_derivs_coarse`)."""
    status, K, J, t_bad = _grid_forward(seq, tau, x0, t0, tf, step, k1, far, data, T, modes,
                                        node_tau, X, KS, JC, PT, PX, PJ, npre)
    if status != 0 or level < 1:
        return status, K, J, t_bad
    status, t_bad = _derivs_c(level, 1, seq, data, T, modes, K, X, XM, LAM, LAMM, node_tau, G,
                              H, KS, AN, LN, store_A, stride, IDX, LC, NODES, AMODE)
    return status, K, J, t_bad


def _grid_forward(seq, tau, x0, t0, tf, step, k1, far, data, T, modes, node_tau, X, KS, JC,
                  PT, PX, PJ, npre):  # fmt: skip
    """The grid and the forward pass of :func:`_evaluate` (with its shared prefix)."""
    K = _grid(seq, tau, t0, tf, step, k1, far, T, modes, node_tau)
    j0 = 0
    if npre > 0:
        jmax = min(node_tau[0] - 1, npre - 1) if tau.shape[0] > 0 else min(K, npre - 1)
        while j0 < jmax and T[j0 + 1] == PT[j0 + 1]:
            j0 += 1
        n = x0.shape[0]
        for j in range(j0 + 1):
            for i in range(n):
                X[j, i] = PX[j, i]
            JC[j] = PJ[j]
    status, J, t_bad = _forward(x0, data, T, modes, K, X, KS, JC, j0)
    return status, K, J, t_bad


def _derivs(level, lo, seq, data, T, modes, K, X, XM, LAM, LAMM, node_tau, G, H, KS, AN, LN,
            store_A, stride, IDX, LC, NODES, AMODE):  # fmt: skip
    """The exact derivative passes of levels ``lo``..``level`` on a forward pass: costate and
    gradient (1), Hessian (2). Returns (status, t_bad)."""
    if lo <= 1:
        status, t_bad = _backward(seq, data, T, modes, K, X, XM, LAM, node_tau, G, KS, AN, LN,
                                  store_A)  # fmt: skip
        if status != 0 or level < 2:
            return status, t_bad
    return _hessian(seq, data, T, modes, K, X, XM, LAM, LAMM, node_tau, H, AN, LN, store_A,
                    NODES, 0, AMODE)


def _derivs_c(level, lo, seq, data, T, modes, K, X, XM, LAM, LAMM, node_tau, G, H, KS, AN, LN,
              store_A, stride, IDX, LC, NODES, AMODE):  # fmt: skip
    """Gradient and (level 2) Hessian from the coarse costate on a forward pass (whatever
    ``lo``: the two share the coarse pass). Returns (status, t_bad)."""
    status, t_bad, nn = _derivs_coarse(level, seq, data, T, modes, K, X, XM, LAM, node_tau, G,
                                       KS, AN, LN, stride, IDX, LC, NODES, AMODE)
    if status != 0 or level < 2:
        return status, t_bad
    return _hessian(seq, data, T, modes, K, X, XM, LAM, LAMM, node_tau, H, AN, LN, False,
                    NODES, nn, AMODE)


def _derivs_coarse(level, seq, data, T, modes, K, X, XM, LAM, node_tau, G, KS, AN, LN, stride,
                   IDX, LC, NODES, AMODE):  # fmt: skip
    """Gradient (level >= 1) and Hessian (level 2) of the cost from the coarse costate.

    The costate is :func:`_costate_coarse`'s (RK4 of paper eq. 5 over ``stride`` grid steps,
    from tf down to the first switching time's node), the gradient the continuous problem's,
    dJ/dtau_i = lam(tau_i) (f_{a_i} - f_{a_i+1})(x(tau_i)) (paper eq. 6), and the Hessian
    :func:`_hessian`'s forward sensitivities over the same coarse steps (their midpoints are
    grid nodes; single steps take the cubic Hermite midpoint). Both are within O(H^4),
    H = stride x step, of the exact derivatives of the computed cost, at about a fifth of the
    work. LAM and LN are filled at the coarse nodes only, and (level 2) XM with the coarse
    steps' midpoints, for :func:`_hessian` over NODES[:nn]. Returns (status, t_bad, nn).
    """
    n = X.shape[1]
    M = G.shape[0]
    if M == 0:
        return 0, 0.0, 0
    j_lo = node_tau[0]
    cnt, status, t_bad = _costate_coarse(data, T, modes, K, X, stride, IDX, LC, j_lo, AN, LN,
                                         AMODE, True)
    if status != 0:
        return status, t_bad, 0
    x = np.empty(n)
    y = np.empty(n)
    fa = np.empty(n)
    fb = np.empty(n)
    nn = 0
    for c in range(cnt - 1, -1, -1):
        j = IDX[c]
        NODES[nn] = j
        nn += 1
        for i in range(n):
            LAM[j, i] = LC[c, i]
    for s in range(M):
        k = node_tau[s]
        for i in range(n):
            x[i] = X[k, i]
        rhs(seq[s], x, T[k], data, fa)
        rhs(seq[s + 1], x, T[k], data, fb)
        g = 0.0
        for i in range(n):
            g += LAM[k, i] * (fa[i] - fb[i])
        G[s] = g
    if level < 2:
        return 0, 0.0, nn
    for c in range(nn - 1):
        ja = NODES[c]
        jb = NODES[c + 1]
        if jb - ja >= 2:
            jm = (ja + jb) // 2
            for i in range(n):
                XM[ja, i] = X[jm, i]
        elif T[jb] > T[ja]:
            m = modes[ja]
            h = T[jb] - T[ja]
            for i in range(n):
                y[i] = X[jb, i]
            rhs(m, y, T[jb], data, fb)
            for i in range(n):
                XM[ja, i] = 0.5 * (X[ja, i] + X[jb, i]) + 0.125 * h * (KS[ja, 0, i] - fb[i])
    return 0, 0.0, nn


def _lam_slope(m, x, t, data, lam, A, Lx, have, out):
    """out = L_x(x, t) + lam f_x(x, t): minus the costate's time derivative (paper eq. 5).

    Below n = 10 through the Jacobian A (formed here unless ``have``: A and Lx already hold
    this point's), from n = 10 on through the model's vjp when it has one (as _adj_step).
    """
    n = x.shape[0]
    if HAS_VJP and n >= 10:
        cost_grad(x, t, data, Lx)
        vjp(m, x, t, data, lam, out)
    else:
        if not have:
            cost_grad(x, t, data, Lx)
            jac(m, x, t, data, A)
        _vecmat(lam, A, out)
    for k in range(n):
        out[k] += Lx[k]


def _keep_node(j, A, L, m, keep_A, AN, LN, AMODE):
    """L_x (and with ``keep_A`` f_x of mode m) at node j, for the coarse Hessian pass."""
    n = L.shape[0]
    for i in range(n):
        LN[j, i] = L[i]
    AMODE[j] = -1
    if keep_A:
        for i in range(n):
            for k in range(n):
                AN[j, i, k] = A[i, k]
        AMODE[j] = m


def _costate_coarse(data, T, modes, K, X, stride, IDX, LAM, j_stop, AN, LN, AMODE, store):
    """The costate of a computed trajectory at every ``stride``-th node, cheaply.

    RK4 of the continuous costate equation (paper eq. 5), d lam / dt = -(L_x + lam f_x),
    backwards from lam(tf) = 0 over ``stride`` grid steps at a time; the stage points are grid
    nodes (the step's ends and its middle node), so nothing is interpolated, and the Jacobian
    at a step's start serves the next step's end: two Jacobians per ``stride`` steps. Where
    the ``stride`` steps are not of equal length (the grid's last step, a switching time) or
    the mode changes inside, it takes single steps (the RK4 midpoint from the cubic Hermite
    interpolant of the step's ends). Error O(H^4), H = stride x step, against the discrete
    costate of :func:`_backward` (the exact derivative of the computed cost, four Jacobians
    per step). IDX receives the node indices reached, LAM the costate there, from the last
    node backwards down to node ``j_stop`` (at most K + 1 rows; a zero-length step's lower node
    is recorded too, with the same costate); returns (count, status, t_bad).

    ``store``: also keep, for :func:`_hessian`'s coarse steps, L_x in LN at every node
    reached and at the block midpoints, and on the Jacobian path f_x in AN there with its mode
    in AMODE (-1: none kept; a switching node keeps the Jacobian of the mode starting there).
    """
    n = X.shape[1]
    Ab = np.empty((n, n))  # f_x and L_x at the step's end node (carried from the last step)
    Lb = np.empty(n)
    Am = np.empty((n, n))
    Lm = np.empty(n)
    Aa = np.empty((n, n))
    La = np.empty(n)
    lam = np.zeros(n)
    y = np.empty(n)
    xm = np.empty(n)
    f0 = np.empty(n)
    f1 = np.empty(n)
    g1 = np.empty(n)
    g2 = np.empty(n)
    g3 = np.empty(n)
    g4 = np.empty(n)
    IDX[0] = K
    for i in range(n):
        LAM[0, i] = 0.0
    cnt = 1
    j = K
    carried = False  # Ab, Lb hold node j's values in mode modes[j - 1]
    last_mode = -1
    jac_path = not (HAS_VJP and n >= 10)
    keep_A = store and jac_path and AN.shape[0] > K  # (AN is a stand-in when too big to keep)
    if store:
        for i in range(n):
            y[i] = X[K, i]
        cost_grad(y, T[K], data, Lb)
        for i in range(n):
            LN[K, i] = Lb[i]
        AMODE[K] = -1
    while j > j_stop:
        s = stride
        if s > j - j_stop:
            s = j - j_stop
        if s % 2 == 1:
            s -= 1
        ok = s >= 2
        if ok:
            h2 = T[j] - T[j - s // 2]
            h1 = T[j - s // 2] - T[j - s]
            ok = abs(h2 - h1) <= 1e-9 * (abs(h1) + abs(h2)) and h1 > 0.0
            for q in range(j - s, j):
                if modes[q] != modes[j - 1]:
                    ok = False
        m = modes[j - 1]
        if m != last_mode:
            carried = False
        last_mode = m
        if ok:
            H = T[j] - T[j - s]
            tm = T[j - s // 2]
            for i in range(n):
                xm[i] = X[j - s // 2, i]
            jb = j - s
        else:
            H = T[j] - T[j - 1]
            jb = j - 1
            if H == 0.0:
                if store:
                    for i in range(n):
                        LN[jb, i] = LN[j, i]
                    AMODE[jb] = -1
                j = jb
                IDX[cnt] = j
                for i in range(n):
                    LAM[cnt, i] = lam[i]
                cnt += 1
                continue
            tm = T[jb] + 0.5 * H
            for i in range(n):
                y[i] = X[jb, i]
            rhs(m, y, T[jb], data, f0)
            for i in range(n):
                y[i] = X[j, i]
            rhs(m, y, T[j], data, f1)
            for i in range(n):
                xm[i] = 0.5 * (X[jb, i] + X[j, i]) + 0.125 * H * (f0[i] - f1[i])
        for i in range(n):
            y[i] = X[j, i]
        _lam_slope(m, y, T[j], data, lam, Ab, Lb, carried, g1)
        if keep_A and j == K:
            for i in range(n):
                for k in range(n):
                    AN[K, i, k] = Ab[i, k]
            AMODE[K] = m
        for i in range(n):
            f0[i] = lam[i] + 0.5 * H * g1[i]
        _lam_slope(m, xm, tm, data, f0, Am, Lm, False, g2)
        if store and ok:
            _keep_node(j - s // 2, Am, Lm, m, keep_A, AN, LN, AMODE)
        for i in range(n):
            f0[i] = lam[i] + 0.5 * H * g2[i]
        _lam_slope(m, xm, tm, data, f0, Am, Lm, True, g3)
        for i in range(n):
            f0[i] = lam[i] + H * g3[i]
            y[i] = X[jb, i]
        _lam_slope(m, y, T[jb], data, f0, Aa, La, False, g4)
        if store:
            _keep_node(jb, Aa, La, m, keep_A, AN, LN, AMODE)
        check = 0.0
        for i in range(n):
            lam[i] = lam[i] + H / 6.0 * (g1[i] + 2.0 * g2[i] + 2.0 * g3[i] + g4[i])
            check += lam[i]
        if jac_path:  # this step's start is the next step's end
            for i in range(n):
                Lb[i] = La[i]
                for k in range(n):
                    Ab[i, k] = Aa[i, k]
            carried = True
        if not math.isfinite(check):
            return cnt, 2, T[jb]
        j = jb
        IDX[cnt] = j
        for i in range(n):
            LAM[cnt, i] = lam[i]
        cnt += 1
    return cnt, 0, 0.0


def _insertion(mode, data, T, modes, K, X, LAM, out):
    """out[k] = lam(t_k) (f_mode - f_c)(x(t_k), t_k), c the mode running after node k."""
    n = X.shape[1]
    fj = np.empty(n)
    fc = np.empty(n)
    for k in range(K + 1):
        c = modes[k] if k < K else modes[K - 1]
        rhs(mode, X[k], T[k], data, fj)
        rhs(c, X[k], T[k], data, fc)
        s = 0.0
        for i in range(n):
            s += LAM[k, i] * (fj[i] - fc[i])
        out[k] = s


_TEMPLATES = (
    "_base_steps",
    "_base_node",
    "_grid",
    "_forward",
    "_vecmat",
    "_vecmat_acc",
    "_cost_t",
    "_ft",
    "_step_tangent",
    "_adj_stage",
    "_adj_vjp",
    "_adj_step",
    "_backward",
    "_costate_head",
    "_phi",
    "_matvec",
    "_matvec_rows",
    "_hessian",
    "_evaluate",
    "_evaluate_coarse",
    "_grid_forward",
    "_derivs",
    "_derivs_c",
    "_derivs_coarse",
    "_insertion",
    "_lam_slope",
    "_keep_node",
    "_costate_coarse",
)


_INLINE = frozenset(
    {"_vecmat", "_vecmat_acc", "_adj_stage", "_adj_vjp", "_adj_step", "_phi", "_matvec",
     "_matvec_rows", "_ft", "_lam_slope", "_keep_node", "_base_steps",
     "_base_node"}
)


class Bound:
    """The templates bound to one kernel set (attributes: evaluate, derivs, insertion)."""

    def __init__(self, funcs: dict):
        self.evaluate = funcs["_evaluate"]
        self.evaluate_coarse = funcs["_evaluate_coarse"]
        self.derivs = funcs["_derivs"]
        self.derivs_coarse = funcs["_derivs_c"]
        self.insertion = funcs["_insertion"]
        self.costate_head = funcs["_costate_head"]
        self.costate_coarse = funcs["_costate_coarse"]


def _copy(fn, g, qualname):
    new = _pytypes.FunctionType(fn.__code__, g, fn.__name__, fn.__defaults__, fn.__closure__)
    new.__qualname__ = qualname
    new.__module__ = fn.__module__
    new.__doc__ = fn.__doc__
    return new


def _stamp_deep(func) -> str:
    """_stamp of a kernel and of every jitted function it reaches through its globals.

    The engine inlines the kernels; a kernel calling a helper in another file (a mission path,
    say) must invalidate the engine's cache entry when that file changes.
    """
    seen: dict = {}
    todo = [func]
    while todo:
        f = todo.pop()
        py = getattr(f, "py_func", None)
        if py is None or id(py) in seen:
            continue
        seen[id(py)] = _stamp(f)
        names = getattr(getattr(py, "__code__", None), "co_names", ())
        glob = getattr(py, "__globals__", {})
        todo.extend(glob[nm] for nm in names if nm in glob and hasattr(glob[nm], "py_func"))
    return "|".join(sorted(seen.values()))


def _stamp(func) -> str:
    """Identity of a kernel for the cache key: module, qualname, and its source file's digest.

    The digest is of the file's bytes, not its path or mtime, so a checkout or a copy of the
    tree keeps using the compiled kernels of the same source.
    """
    py = getattr(func, "py_func", func)
    mod = getattr(py, "__module__", "?")
    qual = getattr(py, "__qualname__", repr(py))
    path = getattr(getattr(py, "__code__", None), "co_filename", "") or getattr(py, "__file__", "")
    return f"{mod}:{qual}:{source_digest(path)}"


def source_digest(path: str) -> str:
    """A short digest of a source file's bytes ("nofile" when it cannot be read)."""
    try:
        st = os.stat(path)
    except OSError:
        return "nofile"
    return _file_digest(path, st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=256)
def _file_digest(path: str, mtime_ns: int, size: int) -> str:
    try:
        with open(path, "rb") as fh:
            return hashlib.sha256(fh.read()).hexdigest()[:16]
    except OSError:
        return "nofile"


def bind_python(kernels: dict) -> Bound:
    """Bind the templates to Python adapters; they run uncompiled."""
    g = dict(globals())
    g.update(kernels)
    funcs = {name: _copy(globals()[name], g, name) for name in _TEMPLATES}
    g.update(funcs)
    return Bound(funcs)


_COMPILED: dict = {}


def _typed_by_value(dispatcher):
    """``dispatcher``, compiled for the plain types of its arguments where a compiled caller
    passes a constant (``_derivs(level, 1, ...)``, ``_hessian(..., False, ...)``).

    Numba types a constant argument as a literal (``Literal[int](1)``) and compiles the callee
    once more for it: before this, ``_derivs``, ``_hessian`` and ``_costate_coarse`` were each
    compiled twice, once for the Python caller's ``int64``/``bool`` and once for the literal,
    a third of the engine's compile time. The arithmetic is the same either way (a branch on
    the flag stays a branch), so results are bit-identical.
    """
    from numba.core import types

    call_template = dispatcher.get_call_template

    def get_call_template(args, kws):
        return call_template(tuple(types.unliteral(a) for a in args),
                             {k: types.unliteral(v) for k, v in kws.items()})

    dispatcher.get_call_template = get_call_template
    return dispatcher


def bind_compiled(kernels: dict) -> Bound:
    """Bind the templates to numba kernels and jit them (cache=True). Memoised per kernel set."""
    from numba import njit

    key = tuple(
        sorted((k, _stamp_deep(v) if callable(v) else repr(v)) for k, v in kernels.items())
    )
    ident = tuple(sorted((k, id(v)) for k, v in kernels.items()))
    got = _COMPILED.get(ident)
    if got is not None:
        return got
    digest = hashlib.sha256(repr((key, _stamp(sys.modules[__name__]._grid))).encode())
    tag = digest.hexdigest()[:16]
    g = dict(globals())
    g.update(kernels)
    funcs = {}
    for name in _TEMPLATES:
        # Helpers called in the hot loops are inlined at numba-IR level, so that the reference
        # counts of their array arguments can be pruned (each call otherwise pays them).
        opts = {"inline": "always"} if name in _INLINE else {}
        funcs[name] = _typed_by_value(njit(cache=True, nogil=True, **opts)(
            _copy(globals()[name], g, f"{name}_{tag}")
        ))
    g.update(funcs)
    bound = Bound(funcs)
    _COMPILED[ident] = bound
    return bound
