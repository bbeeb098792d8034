"""The target side of the bridge protocol, emulated: a preset plant in real time behind UDP.

No ROS here.  :class:`EmulatedTarget` is the target's logic, one call per event
and no clock of its own, so it can be tested sample by sample:

* :meth:`EmulatedTarget.tick` (once per sample period): watchdog, one sample of
  the plant (:class:`stage_sim.integrator.MoreauStepper`, the plant node's
  physics) with the force held, then the encoder counts
  (:class:`stage_sim.encoder.Encoder`) as a SAMPLE datagram (or none, if the
  injected loss drops it);
* :meth:`EmulatedTarget.receive` (per datagram): a COMMAND is checked and its
  voltage turned back into force through :class:`AmplifierGains`.

:func:`run_realtime` drives a target from a socket with absolute monotonic
deadlines; the console script is ``stage-target-emulator``
(:mod:`stage_control.cli.target_emulator`).
"""
from __future__ import annotations

import random
import select
import socket
import time
from collections import OrderedDict

from stage_control.bridge import protocol
from stage_control.bridge.amplifier import AmplifierGains
from stage_sim.encoder import Encoder
from stage_sim.integrator import MoreauStepper
from stage_sim.presets import at_rate, get_preset

DEFAULT_WATCHDOG_PERIODS = 50
#: sample send times kept for matching commands (the oldest command still applied is this old)
SEND_TIMES_KEPT = 1000


