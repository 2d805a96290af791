"""The runner's compiled per-tick work: a JSBSim run's guidance tick in one call, the cost and
spacing of the team, and the telemetry log's row.

The Python between two guidance periods slows the JSBSim steps that follow it (their code and
data are evicted from the caches), so the tick is one compiled call instead of many small ones
(tools/bench_runner.py measures the runner against the models alone). The kernels do the same
arithmetic in the same order as the Python they replace, so runs are bit-identical with it
(tests/aircraft/test_guidance_unit.py compares them with cosim.guidance).

Columns are named: the fleet's rows are ``cosim.aircraft.FLEET_FIELDS``, the state array ``st``
is ``ST_FIELDS``, the guidance parameters ``cfg`` are ``CFG_FIELDS``; the indices below are
computed from those names once, and numba compiles them in as constants.
"""

from __future__ import annotations

import hashlib
import math
from functools import cache

import numpy as np
from numba import njit

from cosim.aircraft import FLEET_FIELDS
from cosim.guidance import WAIT_GAIN, WAIT_SLACK

#: Columns of _guide_fleet's ``cfg`` (one row per vehicle, from its GuidanceConfig).
CFG_FIELDS = ("v_min", "v_max", "v_small", "behind_rad", "latch_rad", "max_lead_rad",
              "slow_down_speed", "wind_compensation")
#: Columns of the state array ``st`` of the JSBSim truth (AircraftState's names).
ST_FIELDS = ("east_m", "north_m", "ve_mps", "vn_mps", "heading_rad", "airspeed_mps")
#: The telemetry log's per-vehicle columns up to the airspeed (cosim.sinks.SAMPLE_FIELDS),
#: as AircraftState names them; the ground speed and the setpoints follow.
SAMPLE_FIELDS = ("east_m", "north_m", "up_m", "lat_deg", "lon_deg", "alt_msl_m", "ve_mps",
                 "vn_mps", "vu_mps", "roll_rad", "pitch_rad", "heading_rad", "airspeed_mps")

# the fleet's columns that the planar state is made of
_F_EAST, _F_NORTH, _F_VE, _F_VN, _F_HDG, _F_TAS = (FLEET_FIELDS.index(f) for f in ST_FIELDS)
_S_HDG = ST_FIELDS.index("heading_rad")
_C_VMIN, _C_VMAX = CFG_FIELDS.index("v_min"), CFG_FIELDS.index("v_max")

_TWO_PI = 2.0 * math.pi
_HUGE = 134217729.0   # 2**27 + 1, Veltkamp's splitter


@njit(cache=True, nogil=True, inline="always")
def _dl_mul(x, y):
    # x * y = hi + lo exactly (Dekker's product, no fma needed)
    hi = x * y
    c = _HUGE * x
    xh = c - (c - x)
    xl = x - xh
    c = _HUGE * y
    yh = c - (c - y)
    yl = y - yh
    return hi, ((xh * yh - hi) + xh * yl + xl * yh) + xl * yl


@njit(cache=True, nogil=True)
def _hypot(a, b):
    """CPython 3.11's math.hypot(a, b) bit for bit (its vector_norm: lossless scaling and
    squaring, one correction step); numba's hypot (the C library's) differs in the last bit
    for about 1 in 500 arguments, and guidance feeds back into the flight."""
    x = abs(a)
    y = abs(b)
    mx = max(x, y)
    if mx == math.inf:
        return mx
    if x != x or y != y:
        return math.nan
    if mx == 0.0:
        return mx
    e = math.frexp(mx)[1]
    if e < -1021:
        return math.hypot(a, b)   # subnormal arguments: never a velocity or a distance
    scale = math.ldexp(1.0, -e)
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    for v in (x * scale, y * scale):
        phi, plo = _dl_mul(v, v)
        s = csum + phi
        frac2 += phi - (s - csum)
        csum = s
        frac1 += plo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    phi, plo = _dl_mul(-h, h)
    s = csum + phi
    frac2 += phi - (s - csum)
    csum = s
    frac1 += plo
    h += (csum - 1.0 + (frac1 + frac2)) / (2.0 * h)
    return h / scale


@njit(cache=True, nogil=True, inline="always")
def _wrap_pi(a):
    # math.remainder(a, 2 pi) (exact), as cosim.guidance._wrap_pi
    ax = abs(a)
    m = np.fmod(ax, _TWO_PI)
    c = _TWO_PI - m
    if m < c:
        r = m
    elif m > c:
        r = -c
    else:
        r = m - 2.0 * np.fmod(0.5 * (ax - m), _TWO_PI)
    return math.copysign(1.0, a) * r


