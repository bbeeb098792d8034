"""Small rclpy helpers shared by the nodes: the Jazzy main pattern, parameter declaration, stamps.

Kept apart from the numerics: nothing here knows about friction or control.
"""
from __future__ import annotations

import ctypes
import gc
import json
import math
import os
import signal
import sys
import threading
import time
import traceback

import rclpy
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_service import ParameterService
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from std_msgs.msg import String

from stage_control import __version__, interface
from stage_control.nodes import in_process
from stage_control.nodes.in_process import (
    REVIVE_AFTER_S, LoopPublisher, LoopSubscription, ThreadSafePublisher)
from stage_control.nodes.node_health import set_discovery_range
from stage_control.nodes.realtime_scheduling import (
    MAX_CPU_LATENCY_US, MAX_PRIORITY, hold_cpu_wakeup_latency, policy_description, use_fifo)

SPIN_SLICE_S = 0.1
#: environment variable: "1" makes a node process stop (as on Ctrl-C) when the process that
#: started it ends, however it ends; the launch file sets it, since ``ros2 launch`` dies of a
#: SIGTERM without stopping what it started
STOP_WITH_PARENT_ENV = "STAGE_CONTROL_STOP_WITH_PARENT"
_PR_SET_PDEATHSIG = 1   # prctl option (linux/prctl.h)
#: a dropped message or refused request is logged at most once per this many wall seconds per kind
DROP_LOG_PERIOD_S = 5.0
#: longest parameter name the parameter services accept
MAX_PARAMETER_NAME = 255
#: period (wall s) of the check of the stream subscriptions (in_process.REVIVE_AFTER_S)
LINK_WATCH_PERIOD_S = 0.5
#: a check that comes this much (wall s) later than its period found this process stopped or
#: starved, not its links silent: the silences are counted from then on (not again at the next
#: check, if that is late too: a process starved for good still revives its links)
LINK_WATCH_LATE_S = 1.0
DRAIN_QUIET_S = 0.3
DRAIN_MAX_S = 10.0


def spin_node(node_factory, args=None) -> None:
    """Jazzy main pattern for one node: :func:`spin_nodes` with a single factory."""
    spin_nodes([node_factory], args)


