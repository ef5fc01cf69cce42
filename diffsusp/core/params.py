"""Parameter pytrees: the numbers of a vehicle (SI, differentiable) and the structure of a run (static).

Split as in MuJoCo MJX: :class:`Params` holds only numeric leaves, so ``jax.vmap`` and ``jax.grad`` work over
any of them; :class:`Options` holds what changes the compiled program (the number of cylinders and their
hydraulic grouping, links, step, number of steps, method) and is a static argument.

Shapes (in the fields' annotations, with the batch rule of :mod:`diffsusp.shapes`): most fields are one number
per vehicle, the same at every cylinder. Two kinds carry an axis of their own, always the LAST one: per-line
fields (``vehicle.axle_x_m``, one value per axle line) and per-group fields (``accumulator.volume_m3`` and
``precharge_Pa``: a scalar for every group, or one value per hydraulic group). Batch axes (a vmap, or the B
trajectories of a native batch) lead. So in a native batch of B a per-trajectory volume is (B,), a
per-trajectory, per-group one (B, G), and one per group shared by the batch (G,), unless G = B: then (B,)
reads as per trajectory, and a shared per-group value is given as (B, G).

Field names carry SI units; the config file and the CLI speak engineering units (see :mod:`diffsusp.setup.config`).
The defaults are the default vehicle of docs/model.md section 8.
"""

# Annotations are evaluated (no ``from __future__ import annotations``), so that help() shows their shapes.
import dataclasses
import math
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import units as U
from ..shapes import PerEvent, PerGroup, PerLine


def _pytree(cls):
    """A frozen dataclass registered as a pytree whose fields are all data (numeric leaves)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


@_pytree
class Vehicle:
    """Platform, unsprung masses and tyres (seed Eqs. 21-25, docs/model.md section 9). Per-suspension values are
    equal at all suspensions. Positions in ISO 8855 axes (x forward, y left) from the vehicle's reference
    point; the inertias are about the sprung mass's centre of gravity."""

    sprung_mass_kg: float = 68_000.0
    roll_inertia_kgm2: float = 6.4e4
    pitch_inertia_kgm2: float = 3.75e5
    track_m: float = 2.4
    # x of each axle line, front first (strictly decreasing).
    axle_x_m: PerLine = dataclasses.field(default_factory=lambda: np.array([2.5, -2.5]))
    cg_x_m: float = 0.0
    cg_y_m: float = 0.0
    cg_z_m: float = 0.0  # above the ground: the M h (a + g theta) moments (docs/model.md section 10)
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
    volume_m3: PerGroup = 0.75e-3
    precharge_Pa: PerGroup = 30.0 * U.BAR  # gauge, at the wall temperature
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
    lateral_m: float = 0.0  # point of application, y from the reference point: + left (ISO 8855)
    longitudinal_m: float = 0.0  # x from the reference point: + forward


@_pytree
class Link:
    """The line joining each cylinder to its group's manifold (used only with ``Options.links``)."""

    length_m: float = 2.0
    bore_m: float = 0.025
    manifold_volume_m3: float = 1.0e-3


@_pytree
class Operation:
    """The supply circuit of lifting, lowering and levelling (docs/model.md section 11), used only with
    ``Options.operation``: one pressure-compensated valve section per hydraulic group fed by a load-sensing pump,
    a relief valve per group, the levelling loop and the lift and lower events.

    ``k_p_per_s`` and ``k_i_per_s2`` are the loop's gains as the model uses them (0 with levelling off: the events
    run on their feed-forward alone). The events are arrays with one entry per event (shape (E,), E >= 0; a native
    batch may give (B, E)): start, height change (+ raises) and rate. ``isolate`` closes the 2/2 valves for an
    event (1: the accumulators "isolated" or "compensated"), ``compensate`` feeds the isolated accumulators to
    their cylinders' pressure (1: "compensated"); numeric so that a study can vmap over them.
    """

    k_p_per_s: float = 0.0
    k_i_per_s2: float = 0.0
    filter_s: float = 1.0  # the levelling sensors' first-order filter
    blend_s: float = 2.0  # the command's raised-cosine velocity blend at each end of an event
    valve_lag_s: float = 0.05  # the valve section's first-order lag behind its command
    valve_flow_m3s: float = 80.0 * U.LITRE / 60.0  # each section's rated flow
    pump_flow_m3s: float = 160.0 * U.LITRE / 60.0  # the pump's largest flow, shared by the raising sections
    pump_margin_Pa: float = 20.0 * U.BAR  # load sensing: the pump runs at the highest group's pressure plus this
    pump_max_Pa: float = 350.0 * U.BAR
    compensator_Pa: float = 10.0 * U.BAR  # the pressure drop a section's compensator needs to deliver its command
    lowering_min_Pa: float = 5.0 * U.BAR  # lowering is compensated down to about this group pressure
    relief_Pa: float = 300.0 * U.BAR  # each group's relief valve opens here...
    relief_override_Pa: float = 10.0 * U.BAR  # ...and passes its rated flow this far above it
    relief_flow_m3s: float = 80.0 * U.LITRE / 60.0
    compensation_s: float = 0.5  # the compensated accumulator's time constant behind its cylinder's pressure
    isolate: float = 1.0
    compensate: float = 1.0
    event_start_s: PerEvent = dataclasses.field(default_factory=lambda: np.zeros(0))
    event_height_m: PerEvent = dataclasses.field(default_factory=lambda: np.zeros(0))
    event_rate_mps: PerEvent = dataclasses.field(default_factory=lambda: np.zeros(0))