@njit(cache=True, nogil=True)
def _cost_and_spacing(pos, pe, pn, k):
    """L = 1/2 ||centroid - p||^2 (m^2), and the mean and max over vehicles of
    |distance to the nearest neighbour - k| (m); ``pos`` (N, 2) m."""
    n = pos.shape[0]
    ce = 0.0
    cn = 0.0
    for i in range(n):
        ce += pos[i, 0]
        cn += pos[i, 1]
    ce /= n
    cn /= n
    # x * x is the correctly rounded square; Python's x ** 2 (the C library's pow) is one
    # bit off for about 1 in 1300 arguments, so cost_m2 differs from the Python version there
    cost = 0.5 * ((ce - pe) * (ce - pe) + (cn - pn) * (cn - pn))
    dmin = np.full(n, np.inf)
    for i in range(n):   # each pair once
        for j in range(i + 1, n):
            d = _hypot(pos[i, 0] - pos[j, 0], pos[i, 1] - pos[j, 1])
            if d < dmin[i]:
                dmin[i] = d
            if d < dmin[j]:
                dmin[j] = d
    total = 0.0
    worst = abs(dmin[0] - k)
    for i in range(n):
        err = abs(dmin[i] - k)
        total += err
        if err > worst:
            worst = err
    return cost, total / n, worst




@njit(cache=True, nogil=True)
def _planar_columns(full, lead_s, st, lp):
    """st (N, 6) per ST_FIELDS from cosim.aircraft.UAVFleet.read's ``full`` (columns
    FLEET_FIELDS), and the law's positions ``lead_s`` ahead, lp (2N,) = (east + lead_s ve,
    north + lead_s vn) per vehicle."""
    for i in range(full.shape[0]):
        st[i, 0] = full[i, _F_EAST]
        st[i, 1] = full[i, _F_NORTH]
        st[i, 2] = full[i, _F_VE]
        st[i, 3] = full[i, _F_VN]
        st[i, 4] = full[i, _F_HDG]
        st[i, 5] = full[i, _F_TAS]
        lp[2 * i] = full[i, _F_EAST] + lead_s * full[i, _F_VE]
        lp[2 * i + 1] = full[i, _F_NORTH] + lead_s * full[i, _F_VN]


@njit(cache=True, nogil=True)
def _log_row(full, cols, ve_at, vn_at, sp, ticks, vehicles, row, t, leader, flown, cost, pe,
             pn):
    """Row ``row`` of a cosim.sinks.TelemetryLog (its arrays ``ticks``, ``vehicles``) from
    the fleet's read ``full``: per vehicle the columns ``cols`` of it (VehicleSample's fields
    up to airspeed), the ground speed math.hypot(ve, vn) of its columns ``ve_at``, ``vn_at``
    (as UAVFleet.state computes it), then the setpoints ``sp`` (N, 3) heading, airspeed,
    altitude: the numbers of JsbsimTruth.samples."""
    tk = ticks[row]
    tk[0] = t
    tk[1] = leader
    tk[2] = flown
    tk[3] = cost
    tk[4] = pe
    tk[5] = pn
    m = cols.shape[0]
    for i in range(full.shape[0]):
        v = vehicles[row, i]
        for j in range(m):
            v[j] = full[i, cols[j]]
        v[m] = _hypot(full[i, ve_at], full[i, vn_at])
        v[m + 1] = sp[i, 0]
        v[m + 2] = sp[i, 1]
        v[m + 3] = sp[i, 2]


