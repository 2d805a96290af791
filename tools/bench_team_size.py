"""How the advisor's update grows with the team: the measurement behind
cosim.scenario.ADVISOR_MAX_VEHICLES.

Flies a short planar run (advisor inline, so its updates are timed alone; no pilot actions)
for each team size N: a line of N UAVs behind the leader on the survey path, k_c scaled as
0.06 / N (each follower sums over N - 1 neighbours). Prints the wall time of the run and the
median, p99 and worst advisor update. The cap is lifted for the measurement.

    python tools/bench_team_size.py 5 10 20 30 40 [--duration 2]
"""

from __future__ import annotations

import argparse
import time
import tomllib

import cosim.scenario as scenario_mod
from cosim.runner import build
from cosim.scenario import builtin_scenarios, parse_scenario


def team(n: int, duration: float, advisor: dict | None = None):
    """team-of-5's settings for ``n`` UAVs on the planar backend, no pilot; ``advisor``
    updates its advisor section (default: the advisor inline)."""
    data = tomllib.loads(builtin_scenarios()["team-of-5"].read_text(encoding="utf-8"))
    data.update(fdm="planar", duration=duration, pilot={})
    data["advisor"] = {**data.get("advisor", {}), **(advisor or {"threaded": False})}
    data["formation"]["k_c"] = 0.06 / n
    data["aircraft"] = [{"id": i + 1, "model": "aerosonde", "east_m": -30.0 * i,
                         "north_m": 15.0 * (i % 2), "altitude_m": 100.0 + 10.0 * i,
                         "heading_deg": 90.0} for i in range(n)]
    return parse_scenario(data, f"team of {n}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sizes", type=int, nargs="+", metavar="N")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated s per run")
    args = ap.parse_args()
    scenario_mod.ADVISOR_MAX_VEHICLES = max(args.sizes)   # measure beyond the cap
    print(f"{'N':>4} {'wall s':>8} {'median s':>9} {'p99 s':>8} {'worst s':>8}")
    for n in args.sizes:
        sim = build(team(n, args.duration), out_dir=None)
        t0 = time.perf_counter()
        res = sim.run()
        wall = time.perf_counter() - t0
        a = res.summary["advisor_compute_s"]
        print(f"{n:4d} {wall:8.1f} {a['median']:9.4f} {a['p99']:8.3f} {a['max']:8.3f}",
              flush=True)


if __name__ == "__main__":
    main()
