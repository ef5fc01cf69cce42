"""Speed and memory benchmark of diffsusp against scipy and diffrax, with the targets (see docs/performance.md).

    python studies/benchmark.py [--out DIR] [--quick] [--repeats N] [--batches B ...] [--devices N]
                                [--sections S ...]

Same as ``diffsusp bench``. XLA fixes the number of CPU devices when JAX starts, so ``--devices N`` is
turned into ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` here, before anything imports JAX.
Writes results/benchmark/benchmark.json (by default) and prints the table with PASS/MISS per target.
"""

import os
import sys


def _devices(argv):
    """The value of --devices in argv (default: the number of cores), without importing anything."""
    for i, a in enumerate(argv):
        if a == "--devices" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--devices="):
            return a.split("=", 1)[1]
    return str(os.cpu_count() or 1)


if __name__ == "__main__":
    n = _devices(sys.argv[1:])
    if n.isdigit() and int(n) > 1:
        flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
                 if not f.startswith("--xla_force_host_platform_device_count=")]
        os.environ["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n}"])

    from diffsusp.bench import main  # noqa: E402  (after XLA_FLAGS)

    sys.exit(main())
