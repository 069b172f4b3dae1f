"""What SIGINT, SIGTERM and SIGHUP do to a run started from the command line.

- The first signal (Ctrl-C, ``kill``, systemd stopping the service, the terminal closing)
  aborts the run: the runner goes to its safe state and writes the status ``aborted`` with the
  reason "interrupted (SIGxxx)".
- A second signal while that safe state runs makes the stop immediate (the stage stops where
  it is, the pressure is vented without waiting); the final status is still written.
- No traceback in either case. The process then exits with ``128 + signal number`` (the shell's
  convention: 130 for SIGINT, 143 for SIGTERM, 129 for SIGHUP), see :data:`EXIT_CODES`.

``kill -9`` cannot be caught: the run folder then keeps the status ``running`` and its data up
to the last block (readable, see :mod:`rundata.recorder`).
"""
from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType, TracebackType

#: the signals a run handles
SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

#: process exit code after a run ended by each signal (128 + its number)
EXIT_CODES: dict[str, int] = {sig.name: 128 + int(sig) for sig in SIGNALS}


class RunInterrupts:
    """Context manager routing :data:`SIGNALS` to a run while it is active (main thread only).

    Args:
        abort: called once, with the reason "interrupted (SIGxxx)", on the first signal.
        stop_now: called on every later signal (make the stop immediate).
    Attributes:
        first: name of the first signal received (``"SIGTERM"``), or "" if none.
        count: how many signals were received.
    """

    def __init__(self, abort: Callable[[str], None], stop_now: Callable[[], None]) -> None:
        self._abort = abort
        self._stop_now = stop_now
        self.first = ""
        self.count = 0
        self._previous: dict[signal.Signals, object] = {}

    @property
    def exit_code(self) -> int | None:
        """``128 + signal number`` of the first signal, None when no signal came."""
        return EXIT_CODES[self.first] if self.first else None

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.count += 1
        if self.count == 1:
            self.first = signal.Signals(signum).name
            self._abort(f"interrupted ({self.first})")
        else:
            self._stop_now()

    def __enter__(self) -> RunInterrupts:
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)  # type: ignore[arg-type]
        self._previous.clear()
