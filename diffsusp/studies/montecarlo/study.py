"""Monte-Carlo road studies: many random ISO 8608 roads per case, batched, sharded, resumable, with statistics.

A study is a grid of *cases*, design x road class x speed, each run on the same ``n_roads`` random roads
(``diffsusp montecarlo``, :mod:`diffsusp.cli.montecarlo`). Its config section ``[montecarlo]`` is
:data:`SECTION`, read with the other sections by :func:`diffsusp.setup.config.load_config`; :func:`load` turns the
resolved config into a :class:`Study`. Every simulation is the ordinary :func:`diffsusp.simulate.simulate` of
the configured vehicle; this module only organises many of them. The figures are in
:mod:`diffsusp.studies.montecarlo.plots`.

Roads and seeds
    Road ``r`` (0-based) of every case is drawn from the key ``fold_in(PRNGKey(seed), r)``: the key depends
    on the base seed and the road's index only, never on the chunk, the batch or the device that computes it,
    so the same seeds give the same numbers whatever the chunk size or device count. All cases share the
    roads (common random numbers): road ``r`` of class C is road ``r`` of class B scaled by
    ``sqrt(Gd_C / Gd_B) = 2`` (the class enters only as the amplitude ``Gd(n0)``, the paper's Sec. 2 / ISO 8608),
    and every speed and design drives over the same profile. Each case's statistics are those of independent
    roads; differences between cases are paired, so they are far less noisy than the per-case intervals
    suggest. Roads are generated for the longest distance any case travels (the FFT grid is set by the
    lowest wavenumber, ``4 / n_min``, not by the length, so a road does not change with the speed).

Work units
    The (case, road) pairs are numbered road-major, ``item = road * n_cases + case``, and cut into chunks of
    ``chunk_size`` items (the last one shorter). One chunk is one call of :func:`diffsusp.io.batch.run` on
    :class:`RoadProgram`: each device draws its share of the roads from their keys and runs ``simulate`` on
    them as one native batch (per-item roads and design parameters), the items split over a one-axis mesh
    of all devices (``jax.devices()``; the chunk is padded to a multiple of the device count, the padding
    computed and dropped). It runs unchanged on one CPU, on several GPUs, and on several hosts.

Chunk files and ``--resume``
    Each finished chunk is written atomically to ``DIR/chunks/chunk_<start>-<stop>.npz``
    (:class:`diffsusp.io.store.ChunkStore`), so a killed run leaves only whole chunks. Each file holds its item
    range, the SHA-256 of the study specification (config, designs, cases, seed, kept metrics, road length:
    everything that sets a road's numbers, not chunk size nor road count), the SHA-256 of the model's
    source code, and the SHA-256 of its own arrays. ``--resume`` reuses a chunk only when all of these
    match; a corrupt, truncated, foreign (other study), stale (other model code) or misaligned (other
    chunk size) file stops the run with one line naming it: nothing is silently used or overwritten.

Statistics (per case, per metric; a per-cylinder metric is reduced to its worst cylinder, the max over all
the cylinders, the min for ``min_pressure_bar``)
    mean, standard deviation (n - 1), the 95% interval of the mean ``mean +/- z s / sqrt(n)``, percentiles
    5/50/95/99 (linear interpolation), and for each criterion ``metric > threshold`` (or ``<``) the
    exceedance probability ``k / n`` with its Wilson score interval (Wilson 1927)::

        (k + z^2/2) / (n + z^2)  +/-  z sqrt(n) / (n + z^2) * sqrt(p (1 - p) + z^2 / (4 n)),   z = 1.95996

    which, unlike the normal interval, stays inside [0, 1] and keeps its coverage near 95% for small k.
    Roads needed for a stated precision: the smallest n whose Wilson half-width at the observed p is at most
    ``precision_probability`` (about ``z^2 p (1 - p) / h^2``), and ``(z s / (rel |mean|))^2`` for the mean
    to within ``precision_mean_rel`` of itself.

Outputs in DIR: ``roads.csv`` (one row per case and road, per-corner and worst values, units in the column
names), ``roads.npz`` (the same as arrays (case, road[, corner])), ``stats.json`` (the statistics and the
resolved config; identical for a resumed and an uninterrupted run), ``run.json`` (devices, wall times,
throughput of this session), figures ``hist_<metric>.png`` (histograms per case), ``exceedance.png``,
``speed.png`` (metrics against speed with 95% bands), ``speed_exceedance.png`` (probabilities against speed
with Wilson bands), all written together when every chunk is done, or none; and ``plan.json`` (the
specification the chunks are checked against).

Several hosts
    Start one process per host, each with the same command line and the same DIR on a shared file system,
    and call ``jax.distributed.initialize(coordinator_address, num_processes, process_id)`` before anything
    is computed. ``diffsusp montecarlo --distributed`` does it with ``--coordinator HOST:PORT``,
    ``--num-processes N`` and ``--process-id I``, each defaulting to ``JAX_COORDINATOR_ADDRESS``,
    ``JAX_NUM_PROCESSES`` or ``JAX_PROCESS_ID`` (JAX itself reads only the first); what neither gives is left
    to JAX's cluster detection, which reads SLURM's variables under ``srun`` (one task per node)::

        # on each of the N hosts (process id i = 0..N-1)
        diffsusp montecarlo --distributed --coordinator host0:1234 --num-processes N --process-id i \\
            --config study.toml --out /shared/mc
        # under SLURM
        srun --nodes=N --ntasks-per-node=1 diffsusp montecarlo --distributed --config study.toml --out /shared/mc

    ``jax.devices()`` then lists every device of every host, the mesh spans them all, each process feeds
    its own devices' share of a chunk (``jax.make_array_from_callback``), the results are gathered
    (``multihost_utils.process_allgather``), and process 0 alone writes files; which chunks are done is
    decided by process 0 and broadcast, so the hosts never disagree. Tested with two processes on one
    machine (tests/test_distributed.py); several hosts and SLURM are untested.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from typing import Any, Optional, Sequence

import numpy as np

from ... import units as U
from ...errors import ConfigError
from ...io import batch as B
from ...io import files, report
from ...io.store import ChunkStore, chunk_format, code_hash, digest, is_writer
from ...setup import budget, build
from ...setup import config as C
from .estimators import CONFIDENCE, Z95, describe, roads_for_probability, wilson_interval
from .report import write_outputs
from .section import SECTION, parse_criterion, worst

# The names of the study's section and report are the study's too (diffsusp.studies.montecarlo.study.SECTION, ...).
from .report import road_columns, road_rows, summary_table, write_roads_npz  # noqa: F401
from .section import LIMITS, METRICS, Criterion  # noqa: F401

CHUNK_FORMAT = chunk_format("montecarlo")  # "diffsusp-montecarlo-chunk/1": existing studies resume
STATS_FORMAT = "diffsusp-montecarlo-stats/1"


# --------------------------------------------------------------------------------------- [montecarlo] keys
@dataclasses.dataclass(frozen=True)
class Case:
    design: str
    road_class: str
    speed_kmh: float

    @property
    def label(self) -> str:
        return f"{self.design}, class {self.road_class}, {self.speed_kmh:g} km/h"


@dataclasses.dataclass(frozen=True, eq=False)
class Study:
    """A resolved study: what to simulate (cases, roads, SI parameters) and how it is checked and chunked."""

    cfg: dict  # resolved vehicle config (engineering units)
    mc: dict  # resolved [montecarlo] section
    cases: tuple  # of Case; item = road * n_cases + case
    params: Any  # Params pytree, leaves stacked over designs (numpy, SI)
    design_of_case: np.ndarray
    gd_of_case: np.ndarray  # ISO 8608 Gd(n0), m^3
    speed_of_case: np.ndarray  # m/s
    route_of_case: Any  # the route of each case (a Route, leaves (n_cases, ...)), or None without a route
    opts: Any  # Options (static)
    fallback_opts: Any  # Options with montecarlo.fallback_method, or None
    road_length_m: float
    spec: dict  # everything that sets a road's numbers (the chunks' specification)
    step: Any = None  # the StepChoice of solver.dt_s = "auto", None for a given step
    arithmetic: str = "float64"  # the roads' runs': montecarlo.arithmetic resolved (chosen where it is "auto")

    @property
    def n_cases(self) -> int:
        return len(self.cases)

    @property
    def n_roads(self) -> int:
        return self.mc["n_roads"]

    @property
    def n_items(self) -> int:
        return self.n_roads * self.n_cases

    @property
    def metrics(self) -> tuple:
        return tuple(self.mc["metrics"])

    @property
    def kept(self) -> tuple:
        """The metrics every road keeps: the study's, and those of the range-of-validity checks."""
        return self.metrics + tuple(m for m in report.VALIDITY_METRICS if m not in self.metrics)

    @property
    def arrays(self) -> tuple:
        """The arrays of every chunk and of the results: the kept metrics, diverged_step and fallback."""
        return self.kept + ("diverged_step", "fallback")

    @property
    def criteria(self) -> tuple:
        return tuple(parse_criterion(t) for t in self.mc["criteria"])

    @property
    def spec_hash(self) -> str:
        return digest(self.spec)

    @property
    def code_hash(self) -> str:
        return code_hash()


