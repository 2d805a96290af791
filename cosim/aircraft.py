"""One JSBSim fixed-wing UAV: load, air-start trimmed, autopilot setpoints in, state out.

Why one long file: it is the only module that imports jsbsim (one adapter per external
system), so every JSBSim property name and unit conversion lives here and nowhere else.

This is the only cosim module that imports :mod:`jsbsim`. JSBSim works in feet, degrees
and its own NED/geodetic frames; everything that leaves this module is SI in the
scenario's local ENU frame (east, north, up metres about a geodetic origin).

The aircraft models live in :func:`cosim.resources.aircraft_dir`, one folder per model,
with the JSBSim definition, its ``systems/`` (actuators, propulsion, autopilot) and an
``envelope.toml`` holding the flight envelope measured by ``tools/envelope.py``.

Frames and conventions
----------------------
* Position: ENU about the origin, from exact WGS84 geodetic -> ECEF -> ENU (cosim.geo).
* Altitudes: ``alt_msl_m`` is JSBSim's altitude above the WGS84 ellipsoid, taken as mean
  sea level. ``GeoOrigin.alt_m`` is the ENU origin's altitude and the (flat) terrain
  elevation. Altitude setpoints are metres above the origin's altitude (``alt_msl -
  origin.alt_m``); over a few km this differs from ENU up by the Earth's curvature
  (0.08 m at 1 km).
* Velocity: the vehicle's local-level (east, north, up) velocity over ground; its axes
  differ from the origin's ENU axes by the angle subtended at the Earth's centre
  (1.6e-4 rad per km), which we neglect.
* Heading: true heading, radians clockwise from north, in [0, 2 pi).
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass, field, fields
from functools import cache
from pathlib import Path
from typing import NamedTuple

from cosim.geo import GeoOrigin, basis_geodetic_to_enu, compiled_basis_geodetic_to_enu, enu_basis
from cosim.resources import aircraft_dir

__all__ = [
    "FAILURE_KINDS",
    "TURBULENCE_LEVELS",
    "UAV",
    "AirStart",
    "AircraftState",
    "Atmosphere",
    "Failure",
    "GeoOrigin",
    "ModelEnvelope",
    "TrimResult",
    "UAVFleet",
    "available_models",
    "model_envelope",
]

# --- unit conversions (the JSBSim edge) ------------------------------------------------------
_FT = 0.3048                       # m per ft
_KT = 1852.0 / 3600.0              # m/s per knot
_DEG = math.pi / 180.0
_TWO_PI = 2.0 * math.pi
_new_tuple = tuple.__new__

# --- JSBSim property names; the suffix names the unit -----------------------------------------
P_LAT_GEOD_DEG = "position/lat-geod-deg"
P_LON_DEG = "position/long-gc-deg"
P_ALT_SL_FT = "position/h-sl-ft"
P_AGL_FT = "position/h-agl-ft"
P_V_NORTH_FPS = "velocities/v-north-fps"
P_V_EAST_FPS = "velocities/v-east-fps"
P_V_DOWN_FPS = "velocities/v-down-fps"
P_PHI_RAD = "attitude/phi-rad"
P_THETA_RAD = "attitude/theta-rad"
P_PSI_RAD = "attitude/psi-rad"
P_VT_FPS = "velocities/vt-fps"
P_ALPHA_RAD = "aero/alpha-rad"
P_BETA_RAD = "aero/beta-rad"
P_P_RADPS = "velocities/p-rad_sec"
P_Q_RADPS = "velocities/q-rad_sec"
P_R_RADPS = "velocities/r-rad_sec"
P_THROTTLE_NORM = "fcs/throttle-pos-norm"
P_ELEVATOR_RAD = "fcs/elevator-pos-rad"
P_AILERON_RAD = "fcs/aileron-pos-rad"
P_RUDDER_RAD = "fcs/rudder-pos-rad"
P_UDOT_FPS2 = "accelerations/udot-ft_sec2"
P_WDOT_FPS2 = "accelerations/wdot-ft_sec2"
P_QDOT_RADPS2 = "accelerations/qdot-rad_sec2"
P_SIM_TIME_S = "simulation/sim-time-sec"
# autopilot interface (aircraft/<model>/systems/<model>-autopilot.xml)
P_AP_ENABLED = "ap/enabled"
P_AP_ALT_SP_M = "ap/altitude-setpoint-m"
P_AP_HDG_SP_DEG = "ap/heading-setpoint-deg"
P_AP_IAS_SP_MPS = "ap/airspeed-setpoint-mps"
P_AP_ELEV_TRIM_RAD = "ap/elevator-trim-rad"
P_AP_THR_TRIM_NORM = "ap/throttle-trim-norm"
P_AP_BANK_LIMIT_RAD = "ap/bank-limit-rad"
# failure monitor (aircraft/<model>/systems/cosim-monitor.xml)
P_FAILURE_FLAGS = "cosim/failure-flags"
P_MON_AGL_MIN_FT = "cosim/agl-min-ft"
P_MON_ALPHA_LIMIT_RAD = "cosim/alpha-limit-rad"
P_MON_VNE_FPS = "cosim/vne-fps"
# manual inputs, used by the trim
P_ELEVATOR_CMD_NORM = "fcs/elevator-cmd-norm"
P_AILERON_CMD_NORM = "fcs/aileron-cmd-norm"
P_RUDDER_CMD_NORM = "fcs/rudder-cmd-norm"
P_THROTTLE_CMD_NORM = "fcs/throttle-cmd-norm"
# atmosphere (NED wind; Milspec turbulence)
P_WIND_NORTH_FPS = "atmosphere/wind-north-fps"
P_WIND_EAST_FPS = "atmosphere/wind-east-fps"
P_WIND_DOWN_FPS = "atmosphere/wind-down-fps"
P_TURB_TYPE = "atmosphere/turb-type"
P_TURB_W20_FPS = "atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"
P_TURB_SEVERITY = "atmosphere/turbulence/milspec/severity"
P_RANDOM_SEED = "simulation/randomseed"
# initial conditions
P_IC_LAT_GEOD_DEG = "ic/lat-geod-deg"
P_IC_LON_DEG = "ic/long-gc-deg"
P_IC_ALT_SL_FT = "ic/h-sl-ft"
P_IC_TERRAIN_FT = "ic/terrain-elevation-ft"
P_IC_VT_FPS = "ic/vt-fps"
P_IC_WIND_MAG_FPS = "ic/vw-mag-fps"
P_IC_VN_FPS = "ic/vn-fps"
P_IC_VE_FPS = "ic/ve-fps"
P_IC_WIND_DIR_DEG = "ic/vw-dir-deg"
P_IC_WIND_DOWN_FPS = "ic/vw-down-fps"
P_IC_ALPHA_RAD = "ic/alpha-rad"
P_IC_BETA_RAD = "ic/beta-rad"
P_IC_GAMMA_RAD = "ic/gamma-rad"
P_IC_PHI_RAD = "ic/phi-rad"
P_IC_PSI_RAD = "ic/psi-true-rad"
P_IC_P_RADPS = "ic/p-rad_sec"
P_IC_Q_RADPS = "ic/q-rad_sec"
P_IC_R_RADPS = "ic/r-rad_sec"

# Elevator deflection limit of the shipped models' actuators (fcs/elevator-cmd-norm = 1).
_ELEVATOR_LIMIT_RAD = 0.5236
# CG height above the terrain that counts as ground contact (the lowest contact point,
# the belly, sits 0.12 m below the CG), m
_GROUND_CLEARANCE_M = 0.3
_TURB_MILSPEC = 3  # JSBSim FGWinds::ttMilspec (Dryden form of MIL-F-8785C / MIL-HDBK-1797)

#: Named turbulence levels -> (wind speed at 20 ft AGL [m/s], probability-of-exceedance index).
#: MIL-F-8785C low-altitude model: W20 = 15 / 30 / 45 kt for light / moderate / severe;
#: JSBSim's high-altitude severity index 3 / 4 / 6 (exceedance 1e-2 / 1e-3 / 1e-5).
TURBULENCE_LEVELS: dict[str, tuple[float, int]] = {
    "none": (0.0, 0),
    "light": (15.0 * _KT, 3),
    "moderate": (30.0 * _KT, 4),
    "severe": (45.0 * _KT, 6),
}

FAILURE_KINDS = ("nan", "ground", "stall", "overspeed")


def _hypot(x: float, y: float) -> float:
    """The C library's hypot (numpy's, as numba's math.hypot in the compiled code): a ground
    speed computed here is then the compiled one's, bit for bit (CPython's math.hypot rounds
    differently in the last bit for about 1 in 200 arguments)."""
    from numpy import hypot  # not at import: importing this module stays cheap

    return float(hypot(x, y))


def _finite(where: str, **values: float) -> None:
    for name, v in values.items():
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
            raise ValueError(f"{where}: {name} must be a finite number, got {v!r}")


def _finite_value(uav, name, v) -> float:
    """float(v) if it is a finite number, else a ValueError naming the vehicle and field."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        f = math.nan
    if f - f != 0.0 or isinstance(v, bool):
        raise ValueError(f"UAV {uav.vehicle_id} setpoints: {name} must be a finite number, "
                         f"got {v!r}")
    return f


