"""The pilot station in a real browser (Debian's headless Chromium, driven by Playwright):
one real-time planar flight of the survey, a pilot's page (with the token) and a watching
page (without), then the run's files and a replay.

The tests of the live part run in this file's order on the one flight; the checks of the
files end the flight first (as Ctrl-C does; `cosim replay` of an interrupted run flies it up
to where it stopped). Every wait is for a condition, with a generous safety net: nothing
depends on the machine's speed, and a busy machine only lets the simulation fall behind
real time.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import pytest
from station_testkit import (
    BLUE,
    GREEN,
    RED,
    ROLE_RGB,
    START_TIMEOUT_S,
    WAIT_MS,
    StationRun,
    cosim,
    launch,
    missing,
)

pytestmark = pytest.mark.skipif(missing() is not None, reason=str(missing()))

VIEWPORT = {"width": 1200, "height": 720}
#: A gamepad for the Gamepad API (headless Chromium has none): its axes are window.__pad.
FAKE_GAMEPAD_JS = """window.__pad = null;
navigator.getGamepads = () => window.__pad ? [{axes: window.__pad, buttons: []}] : [];"""


@dataclass
class Station:
    run: StationRun
    pilot: object
    watcher: object
    notes: dict = field(default_factory=dict)


def close_rgb(got, want, tol=12) -> bool:
    return all(abs(a - b) <= tol for a, b in zip(got, want))


def frame(page) -> dict:
    return page.evaluate("window.station.state().frame")


def uavs(page) -> dict[int, dict]:
    return {u["id"]: u for u in page.evaluate("window.station.uavs()")}


def messages(page) -> list[dict]:
    return page.evaluate("window.station.state().messages")


def wait_js(page, expr: str, arg=None) -> None:
    page.wait_for_function(expr, arg=arg, timeout=WAIT_MS)


def wait_message(page, text: str) -> dict:
    wait_js(page, "(t) => window.station.state().messages.some((m) => m.text.includes(t))",
            text)
    return next(m for m in messages(page) if text in m["text"])


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    from playwright.sync_api import sync_playwright

    out = tmp_path_factory.mktemp("station") / "run"
    # no scripted pilot: the pages are the pilot; long enough for any machine, ended by
    # the `finished` fixture
    run = StationRun("survey", out, "--fdm", "planar", "--duration", "600",
                     "--set", "pilot.actions=[]")
    try:
        with sync_playwright() as p:
            browser = launch(p)
            pages = []
            for url in (run.url, run.watch_url):
                page = browser.new_page(viewport=VIEWPORT)
                page.add_init_script(FAKE_GAMEPAD_JS)
                page.goto(url)
                wait_js(page, "window.station && window.station.state().frame && "
                              "window.station.uavs().length === 3")
                pages.append(page)
            # the flight is under way (a fresh copy first compiles the advisor's kernels, the
            # page meanwhile showing t = 0)
            pages[0].wait_for_function("window.station.state().frame.t > 1.0",
                                       timeout=START_TIMEOUT_S * 1000)
            yield Station(run, *pages)
            browser.close()
    finally:
        run.kill()


@pytest.fixture(scope="module")
def finished(station):
    """The flight ended (SIGINT, exit 130: the folder is complete); its folder."""
    code = station.run.interrupt()
    assert code == 130, "".join(station.run.lines)
    return station.run.out


# ---- live ---------------------------------------------------------------------------------

def test_every_uav_in_its_role_colour(station):
    for page in (station.pilot, station.watcher):
        f = frame(page)
        drawn = uavs(page)
        assert set(drawn) == {1, 2, 3}
        assert f["leader"] == 1 and not f["pf"]
        for vid, u in drawn.items():
            role = "leader" if vid == f["leader"] else "follower"
            assert u["role"] == role
            assert close_rgb(u["pixel"], ROLE_RGB[role]), (vid, u)
    assert close_rgb(uavs(station.pilot)[1]["pixel"], RED)
    assert close_rgb(uavs(station.pilot)[2]["pixel"], GREEN)


def click_uav(page, vid: int, until: str, attempts: int = 20) -> None:
    """Click UAV ``vid`` where the page draws it until ``until`` (a JS expression) holds. On a
    busy machine the UAV may move between reading its place and the click landing; such a
    click hits nothing and is tried again at the new place."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    for _ in range(attempts):
        u = uavs(page)[vid]
        page.mouse.click(u["pageX"], u["pageY"])
        try:
            page.wait_for_function(until, timeout=5_000)
            return
        except PlaywrightTimeout:
            continue
    wait_js(page, until)


