"""diffsusp's speed and memory benchmark, its step profiler and its operation counter (not installed).

``python benchmarks/benchmark.py`` runs the benchmark against its targets (``targets.toml``);
``benchmarks/profile_step.py`` and ``benchmarks/count_ops.py`` take apart a step of the forward program.
"""
