"""Malformed and forged messages against the live plant, encoder and recorder processes.

Each node runs as its own process on a fresh localhost domain; the test publishes
what a careless or hostile participant on the same domain could publish and checks
that the node keeps running, that its state changes only on valid input, and that
every refused message is counted on ``/diagnostics``.  The property tests draw
hundreds of random messages with hypothesis (pinned in requirements.txt,
derandomised so a run is reproducible).
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from ros_helpers import LatestStatuses, RosProbe, bin_path, fresh_domain, start, stop, stop_all, wait_until
from stage_control import interface
from stage_sim.presets import PRESETS

NS = "/stage"
PROPERTY = settings(max_examples=4, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
CARRIAGE_RESOLUTION = PRESETS["nano_stage"].load_encoder.resolution
TRAVEL = PRESETS["nano_stage"].travel


class Diagnostics(LatestStatuses):
    """ros_helpers.LatestStatuses: the latest /diagnostics status of every node, as {name: (level, message, {key: value})}."""

    def value(self, node: str, key: str, default: int = 0) -> int:
        return int(self.latest.get(f"{NS}/{node}", (0, "", {}))[2].get(key, default))


def _stream_publisher(probe, msg_type, topic):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    qos = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE)
    return probe.node.create_publisher(msg_type, topic, qos)


def _node(executable: str, domain: int, *params: str, cwd=None):
    args = [bin_path(executable), "--ros-args", "-r", f"__ns:={NS}"]
    for param in params:
        args += ["-p", param]
    return start(args, domain, cwd=cwd)


@pytest.fixture(scope="module")
def started(tmp_path_factory):
    """The processes of the encoder, plant and recorder fixtures, started together so that
    their start-ups overlap, each on its own domain: ``{name: (domain, process)}``."""
    cwd = tmp_path_factory.mktemp("recorder")
    domains = {name: fresh_domain() for name in ("encoder", "plant", "recorder")}
    processes = {"encoder": _node("carriage_encoder_node", domains["encoder"], "noise_std:=0.0"),
                 "plant": _node("plant_node", domains["plant"], "preset:=nano_stage", "mode:=lockstep"),
                 "recorder": _recorder(domains["recorder"], cwd)}
    try:
        yield {name: (domains[name], process) for name, process in processes.items()} | {"cwd": cwd}
    finally:   # each fixture stops its own; what is left of an unused one
        stop_all({name: process for name, process in processes.items() if process.poll() is None})


# -- encoder ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def encoder(started):
    from sensor_msgs.msg import JointState
    domain, process = started["encoder"]
    probe = RosProbe(domain, "encoder_probe")
    diagnostics = Diagnostics(probe)
    readings: list[tuple[int, int, float]] = []
    probe.node.create_subscription(
        JointState, f"{NS}/{interface.CARRIAGE_ENCODER}",
        lambda m: readings.append((m.header.stamp.sec, m.header.stamp.nanosec, m.position[0])),
        interface.stream_qos())
    publisher = _stream_publisher(probe, JointState, f"{NS}/{interface.TRUE_STATE}")
    try:
        assert probe.spin_until(lambda: publisher.get_subscription_count() > 0
                                and f"{NS}/carriage_encoder" in diagnostics.latest, 30.0), \
            "encoder not up"
        yield {"process": process, "probe": probe, "diagnostics": diagnostics,
               "readings": readings, "publisher": publisher, "sentinel": [1_000_000]}
    finally:
        probe.close()
        stop(process)


def _joint_state(sec: int, nanosec: int, positions):
    from sensor_msgs.msg import JointState
    message = JointState(name=list(interface.JOINTS)[:len(positions)])
    message.header.stamp.sec, message.header.stamp.nanosec = sec, nanosec
    message.position = [float(x) for x in positions]
    return message


def _valid_for_carriage(sec: int, nanosec: int, positions) -> bool:
    """Independent statement of what a carriage encoder may measure (msg_docs/topics.md)."""
    return (len(positions) >= 2 and math.isfinite(positions[1]) and abs(positions[1]) <= 1e3
            and sec >= 0 and nanosec < 1_000_000_000)


def _send_and_collect(encoder, messages) -> list[tuple[int, int, float]]:
    """Publish ``messages`` then a valid sentinel; the readings that came before the sentinel's."""
    encoder["sentinel"][0] += 1
    sentinel = encoder["sentinel"][0]
    readings = encoder["readings"]
    first = len(readings)
    for message in messages:
        encoder["publisher"].publish(message)
    encoder["publisher"].publish(_joint_state(sentinel, 0, [0.0, 0.0]))
    assert encoder["probe"].spin_until(
        lambda: any(r[0] == sentinel for r in readings[first:]), 20.0), "encoder stopped publishing"
    assert encoder["process"].poll() is None, "encoder died"
    return [r for r in readings[first:] if r[0] != sentinel]


