"""SDVES parameters and the paper's Table II parameter sets (SI units)."""
from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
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


def _table_row(a: float, k: float, c: float, tau: float, w: float, b: float,
               u_c_mm: float) -> SDVESParams:
    """A Table II row: the printed values, u_c in mm, as SI SDVESParams."""
    return SDVESParams(a=a, k=k, c=c, tau=tau, w=w, b=b, u_c=u_c_mm * 1e-3)


#: Table II (``tab:parameters``) of the paper, keyed "<protocol><figure panel>". The table
#: gives k_N in N/m^a with SI prefixes (M = 1e6, G = 1e9, k = 1e3) and u_c in mm; here SI.
#: Rows 1a and 1a-alt are the two Protocol 1 fits of Fig. 7a (solid and dotted line). Rows 3g,
#: 4h and 5i are as printed and suspect (see :data:`PRESET_INFO`); "<row>-likely" holds the
#: likely intended value. Provenance of every row: :data:`PRESET_INFO`.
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
    "3g-likely": _table_row(4.0, 1.36e9, 400.0, 1500.0, 6.0, 2.0, 3.6),
    "4h-likely": _table_row(2.5, 0.39e6, 900.0, 1500.0, 6.0, 2.0, 5.3),
    "5i-likely": _table_row(2.5, 0.39e6, 900.0, 1500.0, 6.0, 2.0, 5.3),
    "2d-6a": _table_row(2.5, 1.65e9, 50e3, 50.0, 4.0, 2.5, 0.15),
    "2d-6d": _table_row(2.5, 18e6, 20e3, 50.0, 4.0, 2.5, 1.2),
}


@dataclass(frozen=True)
class PresetInfo:
    """Where a preset comes from.

    Attributes:
        figure: the paper's figure the row was fitted to ("7a" …; 3D rows are Fig. 7, the
            2D rows Fig. 6); protocol: the paper's protocol number (None: the 2D packing's
            sine/step tests, "x" in the table); rate: the row's strain rate in 1/s (None:
            variable).
        suspect: the printed value is almost certainly a typo; reason says why and
            likely names the preset with the likely intended value.
        derived_from: for a "-likely" preset, the printed row it corrects; note: what
            was changed.
    """

    figure: str
    protocol: int | None
    rate: float | None
    suspect: bool = False
    reason: str = ""
    likely: str | None = None
    derived_from: str | None = None
    note: str = ""

    def describe(self) -> str:
        """One line: provenance and, if any, the warning."""
        where = (f"Table II, Fig. {self.figure}, "
                 + (f"Protocol {self.protocol}" if self.protocol else "2D packing"))
        if self.suspect:
            return f"{where} — SUSPECT: {self.reason} (likely intended: {self.likely})"
        if self.derived_from:
            return f"{where} — not printed: {self.note}"
        note = f"; {self.note}" if self.note else ""
        return f"{where} (literature value, not fitted to this packing{note})"


_SUSPECT_4H = ("k = 0.39G N/m^2.5 gives a 678 N peak on Protocol 4, against 1.01 N with "
               "row 3c, which is otherwise identical and prints 0.39M: a unit prefix typo")

#: Provenance of every preset in :data:`PRESETS`.
PRESET_INFO: dict[str, PresetInfo] = {
    "1a": PresetInfo("7a", 1, 2e-5, note="solid line"),
    "1a-alt": PresetInfo("7a", 1, 2e-5, note="dotted line"),
    "2b": PresetInfo("7b", 2, 2e-3),
    "3c": PresetInfo("7c", 3, 2e-3, note="the caption of Fig. 7 calls panel c Protocol 4"),
    "6d": PresetInfo("7d", 6, 2e-2, note="the caption of Fig. 7 calls panel d Protocol 5"),
    "6ef": PresetInfo("7e,f", 6, None, note="the caption of Fig. 7: e) Protocol 5 predicted, "
                                            "f) peak force against strain rate"),
    "3g": PresetInfo("7g", 3, 2e-3, suspect=True, likely="3g-likely",
                     reason="k = 1.36M N/m^4 makes the elastic force at 3.6 mm 0.23 mN "
                            "against 125 mN viscous (a purely viscous packing), unlike every "
                            "other a = 4 row (k = 2.73G): likely 1.36G"),
    "4h": PresetInfo("7h", 4, 2e-3, suspect=True, likely="4h-likely", reason=_SUSPECT_4H),
    "5i": PresetInfo("7i", 5, 2e-3, suspect=True, likely="5i-likely", reason=_SUSPECT_4H),
    "3g-likely": PresetInfo("7g", 3, 2e-3, derived_from="3g",
                            note="row 3g with k = 1.36G instead of the printed 1.36M"),
    "4h-likely": PresetInfo("7h", 4, 2e-3, derived_from="4h",
                            note="row 4h with k = 0.39M (as row 3c) instead of the printed 0.39G"),
    "5i-likely": PresetInfo("7i", 5, 2e-3, derived_from="5i",
                            note="row 5i with k = 0.39M (as row 3c) instead of the printed 0.39G"),
    "2d-6a": PresetInfo("6a", None, None),
    "2d-6d": PresetInfo("6d", None, None),
}

#: The literature preset the live overlay uses for each standard protocol when nothing better
#: is known (no fit of the rig): the protocol's own Table II row, never a suspect one.
PROTOCOL_PRESET = {1: "1a", 2: "2b", 3: "3c", 4: "4h-likely", 5: "5i-likely", 6: "6ef",
                   7: "2d-6d", 8: "2d-6d"}


def preset(name: str) -> SDVESParams:
    """Table II parameter set by name (see :data:`PRESETS`); KeyError lists the names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown SDVES preset {name!r}; known: {', '.join(PRESETS)}") from None


def params_from_spec(spec: SDVESParams | str | Mapping[str, float]) -> SDVESParams:
    """SDVESParams from a configuration value: an SDVESParams, a Table II preset name, or a
    dict of fields (SI). Raises KeyError for an unknown preset, ValueError for bad fields."""
    if isinstance(spec, SDVESParams):
        return spec
    if isinstance(spec, str):
        return preset(spec)
    return SDVESParams(**spec)
