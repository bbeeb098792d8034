"""The controller node in servo mode, fed records by hand (no target, no timing): what it sends the
loop on a move, and its goal bookkeeping from the records (announcement, result, faults both ways).

The loop is a stand-in that keeps what the node sends it; the records are rows of
``interface.SERVO_RECORD_FIELDS`` as the servo loop writes them.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from stage_control import interface
from stage_control.servo import (
    R_CARRIAGE, R_FAULT, R_MOTOR, R_REFERENCE, R_SEQUENCE, R_TIME, RECORD_FIELDS)

TS = 1.0e-4
START_S = 3.0   # target time of the first record (s)


class Loop:
    """What the node sends the servo loop, and the status it reports."""

    def __init__(self) -> None:
        self.laws, self.programs, self.trips, self.clears = [], [], [], []
        self.report = {"faults": 0, "fault": ""}
        self.alive = True

    def set_law(self, law):
        self.laws.append(law)

    def set_program(self, program):
        self.programs.append(program)

    def trip(self, reason):
        self.trips.append(reason)

    def clear(self, law):
        self.clears.append(law)

    def status(self):
        return dict(self.report)


class Published(list):
    def publish(self, message):
        self.append(json.loads(message.data))


@pytest.fixture()
def node():
    import rclpy
    from stage_control.nodes import in_process
    rclpy.init(args=["test", "--ros-args", "-p", "mode:=realtime", "-p", f"sample_time:={TS}",
                     "-p", "use_sim_time:=false", "-p", "strategy:=reset_pid"])
    loop = Loop()
    started = []
    port = in_process.ServoPort(lambda law, program: started.append((law, program)) or loop, 10)
    in_process.offer_servo(port)
    from stage_control.nodes.controller_node import ControllerNode
    node = ControllerNode()
    node.goal_publisher, node.result_publisher = Published(), Published()
    try:
        yield node, loop, port.readers[0], started
    finally:
        in_process.withdraw_servo(port)
        node.destroy_node()
        rclpy.shutdown()


def test_a_destroyed_node_does_not_take_a_servo_loop_offered_later():
    """A realtime controller waits for a servo loop; destroyed before one is offered, it must not
    be handed the loop (the process's next controller is)."""
    import rclpy
    from stage_control.nodes import in_process
    from stage_control.nodes.controller_node import ControllerNode
    rclpy.init(args=["test", "--ros-args", "-p", "mode:=realtime", "-p", f"sample_time:={TS}",
                     "-p", "use_sim_time:=false"])
    started = []
    port = in_process.ServoPort(lambda law, program: started.append(law) or Loop(), 10)
    try:
        ControllerNode().destroy_node()
        in_process.offer_servo(port)
        assert started == []
    finally:
        in_process.withdraw_servo(port)
        rclpy.shutdown()


def _rows(first: int, count: int, carriage, reference=None) -> np.ndarray:
    rows = np.zeros((count, len(RECORD_FIELDS)))
    k = np.arange(first, first + count)
    rows[:, R_SEQUENCE] = k
    rows[:, R_TIME] = k * TS
    rows[:, R_CARRIAGE] = rows[:, R_MOTOR] = carriage(k) if callable(carriage) else carriage
    rows[:, R_REFERENCE] = rows[:, R_CARRIAGE] if reference is None else reference
    return rows


def _move(node, setpoint: float, **settings):
    from rclpy.parameter import Parameter
    return node.set_parameters_atomically(
        [Parameter("setpoint", value=setpoint)] + [Parameter(n, value=v) for n, v in settings.items()])


def test_a_move_sends_law_and_program_and_its_records_end_it_in_position(node):
    node, loop, reader, started = node
    assert len(started) == 1, "the controller starts the loop with its law"
    assert not _move(node, 1.0e-6).successful, "no move before the loop's first sample"
    first = round(START_S / TS)
    reader(_rows(first, 100, 0.0))
    answer = _move(node, 1.0e-6, dwell=0.01)
    assert answer.successful, answer.reason
    program = loop.programs[-1]
    lead = round(0.1 / TS)   # SERVO_START_LEAD_S
    assert program.first == first + 99 + lead and len(loop.laws) == 1
    assert node.goal_publisher == [], "announced with the program's first sample, not before"
    k0 = program.first
    reader(_rows(first + 100, k0 - first - 100, 0.0))
    reference = lambda k: np.array([program.at(int(i))[0] for i in k])   # noqa: E731
    end = k0 + len(program.positions) + round(0.05 / TS)
    reader(_rows(k0, end - k0, reference))
    assert [g["goal_id"] for g in node.goal_publisher] == [1]
    assert node.goal_publisher[0]["start_time_s"] == pytest.approx(k0 * TS)
    assert [r["code"] for r in node.result_publisher] == [interface.SUCCEEDED], node.result_publisher


def test_a_divergence_in_the_records_trips_the_loop_and_a_loop_fault_ends_the_goal(node):
    node, loop, reader, _ = node
    first = round(START_S / TS)
    reader(_rows(first, 10, 0.0))
    assert _move(node, 1.0e-6).successful
    k0 = loop.programs[-1].first
    reader(_rows(first + 10, k0 - first - 10 + 5, 0.0))
    reader(_rows(k0 + 5, 1, 0.5))   # far outside the travel: the monitor's fault
    assert loop.trips and "outside the travel" in loop.trips[0]
    assert [r["code"] for r in node.result_publisher] == [interface.FAULT]
    assert not _move(node, 1.0e-6).successful, "refused while faulted"
    # move/cancel clears both sides; the loop's fault rows of before are its tail, not a new fault
    from std_srvs.srv import Trigger
    response = node._on_cancel(Trigger.Request(), Trigger.Response())
    assert response.success and len(loop.clears) == 1
    tail = _rows(k0 + 6, 5, 0.0)
    tail[:, R_FAULT] = 1.0
    loop.report = {"faults": 1, "fault": loop.trips[0]}
    reader(tail)
    assert node.faulted == ""
    # a fault the loop reports after that one is new: the node faults and the goal ends FAULT
    assert _move(node, 2.0e-6).successful
    k1 = loop.programs[-1].first
    reader(_rows(k0 + 11, k1 - k0 - 11 + 1, 0.0))
    silent = _rows(k1 + 1, 3, 0.0)
    silent[:, R_FAULT] = 1.0
    loop.report = {"faults": 2, "fault": "carriage encoder silent"}
    reader(silent)
    assert node.faulted == "carriage encoder silent"
    assert [r["code"] for r in node.result_publisher][-1] == interface.FAULT
