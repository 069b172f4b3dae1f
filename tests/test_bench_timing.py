"""The benchmarks' timing helper (benchmarks/timing.py): the order in which interleaved
rounds call the candidates, the paired ratios, and the errors — checked by event order and
by a counting clock, never by how long anything took."""
from __future__ import annotations

import pytest

from benchmarks import timing


def test_interleaved_rounds_alternate_and_warm_up_is_not_measured():
    calls: list[str] = []
    fns = {name: (lambda name=name: calls.append(name)) for name in ("a", "b", "c")}
    seen: list[str] = []

    def measure(fn):
        before = len(calls)
        fn()
        seen.append(calls[before])
        return len(calls)

    out = timing.interleaved(fns, 2, measure)
    assert calls == ["a", "b", "c"] + ["a", "b", "c"] * 2          # warm-up, then rounds
    assert seen == ["a", "b", "c", "a", "b", "c"]
    assert out == {"a": [4, 7], "b": [5, 8], "c": [6, 9]}
    calls.clear()
    timing.interleaved(fns, 1, measure, warm_up=False)
    assert calls == ["a", "b", "c"]


def test_paired_ratios_and_their_median():
    assert timing.paired_ratios([2.0, 9.0, 4.0], [1.0, 3.0, 4.0]) == [2.0, 3.0, 1.0]
    assert timing.median_ratio([2.0, 9.0, 4.0], [1.0, 3.0, 4.0]) == 2.0
    with pytest.raises(ValueError, match="different lengths: 2 and 1"):
        timing.paired_ratios([1.0, 2.0], [1.0])


def test_stopwatch_reads_its_clocks_once_each_way(monkeypatch):
    ticks = iter([10.0, 12.5])                         # perf_counter at enter and exit
    cpu = iter([1.0, 1.25])                            # process_time at enter and exit
    monkeypatch.setattr(timing.time, "perf_counter", lambda: next(ticks))
    monkeypatch.setitem(timing._CPU_CLOCKS, "process", lambda: next(cpu))
    watch = timing.Stopwatch()
    with pytest.raises(RuntimeError, match="not ended"):
        _ = watch.wall
    with watch:
        pass
    assert watch.timing == timing.Timing(wall=2.5, cpu=0.25)
    with pytest.raises(ValueError, match="unknown CPU clock"):
        timing.Stopwatch("gpu")                                     # type: ignore[arg-type]
    with pytest.raises(ValueError, match="repeat must be at least 1"):
        timing.best_of(lambda: None, 0)
