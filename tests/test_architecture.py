"""The rules of docs/architecture.md ("Who imports whom"), read from the sources with ``ast`` (no module is
imported for them): who may import the command line, what the physics core imports, what is installed,
where the cylinder labels are written; and, in fresh processes, that importing diffsusp changes nothing
until ``diffsusp.configure()`` is called, and that a float32 simulation says so once."""

import ast
import os
import pathlib
import re
import subprocess
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "diffsusp"
BASE = frozenset(f"diffsusp.{m}" for m in ("units", "errors", "shapes", "runtime"))
CORE = BASE | frozenset(f"diffsusp.core.{m}" for m in (
    "params", "kinematics", "hydraulics", "vehicle", "road", "model", "integrate", "metrics", "simulate",
    "stepsize", "linear", "reference_numpy", "layout", "route", "operation")) | {"diffsusp.core"}
LABELS = ("FL", "FR", "RL", "RR")


def _modules():
    """Dotted name -> source path of every module under diffsusp/ (a package by its ``__init__.py``)."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _is_dynamic_import(func):
    return (isinstance(func, ast.Attribute) and func.attr == "import_module") or (
        isinstance(func, ast.Name) and func.id in ("import_module", "__import__"))


def _imports(name, modules):
    """The dotted names module ``name`` imports anywhere in its source (top level or in a function), relative
    imports resolved: ``from a import b`` gives ``a.b`` where that is a module of the tree, else ``a``;
    ``importlib.import_module("a.b")`` with a literal name gives ``a.b``."""
    path = modules[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([node.module] if node.module else []))
            found.update(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names)
        elif (isinstance(node, ast.Call) and _is_dynamic_import(node.func) and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.add(node.args[0].value)
    return found


def _within(name, package):
    return name == package or name.startswith(package + ".")


def test_only_the_command_line_imports_the_command_line():
    """No module of diffsusp outside ``diffsusp/cli/`` and ``diffsusp/__main__.py`` imports ``diffsusp.cli``:
    the studies are a library the command line calls, not the other way round."""
    modules = _modules()
    clients = [n for n in modules if not _within(n, "diffsusp.cli") and n != "diffsusp.__main__"]
    assert len(clients) > 10
    offenders = {n: sorted(i for i in _imports(n, modules) if _within(i, "diffsusp.cli")) for n in clients}
    assert not {n: found for n, found in offenders.items() if found}


def test_the_physics_core_imports_only_the_physics_core():
    """The physics core (parameters, units, errors, the subsystems, the model, the integrators, the metrics,
    simulate, the NumPy reference, the runtime settings) imports nothing else of diffsusp: it knows nothing
    of config files, folders or studies."""
    modules = _modules()
    assert CORE <= set(modules), sorted(CORE - set(modules))
    outside = {n: sorted(i for i in _imports(n, modules) if _within(i, "diffsusp") and i not in CORE) for n in sorted(CORE)}
    assert not {n: found for n, found in outside.items() if found}


LAYERS = (  # docs/architecture.md "Who imports whom": a module imports its own layer or lower ones only
    ("base", ("diffsusp.errors", "diffsusp.units", "diffsusp.shapes", "diffsusp.runtime")),
    ("core", ("diffsusp.core", "diffsusp", "diffsusp.moved")),  # the package exports the core; moved: old names
    ("setup", ("diffsusp.setup",)),
    ("io", ("diffsusp.io",)),
    ("studies", ("diffsusp.studies",)),
    ("cli", ("diffsusp.cli", "diffsusp.__main__")),
)


def _layer(name):
    """The index in :data:`LAYERS` of a module of diffsusp (the longest matching prefix)."""
    best = max(((len(p), i) for i, (_, prefixes) in enumerate(LAYERS) for p in prefixes if _within(name, p)),
               default=None)
    assert best is not None, f"{name} is in no layer of LAYERS: add it there and to docs/architecture.md"
    return best[1]


def _graph():
    modules = _modules()
    return {n: sorted(i for i in _imports(n, modules) if i in modules and i != n) for n in modules}


def test_every_module_imports_only_its_layer_and_lower_ones():
    """Base < core < setup < io < studies < cli, imports inside functions included: no module imports a higher
    layer (the physics core knows no config, the setup writes no files, no study is imported below the
    command line)."""
    graph = _graph()
    assert len(graph) > 40
    upward = {n: [i for i in found if _layer(i) > _layer(n)] for n, found in graph.items()}
    assert not {n: found for n, found in upward.items() if found}


def test_no_import_cycle():
    """The import graph of diffsusp, imports inside functions included, has no cycle: every module can be
    read (and imported) after the modules it names, never in a loop closed by a deferred import."""
    graph = _graph()
    graph.pop("diffsusp.moved")  # it names every module as an alias target, by design
    state, cycles = {}, []

    def visit(n, path):
        state[n] = "open"
        for m in graph.get(n, ()):
            if state.get(m) == "open":
                cycles.append(path[path.index(m):] + [m])
            elif m not in state:
                visit(m, path + [m])
        state[n] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    assert not cycles, [" -> ".join(c) for c in cycles]


def test_the_layout_of_the_docs_is_the_package():
    """docs/architecture.md's layout names every module of diffsusp by its path (``core/model.py``; a folder's
    ``__init__.py`` by the folder) and no module that does not exist."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    layout = text[text.index("## Layout"):text.index("### What moved")]
    tokens = set(re.findall(r"[\w/]+\.py|[\w/]+/", layout))
    files = {p.relative_to(PACKAGE).as_posix() for p in PACKAGE.rglob("*.py")}
    folders = {f.rpartition("/")[0] + "/" for f in files if "/" in f}
    studies = {f.split("/")[1] for f in files if f.startswith("studies/") and f.count("/") == 2}
    named = set()
    for f in files:
        folder, _, name = f.rpartition("/")
        in_study = folder.startswith("studies/") and re.search(rf"{folder}/[^\n]*(\n {{20,}}[^\n]*)*", layout)
        if f in tokens or (name == "__init__.py" and f"{folder}/" in tokens) or (
                in_study and re.search(rf"\b{re.escape(name)}\b", in_study.group(0))):
            named.add(f)
    assert named == files, sorted(files - named)
    listed = {t for t in tokens if "/" in t and t.endswith(".py") and not t.startswith(("benchmarks", "tests"))}
    assert listed <= files, sorted(listed - files)
    assert folders <= tokens | {"studies/"} and studies, sorted(folders - tokens)


