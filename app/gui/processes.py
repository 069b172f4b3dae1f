"""How the GUI starts its child processes (rig process, worker processes) and how they yield
the CPU to it. No Qt here (the children import this module).
"""
from __future__ import annotations

import multiprocessing
import multiprocessing.context
import os

__all__ = ["PRELOAD", "BACKGROUND_NICE", "process_context", "lower_priority"]


#: modules the worker processes' fork server imports once (each worker then starts with them)
PRELOAD = ["numpy", "models", "protocols.recorder", "protocols.runner", "rigs",
           "app.gui.rig_process"]


#: niceness added to computation processes and to the rig process of a virtual-clock rig:
#: on a busy machine the OS gives the CPU to the GUI first (virtual time cannot miss a
#: deadline; a hardware rig's process keeps the normal priority)
BACKGROUND_NICE = 10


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