class EmulatedTarget:
    """A plant preset speaking the target side of protocol v1 (see the module docstring).

    ``watchdog_periods`` N: a valid command is held for at most N sample periods;
    after that the output is 0 N and the WATCHDOG status bit is set until the next
    valid command.  ``loss_rate`` drops that fraction of samples (seeded by ``seed``)
    instead of sending them, for tests of the host's loss accounting.  ``rate`` (Hz) samples the
    preset at another rate with the same integration step (:func:`stage_sim.presets.at_rate`).
    """

    def __init__(self, preset: str = "nano_stage", gains: AmplifierGains | None = None,
                 watchdog_periods: int = DEFAULT_WATCHDOG_PERIODS, loss_rate: float = 0.0,
                 seed: int = 0, session: int | None = None, rate: float | None = None) -> None:
        if not (isinstance(watchdog_periods, int) and watchdog_periods >= 1):
            raise ValueError(f"watchdog_periods={watchdog_periods!r}: must be an integer >= 1")
        if not 0.0 <= loss_rate < 1.0:
            raise ValueError(f"loss_rate={loss_rate!r}: must be in [0, 1)")
        self.preset = get_preset(preset) if rate is None else at_rate(get_preset(preset), rate)
        self.gains = gains or AmplifierGains()
        self.sample_time = self.preset.sample_time
        self.substeps = self.preset.substeps
        self.stepper = MoreauStepper(self.preset.plant, self.sample_time / self.substeps)
        self.stepper.reset([self.preset.start] * self.preset.plant.dof)
        self.motor_encoder = Encoder(self.preset.motor_encoder)
        self.carriage_encoder = Encoder(self.preset.load_encoder)
        self.watchdog_periods = watchdog_periods
        self.loss_rate = loss_rate
        self._loss = random.Random(seed)
        self.session = session if session is not None else random.SystemRandom().getrandbits(32)
        self.sequence = -1                 # last sample taken
        self.force = 0.0                   # N, applied from the last tick on
        self._commanded_force = 0.0
        self.clamped = False
        self.rejected_last = False
        self.last_applied_sequence = -1
        self.last_command_period = -1      # the sample period in which it arrived
        self.periods_without_command = 0
        self.watchdog_active = True        # no command yet: the output is 0 N
        self.watchdog_trips = 0
        self.watchdog_trip_sequence = -1
        self.rtt_ns = 0
        self._send_times: OrderedDict[int, float] = OrderedDict()
        self.counters = {"samples_taken": 0, "samples_sent": 0, "samples_dropped": 0,
                         "commands_applied": 0, "commands_late": 0, "commands_clamped": 0,
                         "commands_stale": 0,
                         "commands_future": 0, "commands_other_session": 0,
                         "commands_mode_unsupported": 0, "commands_malformed": 0}
        self.malformed: dict[str, int] = {}
        self.dropped_sequences: list[int] = []

    # -- one sample period -----------------------------------------------------------------
    def tick(self, now_s: float) -> bytes | None:
        """The next sample period: watchdog, plant step, encoder counts; the datagram or None."""
        if self.sequence >= 0:
            self.periods_without_command += 1
            if self.periods_without_command > self.watchdog_periods and not self.watchdog_active:
                self.watchdog_active = True
                self.watchdog_trips += 1
                self.watchdog_trip_sequence = self.sequence + 1
            self.force = 0.0 if self.watchdog_active else self._commanded_force
            self.stepper.advance(self.force, self.substeps)
        self.sequence += 1
        self.counters["samples_taken"] += 1
        positions = self.stepper.state.positions
        packet = protocol.encode_sample(protocol.Sample(
            session=self.session, sequence=self.sequence,
            target_time_ns=round(self.sequence * self.sample_time * 1e9),
            motor_counts=self.motor_encoder.counts(positions[0]),
            carriage_counts=self.carriage_encoder.counts(positions[-1]),
            status=self.status(), rtt_ns=self.rtt_ns))
        if self.loss_rate and self._loss.random() < self.loss_rate:
            self.counters["samples_dropped"] += 1
            self.dropped_sequences.append(self.sequence)
            return None
        self._send_times[self.sequence] = now_s
        if len(self._send_times) > SEND_TIMES_KEPT:
            self._send_times.popitem(last=False)
        self.counters["samples_sent"] += 1
        return packet

    def awaits_answer(self) -> float | None:
        """Monotonic time (s) the newest sample was sent if no command has answered it yet,
        else None (none sent yet, answered, or dropped on purpose)."""
        if self.last_applied_sequence >= self.sequence:
            return None
        return self._send_times.get(self.sequence)

    def status(self) -> int:
        """STATUS_* bits of the sample being sent."""
        bits = protocol.STATUS_WATCHDOG if self.watchdog_active else 0
        if self.clamped:
            bits |= protocol.STATUS_CLAMPED
        if self.rejected_last:
            bits |= protocol.STATUS_COMMAND_REJECTED
        return bits

    # -- commands --------------------------------------------------------------------------
    def receive(self, data: bytes, now_s: float) -> bool:
        """Check one datagram from the host; apply it if it is a valid command.  Never raises."""
        packet = protocol.decode(data)
        reason = self._refusal(packet)
        if reason:
            self.counters[reason] += 1
            self.rejected_last = True
            return False
        self.rejected_last = False
        self._commanded_force, self.clamped = self.gains.force(packet.value)
        self.counters["commands_clamped"] += self.clamped
        self.counters["commands_applied"] += 1
        # the next sample was taken before this answer came: it acts one period (or more) late
        self.counters["commands_late"] += packet.sequence < self.sequence
        self.last_applied_sequence = packet.sequence
        self.last_command_period = self.sequence
        self.periods_without_command = 0
        self.watchdog_active = False
        sent = self._send_times.get(packet.sequence)
        if sent is not None:
            self.rtt_ns = min(protocol.U32_MAX, max(0, round((now_s - sent) * 1e9)))
        return True

    def _refusal(self, packet) -> str:
        """The counter of the reason ``packet`` is not applied, or an empty string."""
        if isinstance(packet, protocol.DecodeError):
            self.malformed[packet.kind] = self.malformed.get(packet.kind, 0) + 1
            return "commands_malformed"
        if not isinstance(packet, protocol.Command):
            self.malformed["type"] = self.malformed.get("type", 0) + 1
            return "commands_malformed"
        if packet.session != self.session:
            return "commands_other_session"
        if packet.sequence > self.sequence:
            return "commands_future"
        if packet.sequence < self.last_applied_sequence or \
                self.sequence - packet.sequence >= self.watchdog_periods:
            return "commands_stale"
        if packet.mode != protocol.MODE_VOLTAGE:
            return "commands_mode_unsupported"
        return ""

    def report(self) -> dict:
        """Counters and state, JSON-ready (units in the key names)."""
        positions = self.stepper.state.positions
        return {**self.counters, "malformed": dict(self.malformed), "session": self.session,
                "sequence": self.sequence, "time_s": self.sequence * self.sample_time,
                "force_N": self.force, "commanded_force_N": self._commanded_force,
                "watchdog_active": self.watchdog_active, "watchdog_trips": self.watchdog_trips,
                "watchdog_trip_sequence": self.watchdog_trip_sequence,
                "watchdog_periods": self.watchdog_periods,
                "last_applied_sequence": self.last_applied_sequence,
                "last_command_period": self.last_command_period, "rtt_us": self.rtt_ns / 1e3,
                "motor_position_m": positions[0], "carriage_position_m": positions[-1]}