def size(cfg: dict, mc: dict):
    """The study's size (:func:`diffsusp.setup.budget.size`): every case's roads, a chunk in memory at once."""
    n_cases = len(mc["designs"]) * len(mc["classes"]) * len(mc["speeds_kmh"])
    return budget.size(cfg, runs=mc["n_roads"] * n_cases, batch=mc["chunk_size"], trace=False,
                       speed_kmh=max(mc["speeds_kmh"]), speed_key="montecarlo.speeds_kmh",
                       runs_key="montecarlo.n_roads", batch_key="montecarlo.chunk_size")


def _design_config(cfg: dict, design: dict, where: str) -> dict:
    """The config of one design: its values on top of the study's config, checked as the loader checks them."""
    try:
        return C.with_values(cfg, design["set"])
    except ConfigError as e:
        named = e.key.split(".")[0] in C.SECTIONS and "." in e.key  # a section's key, or a row of its table's
        raise ConfigError(f"{where}.{e.key}" if named else where, e.value, e.allowed) from None


def load(path=None, overrides: Sequence[str] = (), warn=C.warn, log=None, yes: bool = True) -> Study:
    """The study of a TOML file and ``section.key=value`` overrides (``montecarlo.*`` ones included).

    Validates everything before anything runs (ConfigError naming the key): every section with the
    package's config loader (``[montecarlo]`` is :data:`SECTION`), every design's overrides (errors name
    ``montecarlo.designs[i].section.key``), the size (``yes``: a long run is allowed), and the time step of
    every design against the stability limit; then chooses an "auto" step (its trials through ``log``).
    """
    import jax

    from ...core import road as R

    cfg = C.load_config(path, overrides, sections=(SECTION,))
    mc = cfg.pop(SECTION.name)
    if cfg["road"]["kind"] != "iso8608":
        raise ConfigError("road.kind", cfg["road"]["kind"],
                          '"iso8608": a Monte-Carlo study draws random ISO 8608 roads')

    budget.check({**cfg, SECTION.name: mc}, size(cfg, mc), yes=yes)  # before any road or compilation (the step's pilot)
    designs = [_design_config(cfg, d, f"montecarlo.designs[{i}]") for i, d in enumerate(mc["designs"])]
    auto = cfg["solver"]["dt_s"] == C.AUTO  # the step is chosen once every design has passed its checks
    opts = dataclasses.replace(build.to_options(cfg, dt_s=1e-3 if auto else None), save_every=0,
                               operation=_operation_needs(mc, designs))  # the designs' checks see the circuit
    fallback = dataclasses.replace(opts, method=mc["fallback_method"]) if mc["fallback_method"] else None
    params, resolved = [], []
    pending = C.implausible({**cfg, SECTION.name: mc})  # printed once every design has passed its checks
    for d, dcfg in zip(mc["designs"], designs):
        pending += [f"design {d['name']!r}: {text}" for text in C.implausible(dcfg) if text not in pending]
        p = build.to_params(dcfg)
        for o in (opts, fallback) if fallback else (opts,):
            try:
                build.unstable_check(p, o) if auto else build.step_check(p, o, pending.append)
            except ConfigError as e:
                raise ConfigError(e.key, e.value, f"{e.allowed} (design {d['name']!r}, method {o.method})") from None
        group_bar = build.static_bar(dcfg)
        acc = dcfg["accumulator"]
        precharge = np.broadcast_to(np.asarray(acc["precharge_bar"], dtype=float), group_bar.shape)
        if acc["connected"] and np.any(precharge >= group_bar):
            pending.append(f"design {d['name']!r}: accumulator.precharge_bar = {acc['precharge_bar']} bar is not "
                           f"below the static cylinder pressure {np.round(group_bar, 1).tolist()} bar of every group: "
                           "those accumulators stay empty at rest")
        imp = dcfg["impact"]
        if "impact_pressure_bar" in mc["metrics"] and (imp["force_N"] == 0 or imp["time_s"] >= opts.duration_s):
            pending.append(f"design {d['name']!r}: no impact within the run (impact.force_N = {imp['force_N']:g} N "
                           f"at impact.time_s = {imp['time_s']:g} s, solver.duration_s = {opts.duration_s:g} s): "
                           + ("impact_pressure_bar is 0" if imp["time_s"] >= opts.duration_s else
                              "impact_pressure_bar is the road's own pressure rise after impact.time_s"))
        params.append(jax.tree.map(lambda a: np.asarray(a, dtype=float), p))
        resolved.append({k: dcfg[k.split(".")[0]][k.split(".")[1]] for k in d["set"]})

    support = _stability_needs(mc, designs)
    opts, fallback = (o and dataclasses.replace(o, support=support) for o in (opts, fallback))
    # An "auto" step: every design on the roughest class at the fastest speed (a route's speeds scaled with it),
    # whose roads excite the fastest content.
    fastest = float(max(mc["speeds_kmh"]))
    worst = {"road.class": max(mc["classes"], key=R.class_roughness)}
    # solver.method = "auto" chooses from the methods but the fallback (which recomputes the diverged roads).
    choice = build.step_choice(cfg, [C.at_speed(C.with_values(d, worst), fastest) for d in designs], log,
                               exclude=(mc["fallback_method"],) if mc["fallback_method"] else (),
                               float32=mc["arithmetic"] == "auto")
    arithmetic = resolve_arithmetic(mc["arithmetic"], choice, cfg["solver"]["tolerance_bar"])
    if choice:
        opts = dataclasses.replace(opts, dt_s=choice.dt_s, method=choice.method)
        fallback = fallback and dataclasses.replace(fallback, dt_s=choice.dt_s)
        pending += [text] if (text := build.unmet_tolerance(choice)) else []
        for p in params if fallback else ():  # the fallback method runs at the same step: stable there too
            build.step_check(p, fallback, pending.append, chosen=True)
    for text in pending:
        warn(text)
    cases = tuple(Case(d["name"], c, v) for d in mc["designs"] for c in mc["classes"] for v in mc["speeds_kmh"])
    names = [d["name"] for d in mc["designs"]]
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *params)
    # A case's route: its design's, its speed profile scaled to the case's speed (docs/model.md section 10).
    case_cfgs = [C.at_speed(designs[names.index(c.design)], c.speed_kmh) for c in cases]
    routes = _case_routes(cases, case_cfgs)
    length = R.road_length_m(1.0, max(build.travel_m(c) for c in case_cfgs))
    spec = {
        "format": CHUNK_FORMAT,
        "config": cfg,
        "designs": [{"name": d["name"], "set": r} for d, r in zip(mc["designs"], resolved)],
        "cases": [dataclasses.asdict(c) for c in cases],
        "seed": mc["seed"],
        "metrics": list(mc["metrics"]),
        "metrics_from_s": cfg["solver"]["metrics_from_s"],
        "dt_s": opts.dt_s,
        "method": opts.method,
        "fallback_method": mc["fallback_method"],
        "arithmetic": arithmetic,
        "road_length_m": length,
        "road_ds_m": C.ROAD_DS_M,
        "key_derivation": "fold_in(PRNGKey(seed), road)",
    }
    return Study(
        cfg=cfg, mc=mc, cases=cases, params=stacked,
        design_of_case=np.array([names.index(c.design) for c in cases], dtype=np.int32),
        gd_of_case=np.array([R.class_roughness(c.road_class) for c in cases]),
        speed_of_case=np.array([c.speed_kmh * U.KMH for c in cases]), route_of_case=routes,
        opts=opts, fallback_opts=fallback, road_length_m=length, spec=spec, step=choice, arithmetic=arithmetic,
    )


