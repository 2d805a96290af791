"""Interop with real ground stations: MAVProxy (a subprocess scripted through stdin).

Runs a short realtime co-simulation (planar FDM, the ``fig4-leader-switch`` scenario, advisor on)
with a :class:`cosim.sinks.mavlink.MavlinkBridge` sending to a MAVProxy started as
``mavproxy.py --master=udpin:127.0.0.1:PORT``, and drives MAVProxy like a pilot would:

1. waits until MAVProxy prints ``Detected vehicle N:1`` for every UAV;
2. ``vehicle 2`` then ``mode AUTO``: UAV 2 must become the leader (a ``leader_change`` event
   from ``mavlink:255`` in the run's events.jsonl);
3. checks that an advisor suggestion arrived as STATUSTEXT (MAVProxy prints ``AP: <text>``);
4. with ``--signed``: the bridge requires signing; ``mode AUTO`` without the key must be
   DENIED, then ``signing key PASSPHRASE`` and the same command must be ACCEPTED.

With ``--mission`` it runs the survey scenario instead and checks what MAVProxy's wp and fence
modules download: ``wp list`` shows home and the scenario's waypoints, ``fence list`` the areas
of interest, and no "fence breach" is announced.

Usage: python tools/mavlink_interop.py [--signed | --mission] [--duration 20] [--keep DIR]
Exit code 0 when every check passed; the MAVProxy transcript is printed with ``-v``.
The tests in tests/mavlink/test_mavlink_mavproxy.py call :func:`mavproxy_session` and
:func:`mavproxy_mission_session`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

SUGGESTION_RE = re.compile(r"AP: (switch to UAV \d+ (in <?\d+ s|now)|keep UAV \d+ as leader"
                           r"|UAV \d+ would lead better)")
PASSPHRASE = "cosim-interop-key"  # MAVProxy splits arguments on spaces


def find_mavproxy() -> str | None:
    """Path of mavproxy.py next to this interpreter or on PATH (None if not installed)."""
    here = Path(sys.executable).parent / "mavproxy.py"
    if here.exists():
        return str(here)
    return shutil.which("mavproxy.py")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class SessionResult:
    """What a MAVProxy session showed."""

    ok: bool
    checks: dict[str, bool] = field(default_factory=dict)
    transcript: list[str] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    stats: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0

    def failed(self) -> list[str]:
        return [k for k, v in self.checks.items() if not v]


class _Mavproxy:
    def __init__(self, exe: str, port: int, workdir: Path,
                 modules: str = "mode,signing,param,cmdlong,rc"):
        self.lines: queue.Queue[str] = queue.Queue()
        self.transcript: list[str] = []
        self.p = subprocess.Popen(
            [sys.executable, exe, f"--master=udpin:127.0.0.1:{port}", "--source-system=255",
             f"--state-basedir={workdir}", f"--default-modules={modules}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=workdir, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line.rstrip("\n"))

    def send(self, cmd: str) -> None:
        self.transcript.append(f">>> {cmd}")
        assert self.p.stdin is not None
        self.p.stdin.write(cmd + "\n")
        self.p.stdin.flush()

    def expect(self, pattern: str, timeout: float) -> str | None:
        rx = re.compile(pattern)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=0.05)
            except queue.Empty:
                continue
            self.transcript.append(line)
            if rx.search(line):
                return line
        return None

    def drain(self) -> None:
        while True:
            try:
                self.transcript.append(self.lines.get_nowait())
            except queue.Empty:
                return

    def close(self) -> None:
        try:
            self.p.terminate()
            self.p.wait(timeout=5)
        except Exception:
            self.p.kill()
        self.drain()


@contextlib.contextmanager
def _session(out_dir: Path, scenario: str, overrides: list[str], duration: float,
             exe: str | None, key=None, modules: str | None = None):
    """A realtime planar run of ``scenario`` sending to a MAVProxy started on a free port:
    yields (scenario, bridge, mavproxy, start time, an event set at the bridge's first
    message); closes MAVProxy and waits for the run."""
    from cosim.runner import build
    from cosim.scenario import load_scenario
    from cosim.sinks.mavlink import MavlinkBridge

    exe = exe or find_mavproxy()
    if exe is None:
        raise FileNotFoundError("mavproxy.py not found (pip install MAVProxy)")
    out_dir = Path(out_dir)
    mpx_dir = out_dir / "mavproxy"
    mpx_dir.mkdir(parents=True, exist_ok=True)
    sc = load_scenario(scenario, ["fdm=planar", f"duration={duration:g}", "pilot.actions=[]",
                                  *overrides])
    port = _free_udp_port()
    bridge = MavlinkBridge([f"udpout:127.0.0.1:{port}"], signing_key=key)
    sim = build(sc, out_dir=out_dir / "run", sinks=[bridge], realtime=True, plot=False)
    first_tx = threading.Event()
    bridge.add_listener(lambda vid, msg, data: first_tx.set())
    extra = {} if modules is None else {"modules": modules}
    mpx = _Mavproxy(exe, port, mpx_dir, **extra)
    t0 = time.monotonic()
    th = threading.Thread(target=sim.run, daemon=True)
    th.start()
    try:
        yield sc, bridge, mpx, t0, first_tx
    finally:
        mpx.close()
        th.join(timeout=duration + 30)


def mavproxy_session(out_dir: Path, *, signed: bool = False, duration: float = 25.0,
                     exe: str | None = None) -> SessionResult:
    """Fly a realtime planar run watched and commanded by MAVProxy; see the module docstring."""
    from cosim.sinks.mavlink import load_signing_key

    key = load_signing_key(PASSPHRASE) if signed else None
    checks: dict[str, bool] = {}
    with _session(out_dir, "fig4-leader-switch", [], duration, exe, key=key) as (
            _sc, bridge, mpx, t0, first_tx):
        # The first run compiles the advisor's kernels (numba, cached afterwards).
        first_tx.wait(timeout=300)
        time.sleep(1.5)      # the advisor's first suggestion, then MAVProxy's heartbeat wait
        checks["detects all vehicles"] = all(
            mpx.expect(rf"Detected vehicle {i}:1", 15.0) is not None for i in (1, 2, 3))
        mpx.send("vehicle 2")
        mpx.expect(r"Set vehicle 2", 5.0)
        mpx.send("mode AUTO")
        if signed:
            checks["unsigned mode change refused"] = mpx.expect(
                r"COMMAND_ACK: DO_SET_MODE: DENIED", 10.0) is not None
            mpx.send(f"signing key {PASSPHRASE}")
            time.sleep(0.5)
            mpx.send("mode AUTO")
        checks["mode AUTO accepted"] = mpx.expect(
            r"COMMAND_ACK: DO_SET_MODE: ACCEPTED", 10.0) is not None
        checks["suggestion shown"] = (
            any(SUGGESTION_RE.search(x) for x in mpx.transcript)
            or mpx.expect(SUGGESTION_RE.pattern, 8.0) is not None)
    ev_path = Path(out_dir) / "run" / "events.jsonl"
    events = ([json.loads(x) for x in ev_path.read_text().splitlines() if x]
              if ev_path.exists() else [])
    checks["UAV 2 leads in the run's events"] = any(
        e["kind"] == "leader_change" and e.get("vehicle") == 2
        and e.get("data", {}).get("source") == "mavlink:255" for e in events)
    return SessionResult(ok=all(checks.values()), checks=checks, transcript=mpx.transcript,
                         events=events, stats=dict(bridge.stats),
                         wall_s=time.monotonic() - t0)


ITEM_RE = re.compile(r"^(\d+) (\d+) (-?\d+\.\d+) (-?\d+\.\d+) (-?\d+\.\d+) p1=(-?[\d.]+)")


def _listed(mpx: _Mavproxy, command: str, what: str, timeout: float = 10.0) -> list[tuple]:
    """Send ``wp list`` or ``fence list``; the items MAVProxy prints, as (command, frame, lat,
    lon, alt, p1) tuples (``show_and_save``: one line per item after "Requesting N ...")."""
    start = len(mpx.transcript)
    mpx.send(command)
    line = mpx.expect(rf"Requesting (\d+) {what}", timeout)
    if line is None:
        return []
    n = int(re.search(r"Requesting (\d+)", line).group(1))
    items: list[tuple] = []
    end = time.monotonic() + timeout
    while len(items) < n and time.monotonic() < end:
        if mpx.expect(ITEM_RE.pattern, end - time.monotonic()) is None:
            break
        items = [tuple(float(g) for g in m.groups()) for x in mpx.transcript[start:]
                 if (m := ITEM_RE.match(x))]
    return items


def mavproxy_mission_session(out_dir: Path, *, duration: float = 20.0,
                             exe: str | None = None) -> SessionResult:
    """A realtime planar run of the survey scenario watched by MAVProxy's wp and fence
    modules: ``wp list`` on vehicle 2 must list home and the scenario's waypoints at UAV 2's
    altitude layer, ``fence list`` the areas of interest, and MAVProxy must never say
    "fence breach"."""
    import numpy as np

    from cosim.mission import geodetic_to_enu
    from cosim.runner import build_mission

    checks: dict[str, bool] = {}
    with _session(out_dir, "survey", ["advisor.enabled=false"], duration, exe,
                  modules="mode,param,wp,fence") as (sc, bridge, mpx, t0, _first):
        origin = (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
        checks["detects all vehicles"] = all(
            mpx.expect(rf"Detected vehicle {i}:1", 30.0) is not None for i in (1, 2, 3))
        mpx.send("vehicle 2")
        mpx.expect(r"Set vehicle 2", 5.0)
        wps = _listed(mpx, "wp list", "waypoints")
        layer = next(a.altitude_m for a in sc.aircraft if a.id == 2)
        want = build_mission(sc).waypoints
        ok = len(wps) == 1 + len(want) and wps[0][:2] == (16.0, 0.0)
        if ok:
            got = geodetic_to_enu(np.array([w[2] for w in wps[1:]]),
                                  np.array([w[3] for w in wps[1:]]), origin)
            ok = (bool(np.allclose(got, want, rtol=0, atol=0.05))
                  and all(w[:2] == (16.0, 3.0) and w[4] == layer for w in wps[1:]))
        checks["wp list shows the waypoints"] = ok
        fence = _listed(mpx, "fence list", "fence items")
        verts = [v for ar in sc.areas_of_interest for v in ar.vertices]
        ok = len(fence) == len(verts) and all(f[0] == 5001.0 for f in fence)
        if ok:
            got = geodetic_to_enu(np.array([f[2] for f in fence]),
                                  np.array([f[3] for f in fence]), origin)
            ok = bool(np.allclose(got, verts, rtol=0, atol=0.05))
        checks["fence list shows the areas"] = ok
        time.sleep(1.5)      # SYS_STATUS at 1 Hz
        mpx.drain()
        checks["no fence breach"] = not any("fence breach" in x for x in mpx.transcript)
    return SessionResult(ok=all(checks.values()), checks=checks, transcript=mpx.transcript,
                         stats=dict(bridge.stats), wall_s=time.monotonic() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--signed", action="store_true", help="require MAVLink 2 signing")
    ap.add_argument("--mission", action="store_true",
                    help="instead: MAVProxy's wp list and fence list against the survey")
    ap.add_argument("--duration", type=float, default=25.0, help="simulated (= wall) seconds")
    ap.add_argument("--keep", type=Path, help="keep the run folder here")
    ap.add_argument("-v", "--verbose", action="store_true", help="print the MAVProxy transcript")
    a = ap.parse_args(argv)
    if find_mavproxy() is None:
        print("mavproxy.py not found: pip install MAVProxy", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        out = a.keep or Path(tmp)
        res = (mavproxy_mission_session(out, duration=a.duration) if a.mission
               else mavproxy_session(out, signed=a.signed, duration=a.duration))
    if a.verbose:
        print("\n".join(res.transcript))
    for k, v in res.checks.items():
        print(f"{'PASS' if v else 'FAIL'}  {k}")
    print(f"wall {res.wall_s:.1f} s; bridge counters {res.stats}")
    return 0 if res.ok else 1


if __name__ == "__main__":
    sys.exit(main())