def test_the_old_module_names_still_import():
    """``diffsusp.road``, ``diffsusp.config``, ``diffsusp.design``, ... (the flat names of earlier versions) import
    as the modules they are now: the same objects, not copies, and ``diffsusp.simulate`` stays the function."""
    lines = _in_fresh_python(_MOVED_PROBE)
    assert lines[-1] == "ok", lines


_MOVED_PROBE = """
import importlib, diffsusp
from diffsusp.moved import MOVED
for old, new in MOVED.items():
    a, b = importlib.import_module("diffsusp." + old), importlib.import_module("diffsusp." + new)
    assert a is b and a.__spec__.name == "diffsusp." + new, (old, new)
from diffsusp import config, design, road
from diffsusp.simulate import Float32Warning
assert callable(diffsusp.simulate) and not isinstance(diffsusp.simulate, type(road)), diffsusp.simulate
assert design.make_problem and config.load_config and road.flat_road and diffsusp.params.CORNERS
print("ok")
"""


def test_benchmarks_and_studies_are_neither_installed_nor_imported():
    """``benchmarks/`` (and ``studies/``) sit beside the package: pyproject's packages name neither, and no
    module of diffsusp imports them."""
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    names = packages if isinstance(packages, list) else packages["find"]["include"]  # a list, or find's patterns
    assert names and all(_within(p.rstrip(".*"), "diffsusp") for p in names), names
    modules = _modules()
    imported = {n: sorted(i for i in _imports(n, modules) if i.split(".")[0] in ("benchmarks", "studies"))
                for n in modules}
    assert not {n: found for n, found in imported.items() if found}


def _in_fresh_python(probe, xla_flags=None):
    """The stdout lines of ``probe`` run by a fresh Python on the CPU, with no XLA_FLAGS (but ``xla_flags``) or
    JAX_ENABLE_X64 of this process (tests/conftest.py configured this one)."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    if xla_flags:
        env["XLA_FLAGS"] = xla_flags
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", probe], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()


_IMPORT_PROBE = """
import os, jax, diffsusp
print(jax.config.jax_enable_x64, os.environ.get("XLA_FLAGS"))
diffsusp.configure()
print(jax.config.jax_enable_x64)
print(os.environ.get("XLA_FLAGS"))
print(diffsusp.runtime.default_xla_cpu_option())
"""


def test_importing_diffsusp_changes_nothing_until_configure():
    """``import diffsusp`` leaves float64 off and XLA_FLAGS unset; ``diffsusp.configure()`` turns float64 on
    and sets XLA_FLAGS to diffsusp's XLA:CPU options."""
    before, x64, flags, ours = _in_fresh_python(_IMPORT_PROBE)[-4:]
    assert before == "False None"
    assert x64 == "True"
    assert flags == ours and "xla_backend_extra_options" in ours


_FLOAT32_PROBE = """
import warnings, diffsusp
from diffsusp.core import road as R
from diffsusp.core.simulate import Float32Warning
opts = diffsusp.Options(duration_s=0.01, save_every=0, metrics_from_s=0.0, method="rk4")  # the least to compile
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    diffsusp.simulate(diffsusp.default_params(), R.flat_road(), opts).final_state.block_until_ready()
print(sum(issubclass(w.category, Float32Warning) for w in caught), [w.category.__name__ for w in caught])
"""


def test_a_float32_simulation_warns_once():
    """With x64 off (diffsusp not configured) a short simulation emits exactly one ``Float32Warning``, with
    every warning shown (no filter folding repeats)."""
    level = [f for f in os.environ.get("XLA_FLAGS", "").split() if f.startswith("--xla_backend_optimization_level")]
    count, categories = _in_fresh_python(_FLOAT32_PROBE, " ".join(level))[-1].split(" ", 1)  # the suite's build
    assert count == "1", categories


def _label_literals(path):
    """The lines of ``path`` where the four cylinder labels are written as one literal (tuple, list or set)."""
    return [node.lineno for node in ast.walk(ast.parse(path.read_text(), str(path)))
            if isinstance(node, (ast.Tuple, ast.List, ast.Set))
            and tuple(e.value if isinstance(e, ast.Constant) else None for e in node.elts) == LABELS]


def test_the_cylinder_labels_are_written_once():
    """``("FL", "FR", "RL", "RR")`` is written in ``diffsusp/core/params.py`` (``CORNERS``) and nowhere else in
    diffsusp: every other module takes them from there."""
    found = {p.relative_to(ROOT).as_posix(): lines for p in _modules().values() if (lines := _label_literals(p))}
    assert found.keys() == {"diffsusp/core/params.py"} and len(found["diffsusp/core/params.py"]) == 1, found
