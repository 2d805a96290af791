"""The report of a sweep: report.md (its conclusion first, then statistics, paired differences
with confidence intervals and signed-rank tests, the outcome against each varied parameter,
failures) and its plots.

The plots are built by functions that return the matplotlib figure (:func:`paired_figure`,
:func:`parameter_figure`, :func:`distributions_figure`, :func:`failures_figure`; None when
there is nothing to draw), so tests read back what they draw.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cosim.sweep.journal import EXEC_COLUMNS, WALL_CLOCK_SUMMARY_KEYS

if TYPE_CHECKING:
    from cosim.sweep.spec import Sweep

__all__ = ["REPORT_METRICS", "distributions_figure", "failures_figure", "headline",
           "paired_differences", "paired_figure", "parameter_figure", "write_report"]

_STATUS = ("ok", "failed", "error", "lost")  # a row's statuses, in the report's order

# The summary figures report.md discusses (those present in the table), in this order.
REPORT_METRICS = ("cost_integral_m2s", "cost_max_m2", "spacing_error_mean_m",
                  "spacing_error_max_m", "suggestions", "suggestions_accepted",
                  "acceptance_delay_s.mean", "leader_changes", "duration_flown_s",
                  "realtime_factor")

#: Units of a summary figure by the suffix of its name (the first that matches).
_UNITS = (("_m2s", "m² s"), ("_m2", "m²"), ("_mps", "m/s"), ("_m", "m"), ("_s", "s"),
          (".mean", "s"))

#: The paired differences' plot shows these figures (those in the table), in this order.
_PAIRED_PLOT = ("cost_integral_m2s", "spacing_error_mean_m", "leader_changes", "suggestions")

#: The test and interval level of the report.
_ALPHA = 0.05


def _metric_columns(table) -> list[str]:
    import pyarrow as pa

    skip = {"index", "sample", "cell", "seed", *EXEC_COLUMNS}
    out = []
    for name in table.column_names:
        typ = table.schema.field(name).type
        if name in skip or not (pa.types.is_floating(typ) or pa.types.is_integer(typ)):
            continue
        out.append(name)
    return out


def _is_count(table, metric: str) -> bool:
    """A count (leader changes, suggestions): an integer column. A relative difference of a
    count means nothing (a mean of 0.1 changes makes -5941.7 %), and its axes are whole."""
    import pyarrow as pa

    return pa.types.is_integer(table.schema.field(metric).type)


def _unit(metric: str) -> str:
    for suffix, unit in _UNITS:
        if metric.endswith(suffix):
            return unit
    return ""


def _pick(cols: list[str], *words: str) -> str | None:
    for c in cols:
        if all(w in c for w in words):
            return c
    return None


def _ci(diff) -> tuple[float, float, float]:
    import numpy as np
    from scipy import stats

    n = len(diff)
    mean = float(np.mean(diff))
    if n < 2:
        return mean, math.nan, math.nan
    half = float(stats.t.ppf(1 - _ALPHA / 2, n - 1) * np.std(diff, ddof=1) / math.sqrt(n))
    return mean, mean - half, mean + half


def _signed_rank_p(diff) -> float:
    """Two-sided p-value of the Wilcoxon signed-rank test of the paired differences (SciPy;
    zero differences dropped); NaN when no difference is non-zero."""
    import numpy as np
    from scipy import stats

    d = np.asarray(diff, dtype=float)
    if not np.any(d != 0.0):
        return math.nan
    return float(stats.wilcoxon(d, alternative="two-sided").pvalue)


def paired_differences(table, sweep: Sweep, metric: str) -> dict[str, Any]:
    """Paired differences ``metric[other] - metric[first]`` per (sample, cell), ok rows only.

    The first pair member is the treatment, so a positive mean for a cost is a saving.

    Returns
    -------
    dict
        ``{label: {"diff": ndarray (n,), "mean", "lo", "hi" (95 % t interval), "median",
        "p" (Wilcoxon signed-rank, two-sided; NaN when every difference is 0), "base_mean",
        "keys": the pairs' (sample, cell)}}`` for every pair member after the first.
    """
    import numpy as np

    if not sweep.pairs:
        return {}
    d = table.to_pydict()
    first = sweep.pairs[0][0]
    vals: dict[tuple[int, int, str], float] = {}
    for s, c, p, st, v in zip(d["sample"], d["cell"], d["pair"], d["status"], d[metric]):
        if st == "ok" and v is not None and math.isfinite(v):
            vals[(s, c, p)] = float(v)
    out = {}
    for label, _ in sweep.pairs[1:]:
        keys = sorted({(s, c) for (s, c, p) in vals if p == first} &
                      {(s, c) for (s, c, p) in vals if p == label})
        diff = np.array([vals[(s, c, label)] - vals[(s, c, first)] for s, c in keys])
        base = np.array([vals[(s, c, label)] for s, c in keys])
        mean, lo, hi = _ci(diff) if len(diff) else (math.nan, math.nan, math.nan)
        out[label] = {"diff": diff, "mean": mean, "lo": lo, "hi": hi,
                      "median": float(np.median(diff)) if len(diff) else math.nan,
                      "p": _signed_rank_p(diff) if len(diff) else math.nan,
                      "base_mean": float(np.mean(base)) if len(base) else math.nan,
                      "keys": keys}
    return out


def _fmt(x: float) -> str:
    """4 significant digits; whole numbers from 10 000 on (no exponent)."""
    if not math.isfinite(x):
        return "n/a"
    return f"{x:.4g}" if abs(x) < 1e4 else f"{x:.0f}"


def headline(table, sweep: Sweep, metric: str) -> list[str]:
    """The report's conclusion on ``metric`` (a cost: lower is better), one sentence per pair
    member after the first: what the treatment (the first member) saves against it, the 95 %
    interval of the mean saving, how many pairs it won, and the two-sided Wilcoxon
    signed-rank test's p-value. Unpaired: the metric's mean over the runs that finished ok.
    """
    import numpy as np

    unit = _unit(metric)
    u = f" {unit}" if unit else ""
    if not sweep.pairs:
        d = table.to_pydict()
        v = np.array([x for x, st in zip(d[metric], d["status"])
                      if st == "ok" and x is not None], dtype=float)
        v = v[np.isfinite(v)]
        if not len(v):
            return [f"No run finished ok: nothing to conclude about `{metric}`."]
        mean, lo, hi = _ci(v)
        return [f"Over the {len(v)} runs that finished ok, `{metric}` averaged {_fmt(mean)}{u} "
                f"(95 % CI [{_fmt(lo)}, {_fmt(hi)}]{u}); the sweep is unpaired, so it names "
                f"no treatment to compare."]
    first = sweep.pairs[0][0]
    out = []
    for label, r in paired_differences(table, sweep, metric).items():
        diff, n = r["diff"], len(r["diff"])
        if n == 0:
            out.append(f"No sample finished ok with both `{first}` and `{label}`: nothing to "
                       f"compare.")
            continue
        if not np.any(diff != 0.0):
            out.append(f"`{first}` and `{label}` gave the same `{metric}` in all {n} pairs.")
            continue
        mean, p = r["mean"], r["p"]
        wins = int(np.sum(diff > 0.0))
        verb = (f"saves {_fmt(mean)}{u} of `{metric}` per run against `{label}`" if mean >= 0
                else f"costs {_fmt(-mean)}{u} more `{metric}` per run than `{label}`")
        ci = (f"95 % CI [{_fmt(r['lo'])}, {_fmt(r['hi'])}]{u}" if n > 1
              else "one pair: no interval")
        if p < _ALPHA:
            verdict = f"significant at the {100 * _ALPHA:g} % level"
        else:
            verdict = f"not significant at the {100 * _ALPHA:g} % level"
            m = int(np.sum(diff != 0.0))
            if 2.0 / 2 ** m >= _ALPHA:
                verdict += (f"; with {m} non-zero pairs the test cannot reach it (smallest "
                            f"possible p = {2.0 / 2 ** m:.3g}): more samples are needed")
        out.append(f"**`{first}` {verb}** (mean of {n} paired differences, {ci}; `{first}` "
                   f"lower in {wins} of {n} pairs; Wilcoxon signed-rank p = {p:.3g}): {verdict}.")
    return out


def _whole(ax, axis: str = "y") -> None:
    from matplotlib.ticker import MaxNLocator

    getattr(ax, f"{axis}axis").set_major_locator(MaxNLocator(integer=True))


def paired_figure(table, sweep: Sweep):
    """Every pair's difference ``other - treatment`` per figure of :data:`_PAIRED_PLOT`:
    one point per pair (spread sideways so none hides another), a box with its median, the
    mean with its 95 % interval; integer axes for counts. Figures that no pair changed are
    left out; None for an unpaired sweep or when nothing is left."""
    import matplotlib.pyplot as plt
    import numpy as np

    if not sweep.pairs:
        return None
    numeric = set(_metric_columns(table))
    panels = []
    for m in _PAIRED_PLOT:
        if m in numeric:
            # a figure that no pair changed has nothing to draw (the table says "all 0")
            res = {k: r for k, r in paired_differences(table, sweep, m).items()
                   if np.any(r["diff"] != 0.0)}
            if res:
                panels.append((m, res))
    if not panels:
        return None
    first = sweep.pairs[0][0]
    # wide enough per comparison that the members' names and p values stay apart
    width = max(3.6, 1.15 * max(len(res) for _, res in panels))
    fig, axes = plt.subplots(1, len(panels), figsize=(width * len(panels) + 0.8, 4.2),
                             squeeze=False, layout="constrained")
    for ax, (m, res) in zip(axes[0], panels):
        for i, (label, r) in enumerate(res.items()):
            diff = r["diff"]
            ax.boxplot([diff], positions=[i], widths=0.5, showfliers=False,
                       medianprops={"color": "k", "lw": 2}, boxprops={"color": "0.5"},
                       whiskerprops={"color": "0.5"}, capprops={"color": "0.5"})
            # evenly spread by rank within +-0.2: deterministic, every point visible
            rank = np.argsort(np.argsort(diff, kind="stable"), kind="stable")
            x = i + (0.4 * (rank + 0.5) / len(diff) - 0.2 if len(diff) > 1
                     else np.zeros(1))
            ax.scatter(x, diff, s=18, color=f"C{i}", alpha=0.8, zorder=3,
                       label=f"{label} - {first} ({len(diff)} pairs)")
            if math.isfinite(r["lo"]):
                ax.errorbar([i + 0.32], [r["mean"]], yerr=[[r["mean"] - r["lo"]],
                                                        [r["hi"] - r["mean"]]],
                            fmt="D", color="k", ms=5, capsize=4, zorder=4)
        ax.axhline(0.0, color="k", lw=0.8)
        # one comparison: "ignored - followed"; more: the other members' names (the title
        # says what is subtracted), which stay apart on the axis; each with its test's p
        ax.set_xticks(range(len(res)), [
            f"{lab} - {first}" if len(res) == 1 else lab for lab in res])
        ax.set_xticklabels([f"{t.get_text()}\np = {r['p']:.2g}"
                            for t, r in zip(ax.get_xticklabels(), res.values(), strict=True)],
                           fontsize=8)
        ax.set_xlim(-0.6, len(res) - 0.4)
        unit = _unit(m)
        ax.set_ylabel(f"{m}" + (f", {unit}" if unit else ""))
        ax.set_title(f"{m}\n(p: Wilcoxon signed-rank test)", fontsize=9)
        if _is_count(table, m):
            _whole(ax)
            lo, hi = ax.get_ylim()
            ax.set_ylim(min(lo, -1.0), max(hi, 1.0))   # whole ticks need a whole range
    fig.suptitle(f"paired differences, other - {first} (> 0: {first} is lower); box: "
                 f"quartiles and median; diamond: mean and 95 % CI", fontsize=9)
    return fig


def _varied_columns(table, sweep: Sweep) -> list[str]:
    return [k for k in sweep.varied_keys if k in table.column_names]


def _positions(values) -> tuple[Any, list[str] | None]:
    """Numeric values as they are; others (choice of strings) as category positions and
    their labels."""
    import numpy as np

    try:
        return np.asarray(values, dtype=float), None
    except (TypeError, ValueError):
        cats = sorted({str(v) for v in values})
        return np.array([cats.index(str(v)) for v in values], dtype=float), cats


def parameter_figure(table, sweep: Sweep, metric: str):
    """``metric`` of every run that finished ok against each varied parameter, one colour per
    pair member, and for a paired sweep the paired difference against it below; None without
    varied parameters or runs."""
    import matplotlib.pyplot as plt

    keys = _varied_columns(table, sweep)
    d = table.to_pydict()
    ok = [i for i, st in enumerate(d["status"])
          if st == "ok" and d[metric][i] is not None and math.isfinite(d[metric][i])]
    if not keys or not ok:
        return None
    paired = bool(sweep.pairs)
    res = paired_differences(table, sweep, metric) if paired else {}
    res = {k: r for k, r in res.items() if len(r["diff"])}
    # at most 3 parameters side by side; each with its paired differences below it
    per_key = 2 if res else 1
    cols = min(3, len(keys))
    rows = per_key * math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols + 0.6, 3.2 * rows),
                             squeeze=False, layout="constrained")
    for j in range(len(keys), cols * (rows // per_key)):   # no empty axes
        for r in range(per_key):
            axes[per_key * (j // cols) + r][j % cols].remove()
    groups = [lab for lab, _ in sweep.pairs] or [""]
    unit = _unit(metric)
    ylab = metric + (f", {unit}" if unit else "")
    first = sweep.pairs[0][0] if paired else ""
    for j, key in enumerate(keys):
        ax = axes[per_key * (j // cols)][j % cols]
        x_all, cats = _positions([d[key][i] for i in ok])
        for g_i, g in enumerate(groups):
            sel = [n for n, i in enumerate(ok) if not paired or d["pair"][i] == g]
            if sel:
                ax.scatter(x_all[sel], [d[metric][ok[n]] for n in sel], s=16, alpha=0.75,
                           color=f"C{g_i}", label=g or None)
        ax.set_xlabel(key)
        ax.set_ylabel(ylab)
        if cats is not None:
            ax.set_xticks(range(len(cats)), cats)
        if _is_count(table, metric):
            _whole(ax)
        if paired and j == 0:
            ax.legend(fontsize=8)
        ax.set_title(key, fontsize=9)
        if res:
            ax = axes[per_key * (j // cols) + 1][j % cols]
            # a pair's parameter value: that of its treatment row (the pair shares it)
            at = {(d["sample"][i], d["cell"][i]): d[key][i] for i in range(len(d["status"]))
                  if d["pair"][i] == first}
            for g_i, (label, r) in enumerate(res.items(), start=1):
                xs, cats2 = _positions([at[k] for k in r["keys"]])
                ax.scatter(xs, r["diff"], s=16, alpha=0.75, color=f"C{g_i}",
                           label=f"{label} - {first}")
                if cats2 is not None:
                    ax.set_xticks(range(len(cats2)), cats2)
            ax.axhline(0.0, color="k", lw=0.8)
            ax.set_xlabel(key)
            ax.set_ylabel(f"paired difference, {unit}" if unit else "paired difference")
            ax.set_title(f"{key}: other - {first}", fontsize=9)
            if _is_count(table, metric):
                _whole(ax)
            if j == 0:
                ax.legend(fontsize=8)
    fig.suptitle(f"{metric} against each varied parameter (runs that finished ok)"
                 + (f"; below: other - {first} per pair" if res else ""), fontsize=9)
    return fig


def distributions_figure(table, sweep: Sweep, metrics: list[str]):
    """Histograms of ``metrics`` over the runs that finished ok, per pair member, on one set
    of bins per metric; None when no metric has a value."""
    import matplotlib.pyplot as plt
    import numpy as np

    d = table.to_pydict()
    groups = [lab for lab, _ in sweep.pairs] or [""]
    panels = []
    for m in metrics:
        vals = {}
        for g in groups:
            v = np.array([x for x, st, p in zip(d[m], d["status"], d["pair"])
                          if st == "ok" and (not sweep.pairs or p == g) and x is not None],
                         dtype=float)
            v = v[np.isfinite(v)]
            if len(v):
                vals[g] = v
        if vals:
            panels.append((m, vals))
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4), squeeze=False,
                             layout="constrained")
    for ax, (m, vals) in zip(axes[0], panels):
        allv = np.concatenate(list(vals.values()))
        # One set of bins for every group, so their histograms compare.
        edges = np.histogram_bin_edges(allv, bins=min(30, max(5, len(allv) // 4)))
        for g_i, (g, v) in enumerate(vals.items()):
            ax.hist(v, bins=edges, alpha=0.6, color=f"C{g_i}", label=g or None)
        unit = _unit(m)
        ax.set_xlabel(m + (f", {unit}" if unit else ""))
        ax.set_ylabel("runs")
        _whole(ax)
        if _is_count(table, m):
            _whole(ax, "x")
        if sweep.pairs:
            ax.legend()
    fig.suptitle("distributions over the runs that finished ok")
    return fig


def failures_figure(table):
    """Runs that did not finish ok, by failure kind; None when every run finished ok."""
    import matplotlib.pyplot as plt

    d = table.to_pydict()
    kinds = Counter(k or s for k, s in zip(d["failure_kind"], d["status"]) if s != "ok")
    if not kinds:
        return None
    fig, ax = plt.subplots(figsize=(6, 3), layout="constrained")
    labels = [k for k, _ in kinds.most_common()]
    ax.bar(labels, [kinds[k] for k in labels], color="C3")
    ax.set_ylabel("runs")
    _whole(ax)
    ax.set_title(f"runs not ok, by kind ({sum(kinds.values())} of {table.num_rows} runs)")
    return fig


def _parameter_lines(table, sweep: Sweep, metric: str) -> list[str]:
    """Spearman rank correlation of ``metric`` with each numeric varied parameter, per pair
    member (runs that finished ok)."""
    import numpy as np
    from scipy import stats

    keys = _varied_columns(table, sweep)
    d = table.to_pydict()
    groups = [lab for lab, _ in sweep.pairs] or [""]
    rows = []
    for key in keys:
        for g in groups:
            sel = [i for i, st in enumerate(d["status"]) if st == "ok"
                   and (not sweep.pairs or d["pair"][i] == g) and d[metric][i] is not None
                   and math.isfinite(d[metric][i])]
            x, cats = _positions([d[key][i] for i in sel])
            y = np.array([d[metric][i] for i in sel], dtype=float)
            if cats is not None or len(sel) < 3 or np.all(x == x[0]) or np.all(y == y[0]):
                continue
            rho, p = stats.spearmanr(x, y)
            rows.append(f"| `{key}` |" + (f" {g} |" if sweep.pairs else "") +
                        f" {len(sel)} | {rho:.3f} | {p:.3g} |")
    if not rows:
        return []
    return ["", f"## `{metric}` against the varied parameters", "",
            "Spearman rank correlation over the runs that finished ok (plot: "
            "parameters.png).", "",
            "| parameter |" + (" pair |" if sweep.pairs else "") + " runs | rho | p |",
            "| --- |" + (" --- |" if sweep.pairs else "") + " --- | --- | --- |", *rows]


def write_report(table, sweep: Sweep, out_dir: str | Path) -> Path:
    """Write ``report.md`` and ``plots/*.png`` for a results table; returns report.md's path.

    Plots without anything to draw are not written (failures.png only with runs not ok), and
    those of an earlier report of the folder that this one does not draw are removed.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out_dir = Path(out_dir)
    plots = out_dir / "plots"
    plots.mkdir(exist_ok=True)
    d = table.to_pydict()
    n = table.num_rows
    status = Counter(d["status"])
    kinds = Counter(k for k, s in zip(d["failure_kind"], d["status"]) if s != "ok")
    numeric = set(_metric_columns(table))
    metrics = [m for m in REPORT_METRICS if m in numeric]
    results = [m for m in metrics if m not in WALL_CLOCK_SUMMARY_KEYS]
    ok = np.array([s == "ok" for s in d["status"]])
    cost = _pick(metrics, "cost_integral") or _pick(metrics, "cost")
    spacing = _pick(metrics, "spacing", "mean") or _pick(metrics, "spacing")
    lines = [f"# Sweep `{sweep.name}`", ""]
    if sweep.description:
        lines += [sweep.description, ""]
    if cost:
        lines += ["## Conclusion", "", *headline(table, sweep, cost), ""]
    lines += [f"Base scenario `{Path(sweep.base).name}`, sweep seed {sweep.seed}: "
              f"{sweep.runs} samples x {sweep.n_cells} grid cells x {sweep.n_pairs} pair "
              f"members = {sweep.n_runs} runs; {n} in the table.", "",
              "| status | runs |", "| --- | --- |"]
    lines += [f"| {s} | {status.get(s, 0)} |" for s in _STATUS]
    if kinds:
        lines += ["", "Failures by kind:", "", "| kind | runs |", "| --- | --- |"]
        lines += [f"| {k} | {v} |" for k, v in kinds.most_common()]
    if sweep.varied_keys:
        lines += ["", "Varied: " + ", ".join(f"`{k}`" for k in sweep.varied_keys) + "."]

    if sweep.pairs:
        first = sweep.pairs[0][0]
        lines += ["", f"## Paired comparison (treatment `{first}`)", "",
                  f"Per sample and grid cell, `other - {first}` over the runs where both "
                  f"finished ok: its mean with a 95 % t confidence interval, its median, and "
                  f"the two-sided Wilcoxon signed-rank test of the differences (zero "
                  f"differences dropped). A positive cost difference is what `{first}` "
                  f"saves. Relative: the mean difference over the other member's mean, for "
                  f"measurements only (not for counts).", "",
                  "| metric | other | pairs | mean difference | 95 % CI | median | "
                  "Wilcoxon p | relative |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for m in results:
            for label, r in paired_differences(table, sweep, m).items():
                if not len(r["diff"]):
                    continue  # e.g. an acceptance delay where the advice was never taken
                rel = (f"{100 * r['mean'] / r['base_mean']:.1f} %"
                       if not _is_count(table, m) and r["base_mean"] > 0 else "")
                p = f"{r['p']:.3g}" if math.isfinite(r["p"]) else "(all 0)"
                lines.append(f"| `{m}` | {label} | {len(r['diff'])} | {r['mean']:.6g} | "
                             f"[{r['lo']:.6g}, {r['hi']:.6g}] | {r['median']:.6g} | {p} | "
                             f"{rel} |")
    if cost:
        lines += _parameter_lines(table, sweep, cost)
    if sweep.grid:
        import itertools

        gkeys = [k for k, _ in sweep.grid]
        cols = [c for c in (cost, spacing) if c]
        groups = [lab for lab, _ in sweep.pairs] or [""]
        lines += ["", "## By grid cell (mean over the runs that finished ok)", "",
                  "| " + " | ".join(f"`{k}`" for k in gkeys) +
                  (" | pair" if sweep.pairs else "") + " | ok / runs | " +
                  " | ".join(f"`{c}`" for c in cols) + " |",
                  "| " + " | ".join("---" for _ in range(len(gkeys) + len(cols) + 1 +
                                                        bool(sweep.pairs))) + " |"]
        for c, cell in enumerate(itertools.product(*(v for _, v in sweep.grid))):
            for g in groups:
                sel = [i for i in range(n) if d["cell"][i] == c and d["pair"][i] == g]
                oks = [i for i in sel if d["status"][i] == "ok"]
                means = []
                for m in cols:
                    v = np.array([d[m][i] for i in oks if d[m][i] is not None], dtype=float)
                    means.append(f"{v.mean():.6g}" if len(v) else "")
                lines.append("| " + " | ".join(str(x) for x in cell) +
                             (f" | {g}" if sweep.pairs else "") +
                             f" | {len(oks)} / {len(sel)} | " + " | ".join(means) + " |")
    lines += ["", "## Distributions (runs that finished ok)", "",
              "| metric | n | mean | std | p5 | median | p95 |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for m in metrics:
        v = np.array([x for x, o in zip(d[m], ok) if o and x is not None], dtype=float)
        v = v[np.isfinite(v)]
        if len(v) == 0:
            continue
        p5, p50, p95 = np.percentile(v, [5, 50, 95])
        std = v.std(ddof=1) if len(v) > 1 else 0.0
        lines.append(f"| `{m}` | {len(v)} | {v.mean():.6g} | {std:.6g} | {p5:.6g} | "
                     f"{p50:.6g} | {p95:.6g} |")

    # Plots: what a reader checks first; none without anything to draw.
    figs = [("benefit.png", paired_figure(table, sweep)),
            ("parameters.png", parameter_figure(table, sweep, cost) if cost else None),
            ("distributions.png",
             distributions_figure(table, sweep, [c for c in (cost, spacing) if c])),
            ("failures.png", failures_figure(table))]
    lines += ["", "## Plots", ""]
    for name, fig in figs:
        if fig is None:
            (plots / name).unlink(missing_ok=True)   # an earlier report's, now out of date
            continue
        fig.savefig(plots / name, dpi=110)
        plt.close(fig)
        lines.append(f"![{name}](plots/{name})")
    lines += ["", "Re-fly any run alone with the command in its `rerun` column of "
              "results.parquet.", ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
