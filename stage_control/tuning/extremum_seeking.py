"""Extremum seeking on a sampled cost: perturbation, demodulation, projected gradient step (Sec. 5.2).

The thesis leaves the choice of alpha (and the thresholds) to a learning loop
over the repetitive moves of an industrial stage, one that needs no friction
model.  This is the discrete-time perturbation form of extremum seeking.  In
the normalised coordinates ``u`` of :class:`~stage_control.tuning.safe_set.SafeSet`,
at iteration ``k``:

1. *perturbation*: the commanded set is ``u_k = P(u_hat_k + a_i cos(w_i k))``, with
   ``P`` the projection onto safe sets (so every set that reaches the stage is safe);
2. the stage makes a batch of moves with ``u_k`` and returns the cost ``J_k``;
3. *high-pass* (washout): ``J_hp = J_k - m_k``, ``m_{k+1} = m_k + h (J_k - m_k)``,
   ``m_0 = J_0``, so a slow change of the cost level (friction drift) is not read
   as a gradient;
4. *demodulation*: ``g_i = J_hp d_i / (a_i^2 c_i)`` with ``d_i = u_k,i - u_hat_k,i``
   the perturbation actually applied after projection and ``c_i`` the mean of
   ``cos^2(w_i k)`` (1 for ``w = pi``, the alternating square wave; 1/2 otherwise);
5. *gradient step*: ``u_hat_{k+1} = Pbox(u_hat_k - clip(gamma g, -s_max, s_max))``,
   where ``Pbox`` keeps ``u_hat`` at least ``a_i`` inside [0, 1].

Gains and their meaning (all in normalised units, a full bound range = 1):

* ``amplitude`` ``a``: perturbation, 0.1 by default (10 % of the range);
* ``gain`` ``gamma``: step per unit of estimated gradient, in 1 / (cost unit); 0.002 by
  default, so that the batch-to-batch scatter of a settling cost (a few tenths of a
  second) moves ``u_hat`` by only about 0.01, while a cliff (seconds) takes a full step;
* ``max_step`` ``s_max``: the largest move of ``u_hat`` per iteration (0.05); the cost of a
  stage with friction is a staircase in alpha (plateaus where the stick
  sequence is the same, cliffs where it changes), so the raw gradient estimate
  at a cliff is huge and is clipped, and on a plateau it is zero;
* ``washout`` ``h`` in (0, 1]: the high-pass's forgetting factor (0.5).

Frequencies: parameter ``i`` uses ``w_i = pi * FREQUENCIES[i]``; the first is the
square wave (the most informative dither for one parameter), the others are
chosen so that no ``w_i`` equals a sum, difference or double of two others,
which keeps the curvature terms of one parameter out of another's gradient.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stage_control.tuning.safe_set import SafeSet

#: perturbation frequencies in units of pi rad per iteration, one per tuned parameter
FREQUENCIES = (1.0, 0.72, 0.46, 0.31, 0.19)


@dataclass(frozen=True)
class SeekerGains:
    """The documented gains of :class:`ExtremumSeeker` (normalised units, see the module docstring)."""

    amplitude: float = 0.1
    gain: float = 0.002
    max_step: float = 0.05
    washout: float = 0.5

    def __post_init__(self) -> None:
        problems = []
        if not (math.isfinite(self.amplitude) and 0.0 < self.amplitude < 0.5):
            problems.append(f"amplitude={self.amplitude!r} is outside the allowed range (0, 0.5)")
        if not (math.isfinite(self.gain) and self.gain > 0.0):
            problems.append(f"gain={self.gain!r} is outside the allowed range (0, inf)")
        if not (math.isfinite(self.max_step) and 0.0 < self.max_step <= 1.0):
            problems.append(f"max_step={self.max_step!r} is outside the allowed range (0, 1]")
        if not (math.isfinite(self.washout) and 0.0 < self.washout <= 1.0):
            problems.append(f"washout={self.washout!r} is outside the allowed range (0, 1]")
        if problems:
            raise ValueError("; ".join(problems))


class ExtremumSeeker:
    """The update law: call :meth:`command` for the set to run, then :meth:`update` with its cost.

    ``start`` is the initial estimate (a dict over the safe set's names); it is
    moved inside the box by the perturbation amplitude and projected to safety.
    """

    def __init__(self, safe_set: SafeSet, start: dict, gains: SeekerGains = SeekerGains()):
        if len(safe_set.names) > len(FREQUENCIES):
            raise ValueError(f"at most {len(FREQUENCIES)} parameters can be tuned at once")
        self.safe_set = safe_set
        self.gains = gains
        self.iteration = 0
        self.estimate = self._inside(safe_set.to_unit({**safe_set.anchor, **start}))
        self._mean: float | None = None
        self._commanded: np.ndarray | None = None

    @property
    def frequencies(self) -> np.ndarray:
        """``w_i`` in rad per iteration."""
        return math.pi * np.array(FREQUENCIES[:len(self.safe_set.names)])

    def _inside(self, unit: np.ndarray) -> np.ndarray:
        """``unit`` kept ``amplitude`` inside [0, 1], then projected to a safe point."""
        a = self.gains.amplitude
        return self.safe_set.project(np.clip(unit, a, 1.0 - a))

    def estimate_set(self) -> dict:
        """The current estimate ``u_hat`` as parameter values."""
        return self.safe_set.from_unit(self.estimate)

    def command(self) -> dict:
        """The set to run at this iteration: the estimate plus the perturbation, projected (always safe)."""
        dither = self.gains.amplitude * np.cos(self.frequencies * self.iteration)
        self._commanded = self.safe_set.project(self.estimate + dither)
        return self.safe_set.from_unit(self._commanded)

    def update(self, cost: float) -> dict:
        """Take the cost of the commanded set's moves; returns the new estimate.

        A non-finite cost is refused with ``ValueError`` and changes nothing.
        """
        if self._commanded is None:
            raise RuntimeError("update() before command()")
        if not math.isfinite(cost):
            raise ValueError(f"cost={cost!r}: must be finite")
        cost = float(cost)
        mean = cost if self._mean is None else self._mean
        high_passed = cost - mean
        self._mean = mean + self.gains.washout * (cost - mean)
        applied = self._commanded - self.estimate
        omega = self.frequencies
        square = np.isclose(omega, math.pi)
        mean_square = np.where(square, 1.0, 0.5)
        a = self.gains.amplitude
        gradient = high_passed * applied / (a * a * mean_square)
        step = np.clip(self.gains.gain * gradient, -self.gains.max_step, self.gains.max_step)
        self.estimate = self._inside(self.estimate - step)
        self.iteration += 1
        self._commanded = None
        return self.estimate_set()
