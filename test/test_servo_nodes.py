"""The servo mode end to end, as a user runs it: ``stage-target-emulator --rate 10000 --lockstep``
and ``stage-bringup nano_stage_servo`` (bridge in ``loop: servo`` and the controller composed,
the recorder beside them).  The setpoint service refuses as in the topic loop, a 1 um reset-PID
move it accepts is run by the servo loop's process and SUCCEEDS, fed back from the drained
records; the bag holds the record of every sample of the goal, or its metadata names the
missing ones; and the move is the lockstep simulation's (settling, resets, overshoot).  The
emulator's waiting for each command takes this machine's delays out of that comparison;
whether the loop holds 10 kHz in real time is measured by ``bench/bridge.py --rate 10000``.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

from bridge_helpers import bridged_stage
from ros_helpers import wait_until
from stage_control import interface
from test_realtime_scheduling import fifo_allowed

NS = f"/servo_nodes_{os.getpid()}"
TARGET_M = 1.0e-6
SAMPLE_TIME_S = 1.0e-4
SEQUENCE = interface.SERVO_RECORD_FIELDS.index("sequence")
TIME = interface.SERVO_RECORD_FIELDS.index("time")


@pytest.fixture(scope="module")
def servo_move(tmp_path_factory):
    """A refused request, one move through the servo setup: results, bag, reports, diagnostics."""
    if not fifo_allowed(50):
        pytest.skip("SCHED_FIFO is refused here: a 10 kHz loop cannot be held on this machine")
    folder = tmp_path_factory.mktemp("servo_nodes")
    with bridged_stage(folder, "nano_stage_servo", NS, "servo_nodes_probe",
                       ("--rate", "10000", "--lockstep", "--realtime-priority", "45",
                        "--watchdog-periods", "2000"), 1000) as stage:
        client, emulator = stage.client, stage.emulator
        refused, _ = _after_stalls(client, lambda: [
            client.request_move(1.0, timeout=30.0),
            client.request_move(TARGET_M, timeout=30.0, experiment="force_ramp")], list)
        (before, answer, result, after), stalled_moves = _after_stalls(
            client, lambda: _move(client, emulator), lambda outcome: outcome[1:3])
        assert answer.accepted, answer.reason
        if result is not None:   # the recorder, a process of its own, may be behind: wait for it
            wait_until(lambda: _recorded_until(folder / "bags") >= result["end_time_s"] - 1e-9,
                       30.0)
        values = stage.next_bridge_values()
    code, _, err = stage.exit
    assert code == 0, err
    return {"refused": refused, "goal_id": answer.goal_id, "result": result, "bags": folder / "bags",
            "before": before, "after": after, "diagnostics": values,
            "stalled_moves": stalled_moves}


#: the servo loop's faults when the machine stalled it, or the emulator that stands in for the
#: target, for stale_samples: samples piled up (seen here at load 5), or none came for 100 ms
#: (seen once in a full run with the pair pinned to one core, right after bring-up)
STALLS = ("servo loop behind", "carriage encoder silent")


def _move(client, emulator):
    """One move: the emulator's report before, the answer, the result (None if none came),
    the report after."""
    before = emulator.latest()
    answer = client.request_move(TARGET_M, timeout=30.0)
    result = client.wait_result(answer.goal_id, 60.0) if answer.accepted else None
    return before, answer, result, emulator.latest()


def _after_stalls(client, attempt, answers, attempts: int = 3):
    """``attempt()`` again while a stall of the machine has faulted the servo loop (the
    product's safe state, cleared by move/cancel), at most ``attempts`` times; the outcome and
    the stalls before it that ended a move (a refusal leaves the stage at rest where it was).
    ``answers(outcome)``: the move answers (their reason) and results (their message) of an
    outcome."""
    stalls, moves_ended = [], []
    for _ in range(attempts):
        outcome = attempt()
        texts = [(item.reason, False) if hasattr(item, "reason") else
                 ((item or {}).get("message", ""), True) for item in answers(outcome)]
        stall, ended = next(((text, result) for text, result in texts
                             if any(kind in text for kind in STALLS)), ("", False))
        if not stall:
            return outcome, moves_ended
        stalls.append(stall)
        if ended:
            moves_ended.append(stall)
        assert client.cancel()[0]
    pytest.fail(f"the machine stalled the servo loop {attempts} times: {stalls}")


def _records(bag_folder) -> np.ndarray:
    """Every record on servo/records in a bag, in order."""
    from rosbags.rosbag2 import Reader
    from stage_control.bags import cdr
    chunks = []
    with Reader(bag_folder) as reader:
        connections = [c for c in reader.connections if c.topic == f"{NS}/{interface.SERVO_RECORDS}"]
        # no connection at all: rosbags reads every message when given none
        for _, _, raw in reader.messages(connections=connections) if connections else ():
            chunks.append(np.reshape(cdr.float64_array(raw), (-1, len(interface.SERVO_RECORD_FIELDS))))
    return np.concatenate(chunks) if chunks else np.zeros((0, len(interface.SERVO_RECORD_FIELDS)))


def _lost_samples(bag_folder) -> dict:
    """The bag's ``stage_control/lost_samples`` (empty when it misses none)."""
    import json

    import yaml
    from stage_control.bags.recording import LOST_KEY
    info = yaml.safe_load((Path(bag_folder) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return json.loads((info.get("custom_data") or {}).get(LOST_KEY, "{}"))


def _recorded_until(bags) -> float:
    """Target time (s) of the newest record in the closed segments of the goal's bag (-inf if none)."""
    from stage_control.bags import analysis
    try:
        records = [_records(folder) for folder in analysis.bag_folders([bags])]
    except Exception:  # noqa: BLE001 - a segment being closed right now: look again
        return -np.inf
    times = [r[-1, TIME] for r in records if len(r)]
    return max(times, default=-np.inf)


def test_the_servo_stage_refuses_as_the_topic_loop_and_its_move_succeeds(servo_move):
    travel, experiment = servo_move["refused"]
    assert not travel.accepted and "setpoint" in travel.reason, travel.reason
    # the one refusal of the servo loop's own: its compiled law has no excitation
    assert not experiment.accepted and "experiment='force_ramp'" in experiment.reason, experiment
    result = servo_move["result"]
    assert result is not None and result["code"] == interface.SUCCEEDED, result
    values = servo_move["diagnostics"]
    assert values["loop"] == "servo" and values["decimation"] == "10", values
    assert values["fault"] == "", values


def test_the_bag_holds_every_sample_of_the_goal_or_names_the_missing_ones(servo_move):
    from stage_control.bags import analysis
    result, values = servo_move["result"], servo_move["diagnostics"]
    # one bag per goal: a goal a stall faulted has its own (see _after_stalls)
    folders = [f for f in analysis.bag_folders([servo_move["bags"]])
               if f"_goal{servo_move['goal_id']:04d}_" in Path(f).name]
    assert len(folders) == 1, folders
    records = _records(folders[0])
    inside = records[(records[:, TIME] >= result["start_time_s"] - 1e-9)
                     & (records[:, TIME] <= result["end_time_s"] + 1e-9)]
    sequences = inside[:, SEQUENCE]
    assert np.all(np.diff(sequences) > 0), "records out of order or repeated"
    span = round((result["end_time_s"] - result["start_time_s"]) / SAMPLE_TIME_S) + 1
    first = round(result["start_time_s"] / SAMPLE_TIME_S)
    missing = sorted(set(range(first, first + span)) - set(sequences.astype(int).tolist()))
    # a sample the bag has no record of was lost on the socket (the gate's 'lost'), not kept by a
    # full ring ('records_dropped') or lost on the way to the recorder: the bag's metadata names
    # each of them, never silent
    gaps = _lost_samples(folders[0]).get("gaps", [])
    unnamed = [k for k in missing if not any(low <= k <= high for low, high in gaps)]
    assert not unnamed, (f"{len(unnamed)} of {len(missing)} missing samples unnamed, from "
                         f"{unnamed[:1]} to {unnamed[-1:]} (goal {first}..{first + span - 1})",
                         gaps[:10])
    print(f"goal: {len(sequences)} of {span} samples in the bag; bridge lost {values['lost']}, "
          f"records dropped {values['records_dropped']}, late {values['late']}, ring high water "
          f"{values['ring_high_water']} of {values['ring_capacity']} (load "
          f"{os.getloadavg()[0]:.1f}); {len(gaps)} gaps named")


def test_a_servo_move_that_held_its_rate_settles_as_the_lockstep_simulation(servo_move):
    """Every command came before the target's next sample (a host stalled past the emulator's
    answer timeout makes one late, and the run is then reported instead of compared), and no
    stall ended an earlier attempt: the move would start where that attempt stopped."""
    from stage_control.simulation import build_scenario, simulate
    from stage_sim.presets import at_rate, get_preset
    result, before, after = servo_move["result"], servo_move["before"], servo_move["after"]
    stalled = servo_move["stalled_moves"]
    if stalled:
        pytest.skip(f"a stall ended an earlier attempt of the move ({stalled}): it left the stage "
                    "where it stopped, so the move does not start from rest at 0 as the "
                    f"simulation does (load {os.getloadavg()[0]:.1f})")
    late = after["commands_late"] - before["commands_late"]
    applied = after["commands_applied"] - before["commands_applied"]
    # a sample whose command never came (lost, or later than the emulator's answer timeout)
    # was held one period longer: late as well
    late += after.get("answer_timeouts", 0) - before.get("answer_timeouts", 0)
    if late:
        pytest.skip(f"{late} of {applied} commands of the move came after the target's next "
                    "sample or not at all: the host stalled past the emulator's answer timeout (load "
                    f"{os.getloadavg()[0]:.1f}), so the run is not the lockstep one")
    delay = int(servo_move["diagnostics"].get("program_delay_samples", 0))
    if int(servo_move["diagnostics"].get("programs_late", 0)):
        pytest.skip(f"the move's reference reached the servo loop {delay} samples after its first "
                    f"sample (load {os.getloadavg()[0]:.1f}): the loop started it then, so the "
                    "goal's times count from a sample the stage did not move at")
    scenario = build_scenario(at_rate(get_preset("nano_stage"), 10_000.0), "reset_pid", alpha=1.0,
                              target=TARGET_M)
    # the goal's metrics are those of its own samples, up to its result
    window = result["end_time_s"] - result["start_time_s"]
    simulated = simulate(dataclasses.replace(scenario, duration=window)).metrics()
    assert result["resets"] == simulated.resets, (result, simulated)
    assert result["in_position_s"] == pytest.approx(simulated.in_position_s, abs=SAMPLE_TIME_S)
    assert result["settling_time_s"] == pytest.approx(simulated.settling_time_s, abs=SAMPLE_TIME_S)
    assert result["overshoot_m"] == pytest.approx(simulated.overshoot_m, abs=1.0e-9)
