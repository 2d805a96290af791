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
