"""Config sections: the one way a section of the config file is declared, checked and printed.

Every section (``[vehicle]`` .. ``[solver]`` in :mod:`diffsusp.setup.config`, ``[design]``, ``[montecarlo]``,
``[calibrate]`` in their study modules) is a :class:`Section` of :class:`Key` entries, owned by the module
whose concept it configures. :func:`diffsusp.setup.config.load` reads a TOML file and ``--set`` overrides for all
of them; every error is a :class:`~diffsusp.errors.ConfigError` naming ``section.key``, the value and what is
allowed. ``docs/config.md`` is generated from the sections (:func:`markdown`).

Kinds of key (``Key.kind``) and what :func:`check_value` accepts:

- ``float``: an int or float (never a bool), finite; ``int``; ``bool``; ``str``;
- ``path``: a string naming a file ("" unset), resolved against the config file's folder when it comes from
  the file;
- ``names``: a list of distinct strings among ``Key.choices``;
- ``bounds``: ``[lower, upper]`` with ``0 < lower < upper``;
- ``any``: anything TOML gives; ``Key.parse(value, key)`` checks and normalises it (groups, tables, lists).

``Key.ok`` tests a scalar's range (its rule in words is ``Key.allowed``); ``Key.target`` says where the value
goes in the model (``("params", section, field, factor to SI)`` or ``("options", field)``).

Every number also has a **physical bound** (``Key.bound``, inclusive ``(lower, upper)``, None for no limit on
that side): beyond it no vehicle of this class exists (a 1 000 km line, a precharge of 1e300 bar), and
:func:`check_value` refuses it in one line, as it refuses a negative mass. Within it, ``Key.plausible`` is the
range of the vehicles the model is meant for; beyond that :func:`implausible` returns a warning (a value typed
in the wrong unit, mm for m), and the run goes on. Lists (per-group values, axle positions, speeds, design
boxes) are checked element by element against their key's bound and range.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Any, Callable, Optional, Sequence

from ..errors import NO_VALUE, ConfigError, toml_value

KINDS = ("float", "int", "bool", "str", "path", "names", "bounds", "any")


@dataclasses.dataclass(frozen=True)
class Key:
    """One configuration key; ``default`` None with ``default_from`` names the key it defaults to."""

    section: str
    key: str
    kind: str
    default: Any
    unit: str
    allowed: str
    description: str
    ok: Optional[Callable[[Any], bool]] = None
    target: Optional[tuple] = None
    choices: tuple = ()
    parse: Optional[Callable[[Any, "Key"], Any]] = None
    default_from: str = ""  # "road.seed": the default is that key's resolved value
    bound: tuple = ()  # (lower, upper), inclusive, None: no limit that side: beyond it refused
    plausible: tuple = ()  # (lower, upper): beyond it a warning (the vehicles the model is meant for)

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"

    def __post_init__(self):
        assert self.kind in KINDS, self.kind
        assert not self.bound or not self.plausible or _within(self.plausible, self.bound), self.name

    @property
    def unit_text(self) -> str:
        return "" if self.unit == "-" else f" {self.unit}"


def with_limits(keys: Sequence[Key], limits: dict) -> tuple:
    """The keys with their (bound, plausible) from ``limits`` ({"section.key": (bound, plausible)}); every
    float and int key must have an entry, so that no number is declared without its bound."""
    names = {k.name for k in keys}
    assert set(limits) <= names, sorted(set(limits) - names)
    missing = [k.name for k in keys if k.kind in ("float", "int") and k.name not in limits]
    assert not missing, f"keys without a physical bound: {missing}"
    return tuple(dataclasses.replace(k, bound=limits[k.name][0], plausible=limits[k.name][1])
                 if k.name in limits else k for k in keys)


def _within(inner: tuple, outer: tuple) -> bool:
    lo, hi = outer
    return ((lo is None or (inner[0] is not None and inner[0] >= lo))
            and (hi is None or (inner[1] is not None and inner[1] <= hi)))


def interval(limits: tuple) -> str:
    """A bound or range in words: "<= 200", ">= -200", "[0.5, 10]"; "" for none."""
    if not limits:
        return ""
    lo, hi = limits
    if lo is None:
        return f"<= {hi:g}"
    if hi is None:
        return f">= {lo:g}"
    return f"[{lo:g}, {hi:g}]"


def _outside(limits: tuple, x: float) -> bool:
    return bool(limits) and ((limits[0] is not None and x < limits[0]) or (limits[1] is not None and x > limits[1]))


def check_bound(k: Key, x: float, shown=None):
    """Refuse a number of key ``k`` (an element of its list: ``shown`` is the whole value) beyond its physical
    bound, in one line naming the key."""
    if _outside(k.bound, x):
        where = "" if shown is None else f" (an element is {x:g})"
        plausible = f"; plausible: {interval(k.plausible)}{k.unit_text}" if k.plausible else ""
        raise ConfigError(k.name, x if shown is None else shown,
                          f"{k.allowed}, within the physical bound {interval(k.bound)}{k.unit_text} of a vehicle of "
                          f"this class{plausible}{where}")


def implausible(k: Key, value) -> Optional[str]:
    """A warning where a number of ``value`` (a number or a list of numbers) lies outside the key's plausible
    range, else None."""
    xs = value if isinstance(value, list) else [value]
    if not any(is_number(x) and _outside(k.plausible, x) for x in xs):
        return None
    return (f"{k.name} = {toml_value(value)}{k.unit_text} is outside the plausible range "
            f"{interval(k.plausible)}{k.unit_text} of the vehicles diffsusp is meant for: check the value and its unit")


@dataclasses.dataclass(frozen=True)
class Section:
    """A config section: its keys, a title for the printed config, the command that reads it (None: all of
    them), and ``check(values, cfg)``, the rules between keys (it returns the values, normalised)."""

    name: str
    title: str
    keys: tuple
    command: Optional[str] = None
    check: Optional[Callable[[dict, dict], dict]] = None

    def __post_init__(self):
        assert all(k.section == self.name for k in self.keys), self.name
        REGISTRY[self.name] = self

    def key(self, key: str) -> Key:
        return next(k for k in self.keys if k.key == key)

    @property
    def names(self) -> list:
        return [k.key for k in self.keys]


# Every section declared so far, by name: the loader's hint for a section another command reads.
REGISTRY: dict = {}


def copy(v):
    """A deep copy of a config value (lists and tables)."""
    if isinstance(v, list):
        return [copy(x) for x in v]
    if isinstance(v, dict):
        return {k: copy(x) for k, x in v.items()}
    return v


def defaults(section: Section, cfg: Optional[dict] = None) -> dict:
    """The section's default values; ``default_from`` keys take their source's value in ``cfg``."""
    out = {}
    for k in section.keys:
        if k.default_from and cfg is not None:
            src_section, src_key = k.default_from.split(".")
            out[k.key] = copy(cfg[src_section][src_key])
        else:
            out[k.key] = copy(k.default)
    return out


def is_number(v) -> bool:
    """An int or float, not a bool (TOML's true is no number)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def type_name(v) -> str:
    return {bool: "a boolean", str: "a string", int: "an integer", float: "a float", list: "an array",
            dict: "a table"}.get(type(v), type(v).__name__)


def unknown(name: str, choices: Sequence[str], what: str, value):
    """Raise the error of an unknown name, with the closest known one as a hint."""
    last = name.split(".")[-1]
    if last.strip() in choices:
        raise ConfigError(name, value, f'a name without leading or trailing spaces: write "{last.strip()}"')
    close = difflib.get_close_matches(last, list(choices), n=1)
    hint = f"did you mean {close[0]}? " if close else ""
    raise ConfigError(name, value, f"unknown {what}; {hint}known: {', '.join(choices)}")


def check_value(k: Key, v):
    """Type and range of one value; returns it normalised (floats as float, lists copied)."""
    unit = "" if k.unit == "-" else f" ({k.unit})"
    if k.kind == "float":
        # "> 0" reads "a number > 0"; a rule that is a phrase of its own ("a finite number") is said once
        number = k.allowed if k.allowed.startswith(("a ", "an ")) else f"a number {k.allowed}"
        finite = number if "finite" in number else number.replace("a number", "a finite number", 1)
        if not is_number(v):
            raise ConfigError(k.name, v, f"{number}{unit}, not {type_name(v)}")
        try:
            v = float(v)
        except OverflowError:  # an integer of hundreds of digits
            raise ConfigError(k.name, NO_VALUE, f"an integer of about {int(v.bit_length() * math.log10(2)) + 1} digits is beyond the float range "
                                                f"(+-1.8e308); allowed: {number}{unit}") from None
        if not math.isfinite(v):
            why = " (a value beyond +-1.8e308 reads as inf)" if math.isinf(v) else ""
            raise ConfigError(k.name, v, f"{finite}{unit}{why}")
    elif k.kind == "int":
        if not (isinstance(v, int) and not isinstance(v, bool)):
            raise ConfigError(k.name, v, f"{k.allowed}, not {type_name(v)}")
        if abs(v) >= 2**63:  # no count or seed is larger; beyond, arrays and floats cannot hold it
            raise ConfigError(k.name, NO_VALUE, f"an integer of about {int(v.bit_length() * math.log10(2)) + 1} digits "
                                                f"is beyond the 64-bit range; allowed: {k.allowed}")
    elif k.kind == "bool":
        if not isinstance(v, bool):
            raise ConfigError(k.name, v, f"true or false, not {type_name(v)}")
        return v
    elif k.kind in ("str", "path"):
        if not isinstance(v, str):
            raise ConfigError(k.name, v, f"a string: {k.allowed}; not {type_name(v)}")
    elif k.kind == "names":
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ConfigError(k.name, v, k.allowed)
        bad = [x for x in v if x not in k.choices]
        if bad or len(set(v)) != len(v):
            what = f"unknown {bad[0]!r}" if bad else "a name twice"
            raise ConfigError(k.name, v, f"{k.allowed} ({what})")
        return list(v)
    elif k.kind == "bounds":
        if not (isinstance(v, list) and len(v) == 2 and all(is_number(x) and math.isfinite(x) for x in v)
                and 0 < v[0] < v[1]):
            raise ConfigError(k.name, v, f"{k.allowed}{unit}")
        for x in v:
            check_bound(k, x, shown=v)
        return [float(v[0]), float(v[1])]
    if k.parse is not None:
        return k.parse(v, k)
    if k.ok is not None and not k.ok(v):
        raise ConfigError(k.name, v, k.allowed if k.kind in ("str", "int") else f"a number {k.allowed}{unit}")
    if k.kind in ("float", "int"):
        check_bound(k, v)
    return v


# ------------------------------------------------------------------------------------------------ printing
def to_toml(sections: Sequence[Section], cfg: dict, header: Sequence[str] = ()) -> str:
    """The given sections of a resolved config as TOML, one commented line per key (unit, allowed, meaning)."""
    lines = list(header)
    for section in sections:
        lines += ["", f"# {section.title}", f"[{section.name}]"]
        body = [(f"{k.key} = {toml_value(cfg[section.name][k.key])}", k) for k in section.keys]
        width = max(len(b) for b, _ in body)
        for text, k in body:
            unit = "" if k.unit == "-" else f"[{k.unit}] "
            lines.append(f"{text:<{width}}  # {unit}{k.description}; {k.allowed}")
    return "\n".join(lines) + "\n"


def _md_default(k: Key) -> str:
    if k.default_from:
        return f"`{k.default_from}`"
    return "(none)" if k.default == "" else f"`{toml_value(k.default)}`"


def _md(text: str) -> str:
    return text.replace("|", "/")


def markdown(sections: Sequence[Section]) -> str:
    """The keys of the given sections as Markdown tables, one per section (docs/config.md)."""
    out = []
    for s in sections:
        read_by = "every command" if s.command is None else f"`diffsusp {s.command}`"
        out += [f"## `[{s.name}]`: {s.title}", "", f"Read by {read_by}.", "",
                "| key | type | default | unit | allowed | physical bound | plausible | description |",
                "|---|---|---|---|---|---|---|---|"]
        for k in s.keys:
            out.append(f"| `{k.key}` | {k.kind} | {_md_default(k)} | {k.unit} | {_md(k.allowed)} | "
                       f"{_md(interval(k.bound)) or '-'} | {_md(interval(k.plausible)) or '-'} | "
                       f"{_md(k.description)} |")
        out.append("")
    return "\n".join(out)


def help_text(sections: Sequence[Section]) -> str:
    """Compact list of the keys for ``--help``."""
    lines = []
    for s in sections:
        lines.append(f"  [{s.name}]")
        for k in s.keys:
            default = (k.default_from if k.default_from else "none" if k.default == "" else toml_value(k.default))
            lines.append(f"    {k.key:<24} {default:<18} {k.description}")
    return "\n".join(lines)
