"""UDP transports for the MAVLink bridge, created from pymavlink-style URLs.

* ``udpout:HOST:PORT`` — we send to HOST:PORT (ground stations listen on 14550) and read the
  replies that arrive on our own ephemeral port.
* ``udpin:HOST:PORT`` (alias ``udp:``) — we bind HOST:PORT and send to every peer heard from
  in the last :data:`PEER_TTL_S` seconds (at most :data:`MAX_PEERS`), for clients that
  connect to us.
* ``MODE:HOST:PORT+STEP`` — one port per vehicle: vehicle i (1..N) uses PORT + (i-1)*STEP
  (``PORT+`` alone means STEP 1; ``14550+10`` gives 14550, 14560, ... like ArduPilot SITL
  instances), for tools that expect one vehicle per link.

Nothing here parses MAVLink: each received datagram is handed whole to a callback on the
endpoint's own receive thread, so the simulation thread never blocks on the network.
Sockets and threads are created in :meth:`UdpEndpoint.open`, never at import or construction.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)

PEER_TTL_S = 30.0
MAX_PEERS = 16
MAX_DATAGRAM = 65535


@dataclass(frozen=True)
class LinkUrl:
    """A parsed transport URL."""

    mode: str      # "udpout" or "udpin"
    host: str
    port: int
    step: int = 0  # > 0: one port per vehicle, vehicle i on port + (i-1)*step

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}" + (f"+{self.step}" if self.step else "")

    def for_vehicle(self, index: int) -> LinkUrl:
        """The single-port URL of the ``index``-th vehicle (0-based) of a per-vehicle URL."""
        port = self.port + index * self.step
        if port > 65535:
            raise ValueError(f"MAVLink URL {self}: vehicle {index + 1} would need port {port}")
        return LinkUrl(self.mode, self.host, port)


def parse_url(url: str) -> LinkUrl:
    """Parse ``udpout:HOST:PORT`` / ``udpin:HOST:PORT`` / ``udp:HOST:PORT``.

    Raises
    ------
    ValueError
        Naming the URL and what is wrong with it.
    """
    if not isinstance(url, str):
        raise ValueError(f"MAVLink URL {url!r}: expected a string like 'udpout:127.0.0.1:14550'")
    parts = url.strip().split(":")
    if len(parts) != 3:
        raise ValueError(f"MAVLink URL {url!r}: expected MODE:HOST:PORT, "
                         "e.g. 'udpout:127.0.0.1:14550' or 'udpin:0.0.0.0:14550'")
    mode, host, port_s = parts
    mode = {"udp": "udpin"}.get(mode.lower(), mode.lower())
    step = 0
    if "+" in port_s:
        port_s, step_s = port_s.split("+", 1)
        try:
            step = int(step_s) if step_s else 1
        except ValueError:
            raise ValueError(f"MAVLink URL {url!r}: step {step_s!r} after '+' is not an "
                             "integer") from None
        if not 1 <= step <= 1000:
            raise ValueError(f"MAVLink URL {url!r}: step {step} must be in 1..1000")
    if mode not in ("udpout", "udpin"):
        raise ValueError(f"MAVLink URL {url!r}: mode {parts[0]!r} is not one of udpout, udpin, udp")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"MAVLink URL {url!r}: port {port_s!r} is not an integer") from None
    if not 0 <= port <= 65535 or ((mode == "udpout" or step) and port == 0):
        raise ValueError(f"MAVLink URL {url!r}: port {port} out of range")
    if not host:
        raise ValueError(f"MAVLink URL {url!r}: empty host")
    return LinkUrl(mode, host, port, step)


class UdpEndpoint:
    """One UDP socket with a receive thread.

    Parameters
    ----------
    url : str
        See the module docstring.
    on_datagram : callable
        ``on_datagram(data: bytes, sender: tuple[str, int])``, called on the receive thread;
        it must be quick and must not raise (exceptions are logged and swallowed).
    vehicle : int, optional
        Carry only this vehicle's messages (one port per vehicle); None: all vehicles.
    """

    def __init__(self, url: str | LinkUrl, on_datagram: Callable[[bytes, tuple], None],
                 vehicle: int | None = None):
        self.url = url if isinstance(url, LinkUrl) else parse_url(url)
        if self.url.step:
            raise ValueError(f"MAVLink URL {self.url}: a per-vehicle URL needs one endpoint "
                             "per vehicle (LinkUrl.for_vehicle)")
        self.vehicle = vehicle
        self._on_datagram = on_datagram
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._peers: OrderedDict[tuple, float] = OrderedDict()
        self._lock = threading.Lock()
        self._dest: tuple | None = None
        self.sent = 0
        self.send_errors = 0

    def open(self) -> None:
        """Create the socket and start the receive thread."""
        u = self.url
        try:
            infos = socket.getaddrinfo(u.host, u.port, socket.AF_INET, socket.SOCK_DGRAM)
        except OSError as exc:          # socket.gaierror: unknown host
            raise ValueError(f"MAVLink URL {u}: cannot resolve host {u.host!r}: "
                             f"{exc.strerror or exc}") from None
        if not infos:
            raise ValueError(f"MAVLink URL {u}: cannot resolve host {u.host!r}")
        addr = infos[0][4]
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if u.mode == "udpin":
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind(addr)
            else:
                # A loopback destination needs no other interface: do not expose the port.
                local = "127.0.0.1" if addr[0].startswith("127.") else ""
                sock.bind((local, 0))
                self._dest = addr
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise ValueError(f"MAVLink URL {u}: {exc.strerror or exc}") from None
        self._sock = sock
        self._thread = threading.Thread(target=self._rx_loop, name=f"mavlink-rx {u}",
                                        daemon=True)
        self._thread.start()

    @property
    def local_address(self) -> tuple | None:
        """The bound (host, port), e.g. to point a test client at an ephemeral port."""
        return self._sock.getsockname() if self._sock is not None else None

    def peers(self) -> list[tuple]:
        """Where :meth:`send` delivers now."""
        if self._dest is not None:
            return [self._dest]
        now = time.monotonic()
        with self._lock:
            for p in [p for p, seen in self._peers.items() if now - seen > PEER_TTL_S]:
                del self._peers[p]
            return list(self._peers)

    def send(self, data: bytes) -> None:
        """Send one datagram to every destination; never blocks, never raises."""
        sock = self._sock
        if sock is None:
            return
        for p in self.peers():
            try:
                sock.sendto(data, p)
                self.sent += 1
            except OSError:
                # Full buffers or nobody listening (ICMP unreachable) must not stop the run.
                self.send_errors += 1

    def _rx_loop(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([sock], [], [], 0.1)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            for _ in range(256):      # drain what is waiting, then re-check the stop flag
                try:
                    data, sender = sock.recvfrom(MAX_DATAGRAM)
                except BlockingIOError:
                    break
                except OSError:
                    break
                if self.url.mode == "udpin":
                    with self._lock:
                        self._peers[sender] = time.monotonic()
                        self._peers.move_to_end(sender)
                        while len(self._peers) > MAX_PEERS:
                            self._peers.popitem(last=False)
                try:
                    self._on_datagram(data, sender)
                except Exception:  # a bug in one datagram's handling must not kill the link
                    log.exception("MAVLink: error handling a datagram from %s", sender)

    def close(self) -> None:
        """Stop the thread and close the socket (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
