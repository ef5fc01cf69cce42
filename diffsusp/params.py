"""Parameter pytrees: the numbers of a vehicle (SI, differentiable) and the structure of a run (static).

Split as in MuJoCo MJX: :class:`Params` holds only numeric leaves, so ``jax.vmap`` and ``jax.grad`` work over
any of them (a scalar per field, broadcast to the four corners by the model); :class:`Options` holds what
changes the compiled program (hydraulic grouping, step, number of steps, method) and is a static argument.

Field names carry SI units; the config file and the CLI speak engineering units (see :mod:`diffsusp.config`).
The defaults are the default vehicle of the model spec, section 8.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Tuple

import jax
import jax.numpy as jnp

from . import units as U


def _pytree(cls):
    """A frozen dataclass registered as a pytree whose fields are all data (numeric leaves)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


@_pytree
class Vehicle:
    """Platform, unsprung masses and tyres (seed Eqs. 21-25). Per-corner values are equal at all corners."""

    sprung_mass_kg: float = 68_000.0
    roll_inertia_kgm2: float = 6.4e4
    pitch_inertia_kgm2: float = 3.75e5
    track_m: float = 2.4
    wheelbase_m: float = 5.0
    unsprung_mass_kg: float = 600.0
    tyre_stiffness_N_per_m: float = 3.0e6
    tyre_damping_Ns_per_m: float = 2.0e3
    seal_damping_Ns_per_m: float = 5.0e3  # cylinder seal friction referred to the wheel (Eq. 21)
    tyre_smoothing_N: float = 100.0  # width of the smooth max(0, F) of tyre lift-off


@_pytree
class Linkage:
    """Balance-arm geometry (seed Fig. 3, Eqs. 1-6)."""

    L_AB_m: float = 0.70
    L_BC_m: float = 0.30
    L_BD_m: float = 0.70
    a_rad: float = 75.0 * U.DEG
    j_rad: float = 60.5 * U.DEG
    b_rad: float = 0.0


@_pytree
class Cylinder:
    """Suspension cylinder: plunger area and the oil it holds at the static position."""

    bore_m: float = 0.1512
    oil_column_m: float = 0.15  # oil column length x0 at the static position
    dead_volume_m3: float = 1.0e-3  # line and port volume per cylinder


@_pytree
class Oil:
    density_kg_m3: float = 870.0
    bulk_modulus_Pa: float = 1.2e9  # effective (oil + hose compliance)
    viscosity_Pa_s: float = 0.040  # dynamic viscosity


@_pytree
class Accumulator:
    """One diaphragm accumulator per cylinder, on that cylinder's node, behind a line and an orifice.

    ``connected`` is the 2/2 valve (1 connected, 0 isolated; numeric so that on/off can be vmapped). Between
    ``isolated_from_s`` and ``isolated_until_s`` the valve is closed whatever ``connected`` says (lifting mode).
    """

    connected: float = 1.0
    volume_m3: float = 0.75e-3
    precharge_Pa: float = 30.0 * U.BAR  # gauge, at the wall temperature
    line_length_m: float = 0.5
    line_bore_m: float = 0.012
    orifice_m: float = 0.004
    discharge_coefficient: float = 0.7
    gamma: float = 1.4
    wall_temperature_K: float = 293.15
    thermal_time_constant_s: float = 3.0
    min_gas_fraction: float = 0.05  # the diaphragm stops the gas at this fraction of V0 (full stop)
    stop_stiffness_Pa: float = 2.0e9  # hard-stop pressure per unit overlap, as a fraction of V0
    stop_smoothing: float = 1.0e-4  # width of the hard stops' smooth corner, fraction of V0
    valve_time_constant_s: float = 0.01  # how fast the flow dies when the valve closes
    isolated_from_s: float = math.inf
    isolated_until_s: float = math.inf


@_pytree
class Impact:
    """External load pressing down on the platform: the seed's 1e4 N at t = 10 s for 0.1 s."""

    force_N: float = 1.0e4
    time_s: float = 10.0
    duration_s: float = 0.1
    rise_s: float = 0.0  # 0: rectangular pulse; > 0: raised-cosine edges of this length (smooth in time)
    lateral_m: float = 0.0  # point of application: + towards the right side (sx = +1)
    longitudinal_m: float = 0.0  # + towards the rear (sy = +1)


@_pytree
class Params:
    vehicle: Vehicle = dataclasses.field(default_factory=Vehicle)
    linkage: Linkage = dataclasses.field(default_factory=Linkage)
    cylinder: Cylinder = dataclasses.field(default_factory=Cylinder)
    oil: Oil = dataclasses.field(default_factory=Oil)
    accumulator: Accumulator = dataclasses.field(default_factory=Accumulator)
    impact: Impact = dataclasses.field(default_factory=Impact)


