"""Scenario -> components: what a run is made of, built without flying it.

:func:`assemble` turns a :class:`~cosim.scenario.Scenario` into :class:`Components`: the clock's
ratios, the mission path, the formation law of the truth and of the advisor's model, the
advisor's configuration, each aircraft's guidance parameters and the scripted pilot's
timeline. The runner builds a co-simulation from them (cosim.runner); ``cosim validate`` builds
them to check a scenario, which loads no aircraft and flies nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from cosim.pilot import (
    ManualHeadingSpeed,
    ManualVelocity,
    PilotCommand,
    Release,
    SelectLeader,
    TakeManual,
)
from cosim.scenario import (
    HeadingSpeedAction,
    ReleaseAction,
    Scenario,
    SelectLeaderAction,
    TakeManualAction,
    VelocityAction,
    mission_file,
)

__all__ = ["Components", "assemble", "build_mission", "feed_forward_of", "min_airspeed_of",
           "rate_ratio", "scripted_timeline"]

#: Followers' backward commands slower than this are flown as "slow down", m/s (half the
#: aerosonde's V_min; docs/runner.md, formation section, compares 0, 5, 10 and 15 m/s).
SLOW_DOWN_SPEED = 10.0

#: Share of the leader's ground velocity added to each follower's command with fdm = jsbsim
#: when the scenario leaves ``formation.feed_forward`` unset. The law's followers move only
#: when their spacing is off, so a fixed-wing follower that must keep pace at 22 m/s sits far
#: from its slot and cuts inside the leader's turns (loops at the survey's U-turns); with
#: this feed-forward the law supplies only the remaining 40 %. docs/runner.md, formation
#: section, compares 0, 0.3, 0.6 and 1.
LEADER_FEED_FORWARD = 0.6


def feed_forward_of(sc: Scenario) -> tuple[float, float]:
    """The leader feed-forward c of a run: (truth, advisor's model).

    The advisor predicts with the law the vehicles are commanded with, so both are the same:
    ``formation.feed_forward`` when set; unset, 0.6 on JSBSim (:data:`LEADER_FEED_FORWARD`)
    and 0 (the paper's model) on the planar backend.
    """
    c = sc.formation.feed_forward
    if c is None:
        c = LEADER_FEED_FORWARD if sc.fdm == "jsbsim" else 0.0
    return float(c), float(c)


def build_mission(sc: Scenario):
    """The scenario's :class:`cosim.mission.MissionPath` (speed, turn radius and loop
    overrides applied)."""
    from cosim.mission import MissionPath

    origin = (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
    m = sc.mission
    try:
        if m.waypoints is not None:
            return MissionPath.from_waypoints(
                [list(p) for p in m.waypoints], speed=m.speed_mps,
                turn_radius=m.turn_radius_m if m.turn_radius_m is not None else 0.0,
                loop=bool(m.loop), name=sc.name)
        f = mission_file(sc)
        if f is None:
            raise ValueError(f"no mission path {m.path!r}")
        path = MissionPath.from_file(f, origin=origin)
        override = {"speed": m.speed_mps, "turn_radius": m.turn_radius_m, "loop": m.loop}
        if any(v is not None and v != getattr(path, k) for k, v in override.items()):
            kw = {k: (getattr(path, k) if v is None else v) for k, v in override.items()}
            path = MissionPath.from_waypoints(path.waypoints, name=path.name, **kw)
    except ValueError as exc:
        raise ValueError(f"mission: {exc}") from None
    return path


def scripted_timeline(sc: Scenario) -> list[tuple[float, PilotCommand]]:
    """The scenario's pilot actions as (t, command) pairs."""
    out: list[tuple[float, PilotCommand]] = []
    for a in sc.pilot.actions:
        if isinstance(a, SelectLeaderAction):
            out.append((a.t, SelectLeader(a.vehicle)))
        elif isinstance(a, TakeManualAction):
            out.append((a.t, TakeManual()))
        elif isinstance(a, VelocityAction):
            out.append((a.t, ManualVelocity(a.east_mps, a.north_mps)))
        elif isinstance(a, HeadingSpeedAction):
            out.append((a.t, ManualHeadingSpeed(math.radians(a.heading_deg), a.speed_mps)))
        elif isinstance(a, ReleaseAction):
            out.append((a.t, Release()))
    return out


def rate_ratio(base_hz: float, rate: float, what: str, base: str = "the FDM rate") -> int:
    """``base_hz / rate`` as a whole number of base periods; ValueError naming ``what`` when
    the rate does not divide the base rate."""
    r = base_hz / rate
    n = round(r)
    if n < 1 or abs(r - n) > 1e-9 * r:
        raise ValueError(f"{what} = {rate:g} Hz must divide {base} {base_hz:g} Hz")
    return n


def _guidance(sc: Scenario) -> tuple:
    """Each aircraft's cosim.guidance.GuidanceConfig, by id (JSBSim; () on the planar
    backend)."""
    if sc.fdm != "jsbsim":
        return ()
    from cosim.guidance import GuidanceConfig

    configs = []
    for i, a in enumerate(sorted(sc.aircraft, key=lambda a: a.id)):
        try:
            configs.append(GuidanceConfig(model=a.model, slow_down_speed=SLOW_DOWN_SPEED))
        except (ValueError, OSError) as exc:
            raise ValueError(f"aircraft.{i}: {exc}") from None
    return tuple(configs)


def _advisor_params(sc: Scenario, params: Any, guidance: tuple) -> Any:
    """The advisor's model (cosim.formation.FormationParams) for the truth's law ``params``.

    The truth's law with the advisor's feed-forward; on JSBSim with a feed-forward and
    without a scenario speed limit, saturated at the slowest aircraft's top airspeed. The
    paper's law lets a leader far behind p(t) fly arbitrarily fast and the feed-forward
    carries every follower along, so the unsaturated model favours the laggard as leader;
    the aircraft cannot go faster than v_max. With a speed limit, the minimum airspeed of
    ``advisor.min_airspeed_mps``; unset, on JSBSim, the largest of the aircraft's v_min (no
    aircraft of the team flies slower), where it is below the limit. ``advisor.model =
    "paper"``: the paper's law alone, whatever is flown.
    """
    from cosim.formation import FormationParams

    if sc.advisor.model == "paper":   # the baseline: the paper's law, whatever is flown
        return FormationParams(k=params.k, k_p=params.k_p, k_c=params.k_c)
    c_advisor = feed_forward_of(sc)[1]
    out = replace(params, feed_forward=c_advisor)
    if guidance and c_advisor > 0.0 and params.speed_limit is None:
        out = replace(out, speed_limit=min(g.v_max for g in guidance))
    v_min = sc.advisor.min_airspeed_mps
    if v_min is None:   # unset: the aircraft's, where the model has a limit above it
        v_min = max((g.v_min for g in guidance), default=0.0)
        if out.speed_limit is None or v_min >= out.speed_limit:
            v_min = 0.0
    elif v_min > 0.0 and (out.speed_limit is None or v_min >= out.speed_limit):
        raise ValueError(f"advisor.min_airspeed_mps = {v_min:g} needs a speed limit above it "
                         f"in the advisor's model (formation.speed_limit_mps, or fdm = jsbsim "
                         f"with a feed-forward), got {out.speed_limit!r}")
    return replace(out, min_airspeed=v_min or None)


def _truth_params(sc: Scenario) -> Any:
    """The truth's law (cosim.formation.FormationParams)."""
    from cosim.formation import FormationParams

    return FormationParams(k=sc.formation.k, k_p=sc.formation.k_p, k_c=sc.formation.k_c,
                           speed_limit=sc.formation.speed_limit_mps,
                           feed_forward=feed_forward_of(sc)[0])


def min_airspeed_of(sc: Scenario) -> float:
    """The minimum airspeed of the advisor's model, m/s (0: none): ``advisor.min_airspeed_mps``
    worked out (:func:`assemble`)."""
    return float(_advisor_params(sc, _truth_params(sc), _guidance(sc)).min_airspeed or 0.0)


@dataclass(frozen=True)
class Components:
    """What a run is made of (:func:`assemble`)."""

    fdm_hz: float              # the clock's rate, Hz: t = tick / fdm_hz
    n_guid: int                # FDM ticks per guidance period
    n_adv: int                 # FDM ticks per advisor period
    n_out: int                 # FDM ticks per output period of the tables
    n_ticks: int               # FDM ticks of the whole flight (whole guidance periods)
    path: Any                  # cosim.mission.MissionPath, p(t)
    params: Any                # cosim.formation.FormationParams of the truth's law
    law_params: Any            # the law the JSBSim followers are commanded from (no feed-
                               # forward: the guidance adds c times the leader's velocity)
    advisor_params: Any        # the advisor's model
    advisor_config: Any        # cosim.advisor.AdvisorConfig, None with the advisor off
    guidance: tuple            # cosim.guidance.GuidanceConfig per vehicle (JSBSim), by id
    timeline: tuple            # the scripted pilot's (t, PilotCommand) pairs


def assemble(sc: Scenario, *, predictions: bool = False) -> Components:
    """Build a scenario's components.

    Parameters
    ----------
    sc : Scenario
    predictions : bool
        The advisor computes predicted trajectories (a sink draws them).

    Raises
    ------
    ValueError
        A rate that does not divide the FDM rate, a bad mission path or advisor setting, an
        unknown aircraft model; the message names the scenario key.
    """
    fdm_hz = float(sc.rates.fdm_hz)
    n_guid = rate_ratio(fdm_hz, sc.rates.guidance_hz, "rates.guidance_hz")
    n_adv = rate_ratio(fdm_hz, sc.rates.advisor_hz, "rates.advisor_hz")
    n_out = rate_ratio(fdm_hz, sc.rates.output_hz, "rates.output_hz")
    path = build_mission(sc)
    params = _truth_params(sc)
    guidance = _guidance(sc)
    advisor_params = _advisor_params(sc, params, guidance)
    cfg = None
    if sc.advisor.enabled:
        from cosim.advisor import AdvisorConfig

        a = sc.advisor
        try:
            cfg = AdvisorConfig(window=a.window_s, step=a.step_s, rate=sc.rates.advisor_hz,
                                threshold=a.merit_threshold, hysteresis=a.hysteresis,
                                max_switches=a.switches, min_window=a.min_window_s,
                                far_step=a.far_step_s, near=a.near_s,
                                switch_cost=a.switch_cost_m2s, max_wind=a.max_wind_mps,
                                prediction_step=AdvisorConfig.prediction_step if predictions
                                else None)
        except ValueError as exc:
            raise ValueError(f"advisor: {exc}") from None
    return Components(
        fdm_hz=fdm_hz, n_guid=n_guid, n_adv=n_adv, n_out=n_out,
        # duration rounded to whole guidance periods
        n_ticks=round(sc.duration * float(sc.rates.guidance_hz)) * n_guid,
        path=path, params=params, law_params=replace(params, feed_forward=0.0),
        advisor_params=advisor_params, advisor_config=cfg, guidance=guidance,
        timeline=tuple(scripted_timeline(sc)))
