"""Formation model: analytic derivatives against finite differences, the paper's triangle."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cosim.formation import (
    FormationModel,
    FormationParams,
    PlanarFleet,
    formation_fxx,
    formation_fxx_sat,
    formation_velocity,
)
from cosim.mission import MissionPath

PATH = MissionPath.from_waypoints([(0, 0), (3000, 0), (3000, 2000), (0, 2000)], speed=22.0,
                                  turn_radius=200.0)


#: (speed_limit, min_airspeed): the paper's model, the saturation, the saturation with a
#: minimum airspeed (the JSBSim advisor's model)
LIMITS = [(None, None), (25.0, None), (25.0, 19.0)]


def _random_state(rng, n):
    return rng.normal(0.0, 80.0, 2 * n) + np.repeat([[500.0, 100.0]], n, axis=0).ravel()


@pytest.mark.parametrize("n", [2, 3, 5])
@pytest.mark.parametrize("speed_limit,min_airspeed", LIMITS)
@pytest.mark.parametrize("feed_forward", [0.0, 0.6])
@pytest.mark.parametrize("wind", [(0.0, 0.0), (7.0, -5.0)])
def test_jacobian_matches_central_differences(n, speed_limit, min_airspeed, feed_forward, wind):
    rng = np.random.default_rng(n)
    model = FormationModel(FormationParams(speed_limit=speed_limit, feed_forward=feed_forward,
                                           wind=wind, min_airspeed=min_airspeed), PATH, n)
    model.set_pilot_velocity([5.0, -18.0])
    h = 1e-5
    for mode in range(model.n_modes):
        x = _random_state(rng, n)
        t = rng.uniform(0, 300)
        jac = model.dfdx(mode, x, t)
        fd = np.empty_like(jac)
        for q in range(2 * n):
            e = np.zeros(2 * n)
            e[q] = h
            fd[:, q] = (model.f(mode, x + e, t) - model.f(mode, x - e, t)) / (2 * h)
        np.testing.assert_allclose(jac, fd, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("n", [2, 3, 6])
@pytest.mark.parametrize("speed_limit,min_airspeed", LIMITS)
@pytest.mark.parametrize("feed_forward", [0.0, 0.6])
@pytest.mark.parametrize("wind", [(0.0, 0.0), (7.0, -5.0)])
def test_vector_jacobian_product_is_v_times_the_jacobian(n, speed_limit, min_airspeed,
                                                         feed_forward, wind):
    rng = np.random.default_rng(n + 11)
    model = FormationModel(FormationParams(speed_limit=speed_limit, feed_forward=feed_forward,
                                           wind=wind, min_airspeed=min_airspeed), PATH, n)
    model.set_pilot_velocity([5.0, -18.0])
    for mode in range(model.n_modes):
        for spread in (80.0, 15.0):
            x = rng.normal(0.0, spread, 2 * n) + 500.0
            x[2:4] = x[0:2]  # two vehicles at one point: M = (|r| - k) I there
            t = rng.uniform(0, 300)
            v = rng.normal(size=2 * n)
            ref = v @ model.dfdx(mode, x, t)
            np.testing.assert_allclose(model.vjp(mode, x, t, v), ref, rtol=1e-12,
                                       atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("speed_limit,min_airspeed", LIMITS)
@pytest.mark.parametrize("spread", [80.0, 15.0, 2.0])
@pytest.mark.parametrize("feed_forward", [0.0, 0.6])
@pytest.mark.parametrize("wind", [(0.0, 0.0), (7.0, -5.0)])
def test_second_derivative_matches_central_differences(speed_limit, min_airspeed, spread,
                                                       feed_forward, wind):
    """lam . f_xx[u, v] against central differences of the analytic Jacobian, every mode.

    spread 80 m: most commands saturated (25 m/s); 15 m: in the knee and below it; 2 m
    (vehicles near p(t)): commands of a few m/s, where the minimum airspeed's lift is steep.
    """
    rng = np.random.default_rng(7)
    n = 4
    model = FormationModel(FormationParams(speed_limit=speed_limit, feed_forward=feed_forward,
                                           wind=wind, min_airspeed=min_airspeed), PATH, n)
    model.set_pilot_velocity([5.0, -18.0])
    fxx = model.kernels()["fxx"]
    assert fxx is (formation_fxx if speed_limit is None else formation_fxx_sat)
    h = 1e-5
    for mode in range(model.n_modes):
        for _ in range(3):
            x = rng.normal(0.0, spread, 2 * n) + np.tile(PATH.position(20.0), n)
            t = rng.uniform(0, 300) if spread > 50 else 20.0
            lam, u, v = rng.normal(size=(3, 2 * n))
            got = fxx(mode, x, t, model.data, lam, u, v)
            fd = lam @ (model.dfdx(mode, x + h * v, t)
                        - model.dfdx(mode, x - h * v, t)) @ u / (2 * h)
            assert got == pytest.approx(fd, rel=1e-6, abs=1e-8)
            # symmetric in (u, v)
            assert fxx(mode, x, t, model.data, lam, v, u) == pytest.approx(got, rel=1e-12,
                                                                           abs=1e-14)


@pytest.mark.parametrize("feed_forward", [0.0, 0.6])
@pytest.mark.parametrize("wind", [(0.0, 0.0), (7.0, -5.0)])
def test_time_derivative(feed_forward, wind):
    rng = np.random.default_rng(7)
    n = 4
    for speed_limit, min_airspeed in LIMITS:
        model = FormationModel(FormationParams(speed_limit=speed_limit, min_airspeed=min_airspeed,
                                               feed_forward=feed_forward, wind=wind), PATH, n)
        out = np.empty(2 * n)
        for mode in range(model.n_modes):
            x = _random_state(rng, n)
            t = 40.0 + 10 * mode  # straight legs and the first turn
            model.kernels()["ft"](mode, x, t, model.data, out)
            fd = (model.f(mode, x, t + 1e-5) - model.f(mode, x, t - 1e-5)) / 2e-5
            np.testing.assert_allclose(out, fd, atol=1e-6, rtol=1e-6)


def test_cost_is_centroid_distance_and_its_derivatives():
    rng = np.random.default_rng(3)
    n = 3
    model = FormationModel(FormationParams(), PATH, n)
    x = _random_state(rng, n)
    t = 55.0
    c = x.reshape(-1, 2).mean(axis=0)
    assert model.cost(x, t) == pytest.approx(0.5 * np.sum((c - PATH.position(t)) ** 2),
                                             rel=1e-12)
    h = 1e-4
    fd = np.array([(model.cost(x + h * e, t) - model.cost(x - h * e, t)) / (2 * h)
                   for e in np.eye(2 * n)])
    np.testing.assert_allclose(model.cost_grad(x, t), fd, rtol=1e-7, atol=1e-9)
    fdh = np.array([(model.cost_grad(x + h * e, t) - model.cost_grad(x - h * e, t)) / (2 * h)
                    for e in np.eye(2 * n)])
    np.testing.assert_allclose(model.cost_hess(x, t), fdh, rtol=1e-7, atol=1e-9)


def test_formation_settles_into_triangle_and_keeps_pace():
    """Issue 3 behaviour 1: every pairwise distance within 30 % of k, followers keep pace."""
    params = FormationParams()
    straight = MissionPath.from_waypoints([(0, 0), (20000, 0)], speed=22.0)
    # a loose, lopsided start: the followers are 150-250 m from where they will settle
    fleet = PlanarFleet(params, straight, [[0.0, 0.0], [-200.0, 150.0], [-100.0, -250.0]])
    for _ in range(1200):  # 120 s at 10 Hz
        fleet.step(0.1, leader=1)
    pos = fleet.positions
    d = [np.linalg.norm(pos[i] - pos[j]) for i, j in itertools.combinations(range(3), 2)]
    assert all(abs(di - params.k) <= 0.3 * params.k for di in d), d
    v = fleet.velocities(leader=1)
    np.testing.assert_allclose(v, np.tile([22.0, 0.0], (3, 1)), atol=0.05)
    # the leader trails p(t) by V / k_p; the followers sit behind it
    np.testing.assert_allclose(pos[0], straight.position(fleet.t) - [22.0 / 0.5, 0.0], atol=0.5)
    assert np.all(pos[1:, 0] < pos[0, 0] - 30.0)


def test_speed_saturation_caps_every_command():
    v_lim = 25.0
    params = FormationParams(speed_limit=v_lim)
    pos = np.array([[0.0, 0.0], [-900.0, 300.0], [-400.0, -500.0]])
    raw = formation_velocity(pos, 0.0, 1, FormationParams(), PATH)
    sat = formation_velocity(pos, 0.0, 1, params, PATH)
    assert np.max(np.linalg.norm(raw, axis=1)) > 1000.0
    assert np.max(np.linalg.norm(sat, axis=1)) <= v_lim * (1 + 1e-12)
    # direction kept, small speeds nearly unchanged
    raw, sat = raw[1:], sat[1:]  # the leader sits on p(0): zero command
    cosines = np.sum(raw * sat, axis=1) / np.linalg.norm(raw, axis=1) / np.linalg.norm(sat, axis=1)
    np.testing.assert_allclose(cosines, 1.0, atol=1e-12)
    # commands below 0.73 V are changed by less than 1 %
    near = np.array([[0.0, 0.0], [-60.0, 30.0], [-60.0, -30.0]])
    raw = formation_velocity(near, 0.0, 1, FormationParams(), PATH)[1:]
    assert 5.0 < np.linalg.norm(raw[0]) < 0.73 * v_lim
    np.testing.assert_allclose(formation_velocity(near, 0.0, 1, params, PATH)[1:], raw,
                               rtol=0.01)


def test_saturation_factor_is_the_eighth_root_it_stands_for():
    """sat(u) = g u with g = (1 + (r/V)^8)^(-1/8): up to V a polynomial, beyond it square
    roots; both within a few ulps of the closed form, also where they meet at r = V."""
    from cosim.formation.saturation import _sat_factor

    v_lim = 25.0
    r = np.concatenate([np.linspace(0.0, 1.6 * v_lim, 4001), v_lim * (1.0 + np.array(
        [-1e-15, 0.0, 1e-15]))])
    g = np.array([_sat_factor(0.6 * r_, 0.8 * r_, v_lim, 0.0)[0] for r_ in r])
    exact = (1.0 + (r / v_lim) ** 8) ** -0.125
    np.testing.assert_allclose(g, exact, rtol=4e-15, atol=0.0)


def test_minimum_airspeed_lift_and_its_derivatives():
    """sat(lift(u)) = G(|u|^2) u: its speed rises monotonically from 0 through about V_min to
    V; h = 2 G' and h2 = 4 G'' (the kernels' terms) against central differences in q."""
    from cosim.formation.saturation import _bounded

    v_lim, v_min = 25.5, 19.0
    r = np.linspace(0.0, 4.0 * v_lim, 2001)
    speed = np.array([r_ * _bounded(r_ * r_, v_lim, v_min)[0] for r_ in r])
    assert speed[0] == 0.0 and np.all(np.diff(speed) > 0.0)
    assert np.all(speed <= v_lim * (1 + 1e-12))
    assert np.all(speed[r >= 0.5 * v_min] >= 0.95 * v_min)
    # faster than the command up to V_min, and the upper bound still bounds it beyond
    assert np.all(speed[(r > 0.0) & (r <= v_min)] > r[(r > 0.0) & (r <= v_min)])
    assert speed[-1] > 0.999 * v_lim
    for q in (1e-3, 0.3, 4.0, 50.0, 361.0, 484.0, 650.0, 900.0, 1e4):
        d = 1e-5 * max(q, 1.0)
        _, h, h2 = _bounded(q, v_lim, v_min)
        gp, hp, _ = _bounded(q + d, v_lim, v_min)
        gm, hm, _ = _bounded(q - d, v_lim, v_min)
        assert h == pytest.approx((gp - gm) / d, rel=1e-7, abs=1e-13)
        assert h2 == pytest.approx((hp - hm) / d, rel=1e-6, abs=1e-13)


def test_minimum_airspeed_raises_slow_commands_in_the_air():
    """With V_min the air-relative velocity w + sat(lift(u - w)) - w of a slow command is
    raised towards V_min along the command, fast ones are left to the saturation; V_min needs
    a speed limit above it."""
    wind = (6.0, -2.0)
    sat = FormationParams(speed_limit=25.5, feed_forward=0.6, wind=wind)
    low = FormationParams(speed_limit=25.5, feed_forward=0.6, wind=wind, min_airspeed=19.0)
    # leader 32 m behind p(0) (16 m/s east, 10.2 m/s in the air); followers far off
    # (saturated)
    pos = np.array([[-32.0, 0.0], [-900.0, 300.0], [-700.0, -350.0]])
    a_sat = formation_velocity(pos, 0.0, 1, sat, PATH) - wind
    a_low = formation_velocity(pos, 0.0, 1, low, PATH) - wind
    s_sat = np.linalg.norm(a_sat, axis=1)
    s_low = np.linalg.norm(a_low, axis=1)
    assert s_sat[0] < 10.5 < 0.85 * 19.0 < s_low[0] <= 25.5
    # the leader's direction kept (the followers' commands carry its new velocity)
    assert a_sat[0] @ a_low[0] == pytest.approx(s_sat[0] * s_low[0], rel=1e-12)
    assert s_sat[1] > 25.0 and s_low[1] == pytest.approx(s_sat[1], rel=1e-3)
    assert np.all(s_low <= 25.5 * (1 + 1e-12))
    with pytest.raises(ValueError, match="needs a speed_limit above it"):
        FormationParams(min_airspeed=19.0)
    with pytest.raises(ValueError, match="needs a speed_limit above it"):
        FormationParams(speed_limit=18.0, min_airspeed=19.0)
    with pytest.raises(ValueError, match="min_airspeed must be None or a number > 0"):
        FormationParams(speed_limit=25.0, min_airspeed=0.0)


def _assert_same_evaluations(plain, table, seq, tau, x0, start, tf, step):
    """Both systems' evaluations (with the exact and the coarse costate) equal bit for bit."""
    for coarse in (0, 2):
        a = plain.evaluate(seq, tau, x0, start, tf, step, order=2, coarse=coarse)
        b = table.evaluate(seq, tau, x0, start, tf, step, order=2, coarse=coarse)
        assert a.cost == b.cost
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.gradient, b.gradient)
        np.testing.assert_array_equal(a.hessian, b.hessian)


