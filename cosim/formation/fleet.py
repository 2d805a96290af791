"""The planar model as the "truth" of a simulation: the formation integrated by itself."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cosim.formation.model import FormationModel, FormationParams, _check_positions
from cosim.mission import MissionPath

__all__ = ["PlanarFleet"]


class PlanarFleet:
    """The planar model as the "truth" of a simulation: integrates the formation itself.

    Parameters
    ----------
    params : FormationParams
    path : MissionPath
    positions0 : (N, 2) float
        Initial positions, ENU metres; row i = vehicle i+1.
    t0 : float
        Initial time, s.
    max_step : float
        Largest RK4 sub-step, s; :meth:`step` splits longer steps, and splits further where
        the follower law is stiff (vehicles far apart), so that h |lambda| <= 2.5.
    """

    def __init__(self, params: FormationParams, path: MissionPath, positions0: Any,
                 t0: float = 0.0, max_step: float = 0.05):
        p = _check_positions(positions0, "PlanarFleet")
        if not (math.isfinite(max_step) and max_step > 0):
            raise ValueError(f"PlanarFleet: max_step must be > 0 s, got {max_step!r}")
        self.model = FormationModel(params, path, p.shape[0])
        self._x = p.ravel().copy()
        self.t = float(t0)
        self.max_step = float(max_step)
        m = self._x.shape[0]
        self._buf = [np.empty(m) for _ in range(5)]

    @property
    def n_vehicles(self) -> int:
        """N."""
        return self.model.n_vehicles

    @property
    def positions(self) -> np.ndarray:
        """Current positions (N, 2), ENU metres (a copy)."""
        return self._x.reshape(-1, 2).copy()

    def velocities(self, leader: int, pilot_velocity: Any = None) -> np.ndarray:
        """Commanded velocities (N, 2) m/s at the current state."""
        mode = self.model.mode(leader, pilot=pilot_velocity is not None)
        self.model.set_pilot_velocity(pilot_velocity)
        return self.model.f(mode, self._x, self.t).reshape(-1, 2)

    def step(self, dt: float, leader: int, pilot_velocity: Any = None) -> np.ndarray:
        """Advance by ``dt`` s with ``leader`` leading (pilot-flown at ``pilot_velocity``).

        Returns the new positions (N, 2).
        """
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"PlanarFleet.step: dt must be > 0 s, got {dt!r}")
        mode = self.model.mode(leader, pilot=pilot_velocity is not None)
        self.model.set_pilot_velocity(pilot_velocity)
        nsteps = max(1, math.ceil(dt / self.max_step - 1e-9))
        # the follower law is stiff when the vehicles are far apart: keep h |lambda| <= 2.5
        # (RK4 is stable to 2.78), |lambda| bounded by the Jacobian's largest row sum
        r = float(np.max(np.sum(np.abs(self.model.dfdx(mode, self._x, self.t)), axis=1)))
        nsteps = max(nsteps, math.ceil(dt * r / 2.5 - 1e-9))
        self.model.kernel_set.rk4(mode, self._x, self.t, dt / nsteps, nsteps, self.model.data,
                                  *self._buf)
        self.t += dt
        if not np.all(np.isfinite(self._x)):
            raise ValueError(f"PlanarFleet.step: the state became non-finite at t = "
                             f"{self.t:.3f} s")
        return self.positions