def resolve_arithmetic(asked: str, choice, tolerance_bar: float) -> str:
    """montecarlo.arithmetic as the roads run it: "auto" is float32 where the step's pilot found float32 within
    :data:`diffsusp.stepsize.ROUNDING_SHARE` of the tolerance of float64 at the chosen step (about 1.7 times as many
    roads a second: docs/performance.md), else float64 (a given step has no pilot to find it)."""
    from ...core import stepsize

    if asked != "auto":
        return asked
    difference = None if choice is None else choice.float32_difference_bar
    return "float32" if difference is not None and difference <= stepsize.ROUNDING_SHARE * tolerance_bar else "float64"


def _stability_needs(mc: dict, designs: list) -> tuple:
    """The support (``Options.support``) of a study that lists a stability metric, () otherwise. It needs a centre
    of gravity's height and a support polygon in every design (the base config's height may be 0 where the
    designs set theirs): without them the metric is absent, so the criterion or the column is refused (naming
    the key)."""
    if "min_stability_angle_deg" not in mc["metrics"]:
        return ()
    for i, d in enumerate(designs):
        if not d["vehicle"]["cg_z_m"] > 0:
            where = f"montecarlo.designs[{i}].vehicle.cg_z_m" if "vehicle.cg_z_m" in mc["designs"][i]["set"] \
                else "vehicle.cg_z_m"
            raise ConfigError(where, d["vehicle"]["cg_z_m"], "> 0 (m, the centre of gravity's height above the "
                              "ground) for the metric min_stability_angle_deg (montecarlo.metrics or criteria)")
    support = build.to_options(designs[0], dt_s=1e-3).support  # any step: the grouping is read
    if not support:
        raise ConfigError("hydraulics.groups", designs[0]["hydraulics"]["groups"],
                          "three or more groups whose load centres span a support polygon, for the metric "
                          "min_stability_angle_deg (montecarlo.metrics or montecarlo.criteria)")
    return support