@pytest.mark.parametrize("speed_limit", [None, 25.0])
def test_path_table_gives_the_same_results_bit_for_bit_and_is_used(speed_limit):
    """Evaluations on a tabulated grid (PATH turns on arcs from t ~ 130 s) equal those
    without the table bit for bit: cost, trajectory, gradient and Hessian, with a switch
    inside (its steps are off the grid), at a later start (no time in the table) and with a
    step the table cannot hold all of. A wrong table entry changes the result: it is read."""
    params = FormationParams(speed_limit=speed_limit, feed_forward=0.6)
    plain = FormationModel(params, PATH, 3).system()
    model = FormationModel(params, PATH, 3, path_table=2 * 200 + 3)
    table = model.system()
    x0 = _random_state(np.random.default_rng(5), 3)
    t0, tf = 128.0, 148.0
    model.tabulate_path(t0, t0 + 20.0, 0.1)
    cases = [(t0, [0], [], 0.1), (t0, [0, 2], [t0 + 7.33], 0.1), (t0 + 0.03, [1], [], 0.1),
             (t0, [2, 1], [t0 + 3.0], 0.025)]
    for start, seq, tau, h in cases:
        _assert_same_evaluations(plain, table, seq, tau, x0, start, tf, h)
    from cosim.formation.layout import _TB_HEAD
    from cosim.formation.table import _table_at

    tb = _table_at(model.data)
    assert model.data[tb] == 2 * 200 + 1           # every node and midpoint of the grid
    model.data[tb + _TB_HEAD + 403 + 4 * 50] += 1.0   # p(t0 + 2.5 s), east, off by 1 m
    assert table.evaluate([0], [], x0, t0, tf, 0.1, order=0).cost != \
        plain.evaluate([0], [], x0, t0, tf, 0.1, order=0).cost
    with pytest.raises(ValueError, match="tabulate_path"):
        model.tabulate_path(t0, t0, 0.1)


