"""How the GUI starts its child processes (rig process, worker processes) and how the
computation processes yield the CPU to it. No Qt here (the children import this module).
"""
from __future__ import annotations

import multiprocessing
import multiprocessing.context
import os

__all__ = ["PRELOAD", "BACKGROUND_NICE", "process_context", "start_fork_server",
           "lower_priority"]


#: modules the worker processes' fork server imports once (each worker then starts with them)
PRELOAD = ["numpy", "models", "rundata.recorder", "protocols.engine", "rigs",
           "app.gui.rig_process"]


#: niceness added to computation processes (fits, run folders, figures): the OS gives the
#: CPU to the GUI and the rig process first. Mild, so that on a machine shared with other
#: work a fit is slowed, not starved. The rig process keeps the normal priority (a paced
#: virtual run must keep its speed; a hardware rig its deadlines).
BACKGROUND_NICE = 5


def lower_priority() -> None:
    """Make this (child) process yield the CPU to the GUI (:data:`BACKGROUND_NICE`); a
    platform without ``os.nice`` keeps the priority."""
    if hasattr(os, "nice"):
        try:
            os.nice(BACKGROUND_NICE)
        except OSError:
            pass  # not allowed here: the priority stays


def process_context() -> multiprocessing.context.ForkServerContext:
    """The multiprocessing context of every GUI child process (rig process, worker
    processes): a fork server (a fresh interpreter: nothing of Qt or of the GUI process's
    threads is inherited) with :data:`PRELOAD` imported."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    return ctx


def start_fork_server() -> None:
    """Start the fork server of :func:`process_context` now, from the calling thread (the
    GUI thread, before the window is built). Every child process is then forked by the
    server, so the GUI process itself never forks again — in particular not from a task
    thread while Qt builds widgets on the GUI thread (the test suite once died of SIGABRT
    in a widget's constructor while a task thread was starting the server)."""
    from multiprocessing import forkserver

    process_context()            # the server's preload
    forkserver.ensure_running()
