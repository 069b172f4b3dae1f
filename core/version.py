"""softrig's version: the one place it is written (pyproject.toml reads it from here at build
time), so a run can record it without importlib.metadata, whose import costs about 0.07 s of
every run's start."""

VERSION = "0.1.0"
