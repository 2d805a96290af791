"""The sweep's report: its conclusion with the signed-rank test, and what its plots draw
(read back from the matplotlib artists, not from pixels)."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pyarrow as pa
import pytest
from matplotlib.collections import PathCollection
from matplotlib.ticker import MaxNLocator
from scipy import stats

from cosim.sweep import load_sweep, read_table
from cosim.sweep.report import (
    distributions_figure,
    failures_figure,
    headline,
    paired_figure,
    parameter_figure,
    write_report,
)

HERE = Path(__file__).resolve().parent
SMALL = HERE / "small.toml"


@pytest.fixture(scope="module")
def small(small_sweep):
    """small.toml flown (conftest): 8 real planar runs, 4 pairs (gentle, firm), 3 varied keys."""
    return small_sweep, read_table(small_sweep), load_sweep(SMALL)


def _pairs(table, metric: str) -> np.ndarray:
    """firm - gentle per (sample, cell), straight from the table's rows."""
    d = table.to_pydict()
    v = {(s, c, p): x for s, c, p, x in zip(d["sample"], d["cell"], d["pair"], d[metric])}
    keys = sorted({(s, c) for s, c, _ in v})
    return np.array([v[(s, c, "firm")] - v[(s, c, "gentle")] for s, c in keys])


def _fmt(x: float) -> str:
    """The report's numbers: 4 significant digits, whole from 10 000 on."""
    return f"{x:.4g}" if abs(x) < 1e4 else f"{x:.0f}"


def _points(ax) -> list[np.ndarray]:
    return [c.get_offsets() for c in ax.collections if isinstance(c, PathCollection)]


def test_the_report_concludes_with_the_signed_rank_test(small):
    out, table, _ = small
    text = (out / "report.md").read_text(encoding="utf-8")
    diff = _pairs(table, "cost_integral_m2s")
    p = stats.wilcoxon(diff).pvalue
    conclusion = text.split("## Conclusion\n\n", 1)[1].split("\n", 1)[0]
    saving = diff.mean()
    verb = "saves" if saving >= 0 else "costs"
    assert conclusion.startswith(f"**`gentle` {verb} {_fmt(abs(saving))} m² s")
    assert "mean of 4 paired differences" in conclusion
    assert f"Wilcoxon signed-rank p = {p:.3g}" in conclusion
    half = stats.t.ppf(0.975, 3) * diff.std(ddof=1) / 2.0
    assert f"95 % CI [{_fmt(saving - half)}, {_fmt(saving + half)}] m² s" in conclusion
    # four pairs cannot reach p < 0.05 with the exact test: the report says so
    assert "not significant at the 5 % level" in conclusion and "0.125" in conclusion
    # the conclusion comes before everything else
    assert text.index("## Conclusion") < text.index("| status | runs |")
    # the run count of the header is the sweep's
    assert "2 samples x 2 grid cells x 2 pair members = 8 runs; 8 in the table." in text


def test_relative_figures_only_for_measurements(small):
    out, table, _ = small
    text = (out / "report.md").read_text(encoding="utf-8")
    rows = {}
    for line in text.splitlines():
        m = re.match(r"\| `([^`]+)` \| firm \|", line)
        if m:
            rows[m.group(1)] = line
    assert rows["cost_integral_m2s"].rstrip().endswith("% |")
    for count in ("leader_changes", "suggestions"):
        assert pa.types.is_integer(table.schema.field(count).type)
        assert rows[count].rstrip().endswith("|  |"), rows[count]
    assert "(all 0)" in rows["leader_changes"]    # no change in any pair: no test to run


