"""The paper's study defined: the paper's numbers and criteria, the stages and their designs (docs/validation.md)."""

from __future__ import annotations

import dataclasses
from typing import Optional

from ...units import BAR, P_ATM

PAPER_VOLUMES_L = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0)  # the paper's Fig. 11 (at 30 bar); at least these

PAPER_PRECHARGES_BAR = (10.0, 20.0, 30.0, 50.0, 80.0, 120.0, 160.0)  # the paper's Fig. 12 (at 0.75 L)

IMPACT_LIMIT_BAR = 20.0  # the paper's section 5: impact pressure of the cylinder no more than 20 bar

HEIGHT_LIMIT_MM = 50.0  # the paper's section 5: platform height change less than 50 mm

PAPER_REPORTED = {  # the paper's numbers (simulation: Figs. 11-12; field test: Figs. 16-17)
    "static_cylinder_force_kN": 382.52,
    "static_pressure_bar": 213.0,
    "band_off_bar": 20.0,  # 207..227 bar in the field, accumulator off
    "band_on_field_bar": 7.0,  # "within 7 bar" in the field, accumulator on
    "band_on_simulation_bar": 5.0,  # "within 5 bar" at 0.75 L / 30 bar in the co-simulation
    "impact_reduction_bar": 12.0,  # "the maximum reduction is 12 bar"
    "best_volume_L": 0.75,
    "best_precharge_bar": 30.0,
}


@dataclasses.dataclass(frozen=True)
class Design:
    """One accumulator design: V0 (L), p0 (bar, gauge at the wall temperature), valve connected or not."""

    volume_L: float
    precharge_bar: float
    connected: bool = True

    @property
    def label(self) -> str:
        return f"{self.volume_L:g} L at {self.precharge_bar:.3g} bar" if self.connected else "off"


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    title: str
    designs: tuple
    flat_road: bool = False  # also run every design on a flat road (the impact alone)


@dataclasses.dataclass(frozen=True)
class Study:
    """What to run: sweep values, number of roads, (design, road) runs per chunk (one compiled call), the
    cylinder of the figures; ``duration_s`` None: the config's solver.duration_s."""

    volumes_L: tuple = PAPER_VOLUMES_L
    precharges_bar: tuple = PAPER_PRECHARGES_BAR
    seeds: int = 16
    batch: int = 16
    corner: str = "FL"
    duration_s: Optional[float] = None
    metrics_from_s: Optional[float] = None  # start of the band / height windows; None: solver.metrics_from_s
    dpi: int = 120  # of the PNG figures


def degenerate_precharge_bar(volume_L, base_volume_L, base_precharge_bar):
    """Gauge precharge (bar) giving V0 * p0_abs of the base design: the same gas spring (docs/model.md section 4)."""
    p_atm = P_ATM / BAR
    return base_volume_L * (base_precharge_bar + p_atm) / volume_L - p_atm


def stages(cfg: dict, study: Study) -> list:
    """The study's stages for a resolved config: sweeps around the config's accumulator (the paper's
    0.75 L / 30 bar by default), off/on, and the V0 p0 degeneracy."""
    v0, p0 = cfg["accumulator"]["volume_L"], cfg["accumulator"]["precharge_bar"]
    base = Design(v0, p0)
    degenerate = tuple(Design(v, degenerate_precharge_bar(v, v0, p0)) for v in study.volumes_L
                       if degenerate_precharge_bar(v, v0, p0) > 0)
    return [
        Stage("volume", f"volume sweep at {p0:g} bar", tuple(Design(v, p0) for v in study.volumes_L)),
        Stage("precharge", f"precharge sweep at {v0:g} L", tuple(Design(v0, p) for p in study.precharges_bar)),
        Stage("offon", "accumulator off / on", (Design(v0, p0, False), base), flat_road=True),
        Stage("degeneracy", f"equal V0 x p0_abs ({v0:g} L at {p0:g} bar)", degenerate),
    ]
