"""summary.png (cosim.report), read back through matplotlib's artists: one colour per vehicle,
labels that overlap nothing, legends off the data, suggestions as spans, the flight-state
panels of a JSBSim run."""

from __future__ import annotations

import itertools
import math

import matplotlib.colors as mcolors
import numpy as np
import pytest
from matplotlib.figure import Figure
from matplotlib.text import Annotation, Text
from runner_helpers import advisor_rows, cli, telemetry

from cosim.report import ROLE_COLOURS, VEHICLE_COLOURS, summary_figure, vehicle_colour
from cosim.report.flight_page import FLIGHT_PANELS, nearest_neighbour_m
from cosim.report.labels import place_labels, text_box
from cosim.runner import run
from cosim.scenario import load_scenario


@pytest.fixture(scope="module")
def planar_run(tmp_path_factory):
    """Fig. 5 on the planar model: the pilot flies the leader from 30 s to 70 s, the advisor
    suggests and says "switch now", an area of interest."""
    out = tmp_path_factory.mktemp("planar") / "fig5"
    res = run(load_scenario("fig5-manual-explore", ["fdm=planar", "duration=80"]), out_dir=out)
    assert res.success
    return out


@pytest.fixture(scope="module")
def jsbsim_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("jsbsim") / "survey"
    res = run(load_scenario("survey", ["duration=30"]), out_dir=out)
    assert res.success
    return out


@pytest.fixture(scope="module")
def planar_fig(planar_run):
    return summary_figure(planar_run)


@pytest.fixture(scope="module")
def jsbsim_fig(jsbsim_run):
    return summary_figure(jsbsim_run)


def _axes(fig: Figure, title_start: str):
    found = [ax for ax in fig.get_axes() if ax.get_title().startswith(title_start)]
    assert len(found) == 1, [ax.get_title() for ax in fig.get_axes()]
    return found[0]


def _hex(c) -> str:
    return mcolors.to_hex(c, keep_alpha=False)


def _runs(values) -> list[tuple[int, int]]:
    """(value, first row) of each run of equal consecutive values."""
    return [(v, i) for i, v in enumerate(values) if i == 0 or values[i - 1] != v]


def _drawn_texts(fig: Figure, monkeypatch) -> list:
    """Every non-empty text the figure draws (titles, ticks, legends, labels): recorded while
    it draws, so ticks out of view and hidden labels are not counted."""
    drawn = []
    draw = Text.draw

    def spy(self, renderer):
        if self.get_visible() and self.get_text().strip():
            drawn.append(self)
        return draw(self, renderer)

    monkeypatch.setattr(Text, "draw", spy)
    fig.canvas.draw()
    monkeypatch.undo()
    return drawn


@pytest.mark.parametrize("which", ["planar_fig", "jsbsim_fig"])
def test_each_vehicle_has_one_colour_of_its_own(which, request):
    fig = request.getfixturevalue(which)
    ax_map = _axes(fig, "fig5-manual-explore" if which == "planar_fig" else "survey")
    tracks = {int(ln.get_gid().split("-")[1]): _hex(ln.get_color())
              for ln in ax_map.get_lines() if (ln.get_gid() or "").startswith("track-")}
    assert sorted(tracks) == [1, 2, 3]
    assert len(set(tracks.values())) == 3                     # told apart
    assert not set(tracks.values()) & {_hex(c) for c in ROLE_COLOURS.values()}
    # the same colour on the merit lines and the timeline's row labels
    merits = {ln.get_label(): _hex(ln.get_color())
              for ln in _axes(fig, "merit as leader").get_lines()}
    tl = _axes(fig, "role of each UAV")
    rows = {t.get_text(): _hex(t.get_color()) for t in tl.get_yticklabels()}
    for vid, col in tracks.items():
        assert merits[f"UAV {vid}"] == col and rows[f"UAV {vid}"] == col
    # roles keep the paper's colours: the bands on the map, the bars of the timeline
    band_cols = {_hex(c) for coll in ax_map.collections if coll.get_gid() == "role-band"
                 for c in coll.get_colors()}
    assert band_cols <= {_hex(ROLE_COLOURS["leader"]), _hex(ROLE_COLOURS["pilot"])}
    bars = {_hex(p.get_facecolor()) for p in tl.patches if p.get_gid() == "role"}
    assert bars <= {_hex(c) for c in ROLE_COLOURS.values()}


