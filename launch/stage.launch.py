"""``ros2 launch stage_control stage.launch.py``: the stage's nodes, composed or one process each.

Arguments (``name:=value``):

* ``namespace`` (default ``/stage``): namespace of every node;
* ``config`` (default ``nano_stage``): a parameter file, as a path or as the name of a
  shipped setup (``share/stage_control/config/<name>.yaml``);
* ``record`` (default ``true``): start the recorder; a lockstep plant then waits for a
  lagging recorder (``wait_for_recorder``) and the controller refuses moves while the
  recorder cannot write (``require_recording``), as ``stage-bringup`` does;
* ``record_dir`` (default ``bags``): folder of the bags, relative to the working directory;
  created if missing, and a folder that cannot hold bags stops the launch before any node
  starts;
* ``clock`` (default ``auto``): the topic of the stage's clock (the plant publishes it, the
  recorder follows it): ``/clock`` for the default namespace ``/stage``, ``<namespace>/clock``
  for any other, so that two stages in one domain never mix their clocks; a topic name
  chooses it;
* ``compose`` (default ``true``): plant, encoders and controller in one ``stage_container``
  process, with the recorder in it too when the plant runs in lockstep (as ``stage-bringup``
  composes them); ``false`` starts one process per node;
* ``allow_separate_realtime`` (default ``false``): a realtime config with ``compose:=false``
  stops the launch with the reason (its loop faults stale on a busy machine) unless this is
  ``true``, as ``stage-bringup --allow-separate-realtime``.

A setup with a ``hardware_bridge`` section (``config:=nano_stage_bridge``) drives a real stage
(or ``stage-target-emulator``): the bridge takes the place of plant and encoders, composed with
the controller, the recorder beside them.

``record``, ``compose`` and ``allow_separate_realtime`` take ``true`` or ``false``; any other value stops the launch with
the argument named.  A config whose plant, encoders and controller disagree on preset, mode or
sample time stops it before any node starts, with one line naming both values
(:mod:`stage_control.nodes.setup_check`).  A stage process that exits with a non-zero status (a bad parameter in
the config, a node that failed) ends the launch with status 1.

The same set-up as ``stage-bringup [CONFIG]`` (which stays for installs without ``launch``).
"""
import functools

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from stage_control import interface
from stage_control.bags.recording import folder_problem
from stage_control.nodes.base import STOP_WITH_PARENT_ENV
from stage_control.nodes.bringup import (
    BRIDGE_COMPONENT, plant_mode, resolve_config, separate_realtime_problem, uses_bridge)
from stage_control.nodes.setup_check import params_file_problem

#: (node name, executable) of the stage, in start order
EXECUTABLES = (
    (interface.PLANT_NODE, "plant_node"),
    (interface.MOTOR_ENCODER_NODE, "motor_encoder_node"),
    (interface.CARRIAGE_ENCODER_NODE, "carriage_encoder_node"),
    (interface.CONTROLLER_NODE, "controller_node"),
)
#: a setup with a hardware_bridge section: the bridge in place of plant and encoders
BRIDGE_EXECUTABLES = (
    (interface.BRIDGE_NODE, "hardware_bridge"),
    (interface.CONTROLLER_NODE, "controller_node"),
)
BOOLEANS = {"true": True, "false": False}
DEFAULT_NAMESPACE = "/stage"


def _flag(context, name: str) -> bool:
    text = LaunchConfiguration(name).perform(context)
    value = BOOLEANS.get(text.strip().lower())
    if value is None:
        raise ValueError(f"{name}:={text!r}: allowed values are true, false")
    return value


def _stage_process_exited(event, context) -> None:
    """A stage process that failed fails the launch (status 1), which then stops the rest."""
    if event.returncode:
        raise RuntimeError(f"{event.action.name} exited with status {event.returncode}")


def _clock_topic(context, namespace: str) -> str:
    """The clock of this stage: the ``clock`` argument, or by the namespace for ``auto``."""
    clock = LaunchConfiguration("clock").perform(context).strip()
    if clock != "auto":
        return clock
    return interface.CLOCK if namespace.rstrip("/") == DEFAULT_NAMESPACE else \
        f"{namespace.rstrip('/')}{interface.CLOCK}"


