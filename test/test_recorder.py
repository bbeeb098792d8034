"""The recorder node as a real process on an isolated domain, fed by test/fake_stage.py."""
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

import fake_stage
from ros_helpers import fresh_domain, ros_env, wait_until
from stage_control.bags.recording import BEST_EFFORT, RECORDED_TOPICS
from stage_control.interface import CLOCK

ROOT = Path(__file__).resolve().parents[1]
FAKE = Path(__file__).with_name("fake_stage.py")
SAMPLES = 200


def start(args, domain, cwd):
    """A child in its own process group; its output lines collect in ``process.lines``."""
    process = subprocess.Popen([sys.executable, *map(str, args)],
                               env=ros_env(domain, PYTHONPATH=str(ROOT)), cwd=cwd,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True)
    process.lines = []
    process.reader = threading.Thread(target=lambda: process.lines.extend(process.stdout),
                                      daemon=True)
    process.reader.start()
    return process


def start_recorder(domain, cwd, *params):
    args = ["-m", "stage_control.nodes.recorder_node", "--ros-args", "-r", "__ns:=/stage",
            "-p", "use_sim_time:=true", "-p", "segment_s:=0.3"]
    for param in params:
        args += ["-p", param]
    process = start(args, domain, cwd)
    # the stage publishes its goals after the recorder is up, as the bring-up starts them
    assert wait_until(lambda: any("recording" in line for line in process.lines), 30), process.lines
    return process


def stop(process, sig=signal.SIGTERM, timeout=10.0) -> str:
    """Signal the process, wait (bounded), SIGKILL if needed; its output."""
    if process.poll() is None:
        os.killpg(process.pid, sig)
    try:
        process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    process.reader.join(timeout=5.0)
    return "".join(process.lines)



def topic_count(bag: Path, suffix: str) -> int:
    """Messages of a topic listed in the bag's metadata.yaml (0 if none yet)."""
    from ruamel.yaml import YAML
    try:
        info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    except (OSError, KeyError, TypeError):
        return 0
    return sum(t["message_count"] for t in info["topics_with_message_count"]
               if t["topic_metadata"]["name"].endswith(suffix))


def read_rosbags(bag: Path):
    """{topic: [(bag stamp, rclpy message)]} through rosbags AnyReader + rclpy decoding."""
    from rosbags.highlevel import AnyReader

    from stage_control.bags.analysis import decode
    out = {}
    with AnyReader([bag]) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
        for connection, stamp, raw in reader.messages():
            out.setdefault(connection.topic, []).append((stamp, decode(raw, connection.msgtype)))
    return out, qos


def read_mcap(bag: Path):
    """{topic: [decoded message]} through the independent mcap reader and its ROS 2 decoder."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    out = {}
    for path in sorted(bag.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("_", 1)[1])):
        with open(path, "rb") as stream:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()])
            for _, channel, _, decoded in reader.iter_decoded_messages(log_time_order=True):
                out.setdefault(channel.topic, []).append(decoded)
    return out


def _clock_ns(message) -> int:
    return message.clock.sec * 10**9 + message.clock.nanosec


def expected(goal_id: int, samples: int = SAMPLES):
    messages = list(fake_stage.goal_messages(goal_id, samples))
    by_topic = {}
    for topic, message in messages:
        name = topic if topic.startswith("/") else f"/stage/{topic}"
        by_topic.setdefault(name, []).append(message)
    by_topic["/stage/run_config"] = ["plant", "controller"]
    return by_topic


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two goals recorded per goal; the recorder stopped with SIGINT."""
    cwd = tmp_path_factory.mktemp("rec")
    domain = fresh_domain()
    recorder = start_recorder(domain, cwd)
    # 200 samples a second: a recorder held up for a moment by a busy machine still gets every
    # message from the publishers' histories (1000 a second lost a command at load 7)
    fake = start([FAKE, "--goals", 2, "--samples", SAMPLES, "--rate", 200], domain, cwd)
    try:
        assert wait_until(lambda: len(list(cwd.glob("bags/*goal0002*"))) == 1 and topic_count(
            next(cwd.glob("bags/*goal0002*")), "/move/result") == 1, 40), (
            "no result recorded", sorted(str(p.relative_to(cwd)) for p in cwd.rglob("*")),
            recorder.lines[-20:], fake.poll(), getattr(fake, "lines", [])[-10:])
        time.sleep(0.1)
        log = stop(recorder, signal.SIGINT)
        code = recorder.returncode
    finally:
        stop(recorder, signal.SIGKILL)
        stop(fake)
    return cwd / "bags", log, code


