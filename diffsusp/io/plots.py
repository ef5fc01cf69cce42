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


def _segment_spans(trace, segment_ends_m):
    """(start, end) times of every route segment from the trace's distance ``route_s_m``, for shading; the last
    segment runs to the end of the trace (it goes on)."""
    t, s = np.asarray(trace["t_s"], dtype=float), np.asarray(trace["route_s_m"], dtype=float)
    ends = [float(t[np.searchsorted(s, e)]) if e <= s[-1] else float(t[-1]) for e in segment_ends_m[:-1]]
    starts = [float(t[0])] + ends
    return list(zip(starts, ends + [float(t[-1])]))


def _stability_panels(ax_a, ax_g, trace, metrics, limit_deg):
    """The support's smallest stability angle against time with its limit and its minimum marked, and each
    group's load over its static load (docs/model.md section 10)."""
    t = np.asarray(trace["t_s"], dtype=float)
    angle = np.asarray(trace["stability_angle_deg"], dtype=float)
    ax_a.plot(t, angle, color="#444444", linewidth=1.4, label="smallest stability angle of the support")
    if limit_deg is not None:
        ax_a.axhline(limit_deg, color="#d62728", linewidth=1.0, linestyle="--", label=f"limit {limit_deg:g} deg")
    low = _value(metrics, "min_stability_angle_deg")
    at = _value(metrics, "min_stability_time_s")
    if low is not None and at is not None:
        ax_a.plot([at], [low], "v", color="#d62728", markersize=7, label=f"minimum {low:.1f} deg at {at:.1f} s")
    ax_a.set_ylabel("stability angle [deg]")
    ax_a.set_title("stability angle of the support (the resultant's ground point inside the polygon of the groups' "
                   "load centres)", fontsize=10, loc="left")
    loads = np.asarray(trace["group_load_fraction"], dtype=float)
    lows = np.asarray(metrics.get("min_group_load_fraction", np.full(loads.shape[1], np.nan)), dtype=float)
    for g in range(loads.shape[1]):
        ax_g.plot(t, loads[:, g], color=_GROUP_COLOURS[g % len(_GROUP_COLOURS)], linewidth=1.3,
                  label=f"G{g + 1}  (min {lows[g]:.3f})")
    ax_g.axhline(1.0, color="0.35", linewidth=0.8, linestyle=":", label="static load")
    ax_g.set_ylabel("group load / static [-]")
    ax_g.set_title("each hydraulic group's load (its tyres' vertical forces) over its static load", fontsize=10,
                   loc="left")