def test_palette_is_distinct_away_from_the_roles_and_rerun_s():
    cols = [_hex(vehicle_colour(v)) for v in range(1, len(VEHICLE_COLOURS) + 1)]
    assert len(set(cols)) == len(cols)
    assert not set(cols) & {_hex(c) for c in ROLE_COLOURS.values()}
    from cosim.sinks.rerun import vehicle_color  # a vehicle has one colour in both

    assert cols == [_hex(np.array(vehicle_color(v)) / 255.0)
                    for v in range(1, len(VEHICLE_COLOURS) + 1)]


@pytest.mark.parametrize("which", ["planar_fig", "jsbsim_fig"])
def test_no_two_texts_overlap(which, request, monkeypatch):
    fig = request.getfixturevalue(which)
    texts = _drawn_texts(fig, monkeypatch)
    r = fig.canvas.get_renderer()
    assert len(texts) > 50
    boxes = [(t.get_text(), text_box(t, r)) for t in texts]
    clash = [(a, b) for (a, ba), (b, bb) in itertools.combinations(boxes, 2)
             if ba.width > 0 and bb.width > 0 and ba.overlaps(bb)]
    assert clash == []
    # every vehicle is labelled at its start and its end, inside the map
    ax_map = fig.get_axes()[0]
    frame = ax_map.get_window_extent(r)
    labels = sorted(t.get_text() for t in ax_map.texts if isinstance(t, Annotation))
    assert labels == ["1", "2", "3", "UAV 1", "UAV 2", "UAV 3"]
    for t in ax_map.texts:
        b = text_box(t, r)
        assert frame.x0 <= b.x0 and b.x1 <= frame.x1 and frame.y0 <= b.y0 and b.y1 <= frame.y1


def test_labels_crowded_on_one_point_do_not_overlap():
    fig = Figure(figsize=(4, 3), dpi=100)
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set(xlim=(0, 10), ylim=(0, 10))
    canvas.draw()
    r = canvas.get_renderer()
    items = [((5.0, 5.0), f"UAV {i}", dict(fontsize=9, bbox=dict(boxstyle="round,pad=0.15")))
             for i in range(1, 9)]
    placed = place_labels(ax, items, r)
    assert len(placed) == 8
    boxes = [text_box(a, r) for a in placed]
    assert not any(a.overlaps(b) for a, b in itertools.combinations(boxes, 2))
    # a plot too small for all of them leaves some out rather than overlap
    fig2 = Figure(figsize=(1.2, 0.8), dpi=100)
    canvas2 = FigureCanvasAgg(fig2)
    ax2 = fig2.add_axes((0, 0, 1, 1))
    ax2.set(xlim=(0, 10), ylim=(0, 10))
    canvas2.draw()
    r2 = canvas2.get_renderer()
    placed = place_labels(ax2, items, r2)
    assert 0 < len(placed) < 8
    boxes = [text_box(a, r2) for a in placed]
    assert not any(a.overlaps(b) for a, b in itertools.combinations(boxes, 2))


@pytest.mark.parametrize("which", ["planar_fig", "jsbsim_fig"])
def test_legends_lie_outside_every_data_area(which, request):
    fig = request.getfixturevalue(which)
    r = fig.canvas.get_renderer()
    legends = fig.findobj(match=lambda a: type(a).__name__ == "Legend")
    assert len(legends) >= 3
    frames = [ax.get_window_extent(r) for ax in fig.get_axes()]
    for lg in legends:
        box = lg.get_window_extent(r)
        assert not any(box.overlaps(f) for f in frames), [t.get_text() for t in lg.texts]


def test_suggestions_are_spans_one_per_run(planar_run, planar_fig):
    adv = advisor_rows(planar_run)
    best = adv["best"]
    now = [b if s else 0 for b, s in zip(best, adv["switch_now"])]
    tl = _axes(planar_fig, "role of each UAV")
    for gid, values in (("suggestion", best), ("switch-now", now)):
        want = [(v, adv["t_s"][i]) for v, i in _runs(values) if v > 0]
        spans = sorted((round(p.get_y() + p.get_height() / 2 - 0.3), p.get_x())
                       for p in tl.patches if p.get_gid() == gid)
        assert len(spans) == len(want) and len(want) >= 1, gid
        assert all(v == sv and math.isclose(t, st) for (v, t), (sv, st) in
                   zip(sorted(want), spans)), gid
    n_spans = sum(1 for p in tl.patches if p.get_gid() == "suggestion")
    assert n_spans < sum(1 for b in best if b > 0)        # spans, not one per 10 Hz row
    # the role bars: one per run of equal role of each vehicle
    tel = telemetry(planar_run)
    n_role_runs = sum(len(_runs([r for r, i in zip(tel["role"], tel["id"]) if i == vid]))
                      for vid in (1, 2, 3))
    assert sum(1 for p in tl.patches if p.get_gid() == "role") == n_role_runs


