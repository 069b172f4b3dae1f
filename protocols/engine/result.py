"""What a run gives back: its status, why it ended, the trip that ended it, the summary and
each watched quantity's coverage. Plain, typed, picklable values (the GUI's rig process sends
them through a pipe); :meth:`RunSummary.as_dict` writes the documented summary keys of
``metadata.json`` (docs/run-format.md) in one place.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from drivers.interfaces import SafeOutcome

__all__ = ["RunStatus", "Trip", "Coverage", "RunSummary", "RunResult", "DryRunResult"]


class RunStatus(StrEnum):
    """How a run stands or ended (the ``status`` of ``metadata.json``; equal to its text)."""

    RUNNING = "running"        #: under way (or cut off by ``kill -9``: nothing wrote an end)
    COMPLETED = "completed"    #: every step done, no limit tripped, nothing failed
    ABORTED = "aborted"        #: stopped by the user, a signal or a safety limit
    FAILED = "failed"          #: a device, the disk or the engine failed


@dataclass(frozen=True)
class Trip:
    """Why the safety monitor stopped a run (or a manual move).

    Attributes:
        check: which check fired: ``max_force``, ``predicted_force``, ``max_strain``,
            ``max_pressure``, ``min_pressure``, ``travel``, ``sensor_fault`` (NaN, infinite
            or missing readings), ``saturated`` (a reading at the end of the sensor's
            measurable range), ``stuck`` (readings frozen), ``stage_fault`` (the controller
            reports a motion error, a limit switch, a servo drop), ``following_error``,
            ``unchecked`` (time with acquired data the monitor never saw).
        quantity: the watched quantity: ``force``, ``pressure``, ``strain``, ``position`` or
            ``stage``.
        message: one line for the user, naming the sensor, the value, the limit and the time.
        t: rig time (s) of the reading that tripped.
        at: for a predicted crossing, the rig time (s) the stage is stopped at; None: at once.
        value, limit: the offending value and the limit it crossed (SI), when there are.
    """

    check: str
    quantity: str
    message: str
    t: float
    at: float | None = None
    value: float | None = None
    limit: float | None = None

    #: checks that find a faulty device rather than a quantity beyond its limit: a run they
    #: end has failed (a limit trip aborts it)
    FAULTS = frozenset({"sensor_fault", "stuck", "stage_fault", "following_error",
                        "unchecked"})

    @property
    def is_fault(self) -> bool:
        """True when a device failed (the run failed); False for a limit (it was aborted)."""
        return self.check in self.FAULTS

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (``metadata.json`` ``trip``)."""
        return {"check": self.check, "quantity": self.quantity, "message": self.message,
                "t": self.t, "at": self.at, "value": _finite_or_none(self.value),
                "limit": _finite_or_none(self.limit)}


@dataclass(frozen=True)
class Coverage:
    """How much of the time a quantity was watched its readings were checked.

    Attributes:
        quantity: the watched quantity.
        watched: s of rig time the quantity was watched (every motion of the run).
        checked: s of that time whose samples passed the monitor.
        samples: readings checked.
        bad_samples: isolated non-finite readings tolerated (``[limits] bad_samples``).
        gaps: the unchecked stretches, (start, end) in rig time.
    """

    quantity: str
    watched: float
    checked: float
    samples: int
    bad_samples: int = 0
    gaps: tuple[tuple[float, float], ...] = ()

    @property
    def fraction(self) -> float:
        """checked / watched (1.0 for a quantity watched for no time)."""
        return 1.0 if self.watched <= 0 else min(1.0, self.checked / self.watched)

    def as_dict(self) -> dict[str, Any]:
        return {"fraction": self.fraction, "watched_s": self.watched, "checked_s": self.checked,
                "samples": self.samples, "bad_samples": self.bad_samples,
                "gaps": [list(g) for g in self.gaps]}

    @classmethod
    def from_dict(cls, quantity: str, d: Mapping[str, Any]) -> "Coverage":
        """The inverse of :meth:`as_dict` (a recorded summary's ``coverage`` entry)."""
        return cls(quantity, float(d.get("watched_s", 0.0)), float(d.get("checked_s", 0.0)),
                   int(d.get("samples", 0)), int(d.get("bad_samples", 0)),
                   tuple((float(a), float(b)) for a, b in d.get("gaps", ())))


