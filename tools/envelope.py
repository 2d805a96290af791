"""Measure a model's flight envelope and autopilot responses with JSBSim in the loop.

Prints the README table (markdown) and, with ``--write``, updates the model's
``envelope.toml`` (what ``cosim.aircraft.model_envelope`` and guidance read).

    python tools/envelope.py [--model aerosonde] [--write]
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from cosim.aircraft import UAV, AirStart, GeoOrigin, model_envelope
from cosim.resources import aircraft_dir

ORIGIN = GeoOrigin(lat_deg=47.0, lon_deg=8.0, alt_m=400.0)
ALT = 150.0
G = 9.80665


def uav(model, v, heading=0.0):
    return UAV(1, model, origin=ORIGIN, start=AirStart(0.0, 0.0, ALT, heading, v))


def trims_at(model, v):
    try:
        u = uav(model, v)
    except (RuntimeError, ValueError):
        return None
    return u.trim


def lift_curve(model, v=22.0):
    """alpha (rad) and C_L from the model's own lift function, sweeping alpha at run_ic."""
    u = uav(model, v)
    alphas = np.linspace(0.0, 0.7, 141)
    cl = []
    for a in alphas:
        u.set_property("ic/alpha-rad", float(a))
        u._fdm.run_ic()
        cl.append(u.get_property("aero/CL-alpha"))
    return alphas, np.array(cl)


def bisect_speed(model, lo, hi, ok, tol=0.05):
    """Largest/lowest speed boundary where ``ok(trim)`` switches, by bisection."""
    for _ in range(40):
        if hi - lo < tol:
            break
        mid = 0.5 * (lo + hi)
        if ok(trims_at(model, mid)):
            hi = mid
        else:
            lo = mid
    return hi


def step_response(model, v, *, dpsi=0.0, dh=0.0, dv=0.0, T=40.0):
    u = uav(model, v)
    u.run(1.0)
    s0 = u.state()
    u.set_setpoints(heading_rad=dpsi, altitude_m=ALT + dh, airspeed_mps=v + dv)
    t, y = [], []
    for _ in range(int(T * u.fdm_rate_hz)):
        u.step()
        s = u.state()
        t.append(s.t - s0.t)
        if dpsi:
            y.append(math.atan2(math.sin(s.heading_rad), math.cos(s.heading_rad)))
        elif dh:
            y.append(s.alt_m - ALT)
        else:
            y.append(s.airspeed_mps - v)
    t, y = np.array(t), np.array(y)
    target = dpsi or dh or dv
    tau = t[np.argmax(y / target >= 1.0 - math.exp(-1.0))]
    settle = t[np.nonzero(np.abs(y - target) > 0.05 * abs(target))[0][-1]]
    overshoot = max(0.0, float(np.max(y / target) - 1.0)) * 100.0
    return tau, settle, overshoot


def turn(model, v):
    """Sustained turn at the bank limit: radius from ground speed / turn rate."""
    u = uav(model, v)
    u.run(1.0)
    psi = []
    for k in range(40 * 120):
        u.set_setpoints(heading_rad=u.state().heading_rad + math.radians(90.0))
        u.step()
        if k > 15 * 120:
            s = u.state()
            psi.append((s.t, s.heading_rad, s.groundspeed_mps, abs(s.roll_rad)))
    a = np.array(psi)
    rate = np.polyfit(a[:, 0], np.unwrap(a[:, 1]), 1)[0]
    return float(np.mean(a[:, 2]) / abs(rate)), float(np.max(a[:, 3]))


