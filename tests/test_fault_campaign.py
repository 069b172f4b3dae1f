"""The seeded fault and safety campaign of ``benchmarks/bench_faults.py`` as a slow test: 160
runs over sim-3d, sim-3d-serial and sim-2d (the benchmark's default is 600), with recording
blocks of 0.1 to 5 s, the strain rates of Protocols 1-6, force limits below most runs' true
peak, and NaN bursts, frozen and saturated readings, stage faults (simulated and scheduled on
the C-863 emulator) and device faults at random times. Each run is judged by the simulated
hardware's truth: no hang, a truthful status, strict-JSON metadata, readable data, no false
"safe", no unchecked time, no true force above the limit by more than 2 %, no blind run, stage
faults ended within 1 s naming the first, no non-finite value outside the faulty sensor's."""
from __future__ import annotations

import pytest

from benchmarks.bench_faults import campaign, table


@pytest.mark.slow
def test_fault_and_safety_campaign_has_no_violation():
    checks = campaign(160, seed=7)
    assert sum(len(c.faults) for c in checks) > 160          # faults were really injected
    assert {c.status for c in checks} >= {"completed", "failed", "aborted"}
    trips = {c.trip for c in checks}
    assert trips & {"max_force", "predicted_force"}             # the limits were reached
    assert trips >= {"stage_fault", "stuck", "saturated", "sensor_fault"}, trips
    assert any(label.startswith("emulator:") for c in checks for label, _ in c.detected)
    assert not [c for c in checks if c.violations], table(checks)