@dataclass(frozen=True)
class RunSummary:
    """Figures of a run (no data kept in memory).

    Attributes:
        control: "strain" or "stress".
        peak, final, minimum: of the measured force in N (strain control) or the measured
            strain (stress control); None when there were no samples.
        model_rms_error: RMS of measured minus the live model (N or strain), None without.
        samples: rows recorded.
        duration: s of rig time from the protocol's start to its end (0 before it started).
        coverage: quantity → its :class:`Coverage`.
        model: the live model's agreement figures (``LiveModel.summary()``: the fraction of
            samples outside the band and the largest standardised residual, docs/run-format.md).
    """

    control: str
    peak: float | None = None
    final: float | None = None
    minimum: float | None = None
    model_rms_error: float | None = None
    samples: int = 0
    duration: float = 0.0
    coverage: Mapping[str, Coverage] = field(default_factory=dict)
    model: Mapping[str, Any] = field(default_factory=dict)

    @property
    def quantity(self) -> str:
        """What peak/final/minimum are of: "force" or "strain"."""
        return "force" if self.control == "strain" else "strain"

    def as_dict(self) -> dict[str, Any]:
        """The documented summary keys (``peak_force`` … or ``peak_strain`` …, ``samples``,
        ``duration``, ``coverage``, and the live model's keys)."""
        q = self.quantity
        return {f"peak_{q}": self.peak, f"final_{q}": self.final, f"min_{q}": self.minimum,
                "model_rms_error": self.model_rms_error, "samples": self.samples,
                "duration": self.duration,
                "coverage": {k: c.as_dict() for k, c in self.coverage.items()},
                **dict(self.model)}

    @classmethod
    def from_dict(cls, control: str, d: Mapping[str, Any]) -> "RunSummary":
        """The inverse of :meth:`as_dict`: a recorded run's summary (``metadata.json``
        ``summary``) of a run under ``control``; every key that is not one of the figures
        is the live model's. Missing figures are None (0 for counts)."""
        q = "force" if control == "strain" else "strain"
        own = {f"peak_{q}", f"final_{q}", f"min_{q}", "model_rms_error", "samples",
               "duration", "coverage"}

        def figure(key: str) -> float | None:
            value = d.get(key)
            return None if value is None else float(value)

        return cls(control, figure(f"peak_{q}"), figure(f"final_{q}"), figure(f"min_{q}"),
                   figure("model_rms_error"), int(d.get("samples") or 0),
                   float(d.get("duration") or 0.0),
                   {k: Coverage.from_dict(k, c) for k, c in (d.get("coverage") or {}).items()},
                   {k: v for k, v in d.items() if k not in own})


@dataclass(frozen=True)
class RunResult:
    """The outcome of :meth:`protocols.engine.Runner.run`.

    Attributes:
        status: how the run ended.
        reason: why, when it did not complete ("" for a completed run).
        folder: the run folder (None when nothing was recorded).
        summary: the run's figures.
        trip: the safety trip that ended it, if one did.
        safe_state: each device's safe-state outcome.
    """

    status: RunStatus
    reason: str
    folder: Path | None
    summary: RunSummary
    trip: Trip | None = None
    safe_state: tuple[SafeOutcome, ...] = ()


@dataclass(frozen=True)
class DryRunResult:
    """What the simulated twin predicts for a run (:func:`protocols.engine.dry_run`).

    Attributes:
        status, reason, summary, trip: as for the run on the twin.
    """

    status: RunStatus
    reason: str
    summary: RunSummary
    trip: Trip | None = None

    @property
    def would_trip(self) -> bool:
        """True when a safety check stopped the twin's run."""
        return self.trip is not None


def _finite_or_none(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None