def run_realtime(target: EmulatedTarget, sock: socket.socket, host_address, should_stop,
                 on_report=None, report_period_s: float = 1.0, max_lag_periods: int = 20,
                 answer_timeout_s: float | None = None) -> dict:
    """Run ``target`` on ``sock`` at its sample rate until ``should_stop()``; the loop counters.

    Sample ``k`` is due at ``start + k Ts`` (absolute monotonic deadlines, so the
    rate does not drift with the work done); datagrams are taken as they arrive
    until the deadline.  A loop more than ``max_lag_periods`` behind its schedule
    (a stalled machine) restarts the schedule from now instead of bursting samples
    (counted in ``schedule_resets``); every tick later than one period is an overrun.

    With ``answer_timeout_s`` (lockstep) the next sample is also not taken before the
    command answering the newest one has come, or ``answer_timeout_s`` has passed since
    that sample was sent (``answer_timeouts``): every command then acts from the next
    sample, as in the lockstep simulation, whatever the host's delays.  A wait past
    the next deadline restarts the schedule from the answer (``answer_waits``).  After a
    timeout no sample waits until the next command has come, so a host that is not there
    (yet, or any more) costs one timeout and then meets the sample rate and the watchdog.
    """
    loop = {"overruns": 0, "schedule_resets": 0, "socket_errors": 0}
    if answer_timeout_s is not None:
        loop.update(answer_waits=0, answer_timeouts=0)
    given_up_after = None   # lockstep, after a timeout: no wait until a command newer than this
    period = target.sample_time
    start = time.monotonic()
    next_report = start + report_period_s
    k = 0
    while not should_stop():
        deadline = start + k * period
        now = _take_datagrams_until(target, sock, loop, deadline)
        waits = answer_timeout_s is not None and (
            given_up_after is None or target.last_applied_sequence > given_up_after)
        sent = target.awaits_answer() if waits else None
        if sent is not None:
            now = _take_datagrams_until(target, sock, loop, sent + answer_timeout_s,
                                        lambda: target.awaits_answer() is None or should_stop())
            if target.awaits_answer() is not None:
                loop["answer_timeouts"] += 1
                given_up_after = target.last_applied_sequence
            if now > deadline + period:
                loop["answer_waits"] += 1
                start, k, deadline = now, 0, now
        lag = now - deadline
        if lag > period:
            loop["overruns"] += 1
        if lag > max_lag_periods * period:
            loop["schedule_resets"] += 1
            start, k = now, 0
        packet = target.tick(time.monotonic())
        if packet is not None:
            try:
                sock.sendto(packet, host_address)
            except OSError:
                loop["socket_errors"] += 1
        k += 1
        if on_report is not None and now >= next_report:
            next_report = now + report_period_s
            on_report({**target.report(), **loop})
    return loop


def _take_datagrams_until(target: EmulatedTarget, sock: socket.socket, loop: dict, until: float,
                          done=lambda: False) -> float:
    """Hand datagrams to the target as they come until monotonic time ``until`` or ``done()``;
    the time it ended."""
    now = time.monotonic()
    while now < until and not done():
        readable, _, _ = select.select([sock], [], [], until - now)
        if readable:
            _drain(target, sock, loop)
        now = time.monotonic()
    _drain(target, sock, loop)
    return now


def _drain(target: EmulatedTarget, sock: socket.socket, loop: dict) -> None:
    """Hand every datagram waiting on ``sock`` to the target."""
    while True:
        try:
            data = sock.recv(2048)
        except BlockingIOError:
            return
        except OSError:  # e.g. ICMP port unreachable reported on loopback
            loop["socket_errors"] += 1
            return
        target.receive(data, time.monotonic())
