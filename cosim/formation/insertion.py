"""Mode-insertion gradients of every autonomous leader at once, one implementation.

A compiled helper with the saturation as a ``sat`` argument, compiled by
:mod:`cosim.formation.kernels` once per variant.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from cosim.formation.law import _follower_sum, _sat_command
from cosim.formation.layout import _FF, _K, _KC, _KP, _N, _PVE, _PVN, _VMAX, _VMIN, _WE, _WN
from cosim.formation.table import _path_at


@njit(nogil=True, inline="always")
def _insertion_impl(cur, data, T, X, LAM, out, sat):
    n = int(data[_N])
    leader = cur if cur < n else cur - n
    k = data[_K]
    kc = data[_KC]
    kp = data[_KP]
    vmax = data[_VMAX]
    vmin = data[_VMIN]
    ff = data[_FF]
    we = data[_WE]
    wn = data[_WN]
    fol = np.empty((n, 2))  # each vehicle's follower command (the same in every mode)
    raw = np.empty((n, 2))  # ... before the feed-forward and the saturation
    lead = np.empty((n, 2))  # each vehicle's autonomous-leader command
    for q in range(T.shape[0]):
        x = X[q]
        t = T[q]
        px, py, _, _ = _path_at(data, t)
        for i in range(n):
            ax, ay = _follower_sum(x, i, n, k)
            ux = kc * ax
            uy = kc * ay
            raw[i, 0] = ux
            raw[i, 1] = uy
            fol[i, 0], fol[i, 1], _, _, _ = _sat_command(ux, uy, we, wn, vmax, vmin, sat)
            lead[i, 0], lead[i, 1], _, _, _ = _sat_command(
                kp * (px - x[2 * i]), kp * (py - x[2 * i + 1]), we, wn, vmax, vmin, sat)
        if cur < n:
            ce = lead[leader, 0]
            cn = lead[leader, 1]
        else:
            ce = data[_PVE]
            cn = data[_PVN]
        a = 2 * leader
        if ff != 0.0:
            _insertion_ff_node(q, leader, cur < n, ce, cn, raw, lead, LAM, out, n, ff, sat,
                               vmax, vmin, we, wn)
            continue
        for j in range(n):
            if j == leader:
                if cur < n:
                    out[q, j] = 0.0
                else:  # hand back to the flown vehicle: only its own row changes
                    out[q, j] = LAM[q, a] * (lead[j, 0] - ce) \
                        + LAM[q, a + 1] * (lead[j, 1] - cn)
                continue
            b = 2 * j
            # f_j - f_c is zero but in the rows of the two vehicles that swap roles; summed
            # in row order, as the engine's full dot product does
            tl0 = LAM[q, a] * (fol[leader, 0] - ce)
            tl1 = LAM[q, a + 1] * (fol[leader, 1] - cn)
            tj0 = LAM[q, b] * (lead[j, 0] - fol[j, 0])
            tj1 = LAM[q, b + 1] * (lead[j, 1] - fol[j, 1])
            if a < b:
                out[q, j] = tl0 + tl1 + tj0 + tj1
            else:
                out[q, j] = tj0 + tj1 + tl0 + tl1


@njit(nogil=True, inline="always")
def _ff_follower(raw, i, lve, lvn, sat, vmax, vmin, we, wn):
    """Follower i's velocity given c times its leader's, as :func:`_rhs_impl` forms it."""
    ux, uy, _, _, _ = _sat_command(raw[i, 0] + lve, raw[i, 1] + lvn, we, wn, vmax, vmin, sat)
    return ux, uy


@njit(nogil=True, inline="always")
def _insertion_ff_node(q, leader, autonomous, ce, cn, raw, lead, LAM, out, n, ff, sat, vmax,
                       vmin, we, wn):
    """Row q of the insertion gradients with the leader feed-forward: every follower's row
    changes with the leader's velocity, so sum all rows (in row order, with the rhs kernel's
    operations, so that the result is the engine's bit for bit)."""
    for j in range(n):
        if j == leader and autonomous:
            out[q, j] = 0.0
            continue
        s = 0.0
        for i in range(n):
            if i == j:  # leads in mode j
                fje = lead[j, 0]
                fjn = lead[j, 1]
            else:
                fje, fjn = _ff_follower(raw, i, ff * lead[j, 0], ff * lead[j, 1], sat, vmax, vmin,
                                        we, wn)
            if i == leader:  # leads (or is flown) in the running mode
                fce = ce
                fcn = cn
            else:
                fce, fcn = _ff_follower(raw, i, ff * ce, ff * cn, sat, vmax, vmin, we, wn)
            s += LAM[q, 2 * i] * (fje - fce)
            s += LAM[q, 2 * i + 1] * (fjn - fcn)
        out[q, j] = s


