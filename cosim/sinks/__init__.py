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


#: The per-vehicle columns of a TelemetryLog: VehicleSample's numeric fields, in order.
SAMPLE_FIELDS = VehicleSample._fields[2:]
#: The per-tick columns of a TelemetryLog (pilot_flown and leader stored as numbers).
TICK_FIELDS = ("t", "leader", "pilot_flown", "cost", "path_east_m", "path_north_m")


class TelemetryLog:
    """A run's output ticks at one rate, as arrays: what a sink that sets ``telemetry_log``
    reads instead of taking a Snapshot at every tick (:meth:`Sink.on_log`).

    The runner appends one row per output tick, in one compiled call for JSBSim aircraft
    (:meth:`next_row`, :meth:`commit`): no Python objects per vehicle and tick, which would
    cost the simulation more than their own time (the aircraft then step slower). A row
    holds what the tick's Snapshot holds, the same numbers.

    Parameters
    ----------
    rate_hz : float
    vehicle_ids : sequence of int
        The run's vehicles, 1..N, in the order of the rows.
    capacity : int
        Rows to allocate at first (the log grows as needed, unless it has readers: on_full).
    """

    def __init__(self, rate_hz: float, vehicle_ids, capacity: int = 1024):
        import numpy as np

        self.rate_hz = float(rate_hz)
        self.vehicle_ids = tuple(int(v) for v in vehicle_ids)
        cap = max(1, int(capacity))
        self._ticks = np.empty((cap, len(TICK_FIELDS)))
        self._vehicles = np.empty((cap, len(self.vehicle_ids), len(SAMPLE_FIELDS)))
        self._n = 0
        self._readers: list = []

    def __len__(self) -> int:
        return self._n

    def on_full(self, reader) -> None:
        """Call ``reader(log)`` each time the log is full, then forget its rows (its length
        drops to 0, its capacity stays): a reader that streams the rows away (the run's
        tables, to disk in row groups) keeps the log's memory bounded in the flight's length.
        A log without readers grows as needed. Ending signals wait until the rows are taken
        and forgotten (cosim.interrupts.held), so a row is taken once, whatever interrupts."""
        self._readers.append(reader)

    def next_row(self):
        """Room for the next row: ``(i, ticks, vehicles)``, its index and the arrays to write
        it into, (capacity, len(TICK_FIELDS)) and (capacity, N, len(SAMPLE_FIELDS)); a
        writer (the runner's compiled append) fills row ``i`` of both, then calls
        :meth:`commit`. The arrays are valid until the next call."""
        import numpy as np

        if self._n == self._ticks.shape[0] and self._readers:
            from cosim.interrupts import held

            with held():
                for reader in self._readers:
                    reader(self)
                self._n = 0
        if self._n == self._ticks.shape[0]:
            grow = self._ticks.shape[0]
            self._ticks = np.concatenate([self._ticks, np.empty_like(self._ticks[:grow])])
            self._vehicles = np.concatenate(
                [self._vehicles, np.empty_like(self._vehicles[:grow])])
        return self._n, self._ticks, self._vehicles

    def commit(self) -> None:
        """The row of the last :meth:`next_row` is written: it joins the log."""
        if self._n == self._ticks.shape[0]:
            raise RuntimeError("TelemetryLog.commit: no row reserved (next_row first)")
        self._n += 1

    def append(self, snapshot: Snapshot) -> None:
        """Append ``snapshot`` (its vehicles those of :attr:`vehicle_ids`, in that order)."""
        ids = tuple(v.id for v in snapshot.vehicles)
        if ids != self.vehicle_ids:
            raise ValueError(f"TelemetryLog.append: vehicles {ids}, expected "
                             f"{self.vehicle_ids}")
        i, ticks, vehicles = self.next_row()
        ticks[i] = (snapshot.t, snapshot.leader, snapshot.pilot_flown, snapshot.cost,
                    snapshot.path_east_m, snapshot.path_north_m)
        vehicles[i] = [v[2:] for v in snapshot.vehicles]
        self.commit()

    def ticks(self, name: str):
        """The per-tick column ``name`` of TICK_FIELDS, (len,): a read-only view (the run's
        sinks share the log), of the rows so far."""
        v = self._ticks[:self._n, TICK_FIELDS.index(name)]
        v.flags.writeable = False
        return v

    def vehicles(self, name: str):
        """The per-vehicle column ``name`` of SAMPLE_FIELDS, (len, N): a read-only view, as
        :meth:`ticks`."""
        v = self._vehicles[:self._n, :, SAMPLE_FIELDS.index(name)]
        v.flags.writeable = False
        return v

    def roles(self):
        """Every vehicle's role at every tick, (len, N) array of str."""
        import numpy as np

        leader = self.ticks("leader")[:, None]
        lead_role = np.where(self.ticks("pilot_flown")[:, None] != 0.0, ROLE_PILOT,
                             ROLE_LEADER)
        return np.where(np.array(self.vehicle_ids)[None, :] == leader, lead_role,
                        ROLE_FOLLOWER)

    def snapshot(self, i: int) -> Snapshot:
        """Row ``i`` as the Snapshot it was appended from."""
        if not -self._n <= i < self._n:
            raise IndexError(f"TelemetryLog.snapshot: row {i} of {self._n}")
        i %= self._n   # the arrays hold more rows than the log
        t, leader, flown, cost, pe, pn = self._ticks[i].tolist()
        leader = int(leader)
        lead_role = ROLE_PILOT if flown else ROLE_LEADER
        vehicles = tuple(
            VehicleSample(vid, lead_role if vid == leader else ROLE_FOLLOWER, *vals)
            for vid, vals in zip(self.vehicle_ids, self._vehicles[i].tolist()))
        return Snapshot(t, vehicles, leader, bool(flown), cost, pe, pn)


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

    #: Optional (default False): the sink reads the run's output ticks from a
    #: :class:`TelemetryLog` at ``rate_hz``, handed over once by :meth:`on_log` before the
    #: first tick and filled by the runner as the run goes, instead of taking a Snapshot in
    #: :meth:`on_tick`, which it is then not given. For sinks that use the ticks in blocks
    #: (the run's tables): the runner's log is bounded (cosim.runner.loop.LOG_ROWS), so a
    #: sink that needs every row takes them with :meth:`TelemetryLog.on_full` each time the
    #: log is full, and the rest at :meth:`close`.
    telemetry_log: bool

    def on_tick(self, snapshot: Snapshot) -> None:
        """Called at ``rate_hz`` of simulation time."""

    def on_log(self, log: TelemetryLog) -> None:
        """Called once after :meth:`start` when the sink sets ``telemetry_log``."""

    def on_advice(self, t: float, suggestion: Any) -> None:
        """Called after every advisor update with the advisor's ``Suggestion``."""

    def on_event(self, event: Event) -> None:
        """Called for every logged event, in time order."""

    def on_command(self, t: float, tick: int, record: dict[str, Any]) -> None:
        """Optional: called for every pilot command the runner took from its queue, applied
        or refused, at the simulation time and tick it took effect; ``record`` is
        cosim.pilot.command_to_dict's (what pilot_commands.jsonl holds, so a replay flies it
        again). Stick input arrives here sample by sample, while the events have it as spans."""

    def close(self, summary: dict[str, Any]) -> None:
        """Called once at the end of the run (normal, failed or interrupted); must not raise."""
