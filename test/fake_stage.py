"""A stand-in for the stage's nodes that publishes the contract's topics with known values.

Used two ways:

* as a process (``python test/fake_stage.py --goals 2 --samples 200``): one node
  in ``/stage`` publishes every recorded topic with the contract's QoS, the
  latched ``run_config`` (two publishers, "plant" and "controller") before
  anything else, then per goal the goal, the samples and the result; it prints
  ``published {json counts}`` and stays alive (latched topics) until SIGINT/SIGTERM
  or ``--linger`` seconds;
* as a library: :func:`goal_messages` gives the same messages in publish order,
  :func:`write_bag` writes them straight into a rosbag2 bag (no ROS graph), for
  the analysis tests and ``bench/analyze.py``.

Signals of goal ``g`` (sample ``k``, ``t = t0 + k dt``): the carriage reading is
``target + (start - target) exp(-t/tau) cos(w t)`` quantised to 1 nm, the motor
reading 2 nm above it; force ``-18 e``; resets at samples 20 and 40, a switch at 60.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

NAMESPACE = "/stage"
STRATEGIES = ("pid", "reset_pid")
SAMPLE_TIME = 1.0e-3
TAU, OMEGA, RESOLUTION = 0.02, 2 * math.pi * 25.0, 1.0e-9
PLANT = {"masses": [0.5, 0.5], "stiffness": 2000.0, "damping": 3.0,
         "ground_damping": [0.0, 0.0], "friction": [None, {"law": "coulomb", "level": 0.2}]}


def goal_info(goal_id: int, samples: int, strategies=STRATEGIES, alpha: float = 0.5) -> dict:
    """The goal message of goal ``goal_id`` (1-based)."""
    t0 = 1.0 + (goal_id - 1) * (samples + 100) * SAMPLE_TIME
    strategy = strategies[(goal_id - 1) % len(strategies)]
    return {"goal_id": goal_id, "setpoint_m": 1.0e-6, "start_m": 0.0, "strategy": strategy,
            "start_time_s": t0, "reference_end_s": t0, "band_m": 1.0e-8, "dwell_s": 0.02,
            "timeout_s": 10.0, "sample_time_s": SAMPLE_TIME,
            "controller": {"strategy": strategy, "kp": 18.0, "ki": 40.0, "kd": 2.5,
                           "alpha": alpha if strategy == "reset_pid" else 1.0}}


def carriage_reading(t: float, goal: dict) -> float:
    """The quantised carriage position of the known error signal (m)."""
    rel = t - goal["start_time_s"]
    target, start = goal["setpoint_m"], goal["start_m"]
    true = target + (start - target) * math.exp(-rel / TAU) * math.cos(OMEGA * rel)
    return round(true / RESOLUTION) * RESOLUTION


def run_configs() -> list[dict]:
    """The two latched run_config payloads."""
    return [{"node": "plant", "parameters": {"preset": "fake_stage", "use_sim_time": False},
             "package_version": "0.1.0", "plant": PLANT},
            {"node": "controller", "parameters": {"strategy": "pid", "kp": 18.0},
             "package_version": "0.1.0"}]


def goal_messages(goal_id: int, samples: int, strategies=STRATEGIES, alpha: float = 0.5):
    """``(contract topic, rclpy message)`` of one goal in publish order (goal ... result)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import WrenchStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String

    from stage_control import interface as api

    goal = goal_info(goal_id, samples, strategies, alpha)
    target, t0 = goal["setpoint_m"], goal["start_time_s"]
    yield api.GOAL, String(data=api.encode_json(goal))
    resets = 0
    for k in range(samples):
        t = t0 + k * SAMPLE_TIME
        sec, nanosec = api.seconds_to_stamp_fields(t)
        x2 = carriage_reading(t, goal)
        x1 = x2 + 2.0e-9
        error = x2 - target
        force = -18.0 * error
        friction = 0.1 * math.sin(k)
        true_state = JointState(name=list(api.JOINTS), position=[x1, x2],
                                velocity=[1e-6 * math.cos(k), 1e-6 * math.sin(k)],
                                effort=[force, friction])
        motor = JointState(name=["motor"], position=[x1])           # empty velocity, effort
        carriage = JointState(name=["carriage"], position=[x2], velocity=[0.0])
        command = WrenchStamped()
        command.wrench.force.x = force
        for message in (true_state, motor, carriage, command):
            message.header.stamp.sec, message.header.stamp.nanosec = sec, nanosec
        yield from ((api.TRUE_STATE, true_state), (api.MOTOR_ENCODER, motor),
                    (api.CARRIAGE_ENCODER, carriage), (api.COMMAND, command))
        if k in (20, 40, 60):
            kind = "switch" if k == 60 else "reset"
            resets += kind == "reset"
            event = {"goal_id": goal_id, "kind": kind, "time_s": t, "error_m": error}
            yield api.CONTROLLER_EVENTS, String(data=api.encode_json(event))
        state = {"time": t, "goal_id": goal_id, "reference": target, "reference_velocity": 0.0,
                 "measured_carriage": x2, "measured_motor": x1, "error": error, "force": force,
                 "proportional": force, "integral": 0.01 * k, "derivative": 0.0,
                 "phase": 1.0 if abs(error) > goal["band_m"] else 3.0, "mode": 1.0,
                 "resets": float(resets)}
        yield api.CONTROLLER_STATE, Float64MultiArray(
            data=[float(state[f]) for f in api.STATE_FIELDS])
        if k % 10 == 0:
            feedback = {"goal_id": goal_id, "time_s": t, "error_m": error, "phase": "settling",
                        "resets": resets}
            yield api.FEEDBACK, String(data=api.encode_json(feedback))
        clock = Clock()
        clock.clock.sec, clock.clock.nanosec = sec, nanosec
        yield api.CLOCK, clock
        if k == samples // 2:   # a status goes to the goal running when it arrives
            diagnostics = DiagnosticArray(status=[DiagnosticStatus(name="fake", message="ok")])
            diagnostics.header.stamp.sec, diagnostics.header.stamp.nanosec = sec, nanosec
            yield api.DIAGNOSTICS, diagnostics
    end = t0 + (samples - 1) * SAMPLE_TIME
    result = {"goal_id": goal_id, "code": api.SUCCEEDED, "message": "in position",
              "settling_time_s": None, "final_error_m": carriage_reading(end, goal) - target,
              "overshoot_m": 0.0, "resets": resets, "switches": 1,
              "start_time_s": goal["start_time_s"], "end_time_s": end, "states_published": samples}
    yield api.RESULT, String(data=api.encode_json(result))