def test_encoder_drops_malformed_states_and_keeps_measuring(encoder):
    malformed = [_joint_state(1, 0, []), _joint_state(1, 0, [1e-6]),
                 _joint_state(1, 0, [0.0, math.nan]), _joint_state(1, 0, [0.0, math.inf]),
                 _joint_state(1, 0, [0.0, -math.inf]), _joint_state(1, 0, [0.0, 1e300]),
                 _joint_state(-5, 0, [0.0, 1e-6]), _joint_state(1, 1_500_000_000, [0.0, 1e-6])]
    good = _joint_state(2, 500, [0.0, 1.23456e-6])
    # bytes that are no JointState at all (the encoder reads its input from the raw CDR):
    # cut short, a string length past the end, and a header alone
    from rclpy.serialization import serialize_message
    whole = serialize_message(good)
    malformed += [whole[:20], whole[:12] + b"\xff\xff\xff\x7f" + whole[16:], b"\x00\x01\x00\x00"]
    drops_before = encoder["diagnostics"].value("carriage_encoder", "dropped_true_state")
    readings = _send_and_collect(encoder, [*malformed, good])
    assert [(sec, nsec) for sec, nsec, _ in readings] == [(2, 500)], readings
    assert readings[0][2] == pytest.approx(1235 * CARRIAGE_RESOLUTION, abs=1e-18)
    assert encoder["probe"].spin_until(
        lambda: encoder["diagnostics"].value("carriage_encoder", "dropped_true_state")
        == drops_before + len(malformed), 10.0), encoder["diagnostics"].latest


positions = st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                               st.floats(-0.05, 0.05)), max_size=3)
states = st.tuples(st.integers(-10, 2**31 - 1), st.integers(0, 2**32 - 1), positions)


@PROPERTY
@given(st.lists(states, min_size=60, max_size=90))
def test_encoder_measures_exactly_the_valid_states(encoder, drawn):
    readings = _send_and_collect(encoder, [_joint_state(*state) for state in drawn])
    expected = [(sec, nsec, round(p[1] / CARRIAGE_RESOLUTION) * CARRIAGE_RESOLUTION)
                for sec, nsec, p in drawn if _valid_for_carriage(sec, nsec, p)]
    assert [(s, n) for s, n, _ in readings] == [(s, n) for s, n, _ in expected]
    for (_, _, got), (_, _, want) in zip(readings, expected):
        assert got == pytest.approx(want, rel=1e-12, abs=1e-18)


