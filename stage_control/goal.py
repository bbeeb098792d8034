"""Lifecycle of one move: phases, in-position test, timeout and the result (no ROS).

A goal is *in position* when the carriage error has stayed inside the band for
the dwell time after the reference has ended (an in-position window, as
industrial stage controllers report it; a single sample inside the band is not
enough).  It then ends with ``SUCCEEDED``; a goal still running after its
timeout ends with ``TIMEOUT``.  The other terminal codes (``PREEMPTED``,
``CANCELED``, ``FAULT``) are decided by the node.  The result carries the
settling metrics of :mod:`stage_control.metrics` computed over the goal's own
samples, so the bag analysis of the same samples gives the same numbers: at
``SUCCEEDED`` the goal's samples end at the first in-position, so its
``in_position_s`` and ``settling_time_s`` agree and ``settled_at_s`` is the
entry so far.  Whether the stage stays there is known only later: after the
result a :class:`BandWatch` keeps testing the band until the next move and
reports every exit (``left_band``), and ``stage-analyze`` computes
``settled_at_s`` over all samples up to the next move.  The
announcement and the result both carry the request's ``tag`` and the goal's
``start_time_s``, so a client can check that a result answers the goal it saw
announced.  ``extend`` is ``update`` for a block of samples at which the goal does not
end (the servo loop's records): a compiled scan of the same tests, written once as kernel
pieces that ``update`` runs too.
"""
from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np

from stage_control import interface
from stage_control.metrics import compute_metrics
from stage_sim.compiled import entry_point, kernel_piece


@dataclass
class MoveGoal:
    """One accepted move; times in stage seconds, lengths in m."""

    goal_id: int
    setpoint: float
    start: float
    strategy: str
    reference: object
    start_time: float
    band: float
    dwell: float
    timeout: float
    sample_time: float
    controller: dict = field(default_factory=dict)
    tag: str = ""
    # the goal's samples (s, m, N) as packed doubles: 24 B per sample, where lists of floats
    # take 96 B that the allocator keeps after the goal (a 120 s goal at 1 kHz: 2.9 MB, not 11.5)
    times: array = field(default_factory=lambda: array("d"))
    measured: array = field(default_factory=lambda: array("d"))
    forces: array = field(default_factory=lambda: array("d"))
    resets: int = 0
    switches: int = 0
    states_published: int = 0          # controller/state messages sent with this goal's id
    phase: str = "moving"
    _in_band_since: float = math.nan   # inside the band since (s), NaN when outside

    def description(self) -> dict:
        """JSON-ready goal message (interface.GOAL)."""
        return {"goal_id": self.goal_id, "setpoint_m": self.setpoint, "start_m": self.start,
                "strategy": self.strategy, "start_time_s": self.start_time,
                "reference_end_s": self.reference.end_time, "band_m": self.band,
                "dwell_s": self.dwell, "timeout_s": self.timeout,
                "sample_time_s": self.sample_time, "controller": self.controller, "tag": self.tag}

    def update(self, time: float, measured_carriage: float, force: float, resets: int,
               switches: int) -> str | None:
        """Add one sample; returns ``SUCCEEDED`` or ``TIMEOUT`` when the goal ends here."""
        self.times.append(time)
        self.measured.append(measured_carriage)
        self.forces.append(force)
        self.resets, self.switches = resets, switches
        reference_end = self.reference.end_time
        settled = False
        if time >= reference_end:
            self._in_band_since = _band_since(
                time, _within_band(measured_carriage, self.setpoint, self.band),
                self._in_band_since, reference_end)
            settled = _dwelt(time, self._in_band_since, self.dwell)
        self.phase = self.phase_at(time, settled)
        if settled:
            return interface.SUCCEEDED
        if _timed_out(time, self.start_time, self.timeout):
            return interface.TIMEOUT
        return None

    def extend(self, times: np.ndarray, measured: np.ndarray, forces: np.ndarray, resets: int,
               switches: int) -> int:
        """:meth:`update` for a block of samples (contiguous arrays, in order): adds those before
        the first at which the goal ends, returns their count (that one is left for :meth:`update`)."""
        count, self._in_band_since = scan_goal(
            times, measured, self._in_band_since, self.setpoint, self.band,
            self.reference.end_time, self.dwell, self.start_time, self.timeout)
        if count:
            for column, values in ((self.times, times), (self.measured, measured),
                                   (self.forces, forces)):
                column.frombytes(values[:count].tobytes())
            self.resets, self.switches = resets, switches
            self.phase = self.phase_at(float(times[count - 1]), False)
        return count

    def phase_at(self, time: float, settled: bool) -> str:
        """The phase at a sample at ``time`` (s), in position (``settled``) or not."""
        return ("moving" if time < self.reference.end_time else
                "settled" if settled else "settling")

    def band_watch(self) -> "BandWatch":
        """The watch that keeps testing this goal's band after it ended in position."""
        return BandWatch(self.goal_id, self.setpoint, self.band)

    def error(self) -> float:
        """Latest carriage error (m), NaN before the first sample."""
        return self.measured[-1] - self.setpoint if self.measured else math.nan

    def result(self, code: str, message: str, end_time: float | None = None) -> dict:
        """JSON-ready result (interface.RESULT) with the metrics of the goal's samples.

        ``end_time`` (s) is the sample the goal ended at, if not its last one (a fault)."""
        payload = {"goal_id": self.goal_id, "tag": self.tag, "code": code, "message": message,
                   "strategy": self.strategy, "setpoint_m": self.setpoint,
                   "start_time_s": self.start_time,
                   "end_time_s": end_time if end_time is not None
                   else self.times[-1] if self.times else self.start_time,
                   "states_published": self.states_published}
        if self.times:
            try:
                metrics = compute_metrics(self.times, self.measured, self.setpoint, self.start,
                                          self.reference.end_time, band=self.band, dwell=self.dwell,
                                          resets=self.resets, switches=self.switches, force=self.forces)
            except (ValueError, ArithmeticError) as error:  # a result goes out in any case
                payload["metrics_error"] = f"{type(error).__name__}: {error}"
            else:
                payload.update(metrics.as_dict())
        return payload


