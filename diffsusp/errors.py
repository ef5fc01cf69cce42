"""The one error type that the CLI turns into a one-line message and exit code 2, and the exit codes."""

# Exit codes of every command: ok, bad input (one "error: ..." line, nothing written), a run diverged.
EXIT_OK, EXIT_INPUT, EXIT_DIVERGED = 0, 2, 3


class ConfigError(ValueError):
    """Bad user input: names the key, the value and what is allowed.

    Raised by the config loader, the road-profile reader and the checks run before a simulation.
    The CLI prints ``error: <message>`` on one line and exits with code 2; library users catch it.
    """

    def __init__(self, key: str, value, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"{key} = {value!r}: {allowed}")
