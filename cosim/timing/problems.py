"""Reference switching-time problems: published examples and a formation-like benchmark.

Used by the tests and ``tools/bench_timing.py``; also handy for users trying the engine.

* :func:`switchtimeopt_linear` — the linear example of SwitchTimeOpt.jl's tests
  (A1 = [[-1, 0], [1, 2]], A2 = [[1, 1], [1, -2]], x0 = [1, 1], t in [0, 1], L = x'x;
  published optimum tau* = 0.264866, J* = 5.254543).
* :func:`fishing` — the Lotka-Volterra fishing problem (Sager's benchmark library, also in
  SwitchTimeOpt.jl's examples): prey/predator with fishing on or off, L = (x1-1)^2 + (x2-1)^2 on
  [0, 12], x0 = [0.5, 0.7]; mode 0 no fishing, mode 1 fishing.
* :func:`formation` — N holonomic vehicles in the paper's leader-follower form (§IV-A):
  mode l means "vehicle l leads": dx_l/dt = k_p (p(t) - x_l), followers
  dx_i/dt = k_c sum_{j != i} (||x_i - x_j|| - k)(x_j - x_i); L = 1/2 ||C x - p(t)||^2, C x the
  centroid, p(t) = (v t, a sin(w t)) (default v = 0: a north-south sweep). Compiled kernels
  with analytic f_xx and f_t.

Nothing is compiled at import; the numba kernels compile (and cache) on first use.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from cosim.timing.system import Mode, SwitchedSystem

__all__ = ["fishing", "fishing_kernels", "formation", "formation_x0", "switchtimeopt_linear"]


def switchtimeopt_linear() -> SwitchedSystem:
    """SwitchTimeOpt.jl's linear test problem (plain callables). Use t in [0, 1], x0 = [1, 1]."""
    A1 = np.array([[-1.0, 0.0], [1.0, 2.0]])
    A2 = np.array([[1.0, 1.0], [1.0, -2.0]])
    eye2 = 2.0 * np.eye(2)
    return SwitchedSystem(
        modes=[
            Mode(lambda x, t: A1 @ x, lambda x, t: A1),
            Mode(lambda x, t: A2 @ x, lambda x, t: A2),
        ],
        cost=lambda x, t: float(x @ x),
        cost_grad=lambda x, t: 2.0 * x,
        cost_hess=lambda x, t: eye2,
        n_states=2,
    )


# -- fishing (Lotka-Volterra) --------------------------------------------------------------

_C0, _C1 = 0.4, 0.2  # fishing efficiencies for prey and predator (Sager's benchmark)


@njit(cache=True, nogil=True)
def _fish_rhs(mode, x, t, data, out):
    u = float(mode)
    out[0] = x[0] - x[0] * x[1] - _C0 * x[0] * u
    out[1] = -x[1] + x[0] * x[1] - _C1 * x[1] * u


@njit(cache=True, nogil=True)
def _fish_jac(mode, x, t, data, out):
    u = float(mode)
    out[0, 0] = 1.0 - x[1] - _C0 * u
    out[0, 1] = -x[0]
    out[1, 0] = x[1]
    out[1, 1] = -1.0 + x[0] - _C1 * u


@njit(cache=True, nogil=True)
def _fish_cost(x, t, data):
    return (x[0] - 1.0) ** 2 + (x[1] - 1.0) ** 2


@njit(cache=True, nogil=True)
def _fish_cost_grad(x, t, data, out):
    out[0] = 2.0 * (x[0] - 1.0)
    out[1] = 2.0 * (x[1] - 1.0)


@njit(cache=True, nogil=True)
def _fish_cost_hess(x, t, data, out):
    out[0, 0] = 2.0
    out[0, 1] = 0.0
    out[1, 0] = 0.0
    out[1, 1] = 2.0


@njit(cache=True, nogil=True)
def _fish_fxx(mode, x, t, data, lam, u, v):
    # f0 = x0 - x0 x1 - ..., f1 = -x1 + x0 x1 - ...: the only second derivatives are -/+1 in x0 x1.
    return (lam[1] - lam[0]) * (u[0] * v[1] + u[1] * v[0])


@njit(cache=True, nogil=True)
def _fish_ft(mode, x, t, data, out):
    out[0] = 0.0
    out[1] = 0.0


def fishing_kernels():
    """The fishing problem's kernels (dict for ``SwitchedSystem.from_kernels``)."""
    return {
        "rhs": _fish_rhs,
        "jac": _fish_jac,
        "cost": _fish_cost,
        "cost_grad": _fish_cost_grad,
        "cost_hess": _fish_cost_hess,
        "fxx": _fish_fxx,
        "ft": _fish_ft,
    }


