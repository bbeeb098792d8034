"""Just enough of the CDR encoding (ROS 2 wire format) to read the contract's messages fast.

rclpy's ``deserialize_message`` is the reference decoder of the package; the
functions here read fields at known offsets so that the recorder can take a
time stamp or a goal id without building a message, and so that the analysis
can decode tens of thousands of identically shaped messages at once with numpy
(:mod:`stage_control.bags.analysis` checks them against rclpy).

Offsets count the 4-byte encapsulation header; alignment is relative to the end
of it, as in Fast-CDR.
"""
from __future__ import annotations

import struct
from typing import NamedTuple


def align(pos: int, size: int) -> int:
    """``pos`` rounded up to a multiple of ``size`` after the encapsulation header."""
    return 4 + (pos - 4 + size - 1) // size * size


def _order(raw) -> str:
    return "<" if raw[1] == 1 else ">"


def header_stamp_ns(raw) -> int:
    """Stamp in ns of a message that starts with a ``builtin_interfaces/Time``.

    That is every message with a ``std_msgs/Header`` and ``rosgraph_msgs/Clock``.
    """
    sec, nanosec = struct.unpack_from(_order(raw) + "iI", raw, 4)
    return sec * 1_000_000_000 + nanosec


def _string_end(raw, pos: int) -> int:
    pos = align(pos, 4)
    (length,) = struct.unpack_from(_order(raw) + "I", raw, pos)
    return pos + 4 + length


def string_data(raw) -> str:
    """The text of a ``std_msgs/String`` (length-prefixed, NUL-terminated UTF-8)."""
    (length,) = struct.unpack_from(_order(raw) + "I", raw, 4)
    return bytes(raw[8:8 + max(0, length - 1)]).decode("utf-8")


def _double_sequence(raw, pos: int) -> tuple[int, int, int, int]:
    """``(count field offset, data offset, count, end)`` of a ``float64[]`` at ``pos``."""
    count_at = align(pos, 4)
    (count,) = struct.unpack_from(_order(raw) + "I", raw, count_at)
    data_at = align(count_at + 4, 8) if count else count_at + 4
    return count_at, data_at, count, data_at + 8 * count


def float64_array_layout(raw) -> tuple[int, int, int, int]:
    """``(count field offset, data offset, count, end)`` of a ``std_msgs/Float64MultiArray``."""
    order = _order(raw)
    (dims,) = struct.unpack_from(order + "I", raw, 4)
    pos = 8
    for _ in range(dims):                               # label, size, stride
        pos = align(_string_end(raw, pos), 4) + 8
    pos = align(pos, 4) + 4                             # data_offset
    return _double_sequence(raw, pos)


def float64_array(raw) -> tuple[float, ...]:
    """``data`` of a ``std_msgs/Float64MultiArray``."""
    _, data_at, count, _ = float64_array_layout(raw)
    return struct.unpack_from(f"{_order(raw)}{count}d", raw, data_at)


def float64_values(raw):
    """``data`` of a ``std_msgs/Float64MultiArray`` as a read-only numpy array (no copy)."""
    import numpy as np
    _, data_at, count, _ = float64_array_layout(raw)
    return np.frombuffer(raw, dtype=f"{_order(raw)}f8", count=count, offset=data_at)


def joint_state_layout(raw) -> dict:
    """Where the parts of a ``sensor_msgs/JointState`` are.

    Returns ``{"fixed": [(start, stop), ...], "end", "position"/"velocity"/"effort":
    (count offset, data offset, count)}``; ``fixed`` are the byte spans after the
    stamp that hold the frame id, the joint names and the sequence lengths
    (everything but the values and the alignment padding, whose bytes are arbitrary).
    """
    order = _order(raw)
    fixed = []
    pos = 12                                            # after the stamp
    end = _string_end(raw, pos)                         # frame_id
    fixed.append((align(pos, 4), end))
    pos = align(end, 4)
    (names,) = struct.unpack_from(order + "I", raw, pos)
    fixed.append((pos, pos + 4))
    pos += 4
    for _ in range(names):
        end = _string_end(raw, pos)
        fixed.append((align(pos, 4), end))
        pos = end
    layout = {"fixed": fixed}
    for name in ("position", "velocity", "effort"):
        count_at, data_at, count, pos = _double_sequence(raw, pos)
        layout[name] = (count_at, data_at, count)
        fixed.append((count_at, count_at + 4))
    layout["end"] = pos
    return layout


