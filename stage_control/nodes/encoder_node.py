"""Encoder node: reads the true state, publishes one quantised position per sample.

Wiring only; quantisation and noise are :class:`stage_sim.encoder.Encoder`.
One process per encoder: ``motor_encoder_node`` and ``carriage_encoder_node``.  The
reading carries the time stamp of the state it measured.  A re-sent state of a
sample already measured gets the same reading again (the noise is drawn once
per sample), so runs stay reproducible.  A hardware bridge publishes the same
topic with the same message.

A state that cannot be measured (no position for this joint, a non-finite
position, a corrupt stamp) is dropped and counted, and the encoder goes on with
the next one; the counts are on ``/diagnostics`` once a second.
"""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState

from stage_control import interface
from stage_control.bags import cdr
from stage_control.nodes.base import StageNode, declare, publish_run_config, spin_node
from stage_control.nodes.node_health import (
    diagnostic_array, finite_problem, stamp_problem)
from stage_sim.encoder import Encoder, EncoderSpec
from stage_sim.presets import PRESETS, get_preset

TOPICS = {"motor": interface.MOTOR_ENCODER, "carriage": interface.CARRIAGE_ENCODER}
#: largest |position| (m) an encoder reads; beyond it a state is corrupt (and the count would overflow)
MAX_POSITION_M = 1.0e3


class EncoderNode(StageNode):
    """Quantising position sensor on one joint of TRUE_STATE."""

    def __init__(self, joint: str) -> None:
        super().__init__(f"{joint}_encoder")
        preset = get_preset(declare(self, "preset", "nano_stage",
                                    "preset for the defaults: " + ", ".join(PRESETS), read_only=True))
        default = preset.motor_encoder if joint == "motor" else preset.load_encoder
        spec = EncoderSpec(
            resolution=declare(self, "resolution", default.resolution, "resolution (m)",
                               low=1e-15, read_only=True),
            noise_std=declare(self, "noise_std", default.noise_std,
                              "white noise before quantisation, std (m)", low=0.0, read_only=True),
            offset=declare(self, "offset", default.offset, "offset (m)", read_only=True),
            seed=declare(self, "seed", default.seed, "seed of the noise generator", read_only=True))
        self.rate = declare(self, "rate", 0.0,
                            "publish rate in Hz of stage time; 0 = every plant sample (required in "
                            "lockstep: the controller waits for every sample)", low=0.0, read_only=True)
        # in realtime the encoders are links of the loop: in a process of their own they need the
        # loop's scheduling too, else a busy machine starves them and the controller faults stale
        self.use_realtime_settings()
        self.encoder = Encoder(spec)
        self.joint = joint
        self.index = interface.JOINTS.index(joint)
        self._last_stamp = None
        self._last_reading = None
        self._last_published_time = None
        qos = interface.stream_qos()
        self._writer = cdr.joint_state_writer([joint], positions=1)
        self.published = 0
        # bytes, read and written by stage_control.bags.cdr, not rclpy message objects; delivered
        # in process first when composed (nodes/in_process.py)
        self.publisher = self.loop_publisher(JointState, TOPICS[joint], qos)
        self.loop_subscription(JointState, interface.TRUE_STATE,
                               self.guard(self._on_state, "true_state"), qos, stream=True)
        self.diagnostics_publisher = self.create_publisher(
            DiagnosticArray, interface.DIAGNOSTICS, 10)
        self.create_timer(1.0, self.guard(self._publish_diagnostics, "diagnostics"),
                          clock=Clock(clock_type=ClockType.STEADY_TIME))  # runs while stage time stands still
        publish_run_config(self, {"encoder": {"joint": joint, "resolution": spec.resolution,
                                              "noise_std": spec.noise_std, "offset": spec.offset,
                                              "seed": spec.seed}})

    def _state_problem(self, state: cdr.JointStateData) -> str:
        """Why ``state`` cannot be measured, or an empty string."""
        if len(state.position) <= self.index:
            return (f"true_state has {len(state.position)} positions: needs "
                    f"{self.index + 1} ({self.joint} is entry {self.index})")
        return (finite_problem(f"position[{self.index}]", state.position[self.index], MAX_POSITION_M)
                or stamp_problem(state.stamp))

    def _on_state(self, raw: bytes) -> None:
        state = self.take(raw, cdr.read_joint_state, self._state_problem, "true_state")
        if state is None:
            return
        # a re-sent state (same stamp, same position) gets the same reading; a reset plant
        # re-sends its sample with new positions, which must be measured again
        key = (state.stamp, state.position[self.index])
        if key == self._last_stamp:
            reading = self._last_reading
        else:
            time = state.stamp.sec + state.stamp.nanosec * 1e-9
            if self.rate > 0.0 and self._last_published_time is not None and \
                    time - self._last_published_time < 1.0 / self.rate - 1e-12:
                return
            self._last_published_time = time
            reading = self.encoder.measure(state.position[self.index])
            self._last_stamp, self._last_reading = key, reading
        self.publisher.publish(self._writer.bytes((reading,), stamp=state.stamp))
        self.published += 1

    def _publish_diagnostics(self) -> None:
        """Readings published and states dropped; WARN once a state was dropped."""
        level = DiagnosticStatus.WARN if self.drops or self.scheduling_problem else DiagnosticStatus.OK
        message = self.scheduling_problem or f"{self.joint} encoder"
        self.diagnostics_publisher.publish(diagnostic_array(
            self, level, message, [("published", self.published), *self.scheduling_values()],
            "stage_sim"))


def motor_main(args=None) -> None:
    """Console script ``motor_encoder_node`` (localhost-only discovery unless the environment says otherwise)."""
    spin_node(lambda: EncoderNode("motor"), args)


def carriage_main(args=None) -> None:
    """Console script ``carriage_encoder_node`` (localhost-only discovery unless the environment says otherwise)."""
    spin_node(lambda: EncoderNode("carriage"), args)
