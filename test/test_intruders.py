"""Intruders on the stage's domain (issue 22, items 3, 4 and 5), through real node processes.

* A stranger's goal on ``move/goal`` and its commands do not open the idle plant.
* A second node named like one of the stage's (here: the controller) makes the controller
  refuse moves, with the names, until it is gone.
* A full disk (a small tmpfs as the record folder): the recorder names the goal it could not
  write, the controller refuses moves while the recorder cannot write, and the next bag's
  metadata names the lost goal.

One composed stage serves the first two checks; the third has its own, recording stage.
"""
from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from ros_helpers import LatestStatuses, RosProbe, fresh_domain, recording_client, start_composed, stop, wait_until
from stage_control import interface
from stage_control.bags.recording import PROBE_BYTES, UNRECORDED_KEY

NS = "/stage"


class Statuses(LatestStatuses):
    """ros_helpers.LatestStatuses: the latest /diagnostics status per node: {name: (level, message, {key: value})}."""

    def of(self, node: str) -> tuple[int, str, dict]:
        return self.latest.get(f"{NS}/{node}", (-1, "", {}))


def _client(domain: int, name: str):
    from stage_control.nodes.client import StageClient
    probe = RosProbe(domain, name)
    client = StageClient(probe.node, executor=probe.executor)
    assert client.wait_for_server(40.0), "the stage did not come up"
    return probe, client


@pytest.fixture(scope="module")
def stage():
    from sensor_msgs.msg import JointState
    domain = fresh_domain()
    process = start_composed(domain)
    try:
        probe, client = _client(domain, "intruder_probe")
    except BaseException:   # the stage did not come up: it must not outlive this test run
        stop(process)
        raise
    states: list = []
    probe.node.create_subscription(JointState, f"{NS}/{interface.TRUE_STATE}", states.append,
                                   interface.stream_qos())
    statuses = Statuses(probe)
    try:
        assert probe.spin_until(lambda: states and statuses.of("plant")[2].get("source_goal")
                                == "controller", 30.0), statuses.latest
        yield {"probe": probe, "client": client, "states": states, "statuses": statuses,
               "process": process}
    finally:
        probe.close()
        stop(process)


def _sample(state) -> int:
    return round((state.header.stamp.sec + state.header.stamp.nanosec * 1e-9) / 1e-3)


def _move_succeeds(client, target: float) -> None:
    answer = client.request_move(target, strategy="reset_pid", alpha=1.0, dwell=0.2, goal_timeout=5.0)
    assert answer.accepted, answer
    result = client.wait_result(answer.goal_id, 60.0)
    assert result is not None and result["code"] == interface.SUCCEEDED, result


