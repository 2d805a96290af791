"""Three JSBSim UAVs driven by the planar leader-follower law (paper §IV-A) through guidance.

The formation law is written out here in the paper's form (a dozen lines) so that this test
depends on the aircraft layer only:
    leader    dx_l/dt = k_p (p(t) - x_l)
    follower  dx_i/dt = k_c sum_{j != i} (||x_i - x_j|| - k)(x_j - x_i)
"""

import math

import numpy as np
import pytest
from _aircraft_helpers import ORIGIN

from cosim.aircraft import UAV, AirStart
from cosim.guidance import DEFAULT_LEAD_S, Guidance, lead_positions

K = 60.0        # spacing, m
K_P = 0.5       # leader gain, 1/s
K_C = 0.03      # follower gain, 1/(m s)
V_PATH = 22.0   # the path point moves north at 22 m/s
FDM_HZ, GUIDANCE_HZ = 120, 20
LAYERS = (100.0, 120.0, 140.0)   # altitude layer of each vehicle, m


def formation_velocity(x, t, leader):
    """Planar velocity commands, (N, 2) in m/s, for positions x (N, 2) in m."""
    p = np.array([0.0, V_PATH / K_P + V_PATH * t])   # leader starts in equilibrium
    v = np.zeros_like(x)
    for i in range(len(x)):
        if i == leader:
            v[i] = K_P * (p - x[i])
            continue
        for j in range(len(x)):
            if j != i:
                d = x[j] - x[i]
                v[i] += K_C * (np.linalg.norm(d) - K) * d
    return v


def fly_formation(seconds, leader=0, lead_s=DEFAULT_LEAD_S):
    starts = [(0.0, 0.0), (-45.0, -45.0), (45.0, -45.0)]
    uavs = [UAV(i + 1, origin=ORIGIN, start=AirStart(e, n, LAYERS[i], 0.0, V_PATH),
                fdm_rate_hz=FDM_HZ) for i, (e, n) in enumerate(starts)]
    guides = [Guidance() for _ in uavs]
    every = FDM_HZ // GUIDANCE_HZ
    t_hist, x_hist, failures = [], [], []
    for k in range(round(seconds * FDM_HZ)):
        if k % every == 0:
            states = [u.state() for u in uavs]
            x = np.array([[s.east_m, s.north_m] for s in states])
            v = formation_velocity(lead_positions(states, lead_s), states[0].t + lead_s, leader)
            lead_heading = states[leader].heading_rad
            for u, g, s, vi, alt in zip(uavs, guides, states, v, LAYERS):
                sp = g.command(tuple(vi), s, altitude_m=alt, heading_hint_rad=lead_heading)
                u.set_setpoints(heading_rad=sp.heading_rad, altitude_m=sp.altitude_m,
                                airspeed_mps=sp.airspeed_mps)
            t_hist.append(states[0].t)
            x_hist.append(x)
        for u in uavs:
            u.step()
            failures += u.failures()
    return np.array(t_hist), np.array(x_hist), failures, uavs


@pytest.mark.slow
def test_three_uav_formation_180s():
    t, x, failures, uavs = fly_formation(180.0)
    assert failures == []
    assert all(u.terminated is None for u in uavs)
    settled = t > 60.0
    for i, j in ((0, 1), (0, 2), (1, 2)):
        d = np.linalg.norm(x[settled, i] - x[settled, j], axis=1)
        assert np.all(np.abs(d - K) < 0.35 * K), (i, j, d.min(), d.max())
    # the formation travels along the path with it
    centroid_v = (x[-1].mean(axis=0) - x[-200].mean(axis=0)) / (t[-1] - t[-200])
    assert centroid_v == pytest.approx([0.0, V_PATH], abs=1.0)
    assert math.isclose(uavs[0].state().north_m, V_PATH * 180.0, rel_tol=0.05)
    # and it sits at the planar law's own equilibrium (71.2, 71.2, 54.4 m for these gains)
    d_end = [np.linalg.norm(x[-1, i] - x[-1, j]) for i, j in ((0, 1), (0, 2), (1, 2))]
    assert d_end == pytest.approx([71.2, 71.2, 54.4], abs=1.5)


@pytest.mark.slow
def test_without_lag_compensation_the_followers_oscillate():
    """Why lead_positions exists: fed current positions, the same loop does not settle."""
    t, x, _, _ = fly_formation(150.0, lead_s=0.0)
    d = np.linalg.norm(x[t > 60.0, 1] - x[t > 60.0, 2], axis=1)
    assert d.max() - d.min() > 20.0
