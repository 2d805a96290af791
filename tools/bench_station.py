"""The pilot station's two numbers: click-to-effect latency and the page's frame rate.

Flies real-time planar runs in this process with a :class:`cosim.station.StationSink`, and
drives Debian's headless Chromium (Playwright) on another thread:

* latency: the survey's three UAVs; the page clicks a follower every ``--every`` s. Per
  click: the time from the page's click event to the frame that shows the new leader
  (page clock), and from the command's arrival at the station to the runner applying it (this
  process's clock). Goal: one guidance period plus 50 ms.
* frame rate: a team of ``--uavs`` (default 20) on the survey path (the advisor off: this
  measures the page, not the advisor's cost for 20 vehicles); the frames received and drawn
  per second of wall time, the gaps between drawn frames and the time to draw one.

    python tools/bench_station.py [--clicks 20] [--uavs 20] [--seconds 20]
"""

from __future__ import annotations

import argparse
import itertools
import queue
import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "station"))

from bench_team_size import team  # noqa: E402
from station_testkit import launch  # noqa: E402

import cosim.scenario as scenario_mod  # noqa: E402
from cosim.runner import build  # noqa: E402
from cosim.scenario import load_scenario  # noqa: E402
from cosim.station import StationSink  # noqa: E402

VIEWPORT = {"width": 1200, "height": 720}
#: Page-side recorder: the time of each frame's arrival and its leader, and of each click
#: on the map (the event's own time stamp, so Playwright's dispatch is not counted).
RECORD_JS = """() => { window.__frames = []; window.__clicks = [];
    addEventListener('stationframe', (ev) => window.__frames.push(
        [performance.now(), ev.detail.leader, ev.detail.t]));
    document.getElementById('map').addEventListener('pointerdown',
        (ev) => window.__clicks.push(ev.timeStamp), {capture: true}); }"""


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(q * (len(xs) - 1)))]


def fly_with_page(sc, drive) -> tuple[StationSink, object]:
    """Fly ``sc`` in real time with a station; ``drive(page, sink)`` runs on another
    thread once the page shows the team. Returns the sink and what ``drive`` returned."""
    urls: queue.Queue[str] = queue.Queue()
    sink = StationSink("127.0.0.1", 0, announce=lambda line: urls.put(sink.url))
    got: dict = {}

    def browser() -> None:
        from playwright.sync_api import sync_playwright

        try:
            url = urls.get(timeout=900)
            with sync_playwright() as p:
                b = launch(p)
                page = b.new_page(viewport=VIEWPORT)
                page.goto(url)
                page.evaluate(RECORD_JS)
                page.wait_for_function("window.station.uavs().length > 0", timeout=60_000)
                got["result"] = drive(page, sink)
                b.close()
        except BaseException as exc:   # reported by the main thread
            got["error"] = exc

    th = threading.Thread(target=browser, daemon=True)
    th.start()
    sim = build(sc, out_dir=None, sinks=[sink], realtime=True)
    sim.run()
    th.join(60)
    if "error" in got:
        raise got["error"]
    return sink, got.get("result")


def bench_latency(clicks: int, every: float) -> None:
    sc = load_scenario("survey", ["fdm=planar", "pilot.actions=[]",
                                  f"duration={10 + clicks * every + 10}"])
    period_ms = 1000.0 / sc.rates.guidance_hz

    def drive(page, sink):
        out = []
        for i in range(clicks):
            time.sleep(every)
            target = (2, 3, 1)[i % 3]
            u = next(u for u in page.evaluate("window.station.uavs()") if u["id"] == target)
            page.mouse.click(u["pageX"], u["pageY"])
            t_click = page.evaluate("window.__clicks[window.__clicks.length - 1]")
            page.wait_for_function(f"window.__frames.some((f) => f[1] === {target} && "
                                   f"f[0] > {t_click})", timeout=30_000)
            t_seen = page.evaluate(f"window.__frames.find((f) => f[1] === {target} && "
                                   f"f[0] > {t_click})[0]")
            out.append(t_seen - t_click)
        return out

    sink, page_ms = fly_with_page(sc, drive)
    sim_ms = [(b - a) * 1000 for a, b in sink.latencies if b is not None]
    goal = period_ms + 50
    print(f"click to effect, {len(page_ms)} clicks (guidance period {period_ms:.0f} ms; goal "
          f"<= {goal:.0f} ms):")
    for name, xs in (("page click -> frame with the new leader", page_ms),
                     ("station arrival -> runner applies it", sim_ms)):
        print(f"  {name:40s} median {statistics.median(xs):6.1f} ms  p90 {pct(xs, 0.9):6.1f}"
              f"  max {max(xs):6.1f} ms")
    print(f"  within the goal: {sum(x <= goal for x in page_ms)}/{len(page_ms)} "
          f"(page, end to end)")


def bench_frames(n: int, seconds: float) -> None:
    scenario_mod.ADVISOR_MAX_VEHICLES = max(scenario_mod.ADVISOR_MAX_VEHICLES, n)
    sc = team(n, seconds + 15, advisor={"enabled": False})

    def drive(page, sink):
        time.sleep(2)
        s0 = page.evaluate("({...window.station.stats, now: performance.now(),"
                           " n: window.__frames.length})")
        time.sleep(seconds)
        s1 = page.evaluate("({...window.station.stats, now: performance.now(),"
                           " n: window.__frames.length})")
        arrivals = page.evaluate(f"window.__frames.slice({s0['n']}).map((f) => f[0])")
        return s0, s1, arrivals

    sink, (s0, s1, arrivals) = fly_with_page(sc, drive)
    wall = (s1["now"] - s0["now"]) / 1000
    gaps = [b - a for a, b in itertools.pairwise(arrivals)]
    print(f"page with {n} UAVs over {wall:.1f} s (display rate {sink.rate_hz:g} Hz):")
    print(f"  frames received {(s1['received'] - s0['received']) / wall:5.1f}/s, drawn "
          f"{(s1['drawn'] - s0['drawn']) / wall:5.1f}/s")
    print(f"  gap between frames: median {statistics.median(gaps):5.1f} ms, p99 "
          f"{pct(gaps, 0.99):5.1f} ms, max {max(gaps):5.1f} ms")
    print(f"  drawing a frame: {s1['drawMs']:.2f} ms (moving mean), max {s1['drawMaxMs']:.2f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clicks", type=int, default=20, help="clicks to time")
    ap.add_argument("--every", type=float, default=1.5, help="s between clicks")
    ap.add_argument("--uavs", type=int, default=20, help="team size of the frame-rate run")
    ap.add_argument("--seconds", type=float, default=20.0, help="s of frame-rate sampling")
    args = ap.parse_args()
    bench_latency(args.clicks, args.every)
    bench_frames(args.uavs, args.seconds)


if __name__ == "__main__":
    main()
