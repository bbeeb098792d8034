"""The 4th-order reference against finite differences; the settling metrics on synthetic signals."""
import math

import numpy as np
import pytest

from stage_control.metrics import compute_metrics, limit_cycle, settling_time, stick_phases
from stage_control.reference import FourthOrderReference, MotionLimits, StepReference, make_reference

LIMITS = MotionLimits(velocity=1.0e-3, acceleration=1.0e-2, jerk=1.0, snap=100.0)


@pytest.mark.parametrize("distance", [5.0e-3, 1.0e-6, -2.0e-4])
def test_fourth_order_profile_respects_the_bounds_by_finite_differences(distance):
    ref = FourthOrderReference(0.1, 0.1 + distance, LIMITS, start_time=0.2)
    dt = ref.duration / 20000.0
    t = np.arange(-50, 20050) * dt + ref.start_time
    states = np.array([ref.derivatives(ti) for ti in t])      # p, v, a, j, snap
    bounds = (LIMITS.velocity, LIMITS.acceleration, LIMITS.jerk, LIMITS.snap)
    slack = 1.0 + 1e-3
    for order, bound in enumerate(bounds):
        # each derivative, by the finite difference of the one below it, within its bound
        difference = np.diff(states[:, order]) / dt
        assert np.max(np.abs(difference)) <= bound * slack, order
        assert np.max(np.abs(states[:, order + 1])) <= bound * slack, order
        # and the difference is what the profile reports (away from the snap jumps)
        midpoint = 0.5 * (states[1:, order + 1] + states[:-1, order + 1])
        mismatch = np.abs(difference - midpoint)
        assert np.percentile(mismatch, 99) <= 1e-3 * bound, order
    assert states[0, 0] == pytest.approx(0.1) and states[-1, 0] == pytest.approx(0.1 + distance)


def test_fourth_order_profile_reaches_the_target_at_end_time_and_is_monotone():
    ref = FourthOrderReference(0.0, 2.0e-3, LIMITS)
    t1, t2, t3, t4 = ref.phase_lengths
    assert ref.end_time == pytest.approx(t1 + t2 + t3 + t4)
    assert ref.derivatives(ref.end_time) == (2.0e-3, 0.0, 0.0, 0.0, 0.0)
    p, v, a, j, _ = ref.derivatives(ref.end_time - 1e-9)
    assert p == pytest.approx(2.0e-3, abs=1e-12) and abs(v) < 1e-9 and abs(a) < 1e-6
    positions = [ref.sample(t).position for t in np.linspace(0.0, ref.end_time, 3000)]
    assert all(b >= a for a, b in zip(positions, positions[1:]))
    # a long move cruises at the velocity bound
    assert ref.sample(0.5 * ref.end_time).velocity == pytest.approx(LIMITS.velocity)


def test_fourth_order_profile_is_smooth_up_to_jerk():
    ref = FourthOrderReference(0.0, 1.0e-3, LIMITS)
    breakpoints = [0.0] + list(ref._breakpoints)
    scale = (1.0e-3, LIMITS.velocity, LIMITS.acceleration, LIMITS.jerk)
    eps = 1e-10
    for b in breakpoints[1:-1]:
        left = ref.derivatives(b - eps)[:4]
        right = ref.derivatives(b + eps)[:4]
        for lo, hi, s in zip(left, right, scale):
            assert abs(lo - hi) <= 1e-6 * s


def test_step_reference_and_factory():
    step = make_reference("step", 0.0, 1.0, start_time=0.5)
    assert isinstance(step, StepReference) and step.end_time == 0.5
    assert step.sample(0.49).position == 0.0 and step.sample(0.5).position == 1.0
    assert step.sample(0.7).velocity == 0.0
    with pytest.raises(ValueError, match="reference"):
        make_reference("ramp", 0.0, 1.0)
    with pytest.raises(ValueError, match="jerk"):
        FourthOrderReference(0.0, 1.0, MotionLimits(jerk=0.0))


# -- metrics ----------------------------------------------------------------------------