# --- records ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class AirStart:
    """Where and how a UAV starts: in the air, trimmed for straight and level flight.

    Parameters
    ----------
    east_m, north_m : float
        Horizontal position in the origin's ENU frame, m.
    alt_m : float
        Altitude above the origin's altitude (= above the flat terrain), m, the same
        reference as the altitude setpoints; must clear the ground.
    heading_rad : float
        True heading, rad clockwise from north.
    airspeed_mps : float
        True airspeed, m/s; between the model's stall speed and its V_ne.
    """

    east_m: float
    north_m: float
    alt_m: float
    heading_rad: float
    airspeed_mps: float

    def __post_init__(self):
        _finite("AirStart", east_m=self.east_m, north_m=self.north_m, alt_m=self.alt_m,
                heading_rad=self.heading_rad, airspeed_mps=self.airspeed_mps)


@dataclass(frozen=True)
class Atmosphere:
    """Wind and turbulence of a scenario (ISA standard atmosphere otherwise).

    Parameters
    ----------
    wind_east_mps, wind_north_mps : float
        Steady horizontal wind, the velocity of the air mass (where it blows *to*), m/s.
    turbulence : str or float
        "none", "light", "moderate", "severe" (MIL-F-8785C, see ``TURBULENCE_LEVELS``), or
        a number: the wind speed at 20 ft (6.1 m) AGL in m/s that sets the low-altitude
        turbulence intensity (0 = none; the severity index follows the named level it
        reaches). JSBSim's Milspec (Dryden) model.
    seed : int
        Seed of JSBSim's turbulence random generator; same seed -> same gusts.
    """

    wind_east_mps: float = 0.0
    wind_north_mps: float = 0.0
    turbulence: str | float = "none"
    seed: int = 0

    def __post_init__(self):
        _finite("Atmosphere", wind_east_mps=self.wind_east_mps,
                wind_north_mps=self.wind_north_mps)
        if isinstance(self.turbulence, str):
            if self.turbulence not in TURBULENCE_LEVELS:
                raise ValueError(f"Atmosphere: turbulence={self.turbulence!r} is not one of "
                                 f"{sorted(TURBULENCE_LEVELS)} or a number (m/s)")
        else:
            _finite("Atmosphere", turbulence=self.turbulence)
            if not 0.0 <= self.turbulence <= 40.0:
                raise ValueError(f"Atmosphere: turbulence={self.turbulence} m/s outside [0, 40]")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"Atmosphere: seed must be a non-negative int, got {self.seed!r}")

    def turbulence_params(self) -> tuple[float, int]:
        """(W20 wind speed [m/s], JSBSim severity index) of the turbulence setting."""
        if isinstance(self.turbulence, str):
            return TURBULENCE_LEVELS[self.turbulence]
        w20 = float(self.turbulence)
        severity = 0
        for level_w20, level_sev in TURBULENCE_LEVELS.values():
            if w20 > 0.0 and (w20 >= level_w20 or severity == 0):
                severity = max(severity, level_sev)
        return w20, severity