def write_bag(path, goals: int, samples: int, strategies=STRATEGIES, alpha: float = 0.5,
              storage: str = "mcap") -> int:
    """Write the messages of ``goals`` goals into one bag, stamped as the recorder would; count."""
    from rclpy.serialization import serialize_message
    from rosbags.interfaces import Qos
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from std_msgs.msg import String

    from stage_control.bags import cdr
    from stage_control import interface as api
    from stage_control.bags.recording import OWN_STAMP, RECORDED_TOPICS, qos_to_rosbags

    typestore = get_typestore(Stores.ROS2_JAZZY)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    kinds = {name: (msgtype, kind, time_base == OWN_STAMP) for name, msgtype, kind, time_base in RECORDED_TOPICS}
    count = 0
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        connections = {}

        def write(topic: str, message, stamp: int) -> None:
            nonlocal count
            msgtype, kind, own_stamp = kinds[topic]
            if topic not in connections:
                qos: Qos = qos_to_rosbags(api.latched_qos() if kind == "latched" else api.stream_qos())
                name = topic if topic.startswith("/") else f"{NAMESPACE}/{topic}"
                connections[topic] = writer.add_connection(
                    name, msgtype, typestore=typestore, offered_qos_profiles=[qos])
            raw = serialize_message(message)
            if msgtype in ("sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray"):
                raw = raw[:cdr.message_length(raw, msgtype)]
            writer.write(connections[topic], cdr.header_stamp_ns(raw) if own_stamp else stamp, raw)
            count += 1

        for payload in run_configs():
            write(api.RUN_CONFIG, String(data=api.encode_json(payload)), 0)
        for goal_id in range(1, goals + 1):
            stamp = round(goal_info(goal_id, samples, strategies, alpha)["start_time_s"] * 1e9)
            for topic, message in goal_messages(goal_id, samples, strategies, alpha):
                if hasattr(message, "header"):
                    stamp = cdr.header_stamp_ns(serialize_message(message))
                write(topic, message, stamp)
    return count


def main(argv=None) -> int:
    """Publish as the stage would (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--goals", type=int, default=2)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--rate", type=float, default=1000.0, help="samples per wall second")
    parser.add_argument("--linger", type=float, default=30.0)
    args = parser.parse_args(argv)

    import rclpy
    from rclpy.node import Node
    from std_msgs.msg import String

    from stage_control import interface as api
    from stage_control.bags.recording import BEST_EFFORT, LATCHED, RECORDED_TOPICS

    rclpy.init()
    node = Node("fake_stage", namespace=NAMESPACE)
    publishers = {}
    for name, msgtype, kind, _ in RECORDED_TOPICS:
        package, sub, cls = msgtype.split("/")
        message_class = getattr(__import__(f"{package}.{sub}", fromlist=[cls]), cls)
        qos = api.latched_qos() if kind == LATCHED else (
            10 if kind == BEST_EFFORT else api.stream_qos())
        publishers[name] = node.create_publisher(message_class, name, qos)
    config_publishers = [publishers[api.RUN_CONFIG],
                         node.create_publisher(String, api.RUN_CONFIG, api.latched_qos())]
    for publisher, payload in zip(config_publishers, run_configs()):
        publisher.publish(String(data=api.encode_json(payload)))
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline and not all(
            p.get_subscription_count() >= 1 for p in publishers.values()):
        time.sleep(0.01)
    counts: dict[str, int] = {}
    start = time.monotonic()
    sample = 0
    for goal_id in range(1, args.goals + 1):
        for topic, message in goal_messages(goal_id, args.samples):
            if topic == api.CLOCK:                       # one clock message per sample: pace
                sample += 1
                delay = start + sample / args.rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            publishers[topic].publish(message)
            counts[topic] = counts.get(topic, 0) + 1
    counts[api.RUN_CONFIG] = 2
    print("published " + json.dumps(counts), flush=True)
    try:
        deadline = time.monotonic() + args.linger
        while time.monotonic() < deadline and rclpy.ok():   # rclpy's SIGTERM handler ends it
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
