"""A stream subscription that hears nothing while its topic has a publisher is subscribed anew.

Under random freezes of the lockstep plant, one DDS subscription now and then
stopped hearing one publisher for good (the carriage encoder's ``true_state``,
the controller's carriage reading) while that publisher's other subscribers went
on receiving, and the loop stalled.  The middleware's fault itself cannot be
produced on purpose here, so these tests drive what the nodes do about it: a
stream subscription silent for ``REVIVE_AFTER_S`` while published is replaced by
a new reader, with a doubling wait, counted on ``/diagnostics``, and the new
reader hears the publisher; the lockstep plant's command subscription is
revived only while a move waits for its command, and the one with the
matched-event callbacks is kept.  ``stage_control/nodes/in_process.py`` has the
rule.
"""
from __future__ import annotations

import os
import signal
import time

import pytest

from ros_helpers import LatestStatuses, RosProbe, bin_path, fresh_domain, start, start_nodes, stop, stop_all
from stage_control import interface
from stage_control.nodes.in_process import REVIVE_AFTER_S, REVIVE_MAX_S

NS = "/stage"


@pytest.fixture()
def probe():
    probe = RosProbe(fresh_domain(), "revival_probe")
    yield probe
    probe.close()


def _state(seconds: int):
    from sensor_msgs.msg import JointState
    message = JointState(name=list(interface.JOINTS), position=[0.0, 1.0e-6])
    message.header.stamp.sec = seconds
    return message


def test_a_silent_stream_is_subscribed_anew_and_the_new_reader_hears(probe):
    """In real time, on the node's own watch timer."""
    from sensor_msgs.msg import JointState
    from stage_control.nodes.base import StageNode
    node = StageNode("revived_node", namespace="/revival_test", context=probe.context)
    probe.executor.add_node(node)
    heard: list[float] = []
    topic = "/revival_test/true_state"
    stream = node.loop_subscription(JointState, topic, lambda raw: heard.append(time.monotonic()),
                                    interface.stream_qos(), stream=True)
    publisher = probe.node.create_publisher(JointState, topic, interface.stream_qos())
    matched = lambda: stream.subscription.get_publisher_count() == 1  # noqa: E731
    readers = lambda: [s for s in node.subscriptions if s.topic_name == topic]  # noqa: E731
    try:
        assert probe.spin_until(matched, 10.0)
        publisher.publish(_state(1))
        assert probe.spin_until(lambda: len(heard) == 1, 10.0)
        first = stream.subscription

        # silent while published: a new reader after REVIVE_AFTER_S; the old one stays until
        # the new one has heard a message, then goes
        assert probe.spin_until(lambda: stream.revivals == 1, REVIVE_AFTER_S + 5.0)
        assert time.monotonic() - heard[0] >= REVIVE_AFTER_S
        assert stream.subscription is not first
        assert probe.spin_until(matched, 10.0)
        probe.spin_until(lambda: False, 1.0)
        assert first in node.subscriptions   # nothing heard by the new one yet
        publisher.publish(_state(2))
        assert probe.spin_until(lambda: len(heard) >= 2, 10.0)
        assert probe.spin_until(lambda: first not in node.subscriptions, 5.0)
        assert readers() == [stream.subscription]
        assert len(heard) in (2, 3)   # message 2 reached both readers: taken once or twice
        count = len(heard)
        publisher.publish(_state(3))
        assert probe.spin_until(lambda: len(heard) == count + 1, 10.0), "the new one hears nothing"
        probe.spin_until(lambda: False, 0.3)
        assert len(heard) == count + 1   # taken once: the old reader is gone

        # the message set the wait back to REVIVE_AFTER_S; a revival that hears nothing doubles it
        assert probe.spin_until(lambda: stream.revivals == 2, REVIVE_AFTER_S + 5.0)
        second = time.monotonic()
        assert second - heard[-1] < 2 * REVIVE_AFTER_S
        assert probe.spin_until(lambda: stream.revivals == 3, 2 * REVIVE_AFTER_S + 5.0)
        assert time.monotonic() - second >= 2 * REVIVE_AFTER_S - 0.6  # the watch runs every 0.5 s
        assert dict(node.drop_values())["revived_true_state"] == 3
        assert len(readers()) <= 2   # the newest reader and, until it hears, the one it replaced
    finally:
        probe.executor.remove_node(node)
        stream.close()
        node.destroy_node()


