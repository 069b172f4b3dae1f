"""Experiment design: the settings of a standard protocol that make an SDVES fit most precise
within a time budget and the rig's limits (``softrig design``).

Each varied parameter of a standard strain-controlled protocol (Protocols 1–6) takes
candidate values — given explicitly (``rate=1e-4,1e-3``) or by default its Table I value times
the factors of :data:`DEFAULT_FACTORS` (counts: :data:`DEFAULT_COUNTS`). Every combination
that the protocol accepts, that fits the budget and that passes the rig's pre-flight limits is
a candidate; for each the planned displacement (setpoint strain × height, sampled at the rig's
force rate) gives the predicted standard errors of the fitted parameters through
:func:`models.design.predicted_precision`, and the candidate with the smallest criterion
("D": log-determinant of the relative covariance, or "A") is proposed.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

import models
from models.design import DEFAULT_FREE, Precision, predicted_precision
from protocols import Protocol
from protocols.standard import beyond_the_paper

#: share of the smaller of the force trip and the load cell's measurable force a designed
#: protocol's predicted peak may reach
FORCE_MARGIN = 0.8

#: Multiples of a parameter's default value tried when no values are given.
DEFAULT_FACTORS: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)
#: Counts tried for whole-number parameters (cycles, …) when no values are given.
DEFAULT_COUNTS: tuple[int, ...] = (1, 2, 3, 5, 10)


class DesignError(ValueError):
    """A design that cannot be set up (unknown protocol or parameter, no admissible
    candidate, a stress-controlled protocol)."""


@dataclass
class Candidate:
    """One admissible setting: its overrides (SI), protocol, duration (s), precision, the
    predicted peak force (N) and, when the plan goes beyond what the paper tested (strain,
    rates), why (``extrapolation``; "" when it does not)."""

    settings: dict[str, Any]
    protocol: Any
    duration: float
    precision: Precision
    peak_force: float = math.nan
    extrapolation: str = ""


@dataclass
class Design:
    """All candidates, best first, and what the prediction assumed."""

    candidates: list[Candidate]
    sigma: float
    sample_rate: float
    params: models.SDVESParams
    free: tuple[str, ...]
    notes: list[str] = field(default_factory=list)

    @property
    def best(self) -> Candidate:
        return self.candidates[0]


def candidate_values(protocol: str, vary: Sequence[str]) -> dict[str, list[Any]]:
    """name → candidate SI values for each ``vary`` entry (``name`` or ``name=v1,v2``).

    Raises DesignError naming the entry for an unknown parameter or an empty value list.
    """
    import protocols
    from protocols.standard import standard_parameters

    try:
        spec = standard_parameters(protocol)
    except (KeyError, ValueError) as exc:
        raise DesignError(f"--protocol {protocol!r}: design works on the standard protocols "
                          f"p1..p6 ({exc})") from None
    out: dict[str, list[Any]] = {}
    for entry in vary:
        name, sep, values = entry.partition("=")
        name = name.strip()
        if name not in spec:
            from core.validate import closest

            hint = closest(name, list(spec))
            raise DesignError(f"--vary {entry!r}: {protocol} has no parameter {name!r}"
                              + (f"; did you mean {hint!r}?" if hint else "")
                              + f" (parameters: {', '.join(spec)})")
        param = spec[name]
        if sep:
            items = [v.strip() for v in values.split(",") if v.strip()]
            if not items:
                raise DesignError(f"--vary {entry!r}: no values after '='")
            # the protocol converts each value (units spelled out, as for --set)
            out[name] = [protocols.standard(protocol, **{name: v}).params[name] for v in items]
        elif param.dim == "count":
            out[name] = [c for c in DEFAULT_COUNTS if c >= (param.minimum or 0)]
        elif param.dim == "rate_list":
            raise DesignError(f"--vary {name}: a list of rates needs explicit values")
        else:
            base = float(param.default)
            factors = DEFAULT_FACTORS if base > 0 else (0.0,)
            out[name] = [base * f for f in factors]
    return out


def _planned_trace(protocol: Protocol, rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, u, mask) of the ideal setpoint at ``rate`` samples/s (u = strain × height)."""
    n = max(int(math.ceil(protocol.duration * rate)) + 1, 3)
    t = np.linspace(0.0, protocol.duration, n)
    u = np.asarray(protocol.setpoint(t), dtype=float) * protocol.height
    mask = ~np.asarray(protocol.history_mask(t), dtype=bool)
    return t, u, mask