@pytest.mark.parametrize("speed_limit", [None, 25.5])
def test_path_table_of_a_coarsening_grid_gives_the_same_results(speed_limit):
    """The table of a grid that coarsens along the window ((0.1, 5, 0.3): the advisor's on the
    built-in scenarios) holds every node and midpoint of both parts, and evaluations on that
    grid equal those without the table bit for bit, with switches in either part; a wrong
    entry in the coarse part changes the result."""
    params = FormationParams(speed_limit=speed_limit, feed_forward=0.6)
    plain = FormationModel(params, PATH, 3).system()
    model = FormationModel(params, PATH, 3, path_table=2 * 200 + 3)
    table = model.system()
    x0 = _random_state(np.random.default_rng(6), 3)
    t0, tf, grid = 128.0, 148.0, (0.1, 5.0, 0.3)
    model.tabulate_path(t0, tf, grid)
    from cosim.formation.layout import _TB_CAP, _TB_HEAD
    from cosim.formation.table import _table_at

    tb = _table_at(model.data)
    assert model.data[tb] == 2 * (50 + 50) + 1   # 50 steps of 0.1 s, 50 of 0.3 s
    for start, seq, tau in ((t0, [0], []), (t0, [0, 2], [t0 + 3.33]), (t0, [0, 2], [t0 + 12.34]),
                            (t0, [2, 1, 0], [t0 + 4.0, t0 + 9.1])):
        _assert_same_evaluations(plain, table, seq, tau, x0, start, tf, grid)
    # every node of the evaluation is in the table, at its slot
    times = table.evaluate([0], [], x0, t0, tf, grid, order=0).times
    held = model.data[tb + _TB_HEAD:tb + _TB_HEAD + int(model.data[tb])]
    assert set(times.tolist()) <= set(held.tolist())
    cap = int(model.data[tb + _TB_CAP])
    model.data[tb + _TB_HEAD + cap + 4 * 150] += 1.0   # p(t0 + 5 + 15 x 0.3 s), east, off by 1 m
    assert table.evaluate([0], [], x0, t0, tf, grid, order=0).cost != \
        plain.evaluate([0], [], x0, t0, tf, grid, order=0).cost


