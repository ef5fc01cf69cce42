"""The benchmark's acceptance targets, judged, and its printed table.

The targets are data (``targets.toml``: what each must meet, its unit and how the table names it);
:func:`evaluate_targets` only computes the measured value of each from a run's results and compares it with
the target's bounds. :func:`report` is the table the benchmark prints and stores. Both read diffrax's speed at
diffsusp's accuracy with :func:`diffrax_at_equal_accuracy`.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re
import tomllib

from benchmarks.programs import DT_S, EDGE_MARGIN_S, GRADIENT_MODES, ROAD_CLASS, SPEED_MPS

GB = 1.0e9
TARGETS_PATH = pathlib.Path(__file__).with_name("targets.toml")
_KEYS = ("measure", "name", "required", "unit")
_BOUNDS = ("min", "max", "below")


def diffrax_at_equal_accuracy(error_bar, rows):
    """diffrax's best speed (simulated s per wall s) at a band error of ``error_bar``, and how it was read.

    Candidates: every row at least as accurate (error <= error_bar), at its own speed; and the PID sweep
    read at exactly that error, interpolating log speed linearly in log error between the two adjacent
    tolerances whose errors bracket it. Returns the fastest candidate as {"sim_s_per_wall_s", "how",
    "bound"}; ``bound`` says what a ratio of diffsusp's speed to it is: "" a measurement at equal
    accuracy; "lower" when no diffrax row is as accurate (compared with the most accurate, which is
    faster than diffrax at that error would be); "upper" when every row is at least as accurate (diffrax
    with a looser tolerance might be faster still). None without rows that have errors."""
    rows = [r for r in rows if r.get("band_error_bar") is not None and r.get("sim_s_per_wall_s")]
    if not rows or error_bar is None:
        return None
    cands = [(r["sim_s_per_wall_s"], r["method"]) for r in rows if r["band_error_bar"] <= error_bar]
    sweep = sorted((r for r in rows if r.get("rtol")), key=lambda r: -r["rtol"])
    for lo, hi in zip(sweep, sweep[1:]):  # lo: looser tolerance, hi: the next tighter one
        e_lo, e_hi = lo["band_error_bar"], hi["band_error_bar"]
        if e_hi <= error_bar < e_lo and e_hi > 0:
            w = math.log(e_lo / error_bar) / math.log(e_lo / e_hi)
            speed = math.exp((1 - w) * math.log(lo["sim_s_per_wall_s"]) + w * math.log(hi["sim_s_per_wall_s"]))
            cands.append((speed, f"{lo['method']} .. rtol {hi['rtol']:.0e}, interpolated at {error_bar:.2e} bar"))
    if cands:
        speed, how = max(cands)
        every = all(r["band_error_bar"] <= error_bar for r in rows)
        return {"sim_s_per_wall_s": speed, "how": how + ("; every diffrax row as accurate: the ratio is an upper "
                                                         "bound" if every else ""), "bound": "upper" if every else ""}
    best = min(rows, key=lambda r: r["band_error_bar"])  # none as accurate: the most accurate, faster than needed
    return {"sim_s_per_wall_s": best["sim_s_per_wall_s"], "bound": "lower",
            "how": f"no diffrax row as accurate: vs the most accurate, {best['method']} "
                   f"({best['band_error_bar']:.2e} bar; the ratio is a lower bound)"}


# ------------------------------------------------------------------------------------------------- targets
def load_targets(path=TARGETS_PATH) -> dict:
    """The targets file as a dict: ``gradient_agreement`` and the ``target`` list, each checked to have a name,
    a requirement, a unit, a bound and a measure this module computes."""
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    for t in doc.get("target", []):
        if any(k not in t for k in _KEYS) or not any(b in t for b in _BOUNDS) or t["measure"] not in MEASURES:
            raise ValueError(f"{path}: target {t.get('name', t)!r} needs {', '.join(_KEYS)}, one of "
                             f"{', '.join(_BOUNDS)} and a measure among {', '.join(MEASURES)}")
    return doc


def target(measure, doc=None) -> dict:
    """The first target of ``measure`` in ``doc`` (default: the targets file)."""
    return next(t for t in (doc or load_targets())["target"] if t["measure"] == measure)


def meets(t, value) -> bool:
    """Whether ``value`` is within the bounds of target ``t``."""
    return (("min" not in t or value >= t["min"]) and ("max" not in t or value <= t["max"])
            and ("below" not in t or value < t["below"]))


def exact_gradient_row(rows):
    """The executed reverse-mode row with exact derivatives (the exact derivative of the computed solution),
    or {}."""
    return next((r for r in rows if r.get("mode") == "reverse" and r.get("sensitivity") == "exact"
                 and "grad_wall_s" in r), {})


def _best_gradient(rows, agreement):
    """The fastest executed gradient row within ``agreement`` of the exact derivatives (a row without that
    comparison, because the exact reverse-mode row did not run, does not count)."""
    ok = [r for r in rows if "grad_over_forward" in r and r.get("grad_rel_diff") is not None
          and r["grad_rel_diff"] <= agreement]
    return min(ok, key=lambda r: r["grad_over_forward"]) if ok else {}


def _best_forward(sec, method="rosenbrock"):
    """The fastest forward row of ``method`` at its largest batch, or None."""
    rows = [r for r in sec.get("forward", {}).get("rows", []) if r["method"] == method]
    if not rows:
        return None
    top = max(r["batch"] for r in rows)
    return max((r for r in rows if r["batch"] == top), key=lambda r: r["sim_s_per_wall_s"])


@dataclasses.dataclass
class _Measured:
    """What the targets read from one run: its sections and settings, and the rows several targets share."""

    sec: dict
    settings: object
    methods: list  # the default method first
    gradient: dict  # the gradient row judged (_best_gradient), or {}
    exact: dict  # the exact reverse-mode gradient row, or {}


# Each measure: (_Measured, target) -> [(fields of the target's name, measured value or None, note)].
def _forward_throughput(m, t):
    out = []
    for method in m.methods:
        top = _best_forward(m.sec, method)
        note = "" if top is None else f"{method}, batch {top['batch']}, {top['devices']} device(s)"
        if top is not None and top["batch"] != t["batch"]:
            note += f" (the target is stated for batch {t['batch']})"
        out.append(({"batch": top["batch"] if top else t["batch"], "method": method},
                    None if top is None else top["sim_s_per_wall_s"], note))
    return out


def _forward_vs_diffrax(m, t):
    dfx = m.sec.get("diffrax", {})
    same = dfx.get("diffsusp_same_batch") or []
    out = []
    for method in m.methods:
        ds = next((r for r in same if r["method"] == method), None)
        eq = None if ds is None else diffrax_at_equal_accuracy(ds.get("band_error_bar"), dfx.get("rows") or [])
        ratio, note = None, ""
        if eq is not None:
            ratio = ds["sim_s_per_wall_s"] / eq["sim_s_per_wall_s"]
            note = f"diffsusp {ds['band_error_bar']:.2e} bar vs {eq['how']}; batch {ds['batch']}, 1 device"
        out.append(({"method": method}, ratio, note))
    return out


def _default_row(m, t):
    """The default settings' forward row judged (the fastest at the largest batch), or None."""
    rows = [r for r in m.sec.get("forward", {}).get("default_rows", [])
            if math.isclose(r.get("tolerance_bar", -1), t["tolerance_bar"])]
    if not rows:
        return None
    top = max(r["batch"] for r in rows)
    return max((r for r in rows if r["batch"] == top), key=lambda r: r["sim_s_per_wall_s"])


