"""The force trip judged by the truth: true overshoot and early-trip margin by strain rate and
recording block length (issue 29), and what the safety monitor costs.

Each case is one ramp into a force limit on ``sim-3d`` (the simulated stage), and a subset on
``sim-3d-serial`` (the real C-863 driver over the pseudo-terminal to the emulator). The ramp
runs at a strain rate of Protocols 1–6 (3e-5 to 1.67e-2 /s); plans slower than P2–P5's
2e-3 /s pre-load at 2e-3 /s to 2.5 % and then ramp at their own rate for at most 60 s (a short
ramp: the slowest case stays quick), so that the force rises through the limit at the rate
of interest. The limit sits at a share φ (:data:`SHARES`) of the way from the largest force
before that ramp to the ramp's peak (the SDVES force on the plan's ideal path), the load cell
reads at 100 S/s on its ±1 V range (±2 N) with its usual noise, and the recording block is
0.1 to 5 s (``block_size``). The engine reads and checks the force in its own chunks (one
block of 0.02 s near a limit) whatever the recording block, so every block length should give
the same margins: the block axis is there to show that it does (with 5 s blocks a whole 3 s
ramp once went unchecked). After the run the packing's true force is computed with SDVES on
the plate's true path (the simulated stage's kept trajectory, or the emulator's model) on a
1 ms grid (:mod:`_truth`), never from the recorded data:

    margin = (true peak − limit) / limit, in % of the limit

positive: the true force passed the limit by that much (the bound is +2 %); negative: the trip
stopped the stage that far below it (the bound is −3 %). Each cell gives the range over the
three shares φ.

The monitor's cost: process time of the same runs (every rate, blocks 0.1 s and 5 s) with the
limit just above the plan's peak (1.1×: the predicted crossing is fitted on every chunk near
the peak, the run completes) against the baseline of the same runs with the limit far above
(95 % of what the cell measures: the prediction idles), both measured here, best of
:data:`REPEATS`; and the share of each run's process time spent inside
``SafetyMonitor.observe``.

Usage: python -m benchmarks.bench_trip [--quick]
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import protocols
from benchmarks._truth import plan_force, true_force
from benchmarks.timing import Stopwatch
from protocols.engine import Runner, RunOptions
from protocols.engine.safety import SafetyMonitor
from protocols.standard import DEFAULT_P6_RATES
from rigs import build_rig

#: the strain rates of Protocols 1–6 (1/s): P1's 3e-5, P2–P5's 2e-3 and P6's seven
RATES = tuple(sorted({3e-5, 2e-3, *DEFAULT_P6_RATES}))
BLOCKS = (0.1, 0.5, 1.0, 2.5, 5.0)           # s: recording block lengths
SHARES = (0.3, 0.6, 0.9)                     # where the limit sits in the ramp's force rise
SERIAL_RATES = (3e-5, 2e-3, 1.67e-2)
SERIAL_BLOCKS = (0.1, 1.0, 5.0)
PRELOAD, PRELOAD_STRAIN = 2e-3, 0.025        # 1/s, strain: the slow plans' pre-load
SLOW_RAMP_S, SLOW_RAMP_STRAIN = 60.0, 0.005  # the slow ramp's longest duration and strain
TOP = 0.03                                   # the fast plans' strain (P1's, P6's)
DAQ_RATE, V_RANGE = 100.0, 1.0               # S/s; ±1 V = ±2 N at 2 N/V
HEIGHT = 0.08815                             # m: the rigs' packing
REPEATS = 3
OVER, EARLY = 2.0, -3.0                      # % of the limit: the bounds


def trip_plan(rate: float) -> protocols.Protocol:
    """A ramp at ``rate`` (1/s) into the limit, then back to 0 (see the module docstring)."""
    segs = []
    if rate < PRELOAD:
        segs.append(protocols.ramp(PRELOAD_STRAIN, PRELOAD, "pre-load"))
        segs.append(protocols.ramp(PRELOAD_STRAIN + min(rate * SLOW_RAMP_S, SLOW_RAMP_STRAIN),
                                   rate, "load"))
    else:
        segs.append(protocols.ramp(TOP, rate, "load"))
    segs.append(protocols.ramp(0.0, max(rate, PRELOAD), "unload"))
    return protocols.strain_protocol("trip", segs, height=HEIGHT)


def limit_at(proto: protocols.Protocol, share: float) -> tuple[float, float]:
    """(limit N, the plan's peak N): ``share`` of the way from the largest force before the
    "load" ramp to its peak."""
    t, f = plan_force(proto, "1a")
    load = next(s for s in proto.steps if s.name.startswith("load"))
    before = float(f[t < load.t0].max()) if load.t0 > 0 else 0.0
    peak = float(f[(t >= load.t0) & (t <= load.t1)].max())
    return before + share * (peak - before), peak


def _rig(name: str, block_s: float, limit: float):
    rig = build_rig(name, overrides={"force": {"rate": DAQ_RATE, "v_range": V_RANGE,
                                               "block_size": max(1, round(block_s * DAQ_RATE))}},
                    limits={"max_force": limit})
    if name == "sim-3d":
        rig.stage.keep_history = True
    return rig


@dataclass
class Case:
    rig: str
    rate: float
    block_s: float
    limit: float
    status: str
    trip: str
    margin: float          # % of the limit: (true peak − limit) / limit
    seconds: float         # process time of the run
    observe: float         # process time inside SafetyMonitor.observe


class _ObserveTimer:
    """Process time spent in ``SafetyMonitor.observe`` (the class's method is wrapped while
    the timer is in use, then restored)."""

    def __init__(self) -> None:
        self.seconds = 0.0

    @contextmanager
    def timing(self) -> Iterator[None]:
        original = SafetyMonitor.observe

        def timed(monitor, reading):
            watch = Stopwatch()
            try:
                with watch:
                    return original(monitor, reading)
            finally:
                self.seconds += watch.cpu
        SafetyMonitor.observe = timed                   # type: ignore[method-assign]
        try:
            yield
        finally:
            SafetyMonitor.observe = original            # type: ignore[method-assign]


def one_case(rig_name: str, rate: float, block_s: float, limit: float) -> Case:
    rig = _rig(rig_name, block_s, limit)
    timer = _ObserveTimer()
    try:
        with Stopwatch() as watch, timer.timing():
            res = Runner(rig, trip_plan(rate), RunOptions()).run()
        seconds = watch.cpu
        _, f = true_force(rig, 0.0, rig.clock.now())
    finally:
        rig.close()
    return Case(rig_name, rate, block_s, limit, res.status,
                "" if res.trip is None else res.trip.check,
                100.0 * (float(f.max()) - limit) / limit, seconds, timer.seconds)


def margin_table(rig_name: str, rates, blocks) -> tuple[str, list[Case]]:
    """The margin table of ``rig_name``: one row per rate, one column per block length, each
    cell the lowest..highest margin over :data:`SHARES`."""
    cases = []
    head = f"{'rate 1/s':>9s} " + " ".join(f"{f'{b:g} s':>15s}" for b in blocks)
    lines = [f"{rig_name}: (true peak - limit) / limit in % (over phi = "
             f"{', '.join(map(str, SHARES))}; bounds {EARLY:+g} % .. {OVER:+g} %)", head,
             "-" * len(head)]
    for rate in rates:
        proto = trip_plan(rate)
        cells = []
        for block_s in blocks:
            row = [one_case(rig_name, rate, block_s, limit_at(proto, s)[0]) for s in SHARES]
            cases += row
            lo, hi = min(c.margin for c in row), max(c.margin for c in row)
            flag = "" if EARLY <= lo and hi <= OVER else "!"
            cells.append(f"{lo:+6.2f}..{hi:+6.2f}{flag:1s}")
        lines.append(f"{rate:9.3g} " + " ".join(f"{c:>15s}" for c in cells))
    tripped = sum(c.status == "aborted" for c in cases)
    outside = sum(not EARLY <= c.margin <= OVER for c in cases)
    lines.append(f"{len(cases)} runs, {tripped} tripped "
                 f"({', '.join(sorted({c.trip for c in cases if c.trip}))}); "
                 f"overshoot {max(c.margin for c in cases):+.2f} % at most, early margin "
                 f"{min(c.margin for c in cases):+.2f} % at most; "
                 f"{outside} outside the bounds{' (!)' if outside else ''}")
    not_tripped = [c for c in cases if c.status != "aborted"]
    for c in not_tripped:
        lines.append(f"  not tripped: {c.rate:g} /s, {c.block_s:g} s: {c.status} "
                     f"({c.margin:+.2f} %)")
    return "\n".join(lines), cases


def cost_table(rates, blocks=(0.1, 5.0)) -> str:
    """Process time of runs with the limit just above the peak (prediction active) against
    the same runs with the limit far above it (the baseline), best of REPEATS."""
    far = 0.95 * V_RANGE * 2.0             # N: 95 % of what the ±1 V cell measures at 2 N/V
    lines = ["monitor cost (process time; best of %d)" % REPEATS]
    for block_s in blocks:
        base = near = base_obs = near_obs = 0.0
        for rate in rates:
            _, peak = limit_at(trip_plan(rate), 1.0)
            a = min((one_case("sim-3d", rate, block_s, far) for _ in range(REPEATS)),
                    key=lambda c: c.seconds)
            b = min((one_case("sim-3d", rate, block_s, 1.1 * peak) for _ in range(REPEATS)),
                    key=lambda c: c.seconds)
            if a.status != "completed" or b.status != "completed":
                lines.append(f"  {rate:g} /s: a run did not complete ({a.status}, "
                             f"{b.status}): left out")
                continue
            base, near = base + a.seconds, near + b.seconds
            base_obs, near_obs = base_obs + a.observe, near_obs + b.observe
        lines.append(f"  {block_s:g} s blocks, {len(rates)} rates: limit near the peak "
                     f"{near:.2f} s vs far above (baseline) {base:.2f} s: ratio "
                     f"{near / base:.3f}; inside SafetyMonitor.observe "
                     f"{100 * near_obs / near:.1f} % vs {100 * base_obs / base:.1f} %")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="blocks 0.1 and 5 s only, the rates 3e-5, 2e-3 and 1.67e-2 /s")
    args = ap.parse_args(argv)
    rates = SERIAL_RATES if args.quick else RATES
    blocks = (0.1, 5.0) if args.quick else BLOCKS
    with Stopwatch() as watch:
        text, cases = margin_table("sim-3d", rates, blocks)
        print(text, "\n")
        text, serial = margin_table("sim-3d-serial", SERIAL_RATES,
                                    (0.1, 5.0) if args.quick else SERIAL_BLOCKS)
        print(text, "\n")
        print(cost_table(rates))
    print(f"wall time {watch.wall:.0f} s")
    bad = [c for c in cases + serial if not EARLY <= c.margin <= OVER]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
