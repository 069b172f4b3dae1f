"""softrig's benchmarks: scripts that print their figures as ratios to a baseline measured in
the same run (the machine is shared and noisy), never timed assertions.

Run each from the repository root as a module of this package, with the project installed
(``pip install -e .``; the benchmarks import the installed packages, no path is changed)::

    python -m benchmarks.bench_models --help

Shared helpers: :mod:`benchmarks.timing` (wall, process CPU and thread CPU time, interleaved
rounds and paired ratios) and :mod:`benchmarks._truth` (what a simulated rig really did).
README.md ("Benchmarks") lists every benchmark with its command and target.
"""
