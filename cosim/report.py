"""summary.png: one figure that tells how a run went (matplotlib, Agg backend, no display).

Panels: (a) ground tracks coloured by role (paper colours: leader red, follower green,
pilot-flown blue) over the mission path, start and end marks, the areas of interest;
(b) the cost L(t) = 1/2 ||C x - p(t)||^2 with the cost integral in the title; (c) each
vehicle's merit as leader over time (the advisor's cost saved by switching to it); (d) the
timeline: who leads (bars in the vehicle's colour, hatched while pilot-flown), the suggested
vehicle (black ticks) and "switch now" moments (black triangles), pilot actions.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["ROLE_COLOURS", "VEHICLE_COLOURS", "summary_png"]

ROLE_COLOURS = {"leader": "#d62728", "follower": "#2ca02c", "pilot": "#1f77b4"}
VEHICLE_COLOURS = ["#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2", "#7f7f7f",
                   "#bcbd22", "#1f3b73", "#a05d56", "#4c9a2a"]


def _vcol(vid: int) -> str:
    return VEHICLE_COLOURS[(vid - 1) % len(VEHICLE_COLOURS)]


def summary_png(run_dir: Path, out: Path | None = None) -> Path:
    """Draw summary.png for the run folder ``run_dir`` (reads its tables); returns the file.

    Raises
    ------
    FileNotFoundError
        telemetry.parquet is missing.
    ValueError
        telemetry.parquet is unreadable or has no rows.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np
    import pyarrow.parquet as pq

    run_dir = Path(run_dir)
    tel = pq.read_table(run_dir / "telemetry.parquet").to_pydict()
    missing = [c for c in ("t_s", "id", "role", "leader", "pilot_flown", "east_m", "north_m",
                           "cost_m2", "path_east_m", "path_north_m") if c not in tel]
    if missing:
        raise ValueError(f"{run_dir / 'telemetry.parquet'}: not a cosim telemetry table "
                         f"(no column {', '.join(missing)})")
    if not tel["t_s"]:
        raise ValueError(f"{run_dir / 'telemetry.parquet'}: no rows to draw")
    adv_file = run_dir / "advisor.parquet"
    adv = pq.read_table(adv_file).to_pydict() if adv_file.is_file() else {}
    if not adv.get("t_s"):
        adv = {}
    events = []
    ev_file = run_dir / "events.jsonl"
    if ev_file.is_file():
        for line in ev_file.read_text(encoding="utf-8").splitlines():
            if line.strip():
                events.append(json.loads(line))
    areas = []
    k = None
    name = run_dir.name
    sc_file = run_dir / "scenario.toml"
    if sc_file.is_file():
        import tomllib

        sc = tomllib.loads(sc_file.read_text(encoding="utf-8"))
        areas = [a.get("vertices", []) for a in sc.get("areas_of_interest", [])]
        k = sc.get("formation", {}).get("k")
        name = sc.get("name", name)

    t = np.asarray(tel["t_s"], dtype=float)
    ids = np.asarray(tel["id"], dtype=int)
    roles = np.asarray(tel["role"], dtype=object)
    e = np.asarray(tel["east_m"], dtype=float)
    n = np.asarray(tel["north_m"], dtype=float)
    vids = sorted(set(ids.tolist()))

    fig = plt.figure(figsize=(14, 9), dpi=100, layout="constrained")
    try:
        return _draw(fig, run_dir, out, tel, adv, events, areas, k, name, t, ids, roles, e, n,
                     vids)
    finally:
        plt.close(fig)      # also on errors: a sweep draws many runs in one process


