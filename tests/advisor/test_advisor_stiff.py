"""Advisor numerics where the law is stiff: the paper's unit gains, km spreads, N = 20.

Every update must give finite predictions, costs and merits (no "non-finite costate" from a
step or a coarse costate beyond RK4's stability bound), and the suggestion must be the one a
brute-force scan of the switching time finds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.advisor import Advisor, AdvisorConfig
from cosim.formation import FormationModel, FormationParams, PlanarFleet
from cosim.mission import MissionPath
from cosim.timing.system import RK4_STABLE, grid_args

SURVEY = MissionPath.builtin("survey")
STRAIGHT = MissionPath.from_waypoints([(0, 0), (30000, 0)], speed=22.0)
#: the paper's gains (§IV-A: x_l' = p - x_l, unit consensus gain) with the default spacing
PAPER = {"k": 60.0, "k_p": 1.0, "k_c": 1.0}
#: the model the JSBSim runner gives the advisor: saturated at 25.5 m/s, feed-forward 0.6
JSBSIM_MODEL = {"speed_limit": 25.5, "feed_forward": 0.6}
DEFAULT_CFG = {"window": 30.0, "step": 0.05, "rate": 10.0}
BUILTIN_CFG = {"window": 30.0, "step": 0.1, "far_step": 0.3, "near": 5.0, "rate": 10.0}
TRIANGLE = [[0.0, 0.0], [-60.0, 30.0], [-60.0, -30.0]]


def _finite(s) -> bool:
    vals = [s.stay_cost, *s.merits.values(), *s.tau.values(), *s.candidate_costs.values()]
    return all(math.isfinite(v) for v in vals) and all(
        np.all(np.isfinite(p.positions)) for p in s.predictions.values())


def _fly(params, path, positions, cfg, ticks, designate=None, max_step=0.002):
    """Updates at 10 Hz along the planar truth (leader 1; ``designate`` = (tick, leader)):
    the suggestions, each checked finite."""
    fleet = PlanarFleet(params, path, positions, max_step=max_step)
    adv = Advisor(params, path, AdvisorConfig(**cfg))
    leader = 1
    out = []
    for k in range(ticks):
        if designate is not None and k == designate[0]:
            leader = designate[1]
        s = adv.update(fleet.t, fleet.positions, leader)
        assert _finite(s), (k, s)
        out.append((s, fleet.positions.copy()))
        fleet.step(0.1, leader)
    return adv, out


@pytest.mark.parametrize("model", [{}, JSBSIM_MODEL], ids=["paper-law", "jsbsim-model"])
@pytest.mark.parametrize("cfg", [DEFAULT_CFG, BUILTIN_CFG], ids=["default", "builtin-grid"])
def test_paper_gains_every_update_is_finite(model, cfg):
    """k_p = k_c = 1: the followers' modes reach |lambda| ~ 150-180 1/s, so the step is split
    to 0.01 s and the coarse costates (4 and 2 grid steps) must shrink with it; a pilot
    action at 1 s restarts phase 1 with vehicle 2 leading."""
    params = FormationParams(**PAPER, **model)
    adv, out = _fly(params, SURVEY, TRIANGLE, cfg, 20, designate=(10, 2))
    for s, pos in out:
        r = adv.model.stiffness(adv.model.mode(s.leader), pos.ravel(), s.t)
        assert s.step * r <= RK4_STABLE * (1 + 1e-12) or s.step < cfg["step"]
    if not model:  # the paper's law is stiff everywhere near the triangle: split every tick
        assert all(s.step < cfg["step"] for s, _ in out)


def test_paper_gains_suggestion_matches_a_brute_force_scan():
    """Vehicles 2 and 3 behind leader 1 at the paper's gains, vehicle 2 just designated.
    solve() (on the split step, 0.01 s) and the next update() give the merits and switching
    times of a dense scan of the switching time on a 5x finer step (0.002 s: the model well
    resolved; at 0.01 s the discrete cost has kinks at the grid nodes that a scan misses)."""
    params = FormationParams(**PAPER)
    fleet = PlanarFleet(params, STRAIGHT, TRIANGLE, max_step=0.002)
    for _ in range(200):
        fleet.step(0.1, 1)
    cfg = AdvisorConfig(window=10.0, step=0.05)
    adv = Advisor(params, STRAIGHT, cfg)
    t, x = fleet.t, fleet.positions.ravel().copy()
    s = adv.solve(t, fleet.positions, 2)
    assert _finite(s) and s.step == pytest.approx(0.01)
    model = FormationModel(params, STRAIGHT, 3)
    system = model.system()
    h = s.step / 5
    stay = system.evaluate([model.mode(2)], [], x, t, t + cfg.window, h, order=0).cost
    assert s.stay_cost == pytest.approx(stay, rel=1e-6)
    grid = t + np.linspace(0.0, cfg.window, 2001)
    merits = {}
    for j in (1, 3):
        seq = [model.mode(2), model.mode(j)]
        costs = np.array([system.evaluate(seq, [g], x, t, t + cfg.window, h, order=0).cost
                          for g in grid])
        k = int(np.argmin(costs))
        merits[j] = max(0.0, stay - costs[k])
        assert s.merits[j] == pytest.approx(merits[j], abs=1e-4 * stay)
        if merits[j] > 1e-3 * stay:  # tau is only defined where switching matters
            assert abs(s.tau[j] - grid[k]) <= 0.01, (j, s.tau[j], grid[k])
    best = max(merits, key=merits.__getitem__)
    assert merits[best] > 0.01 * stay and s.best == best
    fleet.step(0.1, 2)
    u = adv.update(fleet.t, fleet.positions, 2)
    assert _finite(u) and u.phase == 2 and u.best == best


def test_a_blown_up_prediction_is_retried_with_half_the_step(monkeypatch):
    """The retry halves the step the stiffness split chose (it used to take the larger of
    the split and the retry's divisor: the same step again at the paper's gains)."""
    params = FormationParams(**PAPER)
    adv = Advisor(params, STRAIGHT, AdvisorConfig(window=10.0, step=0.05))
    first = adv.update(0.0, TRIANGLE, 1)
    assert first.step == pytest.approx(0.01)  # split 5 at r ~ 215 1/s
    real = adv._system.evaluate

    def blows_up_at_the_first_step(seq, tau, x0, t0, tf, step, **kw):
        if grid_args(step)[0] == first.step:
            raise ValueError("non-finite state or cost during integration at t = 1 s")
        return real(seq, tau, x0, t0, tf, step, **kw)

    monkeypatch.setattr(adv._system, "evaluate", blows_up_at_the_first_step)
    u = adv.update(0.1, TRIANGLE, 1)
    assert u.step == first.step / 2 and _finite(u)


@pytest.mark.parametrize(("model", "n"), [({}, 3), (JSBSIM_MODEL, 5), (PAPER, 3)],
                         ids=["paper-law-3", "jsbsim-model-5", "paper-gains-3"])
def test_km_spread_every_update_is_finite(model, n):
    """Vehicles 1-2.5 km apart on the built-in grid: the paper's law collapses them within a
    second (|lambda| in the thousands at the start), the saturated one flies them in at 25.5
    m/s."""
    pos = np.array([[0.0, 0.0], [-1500.0, 800.0], [-2500.0, -1200.0], [900.0, -1600.0],
                    [1600.0, 1000.0]])[:n]
    _fly(FormationParams(**model), SURVEY, pos, BUILTIN_CFG, 15,
         max_step=0.0005 if model else 0.002)


@pytest.mark.parametrize("spread", [300.0, 2000.0])
@pytest.mark.parametrize("gains", [{}, PAPER], ids=["default-gains", "paper-gains"])
def test_twenty_vehicles_every_update_is_finite(gains, spread):
    """N = 20 on the JSBSim runner's model and the built-in grid, scattered over 0.6 and 4 km."""
    pos = np.random.default_rng(3).uniform(-spread, spread, (20, 2))
    _fly(FormationParams(**gains, **JSBSIM_MODEL), SURVEY, pos, BUILTIN_CFG, 4)
