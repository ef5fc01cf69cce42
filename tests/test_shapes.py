"""The shapes in the public signatures (diffsusp.shapes) against the arrays the functions take and return.

Every annotation is read from its ``Annotated`` metadata and parsed here; the dimension sizes are counted from
the inputs (the model's state table, the road's length and spacing), not read from the code under test. A
function that would compile a simulation runs under ``jax.eval_shape``: the traced program's shapes and
dtypes, without compiling it.
"""

import dataclasses
import functools
import inspect
import itertools
import math
import pathlib
import re
import typing

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.core import road as R
from diffsusp import shapes
from diffsusp.core.params import Accumulator, Vehicle
from diffsusp.core.simulate import SimulationError, batch_axes

SPEED = 10 / 3.6
DURATION_S = 0.05
SAVE_EVERY = 7  # does not divide the 50 steps: the trace's length is a ceiling
B = 5  # unlike every other size here, so that a swapped name cannot pass

ANNOTATED = {
    "simulate": diffsusp.simulate, "simulate_at": diffsusp.simulate_at, "check": diffsusp.check,
    "linearise": diffsusp.linearise, "static_pressure": diffsusp.static_pressure, "choose_step": diffsusp.choose_step,
    "iso8608_tracks": R.iso8608_tracks, "iso8608_road": R.iso8608_road, "flat_road": R.flat_road,
    "profile_from_arrays": R.profile_from_arrays, "profile_from_csv": R.profile_from_csv,
    "corner_history": R.corner_history,
}
CLASSES = (diffsusp.Result, shapes.Metrics, shapes.Trace, shapes.RouteTrace, shapes.StabilityTrace, shapes.StabilityMetrics, R.WheelInput,
           Vehicle, Accumulator)


def _hints(obj):
    """Name -> annotation of a function's parameters and return ("return"), or of a class's fields."""
    if inspect.isclass(obj):
        return typing.get_type_hints(obj, include_extras=True)
    sig = inspect.signature(obj, eval_str=True)
    hints = {n: p.annotation for n, p in sig.parameters.items() if p.annotation is not inspect.Parameter.empty}
    return hints | {"return": sig.return_annotation}


def _annotations(hint):
    """The ``Annotated`` hints inside ``hint`` (itself, an Optional's, a tuple's items)."""
    if typing.get_origin(hint) is typing.Annotated:
        return [hint]
    return [a for arg in typing.get_args(hint) for a in _annotations(arg)]


def _meta(hint):
    """(shape string, dtype kind) of an annotated hint; Optional unwrapped."""
    (found,) = _annotations(hint)
    _, shape, *kind = typing.get_args(found)
    return shape, (kind[0] if kind else "float")


def _axes(spec):
    """[(dimension name or fixed length, optional)] of a shape string such as "(B?, n_cyl)"."""
    assert re.fullmatch(r"\((\s*\w+\??\s*(,\s*\w+\??\s*)*,?)?\)", spec), spec
    tokens = [t.strip() for t in spec[1:-1].split(",") if t.strip()]
    return [(int(t) if t.isdigit() else t.rstrip("?"), t.endswith("?")) for t in tokens]


def _shape(spec, sizes, present=()):
    """The shape ``spec`` has for ``sizes``, with the optional axes named in ``present`` and no others."""
    return tuple(n if isinstance(n, int) else sizes[n] for n, optional in _axes(spec) if not optional or n in present)


def _allowed(spec, sizes):
    """Every shape ``spec`` allows: each optional axis there or not."""
    optional = [n for n, o in _axes(spec) if o]
    return {_shape(spec, sizes, c) for r in range(len(optional) + 1) for c in itertools.combinations(optional, r)}


def _check(array, hint, sizes, batched, where):
    spec, kind = _meta(hint)
    want = _shape(spec, sizes, {"B"} if batched else ())
    assert tuple(np.shape(array)) == want, f"{where}: shape {np.shape(array)}, annotated {spec} = {want}"
    assert jnp.issubdtype(array.dtype, jnp.integer if kind == "int" else jnp.floating), f"{where}: {array.dtype}"


def _check_fields(obj, cls, sizes, batched):
    """Every annotated field of ``obj`` (an instance of ``cls``; a dict for a TypedDict) against its hint."""
    hints = _hints(cls)
    get = obj.__getitem__ if isinstance(obj, dict) else functools.partial(getattr, obj)
    checked = 0
    for name, hint in hints.items():
        if _annotations(hint):
            _check(get(name), hint, sizes, batched, f"{cls.__name__}.{name}")
            checked += 1
    return checked