def test_the_wait_doubles_up_to_its_cap_and_needs_a_publisher(probe):
    """The rule of LoopSubscription.watch, on times given to it (one message, then none)."""
    from sensor_msgs.msg import JointState
    from stage_control.nodes.base import StageNode
    node = StageNode("watched_node", context=probe.context)
    topic = "/revival_test/silent"
    try:
        stream = node.loop_subscription(JointState, topic, lambda raw: None,
                                        interface.stream_qos(), stream=True)
        published, unpublished = (lambda: 1), (lambda: 0)
        # before its first message a stream is starting, not silent (a plant still compiling)
        assert not stream.watch(time.monotonic() + 100.0, published)
        stream.subscription.callback(b"")   # a first message, as DDS hands it over
        base = time.monotonic()
        assert not stream.watch(base + 0.99 * REVIVE_AFTER_S, published)
        assert not stream.watch(base + 5.0 * REVIVE_AFTER_S, unpublished)
        assert stream.revivals == 0
        waits, wait = [], REVIVE_AFTER_S
        for _ in range(8):
            assert not stream.watch(base + 0.99 * wait, published)
            assert stream.watch(base + 1.01 * wait, published)
            waits.append(wait)
            base += 1.01 * wait
            wait = min(2.0 * wait, REVIVE_MAX_S)
        assert waits == [REVIVE_AFTER_S * 2 ** i for i in range(5)] + [REVIVE_MAX_S] * 3
        assert stream.revivals == 8
        # none of the new readers heard a message: each replaced the last new one, so the
        # node holds the first reader and one new one, not nine
        assert len([s for s in node.subscriptions if s.topic_name == topic]) == 2
        stream.close()
    finally:
        node.destroy_node()


def test_a_late_watch_counts_the_silence_from_when_the_process_runs_again(probe, monkeypatch):
    """A node that was itself stopped (SIGSTOP) does not blame its links: its first watch after
    the thaw comes late, and the silence is counted from then on (StageNode._watch_links)."""
    from sensor_msgs.msg import JointState
    from stage_control.nodes.base import LINK_WATCH_LATE_S, LINK_WATCH_PERIOD_S, StageNode
    clock = [1000.0]
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])
    node = StageNode("thawed_node", namespace="/revival_test", context=probe.context)
    topic = "/revival_test/late"
    stream = node.loop_subscription(JointState, topic, lambda raw: None, interface.stream_qos(),
                                    stream=True)
    publisher = probe.node.create_publisher(JointState, topic, interface.stream_qos())

    def watch_for(seconds: float) -> None:
        for _ in range(int(seconds / LINK_WATCH_PERIOD_S)):
            clock[0] += LINK_WATCH_PERIOD_S
            node._watch_links()
    try:
        node._watch_links()
        stream.subscription.callback(b"")       # a first message
        clock[0] += 10.0 * LINK_WATCH_LATE_S     # stopped: the next watch comes late
        node._watch_links()
        watch_for(0.75 * REVIVE_AFTER_S)
        assert stream.revivals == 0
        watch_for(0.5 * REVIVE_AFTER_S)
        assert stream.revivals == 1              # silent for over REVIVE_AFTER_S since the thaw
        clock[0] += LINK_WATCH_PERIOD_S + 0.9 * LINK_WATCH_LATE_S   # late, but not by this much
        node._watch_links()
        watch_for(2.0 * REVIVE_AFTER_S)
        assert stream.revivals == 2
        # late twice in a row (a process starved for good): only the first check excuses
        for _ in range(2):
            clock[0] += 5.0 * REVIVE_AFTER_S
            node._watch_links()
        assert stream.revivals == 3
    finally:
        probe.node.destroy_publisher(publisher)
        stream.close()
        node.destroy_node()


