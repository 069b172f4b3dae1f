"""A queue running in the GUI: the services' :func:`~app.services.queue.run_queue` (the
order, the state file saved before and after every entry, the rule that a run not completed
stops the queue) on a thread of its own, under the queue's lock
(:func:`~app.services.queue.queue_lock`: a ``softrig queue`` of the same file meanwhile is
refused, and the other way round). Each entry is handed to the GUI thread
(:attr:`QueueRun.entryRequested`), which starts it through the window's own run path and
answers with :meth:`QueueRun.finish` when it ended; the thread only waits meanwhile, so the
state is touched by one thread at a time. :func:`queue_state`, :func:`entry_spec` and
:func:`entry_outcome` are what the window needs around it: the state to continue, a run's
:class:`~app.gui.rig_process.RunSpec`, and how a run's result counts for the queue.
"""
from __future__ import annotations

import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

from PyQt6 import QtCore

from ..services.queue import (
    ItemOutcome,
    Queue,
    QueueError,
    QueueItem,
    QueueState,
    queue_lock,
    run_queue,
    state_path,
)
from .rig_host import RigProcessDied, RunSpec

if TYPE_CHECKING:
    from protocols import Protocol
    from protocols.engine import RunResult
    from rigs import RigDescription

    from ..services.live_fit import LiveFitSettings

__all__ = ["QueueRun", "queue_state", "entry_spec", "entry_outcome", "rig_record"]


def rig_record(rig: RigDescription) -> str:
    """The rig as ``softrig queue`` records it in the state: a built-in rig's name, else
    its file's absolute path."""
    from rigs import BUILTIN_RIGS, builtin_rig_path

    source = Path(rig.source).absolute()
    builtin = rig.name in BUILTIN_RIGS and source == builtin_rig_path(rig.name).absolute()
    return rig.name if builtin else str(source)


def queue_state(queue: Queue, rig: RigDescription) -> QueueState:
    """The state to run ``queue`` with on ``rig``: the saved one (by the GUI or ``softrig
    queue``) applied to the queue as it is now, else a fresh one. QueueError when the saved
    state is of another rig, damaged, or records a completed entry that changed since."""
    spath, record = state_path(queue.path), rig_record(rig)
    if not spath.exists():
        return QueueState.new(queue, record)
    saved = QueueState.load(spath)
    if saved.rig != record:
        raise QueueError(f"{spath}: the queue was started on rig {saved.rig!r}, not "
                         f"{record!r}: choose that rig to continue it (or remove the state "
                         f"file to start afresh)")
    return saved.merged(queue)


def entry_spec(item: QueueItem, queue: Queue, protocol: Protocol, out: Path, *, seed: int,
               runs_dir: str, live_fit_hold: bool | None) -> RunSpec:
    """The run of queue entry ``item`` (its ``protocol`` built, its folder ``out``) as the
    window starts it: the entry's model, live fit (when fitting is available:
    ``live_fit_hold`` the model panel's "hold τ_w", None without fitting), contact search,
    record rate, sample/operator/notes and the queue it belongs to in the metadata (as
    ``softrig queue`` records them)."""
    metadata: dict[str, Any] = {
        "protocol_source": protocol.source(), "started_from": "softrig gui queue",
        "model_choice": item.option("model") or "rig default",
        "queue": {"file": str(queue.path.absolute()), "entry": item.index,
                  "entries": len(queue.items)}}
    metadata.update({k: item.option(k) for k in ("sample", "operator", "notes")
                     if item.option(k)})
    every = item.option("live_fit")
    live_fit: LiveFitSettings | None = None
    if every is not None and live_fit_hold is not None:
        live_fit = {"every": float(every), "hold_tau_w": live_fit_hold}
    return RunSpec(protocol=protocol, out_dir=out, seed=seed,
                   progress_interval=max(protocol.duration / 1000.0, 0.05),
                   metadata=metadata, model_source=item.option("model"), runs_dir=runs_dir,
                   live_fit=live_fit, find_contact=bool(item.option("find_contact", False)),
                   record_rate=item.option("record_rate"))


def entry_outcome(result: RunResult | BaseException, folder: str | None, stopped: bool
                  ) -> ItemOutcome:
    """How a queue run's ``result`` counts for the queue (``folder`` its run folder,
    ``stopped``: the queue was asked to stop): the run's status; an exception before the run
    folder was written is "refused" (nothing moved), after it "failed"; a lost rig process
    "failed" and interrupting."""
    if isinstance(result, RigProcessDied):
        return ItemOutcome("failed", str(result).splitlines()[0], folder, interrupted=True)
    if isinstance(result, BaseException):
        made = folder is not None and (Path(folder) / "metadata.json").exists()
        return ItemOutcome("failed" if made else "refused",
                           f"{type(result).__name__}: {result}".splitlines()[0],
                           folder if made else None, interrupted=stopped)
    return ItemOutcome(result.status.value, result.reason,
                       str(result.folder) if result.folder else folder, interrupted=stopped)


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