def climb(model, v):
    """Highest climb-rate limit (0.25 m/s steps) held at airspeed v with throttle < 1."""
    best = (0.0, 0.0)
    for rate in np.arange(1.0, 10.01, 0.25):
        u = uav(model, v)
        u.set_property("ap/climb-rate-limit-mps", float(rate))
        u.set_setpoints(altitude_m=ALT + 1000.0)
        u.run(12.0)
        s = u.state()
        if s.throttle > 0.999 or abs(s.airspeed_mps - v) > 0.5 or abs(s.vu_mps - rate) > 0.1:
            break
        best = (float(rate), s.throttle)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="aerosonde")
    ap.add_argument("--write", action="store_true", help="update the model's envelope.toml")
    args = ap.parse_args()
    model = args.model
    old = model_envelope(model)

    alphas, cl = lift_curve(model)
    i = int(np.argmax(cl))
    alpha_clmax, clmax = float(alphas[i]), float(cl[i])
    # lowest trimmable speed with alpha below C_L,max
    v_stall = bisect_speed(model, 5.0, 20.0,
                           lambda tr: tr is not None and tr.success and tr.alpha_rad < alpha_clmax)
    v_max_level = bisect_speed(model, 20.0, 60.0, lambda tr: tr is None or not tr.success)
    v_cruise = old.v_cruise_mps
    tr = trims_at(model, v_cruise)
    # V_min: a level turn at the bank limit needs sqrt(1/cos(bank)) = 1.105 x the 1 g lift
    # (35 deg); 1.15 V_s leaves that plus a margin; rounded up to 0.5 m/s
    v_min = math.ceil(1.15 * v_stall * 2.0) / 2.0
    v_max = math.floor(0.95 * v_max_level * 2.0) / 2.0  # keep 5 % of thrust margin
    v_ne = math.floor(1.2 * v_max_level)
    roc, roc_thr = climb(model, v_cruise)
    r_cruise, bank_cruise = turn(model, v_cruise)
    r_min, _ = turn(model, v_min)
    hdg = step_response(model, v_cruise, dpsi=math.radians(20.0))
    alt = step_response(model, v_cruise, dh=10.0)
    spd = step_response(model, v_cruise, dv=2.0)

    rows = [
        ("C_L,max / alpha at C_L,max", f"{clmax:.2f} / {math.degrees(alpha_clmax):.1f} deg",
         "sweep of the model's lift function"),
        ("minimum level speed V_s (1 g, 550 m MSL)", f"{v_stall:.1f} m/s",
         "lowest trim with alpha below C_L,max (elevator-limited)"),
        ("trim at cruise", f"{v_cruise:.1f} m/s: throttle {tr.throttle:.3f}, alpha "
         f"{math.degrees(tr.alpha_rad):.2f} deg, elevator {math.degrees(tr.elevator_rad):.2f} deg",
         "JSBSim-evaluated trim"),
        ("max level speed", f"{v_max_level:.1f} m/s", "highest trim, full throttle"),
        ("guidance V_min / V_max", f"{v_min:.1f} / {v_max:.1f} m/s", "1.15 V_s; 0.95 V_max,level"),
        ("V_ne (overspeed failure)", f"{v_ne:.0f} m/s", "1.2 V_max,level (our choice)"),
        ("max sustained climb rate",
         f"{roc:.2f} m/s at {v_cruise:.0f} m/s (throttle {roc_thr:.2f})",
         "raising ap/climb-rate-limit-mps until the speed is lost; default limit 3 m/s"),
        ("turn radius at bank limit", f"{r_cruise:.0f} m at {v_cruise:.0f} m/s, "
         f"{r_min:.0f} m at V_min", f"max bank {math.degrees(bank_cruise):.1f} deg"),
        ("heading hold (20 deg step)", f"tau {hdg[0]:.1f} s, 5 % settling {hdg[1]:.1f} s, "
         f"overshoot {hdg[2]:.1f} %", ""),
        ("altitude hold (10 m step)", f"tau {alt[0]:.1f} s, 5 % settling {alt[1]:.1f} s, "
         f"overshoot {alt[2]:.1f} %", ""),
        ("airspeed hold (2 m/s step)", f"tau {spd[0]:.1f} s, 5 % settling {spd[1]:.1f} s, "
         f"overshoot {spd[2]:.1f} %", ""),
    ]
    print("| quantity | value | how |\n|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} |")

    if args.write:
        path = aircraft_dir() / model / "envelope.toml"
        path.write_text(
            "# Written by tools/envelope.py (measured with JSBSim in the loop); see README.md.\n"
            "[envelope]\n"
            f"v_stall_mps = {v_stall:.2f}\n"
            f"v_min_mps = {v_min:.1f}\n"
            f"v_max_mps = {v_max:.1f}\n"
            f"v_cruise_mps = {v_cruise:.1f}\n"
            f"v_ne_mps = {v_ne:.1f}\n"
            f"alpha_stall_rad = {alpha_clmax:.3f}\n"
            f"bank_limit_rad = {old.bank_limit_rad:.4f}\n"
            f"climb_rate_mps = {old.climb_rate_mps:.1f}\n"
            f"min_turn_radius_m = {r_cruise:.0f}\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
