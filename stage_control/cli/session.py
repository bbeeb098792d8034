"""A stage brought up by ``stage-bringup`` for one job, with a client on it: what the demo and
``stage-repeat --nodes`` share."""
from __future__ import annotations

import math
import os
import random
import signal
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

from stage_control import interface


def local_environment() -> dict:
    """Localhost-only discovery on the user's domain, or a random private one."""
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(random.randint(100, 199)))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


class BringupFailed(RuntimeError):
    """The stage did not come up (its bring-up's error output, or a time-out)."""


class StageSession:
    """The client of a brought-up stage and the latest stage time of ``controller/state``."""

    def __init__(self, client, node) -> None:
        self.client = client
        self.node = node
        self.stage_time = -math.inf    # s; -inf until the first controller sample

    def _on_state(self, message) -> None:
        self.stage_time = message.data[interface.state_index("time")]

    def run_to(self, stage_time: float, timeout: float) -> bool:
        """Spin until the controller has reached ``stage_time`` (s) or ``timeout`` wall s pass."""
        return self.client.spin_until(lambda: self.stage_time >= stage_time - 1e-9, timeout)


@contextmanager
def stage_session(setup: str | Path, record_dir: Path, env: dict, node_name: str):
    """Bring the stage of parameter file ``setup`` up (recording into ``record_dir``), yield a
    :class:`StageSession` once its controller and recorder are there, and shut it down after."""
    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import Float64MultiArray
    from stage_control.nodes.client import StageClient
    bringup = subprocess.Popen(
        [str(Path(sys.executable).parent / "stage-bringup"), str(setup), "--record-dir", str(record_dir)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    context = Context()
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    rclpy.init(context=context, args=["--ros-args"])
    node = rclpy.create_node(node_name, context=context)
    try:
        session = StageSession(StageClient(node), node)
        state_topic = f"/stage/{interface.CONTROLLER_STATE}"
        node.create_subscription(Float64MultiArray, state_topic, session._on_state,
                                 interface.stream_qos())
        # the recorder and us, seen by us and by the controller
        ready = session.client.wait_for_server(60.0) and session.client.spin_until(
            lambda: node.count_subscribers(state_topic) >= 2, 30.0) and \
            session.client.wait_for_state_subscribers(2, 30.0)
        if not ready or bringup.poll() is not None:
            raise BringupFailed("bring-up failed: " + (bringup.stderr.read() if bringup.poll() is not None
                                                       else "timeout"))
        yield session
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        bringup.send_signal(signal.SIGINT)
        try:
            bringup.wait(30.0)
        except subprocess.TimeoutExpired:
            os.killpg(bringup.pid, signal.SIGKILL)
            bringup.wait()