class AircraftState(NamedTuple):
    """State of one UAV at sim time ``t``, SI units, local ENU.

    An immutable typed record (a NamedTuple rather than a frozen dataclass: it is built
    at the guidance rate for every vehicle, and a NamedTuple costs a fifth as much).

    Attributes
    ----------
    t : float
        FDM simulation time, s.
    vehicle : int
        Vehicle id (1..N).
    east_m, north_m, up_m : float
        Position in the origin's ENU frame, m.
    lat_deg, lon_deg, alt_msl_m : float
        Geodetic position (WGS84), altitude above mean sea level, m.
    alt_m : float
        Altitude above the origin's altitude, m (the setpoint's reference).
    ve_mps, vn_mps, vu_mps : float
        Velocity over ground (east, north, up), m/s.
    roll_rad, pitch_rad, heading_rad : float
        Euler angles; heading true, clockwise from north, in [0, 2 pi).
    airspeed_mps, groundspeed_mps : float
        True airspeed and horizontal ground speed, m/s.
    alpha_rad, beta_rad : float
        Angle of attack and sideslip, rad.
    throttle : float
        Throttle position, 0..1.
    p_radps, q_radps, r_radps : float
        Body angular rates, rad/s.
    elevator_rad, aileron_rad, rudder_rad : float
        Control surface positions, rad (positive: nose down, right wing down, nose left).
    """

    t: float
    vehicle: int
    east_m: float
    north_m: float
    up_m: float
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    alt_m: float
    ve_mps: float
    vn_mps: float
    vu_mps: float
    roll_rad: float
    pitch_rad: float
    heading_rad: float
    airspeed_mps: float
    groundspeed_mps: float
    alpha_rad: float
    beta_rad: float
    throttle: float
    p_radps: float
    q_radps: float
    r_radps: float
    elevator_rad: float
    aileron_rad: float
    rudder_rad: float

    @property
    def position_en(self) -> tuple[float, float]:
        """Planar position (east, north), m."""
        return (self.east_m, self.north_m)

    @property
    def velocity_en(self) -> tuple[float, float]:
        """Planar velocity over ground (east, north), m/s."""
        return (self.ve_mps, self.vn_mps)


@dataclass(frozen=True)
class Failure:
    """A failure event: ``kind`` is one of "nan", "ground", "stall", "overspeed"."""

    t: float
    vehicle: int
    kind: str
    message: str


@dataclass(frozen=True)
class ModelEnvelope:
    """Flight envelope of a model, measured by ``tools/envelope.py`` (``envelope.toml``).

    Attributes
    ----------
    v_stall_mps : float
        1 g stall speed (lowest trimmable level-flight airspeed), m/s.
    v_min_mps, v_max_mps : float
        Airspeed band that guidance commands, m/s.
    v_cruise_mps : float
        Nominal cruise airspeed, m/s.
    v_ne_mps : float
        Never-exceed airspeed; above it an "overspeed" failure is reported, m/s.
    alpha_stall_rad : float
        Angle of attack beyond which a "stall" failure is reported, rad.
    bank_limit_rad : float
        Autopilot bank limit, rad.
    climb_rate_mps : float
        Autopilot climb/sink rate limit, m/s.
    min_turn_radius_m : float
        Turn radius at the bank limit at v_cruise, m.
    """

    v_stall_mps: float
    v_min_mps: float
    v_max_mps: float
    v_cruise_mps: float
    v_ne_mps: float
    alpha_stall_rad: float
    bank_limit_rad: float
    climb_rate_mps: float
    min_turn_radius_m: float


@dataclass(frozen=True)
class TrimResult:
    """Straight-and-level trim found by :meth:`UAV` at start (SciPy-like result)."""

    success: bool
    message: str
    nfev: int
    alpha_rad: float
    elevator_rad: float
    throttle: float
    residual: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0))


# --- model lookup -----------------------------------------------------------------------------

def available_models() -> list[str]:
    """Names of the aircraft models shipped in :func:`cosim.resources.aircraft_dir`."""
    root = aircraft_dir()
    return sorted(p.name for p in root.iterdir() if (p / f"{p.name}.xml").is_file())


def _model_dir(model: str) -> Path:
    names = available_models()
    if model not in names:
        raise ValueError(f"unknown aircraft model {model!r}; available: {', '.join(names)}")
    return aircraft_dir() / model


@cache
def model_envelope(model: str = "aerosonde") -> ModelEnvelope:
    """Measured flight envelope of ``model`` (from its ``envelope.toml``).

    Raises
    ------
    ValueError
        Unknown model, or an envelope file with missing/unknown keys.
    """
    path = _model_dir(model) / "envelope.toml"
    with path.open("rb") as fh:
        data = tomllib.load(fh)
    env = data.get("envelope", {})
    names = {f.name for f in fields(ModelEnvelope)}
    if set(env) != names:
        raise ValueError(f"{path}: [envelope] keys {sorted(env)} differ from {sorted(names)}")
    return ModelEnvelope(**{k: float(v) for k, v in env.items()})


# --- the vehicle ------------------------------------------------------------------------------

def _new_fdm(model_dir: Path):
    import jsbsim  # the only import of jsbsim in cosim; deferred so importing cosim is cheap

    # Silence JSBSim's console output (banner, model echo, trim chatter): debug level 0 is
    # global in JSBSim and must be set before the executive is constructed.
    jsbsim.FGJSBBase().debug_lvl = 0
    fdm = jsbsim.FGFDMExec(None)
    fdm.set_debug_level(0)
    root = model_dir.parent
    fdm.set_aircraft_path(str(root))
    engine_dir = model_dir / "engine"   # models with JSBSim engines keep them here
    fdm.set_engine_path(str(engine_dir if engine_dir.is_dir() else model_dir))
    fdm.set_systems_path(str(model_dir / "systems"))
    if not fdm.load_model(model_dir.name):
        raise RuntimeError(f"JSBSim failed to load aircraft model {model_dir}")
    return fdm