def test_pilot_mode_and_fleet_agree_with_velocity_function():
    pos = np.array([[100.0, 20.0], [40.0, 50.0], [40.0, -10.0]])
    v = formation_velocity(pos, 3.0, 2, FormationParams(), PATH, pilot_velocity=[-3.0, 20.0])
    np.testing.assert_allclose(v[1], [-3.0, 20.0])
    fleet = PlanarFleet(FormationParams(), PATH, pos, t0=3.0)
    np.testing.assert_allclose(fleet.velocities(2, [-3.0, 20.0]), v)
    # one tiny step moves each vehicle along its command
    fleet.step(1e-3, 2, [-3.0, 20.0])
    np.testing.assert_allclose((fleet.positions - pos) / 1e-3, v, rtol=0, atol=0.1)


@pytest.mark.parametrize(("kwargs", "pattern"), [
    (dict(k=0.0), "k must be"), (dict(k=-5.0), "k must be"), (dict(k_p=0.0), "k_p must be"),
    (dict(k_c=float("nan")), "k_c must be"), (dict(speed_limit=0.0), "speed_limit must be"),
    (dict(feed_forward=-0.1), "feed_forward must be"),
    (dict(feed_forward=1.5), "feed_forward must be"),
    (dict(feed_forward=float("nan")), "feed_forward must be"),
    (dict(wind=(1.0,)), "wind must be a pair"), (dict(wind="ab"), "wind must be a pair"),
    (dict(wind=(0.0, float("inf"))), "wind must be finite"),
])
def test_bad_params(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        FormationParams(**kwargs)


def test_bad_vehicle_ids():
    model = FormationModel(FormationParams(), PATH, 3)
    with pytest.raises(ValueError, match=r"leader must be a vehicle id in 1\.\.3, got 4"):
        model.mode(4)
    with pytest.raises(ValueError, match=r"entry 2 \(7\) is not a vehicle id in 1\.\.3"):
        model.sequence([1, 7])
    with pytest.raises(ValueError, match="positions must be an"):
        PlanarFleet(FormationParams(), PATH, [[0.0, 0.0]])
    with pytest.raises(ValueError, match=r"leader must be a vehicle id in 1\.\.3, got 0"):
        formation_velocity(np.array([[0, 0], [1, 0], [0, 1]]), 0.0, 0,
                           FormationParams(), PATH)


def test_far_spread_start_stays_finite():
    """Vehicles kilometres apart: the stiff follower law is sub-stepped, not blown up."""
    pos = np.array([[0.0, 0.0], [-1500.0, 800.0], [900.0, -1200.0], [-400.0, -1800.0],
                    [1600.0, 1000.0]])
    fleet = PlanarFleet(FormationParams(), PATH, pos)  # max_step 0.05 s alone would diverge
    for _ in range(100):
        fleet.step(0.5, leader=1)
    p = fleet.positions
    assert np.all(np.isfinite(p))
    assert max(np.linalg.norm(p[i] - p[j]) for i, j in itertools.combinations(range(5), 2)) \
        < 300.0


@pytest.mark.parametrize("speed_limit,min_airspeed", LIMITS)
@pytest.mark.parametrize("feed_forward", [0.0, 0.6])
@pytest.mark.parametrize("wind", [(0.0, 0.0), (7.0, -5.0)])
def test_fused_insertion_gradients_equal_the_engines(speed_limit, min_airspeed, feed_forward,
                                                     wind):
    """FormationModel.insertion_gradients (all N modes in one pass) = the engine's, per mode."""
    rng = np.random.default_rng(11)
    n = 4
    model = FormationModel(FormationParams(speed_limit=speed_limit, feed_forward=feed_forward,
                                           wind=wind, min_airspeed=min_airspeed), PATH, n)
    model.set_pilot_velocity([4.0, -9.0])
    system = model.system()
    for cur in range(model.n_modes):
        x0 = _random_state(rng, n)
        ev = system.evaluate([cur], [], x0, 30.0, 45.0, 0.05, order=1)
        got = model.insertion_gradients(cur, ev.times, ev.states, ev.costate)
        assert got.shape == (ev.times.size, n)
        for j in range(n):
            ref = ev.insertion_gradient(j)
            assert np.any(ref != 0.0) or j == cur
            np.testing.assert_array_equal(got[:, j], ref)
    with pytest.raises(ValueError, match="mode 8 does not exist"):
        model.insertion_gradients(8, ev.times, ev.states, ev.costate)
    with pytest.raises(ValueError, match="states and costate must be"):
        model.insertion_gradients(0, ev.times, ev.states[1:], ev.costate)


@pytest.mark.parametrize("speed_limit", [None, 25.0])
def test_feed_forward_adds_the_leaders_velocity_to_every_follower(speed_limit):
    """Every follower's command = the paper's law + c * the leader's velocity (pilot modes:
    the pilot's), the sum saturated when the limit is on; the leader's own row unchanged."""
    rng = np.random.default_rng(5)
    n = 4
    c = 0.6

    def sat(u):
        if speed_limit is None:
            return u
        r = np.linalg.norm(u, axis=-1, keepdims=True) / speed_limit
        return u / (1.0 + r ** 8) ** 0.125

    raw = FormationModel(FormationParams(), PATH, n)  # the unsaturated law
    paper = FormationModel(FormationParams(speed_limit=speed_limit), PATH, n)
    ff = FormationModel(FormationParams(speed_limit=speed_limit, feed_forward=c), PATH, n)
    for m in (raw, paper, ff):
        m.set_pilot_velocity([5.0, -18.0])
    fastest = 0.0
    for mode in range(paper.n_modes):
        for spread in (80.0, 400.0):
            x = rng.normal(0.0, spread, 2 * n) + np.tile(PATH.position(100.0), n)
            t = rng.uniform(0, 300)
            v_lead = paper.f(mode, x, t).reshape(-1, 2)[mode % n]
            want = sat(raw.f(mode, x, t).reshape(-1, 2) + c * v_lead)
            want[mode % n] = v_lead
            got = ff.f(mode, x, t).reshape(-1, 2)
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-10)
            fastest = max(fastest, np.max(np.linalg.norm(got, axis=1)))
    if speed_limit is not None:  # the limit bounds the feed-forward too
        assert speed_limit * 0.9 < fastest <= speed_limit * (1 + 1e-12)
    # the fleet and the velocity function use it
    pos = _random_state(rng, 3).reshape(-1, 2)
    params = FormationParams(speed_limit=speed_limit, feed_forward=c)
    v = formation_velocity(pos, 12.0, 2, params, PATH, pilot_velocity=[-3.0, 20.0])
    law = formation_velocity(pos, 12.0, 2, FormationParams(), PATH, pilot_velocity=[-3.0, 20.0])
    np.testing.assert_allclose(v[0], sat(law[0] + [-1.8, 12.0]), rtol=1e-12)
    np.testing.assert_array_equal(PlanarFleet(params, PATH, pos, t0=12.0).velocities(
        2, [-3.0, 20.0]), v)


