"""The formation model in a wind: air-relative speed limit, zero wind = no wind, the estimate.

The derivatives with a wind are checked against finite differences with the others
(test_formation_model.py, parametrised by ``wind``).
"""

from __future__ import annotations

import numpy as np
import pytest

from cosim.advisor import Advisor, AdvisorConfig
from cosim.formation import FormationModel, FormationParams, wind_estimate
from cosim.formation.layout import _WE, _WN
from cosim.mission import MissionPath

PATH = MissionPath.from_waypoints([(0, 0), (3000, 0), (3000, 2000), (0, 2000)], speed=22.0,
                                  turn_radius=200.0)
V = 25.0


def _sat(u):
    """sat(u) = u / (1 + (|u| / V)^8)^(1/8) (cosim.formation.saturation), rows of u."""
    r = np.linalg.norm(u, axis=-1, keepdims=True) / V
    return u / (1.0 + r ** 8) ** 0.125


def _states(rng, n, spread=300.0):
    return rng.normal(0.0, spread, 2 * n) + np.tile(PATH.position(100.0), n)


@pytest.mark.parametrize("feed_forward", [0.0, 0.6])
def test_ground_velocity_is_wind_plus_the_air_velocity_saturated(feed_forward):
    """Every vehicle flies w + sat(u - w), u its command (the leader's k_p (p - x), a
    follower's consensus term plus c times the leader's ground velocity): the air-relative
    speed stays below V, the ground speed reaches V + |w| downwind."""
    rng = np.random.default_rng(3)
    n = 4
    w = np.array([6.0, -4.0])
    raw = FormationModel(FormationParams(), PATH, n)   # the paper's law: the commands
    wind = FormationModel(FormationParams(speed_limit=V, feed_forward=feed_forward,
                                          wind=tuple(w)), PATH, n)
    for m in (raw, wind):
        m.set_pilot_velocity([5.0, -18.0])
    fastest = 0.0
    for mode in range(wind.n_modes):
        x = _states(rng, n)
        t = rng.uniform(0.0, 300.0)
        lead = mode % n
        got = wind.f(mode, x, t).reshape(-1, 2)
        u = raw.f(mode, x, t).reshape(-1, 2)
        v_lead = got[lead] if mode < n else np.array([5.0, -18.0])
        want = w + _sat(u + feed_forward * v_lead - w)
        if mode < n:
            want[lead] = w + _sat(u[lead] - w)
        else:
            want[lead] = v_lead   # the pilot's velocity is flown as it is
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-10)
        air = np.linalg.norm(np.delete(got, lead, axis=0) - w, axis=1)
        assert np.all(air <= V * (1 + 1e-12))
        fastest = max(fastest, np.max(np.linalg.norm(got, axis=1)))
    assert fastest > V + 0.5 * np.linalg.norm(w)


@pytest.mark.parametrize("feed_forward", [0.0, 0.6])
def test_zero_wind_is_the_model_without_wind_and_the_paper_model_ignores_it(feed_forward):
    """With the wind at zero the saturated kernels are today's model, sat(u) of every command,
    bit for bit against a model whose wind was set and cleared; without the speed limit a wind
    changes nothing at all (the commands are ground velocities)."""
    rng = np.random.default_rng(8)
    n = 3
    calm = FormationModel(FormationParams(speed_limit=V, feed_forward=feed_forward), PATH, n)
    cleared = FormationModel(FormationParams(speed_limit=V, feed_forward=feed_forward,
                                             wind=(4.0, 3.0)), PATH, n)
    cleared.set_wind((0.0, 0.0))
    np.testing.assert_array_equal(cleared.data, calm.data)
    raw = FormationModel(FormationParams(feed_forward=0.0), PATH, n)
    paper = FormationModel(FormationParams(feed_forward=feed_forward), PATH, n)
    paper_wind = FormationModel(FormationParams(feed_forward=feed_forward, wind=(9.0, -2.0)),
                                PATH, n)
    out_a = np.empty(2 * n)
    out_b = np.empty(2 * n)
    for mode in range(n):
        x = _states(rng, n)
        t = rng.uniform(0.0, 300.0)
        u = raw.f(mode, x, t).reshape(-1, 2)
        v_lead = _sat(u[mode])
        want = _sat(u + feed_forward * v_lead)
        want[mode] = v_lead
        np.testing.assert_allclose(calm.f(mode, x, t).reshape(-1, 2), want, rtol=1e-13,
                                   atol=1e-12)
        for name in ("rhs", "ft"):
            getattr(paper.kernel_set, name)(mode, x, t, paper.data, out_a)
            getattr(paper.kernel_set, name)(mode, x, t, paper_wind.data, out_b)
            np.testing.assert_array_equal(out_a, out_b)
        np.testing.assert_array_equal(paper.dfdx(mode, x, t), paper_wind.dfdx(mode, x, t))


