"""``softrig protocols``, ``model demo`` and ``gui``: looking around, and the window."""
from __future__ import annotations

import argparse
import sys
from typing import Any, Callable

from app.cli.errors import EXIT_FAILURE
from app.cli.options import whole_number


def cmd_model_demo(args: argparse.Namespace) -> int:
    import numpy as np

    import models
    from core.geometry import displacement_from_strain_3d

    params = models.preset(args.preset)
    height, rate, strain, hold = 0.08815, 3e-5, 0.03, 1000.0
    ramp = strain / rate
    t = np.linspace(0.0, 2 * ramp + hold, 30001)
    eps = np.interp(t, [0, ramp, ramp + hold, 2 * ramp + hold], [0, strain, strain, 0])
    force = models.sdves_force(t, displacement_from_strain_3d(eps, height), params,
                               u_before=0.0)
    print(f"SDVES on Protocol 1 (height 88.15 mm, 3e-5 /s to 3 %, hold 1000 s), "
          f"Table II set {args.preset}:")
    print(f"  peak force   {force.max():.6g} N at t = {t[np.argmax(force)]:.1f} s")
    print(f"  final force  {force[-1]:.6g} N")
    print(f"  min force    {force.min():.6g} N at t = {t[np.argmin(force)]:.1f} s"
          + ("  (tensile: the model itself predicts it)" if force.min() < 0 else ""))
    return 0


# ------------------------------------------------------------------ protocols
def cmd_protocols(args: argparse.Namespace) -> int:
    import protocols

    if args.action == "show":
        proto = protocols.load_protocol(args.name)
        print(proto.describe())
        return 0
    for item in protocols.list_standard():
        print(f"{item['name']:4s} {item['title']}")
        params = ", ".join(f"{k}={v!r}" for k, v in item["params"].items())
        print(f"     {params}")
    return 0


def cmd_gui(args: argparse.Namespace) -> int:
    """Open the experiment window (PyQt6 + pyqtgraph, imported only here)."""
    try:
        import pyqtgraph  # noqa: F401
        from PyQt6 import QtWidgets  # noqa: F401
    except ImportError as exc:
        print(f"softrig: error: the GUI needs PyQt6 and pyqtgraph (pip install "
              f"'softrig[gui]'): {exc}", file=sys.stderr)
        return EXIT_FAILURE    # a missing optional package: 1, as every command (README)
    from app.gui.qt_check import qt_start_problem

    problem = qt_start_problem()
    if problem:
        print(f"softrig: error: {problem}", file=sys.stderr)
        return EXIT_FAILURE
    import signal

    from app.gui import run_app

    signal.signal(signal.SIGINT, signal.default_int_handler)   # the window handles Ctrl-C

    return run_app(args.rig, seed=args.seed, runs_dir=args.runs_dir)


def register(sub: Any, add: Callable[..., argparse.ArgumentParser]) -> None:
    """Add ``protocols``, ``model demo`` and ``gui``."""
    prot = add(sub, "protocols", help="list protocols, or show one")
    prot.add_argument("action", nargs="?", choices=["list", "show"], default="list")
    prot.add_argument("name", nargs="?", default="p1")
    prot.set_defaults(func=cmd_protocols)

    model = add(sub, "model", help="model tools")
    model_sub = model.add_subparsers(dest="model_command", required=True)
    demo = add(model_sub, "demo", help="SDVES on Protocol 1 with a Table II set")
    demo.add_argument("--preset", default="1a")
    demo.set_defaults(func=cmd_model_demo)
    gui = add(sub, "gui", help="the experiment window: rig, protocol, live plots, fit")
    gui.add_argument("--rig", default=None, help="sim-3d, sim-2d, sim-3d-serial or a .toml "
                     "(default: the last session's rig, else sim-3d)")
    gui.add_argument("--seed", type=whole_number(), default=0, help="seed of simulated rigs")
    gui.add_argument("--runs-dir", default=None, help="where run folders are created "
                     "(default: the last session's, else DATA/runs, DATA the data folder, "
                     "README)")
    gui.set_defaults(func=cmd_gui)
