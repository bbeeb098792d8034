"""Processes of the bridge tests: the target emulator (JSON lines on stdout), a free UDP port and
a shipped bridge config bound to it."""
from __future__ import annotations

import fcntl
import json
import os
import re
import secrets
import signal
import socket
import subprocess
import threading
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop, wait_until


#: ports handed out for bridges to bind: below Linux's ephemeral range (32768-60999), from which
#: the kernel gives the emulators and probes their own ports.  An ephemeral port comes back to
#: the next socket soon after it is closed, so a bridge bound to one can get the late datagrams
#: another test's peer still sends there (the likely source of 25 datagrams a TestChain bridge
#: counted malformed in one full run; the loopback emulator sends none).
BRIDGE_PORTS = range(20000, 32768)


def free_udp_port() -> int:
    """A UDP port on loopback that nothing is bound to right now, from BRIDGE_PORTS."""
    for _ in range(100):
        port = BRIDGE_PORTS[secrets.randbelow(len(BRIDGE_PORTS))]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free UDP port in {BRIDGE_PORTS}")


def realtime_cpu() -> int:
    """The core the tests' SCHED_FIFO loops (the target emulator, the servo loop) run on: the
    last one, so that the other cores stay to everything else, as ``isolcpus`` keeps a core for
    a real loop.  Unpinned, the 10 kHz emulator and servo loop at SCHED_FIFO had used 72 % and
    64 % of a core since their start (ps, 33 s into test_servo_nodes), and stages of the other
    xdist worker starved meanwhile (one did not come up in 40 s; a goal's bag got none of its
    records).  -1 (no pinning) with a single core."""
    cores = os.sched_getaffinity(0)
    return max(cores) if len(cores) >= 2 else -1


@contextmanager
def realtime_core():
    """Hold :func:`realtime_cpu` for one setup of SCHED_FIFO loops: two setups on one core take
    it from each other (a 10 kHz and a 1 kHz setup side by side FAULTed the 1 kHz move even
    unpinned), so a second one, from the other xdist worker or another test run here, waits."""
    with open(Path(os.environ.get("TMPDIR", "/tmp")) / "stage_control_test_realtime.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def config_on_port(folder: Path, name: str, port: int) -> Path:
    """The shipped config ``name`` with the bridge bound to ``port`` (and a servo loop on
    :func:`realtime_cpu`), written into ``folder``."""
    from stage_control.nodes.bringup import resolve_config
    config = folder / f"{name}.yaml"
    text = re.sub(r"bind_port: \d+", f"bind_port: {port}", resolve_config(name).read_text())
    if realtime_cpu() >= 0:
        text = re.sub(r"\n( *)servo_priority: (.*)", rf"\n\1servo_priority: \2\n\1servo_cpu: {realtime_cpu()}",
                      text)
    config.write_text(text)
    return config


@contextmanager
def bridged_stage(folder: Path, config_name: str, namespace: str, probe_name: str,
                  emulator_args: tuple, commands_before: int):
    """``stage-target-emulator *emulator_args`` and ``stage-bringup config_name`` (the shipped
    config bound to a free port, in ``namespace``, recording into ``folder/bags``), a probe and
    a StageClient on a fresh domain, yielded once the target has applied ``commands_before``
    commands; then all stopped, the bring-up's ``(exit code, stdout, stderr)`` in ``.exit``.
    ``.next_bridge_values()`` waits for the bridge's next ``/diagnostics`` report and gives its
    values."""
    with realtime_core():
        yield from _bridged_stage(folder, config_name, namespace, probe_name, emulator_args,
                                  commands_before)


def _bridged_stage(folder, config_name, namespace, probe_name, emulator_args, commands_before):
    from diagnostic_msgs.msg import DiagnosticArray
    from stage_control import interface
    from stage_control.nodes.client import StageClient
    port = free_udp_port()
    config = config_on_port(folder, config_name, port)
    domain = fresh_domain()
    emulator = Emulator(domain, port, *emulator_args)
    bringup = start([bin_path("stage-bringup"), str(config), "--namespace", namespace,
                     "--record-dir", str(folder / "bags")], domain)
    probe = RosProbe(domain, probe_name)
    stage = SimpleNamespace(emulator=emulator, probe=probe, exit=None,
                            client=StageClient(probe.node, namespace=namespace, executor=probe.executor))
    reports = []
    probe.node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS, lambda message: [
        reports.append({kv.key: kv.value for kv in status.values}) for status in message.status
        if status.name == f"{namespace}/{interface.BRIDGE_NODE}"], 10)

    def next_bridge_values() -> dict:
        moment = len(reports)
        assert probe.spin_until(lambda: len(reports) > moment, 10.0), "no bridge diagnostics"
        return reports[-1]
    stage.next_bridge_values = next_bridge_values
    try:
        assert stage.client.wait_for_server(60.0), f"{config_name} did not come up"
        assert emulator.wait_for(lambda r: r["commands_applied"] > commands_before, 30.0), \
            emulator.lines[-1:]
        yield stage
    finally:
        probe.close()
        stage.exit = stop(bringup, timeout=30.0)
        emulator.stop()


class Emulator:
    """``stage-target-emulator`` as a process; its report lines are collected as they come."""

    def __init__(self, domain: int, host_port: int, *args: str) -> None:
        if "--realtime-priority" in args and realtime_cpu() >= 0:
            args = (*args, "--cpu", str(realtime_cpu()))
        self.process = start([bin_path("stage-target-emulator"), "--port", "0",
                              "--host-port", str(host_port), "--report-period", "0.1", *args], domain)
        self.lines: list[dict] = []
        self.stderr = ""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stdout:
            try:
                self.lines.append(json.loads(line))
            except ValueError:
                self.lines.append({"event": "text", "text": line})

    def latest(self) -> dict:
        reports = [line for line in self.lines if line.get("event") in ("report", "stopped")]
        return reports[-1] if reports else {}

    def wait_for(self, predicate, timeout: float) -> bool:
        """Poll the newest report until ``predicate(report)`` holds."""
        return wait_until(lambda: bool(self.latest()) and predicate(self.latest()), timeout)

    def stop(self) -> dict:
        """SIGINT; the ``stopped`` line (empty dict if it did not print one)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
        try:
            code = self.process.wait(10.0)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            code = self.process.wait()
        self._reader.join(5.0)
        self.stderr = self.process.stderr.read()
        assert code == 0, (code, self.stderr)
        stopped = [line for line in self.lines if line.get("event") == "stopped"]
        return stopped[-1] if stopped else {}
