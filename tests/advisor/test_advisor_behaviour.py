"""Issue 3 behaviours 2-4 on the planar backend: the paper's Fig. 4 and Fig. 5, and a survey."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cosim.advisor import Advisor, AdvisorConfig
from cosim.formation import FormationModel, FormationParams, PlanarFleet
from cosim.mission import MissionPath

STRAIGHT = MissionPath.from_waypoints([(0, 0), (30000, 0)], speed=22.0)
# Fixed-wing realism for manoeuvres far from the path: the paper's law would command hundreds
# of m/s there (k_p times a kilometre), so the recovery would take seconds whoever leads.
SATURATED = FormationParams(speed_limit=30.0)


def _settled_fleet(params, path=STRAIGHT, seconds=40.0):
    fleet = PlanarFleet(params, path, [[0.0, 0.0], [-60.0, 30.0], [-60.0, -30.0]])
    for _ in range(round(seconds / 0.1)):
        fleet.step(0.1, leader=1)
    return fleet


@pytest.mark.parametrize("params", [FormationParams(), SATURATED], ids=["paper", "saturated"])
def test_fig4_designating_a_follower_behind(params):
    """Fig. 4: after the pilot picks a follower behind, the advisor says: back to the front one."""
    fleet = _settled_fleet(params)
    front = int(np.argmax(fleet.positions[:, 0])) + 1
    assert front == 1
    adv = Advisor(params, STRAIGHT, AdvisorConfig(window=30.0, step=0.05, rate=10.0))
    leader = 2  # the pilot designates vehicle 2, which flies behind
    s = adv.update(fleet.t, fleet.positions, leader)
    assert s.phase == 1 and s.leader == 2
    # at once: switch back to vehicle 1, now (its switching time is held at t by the bound)
    assert s.best == 1 and s.switch_now and s.switch_in == 0.0
    for _ in range(5):
        fleet.step(0.1, leader)
        s = adv.update(fleet.t, fleet.positions, leader)
    assert s.phase == 2
    assert s.best == 1
    assert s.merits[1] > 0.01 * s.stay_cost
    assert s.merits[2] == 0.0
    assert s.switch_in == pytest.approx(0.0, abs=0.1)
    assert s.tau[1] == pytest.approx(fleet.t, abs=0.1)
    # ignored: the formation reorganises with the new leader in front
    for _ in range(600):
        fleet.step(0.1, leader)
        s = adv.update(fleet.t, fleet.positions, leader) if fleet.t % 1.0 < 0.05 else s
    pos = fleet.positions
    assert pos[1, 0] > max(pos[0, 0], pos[2, 0]) + 30.0
    d = [np.linalg.norm(pos[i] - pos[j]) for i, j in itertools.combinations(range(3), 2)]
    assert all(abs(di - params.k) <= 0.3 * params.k for di in d), d
    s = adv.update(fleet.t, fleet.positions, leader)
    assert s.best is None and not s.switch_now


def test_fig5_manual_excursion_then_release():
    """Fig. 5: flown north-west off the path and released, the leader is the worst choice."""
    params = SATURATED
    fleet = _settled_fleet(params)
    adv = Advisor(params, STRAIGHT, AdvisorConfig(window=30.0, step=0.05, rate=5.0))
    v = 22.0 * np.array([-0.6, 0.8])  # north-west
    for _ in range(200):  # 40 s under manual control
        fleet.step(0.2, 1, pilot_velocity=v)
        s = adv.update(fleet.t, fleet.positions, 1, pilot_velocity=v)
    assert s.pilot_flown and not s.switch_now
    # while flown, the advice is about handing back: all three candidates, the flown one included
    assert set(s.tau) == {1, 2, 3} and s.best is not None
    assert min(s.merits.values()) > 0  # anything beats flying on north-west for 30 s
    stay = s.predictions[1]  # the leader's entry: flying on at the pilot's velocity
    np.testing.assert_allclose(stay.positions[:, 0] - stay.positions[0, 0],
                               np.outer(stay.times - stay.times[0], v), atol=1e-6)
    pos = fleet.positions
    closest = int(np.argmin(np.linalg.norm(pos - STRAIGHT.position(fleet.t), axis=1))) + 1
    assert closest != 1 and pos[0, 1] > 600.0
    saw = []
    for _ in range(10):  # released: autonomous leader 1 again; phase 1 restarts by itself
        fleet.step(0.2, 1)
        s = adv.update(fleet.t, fleet.positions, 1)
        saw.append(s)
    assert saw[0].phase == 1 and not saw[0].pilot_flown
    assert saw[-1].phase == 2
    now = [s for s in saw if s.switch_now]
    assert now, [(s.best, s.merits) for s in saw]
    assert all(s.best != 1 and s.best == closest for s in now)
    c = adv.config
    assert now[0].merits[now[0].best] > c.threshold * now[0].stay_cost
    assert all(s.merits[s.best] > c.hysteresis * c.threshold * s.stay_cost for s in now)


def _survey_cost(follow_advice: bool):
    """Lawnmower survey with the paper's two pilot actions; returns (integral of L, log)."""
    params = SATURATED
    path = MissionPath.builtin("survey")
    model = FormationModel(params, path, 3)
    fleet = PlanarFleet(params, path, [[0.0, 0.0], [-60.0, 30.0], [-60.0, -30.0]])
    rate = 2.0
    adv = Advisor(params, path, AdvisorConfig(window=30.0, step=0.1, rate=rate))
    dt = 0.1
    per = round(1.0 / rate / dt)
    leader, pilot, pending, log = 1, None, None, []
    total = 0.0
    k = 0
    while fleet.t < path.duration - 1e-9:
        t = fleet.t
        if k == 600:  # t = 60 s: the pilot designates follower 2 (Fig. 4)
            leader, pending = 2, None
        elif k == 1500:  # t = 150 s: manual control north-west for 40 s (Fig. 5)
            pilot, pending = 22.0 * np.array([-0.6, 0.8]), None
        elif k == 1900:
            pilot = None
        if follow_advice and k % per == 0:
            s = adv.update(t, fleet.positions, leader, pilot_velocity=pilot)
            if s.switch_now and pending is None:
                pending = (k + 10, s.best)  # accepted after a 1 s reaction time
        if pending is not None and k >= pending[0]:
            leader = pending[1]
            log.append((round(t, 1), leader))
            pending = None
        l0 = model.cost(fleet._x, t)
        fleet.step(dt, leader, pilot)
        total += 0.5 * dt * (l0 + model.cost(fleet._x, fleet.t))
        k += 1
    return total, log


