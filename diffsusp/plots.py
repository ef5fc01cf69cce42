"""Figures of a run: cylinder pressures and platform height against time (engineering units).

Uses matplotlib's object-oriented API on an Agg canvas (no pyplot, no global backend switch), so it works
headless and does not disturb an interactive session.
"""

from __future__ import annotations

import numpy as np

from .params import CORNERS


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


def plot_simulation(trace, metrics, path, title="diffsusp simulation", *, impact_time_s=None,
                    impact_duration_s=0.0, window_from_s=5.0, fmt="png", dpi=130):
    """Write a two-panel figure to ``path``: cylinder pressure per corner (bar) and platform height (mm).

    trace: decimated time series of :func:`diffsusp.simulate.simulate` (``t_s``, ``pressure_bar`` (n, 4),
        ``height_mm`` (n,)); metrics: its hard metrics (pressure band, height change: shown in the legends);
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

    static = _value(metrics, "static_pressure_bar", 0)
    for i, c in enumerate(CORNERS):
        band = _value(metrics, "pressure_band_bar", i)
        label = c if band is None else f"{c}  (band {band:.1f} bar)"
        ax_p.plot(t, p[:, i], label=label, **_STYLE[c])
    if static is not None:
        ax_p.axhline(static, color="0.35", linewidth=0.8, linestyle=":", label=f"static {static:.1f} bar")
    ax_p.set_ylabel("cylinder pressure [bar]")
    ax_p.set_title("cylinder pressure (gauge), per corner", fontsize=10, loc="left")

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