def _operation_needs(mc: dict, designs: list) -> bool:
    """Whether the study's runs carry the supply circuit (``Options.operation``): where some design has levelling
    on or events (docs/model.md section 11). Every design then needs as many events (one program runs them all),
    and an event metric needs events in every design (refused naming the key otherwise)."""
    from .section import EVENT_METRICS

    counts = [len(d["operation"]["events"]) for d in designs]
    if len(set(counts)) > 1:
        i = next(i for i, c in enumerate(counts) if c != counts[0])
        where = f"montecarlo.designs[{i}].operation.events" if "operation.events" in mc["designs"][i]["set"] \
            else "operation.events"
        raise ConfigError(where, designs[i]["operation"]["events"],
                          f"as many events as every other design ({counts[0]}): one program runs them all")
    asked = [m for m in mc["metrics"] if m in EVENT_METRICS]
    if asked and not counts[0]:
        raise ConfigError("operation.events", [], f"at least one lift or lower event for the metric {asked[0]} "
                          "(montecarlo.metrics or montecarlo.criteria)")
    return any(C.operation_active(d) for d in designs)


def _case_routes(cases: tuple, case_cfgs: list):
    """Every case's route stacked over the cases (a Route, leaves (n_cases, K)), None where no design has one;
    the designs' routes need one number of segments (one program runs them all)."""
    import jax

    counts = [len(c["route"]["segments"]) for c in case_cfgs]
    if not any(counts):
        return None
    odd = next((k for k, n in enumerate(counts) if n != counts[0]), None)
    if odd is not None:
        raise ConfigError("route.segments", f"{counts[odd]} segments in design {cases[odd].design!r}",
                          f"the same number of segments in every design ({counts[0]} in {cases[0].design!r}): "
                          "one program runs them all")
    routes = [build.route_of(c) for c in case_cfgs]
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x, dtype=float) for x in xs]), *routes)


