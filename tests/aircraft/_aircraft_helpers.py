"""Shared helpers of the aircraft tests (JSBSim in the loop)."""

import math

from cosim.aircraft import UAV, AirStart, GeoOrigin

ORIGIN = GeoOrigin(lat_deg=47.0, lon_deg=8.0, alt_m=400.0)


def make_uav(v=22.0, heading=0.0, alt=150.0, vehicle_id=1, **kw):
    return UAV(vehicle_id, "aerosonde", origin=ORIGIN,
               start=AirStart(0.0, 0.0, alt, heading, v), **kw)


def fly(uav, seconds):
    """Step ``seconds`` and return every step's state."""
    out = []
    for _ in range(round(seconds * uav.fdm_rate_hz)):
        assert uav.step(), uav.terminated
        out.append(uav.state())
    return out


def wrap_deg(a):
    return math.degrees(math.atan2(math.sin(a), math.cos(a)))
