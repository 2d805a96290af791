"""The formation model's compiled kernels, chosen once: one set per variant of the model.

Every kernel below is a template written once, with the speed saturation as the global flag
``SAT``. :func:`kernel_set` compiles the templates with ``SAT`` bound to one variant, a
compile-time constant, so neither variant's machine code carries the other's branch (a
run-time flag lets the compiler speculate the saturation's arithmetic into the paper's model).
:class:`~cosim.formation.FormationModel` takes its set when it is built; every caller then
uses that set and none asks which variant it has. The implementations, one each, are in
``law.py``, ``fxx.py``, ``insertion.py``, ``cost.py`` and ``table.py``.

Numba's on-disk cache checks only the file of the function it compiles, and the kernels inline
code from those files (and from cosim.mission and cosim.timing._engine): each compiled kernel's
name carries a digest of the source stamps of everything it reaches, and of ``layout.py``'s
constants, so an edit of any of them recompiles it (cosim.timing._engine's way).
"""

from __future__ import annotations

import hashlib
import threading
from typing import Any

from numba import njit

from cosim.formation import layout
from cosim.formation.cost import _cost, _cost_grad, _cost_hess
from cosim.formation.fxx import _fxx_impl
from cosim.formation.insertion import _insertion_impl
from cosim.formation.law import _ft_impl, _jac_impl, _rhs_impl, _rk4_impl, _vjp_impl
from cosim.formation.table import _tabulate
from cosim.timing._engine import _copy, _stamp, _stamp_deep, source_digest

__all__ = ["FormationKernels", "kernel_set"]

# Placeholders so the module imports and linters see the names; kernel_set binds them.
SAT = False  # the variant: the smooth speed saturation on (True) or off (the paper's model)
JAC = None  # the set's Jacobian kernel, for _stiffness


# ---------------------------------------------------------------------------------------------
# templates (signatures: cosim.timing's kernel contract, where it has the kernel)


def _rhs(mode, x, t, data, out):
    """``out[:] = f_mode(x, t)``: (2N,) planar velocities, m/s."""
    _rhs_impl(mode, x, t, data, out, SAT)


def _jac(mode, x, t, data, out):
    """``out = df_mode/dx``: (2N, 2N), 1/s."""
    _jac_impl(mode, x, t, data, out, SAT)


def _vjp(mode, x, t, data, v, out):
    """``out[:] = v . df_mode/dx`` (2N,) without forming the Jacobian: O(N^2), one square
    root per pair of vehicles."""
    _vjp_impl(mode, x, t, data, v, out, SAT)


def _fxx(mode, x, t, data, lam, u, v):
    """``lam . f_xx[u, v]``: f_mode's second derivative contracted (the leader's law is linear
    in x, and so is the feed-forward of it; with the saturation, the chain rule through it)."""
    return _fxx_impl(mode, x, t, data, lam, u, v, SAT)


def _ft(mode, x, t, data, out):
    """``out = partial f_mode / partial t``: (2N,), m/s^2. Only the autonomous leader sees p(t)
    move (and, through the feed-forward, its followers)."""
    _ft_impl(mode, x, t, data, out, SAT)


def _insertion(cur, data, T, X, LAM, out):
    """Mode-insertion gradients of every autonomous leader into the running mode ``cur``.

    ``out[q, j] = lam(t_q) . (f_j - f_cur)(x(t_q), t_q)`` for every vehicle index j
    (0 for the running leader; while pilot-flown, column of the flown vehicle = handing it
    back to itself). The same numbers as the engine's insertion gradient mode by mode, for all
    N modes in one O(N^2) pass per node instead of N: f_j - f_cur is nonzero only in the rows
    of the two vehicles that swap roles (in every row with the feed-forward on: still O(N^2)).

    Parameters
    ----------
    cur : int
        Mode running over the whole trajectory.
    data : kernels' data array
    T : (K+1,) node times, s.
    X : (K+1, 2N) states, m.
    LAM : (K+1, 2N) costates.
    out : (K+1, N) float64, written.
    """
    _insertion_impl(cur, data, T, X, LAM, out, SAT)


def _rk4(mode, x, t, h, nsteps, data, k1, k2, k3, k4, tmp):
    """``nsteps`` RK4 steps of ``h`` s in mode ``mode`` from time ``t``: x (2N,) advanced in
    place; k1 .. tmp (2N,) work arrays."""
    _rk4_impl(mode, x, t, h, nsteps, data, k1, k2, k3, k4, tmp, SAT)


@njit(cache=True, nogil=True, inline="always")
def _max_abs_row_sum(A):
    r = 0.0
    for i in range(A.shape[0]):
        s = 0.0
        for k in range(A.shape[1]):
            s += abs(A[i, k])
        r = max(r, s)
    return r


def _stiffness(mode, x, t, data, A):
    """Gershgorin's bound max_i sum_k |df_mode/dx|_ik >= |lambda|, 1/s; A (2N, 2N) work."""
    # JAC is a global, not an argument: numba types a dispatcher argument on every call
    JAC(mode, x, t, data, A)
    return _max_abs_row_sum(A)


