"""The figures of the paper's study (:mod:`diffsusp.studies.paper.study`), drawn from its tables as read back from disk.

Each function takes the columns of ``sweeps.csv`` and ``traces.csv`` (:func:`diffsusp.studies.paper.study.read_csv`) and
returns a matplotlib Figure; every plotted line carries a ``gid`` naming the rows it shows, so a test can
find it and compare its numbers with the files. :func:`draw` makes all of them, by file name.
"""

from __future__ import annotations

import numpy as np

from ...io.plots import figure
from ...units import BAR, P_ATM
from .report import in_order, road_name, select
from .section import HEIGHT_LIMIT_MM, IMPACT_LIMIT_BAR, PAPER_REPORTED

FIGURES = ("fig11_volume_sweep.png", "fig12_precharge_sweep.png", "sweep_summary.png", "fig16_pressure_off_on.png",
           "fig17_height_off_on.png", "impact_flat_road.png", "degeneracy.png")


def draw(traces: dict, sweeps: dict, corner: str, cfg: dict, stage_list) -> dict:
    """Every figure of the study, by file name (in :data:`FIGURES` order); ``stage_list`` gives the titles."""
    titles = {s.name: s.title for s in stage_list}
    return {
        "fig11_volume_sweep.png": plot_sweep_traces(traces, sweeps, "volume", corner, cfg, titles["volume"],
                                                    "viridis"),
        "fig12_precharge_sweep.png": plot_sweep_traces(traces, sweeps, "precharge", corner, cfg,
                                                       titles["precharge"], "plasma"),
        "sweep_summary.png": plot_summary(sweeps, corner, cfg),
        "fig16_pressure_off_on.png": plot_off_on(traces, sweeps, "pressure", corner, cfg),
        "fig17_height_off_on.png": plot_off_on(traces, sweeps, "height", corner, cfg),
        "impact_flat_road.png": plot_flat_impact(traces, sweeps, corner, cfg),
        "degeneracy.png": plot_degeneracy(sweeps, corner, cfg),
    }


def _figure(w, h, rows=1, cols=1, **kw):
    return figure(w, h, rows, cols, squeeze=False, **kw)


def _grid(ax):
    ax.grid(True, which="major", alpha=0.35)
    ax.minorticks_on()
    ax.grid(True, which="minor", alpha=0.12)


def _impact_marks(ax, cfg, t_end):
    imp = cfg["impact"]
    if imp["force_N"] != 0 and 0 <= imp["time_s"] <= t_end:
        ax.axvspan(imp["time_s"], imp["time_s"] + imp["duration_s"], color="#7b3294", alpha=0.15, linewidth=0)
        ax.axvline(imp["time_s"], color="#7b3294", linewidth=0.9, linestyle="--")


def _band_of(sweeps, stage, design, corner, road="0"):
    t = select(sweeps, stage=stage, design=design)
    if road == "flat":
        return float(t[f"pressure_band_{corner}_bar"][t["road"] == "flat"][0])
    return float(t[f"pressure_band_{corner}_bar"][t["road"] != "flat"][0])


def plot_sweep_traces(traces: dict, sweeps: dict, stage: str, corner: str, cfg: dict, title: str, cmap: str):
    """The paper's Figs. 11-12: pressure of one cylinder against time on road 0, one colour per design,
    with a zoom on the impact. Lines carry ``gid = "<stage>|<design>"``."""
    import matplotlib

    t = select(traces, stage=stage, road="0")
    designs = in_order(list(t["design"]))
    colours = matplotlib.colormaps[cmap](np.linspace(0.0, 0.85, len(designs)))
    fig, ax = _figure(12.0, 7.4, 2, 1, height_ratios=(3, 2))
    ax_full, ax_zoom = ax[0, 0], ax[1, 0]
    imp = cfg["impact"]
    t_end = float(np.max(t["t_s"]))
    zoom = (max(0.0, imp["time_s"] - 1.0), min(t_end, imp["time_s"] + 2.0))
    for colour, label in zip(colours, designs):
        d = select(t, design=label)
        band = _band_of(sweeps, stage, label, corner)
        for a in (ax_full, ax_zoom):
            (line,) = a.plot(d["t_s"], d[f"p_{corner}_bar"], color=colour, linewidth=1.0,
                             label=f"{label}  (band {band:.1f} bar)" if a is ax_full else None)
            line.set_gid(f"{stage}|{label}")
    ax_full.set_title(f"{title}: cylinder {corner}, road 0", loc="left", fontsize=10)
    ax_zoom.set_xlim(*zoom)
    ax_zoom.set_title(f"around the {imp['force_N']:g} N impact at {imp['time_s']:g} s", loc="left", fontsize=10)
    for a in (ax_full, ax_zoom):
        _grid(a)
        _impact_marks(a, cfg, t_end)
        a.set_ylabel(f"pressure {corner} [bar]")
    ax_full.set_xlim(0, t_end)
    ax_zoom.set_xlabel("time [s]")
    ax_full.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8.5, title="V0 at p0 (band t >= 5 s)",
                   title_fontsize=8.5)
    fig.suptitle(_scenario(cfg), fontsize=11)
    return fig


