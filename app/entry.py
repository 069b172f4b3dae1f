"""The ``softrig`` console command. Signals are handled from its first instant: SIGINT,
SIGTERM and SIGHUP before a run starts end the command at once with ``128 + signal number``
and no traceback (a run routes them to its safe state instead, :mod:`app.cli.interrupts`).
Only then is the CLI imported."""
from __future__ import annotations

import signal
import sys
from types import FrameType

#: the signals the command answers (as a run does)
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def exit_on_signal(signum: int, frame: FrameType | None) -> None:
    """Leave quietly with the shell's convention for a signal (130 for SIGINT, ...)."""
    raise SystemExit(128 + signum)


def install() -> dict[signal.Signals, object]:
    """Route :data:`SIGNALS` to :func:`exit_on_signal` (main thread only); returns the
    handlers they had."""
    return {sig: signal.signal(sig, exit_on_signal) for sig in SIGNALS}


install()


def main() -> int:
    from app.cli import main as cli_main

    return cli_main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
