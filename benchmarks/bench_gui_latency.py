"""Responsiveness of the GUI: event-loop latency, click-to-effect latency and frame rate of
the real main window (offscreen) on sim-3d, at idle, ×1, ×100 and as fast as possible, each
without and with a fit running, and while opening a long (300 000-row) run from the history.

Measured in the window's own event loop (``QEventLoop.exec``, nothing driven by hand):
  * event-loop latency — a precise 10 ms probe timer; latency = gap between ticks − 10 ms;
  * click-to-effect    — every 150 ms a mouse press + release is posted to a button of the
                         window; latency = posting → the button's ``clicked`` slot running;
  * frames/s           — ticks of the window's redraw timer per second (each draws when data
                         arrived);
  * GUI CPU            — CPU time of the GUI thread over wall time: a latency with a low
                         GUI CPU share is time the thread waited (for the CPU, on a loaded
                         machine), not work it did; "ms/frame" is that CPU time per frame
                         (at most 33 ms sustains 30 frames/s on a free core).
Baseline: the idle case measured in the same run; the table prints each case's p99 as a
ratio to it. Target (issue 13): p99 ≤ 100 ms for both latencies and ≥ 30 frames/s in every
case; issue 26 asks for p99 ≤ 100 ms and ≥ 25 frames/s with two CPU-bound processes beside
the GUI (``--hogs 2``: the benchmark starts them, each a busy loop, and ends them).

    python -m benchmarks.bench_gui_latency [--seconds 4] [--hogs 2]
"""
from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.timing import Stopwatch

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")   # before Qt is imported

from PyQt6 import QtCore, QtGui, QtWidgets  # noqa: E402

from app.gui import make_app  # noqa: E402

PROBE_MS = 10
CLICK_EVERY_MS = 150
LONG_ROWS = 300_000
TARGET_MS = 100.0
TARGET_FPS = 30.0            # on a free machine (issue 13)
TARGET_FPS_LOADED = 25.0     # with CPU-bound processes beside the GUI (issue 26)


class Probe(QtCore.QObject):
    """Event-loop, click and frame probes on one window."""

    def __init__(self, window):
        super().__init__(window)
        self.window = window
        self.button = QtWidgets.QPushButton("probe")
        window.statusBar().addPermanentWidget(self.button)
        self.button.clicked.connect(self._clicked)
        self.tick = QtCore.QTimer(self)
        self.tick.setTimerType(QtCore.Qt.TimerType.PreciseTimer)
        self.tick.setInterval(PROBE_MS)
        self.tick.timeout.connect(self._tick)
        self.clicker = QtCore.QTimer(self)
        self.clicker.setInterval(CLICK_EVERY_MS)
        self.clicker.timeout.connect(self._click)
        window.redraw_timer.timeout.connect(self._frame)
        self.reset()

    def reset(self) -> None:
        """Forget what was measured."""
        self.gaps: list[float] = []
        self.clicks: list[float] = []
        self.frames = 0
        self._last = None
        self._posted: float | None = None

    def _tick(self) -> None:
        now = time.perf_counter()
        if self._last is not None:
            self.gaps.append(max(0.0, now - self._last - PROBE_MS / 1000.0))
        self._last = now

    def _frame(self) -> None:
        self.frames += 1

    def _click(self) -> None:
        if self._posted is not None:
            return  # the previous click has not arrived yet
        centre = QtCore.QPointF(self.button.rect().center())
        glob = QtCore.QPointF(self.button.mapToGlobal(centre.toPoint()))
        for kind in (QtCore.QEvent.Type.MouseButtonPress, QtCore.QEvent.Type.MouseButtonRelease):
            ev = QtGui.QMouseEvent(kind, centre, glob, QtCore.Qt.MouseButton.LeftButton,
                                   QtCore.Qt.MouseButton.LeftButton
                                   if kind == QtCore.QEvent.Type.MouseButtonPress
                                   else QtCore.Qt.MouseButton.NoButton,
                                   QtCore.Qt.KeyboardModifier.NoModifier)
            QtWidgets.QApplication.postEvent(self.button, ev)
        self._posted = time.perf_counter()

    def _clicked(self) -> None:
        if self._posted is not None:
            self.clicks.append(time.perf_counter() - self._posted)
            self._posted = None

    def measure(self, seconds: float, during=None) -> dict:
        """Run the event loop for ``seconds`` (calling ``during()`` first) and summarise."""
        self.reset()
        loop = QtCore.QEventLoop()
        QtCore.QTimer.singleShot(int(seconds * 1000), loop.quit)
        self.tick.start()
        self.clicker.start()
        if during is not None:
            QtCore.QTimer.singleShot(0, during)
        with Stopwatch(cpu="thread") as watch:
            loop.exec()
        wall = watch.wall
        gui_cpu = watch.cpu / wall
        self.tick.stop()
        self.clicker.stop()
        gaps = np.asarray(self.gaps or [math.nan]) * 1e3
        clicks = np.asarray(self.clicks or [math.nan]) * 1e3
        return {"loop_p50": float(np.median(gaps)), "loop_p99": float(np.percentile(gaps, 99)),
                "loop_max": float(np.max(gaps)), "click_p50": float(np.median(clicks)),
                "click_p99": float(np.percentile(clicks, 99)),
                "click_max": float(np.max(clicks)), "clicks": len(self.clicks),
                "fps": self.frames / wall, "gui_cpu": gui_cpu,
                "cpu_per_frame": gui_cpu * wall / max(self.frames, 1) * 1e3}


