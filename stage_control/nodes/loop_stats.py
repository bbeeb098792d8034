"""Loop statistics of a realtime node: tick periods, missed and stale samples (no ROS here).

A realtime plant or controller records the wall time between its successive
samples; :class:`LoopStatistics` keeps them in a fixed-bin histogram (10 us
bins up to 100 ms, one overflow bin), so percentiles of a whole run cost no
memory growth, and a second histogram for the window since the last report.
"""
from __future__ import annotations

import math

import numpy as np

#: histogram bin width (s) and the number of regular bins (the last one counts every longer period)
BIN_S = 1.0e-5
BINS = 10_000


class LoopStatistics:
    """Periods (s) between the samples of one realtime loop, and the number of samples."""

    def __init__(self) -> None:
        self._run = np.zeros(BINS + 1, dtype=np.int64)
        self._window = np.zeros(BINS + 1, dtype=np.int64)
        self._last_tick: float | None = None
        self.samples = 0

    def tick(self, now: float) -> float | None:
        """One sample at monotonic wall time ``now`` (s); the period since the last one (s)."""
        self.samples += 1
        period = None
        if self._last_tick is not None:
            period = now - self._last_tick
            index = min(int(period / BIN_S), BINS)
            self._run[index] += 1
            self._window[index] += 1
        self._last_tick = now
        return period

    def restart_period(self) -> None:
        """Forget the last tick (after a pause), so the pause is not counted as one period."""
        self._last_tick = None

    def values(self, missed: int, stale: int, periods: int | None = None) -> list[tuple[str, str]]:
        """``(key, value)`` pairs for a diagnostic status; starts a new window.

        ``period_*_ms`` are over the window since the previous call (``nan`` without
        periods), ``run_period_p99_ms`` over the whole run; ``missed`` and ``stale``
        are counts of the whole run, given as fractions of ``periods`` (the sample
        periods they are counted in; default: the samples counted here).
        """
        window = _percentiles_ms(self._window)
        run = _percentiles_ms(self._run)
        self._window[:] = 0
        periods = self.samples if periods is None else periods
        fraction = (lambda count: count / periods) if periods else (lambda count: 0.0)
        return [("period_p50_ms", f"{window[0]:.3f}"), ("period_p99_ms", f"{window[1]:.3f}"),
                ("period_max_ms", f"{window[2]:.3f}"), ("run_period_p99_ms", f"{run[1]:.3f}"),
                ("loop_samples", str(self.samples)), ("periods", str(periods)),
                ("missed", str(missed)), ("missed_fraction", f"{fraction(missed):.6f}"),
                ("stale", str(stale)), ("stale_fraction", f"{fraction(stale):.6f}")]


class TickSchedule:
    """When the next realtime tick is due (monotonic wall s): every ``period``, on a fixed grid.

    A tick later than ``late_fraction`` of a period restarts the grid from itself.
    Without the restart the next tick would come early, less than a period after a
    late one, and the controller's answer to the late sample would land after it
    (stale), the short sample's answer too (missed).  With it every sample leaves a
    whole period for its answer, as a hardware sample clock does; the time lost
    is the lateness, and stage time falls behind wall time by it.
    """

    def __init__(self, period: float, late_fraction: float) -> None:
        self.period = period
        self.late_fraction = late_fraction
        self.due: float | None = None

    def forget(self) -> None:
        """No grid until the next tick (after a pause), so that tick does not count as late."""
        self.due = None

    def on_tick(self, now: float) -> bool:
        """A tick ran at ``now``; True if it was late and the grid now restarts from it."""
        late = self.due is not None and now - self.due > self.late_fraction * self.period
        if self.due is None or late:
            self.due = now + self.period
            return late
        self.due += self.period
        return False


def _percentiles_ms(histogram: np.ndarray) -> tuple[float, float, float]:
    """p50, p99 and the largest period (ms) of a histogram (upper bin edges), nan when empty."""
    total = int(histogram.sum())
    if total == 0:
        return math.nan, math.nan, math.nan
    cumulative = np.cumsum(histogram)
    edges_ms = (np.arange(BINS + 1) + 1) * BIN_S * 1e3
    p50, p99 = (edges_ms[int(np.searchsorted(cumulative, q * total))] for q in (0.5, 0.99))
    largest = edges_ms[int(np.flatnonzero(histogram)[-1])]
    return float(p50), float(p99), float(largest)


def silence_fault(what: str, age_s: float, sample_time: float, limit_samples: int) -> str:
    """Fault text for a sensor silent for ``age_s`` (s): age in ms and in sample periods, the limit."""
    return (f"{what} silent for {age_s * 1e3:.1f} ms = {age_s / sample_time:.1f} sample periods "
            f"(limit stale_samples={limit_samples}, {limit_samples * sample_time * 1e3:.1f} ms "
            f"at Ts={sample_time * 1e3:g} ms)")
