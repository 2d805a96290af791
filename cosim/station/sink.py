"""The pilot station as a sink of the run: frames out to the pages, pilot commands in.

Commands take the one path every pilot source takes: a page's message is decoded
(:func:`cosim.station.protocol.decode`) on the server's thread and the pilot commands go
straight into the runner's thread-safe :class:`~cosim.pilot.PilotQueue`, which the runner
drains at the start of every guidance tick, stamps and records in pilot_commands.jsonl (so
``cosim replay`` flies them again). Putting them in from the server's thread, not at the
sink's next tick, keeps a click within one guidance period of taking effect.

One page at a time flies the leader (it "holds control"); its stick samples, recorded by
the runner at the simulation time they take effect, keep control alive. When none has come
for ``manual_timeout_s`` of simulation time (the page went away, its link is lost) the
leader is handed back (``Release(source="station-timeout")``), as the MAVLink bridge does
after MANUAL_CONTROL stops.
"""

from __future__ import annotations

import logging
import math
import secrets
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

from cosim.pilot import Release
from cosim.sinks import Event, RunInfo, Snapshot
from cosim.station.protocol import (
    DEFAULT_HOST,
    DEFAULT_PORT,
    SOURCE,
    SOURCE_TIMEOUT,
    PageView,
    advice_record,
    decode,
    frame_message,
    init_message,
    path_points,
)

log = logging.getLogger("cosim.station")

#: Kinds of refused messages (protocol.Decoded.drop), with their article for the page.
_ARTICLE = {"malformed": "a", "unknown": "an"}
#: Station commands whose latency is kept (:attr:`StationSink.latencies`).
LATENCIES_KEPT = 4096