def test_wind_estimate_is_the_mean_of_ground_minus_air_velocity():
    rng = np.random.default_rng(2)
    w = np.array([3.5, -6.0])
    heading = rng.uniform(0.0, 2 * np.pi, 5)
    tas = rng.uniform(19.0, 26.0, 5)
    air = np.stack([tas * np.sin(heading), tas * np.cos(heading)], axis=1)
    noise = rng.normal(0.0, 0.5, (5, 2))
    ground = air + w + noise
    got = wind_estimate(ground[:, 0], ground[:, 1], heading, tas)
    np.testing.assert_allclose(got, w + noise.mean(axis=0), rtol=1e-12)
    assert got.shape == (2,)


def test_the_advisor_predicts_in_the_wind_it_is_given():
    """update(wind=w) sets the model's wind for that update; None falls back on params.wind.
    A tailwind lets the leader's prediction reach p(t) sooner: a lower stay cost."""
    path = MissionPath.from_waypoints([(0, 0), (20000, 0)], speed=22.0)
    params = FormationParams(speed_limit=V, feed_forward=0.6)
    pos = np.array([[-400.0, 0.0], [-460.0, 30.0], [-460.0, -30.0]])
    cfg = AdvisorConfig(window=20.0, step=0.1, prediction_step=None)
    costs = {}
    for w in ((0.0, 0.0), (8.0, 0.0), (-8.0, 0.0)):
        adv = Advisor(params, path, cfg)
        costs[w] = adv.update(0.0, pos, 1, wind=np.array(w)).stay_cost
        np.testing.assert_array_equal(adv.model.data[_WE:_WN + 1], w)
        adv.update(0.1, pos, 1)
        assert tuple(adv.model.data[_WE:_WN + 1]) == params.wind
    assert costs[(8.0, 0.0)] < costs[(0.0, 0.0)] < costs[(-8.0, 0.0)]
    with pytest.raises(ValueError, match="wind must be a pair"):
        Advisor(params, path, cfg).update(0.0, pos, 1, wind=[1.0, 2.0, 3.0])


def test_the_runner_hands_the_advisor_the_fleets_wind_estimate(monkeypatch):
    """On JSBSim in a steady wind the advisor's updates get the fleet's estimate, close to the
    scenario's wind (the guidance's estimate neglects the sideslip); on the planar truth zero."""
    import cosim.advisor
    from cosim.runner import build
    from cosim.scenario import load_scenario

    got: dict[str, list] = {"jsbsim": [], "planar": []}

    class Recording(cosim.advisor.Advisor):
        fdm = "jsbsim"

        def update(self, t, positions, leader, pilot_velocity=None, wind=None):
            if wind is not None:   # None: the warm-up updates before the flight
                got[Recording.fdm].append(np.array(wind))
            return super().update(t, positions, leader, pilot_velocity, wind)

    monkeypatch.setattr(cosim.advisor, "Advisor", Recording)
    for fdm, wind in (("jsbsim", ["wind.east_mps=5.0", "wind.north_mps=-3.0"]),
                      ("planar", [])):
        Recording.fdm = fdm
        sc = load_scenario("advice-ignored", ["duration=30", f"fdm={fdm}",
                                              "advisor.threaded=false", *wind])
        assert build(sc, plot=False).run().status == "completed"
    w = np.array(got["jsbsim"])
    assert len(w) > 200
    # the sideslip it neglects biases it by a few tenths (median (5.03, -2.81) here)
    np.testing.assert_allclose(np.median(w, axis=0), [5.0, -3.0], atol=0.4)
    assert np.all(np.array(got["planar"]) == 0.0) and len(got["planar"]) > 200
