"""The safety monitor (protocols.engine.safety) judged by the truth, not by the record.

On simulated rigs the tests read what the simulated hardware really did — the stage's true
path (kept whole with ``keep_history``), the packing's force computed on that path on a 1 ms
grid with the SDVES model directly (not through the load cell's chain), the emulator's own
state — and compare it with the limit and with what the run reports. The checks themselves
are tested against hand-computed cases.
"""
from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import models
import protocols
from drivers.errors import MotionError
from drivers.interfaces import StageHealth
from protocols.engine import Runner, RunOptions
from protocols.engine.events import SafeStateStarted
from protocols.engine.limits import CLOSE_CHUNK, STAGE_POLL
from protocols.engine.safety import (
    CommandedMotion,
    FiniteReadings,
    FollowingError,
    LimitTripped,
    MeasurableRange,
    PredictedForce,
    Reading,
    SafetyMonitor,
    StageHealthy,
    StuckReadings,
    TravelWindow,
    UpperLimit,
    frozen_reading_check,
    reads_in_run,
    stuck_run_length,
)
from rigs import build_rig
from rundata.recorder import read_run


def _reading(values, t0=0.0, dt=0.01, quantity="force", **kw):
    values = np.asarray(values, dtype=float)
    return Reading(quantity, t0 + dt * np.arange(values.size), values, **kw)


# ------------------------------------------------------------------------------ the checks
def test_a_nan_or_inf_beside_an_out_of_range_value_is_still_seen():
    """The checks go on at once only when a reading's smallest and largest values hold: a NaN
    makes both NaN and an inf is not finite, so each value is looked at — the value past the
    limit beside them trips, and so does the inf; an empty reading trips nothing."""
    nan_and_over = _reading([0.1, np.nan, 5.0, 0.2])
    assert UpperLimit("max_force", "force", 1.0, magnitude=True).check(nan_and_over).t == \
        pytest.approx(0.02)
    assert UpperLimit("max_force", "force", 1.0).check(_reading([np.nan, -5.0, 3.0])).value \
        == 3.0
    assert MeasurableRange("force", "cell", -2.0, 2.0).check(
        _reading([np.nan, 2.5])).check == "saturated"
    assert FiniteReadings("force", "cell").check(_reading([0.1, np.inf])).check == \
        "sensor_fault"
    assert TravelWindow(0.0, 0.05).check(
        _reading([np.nan, 0.06], quantity="position")).check == "travel"
    empty = _reading([])
    assert empty.extremes == (math.inf, -math.inf)
    for check in (UpperLimit("max_force", "force", 1.0), FiniteReadings("force", "cell"),
                  MeasurableRange("force", "cell", -2.0, 2.0), TravelWindow(0.0, 0.05)):
        assert check.check(empty) is None


def test_the_fast_paths_decide_as_the_sample_by_sample_checks_do():
    """A one-sample reading (a stage poll) and a finite, one-sign force chunk take shortcuts;
    each must give what the sample-by-sample arithmetic gives: the commanded path at one
    time (to the bit), the following-error verdict, a NaN poll's verdict, and the
    predictive trip's memory (the chunk's smallest and largest |force|)."""
    rng = np.random.default_rng(7)
    motion = CommandedMotion(t0=2.0, x0=0.010, target=0.004, velocity=1e-4)
    for t in np.concatenate([rng.uniform(0.0, 80.0, 200), [2.0, 62.0, 1e9]]):
        assert motion.position_at(float(t)) == motion.position(np.array([t]))[0]
    follow = FollowingError(tolerance=1e-5)
    follow.commanded(motion)
    for t, off in ((10.0, 0.9e-5), (10.0, 1.1e-5), (70.0, -1.1e-5)):
        x = motion.position_at(t) + off
        one = follow.check(_reading([x], t0=t, quantity="position"))
        two = follow.check(_reading([x, x], t0=t, dt=0.0, quantity="position"))
        assert (one is None) == (two is None) == (abs(off) <= 1e-5)
    assert follow.check(_reading([np.nan], t0=10.0, quantity="position")) is None
    for values in (rng.uniform(0.2, 0.9, 30), -rng.uniform(0.2, 0.9, 30),
                   rng.uniform(-0.5, 0.9, 30), np.array([0.0, 0.3, 0.0])):
        fast, slow = PredictedForce(1.0, 0.02, 0.1), PredictedForce(1.0, 0.02, 0.1)
        fast.commanded(motion)
        slow.commanded(motion)
        reading = _reading(values, t0=5.0)
        fast._remember(reading.t, reading.values, reading.extremes)
        slow._remember(reading.t, reading.values)
        assert (fast._low_f, fast._level, fast._base) == (slow._low_f, slow._level,
                                                          slow._base)
        assert fast._level == float(np.abs(values).max())


