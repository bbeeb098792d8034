"""The loop's byte-level readers and writers (stage_control/bags/cdr.py) against rclpy's serialiser."""
import struct

import pytest
from hypothesis import given, settings, strategies as st
from rclpy.serialization import deserialize_message, serialize_message

from geometry_msgs.msg import WrenchStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from stage_control.bags import cdr

names = st.lists(st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=9),
                 max_size=3)
values = st.lists(st.floats(allow_nan=False), max_size=3)
stamps = st.tuples(st.integers(0, 2**31 - 1), st.integers(0, 999_999_999))


def joint_state(stamp, frame_id, name, position, velocity, effort) -> JointState:
    message = JointState(name=name, position=position, velocity=velocity, effort=effort)
    message.header.stamp.sec, message.header.stamp.nanosec = stamp
    message.header.frame_id = frame_id
    return message


@settings(max_examples=150, deadline=None)
@given(stamps, st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=7), names,
       values, values, values)
def test_read_joint_state_equals_rclpy_decoding(stamp, frame_id, name, position, velocity, effort):
    raw = serialize_message(joint_state(stamp, frame_id, name, position, velocity, effort))
    decoded = cdr.read_joint_state(raw)
    reference = deserialize_message(raw, JointState)
    assert decoded.stamp == (reference.header.stamp.sec, reference.header.stamp.nanosec)
    assert decoded.frame_id == reference.header.frame_id
    assert decoded.name == tuple(reference.name)
    assert decoded.position == tuple(reference.position)
    assert decoded.velocity == tuple(reference.velocity)
    assert decoded.effort == tuple(reference.effort)


def same_fields(a, b) -> bool:
    """Message equality that takes NaN == NaN (rclpy's == compares floats with ==)."""
    return str(a) == str(b)


@settings(max_examples=100, deadline=None)
@given(stamps, names, st.integers(0, 3), st.integers(0, 3), st.integers(0, 3), st.data())
def test_joint_state_writer_is_rclpys_message(stamp, name, n_position, n_velocity, n_effort, data):
    writer = cdr.joint_state_writer(name, "base", n_position, n_velocity, n_effort)
    runs = [data.draw(st.lists(st.floats(), min_size=n, max_size=n))
            for n in (n_position, n_velocity, n_effort)]
    expected = joint_state(stamp, "base", name, *runs)
    raw = writer.bytes(*(run for run in runs if run), stamp=stamp)
    assert same_fields(deserialize_message(raw, JointState), expected)
    reference = serialize_message(expected)   # rclpy's buffer may run past the message
    assert len(raw) == cdr.message_length(reference, "sensor_msgs/msg/JointState")
    assert all(raw[a:b] == reference[a:b] for a, b in cdr.joint_state_layout(raw)["fixed"])


def test_one_writer_serves_every_sample():
    """The writer patches its buffer in place; earlier bytes stay what they were."""
    writer = cdr.joint_state_writer(["carriage"], positions=1)
    first = writer.bytes((1.0e-6,), stamp=(0, 1_000_000))
    second = writer.bytes((2.0e-6,), stamp=(0, 2_000_000))
    assert cdr.read_joint_state(first).position == (1.0e-6,)
    assert cdr.read_joint_state(second).stamp == (0, 2_000_000)


@pytest.mark.parametrize("frame_id", ["", "motor", "abc", "abcd"])
def test_wrench_stamped_round_trip(frame_id):
    message = WrenchStamped()
    message.header.stamp.sec, message.header.stamp.nanosec = 12, 345
    message.header.frame_id = frame_id
    message.wrench.force.x, message.wrench.force.y, message.wrench.torque.z = 1.5, -2.0, 3.25
    written = cdr.wrench_stamped_writer(frame_id).bytes((1.5, -2.0, 0.0, 0.0, 0.0, 3.25),
                                                        stamp=(12, 345))
    assert deserialize_message(written, WrenchStamped) == message
    decoded = cdr.read_wrench_stamped(serialize_message(message))
    assert decoded == ((12, 345), frame_id, (1.5, -2.0, 0.0), (0.0, 0.0, 3.25))


@pytest.mark.parametrize("labels", [[], ["a"], ["time,goal_id", "abc"]])
def test_float64_array_writer_is_rclpys_message(labels):
    dimensions = [(label, 3 + i, 7 * i) for i, label in enumerate(labels)]
    data = [float(i) * 0.5 for i in range(14)]
    expected = Float64MultiArray(data=data)
    expected.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride)
                           for label, size, stride in dimensions]
    expected.layout.data_offset = 2
    raw = cdr.float64_array_writer(dimensions, 14, data_offset=2).bytes(data)
    assert deserialize_message(raw, Float64MultiArray) == expected
    assert cdr.float64_array(raw) == tuple(data)


def test_clock_writer_is_rclpys_message():
    clock = Clock()
    clock.clock.sec, clock.clock.nanosec = 7, 8
    assert deserialize_message(cdr.clock_writer().bytes(stamp=(7, 8)), Clock) == clock


def test_big_endian_joint_state_is_read():
    """Plain CDR may come big-endian (encapsulation 0x0000) from another middleware."""
    raw = (b"\x00\x00\x00\x00" + struct.pack(">iI", 3, 4) + struct.pack(">I", 1) + b"\x00"
           + b"\x00" * 3 + struct.pack(">I", 1) + struct.pack(">I", 6) + b"motor\x00"
           + b"\x00" * 2 + struct.pack(">I", 1) + b"\x00" * 4 + struct.pack(">d", 2.5)
           + struct.pack(">I", 0) + struct.pack(">I", 0))
    assert cdr.read_joint_state(raw) == ((3, 4), "", ("motor",), (2.5,), (), ())


@pytest.mark.parametrize("reader,message,message_type", [
    (cdr.read_joint_state, joint_state((1, 2), "f", ["carriage"], [1.0], [2.0], []),
     "sensor_msgs/msg/JointState"),
    (cdr.read_wrench_stamped, WrenchStamped(), "geometry_msgs/msg/WrenchStamped")])
def test_every_truncation_is_a_value_error(reader, message, message_type):
    raw = serialize_message(message)
    for length in range(cdr.message_length(raw, message_type)):
        with pytest.raises(ValueError):
            reader(raw[:length])


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=80), st.sampled_from([b"\x00\x01\x00\x00", b"\x00\x00\x00\x00",
                                                 b"\x00\x07\x00\x00", b""]))
def test_arbitrary_bytes_give_fields_or_a_value_error(body, header):
    """Never another exception: a node counts a ValueError as a dropped message."""
    for reader in (cdr.read_joint_state, cdr.read_wrench_stamped):
        try:
            reader(header + body)
        except ValueError:
            pass


def test_a_huge_sequence_count_is_refused_without_allocating():
    raw = bytearray(serialize_message(joint_state((0, 0), "", ["a"], [1.0], [], [])))
    layout = cdr.joint_state_layout(bytes(raw))
    struct.pack_into("<I", raw, layout["position"][0], 2**31)
    with pytest.raises(ValueError, match="do not fit"):
        cdr.read_joint_state(bytes(raw))
