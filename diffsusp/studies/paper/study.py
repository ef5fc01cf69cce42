"""The paper's study, reproduced as batched runs: volume and precharge sweeps, accumulator off and on.

The paper sizes its accumulator from two sweeps on one class B road at 10 km/h with the 1e4 N impact at
10 s (Fig. 11: volumes at 30 bar; Fig. 12: precharges at 0.75 L), then compares the accumulator isolated
and connected in cylinder pressure (Fig. 16) and platform height (Fig. 17), against the criteria impact
pressure <= 20 bar and platform height change < 50 mm (the paper's section 5). Here every design runs on a
batch of roads (the paper used one), and two stages are added that explain what the sweeps show:

====================  =============================================================================
stage                 designs (one accumulator per cylinder)
====================  =============================================================================
``volume``            V0 in ``volumes_L`` at the base precharge (the paper's Fig. 11: 30 bar)
``precharge``         p0 in ``precharges_bar`` at the base volume (the paper's Fig. 12: 0.75 L)
``offon``             accumulators isolated (2/2 valve closed) and the base design, on the same
                      roads plus a flat road (the flat road isolates the response to the impact alone)
``degeneracy``        V0 in ``volumes_L`` at the precharge that keeps V0 * p0_abs of the base design:
                      with isothermal charging the gas volume at the working point is
                      ``V_g = V0 p0_abs / p_abs`` (docs/model.md section 4), so these designs are one and
                      the same gas spring until a diaphragm stop is reached
====================  =============================================================================

Batching: a stage's designs x roads are cut into chunks of ``batch`` (design, road) pairs; each chunk is one
call of :func:`diffsusp.io.batch.run` (one native batch of :func:`diffsusp.simulate.simulate` on the
pre-generated, stacked roads, the last chunk padded), so a single compilation serves every stage. Each
finished chunk is kept in a :class:`diffsusp.io.store.ChunkStore` under ``out/.paper-partial/<stage>-<plan>``
(``<plan>``: a hash of the stage's designs, roads, parameters, options, chunk size and the model's
sources): a killed run resumes from its chunks, a run with another plan computes its own, and the folder
is removed once the outputs are written. Roads are the ISO 8608 roads of the config with seeds
``road.seed + i``, i < ``seeds``: road 0 is the one ``diffsusp simulate`` drives on. The metrics are the
online ones of :mod:`diffsusp.metrics` (every 1 ms step); the time series are decimated to 10 ms for the
figures only.

Outputs in one folder, all or none (:class:`diffsusp.io.files.Outputs`): ``sweeps.csv`` (one row per design
and road, every metric, units in the names), ``traces.csv`` (the time series of road 0 that the time
figures show), ``summary.json`` (statistics over the roads, the best design of each sweep, the criteria,
off/on, the paper's numbers next to ours, the modes of the model linearised at rest) and the figures of
:mod:`diffsusp.studies.paper.plots`, drawn from the CSV files as read back, so what is plotted is what is written.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ...core import params as P
from ...core.params import cylinder_labels
from ...core.stepsize import REFERENCE_DT_S
from ...errors import ConfigError
from ...io import batch as B
from ...io import files, report, store
from ...units import BAR, LITRE
from .report import (_LINEAR_PER_CYLINDER, _LINEAR_SCALAR, TRACE_DIGITS, linear_columns, linear_summary, read_csv,
                     summarise, sweep_columns, sweep_rows, trace_columns, trace_rows)
from .section import Stage, Study, stages

# The names of the study's section and report are the study's too (diffsusp.studies.paper.study.PAPER_REPORTED, ...).
from .report import LINEAR_METHOD, design_stats, in_order, road_name, select  # noqa: F401
from .section import (HEIGHT_LIMIT_MM, IMPACT_LIMIT_BAR, PAPER_PRECHARGES_BAR, PAPER_REPORTED,  # noqa: F401
                      PAPER_VOLUMES_L, degenerate_precharge_bar, Design)

TABLES = ("sweeps.csv", "traces.csv", "summary.json")
WORK = ".paper-partial"  # the chunk stores of an unfinished run, inside the output folder


# ---------------------------------------------------------------------------------------------- the study
def step_variants(cfg: dict, study: Study) -> list:
    """The designs an "auto" step is chosen on: the ends of both sweeps and the accumulators off, so that every
    design of the study is run at one step that keeps the tolerance."""
    from ...setup import config as C

    v0, p0 = cfg["accumulator"]["volume_L"], cfg["accumulator"]["precharge_bar"]
    ends = {(v, p0) for v in (min(study.volumes_L), max(study.volumes_L))}
    ends |= {(v0, p) for p in (min(study.precharges_bar), max(study.precharges_bar))}
    out = [C.with_values(cfg, {"accumulator.volume_L": v, "accumulator.precharge_bar": p}) for v, p in sorted(ends)]
    return out + [C.with_values(cfg, {"accumulator.connected": False})]


# ------------------------------------------------------------------------------------------------ running
def road_batch(cfg: dict, seeds: int):
    """(wheels, seeds): the config's road for seeds road.seed + i stacked on a leading axis, plus one
    flat road (zeros, same grid) at index ``seeds``; ``seeds`` (list of int) is [] for a non-random road."""
    from ...setup import build

    road = cfg["road"]
    if road["kind"] == "iso8608":
        numbers = [road["seed"] + i for i in range(seeds)]
        if numbers[-1] >= 2**32:
            raise ConfigError("road.seed", road["seed"], f"a seed with road.seed + {seeds - 1} < 2^32")
        wheels = [build.wheel_input({**cfg, "road": {**road, "seed": s}}) for s in numbers]
    else:  # a flat road or a measured profile: one road, the spread over roads is not defined
        numbers, wheels = [], [build.wheel_input(cfg)]
    wheels.append(dataclasses.replace(wheels[0], h=jnp.zeros_like(wheels[0].h), dh=jnp.zeros_like(wheels[0].dh)))
    return jax.tree.map(lambda *a: jnp.stack(a), *wheels), numbers


def design_runs(opts, volume_m3, precharge_Pa, connected, road_index, base, wheels) -> dict:
    """The local program of :func:`diffsusp.io.batch.run`: item b runs design (volume_m3[b], precharge_Pa[b],
    connected[b]) (SI) on road ``road_index[b]`` of the stacked ``wheels``, ``base`` giving the rest, as one
    native batch of ``simulate``."""
    from ...core.simulate import simulate

    params = P.replace(base, accumulator__volume_m3=volume_m3, accumulator__precharge_Pa=precharge_Pa,
                       accumulator__connected=connected)
    res = simulate(params, B.take(wheels, road_index), opts)
    trace = {"t_s": res.trace["t_s"], "pressure_bar": res.trace["pressure_bar"], "height_mm": res.trace["height_mm"],
             "road_mm": res.trace["road_mm"][..., :2]}
    return {"metrics": res.metrics, "trace": trace, "diverged_step": res.diverged_step}


def run_chunk(base, volume_m3, precharge_Pa, connected, wheels, road_index, opts, batch: Optional[int] = None):
    """(metrics, trace, diverged_step) as numpy arrays with a leading item axis: :func:`design_runs` of the
    given items through :func:`diffsusp.io.batch.run`, padded to ``batch`` items (default: the item count
    rounded up to the device count)."""
    out = B.run(design_runs, (volume_m3, precharge_Pa, connected, road_index), (base, wheels), opts, batch=batch)
    return out["metrics"], out["trace"], out["diverged_step"]


def _jobs(stage: Stage, n_roads: int):
    """(design index, road index) of every trajectory of a stage; road index n_roads is the flat road."""
    roads = list(range(n_roads))
    if stage.flat_road:
        roads.append(n_roads)
    return [(d, r) for d in range(len(stage.designs)) for r in roads]


def _leaves(tree) -> dict:
    return {str(i): np.asarray(a) for i, a in enumerate(jax.tree.leaves(tree))}


def stage_store(stage: Stage, base, wheels, n_roads: int, opts, batch: int, work: str) -> store.ChunkStore:
    """The chunk store of a stage in ``work``: its spec is everything that sets a run's numbers (designs, jobs,
    the base parameters, the roads, the options); its folder is named after the spec, the chunk size and the
    model's sources, so a run with another plan or other model code never meets these chunks."""
    spec = {"stage": stage.name, "designs": [dataclasses.asdict(d) for d in stage.designs],
            "jobs": _jobs(stage, n_roads), "options": repr(opts), "params_sha256": store.data_hash(_leaves(base)),
            "roads_sha256": store.data_hash(_leaves(wheels))}
    plan = store.digest({"spec": spec, "batch": batch, "code": store.code_hash()})[:16]
    folder = os.path.join(work, f"{stage.name}-{plan}")
    return store.ChunkStore(folder, "paper", spec, len(spec["jobs"]), batch, key="--out",
                            remedy=f"delete {folder} (its runs are recomputed)",
                            differs="other designs, roads, parameters or options", plan_hint="--batch")


