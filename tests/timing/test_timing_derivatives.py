"""Gradient and Hessian of the switching-time cost against finite differences."""

import numpy as np
import pytest
import timing_testkernels as tk
from hypothesis import given, settings
from hypothesis import strategies as st

from cosim.timing import SwitchedSystem
from cosim.timing import problems as P


def _system(seed, n, n_modes, analytic):
    """Compiled with analytic fxx/ft; without them the plain-Python path of the same source
    (which also exercises the central-difference fallbacks) — one compiled variant less."""
    data = tk.random_data(seed, n, n_modes)
    k = dict(tk.KERNELS)
    if analytic:
        k.update(fxx=tk.fxx, ft=tk.ft)
        return SwitchedSystem.from_kernels(n, n_modes, data=data, **k)
    return P._python_twin(k, n, n_modes, data)


def _inside_cells(rng, t0, tf, step, M):
    """Switching times strictly inside grid cells, where J(tau) is smooth."""
    cells = round((tf - t0) / step)
    k = np.sort(rng.choice(np.arange(1, cells - 1), M, replace=False))
    return t0 + (k + rng.uniform(0.25, 0.75, M)) * step


def _sequence(rng, n_modes, M):
    seq = [int(rng.integers(n_modes))]
    for _ in range(M):
        seq.append(int((seq[-1] + 1 + rng.integers(n_modes - 1)) % n_modes))
    return seq


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 4),
    M=st.integers(1, 3),
    analytic=st.booleans(),
)
def test_gradient_matches_central_differences(seed, n, M, analytic):
    rng = np.random.default_rng(seed)
    system = _system(seed, n, 3, analytic)
    t0, tf, step = (0.0, 2.0, 0.01) if analytic else (0.0, 1.0, 0.02)
    seq = _sequence(rng, 3, M)
    tau = _inside_cells(rng, t0, tf, step, M)
    x0 = rng.uniform(-1, 1, n)
    ev = system.evaluate(seq, tau, x0, t0, tf, step, order=1)
    h = 1e-6
    fd = np.empty(M)
    for i in range(M):
        e = np.zeros(M)
        e[i] = h
        jp = system.evaluate(seq, tau + e, x0, t0, tf, step, order=0).cost
        jm = system.evaluate(seq, tau - e, x0, t0, tf, step, order=0).cost
        fd[i] = (jp - jm) / (2 * h)
    # atol: the rounding noise of the difference quotient (eps |J| / h), with margin.
    atol = 1e-8 * abs(ev.cost)
    np.testing.assert_allclose(ev.gradient, fd, rtol=1e-6, atol=atol)


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 4),
    M=st.integers(1, 3),
    analytic=st.booleans(),
)
def test_hessian_matches_differences_of_the_gradient(seed, n, M, analytic):
    rng = np.random.default_rng(seed)
    system = _system(seed, n, 3, analytic)
    t0, tf, step = (0.0, 1.0, 1e-3) if analytic else (0.0, 0.5, 2e-3)
    seq = _sequence(rng, 3, M)
    tau = _inside_cells(rng, t0, tf, step, M)
    x0 = rng.uniform(-1, 1, n)
    ev = system.evaluate(seq, tau, x0, t0, tf, step)
    h = 1e-6
    fd = np.empty((M, M))
    for j in range(M):
        e = np.zeros(M)
        e[j] = h
        gp = system.evaluate(seq, tau + e, x0, t0, tf, step, order=1).gradient
        gm = system.evaluate(seq, tau - e, x0, t0, tf, step, order=1).gradient
        fd[:, j] = (gp - gm) / (2 * h)
    assert np.allclose(ev.hessian, ev.hessian.T, rtol=0, atol=1e-12 * np.max(np.abs(ev.hessian)))
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(ev.hessian, fd, rtol=1e-5, atol=1e-5 * scale)


def test_scalar_hessian_formula_of_the_design_notes():
    # dx/dt = a1 then a2, L = x^2/2, x0 = 0: H = (a1-a2)^2 (tf-tau) - a1 tau (a1-a2).
    from cosim.timing import Mode

    a1, a2, tau, tf = 1.5, -0.7, 0.4, 1.0
    system = SwitchedSystem(
        [Mode(lambda x, t: np.array([a1]), lambda x, t: np.zeros((1, 1))),
         Mode(lambda x, t: np.array([a2]), lambda x, t: np.zeros((1, 1)))],
        cost=lambda x, t: 0.5 * x[0] ** 2,
        cost_grad=lambda x, t: x,
        cost_hess=lambda x, t: np.eye(1),
    )  # fmt: skip
    ev = system.evaluate([0, 1], [tau], [0.0], 0.0, tf, step=0.01)
    expected = (a1 - a2) ** 2 * (tf - tau) - a1 * tau * (a1 - a2)
    np.testing.assert_allclose(ev.hessian[0, 0], expected, rtol=1e-10)
    # J = a1^2 tau^3/6 + int_tau^tf (a1 tau + a2 (t - tau))^2 / 2 dt, exactly (cubic: RK4 exact).
    d = tf - tau
    J = a1**2 * tau**3 / 6 + (a1 * tau) ** 2 * d / 2 + a1 * tau * a2 * d**2 / 2 + a2**2 * d**3 / 6
    np.testing.assert_allclose(ev.cost, J, rtol=1e-12)