def test_a_page_without_the_token_cannot_command(station):
    w = station.watcher
    assert w.evaluate("window.station.state().init.control") is False
    assert w.locator("#manual").is_disabled()
    click_uav(w, 3, "window.station.state().messages.some("
                    "(m) => m.text.includes('no control token'))")
    w.evaluate("window.station.send({type: 'take'})")
    w.evaluate("window.station.send({type: 'stick', x: 1, y: 0})")
    wait_js(w, "window.station.state().messages.filter("
               "(m) => m.text.includes('no control token')).length >= 3")
    assert frame(w)["leader"] == 1 and not frame(w)["pf"]


def test_click_on_uav_2_makes_it_the_leader(station):
    p = station.pilot
    click_uav(p, 2, "window.station.state().frame.leader === 2")
    wait_js(p, "window.station.uavs().find((u) => u.id === 2).role === 'leader'")
    assert close_rgb(uavs(p)[2]["pixel"], RED)
    assert close_rgb(uavs(p)[1]["pixel"], GREEN)
    station.notes["clicked_t"] = frame(p)["t"]


def test_bad_messages_are_refused_and_the_run_goes_on(station):
    p = station.pilot
    p.evaluate("window.station.send({type: 'select', vehicle: 99})")
    assert "no UAV 99" in wait_message(p, "no UAV 99")["text"]
    # malformed and unknown messages on a second socket of the pilot's page, with the token
    replies = p.evaluate("""() => new Promise((resolve) => {
        const ws = new WebSocket(`ws://${location.host}/ws${location.search}`);
        const got = [];
        ws.onopen = () => { ws.send('not json {'); ws.send('{"type": "fly-away"}');
                            ws.send('[1, 2]'); };
        ws.onmessage = (ev) => { const m = JSON.parse(ev.data);
            if (m.type === 'error') got.push(m.message);
            if (got.length === 3) { ws.close(); resolve(got); } };
    })""")
    assert replies == ["refused a malformed message", "refused an unknown message",
                       "refused a malformed message"]
    t0 = frame(p)["t"]
    wait_js(p, "(t0) => window.station.state().frame.t > t0 + 0.5", t0)
    assert station.run.proc.poll() is None


def test_joystick_drag_keys_and_gamepad_fly_the_pilot_flown_leader(station):
    p = station.pilot
    p.click("#manual")
    wait_js(p, "window.station.state().holds && window.station.state().frame.pf")
    wait_js(p, "window.station.uavs().find((u) => u.id === 2).role === 'pilot'")
    assert close_rgb(uavs(p)[2]["pixel"], BLUE)
    box = p.locator("#stick").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    heading = ("(want) => { const f = window.station.state().frame;"
               " const v = f.v.find((v) => v[0] === f.leader);"
               " return Math.abs(Math.atan2(Math.sin(v[3] - want), Math.cos(v[3] - want)))"
               " < 0.05; }")
    p.mouse.move(cx, cy)
    p.mouse.down()
    p.mouse.move(cx + 60, cy, steps=4)             # east
    wait_js(p, heading, math.pi / 2)
    t_east = frame(p)["t"]
    wait_js(p, "(t) => window.station.state().frame.t > t + 1.0", t_east)
    p.mouse.move(cx, cy - 60, steps=4)             # north
    wait_js(p, heading, 0.0)
    t_north = frame(p)["t"]
    wait_js(p, "(t) => window.station.state().frame.t > t + 1.0", t_north)
    p.mouse.up()                                   # released: back to centre
    centred = "window.station.stick()[0] === 0 && window.station.stick()[1] === 0"
    wait_js(p, centred)
    p.keyboard.down("ArrowDown")                   # the arrow keys: south
    wait_js(p, heading, math.pi)
    p.keyboard.up("ArrowDown")
    wait_js(p, centred)
    p.evaluate("window.__pad = [-1, 0]")           # a gamepad's stick: west
    wait_js(p, heading, -math.pi / 2)
    p.evaluate("window.__pad = null")
    wait_js(p, centred)
    station.notes["stick"] = (t_east, t_north)


def test_the_suggestion_is_marked(station):
    # while the pilot flies the leader, the advisor names the UAV to hand back to
    p = station.pilot
    assert frame(p)["pf"]
    # read in the same turn of the page's loop as the condition: one frame, as drawn
    shown = p.wait_for_function("""() => {
        const f = window.station.state().frame, a = f.advice;
        if (!a || a.best === null || a.t < f.t - 1.0) return null;
        const u = window.station.uavs().find((u) => u.id === a.best);
        if (!u || u.t !== f.t) return null;
        return {advice: a, text: document.getElementById('suggestion').textContent,
                ring: window.station.pixel(u.x + 15, u.y), leader: f.leader,
                prompt: !document.getElementById('prompt').hidden};
    }""", timeout=WAIT_MS).json_value()
    a = shown["advice"]
    assert f"UAV {a['best']} should lead" in shown["text"]
    assert ("switch now" in shown["text"]) == a["switch_now"]
    assert close_rgb(shown["ring"], (0, 0, 0), tol=40), shown
    assert shown["prompt"] == (a["switch_now"] and a["best"] != shown["leader"])
    station.notes["advice"] = a


