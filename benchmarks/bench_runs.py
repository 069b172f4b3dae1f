"""Long runs at scale (issue 12): memory and time of every reader of run folders against the
file's size and against reading the file once, measured in the same benchmark run.

For each size (10⁶, 10⁷, 10⁸ rows of the 13 strain-control columns, 104 B a row) a synthetic
run folder is written in chunks (Protocol 2's shape — relaxation cycles between 3.5 % and
4 % strain — with the force of the live SDVES stream plus noise), then each operation runs
in a fresh interpreter that first imports what the operation needs and warms the numba
kernels (the interpreter's baseline), and reports its wall time, its CPU time (user + system:
on a shared machine the steadier figure) and its peak resident memory above that baseline
(VmHWM, reset after the imports):

    read once   the file read once as every reader reads it, doing nothing with the data
                (RunFile.scan: ~8 MB chunks into one numpy buffer; the baseline of time. A
                read into an exactly 8 MiB bytearray measured up to 3× slower here, which
                would flatter every ratio)
    figure      app.services.figures.run_figure (streaming min/max decimation)
    history     what the GUI's history gets (read_run with its max_rows: the envelope)
    analyze     softrig analyze RUN --no-figure (block means, then models.analysis)
    fit         softrig fit RUN --model sdves --no-figure (block means, every parameter free)
    export h5   softrig export RUN --hdf5 (chunked)
    export csv  softrig export RUN --csv (10⁶ rows only: 10⁸ rows of text are ~12 GB)

Then the Protocol 2 run of the issue (``softrig run p2 --rig sim-3d``, 5.6 M rows; made here
unless ``--p2 RUN`` names one) is analysed against reading it once: ``--repeat`` pairs of
(read once, analyze), interleaved so that both see the same load, each pair's ratio printed
and the median ratios at the end, with the load average before and after (on a shared
machine the load changes both figures; the CPU-time ratio is the steadier one). The
10⁸-row file (10.4 GB) and everything else are written to a temporary folder deleted at the
end.

Usage: python -m benchmarks.bench_runs [--sizes 1e6,1e7,1e8] [--p2 RUN] [--skip-p2]
                                       [--repeat 3] [--tmp DIR]

Each child interpreter imports the installed package (no path is set) and reads its own
clocks and peak memory, so that nothing but the operation's own imports precedes them.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.timing import Stopwatch

CHILD = r'''
import json, resource, sys, time
op, folder = sys.argv[1], sys.argv[2]

def rss():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * resource.getpagesize()

def hwm():  # peak resident memory since the last reset (VmHWM), bytes
    with open("/proc/self/status") as fh:
        return next(int(l.split()[1]) * 1024 for l in fh if l.startswith("VmHWM"))

def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime

import numpy as np
if op != "read_once":
    import h5py, matplotlib, scipy.optimize, models, app.cli
    import app.services.figures, app.services.fit_figures
    import models.analysis, app.services.run_traces, rundata.export
    from app.gui.main_window import HISTORY_MAX_ROWS
    matplotlib.use("Agg")
    import matplotlib.pyplot
    import app.services.calibrate, app.services.commission, app.cli.lab  # build_parser's
    t = np.linspace(0, 10, 100); u = 1e-4 * t
    models.sdves_force(t, u, models.preset("1a"), u_before=0.0)      # numba kernels warm
    models.fit.fit_model("sdves", [models.fit.Trace(t, u, 1e3 * u)], fixed={"u_c": 2.6e-3})
with open("/proc/self/clear_refs", "w") as fh:   # resets VmHWM to the current RSS
    fh.write("5")
base = rss()
cpu0 = cpu()
wall = time.perf_counter()
if op == "read_once":
    # the file read once exactly as every reader reads it (RunFile.scan: chunks of whole
    # records, about 8 MB, into one numpy buffer), doing nothing with the data
    from rundata.runfile import open_run
    for _ in open_run(folder).scan(count_nonfinite=False):
        pass
elif op == "figure":
    from rundata.runfile import open_run
    app.services.figures.run_figure(open_run(folder), folder + "/bench.png")
elif op == "history":
    from rundata.recorder import read_run
    read_run(folder, max_rows=HISTORY_MAX_ROWS)
else:
    argv = {"analyze": ["analyze", folder, "--no-figure", "--out", folder + "/an"],
            "fit": ["fit", folder, "--model", "sdves", "--no-figure", "--out", folder + "/fit"],
            "export_h5": ["export", folder, "--hdf5", "--output", folder + "/x.h5", "--force"],
            "export_csv": ["export", folder, "--csv", "--output", folder + "/x.csv", "--force"],
            }[op]
    import contextlib, io
    with contextlib.redirect_stdout(io.StringIO()):
        rc = app.cli.main(argv)
    assert rc == 0, rc
wall = time.perf_counter() - wall
used = cpu() - cpu0
print(json.dumps({"wall": wall, "cpu": used, "extra_mb": max(0, hwm() - base) / 1e6,
                  "base_mb": base / 1e6}))
'''


def measure(op: str, folder: Path) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, op, str(folder)], capture_output=True,
                         text=True, timeout=7200)
    if out.returncode != 0:
        raise RuntimeError(f"{op} on {folder} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def synthetic_run(folder: Path, rows: int, chunk: int = 1_000_000) -> None:
    """A Protocol-2-like strain-control run of ``rows`` samples at 100 Hz, written in
    chunks (bounded memory whatever ``rows``)."""
    import models
    from protocols.engine import STRAIN_COLUMNS
    from rundata.recorder import Recorder

    height, rate, hz = 0.0912, 2e-3, 100.0
    hold = 3000.0
    ramp_up, ramp_dn = 0.04 / rate, 0.005 / rate
    period = ramp_up + 2 * hold + 2 * ramp_dn      # one relaxation cycle 4 % → 3.5 % → 4 %
    params = models.preset("1a")
    stream = models.SDVESStream(params, u_before=0.0)
    rng = np.random.default_rng(0)
    rec = Recorder(folder, STRAIN_COLUMNS, {"protocol": {"name": "synthetic-p2",
                                                         "control": "strain",
                                                         "height": height},
                                            "rig": {"name": "synthetic"}})
    for start in range(0, rows, chunk):
        n = min(chunk, rows - start)
        t = (start + np.arange(n)) / hz
        phase = t % period
        first = t < period
        eps = np.where(phase < ramp_up, rate * phase, 0.04)
        back = np.clip(phase - ramp_up - hold, 0, ramp_dn) * rate
        fwd = np.clip(phase - ramp_up - 2 * hold - ramp_dn, 0, ramp_dn) * rate
        eps = np.where(phase < ramp_up, np.where(first, eps, 0.04), 0.04 - back + fwd)
        u = eps * height
        force = stream.push(t, u)
        noisy = force + rng.normal(0.0, 1e-4, n)
        seg = t // (period / 4)  # non-decreasing, like step indices
        values = {"time": t, "setpoint_strain": eps, "setpoint_position": 0.02 + u,
                  "position": 0.02 + u, "strain": eps, "force": noisy, "force_raw": noisy / 2.0,
                  "model_force": force, "model_force_sd": np.full(n, 1e-4),   # the noise σ
                  "segment": seg}
        rows_ = np.column_stack([values.get(name, np.zeros(n)) for name, _ in STRAIN_COLUMNS])
        rec.append(rows_)
    rec.finish("completed")


def p2_run(tmp: Path) -> Path:
    out = tmp / "p2"
    subprocess.run([sys.executable, "-m", "app.cli", "run", "p2", "--rig", "sim-3d",
                    "--no-figure", "--out", str(out)], check=True,
                   capture_output=True, timeout=7200)
    return out


def bench_p2(folder: Path, repeat: int) -> None:
    """``repeat`` interleaved (read once, analyze) pairs on the run ``folder``: each pair's
    times and ratios, then the medians, with the load average before and after."""
    import os

    from rundata.runfile import open_run

    run = open_run(folder)
    print(f"Protocol 2 run {folder} ({run.rows / 1e6:.2f} M rows, "
          f"{run.data_path.stat().st_size / 1e6:.0f} MB); load average before "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    walls, cpus = [], []
    for _ in range(repeat):
        base = measure("read_once", folder)
        r = measure("analyze", folder)
        walls.append(r["wall"] / base["wall"])
        cpus.append(r["cpu"] / max(base["cpu"], 1e-3))
        print(f"   read once {base['wall']:5.2f} s wall {base['cpu']:5.2f} s cpu | analyze "
              f"{r['wall']:5.2f} s wall = {walls[-1]:.2f} × read, {r['cpu']:5.2f} s cpu = "
              f"{cpus[-1]:.2f} × read; peak {r['extra_mb']:.0f} MB above baseline", flush=True)
    print(f"   median: analyze = {np.median(walls):.2f} × read once (wall), "
          f"{np.median(cpus):.2f} × (cpu); load average after {os.getloadavg()[0]:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1e6,1e7,1e8")
    ap.add_argument("--p2", help="an existing Protocol 2 run folder")
    ap.add_argument("--skip-p2", action="store_true")
    ap.add_argument("--repeat", type=int, default=3, help="(read once, analyze) pairs on P2")
    ap.add_argument("--tmp", help="scratch folder (default: a temporary one)")
    args = ap.parse_args()
    sizes = [int(float(s)) for s in args.sizes.split(",") if s]
    tmp = Path(tempfile.mkdtemp(prefix="bench-runs-", dir=args.tmp))
    ops = ["read_once", "figure", "history", "analyze", "fit", "export_h5", "export_csv"]
    try:
        print(f"{'rows':>11s} {'file':>9s} {'operation':>11s} {'wall [s]':>9s} "
              f"{'× read':>7s} {'cpu [s]':>8s} {'× read':>7s} {'peak − base [MB]':>17s}")
        for rows in sizes:
            folder = tmp / f"run{rows}"
            with Stopwatch() as watch:
                synthetic_run(folder, rows)
            made = watch.wall
            size = (folder / "data.bin").stat().st_size
            print(f"{rows:11.3g} {size / 1e9:7.2f}GB   (written in {made:.1f} s)")
            base = None
            for op in ops:
                if op == "export_csv" and rows > 1_000_000:
                    continue
                r = measure(op, folder)
                if op == "read_once":
                    base = r
                print(f"{'':>11s} {'':>9s} {op:>11s} {r['wall']:9.2f} "
                      f"{r['wall'] / base['wall']:7.2f} {r['cpu']:8.2f} "
                      f"{r['cpu'] / max(base['cpu'], 1e-3):7.2f} {r['extra_mb']:17.1f}",
                      flush=True)
                for extra in ("x.h5", "x.csv"):
                    (folder / extra).unlink(missing_ok=True)
            shutil.rmtree(folder)
        if not args.skip_p2:
            folder = Path(args.p2) if args.p2 else p2_run(tmp)
            bench_p2(folder, args.repeat)
            shutil.rmtree(folder / "an", ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
