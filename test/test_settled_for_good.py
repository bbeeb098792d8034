"""Both criteria of a move: in position once (first held entry) and settled for good (never left again).

The signals are built by hand, so the expected instants are known without the
code under test; the simulated and the node runs are checked against their own
raw samples.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop
from stage_control import interface
from stage_control.goal import BandWatch, MoveGoal
from stage_control.metrics import compute_metrics, in_position_time
from stage_control.reference import make_reference
from stage_control.simulation import build_scenario, simulate

BAND, DWELL, TS = 1.0e-8, 0.5, 1.0e-3


def hand_made_error(leaves_at: float, returns_at: float | None, end: float = 10.0):
    """100 nm off until 2 s, 2 nm off until ``leaves_at``, 30 nm off until ``returns_at``, then 1 nm."""
    time = np.arange(round(end / TS) + 1) * TS
    error = np.full(time.shape, 1.0e-7)
    error[time >= 2.0] = 2.0e-9
    error[time >= leaves_at] = 3.0e-8
    if returns_at is not None:
        error[time >= returns_at] = 1.0e-9
    return time, error


def test_a_run_that_enters_and_later_leaves_is_in_position_but_not_settled():
    time, error = hand_made_error(leaves_at=5.0, returns_at=None)
    metrics = compute_metrics(time, error, 0.0, -1.0e-6, 0.0, band=BAND, dwell=DWELL)
    assert metrics.in_position_s == pytest.approx(2.0)
    assert metrics.settled_at_s is None and metrics.settling_time_s is None
    assert not metrics.settled


def test_a_run_that_comes_back_to_stay_is_settled_at_its_last_entry():
    time, error = hand_made_error(leaves_at=5.0, returns_at=7.0)
    metrics = compute_metrics(time, error, 0.0, -1.0e-6, 1.0, band=BAND, dwell=DWELL)
    assert metrics.in_position_s == pytest.approx(2.0 - 1.0)
    assert metrics.settled_at_s == pytest.approx(7.0)
    assert metrics.settling_time_s == pytest.approx(7.0 - 1.0)


def test_a_stay_shorter_than_the_dwell_is_not_in_position():
    time, error = hand_made_error(leaves_at=2.3, returns_at=None)
    assert in_position_time(time, error, 0.0, BAND, DWELL) is None


def test_in_position_is_the_instant_a_move_succeeds_minus_the_dwell():
    time, error = hand_made_error(leaves_at=5.0, returns_at=7.0)
    goal = MoveGoal(goal_id=3, setpoint=0.0, start=-1.0e-6, strategy="pid",
                    reference=make_reference("step", -1.0e-6, 0.0), start_time=0.0, band=BAND,
                    dwell=DWELL, timeout=100.0, sample_time=TS)
    succeeded_at = next(t for t, e in zip(time, error)
                        if goal.update(float(t), float(e), 0.0, 0, 0) == interface.SUCCEEDED)
    assert succeeded_at - DWELL == pytest.approx(in_position_time(time, error, 0.0, BAND, DWELL))
    result = goal.result(interface.SUCCEEDED, "in position")
    assert result["in_position_s"] == pytest.approx(2.0) and result["settled_at_s"] == pytest.approx(2.0)


def test_the_band_watch_reports_every_exit_after_the_result():
    time, error = hand_made_error(leaves_at=5.0, returns_at=7.0)
    error[time >= 8.0] = -2.0e-8
    watch = BandWatch(goal_id=4, setpoint=0.0, band=BAND)
    events = [event for t, e in zip(time, error) if t >= 2.5
              for event in [watch.update(float(t), float(e))] if event is not None]
    assert [(e["kind"], e["goal_id"], e["exits"]) for e in events] == [("left_band", 4, 1),
                                                                      ("left_band", 4, 2)]
    assert [e["time_s"] for e in events] == pytest.approx([5.0, 8.0])
    assert events[1]["error_m"] == pytest.approx(-2.0e-8)


def test_nano_stage_pid_is_in_position_once_and_hunts_for_120_s():
    trace = simulate(build_scenario("nano_stage", "pid"))
    metrics = trace.metrics()
    assert metrics.in_position_s is not None and metrics.settled_at_s is None
    after = trace.time >= metrics.in_position_s + trace.scenario.dwell
    assert np.any(np.abs(trace.error[after]) > trace.scenario.band)   # it did leave the band


def test_the_controller_node_publishes_left_band_after_a_succeeded_move():
    """A PID move with a 2 ms dwell is in position on its way through the band and overshoots it.

    The demo's setup keeps the lockstep clock running after the result (band_watch_time)."""
    domain = fresh_domain()
    bringup = start([bin_path("stage-bringup"), "nano_stage_demo", "--no-record"], domain)
    probe = RosProbe(domain)
    try:
        from std_msgs.msg import String
        from stage_control.nodes.client import StageClient
        events = []
        probe.node.create_subscription(String, f"/stage/{interface.CONTROLLER_EVENTS}",
                                       lambda m: events.append(json.loads(m.data)), 1000)
        client = StageClient(probe.node, executor=probe.executor)
        assert client.wait_for_server(60.0)
        answer = client.request_move(1.0e-6, strategy="pid", band=BAND, dwell=0.002, goal_timeout=10.0)
        assert answer.accepted, answer.reason
        result = client.wait_result(answer.goal_id, 120.0)
        assert result is not None and result["code"] == interface.SUCCEEDED, result
        assert result["in_position_s"] is not None
        assert probe.spin_until(lambda: any(e["kind"] == "left_band" for e in events), 60.0), events
        left = next(e for e in events if e["kind"] == "left_band")
        assert left["goal_id"] == answer.goal_id and left["exits"] == 1
        assert left["time_s"] > result["end_time_s"]
        assert abs(left["error_m"]) > BAND
    finally:
        probe.close()
        code, _, err = stop(bringup)
        assert code == 0, err
