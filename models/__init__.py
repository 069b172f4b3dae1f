"""Mechanical models of soft granular packings (SI units: m, s, N).

SDVES (the paper's strain-dependent viscoelastic solid) and the classic Kelvin–Voigt, Maxwell
and standard linear solid models, each exact for piecewise-linear displacement on any time grid.
Importing this package is cheap: the compiled kernels load on first use.
"""
from .classic import kv_force, maxwell_force, sls_force
from .inverse import DisplacementStream, displacement_from_force
from .params import (
                     PRESET_INFO,
                     PRESETS,
                     PROTOCOL_PRESET,
                     PresetInfo,
                     SDVESParams,
                     params_from_spec,
                     preset,
)
from .sdves import SDVESStream, sdves_force

__all__ = ["SDVESParams", "PRESETS", "PRESET_INFO", "PresetInfo", "PROTOCOL_PRESET", "preset",
           "params_from_spec",
           "sdves_force", "SDVESStream", "displacement_from_force", "DisplacementStream",
           "kv_force", "maxwell_force", "sls_force"]
