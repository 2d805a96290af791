"""Switched systems and their evaluation (cost, gradient, Hessian).

The records it returns live in cosim.timing.evaluation, the step argument's rules in
cosim.timing.grid (both re-exported here).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from cosim.timing import _engine
from cosim.timing.adapters import python_kernels
from cosim.timing.evaluation import Evaluation, Mode, _new_frozen
from cosim.timing.grid import RK4_STABLE, _check_step, grid_args, stable_stride

__all__ = ["RK4_STABLE", "Evaluation", "Mode", "SwitchedSystem", "grid_args", "stable_stride"]


class SwitchedSystem:
    """A switched system dx/dt = f_{a(t)}(x, t) with running cost L(x, t).

    Parameters
    ----------
    modes : sequence of Mode
        The modes; a mode sequence refers to them by index.
    cost : callable
        ``L(x, t) -> float``.
    cost_grad : callable
        ``L_x(x, t) -> (n,)``.
    cost_hess : callable, optional
        ``L_xx(x, t) -> (n, n)``; without it a central difference of ``cost_grad``.
    n_states : int, optional
        n; when given, an x0 of another length is rejected (otherwise n is taken from x0).

    Notes
    -----
    Buffers are allocated once per problem shape and the last forward pass is kept, so asking for
    cost, gradient and Hessian at the same point costs one forward and one backward pass.
    ``nfev`` counts forward passes, ``njev`` costate passes, ``nhev`` Hessian passes.
    Use :meth:`from_kernels` for the compiled fast path.
    """

    def __init__(
        self,
        modes: Sequence[Mode],
        cost: Callable,
        cost_grad: Callable,
        cost_hess: Callable | None = None,
        *,
        n_states: int | None = None,
    ):
        if n_states is not None and (not isinstance(n_states, (int, np.integer)) or n_states < 1):
            raise ValueError(f"n_states must be a positive integer, got {n_states!r}")
        modes = tuple(modes)
        if not modes:
            raise ValueError("SwitchedSystem needs at least one mode")
        for i, m in enumerate(modes):
            if not isinstance(m, Mode):
                raise ValueError(f"modes[{i}] is {type(m).__name__}, expected Mode")
        for name, fn in (("cost", cost), ("cost_grad", cost_grad)):
            if not callable(fn):
                raise ValueError(f"{name} must be callable")
        if cost_hess is not None and not callable(cost_hess):
            raise ValueError("cost_hess must be callable or None")
        self.modes = modes
        self.n_modes = len(modes)
        self.n_states: int | None = None if n_states is None else int(n_states)
        self._py = (cost, cost_grad, cost_hess)
        self._bound: _engine.Bound | None = None
        self._bound_n: int | None = None
        self._compiled = False
        self._vjp = all(m.vjp is not None for m in modes)
        self.data = np.zeros(1)
        self._init_state()

    def _init_state(self):
        self._buffers: dict = {}
        self._last = None
        self.nfev = 0
        self.njev = 0
        self.nhev = 0

    @classmethod
    def from_kernels(
        cls,
        n_states: int,
        n_modes: int,
        *,
        rhs,
        jac,
        cost,
        cost_grad,
        cost_hess,
        fxx=None,
        ft=None,
        vjp=None,
        data: np.ndarray | None = None,
    ) -> SwitchedSystem:
        """The compiled fast path: a system from numba ``@njit`` kernels.

        Kernel signatures (``f8[:]`` is a float64 1-D array, ``data`` the array given here)::

            rhs(mode, x, t, data, out)        out[:] = f_mode(x, t)
            jac(mode, x, t, data, out)        out[:, :] = df_mode/dx
            cost(x, t, data) -> float         L(x, t)
            cost_grad(x, t, data, out)        out[:] = L_x
            cost_hess(x, t, data, out)        out[:, :] = L_xx
            fxx(mode, x, t, data, lam, u, v) -> float   lam . f_xx[u, v]   (optional)
            ft(mode, x, t, data, out)         out[:] = partial f_mode / partial t (optional)
            vjp(mode, x, t, data, v, out)     out[:] = v . df_mode/dx (optional; the costate
                                              sweep then forms no Jacobians)

        ``data`` (1-D float64) is read by the kernels on every evaluation; the caller may change
        its contents in place between evaluations (it must keep the same array object).
        Compilation happens at the first evaluation and is cached on disk (``cache=True``).
        """
        self = cls.__new__(cls)
        n_states = int(n_states)
        n_modes = int(n_modes)
        if n_states < 1:
            raise ValueError(f"n_states must be >= 1, got {n_states}")
        if n_modes < 1:
            raise ValueError(f"n_modes must be >= 1, got {n_modes}")
        kernels = {
            "rhs": rhs,
            "jac": jac,
            "cost": cost,
            "cost_grad": cost_grad,
            "cost_hess": cost_hess,
        }
        for name, k in kernels.items():
            if not hasattr(k, "py_func"):
                raise ValueError(f"{name} must be a numba @njit function, got {type(k).__name__}")
        for name, k in (("fxx", fxx), ("ft", ft), ("vjp", vjp)):
            if k is not None and not hasattr(k, "py_func"):
                raise ValueError(f"{name} must be a numba @njit function or None")
        if data is None:
            data = np.zeros(1)
        if not (isinstance(data, np.ndarray) and data.dtype == np.float64 and data.ndim == 1):
            raise ValueError("data must be a 1-D float64 numpy array")
        if data.size == 0:
            raise ValueError("data must have at least one element (numba needs a typed array)")
        kernels["fxx"] = fxx if fxx is not None else _no_fxx()
        kernels["ft"] = ft if ft is not None else _no_ft()
        kernels["vjp"] = vjp if vjp is not None else _no_vjp()
        kernels["HAS_FXX"] = fxx is not None
        kernels["HAS_FT"] = ft is not None
        kernels["HAS_VJP"] = vjp is not None
        self.modes = ()
        self.n_modes = n_modes
        self.n_states = n_states
        self._kernels = kernels
        self._bound = None
        self._bound_n = n_states
        self._compiled = True
        self._vjp = vjp is not None
        self.data = data
        self._init_state()
        return self

    # -- binding ---------------------------------------------------------------------------

    def _engine(self, n: int) -> _engine.Bound:
        if self._bound is None or self._bound_n != n:
            if self._compiled:
                self._bound = _engine.bind_compiled(self._kernels)
            else:
                self._bound = _engine.bind_python(python_kernels(self.modes, self._py, n))
            self._bound_n = n
        return self._bound

    # -- validation ------------------------------------------------------------------------

    def check(self, sequence, tau, x0, t0, tf, step):
        """Validate and normalise inputs.

        Returns (seq int64 (M+1,), tau (M,), x0 (n,), t0, tf, step).
        """
        got = self._check_fast(sequence, tau, x0, t0, tf, step)
        if got is not None:
            return got
        # Plain Python on the small inputs: this runs on every evaluation of the on-line loop.
        try:
            items = list(np.asarray(sequence).reshape(-1).tolist())
        except (TypeError, ValueError):
            raise ValueError(f"sequence must be a list of mode indices, got {sequence!r}") from None
        if not items:
            raise ValueError("sequence must name at least one mode")
        for v in items:
            if isinstance(v, bool) or not (
                isinstance(v, int) or (isinstance(v, float) and v.is_integer())
            ):
                raise ValueError(f"sequence must hold integer mode indices, got {sequence!r}")
            if not 0 <= v < self.n_modes:
                raise ValueError(
                    f"sequence refers to mode {int(v)}, but the system has modes "
                    f"0..{self.n_modes - 1}"
                )
        seq = np.array(items, dtype=np.int64)
        for name, v in (("t0", t0), ("tf", tf)):
            if not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        t0, tf = float(t0), float(tf)
        step = _check_step(step)
        if not tf > t0:
            raise ValueError(f"tf must be greater than t0, got t0={t0}, tf={tf}")
        M = seq.size - 1
        tl = [] if tau is None else np.asarray(tau, dtype=float).reshape(-1).tolist()
        if len(tl) != M:
            raise ValueError(
                f"tau has {len(tl)} entries, but a sequence of {seq.size} modes needs {M}"
            )
        prev = t0
        for i, v in enumerate(tl):
            if not math.isfinite(v):
                raise ValueError(f"tau must be finite, got {tl}")
            if v < t0 or v > tf:
                raise ValueError(f"tau[{i}] = {v} is outside [t0, tf] = [{t0}, {tf}]")
            if v < prev:
                raise ValueError(f"tau must be sorted: tau[{i - 1}] = {prev} > tau[{i}] = {v}")
            prev = v
        tau = np.array(tl, dtype=float)
        x0 = np.array(x0, dtype=float).reshape(-1) if np.ndim(x0) <= 1 else np.asarray(x0)
        if x0.ndim != 1:
            raise ValueError(f"x0 must be 1-D, got shape {np.shape(x0)}")
        if self.n_states is not None and x0.size != self.n_states:
            raise ValueError(f"x0 has {x0.size} entries, the system has {self.n_states} states")
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be finite, got {x0}")
        return seq, tau, x0, t0, tf, step

    def _check_fast(self, sequence, tau, x0, t0, tf, step):
        """check() for the on-line loop's input types (lists/tuples of int, float64 arrays,
        floats), in a third of the time; None when anything is unusual or invalid, and then
        the general path validates (and words the error)."""
        if type(sequence) is list or type(sequence) is tuple:
            items = sequence
        elif type(sequence) is np.ndarray and sequence.ndim == 1 and sequence.dtype.kind in "iu":
            items = sequence.tolist()
        else:
            return None
        if not items:
            return None
        nm = self.n_modes
        for v in items:
            if type(v) is not int or not 0 <= v < nm:
                return None
        if not (type(t0) in _FAST_REALS and type(tf) in _FAST_REALS):
            return None
        t0, tf = float(t0), float(tf)
        # finite, tf > t0 (comparisons with NaN are false)
        if not -math.inf < t0 < tf < math.inf:
            return None
        if type(step) in _FAST_REALS:
            step = float(step)
            if not 0.0 < step < math.inf:
                return None
        elif type(step) is tuple and len(step) == 3:
            h, near, far = step
            if not (type(h) in _FAST_REALS and type(near) in _FAST_REALS
                    and type(far) in _FAST_REALS and 0.0 < h < math.inf
                    and 0.0 <= near < math.inf and h <= far < math.inf):  # fmt: skip
                return None
            step = (float(h), float(near), float(far))
        else:
            return None
        if type(tau) is np.ndarray and tau.ndim == 1 and tau.dtype == np.float64:
            tl = tau.tolist()
            tau = tau.copy()
        elif type(tau) is list or type(tau) is tuple:
            tl = tau
            tau = None
        else:
            return None
        if len(tl) != len(items) - 1:
            return None
        prev = t0
        for v in tl:
            if type(v) is not float and type(v) is not int:
                return None
            # also rejects NaN (all comparisons false)
            if not (prev <= v <= tf):
                return None
            prev = v
        if tau is None:
            tau = np.array(tl, dtype=float)
        if not (type(x0) is np.ndarray and x0.ndim == 1 and x0.dtype == np.float64):
            return None
        if self.n_states is not None and x0.size != self.n_states:
            return None
        x0 = x0.copy()
        if not math.isfinite(x0.dot(x0)) and not np.all(np.isfinite(x0)):
            return None
        return np.array(items, dtype=np.int64), tau, x0, t0, tf, step

    # -- evaluation ------------------------------------------------------------------------

    def _buf(self, n, M, kmax):
        key = (n, M)
        b = self._buffers.get(key)
        if b is None or b["T"].shape[0] < kmax + 1:
            cap = kmax + 1
            b = {
                "T": np.empty(cap),
                "modes": np.empty(max(cap - 1, 1), dtype=np.int64),
                "node_tau": np.zeros(max(M, 1), dtype=np.int64)[:M],
                "X": np.empty((cap, n)),
                "XM": np.empty((max(cap - 1, 1), n)),
                "LAM": np.empty((cap, n)),
                "LAMM": np.empty((max(cap - 1, 1), n)),
                "G": np.empty(M),
                "H": np.empty((M, M)),
                "KS": np.empty((max(cap - 1, 1), 3, n)),
                "LN": np.empty((cap, n)),
                "JC": np.empty(cap),
                "IDX": np.empty(cap, dtype=np.int64),
                "LC": np.empty((cap, n)),
                "NODES": np.empty(cap, dtype=np.int64),
                "AMODE": np.empty(cap, dtype=np.int64),
            }
            # Node Jacobians are kept for the Hessian pass unless that takes too much memory.
            store = (cap - 1) * n * n <= _MAX_STORED_JACOBIAN_ENTRIES
            b["store_A"] = store
            b["AN"] = np.empty((cap, n, n) if store else (1, n, n))
            # evaluate's arguments in the engine's order, around (stored, JC, prefix, stride)
            b["args"] = tuple(b[k] for k in ("T", "modes", "node_tau", "X", "XM", "LAM",
                                             "LAMM", "G", "H", "KS", "AN", "LN"))
            b["args_c"] = (b["IDX"], b["LC"], b["NODES"], b["AMODE"])
            self._buffers[key] = b
        return b

    def evaluate(
        self,
        sequence: Sequence[int],
        tau,
        x0,
        t0: float,
        tf: float,
        step: float = 1e-3,
        *,
        order: int = 2,
        prefix: Evaluation | None = None,
        coarse: int = 0,
    ) -> Evaluation:
        """Cost, gradient and Hessian of J(tau) for a mode sequence.

        Parameters
        ----------
        sequence : sequence of int (M+1,)
            Mode indices a_1..a_{M+1}.
        tau : array_like (M,)
            Switching times, t0 <= tau_1 <= ... <= tau_M <= tf, s.
        x0 : array_like (n,)
            State at t0.
        t0, tf : float
            Horizon, s.
        step : float or (float, float, float)
            RK4 step, s (the step containing a switching time is split there); or
            ``(step, near, far_step)``: ``step`` over the first round(near / step) steps from
            ``t0``, ``far_step`` beyond (a grid that coarsens along the horizon, where the
            prediction is smooth). Evaluations that share a prefix need the same ``step``.
        order : {0, 1, 2}
            0: cost only; 1: + gradient and costate; 2: + Hessian.
        prefix : Evaluation, optional
            An evaluation of this system of the single mode ``sequence[0]`` from the same
            ``x0``, ``t0`` and ``step`` with the model data unchanged (e.g. the "stay"
            prediction of a receding-horizon loop): its trajectory up to the grid node before
            ``tau_1`` is this one's too, so the forward pass starts there. The results are the
            same as without (bit for bit); only the work is less.
        coarse : int
            0 (default): the exact derivatives of the computed (discrete) cost. An integer >= 2:
            the continuous problem's derivatives from the costate equation (paper eq. 5)
            integrated by RK4 over ``coarse`` grid steps at a time on this trajectory's nodes
            (gradient lam(tau_i) (f_{a_i} - f_{a_i+1}), paper eq. 6; Hessian by the forward
            sensitivities over the same steps): within O((coarse * step)^4) of the exact ones
            (about 1e-5 relative at 4 x 0.05 s on the formation) at about a fifth of the
            work. The cost and trajectory are the same either way; ``costate`` is then None
            (it is known at the coarse nodes only).

        Raises
        ------
        ValueError
            Bad input, a ``prefix`` that does not fit, or a non-finite state, cost or costate
            during integration (with the time).
        """
        if order not in (0, 1, 2):
            raise ValueError(f"order must be 0, 1 or 2, got {order!r}")
        if isinstance(coarse, bool) or not isinstance(coarse, int) or coarse < 0 \
                or coarse == 1:
            raise ValueError(f"coarse must be 0 or an integer >= 2, got {coarse!r}")
        seq, tau, x0, t0, tf, step = self.check(sequence, tau, x0, t0, tf, step)
        h, k1, far = grid_args(step)
        n = x0.size
        M = tau.size
        n_base = (tf - t0) / h   # at most this many base steps (fewer where far > h)
        kmax = max(math.ceil(n_base - 1e-9 * n_base), 1) + M
        data = self.data
        data_bytes = data.tobytes()
        x0_bytes = x0.tobytes()
        key = (seq.tobytes(), tau.tobytes(), x0_bytes, t0, tf, step, data_bytes, coarse)
        seq_t = tuple(seq.tolist())
        b = self._buf(n, M, kmax)
        eng = self._engine(n)
        last = self._last
        if last is not None and last["key"] == key and last["buf"] is b:
            K, J, level = last["K"], last["J"], last["level"]
            while level < order:
                # coarse: gradient and Hessian in one pass (they share the coarse costate)
                level = order if coarse else level + 1
                if level == 1:
                    last["stored_A"] = b["store_A"] and (order >= 2 or not self._has_vjp())
                status, t_bad = (eng.derivs_coarse if coarse else eng.derivs)(
                    level, level, seq, data, b["T"], b["modes"], K, b["X"], b["XM"],
                    b["LAM"], b["LAMM"], b["node_tau"], b["G"], b["H"], b["KS"], b["AN"], b["LN"],
                    last["stored_A"], coarse, b["IDX"], b["LC"], b["NODES"], b["AMODE"],
                )  # fmt: skip
                for lv in range(last["level"] + 1, level + 1):
                    self._count(lv)
                if status:
                    self._last = None
                    self._fail(status, t_bad, b, K)
                last["level"] = level
        else:
            self._last = None
            if prefix is not None:
                pt, px, pj, npre = self._prefix(prefix, seq_t[0], x0_bytes, t0, step,
                                                data_bytes)
            else:
                pt, px, pj, npre = _NO_PREFIX_T, _no_prefix_x(n), _NO_PREFIX_T, 0
            # The node Jacobians are a by-product of the costate sweep without a vjp kernel;
            # with one they cost a Jacobian per step, formed only for the Hessian pass.
            stored = b["store_A"] and (order >= 2 or not self._has_vjp())
            run = eng.evaluate_coarse if coarse else eng.evaluate
            if self._compiled:  # numba code does not consult numpy's error state
                status, K, J, t_bad = run(order, seq, tau, x0, t0, tf, h, k1, far, data, *b["args"],
                                          stored, b["JC"], pt, px, pj, npre, coarse,
                                          *b["args_c"])  # fmt: skip
            else:
                # Overflow is detected and reported with its time below; numpy need not warn.
                with np.errstate(all="ignore"):
                    status, K, J, t_bad = run(order, seq, tau, x0, t0, tf, h, k1, far, data,
                                              *b["args"], stored, b["JC"], pt, px, pj, npre,
                                              coarse, *b["args_c"])  # fmt: skip
            self.nfev += 1
            if order >= 1:
                self.njev += 1
                if order >= 2:
                    self.nhev += 1
            if status:
                self._fail(status, t_bad, b, K)
            self._last = {"key": key, "buf": b, "K": K, "J": J, "level": order,
                          "stored_A": stored}
        head = None
        if order >= 1 and M > 0 and not coarse and b["node_tau"][0] > 0:
            head = (int(b["node_tau"][0]), data.copy())
        # The arrays are copies: the buffers are the next evaluation's. Built without the
        # dataclass's __init__ (see _new_frozen); these are all of Evaluation's fields.
        K1 = K + 1
        return _new_frozen(Evaluation, {
            "cost": float(J),
            "gradient": b["G"].copy() if order >= 1 else None,
            "hessian": b["H"].copy() if order >= 2 else None,
            "times": b["T"][:K1].copy(),
            "states": b["X"][:K1].copy(),
            "_costate": b["LAM"][:K1].copy() if order >= 1 and not coarse else None,
            "modes": b["modes"][:K].copy(),
            "sequence": seq_t,
            "tau": tau,
            "x0": x0,
            "t0": t0,
            "tf": tf,
            "step": step,
            "_system": self,
            "_head": head,
            "_running": b["JC"][:K1].copy() if M == 0 else None,
            "_data": data_bytes if M == 0 else None,
        })  # fmt: skip

    def _has_vjp(self) -> bool:
        return self._vjp

    def _prefix(self, ev, first, x0_bytes, t0, step, data_bytes):
        """Check that ``ev`` can be this evaluation's forward prefix (``first``: the sequence's
        first mode); its arrays."""
        if not isinstance(ev, Evaluation) or ev._system is not self:
            raise ValueError("prefix must be an Evaluation of this system")
        if ev._running is None or len(ev.sequence) != 1 or ev.sequence[0] != first:
            raise ValueError(f"prefix must evaluate the single mode {first} (the "
                             f"sequence's first), got the sequence {ev.sequence}")
        if ev.t0 != t0 or ev.step != step or ev.x0.tobytes() != x0_bytes:
            raise ValueError("prefix must start from the same x0 and t0 with the same step")
        if ev._data != data_bytes:
            raise ValueError("prefix was evaluated with other model data")
        return ev.times, ev.states, ev._running, ev.times.size

    def clear_cache(self) -> None:
        """Forget the kept forward pass (the next evaluation recomputes; for benchmarks)."""
        self._last = None

    def _count(self, level):
        if level == 1:
            self.njev += 1
        elif level == 2:
            self.nhev += 1

    def _fail(self, status, t_bad, b, K):
        what = {1: "state or cost", 2: "costate", 3: "Hessian"}[int(status)]
        raise ValueError(f"non-finite {what} during integration at t = {t_bad:.9g} s")

    def _insertion(self, ev: Evaluation, mode: int) -> np.ndarray:
        mode = int(mode)
        if not 0 <= mode < self.n_modes:
            raise ValueError(f"mode {mode} does not exist (modes 0..{self.n_modes - 1})")
        out = np.empty(ev.times.size)
        self._engine(ev.states.shape[1]).insertion(
            mode, self.data, ev.times, np.ascontiguousarray(ev.modes), ev.times.size - 1,
            ev.states, ev.costate, out,
        )  # fmt: skip
        return out


_MAX_STORED_JACOBIAN_ENTRIES = 4_000_000  # 32 MB of float64

_FAST_REALS = frozenset({float, int, np.float64})  # t0, tf, step types check's fast path takes


_NO_PREFIX_T = np.zeros(1)
_NO_PREFIX_X: dict = {}


def _no_prefix_x(n):
    """A typed (1, n) stand-in for absent prefix states (npre = 0: never read)."""
    got = _NO_PREFIX_X.get(n)
    if got is None:
        got = _NO_PREFIX_X[n] = np.zeros((1, n))
    return got

_DUMMIES: dict = {}


def _no_fxx():
    """A typed stand-in for an absent fxx kernel (never called: HAS_FXX is False)."""
    if "fxx" not in _DUMMIES:
        from numba import njit

        @njit(cache=True, nogil=True)
        def no_fxx(mode, x, t, data, lam, u, v):
            return 0.0

        _DUMMIES["fxx"] = no_fxx
    return _DUMMIES["fxx"]


def _no_vjp():
    """A typed stand-in for an absent vjp kernel (never called: HAS_VJP is False)."""
    if "vjp" not in _DUMMIES:
        from numba import njit

        @njit(cache=True, nogil=True)
        def no_vjp(mode, x, t, data, v, out):
            out[0] = 0.0

        _DUMMIES["vjp"] = no_vjp
    return _DUMMIES["vjp"]


def _no_ft():
    """A typed stand-in for an absent ft kernel (never called: HAS_FT is False)."""
    if "ft" not in _DUMMIES:
        from numba import njit

        @njit(cache=True, nogil=True)
        def no_ft(mode, x, t, data, out):
            out[0] = 0.0

        _DUMMIES["ft"] = no_ft
    return _DUMMIES["ft"]
