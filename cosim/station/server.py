"""The pilot station's web server: aiohttp on a thread of its own with its own event loop.

It serves the page's files (``static/``) and one websocket per page. The simulation thread
never waits on it: :meth:`StationServer.publish` puts the newest frame into one slot and
wakes the loop (at most one wake-up pending), and each page is sent the newest frame when
its previous send has gone out, so a slow page skips frames instead of queueing them.
Lines for pages (errors, notices) wait in bounded queues. What pages send is handed, on
the server's thread, to the ``on_message`` callback (the station sink decodes it and puts
pilot commands into the runner's thread-safe pilot queue).
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import threading
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger("cosim.station")

STATIC_DIR = Path(__file__).with_name("static")
#: Lines waiting for one page beyond this many are dropped (oldest first).
PAGE_LINES_MAX = 64
#: Seconds to wait for the server to start or stop.
START_TIMEOUT_S = 10.0


class _Page:
    """One connected page: its websocket, rights and what waits to be sent to it."""

    def __init__(self, pid: int, ws: Any, authorized: bool):
        self.id = pid
        self.ws = ws
        self.authorized = authorized
        self.lines: deque[str] = deque(maxlen=PAGE_LINES_MAX)
        self.frame: str | None = None       # the newest frame not yet sent
        self.wake = asyncio.Event()


class StationServer:
    """HTTP + websocket server of the pilot station.

    Parameters
    ----------
    host, port : str, int
        Address to listen on (port 0: a free one, see :attr:`port`).
    token : str
        Pages whose websocket address carries ``?token=`` equal to this may command.
    on_connect : callable
        ``(page id, authorized) -> dict``: the first message to a new page.
    on_message : callable
        ``(page id, authorized, text) -> dict | None``: a page's message; a returned dict is
        sent back to that page alone.
    """

    def __init__(self, host: str, port: int, token: str,
                 on_connect: Callable[[int, bool], dict],
                 on_message: Callable[[int, bool, str], dict | None]):
        self.host, self.port = host, port
        self._token = token
        self._on_connect = on_connect
        self._on_message = on_message
        self._pages: dict[int, _Page] = {}
        self._next_id = 1
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: Any = None
        self._frame: dict | None = None     # newest frame from the simulation thread
        self._frame_new = False             # ... not yet handed to the pages
        self._wake_pending = threading.Event()
        self._broadcasts: deque[dict] = deque(maxlen=PAGE_LINES_MAX)
        self._stopped: asyncio.Event | None = None
        self.stats = {"pages": 0, "frames_sent": 0, "frames_skipped": 0}

    # ---- called from the simulation thread ------------------------------------------------

    def start(self) -> None:
        """Listen; returns when the server accepts connections. Raises OSError (e.g. the
        port is in use) or RuntimeError when it did not start."""
        ready = threading.Event()
        failure: list[BaseException] = []
        self._thread = threading.Thread(target=self._serve, args=(ready, failure),
                                        name="cosim-station", daemon=True)
        self._thread.start()
        if not ready.wait(START_TIMEOUT_S):
            raise RuntimeError(f"the station's server did not start in {START_TIMEOUT_S:g} s")
        if failure:
            self._thread.join(START_TIMEOUT_S)
            raise failure[0]

    def publish(self, frame: dict) -> None:
        """Make ``frame`` the newest; never blocks."""
        self._frame = frame
        self._frame_new = True
        self._wake()

    def broadcast(self, message: dict) -> None:
        """Send ``message`` (a notice) to every page; never blocks."""
        self._broadcasts.append(message)
        self._wake()

    def stop(self, last: dict | None = None) -> None:
        """Send ``last`` to every page, close them and the server; never raises."""
        loop, th = self._loop, self._thread
        if loop is None or th is None:
            return
        self._loop = None   # stopped once; pages get no more frames
        try:
            asyncio.run_coroutine_threadsafe(self._shutdown(last), loop).result(
                START_TIMEOUT_S)
        except Exception:
            log.exception("station: error while stopping the server")
        th.join(START_TIMEOUT_S)

    # ---- the server's thread --------------------------------------------------------------

    def _wake(self) -> None:
        loop = self._loop
        if loop is None or self._wake_pending.is_set():
            return
        self._wake_pending.set()
        try:
            loop.call_soon_threadsafe(self._distribute)
        except RuntimeError:   # the loop has closed
            pass

    def _serve(self, ready: threading.Event, failure: list) -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._open())
        except BaseException as exc:
            failure.append(exc)
            ready.set()
            loop.close()
            return
        self._loop = loop
        ready.set()
        try:
            loop.run_until_complete(self._stopped.wait())
        finally:
            loop.close()

    async def _open(self) -> None:
        from aiohttp import web

        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_static("/static/", STATIC_DIR, show_index=False)
        self._stopped = asyncio.Event()
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except BaseException:
            await self._runner.cleanup()
            raise
        self.port = self._runner.addresses[0][1]

    async def _index(self, request: Any) -> Any:
        from aiohttp import web

        return web.FileResponse(STATIC_DIR / "index.html",
                                headers={"Cache-Control": "no-store"})

    async def _websocket(self, request: Any) -> Any:
        from aiohttp import WSMsgType, web

        given = request.query.get("token", "")
        authorized = hmac.compare_digest(given.encode(), self._token.encode())
        ws = web.WebSocketResponse(heartbeat=5.0, max_msg_size=64 * 1024)
        await ws.prepare(request)
        page = _Page(self._next_id, ws, authorized)
        self._next_id += 1
        self._pages[page.id] = page
        self.stats["pages"] += 1
        page.lines.append(json.dumps(self._on_connect(page.id, authorized)))
        if self._frame is not None:
            page.frame = json.dumps(self._frame)
        page.wake.set()
        sender = asyncio.create_task(self._send_loop(page))
        try:
            async for msg in ws:
                if msg.type not in (WSMsgType.TEXT, WSMsgType.BINARY):
                    continue
                text = msg.data if msg.type == WSMsgType.TEXT else None   # binary: malformed
                try:
                    reply = self._on_message(page.id, authorized, text)
                except Exception:   # a handler bug must never end the run
                    log.exception("station: error handling a page's message")
                    reply = None
                if reply is not None:
                    page.lines.append(json.dumps(reply))
                    page.wake.set()
        finally:
            sender.cancel()
            self._pages.pop(page.id, None)
        return ws

    async def _send_loop(self, page: _Page) -> None:
        try:
            while not page.ws.closed:
                await page.wake.wait()
                page.wake.clear()
                while page.lines:
                    await page.ws.send_str(page.lines.popleft())
                frame, page.frame = page.frame, None
                if frame is not None:
                    await page.ws.send_str(frame)
                    self.stats["frames_sent"] += 1
        except (ConnectionError, RuntimeError):
            pass   # the page went away; its handler ends

    def _distribute(self) -> None:
        """On the loop: hand the newest frame and the notices to every page."""
        self._wake_pending.clear()
        frame, new = self._frame, self._frame_new
        self._frame_new = False
        text = json.dumps(frame) if frame is not None and new else None
        notes = []
        while self._broadcasts:
            notes.append(json.dumps(self._broadcasts.popleft()))
        for page in list(self._pages.values()):
            page.lines.extend(notes)
            if text is not None:
                if page.frame is not None:
                    self.stats["frames_skipped"] += 1
                page.frame = text
            page.wake.set()

    async def _shutdown(self, last: dict | None) -> None:
        if last is not None:
            self._broadcasts.append(last)
        self._distribute()
        for _ in range(20):   # up to 1 s for the last lines to go out
            if not any(p.lines for p in self._pages.values()):
                break
            await asyncio.sleep(0.05)
        for page in list(self._pages.values()):
            try:
                await asyncio.wait_for(page.ws.close(), 2.0)
            except Exception:
                pass
        if self._runner is not None:
            await self._runner.cleanup()
        self._stopped.set()