def run_stage(stage: Stage, base, wheels, n_roads: int, opts, batch: int, work: str,
              log: Callable[[str], None] = print):
    """Run every (design, road) of a stage; returns (jobs, metrics, traces, diverged) as numpy arrays
    with a leading job axis. Every finished chunk is kept in the stage's :func:`stage_store` in ``work``
    (a folder), and chunks already there are loaded instead of run."""
    jobs = _jobs(stage, n_roads)
    calls = B.padded_batch(batch, len(jax.devices()))  # one compiled shape for every chunk
    chunk_store = stage_store(stage, base, wheels, n_roads, opts, batch, work)
    chunks = chunk_store.chunks
    done = chunk_store.done()
    chunk_store.prepare(batch=batch)
    for c, (start, stop) in enumerate(chunks):
        if (start, stop) in done:
            log(f"      chunk {c + 1}/{len(chunks)}: loaded from an earlier run")
            continue
        ds = [stage.designs[d] for d, _ in jobs[start:stop]]
        t0 = time.perf_counter()
        metrics, trace, diverged = run_chunk(base, np.array([d.volume_L * LITRE for d in ds]),
                                             np.array([d.precharge_bar * BAR for d in ds]),
                                             np.array([1.0 if d.connected else 0.0 for d in ds]), wheels,
                                             np.array([r for _, r in jobs[start:stop]], dtype=np.int32), opts, calls)
        flat = {f"m:{k}": v for k, v in metrics.items()}
        flat.update({f"t:{k}": v for k, v in trace.items()})
        flat["diverged_step"] = diverged
        done[(start, stop)] = flat
        chunk_store.write(start, stop, flat)
        log(f"      chunk {c + 1}/{len(chunks)}: {stop - start} runs in {time.perf_counter() - t0:.1f} s")
    cat = chunk_store.concatenate(done)
    metrics = {k[2:]: v for k, v in cat.items() if k.startswith("m:")}
    traces = {k[2:]: v for k, v in cat.items() if k.startswith("t:")}
    return jobs, metrics, traces, cat["diverged_step"]


