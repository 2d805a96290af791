"""Benchmark: our aircraft layer's cost over raw JSBSim stepping, 3 UAVs.

Two identical fleets of three trimmed JSBSim aircraft (autopilot inside JSBSim) fly the same
simulated time at the FDM rate:

* raw:  ``FGFDMExec.run()`` only;
* ours: ``UAV.step()`` (with its failure check) for every vehicle at the FDM rate, and at
  the guidance rate ``UAV.state()`` + ``Guidance.command()`` + ``UAV.set_setpoints()``.

The machine is shared, so the two fleets advance in alternating one-second slices and each
slice is timed separately: both see the same load. Reports total wall and CPU time per
fleet, the real-time factor (simulated / wall seconds, whole fleet) and the overhead of our
layer relative to raw, in CPU time (less disturbed by other processes) and in wall time.

    python tools/bench_fleet.py [--seconds 600] [--fdm-hz 120] [--guidance-hz 20]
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


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=int, default=600)
    ap.add_argument("--fdm-hz", type=int, default=120)
    ap.add_argument("--guidance-hz", type=int, default=20)
    a = ap.parse_args()
    if a.fdm_hz % a.guidance_hz:
        raise SystemExit("guidance rate must divide the FDM rate")
    raw_fdms = [u._fdm for u in fleet(a.fdm_hz)]   # JSBSim executives, nothing of ours
    uavs = fleet(a.fdm_hz)
    guides = [Guidance() for _ in uavs]
    every = a.fdm_hz // a.guidance_hz
    t_raw = t_ours = c_raw = c_ours = 0.0
    k = 0
    for _ in range(a.seconds):
        c0 = time.process_time()
        t0 = time.perf_counter()
        for _ in range(a.fdm_hz):
            for f in raw_fdms:
                f.run()
        t1 = time.perf_counter()
        c1 = time.process_time()
        for _ in range(a.fdm_hz):
            if k % every == 0:
                # a slowly turning velocity command, so that setpoints really change
                ang = 0.01 * k / a.fdm_hz
                cmd = (22.0 * math.sin(ang), 22.0 * math.cos(ang))
                for u, g in zip(uavs, guides):
                    s = u.state()
                    sp = g.command(cmd, s, altitude_m=100.0 + 20.0 * (u.vehicle_id - 1))
                    u.set_setpoints(sp.heading_rad, sp.altitude_m, sp.airspeed_mps)
            for u in uavs:
                u.step()
            k += 1
        t2 = time.perf_counter()
        c2 = time.process_time()
        t_raw += t1 - t0
        t_ours += t2 - t1
        c_raw += c1 - c0
        c_ours += c2 - c1
    assert all(u.terminated is None for u in uavs)
    print(f"3 UAVs, {a.seconds} s simulated, FDM {a.fdm_hz} Hz, guidance {a.guidance_hz} Hz")
    for name, w, c in (("raw JSBSim stepping", t_raw, c_raw), ("with cosim layer", t_ours, c_ours)):
        print(f"{name:20s}: {w:7.3f} s wall, {c:7.3f} s CPU, real-time factor "
              f"{a.seconds / w:6.1f}")
    print(f"overhead of our layer: {100.0 * (c_ours / c_raw - 1.0):+.1f} % CPU, "
          f"{100.0 * (t_ours / t_raw - 1.0):+.1f} % wall (target < 20 %)")


if __name__ == "__main__":
    main()
