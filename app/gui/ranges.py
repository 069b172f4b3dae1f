"""View ranges of the live plots, computed from the decimated data they draw.

pyqtgraph's own auto-range asks every curve for its bounds and sets a new range whenever
they move: while a run is followed that is every frame, and every new range regenerates
the axes (ticks, grid, SI-prefix label) of every plot. Here the plots hand over the bounds
of what they drew (the min/max envelopes keep every peak, so these are the bounds of the
samples in view) and :func:`hold_range` keeps the range shown as long as it still holds the
data and is not much wider than they need; when it must change, it gets headroom, so a
growing run moves the axes only now and then.

Bounds and ranges are (low, high) pairs in the plot's display units (time since the run
started in s, strain in %, force in N, ...).
"""
from __future__ import annotations

import math
from typing import Any, Callable, Iterable

import numpy as np
import pyqtgraph as pg

__all__ = ["Bounds", "data_bounds", "merge_bounds", "hold_range", "HoldingViewBox", "TIME_HEADROOM",
           "VALUE_HEADROOM", "LOOSE", "GROW"]

#: headroom (below, above) as fractions of the data's span when a range is recomputed: time
#: grows forwards (a quarter of the span ahead), values either way
TIME_HEADROOM = (0.02, 0.25)
VALUE_HEADROOM = (0.08, 0.08)
#: a range wider than this many times the one the data would get now is recomputed
LOOSE = 2.0
#: headroom (fraction of the span) on a side the data grew past
GROW = 0.25

Bounds = tuple[float, float]


def data_bounds(arrays: Iterable[np.ndarray]) -> Bounds | None:
    """(min, max) over the finite values of ``arrays`` (NaN and ±inf ignored); None when
    there is none."""
    lo, hi = math.inf, -math.inf
    for a in arrays:
        a = np.asarray(a, dtype=float)
        if not a.size:
            continue
        finite = a[np.isfinite(a)] if not np.isfinite(a).all() else a
        if finite.size:
            lo, hi = min(lo, float(finite.min())), max(hi, float(finite.max()))
    return (lo, hi) if lo <= hi else None


def merge_bounds(*bounds: Bounds | None) -> Bounds | None:
    """The smallest (low, high) holding every one of ``bounds`` (None ones are skipped)."""
    have = [b for b in bounds if b is not None]
    if not have:
        return None
    return min(b[0] for b in have), max(b[1] for b in have)


def _fresh(bounds: Bounds, headroom: tuple[float, float]) -> Bounds:
    """The range ``bounds`` get from scratch: their span plus ``headroom`` on each side
    (a single value gets ±5 % of itself, or ±1 for zero)."""
    lo, hi = bounds
    span = hi - lo
    if span <= 0.0:
        half = 0.05 * abs(lo) if lo != 0.0 else 1.0
        return lo - half, hi + half
    return lo - headroom[0] * span, hi + headroom[1] * span


def hold_range(current: Bounds | None, bounds: Bounds,
               headroom: tuple[float, float] = VALUE_HEADROOM, loose: float = LOOSE,
               grow: float = GROW) -> Bounds:
    """The range to show for data spanning ``bounds`` when ``current`` is shown now.

    ``current`` is kept (the same tuple is returned) while it holds ``bounds`` and is at
    most ``loose`` times as wide as the range computed afresh; otherwise a new range:
    ``bounds`` widened by ``headroom`` (fractions of their span, below and above), and by
    ``grow`` on a side where the data left ``current`` (data that grew past an edge
    likely grow on: the next change comes only after they grew by that much again).

    Raises:
        ValueError: ``bounds`` not finite or low > high, a negative ``headroom`` or
            ``grow``, or ``loose`` < 1.
    """
    lo, hi = float(bounds[0]), float(bounds[1])
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ValueError(f"data bounds must be finite with low <= high, got {bounds}")
    if min(headroom) < 0.0 or grow < 0.0 or loose < 1.0:
        raise ValueError(f"headroom and grow must be >= 0 and loose >= 1, got {headroom}, "
                         f"{grow}, {loose}")
    fresh = _fresh((lo, hi), headroom)
    if current is None:
        return fresh
    c0, c1 = float(current[0]), float(current[1])
    if not (math.isfinite(c0) and math.isfinite(c1)):
        return fresh
    if c0 <= lo and hi <= c1:
        return current if c1 - c0 <= loose * (fresh[1] - fresh[0]) else fresh
    below = max(headroom[0], grow) if lo < c0 else headroom[0]
    above = max(headroom[1], grow) if hi > c1 else headroom[1]
    return _fresh((lo, hi), (below, above))


class HoldingViewBox(pg.ViewBox):
    """A ViewBox whose auto-range uses bounds handed to :meth:`hold` instead of asking
    every item (the "A" button, zooming and panning work as in pyqtgraph: a zoom stops the
    auto-range of that axis, "A" restarts it).

    Args:
        headroom: (x, y) headroom pairs for :func:`hold_range`.
        on_auto: called when auto-range is switched on (the owner then hands over fresh
            bounds: those held may belong to a zoomed view).
    """

    def __init__(self, headroom: tuple[tuple[float, float], tuple[float, float]]
                 = (VALUE_HEADROOM, VALUE_HEADROOM),
                 on_auto: Callable[[], None] | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.headroom = headroom
        self.on_auto = on_auto
        #: bounds of the data drawn, per axis (x, y), as last handed over
        self.bounds: list[Bounds | None] = [None, None]
        #: per axis: the next range is computed afresh (auto-range was just switched on)
        self.stale = [True, True]
        #: ranges set by :meth:`hold` so far (tests, benchmarks)
        self.changes = 0

    def hold(self, x: Bounds | None, y: Bounds | None) -> None:
        """Hand over the bounds of the data drawn (None: this axis has none, or follows a
        linked view) and apply them to the axes under auto-range."""
        self.bounds = [x, y]
        self._apply()

    def _apply(self) -> None:
        auto = self.autoRangeEnabled()
        current = self.viewRange()
        ranges = {}
        for ax, key in ((0, "xRange"), (1, "yRange")):
            b = self.bounds[ax]
            if auto[ax] is False or b is None:
                continue
            now = None if self.stale[ax] else (current[ax][0], current[ax][1])
            new = hold_range(now, b, self.headroom[ax])
            self.stale[ax] = False
            if now is None or new != now:
                ranges[key] = new
        if ranges:
            self.changes += 1
            self.setRange(padding=0.0, disableAutoRange=False, **ranges)

    def updateAutoRange(self) -> None:
        """pyqtgraph's auto-range request: the bounds held (no pass over the items)."""
        self._autoRangeNeedsUpdate = False
        if not any(self.stale):
            self._apply()

    def enableAutoRange(self, axis: int | str | None = None, enable: bool | float = True,
                        x: bool | float | None = None, y: bool | float | None = None) -> None:
        """As pyqtgraph's (``enable`` may be the fraction of the data to show); switching
        auto-range on marks the held bounds stale."""
        before = self.autoRangeEnabled()
        super().enableAutoRange(axis, enable, x, y)
        after = self.autoRangeEnabled()
        switched_on = [a is not False and b is False for a, b in zip(after, before)]
        if any(switched_on) or (enable is not False and x is None and y is None):
            for ax in (0, 1):
                if after[ax] is not False:
                    self.stale[ax] = True
            if self.on_auto is not None:
                self.on_auto()