def test_sigint_finishes_cleanly_one_bag_per_goal(recorded):
    bags, log, code = recorded
    assert code == 0, log
    names = sorted(p.name for p in bags.iterdir())
    assert len(names) == 2, names
    assert re.fullmatch(r"\d{8}-\d{6}_goal0001_pid", names[0])
    assert re.fullmatch(r"\d{8}-\d{6}_goal0002_reset_pid", names[1])
    assert log.count("bag written") == 2
    for bag in bags.iterdir():
        assert not list(bag.glob(".seg_*")), "an unfinished segment was left behind"


def test_bag_reads_back_with_rosbags_and_mcap_identically(recorded):
    bags, _, _ = recorded
    for goal_id, bag in enumerate(sorted(bags.iterdir()), start=1):
        messages, _ = read_rosbags(bag)
        mcap = read_mcap(bag)
        # the recorder's own health status is recorded too; the stage's messages are compared
        messages["/diagnostics"] = [(s, m) for s, m in messages.get("/diagnostics", [])
                                    if m.status[0].name != "/stage/recorder"]
        mcap["/diagnostics"] = [m for m in mcap.get("/diagnostics", [])
                                if m.status[0].name != "/stage/recorder"]
        for readout in (messages, mcap):
            if not readout["/diagnostics"]:
                del readout["/diagnostics"]
        want = expected(goal_id)
        # the best-effort topics (/clock, /diagnostics) may lose messages on a busy machine (5
        # clock messages of 200 seen at load 5): what was recorded of them is a part of what
        # was sent, the clock's in order
        lossy = {name for name, _, kind, _ in RECORDED_TOPICS if kind == BEST_EFFORT}
        assert Counter({t: len(m) for t, m in messages.items() if t not in lossy}) == Counter(
            {t: len(m) for t, m in want.items() if t not in lossy})
        for topic in lossy:
            assert len(messages.get(topic, [])) <= len(want.get(topic, [])), topic
        sent = iter([_clock_ns(m) for m in want[CLOCK]])
        clock = [_clock_ns(m) for _, m in messages[CLOCK]]
        assert clock and all(stamp in sent for stamp in clock), clock
        assert {t: len(m) for t, m in mcap.items()} == {t: len(m) for t, m in messages.items()}
        for topic in ("/stage/true_state", "/stage/motor_encoder/position",
                      "/stage/carriage_encoder/position"):
            got = [(list(m.position), list(m.velocity), list(m.effort)) for _, m in messages[topic]]
            assert got == [(list(m.position), list(m.velocity), list(m.effort)) for m in want[topic]]
            assert [(list(m.position), list(m.velocity), list(m.effort)) for m in mcap[topic]] == got
        assert messages["/stage/motor_encoder/position"][0][1].effort.tolist() == []
        state = [list(m.data) for _, m in messages["/stage/controller/state"]]
        assert state == [list(m.data) for m in want["/stage/controller/state"]]
        assert [list(m.data) for m in mcap["/stage/controller/state"]] == state
        assert [m.wrench.force.x for _, m in messages["/stage/command"]] == [
            m.wrench.force.x for m in want["/stage/command"]]
        assert [m.data for _, m in messages["/stage/move/result"]] == [
            m.data for m in want["/stage/move/result"]]
        assert [m.data for m in mcap["/stage/move/goal"]] == [m.data for m in want["/stage/move/goal"]]
        # bag time = header stamp where there is one
        stamps = [s for s, _ in messages["/stage/true_state"]]
        assert stamps == [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                          for m in want["/stage/true_state"]]


def test_metadata_version_storage_qos_and_run_config(recorded):
    import json

    from ruamel.yaml import YAML

    from stage_control.bags.recording import GOALS_KEY, RUN_CONFIG_KEY
    bags, _, _ = recorded
    for bag in bags.iterdir():
        info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["version"] == 9 and info["storage_identifier"] == "mcap"
        assert len(info["relative_file_paths"]) >= 2          # closed segments
        _, qos = read_rosbags(bag)
        for topic in ("/stage/move/goal", "/stage/move/result", "/stage/run_config"):
            assert qos[topic] and all(q.durability.name == "TRANSIENT_LOCAL" for q in qos[topic])
        assert all(q.durability.name == "VOLATILE" for q in qos["/stage/controller/state"])
        config = json.loads(info["custom_data"][RUN_CONFIG_KEY])
        assert config["plant"]["plant"] == fake_stage.PLANT
        assert json.loads(info["custom_data"][GOALS_KEY])[0]["goal_id"] in (1, 2)


