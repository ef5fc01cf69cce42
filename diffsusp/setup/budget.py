"""The size of a request, estimated from the config before anything is computed, and the refusal of what
cannot fit.

:func:`size` counts the integration steps, the road samples and the peak memory of a run (or of a batch of
runs) from the resolved config alone (no JAX, no allocation), and :func:`check` refuses, with one
:class:`~diffsusp.errors.ConfigError` line naming the size, the limit and the key to change:

- a request whose memory would exceed :data:`MEMORY_FRACTION` of this machine's available memory (always:
  it would end in a MemoryError or an XLA out-of-memory error after seconds or hours);
- a request whose estimated computing time exceeds :data:`LONG_RUN_S`, unless the user asks for it
  (``--yes`` on the command line, ``yes=True`` here).

The per-item costs are measured on the default vehicle (peak resident memory of a road's FFT and of the
decimated series, the seconds of a step; ``docs/performance.md``) and rounded up, so the estimate is an upper
bound within a small factor, not a prediction: it tells a run of minutes from one of days, and one that fits
from one that cannot.
"""

from __future__ import annotations

import math
import os
from typing import NamedTuple, Optional

from .. import units as U
from ..errors import ConfigError

LONG_RUN_S = 3600.0  # refuse a request estimated to compute longer than this unless asked (--yes)
MEMORY_FRACTION = 0.75  # of the available memory a request may take

# Measured peak bytes (rounded up) of: a point of a generated road's FFT (both tracks, spectra, the irfft of
# the heights and slopes), a road sample (the heights, slopes and the spline table), a saved output sample
# (28 columns on the device, on the host and as CSV text), a step of a checkpointed chunk (the road at the
# stages, computed ahead), the same in reverse mode (the chunk's residuals), the kept numbers of one run.
BYTES_PER_FFT_POINT = 128
BYTES_PER_ROAD_SAMPLE = 64
BYTES_PER_SAVED_SAMPLE = 1024
BYTES_PER_CHUNK_STEP = 768
BYTES_PER_GRADIENT_STEP = 8192
BYTES_PER_RUN = 1024
# Seconds of one step of one trajectory, by method (the default vehicle, one core, rounded down so that the
# time estimate does not overstate); a native batch shares the work over up to BATCH_SPEEDUP trajectories.
STEP_SECONDS = {"rosenbrock": 5e-6, "rk4": 4e-6, "rosenbrock-dense": 1.5e-4}
BATCH_SPEEDUP = 8
GRADIENT_COST = 4.0  # a gradient costs about this many forward runs
TYPICAL_BATCH, TYPICAL_FFT = 64, 8192  # a chunk's roads, and the FFT points of the default 20 s road


class Size(NamedTuple):
    steps: int  # integration steps of one run
    runs: int  # simulations of the request
    road_samples: int  # samples of one road (0: flat road)
    memory_bytes: int  # peak memory estimate
    seconds: float  # computing-time estimate (compiling aside)
    memory_key: str  # the key that sets the largest memory term
    time_key: str  # the key that sets the time


def available_memory() -> int:
    """Bytes of memory this process can take: MemAvailable of /proc/meminfo, else the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 1 << 40  # unknown: no memory refusal


def _road(cfg: dict, speed_kmh: float, speed_key: str) -> tuple[int, int, str]:
    """(samples, FFT points, the key that sets the FFT length) of the config's generated road."""
    from .config import ROAD_DS_M

    road, duration = cfg["road"], cfg["solver"]["duration_s"]
    if road["kind"] != "iso8608":
        return 0, 0, "road.profile_csv"  # a profile is capped at road._MAX_PROFILE_POINTS; flat: none
    # A route's fastest segment, its speeds scaled as montecarlo.speeds_kmh scales them: a bound on its distance.
    scale = speed_kmh / road["speed_kmh"]
    speed_kmh = max([speed_kmh] + [g["speed_kmh"] * scale for g in cfg.get("route", {}).get("segments", ())
                                   if g["speed_kmh"] is not None])
    length = min(speed_kmh * U.KMH * duration + 1.0, 1e300)  # beyond: no machine holds it either way
    n = math.ceil(length / ROAD_DS_M) + 1
    low = math.ceil(min(4.0 / (road["n_min_per_m"] * ROAD_DS_M), 1e300))
    m = 1 << (max(n, low) - 1).bit_length()
    if low > n:
        return n, m, "road.n_min_per_m"
    return n, m, speed_key if speed_kmh > 100.0 else "solver.duration_s"


