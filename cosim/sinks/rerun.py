"""Rerun sink: live streams and ``.rrd`` recordings of a run (the only module importing rerun).

Why one long file: it is the only module that imports rerun (one adapter per external
system), so the recording's layout, styling, blueprint and viewer launch live together.

What a viewer sees (entity paths, all on the ``sim_time`` timeline in simulated seconds):

``world`` (3D, ENU metres, z up)
    ``world/mission_path`` the whole path p(t) (static); ``world/target`` p(t) now;
    ``world/centroid`` the formation centroid C x; ``world/areas_of_interest`` (static, red);
    ``world/uav/{id}`` a transform (position, heading, pitch, bank) carrying ``body`` (boxes:
    fuselage, wing, tail; role colour, label) and ``suggested`` (black wire box while the advisor
    suggests this vehicle); ``world/trails/{id}`` a fading trail in the role colour;
    ``world/advice/ghost/{stay|switch_to_j}`` each candidate's predicted trajectories over the
    window, ``world/advice/centroid/...`` their predicted centroid, ``world/advice/path_window``
    p(t) over the same window.
``map`` (geospatial, drawn when the run has a finite geodetic origin)
    ``map/mission_path``, ``map/areas_of_interest``, ``map/uav/{id}``, ``map/track/{id}``.
``plots``
    ``cost/L``, ``cost/stay``, ``cost/switch_to_{j}``, ``merit/{j}``, ``time_to_switch/{j}``,
    ``spacing/{i}-{j}`` and ``spacing/k``, ``airspeed/{id}``, ``altitude/{id}``,
    ``advisor/compute_time_ms``, ``advisor/iterations``.
``events``
    the text log (pilot actions, suggestions, leader changes, warnings, failures).

Roles are coloured as in the paper (leader red, follower green, pilot-flown blue, suggested
leader black, drawn as an outline so the role colour stays visible); plots use one fixed
colour per vehicle. Everything is sent with ``send_columns`` (static data once, at the
start). Per-tick data (poses, series, trails, predictions, suggested-leader marks) is
buffered and converted once per minute of simulated time; a recording then joins each
entity's rows, role changes and events included, into chunks of at most _CHUNK_BYTES sent at
close (one per entity unless it holds more), so its chunks depend on the simulation only and
a replay writes the same file (``rerun rrd compare``). With a viewer attached, data is sent
every half second of wall time instead, and the advisor's compute time (wall clock) is
plotted too.
docs/rerun.md describes the views and the measured cost.
"""

from __future__ import annotations

import functools
import itertools
import math
import shutil
import subprocess
import sys
import time
import warnings
from collections import deque
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from cosim.geo import enu_to_geodetic_tangent
from cosim.interrupts import held
from cosim.sinks import ROLE_FOLLOWER, ROLE_LEADER, ROLE_PILOT, Event, RunInfo, Snapshot

__all__ = ["RerunSink", "build_blueprint", "enu_to_geodetic", "view"]

TIMELINE = "sim_time"

# Paper §V: leader red, followers green, pilot-flown blue, suggested leader black.
ROLE_COLORS: dict[str, tuple[int, int, int, int]] = {
    ROLE_LEADER: (220, 30, 30, 255),
    ROLE_FOLLOWER: (30, 170, 60, 255),
    ROLE_PILOT: (40, 90, 230, 255),
}
SUGGESTED_COLOR = (0, 0, 0, 255)
AOI_COLOR = (230, 40, 40, 255)          # the paper's red polygon of Fig. 5
PATH_COLOR = (120, 120, 120, 255)
TARGET_COLOR = (255, 170, 0, 255)
SCENE_BACKGROUND = (236, 236, 236, 255)  # light, as the paper's interface: black reads on it
NEUTRAL_SERIES = (225, 225, 225)        # L(t), k, compute time on the viewer's dark plots

# Identity colours for plots, chosen away from the role colours so a plot line is never read as
# a role (matplotlib "tab10" orange, purple, cyan, brown, pink, olive, grey, then repeat).
VEHICLE_PALETTE = [
    (255, 127, 14), (148, 103, 189), (23, 190, 207), (140, 86, 75),
    (227, 119, 194), (188, 189, 34), (127, 127, 127),
]

_FLUSH_S = 60.0         # simulated seconds of samples per send_columns batch: each batch is a
                        # chunk with ~1.4 kB of schema and a fixed cost per call, so fewer,
                        # longer chunks keep files small and logging cheap
_LIVE_FLUSH_WALL_S = 0.5  # with a viewer attached, also flush this often in wall time
_CHUNK_BYTES = 2 << 20  # a recording's chunks stay below this size (the chunk target of
                        # `rerun rrd optimize` and of `rerun rrd stats`'s optimization check)
# Sizes below keep a recording near 10 kB per simulated second for 3 vehicles (docs/rerun.md).
_TRAIL_HZ = 2.0         # trail rows per simulated second (each row is a whole trail)
_TRAIL_S = 40.0         # trail length, s, one point per second plus the newest sample
_TRAIL_SEGMENTS = 5     # alpha steps of the fading trail
_TRACK_HZ = 0.5         # ground-track rows per simulated second on the map
_TRACK_S = 300.0        # ground-track length on the map, s, one point per 5 s
_GHOST_HZ = 1.0         # predicted trajectories drawn at most this often (the suggestion itself
                        # and the advice time series are logged at every advisor update)
_GHOST_POINTS = 32      # samples per predicted trajectory (decimated from the advisor's grid)
_LINE_UI = rr.components.Radius.ui_points(1.5)
_GHOST_UI = rr.components.Radius.ui_points(1.0)

_EVENT_LEVELS = {"failure": rr.TextLogLevel.ERROR, "warning": rr.TextLogLevel.WARN}


def vehicle_color(vid: int) -> tuple[int, int, int]:
    """Fixed identity colour of vehicle ``vid`` (1..N) for plots."""
    return VEHICLE_PALETTE[(vid - 1) % len(VEHICLE_PALETTE)]