@dataclass
class BandWatch:
    """The band test of a move that ended in position, kept running until the next move.

    :meth:`update` returns a ``left_band`` event (JSON-ready, as on
    ``controller/events``) each time the error goes from inside the band to
    outside; ``exits`` counts them.  It tests the samples there are: in
    lockstep the clock stands still after a result unless the controller's
    ``band_watch_time`` keeps it running.
    """

    goal_id: int
    setpoint: float
    band: float
    inside: bool = True
    exits: int = 0

    def update(self, time: float, measured_carriage: float) -> dict | None:
        """Test one sample (s, m); the event if the carriage has just left the band."""
        was_inside = self.inside
        self.inside = _within_band(measured_carriage, self.setpoint, self.band)
        if was_inside and not self.inside:
            self.exits += 1
            return {"goal_id": self.goal_id, "kind": "left_band", "time_s": time,
                    "error_m": measured_carriage - self.setpoint, "band_m": self.band,
                    "exits": self.exits}
        return None

    def extend(self, measured: np.ndarray) -> int:
        """:meth:`update` for a block of readings (m, a contiguous array, in order): tests those
        before the first at which the carriage leaves the band, returns their count (that one is
        left for :meth:`update`)."""
        count, self.inside = scan_band_watch(measured, self.inside, self.setpoint, self.band)
        return count


# The tests of a sample, written once: compiled into the block scans below, and run by Python
# (``.py_func``: for a few comparisons a compiled call costs more) in the per-sample methods,
# so no piece calls another (its ``py_func`` would call the compiled one).
@kernel_piece
def within_band(measured: float, setpoint: float, band: float) -> bool:
    """Whether the carriage reading (m) is within ``band`` (m) of ``setpoint``."""
    return abs(measured - setpoint) <= band


@kernel_piece
def band_since(time: float, inside: bool, since: float, reference_end: float) -> float:
    """Inside the band since (s; NaN: outside) after a sample at ``time`` >= ``reference_end``
    (s), ``inside`` or not, ``since`` before it: an entry counts from the reference's end at the
    earliest."""
    if not inside:
        return math.nan
    return max(time, reference_end) if math.isnan(since) else since


@kernel_piece
def dwelt(time: float, since: float, dwell: float) -> bool:
    """In position at ``time`` (s): inside the band since ``since`` (s; NaN: not) for ``dwell``."""
    return time - since >= dwell


@kernel_piece
def timed_out(time: float, start_time: float, timeout: float) -> bool:
    """A goal started at ``start_time`` (s) has run ``timeout`` (s) at ``time``."""
    return time - start_time >= timeout


_within_band, _band_since, _dwelt, _timed_out = (
    within_band.py_func, band_since.py_func, dwelt.py_func, timed_out.py_func)


@entry_point
def scan_goal(times, measured, since, setpoint, band, reference_end, dwell, start_time, timeout):
    """:meth:`MoveGoal.update`'s end test for samples in order: how many come before the first
    at which the goal ends, and the inside-the-band-since (s, NaN) after them."""
    for i in range(times.size):
        after, settled = since, False
        if times[i] >= reference_end:
            after = band_since(times[i], within_band(measured[i], setpoint, band), since,
                               reference_end)
            settled = dwelt(times[i], after, dwell)
        if settled or timed_out(times[i], start_time, timeout):
            return i, since
        since = after
    return times.size, since


@entry_point
def scan_band_watch(measured, inside, setpoint, band):
    """:meth:`BandWatch.update` for readings in order: how many come before the first at which
    the carriage leaves the band, and whether it is inside after them."""
    for i in range(measured.size):
        now = within_band(measured[i], setpoint, band)
        if inside and not now:
            return i, inside
        inside = now
    return measured.size, inside
