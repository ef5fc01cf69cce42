"""The plan view of a multi-axle layout: cylinders coloured by hydraulic group, the groups' load centres, the
support polygon, the CG and the static stability angle of each side (:mod:`diffsusp.layout`).

Returns a matplotlib ``Figure`` drawn without pyplot (:func:`diffsusp.io.plots.figure`); the caller saves it.
"""

from __future__ import annotations

import numpy as np

from ..core import layout as L
from .plots import figure

_GROUP_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf",
                  "#bcbd22", "#7f7f7f")


def _colour(g: int) -> str:
    return _GROUP_COLOURS[g % len(_GROUP_COLOURS)]


def _side_text_alignment(normal):
    """Text alignment that puts a label beside a polygon side, on the side its unit ``normal`` points to."""
    nx, ny = normal
    ha = "left" if nx > 0.35 else "right" if nx < -0.35 else "center"
    va = "bottom" if ny > 0.35 else "top" if ny < -0.35 else "center"
    return ha, va


def plan_view(axle_x_m, track_m: float, groups, cg_xy, labels, cg_z_m: float | None = None, title: str = "",
              resultant=None, limit_deg: float | None = None):
    """Plan view of a layout, seen from above: x forward to the right, y left upwards (ISO 8855), in m.

    axle_x_m: (N,) x of the axle lines (m); track_m: track (m); groups: tuples of 0-based cylinder indices;
    cg_xy: the CG's plan position (x, y) in m; labels: the 2N cylinder labels in cylinder order
    (``params.cylinder_labels``); cg_z_m: the CG height (m): when given, each side of the support polygon is
    marked with the tilt (degrees) and the distance (m) at which the CG passes over it, the smallest in red.
    Groups whose centres span no polygon (fewer than three, or collinear) are drawn without one, and the
    title says so. resultant: (x, y, angle) over a run (m, m, deg: the resultant's ground point P and the
    support's smallest stability angle, docs/model.md section 10): drawn as P's track with its closest approach
    marked; limit_deg (with cg_z_m): the inner polygon of the points whose stability angle is that limit.
    Returns the Figure.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon

    axle_x = np.asarray(axle_x_m, dtype=float).reshape(-1)
    x, y = L.cylinder_positions(axle_x, track_m)
    labels = list(labels)
    if len(labels) != x.size:
        raise ValueError(f"{len(labels)} labels for {x.size} cylinders")
    centres = L.group_centres(axle_x, track_m, groups)
    group_of = np.full(x.size, -1)
    for g, members in enumerate(groups):
        group_of[list(members)] = g
    cg = np.asarray(cg_xy, dtype=float).reshape(2)

    half = 0.5 * float(track_m)
    span_x = max(float(axle_x.max() - axle_x.min()), float(track_m))
    pad = 0.18 * float(track_m) + 0.04 * span_x  # room for the labels outside the cylinders and the polygon
    x_lo, x_hi = min(float(axle_x.min()), cg[0]) - 2.5 * pad, max(float(axle_x.max()), cg[0]) + 2.5 * pad
    y_lo, y_hi = min(-half, cg[1]) - 1.7 * pad, max(half, cg[1]) + 1.7 * pad
    # an 11-inch figure keeps about 8 inches for the axes beside the legend; equal scales fix their height
    height = float(np.clip(8.0 * (y_hi - y_lo) / (x_hi - x_lo) + 1.4, 3.4, 8.5))
    fig, ax = figure(11.0, height)
    small = 8.5 if axle_x.size <= 6 else 7.0  # 24 labels stay apart at this size on an 11-inch figure

    for k, xk in enumerate(axle_x):  # axle lines, numbered below the right cylinder's label
        ax.plot([xk, xk], [-half, half], color="0.55", lw=1.0, zorder=1)
        ax.text(xk, y_lo + 0.1 * pad, f"line {k + 1}" if axle_x.size <= 6 else f"{k + 1}", ha="center",
                va="bottom", fontsize=small - 0.5, color="0.4")

    for i in range(x.size):
        colour = _colour(group_of[i]) if group_of[i] >= 0 else "0.6"
        ax.plot(x[i], y[i], "o", ms=8, color=colour, mec="k", mew=0.6, zorder=4)
        left = y[i] > 0  # left labels above the left row, right labels below the right row
        ax.annotate(labels[i], (x[i], y[i]), xytext=(0, 9 if left else -9), textcoords="offset points",
                    ha="center", va="bottom" if left else "top", fontsize=small, zorder=5)

    handles = []
    for g, members in enumerate(groups):
        ax.plot(*centres[g], "D", ms=13, mfc="none", mec=_colour(g), mew=2.0, zorder=3)
        names = [labels[i] for i in members]
        text = ", ".join(names) if len(names) <= 4 else f"{names[0]} .. {names[-1]}, {len(names)} cylinders"
        handles.append(Line2D([], [], marker="o", color=_colour(g), mec="k", mew=0.6, ls="",
                              label=f"group {g + 1}: {text}"))
    handles.append(Line2D([], [], marker="D", mfc="none", mec="0.3", mew=2.0, ms=9, ls="",
                          label="group load centre"))

    note = ""
    if len(groups) < 3 or L.collinear(centres):
        note = "no support polygon (fewer than three groups, or collinear centres)"
    else:
        order = L.hull_order(centres)
        poly = centres[order]
        ax.add_patch(Polygon(poly, closed=True, facecolor="#999999", alpha=0.12, edgecolor="none", zorder=0))
        ax.add_patch(Polygon(poly, closed=True, fill=False, edgecolor="k", lw=1.4, ls="--", zorder=2))
        handles.append(Line2D([], [], color="k", lw=1.4, ls="--", label="support polygon"))
        if cg_z_m is not None:
            st = L.stability_angles(poly, cg, cg_z_m, vertex_groups=order)
            for k in range(len(poly)):
                mid = 0.5 * (poly[k] + poly[(k + 1) % len(poly)])
                normal = st.outward_xy[k] if st.distance_m[k] >= 0 else -st.outward_xy[k]  # away from the CG
                on_row = abs(normal[1]) > 0.9 and abs(abs(mid[1]) - half) < 0.05 * float(track_m)
                gap = 6.0 + (1.3 * small + 8.0 if on_row else 0.0)  # points; a side along a row clears its labels
                ha, va = _side_text_alignment(normal)
                weakest = k == st.weakest
                ax.annotate(f"{st.angle_deg[k]:.1f}°\n{st.distance_m[k]:.2f} m", mid, xytext=gap * normal,
                            textcoords="offset points", ha=ha, va=va, fontsize=small,
                            color="#c00000" if weakest else "k", fontweight="bold" if weakest else "normal",
                            zorder=6, bbox=dict(boxstyle="round,pad=0.2", facecolor="white", edgecolor="none",
                                                alpha=0.8))
            note = ("CG OUTSIDE the support polygon: " if st.min_distance_m < 0 else "") + (
                    f"smallest stability angle {st.min_angle_deg:.1f}° towards the {st.direction} "
                    f"(CG height {cg_z_m:g} m)")
            handles.append(Line2D([], [], ls="", label="side: tilt angle [°] / CG distance [m]"))
            if limit_deg is not None:
                inner = L.inner_polygon(poly, float(cg_z_m) * np.tan(np.radians(limit_deg)))
                if len(inner) >= 3:
                    ax.add_patch(Polygon(inner, closed=True, fill=False, edgecolor="#c00000", lw=1.0, ls=":",
                                         zorder=2))
                handles.append(Line2D([], [], color="#c00000", lw=1.0, ls=":",
                                      label=f"stability angle {limit_deg:g}° (the limit)"
                                      + ("" if len(inner) >= 3 else ": no point inside reaches it")))
        if resultant is not None:
            px, py, angle = (np.asarray(v, dtype=float) for v in resultant)
            ax.plot(px, py, color="#7b3294", lw=1.2, zorder=6)
            k = int(np.argmin(angle))
            ax.plot(px[k], py[k], "v", ms=9, color="#7b3294", mec="k", mew=0.6, zorder=9)
            handles.append(Line2D([], [], color="#7b3294", lw=1.2, label="P over the run (resultant's ground point)"))
            handles.append(Line2D([], [], marker="v", color="#7b3294", mec="k", mew=0.6, ls="", ms=8,
                                  label=f"closest approach: {angle[k]:.1f}°"))

    ax.plot(*cg, "o", ms=11, mfc="white", mec="k", mew=1.5, zorder=7)
    ax.plot(*cg, "+", ms=11, color="k", mew=1.5, zorder=8)
    handles.append(Line2D([], [], marker="o", mfc="white", mec="k", mew=1.5, ms=9, ls="",
                          label=f"CG ({cg[0]:g}, {cg[1]:g}) m"))

    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(y_lo, y_hi)
    ax.set_aspect("equal", adjustable="box")  # true angles and distances on the drawing
    ax.set_xlabel("x, forward [m]")
    ax.set_ylabel("y, left [m]")
    ax.grid(True, alpha=0.3)
    heading = title or f"plan view: {axle_x.size} axle lines, {len(groups)} groups (ISO 8855, seen from above)"
    ax.set_title(heading + (f"\n{note}" if note else ""), fontsize=10, loc="left")
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8,
              framealpha=0.9)
    return fig