def test_compiled_and_python_paths_agree():
    x0 = P.formation_x0(3)
    compiled = P.formation(3)
    plain = P.formation(3, compiled=False)
    args = ([0, 2, 1], [3.013, 11.37], x0, 0.0, 20.0, 0.05)
    a = compiled.evaluate(*args)
    b = plain.evaluate(*args)
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-13)
    np.testing.assert_allclose(a.gradient, b.gradient, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(a.hessian, b.hessian, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a.costate, b.costate, rtol=1e-11, atol=1e-12)


def test_difference_fallbacks_agree_with_analytic_second_derivatives():
    # Same random system with and without fxx/ft: central differences of jac and rhs instead.
    rng = np.random.default_rng(7)
    exact_sys = _system(7, 3, 3, analytic=True)
    fd_sys = _system(7, 3, 3, analytic=False)
    args = ([0, 2, 1], [0.613, 1.337], rng.uniform(-1, 1, 3), 0.0, 2.0, 0.01)
    exact = exact_sys.evaluate(*args)
    fd = fd_sys.evaluate(*args)
    np.testing.assert_allclose(fd.gradient, exact.gradient, rtol=1e-8)
    np.testing.assert_allclose(fd.hessian, exact.hessian, rtol=1e-6, atol=1e-9)


def test_cached_forward_pass_is_reused():
    system = P.fishing()
    args = ([0, 1, 0], [2.1, 4.3], [0.5, 0.7], 0.0, 12.0, 0.01)
    system.evaluate(*args, order=0)
    system.evaluate(*args, order=1)
    system.evaluate(*args, order=2)
    assert (system.nfev, system.njev, system.nhev) == (1, 1, 1)
    system.evaluate(*args, order=2)
    assert system.nfev == 1
    system.evaluate(args[0], [2.1, 4.4], *args[2:], order=2)
    assert (system.nfev, system.njev, system.nhev) == (2, 2, 2)


def test_data_changed_in_place_is_used():
    data = P.formation_data()
    system = P.formation(3, data=data)
    x0 = P.formation_x0(3)
    j1 = system.evaluate([0, 1], [5.0], x0, 0.0, 10.0, 0.05, order=0).cost
    data[3] = 7.0  # faster mission path
    j2 = system.evaluate([0, 1], [5.0], x0, 0.0, 10.0, 0.05, order=0).cost
    fresh = P.formation(3, data=data.copy()).evaluate([0, 1], [5.0], x0, 0.0, 10.0, 0.05, order=0)
    assert j2 != j1
    np.testing.assert_allclose(j2, fresh.cost, rtol=1e-14)


def test_insertion_gradient_predicts_the_effect_of_a_short_insertion():
    system = P.fishing()
    x0, t0, tf, step = [0.5, 0.7], 0.0, 12.0, 0.01
    ev = system.evaluate([0], [], x0, t0, tf, step, order=1)
    d = ev.insertion_gradient(1)
    assert d.shape == ev.times.shape
    for s in (2.0, 4.5, 7.25):  # grid nodes, where d is reported
        eps = 1e-5
        jin = system.evaluate([0, 1, 0], [s, s + eps], x0, t0, tf, step, order=0).cost
        k = int(np.argmin(np.abs(ev.times - s)))
        predicted = (jin - ev.cost) / eps
        assert abs(ev.times[k] - s) < 1e-12
        np.testing.assert_allclose(predicted, d[k], rtol=1e-4, atol=1e-6 * np.max(np.abs(d)))
    s_best, d_best = ev.best_insertion(1)
    assert d_best == np.min(d) and t0 <= s_best <= tf


def test_cost_hessian_fallback_matches_the_given_one():
    from cosim.timing import Mode

    A1 = np.array([[-1.0, 0.0], [1.0, 2.0]])
    A2 = np.array([[1.0, 1.0], [1.0, -2.0]])
    modes = [Mode(lambda x, t: A1 @ x, lambda x, t: A1), Mode(lambda x, t: A2 @ x, lambda x, t: A2)]

    def L(x, t):
        return float(x @ x + 0.1 * x[0] ** 4 * np.cos(t))

    def Lx(x, t):
        return 2 * x + np.array([0.4 * x[0] ** 3 * np.cos(t), 0.0])

    def Lxx(x, t):
        return 2 * np.eye(2) + np.diag([1.2 * x[0] ** 2 * np.cos(t), 0.0])

    given = SwitchedSystem(modes, cost=L, cost_grad=Lx, cost_hess=Lxx)
    fallback = SwitchedSystem(modes, cost=L, cost_grad=Lx)
    args = ([0, 1, 0], [0.3, 0.55], [1.0, 1.0], 0.0, 1.0, 0.01)
    a, b = given.evaluate(*args), fallback.evaluate(*args)
    assert a.cost == b.cost
    np.testing.assert_array_equal(a.gradient, b.gradient)
    np.testing.assert_allclose(b.hessian, a.hessian, rtol=1e-7)


def test_costate_before_the_first_switch_is_the_full_discrete_adjoint():
    # The costate sweep stops at the first switching time; the rows before it are filled when
    # .costate is read. Reference: the same trajectory with a switch (to the same mode) at t0,
    # whose sweep covers every step of the horizon.
    data = P.formation_data()
    system = P.formation(3, data=data)
    x0 = P.formation_x0(3)
    t0, tf, step, tau = 0.0, 20.0, 0.05, 13.917
    ev = system.evaluate([0, 1], [tau], x0, t0, tf, step, order=2)
    data[4] = 10.0  # changed after the evaluation: the costate still belongs to the old data
    ref = P.formation(3, data=P.formation_data()).evaluate(
        [0, 0, 1], [t0, tau], x0, t0, tf, step, order=1
    )
    np.testing.assert_array_equal(ref.times[1:], ev.times)
    lam = ev.costate
    assert np.all(np.isfinite(lam)) and np.max(np.abs(lam[:10])) > 1.0
    np.testing.assert_allclose(lam, ref.costate[1:], rtol=1e-14, atol=1e-14 * np.max(np.abs(lam)))
    assert ev.costate is lam  # completed once
    # dJ/dx0 is lam(t0): check it against a central difference of the cost in x0.
    system = P.formation(3)
    h = 1e-4
    for i in (0, 3):
        e = np.zeros(6)
        e[i] = h
        jp = system.evaluate([0, 1], [tau], x0 + e, t0, tf, step, order=0).cost
        jm = system.evaluate([0, 1], [tau], x0 - e, t0, tf, step, order=0).cost
        np.testing.assert_allclose((jp - jm) / (2 * h), lam[0, i], rtol=1e-6)


@pytest.mark.parametrize("n", [4, 10])
def test_vector_jacobian_product_path_agrees_with_the_jacobian_path(n):
    """With a vjp kernel the costate sweep forms no Jacobians (from n = 10 on; below, the
    Jacobian sweep is the faster one): the same derivatives to rounding, compiled and plain."""
    rng = np.random.default_rng(11)
    data = tk.random_data(11, n, 3)
    k = dict(tk.KERNELS, fxx=tk.fxx, ft=tk.ft)
    with_jac = SwitchedSystem.from_kernels(n, 3, data=data, **k)
    with_vjp = SwitchedSystem.from_kernels(n, 3, data=data, vjp=tk.vjp, **k)
    plain_vjp = P._python_twin(dict(k, vjp=tk.vjp), n, 3, data)
    args = ([0, 2, 1], [0.613, 1.337], rng.uniform(-1, 1, n), 0.0, 2.0, 0.01)
    a = with_jac.evaluate(*args)
    for system in (with_vjp, plain_vjp):
        for order in (1, 2):  # order 1 then the Hessian on the kept forward pass, then afresh
            b = system.evaluate(*args, order=order)
            np.testing.assert_allclose(b.cost, a.cost, rtol=1e-14)
            np.testing.assert_allclose(b.gradient, a.gradient, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(b.costate, a.costate, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(b.hessian, a.hessian, rtol=1e-12, atol=1e-14)
        system.clear_cache()
        b = system.evaluate(*args)
        np.testing.assert_allclose(b.hessian, a.hessian, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(b.gradient, a.gradient, rtol=1e-12, atol=1e-14)
    assert (with_vjp.nfev, with_vjp.njev, with_vjp.nhev) == (2, 2, 2)


def test_shared_prefix_gives_the_same_evaluation_bit_for_bit():
    """A candidate evaluated with the single-mode "stay" pass as its prefix: identical
    cost, derivatives and trajectory, for switching times on and between grid nodes."""
    system = _system(5, 3, 3, analytic=True)
    x0 = np.array([0.3, -0.2, 0.5])
    stay = system.evaluate([1], [], x0, 0.0, 2.0, 0.01, order=0)
    for seq, tau in (([1, 0], [0.7337]), ([1, 2, 0], [0.5, 1.2]), ([1, 0], [0.0]),
                     ([1, 0], [2.0]), ([1, 2], [1.0])):
        system.clear_cache()
        a = system.evaluate(seq, tau, x0, 0.0, 2.0, 0.01)
        system.clear_cache()
        b = system.evaluate(seq, tau, x0, 0.0, 2.0, 0.01, prefix=stay)
        assert a.cost == b.cost
        for name in ("gradient", "hessian", "states", "costate", "times"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (seq, tau, name)
    # a prefix over a shorter horizon shares the nodes the two grids have in common
    short = system.evaluate([1], [], x0, 0.0, 1.0, 0.01, order=0)
    system.clear_cache()
    b = system.evaluate([1, 0], [1.5], x0, 0.0, 2.0, 0.01, prefix=short)
    system.clear_cache()
    a = system.evaluate([1, 0], [1.5], x0, 0.0, 2.0, 0.01)
    assert a.cost == b.cost and np.array_equal(a.gradient, b.gradient)


def test_a_prefix_that_does_not_fit_is_rejected():
    system = _system(5, 3, 3, analytic=True)
    x0 = np.array([0.3, -0.2, 0.5])
    stay = system.evaluate([1], [], x0, 0.0, 2.0, 0.01, order=0)
    two = system.evaluate([1, 0], [0.5], x0, 0.0, 2.0, 0.01, order=0)
    bad = [
        (([0, 2], [0.5], x0, 0.0, 2.0, 0.01), stay, "single mode 0"),
        (([1, 0], [0.5], x0, 0.0, 2.0, 0.01), two, "single mode 1"),
        (([1, 0], [0.5], x0 + 1e-9, 0.0, 2.0, 0.01), stay, "same x0"),
        (([1, 0], [0.5], x0, 0.0, 2.0, 0.02), stay, "same x0"),
        (([1, 0], [0.5], x0, 0.0, 2.0, 0.01), "stay", "Evaluation of this system"),
        (([1, 0], [0.5], x0, 0.0, 2.0, 0.01),
         _system(5, 3, 3, analytic=True).evaluate([1], [], x0, 0.0, 2.0, 0.01, order=0),
         "Evaluation of this system"),
    ]
    for args, prefix, match in bad:
        with pytest.raises(ValueError, match=match):
            system.evaluate(*args, prefix=prefix)
    system.data[-1] += 0.5  # model data changed since the prefix was evaluated
    with pytest.raises(ValueError, match="other model data"):
        system.evaluate([1, 0], [0.5], x0, 0.0, 2.0, 0.01, prefix=stay)


def test_evaluation_records_are_complete_and_immutable():
    """evaluate builds its records without the dataclass __init__ (a fast path): each one
    holds every field, equals the record the constructor builds from the same values, and
    cannot be changed; its arrays are its own (the next evaluation reuses the buffers)."""
    import dataclasses

    system = _system(5, 3, 3, analytic=True)
    x0 = np.array([0.3, -0.2, 0.5])
    stay = system.evaluate([1], [], x0, 0.0, 2.0, 0.01, order=0)
    names = [f.name for f in dataclasses.fields(stay)]
    evs = [stay] + [system.evaluate([1, 0], [0.7], x0, 0.0, 2.0, 0.01, order=o, coarse=c,
                                    prefix=stay) for o in (0, 1, 2) for c in (0, 4)]
    for ev in evs:
        assert sorted(vars(ev)) == sorted(names)
        built = type(ev)(**{k: getattr(ev, k) for k in names})
        assert repr(built) == repr(ev)
        with pytest.raises(dataclasses.FrozenInstanceError):
            ev.cost = 0.0
    kept = [(ev.states.copy(), ev.times.copy(), ev.gradient) for ev in evs]
    system.evaluate([1, 0], [1.3], x0 + 0.1, 0.0, 2.0, 0.01, order=2)
    for ev, (states, times, g) in zip(evs, kept, strict=True):
        assert np.array_equal(ev.states, states) and np.array_equal(ev.times, times)
        assert ev.gradient is g
    x0[0] = 9.0  # the caller's x0 changed afterwards: the records keep their own
    assert all(ev.x0[0] == 0.3 for ev in evs)
