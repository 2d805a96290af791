"""The pilot station's messages: page -> station decoded to pilot commands, station -> page
encoded from the run's state. Pure functions, no sockets (tested alone, as the MAVLink
bridge's ``encode``/``decode``).

Page -> station, one JSON object per websocket text message:

``{"type": "select", "vehicle": ID}``
    make ``ID`` the autonomous leader (a click on a UAV, or accepting the suggestion);
``{"type": "take"}`` / ``{"type": "release"}``
    take manual control of the leader / hand it back to autonomous flight;
``{"type": "stick", "x": X, "y": Y}``
    the stick, ``X`` right (east) and ``Y`` up (north), each in [-1, 1]; the page sends it
    steadily while it holds control, as a ground station sends MANUAL_CONTROL;
``{"type": "ping"}``
    nothing (keeps a watching page's link busy).

Station -> page: ``init`` (once: the run, its mission path and areas, the page's rights),
``frame`` (at the display rate: the team, p(t), L(t), the last suggestion, who holds
control, how far behind real time), ``error`` / ``notice`` (a line for the page) and ``end``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

from cosim.pilot import PilotCommand, Release, SelectLeader, TakeManual, stick_velocity
from cosim.sinks import ROLE_FOLLOWER, ROLE_LEADER, ROLE_PILOT, Snapshot

#: The ``source`` of every pilot command from the station (pilot_commands.jsonl, events).
SOURCE = "station"
#: The source of the release after the stick went silent (the page went away).
SOURCE_TIMEOUT = "station-timeout"
#: Port of ``--station`` without one.
DEFAULT_PORT = 8750
#: Host of ``--station PORT``: loopback, so only this machine's users see the station.
DEFAULT_HOST = "127.0.0.1"
#: Longest message a page may send, characters (a stick message is about 40).
MAX_MESSAGE_CHARS = 512
#: Role codes in frames (the page colours them as the paper: red, green, blue).
ROLE_CODES = {ROLE_FOLLOWER: 0, ROLE_LEADER: 1, ROLE_PILOT: 2}
#: Most mission path points sent to a page.
MAX_PATH_POINTS = 2000


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); PORT 0 lets the system pick a free port.

    Raises
    ------
    ValueError
        Not that form, or a port outside 0..65535 (the message names the text).
    """
    s = str(text).strip()
    host, sep, port = s.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    host = host.strip("[]")   # [::1]:8750
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--station {text!r}: expected [HOST:]PORT with PORT 0..65535")
    return host, int(port)


@dataclass(frozen=True)
class PageView:
    """What decoding a page's message needs to know: the team now and the page's rights."""

    vehicle_ids: tuple[int, ...]
    leader: int
    pilot_flown: bool
    authorized: bool          # the page's address carried the run's token
    holds_control: bool       # this page flies the leader
    other_holds: bool         # another page flies the leader
    speed_max_mps: float      # speed at full stick deflection, m/s


@dataclass(frozen=True)
class Decoded:
    """The effects of one page message: commands for the pilot queue, or why none.

    ``error`` is shown on the page that sent the message; ``drop`` names a message that is
    not the station's (malformed, unknown), logged once per kind and otherwise ignored.
    ``take`` / ``release`` say that the page takes or gives up control.
    """

    commands: tuple[PilotCommand, ...] = ()
    error: str = ""
    drop: str = ""
    take: bool = False
    release: bool = False


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def decode(text: Any, view: PageView) -> Decoded:
    """One message from a page -> its effects. Pure: reads ``view``, changes nothing."""
    if not isinstance(text, str) or len(text) > MAX_MESSAGE_CHARS:
        return Decoded(drop="malformed")
    try:
        msg = json.loads(text)
    except ValueError:
        return Decoded(drop="malformed")
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        return Decoded(drop="malformed")
    kind = msg["type"]
    if kind == "ping":
        return Decoded()
    if kind not in ("select", "take", "release", "stick"):
        return Decoded(drop="unknown")
    if not view.authorized:
        return Decoded(error="this page has no control token (open the address the run "
                             "printed): watching only")
    if kind == "select":
        vid = msg.get("vehicle")
        if not isinstance(vid, int) or isinstance(vid, bool):
            return Decoded(drop="malformed")
        if vid not in view.vehicle_ids:
            return Decoded(error=f"no UAV {vid} in this team (UAVs "
                                 f"{', '.join(map(str, view.vehicle_ids))})")
        if view.other_holds:
            return Decoded(error="another page flies the leader: it must release first")
        if vid == view.leader and not view.pilot_flown:
            return Decoded(error=f"UAV {vid} leads already")
        return Decoded(commands=(SelectLeader(vid, source=SOURCE),),
                       release=view.holds_control)
    if kind == "take":
        if view.holds_control:
            return Decoded(error="this page flies the leader already")
        if view.other_holds:
            return Decoded(error="another page flies the leader")
        # A leader flown already (a scripted pilot, a ground station) is taken over as is.
        cmds = () if view.pilot_flown else (TakeManual(source=SOURCE),)
        return Decoded(commands=cmds, take=True)
    if kind == "release":
        if not view.holds_control:
            return Decoded(error="this page does not fly the leader")
        return Decoded(commands=(Release(source=SOURCE),), release=True)
    # stick
    x, y = msg.get("x"), msg.get("y")
    if not (_number(x) and _number(y) and -1.0 <= x <= 1.0 and -1.0 <= y <= 1.0):
        return Decoded(drop="malformed")
    if not view.holds_control:
        return Decoded(error="take manual control first")
    return Decoded(commands=(stick_velocity(float(x), float(y), view.speed_max_mps, SOURCE),))