class UAV:
    """One JSBSim UAV flying its model's autopilot.

    Parameters
    ----------
    vehicle_id : int
        Vehicle id, 1..N.
    model : str
        Aircraft model, one of :func:`available_models`.
    origin : GeoOrigin
        Geodetic origin of the scenario's ENU frame (and flat-terrain elevation).
    start : AirStart
        Air start; the aircraft is trimmed for straight and level flight there.
    fdm_rate_hz : float
        FDM (and autopilot) rate, Hz; 60..1000.
    atmosphere : Atmosphere
        Wind, turbulence and its seed.

    Notes
    -----
    After construction the autopilot holds the start's heading, altitude and airspeed.
    A "nan" or "ground" failure terminates the flight: :meth:`step` then returns False
    without advancing and :meth:`state` stays at the last valid state. "stall" and
    "overspeed" are reported when entered (again after leaving them) and flight goes on.
    """

    def __init__(self, vehicle_id: int = 1, model: str = "aerosonde", *,
                 origin: GeoOrigin, start: AirStart, fdm_rate_hz: float = 120.0,
                 atmosphere: Atmosphere | None = None):
        if not isinstance(vehicle_id, int) or isinstance(vehicle_id, bool) or vehicle_id < 1:
            raise ValueError(f"UAV: vehicle_id must be an int >= 1, got {vehicle_id!r}")
        if not isinstance(origin, GeoOrigin):
            raise ValueError(f"UAV {vehicle_id}: origin must be a GeoOrigin, got {origin!r}")
        if not isinstance(start, AirStart):
            raise ValueError(f"UAV {vehicle_id}: start must be an AirStart, got {start!r}")
        atmosphere = Atmosphere() if atmosphere is None else atmosphere
        if not isinstance(atmosphere, Atmosphere):
            raise ValueError(f"UAV {vehicle_id}: atmosphere must be an Atmosphere")
        _finite(f"UAV {vehicle_id}", fdm_rate_hz=fdm_rate_hz)
        if not 60.0 <= fdm_rate_hz <= 1000.0:
            raise ValueError(f"UAV {vehicle_id}: fdm_rate_hz={fdm_rate_hz} outside [60, 1000]")
        model_dir = _model_dir(model)
        env = model_envelope(model)
        if start.alt_m < 5.0:
            raise ValueError(f"UAV {vehicle_id}: air start alt_m={start.alt_m:g} m is below "
                             f"ground or too close to it (need >= 5 m above the origin)")
        if not env.v_stall_mps < start.airspeed_mps <= env.v_ne_mps:
            raise ValueError(f"UAV {vehicle_id}: air start airspeed {start.airspeed_mps:g} m/s "
                             f"outside ({env.v_stall_mps:g}, {env.v_ne_mps:g}] m/s "
                             f"(stall speed .. V_ne of {model!r})")

        self.vehicle_id = vehicle_id
        self.model = model
        self.origin = origin
        self.start = start
        self.atmosphere = atmosphere
        self.envelope = env
        self.fdm_rate_hz = float(fdm_rate_hz)
        self._fdm = _new_fdm(model_dir)
        self._fdm.set_dt(1.0 / self.fdm_rate_hz)
        pm = self._fdm.get_property_manager()

        def node(name):
            n = pm.get_node(name, False)
            if n is None:  # JSBSim would silently create a mistyped property: refuse
                raise RuntimeError(f"model {model!r} lacks JSBSim property {name!r}")
            return n

        self._node = node
        # state read once per state() call, in this order
        self._state_nodes = [node(p) for p in _STATE_PROPS]
        self._state_getters = [n.get_double_value for n in self._state_nodes]
        self._n_time = node(P_SIM_TIME_S)
        self._n_alpha = node(P_ALPHA_RAD)
        self._enu = enu_basis(origin)
        self._origin_alt = origin.alt_m
        self._n_vt = node(P_VT_FPS)
        self._n_alt_sp = node(P_AP_ALT_SP_M)
        self._n_hdg_sp = node(P_AP_HDG_SP_DEG)
        self._n_spd_sp = node(P_AP_IAS_SP_MPS)
        self._setpoints = (math.nan, math.nan, math.nan)

        self._configure_atmosphere()
        node(P_MON_AGL_MIN_FT).set_double_value(_GROUND_CLEARANCE_M / _FT)
        node(P_MON_ALPHA_LIMIT_RAD).set_double_value(env.alpha_stall_rad)
        node(P_MON_VNE_FPS).set_double_value(env.v_ne_mps / _FT)
        self.trim = self._trim_and_start()
        if not self.trim.success:
            raise RuntimeError(f"UAV {vehicle_id}: trim at {start.airspeed_mps:g} m/s failed: "
                               f"{self.trim.message}")
        self._pending: list[Failure] = []
        self._terminated: Failure | None = None
        self._flags = 0.0
        self._get_flags = node(P_FAILURE_FLAGS).get_double_value
        self._run = self._fdm.run
        self._last_state = self._read_state()
        self.set_setpoints(heading_rad=start.heading_rad, altitude_m=start.alt_m,
                           airspeed_mps=start.airspeed_mps)

    # -- setup ---------------------------------------------------------------------------------
    def _configure_atmosphere(self):
        # the steady wind is part of the initial conditions (run_ic resets FGWinds' wind
        # to the IC's), see _set_ic
        fdm, atm = self._fdm, self.atmosphere
        w20, severity = atm.turbulence_params()
        fdm[P_RANDOM_SEED] = atm.seed
        if w20 > 0.0:
            fdm[P_TURB_TYPE] = _TURB_MILSPEC
            fdm[P_TURB_W20_FPS] = w20 / _FT
            fdm[P_TURB_SEVERITY] = severity
        else:
            fdm[P_TURB_TYPE] = 0

    def _add_wind_ic(self):
        """Ground velocity += wind, then declare the wind: the air-relative triad returns.

        JSBSim's ic/vw-north-fps and ic/vw-east-fps setters do not take, and setting the
        wind before the airspeed leaves an inconsistent IC; this order keeps airspeed,
        alpha and beta exactly (the tests check it).
        """
        fdm, atm = self._fdm, self.atmosphere
        if atm.wind_east_mps == 0.0 and atm.wind_north_mps == 0.0:
            return
        fdm[P_IC_VN_FPS] = fdm[P_IC_VN_FPS] + atm.wind_north_mps / _FT
        fdm[P_IC_VE_FPS] = fdm[P_IC_VE_FPS] + atm.wind_east_mps / _FT
        fdm[P_IC_WIND_MAG_FPS] = math.hypot(atm.wind_east_mps, atm.wind_north_mps) / _FT
        # the direction the air moves towards, degrees clockwise from north
        fdm[P_IC_WIND_DIR_DEG] = math.degrees(math.atan2(atm.wind_east_mps, atm.wind_north_mps))

    def _set_ic(self, alpha, elevator, throttle, wind=False):
        fdm, s, o = self._fdm, self.start, self.origin
        lat, lon, _ = o.enu_to_geodetic(s.east_m, s.north_m, s.alt_m)
        h = o.alt_m + s.alt_m  # altitude above the origin's, as the setpoints
        fdm[P_IC_TERRAIN_FT] = o.alt_m / _FT
        fdm[P_IC_LAT_GEOD_DEG] = lat
        fdm[P_IC_LON_DEG] = lon
        fdm[P_IC_ALT_SL_FT] = h / _FT
        fdm[P_IC_PSI_RAD] = s.heading_rad % (2.0 * math.pi)
        fdm[P_IC_PHI_RAD] = 0.0
        fdm[P_IC_P_RADPS] = fdm[P_IC_Q_RADPS] = fdm[P_IC_R_RADPS] = 0.0
        # The airspeed triad in calm air; the wind is added at the end (see _add_wind_ic).
        fdm[P_IC_WIND_MAG_FPS] = 0.0
        fdm[P_IC_WIND_DOWN_FPS] = 0.0
        fdm[P_IC_VT_FPS] = s.airspeed_mps / _FT
        fdm[P_IC_BETA_RAD] = 0.0
        fdm[P_IC_ALPHA_RAD] = alpha
        fdm[P_IC_GAMMA_RAD] = 0.0
        if wind:
            self._add_wind_ic()
        fdm[P_ELEVATOR_CMD_NORM] = elevator / _ELEVATOR_LIMIT_RAD
        fdm[P_AILERON_CMD_NORM] = 0.0
        fdm[P_RUDDER_CMD_NORM] = 0.0
        fdm[P_THROTTLE_CMD_NORM] = throttle
        fdm[P_AP_ELEV_TRIM_RAD] = elevator
        fdm[P_AP_THR_TRIM_NORM] = throttle
        # the autopilot starts holding the start condition
        fdm[P_AP_HDG_SP_DEG] = (s.heading_rad % (2.0 * math.pi)) / _DEG
        fdm[P_AP_ALT_SP_M] = o.alt_m + s.alt_m
        fdm[P_AP_IAS_SP_MPS] = s.airspeed_mps
        if not fdm.run_ic():
            raise RuntimeError(f"UAV {self.vehicle_id}: JSBSim run_ic failed")

    def _trim_and_start(self) -> TrimResult:
        """Newton trim of (alpha, elevator, throttle) for udot = wdot = qdot = 0 at gamma = 0.

        The derivatives come from JSBSim itself (run_ic evaluates the model without
        integrating), so the trim is exact for whatever the XML says.
        """
        import numpy as np

        fdm = self._fdm
        fdm[P_AP_ENABLED] = 0  # surfaces follow the fcs/*-cmd-norm inputs while trimming
        # JSBSim's trim status makes actuators and filters take their input at once (no
        # lag or rate limit between the guessed controls and the evaluated derivatives).
        fdm.set_trim_status(True)
        scale = np.array([_FT, _FT, 1.0])

        def residual(x):
            self._set_ic(*x)
            return np.array([fdm[P_UDOT_FPS2], fdm[P_WDOT_FPS2], fdm[P_QDOT_RADPS2]]) * scale

        x = np.array([0.05, 0.0, 0.5])
        lo = np.array([-0.2, -_ELEVATOR_LIMIT_RAD, 0.0])
        hi = np.array([0.45, _ELEVATOR_LIMIT_RAD, 1.0])
        nfev, message, success = 0, "maximum iterations reached", False
        for _ in range(30):
            r = residual(x)
            nfev += 1
            if not np.all(np.isfinite(r)):
                message = "model returned NaN"
                break
            if np.max(np.abs(r)) < 1e-7:
                success, message = True, "converged"
                break
            jac = np.empty((3, 3))
            for j, h in enumerate((1e-5, 1e-5, 1e-5)):
                xp = x.copy()
                xp[j] += h
                jac[:, j] = (residual(xp) - r) / h
                nfev += 1
            try:
                dx = np.linalg.solve(jac, -r)
            except np.linalg.LinAlgError:
                message = "singular trim Jacobian"
                break
            x = np.clip(x + dx, lo, hi)
        if success and (x[2] >= hi[2] - 1e-9 or np.any(np.abs(x[1]) >= hi[1] - 1e-9)):
            success, message = False, "trim needs a control beyond its limit"
        r = residual(x) if success else r
        # hand over to the autopilot with the trim as its feed-forward
        fdm[P_AP_ENABLED] = 1
        self._set_ic(*x, wind=True)
        fdm.set_trim_status(False)
        return TrimResult(success=success, message=message, nfev=nfev, alpha_rad=float(x[0]),
                          elevator_rad=float(x[1]), throttle=float(x[2]),
                          residual=tuple(float(v) for v in r))

    # -- public API ----------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """FDM simulation time, s."""
        return self._n_time.get_double_value()

    @property
    def dt(self) -> float:
        """FDM step, s."""
        return 1.0 / self.fdm_rate_hz

    @property
    def terminated(self) -> Failure | None:
        """The failure ("nan" or "ground") that ended the flight, or None while flying."""
        return self._terminated

    def set_setpoints(self, heading_rad: float | None = None, altitude_m: float | None = None,
                      airspeed_mps: float | None = None) -> None:
        """Set the autopilot's setpoints; ``None`` keeps a setpoint as it is.

        Parameters
        ----------
        heading_rad : float, optional
            True heading, rad clockwise from north (any real; wrapped).
        altitude_m : float, optional
            Altitude above the origin's altitude, m (> 0).
        airspeed_mps : float, optional
            True airspeed, m/s (> 0). Not clamped here: guidance keeps it in the envelope.
        """
        hdg, alt, spd = old = self._setpoints
        if (type(heading_rad) is float and type(altitude_m) is float
                and type(airspeed_mps) is float and heading_rad - heading_rad == 0.0
                and 0.0 < altitude_m < math.inf and 0.0 < airspeed_mps < math.inf):
            # the guidance-rate path: three finite floats, the checks below in one test
            hdg = heading_rad % _TWO_PI
            if hdg != old[0]:
                self._n_hdg_sp.set_double_value(hdg / _DEG)
            if altitude_m != old[1]:
                self._n_alt_sp.set_double_value(self._origin_alt + altitude_m)
            if airspeed_mps != old[2]:
                self._n_spd_sp.set_double_value(airspeed_mps)
            self._setpoints = (hdg, altitude_m, airspeed_mps)
            return
        if heading_rad is not None:
            hdg = _finite_value(self, "heading_rad", heading_rad) % _TWO_PI
            if hdg != old[0]:
                self._n_hdg_sp.set_double_value(hdg / _DEG)
        if altitude_m is not None:
            alt = _finite_value(self, "altitude_m", altitude_m)
            if alt <= 0.0:
                raise ValueError(f"UAV {self.vehicle_id}: altitude setpoint {alt:g} m "
                                 f"is not above the ground")
            if alt != old[1]:
                self._n_alt_sp.set_double_value(self._origin_alt + alt)
        if airspeed_mps is not None:
            spd = _finite_value(self, "airspeed_mps", airspeed_mps)
            if spd <= 0.0:
                raise ValueError(f"UAV {self.vehicle_id}: airspeed setpoint {spd:g} "
                                 f"m/s must be positive")
            if spd != old[2]:
                self._n_spd_sp.set_double_value(spd)
        self._setpoints = (hdg, alt, spd)

    @property
    def setpoints(self) -> tuple[float, float, float]:
        """Current (heading_rad, altitude_m above origin, airspeed_mps) setpoints."""
        return self._setpoints

    def step(self) -> bool:
        """Advance one FDM step (1 / fdm_rate_hz s). Returns False once terminated."""
        if self._terminated is None:
            self._run()
            # the model's cosim-monitor system folds every failure condition into one value
            flags = self._get_flags()
            if flags == self._flags:
                return True
            return self._on_flags(flags)
        return False

    def _on_flags(self, flags: float) -> bool:
        env = self.envelope
        if flags != flags:  # NaN
            self._fail("nan", "FDM state became NaN", terminate=True)
            return False
        bits = int(flags)
        if bits & 1:
            self._fail("ground", f"ground contact at {self._last_known_position()}",
                       terminate=True)
            return False
        alpha = self._n_alpha.get_double_value()
        vt = self._n_vt.get_double_value() * _FT
        if bits & 2 and not int(self._flags) & 2:
            self._fail("stall", f"alpha {alpha / _DEG:.1f} deg beyond the stall limit "
                                f"{env.alpha_stall_rad / _DEG:.1f} deg at airspeed "
                                f"{vt:.1f} m/s")
        if bits & 4 and not int(self._flags) & 4:
            self._fail("overspeed", f"airspeed {vt:.1f} m/s beyond V_ne {env.v_ne_mps:g} m/s")
        self._flags = flags
        return True

    def run(self, duration_s: float) -> bool:
        """Step for ``duration_s`` seconds (rounded to whole FDM steps). False if terminated."""
        _finite(f"UAV {self.vehicle_id}.run", duration_s=duration_s)
        for _ in range(round(duration_s * self.fdm_rate_hz)):
            if not self.step():
                return False
        return True

    def state(self) -> AircraftState:
        """Current state (the last valid one after termination)."""
        if self._terminated is None:
            self._last_state = self._read_state()
        return self._last_state

    def failures(self) -> list[Failure]:
        """Failures detected since the previous call, oldest first."""
        out, self._pending = self._pending, []
        return out

    def get_property(self, name: str) -> float:
        """Read an existing JSBSim property (JSBSim units), e.g. for diagnostics."""
        return self._node(name).get_double_value()

    def set_property(self, name: str, value: float) -> None:
        """Write an existing JSBSim property (JSBSim units); unknown names are refused."""
        _finite(f"UAV {self.vehicle_id}.set_property", value=value)
        self._node(name).set_double_value(float(value))

    # -- internals -----------------------------------------------------------------------------
    def _read_state(self) -> AircraftState:
        (t, lat, lon, h_ft, ve, vn, vd, phi, theta, psi, vt, alpha, beta, thr, p, q, r,
         de, da, dr) = [get() for get in self._state_getters]
        h = h_ft * _FT
        e, n, u = basis_geodetic_to_enu(self._enu, lat, lon, h)
        ve *= _FT
        vn *= _FT
        # tuple.__new__ skips the NamedTuple's keyword-handling constructor (hot path)
        return _new_tuple(AircraftState, (
            t, self.vehicle_id, e, n, u, lat, lon, h, h - self._origin_alt, ve, vn, -vd * _FT,
            phi, theta, psi % _TWO_PI, vt * _FT, _hypot(ve, vn), alpha, beta, thr, p, q,
            r, de, da, dr))

    def _last_known_position(self) -> str:
        s = self._read_state()
        return f"east {s.east_m:.1f} m, north {s.north_m:.1f} m"

    def _fail(self, kind: str, message: str, terminate: bool = False) -> None:
        f = Failure(t=self.t, vehicle=self.vehicle_id, kind=kind,
                    message=f"vehicle {self.vehicle_id}: {message}")
        self._pending.append(f)
        if terminate:
            self._terminated = f

    def __repr__(self) -> str:
        return (f"UAV(vehicle_id={self.vehicle_id}, model={self.model!r}, t={self.t:.3f}, "
                f"terminated={self._terminated is not None})")


