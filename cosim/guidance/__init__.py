"""Guidance: a holonomic planar velocity command -> heading, airspeed and altitude setpoints.

The formation law (paper §IV) and the pilot command planar velocities as if the vehicles
were holonomic points. A fixed-wing aircraft cannot hover, stop or turn on the spot, so
guidance maps a commanded ground velocity ``v = (ve, vn)`` to what the autopilot can fly:

* **Heading** = direction of the air-relative velocity ``v - w`` (``w`` the wind; the wind
  triangle, so that the *ground* track follows ``v``). In calm air that is the direction
  of ``v`` itself.
* **Airspeed** = ``|v - w|`` clamped to ``[v_min, v_max]``. A command **below V_min**
  (including zero: "stop here") is flown at V_min in the commanded direction; the vehicle
  overshoots and the formation law pulls it back, i.e. it loiters about the point instead
  of stalling. Above V_max the speed is capped.
* **Small commands**: when ``|v - w| < v_small`` the direction is meaningless (formation
  followers near equilibrium produce tiny, noisy vectors), so the heading is *held*: the
  last heading commanded from a well-defined vector, or the ``heading_hint_rad`` passed in
  (e.g. the leader's or the path's heading), or at first the aircraft's own heading. The
  speed is then V_min. Between ``v_small`` and ``2 v_small`` the held and the commanded
  headings are blended, so the setpoint does not jump when a command grows out of the
  noise.
* **Commands behind the aircraft** (heading error beyond ``behind_rad``, default 90 deg):
  the aircraft turns back at V_min (tightest turn radius ``V_min^2 / (g tan(bank limit))``);
  the turn rate is bounded by the autopilot's bank limit. The setpoint handed to the
  autopilot leads the current heading by at most ``max_lead_rad`` in the turn direction,
  and the turn direction is latched while the error stays beyond ``latch_rad`` (150 deg),
  so a command almost exactly behind does not flip the turn left-right-left.
* **Altitude** = the vehicle's own layer, passed in by the caller (vehicles fly separated
  altitude layers; the planar model ignores altitude).

One :class:`Guidance` per vehicle: it holds that vehicle's held heading and latched turn.
The implementation is compiled, for all vehicles in one call (cosim.guidance.fleet.guide_fleet,
the runner's form); :class:`Guidance` and :func:`wait_for_followers` are views of it for one
vehicle. Importing this module stays cheap: the compiled part loads on first use.

Lag compensation
----------------
An aircraft realises a commanded velocity with a lag (bank in, heading turns: about 1 s
for the aerosonde). The formation law's follower modes are fast (eigenvalues down to
-3.9 1/s for k = 60 m, k_c = 0.03), and fed with *current* positions the loop through the
aircraft oscillates: followers swap sides. Evaluating the law at positions predicted
``DEFAULT_LEAD_S`` ahead along each ground velocity (:func:`lead_positions`) restores the
planar equilibrium (tests/aircraft/test_aircraft_formation.py measures both): evaluate it
at time ``t + DEFAULT_LEAD_S`` and pass the leader's heading as ``heading_hint_rad``.

Followers that cannot catch up
------------------------------
A holonomic follower catches any leader; a fixed-wing one flies at most V_max.
:func:`wait_for_followers` slows the autonomous leader while followers lag behind it, so a
leader chasing its path point at V_max (after a pilot release) does not leave them behind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

__all__ = ["DEFAULT_LEAD_S", "Guidance", "GuidanceConfig", "Setpoints", "lead_positions",
           "wait_for_followers"]

#: Default prediction horizon of :func:`lead_positions`, s (see there).
DEFAULT_LEAD_S = 0.8

#: Defaults of :func:`wait_for_followers`: speed given up per metre of lag, 1/s, and the lag
#: that counts, in units of k (the runner's compiled guidance tick uses the same).
WAIT_GAIN = 0.1
WAIT_SLACK = 1.5


#: Setpoints.limited as a number in the compiled guidance's ``info``.
_LIMITED = ("", "v_min", "v_max")


def lead_positions(states, lead_s: float = DEFAULT_LEAD_S):
    """Planar positions predicted ``lead_s`` ahead along each vehicle's ground velocity.

    Parameters
    ----------
    states : sequence of AircraftState
        The N vehicles' states.
    lead_s : float
        Prediction horizon, s (>= 0; 0 gives the current positions).

    Returns
    -------
    ndarray, shape (N, 2)
        (east, north) in m; feed it to the formation law instead of the positions.
    """
    import numpy as np

    lead_s = _num("lead_positions", "lead_s", lead_s)
    if lead_s < 0.0:
        raise ValueError(f"lead_positions: lead_s={lead_s} must be >= 0")
    return np.array([[s.east_m + lead_s * s.ve_mps, s.north_m + lead_s * s.vn_mps]
                     for s in states], dtype=float).reshape(-1, 2)


def wait_for_followers(velocity_en, positions, leader: int, k: float, v_min: float,
                       v_max: float, gain: float = WAIT_GAIN, slack: float = WAIT_SLACK):
    """The autonomous leader's velocity command, slowed while followers lag behind.

    A holonomic follower catches up with any leader; a fixed-wing follower flies at most
    V_max. A leader that chases its path point at V_max (after a pilot release, or after it
    was designated from behind) would leave the followers behind for good, so its speed is
    capped at ``v_max - gain * lag``, never below ``v_min``, where ``lag`` is how far the
    last follower is behind the leader, measured along the command's direction, beyond
    ``slack * k`` (the followers trail by about 1 k at the law's moving equilibrium).
    Followers ahead of the leader (it was designated from behind) do not slow it, so it
    can move to the front. The direction is kept.

    Parameters
    ----------
    velocity_en : (2,) float
        The formation law's leader command (east, north), m/s.
    positions : (N, 2) float
        Planar positions, m; row i = vehicle i + 1.
    leader : int
        Leader id, 1..N.
    k : float
        Formation spacing, m.
    v_min, v_max : float
        The followers' airspeed band, m/s.
    gain : float
        Speed given up per metre of lag, 1/s.
    slack : float
        Lag counts beyond ``slack * k``.

    Returns
    -------
    (2,) tuple of float
        The command, m/s (unchanged when its speed is below the cap).
    """
    import numpy as np

    from cosim.guidance.fleet import ST_FIELDS, _wait_single

    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    st = np.zeros((pos.shape[0], len(ST_FIELDS)))
    st[:, ST_FIELDS.index("east_m")] = pos[:, 0]
    st[:, ST_FIELDS.index("north_m")] = pos[:, 1]
    vel = np.zeros((pos.shape[0], 2))
    vel[leader - 1] = (float(velocity_en[0]), float(velocity_en[1]))
    _wait_single(vel, st, leader - 1, float(v_min), float(v_max), float(k), float(gain),
                 float(slack))
    return float(vel[leader - 1, 0]), float(vel[leader - 1, 1])


def _num(where: str, name: str, v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        f = math.nan
    if f - f != 0.0 or isinstance(v, bool):   # NaN, inf, or not a number
        raise ValueError(f"{where}: {name} must be a finite number, got {v!r}")
    return f



@dataclass(frozen=True)
class GuidanceConfig:
    """Guidance parameters. ``None`` speeds come from the model's measured envelope.

    Parameters
    ----------
    model : str
        Aircraft model whose envelope (``cosim.aircraft.model_envelope``) fills the
        ``None`` fields.
    v_min, v_max : float or None
        Commanded airspeed band, m/s.
    v_small : float
        Air-relative command magnitude below which the direction is undefined and the
        heading is held, m/s.
    behind_rad : float
        Heading error beyond which a command counts as "behind": fly it at V_min, rad.
    latch_rad : float
        Heading error beyond which the turn direction is kept, rad.
    max_lead_rad : float
        Largest heading-setpoint lead over the current heading in a turn, rad.
    slow_down_speed : float
        A command behind the aircraft slower than this, m/s, is flown as a small one (held
        heading, V_min) instead of a turn back: a formation follower a little ahead of its
        slot gets a small backward command, and slowing down lets the slot catch up, where a
        turn back flies a loop and loses hundreds of metres. The held heading is the
        ``heading_hint_rad`` (the leader's heading), so when the leader itself has turned
        round the follower turns round too. 0 (the default) turns back on every behind
        command.
    wind_compensation : bool
        Fly the wind triangle (heading of ``v - w``, airspeed ``|v - w|``). The wind is
        the ``wind_en`` argument of :meth:`Guidance.command` or, if that is None, the
        state's ground velocity minus its air velocity along the heading.
    """

    model: str = "aerosonde"
    v_min: float | None = None
    v_max: float | None = None
    v_small: float = 1.0
    behind_rad: float = math.pi / 2
    latch_rad: float = math.radians(150.0)
    max_lead_rad: float = math.radians(60.0)
    slow_down_speed: float = 0.0
    wind_compensation: bool = True

    def __post_init__(self):
        if self.v_min is None or self.v_max is None:
            from cosim.aircraft import model_envelope  # reads the model's envelope.toml

            env = model_envelope(self.model)
            if self.v_min is None:
                object.__setattr__(self, "v_min", env.v_min_mps)
            if self.v_max is None:
                object.__setattr__(self, "v_max", env.v_max_mps)
        where = "GuidanceConfig"
        for name in ("v_min", "v_max", "v_small", "behind_rad", "latch_rad", "max_lead_rad"):
            _num(where, name, getattr(self, name))
        if not 0.0 < self.v_min < self.v_max:
            raise ValueError(f"{where}: need 0 < v_min < v_max, got v_min={self.v_min}, "
                             f"v_max={self.v_max}")
        _num(where, "slow_down_speed", self.slow_down_speed)
        if self.slow_down_speed < 0.0:
            raise ValueError(f"{where}: slow_down_speed={self.slow_down_speed} must be >= 0")
        if self.v_small <= 0.0:
            raise ValueError(f"{where}: v_small={self.v_small} must be positive")
        if not 0.0 < self.behind_rad <= self.latch_rad < math.pi:
            raise ValueError(f"{where}: need 0 < behind_rad <= latch_rad < pi")
        if not 0.0 < self.max_lead_rad <= math.pi / 2:
            raise ValueError(f"{where}: max_lead_rad={self.max_lead_rad} outside (0, pi/2]")
        if not isinstance(self.wind_compensation, bool):
            raise ValueError(f"{where}: wind_compensation must be a bool")

    def row(self):
        """The parameters as the compiled guidance takes them, (8,) per
        cosim.guidance.fleet.CFG_FIELDS."""
        import numpy as np

        from cosim.guidance.fleet import CFG_FIELDS

        return np.array([float(getattr(self, f)) for f in CFG_FIELDS])


class Setpoints(NamedTuple):
    """Autopilot setpoints from one guidance call (an immutable NamedTuple: built at the
    guidance rate for every vehicle).

    Attributes
    ----------
    heading_rad : float
        True heading setpoint, rad clockwise from north, in [0, 2 pi).
    airspeed_mps : float
        True airspeed setpoint, m/s, within [v_min, v_max].
    altitude_m : float
        Altitude setpoint above the origin, m.
    limited : str
        "" (speed as commanded), "v_min" or "v_max" (clamped).
    heading_held : bool
        The command was too small to define a direction; heading held.
    turning_back : bool
        The command points behind the aircraft (turn back at V_min).
    """

    heading_rad: float
    airspeed_mps: float
    altitude_m: float
    limited: str = ""
    heading_held: bool = False
    turning_back: bool = False


class Guidance:
    """Velocity-command guidance for one vehicle (see the module docstring): a view of the
    compiled :func:`guide_fleet`'s per-vehicle step, holding that vehicle's guidance state.

    Parameters
    ----------
    config : GuidanceConfig, optional
        Parameters; defaults from the aerosonde model's envelope.
    """

    def __init__(self, config: GuidanceConfig | None = None):
        self.config = GuidanceConfig() if config is None else config
        if not isinstance(self.config, GuidanceConfig):
            raise ValueError(f"Guidance: config must be a GuidanceConfig, got {config!r}")
        import numpy as np

        from cosim.guidance.fleet import ST_FIELDS, _guide_single

        self._guide = _guide_single
        self._st_at = tuple(ST_FIELDS.index(f) for f in (
            "east_m", "north_m", "ve_mps", "vn_mps", "heading_rad", "airspeed_mps"))
        self._cfg = self.config.row().reshape(1, -1)
        self._held = np.full(1, np.nan)   # the held heading, rad (NaN: none yet)
        self._turn = np.zeros(1)          # the latched turn sign
        self._st = np.empty((1, len(ST_FIELDS)))
        self._vel = np.empty((1, 2))
        self._layer = np.empty(1)
        self._out = np.empty((1, 3))
        self._info = np.empty((1, 3))

    def reset(self) -> None:
        """Forget the held heading and the latched turn direction."""
        self._held[0] = math.nan
        self._turn[0] = 0.0

    def command(self, velocity_en, state, altitude_m: float, *, wind_en=None,
                heading_hint_rad: float | None = None) -> Setpoints:
        """Setpoints that fly the planar ground-velocity command ``velocity_en``.

        Parameters
        ----------
        velocity_en : (2,) sequence of float
            Commanded ground velocity (east, north), m/s.
        state : AircraftState
            The vehicle's current state (uses heading_rad, airspeed_mps, ve_mps, vn_mps).
        altitude_m : float
            The vehicle's altitude layer above the origin, m (> 0).
        wind_en : (2,) sequence of float, optional
            Known wind (east, north), m/s; None estimates it from ``state``.
        heading_hint_rad : float, optional
            Heading to hold when the command is too small to define one (e.g. the
            leader's or the path's heading); otherwise the last defined heading is held.

        Returns
        -------
        Setpoints
        """
        where = "Guidance.command"
        try:
            ve, vn = velocity_en
        except (TypeError, ValueError):
            raise ValueError(f"{where}: velocity_en must be a pair (ve, vn), got "
                             f"{velocity_en!r}") from None
        ve = _num(where, "velocity_en[0]", ve)
        vn = _num(where, "velocity_en[1]", vn)
        altitude_m = _num(where, "altitude_m", altitude_m)
        if altitude_m <= 0.0:
            raise ValueError(f"{where}: altitude_m={altitude_m} must be above the ground")
        has_wind = wind_en is not None
        we, wn = ((_num(where, "wind_en[i]", w) for w in wind_en) if has_wind
                  else (0.0, 0.0))
        has_hint = heading_hint_rad is not None
        hint = _num(where, "heading_hint_rad", heading_hint_rad) if has_hint else 0.0
        self._st[0, self._st_at,] = (state.east_m, state.north_m, state.ve_mps, state.vn_mps,
                                     state.heading_rad, state.airspeed_mps)
        self._vel[0] = (ve, vn)
        self._layer[0] = altitude_m
        self._guide(self._st, self._vel, self._cfg, self._layer, has_hint, hint, has_wind,
                      we, wn, self._held, self._turn, self._out, self._info)
        heading, airspeed, alt = self._out[0].tolist()
        limited, held, back = self._info[0].tolist()
        return Setpoints(heading, airspeed, alt, _LIMITED[int(limited)], bool(held),
                         bool(back))
