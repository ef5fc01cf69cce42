"""The one error type that the CLI turns into a one-line message and exit code 2, the exit codes, and the TOML
spelling of a value (messages show values as the user writes them; config files are written with it)."""

import json
import math

# Exit codes of every command: ok, bad input (one "error: ..." line, nothing written), a run diverged.
EXIT_OK, EXIT_INPUT, EXIT_DIVERGED = 0, 2, 3


class ConfigError(ValueError):
    """Bad user input: names the key, the value and what is allowed.

    Raised by the config loader, the road-profile reader and the checks run before a simulation.
    The CLI prints ``error: <message>`` on one line and exits with code 2; library users catch it.
    """

    def __init__(self, key: str, value, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"{key}: {allowed}" if value is NO_VALUE else f"{key} = {shown(value)}: {allowed}")


def shown(value) -> str:
    """A value as the user writes it in TOML (true, "C", [1, 2], 1e-3); anything else as Python prints it."""
    try:
        return toml_value(value)
    except TypeError:
        return repr(value)


NO_VALUE = object()  # a ConfigError about a whole design or section rather than one value


def toml_value(v) -> str:
    """A TOML literal of a config value (bool, int, float, string, list, inline table)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        text = repr(v)
        if "e" not in text and abs(v) >= 1e6:  # 1200000000.0 -> 1.2e9
            mantissa, exponent = f"{v:.15e}".split("e")
            mantissa = mantissa.rstrip("0")
            text = f"{mantissa}{'0' if mantissa.endswith('.') else ''}e{int(exponent)}"
        return text
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML literal for {type(v).__name__}")
