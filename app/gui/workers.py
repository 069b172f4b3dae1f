"""Computations off the GUI thread (:class:`BackgroundTasks`). Devices and runs live in the
rig process (:mod:`app.gui.rig_host`); every child process comes from
:func:`app.gui.processes.process_context`.

:class:`BackgroundTasks` runs computations and reports through the ``done`` signal, tagged so
a stale result can be recognised and dropped. Long pure computations (reading a run folder,
model overlays of a recorded run, figures, CSV) go to worker *processes*
(``submit(..., process=True)``): they then never compete with the GUI thread for the
interpreter. A fit runs in a process of its own (``cancellable=True``) that
:meth:`BackgroundTasks.cancel` ends at once (a new run, another rig, another run shown).
Short jobs and those needing live objects (the preview, dry runs on the rig's twin) use a
small thread pool.
"""
from __future__ import annotations

import concurrent.futures
import itertools
import multiprocessing
import threading
from multiprocessing.connection import Connection
from typing import Any, Callable

from PyQt6 import QtCore

from .processes import lower_priority, process_context

__all__ = ["BackgroundTasks", "TaskCancelled"]


class TaskCancelled(Exception):
    """A job ended by :meth:`BackgroundTasks.cancel` (its result is not wanted)."""


class BackgroundTasks(QtCore.QObject):
    """Computations off the GUI thread, reported through ``done(kind, tag, result, error)``.

    ``submit(kind, fn, *args)`` returns a tag; a newer submission of the same ``kind`` makes
    older ones stale: a stale job that has not started yet is skipped, and :meth:`is_current`
    tells the receiver whether a result is still wanted. ``error`` is the exception or None.
    """

    done = QtCore.pyqtSignal(str, int, object, object)

    def __init__(self, workers: int = 2, processes: int = 2,
                 parent: QtCore.QObject | None = None) -> None:
        # PyQt6's stub types QObject.__init__'s parent as Self (this class), not QObject
        super().__init__(parent)  # type: ignore[arg-type]
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers,
                                                           thread_name_prefix="softrig-task")
        self._processes = processes
        self._process_pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._tags = itertools.count(1)
        self._latest: dict[str, int] = {}
        self._lock = threading.Lock()
        self._running: dict[int, str] = {}
        #: tag → (kind, process) of the cancellable jobs' own processes while they run
        self._own: dict[int, tuple[str, multiprocessing.process.BaseProcess]] = {}
        #: tag → kind of the cancellable jobs whose process is being started
        self._starting: dict[int, str] = {}
        self._closed = False

    def submit(self, kind: str, fn: Callable[..., Any], *args: Any, process: bool = False,
               cancellable: bool = False, **kwargs: Any) -> int:
        """Queue ``fn(*args, **kwargs)``; returns its tag (0 after :meth:`shutdown`: the job
        is dropped). With ``process`` it runs in a worker process (``fn`` a module-level
        function, arguments and result picklable); a thread of this process only waits for
        it. With ``cancellable`` it runs in a process of its own, which :meth:`cancel`
        ends."""
        tag = next(self._tags)
        with self._lock:
            if self._closed:
                return 0
            self._latest[kind] = tag
        if cancellable:
            self._pool.submit(self._call, kind, tag, self._own_process,
                              (kind, tag, fn, args, kwargs), {})
        elif process:
            pool = self._worker_processes()
            self._pool.submit(self._call, kind, tag, _in_process, (pool, fn, args, kwargs), {})
        else:
            self._pool.submit(self._call, kind, tag, fn, args, kwargs)
        return tag

    def _worker_processes(self) -> concurrent.futures.ProcessPoolExecutor:
        """The worker processes, started on first use (:func:`process_context`)."""
        if self._process_pool is None:
            self._process_pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=self._processes, mp_context=process_context(),
                initializer=lower_priority)
        return self._process_pool

    def _own_process(self, kind: str, tag: int, fn: Callable[..., Any], args: tuple[Any, ...],
                     kwargs: dict[str, Any]) -> Any:
        """Run ``fn`` in a process of its own and wait for its result (task thread); raises
        TaskCancelled when :meth:`cancel` ended it."""
        ctx = process_context()
        receive, send = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_send_result, args=(send, fn, args, kwargs), daemon=True,
                           name=f"softrig-{kind}")
        with self._lock:
            if self._latest.get(kind) != tag or self._closed:
                raise TaskCancelled(f"{kind} cancelled before it started")
            self._starting[tag] = kind
        # started outside the lock: a fork-server start takes tens of ms, and the GUI
        # thread takes the lock for busy() and cancel()
        try:
            proc.start()
        finally:
            with self._lock:
                self._starting.pop(tag, None)
        with self._lock:
            self._own[tag] = (kind, proc)
            stale = self._latest.get(kind) != tag or self._closed
        if stale:                     # cancelled while starting: cancel() did not see it
            proc.terminate()
        send.close()
        try:
            ok, value = receive.recv()
        except (EOFError, OSError):
            proc.join()
            if not self.is_current(kind, tag) or self._closed:
                raise TaskCancelled(f"{kind} cancelled") from None
            raise RuntimeError(f"the {kind} process ended without a result "
                               f"(exit code {proc.exitcode})") from None
        finally:
            with self._lock:
                self._own.pop(tag, None)
            receive.close()
        proc.join()
        if not ok:
            raise value
        return value

    def cancel(self, kind: str) -> bool:
        """Make every job of ``kind`` stale and end those running in their own process at
        once (one whose process is still starting ends itself once started); True when one
        was running or starting."""
        with self._lock:
            self._latest[kind] = next(self._tags)
            procs = [p for k, p in self._own.values() if k == kind]
            starting = kind in self._starting.values()
        for proc in procs:
            proc.terminate()
        return bool(procs) or starting

    def warm_up(self) -> None:
        """Start the worker processes now (in the background), so the first fit or run
        folder does not wait for them."""
        self._pool.submit(lambda: self._worker_processes().submit(int).result())

    def is_current(self, kind: str, tag: int) -> bool:
        """True if ``tag`` is the newest submission of ``kind``."""
        with self._lock:
            return self._latest.get(kind) == tag

    def busy(self, kind: str | None = None) -> bool:
        """True while a job (of ``kind``) is running."""
        with self._lock:
            return any(kind is None or k == kind for k in self._running.values())

    def _call(self, kind: str, tag: int, fn: Callable[..., Any], args: tuple[Any, ...],
              kwargs: dict[str, Any]) -> None:
        """Run ``fn(*args, **kwargs)`` on a task thread unless stale, and report it through
        ``done``."""
        if not self.is_current(kind, tag):
            return
        with self._lock:
            self._running[tag] = kind
        result: Any = None
        error: Exception | None = None
        try:
            result = fn(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - handed to the GUI
            error = exc
        finally:
            with self._lock:
                self._running.pop(tag, None)
        try:
            self.done.emit(kind, tag, result, error)
        except RuntimeError:  # the window was closed while the job ran: nobody to tell
            pass

    def shutdown(self, wait: bool = False) -> None:
        """Stop accepting jobs; running ones finish in the background unless ``wait``."""
        with self._lock:
            self._closed = True
            procs = [p for _, p in self._own.values()]
        for proc in procs:
            proc.terminate()
        self._pool.shutdown(wait=wait, cancel_futures=True)
        if self._process_pool is not None:
            self._process_pool.shutdown(wait=wait, cancel_futures=True)


def _in_process(pool: concurrent.futures.ProcessPoolExecutor, fn: Callable[..., Any],
                args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
    """Run ``fn`` in a worker process and wait for its result (on a task thread)."""
    return pool.submit(fn, *args, **kwargs).result()


def _send_result(conn: Connection, fn: Callable[..., Any], args: tuple[Any, ...],
                 kwargs: dict[str, Any]) -> None:
    """Body of a cancellable job's process: ``(True, result)`` or ``(False, exception)``."""
    lower_priority()
    try:
        out = (True, fn(*args, **kwargs))
    except Exception as exc:  # noqa: BLE001 - handed to the GUI
        out = (False, exc)
    conn.send(out)
    conn.close()
