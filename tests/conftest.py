"""Test-session set-up shared by every test module.

Each test process (the main one, or each pytest-xdist worker) gets its own configuration
folder: Qt's QSettings and anything else that follows XDG_CONFIG_HOME then never reads or
writes the user's own settings, and parallel workers never share one settings file.

Bytecode is cached even where the environment says not to (``PYTHONDONTWRITEBYTECODE``, set
on some CI images and this project's own machine): the suite starts many Python processes
(pytest-xdist workers, CLI runs, rig and worker processes), and without ``__pycache__`` each
of them compiles every module it imports again, and each worker rewrites the assertions of
every test module again — about 10 s per worker and 0.3 s per subprocess here.

``-n auto`` starts one pytest-xdist worker more than there are CPUs: a good part of the
suite waits rather than computes (emulators and Fluigent's SDK in real time, GUI tests
waiting on their rig and worker processes), and on this 2-CPU machine 3 workers finish the
default suite in about 120 s where 2 take about 150 s.
"""
from __future__ import annotations

import os
import sys
import tempfile

import pytest

sys.dont_write_bytecode = False                    # test modules' rewritten asserts
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)    # the subprocesses the tests start


def pytest_configure(config) -> None:
    """Point XDG_CONFIG_HOME at a fresh folder before any test imports Qt, and the data
    folder (SOFTRIG_DATA, where commands write without --out) at another: no test writes
    into the user's own data folder or the current one."""
    os.environ["XDG_CONFIG_HOME"] = tempfile.mkdtemp(prefix="softrig-test-config-")
    os.environ["SOFTRIG_DATA"] = tempfile.mkdtemp(prefix="softrig-test-data-")


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config) -> int:
    """Workers for ``-n auto``: the CPUs this process may use, plus one (see above)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return (cpus or 1) + 1


#: test modules whose tests spend most of their time waiting on processes of their own (an
#: X server, the GUI driven by xdotool): run first, so their chain of ~100 s overlaps the
#: rest of the suite rather than trailing it (at the end of the collection they finished
#: 20–25 s after everything else)
FIRST_MODULES = ("test_gui_x11.py",)


def pytest_collection_modifyitems(config, items) -> None:
    """Move the tests of :data:`FIRST_MODULES` to the front, each module kept whole and in
    its own order (module fixtures are set up once); the same order on every worker."""
    first = [item for item in items if item.path.name in FIRST_MODULES]
    if first:
        rest = [item for item in items if item.path.name not in FIRST_MODULES]
        items[:] = first + rest
