"""Signals a sampled controller derives from quantised encoder readings.

* Velocity: the first difference of the position over a window of ``N``
  samples, ``v_k = (y_k - y_{k-N}) / (N Ts)`` (a moving average of the one-step
  differences).  Being a finite impulse response it is *exactly zero* once the
  encoder has not changed for ``N`` samples, which is how the reset and switch
  logic see stick (``phi v <= 0`` in 3.13b, ``x2' = 0`` in 4.20a).
* Acceleration: the second difference ``(y_k - 2 y_{k-1} + y_{k-2}) / Ts^2``,
  centred on the previous sample (motor side, for 4.19).
* Derivative filter: optional first-order low-pass on the D term,
  ``d_k = d_{k-1} + Ts / (tau + Ts) (raw_k - d_{k-1})`` (backward Euler);
  ``tau = 0`` passes the raw term.
"""
from __future__ import annotations

from collections import deque

from stage_control.controllers.laws import difference_velocity, low_pass, second_difference
from stage_sim.compiled import python_twin

_difference_velocity, _second_difference, _low_pass = (
    python_twin(difference_velocity), python_twin(second_difference), python_twin(low_pass))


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