@njit(cache=True, nogil=True)
def _guide_fleet(st, vel, leader0, governor, v_min_l, v_max_l, k, ff, cfg, layers, has_hint,
                 hint, held, turn, out):
    """One guidance tick for all N vehicles, in place: the leader's speed governor
    (cosim.guidance.wait_for_followers, when ``governor``), the followers' feed-forward
    ``ff`` times the leader's ground velocity, then
    cosim.guidance.Guidance.command for every vehicle, with ``hint`` as the heading hint
    when ``has_hint``.

    st (N, 6) per ST_FIELDS; vel (N, 2) m/s, the law's commands (modified); cfg (N, 8) per
    CFG_FIELDS; layers (N,) m; held (N,) held headings (NaN: none) and turn (N,) latched
    turn signs, the guidance state (updated); out (N, 3) heading, airspeed, altitude
    setpoints. Returns False, with nothing changed, when a command or altitude is not a
    finite number (or the altitude not positive, or the hint not finite): Guidance.command
    raises then.
    """
    n = st.shape[0]
    if governor:
        ve = vel[leader0, 0]
        vn = vel[leader0, 1]
        speed = _hypot(ve, vn)
        if speed > v_min_l:
            ue = ve / speed
            un = vn / speed
            el = st[leader0, 0]
            nl = st[leader0, 1]
            behind = -math.inf
            for i in range(n):
                if i != leader0:
                    b = -((st[i, 0] - el) * ue + (st[i, 1] - nl) * un)
                    if b > behind:
                        behind = b
            cap = max(v_min_l, v_max_l - WAIT_GAIN * max(0.0, behind - WAIT_SLACK * k))
            if speed > cap:
                vel[leader0, 0] = ve * cap / speed
                vel[leader0, 1] = vn * cap / speed
    if ff != 0.0:
        fe = ff * st[leader0, 2]
        fn = ff * st[leader0, 3]
        for i in range(n):
            if i != leader0:
                vel[i, 0] += fe
                vel[i, 1] += fn
    if has_hint and hint - hint != 0.0:
        return False
    for i in range(n):
        alt = layers[i]
        if not (vel[i, 0] - vel[i, 0] == 0.0 and vel[i, 1] - vel[i, 1] == 0.0 and alt > 0.0
                and alt - alt == 0.0):
            return False
    for i in range(n):
        c_vmin = cfg[i, 0]
        c_vmax = cfg[i, 1]
        c_small = cfg[i, 2]
        c_behind = cfg[i, 3]
        c_latch = cfg[i, 4]
        c_lead = cfg[i, 5]
        c_slow = cfg[i, 6]
        ve = vel[i, 0]
        vn = vel[i, 1]
        psi = st[i, 4]
        if cfg[i, 7] != 0.0:
            we = st[i, 2] - st[i, 5] * math.sin(psi)
            wn = st[i, 3] - st[i, 5] * math.cos(psi)
            ae = ve - we
            an = vn - wn
        else:
            ae = ve
            an = vn
        speed = _hypot(ae, an)
        if has_hint:
            hold = hint
        elif held[i] == held[i]:
            hold = held[i]
        else:
            hold = psi
        small = c_small
        if speed >= small and c_slow > small:
            direction = math.atan2(ae, an)
            if abs(_wrap_pi(direction - psi)) > c_behind:
                small = c_slow
        if speed < small:
            target = hold
            heading_held = True
        else:
            direction = math.atan2(ae, an)
            w = min(1.0, speed / small - 1.0)
            target = hold + w * _wrap_pi(direction - hold)
            heading_held = False
            if w >= 1.0:
                held[i] = direction % _TWO_PI
        err = _wrap_pi(target - psi)
        if abs(err) > c_latch and turn[i] != 0.0:
            if math.copysign(1.0, err) != turn[i]:
                err += turn[i] * _TWO_PI
        elif abs(err) > c_behind:
            turn[i] = math.copysign(1.0, err)
        else:
            turn[i] = 0.0
        turning_back = abs(err) > c_behind
        lead = max(-c_lead, min(c_lead, err))
        heading_sp = (psi + lead) if turning_back else target
        if turning_back or heading_held or speed <= c_vmin:
            airspeed = c_vmin
        elif speed > c_vmax:
            airspeed = c_vmax
        else:
            airspeed = speed
        out[i, 0] = heading_sp % _TWO_PI
        out[i, 1] = airspeed
        out[i, 2] = layers[i]
    return True


#: The formation law's right-hand side in _guidance_tick: a placeholder that tick_kernel
#: binds to cosim.formation.formation_rhs or formation_rhs_sat.
_RHS = None


def _guidance_tick(full, lead_s, st, lp, pe, pn, k, guiding, mode, t_law, data, law_out,
                   leader0, governor, ff, cfg, layers, held, turn, out):
    """A JSBSim run's guidance tick in one compiled call (a template: tick_kernel compiles
    it with _RHS bound): the planar columns of the fleet's read ``full`` (_planar_columns),
    the cost and spacing of the positions against the path point (pe, pn) and spacing ``k``
    (_cost_and_spacing), then, when ``guiding``, the formation law in mode ``mode`` at the
    positions ``lead_s`` ahead and time ``t_law`` (data: the law's FormationModel.data;
    law_out (2N,): its commands, modified by the guidance) and _guide_fleet, the leader's
    heading as the hint. Returns (ok, cost, spacing mean, spacing max); ok False as
    _guide_fleet's."""
    _planar_columns(full, lead_s, st, lp)
    cost, nn_mean, nn_max = _cost_and_spacing(st[:, :2], pe, pn, k)
    ok = True
    if guiding:
        _RHS(mode, lp, t_law, data, law_out)
        ok = _guide_fleet(st, law_out.reshape(st.shape[0], 2), leader0, governor,
                          cfg[leader0, _C_VMIN], cfg[leader0, _C_VMAX], k, ff, cfg, layers,
                          True, st[leader0, _S_HDG], held, turn, out)
    return ok, cost, nn_mean, nn_max


@cache
def tick_kernel(rhs):
    """_guidance_tick compiled with ``rhs`` as _RHS (cache=True). Numba's cache follows only
    the file of the function it compiles, so the copy's name carries a digest of the source
    stamps of the other files it takes code or constants from (cosim.timing._engine's way):
    an edit of the law or of cosim.guidance recompiles it."""
    from cosim.guidance import wait_for_followers
    from cosim.timing._engine import _copy, _stamp, _stamp_deep

    # _guide_fleet compiles cosim.guidance's WAIT_GAIN and WAIT_SLACK in: that file's stamp
    tag = hashlib.sha256(repr((_stamp_deep(rhs), _stamp(_guidance_tick),
                               _stamp(wait_for_followers))).encode())
    g = dict(globals())
    g["_RHS"] = rhs
    return njit(cache=True, nogil=True)(
        _copy(_guidance_tick, g, f"_guidance_tick_{tag.hexdigest()[:16]}"))

# ------------------------------------------------------------------------------------------
# Truth backends: both give planar positions and full vehicle samples on the runner's clock
