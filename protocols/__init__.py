"""What to do: protocols as data (segments → plan of steps → setpoint), Protocols 1–8 of the
paper, protocol files (TOML with units) and protocol scripts (``protocol()``).

SI units everywhere: strain dimensionless, s, Pa, m, 1/s, Pa/s, Hz. ``protocols`` knows no
device back-end; the runner executes a :class:`Protocol`'s ``steps`` on a rig.

    >>> from protocols import standard
    >>> p = standard(1)
    >>> p.duration, p.peak * p.height          # 3000 s, 2.645 mm compression depth
    (3000.0, 0.0026445)
"""
from .files import dump_toml, load_protocol, load_toml, loads_toml, protocol_from_source, save_toml
from .plan import (
                   CONTROLS,
                   STEP_KINDS,
                   ContactSearch,
                   Cycle,
                   DeviceRanges,
                   Hold,
                   PressureStep,
                   Protocol,
                   ProtocolError,
                   Ramp,
                   Repeat,
                   RigCapabilities,
                   Segment,
                   Sine,
                   Step,
                   cycle,
                   hold,
                   pressure_hold,
                   pressure_step,
                   protocol_from_dict,
                   ramp,
                   repeat,
                   rig_capabilities,
                   segment_from_dict,
                   sine,
                   strain_protocol,
                   stress_protocol,
)
from .quantities import as_si, parse_count, parse_override, parse_quantity
from .script import load_script
from .standard import (
                   DEFAULT_P6_RATES,
                   STANDARD_NAMES,
                   Param,
                   list_standard,
                   standard,
                   standard_parameters,
)

__all__ = [
    "Protocol", "Step", "Segment", "Ramp", "Hold", "Cycle", "PressureStep", "Sine", "Repeat",
    "RigCapabilities", "rig_capabilities", "DeviceRanges", "ContactSearch", "ProtocolError",
    "CONTROLS", "STEP_KINDS",
    "ramp", "hold", "cycle", "pressure_step", "pressure_hold", "sine", "repeat",
    "strain_protocol", "stress_protocol", "protocol_from_dict", "segment_from_dict",
    "standard", "list_standard", "standard_parameters", "STANDARD_NAMES", "DEFAULT_P6_RATES",
    "Param", "parse_quantity", "parse_count", "as_si", "parse_override",
    "load_protocol", "protocol_from_source", "load_toml", "loads_toml", "dump_toml", "save_toml",
    "load_script",
]