def test_the_paired_plot_shows_every_pair(small):
    _, table, sweep = small
    fig = paired_figure(table, sweep)
    try:
        titles = [ax.get_title() for ax in fig.axes]
        # leader changes and suggestions are 0 in every run of small.toml: not drawn
        assert [t.split("\n")[0] for t in titles] == ["cost_integral_m2s",
                                                       "spacing_error_mean_m"]
        for ax, metric in zip(fig.axes, ("cost_integral_m2s", "spacing_error_mean_m")):
            diff = _pairs(table, metric)
            (pts,) = _points(ax)
            assert sorted(pts[:, 1]) == pytest.approx(sorted(diff))
            assert len({round(x, 9) for x in pts[:, 0]}) == len(diff)   # none hides another
            medians = [ln for ln in ax.lines if ln.get_linewidth() == 2]
            assert medians and medians[0].get_ydata()[0] == pytest.approx(np.median(diff))
            assert [t.get_text() for t in ax.get_xticklabels()] == [
                f"firm - gentle\np = {stats.wilcoxon(diff).pvalue:.2g}"]
    finally:
        plt.close(fig)


def test_the_outcome_is_drawn_against_every_varied_parameter(small):
    _, table, sweep = small
    fig = parameter_figure(table, sweep, "cost_integral_m2s")
    try:
        keys = list(sweep.varied_keys)
        top = [ax for ax in fig.axes if ax.get_title() in keys]
        bottom = [ax for ax in fig.axes if ax.get_title().endswith(": other - gentle")]
        assert len(fig.axes) == 2 * len(keys)            # no empty axes
        assert [ax.get_xlabel() for ax in top] == keys == [ax.get_xlabel() for ax in bottom]
        d = table.to_pydict()
        for ax, key in zip(top, keys):
            pts = np.concatenate(_points(ax))
            assert len(pts) == 8
            want = np.array(sorted(zip(d[key], d["cost_integral_m2s"])))
            assert np.allclose(np.array(sorted(map(tuple, pts))), want, rtol=1e-12)
        for ax in bottom:
            (pts,) = _points(ax)
            assert sorted(pts[:, 1]) == pytest.approx(sorted(_pairs(table,
                                                                    "cost_integral_m2s")))
    finally:
        plt.close(fig)


def test_no_empty_plots_and_whole_axes_for_counts(small):
    out, table, sweep = small
    assert failures_figure(table) is None
    assert not (out / "plots" / "failures.png").exists()
    fig = distributions_figure(table, sweep, ["cost_integral_m2s", "leader_changes"])
    try:
        for ax in fig.axes:
            loc = ax.yaxis.get_major_locator()   # runs per bin: whole numbers
            assert isinstance(loc, MaxNLocator) and loc._integer
            assert any(p.get_height() > 0 for p in ax.patches)
    finally:
        plt.close(fig)


def _synthetic(n: int, cost_saving: np.ndarray, changes: np.ndarray, failed: int = 0):
    """A results table of ``n`` pairs (gentle, firm) of small.toml's shape."""
    rows = {"sample": [], "cell": [], "pair": [], "status": [], "failure_kind": [],
            "cost_integral_m2s": [], "leader_changes": [], "formation.k": [],
            "formation.k_c": [], "aircraft.1.east_m": []}
    rng = np.random.default_rng(3)
    for i in range(n):
        base = 1000.0 + 50.0 * i
        for pair, cost, ch in (("gentle", base, 1), ("firm", base + cost_saving[i],
                                                      1 + changes[i])):
            bad = i < failed and pair == "firm"
            rows["sample"].append(i)
            rows["cell"].append(0)
            rows["pair"].append(pair)
            rows["status"].append("failed" if bad else "ok")
            rows["failure_kind"].append("stall" if bad else None)
            rows["cost_integral_m2s"].append(cost)
            rows["leader_changes"].append(int(ch))
            rows["formation.k"].append(50.0)
            rows["formation.k_c"].append(float(rng.uniform(0.01, 0.05)))
            rows["aircraft.1.east_m"].append(-60.0)
    types = {"leader_changes": pa.int64(), "sample": pa.int64(), "cell": pa.int64()}
    return pa.table({k: pa.array(v, type=types.get(k)) for k, v in rows.items()})