# --- several UAVs read at once -----------------------------------------------------------------

#: The JSBSim properties of a state, read in this order (UAV._state_nodes).
_STATE_PROPS = (
    P_SIM_TIME_S, P_LAT_GEOD_DEG, P_LON_DEG, P_ALT_SL_FT, P_V_EAST_FPS, P_V_NORTH_FPS,
    P_V_DOWN_FPS, P_PHI_RAD, P_THETA_RAD, P_PSI_RAD, P_VT_FPS, P_ALPHA_RAD, P_BETA_RAD,
    P_THROTTLE_NORM, P_P_RADPS, P_Q_RADPS, P_R_RADPS, P_ELEVATOR_RAD, P_AILERON_RAD,
    P_RUDDER_RAD)
# their columns in UAVFleet's raw array, by name
(_R_T, _R_LAT, _R_LON, _R_H_FT, _R_VE_FPS, _R_VN_FPS, _R_VD_FPS, _R_PHI, _R_THETA, _R_PSI,
 _R_VT_FPS, _R_ALPHA) = (_STATE_PROPS.index(p) for p in (
    P_SIM_TIME_S, P_LAT_GEOD_DEG, P_LON_DEG, P_ALT_SL_FT, P_V_EAST_FPS, P_V_NORTH_FPS,
    P_V_DOWN_FPS, P_PHI_RAD, P_THETA_RAD, P_PSI_RAD, P_VT_FPS, P_ALPHA_RAD))

