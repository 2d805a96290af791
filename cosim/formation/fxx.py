"""lam . f_xx[u, v]: the formation law's second derivative contracted, one implementation.

A compiled helper with the saturation as a ``sat`` argument, compiled by
:mod:`cosim.formation.kernels` once per variant.
"""

from __future__ import annotations

import math

from numba import njit

from cosim.formation.layout import _FF, _K, _KC, _KP, _N, _PVE, _PVN, _VMAX, _VMIN, _WE, _WN
from cosim.formation.saturation import _sat_factor, _sat_second
from cosim.formation.table import _path_at


@njit(nogil=True, inline="always")
def _fxx_impl(mode, x, t, data, lam, u, v, sat):
    n = int(data[_N])
    leader = mode if mode < n else mode - n
    k = data[_K]
    kc = data[_KC]
    vmax = data[_VMAX]
    vmin = data[_VMIN]
    ff = data[_FF]
    # the wind: the saturation acts on the air-relative command u - w (v = w + sat(u - w))
    we = data[_WE]
    wn = data[_WN]
    acc = 0.0
    # the leader's velocity v_l and its first and second derivatives along u, v (c times
    # them enter every follower's command; a pilot-flown leader's velocity is constant)
    la = 2 * leader
    vle = 0.0
    vln = 0.0
    due = 0.0
    dun = 0.0
    dve = 0.0
    dvn = 0.0
    d2e = 0.0
    d2n = 0.0
    if mode < n:
        kp = data[_KP]
        px, py, _, _ = _path_at(data, t)
        ux = kp * (px - x[la])
        uy = kp * (py - x[la + 1])
        pe = -kp * u[la]
        pn = -kp * u[la + 1]
        qe = -kp * v[la]
        qn = -kp * v[la + 1]
        if sat:
            # f = w + sat(k_p (p - x_l) - w): linear inside, so only d2 sat contributes
            ux -= we
            uy -= wn
            g, h = _sat_factor(ux, uy, vmax, vmin)
            d2e, d2n = _sat_second(ux, uy, g, h, vmax, vmin, pe, pn, qe, qn)
            vle = we + g * ux
            vln = wn + g * uy
            hp = h * (ux * pe + uy * pn)
            hq = h * (ux * qe + uy * qn)
            due = g * pe + hp * ux
            dun = g * pn + hp * uy
            dve = g * qe + hq * ux
            dvn = g * qn + hq * uy
        else:
            vle = ux
            vln = uy
            due = pe
            dun = pn
            dve = qe
            dvn = qn
    else:
        vle = data[_PVE]
        vln = data[_PVN]
    for i in range(n):
        a = 2 * i
        if i == leader:
            if sat and mode < n:  # summed in row order (c = 0: the paper's, bit for bit)
                acc += lam[a] * d2e + lam[a + 1] * d2n
            continue
        # follower: f_i = k_c sat(w_i) (identity without saturation), w_i = sum_j (|r|-k) r
        wx = 0.0
        wy = 0.0
        dux = 0.0  # d w_i [u]
        duy = 0.0
        dvx = 0.0  # d w_i [v]
        dvy = 0.0
        gx = 0.0  # d2 w_i [u, v]
        gy = 0.0
        for j in range(n):
            if j == i:
                continue
            b = 2 * j
            rx = x[b] - x[a]
            ry = x[b + 1] - x[a + 1]
            d = math.sqrt(rx * rx + ry * ry)
            ax = u[b] - u[a]
            ay = u[b + 1] - u[a + 1]
            bx = v[b] - v[a]
            by = v[b + 1] - v[a + 1]
            w = d - k
            if sat:
                wx += w * rx
                wy += w * ry
            if d < 1e-12:
                if sat:
                    dux += w * ax
                    duy += w * ay
                    dvx += w * bx
                    dvy += w * by
                continue
            inv = 1.0 / d  # one division per pair
            ra = (rx * ax + ry * ay) * inv
            rb = (rx * bx + ry * by) * inv
            if sat:
                # M a = (|r| - k) a + (r.a / |r|) r
                dux += w * ax + ra * rx
                duy += w * ay + ra * ry
                dvx += w * bx + rb * rx
                dvy += w * by + rb * ry
            # d2/dr2 [(|r| - k) r][a, b] = (r.b/d) a + (r.a/d) b + (a.b/d) r - (r.a)(r.b)/d^3 r
            c = (ax * bx + ay * by - ra * rb) * inv
            gx += rb * ax + ra * bx + c * rx
            gy += rb * ay + ra * by + c * ry
        if sat and ff != 0.0:
            # f_i = w + sat(U - w), U = k_c w_i + c v_l: d2 f_i = S d2U + d2 sat[dU_u, dU_v]
            # at U - w
            ux = kc * wx + ff * vle - we
            uy = kc * wy + ff * vln - wn
            g, h = _sat_factor(ux, uy, vmax, vmin)
            s00 = g + h * ux * ux
            s01 = h * ux * uy
            s11 = g + h * uy * uy
            sx, sy = _sat_second(ux, uy, g, h, vmax, vmin, kc * dux + ff * due, kc * duy + ff * dun,
                                 kc * dvx + ff * dve, kc * dvy + ff * dvn)
            hx = kc * gx + ff * d2e
            hy = kc * gy + ff * d2n
            acc += lam[a] * (s00 * hx + s01 * hy + sx) + lam[a + 1] * (s01 * hx + s11 * hy + sy)
        elif sat:
            # d2 [sat(k_c w_i - w)] = S k_c d2w_i + d2 sat[k_c dw_u, k_c dw_v], at k_c w_i - w
            ux = kc * wx - we
            uy = kc * wy - wn
            g, h = _sat_factor(ux, uy, vmax, vmin)
            s00 = g + h * ux * ux
            s01 = h * ux * uy
            s11 = g + h * uy * uy
            sx, sy = _sat_second(ux, uy, g, h, vmax, vmin, kc * dux, kc * duy, kc * dvx, kc * dvy)
            acc += lam[a] * (kc * (s00 * gx + s01 * gy) + sx) \
                + lam[a + 1] * (kc * (s01 * gx + s11 * gy) + sy)
        else:  # the leader's law is linear: c v_l adds nothing here
            acc += kc * (lam[a] * gx + lam[a + 1] * gy)
    return acc


