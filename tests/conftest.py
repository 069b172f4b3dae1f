"""Test-session set-up shared by every test module.

Each test process (the main one, or each pytest-xdist worker) gets its own configuration
folder: Qt's QSettings and anything else that follows XDG_CONFIG_HOME then never reads or
writes the user's own settings, and parallel workers never share one settings file.

Bytecode is cached even where the environment says not to (``PYTHONDONTWRITEBYTECODE``, set
on some CI images and this project's own machine): the suite starts many Python processes
(pytest-xdist workers, CLI runs, rig and worker processes), and without ``__pycache__`` each
of them compiles every module it imports again, and each worker rewrites the assertions of
every test module again — about 10 s per worker and 0.3 s per subprocess here.
"""
from __future__ import annotations

import os
import sys
import tempfile

sys.dont_write_bytecode = False                    # test modules' rewritten asserts
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)    # the subprocesses the tests start


def pytest_configure(config) -> None:
    """Point XDG_CONFIG_HOME at a fresh folder before any test imports Qt."""
    os.environ["XDG_CONFIG_HOME"] = tempfile.mkdtemp(prefix="softrig-test-config-")
