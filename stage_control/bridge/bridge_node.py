"""``hardware_bridge`` node: the encoder topics and the force command, served by a real-time target.

Wiring only: packets are :mod:`.protocol`, force <-> voltage is :mod:`.amplifier`,
the sequence and lateness rules are :mod:`.link`.  A receiver thread takes the
target's SAMPLE datagrams from a UDP socket (loopback by default; another
address only with ``allow_non_loopback``), converts the counts to metres with
the encoder resolutions and publishes them on ``motor_encoder/position`` and
``carriage_encoder/position``, exactly as the encoder nodes do, stamped with the
target's sample time so both readings of a sample carry the same stamp.  Each
``command`` (WrenchStamped, force.x in N) goes back as a COMMAND datagram with
the amplifier voltage and the sequence of the sample it was computed from: the
controller stamps a realtime command with the stamp of the reading it answers
(:class:`.link.SampleDirectory`).
Counters and round-trip statistics go to ``/diagnostics`` once a second; no
datagram and no message can end the node (see msg_docs/bridge.md).

With ``loop: servo`` the socket is not the node's: the servo loop
(:mod:`.servo_loop`) serves it in a process of its own (:mod:`.servo_process`) and
runs the composed controller's law on every sample.  The node offers that loop to
the controller (:class:`stage_control.nodes.in_process.ServoPort`), drains its
records on the executor, hands them to the controller, publishes every
``decimation``-th sample's readings on the encoder topics and every record on
``servo/records``.
"""
from __future__ import annotations

import ipaddress
import math
import socket
import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from stage_control import interface
from stage_control.bags import cdr
from stage_control.bridge import protocol
from stage_control.bridge.amplifier import AmplifierGains
from stage_control.bridge.link import RollingStats, SampleDirectory, SampleGate
from stage_control.bridge.servo_process import ServoProcess, ServoSettings
from stage_control.nodes import in_process
from stage_control.nodes.base import StageNode, declare, publish_run_config, spin_node
from stage_control.nodes.node_health import diagnostic_array
from stage_control.nodes.stage_graph import TrustedSources
from stage_control.servo import (
    R_CARRIAGE, R_MOTOR, R_TIME, RECORD_FIELDS, ReferenceProgram, ServoLaw)
from stage_sim.presets import PRESETS, get_preset

NODE_NAME = interface.BRIDGE_NODE
DEFAULT_BIND_PORT = 47810
RECEIVE_POLL_S = 0.1
RECEIVE_BUFFER_BYTES = 1 << 20
LOOPS = ("topics", "servo")
#: servo: the records are drained this often (wall s) ...
SERVO_DRAIN_PERIOD_S = 0.01
#: ... from a ring that holds this long of samples (s of stage time)
SERVO_RING_S = 10.0
#: ... and published this many to a message (61 kB: below the 64 kB of one datagram) ...
SERVO_RECORDS_PER_MESSAGE = 400
#: ... or, when fewer are waiting, what came in this long (wall s): a recorder's cost is per
#: message, and the records QoS keeps its last 1000 messages (40 s at 10 kHz)
SERVO_RECORDS_PERIOD_S = 0.04