@pytest.mark.slow
def test_survey_advice_following_pilot_lowers_total_cost():
    """Behaviour 4 (numbers in docs/advisor.md): following the advice costs less."""
    never, log0 = _survey_cost(False)
    follow, log1 = _survey_cost(True)
    assert log0 == []
    assert len(log1) >= 2  # took the advice after each pilot action
    # the runs are identical up to the first accepted advice, so any difference is the advice's
    assert follow < never - 1e-3 * never, (follow, never, log1)


def test_a_coarser_step_far_ahead_gives_the_same_advice():
    """The built-in scenarios' grid (0.1 s over the first 5 s of the window, 0.3 s beyond)
    against 0.1 s throughout, fed the same states of a planar survey with both paper pilot
    actions (the designation of a follower behind, the manual excursion): the same "switch
    now" at every tick, the same suggested vehicle wherever the choice is not a near-tie
    (the merits within 0.1 % of the window's cost), and the cost of staying within 1e-4."""
    params = SATURATED
    path = MissionPath.builtin("survey")
    fleet = PlanarFleet(params, path, [[0.0, 0.0], [-60.0, 30.0], [-60.0, -30.0]])
    uniform = Advisor(params, path, AdvisorConfig(window=30.0, step=0.1, rate=2.0))
    far = Advisor(params, path, AdvisorConfig(window=30.0, step=0.1, rate=2.0, far_step=0.3,
                                              near=5.0))
    leader, pilot = 1, None
    nows = ticks = 0
    for k in range(2400):   # 240 s
        if k == 600:
            leader = 2
        elif k == 1500:
            pilot = 22.0 * np.array([-0.6, 0.8])
        elif k == 1900:
            pilot = None
        if k % 5 == 0:
            a = uniform.update(fleet.t, fleet.positions, leader, pilot_velocity=pilot)
            b = far.update(fleet.t, fleet.positions, leader, pilot_velocity=pilot)
            ticks += 1
            nows += a.switch_now
            assert b.switch_now == a.switch_now, fleet.t
            assert b.stay_cost == pytest.approx(a.stay_cost, rel=1e-4)
            if a.best is not None and b.best != a.best:
                assert a.merits[a.best] - a.merits.get(b.best, 0.0) <= 1e-3 * a.stay_cost, \
                    (fleet.t, a.merits, b.merits)
            assert a.step == b.step == 0.1
        fleet.step(0.1, leader, pilot)
    assert ticks == 480 and nows >= 5   # the advice has something to say (9 ticks)


def test_far_step_must_not_be_finer_than_the_step():
    with pytest.raises(ValueError, match="far_step must be >= step"):
        AdvisorConfig(step=0.1, far_step=0.05)
    with pytest.raises(ValueError, match="far_step must be a number"):
        AdvisorConfig(step=0.1, far_step=float("inf"))
    with pytest.raises(ValueError, match="near must be a number >= 0"):
        AdvisorConfig(near=-1.0)