def test_bad_readings_fail_closed_with_a_bounded_tolerance():
    strict = FiniteReadings("force", "load cell")
    assert strict.check(_reading([0.1, 0.2])) is None
    trip = strict.check(_reading([0.1, math.nan, 0.2], t0=5.0))
    assert trip.check == "sensor_fault" and trip.t == pytest.approx(5.01)
    assert "load cell read 1 NaN force value(s) from t = 5.01 s" in trip.message
    lenient = FiniteReadings("force", "load cell", allowed=2)
    assert lenient.check(_reading([0.1, math.nan, 0.2])) is None          # isolated: counted
    assert lenient.check(_reading([0.3, 0.4, math.inf])) is None
    assert lenient.tolerated == 2
    assert lenient.check(_reading([math.nan, 0.5])).check == "sensor_fault"  # two in a row
    assert FiniteReadings("f", "x", allowed=3).check(_reading([1, math.nan, math.nan])) \
        .check == "sensor_fault"
    assert FiniteReadings("f", "x", allowed=1).check(
        _reading([math.nan, 1, math.nan])).check == "sensor_fault"          # 2 > 1 allowed
    with pytest.raises(ValueError, match="from 0 to 100"):
        FiniteReadings("force", "x", allowed=101)


def test_a_reading_at_the_end_of_the_range_is_saturated():
    check = MeasurableRange("force", "cell", -19.98, 19.98)
    assert check.check(_reading([0.0, 19.97])) is None
    trip = check.check(_reading([1.0, 19.98, 25.0], t0=2.0))
    assert trip.check == "saturated" and trip.t == pytest.approx(2.01) and trip.limit == 19.98
    assert "the true force may be anything beyond" in trip.message
    clipped = np.array([False, True])
    assert check.check(_reading([0.0, 1.0], clipped=clipped)).check == "saturated"


def test_limits_on_magnitudes_and_their_names():
    check = UpperLimit("max_force", "force", 0.05, magnitude=True)
    assert check.check(_reading([0.049, -0.049])) is None
    trip = check.check(_reading([0.0, -0.051]))
    assert trip.value == -0.051 and "([limits] max_force)" in trip.message


def _run_length(k: int, n: int, opportunities: float = 1.0) -> int:
    """L with opportunities · p^(L-1) < 1e-9 for p the one-sided 99.9 % Wilson upper bound of
    k equal pairs among n consecutive pairs."""
    z = NormalDist().inv_cdf(0.999)
    q = k / n
    p = (q + z * z / (2 * n) + z * math.sqrt(q * (1 - q) / n + z * z / (4 * n * n))) / \
        (1 + z * z / n)
    return max(5, 1 + math.ceil(math.log(1e-9 / opportunities) / math.log(p)))


def test_the_frozen_reading_run_length_follows_from_the_noise():
    """L from the upper bound of the chance that two consecutive readings are equal: 0 of 24
    pairs gives p = z² / (24 + z²) = 0.2846 (z = 3.0902) and L = 1 + ceil(20.72 / 1.2566)
    = 18; a noise-free signal gives none; coarse readings (equal half of the time) a long
    one or none."""
    assert _run_length(0, 24) == 18
    assert stuck_run_length(np.arange(25.0)) == 18
    rng = np.random.default_rng(1)
    x = rng.integers(0, 10 ** 6, 1000).astype(float)            # practically never equal
    equal = int(np.sum(x[1:] == x[:-1]))
    for n in (1, 3e5):                                          # a run of n readings
        assert stuck_run_length(x, n) == _run_length(equal, 999, n)
    quantised = np.round(rng.normal(0, 0.66, 100))              # sim-3d's cell at rest
    assert stuck_run_length(quantised, 3e5) > 40                # no false alarm in P1
    assert stuck_run_length(np.zeros(1000)) is None              # a noise-free signal
    coarse = rng.integers(0, 2, 1000).astype(float)
    assert stuck_run_length(coarse) is None or stuck_run_length(coarse) > 25


