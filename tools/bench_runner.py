"""Benchmark of the co-simulation runner against stepping the same JSBSim models alone.

Everything is measured in one process, one after the other, so the ratios compare like with
like on the same (possibly loaded) machine:

* ``fdm alone``: the scenario's UAVs (same models, air starts, FDM rate), constructed as the
  runner does and stepped for the same simulated duration with fixed setpoints; no guidance,
  no advisor, no outputs. This is the baseline.
* ``runner``: the full co-simulation (guidance, advisor at its rate, tables sink on; the PNG
  is drawn after the loop and not counted) with the advisor in a worker thread, then without
  the thread, then without the advisor, then the planar backend.

A short warm-up run first loads the compiled kernels (numba cache), so numbers are steady
state. Usage::

    python tools/bench_runner.py                      # survey, 120 s of simulated time
    python tools/bench_runner.py --duration 400 --json bench.json
    python tools/bench_runner.py --rrd                # also with the Rerun recording on
    python tools/bench_runner.py --formation          # formation quality, not speed

``--formation`` flies survey, fig4-leader-switch and fig5-manual-explore in full (advisor
off: their pilots are scripted) and prints the spacing table of docs/runner.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path


def fdm_alone(sc, duration: float) -> float:
    """Wall time of stepping the scenario's UAVs alone for ``duration`` s."""
    from cosim.aircraft import UAV, AirStart, Atmosphere, GeoOrigin

    origin = GeoOrigin(sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
    uavs = []
    for a in sorted(sc.aircraft, key=lambda a: a.id):
        w = sc.wind
        atm = Atmosphere(wind_east_mps=w.east_mps, wind_north_mps=w.north_mps,
                         turbulence=w.turbulence,
                         seed=int(sc.seed + (a.id if w.per_vehicle else 0)) % 2**32)
        start = AirStart(east_m=a.east_m, north_m=a.north_m, alt_m=a.altitude_m,
                         heading_rad=math.radians(a.heading_deg), airspeed_mps=a.airspeed_mps)
        uavs.append(UAV(a.id, a.model, origin=origin, start=start,
                        fdm_rate_hz=sc.rates.fdm_hz, atmosphere=atm))
    n = round(duration * sc.rates.fdm_hz)
    t0 = time.perf_counter()
    for _ in range(n):
        for u in uavs:
            u.step()
    return time.perf_counter() - t0


def runner(sc, out: Path | None, sinks=()) -> dict:
    from cosim.runner import build

    sim = build(sc, out_dir=out, plot=False, sinks=list(sinks))
    res = sim.run()
    if not res.success:
        raise SystemExit(f"benchmark run failed: {res.message}")
    return res.summary


class _Positions:
    """A sink keeping the planar positions (N, 2) at 10 Hz."""

    rate_hz = 10.0

    def __init__(self):
        self.t, self.x = [], []

    def start(self, info, queue):
        pass

    def on_tick(self, snap):
        self.t.append(snap.t)
        self.x.append([[v.east_m, v.north_m] for v in snap.vehicles])

    def on_event(self, ev):
        pass

    def on_advice(self, t, sug):
        pass

    def close(self, summary):
        pass


def formation_quality(names=("survey", "fig4-leader-switch", "fig5-manual-explore"),
                      settle_s: float = 30.0) -> None:
    """Print spacing statistics of full flights (advisor off)."""
    import numpy as np

    from cosim.runner import build
    from cosim.scenario import load_scenario

    print("scenario | spacing error mean / max (m) | pairwise |d - k| mean / max (m) | "
          "median pairwise d (m) | all pairs within 35 % of k")
    for name in names:
        sc = load_scenario(name, ["advisor.enabled=false"])
        rec = _Positions()
        res = build(sc, sinks=[rec]).run()
        t, x, k = np.array(rec.t), np.array(rec.x), sc.formation.k
        n = x.shape[1]
        d = np.stack([np.linalg.norm(x[:, i] - x[:, j], axis=1)
                      for i in range(n) for j in range(i + 1, n)], axis=1)[t > settle_s]
        err = np.abs(d - k)
        s = res.summary
        print(f"{name} ({res.status}) | {s['spacing_error_mean_m']:.1f} / "
              f"{s['spacing_error_max_m']:.0f} | {err.mean():.1f} / {err.max():.0f} | "
              f"{', '.join(f'{v:.0f}' for v in np.median(d, axis=0))} | "
              f"{100 * np.mean(np.all(err < 0.35 * k, axis=1)):.0f} %")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="survey")
    ap.add_argument("--duration", type=float, default=120.0, help="simulated seconds")
    ap.add_argument("--rrd", action="store_true", help="also measure with the Rerun recording")
    ap.add_argument("--json", type=Path, help="write the numbers here")
    ap.add_argument("--formation", action="store_true",
                    help="measure formation quality (spacing) instead of speed")
    args = ap.parse_args(argv)
    if args.formation:
        formation_quality()
        return 0

    from cosim.scenario import load_scenario

    def scen(*extra: str):
        return load_scenario(args.scenario, [f"duration={args.duration}", *extra])

    sc = scen()
    print("warm-up (loads compiled kernels) ...", file=sys.stderr)
    runner(load_scenario(args.scenario, ["duration=3"]), None)
    runner(load_scenario(args.scenario, ["duration=3", "fdm=planar"]), None)

    rows = {}
    # the baseline is cheap: take the best of three, so load spikes do not flatter the ratios
    base = min(fdm_alone(sc, args.duration) for _ in range(3))
    rows["fdm alone (best of 3)"] = {"wall_s": base}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = [("runner, advisor threaded", (), tmp / "a"),
                 ("runner, advisor unthreaded", ("advisor.threaded=false",), tmp / "b"),
                 ("runner, no advisor", ("advisor.enabled=false",), tmp / "c"),
                 ("planar backend", ("fdm=planar",), tmp / "d"),
                 ("planar backend, no advisor", ("fdm=planar", "advisor.enabled=false"),
                  tmp / "e")]
        for label, extra, out in cases:
            s = runner(scen(*extra), out)
            rows[label] = {"wall_s": s["wall_time_s"], "breakdown_s": s["wall_breakdown_s"],
                           "realtime_factor": s["realtime_factor"],
                           "advisor_compute_s": s["advisor_compute_s"]}
        if args.rrd:
            from cosim.sinks.rerun import RerunSink

            s = runner(sc, tmp / "f", sinks=[RerunSink(tmp / "f.rrd")])
            rows["runner + Rerun recording"] = {
                "wall_s": s["wall_time_s"], "breakdown_s": s["wall_breakdown_s"],
                "realtime_factor": s["realtime_factor"],
                "advisor_compute_s": s["advisor_compute_s"]}

    print(f"\n{args.scenario}: {sc.n_vehicles} UAVs, {args.duration:g} s simulated, FDM "
          f"{sc.rates.fdm_hz:g} Hz, guidance {sc.rates.guidance_hz:g} Hz, advisor "
          f"{sc.rates.advisor_hz:g} Hz, outputs {sc.rates.output_hz:g} Hz")
    print(f"{'case':30s} {'wall s':>8s} {'x fdm':>7s} {'RTF':>7s}  fdm / guidance / advisor"
          f"(main thread) / outputs s   advisor update median / p99 ms")
    for label, r in rows.items():
        b = r.get("breakdown_s")
        br = (f"{b['fdm_s']:.2f} / {b['guidance_s']:.2f} / {b['advisor_main_thread_s']:.2f} / "
              f"{b['outputs_s']:.2f}") if b else ""
        ac = r.get("advisor_compute_s") or {}
        adv = (f"{1e3 * ac['median']:.2f} / {1e3 * ac['p99']:.2f}"
               if ac.get("median") is not None else "")
        rtf = r.get("realtime_factor")
        print(f"{label:30s} {r['wall_s']:8.2f} {r['wall_s'] / base:7.2f} "
              f"{(rtf if rtf else args.duration / r['wall_s']):7.1f}  {br:38s} {adv}")
    if args.json:
        args.json.write_text(json.dumps({"scenario": args.scenario, "duration_s": args.duration,
                                         "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