def spin_nodes(node_factories, args=None, on_failure=None) -> None:
    """Init, spin every node on one executor, clean shutdown on Ctrl-C (SIGINT) or SIGTERM.

    Used for one node per process (:func:`spin_node`) and for the composed stage
    (:mod:`stage_control.nodes.container`), so both share what follows.

    * The events executor does not notice rclpy's own signal handling, so a Python
      handler has a thread complete a stop future that ends the spin.
    * A node with a ``housekeeping()`` method gets it called after every slice
      (at least every ``SPIN_SLICE_S`` of wall time), independent of sim time.
    * On a stop request the nodes with an ``activity()`` counter are drained: the
      other nodes' timers stop first (a composed plant would keep re-sending its
      state), then the executor spins on until every counter has stood still for
      ``DRAIN_QUIET_S`` (at most ``DRAIN_MAX_S``), so messages already received are
      not lost.
    * Supervision: a callback exception that escapes (a callback not wrapped by
      :meth:`StageNode.guard`) ends the spin: the failing node is named on stderr and
      to ``on_failure(node_name, reason)``, every node is destroyed and the process
      exits with status 1.  A bad start parameter exits with status 2.
    * What start-up built is frozen out of the cyclic garbage collector
      (``gc.freeze``), so that its full passes do not stall a realtime sample.
    """
    set_discovery_range()  # localhost-only unless the user chose otherwise (msg_docs/security.md)
    if os.environ.get(STOP_WITH_PARENT_ENV) == "1":
        stop_with_parent()
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as error:  # e.g. a missing or broken --params-file
        refuse_ros_arguments(error)
    stop_requested = Future()
    wake_read, wake_write = os.pipe()

    def on_signal(*_):
        # only a write: a handler runs between two bytecodes of the main thread, and one that
        # completed the Future itself could wait for ever on the Future's lock, held by the
        # code it interrupted; a thread completes it instead (and wakes the executor)
        os.write(wake_write, b"\0")

    def complete_on_signal():
        if os.read(wake_read, 1) and not stop_requested.done():
            stop_requested.set_result(True)

    threading.Thread(target=complete_on_signal, name="stop-on-signal", daemon=True).start()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    nodes = []
    try:
        try:
            for factory in node_factories:
                nodes.append(factory())
        except (ValueError, ParameterException) as error:  # a bad parameter: say which, exit 2
            print(f"error: start parameters: {str(error).removeprefix('start parameters: ')}",
                  file=sys.stderr)
            raise SystemExit(2) from None
        # what start-up built (modules, compiled kernels, the nodes) stays: keep it out of the
        # cyclic collector, whose full passes over it stalled a realtime loop for 40-80 ms
        gc.collect()
        gc.freeze()
        executor = _executor()
        for node in nodes:
            executor.add_node(node)
        in_process.bind_executor()
        housekeeping = [h for h in (getattr(n, "housekeeping", None) for n in nodes) if h]
        try:
            while not stop_requested.done() and rclpy.ok():
                # events are dispatched inside the executor for a whole slice (no Python loop per event)
                executor.spin_until_future_complete(stop_requested, timeout_sec=SPIN_SLICE_S)
                for run in housekeeping:
                    run()
            draining = [n for n in nodes if hasattr(n, "activity")]
            if draining and rclpy.ok():
                # the others fall silent first (their timers stop), so that nothing new arrives
                # while the rest is drained; they are destroyed after it, with the rest: the events
                # executor can crash on a subscription with event callbacks destroyed while it
                # spins (ros2/rclpy#1644)
                for node in [n for n in nodes if n not in draining]:
                    for timer in node.timers:
                        timer.cancel()
                _drain(executor, lambda: tuple(node.activity() for node in draining))
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception as error:  # noqa: BLE001 - an escaped callback exception: name the node
            traceback.print_exc()
            _report_failure(_node_of(error, nodes), f"{type(error).__name__}: {error}", on_failure)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in reversed(nodes):
            node.destroy_node()
        rclpy.try_shutdown()


def stop_with_parent() -> None:
    """Ask the kernel for a SIGINT to this process when its parent ends (PR_SET_PDEATHSIG);
    if the parent has ended already, stop now."""
    parent = os.getppid()
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGINT), 0, 0, 0) != 0:
        print(f"warning: {STOP_WITH_PARENT_ENV}: prctl failed: {os.strerror(ctypes.get_errno())}",
              file=sys.stderr)
    elif os.getppid() != parent:
        raise SystemExit(0)


def refuse_ros_arguments(error: Exception) -> None:
    """Unusable ROS arguments (rcl's ``error``): one line without rcl's prefix and the C source
    locations it lists, and exit status 2."""
    text = " ".join(str(error).split())
    for prefix in ("failed to initialize rcl: ", "Failed to parse ROS arguments: "):
        text = text.removeprefix(prefix)
    print(f"error: ROS arguments: {text.split(', at /')[0].strip()}", file=sys.stderr)
    raise SystemExit(2) from None


def _report_failure(node_name: str, reason: str, on_failure) -> None:
    """Name the failed node on stderr (and to ``on_failure``); exit status 1 after clean-up."""
    print(f"node {node_name} failed: {reason}", file=sys.stderr, flush=True)
    if on_failure is not None:
        on_failure(node_name, reason)
    raise SystemExit(1)


def _node_of(error: BaseException, nodes) -> str:
    """Name of the node whose method raised ``error`` (innermost frame), or ``unknown``."""
    name = "unknown"
    frame = error.__traceback__
    while frame is not None:
        owner = frame.tb_frame.f_locals.get("self")
        if any(owner is node for node in nodes):
            name = owner.get_name()
        frame = frame.tb_next
    return name


