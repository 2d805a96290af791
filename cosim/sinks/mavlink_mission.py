"""The mission protocol of the MAVLink bridge: the scenario's mission, as ground stations draw it.

Every vehicle serves, for download only (https://mavlink.io/en/services/mission.html):

* the mission (``MAV_MISSION_TYPE_MISSION``): item 0 is home (the run's geodetic origin, as
  ArduPilot sends it and as QGroundControl and MAVProxy expect from an ArduPilot autopilot:
  they take item 0 for home), then one ``MAV_CMD_NAV_WAYPOINT`` per waypoint of p(t) at the
  vehicle's altitude layer; a looping path repeats its first waypoint (so maps close the
  polygon) and ends with ``MAV_CMD_DO_JUMP`` back to its second, repeated forever;
* the fence (``MAV_MISSION_TYPE_FENCE``): the areas of interest as inclusion polygons
  (``MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION``, param1 = the polygon's vertex count);
* rally points (``MAV_MISSION_TYPE_RALLY``): none.

Waypoints are in ``MAV_FRAME_GLOBAL_RELATIVE_ALT`` (3): altitude above home, which is how the
aircraft fly their layers. Not the ``..._INT`` frames: the integer coordinates are implied by
MISSION_ITEM_INT, common.xml deprecates those frames, and QGroundControl takes an altitude as
relative only in frame 3 (``MissionItem::relativeAltitude``).

Uploads are refused (``MAV_MISSION_DENIED``): the mission is the scenario's. Clearing or
"uploading" an empty list of a type that is empty anyway is accepted, since nothing changes.

Pure, and free of pymavlink (which only :mod:`cosim.sinks.mavlink` imports): the lists are
built once from the run (:func:`build_missions`), and :func:`mission_reply` answers one
request with a :class:`MissionReply` record that the bridge turns into a message.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = [
    "MissionItem",
    "MissionReply",
    "Missions",
    "build_missions",
    "enu_to_latlon",
    "location_ints",
    "mission_reply",
]

# MAVLink numbers (common.xml); tests/mavlink check them against pymavlink's dialect.
MISSION_TYPE_MISSION = 0
MISSION_TYPE_FENCE = 1
MISSION_TYPE_RALLY = 2
MISSION_TYPE_ALL = 255
FRAME_GLOBAL = 0
FRAME_MISSION = 2
FRAME_GLOBAL_RELATIVE_ALT = 3
CMD_NAV_WAYPOINT = 16
CMD_DO_JUMP = 177
CMD_FENCE_POLYGON_VERTEX_INCLUSION = 5001
RESULT_ACCEPTED = 0
RESULT_UNSUPPORTED = 3
RESULT_INVALID_SEQUENCE = 13
RESULT_DENIED = 14

MISSION_TYPES = (MISSION_TYPE_MISSION, MISSION_TYPE_FENCE, MISSION_TYPE_RALLY)
UINT16_MAX = 65535

#: What :func:`mission_reply` answers, by request.
REQUESTS = frozenset({"request_list", "request_int", "request", "count", "clear_all", "item",
                      "write_partial_list", "ack"})


def enu_to_latlon(origin: tuple[float, float, float], east_m: float, north_m: float
                  ) -> tuple[float, float]:
    """WGS84 latitude and longitude (deg) of a local ENU point at the origin's height.

    The one place this module converts coordinates, with the project's exact WGS84 geodesy
    (:meth:`cosim.geo.GeoOrigin.enu_to_geodetic`).

    Parameters
    ----------
    origin : (lat_deg, lon_deg, alt_m)
        The run's geodetic origin of the ENU frame.
    east_m, north_m : float
        The point, m.
    """
    from cosim.geo import GeoOrigin

    lat, lon, _ = GeoOrigin(*origin).enu_to_geodetic(east_m, north_m, 0.0)
    return lat, lon


@dataclass(frozen=True)
class MissionItem:
    """One item as MISSION_ITEM(_INT) carries it (``seq`` is its index in its list).

    ``x``, ``y`` are latitude and longitude in degrees for the global frames, plain
    parameters 5 and 6 for ``FRAME_MISSION``; ``z`` is the altitude in m (above home in
    ``FRAME_GLOBAL_RELATIVE_ALT``, above mean sea level in ``FRAME_GLOBAL``) or parameter 7.
    """

    frame: int
    command: int
    x: float
    y: float
    z: float
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0


@dataclass(frozen=True)
class Missions:
    """The lists one vehicle serves, by mission type."""

    mission: tuple[MissionItem, ...] = ()
    fence: tuple[MissionItem, ...] = ()
    rally: tuple[MissionItem, ...] = ()

    def of_type(self, mission_type: int) -> tuple[MissionItem, ...] | None:
        """The list of ``mission_type`` (MAV_MISSION_TYPE), None for any other number."""
        return {MISSION_TYPE_MISSION: self.mission, MISSION_TYPE_FENCE: self.fence,
                MISSION_TYPE_RALLY: self.rally}.get(mission_type)


@dataclass(frozen=True)
class MissionReply:
    """What a vehicle answers: ``kind`` "count" (``count``), "item" or "item_int" (``seq``,
    ``item``), or "ack" (``result``, a MAV_MISSION_RESULT); always for ``mission_type``."""

    kind: str
    mission_type: int
    count: int = 0
    seq: int = 0
    item: MissionItem | None = None
    result: int = RESULT_ACCEPTED


def build_missions(run: Any) -> dict[int, Missions]:
    """Every vehicle's lists for a run.

    Parameters
    ----------
    run : cosim.sinks.RunInfo
        Uses its origin, ``path`` (a :class:`cosim.mission.MissionPath`: ``waypoints`` (M, 2)
        ENU m and ``loop``; None serves an empty mission), ``areas_of_interest`` (ENU polygons,
        m), ``vehicle_ids`` and ``altitude_layers_m`` (m above the origin).

    Raises
    ------
    ValueError
        When a list would not fit MAVLink's 16-bit item count.
    """
    origin = (float(run.origin_lat_deg), float(run.origin_lon_deg), float(run.origin_alt_m))
    path = run.path
    route: list[tuple[float, float]] = []
    loop = False
    if path is not None:
        route = [enu_to_latlon(origin, float(e), float(n)) for e, n in path.waypoints]
        loop = bool(getattr(path, "loop", False)) and len(route) >= 2
    fence: list[MissionItem] = []
    for poly in run.areas_of_interest:
        n = len(poly)
        for e, nn in poly:
            lat, lon = enu_to_latlon(origin, float(e), float(nn))
            fence.append(MissionItem(FRAME_GLOBAL, CMD_FENCE_POLYGON_VERTEX_INCLUSION, lat, lon,
                                     0.0, param1=float(n)))
    home = MissionItem(FRAME_GLOBAL, CMD_NAV_WAYPOINT, origin[0], origin[1], origin[2])
    out: dict[int, Missions] = {}
    for vid in run.vehicle_ids:
        if not route:
            items: tuple[MissionItem, ...] = ()
        else:
            alt = float(run.altitude_layers_m.get(vid, 0.0))
            wps = [MissionItem(FRAME_GLOBAL_RELATIVE_ALT, CMD_NAV_WAYPOINT, lat, lon, alt)
                   for lat, lon in route]
            if loop:
                # Back over the first waypoint, then on to the second (item 2) for ever
                # (DO_JUMP: param1 = item, param2 = repeats, -1 = unlimited).
                wps.append(wps[0])
                wps.append(MissionItem(FRAME_MISSION, CMD_DO_JUMP, 0.0, 0.0, 0.0,
                                       param1=2.0, param2=-1.0))
            items = (home, *wps)
        out[vid] = Missions(mission=items, fence=tuple(fence))
    for kind, n in (("mission", max((len(m.mission) for m in out.values()), default=0)),
                    ("fence", len(fence))):
        if n > UINT16_MAX:
            raise ValueError(f"MAVLink bridge: the {kind} has {n} items, more than MAVLink's "
                             f"{UINT16_MAX}")
    return out


def mission_reply(request: str, missions: Missions, mission_type: int, seq: int = 0,
                  count: int = 0) -> MissionReply | None:
    """A vehicle's answer to one mission-protocol message. Pure.

    Parameters
    ----------
    request : str
        Which message: "request_list" (MISSION_REQUEST_LIST), "request_int"
        (MISSION_REQUEST_INT), "request" (MISSION_REQUEST, the float form), "count"
        (MISSION_COUNT: an upload begins), "clear_all" (MISSION_CLEAR_ALL), "item"
        (MISSION_ITEM or MISSION_ITEM_INT sent to us), "write_partial_list"
        (MISSION_WRITE_PARTIAL_LIST) or "ack" (MISSION_ACK: the ground station is done).
    missions : Missions
        What this vehicle serves.
    mission_type : int
        The message's MAV_MISSION_TYPE.
    seq, count : int
        The requested item (request, request_int) and the announced count (count).

    Returns
    -------
    MissionReply or None
        None when nothing is to be answered (a MISSION_ACK).

    Raises
    ------
    ValueError
        For a request name not in :data:`REQUESTS`.
    """
    if request not in REQUESTS:
        raise ValueError(f"mission_reply: unknown request {request!r}")
    if request == "ack":
        return None
    if request == "clear_all" and mission_type == MISSION_TYPE_ALL:
        empty = all(not missions.of_type(m) for m in MISSION_TYPES)
        return MissionReply("ack", mission_type,
                            result=RESULT_ACCEPTED if empty else RESULT_DENIED)
    items = missions.of_type(mission_type)
    if items is None:
        return MissionReply("ack", mission_type, result=RESULT_UNSUPPORTED)
    if request == "request_list":
        return MissionReply("count", mission_type, count=len(items))
    if request in ("request_int", "request"):
        if not 0 <= seq < len(items):
            return MissionReply("ack", mission_type, result=RESULT_INVALID_SEQUENCE)
        return MissionReply("item_int" if request == "request_int" else "item", mission_type,
                            seq=seq, item=items[seq])
    # Writes: only one that changes nothing is accepted.
    unchanged = not items and (request == "clear_all" or (request == "count" and count == 0))
    return MissionReply("ack", mission_type,
                        result=RESULT_ACCEPTED if unchanged else RESULT_DENIED)


def location_ints(item: MissionItem) -> tuple[int, int]:
    """MISSION_ITEM_INT's ``x``, ``y``: degE7 for a global frame, else the parameters as
    integers (MAV_FRAME_MISSION)."""
    if item.frame == FRAME_MISSION:
        return int(item.x), int(item.y)
    return (int(min(900000000, max(-900000000, round(item.x * 1e7)))),
            int(min(1800000000, max(-1800000000, round(item.y * 1e7)))))
