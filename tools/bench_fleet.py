"""Benchmark: our aircraft layer's cost over raw JSBSim stepping, 3 UAVs.

Both runs step the same three trimmed JSBSim aircraft (autopilot inside JSBSim) at the FDM
rate for the same simulated time:

* raw:  ``FGFDMExec.run()`` only;
* ours: ``UAV.step()`` (with failure checks) for every vehicle at the FDM rate, and at the
  guidance rate ``UAV.state()`` + ``Guidance.command()`` + ``UAV.set_setpoints()``.

Reports wall time, real-time factor (simulated / wall seconds, whole fleet) and the overhead
of our layer relative to raw (best of ``--repeat`` interleaved runs of each, in one process).

    python tools/bench_fleet.py [--seconds 600] [--fdm-hz 120] [--guidance-hz 20] [--repeat 3]
"""

from __future__ import annotations

import argparse
import math
import time

from cosim.aircraft import UAV, AirStart, GeoOrigin
from cosim.guidance import Guidance

ORIGIN = GeoOrigin(lat_deg=47.0, lon_deg=8.0, alt_m=400.0)


def fleet(fdm_hz):
    return [UAV(i + 1, origin=ORIGIN, start=AirStart(60.0 * i, 0.0, 100.0 + 20 * i, 0.0, 22.0),
                fdm_rate_hz=fdm_hz) for i in range(3)]


def raw(seconds, fdm_hz):
    fdms = [u._fdm for u in fleet(fdm_hz)]  # JSBSim executives, nothing of ours in the loop
    t0 = time.perf_counter()
    for _ in range(round(seconds * fdm_hz)):
        for f in fdms:
            f.run()
    return time.perf_counter() - t0


def ours(seconds, fdm_hz, guidance_hz):
    uavs = fleet(fdm_hz)
    guides = [Guidance() for _ in uavs]
    every = round(fdm_hz / guidance_hz)
    # a slowly turning velocity command, so that guidance and setpoints really change
    t0 = time.perf_counter()
    for k in range(round(seconds * fdm_hz)):
        if k % every == 0:
            a = 0.01 * k / fdm_hz
            cmd = (22.0 * math.sin(a), 22.0 * math.cos(a))
            for u, g in zip(uavs, guides):
                s = u.state()
                sp = g.command(cmd, s, altitude_m=100.0 + 20.0 * (u.vehicle_id - 1))
                u.set_setpoints(heading_rad=sp.heading_rad, altitude_m=sp.altitude_m,
                                airspeed_mps=sp.airspeed_mps)
        for u in uavs:
            u.step()
    wall = time.perf_counter() - t0
    assert all(u.terminated is None for u in uavs)
    return wall


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--fdm-hz", type=float, default=120.0)
    ap.add_argument("--guidance-hz", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    # interleaved, best of each: the machine's load drifts between runs
    t_raw, t_ours = math.inf, math.inf
    for _ in range(a.repeat):
        t_raw = min(t_raw, raw(a.seconds, a.fdm_hz))
        t_ours = min(t_ours, ours(a.seconds, a.fdm_hz, a.guidance_hz))
    print(f"3 UAVs, {a.seconds:g} s simulated, FDM {a.fdm_hz:g} Hz, guidance {a.guidance_hz:g} Hz")
    print(f"raw JSBSim stepping : {t_raw:7.3f} s wall, real-time factor {a.seconds / t_raw:7.1f}")
    print(f"with cosim layer    : {t_ours:7.3f} s wall, real-time factor {a.seconds / t_ours:7.1f}")
    print(f"overhead of our layer: {100.0 * (t_ours / t_raw - 1.0):+.1f} % (target < 20 %)")


if __name__ == "__main__":
    main()
