"""Truth backends: what the runner flies, behind one protocol (:class:`Truth`).

* :class:`JsbsimTruth`: JSBSim aircraft (cosim.aircraft) flown by the compiled guidance tick
  (cosim.runner.kernels) from the formation law, stepped at the FDM rate.
* :class:`PlanarTruth`: the paper's planar model itself (cosim.formation.PlanarFleet), stepped
  at the guidance rate.

:func:`make_truth` builds the scenario's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from operator import itemgetter
from typing import TYPE_CHECKING, Protocol

import numpy as np

from cosim.geo import enu_to_geodetic_tangent
from cosim.guidance.fleet import ST_FIELDS
from cosim.runner.kernels import (
    SAMPLE_FIELDS,
    _cost_and_spacing,
    _log_row,
    _planar_columns,
    tick_kernel,
)
from cosim.runner.law import FormationLaw
from cosim.scenario import Scenario
from cosim.sinks import Snapshot, TelemetryLog, VehicleSample

if TYPE_CHECKING:
    from cosim.assemble import Components
    from cosim.guidance import GuidanceConfig

__all__ = ["JsbsimTruth", "PlanarTruth", "Truth", "make_truth"]

_new_tuple = tuple.__new__
#: The C library's hypot (numpy's is; so is numba's math.hypot, which the compiled code uses):
#: the ground speed of a sample is then the telemetry log's, bit for bit.
_hypot = np.hypot
#: The columns of the guidance's state array that the wind estimate reads.
_ST_VE, _ST_VN, _ST_HDG, _ST_TAS = (ST_FIELDS.index(f) for f in (
    "ve_mps", "vn_mps", "heading_rad", "airspeed_mps"))

class Truth(Protocol):
    """What the loop asks of a truth backend, once per guidance tick (in this order)."""

    name: str       # "jsbsim" or "planar"
    lead_s: float   # the formation law sees the team this far ahead, s (lag compensation)

    def positions(self) -> np.ndarray:
        """Planar positions (N, 2) m as of the last tick (a copy)."""

    def wind_estimate(self) -> np.ndarray:
        """The fleet's wind estimate (2,) m/s as of the last tick
        (cosim.formation.wind_estimate): what the advisor's model flies in."""

    def warm(self, law: FormationLaw, leader: int) -> None:
        """Load the compiled kernels of a tick (nothing of the flight changes)."""

    def refresh(self, sample: bool = True) -> None:
        """Read the vehicles for the next :meth:`tick`; ``sample``: outputs follow."""

    def tick(self, t: float, law: FormationLaw, leader: int, pilot_velocity,
             pe: float, pn: float, guiding: bool = True) -> tuple[float, float, float]:
        """Cost (m^2) and mean and max spacing error (m) at ``t`` against the path point
        (pe, pn); then, when ``guiding``, command the vehicles for one guidance period."""

    def step_fdm(self, n: int) -> None:
        """``n`` FDM steps (the guidance period's)."""

    def failures(self) -> list:
        """Failures since the last call."""

    def terminated(self) -> bool:
        """True when a vehicle can fly no more (crash, NaN state)."""

    def log(self, log: TelemetryLog, snapshot: Callable[[], Snapshot], t: float, leader: int,
            pilot_flown: bool, cost: float, pe: float, pn: float) -> None:
        """Append the tick's row to ``log`` (``snapshot()`` builds the tick's Snapshot)."""

    def samples(self, roles: Sequence[str]) -> tuple[VehicleSample, ...]:
        """Every vehicle's sample now, with its role."""


def make_truth(sc: Scenario, comp: Components) -> Truth:
    """The scenario's truth backend, from its assembled components."""
    if sc.fdm == "planar":
        return PlanarTruth(sc, comp.params, comp.path, comp.n_guid / comp.fdm_hz)
    return JsbsimTruth(sc, comp.fdm_hz, comp.params.feed_forward, comp.guidance)


