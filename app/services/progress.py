"""Progress of a long acquisition, said every few seconds so no command goes silent.

A calibration point may average for up to 600 s and a commissioning step read for up to
60 s (real time on a real rig): :class:`AcquisitionProgress` says how far it is every
:data:`EVERY` s of acquired samples, and nothing for one shorter than that.
"""
from __future__ import annotations

from collections.abc import Callable

__all__ = ["AcquisitionProgress", "EVERY"]

#: s of acquired samples between two progress lines
EVERY = 5.0


class AcquisitionProgress:
    """Counts the samples of one acquisition of ``total`` samples at ``rate`` S/s and says
    ``"    {what}: {done:.0f} / {total:.0f} s"`` through ``say`` each time another
    :data:`EVERY` s of samples has come (never for an acquisition shorter than that)."""

    def __init__(self, what: str, total: int, rate: float, say: Callable[[str], None]) -> None:
        self._what, self._total, self._rate, self._say = what, total, float(rate), say
        self._step = max(1, int(round(EVERY * self._rate)))
        self._next = self._step if total > self._step else total + 1
        self._done = 0

    def advance(self, samples: int) -> None:
        """``samples`` more have come."""
        self._done += samples
        if self._done >= self._next and self._done < self._total:
            self._say(f"    {self._what}: {self._done / self._rate:.0f} / "
                      f"{self._total / self._rate:.0f} s")
            while self._next <= self._done:
                self._next += self._step