# ------------------------------------------------------------------------------------- batched computation
@dataclasses.dataclass(frozen=True)
class RoadProgram:
    """One device's share of a chunk (the local program of :func:`diffsusp.io.batch.run`): its roads drawn from
    their keys, its designs taken from the stacked ones, and ``simulate`` on them as one native batch.

    Its fields are the study's static road settings and kept metrics; equal instances are equal programs,
    so every chunk (and every study with the same structure) reuses one compilation.
    """

    road_length_m: float
    ds_m: float
    n_min_per_m: float
    n_max_per_m: float
    metrics: tuple
    varied: tuple = ()  # per leaf of the stacked designs' params: whether the designs differ in it
    route_varied: tuple = ()  # per leaf of the stacked cases' routes: whether the cases differ in it
    float32: bool = False  # the roads and designs run in float32 (montecarlo.arithmetic), the metrics kept in float64

    def road(self, road_idx, case, key, gd, speed, routes=None):
        import jax

        from ...core import road as R

        wheel = R.iso8608_road(jax.random.fold_in(key, road_idx), length_m=self.road_length_m,
                               speed_mps=speed[case], ds_m=self.ds_m, n_min_per_m=self.n_min_per_m,
                               n_max_per_m=self.n_max_per_m, gd_n0_m3=gd[case])
        if routes is None:
            return wheel
        return dataclasses.replace(wheel, route=jax.tree.map(lambda v: v[case], routes))

    def shared_route(self, batched, routes):
        """The batch's route: a field in which the cases differ per trajectory, one they share taken once
        (route.batch_axes). Cases that differ in speed only share the ground, and one table of it serves the
        batch: a route costs it about two thirds as much so (docs/performance.md)."""
        import jax

        leaves, tree = jax.tree.flatten(batched)
        varied = self.route_varied or (True,) * len(leaves)
        return jax.tree.unflatten(tree, [b if v else r[0] for b, r, v in zip(leaves, jax.tree.leaves(routes), varied)])

    def designs(self, params, design):
        """Each item's parameters: a leaf in which the designs differ is taken per item ((items,) leaves); one
        they share stays one value, shared by the batch. A run with per-trajectory parameters costs about 1.5x
        one with shared ones (docs/performance.md), and most designs change one or two keys."""
        import jax

        leaves, tree = jax.tree.flatten(params)
        varied = self.varied or (True,) * len(leaves)
        n = design.shape[0]

        def one(a, differs):
            if differs:
                return a[design]
            a = a[0]
            # A shared leaf whose first axis happens to be the batch's size would read as per trajectory
            # (simulate.batch_axes): give it the batch axis explicitly.
            return jax.numpy.broadcast_to(a, (n,) + a.shape) if a.ndim and a.shape[0] == n else a

        return jax.tree.unflatten(tree, [one(a, d) for a, d in zip(leaves, varied)])

    def __call__(self, opts, road_idx, case, key, gd, speed, routes, design_of_case, params) -> dict:
        import jax

        from ...core.simulate import simulate
        from ...core.model import as_float32

        wheels = jax.vmap(self.road, in_axes=(0, 0, None, None, None, None))(road_idx, case, key, gd, speed, routes)
        if routes is not None:
            wheels = dataclasses.replace(wheels, route=self.shared_route(wheels.route, routes))
        p = self.designs(params, design_of_case[case])
        if self.float32:  # the roads drawn in float64 as always, then rounded: the same roads in either arithmetic
            p, wheels = as_float32(p), as_float32(wheels)
        res = simulate(p, wheels, opts)  # one native batch (trajectories on the trailing axis of the state)
        out = {m: jax.numpy.asarray(res.metrics[m], float) for m in self.metrics}
        out["diverged_step"] = res.diverged_step
        return out


