"""The figures of the linear analysis: the frequency responses (gain and phase of every cylinder's pressure) and the
modes' map."""

from __future__ import annotations

import math

import numpy as np

from .report import F_MAX_HZ, F_MIN_HZ, MIN_MODE_HZ, N_FREQUENCIES, SET_NAMES, _record, frequency_grid

PLOT_POINTS_PER_NOTCH = 8  # the figure's grid resolves the comb of the axle lines' delays this finely

MAX_PLOT_POINTS = 20000


def plot_grid(lag_s) -> tuple[np.ndarray, int]:
    """(the frequency response figure's grid, Hz; its step between the CSV's points): log-spaced, every
    ``step``-th point one of :func:`frequency_grid`'s (one evaluation serves both), and fine enough at
    :data:`F_MAX_HZ` to resolve the notches that the delay between the first and the last axle line puts every
    1 / delay Hz (the CSV's 400 points alias them above a few Hz)."""
    delay = float(np.max(lag_s) - np.min(lag_s))
    want = PLOT_POINTS_PER_NOTCH * delay * F_MAX_HZ * math.log(F_MAX_HZ / F_MIN_HZ)
    step = max(1, min(int(math.ceil(want / (N_FREQUENCIES - 1))), MAX_PLOT_POINTS // (N_FREQUENCIES - 1)))
    coarse = frequency_grid()
    fine = np.exp(np.interp(np.arange((N_FREQUENCIES - 1) * step + 1) / step, np.arange(N_FREQUENCIES),
                            np.log(coarse)))
    fine[::step] = coarse
    return fine, step


def _cylinder_styles(labels) -> dict:
    """A hue per axle line, the left cylinder dark and solid, the right light and dashed, so that the two of
    a line read as a pair and a linked pair's identical curves both show."""
    import matplotlib

    n_lines = len(labels) // 2
    if n_lines <= 10:
        cmap = matplotlib.colormaps["tab20"]
        colour = lambda i: cmap(2 * (i // 2) + i % 2)  # noqa: E731
    else:
        cmap = matplotlib.colormaps["viridis"]
        colour = lambda i: cmap((i // 2) / (n_lines - 1))  # noqa: E731
    return {c: dict(color=colour(i), linestyle="-" if i % 2 == 0 else (0, (4, 2)),
                    linewidth=1.4 if i % 2 == 0 else 1.2) for i, c in enumerate(labels)}


def _broken_phase(phase_deg):
    """A wrapped phase (deg) with NaN where it jumps by more than 180 deg, so that the line breaks there."""
    p = np.asarray(phase_deg, dtype=float).copy()
    p[1:][np.abs(np.diff(p)) > 180.0] = np.nan
    return p


def _wrap(deg):
    """Degrees wrapped into [-180, 180)."""
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def _short(name: str, most: int = 3) -> str:
    """A mode's name shortened for a plot label: "wheel hop FL, FR (anti-phase)" -> "wheel hop FL,FR anti", and
    a list of more than ``most`` cylinders cut to its first two and a count ("1L,1R +4")."""
    name = name.replace("first order: ", "").replace("accumulator line", "acc. line")
    words = name.replace(" (anti-phase)", " anti").replace(" (in phase)", " in phase").replace(", ", ",").split(" ")
    for i, word in enumerate(words):
        cylinders = word.split(",")
        if len(cylinders) > most:
            words[i] = f"{','.join(cylinders[:2])} +{len(cylinders) - 2}"
    return " ".join(words)


def _kind(name: str) -> str:
    """What moves in a mode, without which cylinders: "wheel hop", "acc. line", "gas", or the platform's name."""
    short = _short(name)
    for kind in ("wheel hop", "acc. line", "link", "node", "gas"):
        if short.startswith(kind):
            return kind
    return short


def _cluster_label(modes) -> str:
    """One label for modes drawn at one spot: the name of one, "wheel hop x3" for several of a kind, else the
    kinds joined."""
    if len(modes) == 1:
        return _short(modes[0]["name"])
    kinds = list(dict.fromkeys(_kind(m["name"]) for m in modes))
    return f"{kinds[0]} \u00d7{len(modes)}" if len(kinds) == 1 else " / ".join(kinds)


def _clusters(modes, near) -> list:
    """Modes (records, sorted by frequency) grouped where ``near(previous, next)``."""
    out = []
    for m in sorted(modes, key=lambda m: m["frequency_hz"]):
        if out and near(out[-1][-1], m):
            out[-1].append(m)
        else:
            out.append([m])
    return out


def _log_gap(a, b, key):
    return abs(math.log10(max(a[key], 1e-12)) - math.log10(max(b[key], 1e-12)))


def response_figure(f_hz, items, labels, lag_s, modes, title: str, modes_name: str):
    """frequency_response.png from :func:`responses` on ``f_hz``: magnitude (log-log, top) and phase (bottom)
    of each cylinder's pressure per mm of the left track (phase from the track at the cylinder's own axle line,
    ``lag_s`` removed), of heave, roll and pitch per mm of the left track (phase from the track midway between
    the first and the last axle line), and of each pressure per kN of the
    impact force; the oscillatory modes of ``modes`` (records) as thin vertical lines, named on the middle
    panel."""
    from matplotlib.ticker import NullLocator

    from ...io.plots import figure

    by = {stem: x for stem, _, x in items}
    styles = _cylinder_styles(labels)
    fig, axes = figure(15.0, 8.6, 2, 3, sharex=True, height_ratios=(3, 2))
    thin = len(f_hz) > 2 * N_FREQUENCIES  # a comb of notches: thinner lines keep it legible
    width = 0.8 if thin else 1.0
    for i, c in enumerate(labels):
        style = {**styles[c], "linewidth": styles[c]["linewidth"] * width}
        x = by[f"p_{c}_left"]
        axes[0, 0].loglog(f_hz, np.abs(x), label=c, **style)
        axes[1, 0].semilogx(f_hz, _broken_phase(_wrap(np.degrees(np.angle(x)) + 360.0 * f_hz * lag_s[i])), **style)
        y = by[f"p_{c}_force"]
        axes[0, 2].loglog(f_hz, np.abs(y), label=c, **styles[c])
        axes[1, 2].semilogx(f_hz, _broken_phase(np.degrees(np.angle(y))), **styles[c])
    # the platform's phase from the track midway between the first and last line: the delays' common part
    # removed, what is left flips by 180 deg at the notches instead of winding
    centre_s = 0.5 * (float(np.min(lag_s)) + float(np.max(lag_s)))
    for stem, unit, colour in (("heave", "mm/mm", "#1f77b4"), ("roll", "mrad/mm", "#d62728"),
                               ("pitch", "mrad/mm", "#2ca02c")):
        x = by[f"{stem}_left"]
        axes[0, 1].loglog(f_hz, np.abs(x), color=colour, linewidth=1.3 * width, label=f"{stem} [{unit}]")
        axes[1, 1].semilogx(f_hz, _broken_phase(_wrap(np.degrees(np.angle(x)) + 360.0 * f_hz * centre_s)),
                            color=colour, linewidth=0.9 * width)

    axes[0, 0].set_title("cylinder pressure per mm of the left track")
    axes[0, 1].set_title("platform motion per mm of the left track")
    axes[0, 2].set_title("cylinder pressure per kN of the impact force")
    axes[0, 0].set_ylabel("|pressure / left track| [bar/mm]")
    axes[0, 1].set_ylabel("|heave| [mm/mm], |roll|, |pitch| [mrad/mm]")
    axes[0, 2].set_ylabel("|pressure / force| [bar/kN]")
    axes[1, 0].set_ylabel("phase from the track at the\ncylinder's own axle line [deg]")
    axes[1, 1].set_ylabel("phase from the track midway between\nthe first and last axle line [deg]")
    axes[1, 2].set_ylabel("phase from the force [deg]")
    osc = [m for m in map(_record, modes) if m["eigenvalue_imag_per_s"] > 0 and f_hz[0] <= m["frequency_hz"] <= f_hz[-1]]
    for ax in axes[0]:
        peak = max(np.nanmax(line.get_ydata()) for line in ax.get_lines())
        # five decades below the peak; above it room for the modes' names on the middle panel
        ax.set_ylim(peak * 1e-5, peak * (40 if ax is axes[0, 1] else 4))
        for m in osc:
            ax.axvline(m["frequency_hz"], color="0.6", linewidth=0.6, zorder=0)
        ax.yaxis.set_minor_locator(NullLocator())  # decades suffice over five of them, and ticks cost draw time
        ax.grid(True, which="major", alpha=0.35)
        ax.grid(True, which="minor", axis="x", alpha=0.12, linewidth=0.5)
        ax.legend(fontsize=8, ncol=2 if len(labels) > 4 and ax is not axes[0, 1] else 1, loc="lower left",
                  framealpha=0.9)
    # names at the top of the middle panel, modes within 15 % of each other under one name
    for group in _clusters(osc, lambda a, b: b["frequency_hz"] <= a["frequency_hz"] * 1.15):
        freq = float(np.exp(np.mean([math.log(m["frequency_hz"]) for m in group])))
        axes[0, 1].text(freq, 0.985, _cluster_label(group) + " ", transform=axes[0, 1].get_xaxis_transform(),
                        rotation=90, va="top", ha="right", fontsize=7, color="0.25")
    for ax in axes[1]:
        ax.set_ylim(-185, 185)
        ax.set_yticks(range(-180, 181, 90))
        ax.set_xlabel("frequency [Hz]")
        ax.grid(True, which="major", alpha=0.35)
        ax.grid(True, which="minor", alpha=0.12, linewidth=0.5)
    axes[0, 0].set_xlim(f_hz[0], f_hz[-1])
    fig.suptitle(f"{title}\nlinear model at rest, {modes_name}; grey lines: its oscillatory modes", fontsize=10)
    return fig

_PART_KINDS = (("heave", "heave", "#1f77b4"), ("roll", "roll", "#d62728"), ("pitch", "pitch", "#2ca02c"),
               ("wheel", "wheels", "#8c564b"), ("line", "accumulator lines", "#ff7f0e"),
               ("link", "links", "#9467bd"), ("node", "nodes", "#7f7f7f"), ("gas", "gas", "#17becf"))

# (modes.json key, colour, marker, filled, label offset in points): connected above right, isolated below left
_SETS = (("accumulator_connected", "#1f77b4", "o", True, (5, 5)),
         ("accumulator_isolated", "#e6550d", "s", True, (-5, -6)),
         ("accumulator_connected_on_road", "#1f77b4", "^", False, None))


def modes_figure(doc: dict, title: str):
    """modes.png from modes.json's content: damping ratio against natural frequency of every listed mode
    (connected and isolated, labelled; connected on the road, open markers), and the energy shares of the
    connected modes between :data:`F_MIN_HZ` and :data:`F_MAX_HZ`, summed by kind of part, as stacked bars."""
    from ...io.plots import figure

    fig, (ax, bars) = figure(15.5, 7.0, 1, 2, width_ratios=(1.2, 1))
    for key, colour, marker, filled, offset in _SETS:
        modes = doc.get(key)
        if not modes:
            continue
        f = np.array([m["frequency_hz"] for m in modes])
        z = np.clip(np.array([m["damping_ratio"] for m in modes]), 1e-4, None)
        ax.scatter(f, z, s=34 if filled else 40, marker=marker, color=colour if filled else "none",
                   edgecolors=colour, linewidths=1.2, label=f"{SET_NAMES[key]} ({len(modes)})", zorder=3)
        if offset is None:
            continue
        near = lambda a, b: _log_gap(a, b, "frequency_hz") < 0.06 and _log_gap(a, b, "damping_ratio") < 0.12  # noqa: E731
        for group in _clusters(modes, near):
            m = group[0]
            ax.annotate(_cluster_label(group), (m["frequency_hz"], max(m["damping_ratio"], 1e-4)), xytext=offset,
                        textcoords="offset points", fontsize=7, color=colour,
                        va="bottom" if offset[1] > 0 else "top", ha="left" if offset[0] > 0 else "right")
    ax.set_xscale("log")
    ax.set_yscale("log")
    low = min([m["damping_ratio"] for key, *_ in _SETS for m in doc.get(key) or []] + [1.0])
    ax.set_ylim(max(low, 1e-4) / 3, 3.0)
    every_f = [m["frequency_hz"] for key, *_ in _SETS for m in doc.get(key) or []]
    ax.set_xlim(min(every_f + [F_MIN_HZ]) / 2, max(every_f + [F_MAX_HZ]) * 2.5)
    ax.set_xlabel("natural frequency |lambda| / 2 pi [Hz]")
    ax.set_ylabel("damping ratio -Re(lambda) / |lambda| [-]")
    ax.grid(True, which="major", alpha=0.35)
    ax.grid(True, which="minor", alpha=0.12)
    neutral = doc.get("neutral", {})
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=1, frameon=False,
              title=f"not shown: neutral modes below {MIN_MODE_HZ:g} Hz ("
              + ", ".join(f"{v} {k.replace('accumulator_', '').replace('_', ' ')}" for k, v in neutral.items()) + ")",
              title_fontsize=7.5)
    ax.set_title("modes at rest (first-order modes at damping ratio 1)")

    shown = [m for m in doc.get("accumulator_connected", []) if F_MIN_HZ <= m["frequency_hz"] <= F_MAX_HZ]
    x = np.arange(len(shown))
    bottom = np.zeros(len(shown))
    for kind, label, colour in _PART_KINDS:
        share = np.array([sum(v for p, v in m["shares"].items() if p.split()[0] == kind) for m in shown])
        if np.any(share > 0):
            bars.bar(x, share, bottom=bottom, color=colour, label=label, width=0.8)
            bottom += share
    bars.set_xticks(x, [f"{m['frequency_hz']:.3g} Hz  {_short(m['name'])}" for m in shown], rotation=55,
                    ha="right", fontsize=7, rotation_mode="anchor")
    bars.set_ylim(0, 1.0)
    bars.set_ylabel("share of the mode's kinetic energy\n(first order: of its scaled state) [-]")
    bars.set_title(f"accumulators connected: modes {F_MIN_HZ:g} to {F_MAX_HZ:g} Hz by part")
    bars.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle(title, fontsize=10)
    return fig
