"""Digests of what every built-in scenario flies: the check that a change leaves flights alone.

Flies each built-in scenario on JSBSim and on the planar backend (no recording, no plot) and
hashes its telemetry.parquet, advisor.parquet (less the wall-clock column compute_time_s) and
events.jsonl (less the run's wall-clock figures), column by column, bit for bit. Where a digest
differs, the run's summary figures (cost integral, spacing error, leader changes, "switch now"
suggestions) are shown next to the saved ones, to tell a last-bit change from a real one.

    python tools/flight_digests.py --save before.json          # on the commit before a change
    python tools/flight_digests.py --check before.json         # after it: exit 1 if any differ

``--only TEXT`` flies only the cases whose name contains TEXT (repeatable); ``--duration S``
shortens every flight (a quicker, weaker check). Digests depend on the platform's floating
point libraries and on the jsbsim and numba versions: compare digests made on one machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

#: advisor.parquet columns that measure the wall clock, not the flight.
_ADVISOR_WALL = ("compute_time_s",)
#: events.jsonl data keys that measure the wall clock.
_EVENT_WALL = ("lag_s",)
#: summary.json figures shown next to a digest that differs.
_FIGURES = ("cost_integral_m2s", "spacing_error_mean_m", "leader_changes", "suggestions")


def _table_digest(path: Path, drop: tuple[str, ...] = ()) -> str:
    import numpy as np
    import pyarrow.parquet as pq

    if not path.exists():
        return "missing"
    table = pq.read_table(path)
    h = hashlib.sha256()
    for name in table.column_names:
        if name in drop:
            continue
        col = table.column(name).to_numpy(zero_copy_only=False)
        h.update(name.encode())
        if col.dtype.kind in "fiub":
            h.update(np.ascontiguousarray(col).tobytes())
        else:
            h.update(repr(col.tolist()).encode())
    h.update(str(table.num_rows).encode())
    return h.hexdigest()[:16]


def _events_digest(path: Path) -> str:
    if not path.exists():
        return "missing"
    h = hashlib.sha256()
    for line in path.read_text().splitlines():
        ev = json.loads(line)
        data = ev.get("data") or {}
        for k in _EVENT_WALL:
            data.pop(k, None)
        if ev.get("kind") == "run" and "end" in ev.get("message", ""):
            # the end message quotes no wall time, but keep only what the flight decides
            ev["message"] = ev["message"].split(";")[0]
        h.update(json.dumps(ev, sort_keys=True).encode())
    return h.hexdigest()[:16]


def cases() -> list[tuple[str, str]]:
    from cosim.scenario import builtin_scenarios

    return [(name, fdm) for name in sorted(builtin_scenarios()) for fdm in ("jsbsim", "planar")]


def fly(name: str, fdm: str, duration: float | None) -> dict[str, str] | None:
    """The digests of one flight; None when the scenario does not fly on ``fdm``."""
    from cosim.runner import build
    from cosim.scenario import ScenarioError, load_scenario

    overrides = [f"fdm={fdm}"] + ([f"duration={duration}"] if duration else [])
    try:
        sc = load_scenario(name, overrides)
    except ScenarioError:   # e.g. wind on the planar backend
        return None
    with tempfile.TemporaryDirectory(prefix="cosim-digest-") as tmp:
        out = Path(tmp)
        result = build(sc, out_dir=out, plot=False).run()
        s = result.summary
        return {
            "status": result.status,
            "telemetry": _table_digest(out / "telemetry.parquet"),
            "advisor": _table_digest(out / "advisor.parquet", _ADVISOR_WALL),
            "events": _events_digest(out / "events.jsonl"),
            # what a change of the digests amounts to (not compared)
            "figures": {k: s[k] for k in _FIGURES},
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", type=Path, metavar="FILE", help="write the digests to FILE")
    g.add_argument("--check", type=Path, metavar="FILE", help="compare with FILE's digests")
    ap.add_argument("--only", action="append", default=[], metavar="TEXT",
                    help="only cases whose name 'scenario/fdm' contains TEXT")
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="fly every case S seconds instead of its own duration")
    args = ap.parse_args(argv)
    ref = json.loads(args.check.read_text()) if args.check else None
    if ref is not None and ref.get("_duration") != args.duration:
        print(f"--duration {args.duration} differs from the saved "
              f"{ref.get('_duration')}", file=sys.stderr)
        return 2
    out: dict = {"_duration": args.duration}
    bad = 0
    for name, fdm in cases():
        key = f"{name}/{fdm}"
        if args.only and not any(s in key for s in args.only):
            continue
        d = fly(name, fdm, args.duration)
        if d is None:
            print(f"{key:32s} not a valid scenario: skipped", flush=True)
            continue
        out[key] = d
        if ref is None:
            print(f"{key:32s} {d['status']:10s} " + " ".join(
                f"{k}={v}" for k, v in d.items() if k != "status"), flush=True)
            continue
        want = ref.get(key)
        diff = [k for k in d if k != "figures" and (want is None or want.get(k) != d[k])]
        bad += bool(diff)
        print(f"{key:32s} {'identical' if not diff else 'DIFFERS: ' + ', '.join(diff)}",
              flush=True)
        if diff and want is not None and "figures" in want:
            print("    " + ", ".join(f"{k} {want['figures'][k]:.6g} -> {d['figures'][k]:.6g}"
                                     for k in _FIGURES), flush=True)
    if args.save:
        args.save.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
        print(f"saved {len(out) - 1} digests to {args.save}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
