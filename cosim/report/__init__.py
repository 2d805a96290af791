"""summary.png of a run folder: what happened, who led, what the advisor said, how they flew.

* :mod:`~cosim.report.summary`: :func:`summary_figure` (the Figure) and :func:`summary_png`.
* :mod:`~cosim.report.data`: the run folder read for plotting (:func:`read_run`).
* :mod:`~cosim.report.run_page`: ground tracks, cost, merits, timeline.
* :mod:`~cosim.report.flight_page`: altitude, airspeed, bank, spacing of a JSBSim run.
* :mod:`~cosim.report.labels`: labels placed without overlaps.

docs/runner.md ("Reading summary.png") explains the figure.
"""

from __future__ import annotations

from cosim.report.run_page import ROLE_COLOURS, VEHICLE_COLOURS, vehicle_colour
from cosim.report.summary import summary_figure, summary_png

__all__ = ["ROLE_COLOURS", "VEHICLE_COLOURS", "summary_figure", "summary_png", "vehicle_colour"]
