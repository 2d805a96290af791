"""Scenario files: a typed, strictly validated record of everything one run needs.

Why one long file: the scenario is one typed record, and every field's type, unit, range and
comment stay together where ``cosim show`` and the schema reference read them.

A scenario is TOML. Loading it checks every key (unknown keys, wrong types and out-of-range
values are errors naming the file, the key path and what was expected, on one line), applies
``--set key.path=value`` overrides on top (validated the same way) and returns a frozen
:class:`Scenario`. Units are SI and carried in the key names (``_m``, ``_s``, ``_mps``,
``_hz``); headings and geodetic coordinates are in degrees (``_deg``), converted once here.

Example
-------
>>> from cosim.scenario import load_scenario
>>> sc = load_scenario("survey", overrides=["duration=60", "fdm=planar"])
>>> sc.duration, sc.fdm
(60.0, 'planar')
"""

from __future__ import annotations

import itertools
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)

from cosim import geo
from cosim.resources import aircraft_dir, mission_paths_dir, scenarios_dir

__all__ = [
    "ADVISOR_MAX_VEHICLES",
    "ENU_MAX_M",
    "MAX_VEHICLES",
    "START_MARGIN_M",
    "AdviceFollowing",
    "AdvisorSection",
    "AircraftSpec",
    "AreaOfInterest",
    "FormationSection",
    "MissionSection",
    "OriginSection",
    "PilotSection",
    "RatesSection",
    "Scenario",
    "ScenarioError",
    "WindSection",
    "apply_overrides",
    "builtin_scenarios",
    "dump_toml",
    "load_scenario",
    "mission_area",
    "parse_scenario",
    "resolve_scenario_source",
    "resolved",
    "schema_reference",
]


class ScenarioError(ValueError):
    """A scenario file (or an override) is invalid; the message is one line naming the key."""


def _tuple(v: Any) -> Any:
    # TOML arrays arrive as lists; frozen records hold tuples. Converting before the strict
    # check keeps element types strict.
    return tuple(v) if isinstance(v, list) else v


def _auto_is_unset(v: Any) -> Any:
    # "auto" spells out an optional key's unset default in a resolved scenario (dump_toml):
    # TOML has no null
    return None if v == "auto" else v


def _off_is_unset(v: Any) -> Any:
    # "off" spells out the unset wind limit of the advice in a resolved scenario (dump_toml)
    return None if v == "off" else v


#: Every ENU coordinate (waypoints, areas of interest, start positions) lies within this of the
#: origin, m: the terrain is flat and the frame a tangent plane about the origin (200 km out,
#: the earth's surface is 3.1 km below that plane).
ENU_MAX_M = 200_000.0
#: A start position lies within the mission's area (the box around the path's waypoints and
#: the areas of interest) grown on every side by this, m, or by the box's longer side when
#: that is longer: a team joins its path from nearby (the law's speed, and the steps the
#: truth and the advisor take, grow with the distance from the path).
START_MARGIN_M = 10_000.0
#: The largest team the advisor serves: its update grows about as N^3 (measured worst
#: updates in docs/scenarios.md); without the advisor a team has up to MAX_VEHICLES.
ADVISOR_MAX_VEHICLES = 20
#: The largest team (formation law, truth and sinks grow as N^2).
MAX_VEHICLES = 64

def _within_enu(p: tuple[float, float]) -> tuple[float, float]:
    if max(abs(p[0]), abs(p[1])) > ENU_MAX_M:
        raise ValueError(f"[{p[0]:g}, {p[1]:g}] m is more than {ENU_MAX_M:g} m from the origin "
                         f"(east and north each within +-{ENU_MAX_M:g} m)")
    return p


Point = Annotated[tuple[float, float], BeforeValidator(_tuple), AfterValidator(_within_enu)]
_CFG = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)  # NaN never flies


class _Section(BaseModel):
    model_config = _CFG


class OriginSection(_Section):
    """Geodetic origin of the local ENU frame; the limits are cosim.geo.GeoOrigin's."""

    lat_deg: float = Field(33.7756, ge=-geo.ORIGIN_LAT_MAX_DEG, le=geo.ORIGIN_LAT_MAX_DEG,
                           description="latitude of ENU (0, 0), deg")
    lon_deg: float = Field(-84.3963, ge=-geo.ORIGIN_LON_MAX_DEG, le=geo.ORIGIN_LON_MAX_DEG,
                           description="longitude of ENU (0, 0), deg")
    alt_m: float = Field(300.0, ge=geo.ORIGIN_ALT_MIN_M, le=geo.ORIGIN_ALT_MAX_M,
                         description="MSL altitude of ENU up = 0, m")