_IN_TITLE = {("road", "class"), ("road", "speed_kmh"), ("road", "kind"), ("road", "profile_csv"),
             ("accumulator", "orifice_mm"), ("accumulator", "volume_L"), ("accumulator", "precharge_bar"),
             ("solver", "duration_s"), ("solver", "method")}


def _scenario(cfg) -> str:
    """One line for the figure titles: road, speed, orifice, duration, method and every other config key
    that differs from the default vehicle."""
    from ...setup import config as C

    road, acc = cfg["road"], cfg["accumulator"]
    base = C.defaults()
    changed = [f"{sec}.{k} = {v:g}" if isinstance(v, float) else f"{sec}.{k} = {v}"
               for sec in cfg for k, v in cfg[sec].items()
               if (sec, k) not in _IN_TITLE and sec in base and base[sec].get(k) != v]
    return (f"{road_name(cfg, False)} at {road['speed_kmh']:g} km/h, orifice {acc['orifice_mm']:g} mm, "
            f"{cfg['solver']['duration_s']:g} s, {cfg['solver']['method']}"
            + (f"; {', '.join(changed)}" if changed else ""))


def plot_summary(sweeps: dict, corner: str, cfg: dict):
    """Pressure band, impact pressure and height change against the swept parameter: every road (dots),
    the median (line) and the min-max range (shaded), the accumulator-off median and the criteria.
    Median lines carry ``gid = "<stage>|median|<metric column>"``."""
    metrics = [(f"pressure_band_{corner}_bar", f"pressure band {corner} [bar]", None, None),
               (f"impact_pressure_{corner}_bar", f"impact pressure {corner} [bar]", IMPACT_LIMIT_BAR,
                f"criterion <= {IMPACT_LIMIT_BAR:g} bar"),
               ("height_change_mm", "platform height change [mm]", HEIGHT_LIMIT_MM,
                f"criterion < {HEIGHT_LIMIT_MM:g} mm")]
    panels = [("volume", "volume_L", "accumulator volume V0 [L]", PAPER_REPORTED["best_volume_L"]),
              ("precharge", "precharge_bar", "precharge p0 [bar]", PAPER_REPORTED["best_precharge_bar"])]
    fig, ax = _figure(12.5, 10.0, 3, 2, sharey="row")
    off = select(sweeps, stage="offon", accumulator="off")
    off = {k: v[off["road"] != "flat"] for k, v in off.items()}
    for col, (stage, xkey, xlabel, paper_choice) in enumerate(panels):
        t = select(sweeps, stage=stage)
        t = {k: v[t["road"] != "flat"] for k, v in t.items()}
        xs = np.array(sorted(set(t[xkey].tolist())))
        for row, (key, ylabel, limit, limit_text) in enumerate(metrics):
            a = ax[row, col]
            per = [t[key][t[xkey] == x] for x in xs]
            a.fill_between(xs, [np.min(v) for v in per], [np.max(v) for v in per], color="#1f77b4", alpha=0.15,
                           linewidth=0, label="min-max over roads")
            a.scatter(np.repeat(xs, [len(v) for v in per]), np.concatenate(per), s=9, color="#1f77b4", alpha=0.45,
                      linewidth=0, label="one road")
            (line,) = a.plot(xs, [np.median(v) for v in per], "o-", color="#1f77b4", linewidth=1.8, markersize=4,
                             label="median over roads")
            line.set_gid(f"{stage}|median|{key}")
            a.axhline(float(np.median(off[key])), color="#d62728", linestyle="--", linewidth=1.2,
                      label="accumulator off (median)")
            if limit is not None:
                a.axhline(limit, color="k", linestyle="-.", linewidth=1.2, label=limit_text)
            if row == 0:
                a.axhline(PAPER_REPORTED["band_on_simulation_bar"], color="0.4", linestyle=":", linewidth=1.2,
                          label="paper: within 5 bar at 0.75 L, 30 bar")
            a.axvline(paper_choice, color="0.5", linestyle=":", linewidth=1.0)
            a.set_ylim(bottom=0)
            _grid(a)
            if col == 0:
                a.set_ylabel(ylabel)
            if row == 2:
                a.set_xlabel(xlabel)
            if col == 1:
                a.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
        other = "precharge" if stage == "volume" else "volume"
        fixed = t["precharge_bar" if stage == "volume" else "volume_L"][0]
        ax[0, col].set_title(f"{stage} sweep at {other} {fixed:g} {'bar' if stage == 'volume' else 'L'} "
                             f"(dotted: the paper's choice)", loc="left", fontsize=10)
    n = len(set(off["road_seed"].tolist()))
    fig.suptitle(f"{_scenario(cfg)}; {n} roads", fontsize=11)
    return fig


