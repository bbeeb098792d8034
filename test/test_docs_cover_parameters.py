"""Every parameter a node declares is documented in msg_docs/ (the ROS contract for users).

The nodes are built in this process for each mode (lockstep and realtime declare different
parameters) and asked for their parameter names; each name must appear in backticks in
msg_docs/*.md.  A name with a dot (``friction_motor.static_pos``) is documented by the
pattern of its prefix (``friction_<mass>.``) and its field in backticks.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "msg_docs"
#: rclpy's own parameters, documented by ROS
ROS_PARAMETERS = {"use_sim_time", "start_type_description_service"}


def _documented_names() -> set[str]:
    text = "\n".join(path.read_text() for path in DOCS.glob("*.md"))
    return set(re.findall(r"`([^`\s]+)`", text))


def _declared(factory, arguments: list[str]) -> set[str]:
    import rclpy
    rclpy.init(args=["test", "--ros-args", *arguments])
    try:
        node = factory()
        try:
            return set(node._parameters)
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown()


def _factories():
    from stage_control.bridge.bridge_node import HardwareBridge
    from stage_control.nodes.controller_node import ControllerNode
    from stage_control.nodes.recorder_node import RecorderNode
    from stage_control.nodes.encoder_node import EncoderNode
    from stage_control.nodes.plant_node import PlantNode
    return {"plant": PlantNode, "motor_encoder": lambda: EncoderNode("motor"),
            "controller": ControllerNode, "recorder": RecorderNode, "hardware_bridge": HardwareBridge}


@pytest.mark.parametrize("node,mode", [
    ("plant", "lockstep"), ("plant", "realtime"), ("controller", "lockstep"),
    ("controller", "realtime"), ("motor_encoder", None), ("recorder", None),
    ("hardware_bridge", None)])
def test_every_declared_parameter_is_in_msg_docs(node, mode, tmp_path):
    arguments = {"plant": ["-p", f"mode:={mode}"], "controller": ["-p", f"mode:={mode}"],
                 "recorder": ["-p", f"output_dir:={tmp_path}"],
                 "hardware_bridge": ["-p", "bind_port:=0"]}.get(node, [])
    documented = _documented_names()
    missing = []
    for name in sorted(_declared(_factories()[node], arguments) - ROS_PARAMETERS):
        prefix, dot, field = name.rpartition(".")
        pattern = re.sub(r"_(motor|carriage)$", "_<mass>", prefix) + "."
        if name in documented or (dot and field in documented and any(
                token.startswith(pattern) for token in documented)):
            continue
        missing.append(name)
    assert not missing, f"{node} ({mode}) parameters not in msg_docs/: {missing}"
