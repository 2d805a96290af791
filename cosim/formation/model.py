"""The formation model's Python side: its parameters, the model object, the law's velocity.

:class:`FormationModel` is the switched system the advisor optimises (cosim.timing's compiled
kernels over its data array); it takes its variant's compiled kernels once, when it is built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cosim.formation.kernels import FormationKernels, kernel_set
from cosim.formation.layout import _PVE, _PVN, _TB_CAP, _TB_HEAD, _WE, _WN
from cosim.mission import MissionPath
from cosim.timing.system import _check_step, grid_args

__all__ = ["FormationModel", "FormationParams", "formation_velocity"]


@dataclass(frozen=True)
class FormationParams:
    """Gains of the leader-follower law (paper §IV-A) and the optional speed saturation.

    Parameters
    ----------
    k : float
        Desired spacing between every pair of vehicles, m (> 0).
    k_p : float
        Leader's proportional gain towards p(t), 1/s (> 0). A leader on a straight path at
        speed V trails p(t) by V / k_p.
    k_c : float
        Follower consensus gain, 1/(m s) (> 0).
    speed_limit : float or None
        Smooth saturation speed V, m/s (None = off, the paper's model).
    min_airspeed : float or None
        Minimum airspeed V_min, m/s (None = off; needs ``speed_limit``, 0 < V_min <
        speed_limit): every saturated command's air-relative speed is first raised to about
        V_min by a smooth lower bound (cosim.formation.saturation), as the aircraft cannot fly
        slower.
    feed_forward : float
        Leader feed-forward c in [0, 1]: every follower's velocity gets c times the leader's
        velocity added (0 = the paper's model).
    wind : (float, float)
        Wind (east, north), m/s, with the speed limit: the law's commands are ground
        velocities u, flown as w + sat(u - w), the limit on the air-relative velocity as on
        the aircraft. Without the limit the wind cancels (the paper's model).
        :meth:`FormationModel.set_wind` changes it in a built model (the advisor sets the
        fleet's estimate at every update).
    """

    k: float = 60.0
    k_p: float = 0.5
    k_c: float = 0.03
    speed_limit: float | None = None
    feed_forward: float = 0.0
    wind: tuple[float, float] = (0.0, 0.0)
    min_airspeed: float | None = None

    def __post_init__(self) -> None:
        for name in ("k", "k_p", "k_c"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"FormationParams: {name} must be a finite number > 0, "
                                 f"got {v!r}")
        v = self.speed_limit
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                              or not math.isfinite(v) or v <= 0):
            raise ValueError(f"FormationParams: speed_limit must be None or a number > 0 m/s, "
                             f"got {v!r}")
        v = self.min_airspeed
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                              or not math.isfinite(v) or v <= 0):
            raise ValueError(f"FormationParams: min_airspeed must be None or a number > 0 m/s, "
                             f"got {v!r}")
        if v is not None and (self.speed_limit is None or v >= self.speed_limit):
            raise ValueError(f"FormationParams: min_airspeed {v!r} m/s needs a speed_limit above "
                             f"it, got speed_limit {self.speed_limit!r}")
        v = self.feed_forward
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
            raise ValueError(f"FormationParams: feed_forward must be a number in [0, 1], "
                             f"got {v!r}")
        object.__setattr__(self, "wind", _check_wind(self.wind, "FormationParams: wind"))



def _check_positions(positions: Any, where: str) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
        raise ValueError(f"{where}: positions must be an (N, 2) array with N >= 2, got shape "
                         f"{p.shape}")
    # a finite sum of squares means every entry is finite (the full test only when it is
    # not: NaN, inf, or entries beyond 1e154): a dot product is the cheaper test on-line
    if not math.isfinite(float(np.vdot(p, p))) and not np.all(np.isfinite(p)):
        raise ValueError(f"{where}: positions contain a non-finite value")
    return p


def _check_leader(leader: Any, n: int, where: str) -> int:
    if isinstance(leader, bool) or not isinstance(leader, int | np.integer) or \
            not 1 <= leader <= n:
        raise ValueError(f"{where}: leader must be a vehicle id in 1..{n}, got {leader!r}")
    return int(leader)


def _check_wind(wind: Any, where: str) -> tuple[float, float]:
    try:
        we, wn = (float(w) for w in wind)
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a pair (east, north) of m/s, got {wind!r}") from None
    if not (math.isfinite(we) and math.isfinite(wn)):
        raise ValueError(f"{where} must be finite, got {wind!r}")
    return we, wn


def _check_pilot(pilot_velocity: Any, where: str) -> np.ndarray | None:
    if pilot_velocity is None:
        return None
    v = np.asarray(pilot_velocity, dtype=np.float64)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: pilot_velocity must be a finite (2,) ENU velocity in m/s, "
                         f"got {pilot_velocity!r}")
    return v


class FormationModel:
    """The formation of N vehicles as a switched system for :mod:`cosim.timing`.

    Parameters
    ----------
    params : FormationParams
    path : MissionPath
    n_vehicles : int
        N >= 2.
    path_table : int
        Room for this many grid times in the path table (:meth:`tabulate_path`); 0: none.

    Attributes
    ----------
    data : (11 + len(path.data) + 7 + 5 path_table,) float64
        The kernels' data array; :meth:`set_pilot_velocity`, :meth:`set_wind` and
        :meth:`tabulate_path` change it in place.
    n_states : int
        2N.
    n_modes : int
        2N (N autonomous-leader modes, then N pilot-flown modes).
    kernel_set : FormationKernels
        The compiled kernels of this model's variant (speed saturation on or off), chosen
        here once; every method uses them, and so should callers that call kernels directly.
    """

    def __init__(self, params: FormationParams, path: MissionPath, n_vehicles: int,
                 path_table: int = 0):
        if not isinstance(params, FormationParams):
            raise ValueError(f"FormationModel: params must be FormationParams, got "
                             f"{type(params).__name__}")
        if not isinstance(path, MissionPath):
            raise ValueError(f"FormationModel: path must be a MissionPath, got "
                             f"{type(path).__name__}")
        if isinstance(n_vehicles, bool) or not isinstance(n_vehicles, int | np.integer) or \
                n_vehicles < 2:
            raise ValueError(f"FormationModel: n_vehicles must be an integer >= 2, got "
                             f"{n_vehicles!r}")
        self.params = params
        self.path = path
        self.n_vehicles = int(n_vehicles)
        self.n_states = 2 * self.n_vehicles
        self.n_modes = 2 * self.n_vehicles
        if isinstance(path_table, bool) or not isinstance(path_table, int) or path_table < 0:
            raise ValueError(f"FormationModel: path_table must be an integer >= 0, got "
                             f"{path_table!r}")
        head = np.array([self.n_vehicles, params.k, params.k_p, params.k_c,
                         params.speed_limit or 0.0, 0.0, 0.0, float(params.feed_forward),
                         *params.wind, params.min_airspeed or 0.0])
        table = np.zeros(_TB_HEAD + 5 * path_table)
        table[_TB_CAP] = path_table
        self.data = np.concatenate([head, path.data, table])
        self.kernel_set: FormationKernels = kernel_set(params.speed_limit is not None)
        self._jac_buf = np.empty((self.n_states, self.n_states))

    def tabulate_path(self, t0: float, tf: float, step) -> None:
        """Tabulate p(t) and dp/dt at the nodes and midpoints of the RK4 grid of ``step`` (a
        float, or ``(step, near, far_step)`` as in ``SwitchedSystem.evaluate``) on [t0, tf],
        at the times exactly as cosim.timing forms them, as many as the table holds: there the
        kernels read them instead of searching the path's segments (and evaluating an arc's
        sine and cosine), 8 times per RK4 step; the same numbers, so the results are the same
        bit for bit. Other times are computed."""
        try:
            step = _check_step(step)
        except ValueError as exc:
            raise ValueError(f"FormationModel.tabulate_path: {exc}") from None
        if not (math.isfinite(t0) and math.isfinite(tf) and tf > t0):
            raise ValueError(f"FormationModel.tabulate_path: need t0 < tf finite, got {t0!r}, "
                             f"{tf!r}")
        h, k1, far = grid_args(step)
        self.kernel_set.tabulate(self.data, float(t0), float(tf), h, k1, far)

    def mode(self, leader: int, pilot: bool = False) -> int:
        """Mode index of "vehicle ``leader`` (id 1..N) leads", or of it being pilot-flown."""
        leader = _check_leader(leader, self.n_vehicles, "FormationModel.mode")
        return leader - 1 + (self.n_vehicles if pilot else 0)

    def sequence(self, leaders: list[int], pilot_first: bool = False) -> list[int]:
        """Mode sequence for the leader ids ``leaders``; the first may be pilot-flown.

        Raises
        ------
        ValueError
            If a leader id does not name one of the N vehicles.
        """
        out = []
        for q, l in enumerate(leaders):
            if isinstance(l, bool) or not isinstance(l, int | np.integer) or \
                    not 1 <= l <= self.n_vehicles:
                raise ValueError(f"leader sequence {list(leaders)}: entry {q + 1} ({l!r}) is "
                                 f"not a vehicle id in 1..{self.n_vehicles}")
            out.append(self.mode(int(l), pilot=pilot_first and q == 0))
        return out

    def set_pilot_velocity(self, v: Any) -> None:
        """Set the pilot's planar velocity (2,) m/s used by the pilot-flown modes."""
        v = _check_pilot(v, "FormationModel.set_pilot_velocity")
        d = self.data
        if v is None:
            d[_PVE] = d[_PVN] = 0.0
        else:
            d[_PVE:_PVN + 1] = v

    def set_wind(self, wind: Any) -> None:
        """Set the wind (east, north), m/s, that the saturated law flies in (see
        :class:`FormationParams`); no effect on the paper's model, where it cancels."""
        self.data[_WE], self.data[_WN] = _check_wind(wind, "FormationModel.set_wind: wind")

    # plain callables (tests and the generic engine path) ----------------------------------

    def f(self, mode: int, x: np.ndarray, t: float) -> np.ndarray:
        """f_mode(x, t): (2N,)."""
        out = np.empty(self.n_states)
        self.kernel_set.rhs(mode, np.asarray(x, dtype=np.float64), float(t), self.data, out)
        return out

    def dfdx(self, mode: int, x: np.ndarray, t: float) -> np.ndarray:
        """df_mode/dx: (2N, 2N)."""
        out = np.empty((self.n_states, self.n_states))
        self.kernel_set.jac(mode, np.asarray(x, dtype=np.float64), float(t), self.data, out)
        return out

    def vjp(self, mode: int, x: np.ndarray, t: float, v: np.ndarray) -> np.ndarray:
        """v . df_mode/dx: (2N,)."""
        out = np.empty(self.n_states)
        self.kernel_set.vjp(mode, np.asarray(x, dtype=np.float64), float(t), self.data,
                            np.asarray(v, dtype=np.float64), out)
        return out

    def stiffness(self, mode: int, x: np.ndarray, t: float) -> float:
        """Gershgorin's bound max_i sum_k |df_mode/dx|_ik >= |lambda| (1/s), in one compiled
        call (the advisor sizes its RK4 step with it on every tick)."""
        return float(self.kernel_set.stiffness(int(mode), np.asarray(x, dtype=np.float64),
                                               float(t), self.data, self._jac_buf))

    def cost(self, x: np.ndarray, t: float) -> float:
        """L(x, t), m^2."""
        return float(self.kernel_set.cost(np.asarray(x, dtype=np.float64), float(t), self.data))

    def cost_grad(self, x: np.ndarray, t: float) -> np.ndarray:
        """L_x: (2N,)."""
        out = np.empty(self.n_states)
        self.kernel_set.cost_grad(np.asarray(x, dtype=np.float64), float(t), self.data, out)
        return out

    def cost_hess(self, x: np.ndarray, t: float) -> np.ndarray:
        """L_xx: (2N, 2N)."""
        out = np.empty((self.n_states, self.n_states))
        self.kernel_set.cost_hess(np.asarray(x, dtype=np.float64), float(t), self.data, out)
        return out

    def insertion_gradients(self, mode: int, times: np.ndarray, states: np.ndarray,
                            costate: np.ndarray) -> np.ndarray:
        """Insertion gradients of every autonomous leader into ``mode``, in one pass.

        Parameters
        ----------
        mode : int
            The mode running over the whole trajectory (a single-mode evaluation).
        times : (K+1,) float64, s.
        states, costate : (K+1, 2N) float64, e.g. ``Evaluation.states`` and ``.costate``.

        Returns
        -------
        (K+1, N) float64
            Column j = ``Evaluation.insertion_gradient(j)`` (bit for bit), mode j = vehicle
            j + 1 leading; O(N^2) per node for all N columns instead of O(N^2) per column.
        """
        if not 0 <= int(mode) < self.n_modes:
            raise ValueError(f"FormationModel.insertion_gradients: mode {mode!r} does not "
                             f"exist (modes 0..{self.n_modes - 1})")
        times = np.ascontiguousarray(times, dtype=np.float64)
        states = np.ascontiguousarray(states, dtype=np.float64)
        costate = np.ascontiguousarray(costate, dtype=np.float64)
        k = times.shape[0]
        if states.shape != (k, self.n_states) or costate.shape != (k, self.n_states):
            raise ValueError(f"FormationModel.insertion_gradients: states and costate must "
                             f"be ({k}, {self.n_states}), got {states.shape} and "
                             f"{costate.shape}")
        out = np.empty((k, self.n_vehicles))
        self.kernel_set.insertion(int(mode), self.data, times, states, costate, out)
        return out

    def kernels(self) -> dict[str, Any]:
        """The compiled kernels as keyword arguments for the engine."""
        return self.kernel_set.engine()

    def system(self) -> Any:
        """A compiled :class:`cosim.timing.SwitchedSystem` over all 2N modes."""
        from cosim.timing import SwitchedSystem

        return SwitchedSystem.from_kernels(self.n_states, self.n_modes, data=self.data,
                                           **self.kernels())

    def plain_system(self) -> Any:
        """The same system from plain Python callables (slow; for cross-checks)."""
        from cosim.timing import Mode, SwitchedSystem

        modes = [Mode(lambda x, t, m=m: self.f(m, x, t), lambda x, t, m=m: self.dfdx(m, x, t))
                 for m in range(self.n_modes)]
        return SwitchedSystem(modes=modes, cost=self.cost, cost_grad=self.cost_grad,
                              cost_hess=self.cost_hess)


def formation_velocity(positions: Any, t: float, leader: int, params: FormationParams,
                       path: MissionPath, pilot_velocity: Any = None) -> np.ndarray:
    """Commanded planar velocity of every vehicle for the current state.

    Parameters
    ----------
    positions : (N, 2) float
        Row i = vehicle i+1, ENU metres.
    t : float
        Simulation (= path) time, s.
    leader : int
        Leader's vehicle id (1..N).
    params : FormationParams
    path : MissionPath
    pilot_velocity : (2,) float or None
        When given, the leader is pilot-flown and commanded exactly this velocity (m/s).

    Returns
    -------
    (N, 2) float64, ENU m/s.
    """
    p = _check_positions(positions, "formation_velocity")
    model = FormationModel(params, path, p.shape[0])
    mode = model.mode(_check_leader(leader, p.shape[0], "formation_velocity"),
                      pilot=pilot_velocity is not None)
    model.set_pilot_velocity(pilot_velocity)
    return model.f(mode, p.ravel(), t).reshape(-1, 2)


