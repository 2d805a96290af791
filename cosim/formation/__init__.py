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
each commanded velocity u of the formation law to sat(u) = u / (1 + (|u| / V)^8)^(1/8): within
1 % of the identity below 0.73 V, never faster than V, infinitely differentiable (a polynomial
in u at 0). The commands are ground velocities and the limit is the aircraft's airspeed limit,
so in a wind ``wind`` = w the vehicle flies w + sat(u - w) (the saturation on the air-relative
velocity; the wind cancels without it). The advisor sets the fleet's wind estimate
(``wind_estimate``) at every update.
An optional minimum airspeed ``min_airspeed`` = V_min (with the speed limit only; off by
default) raises every saturated command's air-relative speed to about V_min first, by the
same family's smooth lower bound (saturation.py): the aircraft cannot fly slower, and a
leader on p(t), commanded to stop, flies on. A command of no direction is flown slowly
(the bound goes through 0, with slope 10 there).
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
``[N, k, k_p, k_c, speed_limit (0 = off), v_pilot_e, v_pilot_n, feed_forward, wind_e, wind_n,
min_airspeed (0 = off), <MissionPath.data>, <path table>]`` (layout.py).

Default gains (for 20-25 m/s fixed-wing UAVs; derivation in docs/advisor.md):
k = 60 m, k_p = 0.5 1/s, k_c = 0.03 1/(m s).

Files, one job each:

* ``model.py``: FormationParams, FormationModel (takes its variant's kernels once, when built),
  formation_velocity;
* ``fleet.py``: PlanarFleet, the planar model as a simulation's truth;
* ``kernels.py``: the compiled kernels, one set per variant (saturation on or off);
* ``law.py`` (f, df/dx, v df/dx, df/dt, RK4), ``fxx.py`` (lam f_xx[u, v]), ``insertion.py``,
  ``cost.py``: the kernels' implementations, one each;
* ``saturation.py``: the smooth speed saturation; ``table.py``: the path table on the engine's
  grid; ``layout.py``: the kernels' data array; ``wind.py``: the fleet's wind estimate.

The compiled kernels keep their names here (``formation_rhs``, ``formation_rhs_sat``, ...),
built on first use: importing the package compiles nothing.
"""

from __future__ import annotations

from typing import Any

from cosim.formation.fleet import PlanarFleet
from cosim.formation.kernels import _PUBLIC, kernel_set
from cosim.formation.model import (
    FormationModel,
    FormationParams,
    _check_leader,  # noqa: F401 (with the next two: the advisor's argument checks, shared)
    _check_pilot,  # noqa: F401
    _check_positions,  # noqa: F401
    formation_velocity,
)
from cosim.formation.wind import wind_estimate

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
    "wind_estimate",
]

def __getattr__(name: str) -> Any:
    # the kernels by their public names, from the set they belong to
    got = _PUBLIC.get(name)
    if got is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(kernel_set(got[0]), got[1])


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