def plot_simulation(trace, metrics, path, title="diffsusp simulation", *, impact_time_s=None,
                    impact_duration_s=0.0, window_from_s=5.0, groups=None, segment_ends_m=None,
                    stability_limit_deg=None, fmt="png", dpi=130):
    """Write the figure of a run to ``path``: cylinder pressure per cylinder (bar) and platform height (mm);
    with stability in the trace (a run with ``Options.support``) also the support's stability angle and the
    groups' loads; on a route (``segment_ends_m``: each segment's end, m along it) its segments shaded.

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

    stable = "stability_angle_deg" in trace
    if stable:
        fig, (ax_p, ax_z, ax_a, ax_g) = figure(11.5, 10.5, 4, 1, sharex=True, height_ratios=(3, 2, 2, 2))
        _stability_panels(ax_a, ax_g, trace, metrics, stability_limit_deg)
        axes = (ax_p, ax_z, ax_a, ax_g)
    else:
        fig, (ax_p, ax_z) = figure(11.5, 6.6, 2, 1, sharex=True, height_ratios=(3, 2))
        axes = (ax_p, ax_z)
    fig.suptitle(title, fontsize=12)
    if segment_ends_m is not None and "route_s_m" in trace and t.size:
        for k, (a, b) in enumerate(_segment_spans(trace, segment_ends_m)):
            for ax in axes:
                if k % 2:
                    ax.axvspan(a, b, color="#1f77b4", alpha=0.06, linewidth=0)
            ax_p.text(0.5 * (a + b), 0.98, f"segment {k + 1}", ha="center", va="top", fontsize=8, color="0.3",
                      transform=ax_p.get_xaxis_transform())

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
    axes[-1].set_xlabel("time [s]")
    ax_z.set_title("platform height relative to the static position"
                   + (" above the route's ground under the centre of gravity" if "route_s_m" in trace else ""),
                   fontsize=10, loc="left")

    has_impact = impact_time_s is not None and 0.0 <= impact_time_s <= t_end
    for ax in axes:
        ax.grid(True, which="major", alpha=0.35)
        from matplotlib.ticker import AutoMinorLocator

        for axis in (ax.xaxis, ax.yaxis):  # one minor line between majors: matplotlib's default four cost
            axis.set_minor_locator(AutoMinorLocator(2))  # half the figure's drawing time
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
    for ax in axes:  # outside the axes: the traces stay visible
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8.5, framealpha=0.9)

    fig.savefig(path, format=fmt, dpi=dpi)
    return path


def plot_route(route, trace, path, title="the route", fmt="png", dpi=130):
    """Write the route's figure to ``path``: its centre line's height and grade, its cross-slope, curvature and
    the speed driven, against distance along it (docs/model.md section 10). ``route``: a
    :class:`diffsusp.core.route.Route`; ``trace``: the run's (its ``route_s_m`` and ``speed_kmh``)."""
    from ..core import route as RT

    s_run = np.asarray(trace["route_s_m"], dtype=float)
    ends = np.cumsum(np.asarray(route.length_m, dtype=float))
    s = np.linspace(0.0, max(float(ends[-1]), float(s_run.max(initial=0.0))), 1200)
    z, grade, cross, _ = (np.asarray(v, dtype=float) for v in RT.surface(route, s))
    kappa = np.asarray(RT.curvature(route, s), dtype=float)

    fig, axes = figure(10.0, 8.0, 4, 1, sharex=True)
    fig.suptitle(title, fontsize=12)
    ax_z, ax_c, ax_k, ax_v = axes
    ax_z.plot(s, z, color="#444444", lw=1.4, label="height of the centre line")
    ax_z.set_ylabel("height [m]")
    twin = ax_z.twinx()
    twin.plot(s, 100 * grade, color="#1f77b4", lw=1.0, ls="--", label="grade")
    twin.set_ylabel("grade [%]", color="#1f77b4")
    ax_z.set_title("height and grade (+ uphill)", fontsize=10, loc="left")
    ax_c.plot(s, 100 * cross, color="#2ca02c", lw=1.4)
    ax_c.set_ylabel("cross-slope [%]")
    ax_c.set_title("cross-slope (+ raises the left side)", fontsize=10, loc="left")
    ax_k.plot(s, 1e3 * kappa, color="#ff7f0e", lw=1.4)
    ax_k.set_ylabel("curvature [1/km]")
    ax_k.set_title("curvature (+ turning left; the radius is its inverse)", fontsize=10, loc="left")
    ax_v.plot(s_run, np.asarray(trace["speed_kmh"], dtype=float), color="#7b3294", lw=1.4)
    ax_v.set_ylabel("speed [km/h]")
    ax_v.set_xlabel("distance of the front line along the route [m]")
    ax_v.set_title(f"speed driven (the run covers {float(s_run.max(initial=0.0)):.1f} m)", fontsize=10, loc="left")
    for ax in axes:
        ax.grid(True, alpha=0.35)
        for e in ends[:-1]:
            ax.axvline(e, color="0.5", lw=0.8, ls=":")
    fig.savefig(path, format=fmt, dpi=dpi)
    return path


