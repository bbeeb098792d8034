"""The robust settling cost of a batch of moves, so that a reliable set beats a lucky one.

Per move ``j`` the *cost time* is its settled-for-good time
(:func:`stage_control.metrics.settling_time`: last entry into the band, held to
the end of the window for at least the dwell) or, for a move not settled in
the window, ``window + unsettled_penalty`` seconds.  The batch cost is

    J = Q_q(cost times) + burst_penalty * (consecutive-reset episodes per move),

with ``Q_q`` the ``q``-quantile (linear interpolation between order statistics,
numpy's default) and an episode two or more resets less than ``burst_gap``
apart (:func:`stage_control.metrics.consecutive_reset_episodes`; the elastic
overshoot after a large reset, Sec. 3.5.3).  Seconds throughout.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CostSpec:
    """Weights of :func:`batch_cost`: quantile in (0, 1], penalties in s."""

    quantile: float = 0.9
    unsettled_penalty_s: float = 5.0
    burst_penalty_s: float = 0.2
    burst_gap_s: float = 0.05

    def __post_init__(self) -> None:
        problems = []
        if not (math.isfinite(self.quantile) and 0.0 < self.quantile <= 1.0):
            problems.append(f"quantile={self.quantile!r} is outside the allowed range (0, 1]")
        for name in ("unsettled_penalty_s", "burst_penalty_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                problems.append(f"{name}={value!r} is outside the allowed range [0, inf) s")
        if not (math.isfinite(self.burst_gap_s) and self.burst_gap_s > 0.0):
            problems.append(f"burst_gap_s={self.burst_gap_s!r} is outside the allowed range (0, inf) s")
        if problems:
            raise ValueError("; ".join(problems))


def cost_times(settling_times, window_s: float, unsettled_penalty_s: float) -> np.ndarray:
    """Each move's settling time (s), or ``window_s + unsettled_penalty_s`` where it is ``None``."""
    return np.array([window_s + unsettled_penalty_s if t is None else float(t) for t in settling_times])


def batch_cost(settling_times, episodes, window_s: float, spec: CostSpec = CostSpec()) -> float:
    """``J`` of the module docstring for one batch of moves (s)."""
    times = cost_times(settling_times, window_s, spec.unsettled_penalty_s)
    if times.size == 0:
        raise ValueError("batch_cost: no moves")
    return float(np.quantile(times, spec.quantile) + spec.burst_penalty_s * np.mean(episodes))
