"""The stage as users drive it: real node processes, the bring-up, the client and stage-move.

One bring-up (simulated nano stage, lockstep, no recorder) serves the tests of
this module on its own domain.
"""
from __future__ import annotations

import dataclasses
import json
import math
import subprocess

import numpy as np
import pytest

from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop, wait_until
from stage_control import interface
from stage_control.simulation import build_scenario, simulate

@pytest.fixture(scope="module")
def stage():
    domain = fresh_domain()
    # one process per node (the composed stage has its own tests, test_compose.py)
    bringup = start([bin_path("stage-bringup"), "--no-record", "--no-compose"], domain)
    probe = RosProbe(domain)
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from stage_control.nodes.client import StageClient
    states: dict[int, list[float]] = {}
    # the reader's history holds a whole move (1 ms samples): DDS queues the states while
    # the test's executor lags behind the lockstep loop on a loaded machine
    deep = QoSProfile(depth=20000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    probe.node.create_subscription(
        JointState, f"/stage/{interface.TRUE_STATE}",
        lambda m: states.__setitem__(round((m.header.stamp.sec + m.header.stamp.nanosec * 1e-9) / 1e-3),
                                     list(m.position)), deep)
    client = StageClient(probe.node, executor=probe.executor)
    assert client.wait_for_server(30.0), stop(bringup)
    # the plant re-sends its state while idle: the first one received proves the match
    assert probe.spin_until(lambda: states, 30.0)
    assert wait_until(lambda: bringup.poll() is None, 1.0)
    yield {"client": client, "states": states,
           "probe": probe, "bringup": bringup, "domain": domain}
    probe.close()
    code, out, err = stop(bringup)
    assert code == 0, err


def _move(stage, target, timeout=120.0, **settings):
    answer = stage["client"].request_move(target, **settings)
    assert answer.accepted, answer.reason
    result = stage["client"].wait_result(answer.goal_id, timeout)
    assert result is not None, f"no result for goal {answer.goal_id}"
    return answer.goal_id, result


def test_lockstep_run_reproduces_the_in_process_simulation(stage):
    scenario = build_scenario("nano_stage", "reset_pid", alpha=1.0)
    goal_id, result = _move(stage, scenario.target, **scenario.controller.as_dict(),
                            band=scenario.band, dwell=scenario.dwell, goal_timeout=30.0)
    assert result["code"] == interface.SUCCEEDED, result
    trace = simulate(dataclasses.replace(scenario, duration=result["end_time_s"]))
    expected = trace.metrics()
    assert result["settling_time_s"] == pytest.approx(expected.settling_time_s, abs=1e-12)
    assert result["resets"] == expected.resets > 0
    assert result["final_error_m"] == pytest.approx(expected.final_error_m, abs=1e-15)
    states = stage["states"]
    stage["probe"].spin_until(lambda: all(k in states for k in range(len(trace.time))), 10.0)
    samples = [k for k in range(len(trace.time)) if k in states]
    assert len(samples) >= 0.9 * len(trace.time)  # a slow test probe may miss a few (keep-last)
    assert len(trace.time) - 1 in samples
    ros = np.array([states[k][:2] for k in samples])
    assert np.max(np.abs(ros - trace.positions[samples])) <= 1e-12


def test_every_strategy_runs_through_the_client(stage):
    codes = {}
    # 2 um steps up and down in turn; goal time-outs in stage seconds: the linear laws hunt on
    # the nano stage and end in TIMEOUT whatever its length, reset PID (alpha = 1) settles in 2 s
    for strategy, target, timeout, extra in (
            ("reset_pid", 2.0e-6, 3.0, {"alpha": 1.0}), ("pd", 0.0, 1.0, {}), ("pid", 2.0e-6, 1.0, {}),
            ("switched", 0.0, 1.0, {"pd_kp": 1.0e7, "pd_kd": 2.0e3}),
            ("damped_reset", 2.0e-6, 1.0, {"alpha": 1.0, "kd_motor": 2.0e3})):
        _, result = _move(stage, target, strategy=strategy, goal_timeout=timeout, **extra)
        assert result["strategy"] == strategy
        assert {"settling_time_s", "final_error_m", "overshoot_m", "resets"} <= set(result), result
        codes[strategy] = result["code"]
    _move(stage, 0.0, strategy="reset_pid", alpha=1.0, goal_timeout=3.0)
    assert codes["reset_pid"] == interface.SUCCEEDED
    assert set(codes.values()) <= {interface.SUCCEEDED, interface.TIMEOUT}


def test_feedback_arrives_at_ten_hertz_of_stage_time_or_faster(stage):
    client = stage["client"]
    client.feedback.clear()
    goal_id, result = _move(stage, 3.0e-6, strategy="reset_pid", alpha=1.0, goal_timeout=10.0)
    times = [f["time_s"] for f in client.feedback if f["goal_id"] == goal_id]
    assert len(times) >= 10
    assert max(np.diff(times)) <= 0.1 + 1e-9
    assert {f["phase"] for f in client.feedback if f["goal_id"] == goal_id} >= {"settling"}


@pytest.mark.parametrize("settings, words", [
    ({"target": math.nan}, ["setpoint", "-0.02", "0.02"]),
    ({"target": 0.5}, ["setpoint", "-0.02", "0.02"]),
    ({"target": 1e-6, "strategy": "fuzzy"}, ["strategy", "reset_pid"]),
    ({"target": 1e-6, "alpha": 1.5}, ["alpha", "1.0"]),
    ({"target": 1e-6, "eta2": -1.0}, ["eta2"]),
    ({"target": 1e-6, "strategy": "pid", "kd": 1.0}, ["Assumption 1", "ki"]),
])
def test_bad_requests_are_refused_with_a_reason_and_change_nothing(stage, settings, words):
    client = stage["client"]
    target = settings.pop("target")
    answer = client.request_move(target, **settings)
    assert not answer.accepted
    for word in words:
        assert word in answer.reason, answer.reason
    # the nodes keep running and the last good settings still work
    _, result = _move(stage, 0.0, strategy="reset_pid", alpha=1.0, goal_timeout=5.0)
    assert result["code"] in (interface.SUCCEEDED, interface.TIMEOUT)
    assert stage["bringup"].poll() is None


def test_a_new_goal_preempts_and_cancel_cancels(stage):
    client = stage["client"]
    first = client.request_move(5.0e-6, strategy="pid", goal_timeout=60.0)
    assert first.accepted
    assert client.spin_until(lambda: any(f["goal_id"] == first.goal_id for f in client.feedback), 20)
    # gains alone may not change during a move
    from rcl_interfaces.srv import SetParametersAtomically
    from rclpy.parameter import Parameter
    service = client._parameters
    future = service.call_async(SetParametersAtomically.Request(
        parameters=[Parameter("alpha", value=0.5).to_parameter_msg()]))
    assert client.spin_until(future.done, 10)
    assert not future.result().result.successful
    assert "during move" in future.result().result.reason
    second = client.request_move(6.0e-6, strategy="pid", goal_timeout=60.0)
    assert second.accepted
    assert client.wait_result(first.goal_id, 20)["code"] == interface.PREEMPTED
    ok, message = client.cancel()
    assert ok, message
    assert client.wait_result(second.goal_id, 20)["code"] == interface.CANCELED
    ok, message = client.cancel()
    assert not ok and "no move" in message


def test_stage_move_cli_exit_codes(stage):
    from ros_helpers import ros_env
    # three users at once: a refused request does not disturb the move that runs
    processes = [subprocess.Popen([bin_path("stage-move"), *args], env=ros_env(stage["domain"]),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for args in (("1e-6", "--strategy", "reset_pid", "--alpha", "1", "--wait", "--json"),
                              ("1.0",), ("1e-6", "--alpha", "2"))]
    outputs = [process.communicate(timeout=120) for process in processes]
    (done, out, err), (refused, refused_out, _), (bad, _, bad_err) = [
        (process.returncode, *output) for process, output in zip(processes, outputs)]
    assert done == 0, err
    assert json.loads(out.strip().splitlines()[-1])["code"] == interface.SUCCEEDED
    assert refused == 1 and "setpoint" in refused_out
    assert bad == 2 and "--alpha" in bad_err and "[0, 1]" in bad_err
