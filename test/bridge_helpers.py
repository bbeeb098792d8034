"""Processes of the bridge tests: the target emulator (JSON lines on stdout), a free UDP port and
a shipped bridge config bound to it."""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import threading
from pathlib import Path

from ros_helpers import bin_path, start, wait_until


def free_udp_port() -> int:
    """A UDP port on loopback that nothing is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def config_on_port(folder: Path, name: str, port: int) -> Path:
    """The shipped config ``name`` with the bridge bound to ``port``, written into ``folder``."""
    from stage_control.nodes.bringup import resolve_config
    config = folder / f"{name}.yaml"
    config.write_text(re.sub(r"bind_port: \d+", f"bind_port: {port}", resolve_config(name).read_text()))
    return config


class Emulator:
    """``stage-target-emulator`` as a process; its report lines are collected as they come."""

    def __init__(self, domain: int, host_port: int, *args: str) -> None:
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
