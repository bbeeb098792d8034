"""The servo loop: beside the UDP socket, one SAMPLE in, one compiled law step, one COMMAND out.

No ROS here.  Per datagram :meth:`ServoLoop.on_datagram` does only this:

1. the datagram crosses the bridge's gate (:class:`.link.SampleGate`: source,
   decoding, sequence rules, lateness, the target's status; the same counters
   as the topic loop);
2. the counts become metres (a sample with the ``encoder_fault`` bit reads NaN,
   which the law refuses), the reference is looked up for the sample's index
   ``k = round(target_time / Ts)`` in the running :class:`~stage_control.servo.ReferenceProgram`;
3. :meth:`stage_control.servo.ServoLaw.step` computes the force (the GIL is
   released meanwhile) into the next row of the :class:`~stage_control.servo.RecordRing`;
4. the force becomes a voltage (:class:`.amplifier.AmplifierGains`, clamped to the
   force ceiling) and goes back as the COMMAND echoing the sample's session and
   sequence; the row is committed.

Whoever owns the loop (the executor side) swaps :attr:`ServoLoop.law` whole (one
attribute assignment; the loop reads it once per sample), hands over a program with
:meth:`ServoLoop.take_program` and drains the ring.  A program whose first sample the
loop has already taken starts at the next one instead (``programs_late``, the delay in
``program_delay_samples``): its reference never jumps into the middle of a move.  A fault
holds the command at 0 N until :meth:`ServoLoop.clear`: the law's own refusal (a
non-finite reading or command), :meth:`ServoLoop.trip` (a reason found by the owner: a
divergence, a silent encoder), or the loop's own rate check: more than ``stale_samples``
samples in a row already waiting in the socket when the loop came for them (it
is not keeping up; the target's own lateness, which the gate counts as ``late``,
is no part of it), or no sample for ``stale_samples`` periods.  A full ring
does not stop the loop: the command is still computed and sent, the record is
counted in ``RecordRing.dropped``.
"""
from __future__ import annotations

import math
import select
import socket
import time

import numpy as np

from stage_control.bridge import protocol
from stage_control.bridge.amplifier import AmplifierGains
from stage_control.bridge.link import SampleGate
from stage_control.nodes.loop_stats import silence_fault
from stage_control.servo import (
    OUTPUT_SLOTS, R_FAULT, R_FORCE, R_SEQUENCE, RECORD_FIELDS, RecordRing, ReferenceProgram,
    ServoLaw)

#: the longest wait for a datagram (s): the silence check and the owner's settings run this often
RECEIVE_POLL_S = 0.05


