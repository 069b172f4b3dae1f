"""A queue running in the GUI: the services' :func:`~app.services.queue.run_queue` (the
order, the state file saved before and after every entry, the rule that a run not completed
stops the queue) on a thread of its own, under the queue's lock
(:func:`~app.services.queue.queue_lock`: a ``softrig queue`` of the same file meanwhile is
refused, and the other way round). Each entry is handed to the GUI thread
(:attr:`QueueRun.entryRequested`), which starts it through the window's own run path and
answers with :meth:`QueueRun.finish` when it ended; the thread only waits meanwhile, so the
state is touched by one thread at a time.
"""
from __future__ import annotations

import threading

from PyQt6 import QtCore

from ..services.queue import (
    ItemOutcome,
    Queue,
    QueueError,
    QueueItem,
    QueueState,
    queue_lock,
    run_queue,
)

__all__ = ["QueueRun"]


class QueueRun(QtCore.QObject):
    """One run of a queue's pending entries.

    Signals:
        entryRequested(item): start this :class:`~app.services.queue.QueueItem` (GUI
            thread), then call :meth:`finish` with its outcome.
        ended(done, error): the queue stopped or completed: ``done`` the (item, outcome)
            pairs in order (``state.stopped`` says why it stopped), ``error`` the lock's
            QueueError text when it could not start ("" otherwise).
    """

    entryRequested = QtCore.pyqtSignal(object)
    ended = QtCore.pyqtSignal(object, str)

    def __init__(self, queue: Queue, state: QueueState,
                 parent: QtCore.QObject | None = None) -> None:
        # PyQt6's stub types QObject.__init__'s parent as Self (this class), not QObject
        super().__init__(parent)  # type: ignore[arg-type]
        self.queue, self.state = queue, state
        #: the entry going on (None between entries)
        self.current: QueueItem | None = None
        self._stop = threading.Event()
        self._answered = threading.Event()
        self._outcome: ItemOutcome | None = None
        self._cancelled: ItemOutcome | None = None
        self._thread = threading.Thread(target=self._work, name="softrig-queue", daemon=True)

    def start(self) -> None:
        """Start the queue's thread (returns at once)."""
        self._thread.start()

    def finish(self, outcome: ItemOutcome) -> None:
        """The entry handed out last ended with ``outcome`` (GUI thread)."""
        self._outcome = outcome
        self.current = None
        self._answered.set()

    def request_stop(self) -> None:
        """No entry starts after this one (the caller aborts the one going on)."""
        self._stop.set()

    def cancel(self, outcome: ItemOutcome) -> None:
        """The GUI goes away: the entry going on, and any the thread is about to hand out,
        end with ``outcome`` (interrupted: the queue stops, its state saved)."""
        self._cancelled = outcome
        self._stop.set()
        if self.current is not None:
            self.finish(outcome)

    @property
    def stop_requested(self) -> bool:
        """True once :meth:`request_stop` was called."""
        return self._stop.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the queue's thread to end (tests, shutdown); True if it did."""
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def _do(self, item: QueueItem) -> ItemOutcome:
        """run_queue's ``do``: hand ``item`` to the GUI thread and wait for its outcome."""
        self._answered.clear()
        self._outcome = None
        self.current = item
        if self._cancelled is not None:         # the GUI is gone: nobody would answer
            return self._cancelled
        self.entryRequested.emit(item)
        self._answered.wait()
        assert self._outcome is not None        # finish() sets it before answering
        return self._outcome

    def _work(self) -> None:
        try:
            with queue_lock(self.state.path):
                self.state.save()
                done = run_queue(self.queue, self.state, self._do,
                                 stop_requested=self._stop.is_set)
        except QueueError as exc:
            self.ended.emit([], str(exc))
            return
        self.ended.emit(done, "")
