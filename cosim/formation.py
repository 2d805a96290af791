"""Planar leader-follower formation model (paper §IV-A) and its cost (11), compiled with numba.

N vehicles, planar state x = [e1, n1, ..., eN, nN] (ENU metres). In mode "vehicle l leads"

    dx_l/dt = k_p (p(t) - x_l)
    dx_i/dt = k_c sum_{j != i} (||x_i - x_j|| - k)(x_j - x_i)      for every follower i,

and in mode "vehicle l pilot-flown" dx_l/dt = v (the pilot's planar velocity, held constant over
a prediction window). The cost is L(x, t) = 1/2 ||C x - p(t)||^2 with C x the centroid.

An optional leader feed-forward ``feed_forward`` = c (0 by default: the paper's model) adds
c dx_l/dt, the leader's own velocity in that mode, to every follower's velocity: what the
JSBSim runner commands its followers (cosim.runner), so that the advisor predicts the formation
the aircraft fly.

An optional smooth speed saturation ``speed_limit`` (off by default: the paper's model) maps
each commanded velocity u of the formation law to u / (1 + (|u| / V)^8)^(1/8): within 1 % of the
identity below 0.73 V, never faster than V, infinitely differentiable (a polynomial in u at 0).
The pilot's velocity is not saturated. With both, a follower's velocity is
sat(k_c sum_j ... + c v_l), v_l = sat(k_p (p - x_l)) the leader's (saturated) velocity or the
pilot's: the saturation bounds the follower's whole command, as the aircraft's airspeed limit
bounds the runner's law-plus-feed-forward command. (Saturating the law alone and adding c v_l
after let the model's followers fly at (1 + c) V, and a leader change to a vehicle far behind
then looked like a speed-up of the whole team: the advisor kept suggesting it.)

Mode numbering (the ``mode`` argument of the kernels): ``0 .. N-1`` = vehicle ``m + 1`` leads,
``N .. 2N-1`` = vehicle ``m - N + 1`` pilot-flown. Use :meth:`FormationModel.mode` rather than
the numbers.

The kernels follow the compiled-kernel contract of :mod:`cosim.timing`; their ``data`` array is
``[N, k, k_p, k_c, speed_limit (0 = off), v_pilot_e, v_pilot_n, feed_forward,
<MissionPath.data>]``.

Default gains (for 20-25 m/s fixed-wing UAVs; derivation in docs/advisor.md):
k = 60 m, k_p = 0.5 1/s, k_c = 0.03 1/(m s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from cosim.mission import _HEADER, _ROW, MissionPath, path_state
from cosim.timing import _engine
from cosim.timing.system import _check_step, grid_args

__all__ = [
    "FormationModel",
    "FormationParams",
    "PlanarFleet",
    "formation_cost",
    "formation_cost_grad",
    "formation_cost_hess",
    "formation_ft",
    "formation_ft_sat",
    "formation_fxx",
    "formation_fxx_sat",
    "formation_insertion",
    "formation_insertion_sat",
    "formation_jac",
    "formation_jac_sat",
    "formation_rhs",
    "formation_rhs_sat",
    "formation_velocity",
    "formation_vjp",
    "formation_vjp_sat",
]

_SAT_P = 8.0  # knee sharpness of the speed saturation (even, so sat is smooth at 0;
# _sat_root takes the 8th root)
_OFF = 8  # the path data starts here in the kernels' data array
# After the path, a table of p(t) and dp/dt at the nodes and midpoints of one RK4 grid
# (FormationModel.tabulate_path): [count, t0, 2 / step, capacity, t1, 2 / far, 2 k1, then
# capacity times, then capacity rows (east, north, east rate, north rate)]; count 0: no table.
# The grid is cosim.timing's: step up to t1 = t0 + k1 step, far beyond.
_TB_HEAD = 7
_TB_CAP = 3  # the capacity's slot in the table's header
_N, _K, _KP, _KC, _VMAX, _PVE, _PVN, _FF = range(8)


@dataclass(frozen=True)
class FormationParams:
    """Gains of the leader-follower law (paper §IV-A) and the optional speed saturation.

    Parameters
    ----------
    k : float
        Desired spacing between every pair of vehicles, m (> 0).
    k_p : float
        Leader's proportional gain towards p(t), 1/s (> 0). A leader on a straight path at
        speed V trails p(t) by V / k_p.
    k_c : float
        Follower consensus gain, 1/(m s) (> 0).
    speed_limit : float or None
        Smooth saturation speed V, m/s (None = off, the paper's model).
    feed_forward : float
        Leader feed-forward c in [0, 1]: every follower's velocity gets c times the leader's
        velocity added (0 = the paper's model).
    """

    k: float = 60.0
    k_p: float = 0.5
    k_c: float = 0.03
    speed_limit: float | None = None
    feed_forward: float = 0.0

    def __post_init__(self) -> None:
        for name in ("k", "k_p", "k_c"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"FormationParams: {name} must be a finite number > 0, "
                                 f"got {v!r}")
        v = self.speed_limit
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                              or not math.isfinite(v) or v <= 0):
            raise ValueError(f"FormationParams: speed_limit must be None or a number > 0 m/s, "
                             f"got {v!r}")
        v = self.feed_forward
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
            raise ValueError(f"FormationParams: feed_forward must be a number in [0, 1], "
                             f"got {v!r}")


# ---------------------------------------------------------------------------------------------
# kernels (contract of cosim.timing: rhs, jac, cost, cost_grad, cost_hess, fxx, ft)


@njit(cache=True, nogil=True, inline="always")
def _table_at(data):
    """Index of the path table in the kernels' data array (right after the path)."""
    return _OFF + _HEADER + _ROW * int(data[_OFF])


@njit(cache=True, nogil=True, inline="always")
def _table_index(data, tb, t):
    """The table slot of time t: 2 k for the grid's node k, 2 k - 1 for the midpoint of the
    step ending there (an index; whether the slot holds t is the caller's test)."""
    if t <= data[tb + 4]:
        return int((t - data[tb + 1]) * data[tb + 2] + 0.5)
    return int(data[tb + 6]) + int((t - data[tb + 4]) * data[tb + 5] + 0.5)


@njit(cache=True, nogil=True, inline="always")
def _path_at(data, t):
    """path_state(data, _OFF, t), from the grid's table when t is one of its times exactly
    (the same numbers: the table holds path_state's), else computed."""
    tb = _table_at(data)
    n = int(data[tb])
    if n > 0:
        i = _table_index(data, tb, t)
        if 0 <= i < n and data[tb + _TB_HEAD + i] == t:
            r = tb + _TB_HEAD + int(data[tb + _TB_CAP]) + 4 * i
            return data[r], data[r + 1], data[r + 2], data[r + 3]
    return path_state(data, _OFF, t)


@njit(cache=True, nogil=True, inline="always")
def _table_put(data, tb, cap, t):
    """Enter p(t) at its slot (_table_index) when that slot is free and in the table; returns
    the index, or -1."""
    i = _table_index(data, tb, t)
    if not (0 <= i < cap and math.isnan(data[tb + _TB_HEAD + i])):
        return -1
    data[tb + _TB_HEAD + i] = t
    r = tb + _TB_HEAD + cap + 4 * i
    data[r], data[r + 1], data[r + 2], data[r + 3] = path_state(data, _OFF, t)
    return i


# The engine's walk of its grid (templates it compiles into its own kernels), compiled for
# the table's fill: the table's times are the grid's by construction.
_base_steps = njit(cache=True, nogil=True, inline="always")(_engine._base_steps)
_base_node = njit(cache=True, nogil=True, inline="always")(_engine._base_node)


@njit(cache=True, nogil=True)
def _tabulate(data, t0, tf, step, k1, far):
    """Fill the table with the engine's grid on [t0, tf]: its base nodes (the walk of
    cosim.timing._engine._grid) and the midpoints t + 0.5 h of their steps, as many as fit."""
    tb = _table_at(data)
    cap = int(data[tb + _TB_CAP])
    k_base, k1, t1 = _base_steps(t0, tf, step, k1, far)
    data[tb] = 0.0
    data[tb + 1] = t0
    data[tb + 2] = 2.0 / step
    data[tb + 4] = t1 if k1 < k_base else math.inf
    data[tb + 5] = 2.0 / far
    data[tb + 6] = 2 * k1
    for i in range(cap):
        data[tb + _TB_HEAD + i] = math.nan   # matches no time
    n = _table_put(data, tb, cap, t0) + 1
    a = t0
    for k in range(1, k_base + 1):
        b = _base_node(k, k_base, k1, t0, t1, tf, step, far)
        n = max(n, _table_put(data, tb, cap, a + 0.5 * (b - a)) + 1)   # the step's midpoint
        n = max(n, _table_put(data, tb, cap, b) + 1)
        a = b
    data[tb] = n


# g(q) = (1 + q)^(-1/8) for q = (r/V)^8 in [0, 1] (|u| <= V: nearly every call), as a
# polynomial of degree 17 in s = 2 q - 1: the Chebyshev interpolant of g on [0, 1] (400
# nodes, numpy.polynomial.chebyshev.chebfit) written in monomials of s, within 1.3e-15 of
# g relative (tests/advisor/test_formation_model.py). Evaluated by Estrin's scheme, its
# latency is about a third of that of three square roots and a division; the saturation is
# on the rhs's critical path twice (the leader's, then the followers' through the
# feed-forward).
_GC = (0.9505798249541416, -0.03960749270642286, 0.00742640488239713,
       -0.0017534567083258737, 0.00045662935261666314, -0.00012557307217727734,
       3.575342910741761e-05, -1.0428082497847774e-05, 3.0959133685383984e-06,
       -9.316428541193345e-07, 2.8315676472217914e-07, -8.687533016666159e-08,
       2.7212440651685475e-08, -8.460699548816955e-09, 2.28646574076678e-09,
       -7.186199601258284e-10, 4.1503367686673074e-10, -1.307361877345283e-10)


@njit(cache=True, nogil=True, inline="always")
def _sat_root(q):
    """(1 + q)^(-1/8) for q >= 0: the polynomial _GC on [0, 1], else three square roots."""
    if q > 1.0:
        # pow() cost ~10x more here (measured)
        return 1.0 / math.sqrt(math.sqrt(math.sqrt(1.0 + q)))
    c = _GC
    s = 2.0 * q - 1.0
    s2 = s * s
    s4 = s2 * s2
    s8 = s4 * s4
    a0 = (c[0] + c[1] * s) + (c[2] + c[3] * s) * s2
    a1 = (c[4] + c[5] * s) + (c[6] + c[7] * s) * s2
    a2 = (c[8] + c[9] * s) + (c[10] + c[11] * s) * s2
    a3 = (c[12] + c[13] * s) + (c[14] + c[15] * s) * s2
    a4 = c[16] + c[17] * s
    return (a0 + a1 * s4) + ((a2 + a3 * s4) + a4 * s8) * s8


@njit(cache=True, nogil=True, inline="always")
def _sat_factor(ux, uy, vmax):
    """Return (g, h): sat(u) = g u and d sat/du = g I + h u u^T.

    g(r) = (1 + (r/V)^P)^(-1/P) with P = _SAT_P: |sat(u)| = r g(r) rises monotonically to V;
    a polynomial in u near 0, so smooth; within 1 % of the identity up to 0.73 V.
    """
    # 1/V^2 depends on the data only: inlined into a kernel it is formed once, off the
    # critical path, which then multiplies instead of dividing (a division's latency is
    # about four multiplications')
    iv2 = 1.0 / (vmax * vmax)
    r2 = (ux * ux + uy * uy) * iv2
    q4 = r2 * r2
    qp = q4 * q4  # (r/V)^8
    base = 1.0 + qp
    g = _sat_root(qp)
    # h = g'(r) / r = -(r/V)^(P-2) / V^2 * base^(-1/P - 1)
    h = -(q4 * r2) * iv2 * g / base
    return g, h


# Each kernel exists twice, without and with the saturation, generated from one inlined
# implementation with a constant flag: a run-time "if saturated" branch let LLVM speculate the
# pow() of the saturation and made the unsaturated rhs 3x slower (measured).


@njit(cache=True, nogil=True, inline="always")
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


@njit(cache=True, nogil=True, inline="always")
def _rhs_impl(mode, x, t, data, out, sat):
    n = int(data[_N])
    leader = mode if mode < n else mode - n
    k = data[_K]
    kc = data[_KC]
    vmax = data[_VMAX]
    ff = data[_FF]
    # the follower sums sum_j (|r_ij| - k) r_ij into out. From 8 vehicles on, one square root
    # per pair (r_ji = -r_ij), accumulated in memory: each vehicle receives its terms in
    # ascending j, as _follower_sum adds them, and -(w r) is exact, so both branches give the
    # same sums bit for bit. Below, the per-follower sums in registers are faster (measured:
    # the in-memory accumulation doubled the saturated forward pass at N = 3).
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
        px, py, _, _ = _path_at(data, t)
        kp = data[_KP]
        ux = kp * (px - x[a])
        uy = kp * (py - x[a + 1])
        if sat:
            g, _ = _sat_factor(ux, uy, vmax)
            ux *= g
            uy *= g
        out[a] = ux
        out[a + 1] = uy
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
        if sat:
            g, _ = _sat_factor(ux, uy, vmax)
            ux *= g
            uy *= g
        out[2 * i] = ux
        out[2 * i + 1] = uy


@njit(cache=True, nogil=True)
def formation_rhs(mode, x, t, data, out):
    """``out[:] = f_mode(x, t)``: (2N,) planar velocities, m/s (no saturation)."""
    _rhs_impl(mode, x, t, data, out, False)


@njit(cache=True, nogil=True)
def formation_rhs_sat(mode, x, t, data, out):
    """As :func:`formation_rhs`, with the speed saturation of ``data[4]`` m/s."""
    _rhs_impl(mode, x, t, data, out, True)


@njit(cache=True, nogil=True, inline="always")
def _jac_impl(mode, x, t, data, out, sat):
    n = int(data[_N])
    leader = mode if mode < n else mode - n
    k = data[_K]
    kc = data[_KC]
    vmax = data[_VMAX]
    ff = data[_FF]
    out[:, :] = 0.0
    # the leader first: its velocity (times c) enters every follower's command, and c times
    # its Jacobian block every follower's rows (a pilot-flown leader's velocity is constant)
    la = 2 * leader
    lve = 0.0
    lvn = 0.0
    if mode < n:
        kp = data[_KP]
        s00 = 1.0
        s01 = 0.0
        s11 = 1.0
        px, py, _, _ = _path_at(data, t)
        ux = kp * (px - x[la])
        uy = kp * (py - x[la + 1])
        if sat:
            g, h = _sat_factor(ux, uy, vmax)
            s00 = g + h * ux * ux
            s01 = h * ux * uy
            s11 = g + h * uy * uy
            ux *= g
            uy *= g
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
            g, h = _sat_factor(ux, uy, vmax)
            s00 = g + h * ux * ux
            s01 = h * ux * uy
            s11 = g + h * uy * uy
            for q in range(2 * n):
                r0 = out[a, q]
                r1 = out[a + 1, q]
                out[a, q] = s00 * r0 + s01 * r1
                out[a + 1, q] = s01 * r0 + s11 * r1


@njit(cache=True, nogil=True)
def formation_jac(mode, x, t, data, out):
    """``out = df_mode/dx``: (2N, 2N), 1/s (no saturation)."""
    _jac_impl(mode, x, t, data, out, False)


@njit(cache=True, nogil=True)
def formation_jac_sat(mode, x, t, data, out):
    """As :func:`formation_jac`, with the speed saturation."""
    _jac_impl(mode, x, t, data, out, True)


@njit(cache=True, nogil=True, inline="always")
def _vjp_impl(mode, x, t, data, v, out, sat):
    n = int(data[_N])
    leader = mode if mode < n else mode - n
    k = data[_K]
    kc = data[_KC]
    vmax = data[_VMAX]
    ff = data[_FF]
    la = 2 * leader
    # the leader's S_l = d sat/du at its command (the identity unsaturated)
    s00 = 1.0
    s01 = 0.0
    s11 = 1.0
    lve = 0.0
    lvn = 0.0
    kp = data[_KP]
    if mode < n:
        px, py, _, _ = _path_at(data, t)
        ux = kp * (px - x[la])
        uy = kp * (py - x[la + 1])
        if sat:
            g, h = _sat_factor(ux, uy, vmax)
            s00 = g + h * ux * ux
            s01 = h * ux * uy
            s11 = g + h * uy * uy
            ux *= g
            uy *= g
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
            g, h = _sat_factor(ux, uy, vmax)
            f00 = g + h * ux * ux
            f01 = h * ux * uy
            f11 = g + h * uy * uy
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
        we = v[la]
        wn = v[la + 1]
        if ff != 0.0:
            we += ff * sue
            wn += ff * sun
        out[la] -= kp * (s00 * we + s01 * wn)
        out[la + 1] -= kp * (s01 * we + s11 * wn)


@njit(cache=True, nogil=True)
def formation_vjp(mode, x, t, data, v, out):
    """``out[:] = v . df_mode/dx`` (2N,) without forming the Jacobian: O(N^2), one square
    root per pair of vehicles (no saturation)."""
    _vjp_impl(mode, x, t, data, v, out, False)


@njit(cache=True, nogil=True)
def formation_vjp_sat(mode, x, t, data, v, out):
    """As :func:`formation_vjp`, with the speed saturation."""
    _vjp_impl(mode, x, t, data, v, out, True)


@njit(cache=True, nogil=True, inline="always")
def _sat_second(ux, uy, g, h, vmax, px, py, qx, qy):
    """d2 sat/du2 [p, q] at u (2-vector), given g and h of :func:`_sat_factor`.

    sat(u) = g u, d sat[p] = g p + h (u.p) u, so
    d2 sat[p, q] = h ((u.q) p + (u.p) q + (p.q) u) + h2 (u.p)(u.q) u with h2 = h'(r) / r
    = h^2 / g + (h / r^2) (P - 2 - P z / (1 + z)), z = (r/V)^P; h / r^2 is formed without
    dividing by r^2 (finite at u = 0).
    """
    iv2 = 1.0 / (vmax * vmax)
    r2 = (ux * ux + uy * uy) * iv2
    q4 = r2 * r2
    z = q4 * q4
    base = 1.0 + z
    h_r2 = -q4 * (iv2 * iv2) * g / base
    h2 = h * h / g + h_r2 * (_SAT_P - 2.0 - _SAT_P * z / base)
    up = ux * px + uy * py
    uq = ux * qx + uy * qy
    pq = px * qx + py * qy
    c = h * pq + h2 * up * uq
    return h * (uq * px + up * qx) + c * ux, h * (uq * py + up * qy) + c * uy


@njit(cache=True, nogil=True, inline="always")
def _fxx_impl(mode, x, t, data, lam, u, v, sat):
    n = int(data[_N])
    leader = mode if mode < n else mode - n
    k = data[_K]
    kc = data[_KC]
    vmax = data[_VMAX]
    ff = data[_FF]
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
            # f = sat(k_p (p - x_l)): linear inside, so only d2 sat contributes
            g, h = _sat_factor(ux, uy, vmax)
            d2e, d2n = _sat_second(ux, uy, g, h, vmax, pe, pn, qe, qn)
            vle = g * ux
            vln = g * uy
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
            # f_i = sat(U), U = k_c w + c v_l: d2 f_i = S(U) d2U + d2 sat[dU_u, dU_v]
            ux = kc * wx + ff * vle
            uy = kc * wy + ff * vln
            g, h = _sat_factor(ux, uy, vmax)
            s00 = g + h * ux * ux
            s01 = h * ux * uy
            s11 = g + h * uy * uy
            sx, sy = _sat_second(ux, uy, g, h, vmax, kc * dux + ff * due, kc * duy + ff * dun,
                                 kc * dvx + ff * dve, kc * dvy + ff * dvn)
            hx = kc * gx + ff * d2e
            hy = kc * gy + ff * d2n
            acc += lam[a] * (s00 * hx + s01 * hy + sx) + lam[a + 1] * (s01 * hx + s11 * hy + sy)
        elif sat:
            # d2 [k_c sat(k_c w)] = k_c (S(k_c w) k_c d2w + d2 sat[k_c dw_u, k_c dw_v])
            ux = kc * wx
            uy = kc * wy
            g, h = _sat_factor(ux, uy, vmax)
            s00 = g + h * ux * ux
            s01 = h * ux * uy
            s11 = g + h * uy * uy
            sx, sy = _sat_second(ux, uy, g, h, vmax, kc * dux, kc * duy, kc * dvx, kc * dvy)
            acc += lam[a] * (kc * (s00 * gx + s01 * gy) + sx) \
                + lam[a + 1] * (kc * (s01 * gx + s11 * gy) + sy)
        else:  # the leader's law is linear: c v_l adds nothing here
            acc += kc * (lam[a] * gx + lam[a + 1] * gy)
    return acc


@njit(cache=True, nogil=True)
def formation_fxx(mode, x, t, data, lam, u, v):
    """``lam . f_xx[u, v]`` for the unsaturated model (the leader's law is linear in x, and
    so is the feed-forward of it)."""
    return _fxx_impl(mode, x, t, data, lam, u, v, False)


@njit(cache=True, nogil=True)
def formation_fxx_sat(mode, x, t, data, lam, u, v):
    """As :func:`formation_fxx`, with the speed saturation (chain rule through sat)."""
    return _fxx_impl(mode, x, t, data, lam, u, v, True)


@njit(cache=True, nogil=True, inline="always")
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
    if sat:
        g, h = _sat_factor(ux, uy, data[_VMAX])
        proj = h * (ux * dx + uy * dy)
        dx, dy = g * dx + proj * ux, g * dy + proj * uy
        ux *= g
        uy *= g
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
            wx = kc * ax + lve
            wy = kc * ay + lvn
            g, h = _sat_factor(wx, wy, data[_VMAX])
            proj = h * (wx * fe + wy * fn)
            out[2 * i] = g * fe + proj * wx
            out[2 * i + 1] = g * fn + proj * wy
        else:
            out[2 * i] = fe
            out[2 * i + 1] = fn


@njit(cache=True, nogil=True)
def formation_ft(mode, x, t, data, out):
    """``out = partial f_mode / partial t``: only the autonomous leader sees p(t) move (and,
    through the feed-forward, its followers)."""
    _ft_impl(mode, x, t, data, out, False)


@njit(cache=True, nogil=True)
def formation_ft_sat(mode, x, t, data, out):
    """As :func:`formation_ft`, with the speed saturation."""
    _ft_impl(mode, x, t, data, out, True)


@njit(cache=True, nogil=True, inline="always")
def _centroid_error(x, t, data):
    n = int(data[_N])
    cx = 0.0
    cy = 0.0
    for i in range(n):
        cx += x[2 * i]
        cy += x[2 * i + 1]
    px, py, _, _ = _path_at(data, t)
    return cx / n - px, cy / n - py, n


@njit(cache=True, nogil=True)
def formation_cost(x, t, data):
    """L(x, t) = 1/2 ||C x - p(t)||^2, m^2."""
    ex, ey, _ = _centroid_error(x, t, data)
    return 0.5 * (ex * ex + ey * ey)


@njit(cache=True, nogil=True)
def formation_cost_grad(x, t, data, out):
    """``out = L_x``: (2N,)."""
    ex, ey, n = _centroid_error(x, t, data)
    ge = ex / n  # the same quotient for every vehicle: two divisions, not 2N
    gn = ey / n
    for i in range(n):
        out[2 * i] = ge
        out[2 * i + 1] = gn


@njit(cache=True, nogil=True)
def formation_cost_hess(x, t, data, out):
    """``out = L_xx``: (2N, 2N), constant C^T C."""
    n = int(data[_N])
    w = 1.0 / (n * n)
    out[:, :] = 0.0
    for i in range(n):
        for j in range(n):
            out[2 * i, 2 * j] = w
            out[2 * i + 1, 2 * j + 1] = w


@njit(cache=True, nogil=True, inline="always")
def _insertion_impl(cur, data, T, X, LAM, out, sat):
    n = int(data[_N])
    leader = cur if cur < n else cur - n
    k = data[_K]
    kc = data[_KC]
    kp = data[_KP]
    vmax = data[_VMAX]
    ff = data[_FF]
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
            if sat:
                g, _ = _sat_factor(ux, uy, vmax)
                ux *= g
                uy *= g
            fol[i, 0] = ux
            fol[i, 1] = uy
            ux = kp * (px - x[2 * i])
            uy = kp * (py - x[2 * i + 1])
            if sat:
                g, _ = _sat_factor(ux, uy, vmax)
                ux *= g
                uy *= g
            lead[i, 0] = ux
            lead[i, 1] = uy
        if cur < n:
            ce = lead[leader, 0]
            cn = lead[leader, 1]
        else:
            ce = data[_PVE]
            cn = data[_PVN]
        a = 2 * leader
        if ff != 0.0:
            _insertion_ff_node(q, leader, cur < n, ce, cn, raw, lead, LAM, out, n, ff, sat,
                               vmax)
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


@njit(cache=True, nogil=True, inline="always")
def _ff_follower(raw, i, lve, lvn, sat, vmax):
    """Follower i's velocity given c times its leader's, as :func:`_rhs_impl` forms it."""
    ux = raw[i, 0] + lve
    uy = raw[i, 1] + lvn
    if sat:
        g, _ = _sat_factor(ux, uy, vmax)
        ux *= g
        uy *= g
    return ux, uy


@njit(cache=True, nogil=True, inline="always")
def _insertion_ff_node(q, leader, autonomous, ce, cn, raw, lead, LAM, out, n, ff, sat, vmax):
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
                fje, fjn = _ff_follower(raw, i, ff * lead[j, 0], ff * lead[j, 1], sat, vmax)
            if i == leader:  # leads (or is flown) in the running mode
                fce = ce
                fcn = cn
            else:
                fce, fcn = _ff_follower(raw, i, ff * ce, ff * cn, sat, vmax)
            s += LAM[q, 2 * i] * (fje - fce)
            s += LAM[q, 2 * i + 1] * (fjn - fcn)
        out[q, j] = s


@njit(cache=True, nogil=True)
def formation_insertion(cur, data, T, X, LAM, out):
    """Mode-insertion gradients of every autonomous leader into the running mode ``cur``.

    ``out[q, j] = lam(t_q) . (f_j - f_cur)(x(t_q), t_q)`` for every vehicle index j
    (0 for the running leader; while pilot-flown, column of the flown vehicle = handing it
    back to itself). The same numbers as the engine's insertion gradient mode by mode, for all
    N modes in one O(N^2) pass per node instead of N: f_j - f_cur is nonzero only in the rows
    of the two vehicles that swap roles (in every row with the feed-forward on: still O(N^2)).

    Parameters
    ----------
    cur : int
        Mode running over the whole trajectory.
    data : kernels' data array
    T : (K+1,) node times, s.
    X : (K+1, 2N) states, m.
    LAM : (K+1, 2N) costates.
    out : (K+1, N) float64, written.
    """
    _insertion_impl(cur, data, T, X, LAM, out, False)


@njit(cache=True, nogil=True)
def formation_insertion_sat(cur, data, T, X, LAM, out):
    """As :func:`formation_insertion`, with the speed saturation."""
    _insertion_impl(cur, data, T, X, LAM, out, True)


@njit(cache=True, nogil=True, inline="always")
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


@njit(cache=True, nogil=True)
def _rk4_fleet(mode, x, t, h, nsteps, data, k1, k2, k3, k4, tmp):
    _rk4_impl(mode, x, t, h, nsteps, data, k1, k2, k3, k4, tmp, False)


@njit(cache=True, nogil=True)
def _rk4_fleet_sat(mode, x, t, h, nsteps, data, k1, k2, k3, k4, tmp):
    _rk4_impl(mode, x, t, h, nsteps, data, k1, k2, k3, k4, tmp, True)


@njit(cache=True, nogil=True, inline="always")
def _max_abs_row_sum(A):
    r = 0.0
    for i in range(A.shape[0]):
        s = 0.0
        for k in range(A.shape[1]):
            s += abs(A[i, k])
        r = max(r, s)
    return r


# (the Jacobian kernel is a global here, not an argument: a dispatcher passed as an argument
# costs tens of microseconds per call to type)
@njit(cache=True, nogil=True)
def _stiffness(mode, x, t, data, A):
    formation_jac(mode, x, t, data, A)
    return _max_abs_row_sum(A)


@njit(cache=True, nogil=True)
def _stiffness_sat(mode, x, t, data, A):
    formation_jac_sat(mode, x, t, data, A)
    return _max_abs_row_sum(A)


# ---------------------------------------------------------------------------------------------
# Python side


def _check_positions(positions: Any, where: str) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
        raise ValueError(f"{where}: positions must be an (N, 2) array with N >= 2, got shape "
                         f"{p.shape}")
    # a finite sum of squares means every entry is finite (the full test only when it is
    # not: NaN, inf, or entries beyond 1e154), at a third of the cost on the on-line path
    if not math.isfinite(float(np.vdot(p, p))) and not np.all(np.isfinite(p)):
        raise ValueError(f"{where}: positions contain a non-finite value")
    return p


def _check_leader(leader: Any, n: int, where: str) -> int:
    if isinstance(leader, bool) or not isinstance(leader, int | np.integer) or \
            not 1 <= leader <= n:
        raise ValueError(f"{where}: leader must be a vehicle id in 1..{n}, got {leader!r}")
    return int(leader)


def _check_pilot(pilot_velocity: Any, where: str) -> np.ndarray | None:
    if pilot_velocity is None:
        return None
    v = np.asarray(pilot_velocity, dtype=np.float64)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: pilot_velocity must be a finite (2,) ENU velocity in m/s, "
                         f"got {pilot_velocity!r}")
    return v


class FormationModel:
    """The formation of N vehicles as a switched system for :mod:`cosim.timing`.

    Parameters
    ----------
    params : FormationParams
    path : MissionPath
    n_vehicles : int
        N >= 2.
    path_table : int
        Room for this many grid times in the path table (:meth:`tabulate_path`); 0: none.

    Attributes
    ----------
    data : (8 + len(path.data) + 7 + 5 path_table,) float64
        The kernels' data array; :meth:`set_pilot_velocity` and :meth:`tabulate_path` change
        it in place.
    n_states : int
        2N.
    n_modes : int
        2N (N autonomous-leader modes, then N pilot-flown modes).
    """

    def __init__(self, params: FormationParams, path: MissionPath, n_vehicles: int,
                 path_table: int = 0):
        if not isinstance(params, FormationParams):
            raise ValueError(f"FormationModel: params must be FormationParams, got "
                             f"{type(params).__name__}")
        if not isinstance(path, MissionPath):
            raise ValueError(f"FormationModel: path must be a MissionPath, got "
                             f"{type(path).__name__}")
        if isinstance(n_vehicles, bool) or not isinstance(n_vehicles, int | np.integer) or \
                n_vehicles < 2:
            raise ValueError(f"FormationModel: n_vehicles must be an integer >= 2, got "
                             f"{n_vehicles!r}")
        self.params = params
        self.path = path
        self.n_vehicles = int(n_vehicles)
        self.n_states = 2 * self.n_vehicles
        self.n_modes = 2 * self.n_vehicles
        if isinstance(path_table, bool) or not isinstance(path_table, int) or path_table < 0:
            raise ValueError(f"FormationModel: path_table must be an integer >= 0, got "
                             f"{path_table!r}")
        head = np.array([self.n_vehicles, params.k, params.k_p, params.k_c,
                         params.speed_limit or 0.0, 0.0, 0.0, float(params.feed_forward)])
        table = np.zeros(_TB_HEAD + 5 * path_table)
        table[_TB_CAP] = path_table
        self.data = np.concatenate([head, path.data, table])
        self._jac_buf = np.empty((self.n_states, self.n_states))

    def tabulate_path(self, t0: float, tf: float, step) -> None:
        """Tabulate p(t) and dp/dt at the nodes and midpoints of the RK4 grid of ``step`` (a
        float, or ``(step, near, far_step)`` as in ``SwitchedSystem.evaluate``) on [t0, tf],
        at the times exactly as cosim.timing forms them, as many as the table holds: there the
        kernels read them instead of searching the path's segments (and evaluating an arc's
        sine and cosine), 8 times per RK4 step; the same numbers, so the results are the same
        bit for bit. Other times are computed as before."""
        try:
            step = _check_step(step)
        except ValueError as exc:
            raise ValueError(f"FormationModel.tabulate_path: {exc}") from None
        if not (math.isfinite(t0) and math.isfinite(tf) and tf > t0):
            raise ValueError(f"FormationModel.tabulate_path: need t0 < tf finite, got {t0!r}, "
                             f"{tf!r}")
        h, k1, far = grid_args(step)
        _tabulate(self.data, float(t0), float(tf), h, k1, far)

    def mode(self, leader: int, pilot: bool = False) -> int:
        """Mode index of "vehicle ``leader`` (id 1..N) leads", or of it being pilot-flown."""
        leader = _check_leader(leader, self.n_vehicles, "FormationModel.mode")
        return leader - 1 + (self.n_vehicles if pilot else 0)

    def sequence(self, leaders: list[int], pilot_first: bool = False) -> list[int]:
        """Mode sequence for the leader ids ``leaders``; the first may be pilot-flown.

        Raises
        ------
        ValueError
            If a leader id does not name one of the N vehicles.
        """
        out = []
        for q, l in enumerate(leaders):
            if isinstance(l, bool) or not isinstance(l, int | np.integer) or \
                    not 1 <= l <= self.n_vehicles:
                raise ValueError(f"leader sequence {list(leaders)}: entry {q + 1} ({l!r}) is "
                                 f"not a vehicle id in 1..{self.n_vehicles}")
            out.append(self.mode(int(l), pilot=pilot_first and q == 0))
        return out

    def set_pilot_velocity(self, v: Any) -> None:
        """Set the pilot's planar velocity (2,) m/s used by the pilot-flown modes."""
        v = _check_pilot(v, "FormationModel.set_pilot_velocity")
        d = self.data
        if v is None:
            d[_PVE] = d[_PVN] = 0.0
        else:
            d[_PVE:_PVN + 1] = v

    # plain callables (tests and the generic engine path) ----------------------------------

    def f(self, mode: int, x: np.ndarray, t: float) -> np.ndarray:
        """f_mode(x, t): (2N,)."""
        out = np.empty(self.n_states)
        rhs = formation_rhs if self.params.speed_limit is None else formation_rhs_sat
        rhs(mode, np.asarray(x, dtype=np.float64), float(t), self.data, out)
        return out

    def dfdx(self, mode: int, x: np.ndarray, t: float) -> np.ndarray:
        """df_mode/dx: (2N, 2N)."""
        out = np.empty((self.n_states, self.n_states))
        jac = formation_jac if self.params.speed_limit is None else formation_jac_sat
        jac(mode, np.asarray(x, dtype=np.float64), float(t), self.data, out)
        return out

    def vjp(self, mode: int, x: np.ndarray, t: float, v: np.ndarray) -> np.ndarray:
        """v . df_mode/dx: (2N,)."""
        out = np.empty(self.n_states)
        fn = formation_vjp if self.params.speed_limit is None else formation_vjp_sat
        fn(mode, np.asarray(x, dtype=np.float64), float(t), self.data,
           np.asarray(v, dtype=np.float64), out)
        return out

    def stiffness(self, mode: int, x: np.ndarray, t: float) -> float:
        """Gershgorin's bound max_i sum_k |df_mode/dx|_ik >= |lambda| (1/s), in one compiled
        call (the advisor sizes its RK4 step with it on every tick)."""
        fn = _stiffness if self.params.speed_limit is None else _stiffness_sat
        return float(fn(int(mode), np.asarray(x, dtype=np.float64), float(t), self.data,
                        self._jac_buf))

    def cost(self, x: np.ndarray, t: float) -> float:
        """L(x, t), m^2."""
        return float(formation_cost(np.asarray(x, dtype=np.float64), float(t), self.data))

    def cost_grad(self, x: np.ndarray, t: float) -> np.ndarray:
        """L_x: (2N,)."""
        out = np.empty(self.n_states)
        formation_cost_grad(np.asarray(x, dtype=np.float64), float(t), self.data, out)
        return out

    def cost_hess(self, x: np.ndarray, t: float) -> np.ndarray:
        """L_xx: (2N, 2N)."""
        out = np.empty((self.n_states, self.n_states))
        formation_cost_hess(np.asarray(x, dtype=np.float64), float(t), self.data, out)
        return out

    def insertion_gradients(self, mode: int, times: np.ndarray, states: np.ndarray,
                            costate: np.ndarray) -> np.ndarray:
        """Insertion gradients of every autonomous leader into ``mode``, in one pass.

        Parameters
        ----------
        mode : int
            The mode running over the whole trajectory (a single-mode evaluation).
        times : (K+1,) float64, s.
        states, costate : (K+1, 2N) float64, e.g. ``Evaluation.states`` and ``.costate``.

        Returns
        -------
        (K+1, N) float64
            Column j = ``Evaluation.insertion_gradient(j)`` (bit for bit), mode j = vehicle
            j + 1 leading; O(N^2) per node for all N columns instead of O(N^2) per column.
        """
        if not 0 <= int(mode) < self.n_modes:
            raise ValueError(f"FormationModel.insertion_gradients: mode {mode!r} does not "
                             f"exist (modes 0..{self.n_modes - 1})")
        times = np.ascontiguousarray(times, dtype=np.float64)
        states = np.ascontiguousarray(states, dtype=np.float64)
        costate = np.ascontiguousarray(costate, dtype=np.float64)
        k = times.shape[0]
        if states.shape != (k, self.n_states) or costate.shape != (k, self.n_states):
            raise ValueError(f"FormationModel.insertion_gradients: states and costate must "
                             f"be ({k}, {self.n_states}), got {states.shape} and "
                             f"{costate.shape}")
        out = np.empty((k, self.n_vehicles))
        fn = formation_insertion if self.params.speed_limit is None else \
            formation_insertion_sat
        fn(int(mode), self.data, times, states, costate, out)
        return out

    def kernels(self) -> dict[str, Any]:
        """The compiled kernels as keyword arguments for the engine."""
        common = dict(cost=formation_cost, cost_grad=formation_cost_grad,
                      cost_hess=formation_cost_hess)
        if self.params.speed_limit is None:
            return dict(rhs=formation_rhs, jac=formation_jac, fxx=formation_fxx,
                        ft=formation_ft, vjp=formation_vjp, **common)
        return dict(rhs=formation_rhs_sat, jac=formation_jac_sat, fxx=formation_fxx_sat,
                    ft=formation_ft_sat, vjp=formation_vjp_sat, **common)

    def system(self) -> Any:
        """A compiled :class:`cosim.timing.SwitchedSystem` over all 2N modes."""
        from cosim.timing import SwitchedSystem

        return SwitchedSystem.from_kernels(self.n_states, self.n_modes, data=self.data,
                                           **self.kernels())

    def plain_system(self) -> Any:
        """The same system from plain Python callables (slow; for cross-checks)."""
        from cosim.timing import Mode, SwitchedSystem

        modes = [Mode(lambda x, t, m=m: self.f(m, x, t), lambda x, t, m=m: self.dfdx(m, x, t))
                 for m in range(self.n_modes)]
        return SwitchedSystem(modes=modes, cost=self.cost, cost_grad=self.cost_grad,
                              cost_hess=self.cost_hess)


def formation_velocity(positions: Any, t: float, leader: int, params: FormationParams,
                       path: MissionPath, pilot_velocity: Any = None) -> np.ndarray:
    """Commanded planar velocity of every vehicle for the current state.

    Parameters
    ----------
    positions : (N, 2) float
        Row i = vehicle i+1, ENU metres.
    t : float
        Simulation (= path) time, s.
    leader : int
        Leader's vehicle id (1..N).
    params : FormationParams
    path : MissionPath
    pilot_velocity : (2,) float or None
        When given, the leader is pilot-flown and commanded exactly this velocity (m/s).

    Returns
    -------
    (N, 2) float64, ENU m/s.
    """
    p = _check_positions(positions, "formation_velocity")
    model = FormationModel(params, path, p.shape[0])
    mode = model.mode(_check_leader(leader, p.shape[0], "formation_velocity"),
                      pilot=pilot_velocity is not None)
    model.set_pilot_velocity(pilot_velocity)
    return model.f(mode, p.ravel(), t).reshape(-1, 2)


class PlanarFleet:
    """The planar model as the "truth" of a simulation: integrates the formation itself.

    Parameters
    ----------
    params : FormationParams
    path : MissionPath
    positions0 : (N, 2) float
        Initial positions, ENU metres; row i = vehicle i+1.
    t0 : float
        Initial time, s.
    max_step : float
        Largest RK4 sub-step, s; :meth:`step` splits longer steps, and splits further where
        the follower law is stiff (vehicles far apart), so that h |lambda| <= 2.5.
    """

    def __init__(self, params: FormationParams, path: MissionPath, positions0: Any,
                 t0: float = 0.0, max_step: float = 0.05):
        p = _check_positions(positions0, "PlanarFleet")
        if not (math.isfinite(max_step) and max_step > 0):
            raise ValueError(f"PlanarFleet: max_step must be > 0 s, got {max_step!r}")
        self.model = FormationModel(params, path, p.shape[0])
        self._x = p.ravel().copy()
        self.t = float(t0)
        self.max_step = float(max_step)
        m = self._x.shape[0]
        self._buf = [np.empty(m) for _ in range(5)]

    @property
    def n_vehicles(self) -> int:
        """N."""
        return self.model.n_vehicles

    @property
    def positions(self) -> np.ndarray:
        """Current positions (N, 2), ENU metres (a copy)."""
        return self._x.reshape(-1, 2).copy()

    def velocities(self, leader: int, pilot_velocity: Any = None) -> np.ndarray:
        """Commanded velocities (N, 2) m/s at the current state."""
        mode = self.model.mode(leader, pilot=pilot_velocity is not None)
        self.model.set_pilot_velocity(pilot_velocity)
        return self.model.f(mode, self._x, self.t).reshape(-1, 2)

    def step(self, dt: float, leader: int, pilot_velocity: Any = None) -> np.ndarray:
        """Advance by ``dt`` s with ``leader`` leading (pilot-flown at ``pilot_velocity``).

        Returns the new positions (N, 2).
        """
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"PlanarFleet.step: dt must be > 0 s, got {dt!r}")
        mode = self.model.mode(leader, pilot=pilot_velocity is not None)
        self.model.set_pilot_velocity(pilot_velocity)
        nsteps = max(1, math.ceil(dt / self.max_step - 1e-9))
        # the follower law is stiff when the vehicles are far apart: keep h |lambda| <= 2.5
        # (RK4 is stable to 2.78), |lambda| bounded by the Jacobian's largest row sum
        r = float(np.max(np.sum(np.abs(self.model.dfdx(mode, self._x, self.t)), axis=1)))
        nsteps = max(nsteps, math.ceil(dt * r / 2.5 - 1e-9))
        rk4 = _rk4_fleet if self.model.params.speed_limit is None else _rk4_fleet_sat
        rk4(mode, self._x, self.t, dt / nsteps, nsteps, self.model.data, *self._buf)
        self.t += dt
        if not np.all(np.isfinite(self._x)):
            raise ValueError(f"PlanarFleet.step: the state became non-finite at t = "
                             f"{self.t:.3f} s")
        return self.positions
