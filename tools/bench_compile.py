"""Benchmark: what the first use of each compiled kernel family costs on an empty numba cache.

Each family runs in a fresh child process twice: first with ``NUMBA_CACHE_DIR`` pointed at a
new, empty folder (numba compiles everything the family reaches and writes its cache), then
again on that folder (numba loads the cache). The table gives both wall times and their
difference, the compile share. The families are what a first run meets, smallest first:

* ``guidance``: the fleet guidance tick (cosim.guidance.fleet) through :class:`Guidance`;
* ``advisor paper``: the paper's formation model (no saturation, no feed-forward), one
  solve and ten updates of an advisor for 3 UAVs;
* ``advisor jsbsim``: the model the advisor uses on the aircraft (saturated at 25.5 m/s,
  feed-forward 0.6);
* ``planar run``: ``cosim run survey --fdm planar`` for 5 s without the advisor (the runner's
  tick kernels and the planar truth);
* ``jsbsim run``: ``cosim run survey`` for 5 s without the advisor (the aircraft's state
  conversion, guidance and the tick);
* ``first run``: README's ``cosim run`` as a newcomer types it (400 s survey, advisor, tables,
  summary.png, Rerun recording), the number issue 20 asks to bring under 60 s.

Usage::

    python tools/bench_compile.py                 # every family
    python tools/bench_compile.py --only advisor  # the families whose name contains it

Wall times depend on the machine and its load; compare rows of one run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_PATH = "from cosim.mission import MissionPath\n" \
        "path = MissionPath.from_waypoints([(0, 0), (30000, 0)], speed=22.0)\n"

_ADVISOR = _PATH + """
import numpy as np
from cosim.advisor import Advisor, AdvisorConfig
from cosim.formation import FormationParams
adv = Advisor(FormationParams({params}), path, AdvisorConfig())
x = np.array([[0.0, 0.0], [-60.0, 30.0], [-60.0, -30.0]])
adv.solve(0.0, x, 2)
for i in range(10):
    adv.update(0.1 * (i + 1), x + [2.2 * (i + 1), 0.0], 2)
"""

_GUIDANCE = """
from cosim.aircraft import AircraftState
from cosim.guidance import Guidance, GuidanceConfig
g = Guidance(GuidanceConfig(model="aerosonde"))
s = AircraftState(**{{f: 0.0 for f in AircraftState._fields}})
g.command((22.0, 0.0), s, 100.0)
"""


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cosim", *args]


def families(out: Path) -> list[tuple[str, list[str]]]:
    """(name, command) of every family; run folders go below ``out``."""
    py = [sys.executable, "-c"]
    return [
        ("guidance", [*py, _GUIDANCE.format()]),
        ("advisor paper", [*py, _ADVISOR.format(params="")]),
        ("advisor jsbsim", [*py, _ADVISOR.format(params="speed_limit=25.5, feed_forward=0.6")]),
        ("planar run", _cli("run", "survey", "--fdm", "planar", "--set", "duration=5",
                            "--set", "advisor.enabled=false", "--no-png", "--no-rrd",
                            "--out", str(out / "planar"))),
        ("jsbsim run", _cli("run", "survey", "--set", "duration=5",
                            "--set", "advisor.enabled=false", "--no-png", "--no-rrd",
                            "--out", str(out / "jsbsim"))),
        ("first run", _cli("run", "--out", str(out / "first"))),
    ]


def _timed(cmd: list[str], cache: Path, log: Path) -> float:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    t0 = time.perf_counter()
    with open(log, "ab") as fh:
        proc = subprocess.run(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"exit {proc.returncode}: {' '.join(cmd[:6])} ... (log: {log})")
    return wall


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="families whose name contains this text")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="cosim-bench-compile-") as tmp:
        root = Path(tmp)
        rows = []
        for name, cmd in families(root):
            if args.only not in name:
                continue
            cache = root / ("cache-" + name.replace(" ", "-"))
            cache.mkdir()
            log = root / "log.txt"
            for run_dir in (root / "planar", root / "jsbsim", root / "first"):
                subprocess.run(["rm", "-rf", str(run_dir)], check=True)
            try:
                cold = _timed(cmd, cache, log)
                for run_dir in (root / "planar", root / "jsbsim", root / "first"):
                    subprocess.run(["rm", "-rf", str(run_dir)], check=True)
                warm = _timed(cmd, cache, log)
            except RuntimeError as exc:
                print(f"{name}: failed: {exc}\n{log.read_text()[-2000:]}", file=sys.stderr)
                return 1
            rows.append((name, cold, warm))
            print(f"{name:16s} empty cache {cold:7.1f} s   cached {warm:6.1f} s   "
                  f"compile {cold - warm:7.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
