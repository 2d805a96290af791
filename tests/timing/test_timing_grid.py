"""A grid that coarsens along the horizon: step ``(h, near, far_step)``."""

import numpy as np
import pytest
import timing_testkernels as tk

from cosim.timing import SwitchedSystem, newton_step


def _system():
    data = tk.random_data(11, 3, 3)
    k = dict(tk.KERNELS)
    k.update(fxx=tk.fxx, ft=tk.ft)
    return SwitchedSystem.from_kernels(3, 3, data=data, **k)


X0 = np.array([0.3, -0.2, 0.5])
GRID = (0.01, 0.5, 0.03)   # 0.01 s over the first 0.5 s, then 0.03 s


def test_nodes_are_the_fine_steps_then_the_coarse_ones_with_every_switch():
    system = _system()
    ev = system.evaluate([1, 0, 2], [0.2345, 1.1111], X0, 0.0, 2.0, GRID, order=0)
    t = ev.times
    fine = np.arange(51) * 0.01
    coarse = 0.5 + np.arange(1, 51) * 0.03   # 0.53 .. 2.0
    want = np.sort(np.concatenate([fine, coarse, [0.2345, 1.1111]]))
    np.testing.assert_allclose(t, want, rtol=0, atol=1e-12)
    assert t[-1] == 2.0 and ev.step == GRID
    # a horizon shorter than the fine span is all fine steps
    short = system.evaluate([1], [], X0, 0.0, 0.3, GRID, order=0)
    np.testing.assert_allclose(np.diff(short.times), 0.01, rtol=1e-9)


def test_one_step_throughout_is_the_plain_step_bit_for_bit():
    """(h, 0, h) is the grid of h: k1 = 0 and far = h give the same node formula."""
    system = _system()
    for seq, tau in (([1, 0], [0.7337]), ([1, 2, 0], [0.5, 1.2])):
        a = system.evaluate(seq, tau, X0, 0.0, 2.0, 0.01)
        b = system.evaluate(seq, tau, X0, 0.0, 2.0, (0.01, 0.0, 0.01))
        assert a.cost == b.cost
        for name in ("gradient", "hessian", "states", "times"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_derivatives_on_the_coarsening_grid_are_those_of_its_cost():
    """The gradient and Hessian stay the exact derivatives of the computed cost, with
    switching times in the fine part, in the coarse part and one in each."""
    system = _system()
    h = 1e-6
    for seq, tau in (([1, 0], [0.2345]), ([1, 0], [1.4321]), ([1, 2, 0], [0.3456, 1.2345])):
        tau = np.array(tau)
        ev = system.evaluate(seq, tau, X0, 0.0, 2.0, GRID)
        M = tau.size
        fd = np.empty(M)
        fdh = np.empty((M, M))
        for i in range(M):
            e = np.zeros(M)
            e[i] = h
            p = system.evaluate(seq, tau + e, X0, 0.0, 2.0, GRID, order=1)
            m = system.evaluate(seq, tau - e, X0, 0.0, 2.0, GRID, order=1)
            fd[i] = (p.cost - m.cost) / (2 * h)
            fdh[:, i] = (p.gradient - m.gradient) / (2 * h)
        np.testing.assert_allclose(ev.gradient, fd, rtol=1e-6, atol=1e-8 * abs(ev.cost))
        scale = np.max(np.abs(fdh))
        np.testing.assert_allclose(ev.hessian, fdh, rtol=1e-5, atol=1e-5 * scale)


def test_the_coarse_part_costs_little_accuracy_where_the_trajectory_is_smooth():
    """Against a fine reference (h / 10 throughout) the coarsening grid's cost is as close
    as RK4's h^4 error at its far step says, and the fine grid's far step closer."""
    system = _system()
    seq, tau = [1, 0], [0.3]
    ref = system.evaluate(seq, tau, X0, 0.0, 2.0, 0.001, order=0).cost
    fine = system.evaluate(seq, tau, X0, 0.0, 2.0, 0.01, order=0).cost
    grid = system.evaluate(seq, tau, X0, 0.0, 2.0, GRID, order=0).cost
    coarse = system.evaluate(seq, tau, X0, 0.0, 2.0, 0.03, order=0).cost
    assert abs(fine - ref) <= abs(grid - ref) <= abs(coarse - ref)
    assert abs(grid - ref) <= 1e-6 * abs(ref)


def test_prefix_and_newton_step_take_the_grid():
    """The stay pass as a prefix gives the same evaluation bit for bit on this grid; a
    prefix of another grid is refused; newton_step passes the grid through."""
    system = _system()
    stay = system.evaluate([1], [], X0, 0.0, 2.0, GRID, order=0)
    for tau in ([0.2345], [1.4321], [0.5]):
        system.clear_cache()
        a = system.evaluate([1, 0], tau, X0, 0.0, 2.0, GRID)
        system.clear_cache()
        b = system.evaluate([1, 0], tau, X0, 0.0, 2.0, GRID, prefix=stay)
        assert a.cost == b.cost and np.array_equal(a.states, b.states)
        assert np.array_equal(a.gradient, b.gradient)
    with pytest.raises(ValueError, match="same step"):
        system.evaluate([1, 0], [0.7], X0, 0.0, 2.0, 0.01, prefix=stay)
    st = newton_step(system, [1, 0], [0.7], X0, 0.0, 2.0, GRID, prefix=stay)
    assert st.evaluation.step == GRID and st.evaluation.times[-1] == 2.0


@pytest.mark.parametrize("step, message", [
    ((0.01, 0.5), r"step must be a number or \(step, near, far_step\)"),
    ((0.01, -0.5, 0.03), r"near span must be >= 0"),
    ((0.01, 0.5, 0.0), r"far_step must be > 0"),
    ((0.01, 0.5, 0.001), r"far_step must be >= step"),
    ((0.0, 0.5, 0.03), r"step must be > 0"),
    ((0.01, float("nan"), 0.03), r"near span must be a finite number"),
])
def test_bad_grids_are_refused(step, message):
    with pytest.raises(ValueError, match=message):
        _system().evaluate([1, 0], [0.5], X0, 0.0, 2.0, step)
