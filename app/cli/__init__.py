"""The ``softrig`` command line: scripted and simulated runs, reports, device tools.

Every sub-command imports what it needs when it runs, so ``softrig --help`` is instant and a
simulated run never imports a vendor library.
"""
from __future__ import annotations

import argparse
import sys

from app.cli import basics, catalog, data, devices, lab, queue, run, watch
from app.cli.errors import EXIT_USAGE, describe_error
from app.cli.options import add_command

#: the modules whose ``register(sub, add)`` adds their sub-commands, in the order of ``--help``
COMMANDS = (run, queue, catalog, watch, basics, data, devices, lab)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="softrig", description=__doc__.splitlines()[0],
                                epilog="exit codes: 0 success, 1 failure at run time (device, "
                                       "aborted or failed run, disk, missing optional "
                                       "package), 2 bad input or usage, "
                                       "128+N a run ended by signal N (130 SIGINT, 143 SIGTERM, "
                                       "129 SIGHUP)")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = p.add_subparsers(dest="command", required=True)
    for module in COMMANDS:
        module.register(sub, add_command)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run one ``softrig`` command; returns its exit code (see the README). A signal before a
    run starts ends the command quietly (:mod:`app.entry`); the caller's handlers are back
    afterwards."""
    import signal
    import threading

    from app.entry import install

    previous = install() if threading.current_thread() is threading.main_thread() else {}
    try:
        return _main(argv)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]


def _nul_argument(argv: list[str]) -> str | None:
    """The first argument holding a NUL byte (no file name or value can), or None."""
    return next((a for a in argv if "\x00" in a), None)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    bad = _nul_argument(sys.argv[1:] if argv is None else argv)
    if bad is not None:
        print(f"softrig: error: {bad!r} holds a NUL byte (\\x00): no file name or value "
              f"can; type it again", file=sys.stderr)
        return EXIT_USAGE
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:    # a refused option (2, argparse's message printed) or --help
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    try:
        return int(args.func(args))
    except Exception as exc:  # noqa: BLE001 - the user sees a message, not a traceback
        if args.debug:
            import traceback

            traceback.print_exc()
        code, message = describe_error(exc, rig=getattr(args, "rig", None)
                                       or getattr(args, "config", None))
        print(f"softrig: error: {message}", file=sys.stderr)
        return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
