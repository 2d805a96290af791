"""summary.png's run page: the ground tracks, the cost, the merits and the timeline.

Vehicles keep one colour each on every panel (``VEHICLE_COLOURS``, away from the role colours);
roles keep the paper's colours (leader red, follower green, pilot-flown blue) wherever roles
are shown: as a band under the track on the map, as the bars of the timeline.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cosim.report.data import RunData

__all__ = ["ROLE_COLOURS", "VEHICLE_COLOURS", "draw_run_page", "runs", "vehicle_colour"]

ROLE_COLOURS = {"leader": "#d62728", "follower": "#2ca02c", "pilot": "#1f77b4"}
# The identity colours of the Rerun sink's plots (cosim.sinks.rerun.VEHICLE_PALETTE), in its
# order, so a vehicle has one colour in both: matplotlib's tab10 without red, green and blue.
VEHICLE_COLOURS = ["#ff7f0e", "#9467bd", "#17becf", "#8c564b", "#e377c2", "#bcbd22", "#7f7f7f"]
SUGGESTED_COLOUR = "0.6"       # the advisor names a vehicle (grey span)
SWITCH_NOW_COLOUR = "k"        # ... and says "switch now" (black span)
AREA_FACE, AREA_EDGE = "#d6272822", "#d62728"
# Pilot actions on the timeline: a line style each, explained in the legend (no text labels
# to collide when actions are close together).
PILOT_ACTIONS = {"SelectLeader": ("select leader", "0.25", ":"),
                 "TakeManual": ("take manual", ROLE_COLOURS["pilot"], "--"),
                 "Release": ("release", ROLE_COLOURS["pilot"], "-.")}
LEGEND = dict(fontsize=8, framealpha=0.9)
BAND_LW = 7.0                  # role band under a track, points


def vehicle_colour(vid: int) -> str:
    """Identity colour of vehicle ``vid`` (1..N)."""
    return VEHICLE_COLOURS[(vid - 1) % len(VEHICLE_COLOURS)]


def runs(values: np.ndarray, t: np.ndarray, t_end: float) -> list[tuple[Any, float, float]]:
    """Runs of equal consecutive ``values`` as (value, start, end): a value holds from its
    row's time ``t`` until the next run's first row, the last run until ``t_end``."""
    values = np.asarray(values)
    if values.size == 0:
        return []
    starts = np.flatnonzero(np.r_[True, values[1:] != values[:-1]])
    ends = np.r_[t[starts[1:]], t_end]
    return [(values[i].item(), float(t[i]), float(e)) for i, e in zip(starts, ends)]


def draw_run_page(parent: Any, d: RunData) -> list[tuple[Any, list, list]]:
    """Draw the four panels into ``parent`` (a Figure or SubFigure).

    Returns
    -------
    list of (Axes, label items, obstacle markers, points to avoid)
        Labels to place once the layout is final (:func:`cosim.report.labels.place_labels`):
        items are ((x, y), text, style); obstacles are ((x, y), marker size in points); the
        points (M, 2) are the tracks' samples, in data coordinates.
    """
    gs = parent.add_gridspec(3, 2, width_ratios=(1.1, 1.0))
    ax_map = parent.add_subplot(gs[:, 0])
    ax_cost = parent.add_subplot(gs[0, 1])
    ax_merit = parent.add_subplot(gs[1, 1], sharex=ax_cost)
    ax_tl = parent.add_subplot(gs[2, 1], sharex=ax_cost)
    labels = _draw_map(ax_map, d)
    _draw_cost(ax_cost, d)
    _draw_merits(ax_merit, d)
    _draw_timeline(ax_tl, d)
    if d.t[-1] > d.t[0]:
        ax_cost.set_xlim(d.t[0], d.t[-1])
    for ax in (ax_cost, ax_merit):
        ax.tick_params(labelbottom=False)
    return [labels]


# --- (a) ground tracks -------------------------------------------------------------------------

def _draw_map(ax: Any, d: RunData) -> tuple[Any, list, list, np.ndarray]:
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    ax.plot(d.path_east, d.path_north, color="0.55", lw=1.2, ls="--", zorder=1)
    for poly in d.areas:
        if len(poly) >= 3:
            ax.add_patch(Polygon(poly, closed=True, fill=True, fc=AREA_FACE, ec=AREA_EDGE,
                                 lw=1.5, zorder=0))
    items, obstacles = [], []
    for j, vid in enumerate(d.vids):
        x, y, role = d.east[:, j], d.north[:, j], d.role[:, j]
        col = vehicle_colour(vid)
        if x.size >= 2:
            # the band: a segment takes the role at its start; followers have none
            segs = np.stack([np.column_stack([x[:-1], y[:-1]]),
                             np.column_stack([x[1:], y[1:]])], axis=1)
            banded = role[:-1] != "follower"
            if banded.any():
                ax.add_collection(LineCollection(
                    segs[banded], colors=[ROLE_COLOURS.get(r, "k") for r in role[:-1][banded]],
                    lw=BAND_LW, alpha=0.3, capstyle="butt", zorder=1.5, gid="role-band"))
        ax.plot(x, y, color=col, lw=1.5, zorder=2, gid=f"track-{vid}")
        ax.plot(x[0], y[0], "o", mfc="white", mec=col, mew=1.8, ms=7, zorder=3)
        ax.plot(x[-1], y[-1], "s", mfc=col, mec="k", ms=7, zorder=3)
        obstacles += [((x[0], y[0]), 7.0), ((x[-1], y[-1]), 7.0)]
        style = dict(fontsize=9, weight="bold", color=col, zorder=4,
                     bbox=dict(boxstyle="round,pad=0.15", fc="white", ec=col, lw=0.6,
                               alpha=0.9))
        items += [((x[0], y[0]), str(vid), style), ((x[-1], y[-1]), f"UAV {vid}", style)]
    ax.autoscale_view()
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    stretch = (x1 - x0) / max(y1 - y0, 1e-9) / 1.2
    title = f"{d.name}: ground tracks"
    if stretch > 4.0:
        # a long straight route would leave an equal-aspect map empty: stretch north, say so
        title += f"  (north stretched x{stretch:.0f})"
    else:
        ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    band = dict(lw=BAND_LW, alpha=0.3, solid_capstyle="butt")
    handles = [Line2D([], [], color=vehicle_colour(v), lw=1.5, label=f"UAV {v}")
               for v in d.vids]
    handles += [
        Line2D([], [], color=ROLE_COLOURS["leader"], **band, label="leading (band)"),
        Line2D([], [], color=ROLE_COLOURS["pilot"], **band, label="pilot-flown (band)"),
        Line2D([], [], color="0.55", ls="--", label="mission path p(t)"),
        Line2D([], [], ls="", marker="o", mfc="white", mec="k", label="start (id)"),
        Line2D([], [], ls="", marker="s", mfc="0.7", mec="k", label="end (UAV id)"),
        *([Patch(fc=AREA_FACE, ec=AREA_EDGE, label="area of interest")] if d.areas else []),
    ]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.07), ncols=4,
              **LEGEND)
    tracks = np.column_stack([d.east.ravel(), d.north.ravel()])
    return ax, items, obstacles, tracks


# --- (b) cost ----------------------------------------------------------------------------------

def _draw_cost(ax: Any, d: RunData) -> None:
    ax.plot(d.t, d.cost, color="k", lw=1.2)
    integral = float(np.trapezoid(np.nan_to_num(d.cost), d.t)) if d.t.size > 1 else 0.0
    ax.set_ylabel("L (m²)")
    ax.set_title(f"cost L(t) = ½‖Cx − p(t)‖²   (∫L dt = {integral:.3g} m²s)")
    ax.grid(alpha=0.3)
    med = float(np.nanmedian(d.cost)) if np.isfinite(d.cost).any() else 0.0
    if np.nanmax(d.cost, initial=0.0) > 50 * max(med, 1e-9):
        ax.set_yscale("symlog", linthresh=max(med, 1.0))
    _headroom(ax, d.cost)


def _headroom(ax: Any, values: np.ndarray) -> None:
    """y limits from 0 (or the lowest value) to 8 % above the highest: no peak clipped."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return
    lo, hi = min(0.0, float(v.min())), float(v.max())
    span = hi - lo if hi > lo else max(abs(hi), 1.0)
    if ax.get_yscale() == "linear":
        ax.set_ylim(lo - 0.03 * span, hi + 0.08 * span)
    else:
        ax.set_ylim(lo, hi * 1.6 if hi > 0 else 1.0)