def _sizes(opts, **more):
    """The dimension sizes of a run, counted from the state table of diffsusp/model.py."""
    n = opts.n_cylinders
    g = len(opts.groups)
    return {"B": B, "n_cyl": n, "n_lines": n // 2, "G": g,
            "n_states": 3 + n + 3 + n + g + 3 * n + (2 * n if opts.links else 0), **more}


def test_every_annotation_parses_and_names_a_defined_dimension():
    """Every shape string of the public API parses, names only dimensions of ``shapes.DIMENSIONS`` (each of
    which docs/architecture.md's Shapes section lists), and marks a dtype only as "int"."""
    used = set()
    for obj in list(ANNOTATED.values()) + list(CLASSES):
        for hint in _hints(obj).values():
            for a in _annotations(hint):
                _, spec, *kind = typing.get_args(a)
                assert kind in ([], ["int"]), (obj, kind)
                used |= {n for n, _ in _axes(spec) if isinstance(n, str)}
    assert used and used <= set(shapes.DIMENSIONS), sorted(used - set(shapes.DIMENSIONS))
    doc = (pathlib.Path(__file__).resolve().parents[1] / "docs" / "architecture.md").read_text()
    section = doc.split("## Shapes", 1)[1].split("\n## ", 1)[0]
    assert all(f"`{name}`" in section for name in shapes.DIMENSIONS), section


def _road(key):
    return R.iso8608_road(key, "B", length_m=R.road_length_m(DURATION_S, SPEED), speed_mps=SPEED)


def _n_road(length_m, ds_m=0.05):
    return math.ceil(round(length_m / ds_m, 9)) + 1


@pytest.fixture(scope="module")
def runs():
    """The default vehicle, one road and a batch of B (shapes only), with per-trajectory, per-group volumes."""
    p = diffsusp.default_params()
    opts = diffsusp.Options(duration_s=DURATION_S, save_every=SAVE_EVERY, metrics_from_s=0.0)
    g = len(opts.groups)
    wheel = jax.eval_shape(_road, jax.random.PRNGKey(0))
    wheels = jax.eval_shape(jax.vmap(_road), jax.random.split(jax.random.PRNGKey(1), B))
    pb = diffsusp.replace(p, accumulator__volume_m3=jnp.linspace(0.5e-3, 1.5e-3, B * g).reshape(B, g),
                          accumulator__precharge_Pa=jnp.linspace(2e6, 4e6, g),
                          vehicle__sprung_mass_kg=jnp.linspace(6e4, 7e4, B))
    run = functools.partial(diffsusp.simulate, opts=opts)
    single = jax.eval_shape(run, p, wheel)
    batch = jax.eval_shape(run, pb, wheels)
    at_opts = dataclasses.replace(opts, save_every=0)
    at = jax.eval_shape(lambda q, w, dt: diffsusp.simulate_at(q, w, at_opts, dt), pb, wheels, jnp.asarray(2e-3))
    sizes = _sizes(opts, n_saved=math.ceil(round(DURATION_S / opts.dt_s) / SAVE_EVERY),
                   n_road=_n_road(R.road_length_m(DURATION_S, SPEED)), n_tracks=2)
    return {"p": p, "opts": opts, "wheel": wheel, "wheels": wheels, "single": single, "batch": batch, "at": at,
            "sizes": sizes}


def _check_result(res, sizes, batched, traced=True):
    assert _check_fields(res, diffsusp.Result, sizes, batched) == 3  # final_state, diverged_step, diverged_entry
    keys = set(_hints(shapes.Metrics))
    for metrics in (res.metrics, res.smooth):
        assert set(metrics) == keys, set(metrics) ^ keys
        _check_fields(metrics, shapes.Metrics, sizes, batched)
    if traced:
        assert set(res.trace) == set(_hints(shapes.Trace)), set(res.trace) ^ set(_hints(shapes.Trace))
        _check_fields(res.trace, shapes.Trace, sizes, batched)
    else:
        assert res.trace == {}


def test_simulate_returns_the_annotated_shapes(runs):
    """simulate's Result, its metrics and its trace, for one road (no B axis) and a batch of B (a leading B
    axis on every leaf), with n_saved = ceil(n_steps / save_every)."""
    _check_result(runs["single"], runs["sizes"], batched=False)
    _check_result(runs["batch"], runs["sizes"], batched=True)


def test_simulate_at_returns_the_annotated_shapes(runs):
    """simulate_at (a traced step, a scalar) on a batch: the Result's shapes, no trace."""
    assert _meta(_hints(diffsusp.simulate_at)["dt_s"])[0] == "()"
    _check_result(runs["at"], runs["sizes"], batched=True, traced=False)


