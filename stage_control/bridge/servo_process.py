"""The servo loop in a process of its own: no rclpy and no executor beside it, so no other thread
wants its interpreter lock between a SAMPLE and its COMMAND.

Why a process: the same loop as a thread of a process that spins an rclpy executor answered
almost none of 10 kHz samples in time (``bench/bridge.py --rate 10000``, msg_docs/bridge.md,
"Servo mode"): the executor's Python work holds the lock for hundreds of microseconds at a time.

The owner (a node, the bench, a test) starts it with :class:`ServoSettings`, a
:class:`~stage_control.servo.ServoLaw` and a :class:`~stage_control.servo.ReferenceProgram`:

* the records come back through a :class:`~stage_control.servo.RecordRing` in shared memory
  (:meth:`ServoProcess.drain`), written by the loop and drained by the owner, neither waiting;
* settings go in through a pipe: a new law (the next move's), a new reference program, a
  fault to hold (:meth:`~ServoProcess.trip`), its end (:meth:`~ServoProcess.clear`).  The
  loop looks at a shared counter before each sample and reads the pipe only when it moved;
* the loop's counters (gate, commands, fault) come back through the pipe when the owner asks
  (:meth:`~ServoProcess.status`) and whenever the fault changes.  The loop never sends
  unasked, so it cannot fill the pipe and block on an owner that does not read it.

The child is started with ``spawn`` (a fork of a process with rclpy's threads is not safe) and
ends when the owner stops it, or by itself when the owner is gone.
"""
from __future__ import annotations

import multiprocessing
import os
import socket
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

from stage_control.bridge.amplifier import AmplifierGains
from stage_control.bridge.link import SampleGate
from stage_control.bridge.servo_loop import RECEIVE_POLL_S, ServoLoop
from stage_control.nodes.realtime_scheduling import pin_to_cpu, use_fifo
from stage_control.servo import RECORD_FIELDS, RecordRing, ReferenceProgram, ServoLaw

#: how long :meth:`ServoProcess.start` waits for the child to bind and load its law (s)
START_TIMEOUT_S = 60.0
#: the loop looks whether its owner still lives once per this many samples or receive timeouts
OWNER_CHECK_EVERY = 1000


@dataclass(frozen=True)
class ServoSettings:
    """Where the loop listens and how it turns samples into commands (SI units)."""

    bind_address: str
    bind_port: int
    gains: AmplifierGains
    motor_resolution: float        # m/count
    carriage_resolution: float     # m/count
    sample_time: float             # s
    late_threshold: float          # s, the gate's lateness rule
    stale_samples: int             # the loop's silence and rate check (samples)
    ring_capacity: int             # records
    fixed_target: tuple | None = None
    realtime_priority: int = 0     # SCHED_FIFO priority of the loop (0: normal scheduling)
    cpu: int = -1                  # the core the loop's process runs on (-1: any)


class ServoProcess:
    """The owner's handle of the loop's process (see the module docstring)."""

    def __init__(self, settings: ServoSettings, law: ServoLaw, program: ReferenceProgram) -> None:
        self.settings = settings
        size = RecordRing.nbytes(settings.ring_capacity) + 8
        self._memory = shared_memory.SharedMemory(create=True, size=size)
        self.ring = RecordRing.on_buffer(self._memory.buf, settings.ring_capacity)
        self._mail = np.ndarray((1,), dtype=np.int64, buffer=self._memory.buf, offset=size - 8)
        self._mail[0] = 0
        self._connection, child = multiprocessing.Pipe()
        self._process = multiprocessing.get_context("spawn").Process(
            target=_serve, args=(settings, law, program, child, self._memory.name, os.getpid()),
            name="servo-loop", daemon=True)
        self.address: tuple | None = None
        self.scheduling_problem = ""
        self._status: dict = {}

    def start(self) -> None:
        """Start the child; returns once it listens (``ValueError`` if it cannot bind)."""
        self._process.start()
        if not self._connection.poll(START_TIMEOUT_S):
            self.stop()
            raise RuntimeError(f"the servo loop did not start within {START_TIMEOUT_S:g} s")
        kind, *value = self._connection.recv()
        if kind == "error":
            self.stop()
            raise ValueError(value[0])
        self.address, self.scheduling_problem = tuple(value[0]), value[1]

    def _send(self, *message) -> None:
        self._connection.send(message)
        self._mail[0] += 1

    def set_law(self, law: ServoLaw) -> None:
        """The law of the next samples (a move with new settings, its state fresh)."""
        self._send("law", law)

    def set_program(self, program: ReferenceProgram) -> None:
        """The reference of the next samples."""
        self._send("program", program)

    def trip(self, reason: str) -> None:
        """0 N from the next sample the loop takes this in, until :meth:`clear`."""
        self._send("trip", reason)

    def clear(self, law: ServoLaw) -> None:
        """End the fault with a fresh ``law``."""
        self._send("clear", law)

    def drain(self, most: int | None = None) -> np.ndarray:
        """The records written since the last drain, oldest first (at most ``most``)."""
        return self.ring.drain(most)

    def waiting(self) -> int:
        """Records the loop has written that no drain has taken yet: how many samples the newest
        drained record is behind the loop."""
        return self.ring.waiting

    def status(self) -> dict:
        """The newest counters the loop reported (``{}`` before its first report), and a request
        for the next report: the loop answers before its next sample or within
        ``RECEIVE_POLL_S``, so the values are at most one call old."""
        try:
            self._send("status", None)
            while self._connection.poll():
                kind, value = self._connection.recv()
                if kind == "status":
                    self._status = value
        except (EOFError, OSError):
            self._status = {**self._status, "fault": self._status.get("fault") or
                            "servo loop process ended"}
        return self._status

    @property
    def alive(self) -> bool:
        return self._process.is_alive()

    def stop(self) -> None:
        """End the child and free the shared memory."""
        if self._process.is_alive():
            try:
                self._send("stop", None)
            except OSError:
                pass
            self._process.join(timeout=2.0 + 2.0 * RECEIVE_POLL_S)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(timeout=2.0)
        self._connection.close()
        del self.ring, self._mail
        self._memory.close()
        self._memory.unlink()