class MissionSection(_Section):
    """The mission path p(t): a shipped path name, a file, or inline waypoints."""

    path: str | None = Field(None, min_length=1, description=(
        "name of a file in mission_paths/ (without .toml) or a path to a mission TOML file "
        "(relative to the scenario file)"))
    waypoints: Annotated[tuple[Point, ...], BeforeValidator(_tuple)] | None = Field(
        None, description="inline ENU waypoints [[east_m, north_m], ...] instead of `path` (each "
                         "within +-200 km of the origin)")
    speed_mps: float | None = Field(None, ge=1.0, le=100.0, description=(
        "path ground speed, m/s (required with `waypoints`; overrides the file's speed)"))
    turn_radius_m: float | None = Field(None, ge=0.0, le=100000.0, description=(
        "fillet radius at every corner, m (inline `waypoints`: default 0 = sharp corners; "
        "overrides the file's turn_radius)"))
    loop: bool | None = Field(None, description=(
        "the path closes back to its first waypoint and repeats (inline `waypoints`: "
        "default false; overrides the file's loop)"))

    @model_validator(mode="after")
    def _one_source(self) -> MissionSection:
        if (self.path is None) == (self.waypoints is None):
            raise ValueError("give exactly one of mission.path or mission.waypoints")
        if self.waypoints is not None:
            if len(self.waypoints) < 2:
                raise ValueError("mission.waypoints needs at least 2 points")
            if self.speed_mps is None:
                raise ValueError("mission.speed_mps is required with mission.waypoints")
        return self


class FormationSection(_Section):
    """Leader-follower law of the paper (§IV-A)."""

    k: float = Field(60.0, ge=1.0, le=10000.0, description="formation spacing k, m")
    k_p: float = Field(0.5, ge=1e-3, le=10.0, description="leader path gain k_p, 1/s")
    k_c: float = Field(0.03, ge=1e-5, le=1.0,
                       description="follower spacing gain k_c, 1/(m s)")
    initial_leader: int = Field(1, ge=1, description="vehicle id that leads at t = 0")
    speed_limit_mps: Annotated[float | None, BeforeValidator(_auto_is_unset)] = Field(
        None, gt=0.0, le=100.0, description=(
            "smooth speed saturation of the formation law (and the advisor's predictions), "
            "m/s; unset or \"auto\" = the paper's model, except that with fdm = jsbsim and "
            "formation.feed_forward > 0 the advisor predicts with the slowest aircraft's top "
            "airspeed"))
    feed_forward: float | None = Field(None, ge=0.0, le=1.0, description=(
        "leader feed-forward c: every follower's velocity gets c times the leader's added, in "
        "the truth (JSBSim followers' commands, or the planar model) and in the advisor's "
        "predictions alike (the advisor predicts with the law the vehicles fly); unset = 0.6 "
        "with fdm = jsbsim, 0 (the paper's model) with fdm = planar"))


class AircraftSpec(_Section):
    """One UAV: its JSBSim model and its air start."""

    id: int = Field(ge=1, description="vehicle id, 1..N (MAVLink system id)")
    model: str = Field("aerosonde", min_length=1, description=(
        "aircraft model, a folder in aircraft/ (`cosim list`)"))
    east_m: float = Field(ge=-ENU_MAX_M, le=ENU_MAX_M, description=(
        "start position east, m (ENU; within the mission's area plus a margin, "
        "docs/scenarios.md)"))
    north_m: float = Field(ge=-ENU_MAX_M, le=ENU_MAX_M, description=(
        "start position north, m (ENU; within the mission's area plus a margin)"))
    altitude_m: float = Field(gt=10.0, le=8000.0, description=(
        "the vehicle's altitude layer, ENU up, m (vehicles fly at separated layers)"))
    heading_deg: float = Field(0.0, ge=-360.0, le=360.0,
                               description="start true heading, deg clockwise from north")
    airspeed_mps: float = Field(22.0, ge=1.0, le=100.0, description="start true airspeed, m/s")


