"""The formation law as the runner evaluates it: the paper's law with its model built once."""

from __future__ import annotations

import numpy as np

__all__ = ["FormationLaw"]

_F64 = np.dtype(np.float64)


class FormationLaw:
    """``cosim.formation.formation_velocity`` with its FormationModel built once: the runner
    evaluates the law at every guidance tick, where building the model (a copy of the path
    data) and its argument checks cost more than the compiled law itself."""

    def __init__(self, params, path, n: int):
        from cosim.formation import FormationModel

        self._model = FormationModel(params, path, n)
        #: The compiled law (the model's kernel set's, saturated or not), its model's data,
        #: and its output buffer (2N,): what a compiled caller passes it.
        self.rhs = self._model.kernel_set.rhs
        self.data = self._model.data
        self.out = np.empty(2 * n)
        self._n = n
        self._vel = self.out.reshape(n, 2)   # a view: what __call__ returns
        self._pilot = None

    def mode(self, leader: int, pilot_velocity: np.ndarray | None = None) -> int:
        """The law's mode for ``leader`` 1..N, pilot-flown at ``pilot_velocity`` (2,) m/s when
        given; sets that velocity in :attr:`data`."""
        if pilot_velocity is not None or self._pilot is not None:
            self._model.set_pilot_velocity(pilot_velocity)
            self._pilot = pilot_velocity
        return leader - 1 + (self._n if pilot_velocity is not None else 0)

    def __call__(self, positions: np.ndarray, t: float, leader: int,
                 pilot_velocity: np.ndarray | None = None) -> np.ndarray:
        """Commanded velocities (N, 2) m/s at ``positions`` (N, 2) or (2N,) m and time ``t``
        s; ``leader`` is 1..N, pilot-flown at ``pilot_velocity`` (2,) m/s when given. The
        result is the law's own buffer, overwritten by the next call. (A run's guidance tick
        calls the compiled law itself, :attr:`rhs` in :meth:`mode`; this is its callable
        form, which the tests check the tick against.)"""
        x = positions
        if x.ndim != 1 or x.dtype is not _F64:
            x = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1)
        self.rhs(self.mode(leader, pilot_velocity), x, float(t), self.data, self.out)
        return self._vel


# ------------------------------------------------------------------------------------------
