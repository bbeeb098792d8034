"""The shipped 1 kHz hardware setups end to end, as a user runs them, against the lockstep simulation.

``stage-target-emulator --lockstep`` (the nano stage behind UDP at 1 kHz, each sample waiting
for the command that answers the one before) and ``stage-bringup nano_stage_bridge`` (the
bridge and the controller composed in one process, the topic loop) or ``nano_stage_servo_1khz``
(the same with the law in the bridge's servo loop), the recorder beside them.  A 1 um reset-PID
move is commanded through the setpoint service; it settles and its bag holds the goal, and its
settling time, resets and overshoot are those of the in-process lockstep simulation of the same
preset (within one sample period and 1 nm).  The emulator's waiting takes this machine's delays
out of the comparison, which tests the whole chain (datagrams, bridge, controller, recorder,
bag); whether the loop holds 1 kHz in real time is measured by ``bench/bridge.py`` (on this
shared machine most realtime runs had commands that came after the next sample).

The emulator and the nodes run at SCHED_FIFO, as a real target and the shipped config do; a
machine that refuses SCHED_FIFO cannot hold a 1 kHz loop for sure, and the test says so.
"""
from __future__ import annotations

import dataclasses
import os

import pytest

from bridge_helpers import bridged_stage
from ros_helpers import wait_until
from stage_control import interface
from test_realtime_scheduling import fifo_allowed

NS = f"/bridge_loop_{os.getpid()}"
TARGET_M = 1.0e-6
SAMPLE_TIME_S = 1.0e-3


@pytest.fixture(scope="module", params=["nano_stage_bridge", "nano_stage_servo_1khz"])
def bridged_move(request, tmp_path_factory):
    """One move through a shipped setup: its result, the bag folder, the emulator's reports and
    the bridge's diagnostics after it."""
    if not fifo_allowed(50):
        pytest.skip("SCHED_FIFO is refused here: a 1 kHz loop cannot be held on this machine")
    folder = tmp_path_factory.mktemp("bridge_loop")
    with bridged_stage(folder, request.param, NS, "bridge_loop_probe",
                       ("--lockstep", "--realtime-priority", "45", "--watchdog-periods", "200"),
                       100) as stage:
        client, emulator = stage.client, stage.emulator
        before = emulator.latest()
        for _ in range(3):
            # a machine stall that faulted the controller on a silent encoder before the move (169
            # ms once, in a slow full run) is not the move's doing: cleared, the stage at rest
            answer = client.request_move(TARGET_M, timeout=30.0)
            if answer.accepted or "encoder silent" not in answer.reason:
                break
            assert client.cancel()[0]
        assert answer.accepted, answer.reason
        result = client.wait_result(answer.goal_id, 60.0)
        after = emulator.latest()
        if result is not None:   # the recorder, a process of its own, may be behind: wait for it
            wait_until(lambda: _results_recorded(folder / "bags") >= 1, 30.0)
        diagnostics = stage.next_bridge_values()
    code, _, err = stage.exit
    assert code == 0, err
    return {"result": result, "bags": folder / "bags", "before": before, "after": after,
            "diagnostics": diagnostics}


def _results_recorded(bags) -> int:
    """move/result messages in the closed segments of the bags under ``bags``."""
    from test_recorder import topic_count
    return sum(topic_count(bag, interface.RESULT) for bag in bags.glob("*") if bag.is_dir())


def test_a_bridged_move_settles_and_its_bag_holds_the_goal(bridged_move):
    from stage_control.bags import analysis
    result = bridged_move["result"]
    assert result is not None and result["code"] == interface.SUCCEEDED, result
    runs = analysis.load_runs(sorted(analysis.bag_folders([bridged_move["bags"]])), true_state=False)
    assert [run.goal_id for run in runs] == [result["goal_id"]], [run.bag for run in runs]
    assert runs[0].code == interface.SUCCEEDED and runs[0].summary()["samples"] > 0
    # every controller state the goal published is in its bag, or the bag names the missing ones
    assert len(runs[0].state["time"]) + runs[0].lost_states == result["states_published"], (
        len(runs[0].state["time"]), runs[0].lost_states, result["states_published"])


def test_a_bridged_move_that_held_its_rate_settles_as_the_lockstep_simulation(bridged_move):
    """Equal to the lockstep run: every command reached the target before its next sample (the
    emulator counts the others, ``commands_late``: only a host stalled for longer than the
    emulator's answer timeout makes one, and the run is then reported instead of compared)."""
    from stage_control.simulation import build_scenario, simulate
    from stage_sim.presets import get_preset
    result, before, after = bridged_move["result"], bridged_move["before"], bridged_move["after"]
    late = after["commands_late"] - before["commands_late"]
    applied = after["commands_applied"] - before["commands_applied"]
    # a sample whose command never came (lost, or later than the emulator's answer timeout)
    # was held one period longer: late as well
    late += after.get("answer_timeouts", 0) - before.get("answer_timeouts", 0)
    if late:
        pytest.skip(f"{late} of {applied} commands of the move came after the target's next "
                    "sample or not at all: the host stalled past the emulator's answer timeout (load "
                    f"{os.getloadavg()[0]:.1f}), so the run is not the lockstep one")
    if int(bridged_move["diagnostics"].get("programs_late", 0)):   # servo loop only
        pytest.skip(f"the move's reference reached the servo loop "
                    f"{bridged_move['diagnostics'].get('program_delay_samples')} samples after its "
                    f"first sample (load {os.getloadavg()[0]:.1f}): the goal's times count from a "
                    "sample the stage did not move at")
    scenario = build_scenario(get_preset("nano_stage"), "reset_pid", alpha=1.0, target=TARGET_M)
    # the goal's metrics are those of its own samples, up to its result (the simulation of 5 s
    # resets twice more after the move is in position)
    window = result["end_time_s"] - result["start_time_s"]
    simulated = simulate(dataclasses.replace(scenario, duration=window)).metrics()
    assert result["resets"] == simulated.resets, (result, simulated)
    assert result["in_position_s"] == pytest.approx(simulated.in_position_s, abs=SAMPLE_TIME_S), (
        result, simulated)
    assert result["settling_time_s"] == pytest.approx(simulated.settling_time_s, abs=SAMPLE_TIME_S), (
        result, simulated)
    assert result["overshoot_m"] == pytest.approx(simulated.overshoot_m, abs=1.0e-9), (
        result, simulated)
