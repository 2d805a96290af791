"""The smooth speed saturation sat(u) = u / (1 + (|u| / V)^8)^(1/8) and its derivatives.

Within 1 % of the identity below 0.73 V, never faster than V, infinitely differentiable (a
polynomial in u at 0). Compiled helpers, inlined into the formation kernels.

With a minimum airspeed V_min > 0 (0 = off: the upper bound alone, bit for bit), the command
is first raised by the same family's lower bound,

    lift(u) = u (1 + (V_min^2 / (|u|^2 + eps^2))^4)^(1/8),   eps = _LIFT_EPS V_min,

|lift(u)| close to max(|u|, V_min) once |u| > eps, then saturated: sat(lift(u)). Both maps
are radial (a factor times u), so the result is G(|u|^2) u with d/du = G I + h u u^T as
without it. A command of no direction (|u| -> 0, "stop here", which the aircraft fly at
V_min along a held heading) has no direction to raise along: the lift goes through 0, with a
slope V_min / eps there, so the model flies such commands slowly. Infinitely differentiable.
"""

from __future__ import annotations

import math

from numba import njit

_SAT_P = 8.0  # knee sharpness (even, so sat is smooth at 0; _sat_root takes the 8th root)
#: The minimum airspeed's hole at a command of no direction, in units of V_min: the lift's
#: slope at 0 is 1 / _LIFT_EPS = 10. 0.1 against 0.25 (slope 4): 2.1 m against 4.1 m RMS of
#: the 10 s prediction in calm air (tools/prediction_error.py, docs/advisor.md).
_LIFT_EPS = 0.1

# g(q) = (1 + q)^(-1/8) for q = (r/V)^8 in [0, 1] (|u| <= V: nearly every call), as a
# polynomial of degree 17 in s = 2 q - 1: the Chebyshev interpolant of g on [0, 1] (400
# nodes, numpy.polynomial.chebyshev.chebfit) written in monomials of s, within 1.3e-15 of
# g relative (tests/advisor/test_formation_model.py). A polynomial by Estrin's scheme has a
# shorter latency than square roots and a division, and the saturation is on the rhs's
# critical path twice (the leader's, then the followers' through the feed-forward).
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
        # three square roots rather than pow(), which is much slower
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
def _upper(Q, vmax):
    """(U, 2 U', 4 U'') of the upper bound's factor U(Q) = (1 + (Q/V^2)^4)^(-1/8), Q = |u|^2,
    derivatives in Q (so sat(u) = U u, d sat/du = U I + (2 U') u u^T)."""
    iv2 = 1.0 / (vmax * vmax)
    r2 = Q * iv2
    q4 = r2 * r2
    z = q4 * q4
    base = 1.0 + z
    g = _sat_root(z)
    h = -(q4 * r2) * iv2 * g / base
    h_r2 = -q4 * (iv2 * iv2) * g / base
    return g, h, h * h / g + h_r2 * (_SAT_P - 2.0 - _SAT_P * z / base)


@njit(cache=True, nogil=True, inline="always")
def _lower(q, vmin):
    """(L, L', L'') of the lower bound's factor L(q) = (1 + (V_min^2 / (q + eps^2))^4)^(1/8),
    q = |u|^2, derivatives in q."""
    e = _LIFT_EPS * vmin
    s = q + e * e
    m = vmin * vmin / s
    m2 = m * m
    z = m2 * m2
    base = 1.0 + z
    lf = 1.0 / _sat_root(z)
    a = z / base
    d1 = -lf * a / (2.0 * s)
    d2 = lf * a / (4.0 * s * s) * (a + 8.0 / base + 2.0)
    return lf, d1, d2


@njit(cache=True, nogil=True, inline="always")
def _bounded(q, vmax, vmin):
    """(G, h, h2) of sat(lift(u)) = G(q) u, q = |u|^2: h = 2 G', h2 = 4 G'' (the terms of
    :func:`_sat_factor` and :func:`_sat_second`), by the chain rule through Q = q L^2."""
    lf, l1, l2 = _lower(q, vmin)
    Q = q * lf * lf
    u0, hu, h2u = _upper(Q, vmax)
    u1 = 0.5 * hu
    u2 = 0.25 * h2u
    dq = lf * lf + 2.0 * q * lf * l1
    ddq = 4.0 * lf * l1 + 2.0 * q * (l1 * l1 + lf * l2)
    g1 = l1 * u0 + lf * u1 * dq
    g2 = l2 * u0 + 2.0 * l1 * u1 * dq + lf * (u2 * dq * dq + u1 * ddq)
    return lf * u0, 2.0 * g1, 4.0 * g2


@njit(cache=True, nogil=True, inline="always")
def _sat_factor(ux, uy, vmax, vmin):
    """Return (g, h): sat(u) = g u and d sat/du = g I + h u u^T.

    g(r) = (1 + (r/V)^P)^(-1/P) with P = _SAT_P: |sat(u)| = r g(r) rises monotonically to V;
    a polynomial in u near 0, so smooth; within 1 % of the identity up to 0.73 V. With
    ``vmin`` > 0, the factor of sat(lift(u)) (:func:`_bounded`).
    """
    if vmin > 0.0:
        g, h, _ = _bounded(ux * ux + uy * uy, vmax, vmin)
        return g, h
    # 1/V^2 depends on the data only: inlined, it is formed once, off the critical path,
    # which then multiplies instead of dividing
    iv2 = 1.0 / (vmax * vmax)
    r2 = (ux * ux + uy * uy) * iv2
    q4 = r2 * r2
    qp = q4 * q4  # (r/V)^8
    base = 1.0 + qp
    g = _sat_root(qp)
    # h = g'(r) / r = -(r/V)^(P-2) / V^2 * base^(-1/P - 1)
    h = -(q4 * r2) * iv2 * g / base
    return g, h


@njit(cache=True, nogil=True, inline="always")
def _sat_second(ux, uy, g, h, vmax, vmin, px, py, qx, qy):
    """d2 sat/du2 [p, q] at u (2-vector), given g and h of :func:`_sat_factor`.

    sat(u) = g u, d sat[p] = g p + h (u.p) u, so
    d2 sat[p, q] = h ((u.q) p + (u.p) q + (p.q) u) + h2 (u.p)(u.q) u with h2 = h'(r) / r
    = h^2 / g + (h / r^2) (P - 2 - P z / (1 + z)), z = (r/V)^P; h / r^2 is formed without
    dividing by r^2 (finite at u = 0). With ``vmin`` > 0, h2 of :func:`_bounded`.
    """
    if vmin > 0.0:
        _, _, h2 = _bounded(ux * ux + uy * uy, vmax, vmin)
    else:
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
