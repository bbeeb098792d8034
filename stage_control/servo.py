"""The servo mode's numerics: one controller's compiled law per sample, its reference as samples,
and the ring of per-sample records the loop hands to the nodes (no ROS).

The law is :func:`stage_control.closed_loop.controller_step`, the step the lane
kernel of every simulation runs, with the controller's whole hybrid state
(integral term, velocity windows, stick test, filter, switching memory) in two
numpy arrays.  :class:`ServoLaw` holds them; one :meth:`ServoLaw.step` is one
compiled call that releases the GIL.

:class:`ReferenceProgram` is a move's reference sampled at the sample times
before the move starts, so the loop looks a sample up instead of evaluating the
profile.

:class:`RecordRing` is a single-producer, single-consumer ring of fixed-width
float64 records (:data:`RECORD_FIELDS`): the loop writes one row per sample, the
executor drains what is there.  Neither side waits for the other.  When the ring
is full the new record is not written and :attr:`RecordRing.dropped` counts it;
nothing is overwritten.
"""
from __future__ import annotations

import math

import numpy as np

from stage_control import interface
from stage_control.closed_loop import (
    EVENT_KINDS, EVENT_VALUE_NAMES, IC_PID_SWITCH_VALUE_NAMES, MODES, O_DERIVATIVE, O_EVENT,
    O_EVENT_VALUES, O_FAULT, O_FORCE, O_INTEGRAL, O_MODE, O_PROPORTIONAL, O_SATURATED,
    OUTPUT_SLOTS, X_INTEGRAL, controller_rows, controller_step, initial_controller_state)
from stage_control.controllers import ControlOutput, ControllerEvent
from stage_control.controllers.config import ControllerConfig
from stage_control.goal import scan_band_watch, scan_goal
from stage_control.safety import scan_divergence
from stage_sim.compiled import entry_point

#: columns of a record: the law's output first (``closed_loop.O_*``), then the sample (the
#: layout of the servo/records topic)
RECORD_FIELDS = interface.SERVO_RECORD_FIELDS
assert RECORD_FIELDS.index("fault") == O_FAULT and RECORD_FIELDS[OUTPUT_SLOTS] == "sequence"
(R_SEQUENCE, R_TIME, R_MOTOR, R_CARRIAGE, R_REFERENCE, R_REFERENCE_VELOCITY,
 R_TURNAROUND) = range(OUTPUT_SLOTS, len(RECORD_FIELDS))
R_FORCE, R_PROPORTIONAL, R_INTEGRAL, R_DERIVATIVE = O_FORCE, O_PROPORTIONAL, O_INTEGRAL, O_DERIVATIVE
R_MODE, R_EVENT, R_SATURATED, R_FAULT, R_EVENT_VALUES = O_MODE, O_EVENT, O_SATURATED, O_FAULT, O_EVENT_VALUES


class ServoLaw:
    """The controller of ``config`` at ``sample_time`` (s) as compiled state (module docstring).

    ``integral`` (N) is the integral term it starts with (carried over from the
    previous move, as :class:`stage_control.safety.GuardedController` does).
    """

    def __init__(self, config: ControllerConfig, sample_time: float, integral: float = 0.0) -> None:
        if not (math.isfinite(sample_time) and sample_time > 0.0):
            raise ValueError(f"sample_time={sample_time!r}: must be > 0 s")
        if not math.isfinite(integral):
            raise ValueError(f"integral={integral!r}: must be finite (N)")
        self.config = config
        self.sample_time = float(sample_time)
        gains, flags = controller_rows(config, sample_time)   # refuses bad settings by name
        self.gains, self.flags = gains, flags
        self.reals, self.counts = initial_controller_state.py_func(gains, flags, float(integral))

    @property
    def integral(self) -> float:
        """The integral term now (N)."""
        return float(self.reals[X_INTEGRAL])

    def step(self, carriage: float, motor: float, reference: float, reference_velocity: float,
             out: np.ndarray) -> None:
        """One sample: readings and reference (m, m/s) in, ``out[:OUTPUT_SLOTS]`` the force (N) and
        its terms (the ``closed_loop.O_*`` slots)."""
        controller_step(self.gains, self.flags, self.reals, self.counts, carriage, motor, reference,
                        reference_velocity, self.sample_time, out)


