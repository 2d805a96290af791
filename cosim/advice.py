"""What the advisor is told and what it says: its settings, its suggestion, and their wire form.

:class:`AdvisorConfig` holds the advisor's settings (validated when made), :class:`Suggestion`
one update's answer with its :class:`Prediction` s; :func:`_to_plain` and :func:`_from_plain`
are the Suggestion's wire form between the advisor's child process and the simulation
(cosim.workers). The algorithm that fills them in is :class:`cosim.advisor.Advisor`, which
re-exports these names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cosim.timing.system import _new_frozen

__all__ = ["AdvisorConfig", "Prediction", "Suggestion"]


@dataclass(frozen=True)
class AdvisorConfig:
    """Settings of the advisor (all times in seconds).

    Parameters
    ----------
    window : float
        Phase-1 horizon T - t_reset, s (> 0); after :meth:`Advisor.solve` also the phase-2
        window T_s.
    step : float
        RK4 step of the predictions, s (0 < step <= window / 4).
    rate : float
        Advisor update rate, Hz (> 0): "switch now" means the optimal switch falls before the
        next update, i.e. tau - t < 1 / rate.
    threshold : float
        "Switch now" needs merit > threshold * stay_cost (>= 0).
    hysteresis : float
        An active "switch now" stays on until merit < hysteresis * threshold * stay_cost
        (0 <= hysteresis <= 1).
    max_switches : int
        1: candidates (c, j); 2: also (c, j, k) for every k != j (the merit of j is then the
        best over its sequences).
    tol : float
        Phase-1 convergence: projected Newton step below tol, s (> 0).
    phase1_steps : int
        Projected Newton steps per :meth:`Advisor.update` during phase 1 (>= 1; the paper
        takes 1).
    max_iterations : int
        Iteration cap of :meth:`Advisor.solve` per candidate sequence (>= 1).
    min_window : float or None
        Floor of the phase-2 window T_s, s (default window / 2): phase 1 that takes long would
        otherwise leave a very short window.
    scan_points : int
        Switching times of the coarse scan that checks the insertion-gradient seed at a
        phase-1 start (>= 0; 0 = insertion gradient alone).
    prediction_step : float or None
        Spacing of the predicted trajectories in :attr:`Suggestion.predictions`, s (rounded to
        a multiple of ``step``); None = no predictions.
    costate_step : float or None
        RK4 step, s, of the costate behind each :meth:`Advisor.update`'s Newton steps: the
        gradient and Hessian come from the costate equation (paper eq. 5) integrated over the
        largest even number of grid steps that fits in it (``SwitchedSystem.evaluate(coarse=
        ...)``; 4 steps at the default 0.2 s and step 0.05 s, 2.3x less work than the exact
        derivatives). Their fixed point is within a few ms of the exact optimum on the
        formation (tests/advisor: tracking and brute force); at 0.4 s it was 0.4 s off.
        None, or shorter than two steps: the exact derivatives of the discrete cost.
        :meth:`Advisor.solve` always uses the exact ones.
    far_step : float or None
        RK4 step of the predictions beyond the first ``near`` seconds of each window, s
        (``far_step >= step``): a grid that coarsens along the horizon, where
        the predicted formation is smooth (docs/advisor.md, "A coarser step far ahead"). None:
        ``step`` throughout. Where the law is stiff enough that RK4 would not be stable at
        ``far_step`` (h r > 2.5, see ``step`` in :class:`Suggestion`), the far step shrinks to
        what is.
    near : float
        Seconds at ``step`` from the start of each window when ``far_step`` is set (>= 0).
    switch_cost : float
        Price of one leader change inside the window, m^2 s (>= 0), added to a candidate
        sequence's cost once per change it makes before the window end: it stands for what
        the model does not see of a hand-over (the pilot's attention, the reshaping of the
        formation by aircraft that cannot turn on the spot). A candidate then pays only when
        it saves more than its changes cost, and a two-switch sequence only when its second
        change pays for itself. 0: the paper's cost.
    max_wind : float or None
        The advisor gives advice only in a wind estimate up to this, m/s (> 0): in a stronger
        one it says "no advice" (:attr:`Suggestion.withheld`; no best vehicle, no "switch
        now"), where campaigns show that its advice, followed, costs more than it saves
        (README). None: advice in any wind.
    """

    window: float = 30.0
    step: float = 0.05
    rate: float = 10.0
    threshold: float = 0.02
    hysteresis: float = 0.5
    max_switches: int = 1
    tol: float = 1e-3
    phase1_steps: int = 1
    max_iterations: int = 50
    min_window: float | None = None
    scan_points: int = 8
    prediction_step: float | None = 0.5
    costate_step: float | None = 0.2
    far_step: float | None = None
    near: float = 5.0
    switch_cost: float = 0.0
    max_wind: float | None = None

    def __post_init__(self) -> None:
        def num(name: str, lo: float, hi: float = math.inf, lo_open: bool = True) -> None:
            v = getattr(self, name)
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            if ok:
                ok = (v > lo if lo_open else v >= lo) and v <= hi
            if not ok:
                rel = ">" if lo_open else ">="
                rng = f"{rel} {lo:g}" + (f" and <= {hi:g}" if hi < math.inf else "")
                raise ValueError(f"AdvisorConfig: {name} must be a number {rng}, got {v!r}")

        num("window", 0.0)
        num("step", 0.0, self.window / 4 if self.window > 0 else math.inf)
        num("rate", 0.0)
        num("threshold", 0.0, lo_open=False)
        num("hysteresis", 0.0, 1.0, lo_open=False)
        num("tol", 0.0)
        for name, lo in (("max_switches", 1), ("phase1_steps", 1), ("max_iterations", 1),
                         ("scan_points", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"AdvisorConfig: {name} must be an integer >= {lo}, got {v!r}")
        if self.max_switches > 2:
            raise ValueError(f"AdvisorConfig: max_switches must be 1 or 2, got "
                             f"{self.max_switches}")
        if self.min_window is not None:
            num("min_window", 0.0, self.window)
        if self.prediction_step is not None:
            num("prediction_step", 0.0)
        if self.costate_step is not None:
            num("costate_step", 0.0)
        if self.far_step is not None:
            num("far_step", 0.0)
            if self.far_step < self.step:
                raise ValueError(f"AdvisorConfig: far_step must be >= step ({self.step:g}), got "
                                 f"{self.far_step!r}")
        num("near", 0.0, lo_open=False)
        num("switch_cost", 0.0, lo_open=False)
        if self.max_wind is not None:
            num("max_wind", 0.0)


@dataclass(frozen=True)
class Prediction:
    """A predicted trajectory over the advisor's window.

    Attributes
    ----------
    times : (K,) float64, s.
    positions : (K, N, 2) float64, ENU metres; [k, i] is vehicle i+1 at times[k].
    """

    times: np.ndarray
    positions: np.ndarray


@dataclass(frozen=True)
class Suggestion:
    """What the advisor tells the pilot at one tick.

    Attributes
    ----------
    t : float
        Time of the tick, s.
    leader : int
        Current leader's vehicle id.
    pilot_flown : bool
        The pilot flies the leader (predictions hold ``pilot_velocity``).
    best : int or None
        Vehicle to switch to (autonomous), or the vehicle that should lead after the pilot hands
        back control (pilot-flown); None when no candidate saves cost.
    switch_in : float or None
        tau of ``best`` minus t, s (0 = now); None with ``best``.
    switch_now : bool
        The best candidate's switching time is converged, falls before the next tick and its
        merit passes the threshold (with hysteresis). Always False while pilot-flown (handing
        back is the pilot's call).
    merits : dict[int, float]
        Cost saved over the window (m^2 s) by switching to each vehicle at its optimal time,
        less the price of its leader changes (``AdvisorConfig.switch_cost``), at least 0;
        0 for the leader. Pilot-flown: saving of handing back to each vehicle (the flown one
        included) compared with flying on at the current velocity.
    tau : dict[int, float]
        Absolute optimal (first) switching time per candidate, s; the leader absent (present
        while pilot-flown: its hand-back time).
    stay_cost : float
        Predicted cost of staying with the current leader (mode) over the window, m^2 s.
    candidate_costs : dict[int, float]
        Predicted cost of each candidate at ``tau``, m^2 s (exact cost at the switching time
        evaluated this tick; ``tau`` is after this tick's Newton step), with the price of its
        leader changes.
    phase : int
        1 or 2 (paper §III-A).
    iterations : int
        Most projected Newton steps any candidate sequence took in this call (0 when every
        candidate rests at the window end and shares the stay evaluation, or is held at "now"
        between the checks of its gradient).
    compute_time : float
        Wall time of this call, s.
    predictions : dict[int, Prediction]
        Predicted trajectory for each candidate, and for the leader meaning "stay" (while
        pilot-flown: flying on at the pilot's velocity).
    window : tuple[float, float]
        The horizon of this tick, s.
    sequences : dict[int, tuple[int, ...]]
        Leader ids of the best sequence found for each candidate, e.g. (1, 3) or (1, 3, 1).
    converged : bool
        Every candidate's last step was below ``tol``.
    withheld : str or None
        Why the advisor gives no advice at this tick ("no advice: wind 6.1 m/s above 4 m/s",
        ``AdvisorConfig.max_wind``): then ``best`` is None and ``switch_now`` False while the
        merits are still computed; None when it advises.
    step : float
        RK4 step of this tick's predictions, s: ``config.step``, or a fraction of it where the
        follower law is stiff (vehicles far apart) or a prediction blew up (with
        ``config.far_step``: the step over the first ``config.near`` seconds).
    """

    t: float
    leader: int
    pilot_flown: bool
    best: int | None
    switch_in: float | None
    switch_now: bool
    merits: dict[int, float]
    tau: dict[int, float]
    stay_cost: float
    candidate_costs: dict[int, float]
    phase: int
    iterations: int
    compute_time: float
    predictions: dict[int, Prediction] = field(default_factory=dict)
    window: tuple[float, float] = (0.0, 0.0)
    sequences: dict[int, tuple[int, ...]] = field(default_factory=dict)
    converged: bool = False
    step: float = 0.0
    withheld: str | None = None

    def __reduce__(self):
        # Pickled as its field values, rebuilt without the generated __init__: the runner's
        # advisor process hands the simulation one Suggestion per update, and the default
        # form (the class, then its __dict__ as the state to set) took 31 us to load there
        # against 9-22 us (medians of four runs, each load after 18 JSBSim steps, as in the
        # run).
        return _suggestion_of, tuple(getattr(self, f) for f in _SUGGESTION_FIELDS)


_SUGGESTION_FIELDS = tuple(Suggestion.__dataclass_fields__)


def _suggestion_of(*values: Any) -> Suggestion:
    """The Suggestion whose fields are ``values`` (in declaration order), as pickled and as
    the wire form holds them: _new_frozen's construction, without its intermediate dict."""
    obj = object.__new__(Suggestion)
    obj.__dict__.update(zip(_SUGGESTION_FIELDS, values, strict=True))
    return obj


# The wire form of a Suggestion between the runner's advisor process and the simulation
# (cosim.workers._encode_reply): its field values, its predictions' arrays as bytes, all of
# them values that marshal gives back exactly. The simulation loads it in about 20 % less
# time than the Suggestion's pickle, and in 40 % of the time with the predictions of a Rerun
# recording (3 of 61 points: 23 against 59 us; medians of loads each after 18 JSBSim steps,
# as in the run).
_PREDICTIONS_AT = _SUGGESTION_FIELDS.index("predictions")
_F64 = np.dtype(np.float64)


def _plain(v: Any) -> bool:
    """Whether marshal gives ``v`` back as it is: None, bool, int, float, str, bytes, and
    tuples and dicts of them, exactly (marshal gives back a numpy array or number as bytes,
    and refuses other float subclasses)."""
    t = type(v)
    if v is None or t is float or t is int or t is bool or t is str or t is bytes:
        return True
    if t is tuple:
        return all(_plain(x) for x in v)
    if t is dict:
        return all(_plain(k) and _plain(x) for k, x in v.items())
    return False


def _to_plain(s: Any) -> tuple | None:
    """The wire form of the Suggestion ``s``, or None when ``s`` is something else or holds
    a value marshal would not give back as it is."""
    if type(s) is not Suggestion:
        return None
    values = list(s.__reduce__()[1])
    preds = {}
    for key, p in s.predictions.items():
        if type(p) is not Prediction:
            return None
        tm, pos = p.times, p.positions
        for a in (tm, pos):
            if type(a) is not np.ndarray or a.dtype is not _F64 or not a.flags.c_contiguous:
                return None
        if tm.ndim != 1:
            return None
        preds[key] = (tm.tobytes(), pos.tobytes(), pos.shape)
    values[_PREDICTIONS_AT] = preds
    values = tuple(values)
    return values if _plain(values) else None


def _from_plain(values: tuple) -> Suggestion:
    """The Suggestion of the wire form ``values`` (its predictions' arrays are read-only)."""
    if values[_PREDICTIONS_AT]:   # none unless a sink draws them (the Rerun recording)
        values = list(values)
        values[_PREDICTIONS_AT] = {
            key: _new_frozen(Prediction, {"times": np.frombuffer(tm),
                                          "positions": np.frombuffer(pos).reshape(shape)})
            for key, (tm, pos, shape) in values[_PREDICTIONS_AT].items()}
    return _suggestion_of(*values)
