"""summary.png: the figure that tells how a run went (matplotlib's Agg canvas, no display).

The run page (:mod:`cosim.report.run_page`) for every run; for a JSBSim run the flight-state
panels (:mod:`cosim.report.flight_page`) below it. The layout is computed once and frozen,
then the map's labels are placed on the final pixels (:mod:`cosim.report.labels`), so no
label overlaps another in the saved file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cosim.report.data import read_run

__all__ = ["summary_figure", "summary_png"]

_RUN_PAGE_IN = (14.0, 9.0)       # figure size of the run page, inches
_FLIGHT_PAGE_IN = 6.5            # height the flight-state panels add, inches
_DPI = 100


def summary_figure(run_dir: str | Path) -> Any:
    """The summary figure of the run folder ``run_dir`` (a matplotlib Figure on an Agg canvas,
    layout final, labels placed); :func:`summary_png` saves it.

    Raises
    ------
    FileNotFoundError
        telemetry.parquet is missing.
    ValueError
        A table is unreadable or empty, scenario.toml is invalid (see
        :func:`cosim.report.data.read_run`).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from cosim.report.flight_page import draw_flight_page
    from cosim.report.labels import marker_box, place_labels
    from cosim.report.run_page import draw_run_page

    d = read_run(run_dir)
    w, h = _RUN_PAGE_IN
    flight = d.flight is not None
    # a Figure of its own, not pyplot's: nothing global to close, a sweep draws many runs
    fig = Figure(figsize=(w, h + (_FLIGHT_PAGE_IN if flight else 0.0)), dpi=_DPI,
                 layout="constrained")
    canvas = FigureCanvasAgg(fig)
    if flight:
        top, bottom = fig.subfigures(2, 1, height_ratios=(h, _FLIGHT_PAGE_IN))
    else:
        top, bottom = fig, None
    labels = draw_run_page(top, d)
    if bottom is not None:
        draw_flight_page(bottom, d)
    sub = f"k = {d.k:g} m" if d.k is not None else ""
    if d.status is not None:
        sub += f"   run {d.status}"
    fig.suptitle(f"cosim run {d.name}   {sub}", fontsize=12)

    fig.draw_without_rendering()     # the constrained layout, once, nothing rasterised
    fig.set_layout_engine("none")    # frozen: labels placed now stay where they are placed
    renderer = canvas.get_renderer()
    for ax, items, markers, tracks in labels:
        place_labels(ax, items, renderer,
                     obstacles=[marker_box(ax, xy, size) for xy, size in markers],
                     avoid_xy=tracks)
    return fig


def summary_png(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Draw summary.png for the run folder ``run_dir``; returns the file written.

    Parameters
    ----------
    run_dir : path
        A run folder (docs/runner.md).
    out : path, optional
        Where to write; default ``run_dir / "summary.png"``.

    Raises
    ------
    FileNotFoundError, ValueError
        As :func:`summary_figure`.
    """
    fig = summary_figure(run_dir)
    out = Path(out) if out is not None else Path(run_dir) / "summary.png"
    fig.savefig(out)
    return out
