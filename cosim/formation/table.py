"""The path table: p(t) and dp/dt at the nodes and midpoints of one of the engine's RK4 grids.

The kernels evaluate the path 8 times per RK4 step; at a tabulated time they read it instead
of searching the path's segments (and evaluating an arc's sine and cosine). The table holds
path_state's own numbers, so results are the same bit for bit; other times are computed. Its
times are the engine's by construction: :func:`_tabulate` walks the grid with the engine's own
``_base_steps`` and ``_base_node`` (cosim.timing._engine). Layout: cosim.formation.layout.
"""

from __future__ import annotations

import math

from numba import njit

from cosim.formation.layout import _OFF, _TB_CAP, _TB_HEAD
from cosim.mission import _HEADER, _ROW, path_state
from cosim.timing import _engine


@njit(nogil=True, inline="always")
def _table_at(data):
    """Index of the path table in the kernels' data array (right after the path)."""
    return _OFF + _HEADER + _ROW * int(data[_OFF])


@njit(nogil=True, inline="always")
def _table_index(data, tb, t):
    """The table slot of time t: 2 k for the grid's node k, 2 k - 1 for the midpoint of the
    step ending there (an index; whether the slot holds t is the caller's test)."""
    if t <= data[tb + 4]:
        return int((t - data[tb + 1]) * data[tb + 2] + 0.5)
    return int(data[tb + 6]) + int((t - data[tb + 4]) * data[tb + 5] + 0.5)


@njit(nogil=True, inline="always")
def _path_at(data, t):
    """path_state(data, _OFF, t), from the grid's table when t is one of its times exactly
    (the same numbers: the table holds path_state's), else computed."""
    tb = _table_at(data)
    n = int(data[tb])
    if n > 0:
        i = _table_index(data, tb, t)
        if 0 <= i < n and data[tb + _TB_HEAD + i] == t:
            r = tb + _TB_HEAD + int(data[tb + _TB_CAP]) + 4 * i
            return data[r], data[r + 1], data[r + 2], data[r + 3]
    return path_state(data, _OFF, t)


@njit(nogil=True, inline="always")
def _table_put(data, tb, cap, t):
    """Enter p(t) at its slot (_table_index) when that slot is free and in the table; returns
    the index, or -1."""
    i = _table_index(data, tb, t)
    if not (0 <= i < cap and math.isnan(data[tb + _TB_HEAD + i])):
        return -1
    data[tb + _TB_HEAD + i] = t
    r = tb + _TB_HEAD + cap + 4 * i
    data[r], data[r + 1], data[r + 2], data[r + 3] = path_state(data, _OFF, t)
    return i


# The engine's walk of its grid (templates it compiles into its own kernels), compiled here
# for the table's fill.
_base_steps = njit(nogil=True, inline="always")(_engine._base_steps)
_base_node = njit(nogil=True, inline="always")(_engine._base_node)


def _tabulate(data, t0, tf, step, k1, far):
    """Fill the table with the engine's grid on [t0, tf]: its base nodes (the walk of
    cosim.timing._engine._grid) and the midpoints t + 0.5 h of their steps, as many as fit.
    A template: cosim.formation.kernels compiles it."""
    tb = _table_at(data)
    cap = int(data[tb + _TB_CAP])
    k_base, k1, t1 = _base_steps(t0, tf, step, k1, far)
    data[tb] = 0.0
    data[tb + 1] = t0
    data[tb + 2] = 2.0 / step
    data[tb + 4] = t1 if k1 < k_base else math.inf
    data[tb + 5] = 2.0 / far
    data[tb + 6] = 2 * k1
    for i in range(cap):
        data[tb + _TB_HEAD + i] = math.nan   # matches no time
    n = _table_put(data, tb, cap, t0) + 1
    a = t0
    for k in range(1, k_base + 1):
        b = _base_node(k, k_base, k1, t0, t1, tf, step, far)
        n = max(n, _table_put(data, tb, cap, a + 0.5 * (b - a)) + 1)   # the step's midpoint
        n = max(n, _table_put(data, tb, cap, b) + 1)
        a = b
    data[tb] = n


