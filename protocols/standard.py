"""Protocols 1–8 of the paper with its defaults; ``standard(n, **overrides)``.

Sources: "Strain controlled experimental protocols" (Protocols 1–6) with Table I
(``parameter_experiment``: height l, rate ε̇, t_wait, ε_max), "Stress controlled experimental
protocols" (Protocols 7–8, Eq. ``Oscillatory_compression``) and the 2D sample preparation.
All values are SI: strain dimensionless, s, 1/s, m, Pa, Hz. Overrides are keyword arguments
with SI values, or strings (as from ``--set key=value``): a bare number is SI (``"0.09"``),
otherwise the unit is spelled out (``rate="2e-3 /s"``); an unknown name raises
ProtocolError listing the valid ones.

How the paper was read (every count or wait the paper leaves open is a named parameter):

P1 relaxation (l = 88.15 mm, ε̇ = 3e-5 /s, t_wait = 1000 s, ε = 3 %):
    ramp 0 → 3 % (depth 2.645 mm, 1000 s), hold ``hold`` = 1000 s, ramp → 0 at the same rate
    (1000 s). Total 3000 s. ``hold = 0`` drops the hold.
P2 relaxation repeatability (l = 91.2 mm, ε̇ = 2e-3 /s, t_wait = 3000 s, ε 3.5–4 %):
    "compressed to 4 % … with a t_wait of 3000 s … decompressed … to 3.5 %. We then repeat the
    experiment 4 times … before returning to ε = 0. The process is then repeated after
    waiting for 8000 seconds." Read as: a *stage* = ``cycles`` = 4 cycles of (ramp to 4 %,
    wait ``hold`` = 3000 s, ramp to 3.5 %, wait ``hold_low`` = 3000 s) — "4 times" counted as
    4 cycles in total, and the wait applied at both turning points since the paper's single
    t_wait is "in between" loading and unloading — then ramp to 0; ``stages`` = 2 stages
    with ``stage_wait`` = 8000 s at ε = 0 between them ("repeated" once). Per stage 24055 s,
    total 56110 s.
P3 cycles at finite strain (l = 90.3 mm, ε̇ = 2e-3 /s, no wait, 3.5–4 %):
    ramp 0 → 4 %, then ``cycles`` (default 10, not given in the paper) × (4 % → 3.5 % → 4 %)
    without waits — precisely ``cycles`` × (ramp to 4 %, ramp to 3.5 %) — then ramp to 0.
P4 cycles to zero strain (l = 90.3 mm, ε̇ = 2e-3 /s, ε = 5.5 %):
    ``cycles`` (default 10; "repeated multiple times") × (0 → 5.5 % → 0), 55 s per cycle.
P5 incremental amplitudes (Table I: l = 88 mm; the text's figure mentions 90.3 mm — the
    table is taken; ε̇ = 2e-3 /s, ε_b = 0.5 %, ε_max = 5.5 %):
    ``prep_cycles`` = 10 preparatory cycles 0 ↔ ``prep_strain`` (the paper's "specific ε" is
    not stated; taken as ε_max = 5.5 %), flagged history-only ("not used for
    interpretation"); then one *experimental stage*: ramp to ε_b, then for ε = ε_b +
    k·``increment`` (1.0, 1.5, …, 5.5 %): ramp to ε and back to ε_b. "The entire
    experimental stage is repeated 3 times" is read as the incremental stage only (the
    preparatory step is a preparation, done once): ``stages`` = 3. Finally ramp to 0. The
    text's "ε_b of 0.005 percent" is a typo for ε = 0.005 (0.5 %), which it states earlier.
P6 rate dependence (l = 88.15 mm, ε = 3 %, t_wait = 1000 s):
    one P1 run per rate in ``rates``, slowest first ("experiments were conducted from the
    slowest"); rates must be ascending. Default: 7 rates log-spaced from 3e-5 to 1.67e-2 /s
    (geomspace, 3 significant digits): 3e-5, 8.6e-5, 2.47e-4, 7.08e-4, 2.03e-3, 5.82e-3,
    1.67e-2 /s. Between runs the packing recovers at ε = 0 for ``recovery`` = 3600 s, taken
    from the initialisation ("the packing was allowed to relax for at least 1 hour").
P7 step stress: ``pressure`` step at t = 0, hold ``hold`` = 180 s ("t_wait = 3 min"), step to
    0, hold ``recovery`` = 180 s; frames at 10 Hz. The paper does not give P; default 10 kPa,
    the amplitude the 2D packing was conditioned with ("amplitude of 10 kPa"), i.e. within
    the range it was already brought to (peak 20 kPa) so the step adds no compaction.
P8 cyclic compression: P(t) = −P_a cos(2πft) + P_a with f = 1/600 Hz (the value the results
    quote). P_a = ``amplitude`` = 10 kPa: the conditioning "amplitude of 10 kPa" read in the
    same sense as the P_a the paper calls "the pressure amplitude" (peak 20 kPa).
    ``history_cycles`` = 1 first cycle flagged history-only ("the first cycle was used to
    establish the kernel history … not included in any further analysis"), followed by
    ``cycles`` = 4 analysed cycles (the count is not given). 120 frames per cycle
    (``frames_per_cycle``) → 0.2 Hz at 1/600 Hz. Total 3000 s.

Not part of the standard protocols: the 2D conditioning (10–20 sines at 1/300 Hz, 10 kPa,
then 5–10 min rest) and the 3D contact search; script them, or see ``ContactSearch``.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from core.units import DIMENSIONS, fmt_value

from .plan import (
    Protocol,
    ProtocolError,
    cycle,
    hold,
    pressure_hold,
    pressure_step,
    ramp,
    repeat,
    sine,
    strain_protocol,
    stress_protocol,
)
from .quantities import parse_quantity

__all__ = ["standard", "list_standard", "standard_parameters", "STANDARD_NAMES", "Param",
           "DEFAULT_P6_RATES", "TESTED_STRAIN", "TESTED_RATES", "beyond_the_paper"]


@dataclass(frozen=True)
class Param:
    """A parameter of a standard protocol.

    Attributes:
        default: SI default value.
        dim: a dimension of :mod:`core.units`, ``"count"`` or ``"rate_list"``.
        doc: what it means, with the paper's source.
        minimum: smallest allowed value; ``strict`` → the minimum itself is not allowed.
        maximum: largest allowed value (strict), e.g. 1 for strains.
    """

    default: Any
    dim: str
    doc: str
    minimum: float | None = None
    strict: bool = True
    maximum: float | None = None


#: the largest strain the paper's experiments reached (Table I: Protocols 4 and 5, 5.5 %)
TESTED_STRAIN = 0.055
#: the strain rates (1/s) the paper's experiments used (Table I: Protocol 6, 3e-5 to 1.67e-2)
TESTED_RATES = (3e-5, 1.67e-2)


def beyond_the_paper(peak_strain: float, rates: Sequence[float]) -> str:
    """Why a strain-controlled plan reaching ``peak_strain`` at ``rates`` (1/s) goes beyond
    what the paper tested (the SDVES parameters come from there): "" when it does not."""
    notes = []
    if peak_strain > TESTED_STRAIN * (1 + 1e-9):
        notes.append(f"strain {100 * peak_strain:.3g} % > {100 * TESTED_STRAIN:.3g} %")
    lo, hi = TESTED_RATES
    outside = [r for r in rates if not lo * (1 - 1e-9) <= r <= hi * (1 + 1e-9)]
    if outside:
        notes.append(f"rate {max(outside, key=lambda r: abs(math.log(r / lo))):.3g} /s outside "
                     f"{lo:g}..{hi:g} /s")
    return "" if not notes else "extrapolation: " + ", ".join(notes) + " (the paper's tests)"


#: Protocol 6 default rates (1/s): 7 log-spaced rates from 3e-5 to 1.67e-2, 3 digits.
DEFAULT_P6_RATES: tuple[float, ...] = tuple(
    float(f"{r:.3g}") for r in np.geomspace(3e-5, 1.67e-2, 7))


def _strain(default: float, doc: str) -> Param:
    return Param(default, "strain", doc, minimum=0.0, strict=True, maximum=1.0)


def _height(default: float) -> Param:
    return Param(default, "length", "packing height l in m (Table I)", minimum=0.0)


def _rate(default: float, doc: str = "strain rate ε̇ in 1/s (Table I)") -> Param:
    return Param(default, "rate", doc, minimum=0.0)


def _wait(default: float, doc: str) -> Param:
    return Param(default, "time", doc, minimum=0.0, strict=False)


def _count(default: int, doc: str, minimum: int = 1) -> Param:
    return Param(default, "count", doc, minimum=minimum, strict=False)


def _hold_seg(duration: float, name: str) -> list:
    return [hold(duration, name)] if duration > 0 else []


# ---------------------------------------------------------------------------- the builders
def _p1(p: dict) -> Protocol:
    segs = [ramp(p["strain"], p["rate"], "load"), *_hold_seg(p["hold"], "relax"),
            ramp(0.0, p["rate"], "unload")]
    return _strain_p("p1", segs, p)


def _p2(p: dict) -> Protocol:
    _below("p2", p, "strain_low", "strain")
    stage = [cycle(p["strain_low"], p["strain"], p["rate"], p["cycles"], p["hold"],
                   p["hold_low"], "relaxation cycles"),
             ramp(0.0, p["rate"], "unload")]
    return _strain_p("p2", [repeat(stage, p["stages"], p["stage_wait"], "stage")], p)


def _p3(p: dict) -> Protocol:
    _below("p3", p, "strain_low", "strain")
    segs = [cycle(p["strain_low"], p["strain"], p["rate"], p["cycles"], name="cycles"),
            ramp(0.0, p["rate"], "unload")]
    return _strain_p("p3", segs, p)


def _p4(p: dict) -> Protocol:
    return _strain_p("p4", [cycle(0.0, p["strain"], p["rate"], p["cycles"], name="cycles")], p)


def _p5_amplitudes(p: dict) -> list[float]:
    _below("p5", p, "baseline", "strain")
    _below("p5", p, "increment", "strain")
    out = []
    k = 1
    while True:
        a = round(p["baseline"] + k * p["increment"], 12)
        if a > p["strain"] * (1 + 1e-9):
            break
        out.append(a)
        k += 1
    if not out:
        raise ProtocolError(f"no amplitude between baseline {p['baseline']:g} and strain "
                            f"{p['strain']:g} with increment {p['increment']:g}",
                            key="p5.increment", param="increment")
    return out


def _p5(p: dict) -> Protocol:
    amps = _p5_amplitudes(p)
    stage = [ramp(p["baseline"], p["rate"], "to baseline")]
    for a in amps:
        stage += [ramp(a, p["rate"]), ramp(p["baseline"], p["rate"])]
    segs = [cycle(0.0, p["prep_strain"], p["rate"], p["prep_cycles"], name="preparatory",
                  history_only=True),
            repeat(stage, p["stages"], name="stage"),
            ramp(0.0, p["rate"], "unload")]
    return _strain_p("p5", segs, p)


def _p6(p: dict) -> Protocol:
    rates = p["rates"]
    segs: list = []
    for i, r in enumerate(rates):
        run = [ramp(p["strain"], r, "load"), *_hold_seg(p["hold"], "relax"),
               ramp(0.0, r, "unload")]
        segs.append(repeat(run, 1, name=f"run {i + 1}/{len(rates)} at {r:.3g} /s"))
        if i < len(rates) - 1 and p["recovery"] > 0:
            segs.append(hold(p["recovery"], "recovery"))
    return _strain_p("p6", segs, p)


def _p7(p: dict) -> Protocol:
    segs = [pressure_step(p["pressure"], "compress"), pressure_hold(p["hold"], "creep"),
            pressure_step(0.0, "release"), pressure_hold(p["recovery"], "recovery")]
    return stress_protocol("p7", segs, title=_TITLES["p7"], frame_rate=p["frame_rate"],
                           origin="standard",
                           **{k: v for k, v in p.items() if k != "frame_rate"})


def _p8(p: dict) -> Protocol:
    segs = [sine(p["amplitude"], p["frequency"], p["cycles"],
                 history_cycles=p["history_cycles"], name="oscillation")]
    return stress_protocol("p8", segs, title=_TITLES["p8"],
                           frame_rate=p["frames_per_cycle"] * p["frequency"],
                           origin="standard", **p)


def _strain_p(name: str, segs: list, p: dict) -> Protocol:
    params = {k: v for k, v in p.items() if k != "height"}
    return strain_protocol(name, segs, p["height"], title=_TITLES[name], origin="standard",
                           **params)


def _below(name: str, p: dict, low: str, high: str) -> None:
    if not p[low] < p[high]:
        raise ProtocolError(f"must be below {high} ({p[high]:g}), got {p[low]:g}",
                            key=f"{name}.{low}", param=low)


_TITLES = {
    "p1": "Protocol 1: relaxation test",
    "p2": "Protocol 2: relaxation repeatability test",
    "p3": "Protocol 3: cycle test at finite strain",
    "p4": "Protocol 4: cycle test to zero strain",
    "p5": "Protocol 5: incremental cyclic amplitude test",
    "p6": "Protocol 6: relaxation test for different strain rates",
    "p7": "Protocol 7: step stress",
    "p8": "Protocol 8: cyclic compression",
}

_SPECS: dict[str, tuple[dict[str, Param], Callable[[dict], Protocol]]] = {
    "p1": ({"height": _height(88.15e-3), "rate": _rate(3e-5),
            "strain": _strain(0.03, "compression strain ε (Table I: 3 %)"),
            "hold": _wait(1000.0, "t_wait at ε in s (Table I)")}, _p1),
    "p2": ({"height": _height(91.2e-3), "rate": _rate(2e-3),
            "strain": _strain(0.04, "upper strain (4 %)"),
            "strain_low": _strain(0.035, "lower strain of the cycles (3.5 %)"),
            "hold": _wait(3000.0, "t_wait at the upper strain in s (Table I)"),
            "hold_low": _wait(3000.0, "wait at the lower strain in s (read as t_wait)"),
            "cycles": _count(4, "cycles per stage ('repeat the experiment 4 times')"),
            "stages": _count(2, "stages ('The process is then repeated')"),
            "stage_wait": _wait(8000.0, "wait at ε = 0 between stages in s")}, _p2),
    "p3": ({"height": _height(90.3e-3), "rate": _rate(2e-3),
            "strain": _strain(0.04, "upper strain (4 %)"),
            "strain_low": _strain(0.035, "lower strain (3.5 %)"),
            "cycles": _count(10, "number of cycles (not given in the paper)")}, _p3),
    "p4": ({"height": _height(90.3e-3), "rate": _rate(2e-3),
            "strain": _strain(0.055, "upper strain (5.5 %)"),
            "cycles": _count(10, "number of cycles ('repeated multiple times')")}, _p4),
    "p5": ({"height": _height(88e-3), "rate": _rate(2e-3),
            "prep_cycles": _count(10, "preparatory cycles, history only (paper: 10)", 0),
            "prep_strain": _strain(0.055, "upper strain of the preparatory cycles"),
            "baseline": _strain(0.005, "baseline strain ε_b (0.5 %)"),
            "increment": Param(0.005, "strain", "amplitude increment (0.5 %)", minimum=0.0,
                               maximum=1.0),
            "strain": _strain(0.055, "largest amplitude ε_max (5.5 %)"),
            "stages": _count(3, "repetitions of the incremental stage (paper: 3)")}, _p5),
    "p6": ({"height": _height(88.15e-3),
            "strain": _strain(0.03, "compression strain (3 %)"),
            "hold": _wait(1000.0, "t_wait at ε in s (Table I)"),
            "rates": Param(DEFAULT_P6_RATES, "rate_list",
                           "strain rates in 1/s, slowest first (paper: 3e-5 … 1.67e-2)"),
            "recovery": _wait(3600.0, "recovery at ε = 0 between runs in s "
                                      "(initialisation: 'at least 1 hour')")}, _p6),
    "p7": ({"pressure": Param(10e3, "pressure", "step pressure P in Pa (not given; the "
                                                "conditioning amplitude, 10 kPa)", minimum=0.0),
            "hold": Param(180.0, "time", "creep time at P in s (3 min)", minimum=0.0),
            "recovery": Param(180.0, "time", "recovery time at 0 Pa in s (3 min)", minimum=0.0),
            "frame_rate": Param(10.0, "frequency", "camera frame rate in Hz (paper: 10 Hz)",
                                minimum=0.0)}, _p7),
    "p8": ({"amplitude": Param(10e3, "pressure", "P_a in Pa (conditioning amplitude 10 kPa)",
                               minimum=0.0),
            "frequency": Param(1 / 600, "frequency", "f in Hz (paper: 1/600 Hz)", minimum=0.0),
            "cycles": _count(4, "analysed cycles after the history cycles (not given)"),
            "history_cycles": _count(1, "first cycles flagged history only (paper: 1)", 0),
            "frames_per_cycle": _count(120, "camera frames per cycle (paper: 120)")}, _p8),
}

STANDARD_NAMES: tuple[str, ...] = tuple(_SPECS)


def _resolve_name(n: int | str) -> str:
    key = str(n).strip().lower()
    if key.isdigit():
        key = f"p{key}"
    if key.startswith("protocol"):
        key = "p" + key[len("protocol"):].strip()
    if key not in _SPECS:
        raise ProtocolError(f"unknown standard protocol {n!r} (valid: 1–8 or "
                            f"{', '.join(STANDARD_NAMES)})")
    return key


def standard_parameters(n: int | str) -> dict[str, Param]:
    """The parameters of standard protocol ``n`` (1–8 or "p1".."p8") with their defaults."""
    return dict(_SPECS[_resolve_name(n)][0])


def _convert(name: str, key: str, spec: Param, value: Any) -> Any:
    where = f"{name}.{key}"
    if spec.dim == "count":
        if isinstance(value, str) and value.strip().lstrip("+").isdigit():
            value = int(value)
        if isinstance(value, bool) or not (isinstance(value, (int, np.integer)) or
                                           (isinstance(value, float) and value.is_integer())):
            raise ProtocolError(f"must be a whole number, got {value!r}", key=where, param=key)
        value = int(value)
        if spec.minimum is not None and value < spec.minimum:
            raise ProtocolError(f"must be >= {spec.minimum:g}, got {value}", key=where,
                                param=key)
        return value
    if spec.dim == "rate_list":
        items = value.split(",") if isinstance(value, str) else value
        if isinstance(items, (int, float)) or not hasattr(items, "__iter__"):
            items = [items]
        rates = tuple(_convert(name, key, Param(0.0, "rate", "", minimum=0.0), r)
                      for r in items)
        if not rates:
            raise ProtocolError("needs at least one rate", key=where, param=key)
        if any(b <= a for a, b in zip(rates, rates[1:])):
            raise ProtocolError(f"must be ascending (slowest first, as in the paper), got "
                                f"{[f'{r:g}' for r in rates]}", key=where, param=key)
        return rates
    if isinstance(value, str):
        try:
            value = float(value)  # a bare number is SI, like a keyword argument
        except ValueError:
            value = parse_quantity(value, spec.dim, key=where)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ProtocolError(f"must be a number in SI units or a string with a unit, got "
                            f"{value!r}", key=where, param=key)
    value = float(value)
    if not math.isfinite(value):
        raise ProtocolError("is NaN" if math.isnan(value) else f"is infinite ({value})",
                            key=where, param=key)
    if spec.minimum is not None:
        if value < spec.minimum or (spec.strict and value == spec.minimum):
            op = ">" if spec.strict else ">="
            raise ProtocolError(f"must be {op} {_shown(spec.minimum, spec.dim)}, got "
                                f"{_shown(value, spec.dim, unit=False)}", key=where, param=key)
    if spec.maximum is not None and value >= spec.maximum:
        raise ProtocolError(f"must be < {_shown(spec.maximum, spec.dim)}, got "
                            f"{_shown(value, spec.dim, unit=False)}", key=where, param=key)
    return value


def _shown(value: float, dim: str, unit: bool = True) -> str:
    """``value`` (SI) of dimension ``dim`` as an error message gives it: a strain in %, as
    users type it ("-5 %", not "-0.05"), anything else in SI, with its unit when ``unit``."""
    if dim == "strain":
        return fmt_value(value, "%", 4)
    return f"{value:g} ({DIMENSIONS[dim][0]})" if unit else f"{value:g}"


def standard(n: int | str, **overrides: Any) -> Protocol:
    """Protocol ``n`` (1–8, "p1".."p8") of the paper with its defaults, see module docstring.

    Args:
        overrides: parameter=value in SI (``rate=2e-3``) or as a string with a unit
            (``rate="2e-3 /s"``); counts are whole numbers; P6's ``rates`` is a list.
    Returns: the Protocol; its ``params`` hold every parameter's value plus ``number``
        (1–8, the protocol's number in the paper, for choosing model presets).
    Raises: ProtocolError for an unknown parameter (listing the valid ones) or a bad value.
    """
    name = _resolve_name(n)
    specs, build = _SPECS[name]
    unknown = [k for k in overrides if k not in specs]
    if unknown:
        raise ProtocolError(f"unknown parameter {unknown[0]!r} for {name} (valid: "
                            f"{', '.join(specs)})", key=f"{name}.{unknown[0]}",
                            param=unknown[0])
    params = {k: spec.default for k, spec in specs.items()}
    for k, v in overrides.items():
        params[k] = _convert(name, k, specs[k], v)
    try:
        protocol = build({**params, "number": int(name[1:])})
    except ProtocolError as exc:
        if exc.key and exc.key.startswith(f"{name}."):
            raise
        raise exc.located(reason=f"{name}: {exc.reason}") from None
    return protocol


def list_standard() -> list[dict]:
    """Every standard protocol for ``softrig protocols``: dicts with ``name``, ``title``,
    ``control``, ``roles``, ``duration`` (s, with the defaults), ``params`` (name → default
    SI value), ``units`` (name → SI unit, "" for counts) and ``docs`` (name → meaning)."""
    out = []
    for name, (specs, _) in _SPECS.items():
        p = standard(name)
        out.append({
            "name": name, "title": p.title, "control": p.control, "duration": p.duration,
            "roles": p.required_roles,
            "params": {k: spec.default for k, spec in specs.items()},
            "units": {k: (DIMENSIONS[spec.dim][0] if spec.dim in DIMENSIONS else
                          "/s" if spec.dim == "rate_list" else "") for k, spec in specs.items()},
            "docs": {k: spec.doc for k, spec in specs.items()},
        })
    return out