def plot_lift(trace, metrics, events, path, mode="compensated", title="lift and lower events", fmt="png", dpi=130,
              groups=None):
    """Write the events' figure to ``path`` (docs/model.md section 11): the commanded and the reached height, the
    platform's attitude, each valve section's flow and each group's pressure against time, the 2/2 valves' shut
    intervals shaded (``mode`` isolated or compensated) and the reconnection's step and surge marked.
    ``events``: (start, end) of each event, s; ``groups``: the cylinders of each group (one pressure drawn a
    group: its first cylinder's)."""
    t = np.asarray(trace["t_s"], dtype=float)
    command = np.asarray(trace["height_command_mm"], dtype=float)
    reached = np.asarray(trace["height_mm"], dtype=float) + command  # height_mm is measured from the command
    flows = np.asarray(trace["valve_flow_L_per_min"], dtype=float)
    p = np.asarray(trace["pressure_bar"], dtype=float)
    groups = groups or tuple((i,) for i in range(p.shape[1]))
    fig, axes = figure(10.0, 9.0, 4, 1, sharex=True)
    fig.suptitle(title, fontsize=12)
    ax_h, ax_a, ax_q, ax_p = axes
    ax_h.plot(t, command, color="0.4", lw=1.2, ls="--", label="commanded")
    ax_h.plot(t, reached, color="#1f77b4", lw=1.4, label="platform (heave above its start)")
    ax_h.set_ylabel("height [mm]")
    err = _value(metrics, "event_height_error_mm")
    ax_h.set_title("height" + (f" (largest error against the command {err:.2f} mm)" if err is not None else ""),
                   fontsize=10, loc="left")
    ax_a.plot(t, np.asarray(trace["roll_mrad"], dtype=float), color="#2ca02c", lw=1.3, label="roll (> 0 lifts the left)")
    ax_a.plot(t, np.asarray(trace["pitch_mrad"], dtype=float), color="#d62728", lw=1.3, ls="--",
              label="pitch (> 0 lifts the rear)")
    ax_a.set_ylabel("attitude [mrad]")
    att = _value(metrics, "event_attitude_error_mrad")
    ax_a.set_title("attitude" + (f" (largest change in an event's window {att:.3f} mrad)" if att is not None else ""),
                   fontsize=10, loc="left")
    for g in range(flows.shape[1]):
        ax_q.plot(t, flows[:, g], color=_GROUP_COLOURS[g % len(_GROUP_COLOURS)], lw=1.3, label=f"G{g + 1}")
    ax_q.set_ylabel("valve flow [L/min]")
    ax_q.set_title("each group's valve section (+ into the group)", fontsize=10, loc="left")
    steps = np.asarray(metrics.get("reconnect_step_bar", np.zeros(p.shape[1])), dtype=float)
    surges = np.asarray(metrics.get("reconnect_surge_bar", np.zeros(p.shape[1])), dtype=float)
    for g, members in enumerate(groups):
        i = members[0]
        ax_p.plot(t, p[:, i], color=_GROUP_COLOURS[g % len(_GROUP_COLOURS)], lw=1.3,
                  label=f"G{g + 1}  (step {steps[i]:+.2f} bar, surge {surges[i]:.2f} bar)")
    ax_p.set_ylabel("pressure [bar]")
    ax_p.set_xlabel("time [s]")
    ax_p.set_title("each group's pressure; at the dotted line the 2/2 valves reopen", fontsize=10, loc="left")
    for start, end in events:
        for ax in axes:
            if mode != "connected":
                ax.axvspan(start, end, color="#ffcc80", alpha=0.35, lw=0,
                           label="2/2 valves shut" if ax is ax_h and start == events[0][0] else None)
            ax.axvline(end, color="0.3", lw=0.9, ls=":")
    for ax in axes:
        ax.grid(True, alpha=0.35)
        ax.legend(fontsize=8, loc="best")
    fig.savefig(path, format=fmt, dpi=dpi)
    return path
