"""The receding-horizon tracker (Algorithm 2): phase 1 on [t, T], then the sliding window."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cosim.timing.direction import _project
from cosim.timing.optimize import newton_step
from cosim.timing.system import Evaluation, SwitchedSystem

__all__ = ["RecedingHorizonTracker", "TrackerUpdate"]


@dataclass(frozen=True)
class TrackerUpdate:
    """What one tracker update produced.

    Attributes
    ----------
    t : float, current time, s.
    tau : (M,) switching times after the update, s.
    phase : int, 1 (converging on [t, T]) or 2 (sliding window [t, t + T_s]).
    window : (float, float), the horizon used for this update, s.
    cost : float, predicted cost over the window at the old tau.
    step_norm : float, max |h| of the step taken, s.
    switch_due : bool, the first switching time has reached t (suggest switching now).
    entered_phase2 : bool, phase 1 converged at this update.
    restarted : bool, phase 1 ran out of horizon without converging and was restarted.
    evaluation : Evaluation over the window at the old tau (predicted trajectory, costate).
    """

    t: float
    tau: np.ndarray
    phase: int
    window: tuple[float, float]
    cost: float
    step_norm: float
    switch_due: bool
    entered_phase2: bool
    restarted: bool
    evaluation: Evaluation


class RecedingHorizonTracker:
    """Algorithm 2 with its phase-1 start (paper §III-A): tau(t) kept locally optimal on-line.

    Phase 1 (after :meth:`reset` at clock t_r): one projected Newton step per update on the
    horizon [t, T] with T = t_r + ``horizon``, until the step is below ``tol``. Then, at t0 =
    the current time, T_s = T - t0 and phase 2 takes one step per update on [t, t + T_s].

    ``update(t, x)`` takes the current time and state; the paper's step at t uses the window
    starting at t + dt with the predicted state there, which is this update called at t + dt
    with the state then. A switching time that the window start has passed is clipped to t;
    ``switch_due`` reports it.

    Parameters
    ----------
    system : SwitchedSystem
    sequence : sequence of int (M+1,), the first entry the running mode.
    horizon : float, T - t_r, s.
    step : float, RK4 step, s.
    tol : float, phase-1 convergence threshold on the Newton step, s.
    """

    def __init__(
        self,
        system: SwitchedSystem,
        sequence: Sequence[int],
        horizon: float,
        *,
        step: float = 1e-3,
        tol: float = 1e-6,
    ):
        if not (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0):
            raise ValueError(f"horizon must be a positive number of seconds, got {horizon!r}")
        if not (isinstance(step, (int, float)) and math.isfinite(step) and step > 0):
            raise ValueError(f"step must be > 0, got {step!r}")
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be > 0, got {tol!r}")
        seq = [int(s) for s in sequence]
        if not seq:
            raise ValueError("sequence must name at least one mode")
        self.system = system
        self.sequence = seq
        self.horizon = float(horizon)
        self.step = float(step)
        self.tol = float(tol)
        self.phase = 0
        self.tau = np.zeros(len(seq) - 1)
        self.T_end = math.nan
        self.T_s = math.nan
        self.t0 = math.nan
        self.t = math.nan

    def reset(self, t: float, tau0=None, sequence: Sequence[int] | None = None) -> None:
        """Restart phase 1 at clock ``t`` (pilot action), optionally with a new sequence/tau0."""
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        if sequence is not None:
            seq = [int(s) for s in sequence]
            if not seq:
                raise ValueError("sequence must name at least one mode")
            self.sequence = seq
        M = len(self.sequence) - 1
        self.T_end = float(t) + self.horizon
        if tau0 is None:
            tau0 = t + self.horizon * np.arange(1, M + 1) / (M + 1)
        tau0 = np.asarray(tau0, dtype=float).reshape(-1)
        if tau0.size != M:
            raise ValueError(f"tau0 has {tau0.size} entries, the sequence needs {M}")
        self.tau = _project(tau0, t, self.T_end)
        self.phase = 1
        self.t = float(t)
        self.t0 = math.nan
        self.T_s = math.nan

    def window(self, t: float) -> tuple[float, float]:
        """The horizon an update at time t uses, s."""
        if self.phase == 1:
            return float(t), self.T_end
        return float(t), float(t) + self.T_s

    def update(self, t: float, x) -> TrackerUpdate:
        """One step at time t with state x (n,); returns the new tau and whether a switch is due."""
        if self.phase == 0:
            raise ValueError("call reset(t) before update()")
        if not math.isfinite(t) or t < self.t:
            raise ValueError(f"t must be finite and not earlier than the last update {self.t}")
        restarted = False
        lo, hi = self.window(t)
        if self.phase == 1 and hi - lo < 2 * self.step:
            # Phase 1 used up its horizon without converging: start it again from here.
            self.T_end = float(t) + self.horizon
            lo, hi = self.window(t)
            restarted = True
        tau = _project(self.tau, lo, hi)
        st = newton_step(self.system, self.sequence, tau, x, lo, hi, self.step)
        self.tau = st.tau
        self.t = float(t)
        entered = False
        if self.phase == 1 and st.step_norm <= self.tol:
            self.phase = 2
            self.t0 = float(t)
            self.T_s = self.T_end - self.t0
            entered = True
        due = bool(self.tau.size and self.tau[0] - t <= max(self.tol, 1e-9))
        return TrackerUpdate(
            t=float(t),
            tau=self.tau.copy(),
            phase=1 if (self.phase == 1 or entered) else 2,
            window=(lo, hi),
            cost=st.evaluation.cost,
            step_norm=st.step_norm,
            switch_due=due,
            entered_phase2=entered,
            restarted=restarted,
            evaluation=st.evaluation,
        )

    def switch_taken(self) -> None:
        """The pilot switched to the next mode: drop the first switching time and mode."""
        if len(self.sequence) < 2:
            raise ValueError("no switching time left to take")
        self.sequence = self.sequence[1:]
        self.tau = self.tau[1:].copy()
