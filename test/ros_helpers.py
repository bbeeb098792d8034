"""Fixtures' plumbing for tests that start real node processes.

Every test session draws its own ``ROS_DOMAIN_ID`` and uses localhost-only
discovery, so parallel runs on one machine never see each other.  Waits are
bounded and poll a condition; nothing sleeps to synchronise.
"""
from __future__ import annotations

import fcntl
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
#: Fast DDS profile of every test process: a short participant announcement period
DISCOVERY_PROFILE = Path(__file__).with_name("fastdds_discovery.xml")
_DOMAINS = list(range(150, 230))
random.Random(os.getpid() ^ int(time.time())).shuffle(_DOMAINS)


#: one lock file per domain, held while the test module that took it runs: test runs of
#: several worktrees on one machine then never share a domain (their nodes would hear each other)
_LOCK_DIR = Path(os.environ.get("TMPDIR", "/tmp")) / "stage_control_test_domains"
_held_locks: list[tuple[int, object]] = []    # (domain, locked file), in the order taken


def fresh_domain() -> int:
    """A domain id not used by any other fixture of this session nor by another test run here."""
    _LOCK_DIR.mkdir(exist_ok=True)
    for _ in range(len(_DOMAINS)):
        domain = _DOMAINS.pop()
        lock = open(_LOCK_DIR / f"{domain}.lock", "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()   # another test run on this machine has it: try it again last
            _DOMAINS.insert(0, domain)
            continue
        _held_locks.append((domain, lock))
        return domain
    raise RuntimeError("no free test domain left in 150-229")


def domains_held() -> int:
    """How many domains this session holds (a mark for :func:`release_domains`)."""
    return len(_held_locks)


def release_domains(mark: int) -> None:
    """Unlock the domains taken since ``domains_held()`` returned ``mark`` (their processes
    have ended); they are taken again only after every other free domain."""
    while len(_held_locks) > mark:
        domain, lock = _held_locks.pop()
        lock.close()
        _DOMAINS.insert(0, domain)


def ros_env(domain: int, **extra) -> dict:
    """Environment of a node process on an isolated, localhost-only domain.

    Fast DDS takes its transports from rmw_fastrtps' localhost range, shared memory included
    (``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` does not change that: a node started with it made its
    ``fastrtps_port*`` files in /dev/shm all the same).  The tests SIGKILL nodes on purpose,
    and a killed process leaves its segments and port locks behind, which later participants
    report as errors; ``DISCOVERY_PROFILE`` sends Fast DDS's log to stderr, away from the
    console scripts' stdout that tests read.  Its participants announce themselves every 0.3 s
    instead of 3 s: processes started together, as a bring-up starts its nodes, are otherwise
    often seen only at the next announcement.  A node ends with the process that started it
    (``STAGE_CONTROL_STOP_WITH_PARENT``): a stage a failed fixture left running outlived its
    test run once and answered on a domain the next run took (two plants, three controllers).
    """
    from stage_control.nodes.base import STOP_WITH_PARENT_ENV
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               FASTRTPS_DEFAULT_PROFILES_FILE=str(DISCOVERY_PROFILE),
               PYTHONUNBUFFERED="1", **{STOP_WITH_PARENT_ENV: "1", **extra})
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


