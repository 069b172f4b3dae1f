"""Frame time of the live plots with 10^6 samples per curve and data arriving at 1 kHz.

The main window (offscreen) shows a strain-controlled run of 10^6 samples (a Protocol-1-like
force with noise, its SDVES overlay, the residual, strain and setpoint, the force–strain
loop: 8 curves of 10^6 points). Each frame then does what a 30 Hz redraw tick does while a
run goes: 33 new samples (1 kHz for 1/30 s) arrive through the block inbox into the in-memory
buffer, the plots are redrawn from it, and the plot views are painted synchronously.

Printed: the frame-time distribution (median, p95, max) of
  * baseline      — painting the same scene without new data (an empty repaint),
  * live, full    — following the whole run (auto-range),
  * live, zoomed  — the user zoomed to the last 20 s (clip-to-view),
  * engine        — end to end: the real runner on sim-3d with the load cell at 1 kS/s in
                    real time (virtual clock at speed 1 once the protocol starts) feeding the
                    window through the rig process's pipe and signals, on top of the same
                    10^6-sample history; frames from the GUI's own 30 Hz loop,
  * naive         — for comparison, handing pyqtgraph the full 10^6-point arrays every
                    frame (its own downsampling and clip-to-view only; fewer frames).
Target (issue 8): a frame update takes at most 33 ms.

``--responsiveness`` measures the whole window instead (``bench_gui_latency.py``, issue 13):
event-loop and click-to-effect latency and frame rate at idle, ×1, ×100 and as fast as
possible, with and without a fit running, and while opening a 300 000-row run.

    python -m benchmarks.bench_gui [--frames 300] [--screenshot docs/bench_gui.png]
    python -m benchmarks.bench_gui --responsiveness [--seconds 4]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from benchmarks.timing import Stopwatch

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")   # before Qt is imported

from app.gui import make_app  # noqa: E402
from app.gui.buffers import BlockInbox, ColumnStore  # noqa: E402
from app.gui.plots import RESIDUALS  # noqa: E402
from protocols.engine import STRAIN_COLUMNS  # noqa: E402

N = 1_000_000
RATE = 1000.0          # S/s arriving
FPS = 30.0
COLUMNS = [name for name, _ in STRAIN_COLUMNS]   # a strain-controlled run's columns, in order


def synthetic(n: int, t0: float = 0.0, seed: int = 0) -> np.ndarray:
    """Rows (in :data:`COLUMNS` order) of a Protocol-1-like run at 1 kHz: ramp, hold, ramp back
    (period 1000 s); the live model's other columns (discrepancy, adequacy) are 0."""
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / RATE
    phase = (t % 1000.0) / 1000.0
    strain = 0.03 * np.interp(phase, [0, 1 / 3, 2 / 3, 1], [0, 1, 1, 0])
    model = 0.16 * (strain / 0.03) ** 4
    force = model + 1e-3 * rng.standard_normal(n)
    values = {"time": t, "setpoint_strain": strain, "setpoint_position": 0.02 + strain * 0.088,
              "position": 0.02 + strain * 0.088, "strain": strain, "force": force,
              "force_raw": force / 2.0, "model_force": model, "model_force_sd": np.full(n, 1e-4),
              "segment": np.floor(phase * 3)}
    return np.column_stack([values.get(name, np.zeros(n)) for name in COLUMNS])


def stats(times: list[float]) -> str:
    """median, p95 and max of frame times (s) as text in ms."""
    a = np.asarray(times) * 1e3
    return (f"median {np.median(a):6.2f} ms   p95 {np.percentile(a, 95):6.2f} ms   "
            f"max {a.max():6.2f} ms   ({a.size} frames)")