# -------------------------------------------------------------------------------------------------- study
def _static(params, opts, cylinder: int) -> dict:
    """The static pressure and cylinder force of the studied cylinder, and the pressure of every cylinder."""
    from ...core import hydraulics as H
    from ...core import model

    p = np.asarray(model.static_pressure(params, opts), dtype=float)
    return {"pressure_bar": float(p[cylinder]) / BAR, "force_kN": float(p[cylinder] * H.piston_area(params.cylinder)) / 1e3,
            "by_cylinder_bar": dict(zip(cylinder_labels(opts.n_lines), (p / BAR).tolist()))}


def modes(params, opts, connected: bool, min_hz: float = 0.05, max_hz: float = 15.0) -> list:
    """Oscillatory modes of the model linearised at rest (``model.linearise``) between ``min_hz`` and
    ``max_hz``: natural frequency f_n = |lambda| / 2 pi (Hz), damping ratio zeta = -Re(lambda) / |lambda|,
    and the platform motion with the largest share at the suspension points (heave, roll, pitch; "wheel
    hop" where the wheels move more than twice as much), accumulators isolated or connected."""
    from ...setup import build

    p = P.replace(params, accumulator__connected=jnp.asarray(1.0 if connected else 0.0))
    J = build.jacobian_at_rest(p, opts)  # the step check's compiled linearisation
    lam, vec = np.linalg.eig(J)
    veh = params.vehicle
    n = opts.n_cylinders
    # mrad -> mm at the outermost suspension points
    half = np.array([1.0, float(veh.track_m) / 2, float(np.max(np.abs(np.asarray(veh.axle_x_m) - veh.cg_x_m)))])
    out = []
    for k in np.argsort(np.abs(lam)):
        lk = lam[k]
        f_n = abs(lk) / (2 * np.pi)
        if lk.imag <= 0 or f_n > max_hz or f_n < min_hz:  # below min_hz: the neutral modes of linked groups
            continue
        platform = np.abs(vec[:3, k]) * half  # scaled state: mm, mrad
        wheel = np.max(np.abs(vec[3:3 + n, k]))
        motion = "wheel hop" if wheel > 2 * np.max(platform) else ("heave", "roll", "pitch")[int(np.argmax(platform))]
        out.append({"natural_frequency_hz": float(f_n), "damping_ratio": float(-lk.real / abs(lk)), "motion": motion})
    return out