def test_settling_time_is_the_last_entry_into_the_band_after_the_reference():
    t = np.arange(0.0, 10.0, 1e-3)
    error = 1e-6 * np.exp(-t)
    band = 1e-8
    expected = math.log(1e-6 / band)
    assert settling_time(t, error, 0.0, band, dwell=0.5) == pytest.approx(expected, abs=2e-3)
    assert settling_time(t, error, 1.0, band, dwell=0.5) == pytest.approx(expected - 1.0, abs=2e-3)
    # not enough dwell before the end of the run
    assert settling_time(t, error, 0.0, band, dwell=10.0 - expected + 0.1) is None
    # a late excursion out of the band moves the entry
    bumped = error.copy()
    bumped[(t > 7.0) & (t < 7.2)] = 2e-8
    assert settling_time(t, bumped, 0.0, band, dwell=0.5) == pytest.approx(7.2, abs=2e-3)
    # never left: zero
    assert settling_time(t, 0.0 * t, 2.0, band, dwell=0.5) == 0.0


def test_overshoot_resets_and_final_error():
    t = np.arange(0.0, 5.0, 1e-3)
    target = 1.0e-3
    measured = target * (1.0 - np.exp(-2.0 * t) * np.cos(6.0 * t))
    m = compute_metrics(t, measured, target, 0.0, 0.0, band=1e-6, dwell=0.2, resets=3, switches=1)
    assert m.overshoot_m == pytest.approx(np.max(measured - target))
    assert m.overshoot_m > 0.0 and m.resets == 3 and m.switches == 1
    assert m.final_error_m == pytest.approx(measured[-1] - target)
    down = compute_metrics(t, -measured, -target, 0.0, 0.0, band=1e-6)
    assert down.overshoot_m == pytest.approx(m.overshoot_m)


def test_stick_phases_count_flat_runs():
    t = np.arange(0.0, 3.0, 1e-3)
    y = np.floor(t / 0.5) * 1e-9          # six flat runs of 0.5 s
    y[t > 2.9] += np.arange(np.sum(t > 2.9)) * 1e-9   # moving at the end
    count, total = stick_phases(t, y, start_time=0.0, min_duration=0.1)
    assert count == 6
    assert total == pytest.approx(5 * 0.5 + 0.4, abs=5e-3)
    assert stick_phases(t, y, start_time=1.2, min_duration=0.1)[0] == 4


def test_periodic_stick_slip_is_a_limit_cycle_with_its_amplitude_and_period():
    t = np.arange(0.0, 40.0, 1e-3)
    amplitude, period = 3.0e-8, 4.0
    error = amplitude * np.sign(np.sin(2 * np.pi * t / period))   # stick-slip: flat, then jump
    flag, amp, per = limit_cycle(t, error, 0.0, band=1e-8)
    assert flag
    assert amp == pytest.approx(amplitude, rel=1e-6)
    assert per == pytest.approx(period, rel=1e-3)
    sine = amplitude * np.sin(2 * np.pi * t / period)
    flag, amp, per = limit_cycle(t, sine, 0.0, band=1e-8)
    assert flag and amp == pytest.approx(amplitude, rel=1e-3) and per == pytest.approx(period, rel=1e-3)


def test_decaying_oscillation_is_not_a_limit_cycle():
    t = np.arange(0.0, 40.0, 1e-3)
    error = 1e-6 * np.exp(-0.3 * t) * np.sin(2 * np.pi * t / 3.0)
    assert limit_cycle(t, error, 0.0, band=1e-9) == (False, None, None)
    # nor is a slowing one whose period keeps growing
    growing = 1e-7 * np.sin(2 * np.pi * np.log1p(t) * 3.0)
    assert not limit_cycle(t, growing, 0.0, band=1e-9)[0]
    # nor one that stopped long ago
    stopped = np.where(t < 20.0, 1e-7 * np.sin(2 * np.pi * t / 3.0), 5e-8)
    assert not limit_cycle(t, stopped, 0.0, band=1e-9)[0]


def test_compute_metrics_rejects_a_bad_band():
    with pytest.raises(ValueError, match="band"):
        compute_metrics([0.0, 1.0], [0.0, 0.0], 0.0, 0.0, 0.0, band=0.0)