def plot_off_on(traces: dict, sweeps: dict, quantity: str, corner: str, cfg: dict):
    """The paper's Fig. 16 (quantity "pressure": cylinder ``corner``) or Fig. 17 ("height": platform),
    (a) accumulator off, (b) on, road 0, same axes. Lines carry ``gid = "offon|<design>"``."""
    t = select(traces, stage="offon", road="0")
    designs = in_order(list(t["design"]))
    col = f"p_{corner}_bar" if quantity == "pressure" else "height_mm"
    ylabel = f"pressure {corner} [bar]" if quantity == "pressure" else "platform height [mm]"
    fig, ax = _figure(12.0, 6.8, 2, 1, sharex=True, sharey=True)
    t_end = float(np.max(t["t_s"]))
    for a, label, letter in zip(ax[:, 0], designs, "ab"):
        d = select(t, design=label)
        s = select(sweeps, stage="offon", design=label)
        s = {k: v[s["road"] != "flat"][0] for k, v in s.items()}
        if quantity == "pressure":
            note = (f"band {s[f'pressure_band_{corner}_bar']:.1f} bar, impact pressure "
                    f"{s[f'impact_pressure_{corner}_bar']:.1f} bar")
        else:
            note = f"height change {s['height_change_mm']:.1f} mm (t >= 5 s)"
        name = "accumulator off" if label == "off" else f"accumulator on ({label})"
        (line,) = a.plot(d["t_s"], d[col], color="#d62728" if label == "off" else "#1f77b4", linewidth=1.1)
        line.set_gid(f"offon|{label}")
        a.set_title(f"({letter}) {name}: {note}", loc="left", fontsize=10)
        a.set_ylabel(ylabel)
        _grid(a)
        _impact_marks(a, cfg, t_end)
    if quantity == "height":
        for a in ax[:, 0]:
            a.axhline(0.0, color="0.4", linestyle=":", linewidth=0.8)
    ax[1, 0].set_xlim(0, t_end)
    ax[1, 0].set_xlabel("time [s]")
    what = f"pressure of cylinder {corner}" if quantity == "pressure" else "platform height (heave Z)"
    fig.suptitle(f"{what}, road 0; {_scenario(cfg)}", fontsize=11)
    return fig


def plot_flat_impact(traces: dict, sweeps: dict, corner: str, cfg: dict):
    """The impact alone: cylinder pressure and platform height on a flat road, off and on overlaid."""
    t = select(traces, stage="offon", road="flat")
    fig, ax = _figure(12.5, 6.4, 2, 1, sharex=True)
    imp = cfg["impact"]
    t_end = float(np.max(t["t_s"]))
    for label in in_order(list(t["design"])):
        d = select(t, design=label)
        s = select(sweeps, stage="offon", design=label, road="flat")
        colour = "#d62728" if label == "off" else "#1f77b4"
        name = "off" if label == "off" else f"on ({label})"
        (lp,) = ax[0, 0].plot(d["t_s"], d[f"p_{corner}_bar"], color=colour, linewidth=1.3,
                              label=f"{name}: impact pressure {s[f'impact_pressure_{corner}_bar'][0]:.2f} bar")
        (lz,) = ax[1, 0].plot(d["t_s"], d["height_mm"], color=colour, linewidth=1.3, label=name)
        lp.set_gid(f"flat|{label}|p")
        lz.set_gid(f"flat|{label}|z")
    for a in ax[:, 0]:
        _grid(a)
        _impact_marks(a, cfg, t_end)
        a.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8.5)
    ax[1, 0].set_xlim(max(0.0, imp["time_s"] - 0.5), min(t_end, imp["time_s"] + 2.5))
    ax[0, 0].set_ylabel(f"pressure {corner} [bar]")
    ax[1, 0].set_ylabel("platform height [mm]")
    ax[1, 0].set_xlabel("time [s]")
    fig.suptitle(f"the {imp['force_N']:g} N, {imp['duration_s']:g} s impact alone (flat road), accumulator off and on",
                 fontsize=11)
    return fig


def _per_design(sweeps, stage, key):
    """(V0 L, p0 bar, mean, min, max over the random roads) per design of a stage, in design order."""
    t = select(sweeps, stage=stage)
    t = {k: v[t["road"] != "flat"] for k, v in t.items()}
    rows = []
    for label in in_order(list(t["design"])):
        d = select(t, design=label)
        rows.append((float(d["volume_L"][0]), float(d["precharge_bar"][0]), float(np.mean(d[key])),
                     float(np.min(d[key])), float(np.max(d[key]))))
    return np.array(rows)