def _default_throughput(m, t):
    r = _default_row(m, t)
    if r is None:
        return [({}, None, "")]
    note = (f"rosenbrock, step {r['dt_s'] * 1e3:.4g} ms chosen for {r['tolerance_bar']:g} bar, batch {r['batch']}, "
            f"{r['devices']} device(s); {r['default_over_1ms']:.2f}x the 1 ms row (pairs in rotation)")
    if r["batch"] != t["batch"]:
        note += f" (the target is stated for batch {t['batch']})"
    return [({"batch": r["batch"]}, r["sim_s_per_wall_s"], note)]


def _accuracy_row(m, t, method="diffsusp rosenbrock"):
    """The accuracy section's row of ``method`` at the target's tolerance, or None."""
    return next((r for r in m.sec.get("accuracy", {}).get("rows", []) if r["method"] == method
                 and r.get("tolerance_bar") is not None and math.isclose(r["tolerance_bar"], t["tolerance_bar"])), None)


def fastest_as_accurate(error_bar, rows):
    """diffrax's fastest row (of the accuracy section's) whose error is at most ``error_bar``, and what a ratio
    to it is: ("", row) a measurement; ("lower", the most accurate row) where none is as accurate (diffrax at
    that error would be slower still); ("upper", row) where every row is as accurate (a looser tolerance
    might be faster). (None, None) without rows with errors."""
    rows = [r for r in rows if r["method"].startswith("diffrax") and r.get("error_bar") is not None
            and r.get("sim_s_per_wall_s")]
    if not rows or error_bar is None:
        return None, None
    ok = [r for r in rows if r["error_bar"] <= error_bar]
    if not ok:
        return "lower", min(rows, key=lambda r: r["error_bar"])
    return ("upper" if len(ok) == len(rows) else ""), max(ok, key=lambda r: r["sim_s_per_wall_s"])


