"""The compiled guidance: the one implementation of cosim.guidance, for all vehicles at once.

:func:`guide_fleet` is the runner's guidance tick (it is compiled into the runner's tick,
cosim.runner.kernels); :class:`cosim.guidance.Guidance` and
:func:`cosim.guidance.wait_for_followers` call its per-vehicle steps. Columns of ``st`` and
``cfg`` are :data:`ST_FIELDS` and :data:`CFG_FIELDS` (numba compiles their indices in, so
they live in this file, whose edits invalidate its cache).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["CFG_FIELDS", "ST_FIELDS", "guide_fleet"]

#: Columns of a vehicle's guidance parameters ``cfg`` (GuidanceConfig.row()).
CFG_FIELDS = ("v_min", "v_max", "v_small", "behind_rad", "latch_rad", "max_lead_rad",
              "slow_down_speed", "wind_compensation")
#: Columns of a vehicle's state ``st`` (AircraftState's names).
ST_FIELDS = ("east_m", "north_m", "ve_mps", "vn_mps", "heading_rad", "airspeed_mps")

_TWO_PI = 2.0 * math.pi
_S_E, _S_N, _S_VE, _S_VN, _S_HDG, _S_TAS = range(len(ST_FIELDS))
(_C_VMIN, _C_VMAX, _C_SMALL, _C_BEHIND, _C_LATCH, _C_LEAD, _C_SLOW,
 _C_WIND) = range(len(CFG_FIELDS))


@njit(cache=True, nogil=True, inline="always")
def _wrap_pi(a):
    # the angle wrapped to [-pi, pi]: math.remainder(a, 2 pi), exactly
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


@njit(cache=True, nogil=True, inline="always")
def _governor(vel, st, leader0, v_min, v_max, k, gain, slack):
    # wait_for_followers on vel[leader0], in place
    ve = vel[leader0, 0]
    vn = vel[leader0, 1]
    speed = math.hypot(ve, vn)
    if speed > v_min:
        ue = ve / speed
        un = vn / speed
        el = st[leader0, _S_E]
        nl = st[leader0, _S_N]
        behind = -math.inf
        for i in range(st.shape[0]):
            if i != leader0:
                b = -((st[i, _S_E] - el) * ue + (st[i, _S_N] - nl) * un)
                if b > behind:
                    behind = b
        cap = max(v_min, v_max - gain * max(0.0, behind - slack * k))
        if speed > cap:
            vel[leader0, 0] = ve * cap / speed
            vel[leader0, 1] = vn * cap / speed


@njit(cache=True, nogil=True, inline="always")
def _guide_one(i, st, vel, cfg, layers, has_hint, hint, has_wind, wind_e, wind_n, held, turn,
               out, info):
    # Guidance.command for vehicle i: setpoints into out[i], the flags of Setpoints into
    # info[i] (limited as an index of _LIMITED, heading held, turning back)
    ve = vel[i, 0]
    vn = vel[i, 1]
    psi = st[i, _S_HDG]
    if cfg[i, _C_WIND] != 0.0:
        if has_wind:
            we = wind_e
            wn = wind_n
        else:   # wind = ground velocity - air velocity (sideslip neglected)
            we = st[i, _S_VE] - st[i, _S_TAS] * math.sin(psi)
            wn = st[i, _S_VN] - st[i, _S_TAS] * math.cos(psi)
        ae = ve - we
        an = vn - wn
    else:
        ae = ve
        an = vn
    speed = math.hypot(ae, an)
    # held heading: the hint, else the last defined heading, else where the nose points
    if has_hint:
        hold = hint
    elif held[i] == held[i]:
        hold = held[i]
    else:
        hold = psi
    small = cfg[i, _C_SMALL]
    c_behind = cfg[i, _C_BEHIND]
    if speed >= small and cfg[i, _C_SLOW] > small:
        direction = math.atan2(ae, an)
        if abs(_wrap_pi(direction - psi)) > c_behind:
            small = cfg[i, _C_SLOW]   # behind and slow: slow down, do not loop
    if speed < small:
        target = hold
        heading_held = True
    else:
        direction = math.atan2(ae, an)
        w = min(1.0, speed / small - 1.0)   # 0 at the threshold, 1 from twice it
        target = hold + w * _wrap_pi(direction - hold)
        heading_held = False
        if w >= 1.0:
            held[i] = direction % _TWO_PI
    err = _wrap_pi(target - psi)
    if abs(err) > cfg[i, _C_LATCH] and turn[i] != 0.0:
        # keep turning the way we started; err measured that way round
        if math.copysign(1.0, err) != turn[i]:
            err += turn[i] * _TWO_PI
    elif abs(err) > c_behind:
        turn[i] = math.copysign(1.0, err)
    else:
        turn[i] = 0.0
    turning_back = abs(err) > c_behind
    c_lead = cfg[i, _C_LEAD]
    lead = max(-c_lead, min(c_lead, err))
    heading_sp = (psi + lead) if turning_back else target
    c_vmin = cfg[i, _C_VMIN]
    limited = 0
    if turning_back or heading_held or speed <= c_vmin:
        airspeed = c_vmin
        if speed < c_vmin or turning_back or heading_held:
            limited = 1
    elif speed > cfg[i, _C_VMAX]:
        airspeed = cfg[i, _C_VMAX]
        limited = 2
    else:
        airspeed = speed
    out[i, 0] = heading_sp % _TWO_PI
    out[i, 1] = airspeed
    out[i, 2] = layers[i]
    info[i, 0] = limited
    info[i, 1] = heading_held
    info[i, 2] = turning_back


@njit(cache=True, nogil=True)
def _guide_single(st, vel, cfg, layers, has_hint, hint, has_wind, wind_e, wind_n, held, turn,
                  out, info):
    # cosim.guidance.Guidance.command's compiled call: one vehicle (row 0), arguments checked
    _guide_one(0, st, vel, cfg, layers, has_hint, hint, has_wind, wind_e, wind_n, held, turn,
               out, info)


@njit(cache=True, nogil=True)
def _wait_single(vel, st, leader0, v_min, v_max, k, gain, slack):
    # wait_for_followers' compiled call
    _governor(vel, st, leader0, v_min, v_max, k, gain, slack)


@njit(cache=True, nogil=True)
def guide_fleet(st, vel, leader0, governor, v_min_l, v_max_l, k, gain, slack, ff, cfg, layers,
                has_hint, hint, held, turn, out, info):
    """One guidance tick for all N vehicles, in place: the autonomous leader's speed
    governor (:func:`wait_for_followers`, when ``governor``), the followers' feed-forward
    ``ff`` times the leader's ground velocity, then :meth:`Guidance.command` for every
    vehicle, with ``hint`` as the heading hint when ``has_hint``.

    Parameters
    ----------
    st : (N, 6) float
        The vehicles' states, columns :data:`ST_FIELDS`.
    vel : (N, 2) float
        The commanded ground velocities, m/s (modified: governor and feed-forward).
    leader0 : int
        The leader's row.
    governor : bool
        Slow the leader while followers lag (:func:`cosim.guidance.wait_for_followers`)...
    v_min_l, v_max_l, k, gain, slack : float
        ... with these arguments of it (the leader's airspeed band, m/s; the spacing, m).
    ff : float
        The followers' feed-forward gain.
    cfg : (N, 8) float
        Each vehicle's :meth:`GuidanceConfig.row`.
    layers : (N,) float
        Altitude layers, m.
    held, turn : (N,) float
        The guidance state, updated: held headings (NaN: none), latched turn signs.
    out : (N, 3) float
        Heading (rad), airspeed (m/s) and altitude (m) setpoints.
    info : (N, 3) float
        Setpoints' limited (index of "", "v_min", "v_max"), heading_held, turning_back.

    Returns
    -------
    bool
        False, with nothing guided, when a command or altitude is not a finite number (or
        the altitude not positive, or the hint not finite): :meth:`Guidance.command` says
        which.
    """
    n = st.shape[0]
    if governor:
        _governor(vel, st, leader0, v_min_l, v_max_l, k, gain, slack)
    if ff != 0.0:
        fe = ff * st[leader0, _S_VE]
        fn = ff * st[leader0, _S_VN]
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
        _guide_one(i, st, vel, cfg, layers, has_hint, hint, False, 0.0, 0.0, held, turn, out,
                   info)
    return True


