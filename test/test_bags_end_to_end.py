"""Recorded settling runs, end to end: real nodes, real recorder process, real bags."""
from __future__ import annotations

import dataclasses
import signal

import numpy as np
import pytest

from ros_helpers import (fresh_domain, recording_client, start_composed, start_nodes, stop,
                         stop_all, wait_until)
from stage_control import interface
from stage_control.bags import analysis
from stage_control.simulation import build_scenario, simulate


def test_analysis_of_a_recorded_run_equals_the_in_process_simulation(tmp_path):
    domain = fresh_domain()
    stage = start_composed(domain, record_dir=tmp_path / "bags")
    probe, client = recording_client(domain, "bag_test_client")
    try:
        scenario = build_scenario("nano_stage", "reset_pid", alpha=1.0)
        answer = client.request_move(scenario.target, **scenario.controller.as_dict(),
                                     band=scenario.band, dwell=scenario.dwell, goal_timeout=30.0)
        assert answer.accepted, answer.reason
        result = client.wait_result(answer.goal_id, 120.0)
        assert result["code"] == interface.SUCCEEDED
    finally:
        probe.close()
        code, _, err = stop(stage)
    assert code == 0, err
    runs = analysis.load_runs([tmp_path / "bags"])
    assert [run.goal_id for run in runs] == [answer.goal_id]
    run = runs[0]
    expected_samples = round(result["end_time_s"] / scenario.sample_time) + 1
    assert len(run.state["time"]) == expected_samples
    assert result["states_published"] == expected_samples and run.lost_states == 0
    recorded = run.metrics()
    simulated = simulate(dataclasses.replace(scenario, duration=result["end_time_s"])).metrics()
    for name in ("settled", "settling_time_s", "resets", "stick_phases", "limit_cycle"):
        assert getattr(recorded, name) == getattr(simulated, name), name
    for name in ("final_error_m", "overshoot_m", "stick_time_s", "peak_force_n"):
        assert getattr(recorded, name) == pytest.approx(getattr(simulated, name), abs=1e-12), name
    summary = run.summary()
    assert summary["strategy"] == "reset_pid" and summary["code"] == interface.SUCCEEDED
    assert summary["preset"] == "nano_stage"


def test_killing_the_recorder_and_the_plant_mid_run_leaves_a_readable_bag(tmp_path):
    domain = fresh_domain()
    nodes = start_nodes(domain, record_dir=tmp_path / "bags")
    probe, client = recording_client(domain, "bag_test_client")
    try:
        answer = client.request_move(1.0e-6, strategy="pid", goal_timeout=60.0)
        assert answer.accepted, answer.reason
        # let a few seconds of stage time (several closed segments) pass
        assert client.spin_until(
            lambda: any(f["goal_id"] == answer.goal_id and f["time_s"] > 3.0 for f in client.feedback),
            120.0)
        for name in (interface.RECORDER_NODE, interface.PLANT_NODE):
            nodes[name].send_signal(signal.SIGKILL)
        assert wait_until(lambda: all(nodes[n].poll() is not None
                                      for n in (interface.RECORDER_NODE, interface.PLANT_NODE)), 10.0)
    finally:
        probe.close()
        stop_all(nodes)
    runs = analysis.load_runs([tmp_path / "bags"])
    assert len(runs) == 1 and runs[0].result is None  # the result was never recorded
    time = runs[0].state["time"]
    assert len(time) > 1000
    assert np.all(np.diff(time) > 0)
    assert runs[0].goal["strategy"] == "pid"