# -- plant (lockstep) ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def plant(started):
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    domain, process = started["plant"]
    # the probe stands in for the stage's controller: the one node whose move inputs the plant
    # takes (a stranger's are dropped before these checks, see test_intruders.py)
    probe = RosProbe(domain, interface.CONTROLLER_NODE, NS)
    diagnostics = Diagnostics(probe)
    states: list = []
    probe.node.create_subscription(JointState, f"{NS}/{interface.TRUE_STATE}",
                                   lambda m: states.append(m), interface.stream_qos())
    command = _stream_publisher(probe, WrenchStamped, f"{NS}/{interface.COMMAND}")
    goal = probe.node.create_publisher(String, f"{NS}/{interface.GOAL}", interface.latched_qos())
    result = probe.node.create_publisher(String, f"{NS}/{interface.RESULT}", interface.latched_qos())
    try:
        trusted = lambda: all(diagnostics.latest[f"{NS}/plant"][2].get(f"source_{key}") == "controller"  # noqa: E731
                              for key in ("command", "goal", "result"))
        assert probe.spin_until(lambda: states and command.get_subscription_count() > 0
                                and goal.get_subscription_count() > 0
                                and f"{NS}/plant" in diagnostics.latest and trusted(), 30.0), \
            ("plant not up", diagnostics.latest)
        yield {"process": process, "probe": probe, "diagnostics": diagnostics, "states": states,
               "command": command, "goal": goal, "result": result}
    finally:
        probe.close()
        stop(process)


def _sample(state) -> int:
    return round((state.header.stamp.sec + state.header.stamp.nanosec * 1e-9) / 1e-3)


def _command(sec: int, nanosec: int, force: float, frame: str = "motor"):
    from geometry_msgs.msg import WrenchStamped
    message = WrenchStamped()
    message.header.stamp.sec, message.header.stamp.nanosec = sec, nanosec
    message.header.frame_id = frame
    message.wrench.force.x = float(force)
    return message


def _current(plant) -> tuple[int, tuple[float, ...]]:
    """Sample index and positions of the plant's latest state (after a fresh re-send)."""
    seen = len(plant["states"])
    assert plant["probe"].spin_until(lambda: len(plant["states"]) > seen, 5.0), "plant silent"
    state = plant["states"][-1]
    return _sample(state), tuple(state.position)


def _accounted(plant) -> int:
    """Commands the plant has refused so far, by every reason it counts."""
    d = plant["diagnostics"]
    return sum(d.value("plant", key) for key in ("idle_commands", "stale_commands", "dropped_command"))


def _stamp_of(k: int) -> tuple[int, int]:
    return interface.seconds_to_stamp_fields(k * 1e-3)


def _wait_accounted(plant, count: int) -> None:
    assert plant["probe"].spin_until(lambda: _accounted(plant) >= count, 15.0), \
        (count, plant["diagnostics"].latest)
    assert _accounted(plant) == count, plant["diagnostics"].latest


def _publish_commands(plant, messages) -> None:
    """In groups below the plant's subscription depth (100), each counted before the next."""
    for first in range(0, len(messages), 90):
        before = _accounted(plant)
        group = messages[first:first + 90]
        for message in group:
            plant["command"].publish(message)
        _wait_accounted(plant, before + len(group))


def test_idle_lockstep_plant_ignores_forged_commands(plant):
    k, positions = _current(plant)
    _publish_commands(plant, [_command(*_stamp_of(k), 1.0e5) for _ in range(200)])
    assert _current(plant) == (k, positions), "forged commands moved the idle plant"
    assert plant["diagnostics"].value("plant", "idle_commands") >= 200


commands = st.tuples(st.integers(-5, 2**31 - 1), st.integers(0, 2**32 - 1),
                     st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from(["motor", "", "world", "motor/../x"]), st.booleans())


@PROPERTY
@given(st.lists(commands, min_size=60, max_size=90))
def test_idle_plant_state_never_changes_on_random_commands(plant, drawn):
    k, positions = _current(plant)
    _publish_commands(plant, [_command(*(_stamp_of(k) if current else (sec, nsec)), force, frame)
                              for sec, nsec, force, frame, current in drawn])
    assert _current(plant) == (k, positions)
    assert plant["process"].poll() is None