@_pytree
class Params:
    vehicle: Vehicle = dataclasses.field(default_factory=Vehicle)
    linkage: Linkage = dataclasses.field(default_factory=Linkage)
    cylinder: Cylinder = dataclasses.field(default_factory=Cylinder)
    oil: Oil = dataclasses.field(default_factory=Oil)
    accumulator: Accumulator = dataclasses.field(default_factory=Accumulator)
    impact: Impact = dataclasses.field(default_factory=Impact)
    link: Link = dataclasses.field(default_factory=Link)
    operation: Operation = dataclasses.field(default_factory=Operation)


def default_params() -> Params:
    """The default vehicle (docs/model.md section 8) with every leaf a float64 array."""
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


# Cylinder labels of the two-line vehicle in cylinder order (1 FL, 2 FR, 3 RL, 4 RR).
CORNERS: Tuple[str, ...] = ("FL", "FR", "RL", "RR")
METHODS = ("rosenbrock", "rosenbrock-dense", "rk4")
SENSITIVITIES = ("exact", "w-method")
Groups = Tuple[Tuple[int, ...], ...]


def cylinder_labels(n_lines: int) -> Tuple[str, ...]:
    """Labels of the 2N cylinders in cylinder order (line by line from the front, left before right):
    FL, FR, RL, RR for two lines, else 1L, 1R, 2L, ... (docs/model.md section 9): the one place they are made."""
    if n_lines == 2:
        return CORNERS
    return tuple(f"{k + 1}{side}" for k in range(n_lines) for side in "LR")


def three_point(n_lines: int) -> Groups:
    """The 3-point support of N lines (m = N // 2): both sides of lines 1..m, the left of m+1..N, the right of
    m+1..N, as 0-based cylinders (cylinder 2k is the left of line k+1)."""
    m = n_lines // 2
    front = tuple(i for k in range(m) for i in (2 * k, 2 * k + 1))
    return (front, tuple(2 * k for k in range(m, n_lines)), tuple(2 * k + 1 for k in range(m, n_lines)))


def four_point(n_lines: int) -> Groups:
    """The 4-point support of N lines (m = N // 2): left and right of lines 1..m, left and right of m+1..N."""
    m = n_lines // 2
    return tuple(tuple(2 * k + side for k in lines) for lines in (range(m), range(m, n_lines)) for side in (0, 1))


PRESETS = {"3-point": three_point, "4-point": four_point}
THREE_POINT: Groups = three_point(2)
FOUR_POINT: Groups = four_point(2)


