"""The composed stage: plant, encoders and controller in one stage_container process.

Real processes as a user starts them (``stage-bringup``, whose default is
``--compose``, and ``stage_container``), each on its own domain.  What the
separate-process stage guarantees must hold here too: lockstep equals the
in-process simulation (recorded in a real bag), a failing node is named and
ends the bring-up non-zero, SIGTERM shuts down cleanly with readable bags.
"""
from __future__ import annotations

import dataclasses
import os
import signal
import sys
from pathlib import Path

import numpy as np

from ros_helpers import bin_path, fresh_domain, recording_client, start, stop, wait_until
from stage_control import interface
from stage_control.bags import analysis
from stage_control.nodes import bringup
from stage_control.simulation import build_scenario, simulate

TEST_DIR = str(Path(__file__).resolve().parent)


def test_composed_lockstep_run_in_a_bag_equals_the_in_process_simulation(tmp_path):
    domain = fresh_domain()
    stage = start([bin_path("stage-bringup"), "--record-dir", str(tmp_path / "bags")], domain)
    probe, client = recording_client(domain, "compose_test_client")
    try:
        scenario = build_scenario("nano_stage", "reset_pid", alpha=1.0)
        answer = client.request_move(scenario.target, **scenario.controller.as_dict(),
                                     band=scenario.band, dwell=scenario.dwell, goal_timeout=30.0)
        assert answer.accepted, answer.reason
        result = client.wait_result(answer.goal_id, 120.0)
        assert result is not None and result["code"] == interface.SUCCEEDED, result
    finally:
        probe.close()
        code, out, err = stop(stage, signal.SIGTERM, timeout=30.0)  # recorder drained, bags closed
    assert code == 0, err
    assert "composed in one process" in out, out
    runs = analysis.load_runs([tmp_path / "bags"])
    assert [run.goal_id for run in runs] == [answer.goal_id]
    run = runs[0]
    trace = simulate(dataclasses.replace(scenario, duration=result["end_time_s"]))
    samples = np.rint(run.true_state.time / scenario.sample_time).astype(int)
    assert set(range(len(trace.time))) <= set(samples), "the bag misses plant samples"
    inside = samples < len(trace.time)  # the state after the last command may be in the bag too
    error = np.abs(run.true_state.position[inside] - trace.positions[samples[inside]])
    assert np.max(error) <= 1e-12
    assert len(run.state["time"]) == len(trace.time)
    assert np.max(np.abs(run.state["force"] - trace.force)) <= 1e-9  # N, same commands
    assert run.summary()["code"] == interface.SUCCEEDED


def test_a_failing_composed_node_is_named_and_ends_the_bringup_non_zero():
    domain = fresh_domain()
    stage = start([bin_path("stage-bringup"), "--no-record",
                   "--component", "faulty_components:RaisingNode"], domain, PYTHONPATH=TEST_DIR)
    try:
        assert wait_until(lambda: stage.poll() is not None, 60.0), "the failure was not noticed"
    finally:
        code, out, err = stop(stage, signal.SIGKILL)
    assert code == 1, err
    assert "node faulty (in stage_container" in err, err
    assert "a composed callback failed on purpose" in err, err


def test_the_withdrawn_tick_thread_is_refused_by_name_at_start():
    """tick_source: thread (a thread that woke the events executor, which can deadlock it) is gone;
    asking for it ends the start with status 2 and the allowed value named."""
    params = bringup.resolve_config("nano_stage_realtime")
    command = [bin_path("stage_container"), "--nodes", "plant",
               "--ros-args", "-r", "__ns:=/stage", "--params-file", str(params), "-p", "tick_source:=thread"]
    container = start(command, fresh_domain())
    try:
        assert wait_until(lambda: container.poll() is not None, 60.0), "the withdrawn source was taken"
    finally:
        code, out, err = stop(container, signal.SIGKILL)
    assert code == 2, err
    assert "tick_source" in err and "timer" in err, err


