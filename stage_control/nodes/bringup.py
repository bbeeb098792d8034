"""``stage-bringup [CONFIG]``: start the stage's nodes and supervise them.

Starts plant, both encoders, the controller and (unless ``--no-record``) the
recorder in the namespace (default ``/stage``) with the parameter file
``CONFIG`` (a path, or the name of a shipped setup such as ``nano_stage``;
default: the simulated nano stage in lockstep).  A setup with a
``hardware_bridge`` section (``nano_stage_bridge``) drives a real stage: the
bridge takes the place of plant and encoders.  By default (``--compose``) the
nodes of the loop run together in one ``stage_container`` process, with the
recorder in lockstep and beside it in realtime; ``--no-compose`` starts every
node in its own process.
Before it starts anything it checks that the file's plant, encoders and
controller agree on preset, mode and sample time
(:mod:`stage_control.nodes.setup_check`): a mismatch is one line naming both
values, exit 2.  It waits until every node is discovered, then supervises: SIGINT/SIGTERM are
forwarded to all processes, and if a node exits or fails the others are stopped
and the command exits non-zero naming it.  This stands in for ``ros2 launch``
where that is missing.

While it supervises it also watches ``/diagnostics``: a node whose status turns
WARN or ERROR (a lockstep stall names what the plant waits for) and a node that
has been silent there for ``--heartbeat-timeout`` s (frozen, or starved) are
reported on stderr.  Discovery is localhost-only unless ``--discovery`` or the
environment (``ROS_AUTOMATIC_DISCOVERY_RANGE``) says otherwise
(``msg_docs/security.md``).
"""
from __future__ import annotations

import argparse
import json
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rclpy
from rclpy.signals import SignalHandlerOptions

from stage_control import interface
from stage_control.bags.recording import folder_problem
from stage_control.nodes.node_health import DISCOVERY_RANGES, set_discovery_range
from stage_control.nodes.setup_check import params_file_problem

#: (node name, "module:function") of every process, in start order
NODES = (
    (interface.PLANT_NODE, "stage_control.nodes.plant_node:main"),
    (interface.MOTOR_ENCODER_NODE, "stage_control.nodes.encoder_node:motor_main"),
    (interface.CARRIAGE_ENCODER_NODE, "stage_control.nodes.encoder_node:carriage_main"),
    (interface.CONTROLLER_NODE, "stage_control.nodes.controller_node:main"),
)
RECORDER = (interface.RECORDER_NODE, "stage_control.nodes.recorder_node:main")
#: a setup with a ``hardware_bridge`` section drives a real stage: the bridge (loaded by name, it
#: lives a layer above the nodes) takes the place of the plant and both encoders
BRIDGE = (interface.BRIDGE_NODE, "stage_control.bridge.bridge_node:main")
BRIDGE_COMPONENT = "stage_control.bridge.bridge_node:HardwareBridge"
#: the process holding the composed nodes, as the supervisor names it
CONTAINER = "stage_container"
#: wall seconds a node may take to stop before it is killed: more than its drain (nodes.base)
STOP_GRACE_S = 15.0
#: prctl option: signal sent to this process when its parent dies (linux/prctl.h)
PR_SET_PDEATHSIG = 1
#: a node silent on /diagnostics this long (wall s) is reported (every node reports at 1 Hz)
HEARTBEAT_TIMEOUT_S = 5.0


