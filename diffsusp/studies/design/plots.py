"""The figures of accumulator sizing: the iterate path over the objective's map, and the history.

Each function returns a matplotlib ``Figure`` (drawn without pyplot, so no display is needed); the caller
saves it (:meth:`diffsusp.io.files.Outputs.figure`).
"""

from __future__ import annotations

import math

import numpy as np

from ...io.plots import figure
from .optimiser import Outcome
from .section import CONSTRAINT_TEXT, CONSTRAINTS, OBJECTIVES
from .study import Problem

DPI = 130

_COLOURS = {"impact": "#d62728", "height": "#9467bd", "ratio": "#8c564b", "precharge": "#1f77b4",
            "empty": "#e377c2", "stability": "#17becf", "reconnect": "#bcbd22"}


def plot_map(problem: Problem, out: Outcome, axes=None, values=None, extra_points=(), title="", scan=None):
    """Iterate path over the objective's contour map with the constraint boundaries (g = 0).

    extra_points: (x, y, label, marker) in engineering units; scan: the start scan's designs ({name: value},
    engineering units, as in the report of :func:`diffsusp.studies.design.study.choose_start`)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.ticker import FixedLocator, FormatStrFormatter

    fig, ax = figure(8.8, 7.0)
    fx, fy = problem.free[0], problem.free[1]
    name, unit = OBJECTIVES[problem.design["objective"]]
    handles = []
    if axes is not None:
        X, Y = np.meshgrid(axes[0], axes[1], indexing="ij")
        F = values[..., 0]
        finite = np.isfinite(F)
        if finite.any():
            levels = np.linspace(np.nanmin(F), np.nanmax(F), 21)
            cs = ax.contourf(X, Y, np.where(finite, F, np.nan), levels=levels, cmap="viridis_r")
            ax.contour(X, Y, np.where(finite, F, np.nan), levels=levels[::2], colors="k", linewidths=0.3, alpha=0.5)
            fig.colorbar(cs, ax=ax, label=f"objective [{unit}]")
        enforced = [1 + i for i, c in enumerate(CONSTRAINTS) if c in problem.design["constraints"]]
        worst = np.nanmax(values[..., enforced], axis=-1) if enforced else -np.ones_like(F)
        if np.nanmax(worst) > 0:
            ax.contourf(X, Y, worst, levels=[0.0, float(np.nanmax(worst)) + 1.0], colors="white", alpha=0.55)
            handles.append(Patch(facecolor="white", edgecolor="0.5", alpha=0.8,
                                 label="infeasible (some constraint violated)"))
        for i, c in enumerate(CONSTRAINTS):
            G = values[..., 1 + i]
            if c in problem.design["constraints"] and np.nanmin(G) < 0 < np.nanmax(G):
                ax.contour(X, Y, G, levels=[0.0], colors=_COLOURS[c], linewidths=2.2)
                handles.append(Line2D([], [], color=_COLOURS[c], lw=2.2, label=f"{CONSTRAINT_TEXT[c][0]} limit"))
    if scan:
        sx = np.array([[d[fx.title], d[fy.title]] for d in scan])
        ax.plot(sx[:, 0], sx[:, 1], "P", color="0.85", mec="k", ms=7, ls="", zorder=4, clip_on=False)
        handles.append(Line2D([], [], marker="P", color="0.85", mec="k", ls="", label="start scan (forward only)"))
    zs = np.array([r.z for r in out.history])
    acc = np.array([r.accepted for r in out.history])
    ex = np.exp(zs)
    ax.plot(ex[acc, 0], ex[acc, 1], "-o", color="white", mec="k", ms=4, lw=1.4, zorder=5)
    if (~acc).any():
        ax.plot(ex[~acc, 0], ex[~acc, 1], "x", color="k", ms=6, zorder=5)
        handles.append(Line2D([], [], marker="x", color="k", ls="", label="rejected trial"))
    handles.append(Line2D([], [], marker="o", color="white", mec="k", lw=1.4, label="accepted iterates"))
    ax.plot(*ex[0, :2], "s", color="orange", mec="k", ms=9, zorder=6, clip_on=False)
    handles.append(Line2D([], [], marker="s", color="orange", mec="k", ls="", label="start"))
    b = np.exp(out.best.z)
    ax.plot(b[0], b[1], "*", color="red", mec="k", ms=16, zorder=7, clip_on=False)
    end = "answer" if out.status != "infeasible" else "end (no feasible design found)"
    handles.append(Line2D([], [], marker="*", color="red", mec="k", ls="", ms=12, label=end))
    for (x, y, label, marker) in extra_points:
        ax.plot(x, y, marker, color="cyan", mec="k", ms=10, zorder=6)
        handles.append(Line2D([], [], marker=marker, color="cyan", mec="k", ls="", label=label))
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis, i in ((ax.xaxis, 0), (ax.yaxis, 1)):  # plain numbers at 1, 2, 5 x 10^k and at the box bounds
        lo, hi = math.exp(problem.lower[i]), math.exp(problem.upper[i])
        nice = [m * 10.0**e for e in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1) for m in (1, 2, 5)]
        ticks = sorted({lo, hi, *(t for t in nice if lo * 1.15 < t < hi / 1.15)})
        axis.set_major_locator(FixedLocator(ticks))
        axis.set_major_formatter(FormatStrFormatter("%.3g"))
        axis.set_minor_formatter(FormatStrFormatter(""))
    ax.set_xlim(math.exp(problem.lower[0]), math.exp(problem.upper[0]))
    ax.set_ylim(math.exp(problem.lower[1]), math.exp(problem.upper[1]))
    ax.set_xlabel(f"{fx.label} [{fx.unit}]")
    ax.set_ylabel(f"{fy.label} [{fy.unit}]")
    ax.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.9)
    ax.set_title(title or f"{name} [{unit}]", fontsize=9, loc="left", wrap=True)
    return fig


def plot_history(problem: Problem, out: Outcome, title=""):
    """Objective and constraints (relative g, 0 = on the limit) against evaluation."""
    from matplotlib.ticker import FormatStrFormatter

    fig, (ax_f, ax_g, ax_x) = figure(9.5, 7.0, 3, 1, sharex=True, height_ratios=(2, 2, 1.4))
    k = np.array([r.k for r in out.history])
    f = np.array([r.f for r in out.history])
    acc = np.array([r.accepted for r in out.history])
    name, unit = OBJECTIVES[problem.design["objective"]]
    ax_f.plot(k, f, "-", color="0.6", lw=0.8)
    ax_f.plot(k[acc], f[acc], "o-", color="#1f77b4", ms=4, label="accepted")
    if (~acc).any():
        ax_f.plot(k[~acc], f[~acc], "x", color="k", label="rejected trial")
    ax_f.set_ylabel(f"objective [{unit}]")
    ax_f.set_title(title or name, fontsize=10, loc="left")
    ax_f.legend(fontsize=8)
    g = np.array([r.g for r in out.history])
    for i, c in enumerate(CONSTRAINTS):
        if c in problem.design["constraints"]:
            ax_g.plot(k, g[:, i], "o-", ms=3, color=_COLOURS[c], label=CONSTRAINT_TEXT[c][0])
    ax_g.axhline(0.0, color="k", lw=1.0)
    ax_g.set_yscale("symlog", linthresh=1e-2)
    ax_g.set_ylabel("constraint g = value / limit - 1 [-]\n(<= 0 feasible)")
    ax_g.legend(fontsize=7, ncol=2)
    z = np.array([r.z for r in out.history])
    for i, fr in enumerate(problem.free):
        ax_x.plot(k, np.exp(z[:, i]) / np.exp(problem.start[i]), "o-", ms=3,
                  label=f"{fr.label} (config: {math.exp(problem.start[i]):.4g} {fr.unit})")
    ax_x.set_yscale("log")
    ax_x.yaxis.set_major_formatter(FormatStrFormatter("%.3g"))
    ax_x.yaxis.set_minor_formatter(FormatStrFormatter(""))
    ax_x.set_ylabel("design / config's\ndesign [-]")
    ax_x.set_xlabel("evaluation (each: every road simulated once, with derivatives)")
    ax_x.legend(fontsize=8)
    return fig

