"""The cost (11) L(x, t) = 1/2 ||C x - p(t)||^2 and its derivatives (C x: the centroid).

Kernel templates, compiled by :mod:`cosim.formation.kernels` (one set for both variants: the
cost does not see the saturation).
"""

from __future__ import annotations

from numba import njit

from cosim.formation.layout import _N
from cosim.formation.table import _path_at


@njit(nogil=True, inline="always")
def _centroid_error(x, t, data):
    n = int(data[_N])
    cx = 0.0
    cy = 0.0
    for i in range(n):
        cx += x[2 * i]
        cy += x[2 * i + 1]
    px, py, _, _ = _path_at(data, t)
    return cx / n - px, cy / n - py, n


def _cost(x, t, data):
    """L(x, t) = 1/2 ||C x - p(t)||^2, m^2."""
    ex, ey, _ = _centroid_error(x, t, data)
    return 0.5 * (ex * ex + ey * ey)


def _cost_grad(x, t, data, out):
    """``out = L_x``: (2N,)."""
    ex, ey, n = _centroid_error(x, t, data)
    ge = ex / n  # the same quotient for every vehicle: two divisions, not 2N
    gn = ey / n
    for i in range(n):
        out[2 * i] = ge
        out[2 * i + 1] = gn


def _cost_hess(x, t, data, out):
    """``out = L_xx``: (2N, 2N), constant C^T C."""
    n = int(data[_N])
    w = 1.0 / (n * n)
    out[:, :] = 0.0
    for i in range(n):
        for j in range(n):
            out[2 * i, 2 * j] = w
            out[2 * i + 1, 2 * j + 1] = w