def config_directory() -> Path:
    """Shipped parameter files: the installed share directory, else the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory
        shared = Path(get_package_share_directory("stage_control")) / "config"
        if shared.is_dir():
            return shared
    except Exception:  # noqa: BLE001 - not installed through colcon
        pass
    import stage_control
    return Path(stage_control.__file__).resolve().parents[1] / "config"


def resolve_config(config: str | None) -> Path:
    """Path of a parameter file given as a path or a shipped name."""
    if config is None:
        config = "nano_stage"
    path = Path(config)
    if path.is_file():
        return path
    shipped = config_directory() / f"{config}.yaml"
    if shipped.is_file():
        return shipped
    names = ", ".join(sorted(p.stem for p in config_directory().glob("*.yaml")))
    raise FileNotFoundError(f"CONFIG={config!r}: no such file; shipped setups are {names}")


def node_command(target: str, namespace: str, params_file: Path, extra: list[str]) -> list[str]:
    """Command line running ``module:function`` as a ROS node process."""
    module, function = target.split(":")
    code = f"import sys; from {module} import {function} as main; main(sys.argv)"
    return [sys.executable, "-c", code, "--ros-args", "-r", f"__ns:={namespace}",
            "--params-file", str(params_file), *extra]


def node_parameters(document: dict, node: str) -> dict | None:
    """The ``ros__parameters`` of ``node`` in a parameter file's ``document``, from its section
    under any namespace (``/**/plant``, ``/stage/plant``, ...); created empty when the section
    has none, so that a caller can write to it; ``None`` when there is no section."""
    for key, section in document.items():
        if str(key).rsplit("/", 1)[-1] == node and isinstance(section, dict):
            if not isinstance(section.get("ros__parameters"), dict):
                section["ros__parameters"] = {}
            return section["ros__parameters"]
    return None


def _document(params_file: Path) -> dict:
    import yaml
    with open(params_file, encoding="utf-8") as stream:
        return yaml.safe_load(stream) or {}


def plant_mode(params_file: Path) -> str:
    """The loop's mode in a parameter file: the plant's ``mode`` (``lockstep`` when the file does
    not set it); ``realtime`` for a setup with a hardware bridge."""
    document = _document(params_file)
    if node_parameters(document, interface.BRIDGE_NODE) is not None:
        return "realtime"
    return str((node_parameters(document, interface.PLANT_NODE) or {}).get("mode", "lockstep"))


def uses_bridge(params_file: Path) -> bool:
    """Whether the setup drives a real stage through ``hardware_bridge`` (it has a section for it)."""
    return node_parameters(_document(params_file), interface.BRIDGE_NODE) is not None


def loop_nodes(params_file: Path) -> list[tuple[str, str]]:
    """(name, "module:function") of the loop's processes for this setup, in start order."""
    if uses_bridge(params_file):
        return [BRIDGE, (interface.CONTROLLER_NODE, "stage_control.nodes.controller_node:main")]
    return list(NODES)


def separate_realtime_problem(params_file: Path, compose: bool, allowed: bool) -> str:
    """Why a realtime stage with one process per node is not started, or an empty string.

    Measured on the shared 2-core machine (issue 22, load 14-24): idle bring-ups of
    ``nano_stage_realtime --no-compose`` faulted stale in 7 of 10, with the encoders on the
    loop's SCHED_FIFO as without (msg_docs/ros2_cli.md)."""
    if compose or allowed or plant_mode(params_file) != "realtime":
        return ""
    return ("a realtime stage with one process per node misses its deadlines on a busy machine "
            "(idle bring-ups faulted 'carriage encoder silent' in 7 of 10, every node on SCHED_FIFO "
            "40); run the loop composed (the default), or allow it explicitly")


def container_command(names, namespace: str, params_file: Path, extra: list[str],
                      failure_report: Path, components=()) -> list[str]:
    """Command line of one ``stage_container`` process running the nodes ``names`` (and ``components``)."""
    code = "import sys; from stage_control.nodes.container import main; sys.exit(main(sys.argv))"
    loaded = [arg for component in components for arg in ("--component", component)]
    return [sys.executable, "-c", code, "--nodes", ",".join(names), *loaded,
            "--failure-report", str(failure_report), "--ros-args", "-r", f"__ns:={namespace}",
            "--params-file", str(params_file), *extra]


def _end_with_parent() -> None:
    """SIGTERM to this process when its parent dies, even by SIGKILL (Linux; a no-op elsewhere).

    Runs in every node process before exec, and in the bring-up itself.
    """
    try:
        import ctypes
        ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the bring-up's own stop() remains
        pass


class Supervisor:
    """Starts the node processes (or the container and the rest) and stops them all together.

    Each child runs in its own session (a Ctrl-C in the terminal reaches only the
    bring-up, which forwards it) and is ended by the kernel if the bring-up dies.
    """

    def __init__(self, namespace: str, params_file: Path, nodes, extra: dict[str, list[str]],
                 composed=(), components=()) -> None:
        self.namespace = namespace
        self.processes: dict[str, subprocess.Popen] = {}
        self._report_dir = tempfile.TemporaryDirectory(prefix="stage_bringup_")
        self.failure_report = Path(self._report_dir.name) / "failure.json"
        if composed:
            container_extra = [arg for name in composed for arg in extra.get(name, [])]
            # the bridge is loaded as a component (by name: it is not a shipped node of the container)
            shipped = [name for name in composed if name != interface.BRIDGE_NODE]
            if interface.BRIDGE_NODE in composed:
                components = [BRIDGE_COMPONENT, *components]
            self.processes[CONTAINER] = subprocess.Popen(
                container_command(shipped, namespace, params_file, container_extra,
                                  self.failure_report, components),
                start_new_session=True, preexec_fn=_end_with_parent)
        for name, target in nodes:
            if name not in composed:
                self.processes[name] = subprocess.Popen(
                    node_command(target, namespace, params_file, extra.get(name, [])),
                    start_new_session=True, preexec_fn=_end_with_parent)

    def dead(self) -> list[tuple[str, int]]:
        """Nodes whose process has exited, with the exit code; a composed node as the container named it."""
        return [(self._failed_name(name), p.returncode) for name, p in self.processes.items()
                if p.poll() is not None]

    def _failed_name(self, process_name: str) -> str:
        if process_name != CONTAINER:
            return process_name
        try:
            report = json.loads(self.failure_report.read_text())
        except (OSError, ValueError):
            return f"{CONTAINER} (no node named)"
        return f"{report['node']} (in {CONTAINER}: {report['reason']})"

    def stop(self) -> None:
        """SIGINT to every node, SIGKILL to those still running after the grace time."""
        for process in self.processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        deadline = time.monotonic() + STOP_GRACE_S
        for process in self.processes.values():
            try:
                process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        self._report_dir.cleanup()


