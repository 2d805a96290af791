"""The report of a sweep: report.md (statistics, paired differences with confidence intervals,
failures) and its plots."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cosim.sweep.journal import EXEC_COLUMNS, WALL_CLOCK_SUMMARY_KEYS

if TYPE_CHECKING:
    from cosim.sweep.spec import Sweep

__all__ = ["REPORT_METRICS", "paired_differences", "write_report"]

_STATUS = ("ok", "failed", "error", "lost")  # a row's statuses, in the report's order

# The summary figures report.md discusses (those present in the table), in this order.
REPORT_METRICS = ("cost_integral_m2s", "cost_max_m2", "spacing_error_mean_m",
                  "spacing_error_max_m", "suggestions", "suggestions_accepted",
                  "acceptance_delay_s.mean", "leader_changes", "duration_flown_s",
                  "realtime_factor")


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
    half = float(stats.t.ppf(0.975, n - 1) * np.std(diff, ddof=1) / math.sqrt(n))
    return mean, mean - half, mean + half


def paired_differences(table, sweep: Sweep, metric: str) -> dict[str, Any]:
    """Paired differences ``metric[other] - metric[first]`` per (sample, cell), ok rows only.

    The first pair member is the treatment, so a positive mean for a cost is a saving.

    Returns
    -------
    dict
        ``{label: {"diff": ndarray (n,), "mean", "lo", "hi" (95 % t interval),
        "base_mean"}}`` for every pair member after the first.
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
                      "base_mean": float(np.mean(base)) if len(base) else math.nan}
    return out


def write_report(table, sweep: Sweep, out_dir: str | Path) -> Path:
    """Write ``report.md`` and ``plots/*.png`` for a results table; returns report.md's path."""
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
    lines = [f"# Sweep `{sweep.name}`", ""]
    if sweep.description:
        lines += [sweep.description, ""]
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

    cost = _pick(metrics, "cost_integral") or _pick(metrics, "cost")
    spacing = _pick(metrics, "spacing", "mean") or _pick(metrics, "spacing")
    if sweep.pairs:
        first = sweep.pairs[0][0]
        lines += ["", f"## Paired comparison (treatment `{first}`)", "",
                  f"Per sample and grid cell, `other - {first}` over the runs where both "
                  "finished ok; 95 % t confidence interval of the mean. A positive cost "
                  f"difference is what `{first}` saves.", "",
                  "| metric | other | pairs | mean difference | 95 % CI | relative |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for m in results:
            for label, r in paired_differences(table, sweep, m).items():
                if not len(r["diff"]):
                    continue  # e.g. an acceptance delay where the advice was never taken
                rel = (f"{100 * r['mean'] / r['base_mean']:.1f} %"
                       if r["base_mean"] and math.isfinite(r["base_mean"]) else "")
                lines.append(f"| `{m}` | {label} | {len(r['diff'])} | {r['mean']:.6g} | "
                             f"[{r['lo']:.6g}, {r['hi']:.6g}] | {rel} |")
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

    # Plots: what a reader checks first.
    figs = []
    if sweep.pairs and cost:
        res = paired_differences(table, sweep, cost)
        fig, ax = plt.subplots(figsize=(7, 4))
        for i, (label, r) in enumerate(res.items()):
            if len(r["diff"]):
                ax.hist(r["diff"], bins=min(30, max(5, len(r["diff"]) // 3)), alpha=0.6,
                        label=f"{label} - {sweep.pairs[0][0]}")
                ax.axvline(r["mean"], color=f"C{i}", lw=2)
                if math.isfinite(r["lo"]):
                    ax.axvspan(r["lo"], r["hi"], color=f"C{i}", alpha=0.2)
        ax.axvline(0.0, color="k", lw=1)
        first = sweep.pairs[0][0]
        ax.set_xlabel(f"paired difference of {cost}: other - {first} "
                      f"(> 0: {first} saves)")
        ax.set_ylabel("pairs")
        head = "; ".join(f"{lab}: mean {r['mean']:.4g}, 95 % CI [{r['lo']:.4g}, {r['hi']:.4g}]"
                         for lab, r in res.items())
        ax.set_title(f"benefit of {first} (mean line, CI shaded)\n{head}", fontsize=9)
        ax.legend()
        figs.append(("benefit.png", fig))
    dist_cols = [c for c in (cost, spacing) if c]
    if dist_cols:
        fig, axes = plt.subplots(1, len(dist_cols), figsize=(5 * len(dist_cols), 4),
                                 squeeze=False)
        for ax, m in zip(axes[0], dist_cols):
            groups = [lab for lab, _ in sweep.pairs] or [""]
            allv = np.array([x for x, o in zip(d[m], ok) if o and x is not None], dtype=float)
            allv = allv[np.isfinite(allv)]
            if not len(allv):
                continue
            # One set of bins for every group, so their histograms compare.
            edges = np.histogram_bin_edges(allv, bins=min(30, max(5, len(allv) // 4)))
            for g in groups:
                v = np.array([x for x, o, p in zip(d[m], ok, d["pair"])
                              if o and p == g and x is not None], dtype=float)
                v = v[np.isfinite(v)]
                if len(v):
                    ax.hist(v, bins=edges, alpha=0.6, label=g or None)
            ax.set_xlabel(m)
            ax.set_ylabel("runs")
            if sweep.pairs:
                ax.legend()
        fig.suptitle("distributions over the runs that finished ok")
        figs.append(("distributions.png", fig))
    fig, ax = plt.subplots(figsize=(6, 3))
    labels = list(kinds) or ["none"]
    ax.bar(labels, [kinds.get(k, 0) for k in labels], color="C3")
    ax.set_ylabel("runs")
    ax.set_title(f"failures by kind ({sum(kinds.values())} of {n} runs)")
    figs.append(("failures.png", fig))
    lines += ["", "## Plots", ""]
    for name, fig in figs:
        fig.tight_layout()
        fig.savefig(plots / name, dpi=110)
        plt.close(fig)
        lines.append(f"![{name}](plots/{name})")
    lines += ["", "Re-fly any run alone with the command in its `rerun` column of "
              "results.parquet.", ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