def test_plant_during_a_move_drops_malformed_commands_and_stops_at_the_end_stop(plant):
    from std_msgs.msg import String
    k, _ = _current(plant)
    start_time = k * 1e-3
    plant["goal"].publish(String(data=json.dumps({"goal_id": 1, "start_time_s": start_time,
                                                  "strategy": "pid"})))
    states = plant["states"]
    # malformed commands for the current sample: none of them may advance it
    sec, nsec = _stamp_of(k)
    _publish_commands(plant, [
        _command(sec, nsec, math.nan), _command(sec, nsec, math.inf),
        _command(sec, nsec, -math.inf), _command(sec, nsec, 1.0, "world"),
        _command(sec, nsec, 1.0, ""), _command(-1, nsec, 1.0), _command(sec, 1_500_000_000, 1.0)])
    # bytes that are no WrenchStamped (the plant reads its command from the raw CDR)
    from rclpy.serialization import serialize_message
    whole = serialize_message(_command(sec, nsec, 1.0))
    _publish_commands(plant, [whole[:24], b"\x00\x01\x00\x00", whole[:12] + b"\xff" * 4])
    assert _current(plant)[0] == k
    # valid commands of +100 kN, one per sample, drive the stage into its upper end-stop
    top = []
    for _ in range(400):
        k, _ = _current(plant) if not states or _sample(states[-1]) != k else (k, None)
        seen = len(states)
        plant["command"].publish(_command(*_stamp_of(k), 1.0e5))
        assert plant["probe"].spin_until(lambda: len(states) > seen and _sample(states[-1]) == k + 1,
                                         5.0), f"sample {k} was not advanced"
        k += 1
        state = states[-1]
        assert all(TRAVEL[0] <= x <= TRAVEL[1] for x in state.position), state.position
        if state.position[0] == TRAVEL[1]:
            top.append(state)
        if len(top) > 5:
            break
    assert top, "the stage never reached its end-stop"
    assert all(s.velocity[0] == 0.0 for s in top)
    assert plant["probe"].spin_until(
        lambda: plant["diagnostics"].value("plant", "end_stop_hits") >= len(top), 5.0)
    # the move ends: its last sample may still be commanded, nothing after it
    plant["result"].publish(String(data=json.dumps({"goal_id": 1, "code": "CANCELED",
                                                    "start_time_s": start_time,
                                                    "end_time_s": (k - 1) * 1e-3})))
    time.sleep(0.3)  # the assertion is that nothing happens: give the result time to arrive
    idle = plant["diagnostics"].value("plant", "idle_commands")
    plant["command"].publish(_command(*_stamp_of(k), -1.0e5))
    assert plant["probe"].spin_until(
        lambda: plant["diagnostics"].value("plant", "idle_commands") == idle + 1, 5.0)
    assert _current(plant)[0] == k
    # a controller that keeps re-sending its answer while the plant knows of no move: a stall
    # (the default stall_timeout is 2 s), naming the move that ended last
    latest = plant["diagnostics"].latest
    started = time.monotonic()
    while time.monotonic() - started < 6.0 and "no move runs" not in latest[f"{NS}/plant"][1]:
        plant["command"].publish(_command(*_stamp_of(k), 0.0))
        plant["probe"].spin_until(lambda: False, 0.1)
    level, message, _ = latest[f"{NS}/plant"]
    assert level == 2 and f"commands for sample {k} arrive but no move runs" in message, message
    assert "goal 1 " in message, message
    assert _current(plant)[0] == k


# -- recorder -----------------------------------------------------------------------------------
POISON_GOALS = [
    '{"goal_id": "abc", "start_time_s": 0.0, "strategy": "pid"}',
    '{"goal_id": null, "start_time_s": 0.0, "strategy": "pid"}',
    '{"goal_id": 1e400, "start_time_s": 0.0, "strategy": "pid"}',
    '{"goal_id": -3, "start_time_s": 0.0, "strategy": "pid"}',
    '{"goal_id": 4, "start_time_s": NaN, "strategy": "pid"}',
    json.dumps({"goal_id": 5, "start_time_s": 0.0, "strategy": "x" * 300}),
    json.dumps({"goal_id": 6, "start_time_s": 0.0, "strategy": "../x"}),
    '{"goal_id": 8, "start_time_s": 0.0, "strat',
    '[1, 2, 3]',
]


