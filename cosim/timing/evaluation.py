"""The records of a switched system: its modes and an evaluation's results (trajectory,
cost, derivatives, the costate on demand)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from cosim.timing.system import SwitchedSystem

__all__ = ["Evaluation", "Mode"]


@dataclass(frozen=True)
class Mode:
    """One mode of a switched system, dx/dt = f(x, t).

    Parameters
    ----------
    f : callable
        ``f(x, t) -> (n,)``, the vector field.
    dfdx : callable
        ``dfdx(x, t) -> (n, n)``, its Jacobian.
    fxx : callable, optional
        ``fxx(x, t, lam, u, v) -> float``, the contraction ``lam . f_xx[u, v]`` (all (n,)).
        Without it the engine takes a central difference of ``dfdx``.
    ft : callable, optional
        ``ft(x, t) -> (n,)``, the partial derivative in t. Without it: a central difference of f.
    vjp : callable, optional
        ``vjp(x, t, v) -> (n,)``, the vector-Jacobian product ``v . dfdx(x, t)``; the costate
        sweep uses it instead of forming Jacobians (when every mode gives one).
    """

    f: Callable
    dfdx: Callable
    fxx: Callable | None = None
    ft: Callable | None = None
    vjp: Callable | None = None

    def __post_init__(self):
        for name in ("f", "dfdx"):
            if not callable(getattr(self, name)):
                raise ValueError(f"Mode.{name} must be callable")
        for name in ("fxx", "ft", "vjp"):
            v = getattr(self, name)
            if v is not None and not callable(v):
                raise ValueError(f"Mode.{name} must be callable or None")


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Cost and derivatives of one switching-time vector (returned by ``SwitchedSystem.evaluate``).

    Attributes
    ----------
    cost : float
        J(tau), the integral of L over [t0, tf].
    gradient : ndarray (M,) or None
        dJ/dtau (None when not requested).
    hessian : ndarray (M, M) or None
        d2J/dtau2 (None when not requested).
    times : ndarray (K+1,)
        Grid nodes, s; every switching time is a node.
    states : ndarray (K+1, n)
        x at the nodes.
    costate : ndarray (K+1, n) or None
        lam at the nodes (with the exact gradient; None with ``coarse`` derivatives).
    modes : ndarray (K,) of int
        Mode active on each grid step.
    sequence, tau, x0, t0, tf, step
        The inputs (``step`` a float or ``(step, near, far_step)``).
    """

    cost: float
    gradient: np.ndarray | None
    hessian: np.ndarray | None
    times: np.ndarray
    states: np.ndarray
    _costate: np.ndarray | None = field(repr=False)
    modes: np.ndarray
    sequence: tuple[int, ...]
    tau: np.ndarray
    x0: np.ndarray
    t0: float
    tf: float
    step: float | tuple[float, float, float]
    _system: SwitchedSystem = field(repr=False)
    # (j_lo, data): the costate sweep stopped at node j_lo (the first switching time); the rows
    # before it are computed on first access, with the model data as it was at evaluation.
    _head: tuple | None = field(default=None, repr=False)
    # Running cost at the nodes (K+1,) and the model data's bytes at evaluation, for a
    # single-mode evaluation: what a later evaluation needs to share its forward prefix.
    _running: np.ndarray | None = field(default=None, repr=False)
    _data: bytes | None = field(default=None, repr=False)

    @property
    def costate(self) -> np.ndarray | None:
        """lam at the nodes, (K+1, n) (None without the exact gradient)."""
        if self._head is not None:
            j_lo, data = self._head
            lam = self._costate
            eng = self._system._engine(self.states.shape[1])
            args = (data, self.times, self.modes, j_lo, self.states, lam)
            if self._system._compiled:  # numba code does not consult numpy's error state
                status, t_bad = eng.costate_head(*args)
            else:
                with np.errstate(all="ignore"):
                    status, t_bad = eng.costate_head(*args)
            if status:
                raise ValueError(f"non-finite costate during integration at t = {t_bad:.9g} s")
            object.__setattr__(self, "_head", None)
        return self._costate

    def coarse_costate(self, stride: int = 4) -> tuple[np.ndarray, np.ndarray]:
        """The costate at about every ``stride``-th node, without the exact sweep.

        RK4 of the costate equation (paper eq. 5) backwards over ``stride`` grid steps at a
        time, on this trajectory's nodes: about half a Jacobian per grid step instead of the
        four of ``order >= 1``, error O((stride * step)^4) against :attr:`costate` (which is
        the exact derivative of the computed cost). For first-order tests such as where an
        insertion gradient is negative, not for Newton steps. A single-mode evaluation, any
        order.

        Returns
        -------
        (idx, lam) : (k,) int node indices, ascending from 0 to K; (k, n) lam there.
        """
        if self._data is None:
            raise ValueError("coarse_costate needs a single-mode evaluation")
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 2:
            raise ValueError(f"coarse_costate: stride must be an integer >= 2, got {stride!r}")
        K = self.times.shape[0] - 1
        n = self.states.shape[1]
        idx = np.empty(K + 1, dtype=np.int64)
        lam = np.empty((K + 1, n))
        data = np.frombuffer(self._data, dtype=np.float64).copy()
        eng = self._system._engine(n)
        args = (data, self.times, self.modes, K, self.states, stride, idx, lam, 0, _NO_AN,
                _NO_AN[0], _NO_AMODE, False)
        if self._system._compiled:  # numba code does not consult numpy's error state
            cnt, status, t_bad = eng.costate_coarse(*args)
        else:
            with np.errstate(all="ignore"):
                cnt, status, t_bad = eng.costate_coarse(*args)
        if status:
            raise ValueError(f"non-finite costate during integration at t = {t_bad:.9g} s")
        return idx[:cnt][::-1].copy(), lam[:cnt][::-1].copy()

    def insertion_gradient(self, mode: int) -> np.ndarray:
        """Mode-insertion gradient d(s) = lam(s) (f_mode - f_c)(x(s), s) at the grid nodes.

        Negative values mark times where inserting ``mode`` for a short while into the running
        mode c lowers the cost. Needs the costate (evaluate with ``order >= 1``).

        Returns
        -------
        ndarray (K+1,), at ``self.times``.
        """
        if self.costate is None:
            raise ValueError("insertion_gradient needs the costate: evaluate with order >= 1")
        return self._system._insertion(self, mode)

    def best_insertion(self, mode: int) -> tuple[float, float]:
        """(s, d(s)) at the minimum of the insertion gradient of ``mode`` over the horizon."""
        d = self.insertion_gradient(mode)
        k = int(np.argmin(d))
        return float(self.times[k]), float(d[k])


def _new_frozen(cls, fields: dict):
    """``cls(**fields)`` for a frozen dataclass without ``__post_init__``, built without its
    generated ``__init__``, which sets each field through ``object.__setattr__`` (2.6 us for
    Evaluation's 17 fields against 0.5 us; the on-line loop builds three records per update).
    For this package's own records, whose values are checked already: ``fields`` names every
    field, defaults included (tests compare the result with ``cls(**fields)``)."""
    obj = object.__new__(cls)
    obj.__dict__.update(fields)
    return obj


_NO_AMODE = np.zeros(1, dtype=np.int64)
_NO_AN = np.zeros((1, 1, 1))  # typed stand-ins: coarse_costate keeps no Jacobians
