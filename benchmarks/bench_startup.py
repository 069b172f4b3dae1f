"""Start-up cost of the ``softrig`` command: cold and warm, AOT and JIT kernels, against a bare
interpreter.

Each command runs as a fresh process (``python -m app.cli ARGS`` through a wrapper that also
reports whether numba was imported), once per kernel back-end (:mod:`models._kernels`):
``aot`` = the ahead-of-time module (must be built and current, see the first line of the
output), ``jit`` = ``SOFTRIG_NO_AOT=1``, numba. *Cold* = an empty numba cache directory
(``NUMBA_CACHE_DIR``), so JIT kernels compile; *warm* = the same directory again, so they load
from the cache (the AOT module needs no cache: its cold and warm runs differ only by the
operating system's file cache). The baseline, measured in the same run, is ``python -c pass``
(interpreter start); ratios are to it. A second table splits a warm kernel load into its
phases in one process, for both back-ends: importing models, the first kernel call (JIT:
importing numba, numba's one-time target set-up, which imports scipy.linalg for its BLAS
check, and the cache load; AOT: loading the extension module) and the kernel itself. The
children import the installed package (no path is set); the phase script reads the wall clock
itself between its phases (nothing imported before numpy).

    python -m benchmarks.bench_startup [--repeat 3]

Prints the machine's load average too: on a shared machine the absolute times move with it,
the ratios much less.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.timing import Stopwatch

WRAPPER = r"""
import sys
from app.cli import main
try:
    rc = main(sys.argv[1:])
except SystemExit as exc:
    rc = exc.code
sys.stderr.write("\nBENCH numba=%d models=%d\n" % ("numba" in sys.modules, "models" in sys.modules))
sys.exit(rc)
"""

PHASES = r"""
import sys
import time
t0 = time.perf_counter()
import numpy as np
t1 = time.perf_counter()
import models
t2 = time.perf_counter()
t = np.linspace(0.0, 3000.0, 300001)
u = 1e-3 * np.sin(t / 50.0) ** 2
models.sdves_force(t[:2], u[:2], models.preset("1a"), u_before=0.0)
t3 = time.perf_counter()
models.sdves_force(t, u, models.preset("1a"), u_before=0.0)
t4 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, t4 - t3, int("numba" in sys.modules))
"""

#: kernel back-ends compared: label -> extra environment
BACKENDS = {"aot": {}, "jit": {"SOFTRIG_NO_AOT": "1"}}


def _timed(argv: list[str], env: dict[str, str]) -> tuple[float, str]:
    """(wall time in s of the command ``argv`` as a child process, the wrapper's "numba=…
    models=…" marker or "")."""
    with Stopwatch() as watch:
        r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)
    elapsed = watch.wall
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    marker = [line for line in r.stderr.splitlines() if line.startswith("BENCH ")]
    return elapsed, (marker[-1][6:] if marker else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="warm runs per command (median)")
    args = ap.parse_args()
    env = dict(os.environ, MPLBACKEND="Agg")   # the children import the installed package
    env.pop("SOFTRIG_NO_AOT", None)
    py = sys.executable
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    status = subprocess.run([py, "-m", "models.build_kernels", "--status"], env=env,
                            capture_output=True, text=True).stdout.strip()
    print(f"AOT back-end: {status}")
    with tempfile.TemporaryDirectory() as tmp:
        base = statistics.median(_timed([py, "-c", "pass"], env)[0] for _ in range(args.repeat))
        numpy_t = statistics.median(_timed([py, "-c", "import numpy"], env)[0]
                                    for _ in range(args.repeat))
        commands = {
            "softrig --help": ["--help"],
            "softrig protocols": ["protocols"],
            "softrig model demo": ["model", "demo"],
            "softrig run p1 --rig sim-3d": ["run", "p1", "--rig", "sim-3d", "--out",
                                            "{out}"],
        }
        print(f"\nbaseline: python -c pass {base:.3f} s (python -c 'import numpy' "
              f"{numpy_t:.3f} s = {numpy_t / base:.1f}x)\n")
        print(f"{'command':32s} {'kernels':7s} {'cold s':>8s} {'x':>6s} {'warm s':>8s} "
              f"{'x':>6s}  loads")
        for label, cmd in commands.items():
            for backend, extra in BACKENDS.items():
                cache = Path(tmp) / ("numba-" + backend + label.replace(" ", "_"))
                cenv = dict(env, NUMBA_CACHE_DIR=str(cache), **extra)
                runs = []
                for i in range(1 + args.repeat):
                    out = Path(tmp) / f"run{backend}{label[-6:]}{i}"
                    argv = [py, "-c", WRAPPER] + [c.format(out=out) for c in cmd]
                    runs.append(_timed(argv, cenv))
                cold, loads = runs[0]
                warm = statistics.median(r[0] for r in runs[1:])
                print(f"{label:32s} {backend:7s} {cold:8.2f} {cold / base:6.1f} {warm:8.2f} "
                      f"{warm / base:6.1f}  {loads}")
        med = {}
        for backend, extra in BACKENDS.items():
            # the JIT cache of "softrig model demo" is warm by now (same kernels)
            cenv = dict(env, NUMBA_CACHE_DIR=str(Path(tmp) / f"numba-{backend}softrig_model_demo"),
                        **extra)
            phases = [[float(x) for x in subprocess.run([py, "-c", PHASES], env=cenv,
                                                        capture_output=True, text=True,
                                                        check=True).stdout.split()]
                      for _ in range(args.repeat)]
            med[backend] = [statistics.median(p[i] for p in phases) for i in range(5)]
        print(f"\nwarm kernel load, phases in one process (median) {'aot s':>8s} {'x':>6s} "
              f"{'jit s':>8s} {'x':>6s}")
        for i, name in enumerate(["import numpy", "import models",
                                  "first kernel call (JIT: numba + set-up + cache)",
                                  "SDVES force, 3e5 samples (compiled)"]):
            a, j = med["aot"][i], med["jit"][i]
            print(f"  {name:47s} {a:8.3f} {a / base:6.1f} {j:8.3f} {j / base:6.1f}")
        print(f"  {'numba imported':47s} {int(med['aot'][4]):8d} {'':6s} {int(med['jit'][4]):8d}")


if __name__ == "__main__":
    main()
