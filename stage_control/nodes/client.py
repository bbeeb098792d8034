"""Python client of the setpoint service: request a move, follow feedback, wait for the result.

    rclpy.init()
    node = rclpy.create_node("my_client")
    client = StageClient(node)                       # namespace /stage
    answer = client.request_move(1e-6, strategy="reset_pid", alpha=1.0)
    if answer.accepted:
        result = client.wait_result(answer.goal_id, timeout=150.0)

A move request is one atomic ``set_parameters_atomically`` call on the
controller node, so the target and the settings it names change together or
not at all.  The request carries a unique ``goal_tag``; the controller echoes
it on ``move/goal`` with the goal id, and again on the goal's ``move/result``.

Before it sends, the client waits until its ``move/goal`` and ``move/result``
subscriptions are matched with the controller's publishers, so the latched
announcement of its goal cannot be missed.  The announcement comes with the
goal's first sample, which a paused or starved plant can delay for as long as it
stands still; the goal can start until then, so :meth:`StageClient.request_move`
waits for it up to its own ``announcement_timeout`` (and stops early on a result
for the request's tag: the goal ended before it started).  An announcement that
comes later still arrives on the latched topic: :meth:`StageClient.wait_result`
with the request's ``tag`` follows it.  What arrives is checked before it
is believed: a message that is not a JSON object of the expected shape is
dropped and listed in :attr:`StageClient.rejected`, and so is an announcement
or result sent while anyone but the controller publishes on its topic, or a
result that disagrees with its goal's announcement (tag, start time, strategy,
setpoint) or with an earlier result of the same goal.  A goal id announced again
for another goal (a restarted controller counts from 1 again) names the new goal.  Anyone on the same ROS
domain can still publish (see the security notes); these checks make a forged
result detectable, not impossible.
"""
from __future__ import annotations

import json
import time
import uuid
from dataclasses import dataclass

from rcl_interfaces.srv import SetParametersAtomically
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from std_msgs.msg import String
from std_srvs.srv import Trigger

from stage_control import interface
from stage_control.controllers import ControllerConfig
from stage_control.nodes.base import spin_until

_FLOAT_FIELDS = {name for name in ControllerConfig.field_names()
                 if isinstance(getattr(ControllerConfig(), name), float)} | {
    "setpoint", "band", "dwell", "goal_timeout", "velocity_limit", "acceleration_limit",
    "jerk_limit", "snap_limit"}
#: wall seconds a result or announcement waits before it is believed: a forger's publisher
#: is then known to the graph even if its message overtook the discovery
VERIFY_DELAY_S = 0.2
#: how many rejected messages are kept for inspection
MAX_REJECTED = 100


@dataclass(frozen=True)
class MoveAnswer:
    """Immediate answer to a move request."""

    accepted: bool
    goal_id: int | None
    reason: str
    #: the request's goal_tag (the goal's name until its announcement gives the id)
    tag: str = ""


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _shape_problem(payload, required: dict) -> str:
    """Why ``payload`` is not a JSON object with ``required`` fields of the right types."""
    if not isinstance(payload, dict):
        return f"not a JSON object: {type(payload).__name__}"
    for name, check in required.items():
        if name not in payload or not check(payload[name]):
            return f"field {name!r} missing or of the wrong type ({payload.get(name)!r:.60})"
    return ""