def _accuracy_vs_diffrax(m, t):
    ds = _accuracy_row(m, t)
    bound, dfx = fastest_as_accurate(None if ds is None else ds.get("error_bar"),
                                     m.sec.get("accuracy", {}).get("rows", []))
    if dfx is None:
        return [({}, None, "")]
    note = (f"diffsusp rosenbrock at {t['tolerance_bar']:g} bar (dt {ds['dt_s'] * 1e3:.4g} ms, error "
            f"{ds['error_bar']:.2e} bar) vs {dfx['method']} rtol {dfx['rtol']:.0e} ({dfx['error_bar']:.2e} bar)"
            + (f", batch {dfx['batch']}" if dfx["batch"] != ds["batch"] else "")
            + {"": "", "lower": "; no diffrax row as accurate: a lower bound",
               "upper": "; every diffrax row as accurate: an upper bound"}[bound])
    return [({}, ds["sim_s_per_wall_s"] / dfx["sim_s_per_wall_s"], note)]


def _default_error(m, t):
    r, where = _default_row(m, t), "forward default row"
    if r is None or not r.get("road_errors_bar"):
        r, where = _accuracy_row(m, t), "accuracy row"
    if r is None or not r.get("road_errors_bar"):
        return [({}, None, "")]
    roads = ", ".join(f"{e:.2g}" for e in r["road_errors_bar"])
    return [({}, max(r["road_errors_bar"]), f"{where}, batch {r['batch']}, dt {r['dt_s'] * 1e3:.4g} ms; max of band "
             f"and peak error per road: {roads} bar")]


def _forward_vs_scipy(m, t):
    sp, best = m.sec.get("scipy", {}).get("rows"), _best_forward(m.sec)
    if not sp or best is None:
        return [({}, None, "")]
    D = m.settings.duration_s
    per_traj = best["wall_s"] / best["batch"] * D / best["duration_s"]
    note = f"per trajectory: scipy {sp[0]['wall_per_trajectory_s']:.2f} s vs diffsusp {per_traj * 1e3:.2f} ms"
    if sp[0]["duration_s"] != D:
        note += f" (scipy timed on {sp[0]['duration_s']:g} s and scaled)"
    return [({}, sp[0]["wall_per_trajectory_s"] / per_traj, note)]


