"""Force-limit trip latency and overshoot on ``sim-3d-serial`` (issue 16).

The real C-863 driver talks to the emulator over the pseudo-terminal; the simulated load cell
reads the packing at the emulator's true plate position. Protocol 3 (one cycle, 2e-3 /s, the
fastest protocol rate of Table I) runs against ``max_force`` = 50 mN, noise-free and on the
±0.2 V range so that the recorded force is the packing's force. Measured per case:

- rig time from the first recorded force sample beyond the limit to the stop byte (``#24``)
  arriving at the emulator (negative or "-" when the runner stopped *ahead* of the crossing,
  on its prediction);
- wall time from the force read that triggered the trip returning to that byte on the wire
  (the engine's own processing latency);
- the overshoot: the largest recorded force beyond the limit, in % of the limit;

Cases: the default DAQ rate of the rig (100 S/s, 0.5 s blocks), the same with 5 s blocks, and
250 kS/s (0.5 s blocks), each with the
runner as it is (force checked every ``TRIP_CHUNK`` s with the crossing prediction) and, as
the baseline measured in the same run, with the check at the end of each recording block
only (how the runner worked before).

Usage: python benchmarks/bench_trip.py
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import protocols  # noqa: E402
import protocols.engine as runner_mod  # noqa: E402
from drivers.pi_c863 import CTRL_STOP  # noqa: E402
from rigs import build_rig  # noqa: E402
from rundata.recorder import read_run  # noqa: E402
from protocols.engine import RunOptions, Runner  # noqa: E402

LIMIT = 0.05  # N


def _block_end_only(self, chunk, max_force):  # the baseline: reactive check, no prediction
    peak = float(np.max(np.abs(chunk.values)))
    return f"force {peak:.4g} N > limit {max_force:.4g} N" if peak > max_force else ""


def one_case(rate: float, block: int, baseline: bool) -> dict:
    rig = build_rig("sim-3d-serial", overrides={"force": {"rate": rate, "block_size": block,
                                                          "noise": 0.0, "v_range": 0.2}},
                    limits={"max_force": LIMIT})
    emulator = rig.context.shared["emulators"][0]
    clock = rig.clock
    wire: list[tuple[float, float]] = []
    reads: list[float] = []
    feed = emulator.model.feed

    def watching_feed(data, now):
        if CTRL_STOP in data and not wire:
            wire.append((clock.now(), time.monotonic()))
        return feed(data, now)
    emulator.model.feed = watching_feed
    read = rig.force.read

    def timed_read(timeout=10.0):
        block_ = read(timeout)
        reads.append(time.monotonic())
        return block_
    rig.force.read = timed_read

    saved = runner_mod.TRIP_CHUNK, Runner._force_trip
    if baseline:
        runner_mod.TRIP_CHUNK = block / rate
        Runner._force_trip = _block_end_only
    try:
        with tempfile.TemporaryDirectory() as tmp:
            proto = protocols.standard(3, cycles=1)
            res = Runner(rig, proto, RunOptions(out_dir=Path(tmp) / "r")).run()
            data = read_run(Path(tmp) / "r")
            t, f = data["time"], data["force"]
    finally:
        runner_mod.TRIP_CHUNK, Runner._force_trip = saved
        t_stop = wire[0][0] if wire else float("nan")
        rig.close()
    beyond = np.nonzero(f > LIMIT)[0]
    t_cross = float(t[beyond[0]]) if beyond.size else None
    wall = (wire[0][1] - max(r for r in reads if r <= wire[0][1])) if wire and reads else None
    return {"rate": rate, "block": block, "baseline": baseline, "status": res.status,
            "reason": res.reason, "latency": None if t_cross is None else t_stop - t_cross,
            "wall": wall, "overshoot": 100.0 * (float(f.max()) - LIMIT) / LIMIT}


def main() -> int:
    cases = [(100.0, 50), (100.0, 500), (250e3, 125_000)]
    print(f"Protocol 3 (2e-3 /s) on sim-3d-serial, max_force {LIMIT * 1e3:g} mN, "
          f"TRIP_CHUNK {runner_mod.TRIP_CHUNK} s")
    head = (f"{'rate S/s':>9s} {'block':>7s} {'check':>10s} {'cross→#24 (rig s)':>18s} "
            f"{'read→#24 (wall ms)':>19s} {'overshoot %':>11s}  trip")
    print(head)
    print("-" * len(head))
    results = {}
    for rate, block in cases:
        for baseline in (True, False):
            r = one_case(rate, block, baseline)
            results[(rate, block, baseline)] = r
            lat = "-" if r["latency"] is None else f"{r['latency']:.4f}"
            wall = "-" if r["wall"] is None else f"{1e3 * r['wall']:.2f}"
            print(f"{rate:9.0f} {block:7d} {'block end' if baseline else 'chunks':>10s} "
                  f"{lat:>18s} {wall:>19s} {r['overshoot']:11.2f}  {r['reason'][14:70]}")
    for rate, block in cases:
        new, old = results[(rate, block, False)], results[(rate, block, True)]
        print(f"{rate:.0f} S/s, {block} samples/block: overshoot {old['overshoot']:.2f} % → {new['overshoot']:.2f} % "
              f"of the limit (bound 2 %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
