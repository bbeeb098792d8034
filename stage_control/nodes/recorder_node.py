"""Recorder node: writes the stage's topics into rosbag2 bags (wiring only).

Subscribes to every topic of :data:`stage_control.bags.recording.RECORDED_TOPICS`
with ``raw=True`` and hands the CDR bytes to a
:class:`stage_control.bags.recording.Recorder`, which splits and writes the bags.
Parameters, QoS, bag layout and crash safety: ``msg_docs/recorder.md``.
Messages that cannot be recorded (forged or malformed goal, result or
configuration messages, unreadable bytes) are dropped and counted; the counts,
and the samples found missing from the bags, go on ``/diagnostics`` once a second.
"""
from __future__ import annotations

import importlib
import time

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rosgraph_msgs.msg import Clock
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from stage_control import interface
from stage_control.bags.cdr import header_stamp_ns
from stage_control.bags.recording import (
    BEST_EFFORT, LATCHED, MODES, RECORDED_TOPICS, STORAGES, Recorder, RecorderConfig,
    folder_problem, qos_to_rosbags)
from stage_control.nodes.base import StageNode, spin_node
from stage_control.nodes.node_health import diagnostic_array

#: housekeeping period (wall s): segment rotation and expiry of superseded goals
TICK_S = 0.1
#: health report period on /diagnostics (wall s)
DIAGNOSTICS_S = 1.0
#: the recorder reports how far it has written every this many plant samples (recorder/progress)
PROGRESS_EVERY = 10
#: subscription history: deep enough that a burst at the per-sample rate is never overwritten
SUBSCRIPTION_DEPTH = 1000
#: the first progress report waits until every publisher of a recorded topic is matched, at
#: most this long (wall s) after the first plant state (then it names the unmatched topics)
READY_WAIT_S = 5.0
#: topics whose publishers send while the lockstep loop stands still (the plant re-sends its
#: state, the encoders measure it again): one message from each proves the publisher sends to us
SENT_WHILE_IDLE = (interface.TRUE_STATE, interface.CLOCK, interface.MOTOR_ENCODER,
                   interface.CARRIAGE_ENCODER)


def _message_class(msgtype: str):
    package, sub, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{sub}"), name)


def _subscription_qos(kind: str) -> QoSProfile:
    if kind == LATCHED:
        return QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    reliability = ReliabilityPolicy.BEST_EFFORT if kind == BEST_EFFORT else ReliabilityPolicy.RELIABLE
    return QoSProfile(depth=SUBSCRIPTION_DEPTH, history=HistoryPolicy.KEEP_LAST,
                      reliability=reliability)


def _contract_qos(kind: str) -> QoSProfile:
    """What the contract's publishers offer; recorded when none has been discovered yet."""
    if kind == LATCHED:
        return interface.latched_qos()
    return interface.stream_qos() if kind != BEST_EFFORT else QoSProfile(depth=10)


