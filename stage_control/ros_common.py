"""Small rclpy helpers shared by the nodes: the Jazzy main pattern, parameter declaration, stamps.

Kept apart from the numerics: nothing here knows about friction or control.
"""
from __future__ import annotations

import json
import math
import signal
import sys
import time

import rclpy
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String

from stage_control import __version__, interface

SPIN_SLICE_S = 0.1
DRAIN_QUIET_S = 0.3
DRAIN_MAX_S = 10.0


def spin_node(node_factory, args=None) -> None:
    """Jazzy main pattern: init, spin, clean shutdown on Ctrl-C (SIGINT) or SIGTERM.

    The events executor does not notice rclpy's own signal handling, so the
    node installs Python handlers that end the spin loop between events.  A
    node with a ``housekeeping()`` method gets it called after every slice
    (at least every ``SPIN_SLICE_S`` of wall time), independent of sim time.
    A node with an ``activity()`` counter is drained on a stop request: it spins
    on until the counter has stood still for ``DRAIN_QUIET_S`` (at most
    ``DRAIN_MAX_S``), so messages already received are not lost.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop_requested = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop_requested.append(True))
    node = None
    try:
        try:
            node = node_factory()
        except ValueError as error:  # a bad parameter: say which, exit 2, no traceback
            print(f"error: {error}", file=sys.stderr)
            raise SystemExit(2) from None
        executor = _executor()
        executor.add_node(node)
        housekeeping = getattr(node, "housekeeping", None)
        while not stop_requested and rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_SLICE_S)
            if housekeeping is not None:
                housekeeping()
        activity = getattr(node, "activity", None)
        if activity is not None and rclpy.ok():
            _drain(executor, activity)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


def spin_until(executor, predicate, timeout: float) -> bool:
    """Process callbacks until ``predicate()`` holds or ``timeout`` wall seconds pass."""
    deadline = time.monotonic() + timeout
    while not predicate():
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        executor.spin_once(timeout_sec=min(0.05, remaining))
    return True


def _drain(executor, activity) -> None:
    """Spin until ``activity()`` stops changing (bounded)."""
    deadline = time.monotonic() + DRAIN_MAX_S
    last, quiet_since = activity(), time.monotonic()
    while time.monotonic() < deadline and time.monotonic() - quiet_since < DRAIN_QUIET_S:
        executor.spin_once(timeout_sec=DRAIN_QUIET_S / 4)
        if activity() != last:
            last, quiet_since = activity(), time.monotonic()


def _executor():
    """The events executor (3-4x less overhead per callback than the single-threaded one)."""
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    except ImportError:  # pragma: no cover - rclpy without the experimental executor
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor()


def declare(node, name: str, default, description: str, *, low: float | None = None,
            high: float | None = None, read_only: bool = False):
    """Declare a parameter with a descriptor (range for numbers) and return its value."""
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if isinstance(default, bool):
        pass
    elif isinstance(default, int) and (low is not None or high is not None):
        descriptor.integer_range = [IntegerRange(
            from_value=int(low if low is not None else -2**31),
            to_value=int(high if high is not None else 2**31 - 1), step=1)]
    elif isinstance(default, float) and (low is not None or high is not None):
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(low if low is not None else -math.inf),
            to_value=float(high if high is not None else math.inf), step=0.0)]
    return node.declare_parameter(name, default, descriptor).value


def stamp(seconds: float) -> Time:
    """builtin_interfaces/Time for a stage time in s (rounded to whole ns)."""
    sec, nanosec = interface.seconds_to_stamp_fields(seconds)
    return Time(sec=sec, nanosec=nanosec)


def sample_index(stamp_msg: Time, sample_time: float) -> int:
    """Sample number ``k`` of a message stamped ``k * Ts``."""
    return round((stamp_msg.sec + stamp_msg.nanosec * 1e-9) / sample_time)


def publish_run_config(node, extra: dict | None = None):
    """Latch this node's parameters (and ``extra``) on RUN_CONFIG; returns the publisher."""
    publisher = node.create_publisher(String, interface.RUN_CONFIG, interface.latched_qos())
    parameters = {name: p.value for name, p in sorted(node.get_parameters_by_prefix("").items())}
    payload = {"node": node.get_fully_qualified_name(), "package_version": __version__,
               "parameters": parameters}
    payload.update(extra or {})
    publisher.publish(String(data=interface.encode_json(payload)))
    return publisher


def json_message(payload: dict) -> String:
    """A std_msgs/String carrying compact JSON."""
    return String(data=interface.encode_json(payload))


def parse_json(message: String) -> dict:
    """The JSON object of a std_msgs/String."""
    return json.loads(message.data)
