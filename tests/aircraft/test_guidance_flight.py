"""Guidance driving JSBSim UAVs: velocity commands are tracked, slow commands give V_min."""

import math

import numpy as np
import pytest
from _aircraft_helpers import make_uav, wrap_deg

from cosim.aircraft import Atmosphere, model_envelope
from cosim.guidance import Guidance

ENV = model_envelope("aerosonde")
GUIDANCE_HZ = 20


def fly_guided(uav, command, seconds, altitude=150.0):
    """Guidance at 20 Hz over the 120 Hz FDM; returns states sampled at the guidance rate."""
    g = Guidance()
    every = round(uav.fdm_rate_hz / GUIDANCE_HZ)
    out = []
    for k in range(round(seconds * uav.fdm_rate_hz)):
        if k % every == 0:
            s = uav.state()
            sp = g.command(command(s), s, altitude_m=altitude)
            uav.set_setpoints(heading_rad=sp.heading_rad, altitude_m=sp.altitude_m,
                              airspeed_mps=sp.airspeed_mps)
            out.append((s, sp))
        assert uav.step(), uav.terminated
    return out


@pytest.mark.parametrize("direction_deg, speed, wind", [
    (45.0, 22.0, (0.0, 0.0)),
    (250.0, 24.0, (0.0, 0.0)),          # behind the start heading: turns back first
    (90.0, 21.0, (0.0, 5.0)),           # 5 m/s wind across the track, guidance compensates
])
def test_constant_velocity_command_is_tracked(direction_deg, speed, wind):
    a = math.radians(direction_deg)
    cmd = (speed * math.sin(a), speed * math.cos(a))
    uav = make_uav(v=22.0, atmosphere=Atmosphere(wind_east_mps=wind[0], wind_north_mps=wind[1]))
    hist = fly_guided(uav, lambda s: cmd, 60.0)
    late = [s for s, _ in hist[len(hist) // 2:]]
    for s in late:
        track = math.atan2(s.ve_mps, s.vn_mps)
        assert abs(wrap_deg(track - a)) < 5.0
    gs = np.mean([s.groundspeed_mps for s in late])
    assert gs == pytest.approx(speed, abs=0.5)
    assert uav.failures() == []


def test_command_below_vmin_flies_vmin_without_stall():
    uav = make_uav(v=22.0)
    hist = fly_guided(uav, lambda s: (0.0, 4.0), 40.0)
    late = hist[len(hist) // 2:]
    assert all(sp.airspeed_mps == ENV.v_min_mps and sp.limited == "v_min" for _, sp in late)
    spd = [s.airspeed_mps for s, _ in late]
    assert min(spd) > ENV.v_min_mps - 0.5 and max(spd) < ENV.v_min_mps + 0.5
    assert max(s.alpha_rad for s, _ in hist) < ENV.alpha_stall_rad
    assert uav.failures() == []


def test_hold_at_a_point_loiters_instead_of_stalling():
    """'Go to (0, 500) and stop' (a P law): the aircraft circles near the point at V_min."""
    target = np.array([0.0, 500.0])
    uav = make_uav(v=22.0)
    hist = fly_guided(uav, lambda s: tuple(0.5 * (target - [s.east_m, s.north_m])), 120.0)
    late = [s for s, _ in hist[len(hist) // 2:]]
    d = [math.hypot(s.east_m - target[0], s.north_m - target[1]) for s in late]
    assert max(d) < 4.0 * ENV.min_turn_radius_m
    assert min(s.airspeed_mps for s in late) > ENV.v_min_mps - 1.0
    assert uav.failures() == []