def wait_for(app, condition, timeout: float = 60.0) -> None:
    """Process events until ``condition()`` (benchmark set-up only)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("benchmark set-up took too long")
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 20)


def write_long_run(folder: Path, rows: int) -> Path:
    """A strain-controlled run folder of ``rows`` samples (synthetic Protocol-1-like data)."""
    import protocols
    from protocols.engine import STRAIN_COLUMNS
    from rundata.recorder import Recorder

    proto = protocols.standard("p1")
    rec = Recorder(folder, STRAIN_COLUMNS,
                   {"protocol": {"name": "p1", "control": "strain", "height": proto.height,
                                 "params": proto.params, "duration": proto.duration,
                                 "source": proto.source()},
                    "rig": {"name": "sim-3d", "config": {}}})
    t = np.arange(rows) / 100.0
    strain = 0.03 * np.interp(t % 3000.0, [0, 1000, 2000, 3000], [0, 1, 1, 0])
    force = 0.16 * (strain / 0.03) ** 4
    rng = np.random.default_rng(0)
    values = {"time": t, "setpoint_strain": strain, "setpoint_position": 0.02 + strain * 0.088,
              "position": 0.02 + strain * 0.088, "strain": strain,
              "force": force + 1e-3 * rng.standard_normal(rows), "force_raw": force / 2,
              "model_force": force, "model_force_sd": np.full(rows, 1e-4),
              "segment": np.floor((t % 3000.0) / 1000.0)}
    # the live model's other columns (discrepancy, adequacy) are 0: no discrepancy, adequate
    block = np.column_stack([values.get(name, np.zeros(rows)) for name, _ in STRAIN_COLUMNS])
    for part in np.array_split(block, 30):
        rec.append(part)
    rec.finish("completed")
    return folder


def main() -> int:
    """Measure every case and print the table; exit code 1 when a target is missed."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="wall time per case")
    ap.add_argument("--hogs", type=int, default=0,
                    help="CPU-bound processes run beside the GUI during every case")
    args = ap.parse_args()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(max(0, args.hogs))]
    try:
        return _measure(args)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


