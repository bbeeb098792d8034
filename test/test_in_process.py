"""Same-process delivery of the loop topics (stage_control/nodes/in_process.py), in one process.

Two nodes of one rclpy context stand for a composed stage: a loop topic published in the
process reaches its subscriber in the publishing thread and is not taken from DDS; a topic
without a local publisher is an ordinary DDS subscription; what another thread publishes waits
for the executor's flush.
"""
from __future__ import annotations

import threading

import pytest

from ros_helpers import fresh_domain, ros_env


@pytest.fixture()
def context(monkeypatch):
    import rclpy
    from rclpy.context import Context
    for key, value in ros_env(fresh_domain()).items():
        monkeypatch.setenv(key, value)
    context = Context()
    rclpy.init(context=context)
    yield context
    context.try_shutdown()


def _node(name: str, context):
    from stage_control.nodes.base import StageNode
    return StageNode(name, context=context)


def test_a_topic_published_in_the_process_is_delivered_in_the_publishing_thread_only(context):
    from sensor_msgs.msg import JointState
    from stage_control import interface
    from stage_control.bags import cdr
    publisher_node, subscriber_node = _node("encoder_like", context), _node("controller_like", context)
    try:
        got = []
        subscription = subscriber_node.loop_subscription(
            JointState, "loop_test/reading", lambda raw: got.append((raw, threading.get_ident())),
            interface.stream_qos())
        assert subscription.subscription is not None     # no local publisher yet: through DDS
        publisher = publisher_node.loop_publisher(JointState, "loop_test/reading", interface.stream_qos())
        assert subscription.subscription is None         # now only from this process
        data = cdr.joint_state_writer(["carriage"], positions=1).bytes((1.0e-6,), stamp=(3, 4))
        publisher.publish(data)
        assert got == [(data, threading.get_ident())]
        assert cdr.read_joint_state(got[0][0]).position == (1.0e-6,)
        # another topic, no local publisher: a DDS subscription of its own
        other = subscriber_node.loop_subscription(JointState, "loop_test/other", got.append,
                                                  interface.stream_qos())
        assert other.subscription is not None
        # a subscription made after the publisher takes the topic in process from the start
        late = subscriber_node.loop_subscription(JointState, "loop_test/reading", got.append,
                                                 interface.stream_qos())
        assert late.subscription is None
        publisher.publish(data)
        assert got[-2:] == [(data, threading.get_ident()), data]
        # after its node is gone a subscription gets nothing more
        subscriber_node.destroy_node()
        publisher.publish(data)
        assert len(got) == 3
    finally:
        subscriber_node.destroy_node()
        publisher_node.destroy_node()


def test_what_another_thread_publishes_waits_for_the_executors_flush(context, monkeypatch):
    from std_msgs.msg import String
    from stage_control.nodes import in_process
    monkeypatch.setattr(in_process, "_executor_thread", None)
    node = _node("publisher_like", context)
    sent = []
    try:
        publisher = node.create_publisher(String, "loop_test/text", 10)
        monkeypatch.setattr(publisher.publisher, "publish", sent.append)
        in_process.bind_executor()                      # this thread spins the executor
        publisher.publish(String(data="from the executor"))
        assert [m.data for m in sent] == ["from the executor"]
        worker = threading.Thread(target=lambda: publisher.publish(String(data="from a thread")))
        worker.start()
        worker.join()
        assert len(sent) == 1                           # queued, not published from that thread
        assert in_process.flush() == 1
        assert [m.data for m in sent] == ["from the executor", "from a thread"]
        assert in_process.flush() == 0
    finally:
        node.destroy_node()
