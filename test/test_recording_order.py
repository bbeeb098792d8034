"""The recorder's routing on its own (no ROS graph): messages fed as CDR bytes in a chosen order."""
from __future__ import annotations

import json
import time
from pathlib import Path

from rclpy.serialization import serialize_message

import fake_stage
from stage_control import interface
from stage_control.bags import analysis, cdr
from stage_control.bags.recording import (MISSING_TAIL_S, RECORDED_TOPICS, RESULT_TAIL_S, Recorder,
                                          RecorderConfig)


def _recorder(folder):
    topics = {f"/stage/{name}" if not name.startswith("/") else name: name
              for name, *_ in RECORDED_TOPICS}
    return Recorder(RecorderConfig(output_dir=str(folder)), topics, now_ns=lambda: 0,
                    offered_qos=lambda topic: [], log=lambda text: None)


def _raw(topic, message):
    raw = serialize_message(message)
    msgtype = next(t for name, t, *_ in RECORDED_TOPICS if name == topic)
    if msgtype in ("sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray"):
        raw = raw[:cdr.message_length(raw, msgtype)]
    return raw


def test_a_result_that_overtakes_its_goal_message_is_kept(tmp_path):
    messages = list(fake_stage.goal_messages(1, 50))
    goal = [m for m in messages if m[0] == interface.GOAL]
    result = [m for m in messages if m[0] == interface.RESULT]
    rest = [m for m in messages if m[0] not in (interface.GOAL, interface.RESULT)]
    recorder = _recorder(tmp_path / "bags")
    # topics arrive independently: here the result comes first, then the goal, then the samples
    for topic, message in result + goal + rest:
        full = topic if topic.startswith("/") else f"/stage/{topic}"
        recorder.on_message(full, _raw(topic, message))
    recorder.close()
    runs = analysis.load_runs([tmp_path / "bags"], true_state=False)
    assert [run.goal_id for run in runs] == [1]
    assert runs[0].result is not None and runs[0].result["goal_id"] == 1
    assert len(runs[0].state["time"]) == 50


def _renumbered(messages, goal_id):
    """The same messages with every goal id set to ``goal_id`` (a controller counting anew)."""
    import json

    from std_msgs.msg import Float64MultiArray, String
    out = []
    for topic, message in messages:
        if isinstance(message, String):
            payload = json.loads(message.data)
            if "goal_id" in payload:
                payload["goal_id"] = goal_id
            message = String(data=json.dumps(payload))
        elif isinstance(message, Float64MultiArray):
            data = list(message.data)
            data[interface.state_index("goal_id")] = float(goal_id)
            message = Float64MultiArray(data=data)
        out.append((topic, message))
    return out


def _feed(recorder, messages):
    for topic, message in messages:
        full = topic if topic.startswith("/") else f"/stage/{topic}"
        recorder.on_message(full, _raw(topic, message))


def test_a_restarted_controller_reusing_goal_ids_gets_a_bag_per_goal(tmp_path):
    recorder = _recorder(tmp_path / "bags")
    _feed(recorder, list(fake_stage.goal_messages(1, 50)))
    _feed(recorder, _renumbered(fake_stage.goal_messages(2, 50), 1))  # goal 1 of the new controller
    recorder.close()
    runs = analysis.load_runs([tmp_path / "bags"], true_state=False)
    assert [run.goal_id for run in runs] == [1, 1]
    assert runs[0].goal["start_time_s"] < runs[1].goal["start_time_s"]
    assert all(run.result is not None and len(run.state["time"]) == 50 for run in runs)


def test_a_restarted_controllers_states_before_their_goal_message_stay_out_of_the_old_bag(tmp_path):
    """States of the new goal 1 that overtake its goal message are kept for its bag, not written
    into the bag of the old goal 1 that ended before them (whose state count they would pad)."""
    recorder = _recorder(tmp_path / "bags")
    _feed(recorder, list(fake_stage.goal_messages(1, 50)))
    new = _renumbered(fake_stage.goal_messages(2, 50), 1)
    early = [m for m in new if m[0] == interface.CONTROLLER_STATE][:5]
    _feed(recorder, early + [m for m in new if m not in early])
    recorder.close()
    from test_recorder import topic_count
    bags = sorted(p for p in (tmp_path / "bags").iterdir() if p.is_dir())
    assert [topic_count(bag, f"/stage/{interface.CONTROLLER_STATE}") for bag in bags] == [50, 50]
    assert recorder.lost_states == 0


