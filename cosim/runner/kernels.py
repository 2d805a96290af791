"""The runner's compiled per-tick work: a JSBSim run's guidance tick in one call, the cost and
spacing of the team, and the telemetry log's row.

The Python between two guidance periods slows the JSBSim steps that follow it (their code and
data are evicted from the caches), so the tick is one compiled call instead of many small ones
(tools/bench_runner.py measures the runner against the models alone). The kernels do the same
arithmetic in the same order as the Python they replace, so runs are bit-identical with it
(tests/aircraft/test_guidance_unit.py compares them with cosim.guidance).

Columns are named: the fleet's rows are ``cosim.aircraft.FLEET_FIELDS``, the state array ``st``
is cosim.guidance.fleet.ST_FIELDS, the guidance parameters ``cfg`` are its CFG_FIELDS;
the indices below are computed from those names once, and numba compiles them in as
constants.
"""

from __future__ import annotations

import hashlib
import math
from functools import cache

import numpy as np
from numba import njit

from cosim.aircraft import FLEET_FIELDS
from cosim.guidance import WAIT_GAIN, WAIT_SLACK
from cosim.guidance.fleet import CFG_FIELDS, ST_FIELDS
from cosim.guidance.fleet import guide_fleet as _guide_fleet
from cosim.sinks import SAMPLE_FIELDS as _SINK_FIELDS

#: The telemetry log's per-vehicle columns (cosim.sinks.SAMPLE_FIELDS) up to the airspeed, as
#: the fleet's rows name them (AircraftState's alt_msl_m is the sample's alt_m); the ground
#: speed and the setpoints follow, in _log_row.
SAMPLE_FIELDS = tuple({"alt_m": "alt_msl_m"}.get(f, f) for f in
                      _SINK_FIELDS[:_SINK_FIELDS.index("groundspeed_mps")])
assert _SINK_FIELDS[len(SAMPLE_FIELDS):] == ("groundspeed_mps", "cmd_heading_rad",
                                             "cmd_airspeed_mps", "cmd_altitude_m")

# the fleet's columns that the planar state is made of
_F_EAST, _F_NORTH, _F_VE, _F_VN, _F_HDG, _F_TAS = (FLEET_FIELDS.index(f) for f in ST_FIELDS)
_S_HDG = ST_FIELDS.index("heading_rad")
_C_VMIN, _C_VMAX = CFG_FIELDS.index("v_min"), CFG_FIELDS.index("v_max")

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
            d = math.hypot(pos[i, 0] - pos[j, 0], pos[i, 1] - pos[j, 1])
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
    up to airspeed), the ground speed hypot(ve, vn) of its columns ``ve_at``, ``vn_at``
    (the C library's, as UAVFleet.state computes it), then the setpoints ``sp`` (N, 3)
    heading, airspeed, altitude: the numbers of JsbsimTruth.samples."""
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
        v[m] = math.hypot(full[i, ve_at], full[i, vn_at])
        v[m + 1] = sp[i, 0]
        v[m + 2] = sp[i, 1]
        v[m + 3] = sp[i, 2]


#: The formation law's right-hand side in _guidance_tick: a placeholder that tick_kernel
#: binds to the formation law (a cosim.formation kernel set's rhs).
_RHS = None


def _guidance_tick(full, lead_s, st, lp, pe, pn, k, guiding, mode, t_law, data, law_out,
                   leader0, governor, ff, cfg, layers, held, turn, out, info):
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
                          cfg[leader0, _C_VMIN], cfg[leader0, _C_VMAX], k, WAIT_GAIN,
                          WAIT_SLACK, ff, cfg, layers, True, st[leader0, _S_HDG], held, turn,
                          out, info)
    return ok, cost, nn_mean, nn_max


@cache
def tick_kernel(rhs):
    """_guidance_tick compiled with ``rhs`` as _RHS (cache=True). Numba's cache follows only
    the file of the function it compiles, so the copy's name carries a digest of the source
    stamps of the other files it takes code or constants from (cosim.timing._engine's way):
    an edit of the law or of cosim.guidance recompiles it."""
    from cosim.guidance import wait_for_followers
    from cosim.timing._engine import _copy, _stamp, _stamp_deep

    # the guidance is compiled in, and cosim.guidance's WAIT_GAIN and WAIT_SLACK: the stamps
    # of both its files
    tag = hashlib.sha256(repr((_stamp_deep(rhs), _stamp(_guidance_tick), _stamp(_guide_fleet),
                               _stamp(wait_for_followers))).encode())
    g = dict(globals())
    g["_RHS"] = rhs
    return njit(cache=True, nogil=True)(
        _copy(_guidance_tick, g, f"_guidance_tick_{tag.hexdigest()[:16]}"))

# ------------------------------------------------------------------------------------------
# Truth backends: both give planar positions and full vehicle samples on the runner's clock
