"""Advisor numerics: brute force (behaviour 6), phase-2 tracking (behaviour 5), bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.advisor import Advisor, AdvisorConfig
from cosim.formation import FormationModel, FormationParams, PlanarFleet
from cosim.mission import MissionPath
from cosim.timing import newton_step

SURVEY = MissionPath.builtin("survey")
STRAIGHT = MissionPath.from_waypoints([(0, 0), (30000, 0)], speed=22.0)
SAT = FormationParams(speed_limit=30.0)


def _fleet_at(params, path, t_end, leader=1, dt=0.1):
    fleet = PlanarFleet(params, path, [[0.0, 0.0], [-60.0, 30.0], [-60.0, -30.0]])
    while fleet.t < t_end - 1e-9:
        fleet.step(dt, leader)
    return fleet


def _states():
    """(params, path, t, positions, leader): interior optimum, switch-now, excursion, paper."""
    out = []
    f = _fleet_at(SAT, SURVEY, 365.0)  # the end of the survey: tau* inside the window
    out.append((SAT, SURVEY, f.t, f.positions, 1))
    f = _fleet_at(SAT, STRAIGHT, 40.0)  # Fig. 4: vehicle 2 (behind) just designated
    out.append((SAT, STRAIGHT, f.t, f.positions, 2))
    f = _fleet_at(FormationParams(), SURVEY, 70.0)  # paper model, loose formation near a turn
    pos = f.positions + np.array([[0.0, 0.0], [-40.0, 25.0], [30.0, -60.0]])
    out.append((FormationParams(), SURVEY, f.t, pos, 3))
    return out


@pytest.mark.parametrize("case", range(3))
def test_merit_and_tau_match_dense_grid_search(case):
    """Behaviour 6: solve() and the next update() agree with brute force on the same cost."""
    params, path, t, pos, leader = _states()[case]
    cfg = AdvisorConfig(window=30.0, step=0.1)
    adv = Advisor(params, path, cfg)
    s = adv.solve(t, pos, leader)
    model = FormationModel(params, path, 3)
    system = model.system()
    x = pos.ravel()
    grid = t + np.arange(0.0, cfg.window + 1e-9, cfg.step)
    stay = system.evaluate([model.mode(leader)], [], x, t, t + cfg.window, cfg.step, order=0)
    assert s.stay_cost == pytest.approx(stay.cost, rel=1e-12)
    for j in (1, 2, 3):
        if j == leader:
            assert s.merits[j] == 0.0 and j not in s.tau
            continue
        seq = [model.mode(leader), model.mode(j)]
        costs = np.array([system.evaluate(seq, [g], x, t, t + cfg.window, cfg.step,
                                          order=0).cost for g in grid])
        k = int(np.argmin(costs))
        # refine around the grid's best with a 100x finer grid: the continuous optimum
        fine = np.linspace(grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)], 41)
        fcosts = np.array([system.evaluate(seq, [g], x, t, t + cfg.window, cfg.step,
                                           order=0).cost for g in fine])
        kf = int(np.argmin(fcosts))
        assert s.candidate_costs[j] <= fcosts[kf] + 1e-9 * stay.cost
        assert s.candidate_costs[j] >= fcosts[kf] - 1e-7 * stay.cost
        merit = max(0.0, stay.cost - fcosts[kf])
        assert s.merits[j] == pytest.approx(merit, abs=1e-7 * stay.cost)
        if merit > 1e-4 * stay.cost:  # tau is only defined where switching matters
            cell = fine[1] - fine[0]
            assert abs(s.tau[j] - fine[kf]) <= 2 * cell, (j, s.tau[j], fine[kf])
    best = max((j for j in s.merits), key=lambda j: s.merits[j])
    if s.merits[best] > 0:
        assert s.best == best
    # one on-line step later (phase 2) the answer is still the brute-force one
    t2 = t + 0.1
    fleet = PlanarFleet(params, path, pos, t0=t)
    fleet.step(0.1, leader)
    u = adv.update(t2, fleet.positions, leader)
    assert u.phase == 2
    x2 = fleet.positions.ravel()
    for j in u.tau:
        seq = [model.mode(leader), model.mode(j)]
        costs = np.array([system.evaluate(seq, [g], x2, t2, t2 + cfg.window, cfg.step,
                                          order=0).cost
                          for g in np.clip(t2 + grid - t, t2, t2 + cfg.window)])
        assert u.candidate_costs[j] >= costs.min() - 1e-6 * u.stay_cost
        assert u.candidate_costs[j] <= costs.min() + 1e-5 * u.stay_cost


@pytest.mark.parametrize(("step", "rate"), [(0.1, 2.0), (0.05, 10.0)])
def test_phase2_tracking_agrees_with_full_resolve(step, rate):
    """Behaviour 5: one Newton step per tick keeps tau within 0.05 s of a full re-solve."""
    params = SAT
    # at 345 s no switch helps inside the window; from about 360 s (the path ends at 387 s)
    # switching to a follower does: mode insertion must bring the candidates in by itself
    fleet = _fleet_at(params, SURVEY, 345.0)
    cfg = AdvisorConfig(window=30.0, step=step, rate=rate)
    adv = Advisor(params, SURVEY, cfg)
    s = adv.solve(fleet.t, fleet.positions, 1)
    assert s.best is None
    worst = 0.0
    checked = 0
    every = round(2.0 * rate)
    for k in range(round(30 * rate)):  # 30 s, checked against a full re-solve every 2 s
        fleet.step(1.0 / rate, 1)
        s = adv.update(fleet.t, fleet.positions, 1)
        assert s.phase == 2
        if k % every != every - 1:
            continue
        ref = Advisor(params, SURVEY, cfg).solve(fleet.t, fleet.positions, 1)
        for j in (2, 3):
            if ref.merits[j] > 1e-3 * ref.stay_cost:
                worst = max(worst, abs(s.tau[j] - ref.tau[j]))
                checked += 1
            assert s.merits[j] == pytest.approx(ref.merits[j], abs=1e-4 * ref.stay_cost)
    assert checked >= 12  # the optimum was inside the window for half of the run
    assert worst <= 0.05, worst


def test_two_switch_candidates_never_worse():
    params, path, t, pos, leader = _states()[2]
    one = Advisor(params, path, AdvisorConfig(window=20.0, step=0.1)).solve(t, pos, leader)
    two = Advisor(params, path, AdvisorConfig(window=20.0, step=0.1, max_switches=2)).solve(
        t, pos, leader)
    for j in one.tau:
        assert two.merits[j] >= one.merits[j] - 1e-6 * one.stay_cost
        assert two.sequences[j][:2] == (leader, j)
        assert len(two.sequences[j]) in (2, 3)
    # and on-line: phase-2 steps on the two-switch sequences keep their cost no worse
    adv = Advisor(params, path, AdvisorConfig(window=20.0, step=0.1, max_switches=2))
    adv.solve(t, pos, leader)
    fleet = PlanarFleet(params, path, pos, t0=t)
    for _ in range(3):
        fleet.step(0.1, leader)
        u = adv.update(fleet.t, fleet.positions, leader)
        assert u.phase == 2
        for j, cost in u.candidate_costs.items():
            assert cost <= u.stay_cost * (1 + 1e-6)
            assert len(u.sequences[j]) in (2, 3) and u.sequences[j][:2] == (leader, j)


@pytest.mark.parametrize("speed_limit", [None, 30.0])
def test_plain_and_compiled_paths_agree(speed_limit):
    """Compiled kernels (analytic f_xx, saturated too) against plain callables (the engine
    differences their Jacobian for f_xx)."""
    model = FormationModel(FormationParams(speed_limit=speed_limit), SURVEY, 3)
    # with the saturation on, the commands here (36, 41, 20 m/s unsaturated) are in its knee
    x = np.array([10.0, 5.0, -50.0, 40.0, -55.0, -20.0])
    args = ([0, 1, 2], [1.5, 3.0], x, 0.0, 5.0, 0.1)
    a = model.system().evaluate(*args)
    b = model.plain_system().evaluate(*args)
    assert a.cost == pytest.approx(b.cost, rel=1e-12)
    np.testing.assert_allclose(a.gradient, b.gradient, rtol=1e-10)
    np.testing.assert_allclose(a.hessian, b.hessian, rtol=1e-6,
                               atol=1e-9 * np.abs(b.hessian).max())


def test_restarts_phase1_on_pilot_actions():
    fleet = _fleet_at(SAT, STRAIGHT, 30.0)
    adv = Advisor(SAT, STRAIGHT, AdvisorConfig(window=20.0, step=0.1))
    assert adv.solve(fleet.t, fleet.positions, 1).phase == 1
    t = fleet.t
    assert adv.update(t + 0.1, fleet.positions, 1).phase == 2
    assert adv.update(t + 0.2, fleet.positions, 2).phase == 1  # new leader
    v = [0.0, 22.0]
    assert adv.update(t + 0.3, fleet.positions, 2, pilot_velocity=v).phase == 1  # take manual
    s = adv.update(t + 0.4, fleet.positions, 2, pilot_velocity=[5.0, 20.0])
    assert s.pilot_flown and s.leader == 2
    assert adv.update(t + 0.5, fleet.positions, 2).phase == 1  # released


def test_predictions_for_display():
    params, path, t, pos, leader = _states()[1]
    s = Advisor(params, path, AdvisorConfig(window=20.0, step=0.05, prediction_step=1.0)).solve(
        t, pos, leader)
    assert set(s.predictions) == {1, 2, 3}
    for p in s.predictions.values():
        assert p.positions.shape == (p.times.size, 3, 2)
        assert p.times[0] == pytest.approx(t) and p.times[-1] == pytest.approx(t + 20.0)
        np.testing.assert_allclose(p.positions[0], pos)
    # the stay prediction is the planar model's own future
    fleet = PlanarFleet(params, path, pos, t0=t)
    fleet.step(5.0, leader)
    stay = s.predictions[leader]
    k = int(np.argmin(np.abs(stay.times - (t + 5.0))))
    np.testing.assert_allclose(stay.positions[k], fleet.positions, atol=1e-3)
    assert Advisor(params, path, AdvisorConfig(prediction_step=None)).solve(
        t, pos, leader).predictions == {}


@pytest.mark.parametrize(("kwargs", "pattern"), [
    (dict(window=0.0), "window must be"), (dict(window=-3.0), "window must be"),
    (dict(rate=0.0), "rate must be"), (dict(rate=-1.0), "rate must be"),
    (dict(step=0.0), "step must be"), (dict(step=10.0), "step must be"),
    (dict(threshold=-0.1), "threshold must be"), (dict(hysteresis=1.5), "hysteresis must be"),
    (dict(max_switches=3), "max_switches must be 1 or 2"),
    (dict(max_switches=0), "max_switches must be an integer"),
    (dict(costate_step=0.0), "costate_step must be"),
    (dict(costate_step=float("nan")), "costate_step must be"),
])
def test_bad_config(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        AdvisorConfig(**kwargs)
    with pytest.raises(TypeError):
        AdvisorConfig(windw=3.0)  # unknown keyword


def test_bad_calls():
    adv = Advisor(FormationParams(), STRAIGHT, AdvisorConfig(window=10.0, step=0.1))
    pos = np.array([[0.0, 0.0], [-60.0, 30.0], [-60.0, -30.0]])
    with pytest.raises(ValueError, match=r"leader must be a vehicle id in 1\.\.3, got 4"):
        adv.update(0.0, pos, 4)
    with pytest.raises(ValueError, match=r"leader must be a vehicle id in 1\.\.3, got 0"):
        adv.solve(0.0, pos, 0)
    with pytest.raises(ValueError, match="positions must be an"):
        adv.update(0.0, pos.ravel(), 1)
    with pytest.raises(ValueError, match="pilot_velocity must be"):
        adv.update(0.0, pos, 1, pilot_velocity=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="t must be a finite"):
        adv.update(float("nan"), pos, 1)
    adv.update(0.0, pos, 1)
    with pytest.raises(ValueError, match="started with 3"):
        adv.update(0.1, np.vstack([pos, [[-120.0, 0.0]]]), 1)
    with pytest.raises(ValueError, match="k must be"):
        FormationParams(k=0.0)
    model = FormationModel(FormationParams(), STRAIGHT, 3)
    with pytest.raises(ValueError, match=r"leader sequence \[1, 2, 5\]: entry 3"):
        model.sequence([1, 2, 5])
    with pytest.raises(ValueError, match="params must be FormationParams"):
        Advisor({"k": 60.0}, STRAIGHT)


@pytest.mark.parametrize("n", [2, 5])
def test_other_team_sizes(n):
    """N = 2 (one candidate) and N = 5 (four): a follower designated leader gets sent back."""
    params = FormationParams()
    start = np.array([[0.0, 0.0], [-60.0, 30.0], [-60.0, -30.0], [-120.0, 0.0],
                      [-110.0, 50.0]])[:n]
    fleet = PlanarFleet(params, STRAIGHT, start, max_step=0.01)
    for _ in range(400):
        fleet.step(0.1, 1)
    back = int(np.argmin(fleet.positions[:, 0])) + 1
    s = Advisor(params, STRAIGHT, AdvisorConfig(window=20.0, step=0.1)).solve(
        fleet.t, fleet.positions, back)
    assert set(s.merits) == set(range(1, n + 1)) and set(s.tau) == set(range(1, n + 1)) - {back}
    assert s.best is not None and s.best != back and s.merits[s.best] > 0
    assert s.predictions[back].positions.shape[1:] == (n, 2)


def test_stiff_spread_formation_gets_a_finer_step():
    """Vehicles 1-2 km apart make the follower law stiff: the configured step would blow up."""
    params = FormationParams()
    pos = np.array([[0.0, 0.0], [-1500.0, 800.0], [900.0, -1200.0], [-400.0, -1800.0],
                    [1600.0, 1000.0]])
    cfg = AdvisorConfig(window=10.0, step=0.1)
    model = FormationModel(params, STRAIGHT, 5)
    with pytest.raises(ValueError, match="non-finite"):
        model.system().evaluate([0], [], pos.ravel(), 0.0, 10.0, cfg.step, order=0)
    adv = Advisor(params, STRAIGHT, cfg)
    s = adv.solve(0.0, pos, 1)
    assert s.step < cfg.step
    assert np.isfinite(s.stay_cost) and all(np.isfinite(v) for v in s.merits.values())
    u = adv.update(0.1, pos, 1)
    assert u.step < cfg.step and np.isfinite(u.stay_cost)
    # once settled, the configured step is used again
    fleet = PlanarFleet(params, STRAIGHT, pos, max_step=0.002)
    for _ in range(300):
        fleet.step(0.1, 1)
    assert adv.update(fleet.t, fleet.positions, 1).step == cfg.step


def test_coarse_costate_newton_steps_track_like_the_exact_ones():
    """The on-line Newton steps on the coarse costate's derivatives (the default) and on the
    exact ones (costate_step=None) give the same suggestions along a run: the same best
    vehicle, tau within 0.01 s, merits within 1e-5 of the cost of staying."""
    fleet = _fleet_at(SAT, SURVEY, 362.0)
    runs = {}
    for cs in (0.2, None):
        adv = Advisor(SAT, SURVEY, AdvisorConfig(window=30.0, step=0.05, costate_step=cs))
        f = PlanarFleet(SAT, SURVEY, fleet.positions, t0=fleet.t)
        out = [adv.solve(f.t, f.positions, 1)]
        for _ in range(100):  # 10 s at 10 Hz
            f.step(0.1, 1)
            out.append(adv.update(f.t, f.positions, 1))
        runs[cs] = out
    inside = 0
    for a, b in zip(runs[0.2], runs[None], strict=True):
        assert a.best == b.best
        for j in (2, 3):
            assert a.merits[j] == pytest.approx(b.merits[j], abs=1e-5 * b.stay_cost)
            assert a.tau[j] == pytest.approx(b.tau[j], abs=0.01)
            inside += b.tau[j] < b.window[1] - 1e-6
    assert inside > 150  # the optima were inside the window most of the time (202 of 202)


def test_switch_held_at_now_costs_a_forward_pass_and_stays_right():
    """A switch held at "now" by the window start (Fig. 4: the pilot ignores "back to vehicle
    1") has its gradient re-checked only every few updates, its cost evaluated at every one:
    fewer derivative passes, and wherever a candidate has been held for two updates, the
    exact gradient there says the constraint holds it (dJ/dtau > 0: later costs more)."""
    fleet = _fleet_at(FormationParams(), STRAIGHT, 40.0)
    adv = Advisor(FormationParams(), STRAIGHT,
                  AdvisorConfig(window=30.0, step=0.1, prediction_step=None))
    leader = 2
    s = adv.update(fleet.t, fleet.positions, leader)
    assert s.best == 1 and s.switch_now
    system = adv._system
    passes = {"derivatives": 0, "cost": 0}
    evaluate = system.evaluate

    def counting(*args, **kw):
        passes["cost" if kw.get("order", 2) == 0 else "derivatives"] += 1
        return evaluate(*args, **kw)

    system.evaluate = counting
    held_for = {1: 0, 3: 0}
    checked = 0
    for _ in range(30):   # 3 s; vehicle 1's merit lasts about 2 s
        fleet.step(0.1, leader)
        s = adv.update(fleet.t, fleet.positions, leader)
        x = fleet.positions.ravel()
        for j in (1, 3):
            held_for[j] = held_for[j] + 1 if s.tau[j] == s.t else 0
            if held_for[j] >= 2:
                ev = evaluate([adv.model.mode(leader), adv.model.mode(j)], [s.t], x, s.t,
                              s.window[1], s.step, order=1)
                assert ev.gradient[0] > 0.0, (s.t, j)
                checked += 1
    assert checked >= 25
    # 30 updates x (the stay + 2 candidates); without the screening 60 derivative passes
    assert passes["derivatives"] <= 45, passes


def test_a_long_newton_step_is_shortened_until_the_cost_decreases():
    """Where the cost is not convex along tau an undamped Newton step overshoots (here from
    28 s into the window to 17 s, past the minimum at 25.6 s, raising the cost); the
    advisor's on-line step backtracks (Armijo) and lands closer, at a lower cost."""
    params, path, t, pos, leader = _states()[0]
    adv = Advisor(params, path, AdvisorConfig(window=30.0, step=0.05))
    best = adv.solve(t, pos, leader).tau[2]
    # put candidate 2 where the raw step overshoots, as if it came in from elsewhere
    seq = next(s for s in adv._seqs if s.target == 2)
    start = t + 28.0
    seq.tau = np.array([start])
    seq.step_norm = math.inf
    system, x, hi = adv._system, pos.ravel(), t + 30.0

    def cost(tau):
        return system.evaluate(seq.modes, [tau], x, t, hi, 0.05, order=0).cost

    raw = newton_step(system, seq.modes, [start], x, t, hi, 0.05)
    assert cost(raw.tau[0]) > cost(start) + 1e3       # the undamped step: 1.5e4 m^2 s worse
    s = adv.update(t, pos, leader)                     # the same tick: the same window
    assert cost(s.tau[2]) < cost(start)
    assert abs(s.tau[2] - best) < abs(start - best)


def test_suggestion_and_prediction_records_are_complete_and_frozen():
    # they are built without the dataclass __init__ (as the engine's Evaluation): every field
    # must be there, equal to what the constructor gives, and not writable
    import dataclasses

    from cosim.advisor import Prediction, Suggestion

    params, path, t, pos, leader = _states()[1]
    s = Advisor(params, path, AdvisorConfig(window=20.0)).solve(t, pos, leader)
    for rec, cls in [(s, Suggestion), *((p, Prediction) for p in s.predictions.values())]:
        values = {f.name: getattr(rec, f.name) for f in dataclasses.fields(cls)}
        assert set(vars(rec)) == set(values)
        assert repr(cls(**values)) == repr(rec)
        with pytest.raises(dataclasses.FrozenInstanceError):
            rec.t = 0.0 if cls is Suggestion else rec.times