def test_the_frozen_reading_check_spares_a_healthy_coarse_channel():
    """Readings with 2 Pa of noise rounded to 1 Pa repeat with p = sum P(k)^2 = 0.140;
    learnt from 25 of them (the pressure's 0.5 s at 50 S/s), the run length keeps p^(L-1)
    below 1e-9 in all but 0.1 % of windows. (A Laplace estimate, (k + 1) / (n + 2), fails in
    a third of them: a healthy channel tripped "stuck" in the fault campaign.)"""
    noise = NormalDist(0.0, 2.0)
    p_true = sum((noise.cdf(k + 0.5) - noise.cdf(k - 0.5)) ** 2 for k in range(-30, 31))
    assert p_true == pytest.approx(0.1396, abs=1e-4)
    windows = np.round(np.random.default_rng(7).normal(0.0, 2.0, (4000, 25)))
    lengths = [stuck_run_length(w) for w in windows]
    assert None not in lengths
    too_short = sum(p_true ** (n - 1) > 1e-9 for n in lengths)
    assert too_short <= 4


def test_a_freeze_inside_the_noise_samples_is_not_taken_for_a_quiet_sensor():
    """The run length comes from the samples up to their last change; a trailing run already
    that long is a freeze during the samples; a shorter one goes on in the check."""
    live = np.arange(30.0)                                      # 29 pairs, none equal
    assert frozen_reading_check("force", "cell", live, 1.0).run_length == _run_length(0, 29)
    late = np.r_[np.arange(25.0), [24.0, 24.0, 24.0]]           # a run of 4: not yet
    check = frozen_reading_check("force", "cell", late, 1.0)
    assert check.run_length == _run_length(0, 24) == 18         # 25 live readings
    assert check.check(_reading(np.full(13, 24.0))) is None     # the run goes on: 17
    assert check.check(_reading([24.0, 25.0])).check == "stuck"  # 18
    frozen = np.r_[np.arange(25.0), np.full(20, -1.0)]          # 20 equal after 25 live:
    with pytest.raises(LimitTripped, match="its last 20 force readings up to t = 1.1 s") as e:
        frozen_reading_check("force", "cell", frozen, 1.1)      # L = 18 (26 live, 25 pairs)
    assert e.value.trip.check == "stuck" and e.value.trip.t == 1.1
    assert frozen_reading_check("force", "cell", np.zeros(100), 1.0) is None   # no noise
    assert frozen_reading_check("force", "cell", np.arange(19.0), 1.0) is None  # too few


def test_a_whole_protocol_1_raises_no_false_frozen_alarm():
    """Protocol 1 on sim-3d with seed 2 once read 24 equal quantised readings of the resting
    force and tripped as "frozen": the run length now covers every reading of the run."""
    res = Runner(build_rig("sim-3d", seed=2), protocols.standard(1), RunOptions(seed=2)).run()
    assert res.status == "completed", res.reason


def test_a_frozen_reading_trips_across_block_boundaries():
    check = StuckReadings("force", "cell", run_length=6)
    assert check.check(_reading([1, 2, 3, 3, 3])) is None        # a run of 3
    assert check.check(_reading([3, 3])) is None                  # 5
    trip = check.check(_reading([3, 4]))                          # 6
    assert trip.check == "stuck" and "6 times in a row" in trip.message
    check = StuckReadings("force", "cell", run_length=6)
    assert check.check(_reading([1, 2, 2, 2, 2, 2, 2, 3])).check == "stuck"   # inside a block


def test_the_predicted_crossing_is_scheduled_and_never_past_the_motion():
    """A line rising at 1 N/s through 0.9 N at t = 1 s reaches 0.99 N (the stop aims 1 %
    below the limit) at t = 1.09 s: within the 0.15 s horizon the stop is scheduled then; a
    motion that ends at 1.05 s never gets there (after it the force only relaxes)."""
    t = np.arange(0.8, 1.0001, 0.01)
    f = 0.9 + (t - 1.0)
    check = PredictedForce(1.0, horizon=0.15, usual_read=0.1)
    check.commanded(CommandedMotion(0.0, 0.0, 10.0, 1.0))           # moving for 10 s
    trip = check.check(Reading("force", t, f))
    assert trip.check == "predicted_force" and trip.at == pytest.approx(1.09, abs=1e-9)
    check = PredictedForce(1.0, horizon=0.15, usual_read=0.1)
    check.commanded(CommandedMotion(0.0, 0.0, 1.05, 1.0))           # the ramp ends at 1.05 s
    assert check.check(Reading("force", t, f)) is None
    check = PredictedForce(1.0, horizon=0.08, usual_read=0.1)      # next check before it
    check.commanded(CommandedMotion(0.0, 0.0, 10.0, 1.0))
    assert check.check(Reading("force", t, f)) is None


