"""In-memory run data for the GUI: growing column arrays, a block inbox, and decimation.

Data path of a live run (no file is ever re-read for display)::

    engine thread                         GUI thread
    sink(columns, block) ──► BlockInbox ──(Qt signal "data ready")──► ColumnStore.append
                                                                     │
                          30 Hz redraw timer ◄── Envelope pyramids ◄─┘ (per plotted column)

* :class:`ColumnStore` keeps every column as one contiguous float64 array (column-major, so a
  column is a view, never a copy). Capacity is preallocated and doubles before it runs out:
  at 3/4 full a helper thread allocates the doubled array and copies the rows so far (they
  never change: the store is append-only), and the GUI thread only copies the few rows
  added meanwhile when it swaps — a frame never pays for copying a million rows.
* :class:`BlockInbox` is the only object the engine thread touches: ``put`` never blocks
  (a deque append under a short lock); the GUI takes everything at once.
* :class:`Envelope` is an incremental min/max/sum pyramid over one column (chunks of 16, 64,
  256, ... samples). A frame then costs O(pixels), not O(samples): the plot gets, per chunk,
  the min and max (time plots, like pyqtgraph's "peak" downsampling) or the mean (x–y plots),
  for the samples in view. Updating the pyramid costs O(new samples).

All arrays are SI, as recorded by the runner; scaling to display units happens in the plots.
"""
from __future__ import annotations

import threading
from typing import Iterable, Sequence

import numpy as np

__all__ = ["ColumnStore", "BlockInbox", "Envelope", "Decimation", "plan_decimation"]

#: the factor that marks a derived column √(a² + b²) in ``ColumnStore.differences`` (no
#: a − f·b has an infinite factor)
HYPOT = float("inf")