def test_sigkill_leaves_a_readable_bag_up_to_the_last_closed_segment(tmp_path):
    from stage_control.bags import analysis
    samples, rate = 3000, 300
    domain = fresh_domain()
    recorder = start_recorder(domain, tmp_path, "storage:=mcap")
    fake = start([FAKE, "--goals", 1, "--samples", samples, "--rate", rate], domain, tmp_path)
    try:
        assert wait_until(lambda: any(topic_count(b, "/controller/state") >= 100
                                      for b in tmp_path.glob("bags/*")), 40)
        stop(recorder, signal.SIGKILL)
    finally:
        stop(recorder, signal.SIGKILL)
        stop(fake)
    bag = next(tmp_path.glob("bags/*goal0001_pid"))
    listed = topic_count(bag, "/controller/state")
    messages, _ = read_rosbags(bag)
    state = [list(m.data) for _, m in messages["/stage/controller/state"]]
    assert 100 <= len(state) == listed < samples
    published = {row[0]: row for row in (
        list(m.data) for m in expected(1, samples)["/stage/controller/state"])}
    assert all(row == published[row[0]] for row in state)      # every value as published
    assert len(read_mcap(bag)["/stage/controller/state"]) == listed
    run = analysis.load_runs([bag])[0]                        # the configuration survived too
    assert run.goal_id == 1 and run.result is None and "plant" in run.run_config


def test_sqlite3_storage(tmp_path):
    domain = fresh_domain()
    recorder = start_recorder(domain, tmp_path, "storage:=sqlite3")
    fake = start([FAKE, "--goals", 1, "--samples", 50], domain, tmp_path)
    try:
        assert wait_until(lambda: any(topic_count(b, "/move/result") for b in tmp_path.glob("bags/*")), 40)
        stop(recorder, signal.SIGTERM)
        assert recorder.returncode == 0
    finally:
        stop(recorder, signal.SIGKILL)
        stop(fake)
    bag = next(tmp_path.glob("bags/*"))
    assert list(bag.glob("*.db3"))
    messages, _ = read_rosbags(bag)
    assert len(messages["/stage/controller/state"]) == 50


# -- samples missing from true_state (no ROS graph: the Recorder fed CDR bytes) -------------------
def _in_process_recorder(folder):
    from stage_control.bags.recording import RECORDED_TOPICS, Recorder, RecorderConfig
    topics = {f"/stage/{name}" if not name.startswith("/") else name: name
              for name, *_ in RECORDED_TOPICS}
    return Recorder(RecorderConfig(output_dir=str(folder)), topics, now_ns=lambda: 0,
                    offered_qos=lambda topic: [], log=lambda text: None)


def _feed(recorder, plant_mode: str, samples, sample_time=1e-3):
    """The plant's run_config, one goal, then the true_state of each sample index in ``samples``."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from stage_control import interface
    from stage_control.bags import cdr
    from stage_control.nodes.base import stamp

    def send(topic, message):
        raw = serialize_message(message)
        if isinstance(message, JointState):
            raw = raw[:cdr.message_length(raw, "sensor_msgs/msg/JointState")]
        recorder.on_message(f"/stage/{topic}", raw)

    send(interface.RUN_CONFIG, String(data=interface.encode_json(
        {"node": "/stage/plant", "parameters": {"mode": plant_mode, "sample_time": sample_time}})))
    send(interface.GOAL, String(data=interface.encode_json(
        {"goal_id": 1, "start_time_s": 0.0, "strategy": "pid"})))
    for k in samples:
        state = JointState(name=["motor", "carriage"], position=[0.0, 0.0])
        state.header.stamp = stamp(k * sample_time)
        send(interface.TRUE_STATE, state)
    recorder.close()


def test_samples_missing_from_true_state_are_counted_in_the_bag_metadata(tmp_path):
    import json
    from ruamel.yaml import YAML
    from stage_control.bags.recording import LOST_KEY
    # 0-9, then 15-20 (10-14 lost), 20 again (a re-send, not a gap), then 23 (21-22 lost)
    recorder = _in_process_recorder(tmp_path / "bags")
    _feed(recorder, "lockstep", [*range(10), *range(15, 21), 20, 23])
    assert recorder.lost_samples == 7 and recorder.last_gap == [21, 22]
    (bag,) = (tmp_path / "bags").iterdir()
    info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert json.loads(info["custom_data"][LOST_KEY]) == {"count": 7, "gaps": [[10, 14], [21, 22]]}
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as reader:                  # still a valid bag, with what arrived
        assert sum(1 for c, *_ in reader.messages() if c.topic == "/stage/true_state") == 18


def test_a_realtime_plant_gets_no_gap_accounting(tmp_path):
    """Realtime stamps are wall times, not k * Ts: a jump in them says nothing about loss."""
    recorder = _in_process_recorder(tmp_path / "bags")
    _feed(recorder, "realtime", [0, 1, 5])
    assert recorder.lost_samples == 0
