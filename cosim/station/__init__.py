"""The pilot station: the paper's pilot interface in a web browser, served by the running
simulation (``cosim run SCENARIO --realtime --station [HOST:]PORT``).

:mod:`~cosim.station.protocol` holds the messages (pure), :mod:`~cosim.station.server` the
aiohttp server on its own thread, :mod:`~cosim.station.sink` the sink that joins them to the
run, and ``static/`` the page (HTML, JavaScript, CSS; no build step, nothing from the
network). docs/station.md describes it.
"""

from cosim.station.protocol import DEFAULT_HOST, DEFAULT_PORT, parse_address
from cosim.station.sink import StationSink

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "StationSink", "parse_address"]
