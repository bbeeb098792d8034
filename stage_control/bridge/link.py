"""Host-side accounting of the sample stream: sequence rules, lateness and round-trip statistics.

Pure bookkeeping, no sockets and no ROS; the rules are those of
``msg_docs/bridge_protocol.md`` ("Sequence rules").  :class:`SampleGate` applies
them all to each datagram.
"""
from __future__ import annotations

import math
from collections import OrderedDict, deque

from stage_control.bridge import protocol

#: how far behind the newest sequence a sample is still recognised as duplicate or reordered
SEQUENCE_WINDOW = 1024
#: consecutive samples from behind the window after which the stream is taken up again there
RESYNC_AFTER = 100

ACCEPTED, DUPLICATE, OUT_OF_ORDER = "accepted", "duplicated", "out_of_order"


class SequenceTracker:
    """Classifies each valid sample by session and sequence; counts what the stream lost.

    * first sample of a session, or the next sequence, or one after a gap: accepted
      (a gap of n counts n lost);
    * a sequence seen before (within :data:`SEQUENCE_WINDOW`): duplicated, dropped;
    * an older sequence not seen before: out of order, dropped (it no longer counts as lost);
    * anything further behind: out of order, dropped; after :data:`RESYNC_AFTER` of these
      in a row the tracker starts again from them (counted in ``resyncs``);
    * a new session value: the target restarted, counting starts again (``restarts``).
    """

    def __init__(self) -> None:
        self.session: int | None = None
        self.highest = -1
        self._seen: set[int] = set()
        self._behind_in_a_row = 0
        self.accepted = self.lost = self.duplicated = self.out_of_order = 0
        self.restarts = self.resyncs = 0

    def classify(self, session: int, sequence: int) -> str:
        """ACCEPTED, DUPLICATE or OUT_OF_ORDER for this sample, updating the counts."""
        if session != self.session:
            if self.session is not None:
                self.restarts += 1
            self._start(session, sequence)
            return ACCEPTED
        if sequence > self.highest:
            self.lost += sequence - self.highest - 1
            self._behind_in_a_row = 0
            self._take(sequence)
            return ACCEPTED
        if sequence > self.highest - SEQUENCE_WINDOW:
            self._behind_in_a_row = 0
            if sequence in self._seen:
                self.duplicated += 1
                return DUPLICATE
            self._seen.add(sequence)
            self.lost -= 1  # it was counted lost when the gap opened
            self.out_of_order += 1
            return OUT_OF_ORDER
        self._behind_in_a_row += 1
        if self._behind_in_a_row >= RESYNC_AFTER:
            self.resyncs += 1
            self._start(session, sequence)
            return ACCEPTED
        self.out_of_order += 1
        return OUT_OF_ORDER

    def _start(self, session: int, sequence: int) -> None:
        self.session, self.highest = session, sequence - 1
        self._seen.clear()
        self._behind_in_a_row = 0
        self._take(sequence)

    def _take(self, sequence: int) -> None:
        self.highest = sequence
        self.accepted += 1
        self._seen.add(sequence)
        if len(self._seen) > 2 * SEQUENCE_WINDOW:
            floor = self.highest - SEQUENCE_WINDOW
            self._seen = {s for s in self._seen if s > floor}


class LatenessDetector:
    """A sample is late when its transit delay exceeds the best recent one by ``threshold_s``.

    Target and host clocks are unrelated, so only differences count: the delay of a
    sample is ``arrival - target_time`` up to an unknown constant, and the smallest
    delay of the last ``window`` samples stands for "on time" (a sliding minimum,
    so a slow drift between the clocks does not accumulate).
    """

    def __init__(self, threshold_s: float, window: int = 1000) -> None:
        self.threshold_s = threshold_s
        self.window = window
        self._minima: deque[tuple[int, float]] = deque()  # (index, delay), delays increasing
        self._index = 0

    def is_late(self, arrival_s: float, target_time_s: float) -> bool:
        """Record one sample; True if it came ``threshold_s`` later than the best recent one."""
        delay = arrival_s - target_time_s
        while self._minima and self._minima[-1][1] >= delay:
            self._minima.pop()
        self._minima.append((self._index, delay))
        while self._minima[0][0] <= self._index - self.window:
            self._minima.popleft()
        self._index += 1
        return delay - self._minima[0][1] > self.threshold_s

    def restart(self) -> None:
        """Forget the history (a new target session has a new clock)."""
        self._minima.clear()


class RollingStats:
    """Median, 99th percentile and maximum of the last ``window`` values (nearest rank)."""

    def __init__(self, window: int = 1000) -> None:
        self._values: deque[float] = deque(maxlen=window)
        self.count = 0

    def add(self, value: float) -> None:
        self._values.append(float(value))
        self.count += 1

    def summary(self) -> dict[str, float]:
        """``{"median", "p99", "max"}`` of the window (NaN when empty)."""
        if not self._values:
            return {"median": math.nan, "p99": math.nan, "max": math.nan}
        ordered = sorted(self._values)
        return {"median": percentile(ordered, 50.0), "p99": percentile(ordered, 99.0),
                "max": ordered[-1]}