def test_check_reads_a_single_result(runs):
    """check takes a single run's Result (annotated "()"): one of the annotated shapes passes when finite and,
    diverged, names the state entry of its index (the last of n_states)."""
    assert _meta(_hints(diffsusp.check)["result"])[0] == "()"
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), runs["single"])
    last = runs["sizes"]["n_states"] - 1
    diffsusp.check(zeros._replace(diverged_step=jnp.asarray(-1), diverged_entry=jnp.asarray(-1)), runs["opts"])
    with pytest.raises(SimulationError, match=re.escape("T_gas_RR [K] blew up")):
        diffsusp.check(zeros._replace(diverged_step=jnp.asarray(3), diverged_entry=jnp.asarray(last)), runs["opts"])


def test_a_route_with_stability_adds_the_annotated_keys(runs):
    """On a route, with ``Options.support``: the trace gains RouteTrace's and StabilityTrace's keys and the metrics
    StabilityMetrics', each of its annotated shape, for one road, a batch of B routes and a batch that shares one
    route's ground at B speeds (route.batch_axes), whole, in native blocks and vmapped, and a batch on one route
    (shapes only)."""
    import dataclasses

    from diffsusp.core import route as RT

    opts = dataclasses.replace(runs["opts"], support=(0, 2, 1))
    p = diffsusp.replace(runs["p"], vehicle__cg_z_m=jnp.asarray(2.0))

    def routed(key, speed):
        r = RT.make([2.0, 50.0], [0.0, 0.05], [0.0, 0.03], [0.0, 1 / 30], [speed, speed], speed, 1.0)
        return dataclasses.replace(_road(key), route=r)

    single = jax.eval_shape(lambda w: diffsusp.simulate(p, w, opts), jax.eval_shape(routed, jax.random.PRNGKey(0), SPEED))
    wheels = jax.eval_shape(jax.vmap(routed), jax.random.split(jax.random.PRNGKey(1), B), jnp.full(B, SPEED))
    batch = jax.eval_shape(lambda w: diffsusp.simulate(p, w, opts), wheels)
    one = RT.make([2.0, 50.0], [0.0, 0.05], [0.0, 0.03], [0.0, 1 / 30], [SPEED, SPEED], SPEED, 1.0)
    speeds = jnp.linspace(0.5, 1.0, B) * SPEED
    shared = dataclasses.replace(wheels, route=dataclasses.replace(
        one, speed_mps=jnp.stack([speeds, speeds], axis=-1), start_speed_mps=speeds))
    assert not RT.geometry_batched(shared.route) and RT.geometry_batched(wheels.route)
    assert RT.batch_axes(shared.route) == RT.Route(None, None, None, None, 0, 0, None)
    in_blocks = dataclasses.replace(opts, batch_block=2)  # three blocks, the last padded
    dense = dataclasses.replace(opts, method="rosenbrock-dense")  # a vmap of single runs
    runs_of = [jax.eval_shape(lambda w, o=o: diffsusp.simulate(p, w, o), shared) for o in (opts, in_blocks, dense)]
    runs_of.append(jax.eval_shape(lambda w: diffsusp.simulate(p, w, opts), dataclasses.replace(wheels, route=one)))
    for res, batched in ((single, False), (batch, True)) + tuple((r, True) for r in runs_of):
        assert set(res.trace) == set(_hints(shapes.Trace)) | set(_hints(shapes.RouteTrace)) | set(_hints(shapes.StabilityTrace))
        assert set(res.metrics) == set(_hints(shapes.Metrics)) | set(_hints(shapes.StabilityMetrics))
        _check_fields(res.trace, shapes.RouteTrace, runs["sizes"], batched)
        _check_fields(res.trace, shapes.StabilityTrace, runs["sizes"], batched)
        _check_fields(res.metrics, shapes.StabilityMetrics, runs["sizes"], batched)
        _check_fields(res.smooth, shapes.StabilityMetrics, runs["sizes"], batched)


def _three_lines(links):
    p = diffsusp.replace(diffsusp.default_params(), vehicle__axle_x_m=jnp.array([3.0, 0.0, -3.0]))
    return p, diffsusp.Options(groups=diffsusp.three_point(3), links=links)


@pytest.mark.parametrize("three_lines", [False, True])
def test_linearise_and_static_pressure(three_lines):
    """linearise: (n_states, n_states) with n_states from the state table (and links on the three-line vehicle);
    static_pressure: (n_cyl,)."""
    if three_lines:
        p, opts = _three_lines(links=True)
    else:
        p, opts = diffsusp.default_params(), diffsusp.Options()
    sizes = _sizes(opts)
    J = jax.eval_shape(functools.partial(diffsusp.linearise, opts=opts), p)
    _check(J, _hints(diffsusp.linearise)["return"], sizes, False, "linearise")
    pressure = jax.eval_shape(functools.partial(diffsusp.static_pressure, opts=opts), p)
    _check(pressure, _hints(diffsusp.static_pressure)["return"], sizes, False, "static_pressure")


