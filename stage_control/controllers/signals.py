"""Signals a sampled controller derives from quantised encoder readings.

* Velocity: the first difference of the position over a window of ``N``
  samples, ``v_k = (y_k - y_{k-N}) / (N Ts)`` (a moving average of the one-step
  differences).  Being a finite impulse response it is *exactly zero* once the
  encoder has not changed for ``N`` samples, which is how the reset and switch
  logic see stick (``phi v <= 0`` in 3.13b, ``x2' = 0`` in 4.20a).
* Stick velocity (the ``v`` of the reset strategies' jump and flow sets,
  ``phi v <= 0`` in 3.13b): a count-interval estimate.  When the reading
  changes, the velocity is the change divided by the time since the previous
  change; between changes it keeps that value, and it reads zero only once the
  encoder has not counted for both the stick time ``T_st`` (``stick_time``, at
  least one sample) and twice the interval that ended at the last change (the
  carriage is then at least twice as slow as over its last count, or stopped).
  A one-sample difference reads zero whenever the carriage moves less than one
  count in a sample, so at a fast sample rate it reports stick while the
  carriage still slides (below ``q / Ts``, 10 um/s for 1 nm counts at 10 kHz)
  and the reset count grows with the sample rate (single_mass, alpha = 1:
  16, 34, 85, 257 resets at 1, 2, 5, 10 kHz).  Both conditions of this rule are
  times, not sample counts, so the test means the same at every sample rate
  (17 resets at each of those rates, as in continuous-time references).
* Acceleration: the second difference ``(y_k - 2 y_{k-1} + y_{k-2}) / Ts^2``,
  centred on the previous sample (motor side, for 4.19).
* Derivative filter: optional first-order low-pass on the D term,
  ``d_k = d_{k-1} + Ts / (tau + Ts) (raw_k - d_{k-1})`` (backward Euler);
  ``tau = 0`` passes the raw term.
"""
from __future__ import annotations

from collections import deque

from stage_control.controllers.laws import (
    count_interval_velocity, difference_velocity, low_pass, second_difference, stick_hold_samples)
from stage_sim.compiled import python_twin

_difference_velocity, _second_difference, _low_pass = (
    python_twin(difference_velocity), python_twin(second_difference), python_twin(low_pass))
_count_interval_velocity, _stick_hold_samples = (
    python_twin(count_interval_velocity), python_twin(stick_hold_samples))


class DifferenceVelocity:
    """Windowed first difference of a sampled position (m -> m/s)."""

    def __init__(self, sample_time: float, window: int = 1) -> None:
        self.sample_time = sample_time
        self.window = window
        self._history: deque[float] = deque(maxlen=window + 1)

    def reset(self) -> None:
        """Forget the history (the next estimate is zero)."""
        self._history.clear()

    def update(self, position: float) -> float:
        """Add a sample and return the velocity estimate."""
        self._history.append(position)
        return _difference_velocity(self._history[-1], self._history[0], len(self._history) - 1,
                                   self.sample_time)


class CountIntervalVelocity:
    """The stick test's velocity estimate (m -> m/s): count interval, zero after ``stick_time`` (s)."""

    def __init__(self, sample_time: float, stick_time: float) -> None:
        self.sample_time = sample_time
        self.hold_samples = _stick_hold_samples(stick_time, sample_time)
        self.reset()

    def reset(self) -> None:
        """Forget the history (the next estimate is zero)."""
        self._changed_at, self._held, self._unchanged, self._interval = 0.0, 0.0, -1, 0

    def update(self, position: float) -> float:
        """Add a sample and return the velocity estimate."""
        velocity, self._changed_at, self._held, self._unchanged, self._interval = (
            _count_interval_velocity(position, self._changed_at, self._held, self._unchanged,
                                     self._interval, self.hold_samples, self.sample_time))
        return velocity


class SecondDifference:
    """Second difference of a sampled position (m -> m/s^2), centred one sample back."""

    def __init__(self, sample_time: float) -> None:
        self.sample_time = sample_time
        self._history: deque[float] = deque(maxlen=3)

    def reset(self) -> None:
        """Forget the history."""
        self._history.clear()

    def update(self, position: float) -> float | None:
        """Add a sample; ``None`` until three samples are known."""
        self._history.append(position)
        if len(self._history) < 3:
            return None
        return _second_difference(*self._history, self.sample_time)


class FirstOrderLowPass:
    """Backward-Euler first-order low-pass with time constant ``tau`` (s)."""

    def __init__(self, sample_time: float, tau: float) -> None:
        self.gain = sample_time / (tau + sample_time)
        self.value: float | None = None

    def reset(self) -> None:
        """Start again from the next input."""
        self.value = None

    def update(self, raw: float) -> float:
        """Filter one sample."""
        self.value = raw if self.value is None else _low_pass(self.value, raw, self.gain)
        return self.value