def wait_discovered(namespace: str, names, timeout: float, supervisor: Supervisor,
                    stop_requested: list) -> list[str]:
    """Names not yet discovered after ``timeout`` s (empty when all are up, or on a stop request)."""
    node = rclpy.create_node("stage_bringup_probe", namespace=namespace)
    try:
        deadline = time.monotonic() + timeout
        missing = list(names)
        while time.monotonic() < deadline and missing and not supervisor.dead() and not stop_requested:
            seen = {(n, ns) for n, ns in node.get_node_names_and_namespaces()}
            missing = [name for name in names if (name, namespace) not in seen]
            time.sleep(0.05)
        return missing
    finally:
        node.destroy_node()


class HealthWatch:
    """Reports on stderr what ``/diagnostics`` says about the stage's nodes.

    A status that turns WARN or ERROR, or back to OK, is printed once per change
    of level or of the kind of message (its text with the numbers left out); a node silent for ``heartbeat_timeout`` s is printed once, and again
    when it is heard from.
    """

    LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}

    def __init__(self, namespace: str, names, heartbeat_timeout: float) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        self.node = rclpy.create_node("stage_bringup_health", namespace=namespace)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        prefix = namespace.rstrip("/") + "/"
        self.heartbeat_timeout = heartbeat_timeout
        now = time.monotonic()
        self.heard = {prefix + name: now for name in names}
        self.level: dict[str, tuple[int, str]] = {}
        self.silent: set[str] = set()
        self.node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS, self._on_array, 50)

    def _on_array(self, array) -> None:
        for status in array.status:
            if status.name not in self.heard:
                continue
            self.heard[status.name] = time.monotonic()
            if status.name in self.silent:
                self.silent.discard(status.name)
                _say(f"{status.name} reports again")
            level = int.from_bytes(status.level, "little") if isinstance(status.level, bytes) \
                else int(status.level)
            # a new level, or a new kind of message at the same level (numbers aside)
            kind = (level, re.sub(r"[0-9.]+", "#", status.message))
            if kind != self.level.get(status.name, (0, kind[1])):
                _say(f"{status.name} {self.LEVELS.get(level, level)}: {status.message}")
            self.level[status.name] = kind

    def spin(self, seconds: float) -> None:
        """Process diagnostics for ``seconds``, then check the heartbeats."""
        self.executor.spin_once(timeout_sec=seconds)
        now = time.monotonic()
        for name, heard in self.heard.items():
            if name not in self.silent and now - heard > self.heartbeat_timeout:
                self.silent.add(name)
                _say(f"{name} silent on /diagnostics for {now - heard:.1f} s "
                     "(frozen, stopped or starved of CPU)")

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=0.1)
        self.node.destroy_node()


def _say(text: str) -> None:
    print(f"stage-bringup: {text}", file=sys.stderr, flush=True)


