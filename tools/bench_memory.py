"""Peak memory of a run against the flight's length: the tables are streamed to disk in row
groups as the run goes, so a long flight should need no more memory than a short one.

Each flight runs in a fresh child process (peak RSS is a process's high-water mark): the
scenario is loaded and built, the compiled kernels loaded by a 1 s warm-up flight, then the
flight is flown into a temporary run folder. The child reports its peak RSS before the
flight (imports, kernels, the built co-simulation) and after it; the difference is what the
flight itself needed. Wall time is shown to say how long each took, not as a result.

Defaults: ``survey`` on the planar backend, advisor off (an advisor update per 0.1 s makes a
4 h flight take an hour on 2 cores; ``--advisor`` turns it on), no summary.png (``--png``
draws it: cosim.report reads the whole telemetry back, which grows with the flight), no
Rerun recording. Usage::

    python tools/bench_memory.py                         # 10 min, 1 h and 4 h
    python tools/bench_memory.py --durations 600 3600 --advisor
    python tools/bench_memory.py --json memory.json
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time


def _peak_mib() -> float:
    # ru_maxrss is in KiB on Linux
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child(scenario: str, duration: float, advisor: bool, png: bool, fdm: str) -> dict:
    """Fly one flight in this process; returns what it measured."""
    from cosim.runner import build
    from cosim.scenario import load_scenario

    sets = [f"fdm={fdm}", f"advisor.enabled={'true' if advisor else 'false'}"]
    if advisor:
        sets.append("advisor.threaded=false")   # one process: its RSS is the run's
    with tempfile.TemporaryDirectory() as tmp:
        warm = load_scenario(scenario, [*sets, "duration=1"])
        build(warm, out_dir=f"{tmp}/warm", plot=False).run()
        sc = load_scenario(scenario, [*sets, f"duration={duration!r}"])
        sim = build(sc, out_dir=f"{tmp}/run", plot=png)
        before = _peak_mib()
        w0 = time.perf_counter()
        res = sim.run()
        wall = time.perf_counter() - w0
        after = _peak_mib()
        return {"scenario": scenario, "fdm": fdm, "duration_s": duration,
                "advisor": advisor, "png": png, "status": res.status,
                "peak_before_flight_mib": round(before, 1), "peak_mib": round(after, 1),
                "flight_mib": round(after - before, 1), "wall_s": round(wall, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="survey")
    ap.add_argument("--fdm", default="planar", choices=("planar", "jsbsim"))
    ap.add_argument("--durations", type=float, nargs="+", default=[600.0, 3600.0, 14400.0],
                    metavar="S", help="simulated durations, s (default 600 3600 14400)")
    ap.add_argument("--advisor", action="store_true", help="fly with the advisor (slow)")
    ap.add_argument("--png", action="store_true", help="also draw summary.png")
    ap.add_argument("--json", metavar="FILE", help="write the rows here")
    ap.add_argument("--child", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(child(args.scenario, args.child, args.advisor, args.png, args.fdm)))
        return 0
    rows = []
    print(f"{'flight':>10} {'status':>10} {'peak before':>12} {'peak':>9} {'flight':>9} "
          f"{'wall':>8}")
    for d in args.durations:
        cmd = [sys.executable, __file__, "--child", repr(d), "--scenario", args.scenario,
               "--fdm", args.fdm, *(["--advisor"] if args.advisor else []),
               *(["--png"] if args.png else [])]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(out.stderr, file=sys.stderr)
            return 1
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"{d / 3600:>8.2f} h {row['status']:>10} {row['peak_before_flight_mib']:>8.0f} MiB "
              f"{row['peak_mib']:>5.0f} MiB {row['flight_mib']:>5.0f} MiB {row['wall_s']:>6.0f} s",
              flush=True)
    print(f"# {args.scenario}, fdm {args.fdm}, advisor {'on' if args.advisor else 'off'}, "
          f"summary.png {'on' if args.png else 'off'}, no recording; peak RSS of a fresh "
          f"process; 'flight' = peak after the flight - peak before it")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
