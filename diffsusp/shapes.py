"""The array shapes of the public API: the names of the dimensions, written once, and the rule for batch axes.

A shape is part of an array's annotation, as PEP 593 metadata: ``Annotated[jax.Array, "(B?, n_cyl)"]``
lists the axes in order, each a dimension name of :data:`DIMENSIONS` or a fixed length; ``"()"`` is a scalar.
A second string ``"int"`` marks an integer array; every other array is a float of the run's precision
(float64 once :func:`diffsusp.configure` has run, float32 with JAX's x64 off). Nothing checks the metadata at
run time: it is for the reader (``help``, ``inspect.signature``) and for tests/test_shapes.py, which runs
every annotated function and compares. An argument takes any array-like of the annotated shape.

The batch rule. A name with ``?`` is an optional axis:

- ``B?``, always first, is the native batch of :func:`diffsusp.simulate` (designs x roads, one trajectory
  each): a batched wheel input (``h`` of shape (B, n_tracks, n_road), e.g. ``jax.vmap(iso8608_road)(keys)``)
  makes every output carry it; a single wheel input, none. A params leaf may carry it (one value per
  trajectory) or not (shared by the batch).
- ``G?``, last, on a per-group parameter: absent, one value for every group. Where G equals B a leaf of
  shape (B,) reads as per trajectory (:mod:`diffsusp.params`).
- Axes that ``jax.vmap`` adds lead, before B.

A pytree argument (:class:`~diffsusp.Params`, :class:`~diffsusp.road.WheelInput`, :class:`~diffsusp.Result`)
is annotated with its class, whose fields carry their shapes; annotated ``"()"``, it must be a single run (no
B axis on any leaf).
"""

from typing import Annotated, TypedDict

import jax

# What each dimension name counts; tests/test_shapes.py refuses a name in an annotation that is not here.
DIMENSIONS = {
    "B": "trajectories of a native batch (designs x roads), the leading axis of a batched wheel input",
    "n_lines": "axle lines N, front first (Params.vehicle.axle_x_m; Options.n_lines)",
    "n_cyl": "cylinders, 2 n_lines, in cylinder order: line by line from the front, left before right "
             "(diffsusp.cylinder_labels; Options.n_cylinders)",
    "G": "hydraulic groups, len(Options.groups)",
    "E": "lift and lower events of a run (Params.operation.event_start_s), in time order",
    "n_supply": "state entries of the supply circuit, 3 G + 4 with Options.operation, else 0",
    "n_states": "entries of the state vector, 6 + 5 n_cyl + G, 2 n_cyl more with links and 3 G + 4 more with "
                "the supply circuit (the table of diffsusp.model; model.layout(opts).size)",
    "n_saved": "samples of a trace, ceil(Options.n_steps / Options.save_every), at t = k save_every dt_s",
    "n_road": "samples of a wheel-input grid (a road: ceil(length_m / ds_m) + 1)",
    "n_tracks": "rows of a wheel-input grid: 2 for a road (left, right), n_cyl for an explicit history",
    "n_points": "rows of a measured profile (road.profile_from_arrays)",
    "n_out": "outputs of the linearised model, 5 n_cyl + 4 (diffsusp.linear.outputs: pressures, tyre forces, "
             "strokes, oil, line flows per cylinder; heave, roll, pitch, vertical acceleration)",
    "K": "frequencies of a frequency response (diffsusp.linear.frequency_response)",
    "m": "inputs of a frequency response: n_cyl wheels and the impact force, or the two road tracks and the force",
    "n_pulse": "samples of the linear pulse response (diffsusp.linear.pulse_response)",
}

Array = jax.Array

