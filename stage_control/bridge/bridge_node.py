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
"""
from __future__ import annotations

import ipaddress
import math
import socket
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from sensor_msgs.msg import JointState

from stage_control import interface
from stage_control.bags import cdr
from stage_control.bridge import protocol
from stage_control.bridge.amplifier import AmplifierGains
from stage_control.bridge.link import RollingStats, SampleDirectory, SampleGate
from stage_control.nodes import in_process
from stage_control.nodes.base import StageNode, declare, publish_run_config, spin_node
from stage_control.nodes.node_health import diagnostic_array
from stage_control.nodes.stage_graph import TrustedSources
from stage_sim.presets import PRESETS, get_preset

NODE_NAME = interface.BRIDGE_NODE
DEFAULT_BIND_PORT = 47810
RECEIVE_POLL_S = 0.1
RECEIVE_BUFFER_BYTES = 1 << 20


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

    def _publish_diagnostics(self) -> None:
        values = self.diagnostic_values()
        age = values["last_sample_age_s"]
        if age == "never":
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