class ReferenceProgram:
    """A reference sampled at ``t_k = k sample_time`` from sample ``first`` on; after its last
    sample it holds the last position at zero velocity, before ``first`` the position ``before``
    (m; default the first position): a step's target comes at ``first``, not when the program
    reaches the loop."""

    def __init__(self, first: int, positions: np.ndarray, velocities: np.ndarray,
                 before: float | None = None) -> None:
        positions = np.ascontiguousarray(positions, dtype=float)
        velocities = np.ascontiguousarray(velocities, dtype=float)
        if positions.ndim != 1 or positions.shape != velocities.shape or positions.size == 0:
            raise ValueError("positions, velocities: two 1-D arrays of the same length >= 1")
        if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(velocities))):
            raise ValueError("positions, velocities: must be finite (m, m/s)")
        self.first = int(first)
        self.positions, self.velocities = positions, velocities
        self._last = positions.size - 1
        self.hold = float(positions[-1])
        self.before = float(positions[0]) if before is None else float(before)
        if not math.isfinite(self.before):
            raise ValueError(f"before={before!r}: must be finite (m)")

    @classmethod
    def hold_at(cls, position: float) -> "ReferenceProgram":
        """Stand still at ``position`` (m)."""
        return cls(0, np.array([float(position)]), np.zeros(1))

    @classmethod
    def sampled(cls, reference, first: int, sample_time: float) -> "ReferenceProgram":
        """``reference`` (``sample(t)`` and ``end_time``, stage_control.reference) sampled from
        sample ``first`` to the first sample at or after its end; before ``first``, its
        position of the sample before."""
        last = max(first, math.ceil(reference.end_time / sample_time - 1e-9))
        samples = [reference.sample(k * sample_time) for k in range(first, last + 1)]
        return cls(first, np.array([s.position for s in samples]),
                   np.array([s.velocity for s in samples]),
                   before=reference.sample((first - 1) * sample_time).position)

    @property
    def standing(self) -> bool:
        """One position at rest whatever the sample (:meth:`hold_at`): no start to be late for."""
        return self.positions.size == 1 and self.before == self.hold and self.velocities[0] == 0.0

    def delayed_to(self, first: int) -> "ReferenceProgram":
        """The same program from sample ``first`` on (one that reached the loop too late)."""
        return ReferenceProgram(first, self.positions, self.velocities, self.before)

    def at(self, k: int) -> tuple[float, float]:
        """Reference position (m) and velocity (m/s) at sample ``k``."""
        index = k - self.first
        if index >= self._last:
            return (self.hold, 0.0) if index > self._last else (
                float(self.positions[-1]), float(self.velocities[-1]))
        if index < 0:
            return self.before, 0.0
        return float(self.positions[index]), float(self.velocities[index])


def record_output(row, strategy: str) -> ControlOutput:
    """The law's answer in a record (a row of floats), as the controller classes give it for one
    sample: force and terms (N), error (m, measured minus reference), mode, saturation, event;
    ``fault`` names the loop's refusal of a non-finite reading or command."""
    time, carriage = row[R_TIME], row[R_CARRIAGE]
    error = carriage - row[R_REFERENCE]
    event = None
    kind = EVENT_KINDS[int(row[R_EVENT])]
    if kind:
        names = (IC_PID_SWITCH_VALUE_NAMES if kind == "switch" and strategy == "ic_pid"
                 else EVENT_VALUE_NAMES[kind])
        event = ControllerEvent(kind, time, error, {
            name: float(value) for name, value in zip(names, row[R_EVENT_VALUES:])})
    fault = ""
    if row[R_FAULT]:
        fault = (f"non-finite reading or command at {time:.6f} s (carriage {carriage!r} m, motor "
                 f"{row[R_MOTOR]!r} m): command set to 0 N")
    return ControlOutput(row[R_FORCE], error, row[R_PROPORTIONAL], row[R_INTEGRAL],
                         row[R_DERIVATIVE], MODES[int(row[R_MODE])], saturated=row[R_SATURATED] != 0.0,
                         event=event, fault=fault)


@entry_point
def record_marks(times, saturated, faults, events, sample_time, decimation):
    """Of records in order (their ``time``, ``saturated``, ``fault`` and ``event`` fields):
    each one's sample index k (``time / sample_time`` rounded half to even, as ``round``) and
    time k·Ts (s), whether it is saturated, the indices of those with a fault or an event, and of
    those whose k is a multiple of ``decimation``."""
    size = times.size
    samples, sample_times = np.empty(size), np.empty(size)
    at_limit = np.empty(size, np.bool_)
    marked, published = np.empty(size, np.int64), np.empty(size, np.int64)
    marks = publishes = 0
    for i in range(size):
        samples[i] = np.rint(times[i] / sample_time)
        sample_times[i] = samples[i] * sample_time
        at_limit[i] = saturated[i] != 0.0
        if faults[i] != 0.0 or events[i] != 0.0:
            marked[marks] = i
            marks += 1
        if samples[i] % decimation == 0.0:
            published[publishes] = i
            publishes += 1
    return samples, sample_times, at_limit, marked[:marks], published[:publishes]


