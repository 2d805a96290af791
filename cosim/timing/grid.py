"""The integration grid's step argument: validation, the engine's form, stable strides."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["RK4_STABLE", "grid_args", "stable_stride"]


def _check_step(step) -> float | tuple[float, float, float]:
    """A step argument, validated: a number > 0, or (step, near, far_step)."""
    def num(v, what, zero_ok=False):
        if not isinstance(v, (int, float, np.integer, np.floating)) or isinstance(v, bool) \
                or not math.isfinite(v):
            raise ValueError(f"{what} must be a finite number, got {v!r}")
        if not (v >= 0 if zero_ok else v > 0):
            raise ValueError(f"{what} must be {'>= 0' if zero_ok else '> 0'}, got {float(v)}")
        return float(v)

    if isinstance(step, tuple | list):
        if len(step) != 3:
            raise ValueError(f"step must be a number or (step, near, far_step), got {step!r}")
        h, near, far = (num(step[0], "step"), num(step[1], "step's near span", True),
                        num(step[2], "far_step"))
        if far < h:   # the grid's buffers are sized for steps of at least h
            raise ValueError(f"far_step must be >= step ({h}), got {far}")
        return h, near, far
    return num(step, "step")


def grid_args(step) -> tuple[float, int, float]:
    """(step, k1, far) of the engine's grid for a validated step argument: a number h is
    (h, 0, h), one step throughout; (h, near, far_step) is h up to round(near / h) steps
    from t0, far_step beyond."""
    if type(step) is tuple:
        h, near, far = step
        # capped: a span beyond any horizon is all fine steps (and round() stays an int64)
        return h, min(round(near / h), 2**52), far
    return step, 0, step


#: h |lambda| up to which RK4 counts as stable here: its stability interval on the negative
#: real axis ends at 2.785; the margin is for bounds of |lambda| that are not tight.
RK4_STABLE = 2.5


def stable_stride(stride: int, step, stiffness: float) -> int:
    """A coarse costate's stride (``evaluate(coarse=...)``, ``coarse_costate``) that is stable.

    The coarse costate takes RK4 steps of ``stride`` grid steps; on ``step``'s grid (a number
    or ``(step, near, far_step)``) where the model's eigenvalues are bounded by ``stiffness``
    (1/s), the largest even stride <= ``stride`` whose longest costate step H keeps
    H * stiffness <= RK4_STABLE; 0 (the exact sweep, as stable as the forward pass) when even two
    grid steps would not. ``stride`` 0 stays 0.
    """
    if type(step) is float and 0.0 < step < math.inf:  # the on-line case: no tuple to check
        longest = step
    else:
        h, _, far = grid_args(_check_step(step))
        longest = max(h, far)
    if stride * longest * stiffness <= RK4_STABLE:
        return stride
    s = int(RK4_STABLE / (longest * stiffness)) // 2 * 2
    return s if s >= 2 else 0