def _recorder(domain: int, cwd: Path, name: str = "recorder"):
    return start([bin_path("recorder_node"), "--ros-args", "-r", f"__ns:={NS}", "-r",
                  f"__node:={name}", "-p", "use_sim_time:=true", "-p", "segment_s:=0.2",
                  "-p", "output_dir:=bags"], domain, cwd=cwd)


def _latched_burst_qos():
    """Latched like the contract's publishers, but deep enough to deliver a burst."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


LATCHED_TOPICS = (interface.GOAL, interface.RESULT, interface.RUN_CONFIG)


@pytest.fixture(scope="module")
def recorder(started):
    from std_msgs.msg import String
    domain, process = started["recorder"]
    cwd = started["cwd"]
    probe = RosProbe(domain, "recorder_probe")
    diagnostics = Diagnostics(probe)
    publishers = {topic: probe.node.create_publisher(
        String, f"{NS}/{topic}",
        _latched_burst_qos() if topic in LATCHED_TOPICS else interface.stream_qos())
        for topic in (*LATCHED_TOPICS, interface.FEEDBACK, interface.CONTROLLER_EVENTS)}
    try:
        assert probe.spin_until(lambda: f"{NS}/recorder" in diagnostics.latest
                                and all(p.get_subscription_count() for p in publishers.values()),
                                30.0), "recorder not up"
        yield {"process": process, "probe": probe, "diagnostics": diagnostics, "cwd": cwd,
               "publishers": publishers, "domain": domain}
    finally:
        probe.close()
        stop(process)


def _bags(folder: Path) -> list[str]:
    return sorted(p.name for p in (folder / "bags").glob("*") if not p.name.startswith("."))


def _publish_counted(recorder, by_topic: dict, node: str = "recorder") -> None:
    """Publish ``{topic: texts}`` in rounds of at most 9 per topic, so the recorder's latched
    subscriptions (depth 10) cannot overflow; a round is complete once the recorder's
    ``received`` count on /diagnostics says so."""
    from std_msgs.msg import String
    d = recorder["diagnostics"]
    rounds = max(len(texts) for texts in by_topic.values())
    for first in range(0, rounds, 9):
        received = d.value(node, "received")
        sent = 0
        for topic, texts in by_topic.items():
            for text in texts[first:first + 9]:
                recorder["publishers"][topic].publish(String(data=text))
                sent += 1
        assert recorder["probe"].spin_until(
            lambda: d.value(node, "received") >= received + sent, 10.0), \
            "the recorder stopped receiving"


def test_recorder_drops_forged_goals_and_results_and_records_a_valid_goal(recorder):
    d = recorder["diagnostics"]
    _publish_counted(recorder, {
        interface.GOAL: POISON_GOALS,
        interface.RESULT: [text.replace("start_time_s", "end_time_s") for text in POISON_GOALS[:4]],
        interface.RUN_CONFIG: ['{"node": 123}', "{", '"just a string"']})
    assert recorder["process"].poll() is None, "recorder died"
    assert wait_until(lambda: recorder["probe"].spin_until(
        lambda: d.value("recorder", "dropped_run_config") == 3, 0.2), 5.0), d.latest
    assert d.value("recorder", "dropped_move/goal") == len(POISON_GOALS)
    assert d.value("recorder", "dropped_move/result") == 4
    assert _bags(recorder["cwd"]) == [], "a forged goal opened a bag"
    assert {p.name for p in recorder["cwd"].iterdir()} <= {"bags"}, "written outside bags/"
    _publish_counted(recorder, {interface.GOAL: [json.dumps(
        {"goal_id": 7, "start_time_s": 0.0, "strategy": "pid"})]})
    _publish_counted(recorder, {interface.RESULT: [json.dumps(
        {"goal_id": 7, "code": "SUCCEEDED", "end_time_s": 0.0})]})
    assert wait_until(lambda: [n.split("_", 1)[1] for n in _bags(recorder["cwd"])] == ["goal0007_pid"],
                      10.0), _bags(recorder["cwd"])


json_fields = st.dictionaries(
    st.sampled_from(["goal_id", "start_time_s", "end_time_s", "strategy", "node"]),
    st.one_of(st.none(), st.booleans(), st.floats(), st.text(max_size=20),
              st.integers(-2**40, 0), st.integers(2**31, 2**70)))
random_strings = st.tuples(st.sampled_from([*LATCHED_TOPICS, interface.FEEDBACK,
                                            interface.CONTROLLER_EVENTS]),
                           st.one_of(st.text(max_size=80), json_fields.map(json.dumps)))


@PROPERTY
@given(st.lists(random_strings, min_size=60, max_size=90))
def test_recorder_survives_random_strings_without_opening_bags(recorder, drawn):
    bags = _bags(recorder["cwd"])
    by_topic: dict[str, list[str]] = {}
    for topic, text in drawn:
        by_topic.setdefault(topic, []).append(text)
    _publish_counted(recorder, by_topic)
    assert recorder["process"].poll() is None, "recorder died"
    assert _bags(recorder["cwd"]) == bags


def test_a_latched_poison_goal_does_not_stop_a_later_recorder(recorder, tmp_path):
    """The probe's latched goal publisher holds poison goals; a recorder started now records."""
    # the last ones latched (whatever earlier tests of the file published), within the depth
    # that a new recorder's latched subscription takes (10)
    _publish_counted(recorder, {interface.GOAL: POISON_GOALS})
    later = _recorder(recorder["domain"], tmp_path, "recorder2")
    d = recorder["diagnostics"]
    try:
        assert recorder["probe"].spin_until(
            lambda: d.value("recorder2", "dropped_move/goal") >= len(POISON_GOALS), 30.0), \
            (later.poll(), d.latest.get(f"{NS}/recorder2"))
        _publish_counted(recorder, {interface.GOAL: [json.dumps(
            {"goal_id": 9, "start_time_s": 0.0, "strategy": "reset_pid"})]}, node="recorder2")
        _publish_counted(recorder, {interface.RESULT: [json.dumps(
            {"goal_id": 9, "code": "SUCCEEDED", "end_time_s": 0.0})]}, node="recorder2")
        assert wait_until(lambda: [n.split("_", 1)[1] for n in _bags(tmp_path)] == ["goal0009_reset_pid"],
                          10.0), _bags(tmp_path)
        assert later.poll() is None, "the latched poison goals stopped a new recorder"
    finally:
        code, _, err = stop(later)
    assert code == 0, err


