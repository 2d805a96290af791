"""The page's link states in headless Chromium, served by a bare StationServer fed made-up
frames (no simulation): live, behind real time, the "switch now" prompt, link lost, run
ended."""

from __future__ import annotations

import math

import pytest
from station_testkit import WAIT_MS, launch, missing

from cosim.sinks import ROLE_FOLLOWER, ROLE_LEADER, Snapshot, VehicleSample

pytestmark = pytest.mark.skipif(missing() is not None, reason=str(missing()))


def frame(t: float, behind_s: float, advice: dict | None = None) -> dict:
    from cosim.station.protocol import frame_message

    vs = tuple(VehicleSample(i, ROLE_LEADER if i == 1 else ROLE_FOLLOWER, 30.0 * i, 0.0, 100,
                             0, 0, 0, 20.0, 0, 0, 0, 0, math.pi / 2, 20, 20, math.nan,
                             math.nan, math.nan) for i in (1, 2))
    return frame_message(Snapshot(t, vs, 1, False, 1.0, 0.0, 0.0), advice, None, behind_s)


def test_live_behind_lost_and_ended():
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    from cosim.station.server import StationServer

    init = {"type": "init", "run": "t", "page": 1, "control": False, "ids": [1, 2],
            "duration": 10.0, "spacing": 60.0, "rate_hz": 20.0, "timeout_s": 1.5,
            "speed_max": 25.0, "path": [[0, 0], [100, 0]], "areas": []}
    server = StationServer("127.0.0.1", 0, "tok", on_connect=lambda page, ok: init,
                           on_message=lambda page, ok, text: None)
    server.start()
    try:
        with sync_playwright() as p:
            b = launch(p)
            page = b.new_page()
            page.goto(f"http://127.0.0.1:{server.port}/")
            link = "(s) => document.getElementById('link').textContent.startsWith(s)"

            clock = {"t": 0.0}

            def until(cond, arg=None, behind=0.0, advice=None):
                # keep the frames coming while waiting (the page counts silence as lost)
                for _ in range(WAIT_MS // 100):
                    clock["t"] += 0.05
                    server.publish(frame(clock["t"], behind, advice))
                    try:
                        page.wait_for_function(cond, arg=arg, timeout=100)
                        return
                    except PlaywrightTimeout:
                        pass
                raise AssertionError(f"the page never showed {cond} {arg}")

            until(link, "live")
            assert page.locator("#behind").is_hidden()
            until("document.getElementById('behind').textContent === '2.0 s behind real time'"
                  " && !document.getElementById('behind').hidden", behind=2.0)
            now = {"t": 0.0, "leader": 1, "best": 2, "switch_in": 0.0, "switch_now": True,
                   "merits": {"1": 0.0, "2": 50.0}}
            until("!document.getElementById('prompt').hidden && document.getElementById("
                  "'prompt').textContent.startsWith('Switch now: UAV 2 should lead')",
                  advice=now)
            until("document.getElementById('prompt').hidden",
                  advice={**now, "switch_now": False, "switch_in": 3.0})
            until(link, "live", behind=0.0)
            page.wait_for_function("document.getElementById('behind').hidden",
                                   timeout=WAIT_MS)
            # the frames stop: the link is shown lost
            page.wait_for_function(link, arg="link lost", timeout=WAIT_MS)
            server.stop({"type": "end", "status": "completed", "message": "flew 10 s"})
            page.wait_for_function(link, arg="run ended", timeout=WAIT_MS)
            b.close()
    finally:
        server.stop()
