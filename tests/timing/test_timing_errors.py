"""Bad input raises a ValueError that names the problem; no silent NaN."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cosim.timing import Mode, RecedingHorizonTracker, SwitchedSystem, optimize
from cosim.timing import problems as P

X0 = [1.0, 1.0]


@pytest.fixture(scope="module")
def system():
    return P.switchtimeopt_linear()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"tau": [0.6, 0.3]}, r"tau must be sorted: tau\[0\] = 0.6 > tau\[1\] = 0.3"),
        ({"tau": [-0.1, 0.3]}, r"tau\[0\] = -0.1 is outside \[t0, tf\]"),
        ({"tau": [0.2, 1.5]}, r"tau\[1\] = 1.5 is outside \[t0, tf\]"),
        ({"tau": [0.2]}, r"tau has 1 entries, but a sequence of 3 modes needs 2"),
        ({"tau": [0.2, np.nan]}, r"tau must be finite"),
        ({"sequence": [0, 2, 1]}, r"sequence refers to mode 2, but the system has modes 0..1"),
        ({"sequence": [0, -1, 1]}, r"sequence refers to mode -1"),
        ({"sequence": []}, r"sequence must name at least one mode"),
        ({"sequence": [0, 0.5, 1]}, r"integer mode indices"),
        ({"step": 0.0}, r"step must be > 0"),
        ({"step": -1e-3}, r"step must be > 0"),
        ({"step": float("nan")}, r"step must be a finite number"),
        ({"tf": 0.0}, r"tf must be greater than t0"),
        ({"x0": [1.0, 1.0, 1.0]}, r"x0 has 3 entries, the system has 2 states"),
        ({"x0": [1.0, np.inf]}, r"x0 must be finite"),
    ],
)
def test_bad_input(system, kwargs, match):
    args = {"sequence": [0, 1, 0], "tau": [0.2, 0.5], "x0": X0, "t0": 0.0, "tf": 1.0, "step": 1e-2}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        system.evaluate(**args)


def test_non_finite_state_names_the_time():
    # dx/dt = x^2 from x0 = 1 blows up at t = 1.
    blow = SwitchedSystem(
        [
            Mode(lambda x, t: x**2, lambda x, t: np.diag(2 * x)),
            Mode(lambda x, t: -x, lambda x, t: -np.eye(1)),
        ],
        cost=lambda x, t: float(x @ x),
        cost_grad=lambda x, t: 2 * x,
    )  # fmt: skip
    msg = r"non-finite state or cost during integration at t = 1\.0"
    with pytest.raises(ValueError, match=msg):
        blow.evaluate([0, 1], [1.9], [1.0], 0.0, 2.0, step=1e-3)
    with pytest.raises(ValueError, match=r"at t = "):
        optimize(blow, [0, 1], [1.0], 0.0, 2.0, tau0=[1.9], step=1e-3)


def test_non_finite_cost_names_the_time():
    sys_ = SwitchedSystem(
        [Mode(lambda x, t: np.ones(1), lambda x, t: np.zeros((1, 1)))],
        cost=lambda x, t: np.log(1.0 - x[0]) if x[0] < 1 else np.nan,
        cost_grad=lambda x, t: np.array([-1.0 / (1.0 - x[0])]),
    )
    with pytest.raises(ValueError, match=r"non-finite state or cost .* at t = 0\.5"):
        sys_.evaluate([0], [], [0.5], 0.0, 1.0, step=0.01)


def test_wrong_callback_shapes():
    bad = SwitchedSystem(
        [Mode(lambda x, t: np.zeros(3), lambda x, t: np.zeros((2, 2)))],
        cost=lambda x, t: 0.0,
        cost_grad=lambda x, t: np.zeros(2),
    )
    with pytest.raises(ValueError, match=r"mode 0 f returned shape \(3,\), expected \(2,\)"):
        bad.evaluate([0], [], X0, 0.0, 1.0, 0.1)


def test_bad_constructor_and_solver_arguments(system):
    with pytest.raises(ValueError, match="at least one mode"):
        SwitchedSystem([], cost=len, cost_grad=len)
    with pytest.raises(ValueError, match=r"modes\[0\] is int, expected Mode"):
        SwitchedSystem([1], cost=len, cost_grad=len)
    with pytest.raises(ValueError, match=r"Mode\.f must be callable"):
        Mode(1, len)
    with pytest.raises(ValueError, match="rhs must be a numba @njit function"):
        SwitchedSystem.from_kernels(2, 2, rhs=len, jac=len, cost=len, cost_grad=len, cost_hess=len)
    with pytest.raises(ValueError, match="data must be a 1-D float64"):
        SwitchedSystem.from_kernels(6, 3, data=[1.0], **P.formation_kernels())
    with pytest.raises(ValueError, match="tol must be a positive number"):
        optimize(system, [0, 1], X0, 0.0, 1.0, tol=0.0)
    with pytest.raises(ValueError, match="order must be 0, 1 or 2"):
        system.evaluate([0, 1], [0.5], X0, 0.0, 1.0, 0.1, order=3)
    with pytest.raises(TypeError):
        optimize(system, [0, 1], X0, 0.0, 1.0, gtol=1e-3)  # unknown keyword
    with pytest.raises(ValueError, match="horizon must be a positive"):
        RecedingHorizonTracker(system, [0, 1], horizon=0.0)
    trk = RecedingHorizonTracker(system, [0, 1], horizon=1.0, step=0.01)
    with pytest.raises(ValueError, match=r"call reset\(t\) before update"):
        trk.update(0.0, X0)
    with pytest.raises(ValueError, match="tau0 has 2 entries, the sequence needs 1"):
        trk.reset(0.0, tau0=[0.1, 0.2])


def test_insertion_gradient_needs_the_costate(system):
    ev = system.evaluate([0], [], X0, 0.0, 1.0, 0.1, order=0)
    with pytest.raises(ValueError, match="needs the costate"):
        ev.insertion_gradient(1)
    ev = system.evaluate([0], [], X0, 0.0, 1.0, 0.1, order=1)
    with pytest.raises(ValueError, match="mode 5 does not exist"):
        ev.insertion_gradient(5)


@pytest.mark.slow
def test_compiled_engine_is_loaded_from_the_cache_by_a_new_process():
    code = textwrap.dedent(
        """
        from cosim.timing import problems as P
        s = P.fishing()
        s.evaluate([0, 1, 0], [2.0, 4.0], [0.5, 0.7], 0.0, 12.0, 0.05)
        """
    )
    env_run = [sys.executable, "-c", code]
    subprocess.run(env_run, check=True, capture_output=True)  # fills the cache if needed
    import os

    env = dict(os.environ, NUMBA_DEBUG_CACHE="1")
    out = subprocess.run(env_run, check=True, capture_output=True, text=True, env=env).stdout
    assert "_evaluate_" in out and "data loaded" in out
    assert "data saved" not in out, out


def test_fast_input_check_agrees_with_the_general_one(system):
    # check() has a fast path for the on-line loop's input types; it must give the same
    # normalised inputs and leave everything unusual (and every error) to the general path.
    general = SwitchedSystem.check.__get__(system)
    system_slow = P.switchtimeopt_linear()
    system_slow._check_fast = lambda *a: None
    x = np.array(X0)
    valid = [
        ([0, 1, 0], [0.2, 0.5], x, 0.0, 1.0, 1e-2),
        ((0, 1, 0), np.array([0.2, 0.5]), x, 0, 1, 0.01),
        (np.array([0, 1, 0]), (0.0, 1.0), x, np.float64(0.0), 1.0, 1e-2),
        ([1], [], x, 0.5, 1.0, 1e-2),
        ([0, 1, 0], [0.2, 0.5], [1.0, 1.0], 0.0, 1.0, 1e-2),  # x0 a list: general path
        ([0, True, 0], [0.2, 0.5], x, 0.0, 1.0, 1e-2),  # NumPy makes the list all-int
    ]
    for args in valid:
        a = general(*args)
        b = system_slow.check(*args)
        assert len(a) == len(b) == 6
        for u, v in zip(a, b, strict=True):
            assert type(u) is type(v)
            np.testing.assert_array_equal(u, v)
            assert getattr(u, "dtype", None) == getattr(v, "dtype", None)
    invalid = [
        ([0, 1, 0], [0.6, 0.3], x, 0.0, 1.0, 1e-2),
        ([0, 1, 0], [0.2, 1.5], x, 0.0, 1.0, 1e-2),
        ([0, 1, 0], [0.2, float("nan")], x, 0.0, 1.0, 1e-2),
        ([0, 1, 0], [0.2], x, 0.0, 1.0, 1e-2),
        ([0, 2, 1], [0.2, 0.5], x, 0.0, 1.0, 1e-2),
        ([], [], x, 0.0, 1.0, 1e-2),
        ([0, 1, 0], [0.2, 0.5], x, 0.0, 1.0, 0.0),
        ([0, 1, 0], [0.2, 0.5], x, 0.0, 1.0, float("inf")),
        ([0, 1, 0], [0.2, 0.5], x, 1.0, 1.0, 1e-2),
        ([0, 1, 0], [0.2, 0.5], np.array([1.0, np.inf]), 0.0, 1.0, 1e-2),
        ([0, 1, 0], [0.2, 0.5], np.array([1.0, 1.0, 1.0]), 0.0, 1.0, 1e-2),
    ]
    for args in invalid:
        assert system._check_fast(*args) is None
        with pytest.raises(ValueError):
            general(*args)
