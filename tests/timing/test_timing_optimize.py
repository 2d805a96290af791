"""optimize(), the projected Newton step and Algorithm 2 against independent references."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cosim.timing import RecedingHorizonTracker, newton_direction, newton_step, optimize
from cosim.timing import problems as P


def test_switchtimeopt_linear_example_published_optimum():
    # SwitchTimeOpt.jl's test problem: tau* = 0.264866, J* = 5.254543.
    system = P.switchtimeopt_linear()
    sol = optimize(system, [0, 1], [1.0, 1.0], 0.0, 1.0, step=1e-3)
    assert sol.converged and sol.success and sol.status == 0
    assert abs(sol.tau[0] - 0.264866) <= 1e-4
    assert abs(sol.cost - 5.254543) <= 1e-4
    assert sol.iterations <= 10 and sol.nfev <= 20
    assert abs(sol.gradient[0]) <= 1e-8 * sol.hessian[0, 0]  # Newton step below tol


def test_one_switch_matches_dense_brute_force():
    system = P.formation(3)
    x0, t0, tf, step = P.formation_x0(3), 0.0, 20.0, 0.05
    sol = optimize(system, [0, 1], x0, t0, tf, step=step)
    assert sol.converged
    grid = np.linspace(t0, tf, 2001)
    costs = np.array([system.evaluate([0, 1], [s], x0, t0, tf, step, order=0).cost for s in grid])
    k = int(np.argmin(costs))
    cell = grid[1] - grid[0]
    assert abs(sol.tau[0] - grid[k]) <= cell
    assert sol.cost <= costs[k] * (1 + 1e-8)
    assert costs[k] - sol.cost <= 1e-8 * abs(costs[k]) + 0.5 * 10 * cell**2  # quadratic gap


def test_two_switches_match_dense_brute_force():
    system = P.fishing()
    x0, t0, tf, step = [0.5, 0.7], 0.0, 12.0, 0.02
    sol = optimize(system, [0, 1, 0], x0, t0, tf, step=step)
    assert sol.converged
    grid = np.linspace(t0, tf, 241)
    best = (np.inf, None)
    for i, a in enumerate(grid):
        for b in grid[i:]:
            c = system.evaluate([0, 1, 0], [a, b], x0, t0, tf, step, order=0).cost
            if c < best[0]:
                best = (c, (a, b))
    cell = grid[1] - grid[0]
    np.testing.assert_array_less(np.abs(sol.tau - np.array(best[1])), cell)
    assert sol.cost <= best[0] * (1 + 1e-8)


@pytest.mark.parametrize("tau0", [[0.0, 0.0], [12.0, 12.0], [5.9, 6.1], [0.0, 12.0], [0.1, 0.2]])
def test_poor_and_collapsed_starts_reach_the_optimum(tau0):
    system = P.fishing()
    ref = optimize(system, [0, 1, 0], [0.5, 0.7], 0.0, 12.0, step=0.02)
    sol = optimize(system, [0, 1, 0], [0.5, 0.7], 0.0, 12.0, tau0=tau0, step=0.02)
    assert sol.converged, sol.message
    np.testing.assert_allclose(sol.tau, ref.tau, atol=1e-6)
    np.testing.assert_allclose(sol.cost, ref.cost, rtol=1e-10)
    assert sol.iterations <= 40


def test_switching_times_collapse_when_a_mode_does_not_pay():
    # Four switches where the best schedule needs fewer: the extra interval shrinks to zero or
    # a bound; the result is a stationary point with cost no worse than the 2-switch optimum.
    system = P.fishing()
    two = optimize(system, [0, 1, 0], [0.5, 0.7], 0.0, 12.0, step=0.02)
    sol = optimize(system, [1, 0, 1, 0, 1], [0.5, 0.7], 0.0, 12.0, step=0.02)
    assert sol.converged, sol.message
    assert np.all(np.diff(sol.tau) >= 0) and sol.tau[0] >= 0 and sol.tau[-1] <= 12.0
    assert sol.cost <= two.cost * (1 + 1e-9)


def test_optimum_on_a_bound():
    # Mode 1 of the fishing problem never pays at the start: the best [1, 0] switch is at t0.
    system = P.fishing()
    sol = optimize(system, [1, 0], [1.5, 0.3], 0.0, 3.0, step=0.01)
    assert sol.converged
    grid = np.linspace(0, 3, 301)
    costs = [system.evaluate([1, 0], [s], [1.5, 0.3], 0.0, 3.0, 0.01, order=0).cost for s in grid]
    k = int(np.argmin(costs))
    assert abs(sol.tau[0] - grid[k]) <= grid[1]
    if k in (0, len(grid) - 1):
        # On a bound (at tf the costate, hence the gradient, vanishes: reached to within tol).
        assert min(abs(sol.tau[0]), abs(sol.tau[0] - 3.0)) <= 1e-6


def test_newton_direction_projection_and_step_length():
    H = np.array([[2.0, 0.0], [0.0, 2.0]])
    # At the lower bound with the gradient pushing outward: the first time stays.
    d, gamma, reg, active = newton_direction([1.0, -2.0], H, [0.0, 1.0], 0.0, 2.0)
    assert d[0] == 0.0 and d[1] == pytest.approx(1.0) and 0 in active and not reg
    assert gamma == pytest.approx(1.0)
    # The full Newton step would leave the set: gamma is the largest feasible <= 1.
    d, gamma, _, _ = newton_direction([-4.0, 0.0], H, [0.5, 1.5], 0.0, 2.0)
    assert d[0] == pytest.approx(2.0) and gamma == pytest.approx(0.5)
    # Indefinite Hessian: regularised, still a descent direction.
    d, gamma, reg, _ = newton_direction([1.0, 1.0], -H, [0.5, 1.5], 0.0, 2.0)
    assert reg and np.dot([1.0, 1.0], d) < 0
    # Merged switching times pushed into each other move together.
    d, _, _, active = newton_direction([-1.0, 1.0], H, [1.0, 1.0], 0.0, 2.0)
    assert 1 in active and d[0] == pytest.approx(d[1])


def test_newton_step_reduces_the_cost_near_the_optimum():
    system = P.switchtimeopt_linear()
    st = newton_step(system, [0, 1], [0.3], [1.0, 1.0], 0.0, 1.0, 1e-3)
    assert abs(st.tau[0] - 0.264866) < abs(0.3 - 0.264866) / 10
    assert st.gamma == 1.0 and st.evaluation.cost > 5.254543


def _flow(system, mode, x, t, dt, step):
    return system.evaluate([mode], [], x, t, t + dt, step, order=0).states[-1]


def test_algorithm2_tracks_a_full_resolve_as_the_window_slides():
    system = P.formation(3)
    x, t, step, dt = P.formation_x0(3), 0.0, 0.05, 0.1
    trk = RecedingHorizonTracker(system, [0, 1], horizon=20.0, step=step, tol=1e-6)
    trk.reset(t)
    phase2_seen = 0
    ref_tau = None
    for _ in range(200):
        up = trk.update(t, x)
        assert up.window[0] == t and up.tau[0] >= t
        if up.phase == 2:
            phase2_seen += 1
            lo, hi = up.window
            assert hi - lo == pytest.approx(trk.T_s)
            tau0 = None if ref_tau is None else np.clip(ref_tau, lo, hi)
            ref = optimize(system, [0, 1], x, lo, hi, tau0=tau0, step=step, tol=1e-9)
            ref_tau = ref.tau
            assert abs(up.tau[0] - ref.tau[0]) <= 0.02, (t, up.tau, ref.tau)
        if up.switch_due:
            break
        x = _flow(system, 0, x, t, dt, step)
        t = round(t + dt, 10)
    assert phase2_seen > 20
    assert up.switch_due and trk.tau[0] == pytest.approx(t)
    trk.switch_taken()
    assert trk.sequence == [1] and trk.tau.size == 0


def test_tracker_phase1_converges_then_slides_with_fixed_length():
    system = P.formation(3)
    trk = RecedingHorizonTracker(system, [0, 1], horizon=20.0, step=0.05, tol=1e-6)
    trk.reset(0.0, tau0=[17.0])
    x = P.formation_x0(3)
    ups = []
    for k in range(25):
        ups.append(trk.update(0.1 * k, x))
        x = _flow(system, 0, x, 0.1 * k, 0.1, 0.05)
    entered = [u for u in ups if u.entered_phase2]
    assert len(entered) == 1
    k = ups.index(entered[0])
    assert all(u.phase == 1 for u in ups[: k + 1]) and all(u.phase == 2 for u in ups[k + 1 :])
    assert trk.T_s == pytest.approx(20.0 - entered[0].t)
    lengths = [u.window[1] - u.window[0] for u in ups[k + 1 :]]
    np.testing.assert_allclose(lengths, trk.T_s)


def test_no_switching_time_left():
    system = P.fishing()
    sol = optimize(system, [1], [0.5, 0.7], 0.0, 12.0, step=0.05)
    assert sol.converged and sol.tau.size == 0 and sol.iterations == 0
    ref = system.evaluate([1], [], [0.5, 0.7], 0.0, 12.0, 0.05, order=0).cost
    assert sol.cost == ref
    trk = RecedingHorizonTracker(system, [0, 1], horizon=5.0, step=0.05)
    trk.reset(0.0, tau0=[0.0])
    trk.update(0.0, [0.5, 0.7])
    trk.switch_taken()  # the pilot switched (advice or not): no switching time remains
    up = trk.update(0.1, [0.5, 0.7])
    assert trk.sequence == [1] and up.tau.size == 0 and not up.switch_due
    with pytest.raises(ValueError, match="no switching time left"):
        trk.switch_taken()


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), M=st.integers(1, 5))
def test_newton_direction_is_feasible_and_descends(seed, M):
    rng = np.random.default_rng(seed)
    lo, hi = 0.0, 10.0
    tau = np.sort(rng.uniform(lo, hi, M))
    # Collapse some switching times onto each other and onto the bounds.
    for i in range(M):
        r = rng.uniform()
        if r < 0.15:
            tau[i] = lo
        elif r < 0.3:
            tau[i] = hi
        elif r < 0.45 and i > 0:
            tau[i] = tau[i - 1]
    tau = np.sort(tau)
    g = rng.normal(size=M)
    B = rng.normal(size=(M, M))
    H = B @ B.T if rng.uniform() < 0.5 else B + B.T  # PD or indefinite
    d, gamma, _, _ = newton_direction(g, H, tau, lo, hi)
    assert 0.0 <= gamma <= 1.0
    assert g @ d <= 1e-12 * np.linalg.norm(g) * max(np.linalg.norm(d), 1.0)
    new = tau + gamma * d
    tol = 1e-9
    assert new[0] >= lo - tol and new[-1] <= hi + tol and np.all(np.diff(new) >= -tol)


def test_tracker_restarts_phase1_that_runs_out_of_horizon():
    system = P.fishing()
    trk = RecedingHorizonTracker(system, [0, 1, 0], horizon=1.0, step=0.05, tol=1e-12)
    trk.reset(0.0)
    x = np.array([0.5, 0.7])
    first = trk.update(0.0, x)
    assert first.phase == 1 and not first.restarted and first.window == (0.0, 1.0)
    # Still in phase 1 when less than two RK4 steps of its horizon remain: start it again.
    assert not first.entered_phase2  # one step from the default start is not converged
    up = trk.update(0.95, x)
    assert up.restarted and up.window == (0.95, 1.95) and up.phase in (1, 2)
    assert np.all((up.tau >= 0.95) & (up.tau <= 1.95))


@settings(max_examples=200, deadline=None)
@given(g=st.floats(-1e3, 1e3), h=st.floats(-1e3, 1e3), t1=st.floats(0.0, 10.0))
def test_newton_direction_one_switch_is_the_floored_newton_step(g, h, t1):
    # One switching time (the on-line case has its own scalar path): the step -g / |h| with |h|
    # floored at 1e-8 max(1, |h|), cut to stay inside [lo, hi]; no constraint active unless tight.
    lo, hi = 0.0, 10.0
    d, gamma, reg, active = newton_direction(np.array([g]), np.array([[h]]), np.array([t1]), lo, hi)
    floor = 1e-8 * max(1.0, abs(h))
    tight = 1e-12 * (hi - lo)  # newton_direction's default tolerance for a tight constraint
    if lo + tight < t1 < hi - tight:
        assert active == ()
        assert reg == (h <= floor)
        assert d[0] == -g / max(abs(h), floor)
        room = (hi - t1) if d[0] > 0 else (t1 - lo)
        expected = 1.0 if d[0] == 0 else min(1.0, room / abs(float(d[0])))  # floats: no warning
        assert gamma == pytest.approx(expected, rel=1e-15)
    assert lo - 1e-9 <= t1 + gamma * d[0] <= hi + 1e-9


@pytest.mark.parametrize(("t1", "g", "h", "d_exp", "active_exp"), [
    (0.0, 2.0, 4.0, 0.0, (0,)),       # at lo, the cost rises inwards: stays, bound active
    (0.0, -2.0, 4.0, 0.5, ()),        # at lo, falls inwards: the free Newton step
    (0.0, -2.0, -4.0, 0.5, ()),       # ... with a floored (regularised) curvature
    (10.0, -2.0, 4.0, 0.0, (1,)),     # at hi, mirrored
    (10.0, 3.0, 2.0, -1.5, ()),
    (0.0, -40.0, 1.0, 40.0, ()),      # a step past hi is cut to the window (gamma)
])
def test_newton_direction_one_switch_on_a_bound(t1, g, h, d_exp, active_exp):
    """One switching time resting on a window bound (the "switch now" case of the advisor):
    the bound stays active unless the cost falls moving inwards, and the step is the floored
    Newton step then, exactly as the general working-set iteration gives for M = 1."""
    lo, hi = 0.0, 10.0
    d, gamma, reg, active = newton_direction(np.array([g]), np.array([[h]]), np.array([t1]), lo, hi)
    assert d[0] == d_exp and active == active_exp
    assert reg == (d_exp != 0.0 and h < 0.0)
    assert gamma == (min(1.0, (hi - t1) / d_exp) if d_exp > 0 else
                     min(1.0, (t1 - lo) / -d_exp) if d_exp < 0 else 1.0)
    if t1 == lo:
        # the general iteration on a two-switch problem whose second time is interior and
        # decoupled agrees on the first one
        d2, _, _, active2 = newton_direction(np.array([g, 0.0]), np.diag([h, 1.0]),
                                             np.array([t1, 10.0]), lo, 20.0)
        assert d2[0] == pytest.approx(d_exp) and (0 in active2) == (0 in active_exp)


def test_newton_step_with_a_given_hessian_is_a_chord_step():
    """newton_step(hessian=H) steps with H (the gradient evaluated, no Hessian pass): with
    the evaluated Hessian it is the ordinary step; a wrong shape is an error."""
    system = P.formation(3)
    x0 = P.formation_x0(3)
    full = newton_step(system, [0, 1], [11.0], x0, 0.0, 20.0, 0.05)
    same = newton_step(system, [0, 1], [11.0], x0, 0.0, 20.0, 0.05,
                       hessian=full.evaluation.hessian)
    assert same.evaluation.hessian is None
    np.testing.assert_array_equal(same.tau, full.tau)
    doubled = newton_step(system, [0, 1], [11.0], x0, 0.0, 20.0, 0.05,
                          hessian=2.0 * full.evaluation.hessian)
    assert doubled.direction[0] == pytest.approx(0.5 * full.direction[0], rel=1e-12)
    with pytest.raises(ValueError, match=r"hessian must be \(1, 1\)"):
        newton_step(system, [0, 1], [11.0], x0, 0.0, 20.0, 0.05, hessian=np.eye(2))


@settings(max_examples=100, deadline=None)
@given(h=st.floats(-1e4, 1e4), t1=st.sampled_from([0.0, 3.0, 10.0, 19.99, 20.0]))
def test_newton_step_one_switch_equals_the_array_code(h, t1):
    """newton_step's scalar path for one switching time (the on-line case) gives the
    record the array code gives (newton_direction, the projection, the step norm), bit for
    bit, at interior points, on either bound and with any curvature; the record is complete."""
    import dataclasses

    from cosim.timing.optimize import NewtonStep, _project

    system = P.formation(3)
    x0 = P.formation_x0(3)
    H = np.array([[h]])
    st_ = newton_step(system, [0, 1], [t1], x0, 0.0, 20.0, 0.05, hessian=H)
    ev = st_.evaluation
    d, gamma, reg, active = newton_direction(ev.gradient, H, ev.tau, 0.0, 20.0)
    new = _project(ev.tau + gamma * d, 0.0, 20.0)
    norm = float(np.max(np.abs(gamma * d)))
    assert st_.tau.tobytes() == new.tobytes() and st_.direction.tobytes() == d.tobytes()
    assert (st_.gamma, st_.step_norm, st_.regularized, st_.active) == (gamma, norm, reg, active)
    assert type(st_.gamma) is float and type(st_.step_norm) is float
    names = [f.name for f in dataclasses.fields(NewtonStep)]
    assert sorted(vars(st_)) == sorted(names)
    assert repr(NewtonStep(**{k: getattr(st_, k) for k in names})) == repr(st_)
    with pytest.raises(dataclasses.FrozenInstanceError):
        st_.gamma = 0.5
