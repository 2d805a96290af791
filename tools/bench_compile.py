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

Each row gives the wall time and the CPU time (user + sys of the child and of the processes
it waited for, the advisor's child included): the machine may be shared, and the CPU time is
the steadier figure. ``--functions N`` adds, for the empty-cache run, the N functions numba
spent most time compiling (numba's ``numba:compile`` events: seconds exclusive of the
functions compiled inside it, and the part of them spent in LLVM, ``numba:llvm_lock``).

Usage::

    python tools/bench_compile.py                 # every family
    python tools/bench_compile.py --only advisor  # the families whose name contains it
    python tools/bench_compile.py --only "first run" --functions 15

Wall times depend on the machine and its load; compare rows of one run, and say the load.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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


#: Run in the child before the family's command when --functions asks: numba's compile events
#: recorded per function, written as JSON to $COSIM_BENCH_COMPILE_EVENTS at exit.
_RECORDER = """
import atexit, json, os, runpy, sys, time
from numba.core import event as _ev
_stack, _rows = [], {}
class _Compile(_ev.Listener):
    def on_start(self, e):
        f = e.data["dispatcher"].py_func
        _stack.append([f.__module__ + ":" + f.__qualname__, time.perf_counter(), 0.0, 0.0])
    def on_end(self, e):
        name, t0, inner, llvm = _stack.pop()
        took = time.perf_counter() - t0
        row = _rows.setdefault(name, [0, 0.0, 0.0])
        row[0] += 1; row[1] += took - inner; row[2] += llvm
        if _stack:
            _stack[-1][2] += took
class _Llvm(_ev.Listener):
    def on_start(self, e):
        self.t0 = time.perf_counter()
    def on_end(self, e):
        if _stack:
            _stack[-1][3] += time.perf_counter() - self.t0
_ev.register("numba:compile", _Compile())
_ev.register("numba:llvm_lock", _Llvm())
def _dump():
    with open(os.environ["COSIM_BENCH_COMPILE_EVENTS"], "w") as fh:
        json.dump(_rows, fh)
atexit.register(_dump)
"""


def _recorded(cmd: list[str]) -> list[str]:
    """``cmd`` (python -c CODE or python -m MODULE ARGS) with _RECORDER run first."""
    if cmd[1] == "-c":
        return [cmd[0], "-c", _RECORDER + cmd[2], *cmd[3:]]
    assert cmd[1] == "-m", cmd
    run = (f"sys.argv = {[cmd[2], *cmd[3:]]!r}\n"
           f"runpy.run_module({cmd[2]!r}, run_name='__main__', alter_sys=True)\n")
    return [cmd[0], "-c", _RECORDER + run]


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


def _timed(cmd: list[str], cache: Path, log: Path, events: Path | None = None
           ) -> tuple[float, float]:
    """(wall s, CPU s) of ``cmd`` with numba's cache in ``cache``."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    if events is not None:
        env["COSIM_BENCH_COMPILE_EVENTS"] = str(events)
        cmd = _recorded(cmd)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with open(log, "ab") as fh:
        proc = subprocess.run(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"exit {proc.returncode}: {' '.join(cmd[:6])} ... (log: {log})")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _print_functions(events: Path, top: int) -> None:
    rows = json.loads(events.read_text())
    total = sum(r[1] for r in rows.values())
    print(f"    {len(rows)} functions compiled, {total:.1f} s in numba's compile events; "
          f"the {min(top, len(rows))} longest (s, exclusive; of it LLVM):")
    for name, (n, took, llvm) in sorted(rows.items(), key=lambda kv: -kv[1][1])[:top]:
        times = f" x{n}" if n > 1 else ""
        print(f"    {took:7.2f} {llvm:6.2f}  {name}{times}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="families whose name contains this text")
    ap.add_argument("--functions", type=int, default=0, metavar="N",
                    help="also list the N functions that took longest to compile")
    args = ap.parse_args(argv)
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores",
          flush=True)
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
            events = root / "events.json" if args.functions > 0 else None
            try:
                cold, cold_cpu = _timed(cmd, cache, log, events)
                for run_dir in (root / "planar", root / "jsbsim", root / "first"):
                    subprocess.run(["rm", "-rf", str(run_dir)], check=True)
                warm, warm_cpu = _timed(cmd, cache, log)
            except RuntimeError as exc:
                print(f"{name}: failed: {exc}\n{log.read_text()[-2000:]}", file=sys.stderr)
                return 1
            rows.append((name, cold, warm))
            print(f"{name:16s} empty cache {cold:7.1f} s (CPU {cold_cpu:6.1f} s)   cached "
                  f"{warm:6.1f} s (CPU {warm_cpu:5.1f} s)   compile {cold - warm:7.1f} s "
                  f"(CPU {cold_cpu - warm_cpu:6.1f} s)", flush=True)
            if events is not None:
                _print_functions(events, args.functions)
    print(f"load average after: {os.getloadavg()[0]:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