# --- (c) merits --------------------------------------------------------------------------------

def _draw_merits(ax: Any, d: RunData) -> None:
    adv = d.adv
    ax.set_ylabel("merit (m²s)")
    ax.set_title("merit as leader: cost saved over the window by switching to it")
    ax.grid(alpha=0.3)
    if adv is None:
        ax.text(0.5, 0.5, "advisor off", transform=ax.transAxes, ha="center")
        return
    ta = adv["t_s"].astype(float)
    end = _advice_end(d)
    # While the pilot flies the leader the merits mean something else (the saving of handing
    # back to each vehicle) and dwarf the others: shade that time instead.
    flown = adv["pilot_flown"].astype(bool)
    drawn = []
    for vid in d.vids:
        key = f"merit_{vid}"
        if key in adv:
            m = adv[key].astype(float)
            m[flown] = np.nan
            ax.plot(ta, m, color=vehicle_colour(vid), lw=1.3, label=f"UAV {vid}")
            drawn.append(m)
    first = True
    for on, t0, t1 in runs(flown, ta, end):
        if on:
            ax.axvspan(t0, t1, color=ROLE_COLOURS["pilot"], alpha=0.12, lw=0,
                       label="pilot-flown (not drawn)" if first else None)
            first = False
    if drawn:
        _headroom(ax, np.concatenate(drawn))
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), **LEGEND)


