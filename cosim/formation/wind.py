"""The fleet's wind estimate: what the advisor's model flies in (FormationParams.wind)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["wind_estimate"]


def wind_estimate(ve_mps: Any, vn_mps: Any, heading_rad: Any, airspeed_mps: Any) -> np.ndarray:
    """Mean over the vehicles of ground velocity - air velocity along the heading.

    Each vehicle's wind is estimated as cosim.guidance estimates it (sideslip and climb
    neglected); the mean over the team averages their errors, and turbulence, out.

    Parameters
    ----------
    ve_mps, vn_mps : (N,) float
        Ground velocities, east and north, m/s.
    heading_rad : (N,) float
        True headings, rad clockwise from north.
    airspeed_mps : (N,) float
        True airspeeds, m/s.

    Returns
    -------
    (2,) float64
        The wind (east, north), m/s.
    """
    psi = np.asarray(heading_rad, dtype=np.float64)
    tas = np.asarray(airspeed_mps, dtype=np.float64)
    we = np.asarray(ve_mps, dtype=np.float64) - tas * np.sin(psi)
    wn = np.asarray(vn_mps, dtype=np.float64) - tas * np.cos(psi)
    return np.array([np.mean(we), np.mean(wn)])