def message_length(raw, msgtype: str) -> int:
    """Exact CDR length of a JointState, Float64MultiArray or WrenchStamped (rclpy's buffers may
    be longer)."""
    if msgtype == "sensor_msgs/msg/JointState":
        return joint_state_layout(raw)["end"]
    if msgtype == "std_msgs/msg/Float64MultiArray":
        return float64_array_layout(raw)[3]
    if msgtype == "geometry_msgs/msg/WrenchStamped":
        return align(_string_end(raw, 12), 8) + 48
    raise ValueError(f"no CDR layout for {msgtype}")


# -- the per-sample messages of the loop, read and written without building rclpy messages --
# The lockstep and realtime loops move five messages per sample between their nodes.
# rclpy builds a Python message (and its Header and Time) for every one it takes and
# converts every one it publishes; for these fixed-shape messages the nodes subscribe
# with ``raw=True`` and publish bytes instead.  Anything that is not plain CDR (for
# example XCDR2 from some other publisher) is decoded by rclpy, the reference decoder.

class Stamp(NamedTuple):
    """The two fields of a ``builtin_interfaces/Time`` (s, ns)."""
    sec: int
    nanosec: int


class JointStateData(NamedTuple):
    """The fields of a ``sensor_msgs/JointState`` (names as in the message)."""
    stamp: Stamp
    frame_id: str
    name: tuple[str, ...]
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]


class WrenchStampedData(NamedTuple):
    """The fields of a ``geometry_msgs/WrenchStamped``: force and torque as (x, y, z)."""
    stamp: Stamp
    frame_id: str
    force: tuple[float, float, float]
    torque: tuple[float, float, float]


def _is_plain_cdr(raw) -> bool:
    return len(raw) >= 4 and raw[0] == 0 and raw[1] in (0, 1)


def read_joint_state(raw) -> JointStateData:
    """The fields of a serialised ``sensor_msgs/JointState``; ValueError if the bytes are not one."""
    if not _is_plain_cdr(raw):
        from sensor_msgs.msg import JointState
        message = _deserialized(raw, JointState)
        return JointStateData(Stamp(message.header.stamp.sec, message.header.stamp.nanosec),
                              message.header.frame_id, tuple(message.name),
                              tuple(message.position), tuple(message.velocity),
                              tuple(message.effort))
    try:
        return _read_plain_joint_state(raw)
    except (struct.error, IndexError) as error:
        raise ValueError(f"not a JointState: {error}") from None


_UINT32 = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}
_STAMP = {"<": struct.Struct("<iI"), ">": struct.Struct(">iI")}


def _text_at(raw, pos: int, uint32) -> tuple[str, int]:
    """The string at ``pos`` (4-aligned) and the offset after it."""
    pos = (pos + 3) & ~3                                 # 4-aligned (the header is 4 bytes)
    (length,) = uint32.unpack_from(raw, pos)
    end = pos + 4 + length
    if length == 0 or end > len(raw):
        raise ValueError(f"string of {length} bytes at byte {pos} does not fit the message")
    return bytes(raw[pos + 4:end - 1]).decode("utf-8"), end


def _doubles_at(raw, pos: int, uint32, order: str) -> tuple[tuple[float, ...], int]:
    """The ``float64[]`` at ``pos`` and the offset after it."""
    pos = (pos + 3) & ~3
    (count,) = uint32.unpack_from(raw, pos)
    pos += 4
    if not count:
        return (), pos
    pos = 4 + ((pos - 4 + 7) & ~7)                       # 8-aligned after the header
    if pos + 8 * count > len(raw):
        raise ValueError(f"{count} values at byte {pos} do not fit the message")
    return struct.unpack_from(f"{order}{count}d", raw, pos), pos + 8 * count


def _read_plain_joint_state(raw) -> JointStateData:
    """:func:`read_joint_state` of plain CDR, in one pass (the hot path of the loop)."""
    order = "<" if raw[1] == 1 else ">"
    uint32 = _UINT32[order]
    stamp_fields = _STAMP[order].unpack_from(raw, 4)
    frame_id, pos = _text_at(raw, 12, uint32)
    pos = (pos + 3) & ~3
    (count,) = uint32.unpack_from(raw, pos)
    if 4 * count > len(raw) - pos:
        raise ValueError(f"{count} names at byte {pos} do not fit the message")
    pos += 4
    names = []
    for _ in range(count):
        name, pos = _text_at(raw, pos, uint32)
        names.append(name)
    position, pos = _doubles_at(raw, pos, uint32, order)
    velocity, pos = _doubles_at(raw, pos, uint32, order)
    effort, _ = _doubles_at(raw, pos, uint32, order)
    return JointStateData(Stamp(*stamp_fields), frame_id, tuple(names), position, velocity, effort)