def test_an_early_result_naming_a_later_goal_id_without_its_start_does_not_end_it(tmp_path):
    import json

    from std_msgs.msg import String
    messages = list(fake_stage.goal_messages(1, 50))
    forged = {"goal_id": 1, "code": interface.SUCCEEDED, "message": "", "end_time_s": 0.5}
    stale = dict(forged, start_time_s=0.25, message="stale")   # an earlier controller's goal 1
    recorder = _recorder(tmp_path / "bags")
    _feed(recorder, [(interface.RESULT, String(data=json.dumps(p))) for p in (forged, stale)])
    _feed(recorder, messages)
    recorder.close()
    runs = analysis.load_runs([tmp_path / "bags"], true_state=False)
    assert [run.goal_id for run in runs] == [1]
    assert runs[0].result["message"] == "in position"   # the real result, the only one in the bag
    from test_recorder import topic_count
    assert topic_count(Path(runs[0].bag), "/move/result") == 1
    assert len(runs[0].state["time"]) == 50


def test_a_continuous_bag_with_reused_goal_ids_analyses_as_separate_runs(tmp_path):
    topics = {f"/stage/{name}" if not name.startswith("/") else name: name
              for name, *_ in RECORDED_TOPICS}
    recorder = Recorder(RecorderConfig(output_dir=str(tmp_path / "bags"), mode="continuous"), topics,
                        now_ns=lambda: 0, offered_qos=lambda topic: [], log=lambda text: None)
    _feed(recorder, list(fake_stage.goal_messages(1, 50)))
    _feed(recorder, _renumbered(fake_stage.goal_messages(2, 50), 1))
    recorder.close()
    runs = analysis.load_runs([tmp_path / "bags"], true_state=False)
    assert [(run.goal_id, run.goal["start_time_s"]) for run in runs] == [(1, 1.0), (1, 1.15)]
    assert [len(run.state["time"]) for run in runs] == [50, 50]
    assert [len(run.events) for run in runs] == [2, 2]   # reset events at samples 20 and 40
    assert all(run.result["start_time_s"] == run.goal["start_time_s"] for run in runs)


def _records_message(times):
    """A servo/records message of one record per target time in ``times`` (s)."""
    from std_msgs.msg import Float64MultiArray
    width, column = len(interface.SERVO_RECORD_FIELDS), interface.SERVO_RECORD_FIELDS.index("time")
    sequence = interface.SERVO_RECORD_FIELDS.index("sequence")
    data = [0.0] * (width * len(times))
    for row, t in enumerate(times):
        data[row * width + column] = t
        data[row * width + sequence] = round(t / fake_stage.SAMPLE_TIME)
    return Float64MultiArray(data=data)


def test_servo_records_go_to_the_goal_their_times_overlap(tmp_path):
    messages = list(fake_stage.goal_messages(1, 50))
    start = next(m for m in messages if m[0] == interface.GOAL)
    start_s = json.loads(start[1].data)["start_time_s"]
    end_s = start_s + 49 * fake_stage.SAMPLE_TIME
    step = fake_stage.SAMPLE_TIME
    chunks = [[start_s - 20 * step + k * step for k in range(10)],      # before the goal
              [start_s - 5 * step + k * step for k in range(10)],       # across its start
              [start_s + 30 * step + k * step for k in range(30)],      # across its end
              [end_s + 5 * step + k * step for k in range(10)]]         # after it
    records = [(interface.SERVO_RECORDS, _records_message(chunk)) for chunk in chunks]
    recorder = _recorder(tmp_path / "bags")
    # the first two come before the goal message (the pre-roll), the last two after its result
    _feed(recorder, records[:2] + messages + records[2:])
    recorder.close()
    runs = analysis.load_runs([tmp_path / "bags"], true_state=False)
    from test_recorder import topic_count
    assert topic_count(Path(runs[0].bag), interface.SERVO_RECORDS) == 2


