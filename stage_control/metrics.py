"""Settling metrics of one run, from sampled signals (numpy, no ROS).

All metrics are computed on the *measured* load position (the carriage
encoder), which is what the controller and the user see, in simulation and on
hardware alike.

* Two criteria of "there":

  - *In position* (``in_position_s``): the first time after the end of the
    reference that the error entered the band and then stayed inside it for
    the dwell time (an in-position window, as stage vendors define it; the rule
    a move's ``SUCCEEDED`` is decided by, :mod:`stage_control.goal`), counted
    from the end of the reference.  A stage that later leaves the band was
    still in position once.
  - *Settled for good* (``settled_at_s``, stage time, and ``settling_time_s``,
    the same counted from the end of the reference): the run is settled when
    the error is inside the band from some instant to the end of the samples
    (for a recorded move: until the next move), for at least the dwell time.
    That instant is the last entry into the band, or the end of the reference
    if the error never left the band after it.  ``None`` if the run ends
    outside the band or inside for less than the dwell.

  A hunting controller can be in position early and never settled.
* Overshoot: the largest excursion past the target in the direction of the move.
* Stick phases: runs of identical encoder readings lasting at least
  ``min_stick`` seconds, after the end of the reference.
* Limit cycle: the error keeps crossing the target (leaving the band on either
  side) at the end of the run with an amplitude and a period that no longer
  shrink or grow: the last two half-cycle peaks are at least 80 % of the two
  before, the last period is within 0.8-1.25 times the one before, and the last
  crossing is recent.  Amplitude is half the peak-to-peak error over the last
  two periods; period is the mean of the last two.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

DEFAULT_BAND = 1.0e-8
MIN_STICK_S = 0.01


@dataclass(frozen=True)
class SettlingMetrics:
    """Metrics of one run; lengths in m, times in s, forces in N."""

    settled: bool
    settling_time_s: float | None
    settled_at_s: float | None
    in_position_s: float | None
    final_error_m: float
    overshoot_m: float
    resets: int
    switches: int
    stick_phases: int
    stick_time_s: float
    limit_cycle: bool
    limit_cycle_amplitude_m: float | None
    limit_cycle_period_s: float | None
    peak_force_n: float
    band_m: float
    dwell_s: float

    def as_dict(self) -> dict:
        """JSON-ready dictionary."""
        return asdict(self)


def settling_time(time, error, reference_end: float, band: float, dwell: float) -> float | None:
    """Last entry into the band counted from ``reference_end``; ``None`` if not settled for ``dwell``."""
    time = np.asarray(time, dtype=float)
    outside = np.abs(np.asarray(error, dtype=float)) > band
    if outside[-1]:
        return None
    indices = np.flatnonzero(outside)
    entered = time[indices[-1] + 1] if indices.size else time[0]
    entered = max(entered, reference_end)
    if time[-1] - entered < dwell:
        return None
    return float(entered - reference_end)


def in_position_time(time, error, reference_end: float, band: float, dwell: float) -> float | None:
    """First entry into the band after ``reference_end`` that held for ``dwell``, from ``reference_end``.

    The rule of :meth:`stage_control.goal.MoveGoal.update`: only samples from
    the end of the reference on count; ``None`` if no stay lasted the dwell.
    """
    time = np.asarray(time, dtype=float)
    inside = np.abs(np.asarray(error, dtype=float)) <= band
    after = time >= reference_end
    time, inside = time[after], inside[after]
    if not inside.any():
        return None
    edges = np.diff(np.concatenate(([0], inside.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    held = time[ends] - time[starts] >= dwell
    if not held.any():
        return None
    return float(time[starts[np.argmax(held)]] - reference_end)


def stick_phases(time, position, start_time: float, min_duration: float = MIN_STICK_S):
    """``(count, total seconds)`` of runs of unchanged readings after ``start_time``."""
    time = np.asarray(time, dtype=float)
    position = np.asarray(position, dtype=float)
    keep = time >= start_time
    time, position = time[keep], position[keep]
    if time.size < 2:
        return 0, 0.0
    still = np.diff(position) == 0.0
    edges = np.diff(np.concatenate(([0], still.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    durations = time[ends] - time[starts]
    long_enough = durations >= min_duration
    return int(long_enough.sum()), float(durations[long_enough].sum())


def band_crossings(error, band: float) -> np.ndarray:
    """Sample indices where the error, having left the band on one side, leaves it on the other."""
    error = np.asarray(error, dtype=float)
    side = np.where(error > band, 1, np.where(error < -band, -1, 0))
    nonzero = np.flatnonzero(side)
    if nonzero.size < 2:
        return np.array([], dtype=int)
    flips = np.flatnonzero(np.diff(side[nonzero]) != 0)
    return nonzero[flips + 1]


def limit_cycle(time, error, start_time: float, band: float):
    """``(flag, amplitude m, period s)`` of persistent hunting at the end of a run."""
    time = np.asarray(time, dtype=float)
    error = np.asarray(error, dtype=float)
    keep = time >= start_time
    time, error = time[keep], error[keep]
    crossings = band_crossings(error, band)
    if crossings.size < 5:
        return False, None, None
    peaks = [float(np.max(np.abs(error[a:b]))) for a, b in zip(crossings[:-1], crossings[1:])]
    recent, before = np.mean(peaks[-2:]), np.mean(peaks[-4:-2])
    last_period = time[crossings[-1]] - time[crossings[-3]]
    previous_period = time[crossings[-3]] - time[crossings[-5]]
    since_last = time[-1] - time[crossings[-1]]
    steady = (recent >= 0.8 * before
              and 0.8 <= last_period / previous_period <= 1.25
              and since_last <= 0.75 * last_period)
    if not steady:
        return False, None, None
    window = error[crossings[-5]:]
    amplitude = 0.5 * float(window.max() - window.min())
    return True, amplitude, float(0.5 * (last_period + previous_period))


def compute_metrics(time, measured_load, target: float, start: float, reference_end: float,
                    band: float = DEFAULT_BAND, dwell: float = 0.0, resets: int = 0,
                    switches: int = 0, force=None) -> SettlingMetrics:
    """All metrics of a run from its sampled signals (see the module docstring)."""
    if not (math.isfinite(band) and band > 0.0):
        raise ValueError(f"band={band!r}: must be > 0 m")
    time = np.asarray(time, dtype=float)
    measured_load = np.asarray(measured_load, dtype=float)
    error = measured_load - target
    direction = 1.0 if target >= start else -1.0
    settle = settling_time(time, error, reference_end, band, dwell)
    in_position = in_position_time(time, error, reference_end, band, dwell)
    sticks, stick_time = stick_phases(time, measured_load, reference_end)
    cycling, amplitude, period = (False, None, None) if settle is not None else limit_cycle(
        time, error, reference_end, band)
    peak_force = float(np.max(np.abs(force))) if force is not None and len(force) else 0.0
    return SettlingMetrics(
        settled=settle is not None,
        settling_time_s=settle,
        settled_at_s=None if settle is None else reference_end + settle,
        in_position_s=in_position,
        final_error_m=float(error[-1]),
        overshoot_m=max(0.0, float(np.max(direction * error))),
        resets=int(resets),
        switches=int(switches),
        stick_phases=sticks,
        stick_time_s=stick_time,
        limit_cycle=cycling,
        limit_cycle_amplitude_m=amplitude,
        limit_cycle_period_s=period,
        peak_force_n=peak_force,
        band_m=band,
        dwell_s=dwell,
    )


def consecutive_reset_episodes(reset_times, gap: float) -> int:
    """Runs of two or more resets, each less than ``gap`` s after the one before."""
    episodes, previous, in_episode = 0, None, False
    for t in reset_times:
        close = previous is not None and t - previous < gap
        if close and not in_episode:
            episodes += 1
        in_episode = close
        previous = t
    return episodes


def resets_that_slid(time, position, reset_times, distance: float, gap: float) -> int:
    """Resets after which ``position`` (m, sampled at ``time``, s) moved more than ``distance`` (m)
    within ``gap`` s: the reset broke the stuck contact loose (a slide), not an elastic jump."""
    time, position = np.asarray(time), np.asarray(position)
    slid = 0
    for t in reset_times:
        first, stop = np.searchsorted(time, [t, t + gap])
        window = position[first:stop]
        slid += window.size > 0 and float(np.max(np.abs(window - window[0]))) > distance
    return slid
