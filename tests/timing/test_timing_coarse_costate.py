"""Evaluation.coarse_costate: RK4 of the costate equation over several grid steps."""

import numpy as np
import pytest
import timing_testkernels as tk

from cosim.timing import SwitchedSystem
from cosim.timing import problems as P


def _rel_err(ev, stride):
    idx, lam = ev.coarse_costate(stride)
    exact = ev.costate[idx]
    return idx, float(np.max(np.abs(lam - exact)) / np.max(np.abs(exact)))


@pytest.mark.parametrize("compiled", [True, False])
def test_coarse_costate_converges_to_the_discrete_costate(compiled):
    """On the 3-vehicle formation (20 s, step 0.05): close to the exact discrete sweep, and
    fourth order in the RK4 step H = stride x step (the discrete costate itself differs from
    the continuous one by O(step^4), which the stride-2 error bounds)."""
    system = P.formation(3, compiled=compiled)
    ev = system.evaluate([1], [], P.formation_x0(3), 0.0, 20.0, 0.05, order=1)
    errs = {}
    for stride in (2, 4, 8):
        idx, errs[stride] = _rel_err(ev, stride)
        assert idx[0] == 0 and idx[-1] == ev.times.size - 1
        assert np.all(np.diff(idx) == stride)  # a uniform grid: whole coarse steps only
    assert errs[4] < 1e-4
    assert errs[8] / errs[4] > 8.0  # ~16 for fourth order