def test_feed_forward_shrinks_the_followers_lag():
    """On a straight path the followers' equilibrium needs only (1 - c) of the leader's speed
    from the spacing law, so they settle closer to their slots: smaller spacing error."""
    straight = MissionPath.from_waypoints([(0, 0), (20000, 0)], speed=22.0)
    start = [[0.0, 0.0], [-200.0, 150.0], [-100.0, -250.0]]
    err = {}
    for c in (0.0, 0.6):
        params = FormationParams(feed_forward=c)
        fleet = PlanarFleet(params, straight, start)
        for _ in range(1200):
            fleet.step(0.1, leader=1)
        pos = fleet.positions
        np.testing.assert_allclose(fleet.velocities(leader=1), np.tile([22.0, 0.0], (3, 1)),
                                   atol=0.05)
        err[c] = max(abs(np.linalg.norm(pos[i] - pos[j]) - params.k)
                     for i, j in itertools.combinations(range(3), 2))
    assert err[0.6] < 0.6 * err[0.0], err


@pytest.mark.parametrize("speed_limit,min_airspeed", LIMITS)
def test_stiffness_is_the_jacobians_largest_absolute_row_sum(speed_limit, min_airspeed):
    rng = np.random.default_rng(3)
    model = FormationModel(FormationParams(speed_limit=speed_limit, min_airspeed=min_airspeed),
                           PATH, 4)
    for mode in range(model.n_modes):
        x = _random_state(rng, 4)
        ref = np.max(np.sum(np.abs(model.dfdx(mode, x, 12.0)), axis=1))
        np.testing.assert_allclose(model.stiffness(mode, x, 12.0), ref, rtol=1e-13)
