"""First and second calls of the command line, with JAX's persistent compilation cache off and on.

    python benchmarks/cli_cache.py [--commands simulate paper optimize montecarlo] [--repeats N] [--out DIR]

Every call is a fresh process (``python -m diffsusp COMMAND ...``, as a user starts it), timed from start to
exit. Per command, in one run on one machine: with ``--no-compile-cache`` a first call and a second one with
another accumulator volume (both compile everything); with the cache in an empty folder a first call (it
compiles and writes the programs) and the same second call (it loads them). Every progress line a call prints
is timestamped, so the table of the second cached call says where its time goes (import and start, each
stage); ``python -c "import diffsusp.cli"`` is timed as the floor of any call. Medians over ``--repeats``
(default 1) of every call. Writes DIR/cli_cache.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

# The settings of each command's calls: the defaults where a call takes well under a minute, else the
# command's own short form (stated in the table).
COMMANDS = {
    "simulate": [],
    "paper": ["--quick"],
    "optimize": ["--set", "design.iterations=4", "--set", "design.map_points=0", "--set", "design.n_roads=4"],
    "montecarlo": ["--set", "montecarlo.n_roads=32", "--set", "montecarlo.chunk_size=32"],
}
SECOND = ["--set", "accumulator.volume_L=0.8"]  # another number, the same programs


def timed_call(command: str, extra: list, out: str, cache: str | None) -> dict:
    """One call as a fresh process: wall time and the time of each progress line from the start."""
    env = dict(os.environ, MPLBACKEND="Agg")
    args = [sys.executable, "-m", "diffsusp", command, "--out", out, *COMMANDS[command], *extra]
    if cache is None:
        args.append("--no-compile-cache")
    else:
        env["DIFFSUSP_COMPILATION_CACHE"] = cache
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    lines = [(round(time.perf_counter() - t0, 2), line.rstrip()) for line in proc.stdout if line.startswith("[")]
    err = proc.stderr.read()
    if proc.wait() != 0:
        raise SystemExit(f"{command} failed:\n{err[-2000:]}")
    return {"wall_s": time.perf_counter() - t0, "stages": lines}


def import_floor() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import diffsusp.cli, jax"], check=True)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--commands", nargs="+", choices=list(COMMANDS), default=list(COMMANDS))
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--out", default=os.path.join("results", "cli_cache"))
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    floor = statistics.median(import_floor() for _ in range(3))
    rows, detail = [], {}
    for command in args.commands:
        walls = {k: [] for k in ("off first", "off second", "on first", "on second")}
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as work:
                out, cache = os.path.join(work, "out"), os.path.join(work, "cache")
                for mode, folder in (("off", None), ("on", cache)):
                    first = timed_call(command, [], out, folder)
                    second = timed_call(command, SECOND, out, folder)
                    walls[f"{mode} first"].append(first["wall_s"])
                    walls[f"{mode} second"].append(second["wall_s"])
                detail[command] = {"settings": COMMANDS[command], "second_cached_stages": second["stages"]}
                print(f"{command}: " + ", ".join(f"{k} {v[-1]:.1f} s" for k, v in walls.items()), flush=True)
        rows.append((command, {k: statistics.median(v) for k, v in walls.items()}))

    print(f"\nimport diffsusp.cli and jax in a fresh process: {floor:.1f} s (median of 3)")
    print(f"{'command':12s} {'settings':58s} {'off 1st':>8s} {'off 2nd':>8s} {'on 1st':>8s} {'on 2nd':>8s} {'2nd on/off':>10s}")
    for command, m in rows:
        settings = " ".join(COMMANDS[command]).replace("--set ", "") or "defaults"
        print(f"{command:12s} {settings:58s} {m['off first']:8.1f} {m['off second']:8.1f} {m['on first']:8.1f} "
              f"{m['on second']:8.1f} {m['on second'] / m['off second']:10.2f}")
    for command, d in detail.items():
        print(f"\n{command}, the second call with the cache on: seconds from start at each progress line")
        for t, line in d["second_cached_stages"]:
            print(f"  {t:7.2f}  {line[:100]}")
    with open(os.path.join(args.out, "cli_cache.json"), "w") as f:
        json.dump({"import_s": floor, "rows": dict(rows), "detail": detail, "repeats": args.repeats}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
