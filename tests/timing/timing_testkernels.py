"""Compiled random nonlinear, time-varying switched systems for the timing tests.

data layout: [n, n_modes, q (n), r (n), kappa, then per mode: A (n*n), B (n*n), c (n), w].
f_m(x, t) = A x + B sin(x) + c cos(w t);  L = 1/2 sum q (x - r sin t)^2 + kappa/4 sum x^4.
"""

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _mode_offset(data, mode):
    n = int(data[0])
    return 2 + 2 * n + 1 + mode * (2 * n * n + n + 1)


@njit(cache=True, nogil=True)
def rhs(mode, x, t, data, out):
    n = x.shape[0]
    o = _mode_offset(data, mode)
    w = data[o + 2 * n * n + n]
    for i in range(n):
        s = data[o + 2 * n * n + i] * np.cos(w * t)
        for k in range(n):
            s += data[o + i * n + k] * x[k] + data[o + n * n + i * n + k] * np.sin(x[k])
        out[i] = s


@njit(cache=True, nogil=True)
def jac(mode, x, t, data, out):
    n = x.shape[0]
    o = _mode_offset(data, mode)
    for i in range(n):
        for k in range(n):
            out[i, k] = data[o + i * n + k] + data[o + n * n + i * n + k] * np.cos(x[k])


@njit(cache=True, nogil=True)
def vjp(mode, x, t, data, v, out):
    n = x.shape[0]
    o = _mode_offset(data, mode)
    for k in range(n):
        s = 0.0
        for i in range(n):
            s += v[i] * (data[o + i * n + k] + data[o + n * n + i * n + k] * np.cos(x[k]))
        out[k] = s


@njit(cache=True, nogil=True)
def fxx(mode, x, t, data, lam, u, v):
    n = x.shape[0]
    o = _mode_offset(data, mode)
    s = 0.0
    for i in range(n):
        for k in range(n):
            s -= lam[i] * data[o + n * n + i * n + k] * np.sin(x[k]) * u[k] * v[k]
    return s


@njit(cache=True, nogil=True)
def ft(mode, x, t, data, out):
    n = x.shape[0]
    o = _mode_offset(data, mode)
    w = data[o + 2 * n * n + n]
    for i in range(n):
        out[i] = -data[o + 2 * n * n + i] * w * np.sin(w * t)


@njit(cache=True, nogil=True)
def cost(x, t, data):
    n = x.shape[0]
    kappa = data[2 + 2 * n]
    s = 0.0
    for i in range(n):
        e = x[i] - data[2 + n + i] * np.sin(t)
        s += 0.5 * data[2 + i] * e * e + 0.25 * kappa * x[i] ** 4
    return s


@njit(cache=True, nogil=True)
def cost_grad(x, t, data, out):
    n = x.shape[0]
    kappa = data[2 + 2 * n]
    for i in range(n):
        out[i] = data[2 + i] * (x[i] - data[2 + n + i] * np.sin(t)) + kappa * x[i] ** 3


@njit(cache=True, nogil=True)
def cost_hess(x, t, data, out):
    n = x.shape[0]
    kappa = data[2 + 2 * n]
    out[:, :] = 0.0
    for i in range(n):
        out[i, i] = data[2 + i] + 3.0 * kappa * x[i] ** 2


def random_data(seed, n, n_modes):
    """Coefficients of a random system (deterministic in seed)."""
    rng = np.random.default_rng(seed)
    parts = [
        [n, n_modes],
        rng.uniform(0.5, 2.0, n),
        rng.uniform(-1.0, 1.0, n),
        [rng.uniform(0.0, 0.3)],
    ]
    for _ in range(n_modes):
        parts += [
            rng.uniform(-1.0, 1.0, n * n),
            rng.uniform(-0.6, 0.6, n * n),
            rng.uniform(-1.0, 1.0, n),
            [rng.uniform(0.5, 3.0)],
        ]
    return np.concatenate([np.asarray(p, dtype=float) for p in parts])


KERNELS = {"rhs": rhs, "jac": jac, "cost": cost, "cost_grad": cost_grad, "cost_hess": cost_hess}
