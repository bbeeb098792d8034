"""Lockstep throughput over ROS against a raw rclpy ping-pong with the same hops.

Four runs in this one invocation, one after the other, each on its own private
``ROS_DOMAIN_ID`` with localhost discovery:

* **lockstep**: the stage's plant, motor and carriage encoders and controller
  (``nano_stage`` parameters, lockstep, no recorder), each in its own process,
  as ``stage-bringup --no-compose`` starts them.
* **composed**: the same four nodes in one ``stage_container`` process on one
  events executor, as ``stage-bringup`` (``--compose``) starts them.  One long move (PID, ``goal_timeout`` of stage time, a dwell
  too long to ever settle, so it ends with TIMEOUT) runs; samples per wall
  second = samples of the goal (from ``move/goal`` start and the result's
  ``end_time_s``) over the wall time between the goal announcement and the result.
* **ping-pong**: four bare rclpy processes with the same message types, QoS
  (``interface.stream_qos()``) and executor (``EventsExecutor``) and the same
  hops per sample: a source publishes a JointState stamped ``k`` -> two relays
  each publish a one-joint JointState -> a joiner waits for both readings of ``k``
  and answers with a WrenchStamped -> the source publishes ``k + 1``.  No
  physics, no control law: the transport floor.
* **in-process ping-pong**: the same four bare nodes in one process on one
  events executor: the floor of the composed stage.

In each run, the move (or ping-pong) lasts ``--duration`` s of stage time at 1 kHz.
Last line: ``lockstep_samples_per_s= composed_samples_per_s= pingpong_samples_per_s=
inproc_pingpong_samples_per_s= ratio=`` with ratio = composed / in-process ping-pong.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from stage_control import interface  # noqa: E402
from processes import ros_env, stop_all  # noqa: E402

RELAY_TOPICS = ("pp/relay_a", "pp/relay_b")


# -- the ping-pong roles (run as child processes: ``lockstep.py --role NAME``) --------------
def _spin(node, until=lambda: False) -> None:
    from rclpy.experimental import EventsExecutor
    executor = EventsExecutor()
    executor.add_node(node)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    signal.signal(signal.SIGINT, lambda *_: stop.append(True))
    while not stop and not until():
        executor.spin_once(timeout_sec=0.1)


def _relay_node(index: int):
    import rclpy
    from sensor_msgs.msg import JointState
    node = rclpy.create_node(f"pp_relay_{index}")
    qos = interface.stream_qos()
    publisher = node.create_publisher(JointState, RELAY_TOPICS[index], qos)
    name = [interface.JOINTS[index]]

    def on_state(state):
        message = JointState()
        message.header.stamp = state.header.stamp
        message.name = name
        message.position = [state.position[index]]
        publisher.publish(message)

    node.create_subscription(JointState, "pp/state", on_state, qos)
    return node


def _joiner_node():
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    node = rclpy.create_node("pp_joiner")
    qos = interface.stream_qos()
    publisher = node.create_publisher(WrenchStamped, "pp/command", qos)
    latest = [None, None]

    def on_reading(index, message):
        key = (message.header.stamp.sec, message.header.stamp.nanosec)
        latest[index] = key
        if latest[0] == latest[1]:
            command = WrenchStamped()
            command.header.stamp = message.header.stamp
            command.wrench.force.x = message.position[0]
            publisher.publish(command)

    for index, topic in enumerate(RELAY_TOPICS):
        node.create_subscription(JointState, topic, lambda m, i=index: on_reading(i, m), qos)
    return node


def _run_source(samples: int, others=()) -> None:
    """The source (and ``others`` nodes, in-process) on one events executor; prints the JSON report."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    from stage_control.nodes.base import stamp
    node = rclpy.create_node("pp_source")
    qos = interface.stream_qos()
    publisher = node.create_publisher(JointState, "pp/state", qos)
    state = {"k": 0, "start": None, "end": None}

    def publish():
        message = JointState()
        message.header.stamp = stamp(state["k"] * 1e-3)
        message.name = list(interface.JOINTS)
        message.position = [state["k"] * 1e-9, state["k"] * 1e-9]
        message.velocity = [0.0, 0.0]
        message.effort = [0.0, 0.0]
        publisher.publish(message)

    def on_command(message):
        k = round((message.header.stamp.sec + message.header.stamp.nanosec * 1e-9) / 1e-3)
        if k != state["k"] or state["end"] is not None:
            return
        state["k"] += 1
        if state["k"] == samples:
            state["end"] = time.perf_counter()
            return
        publish()

    node.create_subscription(WrenchStamped, "pp/command", on_command, qos)
    deadline = time.monotonic() + 60.0
    from rclpy.experimental import EventsExecutor
    executor = EventsExecutor()
    for each in (node, *others):
        executor.add_node(each)
    # every hop matched before the first sample
    while time.monotonic() < deadline and not (
            publisher.get_subscription_count() >= 2 and node.count_publishers("pp/command") >= 1
            and all(node.count_publishers(t) >= 1 for t in RELAY_TOPICS)
            and node.count_subscribers("pp/command") >= 1):
        executor.spin_once(timeout_sec=0.05)
    settle = time.monotonic() + 0.5  # let the joiner's and relays' own matching settle
    while time.monotonic() < settle:
        executor.spin_once(timeout_sec=0.05)
    state["start"] = time.perf_counter()
    publish()
    last_k, last_progress = 0, time.monotonic()
    while state["end"] is None and time.monotonic() < deadline + 120.0:
        executor.spin_once(timeout_sec=0.05)
        if state["k"] != last_k:
            last_k, last_progress = state["k"], time.monotonic()
        elif time.monotonic() - last_progress > 0.2:
            publish()  # a lost sample (never seen so far): re-send, as the plant does
            last_progress = time.monotonic()
    end = state["end"] or time.perf_counter()  # a stalled run reports the samples it did
    print(json.dumps({"samples": state["k"], "seconds": end - state["start"]}), flush=True)


