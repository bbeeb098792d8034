"""The controllers' arithmetic as small compiled functions, shared by the classes and the kernel.

The controller classes (:mod:`stage_control.controllers.pid` and its
subclasses, run per sample by the controller node) and the closed-loop lane
kernel (:mod:`stage_control.closed_loop`) call these same functions, so every
equation of the control laws is written once.  The reset controller's flow
map, jump map, flow set and jump set are in :mod:`~stage_control.controllers.reset_pid`,
the switching test of (4.20) in :mod:`~stage_control.controllers.switched`.
"""
from __future__ import annotations

import math

from stage_sim.compiled import kernel_piece

from stage_control.controllers.config import ANTIWINDUP

#: anti-windup strategies by number, in the order of :data:`ANTIWINDUP`
NO_ANTIWINDUP, CLAMPING, BACK_CALCULATION, CONDITIONAL_INTEGRATION = range(len(ANTIWINDUP))


@kernel_piece
def saturate(value, limit):
    """``value`` clipped to ``[-limit, limit]`` (N; ``limit`` may be inf)."""
    return min(max(value, -limit), limit)


@kernel_piece
def integral_flow(integral, rate, proportional, derivative, force, unsaturated, sample_time,
                  antiwindup, tracking_time, output_limit, integral_limit):
    """The integral term (N) after one sample of flow ``i' = rate`` (forward Euler, 3.7/4.3).

    ``antiwindup`` is the index of the strategy in :data:`ANTIWINDUP`:
    back-calculation adds ``(u - u_unsat) / T_t`` to the rate; conditional
    integration stops while saturated and the rate drives further into
    saturation; clamping keeps ``p + i + d`` within the output limit.  The
    integral limit clamps the result in every strategy.

    Back-calculation moves the unsaturated output towards the limit by the
    fraction ``Ts / T_t`` of the excess per sample; a tracking time shorter than
    one sample would overshoot the limit (by more than the excess once
    ``T_t < Ts / 2``, so the integral term would grow from sample to sample, to
    infinity for a ``T_t`` near 0).  The fraction is therefore capped at 1: a
    ``T_t`` below ``Ts`` acts as ``T_t = Ts``, which brings the output to the limit
    in one sample.
    """
    correction = 0.0
    if antiwindup == BACK_CALCULATION:
        correction = min(sample_time / tracking_time, 1.0) * (force - unsaturated)
    elif antiwindup == CONDITIONAL_INTEGRATION and force != unsaturated and rate * unsaturated > 0.0:
        rate = 0.0
    value = integral + sample_time * rate + correction
    if antiwindup == CLAMPING:
        rest = proportional + derivative
        value = min(max(value, -output_limit - rest), output_limit - rest)
    return saturate(value, integral_limit)


@kernel_piece
def difference_velocity(newest, oldest, span, sample_time):
    """Windowed first difference ``(y_k - y_(k-N)) / (N Ts)`` (m/s); 0 before a second sample."""
    if span == 0:
        return 0.0
    return (newest - oldest) / (span * sample_time)


@kernel_piece
def second_difference(oldest, middle, newest, sample_time):
    """``(y_(k-2) - 2 y_(k-1) + y_k) / Ts^2`` (m/s^2), centred on the previous sample."""
    return (newest - 2.0 * middle + oldest) / (sample_time * sample_time)


@kernel_piece
def low_pass(previous, raw, gain):
    """One backward-Euler step of the first-order derivative filter, ``gain = Ts / (tau + Ts)``."""
    if gain == 1.0:
        return raw
    return previous + gain * (raw - previous)


@kernel_piece
def stick_hold_samples(stick_time, sample_time):
    """Samples without a count change after which the stick test reads zero velocity (>= 1)."""
    return max(1, int(math.ceil(stick_time / sample_time - 1.0e-9)))


@kernel_piece
def count_interval_velocity(position, changed_at, held_velocity, unchanged, interval, hold_samples,
                            sample_time):
    """One sample of the stick test's velocity estimate (see :mod:`~stage_control.controllers.signals`).

    The state is ``(changed_at, held_velocity, unchanged, interval)``: the
    reading (m) at the last count change, the velocity (m/s) measured over the
    interval that ended there, the samples since (-1 before the first sample)
    and the length of that interval (samples).  The estimate reads zero once
    the samples since the last change reach ``hold_samples`` and twice the last
    interval.  Returns ``(velocity, changed_at, held_velocity, unchanged, interval)``.
    """
    if unchanged < 0:
        return 0.0, position, 0.0, 0, 0
    elapsed = unchanged + 1
    if position != changed_at:
        rate = (position - changed_at) / (elapsed * sample_time)
        return rate, position, rate, 0, elapsed
    if elapsed >= hold_samples and elapsed >= 2 * interval:
        return 0.0, changed_at, held_velocity, elapsed, interval
    return held_velocity, changed_at, held_velocity, elapsed, interval