@pytest.mark.parametrize("field", [(Vehicle, "axle_x_m"), (Accumulator, "volume_m3"), (Accumulator, "precharge_Pa")],
                         ids=lambda f: f[1])
@pytest.mark.parametrize("batched", [False, True])
def test_params_fields_take_exactly_the_annotated_shapes(field, batched):
    """A per-line or per-group params field: the shapes its annotation allows (each optional axis there or
    not; B only in a batch) are exactly those simulate accepts (``batch_axes``), among every shape of up to
    two axes of the sizes B, G and n_lines."""
    cls, name = field
    opts = diffsusp.Options()
    sizes = _sizes(opts)
    spec, _ = _meta(_hints(cls)[name])
    allowed = {s for s in _allowed(spec, sizes) if batched or B not in s}
    section = "vehicle" if cls is Vehicle else "accumulator"
    lengths = (B, sizes["G"], sizes["n_lines"])
    accepted = set()
    for shape in [c for r in range(3) for c in itertools.product(lengths, repeat=r)]:
        p = diffsusp.replace(diffsusp.default_params(), **{f"{section}__{name}": np.full(shape, 2.0)})
        try:
            batch_axes(p, opts, B if batched else None)
        except ValueError:
            continue
        accepted.add(shape)
    assert accepted == allowed, (spec, accepted, allowed)


def _check_wheel(wheel, sizes, batched=False):
    assert _check_fields(wheel, R.WheelInput, sizes, batched) == 5


def test_roads_have_the_annotated_shapes(runs):
    """iso8608_road and iso8608_tracks: 2 tracks of ceil(length_m / ds_m) + 1 samples, with B in front for a
    vmapped batch of roads; flat_road: 2 tracks of 2 samples."""
    sizes = runs["sizes"]
    _check_wheel(runs["wheel"], sizes)
    _check_wheel(runs["wheels"], sizes, batched=True)
    length = 7.3
    tracks = jax.eval_shape(functools.partial(R.iso8608_tracks, length_m=length), jax.random.PRNGKey(2))
    hints = typing.get_args(_hints(R.iso8608_tracks)["return"])
    assert len(hints) == len(tracks) == 2
    for a, hint in zip(tracks, hints):
        _check(a, hint, dict(sizes, n_road=_n_road(length)), False, "iso8608_tracks")
    _check_wheel(R.flat_road(), dict(sizes, n_road=2))


def test_profiles_and_histories_take_and_give_the_annotated_shapes(tmp_path):
    """profile_from_arrays / profile_from_csv: inputs of n_points rows, resampled onto n_road = span / (the
    smallest spacing) + 1 samples of 2 tracks; corner_history: inputs (n_cyl, n_road) give n_cyl tracks."""
    s = np.array([0.0, 1.0, 1.5, 3.0])
    sizes = {"n_points": s.size, "n_tracks": 2, "n_road": math.ceil(round((s[-1] - s[0]) / np.min(np.diff(s)), 9)) + 1}
    hints = _hints(R.profile_from_arrays)
    rows = {"s_m": s, "left_m": 1e-2 * np.sin(s), "right_m": 1e-2 * np.cos(s)}
    for k, v in rows.items():
        assert v.shape == _shape(_meta(hints[k])[0], sizes), k
    _check_wheel(R.profile_from_arrays(rows["s_m"], rows["left_m"], rows["right_m"], 2.0), sizes)
    csv = tmp_path / "profile.csv"
    csv.write_text("s_m,left_mm,right_mm\n" + "".join(f"{a},{1e3 * b},{1e3 * c}\n"
                                                      for a, b, c in zip(s, rows["left_m"], rows["right_m"])))
    _check_wheel(R.profile_from_csv(csv, 2.0), sizes)

    opts = diffsusp.Options(groups=diffsusp.three_point(3))
    sizes = _sizes(opts, n_road=40)
    hints = _hints(R.corner_history)
    y = np.zeros(_shape(_meta(hints["y_m"])[0], sizes))
    ydot = np.zeros(_shape(_meta(hints["ydot_mps"])[0], sizes))
    for wheel in (R.corner_history(y, 1e-3), R.corner_history(y, 1e-3, ydot)):
        _check_wheel(wheel, dict(sizes, n_tracks=sizes["n_cyl"]))
