"""The figures of a Monte-Carlo road study: histograms, exceedance curves, metrics and probabilities against speed.

Each function takes the :class:`~diffsusp.studies.montecarlo.study.Study`, its per-road results and its statistics and returns
a matplotlib ``Figure`` (drawn without pyplot, so no display is needed); the caller saves it
(:meth:`diffsusp.io.files.Outputs.figure`).
"""

from __future__ import annotations

import numpy as np

from ...io.files import unit_of
from ...io.plots import figure
from .section import METRICS, worst

DPI = 110
_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f")
_DASHES = ("-", (0, (5, 2)), (0, (1.5, 1.5)), (0, (6, 2, 1.5, 2)), (0, (3, 3)))


def _figure(rows, cols, w=4.3, h=3.1, **kw):
    """A grid of panels (rows x cols, always 2-D) sized per panel."""
    return figure(max(w * cols, 7.0), h * rows + 0.9, rows, cols, squeeze=False, **kw)


def _axis_label(m: str) -> str:
    unit = unit_of(m)
    return f"{METRICS[m][2]}, worst cylinder [{unit}]" if METRICS[m][0] else f"{METRICS[m][2]} [{unit}]"


def _designs(study):
    return [d["name"] for d in study.mc["designs"]]


def _case_index(study):
    return {(c.design, c.road_class, c.speed_kmh): i for i, c in enumerate(study.cases)}


def _valid(results, i, m):
    return worst(m, results[m][i])[results["diverged_step"][i] < 0]


def _thresholds(study, m):
    return [c for c in study.criteria if c.metric == m]


def _subtitle(study) -> str:
    o = study.opts
    return (f"{study.n_roads} ISO 8608 roads per case (seed {study.mc['seed']}), {o.duration_s:g} s each, "
            f"{o.method} dt {o.dt_s:g} s;\nwindowed metrics from t = {o.metrics_from_s:g} s")


def _mark_diverged(ax, speeds, ys, entries, colour):
    """Label points whose case lost roads to divergence: their statistics exclude them (biased low)."""
    for v, y, e in zip(speeds, ys, entries):
        if e["n_diverged"]:
            ax.annotate(f"{e['n_diverged']} diverged,\nexcluded", (v, y), textcoords="offset points", xytext=(-6, 8),
                        ha="right", fontsize=7, color=colour)


def plot_histograms(study, results, stats, m):
    """Histograms of one metric: a panel per design (rows) and class (columns), one outline per speed."""
    designs, classes, speeds = _designs(study), study.mc["classes"], study.mc["speeds_kmh"]
    idx = _case_index(study)
    fig, axes = _figure(len(designs), len(classes), sharex="col")
    fig.suptitle(f"{_axis_label(m)}: histograms per case\n{_subtitle(study)}", fontsize=10)
    for j, cls in enumerate(classes):
        col = np.concatenate([_valid(results, idx[(d, cls, v)], m) for d in designs for v in speeds])
        lo, hi = (float(np.min(col)), float(np.max(col))) if col.size else (0.0, 1.0)
        if hi <= lo:
            lo, hi = lo - 0.5, hi + 0.5
        bins = np.linspace(lo, hi, int(np.clip(np.sqrt(study.n_roads) * 1.5, 8, 60)) + 1)
        for r, d in enumerate(designs):
            ax = axes[r, j]
            for s, v in enumerate(speeds):
                x = _valid(results, idx[(d, cls, v)], m)
                ax.hist(x, bins=bins, histtype="step", linewidth=1.4, color=_COLOURS[s % len(_COLOURS)],
                        label=f"{v:g} km/h (mean {np.mean(x):.3g})" if x.size else f"{v:g} km/h")
            for c in _thresholds(study, m):
                if lo <= c.threshold <= hi:
                    ax.axvline(c.threshold, color="k", linestyle=":", linewidth=1.0,
                               label=f"criterion {c.op} {c.threshold:g}")
            ax.set_title(f"{d}, class {cls}", fontsize=9, loc="left")
            ax.set_ylabel("roads per bin")
            ax.legend(fontsize=7, frameon=False)
            if r == len(designs) - 1:
                ax.set_xlabel(_axis_label(m))
    return fig


def plot_exceedance(study, results, stats):
    """Empirical exceedance curves P(X > x) (P(X < x) for a metric whose criterion is '<'), log scale."""
    designs, classes, speeds, metrics = _designs(study), study.mc["classes"], study.mc["speeds_kmh"], study.metrics
    idx = _case_index(study)
    fig, axes = _figure(len(metrics), len(classes), h=3.0)
    fig.suptitle(f"exceedance curves, worst cylinder\n{_subtitle(study)}", fontsize=10)
    for r, m in enumerate(metrics):
        crit = _thresholds(study, m)
        below = any(c.op in ("<", "<=") for c in crit) or (METRICS[m][1] == "min" and not crit)
        for j, cls in enumerate(classes):
            ax = axes[r, j]
            for a, d in enumerate(designs):
                for s, v in enumerate(speeds):
                    x = np.sort(_valid(results, idx[(d, cls, v)], m))
                    n = x.size
                    if not n:
                        continue
                    if below:  # P(X < x) just above each sorted value: k / n
                        prob = np.arange(1, n + 1) / n
                    else:  # P(X > x) just below each sorted value: (n - k) / n for the k-th (0-based)
                        prob = (n - np.arange(n)) / n
                    ax.step(x, prob, where="post" if below else "pre", color=_COLOURS[a % len(_COLOURS)],
                            linestyle=_DASHES[s % len(_DASHES)], linewidth=1.2,
                            label=f"{d}, {v:g} km/h" if (r == 0 and j == 0) else None)
            for c in _thresholds(study, m):
                ax.axvline(c.threshold, color="k", linestyle=":", linewidth=1.0)
            ax.set_yscale("log")
            ax.set_ylim(0.5 / study.n_roads, 1.3)
            ax.set_xlabel(_axis_label(m), fontsize=8)
            ax.set_ylabel("P(X < x)" if below else "P(X > x)")
            ax.set_title(f"class {cls}", fontsize=9, loc="left")
            ax.grid(True, which="both", alpha=0.25)
    fig.legend(loc="outside lower center", ncol=len(designs), fontsize=8, frameon=False)  # a column per design
    return fig