def design(protocol: str, params: models.SDVESParams, *, vary: Sequence[str],
           sigma: float, sample_rate: float, budget: float | None = None,
           limits: Callable[[Any], Any] | None = None, force_ceiling: float | None = None,
           free: Sequence[str] = DEFAULT_FREE, criterion: str = "D",
           max_candidates: int = 2000) -> Design:
    """Rank the admissible settings of a standard protocol by the predicted fit precision.

    Args:
        protocol: "p1".."p6" (strain-controlled).
        params: SDVES parameters believed to hold (a preset or a fit).
        vary: entries for :func:`candidate_values` (default Table I, no variation).
        sigma: force noise in N; sample_rate: the force sampling rate in samples/s.
        budget: longest duration allowed in s (None: no limit).
        limits: protocol → ``protocols.RigCapabilities`` of the rig (the pre-flight check), or None.
        force_ceiling: N: candidates whose predicted peak force exceeds it are not admissible
            (``softrig design`` gives 80 % of the smaller of the force trip and what the load
            cell can measure, :data:`FORCE_MARGIN`).
        free: fitted SDVES parameters; criterion: "D" or "A".
    Candidates beyond the strains and rates the paper tested stay, marked
    (``extrapolation``), and rank after the others.
    Raises:
        DesignError when no candidate is admissible (says why the candidates failed).
    """
    import protocols

    values = candidate_values(protocol, vary)
    names = list(values)
    combos = list(itertools.product(*[values[n] for n in names]))
    if len(combos) > max_candidates:
        raise DesignError(f"{len(combos)} candidates is more than {max_candidates}: give fewer "
                          "values to --vary")
    rejected: dict[str, int] = {}
    found = []
    for combo in combos:
        settings = dict(zip(names, combo))
        try:
            proto = protocols.standard(protocol, **settings)
        except ValueError as exc:
            rejected["not a valid protocol"] = rejected.get("not a valid protocol", 0) + 1
            last = str(exc)
            continue
        if proto.control != "strain":
            raise DesignError(f"{protocol} is stress-controlled: design needs a force fit of a "
                              "strain-controlled protocol (p1..p6)")
        if budget is not None and proto.duration > budget * (1 + 1e-9):
            rejected["longer than the budget"] = rejected.get("longer than the budget", 0) + 1
            continue
        if limits is not None:
            try:
                proto.validate(limits(proto))
            except ValueError:
                rejected["outside the rig's limits"] = rejected.get("outside the rig's limits",
                                                                    0) + 1
                continue
        t, u, mask = _planned_trace(proto, sample_rate)
        peak = float(np.max(models.sdves_force(t, u, params)))
        if force_ceiling is not None and peak > force_ceiling:
            why = (f"predicted peak force above {force_ceiling:.4g} N (80 % of the force "
                   "trip or of what the load cell measures)")
            rejected[why] = rejected.get(why, 0) + 1
            continue
        prec = predicted_precision(t, u, params, sigma=sigma, free=free, mask=mask,
                                   criterion=criterion)
        rates = [s.rate for s in proto.steps if s.kind == "ramp"]
        found.append(Candidate(settings, proto, proto.duration, prec, peak,
                               beyond_the_paper(proto.peak, rates)))
    if not found:
        why = ", ".join(f"{n} {reason}" for reason, n in rejected.items()) or "none generated"
        raise DesignError(f"no admissible candidate for {protocol}: {why}"
                          + (f" (e.g. {last})" if "not a valid protocol" in rejected else ""))
    found.sort(key=lambda c: (bool(c.extrapolation), c.precision.criterion, c.duration))
    marked = sum(bool(c.extrapolation) for c in found)
    notes = [f"{len(found)} admissible candidates of {len(combos)}"] + \
        [f"{n} rejected: {reason}" for reason, n in rejected.items()] + \
        ([f"{marked} marked as extrapolation beyond the paper's tests (ranked last)"]
         if marked else [])
    return Design(found, sigma, sample_rate, params, tuple(free), notes)


def design_table(d: Design, limit: int = 15) -> str:
    """Text table of the best candidates: settings, duration, predicted relative standard
    errors (%) of each fitted parameter and the criterion."""
    free = list(d.free)
    setting_names = list(d.candidates[0].settings)
    head = ["#"] + setting_names + ["duration", "peak F"] + [f"se({p})" for p in free] + \
        [d.candidates[0].precision.kind, "note"]
    rows = [head]
    values = d.params.as_dict()
    for i, c in enumerate(d.candidates[:limit], 1):
        se = c.precision.stderr
        rel = []
        for p in free:
            ref = abs(values[p]) if p != "w" else max(abs(values[p]), 1.0)
            rel.append(f"{100 * se[p] / ref:.3g}%" if math.isfinite(se[p]) else "n/a")
        rows.append([str(i)] + [f"{c.settings[n]:.4g}" for n in setting_names] +
                    [f"{c.duration:.0f} s", f"{c.peak_force:.3g} N"] + rel +
                    [f"{c.precision.criterion:.4g}", c.extrapolation])
    widths = [max(len(r[j]) for r in rows) for j in range(len(head))]
    return "\n".join("  ".join(cell.rjust(w) for cell, w in zip(r[:-1], widths))
                     + ("  " + r[-1] if r[-1] else "") for r in rows)