def enu_to_geodetic(east_m: Any, north_m: Any, lat0_deg: float, lon0_deg: float,
                    alt0_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Latitude and longitude (deg) of local ENU points, tangent-plane approximation.

    :func:`cosim.geo.enu_to_geodetic_tangent`, the planar backend's conversion, point by
    point: far below what a map view shows over a mission's few km. Vehicle positions are
    logged from the simulator's own geodetic output; this serves static geometry only.

    Parameters
    ----------
    east_m, north_m : array_like, (K,)
        Local ENU coordinates, m.
    lat0_deg, lon0_deg : float
        Geodetic origin, deg.
    alt0_m : float
        The origin's altitude above mean sea level, m.

    Returns
    -------
    lat, lon : (K,) float64 arrays, deg
    """
    origin = (lat0_deg, lon0_deg, alt0_m)
    east, north = np.broadcast_arrays(np.asarray(east_m, dtype=float),
                                      np.asarray(north_m, dtype=float))
    lat, lon = np.empty(east.shape), np.empty(east.shape)
    for i in np.ndindex(east.shape):
        lat[i], lon[i], _ = enu_to_geodetic_tangent(float(east[i]), float(north[i]), 0.0,
                                                    origin)
    return lat, lon


def _quat_xyzw(heading: Any, pitch: Any, roll: Any) -> np.ndarray:
    """Rotation body (x forward, y left, z up) -> ENU as quaternions (x, y, z, w), (..., 4).

    heading is clockwise from north; the ENU yaw is counter-clockwise from east, so
    yaw = pi/2 - heading. Nose up is a negative rotation about the body y (left) axis; right
    wing down is a positive rotation about x. R = Rz(yaw) Ry(-pitch) Rx(roll).
    """
    half_yaw = 0.5 * (0.5 * np.pi - np.asarray(heading, dtype=float))
    cy, sy = np.cos(half_yaw), np.sin(half_yaw)
    cp, sp = np.cos(-0.5 * np.asarray(pitch, dtype=float)), np.sin(-0.5 * np.asarray(pitch))
    cr, sr = np.cos(0.5 * np.asarray(roll, dtype=float)), np.sin(0.5 * np.asarray(roll))
    w = cy * cp * cr + sy * sp * sr
    x = cy * cp * sr - sy * sp * cr
    y = cy * sp * cr + sy * cp * sr
    z = sy * cp * cr - cy * sp * sr
    return np.stack([x, y, z, w], axis=-1)


def _sample_path(path: Any, times: np.ndarray) -> np.ndarray:
    """p(t) at ``times`` as (K, 2); ``path.position`` is vectorised (cosim.mission.MissionPath)."""
    pts = np.asarray(path.position(np.asarray(times, dtype=float)), dtype=float)
    return pts.reshape(len(times), 2)


def _plot_range(seconds: float | None) -> rrb.VisibleTimeRange:
    start = (rrb.TimeRangeBoundary.infinite() if seconds is None
             else rrb.TimeRangeBoundary.cursor_relative(seconds=-seconds))
    return rrb.VisibleTimeRange(TIMELINE, start=start,
                                end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0))


def _tcol(times: Any) -> rr.TimeColumn:
    """sim_time column; nanoseconds rounded as set_time does (rerun truncates float arrays)."""
    ns = np.round(np.asarray(times, dtype=float) * 1e9).astype(np.int64)
    return rr.TimeColumn(TIMELINE, duration=ns.astype("timedelta64[ns]"))


_TRAIL_ALPHA = [int(40 + 215 * (k + 1) / _TRAIL_SEGMENTS) for k in range(_TRAIL_SEGMENTS)]


@functools.lru_cache(maxsize=64)
def _ghost_index(k: int) -> np.ndarray:
    """At most _GHOST_POINTS sample indices of a K-point prediction, both ends kept."""
    return np.unique(np.linspace(0, k - 1, min(k, _GHOST_POINTS)).round().astype(int))


@functools.lru_cache(maxsize=256)
def _trail_edges(n: int) -> tuple[tuple[int, int], ...]:
    """(first, last) sample of each fading segment of an ``n``-point trail."""
    e = np.linspace(0, n - 1, _TRAIL_SEGMENTS + 1).round().astype(int).tolist()
    return tuple(itertools.pairwise(e))


def _strips_array(strips: list, geo: bool) -> pa.Array:
    """Arrow array of line strips in one go (rerun converts strip by strip, ~50 us each)."""
    if geo:
        dtype, ftype = rr.components.GeoLineStringBatch._ARROW_DATATYPE, np.float64
    else:
        dtype, ftype = rr.components.LineStrip3DBatch._ARROW_DATATYPE, np.float32
    lengths = np.fromiter((len(x) for x in strips), dtype=np.int32, count=len(strips))
    offsets = np.zeros(len(strips) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    if not strips:
        flat = np.zeros(0, dtype=ftype)
    elif all(isinstance(x, np.ndarray) for x in strips):
        flat = np.concatenate([x.reshape(-1) for x in strips]).astype(ftype, copy=False)
    else:   # lists of point tuples (trails, tracks): one conversion for the whole batch
        flat = np.array([c for x in strips for p in x for c in p], dtype=ftype)
    inner = pa.FixedSizeListArray.from_arrays(pa.array(flat), type=dtype.value_type)
    return pa.ListArray.from_arrays(pa.array(offsets), inner, type=dtype)


def _has_map(run: RunInfo) -> bool:
    return math.isfinite(run.origin_lat_deg) and math.isfinite(run.origin_lon_deg)


def build_blueprint(run: RunInfo, *, follow: bool = False) -> rrb.Blueprint:
    """The viewer layout for ``run``: formation close-up and events left; map (or the whole
    mission in 3D, a second tab) and plots right.

    One time-series view per quantity; advice plots show a trailing minute (their quantities
    look a window ahead), flight plots two minutes, the cost plot the whole run so far.
    ``follow`` keeps the time cursor at the newest data (live viewing) and adds the advisor's
    compute time to its plot; otherwise a recording opens at its start.
    """
    short = min(60.0, run.duration_s) if run.duration_s > 0 else 60.0
    medium = min(120.0, run.duration_s) if run.duration_s > 0 else 120.0

    def plot(origin: str, name: str, seconds: float | None) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=f"plots/{origin}", name=name,
                                  time_ranges=[_plot_range(seconds)])

    advice = rrb.Grid(
        plot("cost", "Cost L(t) and predicted J (stay / switch)", None),
        plot("merit", "Merit J_stay - J*_j", short),
        plot("time_to_switch", "Time to switch tau*_j - t (s)", short),
        plot("advisor", "Advisor compute time (ms), iterations" if follow
             else "Advisor iterations", medium),
        grid_columns=2, name="Advice",
    )
    flight = rrb.Grid(
        plot("spacing", f"Pairwise spacing vs k = {run.spacing_m:g} m", medium),
        plot("airspeed", "Airspeed (m/s)", medium),
        plot("altitude", "Altitude MSL (m)", medium),
        grid_columns=1, name="Flight",
    )
    overview = rrb.Spatial3DView(origin="world", name=f"{run.name}: mission (ENU, m)",
                                 background=SCENE_BACKGROUND)
    # The main view: a close-up that follows the formation centroid, seen from the south-west
    # and above at about eight spacings (in the mission overview the UAVs are specks).
    layers = list(run.altitude_layers_m.values())
    z = float(np.mean(layers)) if layers else 0.0
    p0 = (np.asarray(_sample_path(run.path, np.array([0.0]))[0], dtype=float)
          if run.path is not None else np.zeros(2))
    d = 6.0 * max(run.spacing_m, 10.0)
    closeup = rrb.Spatial3DView(
        origin="world", name=f"{run.name}: formation (ENU, m; follows C x)",
        background=SCENE_BACKGROUND,
        eye_controls=rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital, look_target=[p0[0], p0[1], z],
            position=[p0[0] - d, p0[1] - d, z + 0.8 * d], eye_up=[0.0, 0.0, 1.0],
            tracking_entity="world/centroid"))

    events = rrb.TextLogView(origin="events", name="Events")
    zoom = None
    if run.path is not None and run.duration_s > 0 and _has_map(run):
        # Web-Mercator zoom at which the path's extent spans ~500 px (156543 m/px at zoom 0).
        pts = _sample_path(run.path, np.linspace(0.0, run.duration_s, 200))
        extent = max(float(np.max(pts.max(axis=0) - pts.min(axis=0))), 200.0)
        zoom = float(np.clip(np.log2(156543.0 * math.cos(math.radians(run.origin_lat_deg))
                                     * 500.0 / extent), 1.0, 19.0))
    top = (rrb.Tabs(rrb.MapView(origin="map", name="Map", zoom=zoom), overview,
                    name="Map / mission") if _has_map(run) else overview)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(closeup, events, row_shares=[3, 1]),
            rrb.Vertical(top, rrb.Tabs(advice, flight, name="Plots"), row_shares=[2, 3]),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE,
                      play_state="following" if follow else None),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def _check_url(url: str) -> str:
    if not isinstance(url, str) or not url.startswith(("rerun+http://", "rerun+https://",
                                                        "rerun://")):
        raise ValueError(f"RerunSink: connect_url {url!r} is not a Rerun gRPC URL "
                         "(expected e.g. rerun+http://127.0.0.1:9876/proxy)")
    return url


def _free_port(host: str, first: int, tries: int = 20) -> int:
    """``first`` or the next port up that ``host`` can bind now."""
    import socket

    for port in range(first, first + tries):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    raise ValueError(f"RerunSink: serve: ports {first}-{first + tries - 1} on {host} are all "
                     "in use")


def _rerun_executable() -> str | None:
    here = Path(sys.executable).with_name("rerun")
    return str(here) if here.exists() else shutil.which("rerun")


class _Series:
    """Buffer of (t, value) samples for one scalar entity, sent in columns."""

    __slots__ = ("t", "v")

    def __init__(self) -> None:
        self.t: list[float] = []
        self.v: list[float] = []


class _Rows:
    """Buffer of rows for one batch entity: per row a time and zero or more instances."""

    __slots__ = ("colors", "items", "lengths", "t")

    def __init__(self) -> None:
        self.t: list[float] = []
        self.items: list[Any] = []       # flattened instances (strips or labels)
        self.colors: list[Any] = []      # one per instance
        self.lengths: list[int] = []

    def add(self, t: float, items: list, colors: list) -> None:
        self.t.append(t)
        self.items.extend(items)
        self.colors.extend(colors)
        self.lengths.append(len(items))


def _one_row(archetype: Any) -> list[rr.ComponentColumn]:
    """The components of ``archetype`` as columns of one row (what ``log`` would send)."""
    return [rr.ComponentColumn(b.component_descriptor(), b, lengths=[len(b.as_arrow_array())])
            for b in archetype.as_component_batches()]


class _Joined:
    """Arrow arrays of one column joined into one: a time or component column for
    ``send_columns`` (``name`` a timeline name or a component descriptor)."""

    __slots__ = ("arrays", "name")

    def __init__(self, name: Any, arrays: list[pa.Array]) -> None:
        self.name, self.arrays = name, arrays

    def timeline_name(self) -> str:
        return self.name

    def component_descriptor(self) -> Any:
        return self.name

    def as_arrow_array(self) -> pa.Array:
        return self.arrays[0] if len(self.arrays) == 1 else pa.concat_arrays(self.arrays)


class _Pending:
    """Rows of one entity not sent yet: its time column and component columns, in pieces."""

    __slots__ = ("cols", "key", "nbytes", "times")

    def __init__(self, key: tuple) -> None:
        self.key = key
        self.times: list[pa.Array] = []
        self.cols: list[list[pa.Array]] = [[] for _ in key]
        self.nbytes = 0

    def add(self, times: pa.Array, cols: list[pa.Array]) -> None:
        self.times.append(times)
        self.nbytes += times.nbytes
        for acc, a in zip(self.cols, cols):
            acc.append(a)
            self.nbytes += a.nbytes


class RerunSink:
    """Rerun recording and/or live stream of a run; implements :class:`cosim.sinks.Sink`.

    Parameters
    ----------
    rrd_path : Path or None
        Write the recording to this ``.rrd`` file (its folder is created at :meth:`start`).
    spawn : bool
        Start a local native viewer and stream to it.
    connect_url : str or None
        Stream to a running viewer or server, e.g. ``rerun+http://127.0.0.1:9876/proxy``.
    serve : bool
        Serve the stream over gRPC on localhost and a web viewer connected to it; the address
        is printed to stderr and kept in :attr:`web_url`. Both stay up after :meth:`close`
        until :meth:`stop_serving` (or the process exits).
    rate_hz : float
        Rate at which the runner calls :meth:`on_tick`, Hz of simulated time.

    Notes
    -----
    Any number of outputs may be combined; at least one is required. :meth:`close` flushes
    every buffer and finishes the file (footer included), so the recording verifies even when
    the run was interrupted.
    """

    def __init__(self, rrd_path: Path | str | None, spawn: bool = False,
                 connect_url: str | None = None, serve: bool = False, rate_hz: float = 10.0):
        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"RerunSink: rate_hz must be a positive number, got {rate_hz!r}")
        if rrd_path is None and not spawn and connect_url is None and not serve:
            raise ValueError("RerunSink: nothing to write to: give rrd_path, spawn, "
                             "connect_url or serve")
        self.rrd_path = None if rrd_path is None else Path(rrd_path)
        if self.rrd_path is not None and self.rrd_path.is_dir():
            raise ValueError(f"RerunSink: rrd_path {self.rrd_path} is a directory")
        self.spawn = bool(spawn)
        self.connect_url = None if connect_url is None else _check_url(connect_url)
        self.serve = bool(serve)
        self.rate_hz = float(rate_hz)
        self.uses_predictions = True  # the ghost trails of every candidate (on_advice)
        self.grpc_url: str | None = None     # set by start() when serving
        self.web_url: str | None = None
        self.close_error: str | None = None  # what went wrong in close(), if anything
        self._rec: rr.RecordingStream | None = None
        self._served: rr.RecordingStream | None = None   # kept by close() while serving
        self._closed = False

    # ---------------------------------------------------------------- start
    def start(self, run: RunInfo, pilot_queue: Any) -> None:
        """Open the outputs, send the blueprint and the static scene for ``run``.

        ``pilot_queue`` is not used: the viewer is read-only.
        """
        if self._rec is not None:
            raise ValueError("RerunSink.start: already started")
        if self.rrd_path is not None:
            try:
                self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ValueError(f"RerunSink: cannot create the folder of {self.rrd_path}: "
                                 f"{exc.strerror}") from None
        if not run.vehicle_ids:
            raise ValueError("RerunSink.start: run has no vehicles")
        self._run = run
        self._ids = tuple(int(v) for v in run.vehicle_ids)
        self._index = {vid: i for i, vid in enumerate(self._ids)}
        self._map = _has_map(run)
        self._live = self.spawn or self.serve or self.connect_url is not None
        self._init_buffers()

        rec = rr.RecordingStream("cosim", make_default=False, make_thread_default=False)
        rec.set_log_time_enabled(False)    # one timeline, sim_time: the recording replays
        rec.set_log_tick_enabled(False)    # on the simulation clock, not the wall clock
        sinks: list[Any] = []
        if self.rrd_path is not None:
            sinks.append(rr.FileSink(str(self.rrd_path)))
        if self.spawn:
            port = 9876
            rr.spawn(port=port, connect=False, executable_path=_rerun_executable(),
                     recording=rec)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
        if self.connect_url is not None:
            sinks.append(rr.GrpcSink(self.connect_url))
        if self.serve:
            # Rerun's default ports, or the next free ones (a second served run alongside);
            # the addresses are printed, so nobody needs to guess them.
            port = _free_port("127.0.0.1", 9876 if not self.spawn else 9877)
            web_port = _free_port("0.0.0.0", 9090)   # the web viewer binds every interface
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=port))
        rec.set_sinks(*sinks)
        self._rec = rec
        if self.serve:
            self.grpc_url = f"rerun+http://127.0.0.1:{port}/proxy"
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=self.grpc_url)
            # "+" in a query string reads as a space: encode the gRPC URL.
            self.web_url = (f"http://127.0.0.1:{web_port}/?url="
                            f"{quote(self.grpc_url, safe=':/')}")
            print(f"Rerun web viewer: {self.web_url}", file=sys.stderr)

        rec.send_recording_name(run.name)
        rec.flush(timeout_sec=5.0)   # the properties go first, not at a batcher tick
        live = self._live
        rec.send_blueprint(build_blueprint(run, follow=live), make_active=True,
                           make_default=True)
        self._log_static(run)

    def _init_buffers(self) -> None:
        self._series: dict[str, _Series] = {}
        self._trail = {vid: deque() for vid in self._ids}    # (t, e, n, u) at 1 Hz
        self._track = {vid: deque() for vid in self._ids}    # (t, lat, lon) at 0.2 Hz
        self._now: dict[int, tuple] = {}                      # latest (t, e, n, u, lat, lon)
        self._roles: dict[int, str] = {}
        self._rows: dict[str, _Rows] = {}        # batched strips (trails, ghosts, tracks)
        self._styled: set[str] = set()
        self._marks: dict[int, _Rows] = {}       # suggested-leader marks (labels)
        self._suggested: int | None = None
        self._ghost_keys: set[str] = set()
        self._last_flush_t = -math.inf
        self._last_flush_wall = -math.inf
        self._last_trail_t = -math.inf
        self._last_point_t = -math.inf
        self._last_roles: tuple = ()
        self._snaps: list[tuple] = []            # (t, ids, Snapshot) since the last flush
        self._pending: dict[str, _Pending] = {}  # columns not sent yet, by entity (recording)
        self._last_track_t = -math.inf
        self._last_ghost_t = -math.inf
        self._last_t = 0.0
        self._last_event_kind: str | None = None
        self._up = {vid: float(self._run.altitude_layers_m.get(vid, 0.0)) for vid in self._ids}
        self._paths = {  # entity paths by vehicle id, formatted once
            "trail": {v: f"world/trails/{v}" for v in self._ids},
            "track": {v: f"map/track/{v}" for v in self._ids},
            "cost": {v: f"plots/cost/switch_to_{v}" for v in self._ids},
            "merit": {v: f"plots/merit/{v}" for v in self._ids},
            "tts": {v: f"plots/time_to_switch/{v}" for v in self._ids},
        }

    def _log_static(self, run: RunInfo) -> None:
        self._static("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        # The mission path at the mean altitude layer, so it runs through the formation.
        layers = [run.altitude_layers_m[v] for v in self._ids if v in run.altitude_layers_m]
        z = float(np.mean(layers)) if layers else 0.0
        self._path_z = z
        if run.path is not None and run.duration_s > 0:
            n = int(min(4000, max(200, run.duration_s * 2)))
            ts = np.linspace(0.0, run.duration_s, n)
            p = _sample_path(run.path, ts)
            self._static("world/mission_path",
                         rr.LineStrips3D([np.column_stack([p, np.full(n, z)])],
                                         colors=[PATH_COLOR], radii=_LINE_UI,
                                         labels=["mission path"], show_labels=False))
            if self._map:
                lat, lon = enu_to_geodetic(p[:, 0], p[:, 1], run.origin_lat_deg,
                                           run.origin_lon_deg, run.origin_alt_m)
                self._static("map/mission_path",
                             rr.GeoLineStrings(lat_lon=[np.column_stack([lat, lon])],
                                               colors=[PATH_COLOR], radii=_LINE_UI))
        if run.areas_of_interest:
            polys = [np.asarray(a, dtype=float).reshape(-1, 2) for a in run.areas_of_interest]
            closed = [np.vstack([q, q[:1]]) for q in polys]
            self._static("world/areas_of_interest",
                         rr.LineStrips3D([np.column_stack([q, np.full(len(q), z)])
                                          for q in closed],
                                         colors=[AOI_COLOR],
                                         radii=rr.components.Radius.ui_points(2.5),
                                         labels=["area of interest"] * len(closed)))
            if self._map:
                geo = [np.column_stack(enu_to_geodetic(q[:, 0], q[:, 1], run.origin_lat_deg,
                                                       run.origin_lon_deg, run.origin_alt_m))
                       for q in closed]
                self._static("map/areas_of_interest",
                             rr.GeoLineStrings(lat_lon=geo, colors=[AOI_COLOR],
                                               radii=rr.components.Radius.ui_points(2.5)))
        self._static("world/target",
                     rr.Points3D.from_fields(colors=[TARGET_COLOR], labels=["p(t)"],
                                             radii=rr.components.Radius.ui_points(5.0)))
        self._static("world/centroid",
                     rr.Points3D.from_fields(colors=[(0, 0, 0, 255)], labels=["C x"],
                                             radii=rr.components.Radius.ui_points(3.0)))

        # Bodies are drawn larger than life (span k/2, at least 6 m) so that the formation
        # reads at mission scale; the real airframe would be a few pixels.
        span = max(6.0, 0.5 * run.spacing_m)
        self._span = span
        c = span / 2.0
        centers = [(0.0, 0.0, 0.0), (0.05 * c, 0.0, 0.0), (-0.55 * c, 0.0, 0.0),
                   (-0.55 * c, 0.0, 0.12 * c), (0.45 * c, 0.0, 0.0)]
        halves = [(0.6 * c, 0.07 * c, 0.07 * c),       # fuselage
                  (0.14 * c, c, 0.02 * c),             # wing
                  (0.08 * c, 0.35 * c, 0.015 * c),     # tailplane
                  (0.08 * c, 0.015 * c, 0.14 * c),     # fin
                  (0.15 * c, 0.1 * c, 0.1 * c)]        # nose, to read the heading at a glance
        for vid in self._ids:
            base = f"world/uav/{vid}"
            self._static(f"{base}/body", rr.Boxes3D.from_fields(
                centers=centers, half_sizes=halves, fill_mode="solid"))
            # Styling only: the mark's geometry is logged while a suggestion stands.
            self._static(f"{base}/suggested",
                         rr.Boxes3D.from_fields(colors=[SUGGESTED_COLOR],
                                                fill_mode="majorwireframe",
                                                radii=rr.components.Radius.ui_points(2.5)))
            if self._map:
                self._static(f"map/uav/{vid}", rr.GeoPoints.from_fields(
                    radii=rr.components.Radius.ui_points(6.0)))
            rgb = vehicle_color(vid)
            for q in ("airspeed", "altitude"):
                self._static(f"plots/{q}/{vid}",
                             rr.SeriesLines(colors=[rgb], names=[f"UAV {vid}"]))
            self._static(f"plots/merit/{vid}",
                         rr.SeriesLines(colors=[rgb], names=[f"merit {vid}"]))
            self._static(f"plots/time_to_switch/{vid}",
                         rr.SeriesLines(colors=[rgb], names=[f"switch to {vid}"]))
            self._static(f"plots/cost/switch_to_{vid}",
                         rr.SeriesLines(colors=[rgb], names=[f"J* switch to {vid}"]))
        for i, a in enumerate(self._ids):
            for b in self._ids[i + 1:]:
                mix = tuple((x + y) // 2 for x, y in zip(vehicle_color(a), vehicle_color(b)))
                self._static(f"plots/spacing/{a}-{b}", rr.SeriesLines(colors=[mix],
                                                                      names=[f"|x{a} - x{b}|"]))
        self._static("plots/spacing/k", rr.SeriesLines(colors=[NEUTRAL_SERIES], names=["k"],
                                                       widths=[2.0]))
        self._static("plots/cost/L", rr.SeriesLines(colors=[NEUTRAL_SERIES], names=["L(t)"],
                                                    widths=[2.0]))
        self._static("plots/cost/stay", rr.SeriesLines(colors=[ROLE_COLORS[ROLE_LEADER][:3]],
                                                       names=["J stay"], widths=[2.0]))
        if self._live:
            self._static("plots/advisor/compute_time_ms",
                         rr.SeriesLines(colors=[NEUTRAL_SERIES], names=["compute time (ms)"]))
        self._static("plots/advisor/iterations",
                     rr.SeriesLines(colors=[(120, 120, 120)], names=["iterations"]))

    # ---------------------------------------------------------------- per tick
    def _append(self, path: str, t: float, v: float) -> None:
        s = self._series.get(path)
        if s is None:
            s = self._series[path] = _Series()
        s.t.append(t)
        s.v.append(v)

    def _add_rows(self, path: str, t: float, items: list, colors: list) -> None:
        r = self._rows.get(path)
        if r is None:
            r = self._rows[path] = _Rows()
        r.add(t, items, colors)

    def _add_mark(self, vid: int, t: float, label: str | None) -> None:
        r = self._marks.get(vid)
        if r is None:
            r = self._marks[vid] = _Rows()
        r.add(t, [] if label is None else [label], [])

    def _static(self, path: str, archetype: Any) -> None:
        """Log ``archetype`` at ``path`` as static data, as one chunk sent now."""
        self._rec.send_columns(path, indexes=[], columns=_one_row(archetype))

    def _send_row(self, path: str, t: float, archetype: Any) -> None:
        """``archetype`` at ``path`` as one row at time ``t`` (s), through :meth:`_send`."""
        self._send(path, [_tcol([t])], columns=_one_row(archetype))

    def _send(self, path: str, indexes: list, columns: Any) -> None:
        """Send rows of ``path``: at once when live, else batched into its pending chunk.

        A recording's chunks depend on the simulated data only (not on wall-clock timing):
        each entity's rows are joined into one chunk, sent at close or when the next rows would
        take it past _CHUNK_BYTES, so a run and its replay write the same chunks in the same
        order.
        """
        if self._live:
            self._rec.send_columns(path, indexes=indexes, columns=columns)
            return
        (index,) = indexes
        cols = list(columns)
        key = tuple(c.component_descriptor() for c in cols)
        times, arrays = index.as_arrow_array(), [c.as_arrow_array() for c in cols]
        size = times.nbytes + sum(a.nbytes for a in arrays)
        p = self._pending.get(path)
        if p is not None and (p.key != key or p.nbytes + size > _CHUNK_BYTES):
            self._send_pending(path)      # other components, or full: a chunk of their own
            p = None
        if p is None:
            p = self._pending[path] = _Pending(key)
        p.add(times, arrays)

    def _send_pending(self, path: str) -> None:
        p = self._pending.pop(path)
        self._rec.send_columns(path, indexes=[_Joined(TIMELINE, p.times)],
                               columns=[_Joined(d, a) for d, a in zip(p.key, p.cols)])

    def on_tick(self, snapshot: Snapshot) -> None:
        """Buffer ``snapshot`` (converted in bulk at the next flush); role changes go to
        :meth:`_send` now."""
        self._require()
        t = float(snapshot.t)
        self._last_t = t
        vs = snapshot.vehicles
        ids = tuple(v.id for v in vs)
        if ids != self._ids:
            for vid in ids:
                if vid not in self._index:
                    raise ValueError(f"RerunSink.on_tick: vehicle {vid} is not in the run's "
                                     f"vehicle_ids {self._ids}")
        roles = tuple(v.role for v in vs)
        if roles != self._last_roles:
            for v in vs:
                if self._roles.get(v.id) != v.role:
                    self._set_role(v.id, v.role, t)
            self._last_roles = roles
        self._snaps.append((t, ids, snapshot))
        if t >= self._last_point_t + 1.0 - 1e-9:
            self._last_point_t = t
            for v in vs:
                self._remember(v.id, t, v.east_m, v.north_m, v.up_m, v.lat_deg, v.lon_deg)
        if t >= self._last_trail_t + 1.0 / _TRAIL_HZ - 1e-9:
            self._last_trail_t = t
            for v in vs:
                self._now[v.id] = (t, v.east_m, v.north_m, v.up_m, v.lat_deg, v.lon_deg)
                self._up[v.id] = v.up_m
            self._log_trails(t)
        if t >= self._last_flush_t + _FLUSH_S - 1e-9 or (
                self._live and time.monotonic() >= self._last_flush_wall + _LIVE_FLUSH_WALL_S):
            self._flush()
            self._last_flush_t = t
            self._last_flush_wall = time.monotonic()

    def _set_role(self, vid: int, role: str, t: float) -> None:
        if role not in ROLE_COLORS:
            raise ValueError(f"RerunSink.on_tick: vehicle {vid} has unknown role {role!r}")
        self._roles[vid] = role
        self._send_row(f"world/uav/{vid}/body", t,
                       rr.Boxes3D.from_fields(colors=[ROLE_COLORS[role]],
                                              labels=[f"{vid} {role}"] + [""] * 4,
                                              show_labels=True))

    def _remember(self, vid: int, t: float, e: float, n: float, u: float,
                  lat: float, lon: float) -> None:
        """Keep a trail point (called at 1 Hz) and 0.2 Hz ground-track points of ``vid``."""
        trail = self._trail[vid]
        trail.append((t, e, n, u))
        while trail[0][0] < t - _TRAIL_S:
            trail.popleft()
        if self._map and math.isfinite(lat) and math.isfinite(lon):
            track = self._track[vid]
            if not track or t >= track[-1][0] + 5.0 - 1e-9:
                track.append((t, lat, lon))
                while track[0][0] < t - _TRACK_S:
                    track.popleft()

    def _log_trails(self, t: float) -> None:
        """Each trail row: the last _TRAIL_S s in _TRAIL_SEGMENTS strips of rising opacity."""
        track_due = self._map and t >= self._last_track_t + 1.0 / _TRACK_HZ - 1e-9
        if track_due:
            self._last_track_t = t
        for vid in self._ids:
            now = self._now.get(vid)
            if now is None:
                continue
            role_rgb = ROLE_COLORS[self._roles.get(vid, ROLE_FOLLOWER)][:3]
            pts = [p[1:] for p in self._trail[vid]]
            if pts[-1] != now[1:4]:
                pts.append(now[1:4])
            strips, colors = [], []
            if len(pts) >= 2:
                for k, (a, b) in enumerate(_trail_edges(len(pts))):
                    if b > a:
                        strips.append(pts[a:b + 1])
                        colors.append((*role_rgb, _TRAIL_ALPHA[k]))
            self._add_rows(self._paths["trail"][vid], t, strips, colors)
            if track_due:
                geo = [p[1:] for p in self._track[vid]]
                if math.isfinite(now[4]) and math.isfinite(now[5]):
                    geo.append(now[4:6])
                if len(geo) >= 2:
                    self._add_rows(self._paths["track"][vid], t, [geo], [(*role_rgb, 255)])

    # ---------------------------------------------------------------- advice
    def on_advice(self, t: float, suggestion: Any) -> None:
        """Record the advisor's ``suggestion`` as published at ``t`` (s).

        Everything is stamped with ``t``, the time the pilot sees the advice (the runner may
        publish a suggestion computed on an earlier snapshot, ``suggestion.t``): the
        suggested-leader mark, the advice time series (time to switch = tau - t) and the
        predicted trajectories.
        """
        self._require()
        t = float(t)
        s = suggestion
        best = None if s.best is None else int(s.best)
        # The mark: a row at every update that makes a suggestion, an empty row (no box) at the
        # first update that no longer does.
        if self._suggested is not None and self._suggested != best:
            self._add_mark(self._suggested, t, None)
        if best is not None:
            if best not in self._index:
                raise ValueError(f"RerunSink.on_advice: suggested vehicle {best} is not in the "
                                 f"run's vehicle_ids {self._ids}")
            if s.switch_now:
                text = f"switch to {best} now"
            elif s.switch_in is not None:
                text = f"switch to {best} in {s.switch_in:.1f} s"
            else:
                text = f"switch to {best}"
            self._add_mark(best, t, text)
        self._suggested = best

        if s.stay_cost is not None and math.isfinite(s.stay_cost):
            self._append("plots/cost/stay", t, float(s.stay_cost))
        paths = self._paths
        unknown = ({*(s.candidate_costs or {}), *(s.merits or {}), *(s.tau or {})}
                   - self._index.keys())
        if unknown:
            raise ValueError(f"RerunSink.on_advice: vehicles {sorted(unknown)} in the "
                             f"suggestion are not in the run's vehicle_ids {self._ids}")
        for j, c in (s.candidate_costs or {}).items():
            if c is not None and math.isfinite(c):
                self._append(paths["cost"][j], t, float(c))
        for j, m in (s.merits or {}).items():
            if m is not None and math.isfinite(m):
                self._append(paths["merit"][j], t, float(m))
        leader = s.leader
        for j, tau in (s.tau or {}).items():
            if tau is not None and math.isfinite(tau) and j != leader:
                self._append(paths["tts"][j], t, float(tau) - t)
        if self._live:   # wall-clock time: a replay cannot reproduce it, so live views only
            self._append("plots/advisor/compute_time_ms", t, 1e3 * float(s.compute_time))
        self._append("plots/advisor/iterations", t, float(s.iterations))
        preds = getattr(s, "predictions", None) or {}
        if (preds or self._ghost_keys) and t >= self._last_ghost_t + 1.0 / _GHOST_HZ - 1e-9:
            self._last_ghost_t = t
            self._log_ghosts(t, s, preds, best)

    def _log_ghosts(self, t: float, s: Any, preds: dict, best: int | None) -> None:
        keys = set()
        window = None
        for key, pred in preds.items():
            stay = key == "stay" or (not isinstance(key, str) and int(key) == int(s.leader))
            name = "stay" if stay else f"switch_to_{int(key)}"
            keys.add(name)
            times = np.asarray(pred.times, dtype=float)
            pos = np.asarray(pred.positions, dtype=float)
            if pos.ndim != 3 or pos.shape[0] != len(times) or pos.shape[2] != 2:
                raise ValueError(f"RerunSink.on_advice: prediction {key!r} positions have shape "
                                 f"{pos.shape}, expected (K, N, 2) with K = {len(times)}")
            idx = _ghost_index(len(times))
            p = pos[idx]
            z = np.array([self._up[vid] for vid in self._ids[:pos.shape[1]]])
            ghost = np.concatenate([p.transpose(1, 0, 2),
                                    np.broadcast_to(z[:, None, None], (len(z), len(idx), 1))],
                                   axis=2).astype(np.float32)
            strips = list(ghost)
            if stay:
                rgb = ROLE_COLORS[ROLE_PILOT if s.pilot_flown else ROLE_LEADER][:3]
                alpha = 150
            elif best is not None and int(key) == best:
                rgb, alpha = SUGGESTED_COLOR[:3], 200
            else:
                rgb, alpha = (120, 120, 120), 110
            self._add_rows(f"world/advice/ghost/{name}", t, strips,
                           [(*rgb, alpha)] * len(strips))
            cen = p.mean(axis=1)
            self._add_rows(f"world/advice/centroid/{name}", t,
                           [np.column_stack([cen, np.full(len(idx), self._path_z)])],
                           [(*rgb, 255)])
            if window is None and len(times) >= 2 and self._run.path is not None:
                window = times[idx]
        for gone in self._ghost_keys - keys:
            self._add_rows(f"world/advice/ghost/{gone}", t, [], [])
            self._add_rows(f"world/advice/centroid/{gone}", t, [], [])
        if not keys and self._ghost_keys:     # no predictions any more: no stale window
            self._add_rows("world/advice/path_window", t, [], [])
        self._ghost_keys = keys
        if window is not None:
            pw = _sample_path(self._run.path, window)
            self._add_rows("world/advice/path_window", t,
                           [np.column_stack([pw, np.full(len(pw), self._path_z)])],
                           [TARGET_COLOR])

    # ---------------------------------------------------------------- events

    def on_event(self, event: Event) -> None:
        """Add ``event`` to the text log (sent at once when live, else batched)."""
        self._require()
        who = f"[UAV {event.vehicle}] " if event.vehicle is not None else ""
        level = _EVENT_LEVELS.get(event.kind, rr.TextLogLevel.INFO)
        self._send_row("events", float(event.t),
                       rr.TextLog(f"{event.kind}: {who}{event.message}", level=level))
        self._last_event_kind = event.kind

    # ---------------------------------------------------------------- flush/close
    def _flush(self) -> None:
        """Send every buffered sample in columns and empty the buffers.

        A Ctrl-C (or SIGTERM, SIGHUP) arriving meanwhile is held until the batch is out: an
        interrupt between taking the buffers and sending them would lose them (close() then
        finds them empty).
        """
        with held():
            self._flush_now()

    def _flush_final(self) -> None:
        """:meth:`_flush`, then send every entity's pending chunk (in first-sent order)."""
        with held():
            self._flush_now()
            for path in list(self._pending):
                self._send_pending(path)

    def _flush_now(self) -> None:
        snaps, self._snaps = self._snaps, []
        series, self._series = self._series, {}
        for path, s in series.items():
            if s.t:
                self._send(path, [_tcol(s.t)],
                           columns=rr.Scalars.columns(scalars=s.v))
        rows, self._rows = self._rows, {}
        for path, r in rows.items():
            if not r.t:
                continue
            if path not in self._styled:     # static styling, once per entity
                self._styled.add(path)
                radii = _GHOST_UI if path.startswith("world/advice/ghost") else _LINE_UI
                self._static(path, (rr.GeoLineStrings if path.startswith("map/") else
                                    rr.LineStrips3D).from_fields(radii=radii))
            idx = [_tcol(r.t)]
            colors = np.asarray(r.colors, dtype=np.uint8).reshape(-1, 4)
            if path.startswith("map/"):
                cols = rr.GeoLineStrings.columns(line_strings=_strips_array(r.items, True),
                                                 colors=colors)
            else:
                cols = rr.LineStrips3D.columns(strips=_strips_array(r.items, False),
                                               colors=colors)
            self._send(path, idx, columns=cols.partition(r.lengths))
        marks, self._marks = self._marks, {}
        half = (0.85 * self._span / 2, 1.15 * self._span / 2, 0.35 * self._span / 2)
        for vid, r in marks.items():
            n = len(r.items)
            cols = rr.Boxes3D.columns(half_sizes=[half] * n, centers=[(0.0, 0.0, 0.0)] * n,
                                      labels=r.items, show_labels=[True] * n)
            self._send(f"world/uav/{vid}/suggested", [_tcol(r.t)],
                       columns=cols.partition(r.lengths))
        if snaps:
            self._flush_snapshots(snaps)

    _FIELDS = ("east_m", "north_m", "up_m", "lat_deg", "lon_deg", "heading_rad", "pitch_rad",
               "roll_rad", "airspeed_mps", "alt_m")

    def _flush_snapshots(self, snaps: list[tuple]) -> None:
        """Per-tick data of ``snaps`` as (T, N, ...) arrays, sent one column batch per entity."""
        n_t, n_v = len(snaps), len(self._ids)
        times = np.array([s[0] for s in snaps])
        if all(s[1] == self._ids for s in snaps):
            a = np.array([[(v.east_m, v.north_m, v.up_m, v.lat_deg, v.lon_deg, v.heading_rad,
                            v.pitch_rad, v.roll_rad, v.airspeed_mps, v.alt_m)
                           for v in s[2].vehicles] for s in snaps], dtype=float)
            roles = [[v.role for v in s[2].vehicles] for s in snaps]
        else:   # a vehicle missing from some snapshots: NaN rows, skipped below
            a = np.full((n_t, n_v, len(self._FIELDS)), np.nan)
            roles = [[ROLE_FOLLOWER] * n_v for _ in snaps]
            for r, (_, _, snap) in enumerate(snaps):
                for v in snap.vehicles:
                    k = self._index[v.id]
                    a[r, k] = [getattr(v, f) for f in self._FIELDS]
                    roles[r][k] = v.role
        a = a.reshape(n_t, n_v, len(self._FIELDS))
        quats = _quat_xyzw(a[..., 5], a[..., 6], a[..., 7])
        palette = {role: np.array(c, dtype=np.uint8) for role, c in ROLE_COLORS.items()}
        for k, vid in enumerate(self._ids):
            ok = np.isfinite(a[:, k, 0])
            if not ok.any():
                continue
            tv = [_tcol(times[ok])]
            self._send(f"world/uav/{vid}", tv, columns=rr.Transform3D.columns(
                translation=a[ok, k, 0:3], quaternion=quats[ok, k]))
            self._send(f"plots/airspeed/{vid}", tv,
                       columns=rr.Scalars.columns(scalars=a[ok, k, 8]))
            self._send(f"plots/altitude/{vid}", tv,
                       columns=rr.Scalars.columns(scalars=a[ok, k, 9]))
            if self._map:
                geo_ok = ok & np.isfinite(a[:, k, 3]) & np.isfinite(a[:, k, 4])
                if geo_ok.any():
                    colors = np.array([palette[roles[r][k]] for r in np.flatnonzero(geo_ok)])
                    self._send(f"map/uav/{vid}", [_tcol(times[geo_ok])],
                               columns=rr.GeoPoints.columns(positions=a[geo_ok, k, 3:5],
                                                            colors=colors))
        tcol = [_tcol(times)]
        for i in range(n_v):
            for j in range(i + 1, n_v):
                d = np.hypot(a[:, i, 0] - a[:, j, 0], a[:, i, 1] - a[:, j, 1])
                ok = np.isfinite(d)
                if ok.any():
                    self._send(f"plots/spacing/{self._ids[i]}-{self._ids[j]}",
                               [_tcol(times[ok])], columns=rr.Scalars.columns(scalars=d[ok]))
        self._send("plots/spacing/k", tcol,
                   columns=rr.Scalars.columns(scalars=np.full(n_t, self._run.spacing_m)))
        self._send("plots/cost/L", tcol, columns=rr.Scalars.columns(
            scalars=np.array([s[2].cost for s in snaps], dtype=float)))
        target = np.array([(s[2].path_east_m, s[2].path_north_m, self._path_z) for s in snaps])
        self._send("world/target", tcol,
                   columns=rr.Points3D.columns(positions=target))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # an all-NaN row stays NaN
            cen = np.nanmean(a[:, :, 0:3], axis=1)
        ok = np.all(np.isfinite(cen), axis=1)
        self._send("world/centroid", [_tcol(times[ok])],
                   columns=rr.Points3D.columns(positions=cen[ok]))

    def close(self, summary: dict[str, Any]) -> None:
        """Flush every buffer, log how the run ended and finish the file; never raises.

        With ``serve`` the gRPC server stays up (for late viewers) until :meth:`stop_serving`
        or the process exits; the ``.rrd`` file gets its footer then.
        """
        if self._closed or self._rec is None:
            self._closed = True
            return
        self._closed = True
        rec = self._rec
        try:
            try:
                if self._last_event_kind != "run":   # the runner did not log the end itself
                    status = (summary or {}).get("status")
                    self._send_row("events", self._last_t,
                                   rr.TextLog(f"run: ended ({status})" if status else
                                              "run: ended", level=rr.TextLogLevel.INFO))
                self._flush_final()
            finally:
                self._rec = None
                rec.flush(timeout_sec=5.0)
                if self.serve:
                    self._served = rec     # dropping it would stop the server
                else:
                    rec.disconnect()       # finishes the .rrd (footer) and closes streams
        except BaseException as exc:       # close must not raise, not even on a second Ctrl-C
            self.close_error = f"{type(exc).__name__}: {exc}"
            warnings.warn(f"RerunSink.close: {self.close_error}", RuntimeWarning, stacklevel=2)

    def stop_serving(self) -> None:
        """Stop the gRPC server and web viewer kept up by :meth:`close` and finish the
        ``.rrd`` file; a no-op when not serving. Never raises."""
        rec, self._served = self._served, None
        if rec is None:
            return
        try:
            rec.disconnect()
        except BaseException as exc:      # a second Ctrl-C while disconnecting
            self.close_error = f"{type(exc).__name__}: {exc}"
            warnings.warn(f"RerunSink.stop_serving: {self.close_error}", RuntimeWarning,
                          stacklevel=2)

    def _require(self) -> rr.RecordingStream:
        if self._rec is None:
            raise ValueError("RerunSink: start() must be called first" if not self._closed
                             else "RerunSink: already closed")
        return self._rec


def view(path: Path | str, *, web: bool = False, host: str = "127.0.0.1") -> int:
    """Open a recording in the Rerun viewer and wait until it is closed.

    Parameters
    ----------
    path : Path or str
        A ``.rrd`` file, or a run folder holding ``recording.rrd``.
    web : bool
        Serve the web viewer instead of opening the native viewer.
    host : str
        The address the web viewer listens on: this machine only by default (Rerun's own
        default is every interface).

    Returns
    -------
    int
        The viewer's exit code.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "recording.rrd"
    if not p.is_file():
        raise ValueError(f"view: no recording at {p}")
    exe = _rerun_executable()
    cmd = [exe] if exe else [sys.executable, "-m", "rerun"]
    if web:
        cmd += ["--web-viewer", "--bind", host]
    return subprocess.call([*cmd, str(p)])