def test_the_encoder_process_subscribes_anew_when_the_plant_falls_silent_and_measures_again():
    """Through a real encoder process: the state stream stops for 3 s while its publisher
    stays (what a dead link looks like from the encoder's side); the encoder reports the
    revival on /diagnostics and measures the next state."""
    from sensor_msgs.msg import JointState
    domain = fresh_domain()
    encoder = start([bin_path("carriage_encoder_node"), "--ros-args", "-r", f"__ns:={NS}",
                     "-p", "noise_std:=0.0"], domain)
    probe = RosProbe(domain, "revival_probe")
    try:
        diagnostics = LatestStatuses(probe)
        readings: list[int] = []
        probe.node.create_subscription(JointState, f"{NS}/{interface.CARRIAGE_ENCODER}",
                                       lambda m: readings.append(m.header.stamp.sec),
                                       interface.stream_qos())
        plant = probe.node.create_publisher(JointState, f"{NS}/{interface.TRUE_STATE}",
                                            interface.stream_qos())
        status = lambda: diagnostics.latest.get(f"{NS}/carriage_encoder", (0, "", {}))[2]  # noqa: E731
        assert probe.spin_until(lambda: plant.get_subscription_count() == 1 and status(), 30.0), \
            "encoder not up"
        for second in range(1, 6):   # a stream, as the plant's
            plant.publish(_state(second))
            probe.spin_until(lambda: False, 0.1)
        assert probe.spin_until(lambda: 5 in readings, 10.0)
        assert "revived_true_state" not in status()

        silent_from = time.monotonic()
        assert probe.spin_until(lambda: "revived_true_state" in status(), 3 * REVIVE_AFTER_S + 5.0), \
            status()
        assert time.monotonic() - silent_from >= REVIVE_AFTER_S
        assert int(status()["revived_true_state"]) >= 1
        # the replaced reader and the new one, until the new one has heard
        assert probe.spin_until(lambda: plant.get_subscription_count() == 2, 10.0)
        plant.publish(_state(6))
        assert probe.spin_until(lambda: 6 in readings, 10.0), "no reading after the revival"
        assert probe.spin_until(lambda: plant.get_subscription_count() == 1, 10.0)
        plant.publish(_state(7))
        assert probe.spin_until(lambda: 7 in readings, 10.0), "no reading from the new reader"
        assert encoder.poll() is None
    finally:
        probe.close()
        stop(encoder)