def engine_phase(window, app, seconds: float) -> tuple[list[float], float]:
    """Frames while the real runner streams 1 kS/s in real time into a 10^6-sample store;
    the run goes in a rig process as the GUI runs it (:class:`app.gui.rig_host.RigHost`).
    Returns the frame times (s) and the arrival rate measured meanwhile (S/s)."""
    import math

    import protocols
    from app.gui.rig_host import RigHost, RunSpec
    from protocols.engine.events import SegmentStarted
    from rigs import describe_rig

    desc = describe_rig("sim-3d")
    config = dict(desc.config, devices={**desc.config["devices"], "force": {
        **desc.config["devices"]["force"], "rate": RATE, "block_size": 33}})
    store = ColumnStore(COLUMNS, capacity=N + int(seconds * RATE * 2) + 10_000,
                        differences=RESIDUALS["strain"])
    store.append(synthetic(N, t0=-N / RATE - 10.0))   # history that ends before t = 0
    window._set_store(store, "strain", 0.08815, desc.settings)
    # contact search and relax in no time, then the protocol itself in real time
    host = RigHost((config, desc.source), seed=0, speed=math.inf)
    host.start()
    deadline = time.monotonic() + 120.0
    while not host.is_ready and time.monotonic() < deadline:
        app.processEvents()
        time.sleep(0.005)
    run = host.start_run(RunSpec(protocol=protocols.standard(1), out_dir=None,
                                 progress_interval=1.0))
    started = []

    def on_event(event) -> None:
        """Switch to real time when the protocol itself starts (its first step)."""
        if isinstance(event, SegmentStarted) and not started:
            host.set_speed(1.0)
            started.append(event.t)

    run.runEvent.connect(on_event)
    run.dataReady.connect(lambda: store.extend(run.take_blocks()))
    while not started and time.monotonic() < deadline:
        app.processEvents()
        time.sleep(0.005)
    settle = time.monotonic() + 0.5                     # absorb the blocks of the switch
    while time.monotonic() < settle:
        app.processEvents()
        time.sleep(0.005)
    rows_at_start = len(store)
    frames: list[float] = []
    end = time.monotonic() + seconds
    next_frame = time.monotonic()
    while time.monotonic() < end:
        app.processEvents()                             # delivers dataReady and events
        if time.monotonic() >= next_frame:
            next_frame += 1.0 / FPS
            with Stopwatch() as watch:
                window.redraw()
                window.plots.repaint_now()
            frames.append(watch.wall)
        time.sleep(0.001)
    arrived = (len(store) - rows_at_start) / seconds
    run.abort("benchmark over")
    run.wait(30)
    for _ in range(20):
        app.processEvents()
    host.shutdown()
    return frames, arrived