class PlanarTruth:
    """The paper's planar model as truth (cosim.formation.PlanarFleet), stepped at the
    guidance rate; aircraft attitude is not modelled (roll and pitch are 0)."""

    name = "planar"

    def __init__(self, sc: Scenario, params, path, dt_guidance: float):
        from cosim.formation import PlanarFleet

        pos0 = np.array([[a.east_m, a.north_m] for a in sorted(sc.aircraft, key=lambda a: a.id)])
        self._fleet = PlanarFleet(params, path, pos0)
        self._dt = dt_guidance
        self._vel = np.zeros_like(pos0)
        for i, a in enumerate(sorted(sc.aircraft, key=lambda a: a.id)):
            h = math.radians(a.heading_deg)
            self._vel[i] = (a.airspeed_mps * math.sin(h), a.airspeed_mps * math.cos(h))
        self._layers = [a.altitude_m for a in sorted(sc.aircraft, key=lambda a: a.id)]
        self._origin = (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
        self._k = float(sc.formation.k)
        self._next: tuple | None = None   # (leader, pilot velocity) of the next step_fdm

    lead_s = 0.0   # the planar model has no lag to compensate

    def positions(self) -> np.ndarray:
        return np.array(self._fleet.positions, dtype=np.float64).reshape(-1, 2)

    def refresh(self, sample: bool = True) -> None:
        pass   # the planar model's state is always at hand

    def wind_estimate(self) -> np.ndarray:
        return np.zeros(2)   # the planar model flies in no wind

    def warm(self, law: FormationLaw, leader: int) -> None:
        _cost_and_spacing(self.positions(), 0.0, 0.0, self._k)

    def tick(self, t: float, law: FormationLaw, leader: int, pilot_velocity,
             pe: float, pn: float, guiding: bool = True) -> tuple[float, float, float]:
        """As JsbsimTruth.tick: the cost and spacing error at ``t``; when ``guiding``, the
        leader and pilot velocity that :meth:`step_fdm` flies the next guidance period with,
        under the planar model's own formation law (``law`` is not used). The state stays at
        ``t`` until then, so the outputs and the advisor's snapshot of this tick see it."""
        out = _cost_and_spacing(self.positions(), pe, pn, self._k)
        self._next = (leader, pilot_velocity) if guiding else None
        return out

    def step_fdm(self, n: int) -> None:
        """One guidance period of the planar model (whatever ``n``: it steps at the guidance
        rate), as the last :meth:`tick` set it."""
        if self._next is None:
            return
        leader, pilot_velocity = self._next
        self._next = None
        before = self.positions()
        self._fleet.step(self._dt, leader, pilot_velocity=pilot_velocity)
        self._vel = (self.positions() - before) / self._dt

    def failures(self) -> list:
        return []

    def terminated(self) -> bool:
        return False

    def log(self, log, snapshot: Callable[[], Snapshot], t: float, leader: int,
            pilot_flown: bool, cost: float, pe: float, pn: float) -> None:
        """Append the tick's Snapshot, ``snapshot()``, to ``log`` (cosim.sinks.TelemetryLog)."""
        log.append(snapshot())

    def samples(self, roles: Sequence[str]) -> tuple[VehicleSample, ...]:
        pos = self.positions()
        out = []
        for i in range(pos.shape[0]):
            ve, vn = float(self._vel[i, 0]), float(self._vel[i, 1])
            lat, lon, alt = enu_to_geodetic_tangent(pos[i, 0], pos[i, 1], self._layers[i],
                                                    self._origin)
            speed = math.hypot(ve, vn)
            out.append(VehicleSample(
                id=i + 1, role=roles[i], east_m=float(pos[i, 0]), north_m=float(pos[i, 1]),
                up_m=self._layers[i], lat_deg=lat, lon_deg=lon, alt_m=alt, ve_mps=ve,
                vn_mps=vn, vu_mps=0.0, roll_rad=0.0, pitch_rad=0.0,
                heading_rad=math.atan2(ve, vn) % (2 * math.pi), airspeed_mps=speed,
                groundspeed_mps=speed, cmd_heading_rad=math.nan, cmd_airspeed_mps=math.nan,
                cmd_altitude_m=math.nan))
        return tuple(out)


class JsbsimTruth:
    """JSBSim aircraft (cosim.aircraft.UAV) flown by cosim.guidance from the formation law."""

    name = "jsbsim"

    def __init__(self, sc: Scenario, fdm_hz: float, feed_forward: float,
                 guidance: Sequence[GuidanceConfig]):
        from cosim.aircraft import (
            FLEET_FIELDS,
            MOTION_FIELDS,
            UAV,
            AirStart,
            Atmosphere,
            GeoOrigin,
            UAVFleet,
        )
        from cosim.guidance import DEFAULT_LEAD_S, Guidance

        origin = GeoOrigin(sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
        w = sc.wind
        self._uavs = []
        self._guidance = []
        #: Share c of the leader's ground velocity added to every follower's command.
        self.feed_forward_gain = float(feed_forward)
        self._layers = []
        self._cmd = []
        for a, g in zip(sorted(sc.aircraft, key=lambda a: a.id), guidance, strict=True):
            atmosphere = Atmosphere(
                wind_east_mps=w.east_mps, wind_north_mps=w.north_mps,
                turbulence=w.turbulence,
                seed=int(sc.seed + (a.id if w.per_vehicle else 0)) % 2**32)
            start = AirStart(east_m=a.east_m, north_m=a.north_m, alt_m=a.altitude_m,
                             heading_rad=math.radians(a.heading_deg),
                             airspeed_mps=a.airspeed_mps)
            try:
                self._uavs.append(UAV(a.id, a.model, origin=origin, start=start,
                                      fdm_rate_hz=fdm_hz, atmosphere=atmosphere))
            except ValueError as exc:  # name the scenario keys, not the library's arguments
                raise ValueError(f"aircraft.{a.id - 1} (with rates.fdm_hz = {fdm_hz:g}, "
                                 f"[wind]): {exc}") from None
            self._guidance.append(Guidance(g))
            self._layers.append(a.altitude_m)
            self._cmd.append((math.radians(a.heading_deg), a.airspeed_mps, a.altitude_m))
        #: The slowest aircraft's top airspeed, m/s (its guidance's v_max).
        self.v_max = min(g.config.v_max for g in self._guidance)
        #: Lag compensation: the law sees the team this far ahead, s (cosim.guidance).
        self.lead_s = DEFAULT_LEAD_S
        self._k = float(sc.formation.k)
        # The compiled guidance tick (_guide_fleet) works on arrays: the guidance
        # parameters, the layers, and the guidance state of every vehicle (held heading,
        # NaN while none, and latched turn sign), as cosim.guidance.Guidance keeps them.
        self._cfg = np.array([g.config.row() for g in self._guidance])
        self._layers_a = np.array(self._layers, dtype=np.float64)
        self._held = np.full(len(self._uavs), np.nan)
        self._turn = np.zeros(len(self._uavs))
        self._info = np.empty((len(self._uavs), 3))   # the guidance's flags (not used)
        self._sp = np.array(self._cmd, dtype=np.float64)   # setpoints before the first tick
        self._fleet = UAVFleet(self._uavs)
        # samples() converts only the motion columns of the fleet's rows to Python floats
        m0 = FLEET_FIELDS.index(MOTION_FIELDS[0])
        self._motion = slice(m0, m0 + len(MOTION_FIELDS))
        self._sample_cols = itemgetter(*(MOTION_FIELDS.index(f) for f in SAMPLE_FIELDS))
        self._log_cols = np.array([FLEET_FIELDS.index(f) for f in SAMPLE_FIELDS])
        self._ve_at, self._vn_at = FLEET_FIELDS.index("ve_mps"), FLEET_FIELDS.index("vn_mps")
        self._st = np.empty((len(self._uavs), len(ST_FIELDS)))
        self._lp = np.empty(2 * len(self._uavs))
        self.refresh()
        _planar_columns(self._full, self.lead_s, self._st, self._lp)   # positions() at 0

    def positions(self) -> np.ndarray:
        """Planar positions (N, 2) m as of the last :meth:`tick` (a copy)."""
        return self._st[:, :2].copy()

    def wind_estimate(self) -> np.ndarray:
        """The fleet's wind estimate (2,) m/s as of the last :meth:`tick`: the mean over the
        vehicles of ground velocity - air velocity along the heading."""
        from cosim.formation import wind_estimate

        st = self._st
        return wind_estimate(st[:, _ST_VE], st[:, _ST_VN], st[:, _ST_HDG], st[:, _ST_TAS])

    def law_positions(self) -> np.ndarray:
        """Where the last :meth:`tick` evaluated the formation law, (2N,) m: the positions
        ``lead_s`` ahead (cosim.guidance.lead_positions, flattened); the truth's own buffer,
        overwritten by the next tick."""
        return self._lp

    def tick(self, t: float, law: FormationLaw, leader: int, pilot_velocity,
             pe: float, pn: float, guiding: bool = True) -> tuple[float, float, float]:
        """The guidance tick at ``t`` on the last :meth:`refresh`, in one compiled call
        (_guidance_tick): the planar positions; the cost L against the path point (pe, pn)
        and the spacing error against k; when ``guiding``, the formation ``law`` at the
        positions ``lead_s`` ahead (time ``t + lead_s``, ``leader`` 1..N, pilot-flown at
        ``pilot_velocity`` when given), an autonomous leader's speed governor
        (cosim.guidance.wait_for_followers), the followers' feed-forward
        (``feed_forward_gain`` times the leader's ground velocity), each vehicle's guidance
        (cosim.guidance.Guidance, the leader's heading as the hint: a follower near its
        equilibrium gets a tiny, directionless command and then holds it rather than its
        own last heading) and its autopilot setpoints. Returns (cost m^2, mean and max
        spacing error m), as _cost_and_spacing."""
        lead = leader - 1
        mode = law.mode(leader, pilot_velocity) if guiding else 0
        ok, cost, nn_mean, nn_max = tick_kernel(law.rhs)(
            self._full, self.lead_s, self._st, self._lp, pe, pn, self._k, guiding, mode,
            t + self.lead_s, law.data, law.out, lead, pilot_velocity is None,
            self.feed_forward_gain, self._cfg, self._layers_a, self._held, self._turn,
            self._sp, self._info)
        if not ok:  # a non-finite command: the Python guidance says which, and raises
            vel = law.out.reshape(-1, 2)
            hint = float(self._st[lead, 4])
            for i, g in enumerate(self._guidance):
                g.command(vel[i], self._states[i], self._layers[i], heading_hint_rad=hint)
            raise RuntimeError("compiled guidance refused a command that Guidance accepts")
        if guiding:
            self._cmd = cmd = self._sp.tolist()   # per vehicle: heading, airspeed, altitude
            for uav, sp in zip(self._uavs, cmd):
                uav.set_setpoints(sp[0], sp[2], sp[1])
        return cost, nn_mean, nn_max

    def warm(self, law: FormationLaw, leader: int) -> None:
        """Load the guidance tick's and the telemetry log's compiled kernels (calls on copies
        of the truth's and the law's state: nothing of the flight changes), so the run's
        first tick does not."""
        tick_kernel(law.rhs)(
            self._full.copy(), self.lead_s, self._st.copy(), self._lp.copy(), 0.0, 0.0,
            self._k, True, leader - 1, 0.0, law.data.copy(), law.out.copy(), leader - 1, True,
            self.feed_forward_gain, self._cfg, self._layers_a, self._held.copy(),
            self._turn.copy(), self._sp.copy(), self._info.copy())
        row, ticks, vehicles = TelemetryLog(1.0, range(1, len(self._uavs) + 1),
                                            capacity=1).next_row()
        _log_row(self._full, self._log_cols, self._ve_at, self._vn_at, self._sp, ticks,
                 vehicles, row, 0.0, leader, False, 0.0, 0.0, 0.0)

    def step_fdm(self, n: int) -> None:
        # Vehicle by vehicle, n steps each: between two guidance ticks the aircraft do not
        # interact (their setpoints are held, each JSBSim instance has its own atmosphere and
        # random generator), so the order leaves every result the same, bit for bit (tested),
        # and each instance's working set stays in the caches for its n steps (quicker than
        # one step of each in turn: tools/bench_runner.py compares).
        for u in self._uavs:
            step = u.step
            for _ in range(n):
                step()

    def refresh(self, sample: bool = True) -> None:
        """Read every aircraft (cosim.aircraft.UAVFleet: one compiled conversion) for the
        next :meth:`tick`: its motion when this tick's outputs take samples (``sample``),
        else only its track (7 of the 20 properties of a full state: what guidance uses).
        :meth:`samples` and the full AircraftState records (:attr:`_states`) read what they
        need on top, at the same instant."""
        self._full = self._fleet.read("motion" if sample else "track")
        self._states_cache = None

    def _read_motion(self) -> None:
        # the motion columns too when refresh() read only the track: the same instant,
        # nothing has stepped since
        if self._fleet.part == "track":
            self._fleet.read("motion")

    @property
    def _states(self) -> list:
        if self._states_cache is None:
            self._fleet.read()   # the same instant: nothing has stepped since refresh()
            self._states_cache = [self._fleet.state(i) for i in range(len(self._uavs))]
        return self._states_cache

    def terminated(self) -> bool:
        for u in self._uavs:
            if u.terminated is not None:
                return True
        return False

    def failures(self) -> list:
        # UAV.failures() returns only the failures since its previous call
        out = []
        for u in self._uavs:
            out.extend(u.failures())
        return out

    def log(self, log, snapshot: Callable[[], Snapshot], t: float, leader: int,
            pilot_flown: bool, cost: float, pe: float, pn: float) -> None:
        """Append the tick's Snapshot to ``log`` (cosim.sinks.TelemetryLog) without building
        it (``snapshot`` is not called): one compiled call, _log_row."""
        self._read_motion()
        row, ticks, vehicles = log.next_row()
        _log_row(self._full, self._log_cols, self._ve_at, self._vn_at, self._sp, ticks,
                 vehicles, row, t, leader, pilot_flown, cost, pe, pn)
        log.commit()

    def samples(self, roles: Sequence[str]) -> tuple[VehicleSample, ...]:
        # Straight from the last read's rows (no AircraftState in between): VehicleSample's
        # fields up to airspeed are the row's SAMPLE_FIELDS, then the ground speed as
        # UAVFleet.state computes it, then the setpoints.
        self._read_motion()
        out = []
        pick = self._sample_cols
        for i, row in enumerate(self._full[:, self._motion].tolist()):
            s = pick(row)
            gs = float(_hypot(s[6], s[7]))
            out.append(_new_tuple(VehicleSample, (i + 1, roles[i], *s, gs, *self._cmd[i])))
        return tuple(out)