def diagnose_item(study: Study, item: int):
    """Simulate one item alone and raise the SimulationError of :func:`diffsusp.simulate.check`: when, which
    state, the cause and the advice that fits it (for a study in which every road diverged)."""
    import jax

    from ...core.simulate import SimulationError, check, simulate

    case, road_idx = item % study.n_cases, item // study.n_cases
    key = np.asarray(jax.random.PRNGKey(study.mc["seed"]))
    wheel = road_program(study).road(road_idx, case, key, study.gd_of_case, study.speed_of_case,
                                     study.route_of_case)
    params = B.take(study.params, study.design_of_case[case])
    result = simulate(params, wheel, study.opts)
    c = study.cases[case]
    try:
        check(result, study.opts, params, wheel)
    except SimulationError as e:
        raise SimulationError(f"no road gave a result: all {study.n_items} simulations diverged with "
                              f"{study.opts.method}" + (f" and {study.mc['fallback_method']}" if study.fallback_opts
                                                        else "") + f"; road {road_idx} of {c.label}: {e}") from None
    raise SimulationError(f"no road gave a result: all {study.n_items} simulations diverged with {study.opts.method}, "
                          f"though road {road_idx} of {c.label} alone did not: report this")


def road_program(study: Study) -> RoadProgram:
    import jax

    road = study.cfg["road"]
    differs = lambda tree: tuple(bool(np.any(a != a[:1])) for a in jax.tree.leaves(tree))  # noqa: E731
    return RoadProgram(study.road_length_m, C.ROAD_DS_M, road["n_min_per_m"], road["n_max_per_m"], study.kept,
                       differs(study.params), differs(study.route_of_case) if study.route_of_case is not None else (),
                       study.arithmetic == "float32")


