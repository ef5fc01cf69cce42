"""The calibration's figure: the measured trace, the start and the fit."""

from __future__ import annotations

import numpy as np


def fit_figure(report: dict, title: str):
    """Measured, start and fitted pressure (and height) against time, and the loss over the iterations."""
    from ...io.plots import figure

    s = report["series"]
    has_z = "measured_height_mm" in s
    fig, axes = figure(11.5, 8.0 if has_z else 6.4, 3 if has_z else 2, 1,
                       height_ratios=(3, 2, 2) if has_z else (3, 2))
    c = report["corner"]
    r0, r1 = report["residuals_start"], report["residuals_fitted"]
    a = axes[0]
    a.plot(s["t_s"], s["measured_pressure_bar"], ".", color="0.35", markersize=2.5, label="measured")
    a.plot(s["t_s"], s["start_pressure_bar"], color="#d62728", linewidth=1.0, alpha=0.8,
           label=f"start (RMS misfit {r0['pressure_rms_bar']:.2f} bar)")
    a.plot(s["t_s"], s["fitted_pressure_bar"], color="#1f77b4", linewidth=1.3,
           label=f"fitted (RMS misfit {r1['pressure_rms_bar']:.2f} bar)")
    a.set_ylabel(f"pressure {c} [bar]")
    a.set_xlabel("time [s]")
    a.legend(loc="upper left", fontsize=8.5)
    if has_z:
        b = axes[1]
        b.plot(s["t_s"], s["measured_height_mm"] - np.mean(s["measured_height_mm"]), ".", color="0.35",
               markersize=2.5, label="measured (mean removed)")
        b.plot(s["t_s"], s["fitted_height_mm"] - np.mean(s["fitted_height_mm"]), color="#1f77b4", linewidth=1.3,
               label=f"fitted (RMS misfit {r1['height_rms_mm']:.2f} mm)")
        b.set_ylabel("platform height [mm]")
        b.set_xlabel("time [s]")
        b.legend(loc="upper left", fontsize=8.5)
    h = axes[-1]
    it = [e["iteration"] for e in report["history"]]
    h.semilogy(it, [e["loss"] for e in report["history"]], "o-", markersize=3, color="k")
    h.set_xlabel("iteration")
    h.set_ylabel("loss (normalised misfit) [-]")
    fitted = ", ".join(f"{p['key']} {p['start']:.4g} -> {p['fitted']:.4g}" for p in report["parameters"])
    h.set_title(fitted, loc="left", fontsize=9)
    for ax in axes:
        ax.grid(True, alpha=0.35)
    fig.suptitle(title, fontsize=11)
    return fig