class HardwareBridge(StageNode):
    """UDP target <-> encoder topics and command (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        preset = get_preset(declare(self, "preset", "nano_stage",
                                    "preset for the defaults: " + ", ".join(PRESETS), read_only=True))
        self.bind_address = declare(self, "bind_address", "127.0.0.1",
                                    "IPv4 address the bridge listens on", read_only=True)
        self.bind_port = declare(self, "bind_port", DEFAULT_BIND_PORT,
                                 "UDP port the bridge listens on (0 = any free port)", low=0,
                                 high=65535, read_only=True)
        allow_network = declare(self, "allow_non_loopback", False,
                                "must be true to bind an address that is not loopback", read_only=True)
        target_address = declare(self, "target_address", "",
                                 "IPv4 address of the target; empty = answer wherever samples "
                                 "come from", read_only=True)
        target_port = declare(self, "target_port", 0,
                              "UDP port of the target; 0 = the port the samples come from", low=0,
                              high=65535, read_only=True)
        self.resolution = {
            "motor": declare(self, "motor_resolution", preset.motor_encoder.resolution,
                             "motor encoder: metres per count (m)", low=1e-15, read_only=True),
            "carriage": declare(self, "carriage_resolution", preset.load_encoder.resolution,
                                "carriage encoder: metres per count (m)", low=1e-15, read_only=True)}
        self.gains = AmplifierGains(
            declare(self, "spindle_ratio", AmplifierGains.spindle_ratio,
                    "i: carriage travel per spindle radian (m/rad)", low=1e-12, read_only=True),
            declare(self, "amplifier_gain", AmplifierGains.amplifier_gain,
                    "g_m: amplifier current per command volt (A/V)", low=1e-12, read_only=True),
            declare(self, "torque_constant", AmplifierGains.torque_constant,
                    "K_T: motor torque per ampere (N m/A)", low=1e-12, read_only=True),
            declare(self, "voltage_limit", AmplifierGains.voltage_limit,
                    "command voltage clamp +- (V)", low=1e-6, read_only=True),
            declare(self, "force_limit", float(preset.force_limit),
                    "the stage's force ceiling (N), from the preset (stage_sim/presets.py): a "
                    "command is clamped to it before it becomes a voltage", low=1e-9, high=1e9,
                    read_only=True))
        sample_time = declare(self, "sample_time", preset.sample_time,
                              "sample period of the target (s), for the defaults below", low=1e-6,
                              high=0.1, read_only=True)
        self.late_threshold = declare(self, "late_threshold", 2.0 * sample_time,
                                      "a sample delayed this much more than the best recent one is "
                                      "late (s)", low=0.0, read_only=True)
        self.sample_timeout = declare(self, "sample_timeout", 0.1,
                                      "no sample for this long (wall s): target silent (ERROR)",
                                      low=1e-3, read_only=True)
        self.loop = declare(self, "loop", "topics", "topics: the receive thread publishes every "
                            "sample and the controller answers on the command topic; servo: the "
                            "servo loop's process runs the composed controller's law on every "
                            "sample", read_only=True, choices=LOOPS)
        self.decimation = declare(self, "decimation", 10, "servo: the encoder topics carry every "
                                  "this many-th sample (servo/records carries them all)", low=1,
                                  high=100_000, read_only=True)
        stale_samples = declare(self, "stale_samples", 100, "servo: the loop faults to 0 N after "
                                "this many sample periods Ts without a sample, or this many "
                                "samples in a row it came too late for", low=2, high=1_000_000,
                                read_only=True)
        servo_priority = declare(self, "servo_priority", 0, "servo: SCHED_FIFO priority of the "
                                 "loop's process (0 = normal scheduling); above the nodes' "
                                 "realtime_priority, or their threads take its core", low=0,
                                 high=99, read_only=True)
        servo_cpu = declare(self, "servo_cpu", -1, "servo: the core the loop's process runs on "
                            "(-1 = any); a core of its own leaves the others to the nodes",
                            low=-1, high=4095, read_only=True)
        self._check_address("bind_address", self.bind_address, allow_network)
        self.fixed_target = None
        if target_address:
            self._check_address("target_address", target_address, allow_network)
            self.fixed_target = (target_address, target_port or None)
        self.gate = SampleGate(self.late_threshold, self.fixed_target)
        self.turnaround = RollingStats()
        self.samples = SampleDirectory()
        self.counts = {"published": 0, "commands_sent": 0, "commands_clamped": 0,
                       "commands_non_finite": 0, "commands_before_sample": 0, "send_errors": 0}
        self._lock = threading.Lock()
        qos = interface.stream_qos()
        # bytes (stage_control.bags.cdr), delivered in process first (nodes/in_process.py)
        self._writers = {joint: cdr.joint_state_writer([joint], positions=1)
                         for joint in ("motor", "carriage")}
        self.publishers_by_joint = {
            "motor": self.loop_publisher(JointState, interface.MOTOR_ENCODER, qos),
            "carriage": self.loop_publisher(JointState, interface.CARRIAGE_ENCODER, qos)}
        # commands through DDS only from the stage's controller (stage_control.nodes.stage_graph);
        # in process they are the composed controller's
        self.sources = TrustedSources(self, {interface.COMMAND: "command"})
        subscription = self.loop_subscription(
            WrenchStamped, interface.COMMAND, self.guard(self._on_command, "command"), qos,
            admit=lambda: self.sources.take(interface.COMMAND),
            event_callbacks=self.sources.event_callbacks(interface.COMMAND))
        self.sources.local[interface.COMMAND] = lambda: subscription.subscription is None
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, interface.DIAGNOSTICS, 10)
        self.servo: ServoProcess | None = None
        if self.loop == "servo":
            self._start_servo(preset, sample_time, stale_samples, servo_priority, servo_cpu)
            return
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            self.socket.bind((self.bind_address, self.bind_port))
        except OSError as error:
            self.socket.close()
            raise ValueError(f"bind_address={self.bind_address!r}, bind_port={self.bind_port}: "
                             f"cannot bind: {error}") from None
        self.socket.settimeout(RECEIVE_POLL_S)
        self.bound = self.socket.getsockname()
        self._config_publisher = publish_run_config(
            self, {"bridge": {"listening": f"{self.bound[0]}:{self.bound[1]}",
                              "newtons_per_volt": self.gains.newtons_per_volt,
                              "command_limit_v": self.gains.command_limit,
                              "protocol_version": protocol.VERSION}})
        self.create_timer(1.0, self.guard(self._publish_diagnostics, "diagnostics"),
                          clock=_wall_clock())
        # what the receive thread publishes (readings; a composed controller's command and
        # state) goes out through DDS from the executor (see nodes/in_process.py)
        self.create_timer(in_process.FLUSH_PERIOD_S, in_process.flush,
                          clock=_wall_clock())
        self._running = True
        # the receive thread waiting for the GIL gets it within a tenth of a sample period
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.1 * sample_time))
        self.use_realtime_settings()   # before the receiver starts: it inherits the policy
        self._receiver = threading.Thread(target=self._receive_loop, name="bridge-receive",
                                          daemon=True)
        self._receiver.start()
        self.get_logger().info(
            f"listening on udp {self.bound[0]}:{self.bound[1]}; {self.gains.newtons_per_volt:.4g} N/V, "
            f"clamp +-{self.gains.command_limit:.4g} V (voltage_limit {self.gains.voltage_limit:g} V, "
            f"force_limit {self.gains.force_limit:g} N)")

    def _start_servo(self, preset, sample_time: float, stale_samples: int, priority: int,
                     cpu: int) -> None:
        """``loop: servo``: the composed controller starts the loop (:meth:`_start_loop`) with its
        law; until then no socket is bound and the target gets no answer."""
        self._settings = ServoSettings(
            self.bind_address, self.bind_port, self.gains, self.resolution["motor"],
            self.resolution["carriage"], sample_time, self.late_threshold, stale_samples,
            max(2, round(SERVO_RING_S / sample_time)), self.fixed_target, priority, cpu)
        self.bound = (self.bind_address, self.bind_port)
        self.records_publisher = self.create_publisher(Float64MultiArray, interface.SERVO_RECORDS,
                                                       interface.records_qos())
        self._records = Float64MultiArray()
        self._unpublished: list[np.ndarray] = []     # drained records not on servo/records yet
        self._records_published_at = time.monotonic()
        self._records.layout.dim = [MultiArrayDimension(label="record"), MultiArrayDimension(
            label=",".join(RECORD_FIELDS), size=len(RECORD_FIELDS), stride=len(RECORD_FIELDS))]
        self.create_timer(1.0, self.guard(self._publish_diagnostics, "diagnostics"),
                          clock=_wall_clock())
        self.create_timer(SERVO_DRAIN_PERIOD_S, self.guard(self._drain_servo, "servo_drain"),
                          clock=_wall_clock())
        self.create_timer(in_process.FLUSH_PERIOD_S, in_process.flush, clock=_wall_clock())
        self.use_realtime_settings()
        self.port = in_process.ServoPort(self._start_loop, self.decimation)
        in_process.offer_servo(self.port)   # a controller already composed starts the loop now

    def _start_loop(self, law: ServoLaw, program: ReferenceProgram) -> ServoProcess:
        """The servo loop's process, bound and serving (ValueError naming bind_address and
        bind_port if it cannot bind)."""
        if self.servo is not None:
            raise ValueError("the servo loop runs already: one controller per bridge")
        servo = ServoProcess(self._settings, law, program)
        servo.start()
        self.servo, self.bound = servo, servo.address
        if servo.scheduling_problem:   # a WARN on /diagnostics, with the nodes' own
            self.get_logger().warn(f"servo loop: {servo.scheduling_problem}")
            self.scheduling_problem = "; ".join(filter(None, (
                self.scheduling_problem, f"servo loop: {servo.scheduling_problem}")))
        self._config_publisher = publish_run_config(
            self, {"bridge": {"listening": f"{self.bound[0]}:{self.bound[1]}", "loop": "servo",
                              "decimation": self.decimation,
                              "newtons_per_volt": self.gains.newtons_per_volt,
                              "command_limit_v": self.gains.command_limit,
                              "protocol_version": protocol.VERSION}})
        self.get_logger().info(
            f"servo loop listening on udp {self.bound[0]}:{self.bound[1]}; encoder topics at "
            f"every {self.decimation}th sample, every record on {interface.SERVO_RECORDS}")
        return servo

    def _drain_servo(self) -> None:
        """The loop's records: all on servo/records (a few drains to a message), to the
        controller, and the decimated readings on the encoder topics."""
        if self.servo is None:
            return
        # at most two periods' worth a call: a backlog waits in the ring (and, when that is full,
        # is counted as dropped) instead of holding the executor from the services for seconds
        rows = self.servo.drain(round(2.0 * SERVO_DRAIN_PERIOD_S / self._settings.sample_time))
        if len(rows):
            self._unpublished.append(rows)
        self._publish_records(flush=False)
        if not len(rows):
            return
        for reader in self.port.readers:
            reader(rows)
        samples = np.rint(rows[:, R_TIME] / self._settings.sample_time).astype(np.int64)
        for row in rows[samples % self.decimation == 0]:
            stamp = interface.seconds_to_stamp_fields(float(row[R_TIME]))
            self.publishers_by_joint["motor"].publish(
                self._writers["motor"].bytes((float(row[R_MOTOR]),), stamp=stamp))
            self.publishers_by_joint["carriage"].publish(
                self._writers["carriage"].bytes((float(row[R_CARRIAGE]),), stamp=stamp))

    def _publish_records(self, flush: bool) -> None:
        """The drained records on servo/records: every full message, and the rest too when
        ``flush`` or SERVO_RECORDS_PERIOD_S have passed since the last message.  A goal's last
        records may come after its result; the recorder waits for them (recorder.md)."""
        waiting = sum(len(rows) for rows in self._unpublished)
        now = time.monotonic()
        due = flush or now - self._records_published_at >= SERVO_RECORDS_PERIOD_S
        whole = waiting if due else waiting - waiting % SERVO_RECORDS_PER_MESSAGE
        if not whole:
            return       # nothing, or less than a message before it is due: joined later
        rows = np.concatenate(self._unpublished)
        self._unpublished = [rows[whole:]] if whole < len(rows) else []
        for first in range(0, whole, SERVO_RECORDS_PER_MESSAGE):
            part = rows[first:min(first + SERVO_RECORDS_PER_MESSAGE, whole)]
            self._records.layout.dim[0].size = len(part)
            self._records.layout.dim[0].stride = part.size
            self._records.data = part.ravel().tolist()
            self.records_publisher.publish(self._records)
        self._records_published_at = now

    @staticmethod
    def _check_address(name: str, text: str, allow_network: bool) -> None:
        try:
            address = ipaddress.IPv4Address(text)
        except ValueError:
            raise ValueError(f"{name}={text!r}: must be an IPv4 address such as 127.0.0.1") from None
        if not address.is_loopback and not allow_network:
            raise ValueError(f"{name}={text!r}: not a loopback address; set "
                             "allow_non_loopback:=true to use a network")

    # -- target -> ROS ---------------------------------------------------------------------
    def _receive_loop(self) -> None:
        while self._running:
            try:
                data, source = self.socket.recvfrom(2048)
            except TimeoutError:  # quiet link: look at the running flag again
                continue
            except OSError as error:
                if not self._running:
                    return
                self.count_drop("receive", f"{type(error).__name__}: {error}")
                continue
            try:
                self.on_datagram(data, source, time.monotonic())
            except Exception as error:  # noqa: BLE001 - no datagram ends the receiver
                self.count_drop("receive", f"{type(error).__name__}: {error}")

    def on_datagram(self, data: bytes, source, arrival: float) -> None:
        """One datagram from the network: validate and account, then publish the readings.

        Composed with the controller, publishing runs the controller in this thread
        (:mod:`stage_control.nodes.in_process`) and its command goes out through
        :meth:`_on_command` before the readings are published through DDS.
        """
        with self._lock:
            packet, reply = self._accept(data, source, arrival)
            if packet is None:
                return
            faulted = bool(packet.status & protocol.STATUS_ENCODER_FAULT)
            stamp = divmod(packet.target_time_ns, 1_000_000_000)
            readings = [self._writers[joint].bytes(
                (math.nan if faulted else counts * self.resolution[joint],), stamp=stamp)
                for joint, counts in (("carriage", packet.carriage_counts),
                                      ("motor", packet.motor_counts))]
            # what a command for this sample needs: session, sequence, address, publish time, answered
            self.samples.add_sample(packet.target_time_ns, [packet.session, packet.sequence, reply,
                                                            time.monotonic(), False])
            self.counts["published"] += 1
        # the motor reading first: a strategy that needs it finds it when the carriage's comes
        self.publishers_by_joint["motor"].publish(readings[1])
        self.publishers_by_joint["carriage"].publish(readings[0])

    def _accept(self, data: bytes, source, arrival: float):
        """``(sample, reply address)`` of a datagram to publish, or ``(None, None)``; counts."""
        return self.gate.accept(data, source, arrival)

    # -- ROS -> target ---------------------------------------------------------------------
    def _on_command(self, raw: bytes) -> None:
        """A force command goes back with the sample its stamp names (the newest if none)."""
        if self.loop == "servo":
            return   # the servo loop answers every sample; this is the controller's decimated copy
        message = self.take(raw, cdr.read_wrench_stamped, lambda _: "", "command")
        if message is None:
            return
        force = float(message.force[0])
        stamp_ns = message.stamp.sec * 1_000_000_000 + message.stamp.nanosec
        with self._lock:
            if self.samples.newest() is None:
                self.counts["commands_before_sample"] += 1
                return
            ref = self.samples.answered(stamp_ns)
        self._send(force, ref)

    def _send(self, force: float, ref) -> None:
        """Send ``force`` as a COMMAND with its voltage, answering the sample of ``ref``."""
        session, sequence, reply, published, answered = ref
        with self._lock:
            if not math.isfinite(force):
                self.counts["commands_non_finite"] += 1  # sent as 0 V, the safe output
            volts, clamped = self.gains.voltage(force)
            self.counts["commands_clamped"] += clamped and math.isfinite(force)
        packet = protocol.encode_command(protocol.Command(session, sequence,
                                                          protocol.MODE_VOLTAGE, volts))
        try:
            self.socket.sendto(packet, reply)
        except OSError as error:
            with self._lock:
                self.counts["send_errors"] += 1
            self.count_drop("send", f"{type(error).__name__}: {error}")
            return
        with self._lock:
            self.counts["commands_sent"] += 1
            if not answered:
                self.turnaround.add((time.monotonic() - published) * 1e6)
                ref[4] = True

    # -- diagnostics -----------------------------------------------------------------------
    def diagnostic_values(self) -> dict:
        """Every counter and statistic, as published on /diagnostics."""
        if self.servo is not None:
            return self._servo_values()
        with self._lock:
            values = {"commands_matched": self.samples.matched,
                      "commands_unknown_sample": self.samples.unknown_sample,
                      **self.gate.values(), **self.counts}
            for name, stats in (("rtt", self.gate.rtt), ("turnaround", self.turnaround)):
                for key, value in stats.summary().items():
                    values[f"{name}_{key}_us"] = round(value, 1) if math.isfinite(value) else "nan"
            silent = (time.monotonic() - self.gate.last_sample_wall
                      if self.gate.last_sample_wall is not None else math.inf)
        values["last_sample_age_s"] = round(silent, 3) if math.isfinite(silent) else "never"
        values.update(self.sources.values())
        return values

    def _servo_values(self) -> dict:
        """The servo loop's counters (its newest report) and its ring's."""
        if self.servo is None:
            return {"loop": "servo", "servo_process": "waiting for a controller to start it",
                    "decimation": self.decimation, "last_sample_age_s": "never"}
        status = dict(self.servo.status())
        rtt = status.pop("rtt", {})
        last = status.pop("last_sample_wall", None)
        values = {"loop": "servo", **status, "decimation": self.decimation,
                  "records_written": self.servo.ring.written,
                  "records_dropped": self.servo.ring.dropped,
                  "ring_high_water": self.servo.ring.high_water,
                  "ring_capacity": self.servo.ring.capacity,
                  "servo_process": "running" if self.servo.alive else "ended"}
        for key, value in rtt.items():
            values[f"rtt_{key}_us"] = round(value, 1) if math.isfinite(value) else "nan"
        silent = time.monotonic() - last if last is not None else math.inf
        values["last_sample_age_s"] = round(silent, 3) if math.isfinite(silent) else "never"
        values.update(self.sources.values())
        return values

    def _publish_diagnostics(self) -> None:
        values = self.diagnostic_values()
        age = values["last_sample_age_s"]
        if self.loop == "servo" and self.servo is None:
            level, message = DiagnosticStatus.WARN, "servo loop: waiting for a controller"
        elif self.servo is not None and not self.servo.alive:
            level, message = DiagnosticStatus.ERROR, "servo loop process ended: command lost"
        elif self.servo is not None and values.get("fault"):
            level, message = DiagnosticStatus.ERROR, f"servo loop: {values['fault']}"
        elif age == "never":
            level, message = DiagnosticStatus.WARN, "waiting for the target"
        elif age > self.sample_timeout:
            level, message = DiagnosticStatus.ERROR, f"target silent for {age:.3f} s"
        elif self.sources.problem():
            level, message = DiagnosticStatus.ERROR, (
                f"dropping commands not from the stage's controller: {self.sources.problem()}")
        elif values["target_status"] != "ok":
            level, message = DiagnosticStatus.WARN, f"target: {values['target_status']}"
        elif self.scheduling_problem:
            level, message = DiagnosticStatus.WARN, self.scheduling_problem
        else:
            level, message = DiagnosticStatus.OK, "running"
        self.diagnostics_publisher.publish(diagnostic_array(
            self, level, message, [*values.items(), *self.scheduling_values()],
            f"udp://{self.bound[0]}:{self.bound[1]}"))

    def destroy_node(self) -> None:
        if self.loop == "servo":
            in_process.withdraw_servo(self.port)
            if self.servo is not None:
                self._unpublished.append(self.servo.drain())   # the bag gets the loop's last records
                self._publish_records(flush=True)
                self.servo.stop()
            super().destroy_node()
            return
        self._running = False
        if self._receiver.is_alive():
            self._receiver.join(timeout=2.0 * RECEIVE_POLL_S + 1.0)
        self.socket.close()
        super().destroy_node()


def _wall_clock():
    from rclpy.clock import Clock, ClockType
    return Clock(clock_type=ClockType.STEADY_TIME)


def main(args=None) -> None:
    """Console script ``hardware_bridge``."""
    spin_node(HardwareBridge, args)


if __name__ == "__main__":
    main()