def run_study(cfg: dict, study: Study, out: str, log: Callable[[str], None] = print) -> "StudyResult":
    """Run the study for a resolved config, write everything under ``out`` (all or none) and return
    summary.json's content, the figures and the paths written. Finished chunks are kept in ``out/.paper-partial``
    until the outputs are written, so an interrupted run resumes from them."""
    from ...setup import build
    from ...setup import config as C
    from . import plots as paper_plots

    t_start = time.perf_counter()
    labels = cylinder_labels(len(cfg["vehicle"]["axle_x_m"]))
    if study.corner not in labels:
        raise ConfigError("--corner", study.corner, "one of " + ", ".join(labels))
    if cfg["road"]["kind"] != "iso8608" and study.seeds != 1:
        log(f"      note: road.kind = {cfg['road']['kind']} is one road; the spread over roads is not defined")
    changes = {name: float(v) for name, v in (("solver.duration_s", study.duration_s),
                                              ("solver.metrics_from_s", study.metrics_from_s)) if v is not None}
    if changes:
        cfg = C.with_values(cfg, changes)
    stage_list = stages(cfg, study)
    n_stage = len(stage_list) + 2  # building, the stages, writing
    log(f"[1/{n_stage}] building the vehicle and {study.seeds} roads")
    run = build.run(cfg, log=log, variants=step_variants(cfg, study))
    params, opts = run.params, run.opts
    wheels, seeds = road_batch(cfg, study.seeds)
    n_roads = len(seeds) if seeds else 1
    static = _static(params, opts, labels.index(study.corner))
    work = os.path.join(out, WORK)
    log(f"      static {static['pressure_bar']:.1f} bar ({static['force_kN']:.1f} kN per cylinder); "
        f"{opts.duration_s:g} s at dt {opts.dt_s:g} s ({opts.method}), batches of {study.batch}")

    rows, trows, timing = [], [], {}
    for k, stage in enumerate(stage_list):
        n_jobs = len(_jobs(stage, n_roads))
        log(f"[{k + 2}/{n_stage}] {stage.title}: {len(stage.designs)} designs x {n_roads} roads"
            f"{' + flat road' if stage.flat_road else ''} = {n_jobs} runs")
        t0 = time.perf_counter()
        jobs, metrics, traces, diverged = run_stage(stage, params, wheels, n_roads, opts, study.batch, work, log)
        timing[stage.name] = time.perf_counter() - t0
        bad = int(np.sum(diverged >= 0))
        if bad:
            log(f"      warning: {bad} run(s) diverged (diverged_at_s in sweeps.csv); their metrics are of the "
                "state frozen at the last good step")
        rows += sweep_rows(stage, jobs, metrics, diverged, cfg, seeds, n_roads, opts)
        if stage.name != "degeneracy":
            trows += trace_rows(stage, jobs, traces, n_roads, cylinder_labels(opts.n_lines))
        log(f"      done in {timing[stage.name]:.1f} s ({timing[stage.name] / n_jobs:.2f} s per run incl. compile)")

    log(f"[{n_stage}/{n_stage}] writing {out}{os.sep}")
    with files.Outputs(out) as o:
        labels = cylinder_labels(opts.n_lines)
        written = [o.csv("sweeps.csv", sweep_columns(labels), rows),
                   o.csv("traces.csv", ["stage", "design", "road"] + trace_columns(labels), trows, digits=TRACE_DIGITS)]
        # the figures and the summary from what was written
        sweeps, traces = read_csv(o.path("sweeps.csv")), read_csv(o.path("traces.csv"))
        summary = summarise(sweeps, cfg, study, static)
        summary["modes_at_rest"] = {"off": modes(params, opts, False), "on": modes(params, opts, True)}
        summary.update({
            "study": {**dataclasses.asdict(study), "road_seeds": seeds, "duration_s": opts.duration_s,
                      "dt_s": opts.dt_s, "method": opts.method, "metrics_from_s": opts.metrics_from_s,
                      "stages": {s.name: [d.label for d in s.designs] for s in stage_list}},
            "step": report.step_summary(run.choice, opts.dt_s),  # how the step and the method were chosen
            "config": cfg,
            "units": {"pressure": "bar (gauge)", "volume": "L", "height": "mm", "time": "s"},
            "cylinders": list(labels),
        })
        drawn = paper_plots.draw(traces, sweeps, study.corner, C.with_values(cfg, {"solver.method": opts.method}),
                                 stage_list)  # the titles name the method the runs took
        figures = [o.figure(name, fig, study.dpi) for name, fig in drawn.items()]
        summary["run"] = {"wall_time_s": time.perf_counter() - t_start, "stage_wall_time_s": timing}
        written.append(o.json("summary.json", summary))
    shutil.rmtree(work, ignore_errors=True)
    return StudyResult(summary, drawn, written + figures)