# ------------------------------------------------------------------------------------------
# Station -> page


def _r(v: float, nd: int) -> float | None:
    """``v`` rounded for the page (JSON has no NaN: None)."""
    return round(v, nd) if math.isfinite(v) else None


def path_points(path: Any, duration_s: float) -> list[list[float]]:
    """The mission path p(t) over the run, sampled for drawing, [[east, north], ...] m."""
    import numpy as np

    n = int(min(MAX_PATH_POINTS, max(2, math.ceil(duration_s) + 1)))
    pts = np.asarray(path.position(np.linspace(0.0, float(duration_s), n)), dtype=float)
    return [[_r(e, 1), _r(nn, 1)] for e, nn in pts.tolist()]


def init_message(run: Any, *, page: int, authorized: bool, rate_hz: float,
                 manual_timeout_s: float, speed_max_mps: float,
                 path: list[list[float]]) -> dict[str, Any]:
    """The first message to a page: the run and the page's rights."""
    return {"type": "init", "run": run.name, "page": page, "control": authorized,
            "ids": list(run.vehicle_ids), "duration": run.duration_s,
            "spacing": run.spacing_m, "rate_hz": rate_hz, "timeout_s": manual_timeout_s,
            "speed_max": speed_max_mps, "path": path,
            "areas": [[[_r(e, 1), _r(n, 1)] for e, n in poly]
                      for poly in run.areas_of_interest]}


def advice_record(t: float, suggestion: Any, vehicle_ids: tuple[int, ...]) -> dict[str, Any]:
    """The advisor's suggestion published at ``t``, as the page shows it."""
    best = getattr(suggestion, "best", None)
    switch_in = getattr(suggestion, "switch_in", None)
    merits = dict(getattr(suggestion, "merits", {}) or {})
    return {"t": t, "leader": getattr(suggestion, "leader", None),
            "best": best if best in vehicle_ids else None,
            "switch_in": _r(switch_in, 2) if _number(switch_in) else None,
            "switch_now": bool(getattr(suggestion, "switch_now", False)),
            "merits": {str(k): _r(float(v), 1) for k, v in merits.items()
                       if k in vehicle_ids and _number(v)}}


def frame_message(snap: Snapshot, advice: dict[str, Any] | None, holder: int | None,
                  behind_s: float) -> dict[str, Any]:
    """One display frame: per vehicle ``[id, east, north, heading, role code]`` (m, rad)."""
    return {"type": "frame", "t": snap.t, "leader": snap.leader, "pf": snap.pilot_flown,
            "cost": _r(snap.cost, 1), "p": [_r(snap.path_east_m, 1), _r(snap.path_north_m, 1)],
            "v": [[v.id, _r(v.east_m, 2), _r(v.north_m, 2), _r(v.heading_rad, 4),
                   ROLE_CODES.get(v.role, 0)] for v in snap.vehicles],
            "advice": advice, "holder": holder, "behind": _r(max(0.0, behind_s), 2)}