class AdvisorSection(_Section):
    """The leader-selection advisor (receding-horizon switching-time optimiser)."""

    enabled: bool = Field(True, description="run the advisor at all")
    window_s: float = Field(30.0, ge=1.0, le=600.0, description=(
        "phase-1 horizon T - t_reset after every pilot action, s; phase 2 then slides what "
        "remains of it (paper: T_s = T - t_0)"))
    min_window_s: float | None = Field(None, ge=0.5, le=600.0, description=(
        "floor of the phase-2 sliding window, s (default: window_s / 2)"))
    step_s: float = Field(0.05, ge=0.005, le=5.0,
                          description="integration step of predictions, s")
    far_step_s: float | None = Field(None, ge=0.005, le=5.0, description=(
        "integration step of predictions beyond the first near_s of each window, s (>= step_s; "
        "default: step_s throughout): coarser where the predicted formation is smooth "
        "(docs/advisor.md)"))
    near_s: float = Field(5.0, ge=0.0, le=600.0, description=(
        "seconds of each window at step_s when far_step_s is set"))
    switches: int = Field(1, ge=1, le=2, description=(
        "switches per candidate leader sequence: 1 = (c, j), 2 = also (c, j, k)"))
    merit_threshold: float = Field(0.02, ge=0.0, le=10.0, description=(
        "'switch now' only when merit > this fraction of the cost of staying"))
    hysteresis: float = Field(0.5, ge=0.0, le=1.0, description=(
        "an active 'switch now' holds until merit < hysteresis * merit_threshold * stay cost"))
    model: Literal["fleet", "paper"] = Field("fleet", description=(
        "the advisor's prediction model: 'fleet', the law the vehicles are commanded with "
        "(feed-forward, speed limit); 'paper', the paper's law alone (no feed-forward or "
        "saturation), a baseline for campaigns"))
    max_wind_mps: Annotated[float | None, BeforeValidator(_off_is_unset)] = Field(
        2.0, gt=0.0, le=40.0, description=(
            "advice only in a wind estimate up to this, m/s; in a stronger one the advisor "
            "says 'no advice', since campaigns in 2-8 m/s found no saving (\"off\": advice in "
            "any wind; README, docs/advisor.md)"))
    min_airspeed_mps: Annotated[float | None, BeforeValidator(_auto_is_unset)] = Field(
        None, ge=0.0, le=100.0, description=(
            "minimum airspeed in the advisor's model, m/s: every command it predicts is flown "
            "at least about this fast in the air (0 = none); unset or \"auto\" = with fdm = "
            "jsbsim and a speed limit in the model, the largest of the aircraft's minimum "
            "airspeeds (a resolved scenario writes the number); never with advisor.model = "
            "'paper' (docs/advisor.md)"))
    switch_cost_m2s: float = Field(3.0e4, ge=0.0, le=1e9, description=(
        "price of one leader change in the advisor's cost, m^2 s: a candidate must save more "
        "than its changes cost (0 = the paper's cost; the default from campaigns on the "
        "aircraft: README, docs/advisor.md)"))
    threaded: bool | Literal["process", "auto"] = Field("auto", description=(
        "run updates in a child process (\"process\": the whole update beside the FDMs; "
        "milliseconds to start, about 0.7 s where the child must be spawned), a worker thread "
        "(true: only the compiled parts overlap the FDMs), or the simulation's thread (false); "
        "\"auto\": a child process with two or more usable cores, else the simulation's thread "
        "(docs/runner.md, Performance). Results take effect one advisor period later in every "
        "case, so all give identical runs"))

    @model_validator(mode="after")
    def _far_step(self) -> AdvisorSection:
        f = self.far_step_s
        if f is not None and f < self.step_s:
            raise ValueError(f"advisor.far_step_s = {f:g} must be >= advisor.step_s "
                             f"({self.step_s:g}): it is the step beyond near_s")
        return self


class WindSection(_Section):
    """Mean wind and seeded turbulence."""

    east_mps: float = Field(0.0, ge=-40.0, le=40.0, description="mean wind towards east, m/s")
    north_mps: float = Field(0.0, ge=-40.0, le=40.0,
                             description="mean wind towards north, m/s")
    turbulence: Literal["none", "light", "moderate", "severe"] = Field(
        "none", description="turbulence intensity (jsbsim backend only)")
    per_vehicle: bool = Field(False, description=(
        "independent turbulence per vehicle (seed + id) instead of one shared field"))


class RatesSection(_Section):
    """Component rates; each must divide the FDM rate."""

    fdm_hz: float = Field(120.0, ge=1.0, le=2000.0, description="FDM (JSBSim) step rate, Hz")
    guidance_hz: float = Field(20.0, ge=1.0, le=2000.0,
                               description="formation law + guidance rate, Hz")
    advisor_hz: float = Field(10.0, ge=0.01, le=2000.0, description="advisor update rate, Hz")
    output_hz: float = Field(10.0, ge=0.01, le=2000.0,
                             description="telemetry / sink output rate, Hz")

    @model_validator(mode="after")
    def _divide(self) -> RatesSection:
        for name in ("guidance_hz", "advisor_hz", "output_hz"):
            rate = getattr(self, name)
            ratio = self.fdm_hz / rate
            if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
                raise ValueError(f"rates.{name} = {rate:g} must divide rates.fdm_hz = "
                                 f"{self.fdm_hz:g}")
        adv = self.guidance_hz / self.advisor_hz
        out = self.guidance_hz / self.output_hz
        for name, ratio in (("advisor_hz", adv), ("output_hz", out)):
            if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
                raise ValueError(f"rates.{name} must divide rates.guidance_hz = "
                                 f"{self.guidance_hz:g} (components read guidance-rate state)")
        return self


class _Action(_Section):
    t: float = Field(ge=0.0, description="simulation time of the action, s")