def _draw(fig, run_dir, out, tel, adv, events, areas, k, name, t, ids, roles, e, n, vids):
    import numpy as np
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    gs = fig.add_gridspec(3, 2, width_ratios=(1.15, 1.0))
    ax_map = fig.add_subplot(gs[:, 0])
    ax_cost = fig.add_subplot(gs[0, 1])
    ax_merit = fig.add_subplot(gs[1, 1], sharex=ax_cost)
    ax_tl = fig.add_subplot(gs[2, 1], sharex=ax_cost)

    # (a) ground tracks coloured by role
    first = ids == vids[0]
    pe = np.asarray(tel["path_east_m"], dtype=float)[first]
    pn = np.asarray(tel["path_north_m"], dtype=float)[first]
    ax_map.plot(pe, pn, color="0.55", lw=1.2, ls="--", zorder=1)
    for poly in areas:
        if len(poly) >= 3:
            ax_map.add_patch(Polygon(poly, closed=True, fill=True, fc="#d6272822",
                                     ec="#d62728", lw=1.5, zorder=0))
    for vid in vids:
        m = ids == vid
        x, y, r = e[m], n[m], roles[m]
        if x.size >= 2:
            segs = np.stack([np.column_stack([x[:-1], y[:-1]]),
                             np.column_stack([x[1:], y[1:]])], axis=1)
            cols = [ROLE_COLOURS.get(str(rr), "k") for rr in r[:-1]]
            ax_map.add_collection(LineCollection(segs, colors=cols, lw=1.6, zorder=2))
        if x.size:
            ax_map.plot(x[0], y[0], "o", mfc="white", mec="k", ms=6, zorder=3)
            ax_map.plot(x[-1], y[-1], "s", color=_vcol(vid), mec="k", ms=7, zorder=3)
            ax_map.annotate(str(vid), (x[-1], y[-1]), xytext=(5, 5),
                            textcoords="offset points", fontsize=10, weight="bold")
    ax_map.autoscale_view()
    x0, x1 = ax_map.get_xlim()
    y0, y1 = ax_map.get_ylim()
    stretch = (x1 - x0) / max(y1 - y0, 1e-9) / 1.2
    title = f"{name}: ground tracks by role"
    if stretch > 4.0:
        # a long straight route would leave an equal-aspect map empty: stretch north, say so
        title += f"  (north stretched x{stretch:.0f})"
    else:
        ax_map.set_aspect("equal", adjustable="datalim")
        ax_map.autoscale_view()
    ax_map.set_xlabel("east (m)")
    ax_map.set_ylabel("north (m)")
    ax_map.set_title(title)
    ax_map.grid(alpha=0.3)
    ax_map.legend(handles=[
        Line2D([], [], color=ROLE_COLOURS["leader"], lw=2, label="leader"),
        Line2D([], [], color=ROLE_COLOURS["follower"], lw=2, label="follower"),
        Line2D([], [], color=ROLE_COLOURS["pilot"], lw=2, label="pilot-flown leader"),
        Line2D([], [], color="0.55", ls="--", label="mission path p(t)"),
        Line2D([], [], ls="", marker="o", mfc="white", mec="k", label="start"),
        Line2D([], [], ls="", marker="s", mfc="0.7", mec="k", label="end (vehicle id)"),
        *([Patch(fc="#d6272822", ec="#d62728", label="area of interest")] if areas else []),
    ], loc="best", fontsize=8, framealpha=0.85)

    # (b) cost
    tt = t[first]
    cost = np.asarray(tel["cost_m2"], dtype=float)[first]
    ax_cost.plot(tt, cost, color="k", lw=1.2)
    integral = float(np.trapezoid(np.nan_to_num(cost), tt)) if tt.size > 1 else 0.0
    ax_cost.set_ylabel("L (m²)")
    ax_cost.set_title(f"cost L(t) = ½‖Cx − p(t)‖²   (∫L dt = {integral:.3g} m²s)")
    ax_cost.grid(alpha=0.3)
    if np.nanmax(cost, initial=0.0) > 50 * max(np.nanmedian(cost), 1e-9):
        ax_cost.set_yscale("symlog", linthresh=max(float(np.nanmedian(cost)), 1.0))

    # (c) merits
    if adv:
        ta = np.asarray(adv["t_s"], dtype=float)
        # While the pilot flies the leader the merits mean something else (the saving of
        # handing back to each vehicle) and dwarf the others: shade that time instead.
        flown = np.asarray(adv["pilot_flown"], dtype=bool)
        for vid in vids:
            key = f"merit_{vid}"
            if key in adv:
                m = np.asarray(adv[key], dtype=float)
                m[flown] = np.nan
                ax_merit.plot(ta, m, color=_vcol(vid), lw=1.3, label=f"UAV {vid}")
        if flown.any():
            edges = np.flatnonzero(np.diff(np.r_[0, flown.astype(int), 0]))
            for i0, i1 in zip(edges[::2], edges[1::2]):
                ax_merit.axvspan(ta[i0], ta[i1 - 1], color=ROLE_COLOURS["pilot"], alpha=0.12,
                                 lw=0, label="pilot-flown (not drawn)" if i0 == edges[0] else None)
        ax_merit.legend(loc="upper right", fontsize=8, ncols=min(len(vids), 5))

    else:
        ax_merit.text(0.5, 0.5, "advisor off", transform=ax_merit.transAxes, ha="center")
    ax_merit.set_ylabel("merit (m²s)")
    ax_merit.set_title("merit as leader: cost saved over the window by switching to it")
    ax_merit.grid(alpha=0.3)

    # (d) timeline
    leader = np.asarray(tel["leader"], dtype=int)[first]
    pilot = np.asarray(tel["pilot_flown"], dtype=bool)[first]
    if tt.size:
        start = 0
        for i in range(1, tt.size + 1):
            if i == tt.size or leader[i] != leader[start] or pilot[i] != pilot[start]:
                t1 = tt[i] if i < tt.size else tt[-1]
                ax_tl.barh(leader[start], t1 - tt[start], left=tt[start], height=0.6,
                           color=ROLE_COLOURS["pilot"] if pilot[start] else _vcol(leader[start]),
                           hatch="//" if pilot[start] else None, alpha=0.8, ec="none")
                start = i
    if adv:
        ta = np.asarray(adv["t_s"], dtype=float)
        best = np.asarray(adv["best"], dtype=int)
        now = np.asarray(adv["switch_now"], dtype=bool)
        m = best > 0
        ax_tl.plot(ta[m], best[m] + 0.38, "|", color="k", ms=6, label="suggested")
        ax_tl.plot(ta[m & now], best[m & now] - 0.42, "^", color="k", ms=6, label="switch now")
    for ev in events:
        if ev.get("kind") == "pilot" and ev.get("data", {}).get("applied", True):
            cmd = ev.get("data", {}).get("command", {}).get("command", "")
            if cmd in ("SelectLeader", "TakeManual", "Release"):
                ax_tl.axvline(ev["t"], color="0.4", lw=0.8, ls=":")
                ax_tl.annotate({"SelectLeader": "select", "TakeManual": "manual",
                                "Release": "release"}[cmd], (ev["t"], len(vids) + 0.55),
                               fontsize=7, rotation=90, va="top", ha="right", color="0.3",
                               annotation_clip=False)
        if ev.get("kind") == "failure":
            ax_tl.axvline(ev["t"], color="r", lw=1.5)
    ax_tl.set_yticks(vids, [f"UAV {v}" for v in vids])
    ax_tl.set_ylim(0.4, len(vids) + 0.6)
    ax_tl.set_xlabel("simulation time (s)")
    ax_tl.set_title("who leads (bar; hatched blue = pilot-flown), suggestions (black)")
    ax_tl.grid(axis="x", alpha=0.3)
    if adv:
        ax_tl.legend(loc="lower right", fontsize=8)

    summary_file = run_dir / "summary.json"
    sub = f"k = {k:g} m" if isinstance(k, int | float) else ""
    if summary_file.is_file():  # drawn again later (cosim report): say how the run ended
        s = json.loads(summary_file.read_text(encoding="utf-8"))
        sub += f"   run {s.get('status')}"
    fig.suptitle(f"cosim run {name}   {sub}", fontsize=12)
    out = Path(out) if out is not None else run_dir / "summary.png"
    fig.savefig(out)
    return out