@dataclasses.dataclass(frozen=True)
class Options:
    """Static structure of a run: changing any field recompiles.

    groups: hydraulic groups as tuples of 0-based cylinders (cylinder 2k the left of axle line k+1, 2k+1 its
        right; for two lines 0 FL, 1 FR, 2 RL, 3 RR); every cylinder of the 2N in exactly one group, at least
        three groups (a platform on fewer is not statically determined). The number of cylinders, so of
        axle lines, is structure: it comes from the groups. Default: the 3-point support (FL+FR), (RL), (RR).
    links: each cylinder joins its group's manifold through a line with inertance and resistance
        (``Params.link``); False: every group is one lumped pressure node.
    method: "rosenbrock" (ROS34PW2, linearly implicit, exact Jacobian: stable with stiff orifices and stops)
        or "rk4" (classical explicit, cheaper, stable only for |lambda| dt < 2.78).
    save_every: decimation of the returned time series (every k-th step); 0 returns none.
    checkpoint_every: steps per checkpointed chunk of the scan (reverse mode stores one state per chunk and
        recomputes inside it); 0 picks about sqrt(n_steps); -1 turns checkpointing off (memory O(n_steps)).
    metrics_from_s: start of the window of the pressure band and height change (seed: "after 5 s").
    smooth_bar / smooth_mm: temperatures of the soft max/min of the smooth metrics.
    batch_block: trajectories per native block of a batched ``simulate`` of the two-line vehicle (four
        cylinders, no links): a larger batch runs as a sequence of equal blocks of at most :attr:`block`
        trajectories, this number scaled down in proportion to the state's per-cylinder entries for more
        cylinders or links, so that a block's working set stays the same (on CPU the cost per trajectory grows above about 128-256 four-cylinder trajectories per
        device, see docs/performance.md); 0 runs the whole batch as one block. Results do not depend on it.
    sensitivity: what derivatives (``jax.grad``, ``jax.jvp``) of the Rosenbrock methods differentiate.
        "exact": the W-matrix too, giving the exact derivative of the computed solution. "w-method": the
        W-matrix is held constant; the derivatives are then the same W-method applied to the sensitivity
        equations (a W-method keeps its order for any W), so they converge to the true sensitivities with
        order 3 like the solution itself, differ from the exact derivative of the computed solution by
        about the integration error, and skip the second derivatives of the hydraulics (about 3x cheaper
        in forward mode, see docs/performance.md). The values are the same; no effect with "rk4".
    cubic_extremes: whether the hard extremes also take the cubic between steps (``diffsusp.metrics``):
        None: above 1 ms, where the step points alone would miss the crests of the fastest ringing (at 1 ms and
        below they are the seed's 1 ms samples); True for a step chosen from a tolerance, whose pilot measured
        its error so (``diffsusp.stepsize``).
    support: the groups at the corners of the support polygon of their load centres, counter-clockwise seen
        from above (``diffsusp.layout.hull_order``); given, the run reports its stability (the smallest
        stability angle and each group's smallest load, docs/model.md section 10; needs ``vehicle.cg_z_m`` > 0).
        (): none.
    smooth_deg: temperature of the smooth minimum of the stability angle.
    operation: the supply circuit of lifting, lowering and levelling is in the model (``Params.operation``,
        docs/model.md section 11): its valve sections, relief valves, levelling loop and events add 3 G + 4
        states. False: the nodes are closed to the supply, as in the seed's driving mode.
    """

    groups: Groups = THREE_POINT
    links: bool = False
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
    cubic_extremes: Optional[bool] = None
    support: Tuple[int, ...] = ()
    smooth_deg: float = 0.05
    operation: bool = False

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s / self.dt_s))

    @property
    def n_cylinders(self) -> int:
        return sum(len(g) for g in self.groups)

    @property
    def n_lines(self) -> int:
        return self.n_cylinders // 2

    @property
    def block(self) -> int:
        """Trajectories per native block: ``batch_block`` for four cylinders without links; for more
        per-cylinder state entries (2 mechanical + 3 hydraulic, 5 with links) the power of two at or below
        the proportional share, and at least 32 (measured on CPU, docs/performance.md: a 12- or 24-cylinder
        block of 32 ran 10-14 % faster than one of 43 or 21); 0: one block."""
        if self.batch_block == 0:
            return 0
        entries = self.n_cylinders * (2 + (5 if self.links else 3))
        share = max(1, int(self.batch_block * 20 // entries))
        return min(self.batch_block, max(32, 1 << (share.bit_length() - 1)))

    @property
    def corner_group(self) -> Tuple[int, ...]:
        """Group index of each cylinder."""
        out = [None] * self.n_cylinders
        for g, members in enumerate(self.groups):
            for i in members:
                out[i] = g
        return tuple(out)

    def __post_init__(self):
        flat = sorted(i for g in self.groups for i in g)
        n = len(flat)
        if n < 4 or n % 2 or flat != list(range(n)) or any(len(g) == 0 for g in self.groups) or len(self.groups) < 3:
            raise ValueError(f"groups must partition the cylinders 0..2N-1 (N >= 2 axle lines) into at least "
                             f"three groups, got {self.groups}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.sensitivity not in SENSITIVITIES:
            raise ValueError(f"sensitivity must be one of {SENSITIVITIES}, got {self.sensitivity!r}")
        if self.support and (len(set(self.support)) != len(self.support) or len(self.support) < 3
                             or not set(self.support) <= set(range(len(self.groups)))):
            raise ValueError(f"support must list at least three distinct groups (0-based), got {self.support}")
        if not isinstance(self.batch_block, int) or self.batch_block < 0:
            raise ValueError(f"batch_block must be >= 0 (0: one block), got {self.batch_block}")
