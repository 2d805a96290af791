"""Formation flight through the runner with JSBSim aircraft, and the runner's bookkeeping of
the aircraft layer (failures, the formation law it evaluates).

The planar law's moving equilibrium on a straight path at 22 m/s with k = 60 m, k_p = 0.5,
k_c = 0.03 is not the static triangle of side k: followers only move when their spacing is
off, so they trail the leader at 71.2 m from it and 54.4 m from each other (an isosceles
triangle, leader in front; tests/aircraft/test_aircraft_formation.py). With the runner's
leader feed-forward (followers fly the law plus 0.6 x the leader's velocity) the law supplies
only 40 % of the pace and the triangle is closer to side k. Both lie within issue 4's
formation criterion, every pairwise distance within 35 % of k.
"""

from __future__ import annotations

import numpy as np
import pytest

from cosim.aircraft import Failure
from cosim.assemble import LEADER_FEED_FORWARD as _LEADER_FEED_FORWARD
from cosim.assemble import build_mission
from cosim.formation import FormationParams, formation_velocity
from cosim.runner import build
from cosim.runner.law import FormationLaw as _FormationLaw
from cosim.scenario import load_scenario
from cosim.sinks import Sink


class _Recorder(Sink):
    """A sink that keeps the planar positions (N, 2) at each output tick."""

    rate_hz = 10.0

    def __init__(self):
        self.t, self.x, self.kinds = [], [], []

    def on_tick(self, snap):
        self.t.append(snap.t)
        self.x.append([[v.east_m, v.north_m] for v in snap.vehicles])

    def on_event(self, ev):
        self.kinds.append(ev.kind)


def _fly(name, *overrides):
    sc = load_scenario(name, ["advisor.enabled=false", *overrides])
    rec = _Recorder()
    res = build(sc, sinks=[rec]).run()
    x = np.array(rec.x)
    n = x.shape[1]
    d = np.stack([np.linalg.norm(x[:, i] - x[:, j], axis=1)
                  for i in range(n) for j in range(i + 1, n)], axis=1)
    return res, np.array(rec.t), d, sc.formation.k


def test_formation_law_built_once_matches_formation_velocity():
    sc = load_scenario("survey", [])
    path = build_mission(sc)
    from cosim.formation import FormationParams

    params = FormationParams(k=60.0, k_p=0.5, k_c=0.03)
    law = _FormationLaw(params, path, 3)
    rng = np.random.default_rng(3)
    for _ in range(5):
        pos = rng.uniform(-200.0, 200.0, (3, 2))
        t = float(rng.uniform(0.0, 300.0))
        for leader in (1, 2, 3):
            np.testing.assert_allclose(law(pos, t, leader),
                                       formation_velocity(pos, t, leader, params, path),
                                       rtol=1e-12, atol=1e-12)
        pv = np.array([3.0, -20.0])
        np.testing.assert_allclose(law(pos, t, 2, pv),
                                   formation_velocity(pos, t, 2, params, path, pv),
                                   rtol=1e-12, atol=1e-12)
        # the pilot's velocity does not leak into the next autonomous evaluation
        np.testing.assert_allclose(law(pos, t, 2), formation_velocity(pos, t, 2, params, path),
                                   rtol=1e-12, atol=1e-12)