class StageNode(Node):
    """Base of every node of the stage: callbacks that cannot be killed by what arrives.

    * The parameter services are :class:`GuardedParameterService`: a request that
      rclpy itself cannot read (an unknown ``ParameterValue.type``, an empty name)
      is refused with a reason instead of raising inside the service callback,
      which would end the node.
    * :meth:`guard` wraps a subscription, service or timer callback: an exception
      is caught, logged (throttled) and counted under a kind in :attr:`drops`, and
      the node keeps running.  The counts go on ``/diagnostics`` via
      :meth:`drop_values`.
    * Every guarded callback and every parameter request holds :attr:`callback_lock`:
      a node whose loop runs in another thread of a composed process (the
      controller, run by the hardware bridge's receive thread through
      :mod:`~stage_control.nodes.in_process`) never sees a request half applied.
    * Every request a service answers is counted by service (``answered_<service>`` on
      ``/diagnostics``): a caller that sent n requests and got fewer answers can tell
      whether the node answered them (the answers were then lost in the caller's own
      response queue) or never got them (msg_docs/services.md, "Bursts").
    """

    #: parameters whose setting starts an action (the controller's ``setpoint``): a
    #: ``set_parameters`` request of several parameters, which is how ``ros2 param load``
    #: applies a file, leaves them out with a reason
    action_parameters: tuple[str, ...] = ()

    def __init__(self, name: str, **kwargs) -> None:
        super().__init__(name, start_parameter_services=False, **kwargs)
        self.drops: dict[str, int] = {}
        self.answered: dict[str, int] = {}
        self._last_drop_log: dict[str, float] = {}
        self.callback_lock = threading.RLock()
        self._loop_endpoints: list[LoopPublisher | LoopSubscription] = []
        self._link_watch = None   # the timer of _watch_links, once a stream subscription exists
        self._last_link_watch: float | None = None   # wall s of its last run
        self._link_watch_was_late = False             # ... and whether it excused the silences
        self._parameter_service = GuardedParameterService(self)

    def create_publisher(self, *args, **kwargs) -> ThreadSafePublisher:
        """rclpy's publisher, safe to publish from a thread other than the executor's."""
        return ThreadSafePublisher(super().create_publisher(*args, **kwargs))

    def loop_publisher(self, message_type, topic: str, qos) -> LoopPublisher:
        """A per-sample publisher of CDR bytes that delivers in this process too (see
        :mod:`~stage_control.nodes.in_process`)."""
        publisher = LoopPublisher(self, message_type, topic, qos)
        self._loop_endpoints.append(publisher)
        return publisher

    def loop_subscription(self, message_type, topic: str, callback, qos, stream: bool = False,
                          **dds) -> LoopSubscription:
        """A per-sample subscription of CDR bytes, in process when this process publishes the
        topic (:mod:`~stage_control.nodes.in_process`); ``callback`` should be guarded; ``dds``:
        ``admit``, ``event_callbacks``, ``due`` and ``dds_only`` (:class:`LoopSubscription`).
        ``stream``: the topic never pauses while its publisher runs (or while ``due()``), so a
        DDS subscription that hears nothing for :data:`REVIVE_AFTER_S` is created anew (checked
        every :data:`LINK_WATCH_PERIOD_S`, counted as ``revived_<topic>``)."""
        subscription = LoopSubscription(self, message_type, topic, callback, qos,
                                        revive_after=REVIVE_AFTER_S if stream else None, **dds)
        self._loop_endpoints.append(subscription)
        if stream and self._link_watch is None:
            self._link_watch = self.create_timer(
                LINK_WATCH_PERIOD_S, self.guard(self._watch_links, "link_watch"),
                clock=Clock(clock_type=ClockType.STEADY_TIME))  # runs while stage time stands still
        return subscription

    def _watch_links(self) -> None:
        """Revive the stream subscriptions that went silent (:meth:`LoopSubscription.watch`),
        unless this check comes late (and the one before did not): then this process was
        stopped (SIGSTOP) or starved, and a silence counts from now
        (:meth:`LoopSubscription.excuse`)."""
        now = time.monotonic()
        late = (self._last_link_watch is not None and not self._link_watch_was_late
                and now - self._last_link_watch > LINK_WATCH_PERIOD_S + LINK_WATCH_LATE_S)
        self._last_link_watch, self._link_watch_was_late = now, late
        for endpoint in self._loop_endpoints:
            if not isinstance(endpoint, LoopSubscription):
                continue
            if late:
                endpoint.excuse(now)
            elif endpoint.watch(now, lambda topic=endpoint.topic_name: self.count_publishers(topic)):
                self.get_logger().warn(
                    f"{endpoint.topic_name}: nothing heard for {endpoint.revive_after:g} s or more "
                    f"while it has a publisher: subscribed anew ({endpoint.revivals} so far)")

    def count_drop(self, kind: str, reason: str) -> None:
        """Count one dropped message or refused request of ``kind`` and log why (throttled)."""
        self.drops[kind] = self.drops.get(kind, 0) + 1
        now = time.monotonic()
        if now - self._last_drop_log.get(kind, -math.inf) >= DROP_LOG_PERIOD_S:
            self._last_drop_log[kind] = now
            self.get_logger().warn(f"dropped {kind} ({self.drops[kind]} so far): {reason}")

    def take(self, raw: bytes, read, problem_of, kind: str):
        """The message ``read(raw)`` decodes, if it decodes and ``problem_of`` finds nothing
        wrong with it; else None, with a drop of ``kind`` counted and its reason logged."""
        try:
            message = read(raw)
        except ValueError as error:
            self.count_drop(kind, str(error))
            return None
        problem = problem_of(message)
        if problem:
            self.count_drop(kind, problem)
            return None
        return message

    def guard(self, callback, kind: str, answer=None):
        """``callback`` made safe: an exception is counted as a drop of ``kind``, never raised.

        For a service, ``answer(request, response, reason)`` fills the response of a
        request whose callback failed (default: the response as it stands).
        """
        def guarded(*args):
            if self._destroying:
                return None  # an event queued before destroy_node: its handles are gone
            with self.callback_lock:
                try:
                    return callback(*args)
                except Exception as error:  # noqa: BLE001 - the whole point: nothing escapes
                    self.count_drop(kind, f"{type(error).__name__}: {error}")
                    if len(args) == 2:  # a service: (request, response)
                        request, response = args
                        return answer(request, response, str(error)) if answer else response
                    return None
        return guarded

    _destroying = False

    def destroy_node(self) -> None:
        """Destroy the node; an event still queued for it in the executor (a composed stage
        drains the recorder after the other nodes are gone) is then skipped, not counted."""
        self._destroying = True
        for endpoint in self._loop_endpoints:
            endpoint.close()
        super().destroy_node()

    def use_realtime_settings(self) -> None:
        """Declare ``realtime_priority`` and ``cpu_wakeup_latency_us``; unless 0 (-1), put this
        process on SCHED_FIFO at that priority (hold that wake-up latency).

        For the realtime loop's nodes; composed, the loop's nodes share the
        process and its threads.  A refusal is a warning (the loop runs on with
        normal scheduling), kept in :attr:`scheduling_problem` for ``/diagnostics``.
        """
        self.realtime_priority = declare(
            self, "realtime_priority", 0, "realtime: SCHED_FIFO priority (1-99) of every thread "
            "of this process, 0 = normal scheduling", low=0, high=MAX_PRIORITY, read_only=True)
        self.cpu_wakeup_latency_us = declare(
            self, "cpu_wakeup_latency_us", -1, "realtime: hold the cores' wake-up latency at most "
            "this many us (PM QoS, /dev/cpu_dma_latency) while the node runs; -1 = leave it",
            low=-1, high=MAX_CPU_LATENCY_US, read_only=True)
        problems = [use_fifo(self.realtime_priority) if self.realtime_priority else "",
                    hold_cpu_wakeup_latency(self.cpu_wakeup_latency_us)
                    if self.cpu_wakeup_latency_us >= 0 else ""]
        self.scheduling_problem = "; ".join(problem for problem in problems if problem)
        if self.scheduling_problem:
            self.get_logger().warn(self.scheduling_problem)

    def scheduling_values(self) -> list[tuple[str, str]]:
        """``(key, value)`` of the requested priority and the scheduling this thread has."""
        return [("realtime_priority", str(self.realtime_priority)),
                ("scheduling", policy_description()),
                ("cpu_wakeup_latency_us", str(self.cpu_wakeup_latency_us))]

    def count_answer(self, service: str) -> None:
        """Count one request of ``service`` answered (accepted or refused)."""
        self.answered[service] = self.answered.get(service, 0) + 1

    def drop_values(self) -> list[tuple[str, int]]:
        """``(key, count)`` of every kind dropped, every service's requests answered and every
        stream subscription revived so far, for a diagnostic status."""
        return ([(f"dropped_{kind}", count) for kind, count in sorted(self.drops.items())]
                + [(f"answered_{service}", count) for service, count in sorted(self.answered.items())]
                + [(f"revived_{self._relative(endpoint.topic_name)}", endpoint.revivals)
                   for endpoint in self._loop_endpoints
                   if isinstance(endpoint, LoopSubscription) and endpoint.revivals])

    def _relative(self, topic: str) -> str:
        """``topic`` without this node's namespace (``/stage/true_state`` -> ``true_state``)."""
        prefix = self.get_namespace().rstrip("/") + "/"
        return topic.removeprefix(prefix)


