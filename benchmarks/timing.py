"""The benchmarks' one timing helper: what a call or a block of code costs, in seconds.

Three clocks, each read through :mod:`time`:

* **wall** (``time.perf_counter``): elapsed real time. It includes everything the code waited
  for — sleeps, I/O, child processes, and the CPU other processes took on a shared machine —
  so it is what a user waits for, and the noisiest figure.
* **process CPU** (``time.process_time``): CPU time (user + system) of all threads of this
  process; sleeping and waiting do not count, nor do child processes. Steadier than wall time
  on a loaded machine, but blind to time spent waiting.
* **thread CPU** (``time.thread_time``): CPU time of the calling thread only (the GUI thread,
  say, apart from the worker threads of the same process).

All figures are in s. A benchmark reports each figure as a ratio to a baseline measured in
the same run: :func:`interleaved` times the candidates and their baselines round after round
(A, B, A, B, …) so that a change of machine load hits all of them alike, and
:func:`median_ratio` takes the median of the per-round ratios.

Run a benchmark from the repository root as ``python -m benchmarks.bench_NAME``.
"""
from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Literal, TypeVar

__all__ = ["Timing", "Stopwatch", "wall", "timed", "best_of", "median_wall", "interleaved",
           "paired_ratios", "median_ratio"]

T = TypeVar("T")

#: the CPU clocks a :class:`Stopwatch` can read: the whole process or the calling thread
CpuClock = Literal["process", "thread"]
_CPU_CLOCKS: dict[str, Callable[[], float]] = {"process": time.process_time,
                                               "thread": time.thread_time}


@dataclass(frozen=True)
class Timing:
    """What one span cost: ``wall`` time and ``cpu`` time (process or thread CPU, as the
    :class:`Stopwatch` that measured it was told), both in s."""

    wall: float
    cpu: float


class Stopwatch:
    """Wall and CPU time of the code inside a ``with`` block::

        with Stopwatch() as watch:
            work()
        print(watch.wall, watch.cpu)     # s

    ``cpu`` chooses the CPU clock: ``"process"`` (default, all threads of this process) or
    ``"thread"`` (the calling thread only). The times are taken when the block ends, also when
    it raises (the exception is not swallowed). Inside the block, :meth:`elapsed` gives the
    wall time so far. Reading :attr:`wall` or :attr:`cpu` before the block has ended raises
    RuntimeError.
    """

    def __init__(self, cpu: CpuClock = "process") -> None:
        if cpu not in _CPU_CLOCKS:
            raise ValueError(f"unknown CPU clock {cpu!r}: use 'process' or 'thread'")
        self._cpu_clock = _CPU_CLOCKS[cpu]
        self._wall0 = self._cpu0 = 0.0
        self._timing: Timing | None = None

    def __enter__(self) -> Stopwatch:
        self._timing = None
        self._wall0, self._cpu0 = time.perf_counter(), self._cpu_clock()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        wall, cpu = time.perf_counter() - self._wall0, self._cpu_clock() - self._cpu0
        self._timing = Timing(wall, cpu)

    def elapsed(self) -> float:
        """Wall time in s since the block started (also while it runs)."""
        return time.perf_counter() - self._wall0

    @property
    def timing(self) -> Timing:
        """Wall and CPU time in s of the finished block."""
        if self._timing is None:
            raise RuntimeError("the stopwatch's block has not ended yet")
        return self._timing

    @property
    def wall(self) -> float:
        """Wall time in s of the finished block."""
        return self.timing.wall

    @property
    def cpu(self) -> float:
        """CPU time in s (the chosen clock) of the finished block."""
        return self.timing.cpu


def timed(fn: Callable[[], object], cpu: CpuClock = "process") -> Timing:
    """Wall and CPU time in s of one call of ``fn`` (``cpu``: as for :class:`Stopwatch`)."""
    with Stopwatch(cpu) as watch:
        fn()
    return watch.timing


def wall(fn: Callable[[], object]) -> float:
    """Wall time in s of one call of ``fn`` (two reads of the wall clock and nothing else
    around the call: the least overhead, for short calls)."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def best_of(fn: Callable[[], object], repeat: int = 3) -> float:
    """Shortest wall time in s of ``repeat`` calls of ``fn`` (the least disturbed one; warm
    ``fn`` up before if its first call compiles or loads something)."""
    _check_repeat(repeat)
    return min(wall(fn) for _ in range(repeat))


def median_wall(fn: Callable[[], object], repeat: int = 3) -> float:
    """Median wall time in s of ``repeat`` calls of ``fn`` (warm it up before, as for
    :func:`best_of`)."""
    _check_repeat(repeat)
    return statistics.median(wall(fn) for _ in range(repeat))


def interleaved(fns: Mapping[str, Callable[[], object]], repeat: int,
                measure: Callable[[Callable[[], object]], T],
                warm_up: bool = True) -> dict[str, list[T]]:
    """Each function of ``fns`` measured once per round, in order, for ``repeat`` rounds (A,
    B, C, A, B, C, …), so that a change of machine load during the benchmark hits every
    function alike; returns ``{name: [measurement of round 0, round 1, …]}``.

    ``measure`` turns one function into one figure: :func:`wall` (s), :func:`timed` (a
    :class:`Timing`) or any other (calls per second, say). With ``warm_up``, every function is
    called once before the first round and not measured (compilation, caches).
    """
    _check_repeat(repeat)
    if warm_up:
        for fn in fns.values():
            fn()
    results: dict[str, list[T]] = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            results[name].append(measure(fn))
    return results


def paired_ratios(a: Sequence[float], b: Sequence[float]) -> list[float]:
    """``a[i] / b[i]`` for every round ``i`` of two series measured by :func:`interleaved`
    (raises ValueError when their lengths differ)."""
    if len(a) != len(b):
        raise ValueError(f"paired series of different lengths: {len(a)} and {len(b)}")
    return [x / y for x, y in zip(a, b)]


def median_ratio(a: Sequence[float], b: Sequence[float]) -> float:
    """Median over the rounds of ``a[i] / b[i]``: the candidate ``a`` against its baseline
    ``b`` measured in the same rounds (steadier than the ratio of two medians when the load
    changes during the run)."""
    return statistics.median(paired_ratios(a, b))


def _check_repeat(repeat: int) -> None:
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, got {repeat}")
