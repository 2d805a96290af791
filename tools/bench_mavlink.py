"""Cost of the MAVLink bridge: per tick, per received datagram, and under a UDP flood.

1. tick: ``on_tick`` of a socket-less bridge (default telemetry rates, 20 Hz ticks) for N
   vehicles, against building the same synthetic snapshot (the baseline in this run);
2. receive: ``feed_datagram`` + handling per datagram for an unsigned command, a signed one,
   a badly signed one and one refused by the rate limiter;
3. flood: 50,000 datagrams from another process to a ``udpin`` bridge while the simulation
   ticks as fast as it can; reports ticks done, the slowest tick and what the bridge counted.

Cases 1 and 2 report the best of three repetitions.

Usage: python tools/bench_mavlink.py [--vehicles 3 10] [--seconds 60]
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "mavlink"))
from mavlink_testkit import Gcs, make_run, make_snapshot  # noqa: E402

from cosim.pilot import PilotQueue  # noqa: E402
from cosim.sinks.mavlink import MODE_AUTO, MavlinkBridge  # noqa: E402

FLOOD = """
import socket, sys
port, data = int(sys.argv[1]), bytes.fromhex(sys.argv[2])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for _ in range(50_000):
    try:
        s.sendto(data, ("127.0.0.1", port))
    except OSError:
        pass
"""


def bench_tick(n: int, seconds: float) -> dict:
    run = make_run(n)
    b = MavlinkBridge(urls=[])
    b.start(run, PilotQueue())
    ticks = round(seconds * 20)
    snaps = []
    w0 = time.perf_counter()
    for k in range(ticks):
        snaps.append(make_snapshot(k / 20, n=n))
    base = time.perf_counter() - w0
    w0 = time.perf_counter()
    for s in snaps:
        b.on_tick(s)
    cost = time.perf_counter() - w0
    b.close({})
    return {"n": n, "ticks": ticks, "us_per_tick": 1e6 * cost / ticks,
            "ratio_to_snapshot_build": cost / base, "tx_per_sim_s": b.stats["tx"] / seconds}


def bench_receive(reps: int = 3000) -> dict:
    key = hashlib.sha256(b"bench").digest()
    out = {}
    cases = {
        "unsigned command (no key)": (None, lambda i: Gcs().set_mode(2 + i % 2, MODE_AUTO)),
        "signed command (key)": (key, lambda i: Gcs(key=key).set_mode(2 + i % 2, MODE_AUTO)),
        "bad signature (key)": (key, lambda i: Gcs(key=bytes(32)).set_mode(2, MODE_AUTO)),
    }
    for name, (k, make) in cases.items():
        b = MavlinkBridge(urls=[], signing_key=k, sender_rate_hz=1e9, sender_burst=1e9,
                          rx_queue_size=reps + 1, max_per_tick=reps + 1,
                          max_datagrams_per_tick=reps + 1)
        b.start(make_run(), PilotQueue(maxsize=reps + 1))
        frames = [make(i) for i in range(reps)]
        w0 = time.perf_counter()
        for f in frames:
            b.feed_datagram(f)
        b.on_tick(make_snapshot(0.0))
        out[name] = 1e6 * (time.perf_counter() - w0) / reps
        b.close({})
    b = MavlinkBridge(urls=[], sender_rate_hz=1.0, sender_burst=1.0)
    b.start(make_run(), PilotQueue())
    f = Gcs().set_mode(2, MODE_AUTO)
    w0 = time.perf_counter()
    for _ in range(reps):
        b.feed_datagram(f)
    out["rate-limited"] = 1e6 * (time.perf_counter() - w0) / reps
    b.close({})
    return out


def bench_flood() -> dict:
    b = MavlinkBridge(urls=["udpin:127.0.0.1:0"])
    b.start(make_run(), PilotQueue())
    port = b.endpoints[0].local_address[1]
    junk = Gcs(17).pack(__import__("pymavlink.dialects.v20.ardupilotmega",
                                   fromlist=["x"]).MAVLink_param_request_list_message(1, 1))
    p = subprocess.Popen([sys.executable, "-c", FLOOD, str(port), junk.hex()])
    t, durations = 0.0, []
    w_start = time.perf_counter()
    while p.poll() is None:
        w0 = time.perf_counter()
        b.on_tick(make_snapshot(t))
        durations.append(time.perf_counter() - w0)
        t += 0.05
    wall = time.perf_counter() - w_start
    b.close({})
    return {"flood_wall_s": wall, "ticks": len(durations),
            "median_tick_ms": 1e3 * statistics.median(durations),
            "max_tick_ms": 1e3 * max(durations), "stats": dict(b.stats)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, nargs="+", default=[3, 10])
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per case")
    a = ap.parse_args(argv)
    for n in a.vehicles:
        # best of 3: the machine is shared, the minimum is the least disturbed measurement
        r = min((bench_tick(n, a.seconds) for _ in range(3)), key=lambda r: r["us_per_tick"])
        print(f"tick, {n} vehicles: {r['us_per_tick']:.0f} us per 20 Hz tick "
              f"({r['ratio_to_snapshot_build']:.1f}x building the snapshot), "
              f"{r['tx_per_sim_s']:.0f} messages per simulated s")
    runs = [bench_receive() for _ in range(3)]
    for name, us in {k: min(r[k] for r in runs) for k in runs[0]}.items():
        print(f"receive, {name}: {us:.0f} us per datagram")
    f = bench_flood()
    print(f"flood of 50,000 datagrams: {f['ticks']} ticks in {f['flood_wall_s']:.2f} s, "
          f"median tick {f['median_tick_ms']:.2f} ms, slowest {f['max_tick_ms']:.2f} ms; "
          f"bridge counted {f['stats']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
