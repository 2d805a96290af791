"""Layout of the formation kernels' ``data`` array (FormationModel.data), in one place.

numba compiles these slots into every function that reads them, and its cache checks only
the file a function is defined in: so the helpers that read them are not cached on their own
(``njit`` without ``cache=True``: they are inlined into the kernels, which
cosim.formation.kernels compiles under a digest that includes this file).

``[N, k, k_p, k_c, speed_limit (0 = off), v_pilot_e, v_pilot_n, feed_forward, wind_e, wind_n,
min_airspeed (0 = off), <MissionPath.data>, <path table>]`` (the path table:
:mod:`cosim.formation.table`).
"""

from __future__ import annotations

# slots of the model's parameters
_N, _K, _KP, _KC, _VMAX, _PVE, _PVN, _FF, _WE, _WN, _VMIN = range(11)
_OFF = 11  # the path data starts here

# The path table, after the path: [count, t0, 2 / step, capacity, t1, 2 / far, 2 k1, then
# capacity times, then capacity rows (east, north, east rate, north rate)]; count 0: no table.
_TB_HEAD = 7
_TB_CAP = 3  # the capacity's slot in the table's header
