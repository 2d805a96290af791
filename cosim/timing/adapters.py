"""Plain Python callables behind the engine's kernel signatures (the uncompiled path)."""

from __future__ import annotations

import numpy as np

from cosim.timing import _engine

__all__ = ["python_kernels"]


def _as_vector_fn(fn, n, what):
    def call(x, t, *args):
        v = np.asarray(fn(x, t, *args), dtype=float)
        if v.shape != (n,):
            raise ValueError(f"{what} returned shape {v.shape}, expected ({n},)")
        return v

    return call


def python_kernels(modes, cost_fns, n: int) -> dict:
    """The kernel set (``rhs``, ``jac``, ..., ``HAS_*`` flags) that ``_engine.bind_python``
    binds, from ``Mode``s and ``(L, L_x, L_xx or None)``, for n states: each adapter checks
    the shapes its callable returns; without L_xx a symmetrised central difference of L_x."""
    L, Lx, Lxx = cost_fns
    fs = [_as_vector_fn(m.f, n, f"mode {i} f") for i, m in enumerate(modes)]

    def rhs(mode, x, t, data, out):
        out[:] = fs[mode](x, t)

    def jac(mode, x, t, data, out):
        v = np.asarray(modes[mode].dfdx(x, t), dtype=float)
        if v.shape != (n, n):
            raise ValueError(f"mode {mode} dfdx returned shape {v.shape}, expected ({n}, {n})")
        out[:, :] = v

    def cost(x, t, data):
        return float(L(x, t))

    lx = _as_vector_fn(Lx, n, "cost_grad")

    def cost_grad(x, t, data, out):
        out[:] = lx(x, t)

    if Lxx is not None:

        def cost_hess(x, t, data, out):
            v = np.asarray(Lxx(x, t), dtype=float)
            if v.shape != (n, n):
                raise ValueError(f"cost_hess returned shape {v.shape}, expected ({n}, {n})")
            out[:, :] = v

    else:

        def cost_hess(x, t, data, out):
            # Central difference of L_x, symmetrised.
            scale = _engine.FD_REL * max(1.0, float(np.max(np.abs(x))))
            for k in range(n):
                xp = np.array(x, dtype=float)
                xp[k] += scale
                gp = lx(xp, t)
                xp[k] -= 2 * scale
                gm = lx(xp, t)
                out[:, k] = (gp - gm) / (2 * scale)
            out[:, :] = 0.5 * (out + out.T)

    has_fxx = all(m.fxx is not None for m in modes)
    has_ft = all(m.ft is not None for m in modes)
    has_vjp = all(m.vjp is not None for m in modes)
    vjps = [_as_vector_fn(m.vjp, n, f"mode {i} vjp") if m.vjp else None
            for i, m in enumerate(modes)]

    def vjp(mode, x, t, data, v, out):
        out[:] = vjps[mode](x, t, v)

    def fxx(mode, x, t, data, lam, u, v):
        return float(modes[mode].fxx(x, t, lam, u, v))

    ftv = [
        _as_vector_fn(m.ft, n, f"mode {i} ft") if m.ft else None for i, m in enumerate(modes)
    ]

    def ft(mode, x, t, data, out):
        out[:] = ftv[mode](x, t)

    return {
        "rhs": rhs,
        "jac": jac,
        "cost": cost,
        "cost_grad": cost_grad,
        "cost_hess": cost_hess,
        "fxx": fxx,
        "ft": ft,
        "vjp": vjp,
        "HAS_FXX": has_fxx,
        "HAS_FT": has_ft,
        "HAS_VJP": has_vjp,
    }