class RecorderNode(StageNode):
    """Records the stage into bags; see ``msg_docs/recorder.md``."""

    def __init__(self) -> None:
        super().__init__(interface.RECORDER_NODE)
        defaults = RecorderConfig()
        self.declare_parameter("mode", defaults.mode, ParameterDescriptor(
            description=f"one bag per goal or one continuous bag: {', '.join(MODES)}",
            read_only=True))
        self.declare_parameter("storage", defaults.storage, ParameterDescriptor(
            description=f"rosbag2 storage plugin: {', '.join(STORAGES)}", read_only=True))
        self.declare_parameter("output_dir", defaults.output_dir, ParameterDescriptor(
            description="folder for the bags, relative to the working directory", read_only=True))
        self.declare_parameter("segment_s", defaults.segment_s, ParameterDescriptor(
            description="wall time (s) after which the open segment is closed and made durable",
            floating_point_range=[FloatingPointRange(from_value=0.05, to_value=3600.0, step=0.0)],
            read_only=True))
        config = RecorderConfig(**{name: self.get_parameter(name).value
                                   for name in ("mode", "storage", "output_dir", "segment_s")})
        problems = config.problems()
        # an unusable folder stops the recorder at start (one line, exit 2), before any move
        folder = folder_problem(config.output_dir) if not problems else ""
        if folder:
            problems.append(f"output_dir={config.output_dir!r}: {folder}")
        if problems:
            raise ValueError("; ".join(problems))
        self._subscriptions_by_topic = {}
        self._recorded_subscriptions = []
        self._fallback_qos = {}
        names = {}
        for name, msgtype, kind, _ in RECORDED_TOPICS:
            subscription = self.create_subscription(
                _message_class(msgtype), name,
                self.guard(lambda raw, n=name: self._on_raw(n, raw), name),
                _subscription_qos(kind), raw=True)
            names[subscription.topic_name] = name
            self._subscriptions_by_topic[name] = subscription.topic_name
            self._recorded_subscriptions.append(subscription)
            self._fallback_qos[subscription.topic_name] = [qos_to_rosbags(_contract_qos(kind))]
        self._next_tick = time.monotonic() + TICK_S
        self._next_diagnostics = time.monotonic() + DIAGNOSTICS_S
        self._states_recorded = 0
        self._received = 0
        self._ready = False              # every publisher of a recorded topic is matched
        self._last_state_ns: int | None = None
        self._heard: set[str] = set()    # recorded topics (contract names) a message came on
        self._first_state_wall: float | None = None
        self._progress = self.create_publisher(Clock, interface.RECORDER_PROGRESS, 10)
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, interface.DIAGNOSTICS, 10)
        self.recorder = Recorder(config, names, self._now_ns, self._offered_qos,
                                 log=self.get_logger().info, count_drop=self.count_drop)
        self.get_logger().info(
            f"recording {len(names)} topics into {config.output_dir}/ "
            f"({config.mode}, {config.storage}, segments of {config.segment_s:g} s)")

    def housekeeping(self) -> None:
        """Rotate segments every :data:`TICK_S` and report health every :data:`DIAGNOSTICS_S`
        of wall time (called between events)."""
        now = time.monotonic()
        if now >= self._next_tick:
            self._next_tick = now + TICK_S
            self.guard(self.recorder.tick, "housekeeping")(now)
        if now >= self._next_diagnostics:
            self._next_diagnostics = now + DIAGNOSTICS_S
            self.guard(self._publish_diagnostics, "diagnostics")()

    def _publish_diagnostics(self) -> None:
        """Received, bags written, samples lost; ERROR once samples are lost, WARN on drops."""
        recorder = self.recorder
        states = (f"{recorder.lost_states} controller states missing from their goals' bags"
                  if recorder.lost_states else "")
        if recorder.write_error:
            level = DiagnosticStatus.ERROR
            message = "; ".join(filter(None, (
                f"cannot write bags: {recorder.write_error}",
                f"{recorder.lost_samples} samples missing from the bags", states)))
        elif recorder.lost_samples or recorder.lost_states:
            level = DiagnosticStatus.ERROR
            samples = ""
            if recorder.lost_samples:
                samples = f"{recorder.lost_samples} samples missing from the bags"
                if recorder.last_gap is not None:
                    samples += f" (last gap: samples {recorder.last_gap[0]}-{recorder.last_gap[1]})"
            message = "; ".join(filter(None, (samples, states)))
        else:
            level = DiagnosticStatus.WARN if self.drops else DiagnosticStatus.OK
            message = "recording"
        values = [("received", self._received), ("bags_written", len(recorder.bags_written)),
                  ("lost_samples", recorder.lost_samples), ("lost_states", recorder.lost_states),
                  # what the controller's require_recording reads (stage_control.nodes.stage_graph)
                  ("write_error", recorder.write_error),
                  ("unrecorded_bags", recorder.unrecorded_count)]
        if recorder.unrecorded:
            last = recorder.unrecorded[-1]
            message += (f"; not recorded: {last['bag']} (goals "
                        f"{', '.join(str(g['goal_id']) for g in last['goals']) or 'none'}, "
                        f"{last['lost_true_state']} samples)")
        if recorder.last_gap is not None:
            values += [("last_gap_first_sample", recorder.last_gap[0]),
                       ("last_gap_last_sample", recorder.last_gap[1])]
        self.diagnostics_publisher.publish(
            diagnostic_array(self, level, message, values, "stage_control"))

    def activity(self) -> int:
        """Messages received so far (the spin loop drains until it stands still)."""
        return self._received

    def _on_raw(self, name: str, raw: bytes) -> None:
        self._received += 1
        self._heard.add(name)
        self.recorder.on_message(self._subscriptions_by_topic[name], raw)
        if name == interface.TRUE_STATE:
            self._states_recorded += 1
            stamp_ns = header_stamp_ns(raw)
            if not self._ready:
                self._ready = self._became_ready()
                if self._ready:   # the plant takes no command before it hears from us
                    self._progress.publish(Clock(clock=_time_from_ns(stamp_ns)))
            elif self._states_recorded % PROGRESS_EVERY == 0 or stamp_ns == self._last_state_ns:
                # every few samples, and at once on a re-sent state (the plant waits)
                self._progress.publish(Clock(clock=_time_from_ns(stamp_ns)))
            self._last_state_ns = stamp_ns

    def _became_ready(self) -> bool:
        """Every publisher the graph shows on a recorded topic is matched with our subscription
        (so the first samples of a move are not lost to discovery), or READY_WAIT_S have passed."""
        unmatched = [s.topic_name for s in self._recorded_subscriptions
                     if s.get_publisher_count() < self.count_publishers(s.topic_name)]
        unmatched += [self._subscriptions_by_topic[name] for name in SENT_WHILE_IDLE
                      if name not in self._heard
                      and self.count_publishers(self._subscriptions_by_topic[name]) > 0]
        if not unmatched:
            return True
        now = time.monotonic()
        self._first_state_wall = self._first_state_wall or now
        if now - self._first_state_wall < READY_WAIT_S:
            return False
        self.get_logger().warn(f"recording although not matched yet with every publisher of "
                               f"{', '.join(unmatched)} after {READY_WAIT_S:g} s")
        return True

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _offered_qos(self, topic: str) -> list:
        infos = self.get_publishers_info_by_topic(topic)
        return [qos_to_rosbags(info.qos_profile) for info in infos] or self._fallback_qos[topic]

    def destroy_node(self) -> None:
        """Finish every open bag, then destroy the node."""
        self.recorder.close()
        super().destroy_node()


def _time_from_ns(nanoseconds: int) -> Time:
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def main(args=None) -> None:
    """Console script ``recorder_node`` (localhost-only discovery unless the environment says otherwise)."""
    spin_node(RecorderNode, args)


if __name__ == "__main__":
    main()