def percentile(ordered: list[float], percent: float) -> float:
    """Nearest-rank percentile of an ascending list."""
    rank = max(1, math.ceil(percent / 100.0 * len(ordered)))
    return ordered[rank - 1]


class SampleDirectory:
    """The samples published lately, by their stamp, so that a command goes back with its own.

    The controller stamps each realtime command with the stamp of the carriage
    reading it answers, and the bridge stamps the readings of a sample with the
    target's sample time, so the command's stamp names the sample exactly.  A
    command whose stamp names no sample of the last ``window`` (one from a
    controller that stamps otherwise, or older than the window) answers the
    newest sample instead.  ``ref`` values are whatever the caller needs to send
    (session, sequence, address).
    """

    def __init__(self, window: int = 1000) -> None:
        self.window = window
        self._samples: OrderedDict[int, object] = OrderedDict()
        self.matched = self.unknown_sample = 0

    def add_sample(self, stamp_ns: int, ref) -> None:
        """The sample stamped ``stamp_ns`` (target time) was published; ``ref`` answers it."""
        self._samples[stamp_ns] = ref
        self._samples.move_to_end(stamp_ns)
        while len(self._samples) > self.window:
            self._samples.popitem(last=False)

    def newest(self):
        """``ref`` of the newest sample published, or None."""
        return next(reversed(self._samples.values())) if self._samples else None

    def answered(self, stamp_ns: int):
        """``ref`` of the sample a command stamped ``stamp_ns`` answers (the newest if unknown)."""
        ref = self._samples.get(stamp_ns)
        if ref is None:
            self.unknown_sample += 1
            return self.newest()
        self.matched += 1
        return ref


class SampleGate:
    """Every datagram from the target crosses this gate: source, decoding, sequence rules,
    lateness, the target's status bits and round trips; the counters of each.

    ``fixed_target`` is ``(address, port or None)`` when only that target is heard,
    else None (answer wherever accepted samples come from).  The hardware bridge's
    receive thread and its servo loop both use it, so a datagram is refused or
    accepted by the same rules in both.
    """

    def __init__(self, late_threshold_s: float, fixed_target=None) -> None:
        self.fixed_target = fixed_target
        self.tracker = SequenceTracker()
        self.lateness = LatenessDetector(late_threshold_s)
        self.rtt = RollingStats()
        self.counts = {"datagrams": 0, "late": 0, "malformed": 0, "foreign_source": 0,
                       "target_watchdog_trips": 0}
        self.malformed_kinds: dict[str, int] = {}
        self.target_status = 0
        self.last_sample_wall: float | None = None
        self._last_rtt_ns = 0

    def accept(self, data: bytes, source, arrival: float):
        """``(sample, reply address)`` of a datagram to use, or ``(None, None)``; counts.

        ``arrival`` is the monotonic time (s) the datagram came."""
        self.counts["datagrams"] += 1
        if self.fixed_target is not None and source[0] != self.fixed_target[0]:
            self.counts["foreign_source"] += 1
            return None, None
        packet = protocol.decode(data)
        if not isinstance(packet, protocol.Sample):
            kind = packet.kind if isinstance(packet, protocol.DecodeError) else "type"
            self.counts["malformed"] += 1
            self.malformed_kinds[kind] = self.malformed_kinds.get(kind, 0) + 1
            return None, None
        restarts = self.tracker.restarts + self.tracker.resyncs
        if self.tracker.classify(packet.session, packet.sequence) != ACCEPTED:
            return None, None
        if self.tracker.restarts + self.tracker.resyncs != restarts:
            self.lateness.restart()
        if self.lateness.is_late(arrival, packet.target_time_ns * 1e-9):
            self.counts["late"] += 1
        if packet.rtt_ns and packet.rtt_ns != self._last_rtt_ns:
            self.rtt.add(packet.rtt_ns * 1e-3)
        self._last_rtt_ns = packet.rtt_ns
        if packet.status & protocol.STATUS_WATCHDOG and not \
                self.target_status & protocol.STATUS_WATCHDOG:
            self.counts["target_watchdog_trips"] += 1
        self.target_status = packet.status
        self.last_sample_wall = arrival
        reply = source
        if self.fixed_target is not None:
            reply = (self.fixed_target[0], self.fixed_target[1] or source[1])
        return packet, reply

    def values(self) -> dict:
        """The counters as /diagnostics shows them (msg_docs/bridge.md)."""
        tracker = self.tracker
        values = {"received": tracker.accepted, "lost": tracker.lost,
                  "duplicated": tracker.duplicated, "out_of_order": tracker.out_of_order,
                  "target_restarts": tracker.restarts, "resyncs": tracker.resyncs,
                  "highest_sequence": tracker.highest, **self.counts}
        for kind in protocol.ERROR_KINDS + ("type",):
            values[f"malformed_{kind}"] = self.malformed_kinds.get(kind, 0)
        values["target_status"] = ",".join(protocol.status_names(self.target_status)) or "ok"
        return values