def _serve(settings: ServoSettings, law: ServoLaw, program: ReferenceProgram, connection,
           memory_name: str, owner: int) -> None:
    """The child: bind, report, serve until told to stop or the owner is gone."""
    memory = shared_memory.SharedMemory(name=memory_name)
    size = RecordRing.nbytes(settings.ring_capacity) + 8
    ring = RecordRing.on_buffer(memory.buf, settings.ring_capacity)
    mail = np.ndarray((1,), dtype=np.int64, buffer=memory.buf, offset=size - 8)
    # the compiled law loaded now (about a second), not on the first sample, which would
    # otherwise find a second of samples queued behind it
    ServoLaw(law.config, law.sample_time).step(0.0, 0.0, 0.0, 0.0, np.zeros(len(RECORD_FIELDS)))
    # the socket's default receive queue: a deeper one would only turn a late loop into one
    # later still; what overflows is lost and counted by the gate
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((settings.bind_address, settings.bind_port))
    except OSError as error:
        connection.send(("error", f"bind_address={settings.bind_address!r}, "
                                  f"bind_port={settings.bind_port}: cannot bind: {error}"))
        return
    loop = ServoLoop(sock, SampleGate(settings.late_threshold, settings.fixed_target),
                     settings.gains, (settings.motor_resolution, settings.carriage_resolution),
                     settings.sample_time, ring, law, program, settings.stale_samples)
    problems = []
    if settings.cpu >= 0:
        problems.append(pin_to_cpu(settings.cpu))
    if settings.realtime_priority:
        # above the owner's threads: a node at the same or a higher SCHED_FIFO priority takes
        # the core from the loop whenever its executor runs (bench/bridge.py: none of 30,000
        # samples answered in time with the owner at 45 and the loop at 40)
        problems.append(use_fifo(settings.realtime_priority))
    connection.send(("started", sock.getsockname(), "; ".join(p for p in problems if p)))
    state = {"mail": 0, "fault": "", "calls": 0}

    def report() -> None:
        connection.send(("status", {**loop.gate.values(), **loop.counts, "fault": loop.fault,
                                    "behind": loop.behind,
                                    "rtt": loop.gate.rtt.summary(),
                                    "last_sample_wall": loop.gate.last_sample_wall}))

    def between() -> None:
        if int(mail[0]) != state["mail"]:
            state["mail"] = int(mail[0])
            while connection.poll():
                kind, value = connection.recv()
                if kind == "law":
                    loop.law = value
                elif kind == "program":
                    loop.take_program(value)
                elif kind == "trip":
                    loop.trip(value)
                elif kind == "clear":
                    loop.clear(value)
                elif kind == "status":
                    report()
                elif kind == "stop":
                    loop.stop()
        if loop.fault != state["fault"]:
            state["fault"] = loop.fault
            report()
        state["calls"] += 1
        if state["calls"] % OWNER_CHECK_EVERY == 0 and os.getppid() != owner:
            loop.stop()   # the owner is gone

    try:
        loop.run(between)
    except (BrokenPipeError, EOFError, KeyboardInterrupt):
        pass
    finally:
        sock.close()
        del ring, mail
        memory.close()