def plot_degeneracy(sweeps: dict, corner: str, cfg: dict):
    """(a) Mean pressure band over the roads against V0 p0_abs (L bar) for the volume and the precharge
    sweeps; (b) the equal-product designs against V0. While the accumulators neither empty nor reach the
    full stop, both sweeps lie on one curve and (b) is flat. Error bars: min-max over roads. Lines carry
    ``gid = "<stage>|mean|<column>"``."""
    fig, ax = _figure(12.5, 5.4, 1, 2, width_ratios=(1.7, 1))
    a, b = ax[0, 0], ax[0, 1]
    key = f"pressure_band_{corner}_bar"
    p_atm = P_ATM / BAR
    for stage, colour, marker, dx in (("volume", "#1f77b4", "o", 0.985), ("precharge", "#ff7f0e", "s", 1.015)):
        r = _per_design(sweeps, stage, key)
        x = r[:, 0] * (r[:, 1] + p_atm)
        k = np.argsort(x)
        fixed = f"p0 = {r[0, 1]:g} bar" if stage == "volume" else f"V0 = {r[0, 0]:g} L"
        cont = a.errorbar(x[k] * dx, r[k, 2], yerr=[r[k, 2] - r[k, 3], r[k, 4] - r[k, 2]], fmt=marker + "-",
                          color=colour, markersize=5, linewidth=1.3, capsize=2.5, elinewidth=0.8,
                          label=f"{stage} sweep at {fixed}")
        cont.lines[0].set_gid(f"{stage}|mean|{key}")
    a.set_xscale("log")
    a.set_xlabel("V0 x p0_abs: gas volume times absolute precharge [L bar]")
    a.set_ylabel(f"pressure band {corner} [bar] (mean, min-max over roads)")
    a.set_title("(a) both sweeps against V0 x p0_abs (x offset 1.5 % for legibility)", loc="left", fontsize=10)
    r = _per_design(sweeps, "degeneracy", key)
    cont = b.errorbar(r[:, 0], r[:, 2], yerr=[r[:, 2] - r[:, 3], r[:, 4] - r[:, 2]], fmt="^-", color="#2ca02c",
                      markersize=5, linewidth=1.3, capsize=2.5, elinewidth=0.8)
    cont.lines[0].set_gid(f"degeneracy|mean|{key}")
    for v, p0, m, _, _ in r:
        b.annotate(f"{p0:.3g} bar", (v, m), textcoords="offset points", xytext=(0, 7), ha="center", fontsize=7.5)
    b.set_xlabel("accumulator volume V0 [L] (precharge annotated)")
    product = r[0, 0] * (r[0, 1] + p_atm) if len(r) else float("nan")
    b.set_title(f"(b) equal V0 x p0_abs = {product:.1f} L bar", loc="left", fontsize=10)
    for c in (a, b):
        c.set_ylim(bottom=0)
        _grid(c)
    a.legend(loc="upper right", fontsize=8.5)
    fig.suptitle(f"isothermal charging: only V0 x p0_abs matters until a diaphragm stop is reached; {_scenario(cfg)}",
                 fontsize=10.5)
    return fig


def plot_linear_sweeps(table: dict, corner: str, cfg: dict):
    """The volume and precharge sweeps on the linear estimate: each cylinder's expected pressure band, the
    accumulators-isolated band dashed."""
    fig, axes = _figure(11, 4.2, 1, 2)
    a, b = axes[0]
    off = select(table, stage="offon")
    off = {k: v[off["accumulator"] == "off"] for k, v in off.items()}
    labels = [k[len("pressure_band_bar_"):] for k in table if k.startswith("pressure_band_bar_")]
    for ax, stage, key, xlabel in ((a, "volume", "volume_L", "accumulator volume V0 [L]"),
                                   (b, "precharge", "precharge_bar", "precharge p0 [bar, gauge at 20 C]")):
        rows = select(table, stage=stage)
        order = np.argsort(rows[key])
        for i, c in enumerate(labels):
            line, = ax.plot(rows[key][order], rows[f"pressure_band_bar_{c}"][order], "o-", ms=3, label=c)
            if len(off["stage"]):
                ax.axhline(off[f"pressure_band_bar_{c}"][0], color=line.get_color(), ls="--", lw=0.8)
        ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("expected pressure band [bar]")
        _grid(ax)
    a.set_title(f"volume sweep at {cfg['accumulator']['precharge_bar']:g} bar")
    b.set_title(f"precharge sweep at {cfg['accumulator']['volume_L']:g} L")
    a.legend(title="cylinder (dashed: isolated)", fontsize=8, ncol=2)
    fig.suptitle(f"linear estimate (road spectrum, statistical linearisation, Rice's band) - {_scenario(cfg)}",
                 fontsize=10)
    return fig
