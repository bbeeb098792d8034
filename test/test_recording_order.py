"""The recorder's routing on its own (no ROS graph): messages fed as CDR bytes in a chosen order."""
from __future__ import annotations

from rclpy.serialization import serialize_message

import fake_stage
from stage_control import analysis, cdr, interface
from stage_control.recording import RECORDED_TOPICS, Recorder, RecorderConfig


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