def _gradient_over_forward(m, t):
    g, rev = m.gradient, m.exact
    note = f"{g.get('label')}, batch {g.get('batch')}, {g.get('duration_s', 0):g} s" if g else ""
    if rev and rev is not g:
        note += f" ({rev['label']}: {rev['grad_over_forward']:.2f}x, compile {rev['grad_compile_total_s']:.1f} s)"
    if g.get("grad_rel_diff"):
        note += f"; derivatives within {g['grad_rel_diff']:.1e} of the exact"
    return [({}, g.get("grad_over_forward"), note)]


def _gradient_memory_exponent(m, t):
    g = m.gradient
    fits = m.sec.get("gradient", {}).get("memory_exponent", {})
    others = "; ".join(f"{k}: {v:.2f}" for k, v in fits.items() if k != g.get("label"))
    return [({}, fits.get(g.get("label")),
             f"compiled temp memory, {g.get('label', '-')}" + (f"; {others}" if others else ""))]


def _gradient_peak_memory(m, t):
    g = m.gradient
    rss = g.get("rss_peak_bytes") if "grad_wall_s" in g else None
    mem = (g.get("grad_memory") or {}).get("peak_bytes")
    note = (f"{g.get('label')}; process peak RSS" if g else "") + ("" if mem is None else
                                                                   f"; compiled executable {mem / GB:.3f} GB")
    fields = {"gradient_batch": m.settings.gradient_batch, "duration_s": m.settings.duration_s}
    return [(fields, None if rss is None else rss / GB, note)]


def _compile_forward(m, t):
    rows = [r for r in m.sec.get("forward", {}).get("rows", []) if r["method"] == "rosenbrock"]
    return [({}, max((r["compile_total_s"] for r in rows), default=None),
             "trace + XLA compile (median of the row's compilations), slowest rosenbrock forward row")]


def _compile_gradient(m, t):
    g, rev = m.gradient, m.exact
    note = (f"{g.get('label')}" + (f" ({rev['label']}: {rev['grad_compile_total_s']:.1f} s)" if rev and rev is not g
                                   else "")) if g else ""
    return [({}, g.get("grad_compile_total_s"), note)]


def _road_generation(m, t):
    roads = m.sec.get("roads", {}).get("rows", [])
    best = min(roads, key=lambda r: r["wall_s"]) if roads else None
    return [({"road_batch": m.settings.road_batch}, None if best is None else best["wall_s"],
             "" if best is None else f"{best['devices']} device(s), {best['length_m']:.1f} m each")]


def _duration_exponent(m, t):
    sc = m.sec.get("scaling", {})
    durations = ", ".join(format(r["duration_s"], "g") for r in sc.get("duration_rows", []))
    return [({}, sc.get("duration_exponent"), f"durations {durations} s" if durations else "")]


def _batch_exponent(m, t):
    sc = m.sec.get("scaling", {})
    rng = sc.get("batch_fit_range")
    note = "" if not rng else (f"batches {rng[0]}-{rng[1]} on {sc.get('batch_fit_devices')} device(s)"
                               + (f" (below {t['from_batch']}: not the target's range)" if rng[0] < t["from_batch"]
                                  else ""))
    return [({}, sc.get("batch_exponent"), note)]


MEASURES = {"forward_throughput": _forward_throughput, "forward_vs_diffrax": _forward_vs_diffrax,
            "default_throughput": _default_throughput, "accuracy_vs_diffrax": _accuracy_vs_diffrax,
            "default_error": _default_error,
            "forward_vs_scipy": _forward_vs_scipy, "gradient_over_forward": _gradient_over_forward,
            "gradient_memory_exponent": _gradient_memory_exponent, "gradient_peak_memory": _gradient_peak_memory,
            "compile_forward": _compile_forward, "compile_gradient": _compile_gradient,
            "road_generation": _road_generation, "duration_exponent": _duration_exponent,
            "batch_exponent": _batch_exponent}