def test_servo_records_missing_from_a_goals_bag_are_counted_by_their_sequences(tmp_path):
    import yaml
    from stage_control.bags.recording import LOST_KEY
    messages = list(fake_stage.goal_messages(1, 50))
    start = next(m for m in messages if m[0] == interface.GOAL)
    first = round(json.loads(start[1].data)["start_time_s"] / fake_stage.SAMPLE_TIME)
    # the goal's first three samples lost, a message lost on the way (samples first+20..29),
    # one with a hole inside it
    samples = [list(range(first + 3, first + 10)), list(range(first + 10, first + 20)),
               [first + 30, first + 31, first + 35, first + 36]]
    # and the last 13 (first+37..49, up to the result's end) never come
    records = [(interface.SERVO_RECORDS, _records_message([k * fake_stage.SAMPLE_TIME for k in chunk]))
               for chunk in samples]
    recorder = _recorder(tmp_path / "bags")
    _feed(recorder, [_servo_bridge_config()] + messages[:1] + records + messages[1:])
    recorder.tick(time.monotonic() + RESULT_TAIL_S + 0.1)
    assert len(recorder._goals) == 1, "closed while its last records may still come"
    recorder.tick(time.monotonic() + MISSING_TAIL_S + 0.1)
    assert not recorder._goals, "still open long after its result"
    (bag,) = [p for p in (tmp_path / "bags").iterdir() if p.is_dir()]
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    lost = json.loads(info["custom_data"][LOST_KEY])
    assert lost == {"count": 29, "gaps": [[first, first + 2], [first + 20, first + 29],
                                          [first + 32, first + 34], [first + 37, first + 49]]}
    assert recorder.lost_samples == 29 and recorder.last_gap == [first + 37, first + 49]


def test_a_servo_goals_bag_waits_for_its_last_records_and_closes_when_they_come(tmp_path):
    """The result may overtake the goal's last records (the bridge holds records up to 0.04 s
    for a fuller message): the bag stays open for them, and closes once they came."""
    messages = list(fake_stage.goal_messages(1, 50))
    first = round(json.loads(messages[0][1].data)["start_time_s"] / fake_stage.SAMPLE_TIME)
    early, late = ([(interface.SERVO_RECORDS, _records_message(
        [k * fake_stage.SAMPLE_TIME for k in range(first + low, first + high)]))]
        for low, high in ((0, 30), (30, 50)))
    recorder = _recorder(tmp_path / "bags")
    _feed(recorder, [_servo_bridge_config()] + messages + early)
    recorder.tick(time.monotonic() + RESULT_TAIL_S + 0.1)
    assert len(recorder._goals) == 1
    _feed(recorder, late)
    recorder.tick(time.monotonic() + RESULT_TAIL_S + 0.1)
    assert not recorder._goals and recorder.lost_samples == 0
    from test_recorder import topic_count
    (bag,) = [p for p in (tmp_path / "bags").iterdir() if p.is_dir()]
    assert topic_count(bag, interface.SERVO_RECORDS) == 2


def test_servo_records_before_their_bridges_run_config_still_name_the_goals_last_ones(tmp_path):
    """The bridge's latched run_config may reach a recorder after the goal (topics are served in
    no fixed order): the records the bag got still make it count the ones that never came."""
    messages = list(fake_stage.goal_messages(1, 50))
    first = round(json.loads(messages[0][1].data)["start_time_s"] / fake_stage.SAMPLE_TIME)
    records = [(interface.SERVO_RECORDS, _records_message(
        [k * fake_stage.SAMPLE_TIME for k in range(first, first + 30)]))]
    recorder = _recorder(tmp_path / "bags")
    _feed(recorder, messages[:1] + records + messages[1:] + [_servo_bridge_config()])
    recorder.tick(time.monotonic() + MISSING_TAIL_S + 0.1)
    assert not recorder._goals
    assert recorder.lost_samples == 20 and recorder.last_gap == [first + 30, first + 49]


def test_without_a_servo_bridge_a_goals_bag_counts_no_records(tmp_path):
    """A topic-loop goal (no servo loop records every sample): nothing is awaited or counted."""
    recorder = _recorder(tmp_path / "bags")
    _feed(recorder, list(fake_stage.goal_messages(1, 50)))
    recorder.tick(time.monotonic() + RESULT_TAIL_S + 0.1)
    assert not recorder._goals and recorder.lost_samples == 0