#: Columns of :meth:`UAVFleet.read`'s array: the AircraftState fields without ``vehicle`` and
#: ``groundspeed_mps`` (the row index is the vehicle, and :meth:`UAVFleet.state` computes the
#: ground speed as :meth:`UAV.state` does).
FLEET_FIELDS = tuple(f for f in AircraftState._fields if f not in ("vehicle", "groundspeed_mps"))
#: The columns of FLEET_FIELDS that UAVFleet.read(part) reads: "motion" from the position,
#: NED velocity, attitude and true airspeed; "track" from the position, horizontal velocity,
#: heading and true airspeed.
MOTION_FIELDS = FLEET_FIELDS[FLEET_FIELDS.index("east_m"):FLEET_FIELDS.index("airspeed_mps") + 1]
TRACK_FIELDS = tuple(f for f in MOTION_FIELDS
                     if f not in ("vu_mps", "roll_rad", "pitch_rad"))
# The raw columns (UAV._state_nodes) behind each part.
_PARTS = {"all": tuple(range(len(_STATE_PROPS))),
          "motion": tuple(range(_R_LAT, _R_VT_FPS + 1)),
          "track": (_R_LAT, _R_LON, _R_H_FT, _R_VE_FPS, _R_VN_FPS, _R_PSI, _R_VT_FPS)}