def test_the_compiled_guidance_tick_is_its_parts_in_order():
    """JsbsimTruth.tick (one compiled call) gives what its parts give, called one by one
    as the runner did before: planar columns, cost and spacing, the law at the positions
    lead_s ahead, then _guide_fleet; bit for bit, with the leader autonomous (speed governor)
    or pilot-flown, for every leader, and the guidance state carried over."""
    from cosim.guidance import WAIT_GAIN, WAIT_SLACK
    from cosim.guidance.fleet import guide_fleet as _guide_fleet
    from cosim.runner.kernels import _cost_and_spacing, _planar_columns

    sim = build(load_scenario("survey", ["duration=1", "advisor.enabled=false"]))
    truth, law = sim.truth, sim._law
    held, turn = truth._held.copy(), truth._turn.copy()
    rng = np.random.default_rng(7)
    governed = 0
    for j in range(24):
        truth.step_fdm(6)
        truth.refresh(sample=bool(j % 2))
        t = (j + 1) * 0.05
        leader = 1 + j % 3
        pv = None if j % 4 else rng.normal(0.0, 15.0, 2)
        pe, pn = rng.uniform(-500.0, 500.0, 2)
        full = truth._fleet.read("track").copy()
        st, lp = np.empty_like(truth._st), np.empty_like(truth._lp)
        _planar_columns(full, truth.lead_s, st, lp)
        want = _cost_and_spacing(st[:, :2].copy(), pe, pn, sim.scenario.formation.k)
        vel = law(lp, t + truth.lead_s, leader, pv).copy()
        law_vel = vel.copy()
        sp = np.empty((3, 3))
        cfg = truth._guidance[leader - 1].config
        assert _guide_fleet(st, vel, leader - 1, pv is None, cfg.v_min, cfg.v_max, truth._k,
                            WAIT_GAIN, WAIT_SLACK,
                            truth.feed_forward_gain, truth._cfg, truth._layers_a, True,
                            st[leader - 1, 4], held, turn, sp, np.empty((3, 3)))
        governed += pv is None and not np.array_equal(vel[leader - 1], law_vel[leader - 1])
        assert truth.tick(t, law, leader, pv, pe, pn) == want
        np.testing.assert_array_equal(truth._st, st)
        np.testing.assert_array_equal(truth.law_positions(), lp)
        np.testing.assert_array_equal(law.out.reshape(3, 2), vel)
        np.testing.assert_array_equal(truth._sp, sp)
        np.testing.assert_array_equal(truth._held, held)
        np.testing.assert_array_equal(truth._turn, turn)
        assert [u.setpoints for u in truth._uavs] == [
            (h, alt, spd) for h, spd, alt in sp.tolist()]
    assert governed  # the speed governor acted in some of the ticks


def test_every_failure_of_every_vehicle_is_reported_once():
    sim = build(load_scenario("survey", ["duration=1", "advisor.enabled=false"]))
    truth = sim.truth
    queued = {1: [[Failure(1.0, 1, "stall", "a")], [], [Failure(3.0, 1, "overspeed", "c")]],
              2: [[Failure(1.0, 2, "stall", "b")], [Failure(2.0, 2, "ground", "d")], []],
              3: [[], [], []]}
    for u in truth._uavs:
        calls = iter(queued[u.vehicle_id])
        u.failures = lambda calls=calls: next(calls)
    got = [[f.message for f in truth.failures()] for _ in range(3)]
    assert got == [["a", "b"], ["d"], ["c"]]


def test_straight_flight_holds_the_formation():
    """fig4's first 29 s (before its leader switch): a straight route from a near-equilibrium
    triangle. Fed current positions, the followers used to weave and swap sides (2.3 m apart
    at one point); with the lag compensation every pair stays within 35 % of k."""
    res, t, d, k = _fly("fig4-leader-switch", "duration=29")
    assert res.success
    settled = d[t >= 10.0]
    assert np.all(np.abs(settled - k) < 0.35 * k), (settled.min(axis=0), settled.max(axis=0))
    # and it sits at the moving equilibrium of the law the runner flies (the planar law
    # plus the leader feed-forward), integrated here in the plane
    np.testing.assert_allclose(d[-1], _planar_equilibrium(k), atol=3.0)


def _planar_equilibrium(k, v=22.0, k_c=0.03):
    """Pairwise distances (1-2, 1-3, 2-3) of the runner's follower law, leader 1 flying
    north at ``v``: followers move at law + _LEADER_FEED_FORWARD * v."""
    x = np.array([[0.0, 0.0], [-30.0, -50.0], [30.0, -50.0]])
    lead_v = np.array([0.0, v])
    dt = 0.01
    for _ in range(20000):
        u = np.zeros_like(x)
        for i in (1, 2):
            for j in range(3):
                if j != i:
                    dd = x[j] - x[i]
                    u[i] += k_c * (np.linalg.norm(dd) - k) * dd
            u[i] += _LEADER_FEED_FORWARD * lead_v
        u[0] = lead_v
        x = x + dt * u
    return [np.linalg.norm(x[0] - x[1]), np.linalg.norm(x[0] - x[2]),
            np.linalg.norm(x[1] - x[2])]


@pytest.mark.slow
def test_followers_rejoin_a_released_leader():
    """fig5: after the pilot releases the leader far from its path point, the leader chases
    the point; it slows while followers lag (wait_for_followers), so the team is whole again
    by the end instead of strung out over 500 m."""
    res, t, d, k = _fly("fig5-manual-explore")
    assert res.success
    assert res.summary["failures"] == []
    assert np.all(d[t >= 170.0] < 2.0 * k), d[-1]


