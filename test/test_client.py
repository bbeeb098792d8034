"""StageClient and stage-move against a live lockstep stage, with a forger on the same domain.

One stage (plant, encoders, controller; no recorder) serves the module.  The
forger is a second rclpy node that publishes on the controller's topics: forged
results, malformed JSON.  Waits poll a condition with a bound.
"""
from __future__ import annotations

import json
import subprocess

import pytest

from ros_helpers import LatestStatuses, RosProbe, bin_path, fresh_domain, ros_env, start_nodes, stop, stop_all
from stage_control import interface

NS = "/stage"


@pytest.fixture(scope="module")
def stage():
    import rclpy
    from std_msgs.msg import String
    from stage_control.nodes.client import StageClient
    domain = fresh_domain()
    processes = start_nodes(domain)
    probe = RosProbe(domain, "client_probe")
    forger = rclpy.create_node("forger", context=probe.context)
    probe.executor.add_node(forger)
    goals: list[dict] = []
    probe.node.create_subscription(String, f"{NS}/{interface.GOAL}",
                                   lambda m: goals.append(json.loads(m.data)), interface.latched_qos())
    client = StageClient(probe.node, executor=probe.executor)
    statuses = LatestStatuses(probe)
    try:
        assert client.wait_for_server(30.0), "controller not up"
        yield {"client": client, "probe": probe, "forger": forger, "goals": goals,
               "domain": domain, "processes": processes, "statuses": statuses}
    finally:
        forger.destroy_node()
        probe.close()
        stop_all(processes)


def _forge(stage, topic: str, qos=None):
    """A forger's publisher on ``topic``, matched with the client's subscription."""
    from std_msgs.msg import String
    publisher = stage["forger"].create_publisher(String, f"{NS}/{topic}", qos or interface.latched_qos())
    assert stage["probe"].spin_until(lambda: publisher.get_subscription_count() >= 1, 10.0)
    return publisher


def _retire(stage, *publishers) -> None:
    """Remove a forger's publishers and wait until the graph shows only the controller again."""
    for publisher in publishers:
        stage["forger"].destroy_publisher(publisher)
    client = stage["client"]
    assert client.spin_until(lambda: not client._sender_problem(interface.RESULT)
                             and not client._sender_problem(interface.GOAL), 10.0)


def _long_move(client, target):
    answer = client.request_move(target, strategy="reset_pid", alpha=1.0, dwell=100.0,
                                 goal_timeout=200.0)
    assert answer.accepted and answer.goal_id is not None, answer.reason
    return answer.goal_id


def _forged_success(goal: dict) -> str:
    return json.dumps({"goal_id": goal["goal_id"], "tag": goal["tag"], "code": interface.SUCCEEDED,
                       "message": "in position", "strategy": goal["strategy"],
                       "setpoint_m": goal["setpoint_m"], "start_time_s": goal["start_time_s"],
                       "end_time_s": goal["start_time_s"] + 1.0})


def test_a_forged_result_is_not_believed_and_the_real_one_is(stage):
    from std_msgs.msg import String
    client = stage["client"]
    goal_id = _long_move(client, 2.0e-6)
    goal = next(g for g in client.goals.values() if g["goal_id"] == goal_id)
    forger = _forge(stage, interface.RESULT)
    forger.publish(String(data=_forged_success(goal)))  # a copy of everything the goal announced
    assert client.wait_result(goal_id, 2.0) is None
    assert any("possibly forged" in reason for _, reason, _ in client.rejected), client.rejected
    _retire(stage, forger)
    ok, message = client.cancel()
    assert ok, message
    result = client.wait_result(goal_id, 10.0)
    assert result is not None and result["code"] == interface.CANCELED, result
    assert result["tag"] == goal["tag"] and result["start_time_s"] == goal["start_time_s"]


