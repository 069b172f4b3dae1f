"""Rig composition, above ``drivers`` and ``sim_hardware``: which back-ends exist
(:mod:`rigs.registry`), the schema of rig files (:mod:`rigs.schema`), the built-in rigs,
building a rig and its simulated twin (:mod:`rigs.compose`)."""
from __future__ import annotations

from drivers.limits import SafetyLimits
from drivers.rig import Rig, RigConfigError

from .compose import (
                      BUILTIN_RIGS,
                      RigDescription,
                      build_rig,
                      builtin_rig_path,
                      describe_rig,
                      load_rig_config,
                      read_rig_file,
                      twin_config,
                      twin_factory,
)

__all__ = ["BUILTIN_RIGS", "Rig", "RigConfigError", "RigDescription", "SafetyLimits",
           "build_rig", "builtin_rig_path", "describe_rig", "load_rig_config", "read_rig_file",
           "twin_config", "twin_factory"]