def test_controller_states_missing_from_a_goals_bag_are_counted_against_its_result(tmp_path):
    """Any loop mode: the result says how many states the controller sent with the goal's id, so
    the bag names the ones it did not get (lost on the way, as a starved recorder loses them)."""
    messages = list(fake_stage.goal_messages(1, 50))
    states = [i for i, (topic, _) in enumerate(messages) if topic == interface.CONTROLLER_STATE]
    lost = set(states[10:17])
    recorder = _recorder(tmp_path / "bags")
    _feed(recorder, [m for i, m in enumerate(messages) if i not in lost])
    recorder.tick(time.monotonic() + RESULT_TAIL_S + 0.1)
    assert len(recorder._goals) == 1, "the bag closed while states were still missing"
    recorder.tick(time.monotonic() + MISSING_TAIL_S + 0.1)
    assert not recorder._goals and recorder.lost_states == 7 and recorder.lost_samples == 0
    (run,) = analysis.load_runs([tmp_path / "bags"], true_state=False)
    assert run.lost_states == 7 and run.summary()["lost_states"] == 7
    assert len(run.state["time"]) == 43


def test_losses_found_after_the_last_segment_closed_reach_the_metadata(tmp_path):
    """The bag's last segment may close (a segment rotation) before its goal does, with nothing
    after it: the losses found when the goal closes are still written (seen through the nodes:
    a starved recorder's bag without its lost states)."""
    messages = list(fake_stage.goal_messages(1, 50))
    states = [i for i, (topic, _) in enumerate(messages) if topic == interface.CONTROLLER_STATE]
    lost = set(states[10:17])
    recorder = _recorder(tmp_path / "bags")
    _feed(recorder, [m for i, m in enumerate(messages) if i not in lost])
    for bag in recorder._all_bags():
        bag.rotate()                       # the segment is on disk, nothing follows it
    recorder.tick(time.monotonic() + MISSING_TAIL_S + 0.1)
    assert not recorder._goals and recorder.lost_states == 7
    (run,) = analysis.load_runs([tmp_path / "bags"], true_state=False)
    assert run.lost_states == 7 and len(run.state["time"]) == 43


def test_a_result_with_an_unreadable_state_count_is_counted_and_its_bag_still_closes(tmp_path):
    from std_msgs.msg import String
    drops = []
    recorder = _recorder(tmp_path / "bags")
    recorder.count_drop = lambda kind, reason: drops.append((kind, reason))
    for goal_id, value in ((1, "many"), (2, -1), (3, True)):
        _feed(recorder, [
            (topic, String(data=json.dumps({**json.loads(m.data), "states_published": value})))
            if topic == interface.RESULT else (topic, m)
            for topic, m in fake_stage.goal_messages(goal_id, 50)])
    recorder.tick(time.monotonic() + RESULT_TAIL_S + 0.1)   # nothing awaited: no count to await
    assert not recorder._goals and recorder.lost_states == 0
    assert [kind for kind, _ in drops] == [interface.RESULT] * 3
    assert all("states_published=" in reason and "[0, 2**53]" in reason for _, reason in drops), drops


def test_a_goals_bag_waits_for_states_that_come_after_its_result(tmp_path):
    messages = list(fake_stage.goal_messages(1, 50))
    result = [m for m in messages if m[0] == interface.RESULT]
    states = [m for m in messages if m[0] == interface.CONTROLLER_STATE]
    rest = [m for m in messages if m[0] != interface.RESULT and m not in states[-5:]]
    recorder = _recorder(tmp_path / "bags")
    _feed(recorder, rest + result)
    recorder.tick(time.monotonic() + RESULT_TAIL_S + 0.1)
    assert len(recorder._goals) == 1
    _feed(recorder, states[-5:])
    recorder.tick(time.monotonic() + RESULT_TAIL_S + 0.1)
    assert not recorder._goals and recorder.lost_states == 0
    (run,) = analysis.load_runs([tmp_path / "bags"], true_state=False)
    assert run.lost_states == 0 and len(run.state["time"]) == 50


def _servo_bridge_config():
    """The latched run_config of a bridge whose servo loop runs."""
    from std_msgs.msg import String
    return (interface.RUN_CONFIG, String(data=interface.encode_json(
        {"node": "/stage/hardware_bridge", "parameters": {"loop": "servo"},
         "bridge": {"loop": "servo", "decimation": 10}})))