def start(command: list[str], domain: int, cwd=None, **extra) -> subprocess.Popen:
    """Start a process (its own session, output captured) on ``domain``."""
    return subprocess.Popen(command, env=ros_env(domain, **extra), cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def stop(process: subprocess.Popen, sig=signal.SIGINT, timeout: float = 10.0) -> tuple[int, str, str]:
    """Signal, wait (kill after ``timeout``), return ``(code, stdout, stderr)``."""
    if process.poll() is None:
        process.send_signal(sig)
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        out, err = process.communicate()
    return process.returncode, out, err


def stop_all(processes: dict, sig=signal.SIGINT, timeout: float = 10.0) -> dict:
    """:func:`stop` for every process of ``{name: Popen}`` at once: all are signalled first, so
    their shut-downs overlap; ``{name: (code, stdout, stderr)}``."""
    for process in processes.values():
        if process.poll() is None:
            process.send_signal(sig)
    return {name: stop(process, sig, timeout) for name, process in processes.items()}


def wait_until(predicate, timeout: float, poll: float = 0.05) -> bool:
    """Poll ``predicate`` until it holds or ``timeout`` s pass."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll)
    return bool(predicate())


class RosProbe:
    """An rclpy node in the test process on ``domain`` (its own context)."""

    def __init__(self, domain: int, name: str = "test_probe", namespace: str = "/") -> None:
        """``name`` and ``namespace`` of the probe's node: a probe that stands in for the stage's
        controller (``controller`` in the stage's namespace) is the one source whose move
        inputs the plant and the bridge take (stage_control/nodes/stage_graph.py)."""
        os.environ.update(ros_env(domain))
        import rclpy
        from rclpy.context import Context
        self.rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, args=["--ros-args"])
        self.node = rclpy.create_node(name, namespace=namespace, context=self.context)
        from rclpy.executors import SingleThreadedExecutor
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, predicate, timeout: float) -> bool:
        """Process callbacks until ``predicate()`` or ``timeout`` s."""
        from stage_control.nodes.base import spin_until
        return spin_until(self.executor, predicate, timeout)

    def call(self, client, request, timeout: float, attempts: int = 3):
        """``client``'s answer to ``request`` (None if none in ``timeout`` s), asked again when an
        answer does not come within its share of the time: a request sent just after the
        service showed up can be answered before the server's reply writer has found this
        client (rmw_fastrtps waits at most 100 ms for it), and that reply is lost (seen at
        load 5, with no answer in 20 s)."""
        for _ in range(attempts):
            future = client.call_async(request)
            if self.spin_until(future.done, timeout / attempts):
                return future.result()
            client.remove_pending_request(future)
        return None

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


class LatestStatuses:
    """The latest /diagnostics status of every node, as {name: (level, message, {key: value})}."""

    def __init__(self, probe: "RosProbe") -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        self.latest: dict[str, tuple[int, str, dict]] = {}
        from stage_control import interface
        probe.node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS, self._on, 50)

    def _on(self, array) -> None:
        for status in array.status:
            level = status.level[0] if isinstance(status.level, bytes) else int(status.level)
            self.latest[status.name] = (level, status.message,
                                        {kv.key: kv.value for kv in status.values})


def bin_path(name: str) -> str:
    """A console script of this environment."""
    return str(BIN / name)


def start_nodes(domain: int, config: str = "nano_stage", record_dir=None, namespace="/stage",
                cwd=None) -> dict:
    """Start the stage's nodes one process each (as the bring-up does); name -> Popen."""
    from stage_control.nodes import bringup
    params = bringup.resolve_config(config)
    nodes = list(bringup.NODES) + ([bringup.RECORDER] if record_dir is not None else [])
    processes = {}
    for name, target in nodes:
        extra = []
        if record_dir is not None and name == bringup.RECORDER[0]:
            extra = ["-p", f"output_dir:={record_dir}"]
        elif record_dir is not None and name == "plant":
            extra = ["-p", "wait_for_recorder:=true"]
        elif record_dir is not None and name == "controller":
            extra = ["-p", "require_recording:=true"]
        processes[name] = start(bringup.node_command(target, namespace, params, extra), domain, cwd=cwd)
    return processes


def start_composed(domain: int, config: str = "nano_stage", record_dir=None, namespace="/stage",
                   extra=(), names=None) -> subprocess.Popen:
    """Start plant, encoders and controller (``names``: those nodes only; and with ``record_dir``
    the recorder) in one ``stage_container`` process, as the bring-up composes a lockstep stage;
    ``extra``: more ``--ros-args`` (a ``-p`` reaches every node of the process, each takes what
    it declares)."""
    from stage_control.nodes import bringup
    names = [name for name, _ in bringup.NODES] if names is None else list(names)
    args = list(extra)
    if record_dir is not None:
        names.append(bringup.RECORDER[0])
        args += ["-p", "wait_for_recorder:=true", "-p", "require_recording:=true",
                 "-p", f"output_dir:={record_dir}"]
    return start([bin_path("stage_container"), "--nodes", ",".join(names), "--ros-args", "-r",
                  f"__ns:={namespace}", "--params-file", str(bringup.resolve_config(config)), *args],
                 domain)


def recording_client(domain: int, name: str, timeout: float = 40.0):
    """``(RosProbe, StageClient)`` on a stage that records: the controller is up, the recorder
    subscribes to controller/state and the controller reports it matched (so a bag gets the
    next move's first sample)."""
    from stage_control import interface
    from stage_control.nodes.client import StageClient
    probe = RosProbe(domain, name)
    client = StageClient(probe.node, executor=probe.executor)
    assert client.wait_for_server(timeout), "the stage did not come up"
    topic = f"/stage/{interface.CONTROLLER_STATE}"
    assert probe.spin_until(lambda: probe.node.count_subscribers(topic) >= 1, 30.0)  # the recorder
    assert client.wait_for_state_subscribers(1, 30.0)   # ... and the controller knows it
    return probe, client
