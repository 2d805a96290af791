"""Cost of the Rerun recording: per tick, per simulated second, and against a survey run.

Three measurements, each a ratio or a difference within this one process run:

1. synthetic: a survey-shaped run (3 vehicles, 10 Hz ticks, advisor at 10 Hz with predictions
   of K points over a 30 s window) is built in memory first, then fed to RerunSink writing an
   .rrd; the same loop without the sink is the baseline. Reports wall time per simulated
   second and per tick, and the file size.
2. jsbsim floor: stepping the same 3 JSBSim UAVs (cosim.aircraft) at 120 Hz alone, per
   simulated second: the least a survey run can cost, so (1) / (2) bounds the overhead from
   above.
3. runner (with ``--runner``): ``cosim run survey`` with ``--no-rrd`` and with the default
   recording, best of ``--repeat`` each.

Usage: python tools/bench_rerun.py [--duration 400] [--runner] [--repeat 3]
"""

from __future__ import annotations

import argparse
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cosim.advisor import Prediction, Suggestion
from cosim.sinks import ROLE_FOLLOWER, ROLE_LEADER, Event, RunInfo, Snapshot, VehicleSample
from cosim.sinks.rerun import RerunSink


class _Line:
    """p(t): eastward at 22 m/s, as the survey's first track."""

    def position(self, t):
        t = np.asarray(t, dtype=float)
        return np.stack([22.0 * t, 0.0 * t], axis=-1)

    def velocity(self, t):
        t = np.asarray(t, dtype=float)
        return np.stack([22.0 + 0.0 * t, 0.0 * t], axis=-1)


def _build(duration: float, n: int = 3, rate: float = 10.0, k_pred: int = 601):
    path = _Line()
    run = RunInfo(name="bench", out_dir=None, vehicle_ids=tuple(range(1, n + 1)),
                  origin_lat_deg=33.7756, origin_lon_deg=-84.3963, origin_alt_m=300.0,
                  path=path, spacing_m=60.0, duration_s=duration, fdm="jsbsim", realtime=False,
                  altitude_layers_m={i: 80.0 + 20.0 * i for i in range(1, n + 1)})
    steps = []
    rng = np.random.default_rng(1)
    for k in range(round(duration * rate) + 1):
        t = k / rate
        leader = 1 if t < duration / 2 else 2
        vs = []
        for vid in run.vehicle_ids:
            e = 22.0 * t - (0.0 if vid == leader else 52.0) + rng.normal(0, 0.5)
            nn = 0.0 if vid == leader else (30.0 if vid % 2 else -30.0)
            vs.append(VehicleSample(
                id=vid, role=ROLE_LEADER if vid == leader else ROLE_FOLLOWER, east_m=e,
                north_m=nn, up_m=run.altitude_layers_m[vid], lat_deg=33.7756 + nn / 111e3,
                lon_deg=-84.3963 + e / 92e3, alt_m=400.0, ve_mps=22.0, vn_mps=0.0, vu_mps=0.0,
                roll_rad=0.05, pitch_rad=0.02, heading_rad=math.pi / 2, airspeed_mps=22.0,
                groundspeed_mps=22.0, cmd_heading_rad=math.pi / 2, cmd_airspeed_mps=22.0,
                cmd_altitude_m=run.altitude_layers_m[vid]))
        snap = Snapshot(t=t, vehicles=tuple(vs), leader=leader, pilot_flown=False, cost=12.0,
                        path_east_m=22.0 * t, path_north_m=0.0)
        times = t + np.linspace(0.0, 30.0, k_pred)
        base = np.stack([22.0 * times, 0.0 * times], axis=-1)
        pos = np.repeat(base[:, None, :], n, axis=1)
        others = [j for j in run.vehicle_ids if j != leader]
        preds = {leader: Prediction(times, pos)}      # the leader's entry is "stay"
        preds.update({j: Prediction(times, pos + j) for j in others})
        best = others[0] if (t % 60.0) < 20.0 else None
        sug = Suggestion(t=t, leader=leader, pilot_flown=False, best=best,
                         switch_in=None if best is None else 3.0, switch_now=False,
                         merits={j: 1.0 for j in run.vehicle_ids},
                         tau={j: t + 3.0 for j in others}, stay_cost=100.0,
                         candidate_costs={j: 90.0 for j in others}, phase=2, iterations=1,
                         compute_time=2e-3, predictions=preds)
        ev = (Event(t=t, kind="suggestion", message=f"switch to {best} in 3.0 s", vehicle=best)
              if best is not None and (t % 60.0) == 0.0 else None)
        steps.append((snap, sug, ev))
    return run, steps


def _feed(sink, run, steps) -> tuple[float, float]:
    """(wall s, CPU s of the whole process, rerun's native threads included)."""
    c0 = time.process_time()
    t0 = time.perf_counter()
    if sink is not None:
        sink.start(run, None)
    for snap, sug, ev in steps:
        if sink is not None:
            sink.on_tick(snap)
            sink.on_advice(snap.t, sug)
            if ev is not None:
                sink.on_event(ev)
    if sink is not None:
        sink.close({"status": "completed"})
    return time.perf_counter() - t0, time.process_time() - c0