def test_a_strangers_goal_and_commands_do_not_move_the_idle_plant(stage):
    """The issue's attack: a latched goal from another node (start a million seconds away,
    and one that starts now), then 200 commands of 5 kN stamped with the plant's sample."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from std_msgs.msg import String
    probe, states, statuses = stage["probe"], stage["states"], stage["statuses"]
    forger = rclpy.create_node("forger", context=probe.context)
    probe.executor.add_node(forger)
    goal = forger.create_publisher(String, f"{NS}/{interface.GOAL}", interface.latched_qos())
    command = forger.create_publisher(WrenchStamped, f"{NS}/{interface.COMMAND}", interface.stream_qos())
    try:
        assert probe.spin_until(lambda: goal.get_subscription_count() >= 2      # plant, client
                                and command.get_subscription_count() >= 1, 10.0)
        before = states[-1]
        k = _sample(before)
        plant = lambda: statuses.of("plant")[2]  # noqa: E731
        for start in (1.0e6, k * 1e-3):   # one at a time: the latched topic keeps the last one
            counted = int(plant().get("untrusted_goal", 0))
            goal.publish(String(data=json.dumps({"goal_id": 900, "strategy": "pid",
                                                 "start_time_s": start})))
            assert probe.spin_until(lambda: int(plant().get("untrusted_goal", 0)) > counted,
                                    15.0), plant()
        message = WrenchStamped()
        message.header.frame_id = "motor"
        message.header.stamp.sec, message.header.stamp.nanosec = interface.seconds_to_stamp_fields(k * 1e-3)
        message.wrench.force.x = 5000.0
        for group in (90, 90, 20):   # below the plant's subscription depth (100), each counted
            counted = int(plant().get("untrusted_command", 0))
            for _ in range(group):
                command.publish(message)
            assert probe.spin_until(lambda: int(plant().get("untrusted_command", 0))
                                    >= counted + group, 15.0), plant()
        level, text, _ = statuses.of("plant")
        assert level == 2 and "/forger" in text, text
        assert _sample(states[-1]) == k and tuple(states[-1].position) == tuple(before.position)
    finally:
        forger.destroy_node()
    # the stranger gone, the controller's moves run again
    assert probe.spin_until(lambda: statuses.of("plant")[2].get("source_goal") == "controller"
                            and statuses.of("plant")[2].get("source_command") == "controller", 15.0)
    _move_succeeds(stage["client"], 0.5e-6)


def test_a_second_controller_refuses_moves_until_it_is_gone(stage):
    import rclpy
    probe, client, statuses = stage["probe"], stage["client"], stage["statuses"]
    twin = rclpy.create_node(interface.CONTROLLER_NODE, namespace=NS, context=probe.context)
    try:
        assert probe.spin_until(lambda: statuses.of("controller")[0] == 2, 15.0), statuses.latest
        assert "/stage/controller (2 nodes)" in statuses.of("controller")[1]
        # both controllers get the request; the real one refuses, the twin has no such service
        answer = client.request_move(1.0e-6)
        assert not answer.accepted and "/stage/controller (2 nodes)" in answer.reason, answer
    finally:
        twin.destroy_node()
    assert probe.spin_until(lambda: statuses.of("controller")[0] == 0, 15.0), statuses.latest
    _move_succeeds(client, 1.0e-6)


# -- a full disk --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_disk(tmp_path_factory):
    """A 1 MiB tmpfs (needs root, as on the test machine); the recording stage writes there."""
    folder = tmp_path_factory.mktemp("small_disk")
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(folder)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def test_a_full_disk_is_named_as_loss_and_refuses_moves_until_it_has_room(small_disk):
    domain = fresh_domain()
    process = start_composed(domain, record_dir=str(small_disk))
    probe, client = recording_client(domain, "disk_probe")
    statuses = Statuses(probe)
    recorder = lambda: statuses.of("recorder")  # noqa: E731
    try:
        # a filler leaves less room than the recorder's probe needs, and fewer than one move's
        # bag: the move fills the disk, and the segment the recorder gives up frees too little
        free = shutil.disk_usage(small_disk).free
        (small_disk / "filler").write_bytes(b"\0" * max(0, free - PROBE_BYTES // 2))
        _move_succeeds(client, 1.0e-6)
        assert probe.spin_until(lambda: recorder()[2].get("write_error"), 5.0), recorder()
        level, text, values = recorder()
        assert level == 2 and "No space left on device" in values["write_error"], recorder()
        assert int(values["lost_samples"]) > 0
        assert probe.spin_until(lambda: "not recorded" in recorder()[1], 15.0), recorder()
        lost_goal = client.goals and max(g["goal_id"] for g in client.goals.values())
        assert f"goals {lost_goal}" in recorder()[1], recorder()
        # no new move while the recorder cannot write
        assert probe.spin_until(lambda: statuses.of("controller")[0] == 2, 5.0)
        answer = client.request_move(0.0)
        assert not answer.accepted and "recorder cannot write" in answer.reason, answer
        # room again: the recorder finds it, moves start, and the next bag names the lost goal
        for entry in small_disk.iterdir():
            shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
        assert probe.spin_until(lambda: not recorder()[2].get("write_error")
                                and statuses.of("controller")[0] == 0, 10.0), statuses.latest
        before = set(small_disk.iterdir())
        _move_succeeds(client, 0.0)
        assert wait_until(lambda: any((bag / "metadata.yaml").is_file()
                                      for bag in set(small_disk.iterdir()) - before), 10.0)
        bag = next(bag for bag in set(small_disk.iterdir()) - before
                   if (bag / "metadata.yaml").is_file())
        import yaml
        info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        unrecorded = json.loads(info["custom_data"][UNRECORDED_KEY])
        assert [g["goal_id"] for entry in unrecorded for g in entry["goals"]] == [lost_goal], unrecorded
        assert unrecorded[0]["lost_true_state"] > 0 and "Errno 28" in unrecorded[0]["error"]
    finally:
        probe.close()
        stop(process, timeout=20.0)