def _announce(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


class StationSink:
    """Serve the pilot station from the running simulation.

    Parameters
    ----------
    host, port : str, int
        Listen address (loopback by default; port 0 picks a free port).
    rate_hz : float
        Display rate: frames per second of simulation time (divides the guidance rate).
    manual_timeout_s : float
        Simulation seconds without stick input from the page that holds control after
        which the leader is handed back to autonomous flight.
    speed_max_mps : float
        Speed of the pilot's v(t) at full stick deflection, m/s.
    token : str, optional
        The control token (default: a random one per run).
    announce : callable
        ``(line)``: how the station's address is told (default: a line on stderr).
    """

    rate_hz: float
    uses_predictions = False
    telemetry_log = False

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 rate_hz: float = 20.0, manual_timeout_s: float = 1.5,
                 speed_max_mps: float = 25.0, token: str | None = None,
                 announce: Callable[[str], None] = _announce):
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 100):
            raise ValueError(f"station rate {rate_hz!r} Hz: expected (0, 100]")
        if not (math.isfinite(manual_timeout_s) and 0.1 <= manual_timeout_s <= 60):
            raise ValueError(f"station manual timeout {manual_timeout_s!r} s: expected "
                             f"0.1..60")
        if not (math.isfinite(speed_max_mps) and 1 <= speed_max_mps <= 100):
            raise ValueError(f"station stick speed {speed_max_mps!r} m/s: expected 1..100")
        self.host, self.port = host, int(port)
        self.rate_hz = float(rate_hz)
        self.manual_timeout_s = float(manual_timeout_s)
        self.speed_max_mps = float(speed_max_mps)
        self.token = token or secrets.token_urlsafe(16)
        self._announce = announce
        self._lock = threading.Lock()   # the control state, shared with the server's thread
        self._holder: int | None = None          # the page that flies the leader
        self._hold_t = 0.0                        # when it took control (sim time), s
        self._stick_t = -math.inf                 # its last stick sample applied, s
        self._hold_seen = False                   # the runner has shown the leader flown
        self._snap: Snapshot | None = None
        self._advice: dict | None = None
        self._wall0: tuple[float, float] | None = None   # (perf_counter, t) of the 1st tick
        self._server = None
        self.stats: Counter[str] = Counter()
        #: perf_counter of each station command's arrival and of its taking effect (None
        #: until then), the latest LATENCIES_KEPT, for tools/bench_station.py.
        self.latencies: deque[list] = deque(maxlen=LATENCIES_KEPT)
        self._pending_latency: deque[list] = deque(maxlen=LATENCIES_KEPT)

    @property
    def url(self) -> str:
        """The station's address with the control token (valid once started)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/?token={self.token}"

    # ---- Sink protocol (simulation thread) ------------------------------------------------

    def start(self, run: RunInfo, pilot_queue: Any) -> None:
        from cosim.station.server import StationServer

        self._run = run
        self._queue = pilot_queue
        self._ids = tuple(run.vehicle_ids)
        self._path = path_points(run.path, run.duration_s)
        self._server = StationServer(self.host, self.port, self.token,
                                     on_connect=self._on_connect,
                                     on_message=self._on_message)
        self._server.start()
        self.port = self._server.port
        self._announce(f"cosim: pilot station at {self.url} (the token in this address "
                       f"gives control; without it a page only watches)")

    def on_tick(self, snapshot: Snapshot) -> None:
        now = time.perf_counter()
        if self._wall0 is None:
            self._wall0 = (now, snapshot.t)
        behind = (now - self._wall0[0]) - (snapshot.t - self._wall0[1])
        self._snap = snapshot
        timeout = None
        with self._lock:
            if self._holder is not None:
                t = snapshot.t
                if snapshot.pilot_flown:
                    self._hold_seen = True
                    if t - max(self._hold_t, self._stick_t) > self.manual_timeout_s:
                        timeout, self._holder = self._holder, None
                elif self._hold_seen or t - self._hold_t > 1.0:
                    self._holder = None   # ended elsewhere (a selection, a ground station)
            holder = self._holder
        if timeout is not None:
            self._put(Release(source=SOURCE_TIMEOUT))
            text = (f"no stick input for {self.manual_timeout_s:g} s: UAV {snapshot.leader} "
                    f"back to autonomous flight")
            log.warning("station: %s (t=%.2f s)", text, snapshot.t)
            self._server.broadcast({"type": "notice", "message": text})
        self._server.publish(frame_message(snapshot, self._advice, holder, behind))

    def on_advice(self, t: float, suggestion: Any) -> None:
        self._advice = advice_record(t, suggestion, self._ids)

    def on_event(self, event: Event) -> None:
        if self._server is None:
            return
        cmd = event.data.get("command") or {}
        if event.kind == "pilot" and event.data.get("applied") is False and \
                str(cmd.get("source", "")).startswith(SOURCE):
            self._server.broadcast({"type": "error", "message": event.message})
        elif event.kind in ("failure", "warning", "leader_change"):
            self._server.broadcast({"type": "notice", "message": event.message,
                                    "kind": event.kind})

    def on_command(self, t: float, tick: int, record: dict[str, Any]) -> None:
        if record.get("source") != SOURCE:
            return
        if record.get("command") == "ManualVelocity":
            with self._lock:
                self._stick_t = t
        with self._lock:
            if self._pending_latency:
                self._pending_latency.popleft()[1] = time.perf_counter()

    def close(self, summary: dict[str, Any]) -> None:
        if self._server is None:
            return
        server, self._server = self._server, None
        server.stop({"type": "end", "status": summary.get("status"),
                     "message": summary.get("message")})
        if any(self.stats.values()):
            log.info("station: %s; server %s", dict(self.stats), server.stats)

    # ---- the server's thread --------------------------------------------------------------

    def _view(self, page: int, authorized: bool) -> PageView:
        snap = self._snap
        return PageView(vehicle_ids=self._ids,
                        leader=snap.leader if snap is not None else self._ids[0],
                        pilot_flown=snap.pilot_flown if snap is not None else False,
                        authorized=authorized, holds_control=self._holder == page,
                        other_holds=self._holder not in (None, page),
                        speed_max_mps=self.speed_max_mps)

    def _on_connect(self, page: int, authorized: bool) -> dict:
        return init_message(self._run, page=page, authorized=authorized, rate_hz=self.rate_hz,
                            manual_timeout_s=self.manual_timeout_s,
                            speed_max_mps=self.speed_max_mps, path=self._path)

    def _on_message(self, page: int, authorized: bool, text: str | None) -> dict | None:
        arrived = time.perf_counter()
        with self._lock:
            d = decode(text, self._view(page, authorized))
            if d.take:
                snap = self._snap
                self._holder, self._hold_seen = page, False
                self._hold_t = snap.t if snap is not None else 0.0
            elif d.release:
                self._holder = None
            for _ in d.commands:
                self._pending_latency.append([arrived, None])
                self.latencies.append(self._pending_latency[-1])
        for cmd in d.commands:
            self._put(cmd)
        if d.drop:
            self.stats[d.drop] += 1
            n = self.stats[d.drop]
            if n & (n - 1) == 0:   # the 1st, 2nd, 4th, ...: a flood must not flood the log
                log.warning("station: refused a %s message from page %d (%d so far)",
                            d.drop, page, n)
            return {"type": "error", "message": f"refused {_ARTICLE[d.drop]} {d.drop} message"}
        if d.error:
            self.stats["refused"] += 1
            return {"type": "error", "message": d.error}
        return None

    def _put(self, cmd: Any) -> None:
        self.stats["commands"] += 1
        if not self._queue.put(cmd):
            self.stats["pilot_queue_full"] += 1