PerRun = Annotated[Array, "(B?,)"]  # one number per trajectory
PerRunIndex = Annotated[Array, "(B?,)", "int"]
PerCylinder = Annotated[Array, "(B?, n_cyl)"]
PerLine = Annotated[Array, "(B?, n_lines)"]
PerGroup = Annotated[Array, "(B?, G?)"]
PerEvent = Annotated[Array, "(B?, E)"]
GroupValues = Annotated[Array, "(B?, G)"]  # one number per hydraulic group, in group order
State = Annotated[Array, "(B?, n_states)"]
Series = Annotated[Array, "(B?, n_saved)"]
CylinderSeries = Annotated[Array, "(B?, n_saved, n_cyl)"]
GroupSeries = Annotated[Array, "(B?, n_saved, G)"]
Grid = Annotated[Array, "(B?, n_tracks, n_road)"]
Jacobian = Annotated[Array, "(n_states, n_states)"]


class Metrics(TypedDict):
    """The metrics of a run (:mod:`diffsusp.metrics` defines them): a dict of arrays, each key ending with its
    unit, per cylinder (in cylinder order) or one number per run."""

    static_pressure_bar: PerCylinder
    pressure_band_bar: PerCylinder
    impact_pressure_bar: PerCylinder
    min_pressure_bar: PerCylinder
    peak_pressure_bar: PerCylinder
    height_change_mm: PerRun
    wk_rms_accel_mps2: PerRun
    dynamic_tyre_load: PerCylinder
    suspension_travel_mm: PerCylinder
    empty_time_s: PerCylinder
    min_accumulator_oil_L: PerCylinder
    max_accumulator_oil_L: PerCylinder
    min_stroke_mm: PerCylinder
    max_stroke_mm: PerCylinder
    lift_off_time_s: PerCylinder
    peak_accumulator_flow_L_per_min: PerCylinder


class Trace(TypedDict, total=False):
    """The time series of a run, sampled every ``Options.save_every`` steps from t = 0: a dict of arrays, each
    key ending with its unit; every key, or none (``{}``) where ``save_every`` is 0; on a route also the keys
    of :class:`RouteTrace`, and given ``Options.support`` those of :class:`StabilityTrace`."""

    t_s: Series
    pressure_bar: CylinderSeries
    height_mm: Series
    roll_mrad: Series
    pitch_mrad: Series
    wheel_mm: CylinderSeries
    road_mm: CylinderSeries
    stroke_mm: CylinderSeries
    tyre_force_kN: CylinderSeries
    accumulator_oil_L: CylinderSeries


class RouteTrace(TypedDict):
    """The time series a run on a route adds to its :class:`Trace` (docs/model.md section 10); its heights
    (``height_mm``, ``road_mm``, ``wheel_mm``) are then from the route's ground under the vehicle."""

    route_s_m: Series
    speed_kmh: Series
    ground_mm: Series
    grade_percent: Series
    cross_slope_percent: Series
    a_x_mps2: Series
    a_y_mps2: Series


class StabilityTrace(TypedDict):
    """The time series a run with ``Options.support`` adds to its :class:`Trace` (docs/model.md section 10):
    where the resultant of gravity and inertia meets the ground (the vehicle's plan, m), the support's smallest
    stability angle, and each group's load (its tyres' vertical forces) over its static load."""

    resultant_x_m: Series
    resultant_y_m: Series
    stability_angle_deg: Series
    group_load_fraction: GroupSeries


class StabilityMetrics(TypedDict):
    """The metrics a run with ``Options.support`` adds to its :class:`Metrics` (docs/model.md section 10): the
    smallest stability angle of the support over the run, when, and on which edge (k: from the k-th group of
    the support to the next), and each group's smallest load over its static load."""

    min_stability_angle_deg: PerRun
    min_stability_time_s: PerRun
    min_stability_edge: PerRun
    min_group_load_fraction: GroupValues


def _listing(cls) -> str:
    """The keys of a TypedDict with their shapes, one a line (indented as a class docstring's lines are):
    ``help`` shows a dict type's docstring but not its keys."""
    hints = cls.__annotations__
    width = max(map(len, hints))
    return "\n".join(f"        {name:<{width}}  {' '.join(hint.__metadata__)}" for name, hint in hints.items())


for _cls in (Metrics, Trace, RouteTrace, StabilityTrace, StabilityMetrics):
    _cls.__doc__ += "\n\n    Keys and shapes:\n\n" + _listing(_cls)