def test_a_clear_saving_is_called_significant():
    sweep = load_sweep(SMALL)
    saving = np.linspace(80.0, 120.0, 12)        # firm costs more in all 12 pairs
    table = _synthetic(12, saving, np.arange(12) % 3)
    (sentence,) = headline(table, sweep, "cost_integral_m2s")
    p = stats.wilcoxon(saving).pvalue
    assert sentence.startswith(f"**`gentle` saves {_fmt(saving.mean())} m² s of "
                               f"`cost_integral_m2s` per run against `firm`**")
    assert f"`gentle` lower in 12 of 12 pairs; Wilcoxon signed-rank p = {p:.3g}" in sentence
    assert sentence.endswith("significant at the 5 % level.") and "not" not in sentence
    (worse,) = headline(table.set_column(
        table.column_names.index("cost_integral_m2s"), "cost_integral_m2s",
        pa.array([-x if i % 2 else x for i, x in
                  enumerate(table["cost_integral_m2s"].to_pylist())])), sweep,
        "cost_integral_m2s")
    assert worse.startswith("**`gentle` costs") and "more `cost_integral_m2s`" in worse
    # leader changes differ: drawn, on whole-number ticks
    fig = paired_figure(table, sweep)
    try:
        ax = next(a for a in fig.axes if a.get_title().startswith("leader_changes"))
        loc = ax.yaxis.get_major_locator()
        assert isinstance(loc, MaxNLocator) and loc._integer
        ticks = [t for t in ax.get_yticks() if ax.get_ylim()[0] <= t <= ax.get_ylim()[1]]
        assert ticks and all(float(t).is_integer() for t in ticks)
    finally:
        plt.close(fig)


def test_failures_are_drawn_when_there_are_some(tmp_path):
    sweep = load_sweep(SMALL)
    table = _synthetic(6, np.full(6, 10.0), np.zeros(6, dtype=int), failed=2)
    fig = failures_figure(table)
    try:
        (ax,) = fig.axes
        assert [p.get_height() for p in ax.patches] == [2]
        assert [t.get_text() for t in ax.get_xticklabels()] == ["stall"]
    finally:
        plt.close(fig)
    (tmp_path / "plots").mkdir()
    (tmp_path / "plots" / "failures.png").write_bytes(b"old")
    text = write_report(table, sweep, tmp_path).read_text(encoding="utf-8")
    assert "mean of 4 paired differences" in text      # the 2 failed pairs are left out
    assert (tmp_path / "plots" / "failures.png").stat().st_size > 1000
    ok = _synthetic(6, np.full(6, 10.0), np.zeros(6, dtype=int))
    write_report(ok, sweep, tmp_path)
    assert not (tmp_path / "plots" / "failures.png").exists()   # the stale one is gone


def test_the_conclusion_of_identical_pairs_and_of_an_unpaired_sweep():
    import dataclasses

    sweep = load_sweep(SMALL)
    same = _synthetic(5, np.zeros(5), np.zeros(5, dtype=int))
    assert headline(same, sweep, "cost_integral_m2s") == [
        "`gentle` and `firm` gave the same `cost_integral_m2s` in all 5 pairs."]
    unpaired = dataclasses.replace(sweep, pairs=())
    cost = np.array(same["cost_integral_m2s"].to_pylist())
    half = stats.t.ppf(0.975, len(cost) - 1) * cost.std(ddof=1) / np.sqrt(len(cost))
    (sentence,) = headline(same, unpaired, "cost_integral_m2s")
    assert sentence.startswith(f"Over the 10 runs that finished ok, `cost_integral_m2s` "
                               f"averaged {_fmt(cost.mean())} m² s (95 % CI "
                               f"[{_fmt(cost.mean() - half)}, {_fmt(cost.mean() + half)}] m² s)")
    assert paired_figure(same, unpaired) is None