def default_params() -> Params:
    """The default vehicle (model spec section 8) with every leaf a float64 array."""
    return jax.tree.map(lambda v: jnp.asarray(v, dtype=float), Params())


def replace(params: Params, **changes) -> Params:
    """Copy of ``params`` with ``section__field=value`` changes, e.g. ``accumulator__volume_m3=1e-3``."""
    sections = {}
    for name, value in changes.items():
        section, field = name.split("__")
        sections.setdefault(section, {})[field] = value
    return dataclasses.replace(
        params, **{s: dataclasses.replace(getattr(params, s), **f) for s, f in sections.items()}
    )


# Cylinder labels in cylinder order (1 FL, 2 FR, 3 RL, 4 RR): the one place they are written.
CORNERS: Tuple[str, ...] = ("FL", "FR", "RL", "RR")
METHODS = ("rosenbrock", "rosenbrock-dense", "rk4")
SENSITIVITIES = ("exact", "w-method")
THREE_POINT: Tuple[Tuple[int, ...], ...] = ((0, 1), (2,), (3,))
FOUR_POINT: Tuple[Tuple[int, ...], ...] = ((0,), (1,), (2,), (3,))


@dataclasses.dataclass(frozen=True)
class Options:
    """Static structure of a run: changing any field recompiles.

    groups: hydraulic groups as tuples of 0-based corners (0 FL, 1 FR, 2 RL, 3 RR); every corner in
        exactly one group. Default: the 3-point support (FL+FR), (RL), (RR).
    method: "rosenbrock" (ROS34PW2, linearly implicit, exact Jacobian: stable with stiff orifices and stops)
        or "rk4" (classical explicit, cheaper, stable only for |lambda| dt < 2.78).
    save_every: decimation of the returned time series (every k-th step); 0 returns none.
    checkpoint_every: steps per checkpointed chunk of the scan (reverse mode stores one state per chunk and
        recomputes inside it); 0 picks about sqrt(n_steps); -1 turns checkpointing off (memory O(n_steps)).
    metrics_from_s: start of the window of the pressure band and height change (seed: "after 5 s").
    smooth_bar / smooth_mm: temperatures of the soft max/min of the smooth metrics.
    batch_block: trajectories per native block of a batched ``simulate``: a larger batch runs as a sequence
        of equal blocks of at most this many (on CPU the cost per trajectory grows above about 128-256 per
        device, see docs/performance.md); 0 runs the whole batch as one block. Results do not depend on it.
    sensitivity: what derivatives (``jax.grad``, ``jax.jvp``) of the Rosenbrock methods differentiate.
        "exact": the W-matrix too, giving the exact derivative of the computed solution. "w-method": the
        W-matrix is held constant; the derivatives are then the same W-method applied to the sensitivity
        equations (a W-method keeps its order for any W), so they converge to the true sensitivities with
        order 3 like the solution itself, differ from the exact derivative of the computed solution by
        about the integration error, and skip the second derivatives of the hydraulics (about 3x cheaper
        in forward mode, see docs/performance.md). The values are the same; no effect with "rk4".
    """

    groups: Tuple[Tuple[int, ...], ...] = THREE_POINT
    duration_s: float = 20.0
    dt_s: float = 1.0e-3
    method: str = "rosenbrock"
    save_every: int = 10
    checkpoint_every: int = 0
    metrics_from_s: float = 5.0
    smooth_bar: float = 0.05
    smooth_mm: float = 0.05
    batch_block: int = 128
    sensitivity: str = "exact"

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s / self.dt_s))

    @property
    def corner_group(self) -> Tuple[int, ...]:
        """Group index of each corner."""
        out = [None] * 4
        for g, members in enumerate(self.groups):
            for i in members:
                out[i] = g
        return tuple(out)

    def __post_init__(self):
        flat = sorted(i for g in self.groups for i in g)
        if flat != [0, 1, 2, 3] or any(len(g) == 0 for g in self.groups):
            raise ValueError(f"groups must partition the corners 0..3, got {self.groups}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.sensitivity not in SENSITIVITIES:
            raise ValueError(f"sensitivity must be one of {SENSITIVITIES}, got {self.sensitivity!r}")
        if not isinstance(self.batch_block, int) or self.batch_block < 0:
            raise ValueError(f"batch_block must be >= 0 (0: one block), got {self.batch_block}")