# The columns of FLEET_FIELDS that _convert_rows writes, by name; from alpha_rad on, the raw
# columns from _R_ALPHA on, as read.
(_F_T, _F_E, _F_N, _F_U, _F_LAT, _F_LON, _F_ALT_MSL, _F_ALT, _F_VE, _F_VN, _F_VU, _F_ROLL,
 _F_PITCH, _F_HDG, _F_TAS, _F_ALPHA) = (FLEET_FIELDS.index(f) for f in (
    "t", "east_m", "north_m", "up_m", "lat_deg", "lon_deg", "alt_msl_m", "alt_m", "ve_mps",
    "vn_mps", "vu_mps", "roll_rad", "pitch_rad", "heading_rad", "airspeed_mps", "alpha_rad"))
_GS_AT = AircraftState._fields.index("groundspeed_mps")


# The geodetic -> ENU conversion of _convert_rows: cosim.geo's, compiled in _fleet_kernel.
_GEODETIC_TO_ENU = basis_geodetic_to_enu


def _convert_rows(vals, cols, keep, raw, basis, origin_alt, out):
    """UAVFleet.read's JSBSim -> SI conversion (compiled by _fleet_kernel).

    The values read, vals (N * len(cols),), go into raw (N, 20) (in _state_nodes order) at
    columns cols, except in the rows where keep is 0 (they keep their last values); then
    every row gets UAV._read_state's operations in the same order (bit-identical results).
    basis (N, 12) holds each vehicle's EnuBasis flattened.
    """
    m = cols.shape[0]
    for i in range(raw.shape[0]):
        if keep[i]:
            for j in range(m):
                raw[i, cols[j]] = vals[i * m + j]
        lat_deg = raw[i, _R_LAT]
        lon_deg = raw[i, _R_LON]
        h = raw[i, _R_H_FT] * _FT
        b = basis[i]
        e, n, u = _GEODETIC_TO_ENU(((b[0], b[1], b[2]), (b[3], b[4], b[5]),
                                    (b[6], b[7], b[8]), (b[9], b[10], b[11])),
                                   lat_deg, lon_deg, h)
        out[i, _F_T] = raw[i, _R_T]
        out[i, _F_E] = e
        out[i, _F_N] = n
        out[i, _F_U] = u
        out[i, _F_LAT] = lat_deg
        out[i, _F_LON] = lon_deg
        out[i, _F_ALT_MSL] = h
        out[i, _F_ALT] = h - origin_alt[i]
        out[i, _F_VE] = raw[i, _R_VE_FPS] * _FT
        out[i, _F_VN] = raw[i, _R_VN_FPS] * _FT
        out[i, _F_VU] = -raw[i, _R_VD_FPS] * _FT
        out[i, _F_ROLL] = raw[i, _R_PHI]
        out[i, _F_PITCH] = raw[i, _R_THETA]
        out[i, _F_HDG] = raw[i, _R_PSI] % _TWO_PI
        out[i, _F_TAS] = raw[i, _R_VT_FPS] * _FT
        for j in range(_R_ALPHA, raw.shape[1]):
            out[i, j - _R_ALPHA + _F_ALPHA] = raw[i, j]