def size(cfg: dict, *, runs: int = 1, batch: int = 1, trace: bool = True, gradient: bool = False,
         speed_kmh: Optional[float] = None, speed_key: str = "road.speed_kmh", runs_key: str = "",
         batch_key: str = "") -> Size:
    """The steps, road samples, peak memory and computing time of ``runs`` simulations of the config.

    ``batch``: trajectories computed together (their roads and chunks in memory at once); ``trace``: the
    decimated series is kept (``simulate``); ``gradient``: reverse-mode derivatives; ``speed_kmh``: the
    fastest speed of the request (default ``road.speed_kmh``) and ``speed_key`` the key that sets it;
    ``runs_key``, ``batch_key``: the keys that set ``runs`` and ``batch``.
    """
    from ..core.integrate import chunk_length

    sol = cfg["solver"]
    dt = _step_bound(sol)
    steps = max(1, round(sol["duration_s"] / dt))
    save_every = max(1, round(0.01 / dt))
    speed = cfg["road"]["speed_kmh"] if speed_kmh is None else speed_kmh
    samples, fft, road_key = _road(cfg, speed, speed_key)
    batch = max(1, min(batch, runs))
    if batch_key and batch / TYPICAL_BATCH > fft / TYPICAL_FFT:
        road_key = batch_key  # the roads are many rather than long
    chunk = chunk_length(steps, save_every) if trace else chunk_length(steps, 1)
    per_step = BYTES_PER_GRADIENT_STEP if gradient else BYTES_PER_CHUNK_STEP
    terms = [  # (the key that sets it, bytes)
        (road_key, batch * (BYTES_PER_FFT_POINT * fft + BYTES_PER_ROAD_SAMPLE * samples)),
        ("solver.dt_s", batch * per_step * chunk),
        ("solver.duration_s", (BYTES_PER_SAVED_SAMPLE * (steps // save_every) if trace else 0)
         + batch * 8 * 64 * (-(-steps // chunk)) * gradient),  # the series; reverse mode's carry per chunk
        (runs_key or "solver.duration_s", BYTES_PER_RUN * runs),
    ]
    memory_key = max(terms, key=lambda t: t[1])[0]
    step_s = STEP_SECONDS.get(sol["method"], STEP_SECONDS["rosenbrock"])  # "auto": before its pilot chose
    seconds = steps * runs * step_s / min(batch, BATCH_SPEEDUP) * (GRADIENT_COST if gradient else 1)
    time_key = runs_key if runs_key and runs > 1000 else ("solver.dt_s" if dt < 1e-4 else "solver.duration_s")
    return Size(steps, runs, samples, sum(b for _, b in terms), seconds, memory_key, time_key)


def check(cfg: dict, s: Size, yes: bool = False, available: Optional[int] = None, values: Optional[dict] = None):
    """Refuse a request that cannot fit in memory, or that is estimated to run longer than
    :data:`LONG_RUN_S` unless ``yes``; one ConfigError naming the size, the limit and the key to change
    (its value from ``cfg``, or from ``values`` for a command-line option such as ``--seeds``)."""
    available = available_memory() if available is None else available

    def _value(name, runs):
        section, _, key = name.partition(".")
        if values and name in values:
            return values[name]
        return cfg[section][key] if section in cfg and key in cfg[section] else runs

    what = (f"{s.runs:,} run(s) of {s.steps:,} steps" + (f", roads of {s.road_samples:,} samples" if s.road_samples
                                                          else ""))
    if s.memory_bytes > MEMORY_FRACTION * available:
        key = s.memory_key
        raise ConfigError(key, _value(key, s.runs),
                          f"a value that fits in memory: {what} need about {_bytes(s.memory_bytes)}, over "
                          f"{MEMORY_FRACTION:.0%} of the {_bytes(available)} this machine has available; change {key}")
    if s.seconds > LONG_RUN_S and not yes:
        key = s.time_key
        raise ConfigError(key, _value(key, s.runs),
                          f"a run estimated under {LONG_RUN_S / 3600:g} h: {what} take about {_duration(s.seconds)} "
                          f"of computing; change {key}, or pass --yes to run it anyway")


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} EiB"


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 2 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.3g} days"


def _step_bound(sol: dict) -> float:
    """The step a request is sized for: solver.dt_s, or for "auto" a bound below the step the chooser picks:
    its 1 ms reference, scaled down with the cube root of the tolerance below the default (an order-3 error)."""
    from ..core.stepsize import REFERENCE_DT_S, TOLERANCE_BAR

    if sol["dt_s"] != "auto":
        return sol["dt_s"]
    return REFERENCE_DT_S * min(1.0, (sol["tolerance_bar"] / TOLERANCE_BAR) ** (1.0 / 3.0))