def fishing(compiled: bool = True) -> SwitchedSystem:
    """The Lotka-Volterra fishing problem; use x0 = [0.5, 0.7], t in [0, 12]."""
    k = fishing_kernels()
    if compiled:
        return SwitchedSystem.from_kernels(2, 2, **k)
    return _python_twin(k, 2, 2, np.zeros(1))


# -- formation-like ------------------------------------------------------------------------
# data layout: [k_p, k_c, k, v, a, w]


@njit(cache=True, nogil=True)
def _path(t, data):
    v, a, w = data[3], data[4], data[5]
    return v * t, a * np.sin(w * t)


@njit(cache=True, nogil=True)
def _path_dot(t, data):
    v, a, w = data[3], data[4], data[5]
    return v, a * w * np.cos(w * t)


@njit(cache=True, nogil=True)
def _form_rhs(mode, x, t, data, out):
    kp, kc, k = data[0], data[1], data[2]
    N = x.shape[0] // 2
    pe, pn = _path(t, data)
    for i in range(N):
        if i == mode:
            out[2 * i] = kp * (pe - x[2 * i])
            out[2 * i + 1] = kp * (pn - x[2 * i + 1])
            continue
        se = 0.0
        sn = 0.0
        for j in range(N):
            if j == i:
                continue
            de = x[2 * j] - x[2 * i]
            dn = x[2 * j + 1] - x[2 * i + 1]
            r = np.sqrt(de * de + dn * dn)
            se += (r - k) * de
            sn += (r - k) * dn
        out[2 * i] = kc * se
        out[2 * i + 1] = kc * sn


@njit(cache=True, nogil=True)
def _form_jac(mode, x, t, data, out):
    kp, kc, k = data[0], data[1], data[2]
    N = x.shape[0] // 2
    out[:, :] = 0.0
    for i in range(N):
        if i == mode:
            out[2 * i, 2 * i] = -kp
            out[2 * i + 1, 2 * i + 1] = -kp
            continue
        for j in range(N):
            if j == i:
                continue
            de = x[2 * j] - x[2 * i]
            dn = x[2 * j + 1] - x[2 * i + 1]
            r = np.sqrt(de * de + dn * dn)
            # d/dd of (r - k) d = (r - k) I + d d' / r
            g00 = kc * ((r - k) + de * de / r)
            g01 = kc * (de * dn / r)
            g11 = kc * ((r - k) + dn * dn / r)
            out[2 * i, 2 * j] += g00
            out[2 * i, 2 * j + 1] += g01
            out[2 * i + 1, 2 * j] += g01
            out[2 * i + 1, 2 * j + 1] += g11
            out[2 * i, 2 * i] -= g00
            out[2 * i, 2 * i + 1] -= g01
            out[2 * i + 1, 2 * i] -= g01
            out[2 * i + 1, 2 * i + 1] -= g11


@njit(cache=True, nogil=True)
def _form_fxx(mode, x, t, data, lam, u, v):
    kc = data[1]
    N = x.shape[0] // 2
    s = 0.0
    for i in range(N):
        if i == mode:
            continue
        le = lam[2 * i]
        ln = lam[2 * i + 1]
        for j in range(N):
            if j == i:
                continue
            de = x[2 * j] - x[2 * i]
            dn = x[2 * j + 1] - x[2 * i + 1]
            r = np.sqrt(de * de + dn * dn)
            ue = u[2 * j] - u[2 * i]
            un = u[2 * j + 1] - u[2 * i + 1]
            ve = v[2 * j] - v[2 * i]
            vn = v[2 * j + 1] - v[2 * i + 1]
            ld = le * de + ln * dn
            lu = le * ue + ln * un
            lv = le * ve + ln * vn
            du = de * ue + dn * un
            dv = de * ve + dn * vn
            uv = ue * ve + un * vn
            s += kc * ((lu * dv + lv * du) / r + ld * (uv / r - du * dv / (r * r * r)))
    return s


@njit(cache=True, nogil=True)
def _form_ft(mode, x, t, data, out):
    kp = data[0]
    out[:] = 0.0
    if 0 <= mode < x.shape[0] // 2:
        pe, pn = _path_dot(t, data)
        out[2 * mode] = kp * pe
        out[2 * mode + 1] = kp * pn


@njit(cache=True, nogil=True)
def _form_cost(x, t, data):
    N = x.shape[0] // 2
    pe, pn = _path(t, data)
    ce = 0.0
    cn = 0.0
    for i in range(N):
        ce += x[2 * i]
        cn += x[2 * i + 1]
    ce = ce / N - pe
    cn = cn / N - pn
    return 0.5 * (ce * ce + cn * cn)