def test_compiled_and_python_coarse_costates_agree():
    args = ([2], [], P.formation_x0(3), 0.0, 12.0, 0.05)
    a = P.formation(3).evaluate(*args, order=0).coarse_costate(4)
    b = P.formation(3, compiled=False).evaluate(*args, order=0).coarse_costate(4)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_allclose(a[1], b[1], rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("n", [3, 10])
def test_uneven_grid_end_and_vjp_path(n):
    """A window that is not a whole number of steps (the last grid step is short) and odd
    step counts take single steps there; from n = 10 the model's vjp is used, with the same
    result as the Jacobian."""
    data = tk.random_data(5, n, 2)
    k = dict(tk.KERNELS, fxx=tk.fxx, ft=tk.ft)
    x0 = np.random.default_rng(5).uniform(-1, 1, n)
    args = ([1], [], x0, 0.0, 2.013, 0.01)  # 201 steps of 0.01 s + one of 0.003 s
    ev = SwitchedSystem.from_kernels(n, 2, data=data, vjp=tk.vjp, **k).evaluate(*args, order=1)
    idx, lam = ev.coarse_costate(4)
    assert idx[0] == 0 and idx[-1] == ev.times.size - 1
    exact = ev.costate[idx]
    # the random systems are fast (at n = 10 the costate grows 1e5-fold over the 2 s): H = 0.04
    # s is a coarse RK4 step for them
    assert np.max(np.abs(lam - exact)) < 1e-3 * np.max(np.abs(exact))
    ev_jac = SwitchedSystem.from_kernels(n, 2, data=data, **k).evaluate(*args, order=0)
    np.testing.assert_allclose(ev_jac.coarse_costate(4)[1], lam, rtol=1e-12, atol=1e-9)


def test_coarse_costate_needs_a_single_mode_evaluation():
    system = P.formation(3)
    ev = system.evaluate([0, 1], [5.0], P.formation_x0(3), 0.0, 10.0, 0.05, order=0)
    with pytest.raises(ValueError, match="single-mode"):
        ev.coarse_costate(4)
    ev = system.evaluate([0], [], P.formation_x0(3), 0.0, 10.0, 0.05, order=0)
    with pytest.raises(ValueError, match="stride must be an integer >= 2"):
        ev.coarse_costate(1)


# -- derivatives from the coarse costate (SwitchedSystem.evaluate(coarse=...)) ----------------

_CASES = [
    ([0, 1], [7.03]),          # one switch off the grid
    ([0, 1], [8.0]),           # one switch on a grid node (a zero-length step)
    ([0, 1, 2], [5.01, 14.2]),
    ([0, 1, 0], [6.0, 6.0]),   # coinciding switches
]


@pytest.mark.parametrize("case", range(len(_CASES)))
def test_coarse_derivatives_converge_to_the_exact_ones(case):
    """Gradient and Hessian from the coarse costate: the same cost and trajectory, derivatives
    close to the exact ones of the discrete cost, fourth order in H = stride x step (at
    H = 0.1-0.2 s; at 0.4 s the single steps around the switches take over)."""
    seq, tau = _CASES[case]
    system = P.formation(3)
    args = (seq, tau, P.formation_x0(3), 0.0, 20.0, 0.05)
    ex = system.evaluate(*args, order=2)
    scale_g = np.max(np.abs(ex.gradient))
    scale_h = np.max(np.abs(ex.hessian))
    err = {}
    for stride in (2, 4, 8):
        co = system.evaluate(*args, order=2, coarse=stride)
        assert co.cost == ex.cost
        np.testing.assert_array_equal(co.states, ex.states)
        assert co.costate is None  # known at the coarse nodes only
        err[stride] = (np.max(np.abs(co.gradient - ex.gradient)) / scale_g,
                       np.max(np.abs(co.hessian - ex.hessian)) / scale_h)
    assert err[2][0] < 1e-4 and err[2][1] < 1e-3, err
    assert err[4][0] < 1e-3 and err[4][1] < 1e-2, err
    for which in (0, 1):
        if err[2][which] > 1e-9:  # (not where both are at rounding level)
            assert err[4][which] / err[2][which] > 6.0, err  # ~16 for fourth order
        assert err[8][which] > err[4][which], err


def test_coarse_gradient_alone_and_cached_forward_pass():
    """order=1 gives the coarse gradient (no Hessian); raising the order on the kept forward
    pass gives the same numbers as a fresh evaluation, and the exact derivatives are never
    served from a coarse evaluation's cache (or the other way round)."""
    system = P.formation(3)
    args = ([0, 1], [7.03], P.formation_x0(3), 0.0, 20.0, 0.05)
    fresh = system.evaluate(*args, order=2, coarse=4)
    system.clear_cache()
    g = system.evaluate(*args, order=1, coarse=4)
    assert g.hessian is None
    np.testing.assert_array_equal(g.gradient, fresh.gradient)
    h = system.evaluate(*args, order=2, coarse=4)
    np.testing.assert_array_equal(h.hessian, fresh.hessian)
    exact = system.evaluate(*args, order=2)
    assert exact.costate is not None and exact.gradient[0] != fresh.gradient[0]
    again = system.evaluate(*args, order=2, coarse=4)
    np.testing.assert_array_equal(again.gradient, fresh.gradient)


@pytest.mark.parametrize("n", [3, 10])
def test_coarse_derivatives_compiled_python_and_vjp_paths_agree(n):
    """The compiled and plain-Python templates, and the vjp path (n = 10, no Jacobians kept
    for the Hessian pass) against the Jacobian path, give the same coarse derivatives."""
    data = tk.random_data(7, n, 3)
    k = dict(tk.KERNELS, fxx=tk.fxx, ft=tk.ft)
    x0 = np.random.default_rng(7).uniform(-1, 1, n)
    args = ([0, 2, 1], [0.52, 1.33], x0, 0.0, 2.013, 0.01)
    ref = SwitchedSystem.from_kernels(n, 3, data=data, **k).evaluate(*args, coarse=4)
    with_vjp = SwitchedSystem.from_kernels(n, 3, data=data, vjp=tk.vjp, **k)
    got = with_vjp.evaluate(*args, coarse=4)
    np.testing.assert_allclose(got.gradient, ref.gradient, rtol=1e-10)
    np.testing.assert_allclose(got.hessian, ref.hessian, rtol=1e-9, atol=1e-9 * np.abs(
        ref.hessian).max())
    if n == 3:
        py = P.formation(3, compiled=False).evaluate([0, 1, 2], [5.01, 14.2], P.formation_x0(3),
                                                     0.0, 20.0, 0.05, coarse=4)
        cc = P.formation(3).evaluate([0, 1, 2], [5.01, 14.2], P.formation_x0(3), 0.0, 20.0,
                                     0.05, coarse=4)
        np.testing.assert_allclose(py.gradient, cc.gradient, rtol=1e-11)
        np.testing.assert_allclose(py.hessian, cc.hessian, rtol=1e-10)


def test_newton_on_coarse_derivatives_finds_the_exact_optimum():
    """Newton steps on the coarse derivatives converge to within milliseconds of the optimum
    of the discrete cost (the interior switch near 13.9 s of formation_x0)."""
    from cosim.timing import newton_step, optimize

    system = P.formation(3)
    x0 = P.formation_x0(3)
    best = optimize(system, [0, 1], x0, 0.0, 20.0, tau0=[10.0], step=0.05, tol=1e-10)
    assert best.converged and 12.0 < best.tau[0] < 16.0
    tau = np.array([11.0])
    for _ in range(30):
        st = newton_step(system, [0, 1], tau, x0, 0.0, 20.0, 0.05, coarse=4)
        tau = st.tau
        if st.step_norm < 1e-9:
            break
    assert st.step_norm < 1e-9
    assert abs(tau[0] - best.tau[0]) < 2e-3, (tau, best.tau)


def test_coarse_must_be_0_or_at_least_2():
    system = P.formation(3)
    for bad in (1, -2, 2.0, True):
        with pytest.raises(ValueError, match="coarse must be 0 or an integer >= 2"):
            system.evaluate([0, 1], [3.0], P.formation_x0(3), 0.0, 10.0, 0.05, coarse=bad)


def test_stable_stride_keeps_the_costate_steps_within_rk4s_bound():
    """The largest even stride whose longest costate step H keeps H r <= 2.5, else 0."""
    from cosim.timing.system import RK4_STABLE, stable_stride

    assert RK4_STABLE == 2.5
    assert stable_stride(4, 0.05, 5.8) == 4            # 0.2 s x 5.8 = 1.16
    assert stable_stride(4, 0.05, 20.0) == 2           # 0.2 s x 20 = 4; 0.1 s x 20 = 2
    assert stable_stride(8, 0.05, 12.0) == 4           # 0.4 x 12 = 4.8; 0.2 x 12 = 2.4
    assert stable_stride(4, (0.1, 5.0, 0.3), 4.0) == 2   # the far step binds: 0.6 x 4 = 2.4
    assert stable_stride(4, (0.1, 5.0, 0.3), 5.4) == 0   # 0.6 x 5.4 > 2.5: the exact sweep
    assert stable_stride(0, 0.05, 100.0) == 0
    assert stable_stride(4, 0.05, 0.0) == 4
    with pytest.raises(ValueError, match="step must be > 0"):
        stable_stride(4, 0.0, 1.0)


def _gershgorin(system_data, ev):
    """max over the trajectory's nodes of the Jacobian's largest absolute row sum."""
    jac = P.formation_kernels()["jac"]
    n = ev.states.shape[1]
    out = np.empty((n, n))
    r = 0.0
    for k in range(ev.modes.size):
        jac(int(ev.modes[k]), ev.states[k].copy(), float(ev.times[k]), system_data, out)
        r = max(r, float(np.abs(out).sum(axis=1).max()))
    return r


@pytest.mark.parametrize(("kc", "step"), [(0.5, 0.01), (1.0, 0.02)])
def test_a_stable_stride_keeps_the_coarse_costate_accurate(kc, step):
    """A stiff formation (consensus gain 0.5-1, |lambda| up to ~80 1/s): 8 grid steps per
    costate step are beyond RK4's bound, and at the unit gain the costate grows without
    bound; stable_stride's choice (the exact sweep when it is 0) stays within 1e-4."""
    from cosim.timing.system import stable_stride

    data = P.formation_data(kc=kc, spacing=8.0)
    system = P.formation(3, data=data)
    ev = system.evaluate([1], [], P.formation_x0(3), 0.0, 20.0, step, order=1)
    r = _gershgorin(data, ev)
    assert 8 * step * r > 2.5
    if kc == 1.0:
        assert _rel_err(ev, 8)[1] > 1e3
    s = stable_stride(8, step, r)
    assert s < 8
    if s:
        assert _rel_err(ev, s)[1] < 1e-4