# -- bring-up: unusable record folders, discovery range -------------------------------------------
def test_bringup_refuses_an_unusable_record_dir_in_one_line(tmp_path):
    import subprocess
    from ros_helpers import ros_env
    (tmp_path / "123").write_text("a file, not a folder")
    for folder, reason in (("123", "File exists"), ("123/bags", "Not a directory")):
        run = subprocess.run([bin_path("stage-bringup"), "--record-dir", folder], cwd=tmp_path,
                             env=ros_env(fresh_domain()), capture_output=True, text=True, timeout=60)
        assert run.returncode == 2, run.stderr
        assert run.stderr.strip().splitlines() == [f"stage-bringup: --record-dir {folder}: "
                                                   + run.stderr.split(": ", 2)[2].strip()]
        assert reason in run.stderr and "Traceback" not in run.stderr


def test_discovery_is_localhost_unless_the_user_chose(monkeypatch):
    from stage_control.nodes.node_health import LOCALHOST_PROFILE, set_discovery_range
    for name in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOCALHOST_ONLY", "RMW_IMPLEMENTATION",
                 "FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):
        monkeypatch.delenv(name, raising=False)
    # no setting and no profile: the shipped loopback profile, the range left to Fast DDS
    assert set_discovery_range() == "SYSTEM_DEFAULT"
    assert os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(LOCALHOST_PROFILE)
    assert LOCALHOST_PROFILE.is_file()
    assert set_discovery_range() == "SYSTEM_DEFAULT"    # what a node started by the bring-up sees
    assert set_discovery_range("subnet") == "SUBNET"    # an explicit choice wins, without the profile
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
    assert set_discovery_range() == "SUBNET"            # the user's setting is kept
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", "/their/profile.xml")
    assert set_discovery_range("localhost") == "LOCALHOST"   # their own profile: rmw's LOCALHOST
    assert os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/their/profile.xml"