def test_the_quiet_time_bounds_any_power_law_rise():
    """While the plate presses, a force rising as c·(t − t_c)^a needs at least
    τ₂·log₂(L/F) to reach L from F (τ₂: its doubling time); the quiet time is that bound
    (over the rise above the smallest reading since the motion started, with the doubling
    time read at chunk ends) divided by 4 — and for every a it is shorter than the true
    time to half the limit, or the engine's usual read (0.1 s); from half the limit on: 0
    (one block at a time). Still or moving away: infinite; at noise level: the usual read."""
    limit = 10.0
    for a in (1.0, 3.0, 8.0, 40.0):
        check = PredictedForce(limit, horizon=0.02, usual_read=0.1)
        check.commanded(CommandedMotion(0.0, 0.02, 0.03, 1e-4))      # pressing for 100 s
        t_c = 3.0                                                    # contact, unknown
        longest = 0.0
        for k in range(200):                                        # 0.1 s chunks
            t = 0.1 * k + 0.01 * np.arange(1, 11)
            f = 1e-3 + 2.0 * np.maximum(t - t_c, 0.0) ** a / 12.0 ** a   # 2 N at t = 15 s
            check.check(Reading("force", t, f))
            quiet = check.quiet_time()
            level = float(f.max())
            if level >= 0.5 * limit:
                assert quiet == 0.0
                break
            # the true time for the rise to reach half the limit
            rise = (0.5 * limit - 1e-3) * 12.0 ** a / 2.0
            true = t_c + rise ** (1 / a) - float(t[-1])
            assert quiet <= max(true, 0.1), (a, t[-1], quiet, true)    # the usual read
            longest = max(longest, quiet)
        assert longest > 0.2, a                  # and it does allow longer chunks
    noise = PredictedForce(limit, horizon=0.02, usual_read=0.1)
    noise.commanded(CommandedMotion(0.0, 0.02, 0.03, 1e-4))
    rng = np.random.default_rng(0)
    for k in range(50):
        noise.check(Reading("force", 0.1 * k + 0.01 * np.arange(10),
                            4e-4 * rng.standard_normal(10)))
        assert noise.quiet_time() == 0.1     # the usual read: nothing tells when contact comes
    away = PredictedForce(limit, horizon=0.02, usual_read=0.1)
    away.commanded(CommandedMotion(0.0, 0.03, 0.02, 1e-4))          # moving up, away
    away.check(Reading("force", np.arange(10) * 0.01, np.full(10, 3.0)))
    assert away.quiet_time() == math.inf
    still = PredictedForce(limit, horizon=0.02, usual_read=0.1)
    still.commanded(None)
    assert still.quiet_time() == math.inf


def test_long_chunks_only_where_the_force_cannot_reach_the_limit(tmp_path):
    """Protocol 1 on sim-3d (0.16 N peak, 15 N trip): 0.1 s chunks while the plate presses
    with the force at noise level, up to the next stage poll (0.5 s) once the rise is
    measurable, in the hold and the unloading; the same run with a 0.2 N trip reads one
    block (0.02 s) at a time near the peak (and completes: the peak stays below)."""
    sizes: dict[float, list[tuple[float, int]]] = {}
    for limit in (15.0, 0.2):
        rig = build_rig("sim-3d", limits={"max_force": limit})
        seen: list[tuple[float, int]] = []
        read = rig.force.read

        def counting(timeout=10.0, blocks=1, read=read, seen=seen):
            block = read(timeout=timeout, blocks=blocks)
            seen.append((float(block.t[-1]), len(block)))
            return block

        rig.force.read = counting
        res = Runner(rig, protocols.standard(1), RunOptions()).run()
        assert res.status == "completed", res.reason
        sizes[limit] = seen
    t, n = (np.array(x) for x in zip(*sizes[15.0]))
    t = t - t[0]
    assert (n % 2 == 0).all() and n.max() <= 50          # whole blocks of 0.02 s, <= 0.5 s
    assert (n[(t > 1100) & (t < 1990)] == 50).mean() > 0.99            # the hold
    assert (n[(t > 2100) & (t < 2990)] == 50).mean() > 0.99            # the unloading
    assert (n[(t > 10) & (t < 150)] == 10).all()                       # noise level
    assert (n[(t > 600) & (t < 990)] == 50).mean() > 0.9               # a measured rise
    assert len(n) < 0.35 * 30000
    t2, n2 = (np.array(x) for x in zip(*sizes[0.2]))
    t2 = t2 - t2[0]
    assert (n2[(t2 > 980) & (t2 < 1000)] == 2).all()      # 0.15 N > 50 %: one block at a time