def _goal_id(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


_GOAL_FIELDS = {"goal_id": _goal_id, "tag": lambda v: isinstance(v, str),
                "start_time_s": _number, "strategy": lambda v: isinstance(v, str),
                "setpoint_m": _number}
_RESULT_FIELDS = {"goal_id": _goal_id, "tag": lambda v: isinstance(v, str),
                  "code": lambda v: v in interface.RESULT_CODES,
                  "message": lambda v: isinstance(v, str), "end_time_s": _number}
_FEEDBACK_FIELDS = {"goal_id": _goal_id, "time_s": _number,
                    "error_m": lambda v: v is None or _number(v),
                    "phase": lambda v: v in interface.PHASES,
                    "resets": lambda v: isinstance(v, int) and not isinstance(v, bool)}


#: the name the ROS graph reports for a publisher whose node it does not know yet
UNKNOWN_NODE_NAME = "_NODE_NAME_UNKNOWN_"


class StageClient:
    """Talks to the controller node in ``namespace`` through ``node``."""

    def __init__(self, node, namespace: str = "/stage", executor=None) -> None:
        self.node = node
        if executor is None:
            executor = SingleThreadedExecutor(context=node.context)
            executor.add_node(node)
        self._executor = executor
        prefix = namespace.rstrip("/")
        self._namespace = prefix or "/"
        controller = f"{prefix}/{interface.CONTROLLER_NODE}"
        self._parameters = node.create_client(SetParametersAtomically,
                                              f"{controller}/set_parameters_atomically")
        self._cancel = node.create_client(Trigger, f"{prefix}/{interface.CANCEL}")
        self.results: dict[int, dict] = {}
        self.goals: dict[str, dict] = {}
        self.feedback: list[dict] = []
        #: ``(topic, reason, text)`` of every message that was not believed (the latest 100)
        self.rejected: list[tuple[str, str, str]] = []
        #: goal ids that got two different results that both looked genuine
        self.conflicts: set[int] = set()
        self._goals_by_id: dict[int, dict] = {}
        self._unverified: list[tuple[float, str, dict]] = []  # (arrival, topic, payload)
        self._topics = {interface.RESULT: f"{prefix}/{interface.RESULT}",
                        interface.GOAL: f"{prefix}/{interface.GOAL}"}
        self._result_subscription = node.create_subscription(
            String, self._topics[interface.RESULT], lambda m: self._on_latched(interface.RESULT, m),
            interface.latched_qos())
        self._goal_subscription = node.create_subscription(
            String, self._topics[interface.GOAL], lambda m: self._on_latched(interface.GOAL, m),
            interface.latched_qos())
        node.create_subscription(String, f"{prefix}/{interface.FEEDBACK}", self._on_feedback,
                                 interface.stream_qos())
        self._feedback_callback = None

    def wait_for_server(self, timeout: float = 20.0) -> bool:
        """True once the controller's parameter service answers and its ``move/goal`` and
        ``move/result`` publishers are matched with this client's subscriptions."""
        return self.spin_until(lambda: self._parameters.service_is_ready() and self._matched(),
                               timeout)

    def wait_for_state_subscribers(self, count: int, timeout: float = 30.0) -> bool:
        """True once the controller reports on ``/diagnostics`` at least ``count`` subscriptions
        matched with its ``controller/state`` publisher (the recorder's among them, so that a bag
        gets the first sample of the next move: discovery may match one pair of nodes seconds
        after another)."""
        from diagnostic_msgs.msg import DiagnosticArray
        reported = [-1]
        name = self._controller

        def on_diagnostics(message) -> None:
            for status in message.status:
                if status.name == name:
                    value = next((kv.value for kv in status.values if kv.key == "state_subscribers"), "")
                    reported[0] = int(value) if value.isdigit() else -1
        subscription = self.node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS,
                                                     on_diagnostics, 10)
        try:
            return self.spin_until(lambda: reported[0] >= count, timeout)
        finally:
            self.node.destroy_subscription(subscription)

    def request_move(self, target: float, timeout: float = 10.0,
                     announcement_timeout: float | None = None, reach_timeout: float | None = None,
                     **settings) -> MoveAnswer:
        """Ask for a move to ``target`` (m) with optional settings (strategy, alpha, gains...).

        ``reach_timeout`` (wall s, default ``timeout``) bounds discovering the controller's
        service (a process that just started may need seconds on a busy machine);
        ``timeout`` (wall s) the controller's answer once the request is sent;
        ``announcement_timeout`` (wall s, default ``timeout``) the wait for the accepted
        goal's announcement, which comes with its first sample.  An answer without a goal
        id (no announcement in time) keeps the ``tag``: :meth:`wait_result` still follows
        the goal by it."""
        tag = f"{self.node.get_name()}-{uuid.uuid4().hex[:12]}"
        values = {"setpoint": target, "goal_tag": tag, **settings}
        for name, value in values.items():
            if isinstance(value, str) and "\x00" in value:
                return MoveAnswer(False, None, f"refused: {name} contains a NUL character, which "
                                  "the middleware would cut off; not sent")
        try:
            parameters = [Parameter(name, value=float(v) if name in _FLOAT_FIELDS and _number(v)
                                    else v).to_parameter_msg() for name, v in values.items()]
        except (TypeError, ValueError) as error:
            return MoveAnswer(False, None, f"refused: {error}; not sent")
        reach = timeout if reach_timeout is None else reach_timeout
        if not self.wait_for_server(reach):
            return MoveAnswer(False, None, f"controller not reachable within {reach:g} s "
                              "(is the stage brought up?)")
        future = self._parameters.call_async(SetParametersAtomically.Request(parameters=parameters))
        if not self.spin_until(future.done, timeout):
            return MoveAnswer(False, None, f"no answer within {timeout:g} s")
        result = future.result().result
        if not result.successful:
            return MoveAnswer(False, None, result.reason, tag)
        wait = timeout if announcement_timeout is None else announcement_timeout
        if not self.spin_until(lambda: self.goal_of(tag) is not None, wait):
            return MoveAnswer(True, None, f"accepted, but no move/goal announcement within {wait:g} s "
                              "(a goal is announced with its first sample)", tag)
        if tag not in self.goals:
            ended = self.results[self.goal_of(tag)]
            return MoveAnswer(True, ended["goal_id"], f"accepted goal {ended['goal_id']}, which ended "
                              f"before it started: {ended['code']} ({ended['message']})", tag)
        goal_id = self.goals[tag]["goal_id"]
        said = self.goals[tag].get("warnings")
        warnings = "".join(f"; warning: {text}" for text in (said if isinstance(said, list) else [])
                           if isinstance(text, str))
        return MoveAnswer(True, goal_id, f"accepted goal {goal_id}{warnings}", tag)

    def goal_of(self, tag: str) -> int | None:
        """The goal id of the request tagged ``tag``: from its announcement, or from a result
        carrying the tag (a goal that ended before it started is never announced)."""
        if tag in self.goals:
            return self.goals[tag]["goal_id"]
        return next((goal_id for goal_id, result in self.results.items() if result["tag"] == tag),
                    None)

    def wait_result(self, goal_id: int | None, timeout: float, on_feedback=None,
                    tag: str = "") -> dict | None:
        """The believed result of ``goal_id`` (``None`` on timeout, wall seconds); with
        ``goal_id`` None, of the goal of ``tag`` (whose announcement may still come).

        A goal in :attr:`conflicts` got two different results: trust neither."""
        def goal() -> int | None:
            return goal_id if goal_id is not None else self.goal_of(tag) if tag else None
        self._feedback_callback = on_feedback
        try:
            self.spin_until(lambda: goal() in self.results, timeout)
        finally:
            self._feedback_callback = None
        return self.results.get(goal())

    def cancel(self, timeout: float = 10.0) -> tuple[bool, str]:
        """Cancel the running move (or clear a fault)."""
        if not self.spin_until(self._cancel.service_is_ready, timeout):
            return False, "cancel service not reachable"
        future = self._cancel.call_async(Trigger.Request())
        if not self.spin_until(future.done, timeout):
            return False, f"no answer within {timeout:g} s"
        return future.result().success, future.result().message

    def spin_until(self, predicate, timeout: float) -> bool:
        """Process callbacks until ``predicate()`` holds or ``timeout`` wall seconds pass."""
        def done():
            self._verify_waiting()
            return predicate()
        return spin_until(self._executor, done, timeout)

    # -- what arrives ------------------------------------------------------------------------
    def _matched(self) -> bool:
        """The controller's publishers of move/goal and move/result are matched with ours."""
        return all(subscription.get_publisher_count() >= 1 and self._controller in self._senders(topic)
                   for topic, subscription in self._subscriptions().items())

    def _subscriptions(self) -> dict:
        return {interface.GOAL: self._goal_subscription, interface.RESULT: self._result_subscription}

    @property
    def _controller(self) -> str:
        return f"{self._namespace.rstrip('/')}/{interface.CONTROLLER_NODE}"

    def _senders(self, topic: str) -> list[str]:
        """Fully qualified names of the nodes the graph knows as publishers of ``topic``."""
        return [f"{e.node_namespace.rstrip('/')}/{e.node_name}"
                for e in self.node.get_publishers_info_by_topic(self._topics[topic])]

    def _sender_problem(self, topic: str) -> str:
        """Why the publishers on ``topic`` are not exactly the controller, or an empty string.

        Right after discovery the graph may know a publisher before its node's name
        (``_NODE_NAME_UNKNOWN_``); a single such publisher is taken as the controller.
        """
        senders, controller = self._senders(topic), self._controller
        matched = self._subscriptions()[topic].get_publisher_count()
        named = [sender for sender in senders if not sender.endswith(UNKNOWN_NODE_NAME)]
        if len(senders) > 1 or matched > 1 or named not in ([controller], []):
            return (f"{topic} has {max(matched, len(senders))} publishers ({', '.join(senders) or 'none known'}); "
                    f"only {controller} may publish it")
        return ""

    def _reject(self, topic: str, reason: str, text: str) -> None:
        self.rejected.append((topic, reason, text[:200]))
        del self.rejected[:-MAX_REJECTED]
        self.node.get_logger().warn(f"ignored a {topic} message: {reason}")

    def _parse(self, topic: str, message: String, required: dict):
        try:
            payload = json.loads(message.data)
        except (ValueError, RecursionError) as error:
            self._reject(topic, f"malformed JSON ({error})", message.data)
            return None
        problem = _shape_problem(payload, required)
        if problem:
            self._reject(topic, problem, message.data)
            return None
        return payload

    def _on_latched(self, topic: str, message: String) -> None:
        required = _GOAL_FIELDS if topic == interface.GOAL else _RESULT_FIELDS
        payload = self._parse(topic, message, required)
        if payload is None:
            return
        problem = self._sender_problem(topic)
        if problem:
            self._reject(topic, f"possibly forged: {problem}", message.data)
            return
        self._unverified.append((self._now(), topic, payload))
        self._verify_waiting()

    def _verify_waiting(self) -> None:
        """Believe the messages that have waited VERIFY_DELAY_S with only the controller sending."""
        now = self._now()
        while self._unverified and now - self._unverified[0][0] >= VERIFY_DELAY_S:
            _, topic, payload = self._unverified.pop(0)
            problem = self._sender_problem(topic)
            if not problem and topic == interface.RESULT:
                problem = self._result_problem(payload)
            if problem:
                self._reject(topic, f"possibly forged: {problem}", json.dumps(payload))
            elif topic == interface.GOAL:
                self._forget_an_earlier_goal_of_the_same_id(payload)
                self.goals[payload["tag"]] = payload
                self._goals_by_id[payload["goal_id"]] = payload
            else:
                self.results[payload["goal_id"]] = payload

    def _forget_an_earlier_goal_of_the_same_id(self, goal: dict) -> None:
        """A restarted controller counts its goals from 1 again: an announcement that
        reuses a goal id for another goal (tag, start time) makes that id a new goal."""
        earlier = self._goals_by_id.get(goal["goal_id"])
        if earlier is not None and (earlier["tag"], earlier["start_time_s"]) != (
                goal["tag"], goal["start_time_s"]):
            self.results.pop(goal["goal_id"], None)
            self.conflicts.discard(goal["goal_id"])

    def _result_problem(self, result: dict) -> str:
        """Why ``result`` disagrees with its goal or an earlier result, or an empty string."""
        goal_id = result["goal_id"]
        earlier = self.results.get(goal_id)
        if earlier is not None and earlier != result:
            self.conflicts.add(goal_id)
            return f"a second, different result for goal {goal_id}"
        goal = self._goals_by_id.get(goal_id)
        if goal is None:
            return ""  # ended before it started (no announcement), or announced before we joined
        for field, goal_field in (("tag", "tag"), ("start_time_s", "start_time_s"),
                                  ("strategy", "strategy"), ("setpoint_m", "setpoint_m")):
            if result.get(field) != goal.get(goal_field):
                return (f"{field}={result.get(field)!r:.60} does not match the announcement of goal "
                        f"{goal_id} ({goal.get(goal_field)!r:.60})")
        if not result["end_time_s"] >= goal["start_time_s"]:
            return f"end_time_s={result['end_time_s']!r} is before the goal started"
        return ""

    def _on_feedback(self, message: String) -> None:
        payload = self._parse(interface.FEEDBACK, message, _FEEDBACK_FIELDS)
        if payload is None:
            return
        self.feedback.append(payload)
        del self.feedback[:-1000]
        if self._feedback_callback is not None:
            self._feedback_callback(payload)

    @staticmethod
    def _now() -> float:
        return time.monotonic()