# ---------------------------------------------------------------------------------------------
# the sets


class FormationKernels:
    """One variant's compiled kernels, as attributes.

    Attributes
    ----------
    saturated : bool
        The variant: the smooth speed saturation on, or off (the paper's model).
    rhs, jac, vjp, fxx, ft, cost, cost_grad, cost_hess
        The engine's kernels (:meth:`engine`; signatures in :mod:`cosim.timing`).
    insertion
        ``(cur, data, T, X, LAM, out)``: every autonomous leader's insertion gradient.
    rk4
        ``(mode, x, t, h, nsteps, data, k1, k2, k3, k4, tmp)``: PlanarFleet's integrator.
    stiffness
        ``(mode, x, t, data, A) -> float``: Gershgorin's bound on |lambda|, 1/s.
    tabulate
        ``(data, t0, tf, step, k1, far)``: the path table's fill (the same in both sets).
    """

    __slots__ = ("cost", "cost_grad", "cost_hess", "ft", "fxx", "insertion", "jac", "rhs", "rk4",
                 "saturated", "stiffness", "tabulate", "vjp")

    def __init__(self, saturated: bool, **kernels: Any):
        self.saturated = saturated
        for name, fn in kernels.items():
            setattr(self, name, fn)

    def engine(self) -> dict[str, Any]:
        """The kernels of cosim.timing's contract, as keyword arguments for the engine."""
        return {name: getattr(self, name) for name in
                ("rhs", "jac", "fxx", "ft", "vjp", "cost", "cost_grad", "cost_hess")}

    def __reduce__(self):
        # a set pickles as its variant: the receiving process takes (or builds) its own
        return kernel_set, (self.saturated,)

    def __repr__(self) -> str:
        return f"FormationKernels(saturated={self.saturated})"


def _compiled(template, g: dict, name: str):
    """``template`` with the globals ``g``, jitted (cache=True, nogil=True) under ``name``
    and a digest of the source stamps of every jitted function it reaches and of layout.py."""
    deps = [_stamp(template), source_digest(layout.__file__)]
    deps += [_stamp_deep(g[nm]) for nm in template.__code__.co_names
             if hasattr(g.get(nm), "py_func")]
    tag = hashlib.sha256(repr(deps).encode()).hexdigest()[:16]
    return njit(cache=True, nogil=True)(_copy(template, g, f"{name}_{tag}"))


_SETS: dict[bool, FormationKernels] = {}
_SHARED: dict[str, Any] = {}
_LOCK = threading.Lock()


def kernel_set(saturated: bool) -> FormationKernels:
    """The compiled kernels of one variant: built on first use (no compiling: numba compiles,
    or loads from its cache, at each kernel's first call), then shared."""
    saturated = bool(saturated)
    got = _SETS.get(saturated)
    if got is not None:
        return got
    with _LOCK:
        if saturated not in _SETS:
            _SETS[saturated] = _build(saturated)
        return _SETS[saturated]


def _build(saturated: bool) -> FormationKernels:
    if not _SHARED:   # the kernels that do not see the saturation: one copy for both sets
        for name, template in (("formation_cost", _cost), ("formation_cost_grad", _cost_grad),
                               ("formation_cost_hess", _cost_hess), ("_tabulate", _tabulate)):
            _SHARED[name] = _compiled(template, template.__globals__, name)
    g = dict(globals())
    g["SAT"] = saturated
    sfx = "_sat" if saturated else ""
    k = {name: _compiled(template, g, f"{public}{sfx}") for name, template, public in (
        ("rhs", _rhs, "formation_rhs"), ("jac", _jac, "formation_jac"),
        ("vjp", _vjp, "formation_vjp"), ("fxx", _fxx, "formation_fxx"),
        ("ft", _ft, "formation_ft"), ("insertion", _insertion, "formation_insertion"),
        ("rk4", _rk4, "_rk4_fleet"))}
    g["JAC"] = k["jac"]
    k["stiffness"] = _compiled(_stiffness, g, f"_stiffness{sfx}")
    return FormationKernels(saturated, cost=_SHARED["formation_cost"],
                            cost_grad=_SHARED["formation_cost_grad"],
                            cost_hess=_SHARED["formation_cost_hess"],
                            tabulate=_SHARED["_tabulate"], **k)


#: The kernels' public names (cosim.formation.formation_rhs, ...): (variant, attribute).
_PUBLIC = {
    "formation_rhs": (False, "rhs"), "formation_rhs_sat": (True, "rhs"),
    "formation_jac": (False, "jac"), "formation_jac_sat": (True, "jac"),
    "formation_vjp": (False, "vjp"), "formation_vjp_sat": (True, "vjp"),
    "formation_fxx": (False, "fxx"), "formation_fxx_sat": (True, "fxx"),
    "formation_ft": (False, "ft"), "formation_ft_sat": (True, "ft"),
    "formation_insertion": (False, "insertion"), "formation_insertion_sat": (True, "insertion"),
    "formation_cost": (False, "cost"), "formation_cost_grad": (False, "cost_grad"),
    "formation_cost_hess": (False, "cost_hess"),
}
