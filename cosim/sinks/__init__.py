"""Sinks: optional consumers of a run (tables, Rerun recording, MAVLink bridge).

The runner calls every sink on its own clock; sinks only read. A sink declares ``rate_hz`` (it
must divide the FDM rate; the runner checks) and implements the :class:`Sink` protocol. A sink
that also produces pilot commands (the MAVLink bridge) is handed the runner's
:class:`cosim.pilot.PilotQueue` in :meth:`Sink.start`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

ROLE_LEADER = "leader"      # autonomous leader, paper colour red
ROLE_PILOT = "pilot"        # leader flown by the pilot, blue
ROLE_FOLLOWER = "follower"  # green; the suggested leader is marked black on top of its role


class VehicleSample(NamedTuple):
    """One vehicle at one instant, SI units, local ENU about the scenario's geodetic origin.

    An immutable record; a NamedTuple rather than a frozen dataclass (as
    cosim.aircraft.AircraftState) because the runner builds one per vehicle at every output
    tick, where the frozen dataclass's constructor took about 6 us each (measured).
    """

    id: int                 # 1..N
    role: str               # ROLE_LEADER, ROLE_PILOT or ROLE_FOLLOWER
    east_m: float
    north_m: float
    up_m: float
    lat_deg: float
    lon_deg: float
    alt_m: float            # above mean sea level
    ve_mps: float
    vn_mps: float
    vu_mps: float
    roll_rad: float
    pitch_rad: float
    heading_rad: float      # true heading, clockwise from north
    airspeed_mps: float
    groundspeed_mps: float
    cmd_heading_rad: float  # guidance setpoints (NaN where not applicable)
    cmd_airspeed_mps: float
    cmd_altitude_m: float


class Snapshot(NamedTuple):
    """The whole team at simulation time ``t`` (seconds since scenario start); a NamedTuple
    for the reason VehicleSample is one."""

    t: float
    vehicles: tuple[VehicleSample, ...]
    leader: int                  # vehicle id of the current leader
    pilot_flown: bool            # True while the pilot flies the leader
    cost: float                  # L(t) = 1/2 ||C x - p(t)||^2, m^2
    path_east_m: float           # p(t)
    path_north_m: float


@dataclass(frozen=True)
class Event:
    """Something that happened, for logs: pilot actions, suggestions, leader changes, failures."""

    t: float
    kind: str                    # "pilot", "suggestion", "switch_now", "leader_change",
                                 # "failure", "warning", "run"
    message: str
    vehicle: int | None = None
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RunInfo:
    """What a sink may know about the run before the first tick."""

    name: str                          # scenario name
    out_dir: Path | None               # the run folder (None when nothing is written)
    vehicle_ids: tuple[int, ...]       # 1..N
    origin_lat_deg: float              # geodetic origin of the local ENU frame
    origin_lon_deg: float
    origin_alt_m: float                # MSL altitude of ENU up = 0
    path: Any                          # cosim.mission.MissionPath: position(t), velocity(t)
    spacing_m: float                   # formation spacing k
    duration_s: float
    fdm: str                           # "jsbsim" or "planar"
    realtime: bool
    altitude_layers_m: dict[int, float] = field(default_factory=dict)  # vehicle id -> ENU up
    areas_of_interest: tuple[tuple[tuple[float, float], ...], ...] = ()  # ENU polygons (m)
    scenario: Any = None               # the resolved cosim.scenario.Scenario


class Sink(Protocol):
    """What the runner calls. All methods are called from the simulation thread.

    A sink may also subclass this class: the methods it does not override then do nothing.
    """

    rate_hz: float
    #: Optional (default False): the sink reads ``Suggestion.predictions`` in
    #: :meth:`on_advice`. The advisor computes and ships the predicted trajectories only when
    #: some sink of the run sets this; the others get suggestions with empty predictions.
    uses_predictions: bool

    def start(self, run: RunInfo, pilot_queue: Any) -> None:
        """Called once before the first tick; ``pilot_queue`` is the runner's PilotQueue."""

    def on_tick(self, snapshot: Snapshot) -> None:
        """Called at ``rate_hz`` of simulation time."""

    def on_advice(self, t: float, suggestion: Any) -> None:
        """Called after every advisor update with the advisor's ``Suggestion``."""

    def on_event(self, event: Event) -> None:
        """Called for every logged event, in time order."""

    def close(self, summary: dict[str, Any]) -> None:
        """Called once at the end of the run (normal, failed or interrupted); must not raise."""
