"""Input checks and health reports shared by the stage's nodes (no physics, no control).

Every message a node receives crosses one of these checks before it reaches the
node's state; what fails is dropped and counted (``StageNode.count_drop``), and
the counts go out once a second on ``/diagnostics`` with :func:`diagnostic_array`.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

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
#: Fast DDS profile that keeps every socket on 127.0.0.1 (msg_docs/security.md)
LOCALHOST_PROFILE = Path(__file__).with_name("fastdds_localhost.xml")
#: environment variables through which Fast DDS reads a profile file
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def set_discovery_range(choice: str | None = None) -> str:
    """Set the discovery range for this process (and its children); returns the
    ``ROS_AUTOMATIC_DISCOVERY_RANGE`` it leaves.

    ``choice`` (a key of :data:`DISCOVERY_RANGES`) wins; without it a range the
    user set (or the deprecated ``ROS_LOCALHOST_ONLY``) is kept, else it is
    localhost.  Localhost with Fast DDS and no profile of the user's is
    :data:`LOCALHOST_PROFILE` with the range left to the middleware
    (``SYSTEM_DEFAULT``): rmw_fastrtps' own ``LOCALHOST`` adds a UDP transport
    with sockets on every interface.  Must run before ``rclpy.init``: the
    middleware reads both there.
    """
    if choice is None and ("ROS_AUTOMATIC_DISCOVERY_RANGE" in os.environ
                           or "ROS_LOCALHOST_ONLY" in os.environ):
        return os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "")
    wanted = DISCOVERY_RANGES[choice or "localhost"]
    fast_dds = os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") == "rmw_fastrtps_cpp"
    own_profile = any(os.environ.get(name) for name in PROFILE_VARIABLES)
    if wanted == "LOCALHOST" and fast_dds and (
            not own_profile or os.environ.get(PROFILE_VARIABLES[0]) == str(LOCALHOST_PROFILE)):
        os.environ[PROFILE_VARIABLES[0]] = str(LOCALHOST_PROFILE)
        wanted = "SYSTEM_DEFAULT"
    elif os.environ.get(PROFILE_VARIABLES[0]) == str(LOCALHOST_PROFILE):
        del os.environ[PROFILE_VARIABLES[0]]   # a wider range than the profile allows
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = wanted
    return wanted