class StudyResult(NamedTuple):
    summary: dict  # the content of summary.json
    figures: dict  # file name -> matplotlib Figure, as saved
    files: list  # the paths written: the tables (sweeps.csv, traces.csv, summary.json), then the figures


# ------------------------------------------------------------------------------------ the linear estimate
LINEAR_FILES = ("linear_sweeps.csv", "linear_summary.json", "linear_sweeps.png")


def linear_sweeps(cfg: dict, study: Study) -> tuple:
    """Every design of the study's stages on the linear estimate (one compiled call, the designs one after
    another so that no LAPACK call is batched: docs/model.md, "Linear analysis"; no roads, no time stepping): (rows, seconds of the evaluation after compilation, seconds of the compilation)."""
    from ...core import linear as L
    from ...setup import build

    run = build.at_rest(cfg, refuse_unstable=False)  # the estimate has no step
    params, opts, spectrum = run.params, run.opts, run.spectrum()
    designs = [(stage, d) for stage in stages(cfg, study) for d in stage.designs]
    v = jnp.asarray([d.volume_L * LITRE for _, d in designs])
    p = jnp.asarray([d.precharge_bar * BAR for _, d in designs])
    on = jnp.asarray([1.0 if d.connected else 0.0 for _, d in designs])

    def one(v, p, on):
        q = P.replace(params, accumulator__volume_m3=v, accumulator__precharge_Pa=p, accumulator__connected=on)
        return L.estimate(q, opts, spectrum)

    t0 = time.perf_counter()
    fn = jax.jit(lambda *a: jax.lax.map(lambda x: one(*x), a)).lower(v, p, on).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    est = jax.tree.map(np.asarray, fn(v, p, on))
    eval_s = time.perf_counter() - t0
    labels = cylinder_labels(opts.n_lines)
    rows = []
    for i, (stage, d) in enumerate(designs):
        row = [stage.name, d.label, d.volume_L, d.precharge_bar, "on" if d.connected else "off"]
        row += [float(est[k][i][j]) for k in _LINEAR_PER_CYLINDER for j in range(len(labels))]
        row += [float(est[k][i]) for k in _LINEAR_SCALAR]
        rows.append(row)
    return rows, eval_s, compile_s


def run_linear(cfg: dict, study: Study, out: str, log: Callable[[str], None] = print) -> "StudyResult":
    """The study's sweeps on the linear estimate, written under ``out`` (linear_sweeps.csv,
    linear_summary.json, linear_sweeps.png; all or none), labelled as such."""
    from . import plots as paper_plots

    if study.corner not in cylinder_labels(len(cfg["vehicle"]["axle_x_m"])):
        raise ConfigError("--cylinder", study.corner, "one of " + ", ".join(cylinder_labels(len(cfg["vehicle"]["axle_x_m"]))))
    log("[linear] the sweeps on the linear estimate (road spectrum, no time stepping)")
    rows, eval_s, compile_s = linear_sweeps(cfg, study)
    log(f"      {len(rows)} designs in {eval_s:.2f} s after {compile_s:.1f} s of compilation")
    labels = cylinder_labels(len(cfg["vehicle"]["axle_x_m"]))
    with files.Outputs(out) as o:
        written = [o.csv("linear_sweeps.csv", linear_columns(labels), rows)]
        table = read_csv(o.path("linear_sweeps.csv"))
        summary = linear_summary(table, cfg, study, eval_s, compile_s)
        fig = paper_plots.plot_linear_sweeps(table, study.corner, cfg)
        written.append(o.json("linear_summary.json", summary))
        written.append(o.figure("linear_sweeps.png", fig, study.dpi))
    return StudyResult(summary, {"linear_sweeps.png": fig}, written)