def test_stage_faults_and_following_error():
    healthy = StageHealthy("stage")
    ok = StageHealth(servo_on=True)
    assert healthy.check(Reading("stage", np.array([1.0]), np.zeros(1), health=ok)) is None
    fault = MotionError("position error too large", device="stage", code=1024)
    trip = healthy.check(Reading("stage", np.array([2.0]), np.zeros(1),
                                 health=StageHealth(servo_on=False, fault=fault)))
    assert trip.check == "stage_fault" and "MotionError" in trip.message and "1024" in \
        trip.message
    follow = FollowingError(1e-4, acceleration=0.05)
    follow.commanded(CommandedMotion(10.0, 0.020, 0.021, 1e-3))      # 1 mm at 1 mm/s
    assert follow.check(Reading("position", np.array([10.5]), np.array([0.0205]))) is None
    trip = follow.check(Reading("position", np.array([10.5]), np.array([0.0200])))
    assert trip.check == "following_error" and trip.value == pytest.approx(5e-4)


def test_coverage_counts_gaps_and_tails():
    monitor = SafetyMonitor([], {"force": 0.015})
    monitor.watch(["force"], 0.0)
    monitor.observe(_reading(np.zeros(100), t0=0.01))               # 0.01 .. 1.00
    monitor.observe(_reading(np.zeros(100), t0=1.51))               # a 0.5 s gap
    monitor.unwatch(["force"], 3.0)                                  # and a 0.5 s tail
    c = monitor.coverage()["force"]
    assert c.watched == pytest.approx(3.0) and c.samples == 200
    assert [tuple(round(x, 9) for x in g) for g in c.gaps] == [(1.0, 1.51), (2.5, 3.0)]
    assert c.fraction == pytest.approx((1.0 + 0.99) / 3.0, abs=1e-9)
    assert SafetyMonitor.unchecked(monitor.coverage()).check == "unchecked"