class SelectLeaderAction(_Action):
    action: Literal["select_leader"]
    vehicle: int = Field(ge=1, description="vehicle id that becomes the autonomous leader")


class TakeManualAction(_Action):
    action: Literal["take_manual"]


class VelocityAction(_Action):
    action: Literal["velocity"]
    east_mps: float = Field(ge=-100.0, le=100.0, description="pilot velocity east, m/s")
    north_mps: float = Field(ge=-100.0, le=100.0, description="pilot velocity north, m/s")


class HeadingSpeedAction(_Action):
    action: Literal["heading_speed"]
    heading_deg: float = Field(ge=-360.0, le=360.0, description="pilot heading, deg")
    speed_mps: float = Field(gt=0.0, le=100.0, description="pilot speed, m/s")


class ReleaseAction(_Action):
    action: Literal["release"]


PilotAction = Annotated[
    SelectLeaderAction | TakeManualAction | VelocityAction | HeadingSpeedAction | ReleaseAction,
    Field(discriminator="action"),
]


class AdviceFollowing(_Section):
    """A scripted pilot that accepts every 'switch now' after a reaction delay (or, as a
    baseline, designates the vehicle nearest p(t))."""

    reaction_delay_s: float = Field(2.0, ge=0.0, le=120.0,
                                    description="delay between 'switch now' and the switch, s")
    dwell_s: float = Field(0.0, ge=0.0, le=3600.0, description=(
        "the pilot lets a leader lead at least this long before switching again, s"))
    policy: Literal["advisor", "greedy"] = Field("advisor", description=(
        "'advisor': accept every 'switch now'; 'greedy' (a baseline without the advisor): "
        "designate the vehicle nearest p(t) whenever it is not the leader"))


class PilotSection(_Section):
    """Pilot input: a timeline of actions and/or an advice-following policy."""

    actions: Annotated[tuple[PilotAction, ...], BeforeValidator(_tuple)] = Field(
        (), description="timeline of actions (select_leader, take_manual, velocity, "
                        "heading_speed, release), each with t in s")
    advice: AdviceFollowing | None = Field(None, description=(
        "present: the pilot follows the advisor's 'switch now' suggestions"))


class AreaOfInterest(_Section):
    """A polygon the pilot may explore (drawn in plots and viewers)."""

    name: str = Field("area of interest", min_length=1, description="label")
    vertices: Annotated[tuple[Point, ...], BeforeValidator(_tuple)] = Field(
        description="ENU polygon [[east_m, north_m], ...], at least 3 vertices (each "
                    "within +-200 km of the origin)")

    @model_validator(mode="after")
    def _three(self) -> AreaOfInterest:
        if len(self.vertices) < 3:
            raise ValueError("an area of interest needs at least 3 vertices")
        return self