def test_container_refuses_an_unknown_node_naming_the_allowed_ones():
    import subprocess
    done = subprocess.run([bin_path("stage_container"), "--nodes", "plant,gripper"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "gripper" in done.stderr and "carriage_encoder" in done.stderr, done.stderr


def test_bringup_refuses_a_component_without_compose():
    import subprocess
    done = subprocess.run([bin_path("stage-bringup"), "--no-compose", "--component", "x:y"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--compose" in done.stderr, done.stderr


def test_the_container_ends_when_the_bringup_is_killed():
    import os
    from test_node_faults import _alive, _children
    stage = start([bin_path("stage-bringup"), "--no-record"], fresh_domain())
    children = {}
    try:
        # a child shows the bring-up's command line until it has exec'd: wait for the container's
        assert wait_until(lambda: children.update(_children(stage.pid)) or any(
            "stage_control.nodes.container" in cmdline for cmdline in children.values()), 30.0), children
        os.kill(stage.pid, signal.SIGKILL)
        assert wait_until(lambda: not any(_alive(pid) for pid in children), 15.0), \
            "the container outlived its bring-up"
    finally:
        stop(stage, signal.SIGKILL)
        for pid in children:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_the_bringup_stops_its_nodes_when_its_parent_dies_without_forwarding_a_signal():
    """As under ``ros2 run``, whose SIGTERM is not passed on: the parent dies, the bring-up follows."""
    import os
    from test_node_faults import _alive, _children
    parent_code = ("import subprocess, sys, time; child = subprocess.Popen(sys.argv[1:]); "
                   "print(child.pid, flush=True); time.sleep(600)")
    parent = start([sys.executable, "-c", parent_code, bin_path("stage-bringup"), "--no-record"],
                   fresh_domain())
    bringup_pid = int(parent.stdout.readline())
    children = {}
    try:
        assert wait_until(lambda: children.update(_children(bringup_pid)) or any(
            "stage_control.nodes.container" in cmdline for cmdline in children.values()), 30.0), children
        os.kill(parent.pid, signal.SIGKILL)   # no signal reaches the bring-up
        assert wait_until(lambda: not _alive(bringup_pid), 25.0), "the bring-up outlived its parent"
        assert wait_until(lambda: not any(_alive(pid) for pid in children), 15.0), \
            "a node outlived the bring-up"
    finally:
        stop(parent, signal.SIGKILL)
        for pid in [bringup_pid, *children]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


#: a parent that starts the command after ``--`` and prints its pid (then is killed by the test)
PARENT = """
import subprocess, sys, time
print(subprocess.Popen(sys.argv[1:]).pid, flush=True)
time.sleep(300)
"""


def _running(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def test_a_container_started_by_launch_stops_when_launch_dies_of_a_sigterm():
    # `ros2 launch` ends at once on SIGTERM and leaves what it started running; the launch file
    # therefore starts every node with STOP_WITH_PARENT set.  Without it (the control case) the
    # container outlives its parent.
    import subprocess
    from ros_helpers import RosProbe, ros_env
    from stage_control.nodes.base import STOP_WITH_PARENT_ENV
    domain = fresh_domain()
    probe = RosProbe(domain, "ownership_probe")
    children = {}
    try:
        for owned, namespace in ((True, "/owned"), (False, "/orphan")):
            env = ros_env(domain, **{STOP_WITH_PARENT_ENV: "1" if owned else "0"})
            parent = subprocess.Popen([sys.executable, "-c", PARENT, bin_path("stage_container"),
                                       "--nodes", "plant", "--ros-args", "-r", f"__ns:={namespace}"],
                                      env=env, stdout=subprocess.PIPE, text=True)
            children[owned] = int(parent.stdout.readline())
            assert probe.spin_until(lambda: ("plant", namespace) in
                                    probe.node.get_node_names_and_namespaces(), 30.0)
            parent.kill()
            parent.wait(10.0)
        assert wait_until(lambda: not _running(children[True]), 15.0), "the owned container runs on"
        assert _running(children[False]), "the control case should outlive its parent"
    finally:
        probe.close()
        for pid in children.values():
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