def _node(clock: str, **arguments) -> Node:
    """A stage node on the stage's clock that prints to the screen and stops when launch ends,
    however it ends."""
    return Node(**arguments, output="screen", remappings=[(interface.CLOCK, clock)],
                additional_env={STOP_WITH_PARENT_ENV: "1"})


def _stage_nodes(context):
    namespace = LaunchConfiguration("namespace").perform(context)
    node = functools.partial(_node, _clock_topic(context, namespace))
    params_path = resolve_config(LaunchConfiguration("config").perform(context))
    params_file = str(params_path)
    mismatch = params_file_problem(params_path)
    if mismatch:
        raise ValueError(f"config:={params_file}: {mismatch}")
    record = _flag(context, "record")
    compose = _flag(context, "compose")
    record_dir = LaunchConfiguration("record_dir").perform(context)
    separate = separate_realtime_problem(params_path, compose, _flag(context, "allow_separate_realtime"))
    if separate:
        raise ValueError(f"compose:=false with {params_path.name}: {separate} "
                         "(allow_separate_realtime:=true)")
    problem = folder_problem(record_dir) if record else ""
    if problem:
        raise ValueError(f"record_dir:={record_dir!r}: {problem}")
    executables = BRIDGE_EXECUTABLES if uses_bridge(params_path) else EXECUTABLES
    if compose:
        actions = _composed(node, namespace, params_file, record, record_dir, executables,
                            recorder_inside=record and plant_mode(params_path) == "lockstep")
    else:
        actions = _separate(node, namespace, params_file, record, record_dir, executables)
    watches = [RegisterEventHandler(OnProcessExit(target_action=action, on_exit=_stage_process_exited))
               for action in actions]
    return watches + actions


def _separate(node, namespace, params_file, record, record_dir, executables):
    """One process per node."""
    nodes = []
    for name, executable in executables:
        parameters = [params_file]
        if record and name == interface.PLANT_NODE:
            parameters.append({"wait_for_recorder": True})
        if record and name == interface.CONTROLLER_NODE:
            parameters.append({"require_recording": True})
        nodes.append(node(package="stage_control", executable=executable, name=name,
                          namespace=namespace, parameters=parameters))
    if record:
        nodes.append(node(package="stage_control", executable="recorder_node",
                          name=interface.RECORDER_NODE, namespace=namespace,
                          parameters=[params_file, {"output_dir": record_dir}]))
    return nodes


def _composed(node, namespace, params_file, record, record_dir, executables, recorder_inside):
    """One stage_container for the loop (and the lockstep recorder); a realtime recorder beside it.
    A hardware bridge is loaded into it as a component."""
    names = [name for name, _ in executables if name != interface.BRIDGE_NODE] + (
        [interface.RECORDER_NODE] if recorder_inside else [])
    components = ["--component", BRIDGE_COMPONENT] if executables is BRIDGE_EXECUTABLES else []
    # a parameter without a node name applies to every node of the container; only the plant
    # declares wait_for_recorder, only the controller require_recording, only the recorder output_dir
    overrides = {"wait_for_recorder": True, "require_recording": True,
                 "output_dir": record_dir} if record else {}
    actions = [node(package="stage_control", executable="stage_container", namespace=namespace,
                    arguments=["--nodes", ",".join(names), *components],
                    parameters=[params_file] + ([overrides] if overrides else []))]
    if record and not recorder_inside:
        actions.append(node(package="stage_control", executable="recorder_node",
                            name=interface.RECORDER_NODE, namespace=namespace,
                            parameters=[params_file, {"output_dir": record_dir}]))
    return actions


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value=DEFAULT_NAMESPACE, description="namespace of the nodes"),
        DeclareLaunchArgument("config", default_value="nano_stage",
                              description="parameter file: a path or a shipped setup name"),
        DeclareLaunchArgument("record", default_value="true", description="start the recorder"),
        DeclareLaunchArgument("record_dir", default_value="bags", description="folder of the bags"),
        DeclareLaunchArgument("clock", default_value="auto",
                              description="clock topic: auto = /clock in /stage, <namespace>/clock elsewhere"),
        DeclareLaunchArgument("compose", default_value="true",
                              description="the loop's nodes in one stage_container process"),
        DeclareLaunchArgument("allow_separate_realtime", default_value="false",
                              description="compose:=false with a realtime config all the same"),
        OpaqueFunction(function=_stage_nodes),
    ])
