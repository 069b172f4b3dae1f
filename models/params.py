"""SDVES parameters and the paper's Table II parameter sets (SI units)."""
from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class SDVESParams:
    """Parameters of the SDVES model, Eqs. (N1)–(N3) of the paper. SI units.

    Attributes:
        a: elastic exponent (> 0).
        k: elastic prefactor k_N in N/m^a (>= 0).
        c: viscous prefactor c_N in N·s/m (>= 0).
        tau: memory window τ in s (> 0).
        w: kernel weight exponent (any sign; the present weighs e^w times the window start).
        b: exponent of the strain-dependent prefactor (u/u_c)^b (>= 0).
        u_c: characteristic displacement in m (> 0).
    Raises:
        ValueError naming the field and its value if any is non-finite or out of range.
    """

    a: float
    k: float
    c: float
    tau: float
    w: float
    b: float
    u_c: float

    def __post_init__(self) -> None:
        rules = {"a": lambda v: v > 0, "k": lambda v: v >= 0, "c": lambda v: v >= 0,
                 "tau": lambda v: v > 0, "w": lambda v: True, "b": lambda v: v >= 0,
                 "u_c": lambda v: v > 0}
        text = {"a": "> 0", "k": ">= 0", "c": ">= 0", "tau": "> 0", "w": "finite",
                "b": ">= 0", "u_c": "> 0"}
        for name, ok in rules.items():
            value = getattr(self, name)
            if isinstance(value, (bool, __import__("numpy").bool_)) or \
                    not isinstance(value, numbers.Real):
                raise ValueError(f"SDVESParams.{name} must be a real number, got {value!r}")
            if not math.isfinite(value) or not ok(value):
                raise ValueError(f"SDVESParams.{name} must be {text[name]}, got {value!r}")
            object.__setattr__(self, name, float(value))

    def replace(self, **changes: float) -> "SDVESParams":
        """A copy with some fields changed (validated again)."""
        return SDVESParams(**{**asdict(self), **changes})

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def _table_row(a, k, c, tau, w, b, u_c_mm) -> SDVESParams:
    return SDVESParams(a=a, k=k, c=c, tau=tau, w=w, b=b, u_c=u_c_mm * 1e-3)


#: Table II (``tab:parameters``) of the paper, keyed "<protocol><figure panel>". The table
#: gives k_N in N/m^a with SI prefixes (M = 1e6, G = 1e9, k = 1e3) and u_c in mm; here SI.
#: Rows 1a and 1a-alt are the two Protocol 1 fits of Fig. 7a (solid and dotted line).
PRESETS: dict[str, SDVESParams] = {
    "1a": _table_row(4.0, 2.73e9, 410.0, 1500.0, 6.0, 2.0, 2.6),
    "1a-alt": _table_row(3.0, 5.5e6, 700.0, 1500.0, 6.0, 2.0, 2.6),
    "2b": _table_row(3.0, 5e6, 700.0, 1500.0, 6.0, 2.0, 3.8),
    "3c": _table_row(2.5, 0.39e6, 900.0, 1500.0, 6.0, 2.0, 5.3),
    "6d": _table_row(4.0, 2.73e9, 410.0, 1500.0, 6.0, 2.0, 2.6),
    "6ef": _table_row(4.0, 2.73e9, 410.0, 1500.0, 6.0, 2.0, 2.6),
    "3g": _table_row(4.0, 1.36e6, 400.0, 1500.0, 6.0, 2.0, 3.6),
    "4h": _table_row(2.5, 0.39e9, 900.0, 1500.0, 6.0, 2.0, 5.3),
    "5i": _table_row(2.5, 0.39e9, 900.0, 1500.0, 6.0, 2.0, 5.3),
    "2d-6a": _table_row(2.5, 1.65e9, 50e3, 50.0, 4.0, 2.5, 0.15),
    "2d-6d": _table_row(2.5, 18e6, 20e3, 50.0, 4.0, 2.5, 1.2),
}

#: The preset each standard protocol's simulated packing uses by default.
PROTOCOL_PRESET = {1: "1a", 2: "2b", 3: "3g", 4: "4h", 5: "5i", 6: "6ef", 7: "2d-6d",
                   8: "2d-6d"}


def preset(name: str) -> SDVESParams:
    """Table II parameter set by name (see :data:`PRESETS`); KeyError lists the names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown SDVES preset {name!r}; known: {', '.join(PRESETS)}") from None


def params_from_spec(spec) -> SDVESParams:
    """SDVESParams from a configuration value: an SDVESParams, a Table II preset name, or a
    dict of fields (SI). Raises KeyError for an unknown preset, ValueError for bad fields."""
    if isinstance(spec, SDVESParams):
        return spec
    if isinstance(spec, str):
        return preset(spec)
    return SDVESParams(**spec)
