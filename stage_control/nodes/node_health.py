"""Input checks and health reports shared by the stage's nodes (no physics, no control).

Every message a node receives crosses one of these checks before it reaches the
node's state; what fails is dropped and counted (``StageNode.count_drop``), and
the counts go out once a second on ``/diagnostics`` with :func:`diagnostic_array`.
"""
from __future__ import annotations

import math
import os

#: latest stamp a message may carry (s); beyond it a stamp is taken as corrupt (year ~2100)
MAX_STAMP_S = 4.1e9


def stamp_problem(stamp_msg) -> str:
    """Why a ``builtin_interfaces/Time`` is unusable, or an empty string."""
    if stamp_msg.sec < 0 or stamp_msg.sec > MAX_STAMP_S:
        return f"stamp sec={stamp_msg.sec}: allowed range is [0, {MAX_STAMP_S:g}] s"
    if not 0 <= stamp_msg.nanosec < 1_000_000_000:
        return f"stamp nanosec={stamp_msg.nanosec}: allowed range is [0, 999999999]"
    return ""


def finite_problem(name: str, value: float, limit: float = math.inf) -> str:
    """Why ``value`` is not a finite number with ``|value| <= limit``, or an empty string."""
    if not math.isfinite(value):
        return f"{name}={value!r}: must be finite"
    if abs(value) > limit:
        return f"{name}={value!r}: allowed range is [-{limit:g}, {limit:g}]"
    return ""


def diagnostic_array(node, level: int, message: str, values, hardware_id: str):
    """A ``DiagnosticArray`` with one status of ``node``: level, message, values and drop counts.

    The stamp is wall-clock (system) time for every node, also for one on sim time, so that
    monitors compare the statuses of all nodes on one time axis.
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.clock import Clock, ClockType
    status = DiagnosticStatus(name=node.get_fully_qualified_name(), hardware_id=hardware_id,
                              level=level, message=message)
    status.values = [KeyValue(key=key, value=str(value))
                     for key, value in [*values, *node.drop_values()]]
    array = DiagnosticArray(status=[status])
    array.header.stamp = Clock(clock_type=ClockType.SYSTEM_TIME).now().to_msg()
    return array


#: values of ``--discovery`` and the ROS_AUTOMATIC_DISCOVERY_RANGE each one sets
DISCOVERY_RANGES = {"localhost": "LOCALHOST", "subnet": "SUBNET", "off": "OFF"}


def set_discovery_range(choice: str | None = None) -> str:
    """Set ``ROS_AUTOMATIC_DISCOVERY_RANGE`` for this process (and its children); returns it.

    ``choice`` (a key of :data:`DISCOVERY_RANGES`) wins; without it a range the
    user set (or the deprecated ``ROS_LOCALHOST_ONLY``) is kept, else it is
    LOCALHOST.  Must run before ``rclpy.init``: the middleware reads it there.
    """
    if choice is not None:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = DISCOVERY_RANGES[choice]
    elif "ROS_AUTOMATIC_DISCOVERY_RANGE" not in os.environ and "ROS_LOCALHOST_ONLY" not in os.environ:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "")