def test_stage_move_does_not_exit_0_on_a_forged_success(stage):
    from std_msgs.msg import String
    goals, probe = stage["goals"], stage["probe"]
    count = len(goals)
    move = subprocess.Popen(
        [bin_path("stage-move"), "2e-6", "--set", "dwell=100", "--set", "goal_timeout=200",
         "--wait", "--timeout", "8"], env=ros_env(stage["domain"]), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        assert probe.spin_until(lambda: any(g["tag"].startswith("stage_move-") for g in goals[count:]),
                                30.0), "stage-move's goal was not announced"
        goal = next(g for g in goals[count:] if g["tag"].startswith("stage_move-"))
        forger = _forge(stage, interface.RESULT)
        forger.publish(String(data=_forged_success(goal)))
        out, err = move.communicate(timeout=60)
    finally:
        if move.poll() is None:
            move.kill()
    assert move.returncode == 1, (out, err)
    assert "possibly forged" in err and "SUCCEEDED" not in out, (out, err)
    _retire(stage, forger)
    assert stage["client"].cancel()[0]


def test_a_string_with_a_nul_is_not_sent(stage):
    client = stage["client"]
    count = len(stage["goals"])
    answer = client.request_move(1.0e-6, strategy="pid\x00; kp=1e308")
    assert not answer.accepted and "NUL" in answer.reason and "strategy" in answer.reason
    stage["probe"].spin_until(lambda: False, 0.5)
    assert len(stage["goals"]) == count  # nothing was started


def test_malformed_messages_on_every_topic_never_crash_the_client(stage):
    client = stage["client"]
    junk = ["not json", "[1, 2]", "null", '{"goal_id": "abc"}', '{"goal_id": 1e400}',
            '{"goal_id": null, "code": "SUCCEEDED"}', '{"goal_id": 7, "time_s": "x", "error_m": 1}',
            "[" * 5000, '{"goal_id": 7, "tag": 5, "code": "SUCCEEDED", "message": "", "end_time_s": 1}']
    from std_msgs.msg import String
    publishers = [_forge(stage, interface.GOAL), _forge(stage, interface.RESULT),
                  _forge(stage, interface.FEEDBACK, interface.stream_qos())]
    before = len(client.rejected)
    for publisher in publishers:
        for text in junk:
            publisher.publish(String(data=text))
    assert client.spin_until(lambda: len(client.rejected) >= before + len(junk), 10.0)
    _retire(stage, *publishers)
    answer = client.request_move(0.0, strategy="reset_pid", alpha=1.0, dwell=0.5, goal_timeout=10.0)
    assert answer.accepted and answer.goal_id is not None, answer.reason
    result = client.wait_result(answer.goal_id, 120.0)
    assert result is not None and result["code"] in (interface.SUCCEEDED, interface.TIMEOUT), result


def test_two_stage_moves_started_together_both_see_their_goal(stage):
    """Two stage-move processes at once: the later request preempts the earlier, and each
    process follows its own goal to its result (two rounds, the second from a moved stage)."""
    env = ros_env(stage["domain"])
    for round_ in range(2):
        moves = [subprocess.Popen([bin_path("stage-move"), str(target), "--set", "dwell=0.2",
                                   "--set", "goal_timeout=5", "--wait", "--timeout", "60"],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for target in (1.0e-6 * (round_ + 1), 1.5e-6 * (round_ + 1))]
        outputs = [move.communicate(timeout=120) for move in moves]
        for out, err in outputs:
            lines = out.strip().splitlines()
            assert lines and lines[0].startswith("accepted goal"), (out, err)
            assert any(line.startswith("goal ") for line in lines), (out, err)  # and its result


def test_a_forged_result_naming_the_next_goal_id_does_not_stop_that_goal(stage):
    """The plant follows move/result too: a result that names a goal id before that goal
    exists (no start time, or another one) must not close the move when it comes."""
    from std_msgs.msg import String
    client = stage["client"]
    client.spin_until(lambda: False, 1.0)   # take every announcement so far
    next_id = max(goal["goal_id"] for goal in client.goals.values()) + 1
    publisher = _forge(stage, interface.RESULT)
    assert stage["probe"].spin_until(lambda: publisher.get_subscription_count() >= 2, 10.0)  # + plant
    for forged in ({"goal_id": next_id, "tag": "", "code": interface.SUCCEEDED, "message": "",
                    "end_time_s": 1.0},
                   {"goal_id": next_id, "tag": "", "code": interface.SUCCEEDED, "message": "",
                    "start_time_s": 0.0, "end_time_s": 1.0}):
        publisher.publish(String(data=json.dumps(forged)))
    stage["probe"].spin_until(lambda: False, 0.5)   # let them reach the plant
    _retire(stage, publisher)
    answer = client.request_move(0.5e-6, strategy="reset_pid", alpha=1.0, dwell=0.2, goal_timeout=5.0)
    assert answer.accepted and answer.goal_id == next_id, answer
    result = client.wait_result(answer.goal_id, 60.0)
    assert result is not None and result["code"] in (interface.SUCCEEDED, interface.TIMEOUT), result


#: stage-move's wait for the controller's answer in the test below (s); the plant is held
#: still for longer, so the goal cannot be announced within it
ANSWER_WINDOW_S = 1.0


def test_stage_move_waits_for_a_goal_that_a_paused_plant_starts_late(stage):
    """Issue 22.6: a goal is announced with its first sample; a plant frozen (SIGSTOP) while a
    move runs holds the preempting goal back for longer than the answer window, and the goal
    still SUCCEEDS: stage-move waits for the announcement within --timeout and says so."""
    import os
    import signal
    client = stage["client"]
    running = _long_move(client, 2.0e-6)
    plant = stage["processes"][interface.PLANT_NODE]
    move = None
    os.kill(plant.pid, signal.SIGSTOP)
    try:
        move = subprocess.Popen([bin_path("stage-move"), "1e-6", "--set", "dwell=0.2",
                                 "--answer-timeout", str(ANSWER_WINDOW_S), "--wait", "--timeout", "90"],
                                env=ros_env(stage["domain"]), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        # accepted: the running move is preempted at once, the new goal waits for a sample
        assert client.spin_until(lambda: running in client.results or move.poll() is not None, 60.0)
        assert move.poll() is None and client.results[running]["code"] == interface.PREEMPTED, (
            client.results.get(running), move.poll() is None or move.communicate())
        assert not client.spin_until(lambda: move.poll() is not None, ANSWER_WINDOW_S + 2.0)
        announced = [g for g in client.goals.values() if g["goal_id"] > running]
        assert announced == [], announced   # the plant still stands: no first sample yet
        os.kill(plant.pid, signal.SIGCONT)
        out, err = move.communicate(timeout=90)
    finally:
        os.kill(plant.pid, signal.SIGCONT)
        if move is not None and move.poll() is None:
            move.kill()
            move.communicate()
    if move.returncode != 0:   # what each node says of itself (a stall names what it waits for)
        client.spin_until(lambda: False, 2.5)
    assert move.returncode == 0, (out, err, stage["statuses"].latest)
    # stdout holds stage-move's lines only: Fast DDS logs to stderr in the tests
    # (fastdds_discovery.xml; its "[RTPS_TRANSPORT_SHM Error] Failed init_port" came first once)
    assert out.startswith("accepted goal") and "SUCCEEDED" in out, (out, err)


def test_a_restarted_controller_counts_goals_from_one_and_its_moves_run(stage):
    """A controller restarted under a running plant starts its goal ids at 1 again: the plant
    and a client that lived through the restart take them as new goals."""
    from stage_control.nodes import bringup
    from ros_helpers import start
    client, processes = stage["client"], stage["processes"]
    assert 1 in client.results   # goal 1 of the first controller ended earlier in this module
    stop(processes[interface.CONTROLLER_NODE])
    processes[interface.CONTROLLER_NODE] = start(bringup.node_command(
        dict(bringup.NODES)[interface.CONTROLLER_NODE], NS, bringup.resolve_config("nano_stage"), []),
        stage["domain"])
    assert client.spin_until(lambda: client._matched() and not client._sender_problem(interface.RESULT),
                             30.0), "restarted controller not seen"
    for target in (0.8e-6, 1.2e-6):
        answer = client.request_move(target, strategy="reset_pid", alpha=1.0, dwell=0.2,
                                     goal_timeout=5.0, timeout=30.0)
        assert answer.accepted and answer.goal_id is not None, answer.reason
        result = client.wait_result(answer.goal_id, 60.0)
        assert result is not None and result["setpoint_m"] == target, result
        assert result["code"] in (interface.SUCCEEDED, interface.TIMEOUT), result
    assert answer.goal_id == 2 and not client.conflicts