def _role(role: str, samples: int) -> None:
    import rclpy
    rclpy.init()
    if role == "source":
        _run_source(samples)
    elif role == "inproc":  # all four in this process, on the source's executor
        _run_source(samples, (_relay_node(0), _relay_node(1), _joiner_node()))
    elif role == "joiner":
        _spin(_joiner_node())
    else:
        _spin(_relay_node(int(role[-1])))


# -- the parent -----------------------------------------------------------------------------
def run_pingpong(domain: int, samples: int, in_process: bool = False) -> float:
    """Raw ping-pong rate (samples/s): four processes, or the same four nodes in one process."""
    env = ros_env(domain)
    me = [sys.executable, str(Path(__file__).resolve()), "--role"]
    others = [] if in_process else [subprocess.Popen(me + [role], env=env, start_new_session=True)
                                    for role in ("relay0", "relay1", "joiner")]
    source = subprocess.Popen(me + ["inproc" if in_process else "source", "--samples", str(samples)],
                              env=env, stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, _ = source.communicate(timeout=300)
    finally:
        stop_all(others + [source])
    report = json.loads(out.strip().splitlines()[-1])
    label = "inproc_pingpong" if in_process else "pingpong"
    print(f"{label}: {report['samples']} samples in {report['seconds']:.2f} s", file=sys.stderr)
    return report["samples"] / report["seconds"]


def _profiled(command: list[str], name: str, directory: Path) -> list[str]:
    """The node command of the bring-up, run under cProfile (stats to ``directory/name.prof``)."""
    module, function = re.search(r"from (\S+) import (\w+)", command[2]).groups()
    code = (f"import cProfile, sys; from {module} import {function} as main; "
            f"profile = cProfile.Profile(); profile.enable()\n"
            f"try:\n    main(sys.argv)\nfinally:\n    profile.disable(); "
            f"profile.dump_stats({str(directory / (name + '.prof'))!r})")
    return [command[0], "-c", code, *command[3:]]


def run_lockstep(domain: int, duration: float, strategy: str, profile: Path | None = None,
                 composed: bool = False) -> float:
    import rclpy
    from rclpy.context import Context
    from stage_control.nodes import bringup
    from stage_control.nodes.client import StageClient
    env = ros_env(domain)
    params = bringup.resolve_config("nano_stage")
    if composed:
        report = Path(os.devnull)
        commands = {bringup.CONTAINER: bringup.container_command(
            [name for name, _ in bringup.NODES], "/stage", params, [], report)}
    else:
        commands = {name: bringup.node_command(target, "/stage", params, [])
                    for name, target in bringup.NODES}
    if profile is not None:
        profile.mkdir(parents=True, exist_ok=True)
        commands = {name: _profiled(command, name, profile) for name, command in commands.items()}
    processes = [subprocess.Popen(command, env=env, start_new_session=True)
                 for command in commands.values()]
    os.environ.update(env)
    context = Context()
    rclpy.init(context=context, args=["--ros-args"])
    node = rclpy.create_node("lockstep_bench", context=context)
    try:
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        client = StageClient(node, executor=executor)
        if not client.wait_for_server(60.0):
            raise RuntimeError("controller not reachable")
        # a short move first: every node matched and warmed up
        answer = client.request_move(1.0e-7, strategy=strategy, goal_timeout=0.2, dwell=1000.0)
        if not answer.accepted or client.wait_result(answer.goal_id, 60.0) is None:
            raise RuntimeError(f"warm-up move failed: {answer.reason}")
        started = time.perf_counter()
        answer = client.request_move(1.0e-6, strategy=strategy, goal_timeout=duration, dwell=1000.0)
        if not answer.accepted:
            raise RuntimeError(answer.reason)
        goal = next(g for g in client.goals.values() if g["goal_id"] == answer.goal_id)
        result = client.wait_result(answer.goal_id, 600.0)
        elapsed = time.perf_counter() - started
        if result is None:
            raise RuntimeError("no result")
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        stop_all(processes)
    samples = round((result["end_time_s"] - goal["start_time_s"]) / goal["sample_time_s"]) + 1
    label = "composed" if composed else "lockstep"
    print(f"{label}: {samples} samples in {elapsed:.2f} s ({result['code']})", file=sys.stderr)
    return samples / elapsed


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0,
                        help="stage time of the lockstep move (s); the ping-pong runs as many samples")
    parser.add_argument("--strategy", default="pid")
    parser.add_argument("--profile", type=Path, metavar="DIR",
                        help="run the stage's nodes under cProfile, stats to DIR/<node>.prof")
    parser.add_argument("--no-pingpong", action="store_true", help="lockstep only (with --profile)")
    parser.add_argument("--compose", action="store_true",
                        help="with --no-pingpong: the composed stage instead of one process per node")
    parser.add_argument("--role", choices=("source", "inproc", "relay0", "relay1", "joiner"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--samples", type=int, default=20000, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role is not None:
        return _role(args.role, args.samples)
    domains = random.Random(os.getpid() ^ time.time_ns()).sample(range(100, 150), 4)  # tests draw 150-229
    if args.no_pingpong:
        rate = run_lockstep(domains[0], args.duration, args.strategy, args.profile, composed=args.compose)
        print(f"{'composed' if args.compose else 'lockstep'}_samples_per_s={rate:.1f}")
        return None
    lockstep = run_lockstep(domains[0], args.duration, args.strategy, args.profile)
    composed = run_lockstep(domains[1], args.duration, args.strategy, composed=True)
    samples = round(args.duration / 1e-3)
    pingpong = run_pingpong(domains[2], samples)
    inproc = run_pingpong(domains[3], samples, in_process=True)
    print(f"lockstep_samples_per_s={lockstep:.1f} composed_samples_per_s={composed:.1f} "
          f"pingpong_samples_per_s={pingpong:.1f} inproc_pingpong_samples_per_s={inproc:.1f} "
          f"ratio={composed / inproc:.3f}")


if __name__ == "__main__":
    main()