@pytest.mark.slow
def test_survey_keeps_the_triangle_through_switches_turns_and_manual_flight():
    """The default scenario, in full: a leader designated from behind (40 s), the lawnmower's
    U-turns, the pilot flying the leader off the path (150-190 s). Followers used to loop at
    the U-turns and end up to 470 m apart. The path ends at 387 s, where the team bunches up
    behind the stopped path point, so the check ends at 380 s."""
    res, t, d, k = _fly("survey")
    assert res.success and res.summary["failures"] == []
    window = (t >= 60.0) & (t <= 380.0)
    err = np.abs(d[window] - k)
    assert np.all(err < 0.35 * k), (t[window][np.argmax(err.max(axis=1))], err.max())


def test_law_sees_the_team_lead_s_ahead():
    from cosim.guidance import DEFAULT_LEAD_S, lead_positions

    sim = build(load_scenario("survey", ["duration=1", "advisor.enabled=false"]))
    truth = sim.truth
    truth.step_fdm(30)
    truth.refresh()
    truth.tick(0.25, sim._law, 1, None, 0.0, 0.0, guiding=False)
    assert truth.lead_s == DEFAULT_LEAD_S
    np.testing.assert_allclose(truth.law_positions(),
                               lead_positions(truth._states, DEFAULT_LEAD_S).ravel(),
                               rtol=0, atol=1e-9)


def test_one_feed_forward_drives_the_aircraft_and_the_advisor():
    """formation.feed_forward: one c for the truth and the advisor; unset = 0.6 on JSBSim
    (the advisor's model then saturated at the aircraft's top airspeed, and raised to its
    minimum airspeed), 0 (the paper's model) on the planar backend."""
    from cosim.scenario import ScenarioError

    sim = build(load_scenario("survey", ["duration=1"]))
    assert sim.params.feed_forward == _LEADER_FEED_FORWARD == sim.truth.feed_forward_gain
    assert sim.advisor.params == sim.advisor_params
    assert sim.advisor_params == FormationParams(feed_forward=_LEADER_FEED_FORWARD,
                                                 speed_limit=25.5,   # aerosonde V_max
                                                 min_airspeed=19.0)  # and V_min
    assert sim.truth.v_max == 25.5
    sim = build(load_scenario("survey", ["duration=1", "formation.feed_forward=0.2"]))
    assert sim.truth.feed_forward_gain == sim.advisor_params.feed_forward == 0.2
    assert sim.advisor_params.speed_limit == sim.truth.v_max
    # the followers' command gets c times the leader's measured ground velocity
    sim = build(load_scenario("survey", ["duration=1", "formation.feed_forward=0.3",
                                         "formation.speed_limit_mps=28"]))
    assert sim.advisor_params.feed_forward == 0.3 and sim.advisor_params.speed_limit == 28.0
    s = sim.truth._states[0]
    # the guidance tick adds it to the law's commands in place (a pilot-flown leader: no
    # speed governor on top)
    law, pv = sim._law, np.zeros(2)
    sim.truth.tick(0.0, law, 1, pv, 0.0, 0.0, guiding=False)
    v = law(sim.truth.law_positions(), sim.truth.lead_s, 1, pv).copy()
    sim.truth.tick(0.0, law, 1, pv, 0.0, 0.0)
    np.testing.assert_allclose(law.out.reshape(3, 2) - v,
                               [[0.0, 0.0], [0.3 * s.ve_mps, 0.3 * s.vn_mps],
                                [0.3 * s.ve_mps, 0.3 * s.vn_mps]], rtol=0, atol=1e-12)
    assert abs(s.ve_mps) > 20.0  # flying east at the start
    planar = build(load_scenario("survey", ["duration=1", "fdm=planar"]))
    assert planar.params.feed_forward == 0.0 and planar.advisor_params.speed_limit is None
    planar = build(load_scenario("survey", ["duration=1", "fdm=planar",
                                            "formation.feed_forward=0.4"]))
    assert planar.truth._fleet.model.params.feed_forward == 0.4
    assert planar.advisor_params == planar.params
    with pytest.raises(ScenarioError, match=r"formation\.feed_forward"):
        load_scenario("survey", ["formation.feed_forward=1.5"])