def main() -> int:
    """Run the phases and print the distributions; exit code 1 if the target is missed."""
    if "--responsiveness" in sys.argv:
        from benchmarks import bench_gui_latency

        sys.argv.remove("--responsiveness")
        return bench_gui_latency.main()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--engine-seconds", type=float, default=8.0,
                    help="wall time of the end-to-end phase")
    ap.add_argument("--screenshot", help="write the window after the run (PNG)")
    args = ap.parse_args()

    app = make_app([])
    from PyQt6 import QtCore

    from app.gui.main_window import MainWindow

    window = MainWindow(rig="sim-3d", auto_connect=False, runs_dir="/tmp/softrig-bench-runs",
                        settings=QtCore.QSettings("/tmp/softrig-bench-gui.ini",
                                                  QtCore.QSettings.Format.IniFormat))
    window.poll_timer.stop()
    window.redraw_timer.stop()     # the benchmark drives the frames itself
    window.resize(1600, 1000)
    window.show()
    store = ColumnStore(COLUMNS, capacity=N + args.frames * 40 + 10,
                        differences=RESIDUALS["strain"])
    store.append(synthetic(N))
    window._set_store(store, "strain", 0.088, window.rig.settings)
    plots = window.plots
    for _ in range(5):
        app.processEvents()
    plots.refresh(force=True)
    plots.repaint_now()
    per_frame = int(round(RATE / FPS))
    inbox = BlockInbox()
    next_t = [float(store.last("time")) + 1.0 / RATE]

    cpu: dict[str, list[float]] = {"live": [], "zoomed": [], "base": []}

    def frame(kind: str = "live") -> float:
        """One frame with 33 new samples; returns its wall time (s)."""
        block = synthetic(per_frame, next_t[0], seed=len(store))
        next_t[0] += per_frame / RATE
        with Stopwatch(cpu="thread") as watch:
            inbox.put(block)                   # engine thread side (here: same thread)
            store.extend(inbox.take())         # GUI: the dataReady slot
            window.redraw()                    # GUI: the 30 Hz tick
            plots.repaint_now()                # paint now instead of at the next event
        cpu[kind].append(watch.cpu)
        app.processEvents()
        return watch.wall

    def baseline() -> float:
        """One frame without new data (an empty repaint)."""
        with Stopwatch(cpu="thread") as watch:
            window.redraw()                    # nothing changed: no redraw of the data
            plots.repaint_now()
        cpu["base"].append(watch.cpu)
        app.processEvents()
        return watch.wall

    for _ in range(10):
        frame()                                # warm-up
    cpu["live"].clear()
    base = [baseline() for _ in range(args.frames)]
    live = [frame() for _ in range(args.frames)]
    points = {panel: len(plots.curve_data(panel, "measured")[0]) for panel in ("force", "loop")}
    vb = plots.time_view()
    t_end = float(store.last("time"))
    vb.setXRange(t_end - 20.0, t_end, padding=0)
    app.processEvents()
    zoomed = [frame("zoomed") for _ in range(args.frames // 2)]
    vb.enableAutoRange()

    # the naive way, for comparison: full arrays to pyqtgraph every frame
    from app.gui.plots import LAYOUTS

    def naive() -> float:
        """One frame handing pyqtgraph the full arrays."""
        block = synthetic(per_frame, next_t[0], seed=len(store))
        next_t[0] += per_frame / RATE
        with Stopwatch() as watch:
            store.append(block)
            for panel in LAYOUTS["strain"]:
                for tr, curve in plots.curves[panel.key]:
                    if tr.source != "run" or not store.has(tr.column):
                        continue
                    x = store.column(tr.x) * tr.x_scale if tr.x else store.column("time")
                    curve.setData(x, store.column(tr.column) * tr.scale)
            plots.repaint_now()
        app.processEvents()
        return watch.wall

    naive_times = [naive() for _ in range(20)]
    engine, engine_rows = engine_phase(window, app, args.engine_seconds)
    print(f"softrig GUI frame benchmark: {len(store):,} samples per curve "
          f"(8 curves), {RATE:.0f} S/s arriving, {per_frame} samples per frame, "
          f"window 1600x1000 offscreen, load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} CPUs")
    print("  wall time per frame:")
    print(f"    baseline (empty repaint)  {stats(base)}")
    print(f"    live, following the run   {stats(live)}")
    print(f"    live, zoomed to 20 s      {stats(zoomed)}")
    print(f"    engine, 1 kS/s real time  {stats(engine)}  [{engine_rows:.0f} S/s arrived]")
    print(f"    naive full setData        {stats(naive_times)}")
    print("  CPU time of the GUI thread per frame (excludes time the OS gave to others):")
    print(f"    baseline (empty repaint)  {stats(cpu['base'])}")
    print(f"    live, following the run   {stats(cpu['live'])}")
    print(f"    live, zoomed to 20 s      {stats(cpu['zoomed'])}")
    print(f"  points handed to pyqtgraph per curve: {points['force']:,} (time plots), "
          f"{points['loop']:,} (force–strain loop)")
    p95 = max(np.percentile(live, 95), np.percentile(zoomed, 95),
              np.percentile(engine, 95)) * 1e3
    worst = max(max(live), max(zoomed), max(engine)) * 1e3
    worst_cpu = max(max(cpu["live"]), max(cpu["zoomed"])) * 1e3
    verdict = "PASS" if worst_cpu <= 33.0 and p95 <= 33.0 else "FAIL"
    print(f"  target: frame update <= 33 ms → {verdict}: p95 {p95:.1f} ms, worst wall "
          f"{worst:.1f} ms, worst CPU {worst_cpu:.1f} ms; live median "
          f"{np.median(live) / max(np.median(base), 1e-9):.1f}× the empty repaint")
    if args.screenshot:
        window.save_screenshot(args.screenshot)
        print(f"  screenshot {args.screenshot}")
    window.shutdown()
    return 0 if verdict == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())
