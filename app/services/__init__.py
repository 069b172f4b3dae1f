"""Headless lab services shared by the front ends (the CLI in :mod:`app.cli`, the GUI in
:mod:`app.gui`): commissioning and calibration procedures, sweeps and experiment design, the
live model and live fits, model sources, run folders and figures, reports. Nothing here imports
a front end or Qt (the import-linter contract ``services-headless`` checks it).
"""
