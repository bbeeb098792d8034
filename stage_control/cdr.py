"""Just enough of the CDR encoding (ROS 2 wire format) to read the contract's messages fast.

rclpy's ``deserialize_message`` is the reference decoder of the package; the
functions here read fields at known offsets so that the recorder can take a
time stamp or a goal id without building a message, and so that the analysis
can decode tens of thousands of identically shaped messages at once with numpy
(:mod:`stage_control.analysis` checks them against rclpy).

Offsets count the 4-byte encapsulation header; alignment is relative to the end
of it, as in Fast-CDR.
"""
from __future__ import annotations

import struct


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
    """Exact CDR length of a JointState or Float64MultiArray (rclpy's buffers may be longer)."""
    if msgtype == "sensor_msgs/msg/JointState":
        return joint_state_layout(raw)["end"]
    if msgtype == "std_msgs/msg/Float64MultiArray":
        return float64_array_layout(raw)[3]
    raise ValueError(f"no CDR layout for {msgtype}")