def load_block_scans() -> None:
    """Load the compiled scans of the records' block bookkeeping (:func:`record_marks`, the goal's,
    the band watch's and the monitor's) from numba's cache now, not at the first block."""
    values, flags = np.zeros(1), np.zeros(1, dtype=np.bool_)
    record_marks(values, values, values, values, 1.0, 1)
    scan_goal(values, values, math.nan, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    scan_band_watch(values, True, 0.0, 1.0)
    scan_divergence(values, values, values, values, flags, math.nan, -1.0, 1.0, -1.0, 1.0, 1.0)


#: the ring's counters, in :attr:`RecordRing.counters`
WRITTEN, TAKEN, DROPPED, HIGH_WATER = range(4)


class RecordRing:
    """Single-producer single-consumer ring of :data:`RECORD_FIELDS` rows (module docstring).

    The producer calls :meth:`slot` for the row of the next record, fills it and
    :meth:`commit` s it; the consumer calls :meth:`drain`.  Each counter is written
    by one side only, so no lock is needed.  ``rows`` ``(capacity, fields)`` and
    ``counters`` (int64, 4) may be given, e.g. views of shared memory, so that the two
    sides can be two processes; by default the ring allocates its own.
    """

    def __init__(self, capacity: int, rows: np.ndarray | None = None,
                 counters: np.ndarray | None = None) -> None:
        if not (isinstance(capacity, int) and capacity >= 2):
            raise ValueError(f"capacity={capacity!r}: an integer >= 2 (records)")
        self.capacity = capacity
        self.rows = np.zeros((capacity, len(RECORD_FIELDS))) if rows is None else rows
        #: records committed (producer), drained (consumer), not kept because the ring was full
        #: (producer), most waiting at a commit (producer)
        self.counters = np.zeros(4, dtype=np.int64) if counters is None else counters

    @staticmethod
    def nbytes(capacity: int) -> int:
        """Bytes of the rows and counters of a ring of ``capacity`` records."""
        return (capacity * len(RECORD_FIELDS) + 4) * 8

    @classmethod
    def on_buffer(cls, buffer, capacity: int) -> "RecordRing":
        """A ring whose rows and counters live in ``buffer`` (:meth:`nbytes` bytes)."""
        counters = np.ndarray((4,), dtype=np.int64, buffer=buffer)
        rows = np.ndarray((capacity, len(RECORD_FIELDS)), dtype=float, buffer=buffer, offset=32)
        return cls(capacity, rows, counters)

    @property
    def written(self) -> int:
        return int(self.counters[WRITTEN])

    @property
    def dropped(self) -> int:
        return int(self.counters[DROPPED])

    @property
    def high_water(self) -> int:
        return int(self.counters[HIGH_WATER])

    @property
    def waiting(self) -> int:
        """Records committed that no drain has taken yet."""
        return int(self.counters[WRITTEN] - self.counters[TAKEN])

    def slot(self) -> np.ndarray | None:
        """The row for the next record, or None (counted in :attr:`dropped`) if the ring is full."""
        counters = self.counters
        written = int(counters[WRITTEN])
        if written - int(counters[TAKEN]) >= self.capacity:
            counters[DROPPED] += 1
            return None
        return self.rows[written % self.capacity]

    def commit(self) -> None:
        """The row of :meth:`slot` is complete: the consumer may take it."""
        counters = self.counters
        counters[WRITTEN] += 1     # after the row: the consumer reads no row before it is whole
        waiting = int(counters[WRITTEN] - counters[TAKEN])
        if waiting > counters[HIGH_WATER]:
            counters[HIGH_WATER] = waiting

    def drain(self, most: int | None = None) -> np.ndarray:
        """Copies of the records committed since the last drain, oldest first ``(n, fields)``; at
        most ``most`` of them (the rest stay for the next drain)."""
        written, taken = int(self.counters[WRITTEN]), int(self.counters[TAKEN])
        if most is not None:
            written = min(written, taken + most)
        if written == taken:
            return self.rows[:0].copy()
        first, last = taken % self.capacity, written % self.capacity
        if first < last:
            out = self.rows[first:last].copy()
        else:
            out = np.concatenate((self.rows[first:], self.rows[:last]))
        self.counters[TAKEN] = written
        return out
