"""summary.png's flight-state panels of a JSBSim run: altitude, airspeed, bank and spacing per
vehicle against the aircraft's envelope and the formation's spacing k.

The planar backend has none of these of its own (its airspeed is its ground speed, its roll
0), so a planar run's figure has no such panels.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cosim.report.data import Envelope, RunData
from cosim.report.run_page import LEGEND, vehicle_colour

__all__ = ["FLIGHT_PANELS", "draw_flight_page", "nearest_neighbour_m"]

#: The panels' titles, in order (tests and readers find the panels by them).
FLIGHT_PANELS = ("altitude", "airspeed", "bank", "spacing")
_BAND = dict(color="0.3", lw=1.0, ls="--")         # guidance's airspeed band, bank limit, k
_FAIL = dict(color="#d62728", lw=1.0, ls=":")      # where the aircraft layer reports a failure


def nearest_neighbour_m(east: np.ndarray, north: np.ndarray) -> np.ndarray:
    """Each vehicle's planar distance to its nearest neighbour, m.

    Parameters
    ----------
    east, north : ndarray, (T, N)

    Returns
    -------
    ndarray, (T, N)
    """
    de = east[:, :, None] - east[:, None, :]
    dn = north[:, :, None] - north[:, None, :]
    dist = np.hypot(de, dn)
    n = east.shape[1]
    dist[:, np.arange(n), np.arange(n)] = np.inf
    return dist.min(axis=2)


def draw_flight_page(parent: Any, d: RunData) -> None:
    """Draw the four flight-state panels of ``d`` (a JSBSim run) into ``parent``."""
    from matplotlib.lines import Line2D

    f = d.flight
    axes = parent.subplots(2, 2, sharex=True)
    ax_alt, ax_vt, ax_bank, ax_nn = axes.ravel()
    for j, vid in enumerate(d.vids):
        col = vehicle_colour(vid)
        ax_alt.plot(d.t, f["cmd_altitude_m"][:, j], color=col, lw=0.9, ls="--", alpha=0.8)
        ax_alt.plot(d.t, f["up_m"][:, j], color=col, lw=1.3)
        ax_vt.plot(d.t, f["airspeed_mps"][:, j], color=col, lw=1.1)
        ax_bank.plot(d.t, np.degrees(f["roll_rad"][:, j]), color=col, lw=1.1)
    nn = nearest_neighbour_m(d.east, d.north)
    for j, vid in enumerate(d.vids):
        ax_nn.plot(d.t, nn[:, j], color=vehicle_colour(vid), lw=1.2)

    envelopes = _distinct(d.envelopes)
    for env, tag in envelopes:
        for v in (env.v_min_mps, env.v_max_mps):
            ax_vt.axhline(v, **_BAND)
        for v in (env.v_stall_mps, env.v_ne_mps):
            ax_vt.axhline(v, **_FAIL)
        for s in (-1.0, 1.0):
            ax_bank.axhline(s * math.degrees(env.bank_limit_rad), **_BAND)
        if tag:   # several models: name each one's lines
            ax_vt.annotate(tag, (1.0, env.v_max_mps), xycoords=("axes fraction", "data"),
                           xytext=(-3, 2), textcoords="offset points", ha="right",
                           va="bottom", fontsize=7, color="0.3")
    if d.k is not None:
        ax_nn.axhline(d.k, **_BAND)

    ax_alt.set(title="altitude: flown (solid) and its layer (dashed)", ylabel="up (m)")
    ax_vt.set(title="airspeed", ylabel="true airspeed (m/s)")
    ax_bank.set(title="bank", ylabel="roll (deg)")
    ax_nn.set(title="spacing: distance to the nearest neighbour", ylabel="distance (m)")
    for ax, gid in zip(axes.ravel(), FLIGHT_PANELS):
        ax.set_gid(f"flight-{gid}")
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("simulation time (s)")
    if d.t[-1] > d.t[0]:
        ax_alt.set_xlim(d.t[0], d.t[-1])
    # no limit line may sit on the frame: pad the y range around data and limits alike
    if envelopes:
        lo = min(e.v_stall_mps for e, _ in envelopes)
        hi = max(e.v_ne_mps for e, _ in envelopes)
        _pad(ax_vt, lo, hi)
        bank = max(math.degrees(e.bank_limit_rad) for e, _ in envelopes)
        _pad(ax_bank, -bank, bank)
    if d.k is not None:
        _pad(ax_nn, 0.0, d.k)

    handles = [Line2D([], [], color=vehicle_colour(v), lw=1.3, label=f"UAV {v}")
               for v in d.vids]
    handles += [Line2D([], [], **_BAND, label="v_min, v_max; bank limit; spacing k"),
                Line2D([], [], **_FAIL, label="stall speed, V_ne")]
    parent.legend(handles=handles, loc="outside lower center", ncols=len(handles), **LEGEND)
    model = ", ".join(sorted({e.model for e in d.envelopes.values()}))
    parent.suptitle(f"flight state (JSBSim, {model}): each UAV against its envelope",
                    fontsize=11)


def _distinct(envelopes: dict[int, Envelope]) -> list[tuple[Envelope, str]]:
    """The distinct envelopes, each with its model's name when there are several."""
    uniq = sorted(set(envelopes.values()), key=lambda e: e.model)
    return [(e, e.model if len(uniq) > 1 else "") for e in uniq]


def _pad(ax: Any, lo: float, hi: float) -> None:
    """Widen the y range to include [lo, hi] with a margin."""
    y0, y1 = ax.get_ylim()
    lo, hi = min(lo, y0), max(hi, y1)
    m = 0.05 * (hi - lo)
    ax.set_ylim(lo - m, hi + m)