def plot_speed(study, results, stats, *_):
    """Each metric against speed: mean with its 95% confidence band, and the 95th percentile."""
    designs, classes, speeds, metrics = _designs(study), study.mc["classes"], study.mc["speeds_kmh"], study.metrics
    idx = _case_index(study)
    cases = stats["cases"]
    fig, axes = _figure(len(metrics), len(classes), h=2.9, sharex=True)
    fig.suptitle("metrics against speed, worst cylinder: mean (shaded: its 95% confidence interval)\n"
                 f"and 95th percentile (dashed)\n{_subtitle(study)}", fontsize=10)
    v = np.array(speeds)
    for r, m in enumerate(metrics):
        for j, cls in enumerate(classes):
            ax = axes[r, j]
            for a, d in enumerate(designs):
                s = [cases[idx[(d, cls, sp)]]["metrics"][m] for sp in speeds]
                if any(x.get("n", 0) < 2 for x in s):
                    continue
                mean = np.array([x["mean"] for x in s])
                lo, hi = np.array([x["mean_ci95"][0] for x in s]), np.array([x["mean_ci95"][1] for x in s])
                col = _COLOURS[a % len(_COLOURS)]
                ax.fill_between(v, lo, hi, color=col, alpha=0.25, linewidth=0)
                ax.plot(v, mean, "o-", color=col, linewidth=1.5, markersize=3.5,
                        label=f"{d}: mean" if (r == 0 and j == 0) else None)
                _mark_diverged(ax, v, mean, [cases[idx[(d, cls, sp)]] for sp in speeds], col)
                ax.plot(v, [x["p95"] for x in s], "^--", color=col, linewidth=1.0, markersize=3,
                        label=f"{d}: 95th percentile" if (r == 0 and j == 0) else None)
            for c in _thresholds(study, m):
                ax.axhline(c.threshold, color="k", linestyle=":", linewidth=1.0)
            ax.set_title(f"class {cls}", fontsize=9, loc="left")
            ax.set_ylabel(_axis_label(m), fontsize=8)
            ax.grid(True, alpha=0.25)
            if r == len(metrics) - 1:
                ax.set_xlabel("speed [km/h]")
            ax.set_xticks(v)
    fig.legend(loc="outside lower center", ncol=len(designs), fontsize=8, frameon=False)  # a column per design
    return fig


def plot_speed_exceedance(study, results, stats, *_):
    """Exceedance probability of each criterion against speed, with its 95% Wilson band."""
    designs, classes, speeds = _designs(study), study.mc["classes"], study.mc["speeds_kmh"]
    idx = _case_index(study)
    cases = stats["cases"]
    crit = study.criteria
    fig, axes = _figure(len(crit), len(classes), h=2.9, sharex=True)
    fig.suptitle(f"exceedance probability against speed (shaded: 95% Wilson interval)\n{_subtitle(study)}",
                 fontsize=10)
    v = np.array(speeds)
    for r, c in enumerate(crit):
        for j, cls in enumerate(classes):
            ax = axes[r, j]
            for a, d in enumerate(designs):
                e = [cases[idx[(d, cls, sp)]]["criteria"][c.text] for sp in speeds]
                if any(x["n"] == 0 for x in e):
                    continue
                col = _COLOURS[a % len(_COLOURS)]
                ax.fill_between(v, [100 * x["ci95"][0] for x in e], [100 * x["ci95"][1] for x in e], color=col,
                                alpha=0.25, linewidth=0)
                ax.plot(v, [100 * x["probability"] for x in e], "o-", color=col, linewidth=1.5, markersize=3.5,
                        label=d if (r == 0 and j == 0) else None)
                _mark_diverged(ax, v, [100 * x["probability"] for x in e], [cases[idx[(d, cls, sp)]] for sp in speeds],
                               col)
            ax.set_ylim(-3, 103)
            ax.set_title(f"class {cls}", fontsize=9, loc="left")
            ax.set_ylabel(f"P({c.metric} {c.op} {c.threshold:g} {unit_of(c.metric)}) [%]", fontsize=8)
            ax.grid(True, alpha=0.25)
            ax.set_xticks(v)
            if r == len(crit) - 1:
                ax.set_xlabel("speed [km/h]")
    fig.legend(loc="outside lower center", ncol=min(len(designs), 4), fontsize=8, frameon=False)
    return fig
