"""Test-session set-up shared by every test module.

Each test process (the main one, or each pytest-xdist worker) gets its own configuration
folder: Qt's QSettings and anything else that follows XDG_CONFIG_HOME then never reads or
writes the user's own settings, and parallel workers never share one settings file.
"""
from __future__ import annotations

import os
import tempfile


def pytest_configure(config) -> None:
    """Point XDG_CONFIG_HOME at a fresh folder before any test imports Qt."""
    os.environ["XDG_CONFIG_HOME"] = tempfile.mkdtemp(prefix="softrig-test-config-")