def parameter_message_problem(message) -> str:
    """Why a ``rcl_interfaces/Parameter`` cannot be applied as it is, or an empty string.

    (A NUL inside a name or string never arrives: the middleware ends strings there.)
    """
    name = message.name
    if not name or len(name) > MAX_PARAMETER_NAME:
        return f"parameter name {name!r}: must be 1-{MAX_PARAMETER_NAME} characters"
    kind = message.value.type
    if not ParameterType.PARAMETER_BOOL <= kind <= ParameterType.PARAMETER_STRING_ARRAY:
        return (f"parameter {name!r}: value type {kind} is not allowed "
                f"(1-9: bool, integer, double, string or an array type)")
    return ""


class GuardedParameterService(ParameterService):
    """rclpy's parameter services, with every request checked before rclpy reads it."""

    def _set_parameters_callback(self, request, response):
        node = self._get_node()
        from_file = len(request.parameters) > 1  # how ros2 param load applies a parameter file
        for message in request.parameters:
            if from_file and message.name in node.action_parameters:
                response.results.append(SetParametersResult(successful=False, reason=(
                    f"not loaded: setting {message.name} starts a move, and a parameter file "
                    f"(ros2 param load) sets settings only; set {message.name} alone or in an "
                    "atomic request")))
                continue
            response.results.append(self._apply(node, [message], "set_parameters"))
        node.count_answer("set_parameters")
        return response

    def _set_parameters_atomically_callback(self, request, response):
        node = self._get_node()
        response.result = self._apply(node, list(request.parameters), "set_parameters_atomically")
        node.count_answer("set_parameters_atomically")
        return response

    def _describe_parameters_callback(self, request, response):
        return self._read_safely(super()._describe_parameters_callback, request, response,
                                 "describe_parameters")

    def _get_parameters_callback(self, request, response):
        return self._read_safely(super()._get_parameters_callback, request, response,
                                 "get_parameters")

    def _get_parameter_types_callback(self, request, response):
        return self._read_safely(super()._get_parameter_types_callback, request, response,
                                 "get_parameter_types")

    def _list_parameters_callback(self, request, response):
        return self._read_safely(super()._list_parameters_callback, request, response,
                                 "list_parameters")

    def _read_safely(self, callback, request, response, kind: str):
        try:
            return callback(request, response)
        except Exception as error:  # noqa: BLE001 - answer empty rather than end the node
            self._get_node().count_drop(kind, f"{type(error).__name__}: {error}")
            return type(response)()

    @staticmethod
    def _apply(node, messages, kind: str) -> SetParametersResult:
        with node.callback_lock:
            return GuardedParameterService._apply_locked(node, messages, kind)

    @staticmethod
    def _apply_locked(node, messages, kind: str) -> SetParametersResult:
        for message in messages:
            problem = parameter_message_problem(message)
            if problem:
                node.count_drop(kind, problem)
                return SetParametersResult(successful=False, reason=f"refused: {problem}")
        try:
            parameters = [_as_declared_type(node, Parameter.from_parameter_msg(m)) for m in messages]
            changing = [p for p in parameters if not _unchanged_read_only(node, p)]
            if not changing:
                return SetParametersResult(successful=True, reason="unchanged (read-only)")
            return node.set_parameters_atomically(changing)
        except Exception as error:  # noqa: BLE001 - undeclared names and anything else: refuse
            node.count_drop(kind, f"{type(error).__name__}: {error}")
            return SetParametersResult(successful=False, reason=f"refused: {error}")