def test_flight_state_panels_only_for_jsbsim(planar_fig, jsbsim_fig, jsbsim_run):
    assert not [ax for ax in planar_fig.get_axes() if (ax.get_gid() or "").startswith("flight")]
    panels = {ax.get_gid(): ax for ax in jsbsim_fig.get_axes()
              if (ax.get_gid() or "").startswith("flight")}
    assert sorted(panels) == sorted(f"flight-{p}" for p in FLIGHT_PANELS)
    from cosim.aircraft import model_envelope
    from cosim.guidance import GuidanceConfig

    env, g = model_envelope("aerosonde"), GuidanceConfig(model="aerosonde")

    def flat_lines(ax):
        return {round(float(ln.get_ydata()[0]), 6) for ln in ax.get_lines()
                if len(set(np.ravel(ln.get_ydata()))) == 1 and len(ln.get_ydata()) == 2}

    assert {round(v, 6) for v in (g.v_min, g.v_max, env.v_stall_mps, env.v_ne_mps)} \
        <= flat_lines(panels["flight-airspeed"])
    bank = round(math.degrees(env.bank_limit_rad), 6)
    assert {bank, -bank} <= flat_lines(panels["flight-bank"])
    assert 60.0 in flat_lines(panels["flight-spacing"])        # the survey's k
    # each panel draws one series per vehicle in the vehicle's colour, the data of the table
    tel = telemetry(jsbsim_run)
    air = panels["flight-airspeed"]
    series = [ln for ln in air.get_lines() if len(ln.get_ydata()) > 2]
    assert [_hex(ln.get_color()) for ln in series] == [_hex(vehicle_colour(v)) for v in (1, 2, 3)]
    for vid, ln in zip((1, 2, 3), series):
        want = [a for a, i in zip(tel["airspeed_mps"], tel["id"]) if i == vid]
        np.testing.assert_allclose(ln.get_ydata(), want)


def test_nearest_neighbour_distance():
    east = np.array([[0.0, 3.0, 10.0]])
    north = np.array([[0.0, 4.0, 0.0]])
    np.testing.assert_allclose(nearest_neighbour_m(east, north), [[5.0, 5.0, math.hypot(7, 4)]])


def test_cosim_report_redraws_with_the_status(planar_run, capsys, tmp_path):
    out = tmp_path / "again.png"
    code, stdout, err = cli(capsys, "report", planar_run)
    assert code == 0, err
    assert stdout.strip() == str(planar_run / "summary.png")
    fig = summary_figure(planar_run)
    assert "run completed" in fig.get_suptitle()
    from cosim.report import summary_png

    assert summary_png(planar_run, out) == out and out.stat().st_size > 0


@pytest.mark.parametrize(("name", "text"), [
    ("events.jsonl", '{"t": 0.0}\nnot json\n'),
    ("summary.json", "[1, 2"),
    ("scenario.toml", "name = 'x'\nduration = -1\n"),
    ("advisor.parquet", "not parquet"),
])
def test_report_on_a_broken_file_is_one_line_exit_2(name, text, planar_run, capsys, tmp_path):
    import shutil

    broken = tmp_path / "run"
    shutil.copytree(planar_run, broken)
    (broken / name).write_text(text)
    code, _, err = cli(capsys, "report", broken)
    assert code == 2 and name in err and len(err.strip().splitlines()) == 1, err


def test_several_models_each_get_their_envelope_named(jsbsim_run):
    from dataclasses import replace

    from cosim.report.data import read_run
    from cosim.report.flight_page import draw_flight_page

    d = read_run(jsbsim_run)
    slow = replace(d.envelopes[1], model="slowbird", v_min_mps=15.0, v_max_mps=20.0)
    d = replace(d, envelopes={1: d.envelopes[1], 2: slow, 3: slow})
    fig = Figure(figsize=(10, 6), layout="constrained")
    draw_flight_page(fig, d)
    air = next(ax for ax in fig.get_axes() if ax.get_gid() == "flight-airspeed")
    flat = {float(ln.get_ydata()[0]) for ln in air.get_lines() if len(ln.get_ydata()) == 2}
    assert {15.0, 20.0, d.envelopes[1].v_min_mps, d.envelopes[1].v_max_mps} <= flat
    assert sorted(t.get_text() for t in air.texts) == ["aerosonde", "slowbird"]
    assert "aerosonde, slowbird" in fig.get_suptitle()
