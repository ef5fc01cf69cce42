"""Figures of a run: cylinder pressures and platform height against time (engineering units).

Uses matplotlib's object-oriented API on an Agg canvas (no pyplot, no global backend switch), so it works
headless and does not disturb an interactive session.
"""

from __future__ import annotations

import numpy as np

from ..core.params import CORNERS, cylinder_labels


def figure(w: float, h: float, rows: int = 1, cols: int = 1, **subplots):
    """(figure, axes) of ``w`` x ``h`` inches, constrained layout, drawn off-screen (Agg): no display and no
    pyplot state, so figures can be made from any thread or process. ``subplots`` go to ``Figure.subplots``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, **subplots)

_STYLE = {  # front solid, rear dashed; left and right in different colours, FR dotted over FL when linked
    "FL": dict(color="#1f77b4", linestyle="-", linewidth=1.6),
    "FR": dict(color="#ff7f0e", linestyle=(0, (4, 2)), linewidth=1.3),
    "RL": dict(color="#2ca02c", linestyle="-", linewidth=1.3),
    "RR": dict(color="#d62728", linestyle=(0, (4, 2)), linewidth=1.3),
}


def _value(metrics, key, i=None):
    if key not in metrics:
        return None
    v = np.asarray(metrics[key], dtype=float)
    return float(v[i]) if (i is not None and v.ndim) else float(v)


_GROUP_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def _pressure_lines(ax, t, p, metrics, groups):
    """The cylinders' pressure traces: the two-line vehicle's four in their own styles; a larger layout by
    group, each group's worst cylinder (largest band) drawn bold and named, the others thin in its colour,
    so that 24 traces stay readable."""
    n = p.shape[1]
    labels = cylinder_labels(n // 2)
    if n == 4:
        for i, c in enumerate(CORNERS):
            band = _value(metrics, "pressure_band_bar", i)
            ax.plot(t, p[:, i], label=c if band is None else f"{c}  (band {band:.1f} bar)", **_STYLE[c])
        return
    groups = groups or tuple((i,) for i in range(n))
    bands = np.asarray(metrics.get("pressure_band_bar", np.zeros(n)), dtype=float)
    for g, members in enumerate(groups):
        colour = _GROUP_COLOURS[g % len(_GROUP_COLOURS)]
        worst = max(members, key=lambda i: bands[i])
        for i in members:
            if i != worst:
                ax.plot(t, p[:, i], color=colour, linewidth=0.6, alpha=0.45)
        names = ", ".join(labels[i] for i in members) if len(members) <= 4 else \
            f"{labels[members[0]]}..{labels[members[-1]]} ({len(members)})"
        ax.plot(t, p[:, worst], color=colour, linewidth=1.6,
                label=f"group {g + 1} [{names}]: worst {labels[worst]} (band {bands[worst]:.1f} bar)")


def plot_simulation(trace, metrics, path, title="diffsusp simulation", *, impact_time_s=None,
                    impact_duration_s=0.0, window_from_s=5.0, groups=None, fmt="png", dpi=130):
    """Write a two-panel figure to ``path``: cylinder pressure per cylinder (bar) and platform height (mm).

    trace: decimated time series of :func:`diffsusp.simulate.simulate` (``t_s``, ``pressure_bar`` (k, n),
        ``height_mm`` (k,)); metrics: its hard metrics (pressure band, height change: shown in the legends);
    groups: the hydraulic groups (0-based cylinders), which colour a layout of more than two lines;
    impact_time_s / impact_duration_s: the external load pulse, marked on both panels if inside the run;
    window_from_s: start of the metric window (s); the settling time before it is shaded.
    path: a file name or a binary file object (``fmt`` gives the format). Returns ``path``.
    """
    t = np.asarray(trace["t_s"], dtype=float)
    p = np.asarray(trace["pressure_bar"], dtype=float)
    z = np.asarray(trace["height_mm"], dtype=float)
    t_end = float(t[-1]) if t.size else 0.0

    fig, (ax_p, ax_z) = figure(11.5, 6.6, 2, 1, sharex=True, height_ratios=(3, 2))
    fig.suptitle(title, fontsize=12)

    _pressure_lines(ax_p, t, p, metrics, groups)
    if "static_pressure_bar" in metrics:
        for level in np.unique(np.round(np.asarray(metrics["static_pressure_bar"], dtype=float), 1)):
            ax_p.axhline(level, color="0.35", linewidth=0.8, linestyle=":", label=f"static {level:.1f} bar")
    ax_p.set_ylabel("cylinder pressure [bar]")
    ax_p.set_title("cylinder pressure (gauge), per cylinder", fontsize=10, loc="left")

    change = _value(metrics, "height_change_mm")
    label = "heave Z" if change is None else f"heave Z  (change {change:.1f} mm)"
    ax_z.plot(t, z, color="#444444", linewidth=1.4, label=label)
    ax_z.axhline(0.0, color="0.35", linewidth=0.8, linestyle=":", label="static position")
    ax_z.set_ylabel("platform height [mm]")
    ax_z.set_xlabel("time [s]")
    ax_z.set_title("platform height relative to the static position", fontsize=10, loc="left")

    has_impact = impact_time_s is not None and 0.0 <= impact_time_s <= t_end
    for ax in (ax_p, ax_z):
        ax.grid(True, which="major", alpha=0.35)
        ax.minorticks_on()
        ax.grid(True, which="minor", alpha=0.12)
        if window_from_s and 0 < window_from_s < t_end:
            ax.axvspan(t[0], window_from_s, color="0.5", alpha=0.08, linewidth=0)
        if has_impact:
            ax.axvline(impact_time_s, color="#7b3294", linewidth=1.1, linestyle="--",
                       label=f"impact at {impact_time_s:g} s" if ax is ax_p else None)
            if impact_duration_s > 0:
                ax.axvspan(impact_time_s, impact_time_s + impact_duration_s, color="#7b3294", alpha=0.15,
                           linewidth=0)
    if window_from_s and 0 < window_from_s < t_end:
        ax_p.text(0.5 * window_from_s, 0.02, "settling (outside the metric window)", ha="center", va="bottom",
                  fontsize=8, color="0.35", transform=ax_p.get_xaxis_transform())
    if t.size:
        ax_z.set_xlim(t[0], t_end)
    for ax in (ax_p, ax_z):  # outside the axes: the traces stay visible
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8.5, framealpha=0.9)

    fig.savefig(path, format=fmt, dpi=dpi)
    return path
