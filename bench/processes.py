"""What the benchmarks that start node processes share: their environment and their shutdown."""
from __future__ import annotations

import os
import signal
import subprocess
import time


def ros_env(domain: int) -> dict:
    """Environment of a node process on a private, localhost-only ROS domain."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


def stop_all(processes, timeout: float = 10.0) -> None:
    """SIGINT every process still running, wait ``timeout`` s in all, then SIGKILL the rest
    (its whole process group when it leads one)."""
    for process in processes:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout
    for process in processes:
        try:
            process.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(process.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                process.kill()
            process.wait()
