"""Benchmark of the co-simulation runner against stepping the same JSBSim models alone.

Everything is measured in one process, in rounds (``--repeat``, default 3): each round
runs every case between two runs of the baseline, a case's ratio is its wall time over the
mean of those two, and the table gives the medians over the rounds, so the ratios compare
like with like on the same (possibly loaded) machine:

* ``fdm alone``: the scenario's UAVs (same models, air starts, FDM rate), constructed as the
  runner does and stepped for the same simulated duration with fixed setpoints; no guidance,
  no advisor, no outputs. This is the baseline. They are stepped as the runner steps them,
  vehicle by vehicle for one guidance period's FDM steps at a time, the quickest order; the
  row below it steps one step of each vehicle in turn instead.
* ``runner``: the full co-simulation (guidance, advisor at its rate, tables sink on; the PNG
  is drawn after the loop and not counted) with the advisor in a worker thread, in a child
  process (``advisor.threaded = "process"``; its start and stop are not in the wall time,
  the footer gives them), without either, without the advisor, then the planar backend.
* ``stub``: the runner with :class:`FixedCostAdvisor` in place of the advisor (a fixed
  compiled part that releases the GIL and a fixed Python part per update), threaded, threaded
  with the hand-over by Events only (no polls, cosim.workers._POLL_S), threaded without the
  runner's start hand-shake (cosim.workers._START_HANDSHAKE), and unthreaded: how much of an
  advisor's time the worker thread hides, whatever the advisor's own speed; the same in a
  process; then a faster stub (``--fast-stub-ms``, what a fast advisor would get) threaded,
  in a process and unthreaded.

Thread overlap needs a second free core: the table's header says how two compiled loops in
two threads fared against one (1.0 = two free cores, 2.0 = other jobs leave one).
A short warm-up run first loads the compiled kernels (numba cache), so numbers are steady
state. Usage::

    python tools/bench_runner.py                      # survey, 120 s of simulated time
    python tools/bench_runner.py --duration 400 --json bench.json
    python tools/bench_runner.py --rrd                # also with the Rerun recording on
    python tools/bench_runner.py --formation          # formation quality, not speed
    python tools/bench_runner.py --only 'in a process' --repeat 5   # the default only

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

from cosim.sinks import Sink


def fdm_alone(sc, duration: float, in_turn: bool = False) -> float:
    """Wall time of stepping the scenario's UAVs alone for ``duration`` s: as the runner
    steps them, vehicle by vehicle for the FDM steps of one guidance period at a time (the
    quickest order measured), or, ``in_turn``, one step of each vehicle in turn."""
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
    chunk = 1 if in_turn else round(sc.rates.fdm_hz / sc.rates.guidance_hz)
    t0 = time.perf_counter()
    if in_turn:
        for _ in range(n):
            for u in uavs:
                u.step()
    else:
        for _ in range(n // chunk):
            for u in uavs:
                step = u.step
                for _ in range(chunk):
                    step()
    return time.perf_counter() - t0


#: The baseline's row with one step of each vehicle in turn instead.
IN_TURN = "fdm alone, one step of each in turn"


def _free_cores_probe() -> float:
    """Wall time of two compiled (nogil) loops in two threads over one alone: 1.0 when two
    cores are free, 2.0 when other jobs leave one; no thread overlap beats this."""
    import threading

    from numba import njit

    @njit(nogil=True)
    def spin(n):
        x = 0.0
        for i in range(n):
            x = x * 0.999999 + i
        return x

    n = 20_000_000
    spin(10)
    t0 = time.perf_counter()
    spin(n)
    one = time.perf_counter() - t0
    threads = [threading.Thread(target=spin, args=(n,)) for _ in range(2)]
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return (time.perf_counter() - t0) / one


def runner(sc, out: Path | None, sinks=(), advisor=None) -> dict:
    from cosim.runner import build

    sim = build(sc, out_dir=out, plot=False, sinks=list(sinks))
    if advisor is not None:
        sim.advisor = advisor
    res = sim.run()
    if not res.success:
        raise SystemExit(f"benchmark run failed: {res.message}")
    return res.summary


class FixedCostAdvisor:
    """An advisor stand-in of fixed cost: ``segments`` times a pure-Python part (holds the
    GIL) and a compiled part (numba, nogil) per update, calibrated once to ``python_ms`` and
    ``compiled_ms`` in all. It shows how much of an advisor's time the runner's worker
    thread overlaps with the FDMs, independently of the advisor's own speed; its answer is
    always "stay".

    Parameters
    ----------
    compiled_ms, python_ms : float
        Wall time of the two parts of one update on an idle core, ms.
    segments : int
        GIL hand-overs per update: the parts alternate this many times.
    """

    def __init__(self, compiled_ms: float, python_ms: float, segments: int = 1):
        from numba import njit

        @njit(nogil=True)
        def spin(n):   # n multiply-adds that the optimiser cannot drop
            x = 0.0
            for i in range(n):
                x = x * 0.999999 + i
            return x

        self._spin = spin
        self.compiled_ms, self.python_ms, self.segments = compiled_ms, python_ms, segments
        spin(10)
        self._n_c = self._calibrate(lambda n: spin(n), compiled_ms / segments)
        self._n_py = self._calibrate(self._py, python_ms / segments)

    @staticmethod
    def _py(n):
        x = 0.0
        for i in range(n):
            x = x * 0.999999 + i
        return x

    @staticmethod
    def _calibrate(work, ms: float) -> int:
        if ms <= 0.0:
            return 0
        n = 1000
        while True:
            # the fastest of five: a busy machine would otherwise make the stub short
            dt = min(FixedCostAdvisor._time(work, n) for _ in range(5))
            if dt > 0.02:
                return max(1, round(n * ms * 1e-3 / dt))
            n *= 4

    @staticmethod
    def _time(work, n: int) -> float:
        t0 = time.perf_counter()
        work(n)
        return time.perf_counter() - t0

    def update(self, t, positions, leader, pilot_velocity=None, wind=None):
        from types import SimpleNamespace

        t0 = time.perf_counter()
        for _ in range(self.segments):
            self._py(self._n_py)
            self._spin(self._n_c)
        return SimpleNamespace(t=t, leader=leader, best=None, switch_now=False, merits={},
                               switch_in=None, compute_time=time.perf_counter() - t0)


class _Positions(Sink):
    """A sink keeping the planar positions (N, 2) at 10 Hz."""

    rate_hz = 10.0

    def __init__(self):
        self.t, self.x = [], []

    def on_tick(self, snap):
        self.t.append(snap.t)
        self.x.append([[v.east_m, v.north_m] for v in snap.vehicles])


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
    ap.add_argument("--repeat", type=int, default=3, help="rounds; the table gives medians")
    ap.add_argument("--stub-compiled-ms", type=float, default=0.5,
                    help="the stub advisor's compiled (nogil) part per update, ms")
    ap.add_argument("--stub-python-ms", type=float, default=0.05,
                    help="the stub advisor's Python part per update, ms")
    ap.add_argument("--stub-segments", type=int, default=1,
                    help="GIL hand-overs per stub update")
    ap.add_argument("--fast-stub-ms", type=float, default=0.3,
                    help="compiled part of the fast stub, ms (its Python part is a tenth)")
    ap.add_argument("--formation", action="store_true",
                    help="measure formation quality (spacing) instead of speed")
    ap.add_argument("--only", action="append", metavar="TEXT",
                    help="only the cases whose label contains TEXT (repeatable; the baseline "
                         "always), e.g. --only 'in a process' for paired runs of two commits")
    args = ap.parse_args(argv)
    if args.formation:
        formation_quality()
        return 0

    from cosim.scenario import load_scenario

    def scen(*extra: str):
        return load_scenario(args.scenario, [f"duration={args.duration}", *extra])

    sc = scen()

    import statistics

    import cosim.workers

    stub = FixedCostAdvisor(args.stub_compiled_ms, args.stub_python_ms, args.stub_segments)
    stub_label = f"stub {args.stub_compiled_ms:g}+{args.stub_python_ms:g} ms"
    fast = FixedCostAdvisor(args.fast_stub_ms, 0.1 * args.fast_stub_ms, args.stub_segments)
    fast_label = f"stub {args.fast_stub_ms:g}+{0.1 * args.fast_stub_ms:g} ms"

    def with_stub(advisor, handshake: bool = True, polls: bool = True):
        def run_case(sc_, out):
            saved = cosim.workers._START_HANDSHAKE, cosim.workers._POLL_S
            cosim.workers._START_HANDSHAKE = handshake
            if not polls:
                cosim.workers._POLL_S = dict.fromkeys(saved[1], 0.0)
            try:
                return runner(sc_, out, advisor=advisor)
            finally:
                cosim.workers._START_HANDSHAKE, cosim.workers._POLL_S = saved
        return run_case

    unthreaded = ("advisor.threaded=false",)
    process = ("advisor.threaded=process",)
    cases = [("runner, advisor threaded", (), runner),
             ("runner, advisor in a process", process, runner),
             ("runner, advisor unthreaded", unthreaded, runner),
             ("runner, no advisor", ("advisor.enabled=false",), runner),
             (f"{stub_label}, threaded", (), with_stub(stub)),
             (f"{stub_label}, thread, no polls", (), with_stub(stub, polls=False)),
             (f"{stub_label}, thread, no start wait", (), with_stub(stub, handshake=False)),
             (f"{stub_label}, process", process, with_stub(stub)),
             (f"{stub_label}, unthreaded", unthreaded, with_stub(stub)),
             (f"{fast_label}, threaded", (), with_stub(fast)),
             (f"{fast_label}, process", process, with_stub(fast)),
             (f"{fast_label}, unthreaded", unthreaded, with_stub(fast)),
             ("planar backend", ("fdm=planar",), runner),
             ("planar backend, no advisor", ("fdm=planar", "advisor.enabled=false"), runner)]
    if args.only:
        cases = [c for c in cases if any(o in c[0] for o in args.only)]
        if not cases:
            ap.error(f"--only {args.only}: no case's label contains it")
    if args.rrd:
        from cosim.sinks.rerun import RerunSink

        def with_rrd(sc_, out):
            return runner(sc_, out, sinks=[RerunSink(out.with_suffix(".rrd"))])
        cases.append(("runner + Rerun recording", (), with_rrd))
    print("warm-up (loads compiled kernels) ...", file=sys.stderr)
    runner(load_scenario(args.scenario, ["duration=3"]), None)
    runner(load_scenario(args.scenario, ["duration=3", "fdm=planar"]), None)
    samples: dict[str, list] = {"fdm alone": []}
    cores0 = _free_cores_probe()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for rep in range(args.repeat):
            # every case between two baseline runs: its ratio is over their mean. This host's
            # JSBSim steps run 1.0-2.5x their quickest for seconds at a time while a compiled
            # loop stays within 5 % (measured 2026-12-17), so one baseline per round compared
            # cases with a baseline from another phase
            before = fdm_alone(sc, args.duration)
            samples["fdm alone"].append({"wall_s": before, "ratio": 1.0})
            in_turn = fdm_alone(sc, args.duration, in_turn=True)
            after = fdm_alone(sc, args.duration)
            samples["fdm alone"].append({"wall_s": after, "ratio": 1.0})
            samples.setdefault(IN_TURN, []).append(
                {"wall_s": in_turn, "ratio": in_turn / (0.5 * (before + after))})
            before = after
            for i, (label, extra, run_case) in enumerate(cases):
                s = run_case(scen(*extra), tmp / f"{rep}-{i}")
                after = fdm_alone(sc, args.duration)
                samples["fdm alone"].append({"wall_s": after, "ratio": 1.0})
                samples.setdefault(label, []).append({
                    "wall_s": s["wall_time_s"], "breakdown_s": s["wall_breakdown_s"],
                    "ratio": s["wall_time_s"] / (0.5 * (before + after)),
                    "realtime_factor": s["realtime_factor"],
                    "advisor_compute_s": s["advisor_compute_s"]})
                before = after
    # medians over the rounds, field by field
    rows = {}
    starts, stops = [], []
    for label, runs in samples.items():
        r = {"wall_s": statistics.median(x["wall_s"] for x in runs),
             "ratio": statistics.median(x["ratio"] for x in runs), "rounds": runs}
        if "breakdown_s" in runs[0]:
            r["breakdown_s"] = {k: statistics.median(x["breakdown_s"][k] for x in runs)
                                for k in runs[0]["breakdown_s"]}
            if "advisor_start_s" in runs[0]["breakdown_s"]:
                starts.append(r["breakdown_s"]["advisor_start_s"])
                stops.append(r["breakdown_s"]["advisor_stop_s"])
            r["realtime_factor"] = statistics.median(x["realtime_factor"] for x in runs)
            ac = [x["advisor_compute_s"] for x in runs if x["advisor_compute_s"]["median"]]
            r["advisor_compute_s"] = ({k: statistics.median(a[k] for a in ac)
                                       for k in ("median", "p99")} if ac else {})
        rows[label] = r
    cores = (cores0, _free_cores_probe())
    print(f"\n{args.scenario}: {sc.n_vehicles} UAVs, {args.duration:g} s simulated, FDM "
          f"{sc.rates.fdm_hz:g} Hz, guidance {sc.rates.guidance_hz:g} Hz, advisor "
          f"{sc.rates.advisor_hz:g} Hz, outputs {sc.rates.output_hz:g} Hz")
    print(f"median of {args.repeat} rounds (each case between two baseline runs; x fdm: its wall "
          f"over their mean); two compiled loops in two threads took {cores[0]:.2f}x / "
          f"{cores[1]:.2f}x one, before / after (1.0: two free cores)")
    print(f"{'case':40s} {'wall s':>8s} {'x fdm':>7s} {'RTF':>7s}  fdm / guidance / advisor"
          f"(main thread) / outputs s   advisor update median / p99 ms")
    for label, r in rows.items():
        b = r.get("breakdown_s")
        br = (f"{b['fdm_s']:.2f} / {b['guidance_s']:.2f} / {b['advisor_main_thread_s']:.2f} / "
              f"{b['outputs_s']:.2f}") if b else ""
        ac = r.get("advisor_compute_s") or {}
        adv = (f"{1e3 * ac['median']:.2f} / {1e3 * ac['p99']:.2f}"
               if ac.get("median") is not None else "")
        rtf = r.get("realtime_factor")
        print(f"{label:40s} {r['wall_s']:8.2f} {r['ratio']:7.2f} "
              f"{(rtf if rtf else args.duration / r['wall_s']):7.1f}  {br:38s} {adv}")
    if starts:
        print(f"advisor process: start {min(starts):.2f}-{max(starts):.2f} s, stop "
              f"{min(stops):.2f}-{max(stops):.2f} s per run (medians of its rows; not in "
              f"their wall time)")
    if args.json:
        args.json.write_text(json.dumps({"scenario": args.scenario, "duration_s": args.duration,
                                         "free_cores_probe": cores, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