def test_a_due_command_subscription_keeps_its_event_callbacks_one_and_revives_only_when_due(probe):
    """The lockstep plant's command subscription (LoopSubscription with ``due`` and ``dds_only``):
    it goes through DDS although this process publishes the topic, its silence counts only while
    a command is due, and the subscription with the matched-event callbacks is never destroyed
    (ros2/rclpy#1644); its messages are dropped once a revived one has heard, also after later
    revivals."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.event_handler import SubscriptionEventCallbacks
    from stage_control.nodes.base import StageNode
    node = StageNode("commanded_node", namespace="/revival_test", context=probe.context)
    topic = "/revival_test/command"
    taken: list[bytes] = []
    due = [False]
    local = node.loop_publisher(WrenchStamped, topic, interface.stream_qos())
    stream = node.loop_subscription(
        WrenchStamped, topic, taken.append, interface.stream_qos(), stream=True, dds_only=True,
        due=lambda: due[0], event_callbacks=SubscriptionEventCallbacks(matched=lambda status: None))
    readers = lambda: [s for s in node.subscriptions if s.topic_name == topic]  # noqa: E731
    published = lambda: 1  # noqa: E731
    try:
        first = stream.subscription
        assert first is not None and readers() == [first]   # DDS although published here
        local.publish(b"local")
        assert taken == []                                  # never in process
        first.callback(b"1")
        base = time.monotonic()
        # not due (between moves): no revival, and the silence does not build up meanwhile
        assert not stream.watch(base + 10.0 * REVIVE_AFTER_S, published)
        due[0] = True
        assert not stream.watch(base + 10.1 * REVIVE_AFTER_S, published)
        assert stream.watch(base + 11.1 * REVIVE_AFTER_S, published)
        second = stream.subscription
        assert second is not first and second.event_handlers == []   # no handlers at all
        assert first.event_handlers
        first.callback(b"2")                  # the old one serves until the new one hears
        second.callback(b"3")
        first.callback(b"4")                  # ... and is not heard after that
        assert taken == [b"1", b"2", b"3"]
        assert not stream.watch(base + 11.5 * REVIVE_AFTER_S, published)
        assert first in readers()             # retired, but kept: it has the event callbacks
        assert stream.watch(base + 20.0 * REVIVE_AFTER_S, published)
        third = stream.subscription
        first.callback(b"5")                  # the kept one stays unheard
        second.callback(b"6")                 # the replaced one serves until the third hears
        third.callback(b"7")
        second.callback(b"8")
        assert taken == [b"1", b"2", b"3", b"6", b"7"]
        assert not stream.watch(base + 20.5 * REVIVE_AFTER_S, published)
        assert second not in readers() and readers() == [first, third]   # a plain one goes
        assert stream.revivals == 2 and dict(node.drop_values())["revived_command"] == 2
    finally:
        stream.close()
        local.close()
        node.destroy_node()


def test_the_lockstep_plant_subscribes_to_commands_anew_while_a_move_waits_and_the_move_succeeds():
    """Through the stage's processes: the controller freezes mid-move (what a dead command link
    looks like from the plant's side); the plant, waiting for the move's command, reports a
    revived command subscription on /diagnostics, and after the thaw the move succeeds."""
    from stage_control.nodes.client import StageClient
    domain = fresh_domain()
    processes = start_nodes(domain)
    probe = RosProbe(domain, "revival_client")
    controller = processes[interface.CONTROLLER_NODE]
    try:
        diagnostics = LatestStatuses(probe)
        client = StageClient(probe.node, executor=probe.executor)
        # a bound, as in most node tests: 30 s ran out once in a slow full run (load 4-5)
        assert client.wait_for_server(60.0), "the stage did not come up"
        status = lambda: diagnostics.latest.get(f"{NS}/{interface.PLANT_NODE}", (0, "", {}))[2]  # noqa: E731
        answer = client.request_move(1.0e-6, strategy="reset_pid", dwell=1.0)
        assert answer.accepted and answer.goal_id is not None, answer.reason
        os.kill(controller.pid, signal.SIGSTOP)
        frozen_at = time.monotonic()
        try:
            assert probe.spin_until(lambda: "revived_command" in status(), REVIVE_AFTER_S + 8.0), status()
            assert time.monotonic() - frozen_at >= REVIVE_AFTER_S
        finally:
            os.kill(controller.pid, signal.SIGCONT)
        result = client.wait_result(answer.goal_id, 60.0)
        assert result is not None and result["code"] == interface.SUCCEEDED, (
            result, {name: diagnostics.latest.get(f"{NS}/{name}")
                     for name in (interface.PLANT_NODE, interface.CONTROLLER_NODE)})
        # the first subscription (it has the matched-event callbacks) is kept beside the new one
        assert probe.node.count_subscribers(f"{NS}/{interface.COMMAND}") == 2
        assert all(process.poll() is None for process in processes.values())
    finally:
        for process in processes.values():
            if process.poll() is None:
                os.kill(process.pid, signal.SIGCONT)
        probe.close()
        stop_all(processes)