def synthetic(duration: float) -> dict:
    run, steps = _build(duration)
    base, base_cpu = min(_feed(None, run, steps) for _ in range(3))
    with tempfile.TemporaryDirectory() as d:
        rrd = Path(d) / "recording.rrd"
        with_sink, cpu = _feed(RerunSink(rrd), run, steps)
        size = rrd.stat().st_size
    ticks = len(steps)
    return {"duration_s": duration, "ticks": ticks, "baseline_s": base, "with_sink_s": with_sink,
            "per_tick_ms": 1e3 * (with_sink - base) / ticks,
            "per_sim_s_ms": 1e3 * (with_sink - base) / duration,
            "cpu_per_sim_s_ms": 1e3 * (cpu - base_cpu) / duration, "rrd_bytes": size}


def jsbsim_floor(seconds: float = 20.0) -> tuple[float, float] | None:
    """(wall, CPU) s per simulated second of stepping 3 JSBSim UAVs at 120 Hz alone."""
    try:
        from cosim.aircraft import UAV, AirStart, GeoOrigin
    except ImportError:
        return None
    origin = GeoOrigin(33.7756, -84.3963, 300.0)
    uavs = [UAV(i, "aerosonde", origin=origin, fdm_rate_hz=120.0,
                start=AirStart(east_m=-52.0 * (i > 1), north_m=30.0 * (i - 2), alt_m=80.0 + 20 * i,
                               heading_rad=math.pi / 2, airspeed_mps=22.0)) for i in (1, 2, 3)]
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(round(seconds * 120)):
        for u in uavs:
            u.step()
    return (time.perf_counter() - t0) / seconds, (time.process_time() - c0) / seconds


def runner(repeat: int, extra: list[str]) -> dict:
    """Best wall time and best CPU time (user + sys of the child) of each variant.

    The variants alternate (no-rrd, rrd, no-rrd, ...) so that a change of machine load
    affects both alike.
    """
    out = {"no_rrd": math.inf, "rrd": math.inf, "no_rrd_cpu": math.inf, "rrd_cpu": math.inf}
    for r in range(repeat):
        for label, flags in (("no_rrd", ["--no-rrd"]), ("rrd", [])):
            with tempfile.TemporaryDirectory() as d:
                cmd = [sys.executable, "-m", "cosim", "run", "survey", "--quiet", "--no-png",
                       "--out", str(Path(d) / f"run{r}"), *flags, *extra]
                u0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                t0 = time.perf_counter()
                res = subprocess.run(cmd, capture_output=True, text=True)
                dt = time.perf_counter() - t0
                u1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                if res.returncode != 0:
                    raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
                cpu = (u1.ru_utime - u0.ru_utime) + (u1.ru_stime - u0.ru_stime)
                out[label] = min(out[label], dt)
                rrd = Path(d) / f"run{r}" / "recording.rrd"
                if rrd.is_file():
                    out["rrd_bytes"] = rrd.stat().st_size
                out[label + "_cpu"] = min(out[label + "_cpu"], cpu)
    out["overhead"] = out["rrd"] / out["no_rrd"] - 1.0
    out["overhead_cpu"] = out["rrd_cpu"] / out["no_rrd_cpu"] - 1.0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=400.0, help="simulated seconds")
    ap.add_argument("--runner", action="store_true", help="also time `cosim run survey`")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], help="passed to cosim run --set")
    args = ap.parse_args()
    s = synthetic(args.duration)
    print(f"synthetic {s['duration_s']:g} s, {s['ticks']} ticks: sink {s['with_sink_s']:.3f} s, "
          f"baseline {s['baseline_s']:.4f} s -> {s['per_tick_ms']:.3f} ms/tick, "
          f"{s['per_sim_s_ms']:.2f} ms wall and {s['cpu_per_sim_s_ms']:.2f} ms CPU per "
          f"simulated s; rrd {s['rrd_bytes'] / 1e6:.2f} MB")
    floor = jsbsim_floor()
    if floor is not None:
        wall, cpu = floor
        print(f"jsbsim floor: 3 UAVs at 120 Hz alone {1e3 * wall:.1f} ms wall, {1e3 * cpu:.1f} ms "
              f"CPU per simulated s; sink / floor = {s['per_sim_s_ms'] / (1e3 * wall):.0%} wall, "
              f"{s['cpu_per_sim_s_ms'] / (1e3 * cpu):.0%} CPU (upper bound of the overhead on "
              f"a survey run)")
    if args.runner:
        extra = [x for kv in args.set for x in ("--set", kv)]
        r = runner(args.repeat, extra)
        print(f"cosim run survey {' '.join(extra)}: --no-rrd {r['no_rrd']:.2f} s, with rrd "
              f"{r['rrd']:.2f} s wall -> overhead {r['overhead']:+.1%}; CPU {r['no_rrd_cpu']:.2f} "
              f"s vs {r['rrd_cpu']:.2f} s -> {r['overhead_cpu']:+.1%} (best of {args.repeat}); "
              f"recording {r.get('rrd_bytes', 0) / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