class ServoLoop:
    """The per-sample loop of the servo mode (see the module docstring).

    ``resolution`` is ``(motor, carriage)`` in m/count, ``sample_time`` the
    target's period (s), ``stale_samples`` the rate check's limit (samples).
    """

    def __init__(self, sock: socket.socket, gate: SampleGate, gains: AmplifierGains,
                 resolution: tuple[float, float], sample_time: float, ring: RecordRing,
                 law: ServoLaw, program: ReferenceProgram, stale_samples: int) -> None:
        if not (isinstance(stale_samples, int) and stale_samples >= 2):
            raise ValueError(f"stale_samples={stale_samples!r}: an integer >= 2 (samples)")
        self.socket, self.gate, self.gains = sock, gate, gains
        self.motor_resolution, self.carriage_resolution = (float(r) for r in resolution)
        self.sample_time = float(sample_time)
        self.ring, self.law, self.program = ring, law, program
        self.stale_samples = stale_samples
        self.fault = ""
        self.behind = 0          # samples in a row that were already waiting when the loop came
        self.counts = {"commands_sent": 0, "commands_clamped": 0, "send_errors": 0, "faults": 0,
                       "programs_late": 0, "program_delay_samples": 0}
        self.last_sample = -1    # k of the newest sample taken
        self._scratch = np.zeros(len(RECORD_FIELDS))   # the row of a record the full ring refused
        self._running = False

    # -- owner's side ----------------------------------------------------------------------
    def trip(self, reason: str) -> None:
        """0 N from the next sample on, until :meth:`clear`."""
        if not self.fault:
            self.fault = reason
            self.counts["faults"] += 1

    def take_program(self, program: ReferenceProgram) -> None:
        """The reference from the next sample on: ``program``, or, if the loop has taken its
        first sample already, ``program`` from the next sample (counted, with the delay)."""
        if program.first <= self.last_sample and not program.standing:
            self.counts["programs_late"] += 1
            self.counts["program_delay_samples"] = self.last_sample + 1 - program.first
            program = program.delayed_to(self.last_sample + 1)
        self.program = program

    def clear(self, law: ServoLaw) -> str:
        """End the fault with a fresh ``law`` (its state reset); returns the fault."""
        self.law = law
        self.behind = 0
        fault, self.fault = self.fault, ""
        return fault

    def stop(self) -> None:
        """:meth:`run` returns within one receive timeout."""
        self._running = False

    def run(self, between=None) -> None:
        """Serve samples until :meth:`stop`; no datagram ends the loop.  ``between()`` (if given)
        runs after each wait, before the datagram is handled: the owner's settings sent before
        a sample are in force for it."""
        self._running = True
        # non-blocking: a read that finds a datagram without waiting tells that it was queued
        self.socket.setblocking(False)
        poller = select.poll()
        poller.register(self.socket, select.POLLIN)
        poll_ms = 1e3 * min(self.stale_samples * self.sample_time, RECEIVE_POLL_S)
        while self._running:
            queued = True
            try:
                try:   # a datagram already waiting: it came while the last one was served
                    data, source = self.socket.recvfrom(2048)
                except BlockingIOError:
                    queued = False
                    if not poller.poll(poll_ms):
                        if between is not None:
                            between()
                        self.on_silence(time.monotonic())
                        continue
                    data, source = self.socket.recvfrom(2048)
            except OSError:
                if not self._running:
                    return
                continue
            arrival = time.monotonic()
            if between is not None:
                between()
            self.on_datagram(data, source, arrival, queued)

    def on_silence(self, now: float) -> None:
        """No datagram for a receive timeout: fault if the last sample is ``stale_samples``
        periods old at ``now`` (monotonic s)."""
        last = self.gate.last_sample_wall
        if last is not None and now - last > self.stale_samples * self.sample_time:
            self.trip(silence_fault("carriage encoder", now - last, self.sample_time,
                                    self.stale_samples) + ": command set to 0 N")

    # -- one sample ------------------------------------------------------------------------
    def on_datagram(self, data: bytes, source, arrival: float, queued: bool = False) -> None:
        """One datagram: accept, control, answer, record (see the module docstring).  ``queued``:
        it was already waiting in the socket when the loop came for it."""
        packet, reply = self.gate.accept(data, source, arrival)
        if packet is None:
            return
        self.behind = self.behind + 1 if queued else 0
        if self.behind > self.stale_samples:
            self.trip(f"servo loop behind: {self.behind} samples in a row were already waiting "
                      f"when the loop came for them (stale_samples {self.stale_samples}): it "
                      "cannot keep the rate; command set to 0 N")
        row = self.ring.slot()
        if row is None:
            row = self._scratch
        t = packet.target_time_ns * 1e-9
        k = round(t / self.sample_time)
        if packet.status & protocol.STATUS_ENCODER_FAULT:
            motor = carriage = math.nan
        else:
            motor = packet.motor_counts * self.motor_resolution
            carriage = packet.carriage_counts * self.carriage_resolution
        self.last_sample = k
        reference, velocity = self.program.at(k)
        if self.fault:
            row[:OUTPUT_SLOTS] = 0.0
            row[R_FAULT] = 1.0
        else:
            self.law.step(carriage, motor, reference, velocity, row)
            if row[R_FAULT]:
                self.trip(f"non-finite reading or command at sample {k} (carriage {carriage!r} m, "
                          f"motor {motor!r} m): command set to 0 N")
        force = float(row[R_FORCE])
        volts, clamped = self.gains.voltage(force)
        try:   # session and sequence are a decoded sample's, the voltage finite and clamped
            self.socket.sendto(protocol.command_bytes(packet.session, packet.sequence,
                                                      protocol.MODE_VOLTAGE, volts), reply)
        except OSError:
            self.counts["send_errors"] += 1
        else:
            self.counts["commands_sent"] += 1
            self.counts["commands_clamped"] += clamped
        # sequence, time, measured_motor, measured_carriage, reference, reference_velocity,
        # turnaround (servo.RECORD_FIELDS)
        row[R_SEQUENCE:] = (packet.sequence, t, motor, carriage, reference, velocity,
                            time.monotonic() - arrival)
        if row is not self._scratch:
            self.ring.commit()