class ColumnStore:
    """Growing, column-major float64 table appended block by block.

    Args:
        columns: names of the recorded columns, in the order of the blocks' columns.
        capacity: rows preallocated (grows by doubling).
        differences: derived columns ``name → (a, b)`` holding ``a − b``, or
            ``name → (a, b, f)`` holding ``a − f·b``, or ``name → ("hypot", a, b)`` holding
            √(a² + b²) (b None: a itself), computed on append in the order given, so a later
            one may use an earlier one (the residual of the live model: ``{"residual":
            ("force", "model_force")}``; its band's σ: ``("hypot", "model_strain_sd",
            "model_strain_discrepancy_sd")``; the band's edge: ``("model_strain",
            "model_strain_band", -2.0)``).
    Not thread-safe: confine it to one thread (the GUI thread).
    """

    #: fraction of the capacity at which the doubled array is prepared in the background
    GROW_AT = 0.75

    def __init__(self, columns: Sequence[str], capacity: int = 1 << 16,
                 differences: dict[str, tuple] | None = None,
                 background_growth: bool = True):
        self.recorded = list(columns)
        #: derived columns in order: name → (a, b, f) for a − f·b, or (a, b, HYPOT)
        self.differences: dict[str, tuple[str, str | None, float]] = {}
        for name, spec in (differences or {}).items():
            if spec[0] == "hypot":
                a, b, f = spec[1], spec[2], HYPOT
            else:
                a, b, f = (*spec, 1.0) if len(spec) == 2 else spec
            known = self.recorded + list(self.differences)
            if a not in known or (b is not None and b not in known):
                raise ValueError(f"derived column {name!r} needs columns {a!r}, {b!r}")
            self.differences[name] = (a, b, float(f))
        self.columns = self.recorded + [n for n in self.differences if n not in self.recorded]
        self._index = {c: i for i, c in enumerate(self.columns)}
        self._data = np.empty((len(self.columns), max(int(capacity), 16)))
        self._n = 0
        self.background_growth = background_growth
        self._growth: tuple[np.ndarray, int, threading.Thread] | None = None
        #: reallocations so far (synchronous ones are the expensive kind)
        self.grown_sync = 0
        self.grown_async = 0
        #: incremented on every change; plots redraw only when it moved.
        self.version = 0

    # ------------------------------------------------------------------ size
    def __len__(self) -> int:
        return self._n

    @property
    def capacity(self) -> int:
        """Rows that fit before the next reallocation."""
        return self._data.shape[1]

    def has(self, name: str) -> bool:
        """True if the store has a column ``name`` (recorded or derived)."""
        return name in self._index

    def _reserve(self, rows: int) -> None:
        """Make room for ``rows`` rows in total."""
        if self._growth is not None and (rows > self._data.shape[1]
                                         or not self._growth[2].is_alive()):
            self._finish_growth(self._growth)
        if rows > self._data.shape[1]:
            cap = self._data.shape[1]
            while cap < rows:
                cap *= 2
            grown = np.empty((self._data.shape[0], cap))
            grown[:, :self._n] = self._data[:, :self._n]
            self._data = grown
            self.grown_sync += 1
        if (self.background_growth and self._growth is None
                and rows > self.GROW_AT * self._data.shape[1]):
            self._start_growth()

    def _start_growth(self) -> None:
        old, n0 = self._data, self._n
        grown = np.empty((old.shape[0], 2 * old.shape[1]))

        def copy():  # rows < n0 never change again: safe to read while the GUI appends
            grown[:, :n0] = old[:, :n0]

        thread = threading.Thread(target=copy, name="softrig-buffer-growth", daemon=True)
        self._growth = (grown, n0, thread)
        thread.start()

    def _finish_growth(self, growth: tuple[np.ndarray, int, threading.Thread]) -> None:
        """Complete the background growth ``growth`` (= ``self._growth``): join, copy the
        rows appended meanwhile, swap the arrays."""
        grown, n0, thread = growth
        thread.join()
        grown[:, n0:self._n] = self._data[:, n0:self._n]
        self._data = grown
        self._growth = None
        self.grown_async += 1

    # ------------------------------------------------------------------ writing
    def append(self, block: np.ndarray) -> None:
        """Append rows of shape (k, len(recorded)) in the recorded column order."""
        block = np.asarray(block, dtype=float)
        if block.ndim != 2 or block.shape[1] != len(self.recorded):
            raise ValueError(f"block must have shape (k, {len(self.recorded)}), "
                             f"got {block.shape}")
        k = block.shape[0]
        if k == 0:
            return
        n = self._n
        self._reserve(n + k)
        self._data[:len(self.recorded), n:n + k] = block.T
        for name in self.differences:
            self._derive(name, n, n + k)
        self._n = n + k
        self.version += 1

    def extend(self, blocks: Iterable[np.ndarray]) -> int:
        """Append several blocks (one reallocation at most); returns the rows added."""
        blocks = [np.asarray(b, dtype=float) for b in blocks]
        total = sum(b.shape[0] for b in blocks)
        self._reserve(self._n + total)
        for b in blocks:
            self.append(b)
        return total

    def replace_column(self, name: str, values: np.ndarray) -> None:
        """Overwrite a recorded column (a recomputed model overlay); derived columns that
        use it are recomputed."""
        values = np.asarray(values, dtype=float)
        if values.shape != (self._n,):
            raise ValueError(f"{name}: expected {self._n} values, got {values.shape}")
        if self._growth is not None:
            # old rows change: the background copy must be complete
            self._finish_growth(self._growth)
        i = self._index[name]
        self._data[i, :self._n] = values
        changed = {name}
        for dname, (a, b, _) in self.differences.items():
            if a in changed or b in changed:
                self._derive(dname, 0, self._n)
                changed.add(dname)
        self.version += 1

    def _derive(self, name: str, lo: int, hi: int) -> None:
        """Rows lo:hi of the derived column ``name``: a − f·b, or √(a² + b²)."""
        a, b, f = self.differences[name]
        out = self._data[self._index[name], lo:hi]
        if f == HYPOT:
            col_a = self._data[self._index[a], lo:hi]
            if b is None:
                out[:] = col_a
            else:
                np.hypot(col_a, self._data[self._index[b], lo:hi], out=out)
        else:
            assert b is not None    # only √(a² + b²) may leave b out
            col_a, col_b = self._data[self._index[a], lo:hi], self._data[self._index[b], lo:hi]
            if f == 1.0:
                np.subtract(col_a, col_b, out=out)
            else:
                np.multiply(col_b, -f, out=out)
                out += col_a

    # ------------------------------------------------------------------ reading
    def column(self, name: str) -> np.ndarray:
        """A read-only view of the filled part of a column (contiguous, no copy)."""
        view = self._data[self._index[name], :self._n]
        view.flags.writeable = False
        return view

    def last(self, name: str) -> float:
        """The newest value of a column (NaN when empty)."""
        return float(self._data[self._index[name], self._n - 1]) if self._n else float("nan")

    @classmethod
    def from_columns(cls, data: dict[str, np.ndarray], columns: Sequence[str] | None = None,
                     differences: dict[str, tuple] | None = None) -> "ColumnStore":
        """A store holding already-recorded columns (a run folder read back)."""
        columns = list(columns or data)
        n = len(data[columns[0]]) if columns else 0
        store = cls(columns, capacity=max(n, 16), differences=differences)
        for c in columns:
            if len(data[c]) != n:
                raise ValueError(f"column {c!r} has {len(data[c])} values, {columns[0]!r} {n}")
        if n:  # one copy per column straight into the column-major table (no transposes)
            for c in columns:
                store._data[store._index[c], :n] = np.asarray(data[c], dtype=float)
            for name in store.differences:
                store._derive(name, 0, n)
            store._n = n
            store.version += 1
        return store