def read_wrench_stamped(raw) -> WrenchStampedData:
    """The fields of a serialised ``geometry_msgs/WrenchStamped``; ValueError if the bytes are not one."""
    if not _is_plain_cdr(raw):
        from geometry_msgs.msg import WrenchStamped
        message = _deserialized(raw, WrenchStamped)
        force, torque = message.wrench.force, message.wrench.torque
        return WrenchStampedData(Stamp(message.header.stamp.sec, message.header.stamp.nanosec),
                                 message.header.frame_id, (force.x, force.y, force.z),
                                 (torque.x, torque.y, torque.z))
    try:
        order = _order(raw)
        frame_id, end = _text_at(raw, 12, _UINT32[order])
        values = struct.unpack_from(order + "6d", raw, align(end, 8))
        return WrenchStampedData(Stamp(*_STAMP[order].unpack_from(raw, 4)), frame_id, values[:3],
                                 values[3:])
    except struct.error as error:
        raise ValueError(f"not a WrenchStamped: {error}") from None


def _deserialized(raw, message_type):
    """rclpy's decoding of ``raw``; ValueError when it cannot decode it."""
    from rclpy.serialization import deserialize_message
    try:
        return deserialize_message(bytes(raw), message_type)
    except Exception as error:  # rclpy raises RCLError (not exported) for undecodable bytes
        raise ValueError(f"not a {message_type.__name__}: {error}") from None


class _Encoder:
    """Little-endian plain CDR, field by field (padding zeroed); remembers where each float64 run is."""

    def __init__(self) -> None:
        self.buffer = bytearray(b"\x00\x01\x00\x00")      # CDR_LE, no options
        self.runs: list[int] = []

    def _align(self, size: int) -> None:
        self.buffer += bytes(-(len(self.buffer) - 4) % size)

    def stamp(self) -> "_Encoder":
        self.buffer += bytes(8)                             # sec, nanosec: patched per message
        return self

    def uint32(self, value: int) -> "_Encoder":
        self._align(4)
        self.buffer += struct.pack("<I", value)
        return self

    def string(self, text: str) -> "_Encoder":
        data = text.encode("utf-8") + b"\x00"
        self.uint32(len(data))
        self.buffer += data
        return self

    def doubles(self, count: int, sequence: bool = True) -> "_Encoder":
        """``count`` float64 (a ``float64[]`` when ``sequence``, else fixed fields)."""
        if sequence:
            self.uint32(count)
        if count:
            self._align(8)
            self.runs.append(len(self.buffer))
            self.buffer += bytes(8 * count)
        return self


class MessageWriter:
    """Serialises one fixed-shape message again and again with new stamp and values.

    The layout (strings, sequence lengths, zeroed padding) is written once;
    :meth:`bytes` patches the float64 runs, and the stamp of a message that
    starts with one, in place.  Each run keeps its length.
    """

    def __init__(self, encoder: _Encoder) -> None:
        self._buffer = encoder.buffer
        self._runs = tuple(encoder.runs)

    def bytes(self, *runs, stamp: tuple[int, int] | None = None) -> bytes:
        """The message with one sequence of floats per run and, if given, ``stamp`` (sec, nanosec)."""
        buffer = self._buffer
        if stamp is not None:
            struct.pack_into("<iI", buffer, 4, *stamp)
        for offset, values in zip(self._runs, runs):
            struct.pack_into(f"<{len(values)}d", buffer, offset, *values)
        return bytes(buffer)


def joint_state_writer(names, frame_id: str = "", positions: int = 0, velocities: int = 0,
                       efforts: int = 0) -> MessageWriter:
    """Writer of JointStates with these names and value counts; runs: position, velocity, effort
    (only those with a count)."""
    encoder = _Encoder().stamp().string(frame_id).uint32(len(names))
    for name in names:
        encoder.string(name)
    return MessageWriter(encoder.doubles(positions).doubles(velocities).doubles(efforts))


def wrench_stamped_writer(frame_id: str) -> MessageWriter:
    """Writer of WrenchStamped messages in ``frame_id``; one run: (fx, fy, fz, tx, ty, tz)."""
    return MessageWriter(_Encoder().stamp().string(frame_id).doubles(6, sequence=False))


def float64_array_writer(dimensions, count: int, data_offset: int = 0) -> MessageWriter:
    """Writer of Float64MultiArrays with layout ``dimensions`` ((label, size, stride), ...) and
    ``count`` values; one run: the data."""
    encoder = _Encoder().uint32(len(dimensions))
    for label, size, stride in dimensions:
        encoder.string(label).uint32(size).uint32(stride)
    return MessageWriter(encoder.uint32(data_offset).doubles(count))


def clock_writer() -> MessageWriter:
    """Writer of ``rosgraph_msgs/Clock`` (the stamp only)."""
    return MessageWriter(_Encoder().stamp())