def test_release_hands_the_leader_back(station):
    p = station.pilot
    p.click("#manual")
    wait_js(p, "!window.station.state().holds && !window.station.state().frame.pf")
    wait_js(p, "window.station.uavs().find((u) => u.id === 2).role === 'leader'")


# ---- the files ----------------------------------------------------------------------------

def _commands(out) -> list[dict]:
    lines = (out / "pilot_commands.jsonl").read_text().splitlines()
    return [json.loads(x) for x in lines if x.strip()]


def test_the_commands_went_through_the_pilot_queue(station, finished):
    cmds = [c for c in _commands(finished) if c["source"].startswith("station")]
    kinds = [c["command"] for c in cmds]
    # the pilot's page only: one click, one take, stick samples, one release; the watcher's
    # click on UAV 3, take and stick never reached the queue, nor did the bad messages
    assert [k for k in kinds if k != "ManualVelocity"] == ["SelectLeader", "TakeManual",
                                                           "Release"]
    assert cmds[0]["vehicle"] == 2
    assert not any(c.get("vehicle") in (3, 99) for c in cmds)
    events = [json.loads(x) for x in (finished / "events.jsonl").read_text().splitlines()
              if x.strip()]
    changes = [e for e in events if e["kind"] == "leader_change"]
    assert changes[0]["vehicle"] == 2 and changes[0]["data"]["source"] == "station"
    assert changes[0]["t"] <= station.notes["clicked_t"]


def test_the_commanded_heading_follows_the_stick(station, finished):
    import numpy as np
    import pyarrow.parquet as pq

    tab = pq.read_table(finished / "telemetry.parquet")
    tel = {k: tab.column(k).to_numpy()
           for k in ("t_s", "id", "leader", "pilot_flown", "heading_rad")}
    flown = (tel["id"] == tel["leader"]) & (tel["pilot_flown"] != 0)
    lead = {k: v[flown] for k, v in tel.items()}
    sticks = [c for c in _commands(finished) if c["command"] == "ManualVelocity"
              and c["source"] == "station"]
    st = np.array([[c["t"], c["east_mps"], c["north_mps"]] for c in sticks])
    checked = {"east-west": 0, "north-south": 0}
    for t, h in zip(lead["t_s"], lead["heading_rad"]):
        i = np.searchsorted(st[:, 0], t + 1e-9) - 1        # the sample in force at t
        j = np.searchsorted(st[:, 0], t - 0.15 + 1e-9) - 1  # ... and 0.15 s before
        if i < 0 or j < 0 or not np.array_equal(st[i, 1:], st[j, 1:]) or \
                math.hypot(*st[i, 1:]) < 1.0:
            continue   # centred, or the stick moved just now
        want = math.atan2(st[i, 1], st[i, 2])
        assert abs(math.remainder(h - want, 2 * math.pi)) < 1e-6, (t, h, want)
        checked["east-west" if abs(st[i, 1]) > abs(st[i, 2]) else "north-south"] += 1
    # the page saw each heading held for more than a second (10 rows at 10 Hz)
    assert checked["east-west"] >= 5 and checked["north-south"] >= 5, checked
    t_east, t_north = station.notes["stick"]
    assert lead["t_s"].min() <= t_east < t_north <= lead["t_s"].max()


def test_the_suggestion_marked_matches_advisor_parquet(station, finished):
    import pyarrow.parquet as pq

    adv = pq.read_table(finished / "advisor.parquet").to_pylist()
    a = station.notes["advice"]
    rows = [r for r in adv if abs(r["t_s"] - a["t"]) < 1e-9]
    assert len(rows) == 1
    row = rows[0]
    assert int(row["best"]) == a["best"]
    assert bool(row["switch_now"]) == a["switch_now"]
    assert abs(row["switch_in_s"] - a["switch_in"]) <= 0.005 + 1e-9
    for vid, m in a["merits"].items():
        assert abs(row[f"merit_{vid}"] - m) <= 0.05 + 1e-6 * abs(m)


def test_the_pages_show_the_end(station, finished):
    for page in (station.pilot, station.watcher):
        wait_js(page, "window.station.state().ended !== null")
        assert page.evaluate("window.station.state().ended.status") == "interrupted"
        wait_js(page, "document.getElementById('link').textContent === 'run ended'")


def test_replay_of_the_run_is_identical(finished):
    res = cosim("replay", str(finished), "--out", str(finished / "replay"), "--no-rrd",
                "--no-png", "--quiet")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "identical" in res.stdout