def compute_items(study: Study, items, batch: Optional[int] = None) -> dict:
    """Metrics of the given global items (1-D ints), in one call padded to ``batch`` items.

    Items on which ``solver.method`` diverged are recomputed with ``montecarlo.fallback_method`` if one is
    set (a second, smaller call). Returns {metric: (n,) or (n, 4), "diverged_step": (n,) (-1: finite),
    "fallback": (n,) 1 where the fallback method gave the numbers}, numpy, in the metrics' units.
    """
    import jax

    items = np.asarray(items, dtype=np.int64)
    road_idx = (items // study.n_cases).astype(np.int32)
    case = (items % study.n_cases).astype(np.int32)
    key = np.asarray(jax.random.PRNGKey(study.mc["seed"]))  # raw uint32 key data, the same on every host
    shared = (key, study.gd_of_case, study.speed_of_case, study.route_of_case, study.design_of_case, study.params)
    return B.run(road_program(study), (road_idx, case), shared, study.opts, fallback_opts=study.fallback_opts,
                 batch=batch)


# ------------------------------------------------------------------------------------------- chunk files
def chunk_store(study: Study, out_dir: str) -> ChunkStore:
    """The study's chunk files in ``out_dir/chunks`` and its ``out_dir/plan.json``, checked against its spec."""
    return ChunkStore(out_dir, SECTION.name, study.spec, study.n_items, study.mc["chunk_size"],
                      names=study.arrays,
                      remedy="delete it (its roads are recomputed) or choose another --out",
                      differs="different config, designs, cases, seed, metrics or road length",
                      plan_hint=f"montecarlo.chunk_size = {study.mc['chunk_size']} or montecarlo.n_roads = "
                                f"{study.n_roads}")


# ------------------------------------------------------------------------------------------------ progress
def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else (f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s")


class Progress:
    """A progress bar with roads per second and the estimated time to finish (stderr).

    The rate counts only simulations run in this session, and from the end of the first chunk on (the first
    includes the compilation); on a terminal the bar redraws in place, otherwise a line at most every 10 s.
    """

    def __init__(self, total: int, done: int, stream=None, width: int = 24):
        self.total, self.done, self.width = total, done, width
        self.stream = sys.stderr if stream is None else stream
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()
        self.t_first, self.n_first, self.last = None, 0, -math.inf

    def rate(self) -> float:
        now = time.perf_counter()
        if self.t_first is not None and self.done > self.n_first and now > self.t_first:
            return (self.done - self.n_first) / (now - self.t_first)
        return math.nan

    def update(self, n_new: int, chunks_text: str):
        self.done += n_new
        now = time.perf_counter()
        first = self.t_first is None
        if first:
            self.t_first, self.n_first = now, self.done
            rate = n_new / max(now - self.t0, 1e-9)  # includes compilation
        else:
            rate = self.rate()
        frac = self.done / max(self.total, 1)
        bar = "#" * int(round(frac * self.width))
        eta = (self.total - self.done) / rate if rate > 0 else math.inf
        line = (f"  [{bar:<{self.width}}] {100 * frac:5.1f}%  {chunks_text}  {self.done}/{self.total} roads  "
                f"{rate:.2f} roads/s{' (incl. compile)' if first else ''}  ETA {_clock(eta)}")
        finished = self.done >= self.total
        if self.tty:
            self.stream.write("\r" + line + ("\n" if finished else ""))
        elif first or finished or now - self.last >= 10.0:
            self.stream.write(line + "\n")
            self.last = now
        self.stream.flush()


# --------------------------------------------------------------------------------------------- running it
@dataclasses.dataclass
class Outcome:
    complete: bool
    results: Optional[dict]  # {metric: (n_cases, n_roads[, 4])}, "diverged_step": (n_cases, n_roads)
    stats: Optional[dict]
    computed_chunks: int
    reused_chunks: int
    run: dict


def run(study: Study, out_dir: str, *, resume: bool = False, max_chunks: Optional[int] = None, stream=None,
        log=None) -> Outcome:
    """Run (or continue) the study into ``out_dir``; writes the outputs when every chunk is done.

    resume: reuse the chunk files already in ``out_dir/chunks`` (each checked; any bad file raises
    ConfigError); without it a folder holding chunk files is refused. max_chunks: compute at most this many
    chunks in this session, then return (``Outcome.complete`` False; continue with ``resume=True``).
    """
    import jax

    log = (lambda text: print(text, flush=True)) if log is None else log
    t_start = time.perf_counter()
    store = chunk_store(study, out_dir)
    chunks = store.chunks
    reused = store.done(resume)
    todo = store.todo(reused)
    devices = jax.devices()
    # One batch size for every chunk (one compilation), no larger than the study: a small study is not padded
    # up to a chunk it does not fill.
    batch = B.padded_batch(min(study.mc["chunk_size"], study.n_items), len(devices))
    store.prepare(montecarlo=study.mc)
    log(f"montecarlo: {study.n_cases} case(s) x {study.n_roads} road(s) = {study.n_items} simulations of "
        f"{study.opts.duration_s:g} s ({study.opts.method}, dt {study.opts.dt_s:g} s, {study.arithmetic}); "
        f"{len(chunks)} chunk(s) of "
        f"{study.mc['chunk_size']}, {len(reused)} already done; {len(devices)} device(s) "
        f"({devices[0].platform}), {batch // len(devices)} simulation(s) per device per call")

    progress = Progress(study.n_items, sum(b - a for a, b in reused), stream)
    computed, new = 0, {}
    t_compute = time.perf_counter()
    for start, stop in todo:
        if max_chunks is not None and computed >= max_chunks:
            break
        arrays = compute_items(study, np.arange(start, stop), batch)
        store.write(start, stop, arrays)
        new[(start, stop)] = arrays
        computed += 1
        progress.update(stop - start, f"{len(reused) + computed}/{len(chunks)} chunks")
    compute_s = time.perf_counter() - t_compute
    run_info = {"devices": [str(d) for d in devices], "device_count": len(devices),
                "process_count": jax.process_count(),
                "platform": devices[0].platform, "padded_batch": batch,
                "roads_recomputed_with_fallback": int(sum(int(a["fallback"].sum()) for a in new.values())),
                "chunks_computed": computed, "chunks_reused": len(reused), "compute_wall_s": compute_s,
                "simulations_computed": sum(b - a for a, b in new),
                "roads_per_s_after_first_chunk": progress.rate() if computed > 1 else None}
    done = {**reused, **new}
    if len(done) < len(chunks):
        log(f"stopped after {computed} chunk(s) this session ({len(done)}/{len(chunks)} done); continue with --resume")
        return Outcome(False, None, None, computed, len(reused), run_info)

    results = assemble(study, store.concatenate(done, study.arrays))
    if not np.any(results["diverged_step"] < 0):
        diagnose_item(study, 0)  # raises: a study without a single result is no study (its chunks are kept)
    stats = statistics(study, results)
    for text in stats["warnings"]:
        C.warn(text)
    run_info["total_wall_s"] = time.perf_counter() - t_start
    if is_writer():
        log(f"writing {out_dir}{os.sep}")
        write_outputs(study, results, stats, run_info, out_dir, log)
    return Outcome(True, results, stats, computed, len(reused), run_info)


def assemble(study: Study, items: dict) -> dict:
    """The chunks' arrays joined in item order (:meth:`ChunkStore.concatenate`) -> {name: (n_cases, n_roads[, 4])}
    in case and road order (items are road-major)."""
    out = {}
    for name in study.arrays:
        flat = items[name]
        out[name] = np.ascontiguousarray(np.swapaxes(flat.reshape((study.n_roads, study.n_cases) + flat.shape[1:]),
                                                     0, 1))
    return out


# ---------------------------------------------------------------------------------------------- statistics
def validity(study: Study, results: dict) -> list:
    """The range-of-validity warnings of every case (:func:`diffsusp.io.report.validity` over its valid roads)."""
    lines = []
    for i, case in enumerate(study.cases):
        ok = results["diverged_step"][i] < 0
        if not ok.any():
            continue
        params = B.take(study.params, study.design_of_case[i])
        found = report.validity({m: results[m][i][ok] for m in report.VALIDITY_METRICS if m in results}, params,
                                study.cfg)
        lines += [f"{case.label}: {text}" for text in found]
    return lines


def statistics(study: Study, results: dict) -> dict:
    """The content of stats.json: per case, per metric (worst cylinder) and per criterion."""
    mc = study.mc
    cases = []
    for i, case in enumerate(study.cases):
        ok = results["diverged_step"][i] < 0
        n = int(ok.sum())
        entry = {**dataclasses.asdict(case), "n_roads": study.n_roads, "n_diverged": int((~ok).sum()),
                 "n_fallback": int(results["fallback"][i].sum()), "metrics": {}, "criteria": {}}
        for m in study.metrics:
            entry["metrics"][m] = describe(worst(m, results[m][i])[ok], mc["precision_mean_rel"])
        for c in study.criteria:
            k = int(c.exceeds(worst(c.metric, results[c.metric][i])[ok]).sum())
            if n:
                p = k / n
                lo, hi = wilson_interval(k, n)
                need = roads_for_probability(p, mc["precision_probability"])
            else:
                p, lo, hi, need = float("nan"), float("nan"), float("nan"), None
            entry["criteria"][c.text] = {"metric": c.metric, "op": c.op, "threshold": c.threshold, "count": k, "n": n,
                                         "probability": p, "ci95": [float(lo), float(hi)],
                                         "roads_for_precision": need}
        cases.append(entry)
    return {
        "format": STATS_FORMAT,
        "spec_hash": study.spec_hash,
        "code_hash": study.code_hash,
        "n_roads": study.n_roads,
        "seed": mc["seed"],
        "statistic": "per-corner metrics reduced to the worst cylinder: max over FL FR RL RR (min for "
                     "min_pressure_bar); roads that diverged (also with the fallback method, if any) excluded "
                     "(n_diverged); n_fallback roads computed with the fallback method",
        "method": study.opts.method,
        "dt_s": study.opts.dt_s,
        "step": report.step_summary(study.step, study.opts.dt_s),
        "fallback_method": study.mc["fallback_method"] or None,
        "arithmetic": study.arithmetic,
        "confidence": CONFIDENCE,
        "z": Z95,
        "interval_of_probability": "Wilson score",
        "precision_probability": mc["precision_probability"],
        "precision_mean_rel": mc["precision_mean_rel"],
        "units": {m: files.unit_of(m) for m in study.metrics},
        "cases": cases,
        "warnings": validity(study, results),
        "config": {**study.cfg, SECTION.name: mc},
    }


# ------------------------------------------------------------------------------------------------ throughput
def throughput(study: Study, batch_sizes: Sequence[int], repeats: int = 1, log=print) -> list:
    """Roads per second at each batch size (simulations per call), compilation excluded.

    For each size: one call to compile (timed apart), then ``repeats`` timed calls on the study's first items.
    """
    import jax

    rows = []
    n_dev = len(jax.devices())
    for b in batch_sizes:
        b_pad = B.padded_batch(b, n_dev)
        items = np.arange(min(b, study.n_items))
        t = time.perf_counter()
        compute_items(study, items, b_pad)
        first = time.perf_counter() - t
        t, cpu = time.perf_counter(), time.process_time()
        for _ in range(repeats):
            compute_items(study, items, b_pad)
        wall = (time.perf_counter() - t) / repeats
        cpu = (time.process_time() - cpu) / repeats  # all threads of this process: less sensitive to other load
        rows.append({"batch": b_pad, "devices": n_dev, "first_call_s": first, "call_s": wall, "call_cpu_s": cpu,
                     "roads_per_s": b_pad / wall, "s_per_road": wall / b_pad, "cpu_s_per_road": cpu / b_pad})
        log(f"  batch {b_pad:5d}: first call (compile + run) {first:7.1f} s, then {wall:7.2f} s per call = "
            f"{b_pad / wall:7.2f} roads/s ({wall / b_pad * 1e3:.1f} ms wall, {cpu / b_pad * 1e3:.1f} ms CPU per road)")
    return rows