def _as_double(parameter: Parameter) -> Parameter:
    """``parameter`` as a double if it is an integer or a string that reads as a number."""
    if parameter.type_ == Parameter.Type.INTEGER:
        return Parameter(parameter.name, Parameter.Type.DOUBLE, float(parameter.value))
    if parameter.type_ == Parameter.Type.STRING:
        number = _number_from_text(parameter.value)
        if number is not None:
            return Parameter(parameter.name, Parameter.Type.DOUBLE, number)
    return parameter


def _as_declared_type(node, parameter: Parameter) -> Parameter:
    """A number for a declared double parameter as a double.

    An integer (``ros2 param set ... kp 1``) and a string that reads as a number are what the
    command line and ``ros2 param load`` send for doubles written as ``1``, ``2.0e7``, ``1e-08``
    or ``inf`` (rclpy's YAML path turns the last three into strings); anything else is left for
    the node's own checks to refuse.
    """
    if not node.has_parameter(parameter.name):
        return parameter
    descriptor = node.describe_parameter(parameter.name)
    if descriptor.dynamic_typing or descriptor.type != ParameterType.PARAMETER_DOUBLE:
        return parameter
    return _as_double(parameter)


def _number_from_text(text: str) -> float | None:
    """``text`` as a float (Python or YAML spelling: ``1e-08``, ``inf``, ``.inf``), else None."""
    cleaned = text.strip().lower()
    if cleaned in (".inf", "+.inf", "-.inf", ".nan"):
        cleaned = cleaned.replace(".", "")
    try:
        return float(cleaned)
    except ValueError:
        return None