def _report_death(supervisor: Supervisor, context: str) -> int:
    """Name the first node that exited; the exit status of the bring-up (1)."""
    name, code = supervisor.dead()[0]
    print(f"stage-bringup: node {name} exited with status {code}{context}", file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="stage-bringup", description=__doc__.splitlines()[0])
    parser.add_argument("config", nargs="?", help="parameter file or shipped setup name")
    parser.add_argument("--namespace", default="/stage")
    parser.add_argument("--no-record", action="store_true", help="do not start the recorder")
    parser.add_argument("--record-dir", metavar="DIR", help="folder for the bags (recorder output_dir)")
    parser.add_argument("--timeout", type=float, default=30.0, help="discovery time-out (s)")
    parser.add_argument("--compose", action=argparse.BooleanOptionalAction, default=True,
                        help="run the loop's nodes (plant, encoders and controller, or the hardware "
                             "bridge and controller) in one stage_container process (default; "
                             "--no-compose: one process per node)")
    parser.add_argument("--allow-separate-realtime", action="store_true",
                        help="start a realtime stage with --no-compose all the same (it faults "
                             "stale on a busy machine)")
    parser.add_argument("--component", action="append", default=[], metavar="MODULE:CALLABLE",
                        help="with --compose: load one more node factory into the stage container")
    parser.add_argument("--discovery", choices=DISCOVERY_RANGES,
                        help="DDS discovery range (default: ROS_AUTOMATIC_DISCOVERY_RANGE if set, "
                             "else localhost)")
    parser.add_argument("--heartbeat-timeout", type=float, default=HEARTBEAT_TIMEOUT_S,
                        metavar="S", help="report a node silent on /diagnostics this long (s)")
    args = parser.parse_args(argv)
    if args.component and not args.compose:
        parser.error("--component: needs --compose (components load into the stage container)")
    try:
        params_file = resolve_config(args.config)
    except FileNotFoundError as error:
        parser.error(str(error))
    mismatch = params_file_problem(params_file)
    if mismatch:
        print(f"stage-bringup: {params_file}: {mismatch}", file=sys.stderr)
        return 2
    separate = separate_realtime_problem(params_file, args.compose, args.allow_separate_realtime)
    if separate:
        print(f"stage-bringup: --no-compose with {params_file.name}: {separate} "
              "(--allow-separate-realtime)", file=sys.stderr)
        return 2
    if args.record_dir is not None and not args.no_record:
        problem = folder_problem(args.record_dir)
        if problem:
            print(f"stage-bringup: --record-dir {args.record_dir}: {problem}", file=sys.stderr)
            return 2
    if not args.heartbeat_timeout > 0:
        print(f"stage-bringup: --heartbeat-timeout {args.heartbeat_timeout}: must be > 0 s",
              file=sys.stderr)
        return 2
    set_discovery_range(args.discovery)     # inherited by every node process
    loop = loop_nodes(params_file)
    nodes = loop + ([] if args.no_record else [RECORDER])
    stop_requested = []

    def on_signal(signum, _frame):
        stop_requested.append(signum)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    # `ros2 run` does not forward SIGTERM: when the process that started the bring-up dies,
    # the bring-up gets SIGTERM and stops its nodes instead of leaving them orphaned
    _end_with_parent()
    rclpy.init(args=["--ros-args"], signal_handler_options=SignalHandlerOptions.NO)
    extra = {}
    if not args.no_record:
        # lockstep plants wait for a lagging recorder instead of losing samples from the bag
        extra[interface.PLANT_NODE] = ["-p", "wait_for_recorder:=true"]
        # ... and no move starts while the recorder cannot write
        extra[interface.CONTROLLER_NODE] = ["-p", "require_recording:=true"]
        if args.record_dir:
            # absolute and JSON-quoted: a name like 123 or true stays a string in the YAML value
            folder = json.dumps(str(Path(args.record_dir).resolve()))
            extra[interface.RECORDER_NODE] = ["-p", f"output_dir:={folder}"]
    composed = [name for name, _ in loop] if args.compose else []
    if composed and not args.no_record and plant_mode(params_file) == "lockstep":
        # on the loop's own executor the recorder cannot fall silent while the plant runs, so
        # wait_for_recorder keeps every sample; in realtime it keeps its own process, where a
        # slow bag write cannot delay a tick
        composed.append(interface.RECORDER_NODE)
    supervisor = Supervisor(args.namespace, params_file, nodes, extra, composed, args.component)
    try:
        missing = wait_discovered(args.namespace, [n for n, _ in nodes], args.timeout, supervisor,
                                  stop_requested)
        if stop_requested:
            return 0
        if supervisor.dead():
            return _report_death(supervisor, " during start-up")
        if missing:
            print(f"stage-bringup: not discovered within {args.timeout:g} s: {', '.join(missing)}",
                  file=sys.stderr)
            return 1
        layout = f"{', '.join(composed)} composed in one process" if composed else "one process each"
        print(f"stage-bringup: {', '.join(n for n, _ in nodes)} up in {args.namespace} "
              f"({params_file.name}; {layout}); Ctrl-C stops", flush=True)
        health = HealthWatch(args.namespace, [n for n, _ in nodes], args.heartbeat_timeout)
        try:
            while not stop_requested:
                if supervisor.dead():
                    return _report_death(supervisor, "; stopping the others")
                health.spin(0.1)
        finally:
            health.close()
        return 0
    finally:
        supervisor.stop()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