def _measure(args: argparse.Namespace) -> int:
    """Every case of :func:`main` (see the module docstring); the exit code."""
    app = make_app([])
    from app.gui.main_window import MainWindow

    tmp = Path(tempfile.mkdtemp(prefix="softrig-bench-latency-"))
    window = MainWindow(rig="sim-3d", seed=0, runs_dir=tmp / "runs",
                        settings=QtCore.QSettings(str(tmp / "gui.ini"),
                                                  QtCore.QSettings.Format.IniFormat))
    window.resize(1366, 768)
    window.show()
    probe = Probe(window)
    wait_for(app, lambda: all(r.state.text().startswith("connected")
                              for r in window.rig_panel.rows.values()))
    pp = window.protocol_panel
    pp.choose_standard("p1")
    pp.set_param("hold", "10 h")                # long enough for every case
    wait_for(app, lambda: window.run_panel.start_button.isEnabled())
    long_run = write_long_run(tmp / "long-run", LONG_ROWS)

    fitting = {"on": False}
    fit_timer = QtCore.QTimer(window)
    fit_timer.setInterval(100)
    fit_timer.timeout.connect(lambda: fitting["on"] and window.fit_now(auto=True))
    fit_timer.start()

    rows: list[tuple[str, dict]] = []
    rows.append(("idle", probe.measure(args.seconds)))
    window.open_run(str(long_run))
    wait_for(app, lambda: window.history_panel.shown == str(long_run))
    rows.append(("idle, opening a 300 000-row run",
                 probe.measure(args.seconds, lambda: window.open_run(str(long_run)))))
    fitting["on"] = True
    rows.append(("idle, fit of the long run running", probe.measure(args.seconds)))
    fitting["on"] = False
    wait_for(app, lambda: not window.tasks.busy("fit"))
    for label, speed in (("×1", "real time"), ("×100", "×100"),
                         ("as fast as possible", "as fast as possible")):
        window.run_panel.select_speed("as fast as possible")  # set-up in no time
        window.run_panel.start_button.click()
        wait_for(app, lambda: window.run_state.name == "running" and len(window.store) > 500)
        window.run_panel.select_speed(speed)
        rows.append((f"run {label}", probe.measure(args.seconds)))
        fitting["on"] = True
        rows.append((f"run {label}, fit running", probe.measure(args.seconds)))
        fitting["on"] = False
        window.abort_run("benchmark case over")
        wait_for(app, lambda: window.controller is None)
        wait_for(app, lambda: not window.tasks.busy("fit"))
    base = rows[0][1]
    print(f"softrig GUI responsiveness: main window 1366x768 offscreen on sim-3d, "
          f"{args.seconds:g} s per case, {args.hogs} CPU-bound process(es) beside it, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"  {'case':38s} {'loop p50/p99/max ms':>22s} {'click p50/p99/max ms':>22s} "
          f"{'fps':>5s} {'GUI CPU':>8s} {'ms/frame':>8s}  {'p99 / idle p99':>14s}")
    ok = True
    fps_target = TARGET_FPS_LOADED if args.hogs else TARGET_FPS
    for label, r in rows:
        good = (r["loop_p99"] <= TARGET_MS and r["click_p99"] <= TARGET_MS
                and r["fps"] >= fps_target)
        ok &= good
        ratio = max(r["loop_p99"] / max(base["loop_p99"], 0.1),
                    r["click_p99"] / max(base["click_p99"], 0.1))
        print(f"  {label:38s} {r['loop_p50']:6.1f}/{r['loop_p99']:6.1f}/{r['loop_max']:6.1f}"
              f"   {r['click_p50']:6.1f}/{r['click_p99']:6.1f}/{r['click_max']:6.1f}"
              f"   {r['fps']:5.1f} {100 * r['gui_cpu']:7.0f}% {r['cpu_per_frame']:8.1f}"
              f"  {ratio:12.1f}×  "
              f"{'ok' if good else 'MISSED'}")
    print(f"  target: p99 <= {TARGET_MS:.0f} ms (loop and click), >= {fps_target:.0f} "
          f"frames/s → {'PASS' if ok else 'FAIL'}")
    window.shutdown()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
