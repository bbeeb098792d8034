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
it on ``move/goal`` with the goal id.
"""
from __future__ import annotations

import uuid
from dataclasses import dataclass

from rcl_interfaces.srv import SetParametersAtomically
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from std_msgs.msg import String
from std_srvs.srv import Trigger

from stage_control import interface
from stage_control.controllers import ControllerConfig
from stage_control.ros_common import parse_json, spin_until

_FLOAT_FIELDS = {name for name in ControllerConfig.field_names()
                 if isinstance(getattr(ControllerConfig(), name), float)} | {
    "setpoint", "band", "dwell", "goal_timeout", "velocity_limit", "acceleration_limit",
    "jerk_limit", "snap_limit"}


@dataclass(frozen=True)
class MoveAnswer:
    """Immediate answer to a move request."""

    accepted: bool
    goal_id: int | None
    reason: str


class StageClient:
    """Talks to the controller node in ``namespace`` through ``node``."""

    def __init__(self, node, namespace: str = "/stage", executor=None) -> None:
        self.node = node
        if executor is None:
            executor = SingleThreadedExecutor(context=node.context)
            executor.add_node(node)
        self._executor = executor
        prefix = namespace.rstrip("/")
        controller = f"{prefix}/{interface.CONTROLLER_NODE}"
        self._parameters = node.create_client(SetParametersAtomically,
                                              f"{controller}/set_parameters_atomically")
        self._cancel = node.create_client(Trigger, f"{prefix}/{interface.CANCEL}")
        self.results: dict[int, dict] = {}
        self.goals: dict[str, dict] = {}
        self.feedback: list[dict] = []
        node.create_subscription(String, f"{prefix}/{interface.RESULT}", self._on_result,
                                 interface.latched_qos())
        node.create_subscription(String, f"{prefix}/{interface.GOAL}", self._on_goal,
                                 interface.latched_qos())
        node.create_subscription(String, f"{prefix}/{interface.FEEDBACK}", self._on_feedback,
                                 interface.stream_qos())
        self._feedback_callback = None

    def wait_for_server(self, timeout: float = 20.0) -> bool:
        """True once the controller's parameter service answers."""
        return self.spin_until(self._parameters.service_is_ready, timeout)

    def request_move(self, target: float, timeout: float = 10.0, **settings) -> MoveAnswer:
        """Ask for a move to ``target`` (m) with optional settings (strategy, alpha, gains...)."""
        tag = f"{self.node.get_name()}-{uuid.uuid4().hex[:12]}"
        values = {"setpoint": target, "goal_tag": tag, **settings}
        parameters = [Parameter(name, value=float(v) if name in _FLOAT_FIELDS and not isinstance(v, str)
                                else v).to_parameter_msg() for name, v in values.items()]
        if not self.wait_for_server(timeout):
            return MoveAnswer(False, None, "controller not reachable (is the stage brought up?)")
        future = self._parameters.call_async(SetParametersAtomically.Request(parameters=parameters))
        if not self.spin_until(future.done, timeout):
            return MoveAnswer(False, None, f"no answer within {timeout:g} s")
        result = future.result().result
        if not result.successful:
            return MoveAnswer(False, None, result.reason)
        if not self.spin_until(lambda: tag in self.goals, timeout):
            return MoveAnswer(True, None, "accepted, but no move/goal announcement arrived")
        goal_id = self.goals[tag]["goal_id"]
        return MoveAnswer(True, goal_id, f"accepted goal {goal_id}")

    def wait_result(self, goal_id: int, timeout: float, on_feedback=None) -> dict | None:
        """The result of ``goal_id`` (``None`` on timeout, wall seconds)."""
        self._feedback_callback = on_feedback
        try:
            self.spin_until(lambda: goal_id in self.results, timeout)
        finally:
            self._feedback_callback = None
        return self.results.get(goal_id)

    def cancel(self, timeout: float = 10.0) -> tuple[bool, str]:
        """Cancel the running move (or clear a fault)."""
        if not self.spin_until(self._cancel.service_is_ready, timeout):
            return False, "cancel service not reachable"
        future = self._cancel.call_async(Trigger.Request())
        if not self.spin_until(future.done, timeout):
            return False, f"no answer within {timeout:g} s"
        return future.result().success, future.result().message

    def _on_goal(self, message: String) -> None:
        payload = parse_json(message)
        self.goals[payload.get("tag", "")] = payload

    def _on_result(self, message: String) -> None:
        payload = parse_json(message)
        self.results[payload["goal_id"]] = payload

    def _on_feedback(self, message: String) -> None:
        payload = parse_json(message)
        self.feedback.append(payload)
        del self.feedback[:-1000]
        if self._feedback_callback is not None:
            self._feedback_callback(payload)

    def spin_until(self, predicate, timeout: float) -> bool:
        """Process callbacks until ``predicate()`` holds or ``timeout`` wall seconds pass."""
        return spin_until(self._executor, predicate, timeout)
