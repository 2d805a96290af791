"""Leader-selection advisor: which vehicle should lead, and when (paper §III-B, §IV).

Why one long file: it is one algorithm (the receding-horizon tracking of every candidate
sequence and the suggestion made from it); its records live in cosim.advice.

For current leader c and every other vehicle j, the advisor optimises the switching time of the
leader sequence (c, j) over a receding window (optionally (c, j, k) up to ``max_switches``),
with the cost (11) on the planar formation model. The merit of j is the cost saved over the
window by switching to j at its optimal time, ``merit_j = J_stay - J*_j >= 0`` (0 for the
leader). It never switches anything itself: it returns a :class:`Suggestion`.

Phases as in the paper: after every pilot action (leader change, manual control taken or
released) phase 1 restarts: the horizon is [t, T] with T = t_reset + ``window``, the switching
times are seeded by the mode-insertion gradient (checked against a coarse scan), and each
:meth:`Advisor.update` takes ``phase1_steps`` projected Newton steps (Algorithm 1) until every
candidate's step is below ``tol``. Then phase 2 (Algorithm 2) slides the window [t, t + T_s]
with T_s = T - t0 and takes one step per update. :meth:`Advisor.solve` converges phase 1 at
fixed t with a line search (cold start), so the next update is already in phase 2 with
T_s = ``window``.

"Switch now" is raised when the best candidate's switching time is converged (its last Newton
step below ``tol``; a switching time held at "now" by the constraint is), falls before the next
tick (tau - t < 1 / rate) and its merit exceeds ``threshold`` x the cost of staying; it is
withdrawn only when the merit drops below ``hysteresis`` x that level (or the best candidate
changes), so it does not flicker.

The wind the model flies in (``wind``, the fleet's estimate at the tick: see
:class:`cosim.formation.FormationParams`) is taken at every update, as the pilot's velocity is.

While the pilot flies the leader (``pilot_velocity`` given), the prediction holds that velocity
over the window and the candidates are "hand back control to vehicle j at tau_j" for every j,
the flown vehicle included; see :class:`Suggestion` for how the fields read then.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from cosim.advice import AdvisorConfig, Prediction, Suggestion
from cosim.formation import (
    FormationModel,
    FormationParams,
    _check_leader,
    _check_pilot,
    _check_positions,
)
from cosim.mission import MissionPath
from cosim.timing.system import RK4_STABLE, _new_frozen, grid_args, stable_stride

__all__ = ["Advisor", "AdvisorConfig", "Prediction", "Suggestion"]

#: Grid steps per RK4 step of the coarse costate behind the insertion-gradient seeds (fewer
#: where the law is stiff: Advisor._choose_step).
_COARSE_STRIDE = 4
#: Newton steps take the coarse costate's derivatives (AdvisorConfig.costate_step) once the
#: candidate's last step was below this, s.
_COARSE_BELOW = 0.1
#: ... and the Hessian evaluated at every _HESSIAN_EVERY-th update, reused in between.
_HESSIAN_EVERY = 4
#: An on-line Newton step longer than this, s, or on a Hessian that is not positive, is
#: checked against the cost (Armijo backtracking, at most _TRIALS costs): where the cost is not
#: convex, an undamped step overshoots the minimum.
_TRUST_STEP = 0.5
_TRIALS = 4


@dataclass
class _Seq:
    """One candidate leader sequence being tracked."""

    target: int  # candidate vehicle id (first vehicle switched to)
    leaders: tuple[int, ...]
    modes: list[int]
    tau: np.ndarray
    step_norm: float = math.inf
    cost: float = math.nan
    evaluation: Any = None
    hessian: Any = None  # the last evaluated Hessian, reused while tracking (chord steps)
    hessian_age: int = 0  # updates since it was evaluated
    # held at "now" by the window start: (dJ/dtau there at the last check, its fall per
    # update since the check before (inf: no check before), updates since); Advisor._held_now
    now_check: tuple[float, float, int] | None = None


def _changes(s: _Seq, hi: float) -> int:
    """Leader changes sequence ``s`` makes before the window end ``hi`` (a switching time
    pinned at the end is no change; handing a pilot-flown leader back to itself is none)."""
    return sum(1 for i, tau in enumerate(s.tau)
               if tau < hi - 1e-9 and s.leaders[i + 1] != s.leaders[i])


class Advisor:
    """Receding-horizon leader-selection advisor on the planar formation model.

    Parameters
    ----------
    params : FormationParams
    path : MissionPath
    config : AdvisorConfig

    Notes
    -----
    The compiled kernels are compiled (or loaded from numba's cache) at the first call.
    One advisor serves one caller at a time (it keeps the running phase); the kernels release
    the GIL, so it may run in a worker thread.
    Positions are (N, 2), row i = vehicle i+1; N is fixed by the first call (a different N
    later raises ValueError).
    """

    def __init__(self, params: FormationParams, path: MissionPath,
                 config: AdvisorConfig | None = None):
        if not isinstance(params, FormationParams):
            raise ValueError(f"Advisor: params must be FormationParams, got "
                             f"{type(params).__name__}")
        if not isinstance(path, MissionPath):
            raise ValueError(f"Advisor: path must be a MissionPath, got {type(path).__name__}")
        if config is None:
            config = AdvisorConfig()
        if not isinstance(config, AdvisorConfig):
            raise ValueError(f"Advisor: config must be AdvisorConfig, got "
                             f"{type(config).__name__}")
        self.params = params
        self.path = path
        self.config = config
        self.model: FormationModel | None = None
        self._system: Any = None
        self._seqs: list[_Seq] = []
        self._key: tuple[int, bool] | None = None  # (leader, pilot_flown) of the running phase
        self._phase = 0
        self._t_last = -math.inf
        self._T_end = math.nan
        self._T_s = math.nan
        self._hi = math.inf  # window end of the last tick
        self._stay: Any = None  # stay evaluation of this tick, when one was needed anyway
        self._h = config.step  # RK4 step of this tick (split where the law is stiff)
        # this tick's grid (SwitchedSystem.evaluate's step: _h, or (_h, near, far step)) and
        # its step at the window end
        self._grid: Any = config.step
        self._h_end = config.step
        self._near_span = math.inf
        self._h_div = 1  # step divisor after a blown-up prediction, until the next pilot action
        # grid steps per RK4 step of the Newton steps' coarse costate (0: exact) at the
        # configured step, and this tick's (fewer where the law is stiff), and the seeds'
        cs = config.costate_step
        k = 0 if cs is None else int(cs / config.step * (1 + 1e-9)) // 2 * 2
        self._stride_cfg = k if k >= 2 else 0
        self._stride = self._stride_cfg
        self._seed_stride = _COARSE_STRIDE
        self._now: tuple[int, bool] | None = None  # (best, switch_now) of the last tick
        # (evaluation, node times, insertion gradients there)
        self._ins: tuple[Any, np.ndarray, np.ndarray] | None = None
        self._end: tuple[Any, np.ndarray] | None = None  # (ev, curvature at tf per mode)
        self._picks: dict[tuple[int, int], np.ndarray] = {}  # prediction node indices
        self._wind = (0.0, 0.0)  # the wind of this tick's model (east, north), m/s

    # -- public ----------------------------------------------------------------------------

    def solve(self, t: float, positions: Any, leader: int,
              pilot_velocity: Any = None, wind: Any = None) -> Suggestion:
        """Full phase-1 solve at fixed ``t`` (cold start): every candidate to convergence.

        Afterwards :meth:`update` continues in phase 2 with T_s = ``window``. ``wind``: as in
        :meth:`update`.
        """
        t0 = time.perf_counter()
        x, leader, pilot = self._inputs(t, positions, leader, pilot_velocity, wind)
        self._h_div = 1
        return self._retrying(lambda: self._solve(t, x, leader, pilot, t0))

    def _solve(self, t: float, x: np.ndarray, leader: int, pilot: bool,
               t0: float) -> Suggestion:
        from cosim.timing import optimize

        self._choose_step(x, t, leader, pilot)
        self._restart(t, x, leader, pilot)
        self._stay = None
        c = self.config
        tf = self._T_end
        iters = 0
        for s in self._seqs:
            sol = optimize(self._system, s.modes, x, t, tf, tau0=s.tau, step=self._grid,
                           tol=c.tol, max_iter=c.max_iterations)
            s.tau = sol.tau.copy()
            s.cost = sol.cost
            s.evaluation = sol.evaluation
            s.step_norm = 0.0 if sol.converged else math.inf
            iters = max(iters, sol.iterations)
        self._phase = 2
        self._T_s = self.config.window
        self._t_last = t
        self._hi = tf
        return self._suggest(t, x, leader, pilot, (t, tf), 1, iters, t0)

    def update(self, t: float, positions: Any, leader: int,
               pilot_velocity: Any = None, wind: Any = None) -> Suggestion:
        """One on-line step (phase 1 or 2) for the tick at ``t``.

        A different ``leader`` or a change between autonomous and pilot-flown since the last
        call (or time going backwards) restarts phase 1. ``wind`` (east, north), m/s: the
        wind the model predicts in over this tick's window (None: ``params.wind``).
        """
        t0 = time.perf_counter()
        x, leader, pilot = self._inputs(t, positions, leader, pilot_velocity, wind)
        if self._key != (leader, pilot) or t < self._t_last:
            self._h_div = 1  # a pilot action: forget earlier step reductions
        return self._retrying(lambda: self._update(t, x, leader, pilot, t0))

    def _retrying(self, run: Any) -> Suggestion:
        """Run one tick; if a prediction blew up (stiff law, far-spread vehicles), restart it
        with half the RK4 step, up to twice (then the ValueError propagates)."""
        for attempt in range(3):
            try:
                return run()
            except ValueError as exc:
                if "non-finite" not in str(exc) or attempt == 2:
                    raise
                self._h_div *= 2  # halves the tick's step whatever the stiffness split
                self._phase = 0  # the failed tick may have moved some candidates: restart
        raise AssertionError("unreachable")

    def _choose_step(self, x: np.ndarray, t: float, leader: int, pilot: bool) -> None:
        """RK4 step of this tick: the configured one, split when the law is stiff here.

        Gershgorin's bound r >= |lambda| of the current mode's Jacobian; RK4 is stable for
        h |lambda| < 2.78 on the real axis, so the step is split until h r <= 2.5
        (RK4_STABLE), then divided by ``_h_div`` after blown-up predictions. The coarse
        costates, which step over several grid steps, take as many as keep their steps within
        the same bound (else, and after a blown-up prediction, the exact sweep).
        """
        assert self.model is not None
        c = self.config
        r = self.model.stiffness(self._current_mode(leader, pilot), x, t)
        split = max(1, math.ceil(r * c.step / RK4_STABLE))
        div = split * self._h_div
        self._h = c.step / div
        self._grid = self._h_end = self._h
        self._near_span = math.inf   # the fine part of this tick's grid, s
        if c.far_step is not None and c.far_step > c.step:
            # beyond `near` the coarser step, as far as RK4 is stable there
            far = c.far_step / div
            if r * far > RK4_STABLE:
                far = max(RK4_STABLE / r, self._h)
            if far > self._h:
                self._grid = (self._h, c.near, far)
                self._h_end = far
                self._near_span = grid_args(self._grid)[1] * self._h
        if self._h_div == 1:
            # on the whole grid: beyond `near` a stride of far steps must be stable too
            self._stride = stable_stride(self._stride_cfg, self._grid, r)
            self._seed_stride = stable_stride(_COARSE_STRIDE, self._grid, r)
        else:
            # a prediction blew up although r bounded the law at x: it is stiffer further on
            # (e.g. a saturated law that settles into its steep part); the exact costate is
            # as stable as the forward pass
            self._stride = self._seed_stride = 0
        # every evaluation of this tick starts at t on this grid
        self.model.tabulate_path(t, t + c.window, self._grid)

    def _update(self, t: float, x: np.ndarray, leader: int, pilot: bool,
                t0: float) -> Suggestion:
        from cosim.timing import newton_step

        c = self.config
        self._choose_step(x, t, leader, pilot)
        if self._key != (leader, pilot) or t < self._t_last or self._phase == 0:
            self._restart(t, x, leader, pilot)
        min_w = c.min_window if c.min_window is not None else 0.5 * c.window
        if self._phase == 1 and self._T_end - t < min_w:
            # phase 1 ran out of horizon: go on sliding with the shortest allowed window
            self._phase = 2
            self._T_s = min_w
        phase = self._phase
        lo = float(t)
        hi = self._T_end if phase == 1 else lo + self._T_s
        nsteps = c.phase1_steps if phase == 1 else 1
        pinned = []
        active = []
        taken = 0
        for s in self._seqs:
            # a switching time pinned at the window end ("not within the window") slides with it
            if s.tau.size == 1:  # the usual case, on floats (the same values as below)
                v = float(s.tau[0])
                s.tau = np.array([min(max(hi if v >= self._hi - 1e-9 else v, lo), hi)])
            else:
                s.tau = np.where(s.tau >= self._hi - 1e-9, hi, s.tau)
                s.tau = np.clip(np.sort(s.tau), lo, hi)
            if phase == 2 and len(s.modes) == 2 and s.tau[0] >= hi - 1e-9:
                # dJ/dtau = lam(tf) D = 0 there: a Newton step would not move it, and its
                # trajectory is the stay prediction, shared by all such candidates (below)
                pinned.append(s)
            else:
                active.append(s)
        # The stay prediction first: its cost is the merits' reference, its (coarse) costate
        # the pinned candidates' re-seeding test, and its trajectory up to a candidate's first
        # switch is that candidate's too (the forward pass of each Newton step starts there).
        cur = self._current_mode(leader, pilot)
        self._stay = self._system.evaluate([cur], [], x, lo, hi, self._grid, order=0)
        for s in active:
            if phase == 2 and self._held_now(s, lo):
                # "switch now", held by the window start: the cost only (see _held_now)
                s.evaluation = self._system.evaluate(s.modes, s.tau, x, lo, hi, self._grid,
                                                     order=0, prefix=self._stay)
                s.cost = s.evaluation.cost
                s.step_norm = 0.0
                continue
            for q in range(nsteps):
                taken = max(taken, q + 1)
                # the coarse costate's derivatives once the candidate is tracking (its last
                # step short); while it is still being found, the exact ones (a coarse
                # Hessian's error lets an undamped step overshoot where the cost is not
                # convex, e.g. a candidate coming in from the window end)
                coarse = self._stride if s.step_norm <= _COARSE_BELOW else 0
                # While it tracks, the Hessian of an earlier update serves (a chord step: the
                # gradient sets the fixed point, the Hessian only the rate), re-evaluated every
                # _HESSIAN_EVERY updates
                reuse = (coarse and q == 0 and s.hessian is not None
                         and s.hessian_age < _HESSIAN_EVERY)
                st = newton_step(self._system, s.modes, s.tau, x, lo, hi, self._grid,
                                 prefix=self._stay, coarse=coarse,
                                 hessian=s.hessian if reuse else None)
                if reuse:
                    s.hessian_age += 1
                else:
                    s.hessian = st.evaluation.hessian
                    s.hessian_age = 1
                s.evaluation = st.evaluation
                s.cost = st.evaluation.cost
                new_tau, norm = st.tau, st.step_norm
                if norm > _TRUST_STEP or st.regularized:
                    new_tau, norm = self._backtrack(s, st, x, lo, hi)
                held = (phase == 2 and s.tau.size == 1 and s.tau[0] <= lo
                        and new_tau[0] <= lo)
                g = float(st.evaluation.gradient[0]) if held else 0.0
                chk = s.now_check
                fall = math.inf if chk is None else max(chk[0] - g, 0.0) / (chk[2] + 1)
                s.now_check = (g, fall, 0) if held and g > 0 else None
                s.tau = new_tau
                s.step_norm = norm
                if norm <= c.tol:
                    break
        for s in pinned:
            s.evaluation = self._stay
            s.cost = self._stay.cost
            s.step_norm = 0.0
            self._reseed(s, lo, hi)
        if phase == 1 and all(s.step_norm <= c.tol for s in self._seqs):
            self._phase = 2
            self._T_s = max(self._T_end - t, min_w)
        self._t_last = t
        self._hi = hi
        return self._suggest(t, x, leader, pilot, (lo, hi), phase, taken, t0)

    # -- internals -------------------------------------------------------------------------

    def _backtrack(self, s: _Seq, st: Any, x: np.ndarray, lo: float,
                   hi: float) -> tuple[np.ndarray, float]:
        """(tau, step length) of the Newton step ``st`` of ``s`` shortened until the cost
        decreases enough (Armijo, the slope from the step's gradient), halving up to
        _TRIALS - 1 times, else the shortest trial. Each trial is a forward pass from the stay
        prediction's node before the earlier switch. For long steps and non-positive
        Hessians only: there the cost is not convex along the step (a candidate leaving
        "now" on the survey overshot from 8 s to 21 s past its minimum at 12 s and flickered
        out of the suggestion)."""
        old = s.tau
        d = st.tau - old
        slope = float(np.dot(st.evaluation.gradient, d))
        j0 = st.evaluation.cost
        trial = st.tau
        for k in range(_TRIALS):
            gamma = 0.5 ** k
            trial = st.tau if k == 0 else np.clip(old + gamma * d, lo, hi)
            cost = self._system.evaluate(s.modes, trial, x, lo, hi, self._grid, order=0,
                                         prefix=self._stay).cost
            if cost <= j0 + 1e-4 * gamma * slope:
                break
        return trial, float(np.max(np.abs(trial - old)))

    def _held_now(self, s: _Seq, lo: float) -> bool:
        """A single switch held at "now" (tau = window start) by the constraint, with
        dJ/dtau > 0 there (switching any later costs more), needs no Newton step: the
        constraint blocks it. Its gradient is then re-checked at every _HESSIAN_EVERY-th
        update, and at every update while the fall between the last two checks, twice
        over, would have brought it to zero by now; in between only its cost is evaluated
        (a forward pass: half the work of a Newton step. On the survey a switch the pilot
        ignores stays "now" for minutes). Counts the update when it returns True."""
        chk = s.now_check
        if chk is None or s.tau.size != 1 or s.tau[0] > lo:
            return False
        g, fall, age = chk
        if age + 1 >= _HESSIAN_EVERY or g <= 2.0 * fall * (age + 1):
            return False
        s.now_check = (g, fall, age + 1)
        return True

    def _inputs(self, t: Any, positions: Any, leader: Any,
                pilot_velocity: Any, wind: Any) -> tuple[np.ndarray, int, bool]:
        if isinstance(t, bool) or not isinstance(t, int | float | np.floating | np.integer) \
                or not math.isfinite(t):
            raise ValueError(f"Advisor: t must be a finite time in s, got {t!r}")
        p = _check_positions(positions, "Advisor")
        n = p.shape[0]
        if self.model is None:
            # the path table holds a window's grid at the configured step (a split step's
            # grid only in part: the rest is computed)
            c = self.config
            self.model = FormationModel(self.params, self.path, n,
                                        path_table=2 * math.ceil(c.window / c.step) + 3)
            self._system = self.model.system()
        elif n != self.model.n_vehicles:
            raise ValueError(f"Advisor: positions have {n} vehicles, this advisor was started "
                             f"with {self.model.n_vehicles}")
        leader = _check_leader(leader, n, "Advisor")
        v = _check_pilot(pilot_velocity, "Advisor")
        self.model.set_pilot_velocity(v)
        w = self.params.wind if wind is None else wind
        self.model.set_wind(w)   # validates it
        self._wind = (float(w[0]), float(w[1]))
        return p.ravel().copy(), leader, v is not None

    def _current_mode(self, leader: int, pilot: bool) -> int:
        assert self.model is not None
        return self.model.mode(leader, pilot=pilot)

    def _restart(self, t: float, x: np.ndarray, leader: int, pilot: bool) -> None:
        """Phase-1 start: candidate sequences, seeds from the insertion gradient and a scan."""
        assert self.model is not None
        c = self.config
        n = self.model.n_vehicles
        t = float(t)
        tf = t + c.window
        self._T_end = tf
        self._hi = tf
        self._T_s = math.nan
        self._phase = 1
        self._key = (leader, pilot)
        self._now = None
        cur = self._current_mode(leader, pilot)
        targets = [j for j in range(1, n + 1) if pilot or j != leader]
        stay = self._system.evaluate([cur], [], x, t, tf, self._grid, order=0)
        seqs: list[_Seq] = []
        for j in targets:
            mj = self.model.mode(j)
            s_ins, d_ins = self._best_insertion(stay, mj)
            seed = s_ins if d_ins < 0 else tf
            seed = self._scan(cur, mj, x, t, tf, seed, stay)
            seqs.append(_Seq(j, (leader, j), [cur, mj], np.array([seed])))
            if c.max_switches >= 2:
                for k in range(1, n + 1):
                    if k == j:
                        continue
                    mk = self.model.mode(k)
                    # the second switch halfway between the first and the window end
                    seqs.append(_Seq(j, (leader, j, k), [cur, mj, mk],
                                     np.array([seed, 0.5 * (seed + tf)])))
        self._seqs = seqs

    def _best_insertion(self, ev: Any, mode: int) -> tuple[float, float]:
        """(s, d(s)) at the minimum of the insertion gradient of ``mode`` over a single-mode
        evaluation ``ev``, every candidate's from one fused pass (kept for the other
        candidates of the tick).

        The costate is ``ev.coarse_costate(_COARSE_STRIDE)``: RK4 of the costate equation over
        4 grid steps (0.2 s at the default step), within about 1e-5 (relative) of the exact
        discrete sweep's values at a fifth of its cost; over fewer grid steps where the law is
        stiff, and the exact sweep where even two would not be stable (``_seed_stride``). It
        only places seeds and decides re-seeding; the Newton steps use the exact derivatives.
        """
        assert self.model is not None
        if self._ins is None or self._ins[0] is not ev:
            if self._seed_stride:
                idx, lam = ev.coarse_costate(self._seed_stride)
            else:
                lam = self._system.evaluate(ev.sequence, [], ev.x0, ev.t0, ev.tf, ev.step,
                                            order=1).costate
                idx = np.arange(ev.times.size)
            times = ev.times[idx]
            self._ins = (ev, times, self.model.insertion_gradients(ev.sequence[0], times,
                                                                   ev.states[idx], lam))
        d = self._ins[2][:, mode]
        k = int(np.argmin(d))
        return float(self._ins[1][k]), float(d[k])

    def _reseed(self, s: _Seq, lo: float, hi: float) -> None:
        """Bring a candidate pinned at the window end back in when switching inside helps.

        At tau = tf, dJ/dtau = lam(tf) D = 0, so Newton steps cannot move it (paper §III-A:
        restart by mode insertion). Its evaluation is the stay trajectory. Two tests: the
        insertion gradient of j (first order: inserting j somewhere saves cost), and the
        curvature there, d2J/dtau2(tf) = -L_x(tf) . (f_c - f_j)(tf) < 0 (moving the switch
        earlier from tf lowers the cost although the slope is zero).
        """
        ev = s.evaluation
        if ev is None:
            return
        assert self.model is not None
        step = self._h_end if hi - lo > self._near_span else self._h
        s_ins, d = self._best_insertion(ev, s.modes[1])
        if d < 0 and -d * (hi - lo) > 1e-5 * abs(ev.cost) and s_ins < hi - 0.5 * step:
            s.tau = np.array([s_ins])
            s.step_norm = math.inf  # not converged: the next tick takes Newton steps from here
            return
        xf = ev.states[-1]
        tf = float(ev.times[-1])
        if self._end is None or self._end[0] is not ev:
            # L_x . (f_j - f_c) at the window end for every j at once: the insertion-gradient
            # kernel with L_x in place of the costate
            lx = self.model.cost_grad(xf, tf)
            self._end = (ev, self.model.insertion_gradients(
                ev.sequence[0], ev.times[-1:], ev.states[-1:], lx[None, :])[0])
        curvature = float(self._end[1][s.modes[1]])
        if curvature < 0:
            s.tau = np.array([hi - step])
            s.step_norm = math.inf

    def _scan(self, cur: int, mj: int, x: np.ndarray, t: float, tf: float,
              seed: float, stay: Any) -> float:
        """Keep ``seed`` unless a coarse scan of single switching times finds a lower cost
        (each evaluation shares the ``stay`` prediction's trajectory up to its switch)."""
        m = self.config.scan_points
        if m == 0:
            return seed
        cands = [seed, *list(t + (tf - t) * np.arange(m) / m)]
        costs = [self._system.evaluate([cur, mj], [s], x, t, tf, self._grid, order=0,
                                       prefix=stay).cost for s in cands]
        return float(cands[int(np.argmin(costs))])

    def _suggest(self, t: float, x: np.ndarray, leader: int, pilot: bool,
                 window: tuple[float, float], phase: int, iterations: int,
                 t_start: float) -> Suggestion:
        assert self.model is not None
        c = self.config
        lo, hi = window
        stay = self._stay
        if stay is None or stay.t0 != lo or stay.tf != hi:
            cur = self._current_mode(leader, pilot)
            stay = self._system.evaluate([cur], [], x, lo, hi, self._grid, order=0)
        stay_cost = stay.cost
        best_by_target: dict[int, _Seq] = {}
        priced: dict[int, float] = {}    # id(seq) -> its cost with its changes' price
        converged = True
        for s in self._seqs:
            p = s.cost
            if c.switch_cost > 0.0:
                p += c.switch_cost * _changes(s, hi)
            priced[id(s)] = p
            b = best_by_target.get(s.target)
            if b is None or p < priced[id(b)]:
                best_by_target[s.target] = s
            converged = converged and s.step_norm <= c.tol
        merits: dict[int, float] = {}
        taus: dict[int, float] = {}
        costs: dict[int, float] = {}
        seqs: dict[int, tuple[int, ...]] = {}
        for j in range(1, self.model.n_vehicles + 1):
            s = best_by_target.get(j)
            if s is None:
                merits[j] = 0.0
                continue
            merits[j] = max(0.0, stay_cost - priced[id(s)])
            taus[j] = float(s.tau[0])
            costs[j] = float(priced[id(s)])
            seqs[j] = s.leaders
        # the best candidate (the lowest id among equal merits); keep the previous one when it
        # is within 5 % (no flicker)
        tiny = 1e-9 * max(stay_cost, 1.0)
        best = max(taus, key=merits.__getitem__) if taus else None
        if best is not None and merits[best] <= tiny:
            best = None
        prev = self._now[0] if self._now else None
        if best is not None and prev in taus and prev != best and \
                merits[prev] >= 0.95 * merits[best] and merits[prev] > tiny:
            best = prev
        withheld = None
        if c.max_wind is not None and best is not None:
            we, wn = self._wind
            w = math.hypot(we, wn)
            if w > c.max_wind:
                withheld = f"no advice: wind {w:.1f} m/s above {c.max_wind:g} m/s"
                best = None
        switch_in = None if best is None else max(0.0, taus[best] - t)
        now = False
        if best is not None and not pilot and best_by_target[best].step_norm <= c.tol:
            due = switch_in < 1.0 / c.rate
            was = self._now is not None and self._now == (best, True)
            level = c.threshold * stay_cost * (c.hysteresis if was else 1.0)
            now = due and merits[best] > level
        self._now = (best, now) if best is not None else None
        preds = self._predictions(stay, best_by_target, leader)
        # built without the frozen dataclass's __init__ (cosim.timing.system._new_frozen);
        # every field of Suggestion
        return _new_frozen(Suggestion, {
            "t": float(t), "leader": leader, "pilot_flown": pilot, "best": best,
            "switch_in": switch_in, "switch_now": now, "merits": merits, "tau": taus,
            "stay_cost": float(stay_cost), "candidate_costs": costs, "phase": phase,
            "iterations": iterations, "compute_time": time.perf_counter() - t_start,
            "predictions": preds, "window": (lo, hi), "sequences": seqs,
            "converged": converged, "step": self._h, "withheld": withheld,
        })

    def _predictions(self, stay: Any, best_by_target: dict[int, _Seq],
                     leader: int) -> dict[int, Prediction]:
        ps = self.config.prediction_step
        if ps is None:
            return {}
        stride = max(1, round(ps / self._h))
        n = self.model.n_vehicles if self.model else 0
        grid = self._grid

        def pick(ev: Any) -> Prediction:
            size = ev.times.size
            if type(grid) is tuple:
                # the first node at or after each t0 + i ps, from this evaluation's own nodes
                # (the grid coarsens along the window; where the switching times fall moves
                # them, so the picks are not cached: they must not depend on earlier ticks)
                rel = ev.times - ev.times[0]
                want = ps * np.arange(math.floor(rel[-1] / ps + 1e-9) + 1)
                k = np.unique(np.minimum(np.searchsorted(rel, want - 1e-9 * ps), size - 1))
                if k[-1] != size - 1:
                    k = np.append(k, size - 1)
            else:
                k = self._picks.get((size, stride))
                if k is None:
                    k = np.arange(0, size, stride)
                    if k[-1] != size - 1:
                        k = np.append(k, size - 1)
                    self._picks[(size, stride)] = k
            # take(): a third of the time of fancy indexing here (measured)
            return _new_frozen(Prediction, {"times": ev.times.take(k),
                                            "positions": ev.states.take(k, axis=0).reshape(
                                                -1, n, 2)})

        out = {j: pick(s.evaluation) for j, s in best_by_target.items()
               if s.evaluation is not None and j != leader}
        out[leader] = pick(stay)
        return out