def evaluate_targets(results, settings, targets=None):
    """Every target of ``targets`` (default: the targets file) with its measured value and PASS / MISS (or
    NOT RUN), in the file's order."""
    doc = targets or load_targets()
    rows = results["sections"].get("gradient", {}).get("rows", [])
    m = _Measured(sec=results["sections"], settings=settings,
                  methods=sorted(settings.methods, key=lambda x: x != "rosenbrock"),
                  gradient=_best_gradient(rows, doc["gradient_agreement"]), exact=exact_gradient_row(rows))
    out = []
    for t in doc["target"]:
        for fields, value, note in MEASURES[t["measure"]](m, t):
            row = {"target": t["name"].format(**{**t, **fields}), "required": t["required"], "measured": None,
                   "unit": t["unit"], "status": "NOT RUN", "note": note}
            if value is not None:
                row.update(measured=float(value), status="PASS" if meets(t, value) else "MISS")
            out.append(row)
    if settings.quick:
        for t in out:
            t["note"] = ("quick sizes; " + t["note"]).rstrip("; ")
    return out


# --------------------------------------------------------------------------------------------------- table
def error_text(v):
    """A band error for the progress lines and the table."""
    return "- (no reference)" if v is None else f"{v:.2e} bar"


def _fmt(v, spec=".3g"):
    """format(v, spec), or "-" (padded to the spec's width) for a missing or non-finite value."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        width = re.match(r"\d*", spec).group(0)
        return "-".rjust(int(width)) if width else "-"
    return format(v, spec)


def report(results) -> str:
    """The whole table as text."""
    s = results["settings"]
    sec = results["sections"]
    info = results.get("machine", {})
    L = []
    L.append(f"diffsusp benchmark: default vehicle, ISO 8608 class {ROAD_CLASS}, {SPEED_MPS * 3.6:g} km/h, "
             f"{s['duration_s']:g} s at dt {DT_S * 1e3:g} ms; medians of {s['repeats']} calls after a warm-up")
    if info:
        L.append(f"machine: {info.get('cpu_count')} CPU cores, {info.get('device_count')} JAX device(s) "
                 f"({info.get('platform')}), jax {info.get('jax')}; load average at start "
                 f"{_fmt((info.get('load_average_start') or [None])[0], '.2f')}")
    if s.get("quick"):
        L.append("QUICK RUN: small sizes; the PASS/MISS below apply to these sizes, not to the issue's settings")

    ref = sec.get("reference", {}).get("rows", [])
    if ref:
        r = ref[0]
        L.append(f"\n[reference] {r['solver']}; {r['roads']} road(s), {r['duration_s']:g} s; uncertainty "
                 f"(vs rtol 1e-9) {_fmt(r['uncertainty_bar'], '.1e')} bar")
        if r.get("peaks_bar") is not None:
            L.append(f"  continuous band and peak (samples every {r['fine_dt_s'] * 1e3:g} ms, refined by parabolas): "
                     f"uncertainty {_fmt(r['uncertainty_continuous_bar'], '.1e')} bar; the 1 ms samples' band is off "
                     f"the continuous one by up to {_fmt(r['sampling_1ms_bar'], '.1e')} bar")

    hdr = (f"  {'method':<44} {'dev':>3} {'batch':>5} {'compile s':>9} {'wall s':>8} {'traj/s':>9} "
           f"{'sim s/s':>9} {'ms/traj':>9} {'band err bar':>12} {'div':>4}")

    def line(name, r):
        return (f"  {name:<44} {r.get('devices', 1):>3} {r.get('batch', 1):>5} {_fmt(r.get('compile_total_s'), '9.1f')} "
                f"{_fmt(r.get('wall_s'), '8.3f')} {_fmt(r.get('trajectories_per_s'), '9.2f')} "
                f"{_fmt(r.get('sim_s_per_wall_s'), '9.1f')} {_fmt(r.get('ms_per_trajectory'), '9.2f')} "
                f"{_fmt(r.get('band_error_bar'), '12.2e')} {r.get('diverged', '-'):>4}")

    fw = sec.get("forward", {}).get("rows", [])
    if fw:
        L.append("\n[forward] diffsusp simulate, road generation included, metrics only (save_every=0)")
        L.append(hdr)
        for r in fw:
            L.append(line(f"diffsusp {r['method']}", r))
        for r in sec["forward"].get("default_rows", []):
            L.append(line(f"diffsusp {r['method']} default (dt {r['dt_s'] * 1e3:.4g} ms)", r))
        for r in sec["forward"].get("default_rows", []):
            L.append(f"  default settings (the step chosen for {r['tolerance_bar']:g} bar, band and peak error "
                     f"{error_text(r.get('error_bar'))} against the continuous reference): {r['default_over_1ms']:.2f}x "
                     f"the 1 ms row's speed, batch {r['batch']}, {r['devices']} device(s), pairs in rotation")
    sp = sec.get("scipy", {})
    if sp.get("rows"):
        r = sp["rows"][0]
        L.append(f"\n[scipy] {r['method']}, one trajectory of {r['duration_s']:g} s at a time")
        L.append(f"  wall {r['wall_s']:.2f} s per trajectory ({r['sim_s_per_wall_s']:.2f} simulated s per wall s), "
                 f"{r['rhs_evaluations']} right-hand sides, {r['jacobians']} Jacobians; band error "
                 f"{error_text(r['band_error_bar'])}")
    elif sp.get("skipped"):
        L.append(f"\n[scipy] not run: {sp['skipped']}")
    dfx = sec.get("diffrax", {})
    if dfx.get("rows"):
        L.append("\n[diffrax] the same JAX right-hand side, vmapped, saving the corner pressures every 1 ms; every "
                 "program of this table timed in rotation (one call each a round)")
        L.append(hdr)
        for r in dfx["rows"]:
            L.append(line(r["method"][:44], r))
        same = dfx.get("diffsusp_same_batch") or []
        for r in same:
            L.append(line(f"diffsusp {r['method']} (same batch, 1 device)", r))
        ns = f"{EDGE_MARGIN_S * 1e9:g} ns"
        L.append(f"  (jump_ts: the adaptive solver restarts {ns} before and after each impact edge; constant step: "
                 f"steps to {ns} before and from {ns} after each edge)")
        for r in same:
            eq = diffrax_at_equal_accuracy(r.get("band_error_bar"), dfx["rows"])
            if eq is not None:
                L.append(f"  at diffsusp {r['method']}'s accuracy ({r['band_error_bar']:.2e} bar) diffrax reaches "
                         f"{eq['sim_s_per_wall_s']:.1f} simulated s per wall s ({eq['how']}): diffsusp "
                         f"{r['sim_s_per_wall_s'] / eq['sim_s_per_wall_s']:.2f}x")
    elif dfx.get("skipped"):
        L.append(f"\n[diffrax] not run: {dfx['skipped']}")
    acc = sec.get("accuracy", {})
    if acc.get("rows"):
        L.append(f"\n[accuracy] time to accuracy: batch {acc['batch']}, 1 device, every program in rotation; errors "
                 f"over {acc['reference_roads']} reference road(s) against the continuous band and peak (samples every "
                 f"{acc['fine_dt_s'] * 1e3:g} ms, refined); diffsusp's step chosen for each tolerance")
        L.append(f"  {'method':<22} {'tol / rtol':>10} {'dt ms':>7} {'steps':>7} {'batch':>5} {'compile s':>9} "
                 f"{'wall s':>8} {'sim s/s':>9} {'band err':>9} {'peak err':>9} {'error bar':>9}")
        for r in acc["rows"]:
            tol = f"{r['tolerance_bar']:g} bar" if r.get("tolerance_bar") is not None else f"{r['rtol']:.0e}"
            L.append(f"  {r['method']:<22} {tol:>10} {_fmt(None if r.get('dt_s') is None else r['dt_s'] * 1e3, '7.4g')} "
                     f"{_fmt(r.get('steps'), '7.0f')} {r['batch']:>5} {_fmt(r.get('compile_total_s'), '9.1f')} "
                     f"{_fmt(r.get('wall_s'), '8.3f')} {_fmt(r.get('sim_s_per_wall_s'), '9.1f')} "
                     f"{_fmt(r.get('band_error_bar'), '9.2e')} {_fmt(r.get('peak_error_bar'), '9.2e')} "
                     f"{_fmt(r.get('error_bar'), '9.2e')}" + (f"  ({r['note']})" if r.get("note") else ""))
        if acc.get("figure"):
            L.append(f"  work-precision figure: {acc['figure']}")
    elif acc.get("skipped"):
        L.append(f"\n[accuracy] not run: {acc['skipped']}")
    gr = sec.get("gradient", {})
    if gr.get("rows"):
        L.append("\n[gradient] value and gradient of the mean smooth pressure band w.r.t. volume and precharge; the "
                 "forward pass of the same objective called alternately with it")
        L.append(f"  {'mode':<26} {'batch':>5} {'compile s':>9} {'grad s':>8} {'fwd s':>8} {'ratio':>6} "
                 f"{'compiled GB':>11} {'temp GB':>8} {'RSS GB':>7} {'vs exact':>8}")
        for r in gr["rows"]:
            mem = r.get("grad_memory") or {}
            L.append(f"  {r.get('label', '-'):<26} {r.get('batch', 0):>5} "
                     f"{_fmt(r.get('grad_compile_total_s'), '9.1f')} {_fmt(r.get('grad_wall_s'), '8.2f')} "
                     f"{_fmt(r.get('forward_wall_s'), '8.2f')} {_fmt(r.get('grad_over_forward'), '6.2f')} "
                     f"{_fmt(mem.get('peak_bytes', 0) / GB if mem else None, '11.3f')} "
                     f"{_fmt(mem.get('temp_size_in_bytes', 0) / GB if mem else None, '8.3f')} "
                     f"{_fmt(r['rss_peak_bytes'] / GB if r.get('rss_peak_bytes') and 'grad_wall_s' in r else None, '7.3f')} "
                     f"{_fmt(r.get('grad_rel_diff'), '8.1e')}"
                     + (f"  ({r['not_run']})" if r.get("not_run") else "") + (f"  (error {r['error']})" if r.get("error") else ""))
        L.append("  (vs exact: largest relative difference of the two derivatives from the exact reverse-mode ones; "
                 "forward, W held: the W-matrix held constant under differentiation, Options.sensitivity = \"w-method\")")
        if gr.get("scaling"):
            fits = gr.get("memory_exponent", {})
            for label, *_ in GRADIENT_MODES:
                cells = [f"{m['n_steps']} steps {_fmt((m.get('grad_memory') or {}).get('temp_size_in_bytes', 0) / GB, '.4f')}"
                         for m in gr["scaling"] if m.get("label") == label and m.get("grad_memory")]
                if len(cells) >= 2:
                    L.append(f"  compiled temp memory [GB], {label}: " + "; ".join(cells)
                             + f"; exponent {_fmt(fits.get(label), '.3f')}")
    sc = sec.get("scaling", {})
    if sc.get("duration_rows"):
        L.append(f"\n[scaling] rosenbrock, batch {sc['batch']}, {sc['devices']} device(s)")
        def walls(r):
            rot = r.get("rotated_wall_s")
            return f"{r['wall_s']:.3f} s wall" + (f" ({rot:.3f} s in rotation)" if rot is not None else "")

        L.append("  " + "; ".join(f"{r['duration_s']:g} s: {walls(r)}" for r in sc["duration_rows"]))
        if sc.get("batch_rows"):
            L.append("  " + "; ".join(f"batch {r['batch']}: {walls(r)}" for r in sc["batch_rows"]))
        if any(r.get("rotated_wall_s") is not None for r in sc["duration_rows"] + sc.get("batch_rows", [])):
            L.append("  (the exponents are fitted to the times in rotation: each program called once a round, "
                     "so that a slow spell of the machine falls on all of them)")
        L.append(f"  exponent in duration {_fmt(sc.get('duration_exponent'), '.3f')}; in batch "
                 f"{_fmt(sc.get('batch_exponent'), '.3f')} over batches {sc.get('batch_fit_range')} on "
                 f"{sc.get('batch_fit_devices', '-')} device(s)")
    lay = sec.get("layouts", {})
    if lay.get("rows"):
        r0 = lay["rows"][0]
        L.append(f"\n[layouts] rosenbrock, 3-point, 17 t per suspension, batch {r0['batch']}, {r0['duration_s']:g} s, "
                 f"{lay['devices']} device(s); programs called in rotation")
        for r in lay["rows"]:
            L.append(f"  {r['lines']:2d} lines, {r['cylinders']:2d} cylinders, block {r['block']:3d}: "
                     f"{r['us_per_trajectory_step']:.2f} us a trajectory-step ({r['wall_s']:.2f} s wall)")
        L.append(f"  cost ~ cylinders^{_fmt(lay.get('cylinder_exponent'), '.2f')}")
        bc = lay.get("block_comparison")
        if bc:
            L.append(f"  {bc['lines']} lines: block {bc['scaled_block']} (scaled) / block {bc['fixed_block']} "
                     f"(unscaled) = {bc['scaled_over_fixed']:.3f} in wall time, alternated pairs")
    rd = sec.get("roads", {}).get("rows", [])
    if rd:
        L.append("\n[roads] road generation alone (vmap of iso8608_tracks over keys)")
        for r in rd:
            L.append(f"  {r['roads']} roads x {r['length_m']:.1f} m ({r['samples']} samples, 2 tracks), {r['devices']} "
                     f"device(s): {r['wall_s'] * 1e3:.1f} ms (compile {r['compile_total_s']:.1f} s)")
    f32 = sec.get("float32", {})
    if f32.get("float32"):
        L.append(f"\n[float32] rosenbrock, batch {f32['batch']}, {f32['devices']} device(s): float32 "
                 f"{f32['float32']['wall_s']:.3f} s vs float64 {f32['float64']['wall_s']:.3f} s "
                 f"(speed-up {f32['speedup_float32']:.2f}); max |band32 - band64| "
                 f"{f32['band_difference_float32_vs_float64_bar']:.2e} bar; band error float32 "
                 f"{_fmt(f32['band_error_float32_bar'], '.2e')} / float64 {_fmt(f32['band_error_float64_bar'], '.2e')} bar")
        L.append(f"  dtypes out of simulate with float32 inputs: state {f32['dtype_final_state']}, metrics "
                 f"{'/'.join(f32['dtype_metrics'])}; float64 made from float32 at "
                 f"{len(f32['promotions_to_float64'])} place(s):")
        for p in f32["promotions_to_float64"]:
            L.append(f"    {p['primitive']:<22} {p['where']}")

    L.append("\n[targets]")
    w = max([50] + [len(t["target"]) for t in results.get("targets", [])])  # the longest name sets the column
    L.append(f"  {'target':<{w}} {'required':<31} {'measured':>10} {'unit':<14} {'status':<7} note")
    for t in results.get("targets", []):
        L.append(f"  {t['target']:<{w}} {t['required']:<31} {_fmt(t['measured'], '10.4g')} {t['unit']:<14} "
                 f"{t['status']:<7} {t['note']}")
    return "\n".join(L)