def _unchanged_read_only(node, parameter: Parameter) -> bool:
    """A read-only parameter set to the value it has (a dumped file loaded back)."""
    if not node.has_parameter(parameter.name) or not node.describe_parameter(parameter.name).read_only:
        return False
    current = node.get_parameter(parameter.name)
    return current.type_ == parameter.type_ and current.value == parameter.value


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
    """Spin until ``activity()`` (any comparable value) stops changing (bounded)."""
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
            high: float | None = None, read_only: bool = False, constraints: str = "",
            choices: tuple[str, ...] = ()):
    """Declare a parameter with a descriptor (range for numbers) and return its value.

    ``constraints`` is what ``ros2 param describe`` shows as the additional constraints
    (e.g. the allowed values of a string).  A string with a fixed set of values names them
    in ``choices``: they become its constraints, and any other start value is a ValueError
    naming the parameter and the values (the node then exits with status 2).

    A start-up override of a double written as an integer or a numeric string
    (``-p kp:=20000000``) is taken as the double, as the parameter services do.
    """
    if choices:
        constraints = constraints or "one of " + ", ".join(choices)
    descriptor = ParameterDescriptor(description=description, read_only=read_only,
                                     additional_constraints=constraints)
    override = node._parameter_overrides.get(name)  # rclpy keeps the --ros-args -p values here
    if isinstance(default, float) and override is not None:
        node._parameter_overrides[name] = _as_double(override)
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
    value = node.declare_parameter(name, default, descriptor).value
    if choices and value not in choices:
        raise ValueError(f"{name}={value!r}: allowed values are {', '.join(choices)}")
    return value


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