def _advice_end(d: RunData) -> float:
    """When the last advisor row stops holding: one advisor period after it."""
    ta = d.adv["t_s"].astype(float)
    period = float(np.median(np.diff(ta))) if ta.size > 1 else 0.0
    return float(ta[-1] + period)


# --- (d) timeline ------------------------------------------------------------------------------

def _draw_timeline(ax: Any, d: RunData) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    end = float(d.t[-1])
    for j, vid in enumerate(d.vids):
        for role, t0, t1 in runs(d.role[:, j], d.t, end):
            ax.barh(vid - 0.1, t1 - t0, left=t0, height=0.5, color=ROLE_COLOURS.get(role, "k"),
                    ec="none", gid="role")
    handles = [Patch(color=ROLE_COLOURS[r], label=lab) for r, lab in
               (("leader", "leader"), ("follower", "follower"), ("pilot", "pilot-flown"))]
    if d.adv is not None:
        ta = d.adv["t_s"].astype(float)
        best = d.adv["best"].astype(int)
        now = np.where(d.adv["switch_now"].astype(bool), best, 0)
        a_end = _advice_end(d)
        # one span per run of an equal suggestion; "switch now" spans drawn over them
        for gid, values, colour in (("suggestion", best, SUGGESTED_COLOUR),
                                    ("switch-now", now, SWITCH_NOW_COLOUR)):
            for vid, t0, t1 in runs(values, ta, a_end):
                if vid > 0:
                    ax.barh(vid + 0.3, t1 - t0, left=t0, height=0.16, color=colour,
                            ec="none", gid=gid)
        handles += [Patch(color=SUGGESTED_COLOUR, label="advisor suggests"),
                    Patch(color=SWITCH_NOW_COLOUR, label='"switch now"')]
    seen = set()
    for ev in d.events:
        data = ev.get("data") or {}
        if ev.get("kind") == "pilot" and data.get("applied", True):
            cmd = (data.get("command") or {}).get("command", "")
            if cmd in PILOT_ACTIONS:
                _, colour, ls = PILOT_ACTIONS[cmd]
                ax.axvline(ev["t"], color=colour, lw=1.0, ls=ls, gid=f"pilot-{cmd}")
                seen.add(cmd)
        elif ev.get("kind") == "failure":
            ax.axvline(ev["t"], color="r", lw=1.5, gid="failure")
            seen.add("failure")
    handles += [Line2D([], [], color=c, ls=ls, lw=1.0, label=lab)
                for cmd, (lab, c, ls) in PILOT_ACTIONS.items() if cmd in seen]
    if "failure" in seen:
        handles.append(Line2D([], [], color="r", lw=1.5, label="failure"))
    ax.set_yticks(d.vids, [f"UAV {v}" for v in d.vids])
    for tick, vid in zip(ax.get_yticklabels(), d.vids):
        tick.set_color(vehicle_colour(vid))
        tick.set_fontweight("bold")
    ax.set_ylim(d.vids[0] - 0.5, d.vids[-1] + 0.5)
    ax.set_xlabel("simulation time (s)")
    ax.set_title("role of each UAV; above its row: the advisor suggests it")
    ax.grid(axis="x", alpha=0.3)
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), **LEGEND)
