"""Files out: atomic writes, a run's outputs all or none, JSON with non-finite values as null, CSV, units.

Every file a command or study writes goes through here:

- :func:`atomic_write`: one file under a temporary name in its folder, flushed, then renamed over the target
  (``os.replace`` is atomic), so a reader never sees half a file.
- :class:`Outputs`: the files of one run, written into a hidden staging folder inside ``out`` and moved into
  place only when the ``with`` block ends without an error; a failed run leaves no file of its own (files
  from an earlier run of the same names stay as they were).
- :func:`to_json`: indented JSON, short number arrays on one line, NaN and inf as ``null``, numpy values as
  plain numbers.
- :func:`write_csv`: rows under a header whose names carry their units (``p_FL_bar``); :func:`unit_of` reads
  the unit back from a name's suffix.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
from typing import Callable, Iterable, Optional, Sequence

import numpy as np

from ..errors import toml_value  # noqa: F401  (the TOML spelling of a value, shared with the messages)

# Suffix of a name -> its unit, longest suffix first where two end alike.
UNIT_SUFFIXES = (("_L_per_min", "L/min"), ("_bar", "bar"), ("_mm", "mm"), ("_mps2", "m/s^2"), ("_kN", "kN"), ("_mrad", "mrad"),
                 ("_L", "L"), ("_s", "s"), ("_m", "m"), ("_deg", "deg"), ("_kmh", "km/h"), ("_percent", "%"),
                 ("_fraction", "-"))


def unit_of(name: str) -> str:
    """The unit of a quantity from its name's suffix (``"-"`` for a dimensionless one)."""
    for suffix, unit in UNIT_SUFFIXES:
        if name.endswith(suffix):
            return unit
    return "-"


def atomic_write(path: str, write: Callable, mode: str = "w"):
    """Write ``path`` through ``write(file)`` under a temporary name in the same folder, then rename it over."""
    folder = os.path.dirname(path) or "."
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        with open(tmp, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text(path: str, text: str):
    atomic_write(path, lambda f: f.write(text), "w")


class Outputs:
    """The files of one run into ``out``, all or none.

    ``with Outputs(out) as o: o.text("summary.json", ...)``: each file goes to a staging folder
    ``out/.staging-<pid>``; when the block ends without an exception the files are renamed into ``out`` (one
    ``os.replace`` each, after everything is written), otherwise the staging folder is removed (and ``out`` too
if the run made it and it is empty). ``o.path(name)``
    gives a staged path for writers that want a file name (``np.savez``, ``fig.savefig``).
    """

    def __init__(self, out: str):
        self.out = out
        self.staging = os.path.join(out, f".staging-{os.getpid()}")
        self.names: list = []

    def __enter__(self) -> "Outputs":
        self.created = not os.path.exists(self.out)
        os.makedirs(self.staging, exist_ok=True)
        return self

    def path(self, name: str) -> str:
        if name not in self.names:
            self.names.append(name)
        return os.path.join(self.staging, name)

    def write(self, name: str, write: Callable, mode: str = "w"):
        path = self.path(name)
        with open(path, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as f:
            write(f)
        return os.path.join(self.out, name)

    def text(self, name: str, text: str):
        return self.write(name, lambda f: f.write(text))

    def json(self, name: str, doc):
        return self.text(name, to_json(doc))

    def csv(self, name: str, columns: Sequence[str], rows: Iterable, digits: Optional[int] = None):
        return self.write(name, lambda f: write_csv(f, columns, rows, digits))

    def figure(self, name: str, fig, dpi: int = 120):
        fig.savefig(self.path(name), format="png", dpi=dpi)
        return os.path.join(self.out, name)

    def __exit__(self, kind, value, tb):
        try:
            if kind is None:
                staged = [n for n in self.names if os.path.exists(os.path.join(self.staging, n))]
                blocked(self.out, staged)  # every target checked before the first rename: all files or none
                for name in staged:
                    target = os.path.join(self.out, name)
                    os.makedirs(os.path.dirname(target) or ".", exist_ok=True)
                    try:
                        os.replace(os.path.join(self.staging, name), target)
                    except OSError as e:  # named by the file the user asked for, not the staged one
                        raise OSError(e.errno, e.strerror, target) from None
        finally:
            shutil.rmtree(self.staging, ignore_errors=True)
            if kind is not None and self.created and not os.listdir(self.out):
                os.rmdir(self.out)  # a failed run leaves no folder it made either
        return False


def blocked(out: str, names: Sequence[str]):
    """Refuse output names that an existing folder in ``out`` holds (a file cannot replace a folder)."""
    from ..errors import ConfigError

    for name in names:
        target = os.path.join(out, name)
        if os.path.isdir(target):
            raise ConfigError("--out", out, f"a folder where {name} can be written ({target} is a folder)")


# ------------------------------------------------------------------------------------------------------ JSON
def jsonable(v):
    """A JSON-safe copy: non-finite floats become None, numpy scalars and arrays plain numbers and lists."""
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(float(v)) else None
    if hasattr(v, "__array__") and hasattr(v, "shape"):  # a jax array
        return jsonable(np.asarray(v))
    return v


_NUMBER = r"(?:[-+0-9.eE]+|null)"
_SHORT_ARRAY = re.compile(rf"\[\s*({_NUMBER}(?:\s*,\s*{_NUMBER})*)?\s*\]")  # numbers and nulls only


def to_json(doc) -> str:
    """Indented JSON of ``jsonable(doc)`` with short arrays of numbers on one line."""
    text = json.dumps(jsonable(doc), indent=2, allow_nan=False)
    return _SHORT_ARRAY.sub(lambda m: "[" + ", ".join(x.strip() for x in (m.group(1) or "").split(",") if x.strip())
                            + "]", text) + "\n"


# ------------------------------------------------------------------------------------------------------- CSV
def format_cell(v, digits: Optional[int] = None) -> str:
    """A CSV cell: floats exact (``repr``) or to ``digits`` significant digits, NaN and inf empty."""
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not math.isfinite(v):
            return ""
        return repr(v) if digits is None else f"{v:.{digits}g}"
    return str(v)


def write_csv(f, columns: Sequence[str], rows: Iterable, digits: Optional[int] = None):
    """Rows (dicts keyed by column, or sequences in column order) under a header of ``columns``."""
    w = csv.writer(f, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        cells = [row[c] for c in columns] if isinstance(row, dict) else row
        w.writerow([format_cell(v, digits) for v in cells])


# ------------------------------------------------------------------------------------------------------ TOML