@njit(cache=True, nogil=True)
def _form_cost_grad(x, t, data, out):
    N = x.shape[0] // 2
    pe, pn = _path(t, data)
    ce = 0.0
    cn = 0.0
    for i in range(N):
        ce += x[2 * i]
        cn += x[2 * i + 1]
    ce = ce / N - pe
    cn = cn / N - pn
    for i in range(N):
        out[2 * i] = ce / N
        out[2 * i + 1] = cn / N


@njit(cache=True, nogil=True)
def _form_cost_hess(x, t, data, out):
    N = x.shape[0] // 2
    out[:, :] = 0.0
    w = 1.0 / (N * N)
    for i in range(N):
        for j in range(N):
            out[2 * i, 2 * j] = w
            out[2 * i + 1, 2 * j + 1] = w


def formation_kernels(analytic: bool = True):
    """Kernels of the formation-like problem; ``analytic=False`` leaves out fxx and ft."""
    k = {
        "rhs": _form_rhs,
        "jac": _form_jac,
        "cost": _form_cost,
        "cost_grad": _form_cost_grad,
        "cost_hess": _form_cost_hess,
    }
    if analytic:
        k["fxx"] = _form_fxx
        k["ft"] = _form_ft
    return k


def formation_data(kp=0.5, kc=0.05, spacing=8.0, speed=0.0, amplitude=30.0, omega=0.2):
    """The data array [k_p, k_c, k, v, a, w] of :func:`formation` (SI units: m, s, rad/s)."""
    return np.array([kp, kc, spacing, speed, amplitude, omega], dtype=float)


def formation_x0(n_vehicles: int = 3) -> np.ndarray:
    """A start state (2N,), m.

    For N = 3: vehicle 1 north, vehicle 2 south, vehicle 3 east of the origin, with the path
    p(t) = (0, 30 sin(0.2 t)) swinging north first and then south, so the best leader changes
    (the optimum of sequence [0, 1] on [0, 20] s is an interior switch near 13.9 s). Other N:
    a circle of radius 12 m about the origin.
    """
    if n_vehicles == 3:
        return np.array([0.0, 12.0, 0.0, -12.0, 8.0, 0.0])
    ang = 2 * np.pi * np.arange(n_vehicles) / n_vehicles + 0.3
    x0 = np.empty(2 * n_vehicles)
    x0[0::2] = 12.0 * np.cos(ang)
    x0[1::2] = 12.0 * np.sin(ang)
    return x0


def formation(
    n_vehicles: int = 3,
    data: np.ndarray | None = None,
    *,
    compiled: bool = True,
    analytic: bool = True,
) -> SwitchedSystem:
    """The formation-like benchmark system: N vehicles, n = 2N states, modes 0..N-1 (leader)."""
    if data is None:
        data = formation_data()
    k = formation_kernels(analytic)
    n = 2 * n_vehicles
    if compiled:
        return SwitchedSystem.from_kernels(n, n_vehicles, data=data, **k)
    return _python_twin(k, n, n_vehicles, data)


def _python_twin(k, n, n_modes, data) -> SwitchedSystem:
    """The same problem as plain callables (the kernels' Python source), for cross-checks."""
    rhs, jac = k["rhs"].py_func, k["jac"].py_func
    fxx = k["fxx"].py_func if "fxx" in k else None
    ft = k["ft"].py_func if "ft" in k else None
    vjp = k["vjp"].py_func if "vjp" in k else None

    def mode(m):
        def f(x, t):
            out = np.empty(n)
            rhs(m, x, t, data, out)
            return out

        def dfdx(x, t):
            out = np.empty((n, n))
            jac(m, x, t, data, out)
            return out

        extra = {}
        if fxx is not None:
            extra["fxx"] = lambda x, t, lam, u, v: fxx(m, x, t, data, lam, u, v)
        if ft is not None:

            def ftm(x, t):
                out = np.empty(n)
                ft(m, x, t, data, out)
                return out

            extra["ft"] = ftm
        if vjp is not None:

            def vjpm(x, t, v):
                out = np.empty(n)
                vjp(m, x, t, data, v, out)
                return out

            extra["vjp"] = vjpm
        return Mode(f, dfdx, **extra)

    cg, ch, c = k["cost_grad"].py_func, k["cost_hess"].py_func, k["cost"].py_func

    def grad(x, t):
        out = np.empty(n)
        cg(x, t, data, out)
        return out

    def hess(x, t):
        out = np.empty((n, n))
        ch(x, t, data, out)
        return out

    return SwitchedSystem(
        [mode(m) for m in range(n_modes)],
        cost=lambda x, t: c(x, t, data),
        cost_grad=grad,
        cost_hess=hess,
        n_states=n,
    )