def _env_on_the_shipped_profile(domain: int) -> dict:
    """A test node's environment without a discovery setting or profile: the nodes then take
    the shipped loopback profile, as a user's do."""
    from ros_helpers import ros_env
    env = ros_env(domain)
    for name in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE"):
        env.pop(name)
    return env


def test_on_the_shipped_profile_fast_dds_logs_to_stderr_not_into_stdout():
    """A node on the loopback profile (no discovery setting) keeps Fast DDS's log lines off its
    stdout, where the bring-up prints that the stage is up.  Domain 233 makes Fast DDS log
    an error on every run ("port number too high"); it then prints the text once more itself,
    plainly, and exits: that line is not its log's and stays on stdout."""
    import re
    import subprocess
    run = subprocess.run([bin_path("motor_encoder_node")], env=_env_on_the_shipped_profile(233),
                         capture_output=True, text=True, timeout=60)
    assert run.returncode != 0
    logged = re.compile(r"\[(\x1b\[[0-9;]*m)*RTPS(\x1b\[[0-9;]*m)* Error\]")   # its category
    assert logged.search(run.stderr), (run.stdout, run.stderr)
    assert not logged.search(run.stdout), run.stdout


def _udp_addresses(pid: int) -> set[str]:
    """Local addresses (``a.b.c.d:port``) of the UDP sockets process ``pid`` holds (/proc/net/udp)."""
    import socket as sockets
    import struct
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for line in Path(f"/proc/{pid}/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[9] in inodes:
            address, port = fields[1].split(":")
            found.add(f"{sockets.inet_ntoa(struct.pack('<I', int(address, 16)))}:{int(port, 16)}")
    return found


def test_bringup_starts_its_nodes_localhost_only_by_default():
    """With no discovery setting in the environment, every node process gets the loopback
    profile, and every UDP socket it binds is on 127.0.0.1 (or a multicast group joined there)."""
    import ipaddress
    import signal as signals
    import subprocess
    from stage_control.nodes.node_health import LOCALHOST_PROFILE
    env = _env_on_the_shipped_profile(fresh_domain())
    bringup = subprocess.Popen([bin_path("stage-bringup"), "--no-record", "--no-compose"], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True)
    try:
        children: list[int] = []

        def find_children() -> bool:
            children[:] = [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()
                           and _parent(p) == bringup.pid]
            # a child shows the bring-up's command line and environment until it has exec'd
            return len(children) == 4 and all(b"--ros-args" in _cmdline(pid) for pid in children)
        assert wait_until(find_children, 30.0), children
        for pid in children:
            environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
            assert b"ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT" in environ
            assert f"FASTRTPS_DEFAULT_PROFILES_FILE={LOCALHOST_PROFILE}".encode() in environ
        # the participant binds its sockets in rclpy.init, which comes after the imports
        assert wait_until(lambda: all(len(_udp_addresses(pid)) >= 4 for pid in children), 60.0), \
            {pid: _udp_addresses(pid) for pid in children}
        for pid in children:
            for address in _udp_addresses(pid):
                host = ipaddress.IPv4Address(address.split(":")[0])
                assert host.is_loopback or host.is_multicast, (pid, sorted(_udp_addresses(pid)))
    finally:
        os.killpg(bringup.pid, signals.SIGINT)
        stop(bringup, timeout=20.0)


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _parent(proc: Path) -> int:
    try:
        return int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return -1