class Scenario(_Section):
    """Everything one run needs; frozen. Load with :func:`load_scenario`."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
                      description="scenario name (used in the run folder name)")
    description: str = Field("", description="one or two sentences for `cosim list`")
    duration: float = Field(gt=0.0, le=86400.0, description="simulated duration, s")
    seed: int = Field(0, ge=0, le=2**32 - 1, description="seed of every random process")
    fdm: Literal["jsbsim", "planar"] = Field("jsbsim", description=(
        "truth model: JSBSim 6-DOF aircraft, or the paper's planar model"))
    origin: OriginSection = Field(default_factory=OriginSection, description="ENU origin")
    mission: MissionSection = Field(description="mission path")
    formation: FormationSection = Field(default_factory=FormationSection,
                                        description="formation law")
    aircraft: Annotated[tuple[AircraftSpec, ...], BeforeValidator(_tuple)] = Field(
        description="one [[aircraft]] table per UAV, ids 1..N")
    advisor: AdvisorSection = Field(default_factory=AdvisorSection, description="advisor")
    wind: WindSection = Field(default_factory=WindSection, description="wind")
    rates: RatesSection = Field(default_factory=RatesSection, description="rates")
    pilot: PilotSection = Field(default_factory=PilotSection, description="pilot")
    areas_of_interest: Annotated[tuple[AreaOfInterest, ...], BeforeValidator(_tuple)] = Field(
        (), description="polygons of interest")

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        ids = [a.id for a in self.aircraft]
        n = len(ids)
        if n < 2:
            raise ValueError("aircraft: a team needs at least 2 vehicles")
        if n > MAX_VEHICLES:
            raise ValueError(f"aircraft: {n} vehicles; a team has at most {MAX_VEHICLES}")
        if self.advisor.enabled and n > ADVISOR_MAX_VEHICLES:
            raise ValueError(f"aircraft: {n} vehicles; the advisor serves at most "
                             f"{ADVISOR_MAX_VEHICLES} (set advisor.enabled = false to fly "
                             f"a larger team without it)")
        if sorted(ids) != list(range(1, n + 1)):
            raise ValueError(f"aircraft: ids must be 1..{n}, each once (got {ids})")
        if self.formation.initial_leader > n:
            raise ValueError(f"formation.initial_leader = {self.formation.initial_leader} "
                             f"is not a vehicle id (1..{n})")
        for i, act in enumerate(self.pilot.actions):
            # Actions after `duration` are allowed (a shortened run just never reaches them);
            # the runner logs a warning for each.
            if isinstance(act, SelectLeaderAction) and act.vehicle > n:
                raise ValueError(f"pilot.actions.{i}.vehicle = {act.vehicle} is not a vehicle "
                                 f"id (1..{n})")
        times = [a.t for a in self.pilot.actions]
        if times != sorted(times):
            raise ValueError("pilot.actions: times must be non-decreasing")
        layers = sorted(a.altitude_m for a in self.aircraft)
        for lo, hi in itertools.pairwise(layers):
            if hi - lo < 5.0:
                raise ValueError("aircraft.altitude_m: layers must be at least 5 m apart "
                                 f"(got {lo:g} and {hi:g})")
        if self.fdm == "jsbsim" and not 60.0 <= self.rates.fdm_hz <= 1000.0:
            raise ValueError(f"rates.fdm_hz = {self.rates.fdm_hz:g} must be in [60, 1000] Hz "
                             f"for fdm = 'jsbsim'")
        if self.fdm == "planar" and (self.wind.turbulence != "none" or self.wind.east_mps
                                     or self.wind.north_mps):
            raise ValueError("wind: needs fdm = 'jsbsim' (the planar model is flown in still "
                             "air; remove [wind] or use --fdm jsbsim)")
        return self

    # -- conveniences -------------------------------------------------------------------
    @property
    def n_vehicles(self) -> int:
        """Number of UAVs N."""
        return len(self.aircraft)

    def vehicle(self, vid: int) -> AircraftSpec:
        """The aircraft record with id ``vid``."""
        for a in self.aircraft:
            if a.id == vid:
                return a
        raise ValueError(f"no vehicle with id {vid}")

    def heading_rad(self, vid: int) -> float:
        """Start heading of vehicle ``vid`` in rad (clockwise from north)."""
        return math.radians(self.vehicle(vid).heading_deg)


# ------------------------------------------------------------------------------------------
# Loading


def builtin_scenarios() -> dict[str, Path]:
    """Built-in scenario names mapped to their files (shipped inside the package)."""
    d = scenarios_dir()
    return {p.stem: p for p in sorted(d.glob("*.toml"))} if d.is_dir() else {}


def resolve_scenario_source(name_or_file: str | Path) -> Path:
    """Turn a built-in name or a file path into the file to read.

    Raises
    ------
    ScenarioError
        Neither a built-in scenario nor an existing file.
    """
    s = str(name_or_file)
    builtins = builtin_scenarios()
    if s in builtins:
        return builtins[s]
    p = Path(s).expanduser()
    if p.is_file():
        return p
    if p.is_dir() and (p / "scenario.toml").is_file():
        return p / "scenario.toml"
    raise ScenarioError(f"{s}: no such scenario file and not a built-in scenario "
                        f"(built-in: {', '.join(builtins) or 'none'})")


def _fmt_loc(loc: tuple[Any, ...]) -> str:
    parts = []
    for item in loc:
        if (isinstance(item, str) and item.endswith("Action")) or item in (
                "select_leader", "take_manual", "velocity", "heading_speed", "release"):
            continue  # discriminated-union tags pydantic inserts into the location
        parts.append(str(item))
    return ".".join(parts)


def _one_line(where: str, err: ValidationError, data: Any = None) -> str:
    msgs = []
    for e in err.errors(include_url=False):
        loc = _fmt_loc(tuple(e["loc"]))
        note = _vehicle_note(data, tuple(e["loc"]))
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "union_tag_invalid":
            ctx = e.get("ctx", {})
            loc = f"{loc}.{ctx.get('discriminator', 'action').strip(chr(39))}"
            msg = f"unknown {ctx.get('tag')!r}; expected one of {ctx.get('expected_tags')}"
        elif e["type"] == "union_tag_not_found":
            loc = f"{loc}.action"
            msg = "required key is missing"
        elif e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "missing":
            msg = "required key is missing"
        got = ""
        if e["type"] not in ("missing", "extra_forbidden", "value_error", "union_tag_invalid",
                             "union_tag_not_found") and "input" in e:
            inp = e["input"]
            if not isinstance(inp, dict | list | tuple):
                got = f" (got {inp!r})"
        named = not loc or msg.startswith((f"{loc}.", f"{loc} ", f"{loc}:"))
        msgs.append(f"{msg}{got}{note}" if named else f"{loc}: {msg}{got}{note}")
    return f"{where}: " + "; ".join(msgs)


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # bare words such as fdm=planar
    except RecursionError:
        raise ScenarioError(f"--set value {text[:20]!r}...: nested too deeply") from None


def _with_ids(node: list) -> bool:
    """An array of tables that each have an integer ``id`` (the aircraft)."""
    return bool(node) and all(isinstance(x, dict) and isinstance(x.get("id"), int)
                              and not isinstance(x.get("id"), bool) for x in node)


def _array_index(node: list, part: str, key: str, here: str) -> int:
    """The index that path segment ``part`` names in the array ``node``: a 0-based index, or
    ``uavN`` for the table whose id is N (:func:`apply_overrides`)."""
    ids = _with_ids(node)
    if ids and part.startswith("uav") and part[3:].isdigit():
        vid = int(part[3:])
        hits = [i for i, x in enumerate(node) if x["id"] == vid]
        if len(hits) != 1:
            raise ScenarioError(f"--set {key}: {here}: no single vehicle with id {vid} (ids: "
                                f"{', '.join(str(x['id']) for x in node)})")
        return hits[0]
    if not part.isdigit() or int(part) >= len(node):
        hint = f"; or uavN for vehicle id N, e.g. {here.rpartition('.')[0]}.uav1" if ids else ""
        raise ScenarioError(f"--set {key}: {here} is not an index of an array of length "
                            f"{len(node)} (indices count from 0{hint})")
    return int(part)


def _vehicle_note(data: Any, loc: tuple) -> str:
    """" (aircraft.1 is vehicle 2)" for a location in the aircraft array whose table has an
    id; "" otherwise: an index counts from 0, a vehicle id from 1, and a file may list the
    aircraft in any order."""
    if len(loc) < 2 or loc[0] != "aircraft" or not isinstance(loc[1], int) or \
            not isinstance(data, dict):
        return ""
    arr = data.get("aircraft")
    if not isinstance(arr, list) or not 0 <= loc[1] < len(arr) or not _with_ids(arr):
        return ""
    return f" (aircraft.{loc[1]} is vehicle {arr[loc[1]]['id']})"


def apply_overrides(data: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> dict:
    """Apply ``key.path=value`` overrides to a raw scenario dict (a deep copy is returned).

    Values are TOML literals (``duration=60``, ``aircraft.0.model="x"``); anything that does
    not parse as TOML is taken as a string (``fdm=planar``). A numeric path segment indexes an
    array (0-based, as in error messages); in an array of tables with ids (the aircraft),
    ``uavN`` names the one whose ``id`` is N, the vehicle id users see everywhere else
    (``aircraft.uav2.east_m`` is vehicle 2's, whatever its place in the file). A new key is
    created where missing, so unknown keys are then caught by validation like any other.

    Raises
    ------
    ScenarioError
        Malformed override, or a path that walks through a non-table.
    """
    import copy

    out = copy.deepcopy(data)
    for ov in overrides:
        key, sep, value = ov.partition("=")
        key = key.strip()
        if not sep or not key or any(not p for p in key.split(".")):
            raise ScenarioError(f"--set {ov!r}: expected key.path=value")
        parts = key.split(".")
        node: Any = out
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            here = ".".join(parts[: depth + 1])
            if isinstance(node, list):
                idx = _array_index(node, part, key, here)
                if last:
                    node[idx] = _parse_value(value.strip())
                else:
                    node = node[idx]
            elif isinstance(node, dict):
                if last:
                    node[part] = _parse_value(value.strip())
                else:
                    node = node.setdefault(part, {})
            else:
                raise ScenarioError(f"--set {key}: {'.'.join(parts[:depth])} is not a table")
    return out


def parse_scenario(data: dict[str, Any], where: str = "<scenario>") -> Scenario:
    """Validate a raw dict into a :class:`Scenario` (``where`` names the source in errors)."""
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(_one_line(where, err, data)) from None
    except RecursionError:
        raise ScenarioError(f"{where}: nested too deeply") from None
    _check_resources(sc, where)
    _check_extent(sc, where)
    return sc


def mission_area(sc: Scenario, path: Any) -> tuple[float, float, float, float, float]:
    """(east_lo, east_hi, north_lo, north_hi, margin) m: the box around ``path``'s waypoints
    and the areas of interest, and how far outside it a start position may be
    (:data:`START_MARGIN_M`, or the box's longer side when that is longer)."""
    pts = [tuple(map(float, p)) for p in path.waypoints]
    pts += [p for ar in sc.areas_of_interest for p in ar.vertices]
    es, ns = [p[0] for p in pts], [p[1] for p in pts]
    e_lo, e_hi, n_lo, n_hi = min(es), max(es), min(ns), max(ns)
    return e_lo, e_hi, n_lo, n_hi, max(START_MARGIN_M, e_hi - e_lo, n_hi - n_lo)


def _check_extent(sc: Scenario, where: str) -> None:
    """A mission file's waypoints within ENU_MAX_M; every start position within the mission's
    area plus its margin (:func:`mission_area`)."""
    from cosim.assemble import build_mission

    try:
        path = build_mission(sc)
    except ValueError:
        return   # a path that cannot be built is reported where it is built (assemble)
    except RecursionError:
        raise ScenarioError(f"{where}: mission.path: not valid TOML: nested too "
                            f"deeply") from None
    for j, (e, n) in enumerate(path.waypoints):
        if max(abs(e), abs(n)) > ENU_MAX_M:
            raise ScenarioError(f"{where}: mission.path: waypoint {j} ({e:g}, {n:g}) m is "
                                f"more than {ENU_MAX_M:g} m from the origin")
    e_lo, e_hi, n_lo, n_hi, margin = mission_area(sc, path)
    for i, a in enumerate(sc.aircraft):
        for key, v, lo, hi in (("east_m", a.east_m, e_lo, e_hi),
                               ("north_m", a.north_m, n_lo, n_hi)):
            if not lo - margin <= v <= hi + margin:
                raise ScenarioError(
                    f"{where}: aircraft.{i}.{key} = {v:g} must be within the mission's area "
                    f"plus a {margin:g} m margin: [{lo - margin:g}, {hi + margin:g}] m "
                    f"(the path's waypoints and the areas of interest span [{lo:g}, {hi:g}]; "
                    f"aircraft.{i} is vehicle {a.id})")


def _check_resources(sc: Scenario, where: str) -> None:
    if sc.fdm == "jsbsim":
        try:
            adir = aircraft_dir()
        except FileNotFoundError as exc:
            raise ScenarioError(f"{where}: aircraft: {exc}") from None
        for i, a in enumerate(sc.aircraft):
            if not (adir / a.model).is_dir():
                known = sorted(p.name for p in adir.iterdir() if p.is_dir())
                raise ScenarioError(f"{where}: aircraft.{i}.model: unknown aircraft model "
                                    f"{a.model!r} (available: {', '.join(known) or 'none'}; "
                                    f"aircraft.{i} is vehicle {a.id})")
    if sc.mission.path is not None and mission_file(sc) is None:
        raise ScenarioError(f"{where}: mission.path: no mission path {sc.mission.path!r} in "
                            f"mission_paths/ and no such file")


def mission_file(sc: Scenario) -> Path | None:
    """The mission path file a scenario names (None when it uses inline waypoints or is
    missing)."""
    if sc.mission.path is None:
        return None
    name = sc.mission.path
    try:
        shipped = mission_paths_dir() / f"{name}.toml"
        if shipped.is_file():
            return shipped
    except FileNotFoundError:
        pass
    p = Path(name).expanduser()
    return p if p.is_file() else None


def _absolutise_mission(data: dict[str, Any], base: Path) -> None:
    # A mission file given relative to the scenario file is made absolute so the resolved
    # scenario (written into the run folder) still points at it.
    mission = data.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("path"), str):
        return
    name = mission["path"]
    try:
        if (mission_paths_dir() / f"{name}.toml").is_file():
            return
    except FileNotFoundError:
        pass
    p = Path(name).expanduser()
    if not p.is_absolute() and (base / p).is_file():
        mission["path"] = str((base / p).resolve())


def load_scenario(source: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Load a built-in scenario (by name) or a scenario file, apply overrides, validate.

    Parameters
    ----------
    source : str or Path
        Built-in name (``cosim list``), a TOML file, or a run folder (its scenario.toml).
    overrides : sequence of str
        ``key.path=value`` strings applied on top (see :func:`apply_overrides`).

    Raises
    ------
    ScenarioError
        One line: the file, the key path and what was expected.
    """
    path = resolve_scenario_source(source)
    where = str(path) if str(source) not in builtin_scenarios() else f"{source} ({path.name})"
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{where}: cannot read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(f"{where}: not valid TOML: nested too deeply") from None
    _absolutise_mission(data, path.parent)
    if overrides:
        data = apply_overrides(data, overrides)
        where += " (with --set " + " ".join(overrides) + ")"
    return parse_scenario(data, where)


# ------------------------------------------------------------------------------------------
# Writing and documenting


def _toml_scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v) or math.isnan(v):
            return {math.inf: "inf", -math.inf: "-inf"}.get(v, "nan")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_scalar(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list | tuple) and len(v) > 0 and all(isinstance(x, dict) for x in v)


def _dump_table(d: dict[str, Any], prefix: str, lines: list[str]) -> None:
    for k, v in d.items():
        if v is None or isinstance(v, dict) or _is_table_array(v):
            continue
        lines.append(f"{k} = {_toml_scalar(v)}")
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            lines.append("")
            lines.append(f"[{key}]")
            _dump_table(v, key, lines)
        elif _is_table_array(v):
            for item in v:
                lines.append("")
                lines.append(f"[[{key}]]")
                _dump_table(item, key, lines)


def resolved(sc: Scenario) -> dict[str, Any]:
    """``sc`` as a dict with the defaults that depend on other keys worked out: the leader
    feed-forward (by fdm), the advisor's minimum airspeed (by the aircraft), its
    sliding-window floor (window_s / 2) and far step (step_s); an unset speed limit is
    written "auto", an unset wind limit of the advice "off". It validates to a scenario that
    flies the same as ``sc``."""
    from cosim.assemble import feed_forward_of, min_airspeed_of

    data = sc.model_dump(mode="python")
    f, a = data["formation"], data["advisor"]
    if f["feed_forward"] is None:
        f["feed_forward"] = feed_forward_of(sc)[0]
    if f["speed_limit_mps"] is None:
        f["speed_limit_mps"] = "auto"
    if a["min_airspeed_mps"] is None:
        a["min_airspeed_mps"] = min_airspeed_of(sc)
    if a["max_wind_mps"] is None:
        a["max_wind_mps"] = "off"
    if a["min_window_s"] is None:
        a["min_window_s"] = 0.5 * a["window_s"]
    if a["far_step_s"] is None:
        a["far_step_s"] = a["step_s"]
    return data


def dump_toml(sc: Scenario) -> str:
    """The resolved scenario as TOML (every default spelled out, :func:`resolved`); it loads
    back to a scenario that flies the same as ``sc`` (and dumps to the same text)."""
    data = resolved(sc)
    lines = [f"# resolved scenario {sc.name!r}: every key spelled out"]
    _dump_table(data, "", lines)
    return "\n".join(lines) + "\n"


def _type_name(ann: Any) -> str:
    args = typing.get_args(ann)
    if typing.get_origin(ann) in (typing.Union, types.UnionType) and any(
            typing.get_origin(a) is Literal for a in args):
        return " or ".join(_type_name(a) for a in args)  # e.g. bool or "process" or "auto"
    s = str(ann).replace("typing.", "").replace("cosim.scenario.", "")
    s = s.replace("<class '", "").replace("'>", "")
    if "Point" in s or "tuple[float, float]" in s:
        s = "[east_m, north_m]" if "..." not in s else "array of [east_m, north_m]"
    if s.startswith("Literal["):
        s = " or ".join(f'"{x.strip().strip(chr(39))}"' for x in s[8:-1].split(","))
    s = s.replace("Annotated[", "").split(", BeforeValidator")[0]
    return s.replace(" | None", " (optional)").replace(" | ", " or ")


def schema_reference() -> str:
    """Markdown reference of every scenario key, generated from the schema itself.

    docs/scenarios.md embeds this text; a test keeps the two identical.
    """
    from pydantic_core import PydanticUndefined

    rows: list[str] = []

    def table(model: type[BaseModel], prefix: str) -> None:
        for name, f in model.model_fields.items():
            key = f"{prefix}{name}"
            ann = f.annotation
            sub = None
            for cand in (OriginSection, MissionSection, FormationSection, AircraftSpec,
                         AdvisorSection, WindSection, RatesSection, PilotSection,
                         AreaOfInterest, AdviceFollowing):
                if ann is cand or f"{cand.__name__}" in str(ann):
                    sub = cand
            if f.is_required():
                default = "required"
            elif f.default_factory is not None:
                default = "(table)"
            elif f.default is PydanticUndefined or f.default is None:
                default = "unset"
            else:
                default = f"`{_toml_scalar(f.default)}`"
            limits = []
            for m in f.metadata:
                for attr, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
                    val = getattr(m, attr, None)
                    if val is not None:
                        limits.append(f"{sym} {val}" if isinstance(val, int) else
                                      f"{sym} {val:g}")
            desc = f.description or ""
            if limits:
                desc += f" ({', '.join(limits)})"
            if name == "actions":
                kind = "array of tables"
            elif sub is not None and "tuple" in str(ann):
                kind = "array of tables"
            elif sub is not None:
                kind = "table"
            else:
                kind = _type_name(ann)
            rows.append(f"| `{key}` | {kind} | {default} | {desc} |")
            if sub is not None:
                table(sub, f"{key}.")
            if name == "actions":
                for act in (SelectLeaderAction, TakeManualAction, VelocityAction,
                            HeadingSpeedAction, ReleaseAction):
                    tag = act.model_fields["action"].annotation.__args__[0]
                    extra = [n for n in act.model_fields if n not in ("t", "action")]
                    fields = ", ".join(
                        f"`{n}` ({act.model_fields[n].description})" for n in extra) or "none"
                    rows.append(f"| `{key}.action = \"{tag}\"` | table | | `t` (s) and "
                                f"{fields} |")

    table(Scenario, "")
    head = "| key | type | default | meaning |\n| --- | --- | --- | --- |\n"
    return head + "\n".join(rows) + "\n"