def test_predictions_on_the_coarsening_grid_sample_every_prediction_step():
    """Predictions pick the first node at or after t0 + i prediction_step, from the tick's own
    evaluation, whatever the advisor computed before (two advisors with different histories
    give the same predictions for the same tick)."""
    params = SATURATED
    cfg = AdvisorConfig(window=30.0, step=0.1, rate=10.0, far_step=0.3, near=5.0,
                        prediction_step=0.5)
    fleet = _settled_fleet(params)
    fresh, seasoned = Advisor(params, STRAIGHT, cfg), Advisor(params, STRAIGHT, cfg)
    seasoned.update(fleet.t - 0.1, fleet.positions + 5.0, 1)   # another leader and state
    a = fresh.update(fleet.t, fleet.positions, 2)
    b = seasoned.update(fleet.t, fleet.positions, 2)
    assert a.predictions.keys() == b.predictions.keys() == {1, 2, 3}
    for j, p in a.predictions.items():
        np.testing.assert_array_equal(p.times, b.predictions[j].times)
        np.testing.assert_array_equal(p.positions, b.predictions[j].positions)
        rel = p.times - p.times[0]
        want = 0.5 * np.arange(rel.size - 1)
        assert np.all(rel[:-1] >= want - 1e-9) and np.all(rel[:-1] < want + 0.3 + 1e-9), j
        assert rel[-1] == pytest.approx(30.0)


def test_a_price_on_switching_is_taken_off_every_merit():
    """switch_cost: each candidate's merit falls by the price of its one change (to 0 where the
    price exceeds the saving), and "switch now" needs the saving net of it."""
    fleet = _settled_fleet(SATURATED)
    cfg = AdvisorConfig(window=30.0, step=0.05, rate=10.0)
    free = Advisor(SATURATED, STRAIGHT, cfg).solve(fleet.t, fleet.positions, 2)
    assert free.best == 1 and free.switch_now
    price = 0.5 * free.merits[1]
    priced = Advisor(SATURATED, STRAIGHT, AdvisorConfig(
        window=30.0, step=0.05, rate=10.0, switch_cost=price)).solve(fleet.t, fleet.positions, 2)
    assert priced.tau[1] == free.tau[1]          # a constant price does not move the optimum
    assert priced.merits[1] == pytest.approx(free.merits[1] - price, rel=1e-12)
    assert priced.candidate_costs[1] == pytest.approx(free.candidate_costs[1] + price, rel=1e-12)
    assert priced.best == 1 and priced.switch_now
    dear = Advisor(SATURATED, STRAIGHT, AdvisorConfig(
        window=30.0, step=0.05, rate=10.0, switch_cost=2.0 * free.merits[1])).solve(
        fleet.t, fleet.positions, 2)
    assert dear.best is None and not dear.switch_now
    assert all(m == 0.0 for m in dear.merits.values())


def test_a_second_change_must_pay_for_itself():
    """With two switches allowed, a price on each change keeps a two-change sequence only
    while its second change saves more than the price (survey at 90 s, leader 2: (2, 3, 1)
    beats (2, 3) when changes are free)."""
    path = MissionPath.builtin("survey")
    fleet = PlanarFleet(SATURATED, path, [[0.0, 0.0], [-60.0, 30.0], [-60.0, -30.0]])
    for _ in range(900):
        fleet.step(0.1, leader=1)

    def solve(switches, price=0.0):
        cfg = AdvisorConfig(window=30.0, step=0.05, rate=10.0, max_switches=switches,
                            switch_cost=price)
        return Advisor(SATURATED, path, cfg).solve(fleet.t, fleet.positions, 2)

    one, two = solve(1), solve(2)
    assert two.sequences[3] == (2, 3, 1)
    gain = one.candidate_costs[3] - two.candidate_costs[3]    # what the second change saves
    assert gain > 1000.0
    cheap = solve(2, 0.5 * gain)
    assert cheap.sequences[3] == (2, 3, 1)
    assert cheap.candidate_costs[3] == pytest.approx(two.candidate_costs[3] + gain, rel=1e-9)
    dear = solve(2, 2.0 * gain)
    assert dear.sequences[3] == (2, 3)
    assert dear.candidate_costs[3] == pytest.approx(one.candidate_costs[3] + 2.0 * gain,
                                                    rel=1e-9)


def test_above_its_wind_limit_the_advisor_says_no_advice():
    """max_wind: in a stronger wind estimate the advisor withholds (no best, no "switch now",
    a reason), with the merits it computed all the same; in a lighter one it advises as
    without the limit, bit for bit."""
    params = FormationParams(speed_limit=30.0, feed_forward=0.6)
    fleet = _settled_fleet(params)

    def solve(max_wind, wind):
        cfg = AdvisorConfig(window=30.0, step=0.05, rate=10.0, max_wind=max_wind)
        return Advisor(params, STRAIGHT, cfg).solve(fleet.t, fleet.positions, 2, wind=wind)

    free = solve(None, (3.0, -4.0))          # 5 m/s
    assert free.best is not None and free.withheld is None
    held = solve(4.0, (3.0, -4.0))
    assert held.best is None and not held.switch_now and held.switch_in is None
    assert held.withheld == "no advice: wind 5.0 m/s above 4 m/s"
    assert held.merits == free.merits and held.tau == free.tau
    light = solve(6.0, (3.0, -4.0))
    assert (light.best, light.switch_now, light.merits, light.withheld) == (
        free.best, free.switch_now, free.merits, None)
