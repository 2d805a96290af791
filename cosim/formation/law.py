"""The formation law f_mode(x, t), its first derivatives and RK4, one implementation each.

f (``_rhs_impl``), df/dx (``_jac_impl``), v . df/dx (``_vjp_impl``), df/dt (``_ft_impl``),
and RK4 steps of f (``_rk4_impl``, PlanarFleet's integrator).

Compiled helpers with the saturation as a ``sat`` argument: :mod:`cosim.formation.kernels`
compiles each with ``sat`` a constant, once per variant (the model and the data array are
described in :mod:`cosim.formation`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from cosim.formation.layout import _FF, _K, _KC, _KP, _N, _PVE, _PVN, _VMAX, _VMIN, _WE, _WN
from cosim.formation.saturation import _sat_factor
from cosim.formation.table import _path_at


@njit(nogil=True, inline="always")
def _follower_sum(x, i, n, k):
    xi = x[2 * i]
    yi = x[2 * i + 1]
    ax = 0.0
    ay = 0.0
    for j in range(n):
        if j != i:
            dx = x[2 * j] - xi
            dy = x[2 * j + 1] - yi
            w = math.sqrt(dx * dx + dy * dy) - k
            ax += w * dx
            ay += w * dy
    return ax, ay


@njit(nogil=True, inline="always")
def _sat_command(ux, uy, we, wn, vmax, vmin, sat):
    """The ground velocity flown for a commanded ground velocity u in the wind w:
    (w + sat(u - w), and S = d sat/du at u - w as s00, s01, s11, symmetric): the speed limit
    is on the air-relative velocity. (u, the identity) without the saturation, where the wind
    cancels. Every saturated command of the law, leader's and followers', goes through here."""
    if sat:
        ax = ux - we
        ay = uy - wn
        g, h = _sat_factor(ax, ay, vmax, vmin)
        return we + ax * g, wn + ay * g, g + h * ax * ax, h * ax * ay, g + h * ay * ay
    return ux, uy, 1.0, 0.0, 1.0


@njit(nogil=True, inline="always")
def _leader_command(x, la, t, data, sat):
    """The autonomous leader's velocity w + sat(k_p (p(t) - x_l) - w) and its S
    (:func:`_sat_command`); ``la`` = 2 (leader's index)."""
    px, py, _, _ = _path_at(data, t)
    kp = data[_KP]
    return _sat_command(kp * (px - x[la]), kp * (py - x[la + 1]), data[_WE], data[_WN],
                        data[_VMAX], data[_VMIN], sat)


@njit(nogil=True, inline="always")
def _rhs_impl(mode, x, t, data, out, sat):
    n = int(data[_N])
    leader = mode if mode < n else mode - n
    k = data[_K]
    kc = data[_KC]
    vmax = data[_VMAX]
    vmin = data[_VMIN]
    ff = data[_FF]
    we = data[_WE]
    wn = data[_WN]
    # the follower sums sum_j (|r_ij| - k) r_ij into out. From 8 vehicles on, one square root
    # per pair (r_ji = -r_ij), accumulated in memory: each vehicle receives its terms in
    # ascending j, as _follower_sum adds them, and -(w r) is exact, so both branches give the
    # same sums bit for bit. Below 8, the per-follower sums in registers are faster: the
    # memory traffic costs more than the square roots it saves.
    if n >= 8:
        for q in range(2 * n):
            out[q] = 0.0
        for i in range(n):
            xi = x[2 * i]
            yi = x[2 * i + 1]
            for j in range(i + 1, n):
                dx = x[2 * j] - xi
                dy = x[2 * j + 1] - yi
                w = math.sqrt(dx * dx + dy * dy) - k
                if i != leader:
                    out[2 * i] += w * dx
                    out[2 * i + 1] += w * dy
                if j != leader:
                    out[2 * j] -= w * dx
                    out[2 * j + 1] -= w * dy
    else:
        for i in range(n):
            if i != leader:
                out[2 * i], out[2 * i + 1] = _follower_sum(x, i, n, k)
    a = 2 * leader
    if mode < n:
        out[a], out[a + 1], _, _, _ = _leader_command(x, a, t, data, sat)
    else:
        out[a] = data[_PVE]
        out[a + 1] = data[_PVN]
    lve = ff * out[a]
    lvn = ff * out[a + 1]
    for i in range(n):
        if i == leader:
            continue
        ux = kc * out[2 * i]
        uy = kc * out[2 * i + 1]
        if ff != 0.0:  # skipped at c = 0: the paper's model, bit for bit
            ux += lve
            uy += lvn
        out[2 * i], out[2 * i + 1], _, _, _ = _sat_command(ux, uy, we, wn, vmax, vmin, sat)


@njit(nogil=True, inline="always")
def _jac_impl(mode, x, t, data, out, sat):
    n = int(data[_N])
    leader = mode if mode < n else mode - n
    k = data[_K]
    kc = data[_KC]
    vmax = data[_VMAX]
    vmin = data[_VMIN]
    ff = data[_FF]
    we = data[_WE]
    wn = data[_WN]
    out[:, :] = 0.0
    # the leader first: its velocity (times c) enters every follower's command, and c times
    # its Jacobian block every follower's rows (a pilot-flown leader's velocity is constant)
    la = 2 * leader
    lve = 0.0
    lvn = 0.0
    if mode < n:
        kp = data[_KP]
        ux, uy, s00, s01, s11 = _leader_command(x, la, t, data, sat)
        lve = ff * ux
        lvn = ff * uy
        out[la, la] = -kp * s00
        out[la, la + 1] = -kp * s01
        out[la + 1, la] = -kp * s01
        out[la + 1, la + 1] = -kp * s11
    else:
        lve = ff * data[_PVE]
        lvn = ff * data[_PVN]
    l00 = ff * out[la, la]
    l01 = ff * out[la, la + 1]
    l11 = ff * out[la + 1, la + 1]
    for i in range(n):
        a = 2 * i
        if i == leader:
            continue
        xi = x[a]
        yi = x[a + 1]
        wx = 0.0  # the follower sum, for the saturation's S (one pass over the pairs)
        wy = 0.0
        for j in range(n):
            if j == i:
                continue
            b = 2 * j
            dx = x[b] - xi
            dy = x[b + 1] - yi
            d = math.sqrt(dx * dx + dy * dy)
            w = d - k
            if sat:
                wx += w * dx
                wy += w * dy
            # M = d/dr [(|r| - k) r] = w I + r r^T / |r| (one division per pair, not three)
            if d > 1e-12:
                inv = 1.0 / d
                m00 = w + dx * dx * inv
                m01 = dx * dy * inv
                m11 = w + dy * dy * inv
            else:
                m00 = w
                m01 = 0.0
                m11 = w
            c00 = kc * m00
            c01 = kc * m01
            c11 = kc * m11
            out[a, b] += c00
            out[a, b + 1] += c01
            out[a + 1, b] += c01
            out[a + 1, b + 1] += c11
            out[a, a] -= c00
            out[a, a + 1] -= c01
            out[a + 1, a] -= c01
            out[a + 1, a + 1] -= c11
        if ff != 0.0 and mode < n:
            # + c J_leader, in the leader's columns
            out[a, la] += l00
            out[a, la + 1] += l01
            out[a + 1, la] += l01
            out[a + 1, la + 1] += l11
        if sat:
            # rows a, a+1 times S = d sat / du at this follower's command k_c w + c v_l
            ux = kc * wx
            uy = kc * wy
            if ff != 0.0:
                ux += lve
                uy += lvn
            _, _, s00, s01, s11 = _sat_command(ux, uy, we, wn, vmax, vmin, sat)
            for q in range(2 * n):
                r0 = out[a, q]
                r1 = out[a + 1, q]
                out[a, q] = s00 * r0 + s01 * r1
                out[a + 1, q] = s01 * r0 + s11 * r1


@njit(nogil=True, inline="always")
def _vjp_impl(mode, x, t, data, v, out, sat):
    n = int(data[_N])
    leader = mode if mode < n else mode - n
    k = data[_K]
    kc = data[_KC]
    vmax = data[_VMAX]
    vmin = data[_VMIN]
    ff = data[_FF]
    we = data[_WE]
    wn = data[_WN]
    la = 2 * leader
    # the leader's S_l = d sat/du at its command (the identity unsaturated)
    s00 = 1.0
    s01 = 0.0
    s11 = 1.0
    lve = 0.0
    lvn = 0.0
    kp = data[_KP]
    if mode < n:
        ux, uy, s00, s01, s11 = _leader_command(x, la, t, data, sat)
        lve = ff * ux
        lvn = ff * uy
    else:
        lve = ff * data[_PVE]
        lvn = ff * data[_PVN]
    # u_i = S_i v_i: follower i's rows of f_x are S_i dU_i/dx (S_i symmetric); u_l = 0.
    # Unsaturated, u is v with the leader's entries zeroed (read from v, no work array).
    u = np.empty(2 * n) if sat else v
    if sat:
        # every follower's command first, for its S (one square root per pair)
        for q in range(2 * n):
            u[q] = 0.0
        for i in range(n):
            xi = x[2 * i]
            yi = x[2 * i + 1]
            for j in range(i + 1, n):
                dx = x[2 * j] - xi
                dy = x[2 * j + 1] - yi
                w = math.sqrt(dx * dx + dy * dy) - k
                u[2 * i] += w * dx
                u[2 * i + 1] += w * dy
                u[2 * j] -= w * dx
                u[2 * j + 1] -= w * dy
    sue = 0.0  # sum of the followers' u_i: the feed-forward's c J_l in the leader's columns
    sun = 0.0
    for i in range(n):
        a = 2 * i
        if i == leader:
            if sat:
                u[a] = 0.0
                u[a + 1] = 0.0
            continue
        if sat:
            ux = kc * u[a]
            uy = kc * u[a + 1]
            if ff != 0.0:
                ux += lve
                uy += lvn
            _, _, f00, f01, f11 = _sat_command(ux, uy, we, wn, vmax, vmin, sat)
            ue = f00 * v[a] + f01 * v[a + 1]
            un = f01 * v[a] + f11 * v[a + 1]
        else:
            ue = v[a]
            un = v[a + 1]
        if sat:
            u[a] = ue
            u[a + 1] = un
        sue += ue
        sun += un
    for q in range(2 * n):
        out[q] = 0.0
    # pair (i, j): follower i's rows hold k_c M on j's columns and -k_c M on its own, and
    # M = w I + r r^T / |r| is even in r, so the pair adds q = k_c M (u_i - u_j) to j's
    # columns and -q to i's (one square root per pair)
    for i in range(n):
        xi = x[2 * i]
        yi = x[2 * i + 1]
        uie = 0.0 if i == leader else u[2 * i]
        uin = 0.0 if i == leader else u[2 * i + 1]
        for j in range(i + 1, n):
            dx = x[2 * j] - xi
            dy = x[2 * j + 1] - yi
            d = math.sqrt(dx * dx + dy * dy)
            w = d - k
            if j == leader:
                ee = uie
                en = uin
            else:
                ee = uie - u[2 * j]
                en = uin - u[2 * j + 1]
            # M e = w e + r (r . e) / |r| (w e where the two vehicles coincide)
            inv = 1.0 / d if d > 1e-12 else 0.0
            re = (dx * ee + dy * en) * inv
            qe = kc * (w * ee + dx * re)
            qn = kc * (w * en + dy * re)
            out[2 * j] += qe
            out[2 * j + 1] += qn
            out[2 * i] -= qe
            out[2 * i + 1] -= qn
    if mode < n:
        # the leader's rows -k_p S_l, and c times them in every follower's rows (S_l symmetric)
        ve = v[la]
        vn = v[la + 1]
        if ff != 0.0:
            ve += ff * sue
            vn += ff * sun
        out[la] -= kp * (s00 * ve + s01 * vn)
        out[la + 1] -= kp * (s01 * ve + s11 * vn)


@njit(nogil=True, inline="always")
def _ft_impl(mode, x, t, data, out, sat):
    n = int(data[_N])
    out[:] = 0.0
    if mode >= n:
        return
    a = 2 * mode
    kp = data[_KP]
    px, py, vx, vy = _path_at(data, t)
    dx = kp * vx
    dy = kp * vy
    ux = kp * (px - x[a])
    uy = kp * (py - x[a + 1])
    we = data[_WE]
    wn = data[_WN]
    if sat:
        # v_l = w + sat(u - w): d/dt through S at the air-relative command u - w
        ax = ux - we
        ay = uy - wn
        g, h = _sat_factor(ax, ay, data[_VMAX], data[_VMIN])
        proj = h * (ax * dx + ay * dy)
        dx, dy = g * dx + proj * ax, g * dy + proj * ay
        ux = we + ax * g
        uy = wn + ay * g
    out[a] = dx
    out[a + 1] = dy
    ff = data[_FF]
    if ff == 0.0:
        return
    # followers: c times the leader's d/dt, through S at their own command when saturated
    k = data[_K]
    kc = data[_KC]
    lve = ff * ux
    lvn = ff * uy
    fe = ff * dx
    fn = ff * dy
    for i in range(n):
        if i == mode:
            continue
        if sat:
            ax, ay = _follower_sum(x, i, n, k)
            wx = kc * ax + lve - we
            wy = kc * ay + lvn - wn
            g, h = _sat_factor(wx, wy, data[_VMAX], data[_VMIN])
            proj = h * (wx * fe + wy * fn)
            out[2 * i] = g * fe + proj * wx
            out[2 * i + 1] = g * fn + proj * wy
        else:
            out[2 * i] = fe
            out[2 * i + 1] = fn


@njit(nogil=True, inline="always")
def _rk4_impl(mode, x, t, h, nsteps, data, k1, k2, k3, k4, tmp, sat):
    m = x.shape[0]
    for _ in range(nsteps):
        _rhs_impl(mode, x, t, data, k1, sat)
        for q in range(m):
            tmp[q] = x[q] + 0.5 * h * k1[q]
        _rhs_impl(mode, tmp, t + 0.5 * h, data, k2, sat)
        for q in range(m):
            tmp[q] = x[q] + 0.5 * h * k2[q]
        _rhs_impl(mode, tmp, t + 0.5 * h, data, k3, sat)
        for q in range(m):
            tmp[q] = x[q] + h * k3[q]
        _rhs_impl(mode, tmp, t + h, data, k4, sat)
        for q in range(m):
            x[q] += h * (k1[q] + 2.0 * k2[q] + 2.0 * k3[q] + k4[q]) / 6.0
        t += h