# ------------------------------------------------------------------------------ the truth
def _true_force(rig, t0: float, t1: float, dt: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """(t, force N) the packing exerts on the plate's true path from ``t0`` to ``t1`` on a
    ``dt`` grid, with the SDVES model of the rig's [sim] table (the plate above the packing
    until ``t0``)."""
    sim = rig.settings.sim
    t = np.arange(t0, t1, dt)
    u = np.maximum(rig.stage.trajectory.positions(t) - sim.contact_position, 0.0)
    return t, models.sdves_force(t, u, models.preset(sim.params), u_before=0.0)


def _sim3d(limit=0.05, rate=100.0, block=50, **force):
    rig = build_rig("sim-3d", overrides={"force": {"rate": rate, "block_size": block,
                                                   "v_range": 0.2, **force}},
                    limits={"max_force": limit})
    rig.stage.keep_history = True
    return rig


def _ramps(rate: float, holds: list[float], to: float = 0.04):
    """Ramps at ``rate`` (1/s) to ``to`` in len(holds)+1 equal steps, the holds between."""
    steps = len(holds) + 1
    segs = []
    for i in range(steps):
        segs.append(protocols.ramp((i + 1) * to / steps, rate))
        if i < len(holds):
            segs.append(protocols.hold(holds[i]))
    return protocols.strain_protocol("ramps", segs, height=0.08815)


def _check_the_truth(rig, res, limit, out):
    """The run tripped on the force, every watched second was checked, the recorded rows
    have no gap, and the true force stayed within 2 % of the limit (and no more than 3 %
    below it, the early margin)."""
    assert res.status == "aborted" and res.trip.check in ("max_force", "predicted_force"), \
        res.reason
    for q, c in res.summary.coverage.items():
        assert c.fraction == 1.0 and c.gaps == (), (q, c)
    data = read_run(out)
    assert np.diff(data["time"]).max() <= 1.5 / rig.force.rate    # no step ends unread
    t, f = _true_force(rig, float(data["time"][0]) - 1.0, rig.clock.now())
    peak = float(f.max())
    assert peak <= 1.02 * limit, (peak, limit)
    return peak


@pytest.mark.parametrize("rate", [2e-3, 1e-2, 1.67e-2])
@pytest.mark.parametrize("block", [10, 500])
def test_the_true_force_stays_within_2_percent_at_every_rate(tmp_path, rate, block):
    """Protocol-like ramps at the rates of Protocols 1-6 into a 50 mN trip, recording blocks
    of 0.1 s and 5 s: the packing's true force on the stage's true path stays within 2 % of
    the limit, and the trip is never more than 3 % early."""
    limit = 0.05
    rig = _sim3d(limit, block=block)
    res = Runner(rig, _ramps(rate, [1.3, 0.7]), RunOptions(out_dir=tmp_path / "r")).run()
    peak = _check_the_truth(rig, res, limit, tmp_path / "r")
    assert peak >= 0.97 * limit, (peak, limit)


def test_a_force_sampled_too_slowly_for_its_limit_is_said_so(tmp_path):
    """At 5 S/s a force limit acts on samples 0.2 s apart (a fast ramp passes it by 5 % here):
    the run's metadata and its events say what the limit cannot promise; at 20 S/s they do
    not."""
    rig = _sim3d(0.05, rate=5.0, block=1)
    runner = Runner(rig, _ramps(1.56e-2, []), RunOptions(out_dir=tmp_path / "r"))
    runner.run()
    notes = read_run(tmp_path / "r").metadata["safety_notes"]
    assert len(notes) == 1 and "sampled at 5 S/s" in notes[0] and "20 S/s" in notes[0]
    assert any(e.kind == "notice" and e.message == notes[0] for e in runner.events.drain())
    rig = _sim3d(0.05, rate=20.0, block=2)
    Runner(rig, _ramps(1.56e-2, []), RunOptions(out_dir=tmp_path / "q")).run()
    assert read_run(tmp_path / "q").metadata["safety_notes"] == []


def test_a_ramp_that_ends_just_below_the_limit_does_not_trip(tmp_path):
    """The force of a ramp to 2.6 % peaks about 2 % below a limit set there: the prediction
    knows the ramp ends and lets it complete."""
    probe = _sim3d(0.3)
    Runner(probe, _ramps(1e-2, [], to=0.026), RunOptions()).run()
    _, f = _true_force(probe, 0.0, probe.clock.now())
    limit = float(f.max()) / 0.98
    rig = _sim3d(limit)
    res = Runner(rig, _ramps(1e-2, [], to=0.026), RunOptions()).run()
    assert res.status == "completed", res.reason


def test_a_slowly_sampled_fast_ramp_is_stopped_within_2_percent(tmp_path):
    """Found by a random search: at 50 S/s a single ramp at 1.653e-2 /s passed the limit by
    2.1 % when the crossing was predicted 0.1 s (a whole chunk) ahead; close to the limit the
    force is read one block (0.02 s) at a time and the crossing predicted that far."""
    limit = 0.05
    rig = _sim3d(limit, rate=50.0, block=5)
    res = Runner(rig, _ramps(1.653e-2, []), RunOptions(out_dir=tmp_path / "r")).run()
    _check_the_truth(rig, res, limit, tmp_path / "r")


# derandomize: the same 12 examples in every run, so CI is reproducible (a random search of
# 300 examples is in the closing note of issue 29)
@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(rate=st.sampled_from([20.0, 50.0, 100.0, 200.0]),
       block_s=st.sampled_from([0.1, 0.3, 1.0, 2.5, 5.0]),
       strain_rate=st.floats(2e-3, 1.67e-2),
       holds=st.lists(st.floats(0.05, 4.0), min_size=0, max_size=3))
def test_property_every_instant_checked_and_true_overshoot_within_2_percent(
        tmp_path_factory, rate, block_s, strain_rate, holds):
    limit = 0.05
    block = max(1, int(round(block_s * rate)))
    rig = _sim3d(limit, rate=rate, block=block)
    out = tmp_path_factory.mktemp("prop") / "r"
    res = Runner(rig, _ramps(strain_rate, holds), RunOptions(out_dir=out)).run()
    _check_the_truth(rig, res, limit, out)


# ------------------------------------------------------------------------------ bad readings
@pytest.mark.parametrize("kind, check", [("nan", "sensor_fault"), ("stuck", "stuck"),
                                         ("saturate", "saturated")])
def test_force_reading_faults_end_the_run(tmp_path, kind, check):
    """A NaN, a frozen or a saturated force reading during a ramp ends the run (failed for a
    faulty sensor, aborted for a saturated one), naming the sensor and the time."""
    rig = _sim3d(0.3)
    rig.force.faults.inject(kind, at=20.0, count=1)
    res = Runner(rig, _ramps(1e-3, []), RunOptions(out_dir=tmp_path / "r")).run()
    assert res.trip is not None and res.trip.check == check, res.reason
    assert res.trip.t >= 20.0 and res.trip.t - 20.0 < 1.0
    assert res.status == ("aborted" if check == "saturated" else "failed")
    assert "force" in res.reason
    meta = read_run(tmp_path / "r").metadata
    assert meta["trip"]["check"] == check and meta["summary"]["coverage"]["force"]


def test_isolated_nan_readings_may_be_tolerated_and_are_counted(tmp_path):
    rig = build_rig("sim-3d", limits={"bad_samples": 3})
    for at in (30.0, 40.0, 50.0):
        rig.force.faults.inject("nan", at=at, count=1)
    res = Runner(rig, protocols.standard(1, rate=1e-3, hold=20.0),
                 RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "completed", res.reason
    assert res.summary.coverage["force"].bad_samples == 3
    data = read_run(tmp_path / "r")
    assert int(np.isnan(data["force"]).sum()) == 3                   # kept, as they were


@pytest.mark.parametrize("role, kind, check", [("pressure", "nan", "sensor_fault"),
                                               ("pressure", "stuck", "stuck"),
                                               ("pressure", "saturate", "saturated"),
                                               ("strain", "nan", "sensor_fault"),
                                               ("strain", "stuck", "stuck"),
                                               ("strain", "saturate", "saturated")])
def test_stress_rig_reading_faults_end_the_run(tmp_path, role, kind, check):
    rig = build_rig("sim-2d")
    rig.devices[role].faults.inject(kind, at=20.0, count=1)
    res = Runner(rig, protocols.standard(7), RunOptions(out_dir=tmp_path / "r")).run()
    assert res.trip is not None and res.trip.check == check, res.reason
    # a frozen camera takes L equal frames, L from its first 20 frames (19 pairs, none equal)
    # and the run's frames: 29 at 10 Hz, 2.9 s
    frames = _run_length(0, 19, reads_in_run(protocols.standard(7).duration, rig.strain.rate))
    within = frames / rig.strain.rate + 0.05 if (role, kind) == ("strain", "stuck") else 1.0
    assert res.trip.quantity == role and res.trip.t - 20.0 < within
    truth = rig.pressure.true_pressures(np.array([rig.clock.now()]))[0]
    assert abs(truth) <= 0.01 * rig.pressure.pressure_range[1]      # vented


@pytest.mark.parametrize("rig_name, role, at", [("sim-3d", "force", 0.5),
                                                ("sim-2d", "pressure", 0.3)])
def test_a_reading_that_freezes_while_its_noise_is_measured_ends_the_run(rig_name, role, at):
    """A force reading frozen halfway through the tare (0.1 s to 1.1 s), a pressure reading
    frozen in the 0.5 s at 0 Pa before a stress run: the frozen part is not taken for a quiet
    sensor (which would leave the run without a frozen-reading check: it used to complete,
    the limits blind) — the run fails on it."""
    rig = build_rig(rig_name)
    rig.devices[role].faults.inject("stuck", at=at)
    proto = protocols.standard(7) if rig_name == "sim-2d" else _ramps(1e-3, [])
    res = Runner(rig, proto, RunOptions()).run()
    assert res.status == "failed" and res.trip.check == "stuck", res.reason
    # the run length learnt from the few live readings before the freeze is long (about 100
    # for the force's 25 over a run of 10^5 readings): within 2 s of the freeze
    assert res.trip.quantity == role and at < res.trip.t < at + 2.0


@pytest.mark.parametrize("frame_rate, hold", [(10.0, 20.05), (1 / 3.7, 20.0)])
def test_a_stress_run_checks_the_pressure_until_its_last_frame(tmp_path, frame_rate, hold):
    """A protocol whose end falls between two camera frames: the run waits for the frame
    that covers its tail with the pressure read and checked meanwhile — every watched second
    covered and the run completed (the bare wait for that frame used to leave up to a frame
    period unchecked and fail every such run with "unchecked time")."""
    rig = build_rig("sim-2d")
    proto = protocols.standard(7, hold=hold, recovery=hold, frame_rate=frame_rate)
    res = Runner(rig, proto, RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "completed", res.reason
    for q, c in res.summary.coverage.items():
        assert c.gaps == () and c.fraction == pytest.approx(1.0, abs=1e-12), (q, c)
    data = read_run(tmp_path / "r")
    assert data["time"][-1] >= data.metadata["protocol_start"] + proto.duration


def test_a_frozen_pressure_reading_does_not_confirm_the_vent():
    """The pressure reading freezes at about 0 Pa just before the protocol's 10 kPa step: the
    monitor fails the run on it, the vent is commanded — and the safe state says it is not
    confirmed (the frozen reading showed "vented" while the true pressure was kPa)."""
    rig = build_rig("sim-2d")
    rig.pressure.faults.inject("stuck", at=0.45)
    res = Runner(rig, protocols.standard(7), RunOptions()).run()
    assert res.status == "failed" and res.trip.check == "stuck", res.reason
    truth = float(rig.pressure.true_pressures(np.array([rig.clock.now()]))[0])
    assert truth > rig.pressure.vent_tolerance_pa()              # not yet vented in truth
    outcome = next(o for o in res.safe_state if o.device == rig.pressure.name)
    assert not outcome.completed and outcome.confirmed == ()
    assert "vent (setpoint 0 Pa)" in outcome.actions
    assert "pressure safe state incomplete" in res.reason and "cannot be confirmed" in \
        res.reason


def test_a_tolerated_bad_frame_does_not_keep_the_camera_from_its_frozen_check():
    """An isolated NaN frame allowed by ``bad_samples`` among the first 20 frames, then the
    tracker freezes: the frozen-reading check is armed all the same and ends the run."""
    rig = build_rig("sim-2d", limits={"bad_samples": 1})
    rig.strain.faults.inject("nan", at=1.0)
    rig.strain.faults.inject("stuck", at=30.0)
    res = Runner(rig, protocols.standard(7), RunOptions()).run()
    assert res.status == "failed" and res.trip.check == "stuck", res.reason
    frames = _run_length(0, 19, reads_in_run(protocols.standard(7).duration, rig.strain.rate))
    assert res.trip.quantity == "strain" and 30.0 < res.trip.t < 30.05 + frames / rig.strain.rate


def test_a_trip_on_the_first_reading_of_a_stress_run_vents_at_once():
    """The pressure saturated before the protocol (slow 0.25 Hz camera): the first reading
    trips, and the safe state starts right then — the end of the run used to wait for the
    camera's first frame (4 s here), the pressure unread and not vented meanwhile."""
    rig = build_rig("sim-2d")
    rig.pressure.faults.inject("saturate", at=0.3)
    runner = Runner(rig, protocols.standard(7, frame_rate=0.25), RunOptions())
    res = runner.run()
    assert res.status == "aborted" and res.trip.check == "saturated", res.reason
    vent = next(e for e in runner.events.drain() if isinstance(e, SafeStateStarted))
    assert vent.t - res.trip.t < 0.05
    assert all(c.gaps == () for c in res.summary.coverage.values())


# ------------------------------------------------------------------------------ stage faults
_SEGMENT_TIMES = {"approach": None, "ramp": 150.0, "hold": 1500.0, "retract": 2500.0}


@pytest.mark.parametrize("rig_name", ["sim-3d", "sim-3d-serial"])
@pytest.mark.parametrize("segment", list(_SEGMENT_TIMES))
@pytest.mark.parametrize("kind", ["motion_error", "limit_switch"])
def test_a_stage_fault_ends_the_run_within_a_second_naming_the_first_fault(
        tmp_path, rig_name, segment, kind):
    """A motion error or a limit switch at a random time in a ramp, a hold, the unloading
    ramp or the set-up's approach to the contact: the run ends within 1 s of simulated time,
    failed, naming the fault's code — the first fault, not what a later command got."""
    rng = np.random.default_rng(hash((rig_name, segment, kind)) % 2 ** 32)
    rig = build_rig(rig_name)
    # the set-up's move to the contact runs from 1.1 s to 6.2 s of rig time
    at = (rng.uniform(1.5, 5.5) if segment == "approach"
          else _SEGMENT_TIMES[segment] + rng.uniform(0.0, 30.0))
    if rig_name == "sim-3d-serial":
        rig.context.shared["emulators"][0].schedule_fault(kind, at)
    else:
        rig.stage.faults.inject(kind, at=at)
    res = Runner(rig, protocols.standard(1), RunOptions(out_dir=tmp_path / "r")).run()
    rig.close()
    assert res.status == "failed" and res.trip is not None, res.reason
    assert res.trip.check == "stage_fault"
    code = "1024" if kind == "motion_error" else "216"
    assert code in res.reason and "MotionError" in res.reason if code == "1024" else \
        "LimitSwitchError" in res.reason
    assert 0.0 <= res.trip.t - at <= 1.0, (res.trip.t, at)
    stage = next(o for o in res.safe_state if o.device == rig.stage.name)
    assert stage.completed and "recover" in stage.actions


@pytest.mark.parametrize("rate", [2e-3, 1.67e-2])
def test_a_stage_that_stops_following_its_path_is_stopped(tmp_path, rate):
    """The axis jams mid-ramp while the controller reports nothing wrong: the following
    error (measured position against the commanded path) ends the run once it passes the
    default 0.1 mm (plus the trapezoid's lag) — after that tolerance / v plus one stage poll
    (0.5 s) and one block of force (0.02 s)."""
    rig = build_rig("sim-3d")
    rig.stage.faults.inject("stall", at=8.0)
    res = Runner(rig, _ramps(rate, []), RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "failed" and res.trip.check == "following_error", res.reason
    v = rate * 0.08815
    assert res.trip.t - 8.0 <= res.trip.limit / v + STAGE_POLL + CLOSE_CHUNK + 1e-9
    assert res.trip.value > 1e-4
