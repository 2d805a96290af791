"""The README's picture of the pilot station: the paper's Fig. 5 flown from the page.

Runs ``cosim run fig5-manual-explore --realtime --station`` without its scripted pilot;
a headless Chromium page (Playwright) takes manual control at ``--take`` s, holds the stick
towards the north-west (the area of interest) and saves the page at ``--at`` s.

    python tools/screenshot_station.py docs/img/station.png [--fdm jsbsim] [--at 30]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "station"))

from station_testkit import StationRun, launch  # noqa: E402

WAIT_MS = 120_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("png", type=Path)
    ap.add_argument("--fdm", choices=("jsbsim", "planar"), default="jsbsim")
    ap.add_argument("--take", type=float, default=10.0, help="s: take manual control")
    ap.add_argument("--at", type=float, default=30.0, help="s: the picture")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        run = StationRun("fig5-manual-explore", Path(tmp) / "run", "--fdm", args.fdm,
                         "--set", "pilot.actions=[]", "--duration", str(args.at + 30))
        try:
            with sync_playwright() as p:
                b = launch(p)
                page = b.new_page(viewport={"width": 1280, "height": 760})
                page.goto(run.url)
                page.wait_for_function(f"window.station.state().frame && "
                                       f"window.station.state().frame.t >= {args.take}",
                                       timeout=WAIT_MS)
                page.click("#manual")
                page.wait_for_function("window.station.state().holds", timeout=WAIT_MS)
                box = page.locator("#stick").bounding_box()
                cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
                page.mouse.move(cx, cy)
                page.mouse.down()
                page.mouse.move(cx - 42, cy - 42, steps=4)   # north-west, |v| = 0.74 max
                page.wait_for_function(f"window.station.state().frame.t >= {args.at}",
                                       timeout=WAIT_MS)
                time.sleep(0.2)
                args.png.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.png))
                page.mouse.up()
                b.close()
        finally:
            run.interrupt()
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