class BlockInbox:
    """Blocks handed over from the engine thread to the GUI thread.

    ``put`` is called by the runner's sink on the engine thread: it never blocks for longer
    than a deque append and returns True when the consumer must be notified (the first block
    since the last ``take``), so one Qt signal is emitted per GUI drain, not per block.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._blocks: list[np.ndarray] = []
        self._notified = False
        self.rows_in = 0

    def put(self, block: np.ndarray) -> bool:
        """Hand over one block (engine thread); True = the consumer must be notified."""
        with self._lock:
            self._blocks.append(block)
            self.rows_in += block.shape[0]
            if self._notified:
                return False
            self._notified = True
            return True

    def take(self) -> list[np.ndarray]:
        """Every block put since the last call, oldest first."""
        with self._lock:
            blocks, self._blocks = self._blocks, []
            self._notified = False
            return blocks


class _Grow:
    """A growing 1-D float array (the pyramid's levels)."""

    def __init__(self, capacity: int = 256):
        self.a = np.empty(capacity)
        self.n = 0

    def extend(self, values: np.ndarray) -> None:
        """Append values, doubling the capacity when needed."""
        k = values.shape[0]
        if self.n + k > self.a.shape[0]:
            cap = self.a.shape[0]
            while cap < self.n + k:
                cap *= 2
            grown = np.empty(cap)
            grown[:self.n] = self.a[:self.n]
            self.a = grown
        self.a[self.n:self.n + k] = values
        self.n += k

    def view(self) -> np.ndarray:
        """The filled part (a view)."""
        return self.a[:self.n]


BASE = 16
FACTOR = 4


def chunk_size(level: int) -> int:
    """Samples per chunk at pyramid ``level`` (16, 64, 256, ...)."""
    return BASE * FACTOR ** level


class Envelope:
    """Incremental min / max / sum pyramid of one column of a :class:`ColumnStore`.

    Level L summarises complete chunks of ``16 · 4**L`` samples. ``update`` folds in the
    rows appended since the last call (O(new rows)); the store must only grow (a replaced
    column needs :meth:`reset`).
    """

    def __init__(self, store: ColumnStore, name: str):
        self.store = store
        self.name = name
        self.reset()

    def reset(self) -> None:
        """Forget everything (after ``replace_column``); the next update rebuilds."""
        self.mins: list[_Grow] = []
        self.maxs: list[_Grow] = []
        self.sums: list[_Grow] = []
        self._done = 0  # raw samples folded into level 0

    def update(self) -> None:
        """Fold in the samples appended since the last call (complete chunks only)."""
        data = self.store.column(self.name)
        n = data.shape[0]
        complete = (n // BASE) * BASE
        if complete > self._done:
            chunk = data[self._done:complete].reshape(-1, BASE)
            self._fold(0, chunk.min(axis=1), chunk.max(axis=1), chunk.sum(axis=1))
            self._done = complete

    def _fold(self, level: int, mins: np.ndarray, maxs: np.ndarray, sums: np.ndarray) -> None:
        """Add chunk summaries at ``level`` and carry complete groups of FACTOR upwards."""
        while mins.shape[0]:
            if level == len(self.mins):
                self.mins.append(_Grow())
                self.maxs.append(_Grow())
                self.sums.append(_Grow())
            lo, hi, sm = self.mins[level], self.maxs[level], self.sums[level]
            lo.extend(mins)
            hi.extend(maxs)
            sm.extend(sums)
            upper_done = self.mins[level + 1].n if level + 1 < len(self.mins) else 0
            groups = lo.n // FACTOR
            if groups <= upper_done:
                return
            s, e = upper_done * FACTOR, groups * FACTOR
            mins = lo.a[s:e].reshape(-1, FACTOR).min(axis=1)
            maxs = hi.a[s:e].reshape(-1, FACTOR).max(axis=1)
            sums = sm.a[s:e].reshape(-1, FACTOR).sum(axis=1)
            level += 1

    def levels(self) -> int:
        """Number of pyramid levels built so far."""
        return len(self.mins)

    def complete(self, level: int) -> int:
        """Complete chunks held at ``level``."""
        return self.mins[level].n if level < len(self.mins) else 0


class Decimation:
    """Which samples a frame draws: a raw index range, or chunks of one pyramid level.

    Attributes:
        i0, i1: sample index range in view (i1 exclusive).
        level: pyramid level used, or -1 for raw samples.
        j0, j1: chunk range of that level (complete chunks); samples from ``j1 · chunk`` to
            ``i1`` form the partial tail, summarised on the fly.
    """

    __slots__ = ("i0", "i1", "level", "j0", "j1")

    def __init__(self, i0: int, i1: int, level: int = -1, j0: int = 0, j1: int = 0):
        self.i0, self.i1, self.level, self.j0, self.j1 = i0, i1, level, j0, j1

    @property
    def chunk(self) -> int:
        """Samples per chunk of the level used (1 for raw samples)."""
        return chunk_size(self.level) if self.level >= 0 else 1

    # ------------------------------------------------------------------ outputs
    def times(self, t: np.ndarray) -> np.ndarray:
        """x values of the min/max pairs (each chunk's first time, twice)."""
        if self.level < 0:
            return t[self.i0:self.i1]
        c = self.chunk
        xs = t[self.j0 * c:self.j1 * c:c]
        if self._tail():
            xs = np.append(xs, t[self.j1 * c])
        return np.repeat(xs, 2)

    def envelope(self, env: Envelope, values: np.ndarray) -> np.ndarray:
        """Interleaved (min, max) per chunk of ``values`` (the column ``env`` summarises)."""
        if self.level < 0:
            return values[self.i0:self.i1]
        lo = env.mins[self.level].a[self.j0:self.j1]
        hi = env.maxs[self.level].a[self.j0:self.j1]
        if self._tail():
            tail = values[self.j1 * self.chunk:self.i1]
            lo = np.append(lo, tail.min())
            hi = np.append(hi, tail.max())
        out = np.empty(2 * lo.shape[0])
        out[0::2] = lo
        out[1::2] = hi
        return out

    def means(self, env: Envelope, values: np.ndarray) -> np.ndarray:
        """Mean per chunk (x–y plots: a smooth curve through the samples in view)."""
        if self.level < 0:
            return values[self.i0:self.i1]
        c = self.chunk
        out = env.sums[self.level].a[self.j0:self.j1] / c
        if self._tail():
            out = np.append(out, values[self.j1 * c:self.i1].mean())
        return out

    def _tail(self) -> bool:
        return self.j1 * self.chunk < self.i1


def plan_decimation(n: int, i0: int, i1: int, pixels: int, envelopes: Sequence[Envelope],
                    per_pixel: float = 1.0) -> Decimation:
    """Choose raw samples or a pyramid level for the index range [i0, i1) of ``n`` samples.

    Raw samples are drawn while there are at most ``4 · per_pixel · pixels`` of them;
    otherwise the coarsest level whose chunks are no larger than ``span / (per_pixel ·
    pixels)`` samples, i.e. between ``per_pixel`` and ``4 · per_pixel`` chunks per pixel
    (every envelope given must have that level built). The drawn range starts at the first
    chunk boundary at or before ``i0``.
    """
    i0, i1 = max(0, int(i0)), min(n, int(i1))
    if i1 <= i0:
        return Decimation(0, 0)
    span = i1 - i0
    pixels = max(int(pixels), 50)
    if span <= 4 * per_pixel * pixels:
        return Decimation(i0, i1)
    target = span / (per_pixel * pixels)  # samples per chunk wanted
    built = min((e.levels() for e in envelopes), default=0)
    level = -1
    while level + 1 < built and chunk_size(level + 1) <= target:
        level += 1
    if level < 0:
        return Decimation(i0, i1)
    c = chunk_size(level)
    complete = min(e.complete(level) for e in envelopes)
    j0 = i0 // c
    j1 = min(i1 // c, complete)
    if j1 <= j0:
        return Decimation(i0, i1)
    return Decimation(j0 * c, i1, level, j0, j1)