@cache
def _fleet_kernel():
    """_convert_rows compiled (cache=True) with cosim.geo's compiled conversion; numba is
    imported here, not when this module is, so importing cosim.aircraft stays cheap. Numba's
    cache follows only the file of the function it compiles, so the copy's name carries a
    digest of both files' stamps (cosim.timing._engine's way): an edit of cosim.geo
    recompiles it."""
    import numpy as np
    from numba import njit

    from cosim.timing._engine import _copy, _stamp

    tag = hashlib.sha256(repr((_stamp(_convert_rows), _stamp(basis_geodetic_to_enu))).encode())
    g = dict(globals())
    g["_GEODETIC_TO_ENU"] = compiled_basis_geodetic_to_enu()
    convert = njit(cache=True, nogil=True)(
        _copy(_convert_rows, g, f"_convert_rows_{tag.hexdigest()[:16]}"))
    return convert, np


class UAVFleet:
    """Several UAVs whose states are read in one call: the guidance-rate path of a runner.

    :meth:`read` gives every vehicle's state as one array row (columns ``FLEET_FIELDS``,
    the same numbers as :meth:`UAV.state`, bit for bit), :meth:`state` the AircraftState of
    one of them from the last read. A terminated UAV keeps its row of the last read before
    its termination, as :meth:`UAV.state` keeps its last valid state; when that read was of
    a part, the columns it did not cover are NaN from then on.

    Parameters
    ----------
    uavs : sequence of UAV
    """

    def __init__(self, uavs):
        self.uavs = tuple(uavs)
        if not self.uavs or not all(isinstance(u, UAV) for u in self.uavs):
            raise ValueError("UAVFleet: uavs must be a non-empty sequence of UAV")
        self._convert, np = _fleet_kernel()
        n = len(self.uavs)
        self._basis = np.array([[c for axis in u._enu for c in axis] for u in self.uavs],
                               dtype=np.float64)
        self._origin_alt = np.array([u._origin_alt for u in self.uavs], dtype=np.float64)
        self._np = np
        self._parts = {}
        for part, cols in _PARTS.items():
            self._parts[part] = ([g for u in self.uavs for i, g in enumerate(u._state_getters)
                                  if i in cols], np.array(cols, dtype=np.int64))
        n_raw = len(self.uavs[0]._state_getters)
        self._uncovered = {part: [c for c in range(n_raw) if c not in cols]
                           for part, cols in _PARTS.items()}
        self._raw = np.zeros((n, n_raw))
        self._all = np.ones(n, dtype=np.int8)
        self._frozen = [False] * n
        self._out = np.empty((n, len(FLEET_FIELDS)))
        self._rows = None
        self._part = None
        self.read()

    def read(self, part: str = "all"):
        """Read every UAV; returns the (N, len(FLEET_FIELDS)) state array (SI, ENU).

        The array is the fleet's own buffer, overwritten by the next read. ``part`` reads
        fewer properties: ``"motion"`` half of them, the position, velocity, attitude and
        airspeed columns (``MOTION_FIELDS``: what a telemetry sample needs); ``"track"`` the
        columns of ``TRACK_FIELDS`` (position, horizontal velocity, heading, airspeed: what
        guidance needs). The other columns keep the values of an earlier read, and
        :meth:`state` refuses until the next full read.
        """
        getters, cols = self._parts[part]
        vals = self._np.array([g() for g in getters])
        keep = self._all
        for u in self.uavs:
            if u._terminated is not None:
                keep = self._keep()
                break
        self._convert(vals, cols, keep, self._raw, self._basis, self._origin_alt, self._out)
        self._part = part
        self._rows = None
        return self._out

    def _keep(self):
        # A terminated UAV keeps its row of the last read before its termination; the
        # columns that read did not cover hold older values: unknown from then on.
        keep = self._np.array([u._terminated is None for u in self.uavs], dtype=self._np.int8)
        for i, alive in enumerate(keep):
            if not alive and not self._frozen[i]:
                self._frozen[i] = True
                self._raw[i, self._uncovered[self._part]] = math.nan
        return keep

    @property
    def part(self) -> str:
        """The ``part`` of the last :meth:`read`."""
        return self._part

    def rows(self) -> list[list[float]]:
        """The last :meth:`read` as one list per vehicle (columns ``FLEET_FIELDS``); do not
        modify."""
        if self._rows is None:
            self._rows = self._out.tolist()
        return self._rows

    def state(self, i: int) -> AircraftState:
        """AircraftState of ``uavs[i]`` at the last :meth:`read` (a full one)."""
        if self._part != "all":
            raise RuntimeError(f"UAVFleet.state: the last read was of part {self._part!r}; "
                               f"read() first")
        row = self.rows()[i]
        vals = [row[0], self.uavs[i].vehicle_id, *row[1:]]
        vals.insert(_GS_AT, _hypot(vals[_VE_AT], vals[_VN_AT]))
        return _new_tuple(AircraftState, vals)


_VE_AT = AircraftState._fields.index("ve_mps")
_VN_AT = AircraftState._fields.index("vn_mps")
