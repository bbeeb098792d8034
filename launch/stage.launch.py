"""``ros2 launch stage_control stage.launch.py``: the simulated stage, one process per node.

Arguments (``name:=value``):

* ``namespace`` (default ``/stage``): namespace of every node;
* ``config`` (default ``nano_stage``): a parameter file, as a path or as the name of a
  shipped setup (``share/stage_control/config/<name>.yaml``);
* ``record`` (default ``true``): start the recorder; a lockstep plant then waits for a
  lagging recorder (``wait_for_recorder``), as ``stage-bringup`` does;
* ``record_dir`` (default ``bags``): folder of the bags, relative to the working directory;
* ``compose`` (default ``true``): plant, encoders and controller in one ``stage_container``
  process, with the recorder in it too when the plant runs in lockstep (as ``stage-bringup``
  composes them); ``false`` starts one process per node.

The same set-up as ``stage-bringup [CONFIG]`` (which stays for installs without ``launch``).
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from stage_control import interface
from stage_control.nodes.bringup import plant_mode, resolve_config

#: (node name, executable) of the stage, in start order
EXECUTABLES = (
    (interface.PLANT_NODE, "plant_node"),
    (interface.MOTOR_ENCODER_NODE, "motor_encoder_node"),
    (interface.CARRIAGE_ENCODER_NODE, "carriage_encoder_node"),
    (interface.CONTROLLER_NODE, "controller_node"),
)
TRUE_WORDS = ("true", "1", "yes", "on")


def _flag(context, name: str) -> bool:
    return LaunchConfiguration(name).perform(context).strip().lower() in TRUE_WORDS


def _stage_nodes(context):
    namespace = LaunchConfiguration("namespace").perform(context)
    params_path = resolve_config(LaunchConfiguration("config").perform(context))
    params_file = str(params_path)
    record = _flag(context, "record")
    record_dir = LaunchConfiguration("record_dir").perform(context)
    if _flag(context, "compose"):
        return _composed(namespace, params_file, record, record_dir,
                         recorder_inside=record and plant_mode(params_path) == "lockstep")
    nodes = []
    for name, executable in EXECUTABLES:
        parameters = [params_file]
        if record and name == interface.PLANT_NODE:
            parameters.append({"wait_for_recorder": True})
        nodes.append(Node(package="stage_control", executable=executable, name=name,
                          namespace=namespace, parameters=parameters, output="screen"))
    if record:
        nodes.append(Node(package="stage_control", executable="recorder_node",
                          name=interface.RECORDER_NODE, namespace=namespace,
                          parameters=[params_file, {"output_dir": record_dir}], output="screen"))
    return nodes


def _composed(namespace, params_file, record, record_dir, recorder_inside):
    """One stage_container for the loop (and the lockstep recorder); a realtime recorder beside it."""
    names = [name for name, _ in EXECUTABLES] + ([interface.RECORDER_NODE] if recorder_inside else [])
    # a parameter without a node name applies to every node of the container; only the plant
    # declares wait_for_recorder and only the recorder output_dir
    overrides = {"wait_for_recorder": True, "output_dir": record_dir} if record else {}
    actions = [Node(package="stage_control", executable="stage_container", namespace=namespace,
                    arguments=["--nodes", ",".join(names)],
                    parameters=[params_file] + ([overrides] if overrides else []), output="screen")]
    if record and not recorder_inside:
        actions.append(Node(package="stage_control", executable="recorder_node",
                            name=interface.RECORDER_NODE, namespace=namespace,
                            parameters=[params_file, {"output_dir": record_dir}], output="screen"))
    return actions


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value="/stage", description="namespace of the nodes"),
        DeclareLaunchArgument("config", default_value="nano_stage",
                              description="parameter file: a path or a shipped setup name"),
        DeclareLaunchArgument("record", default_value="true", description="start the recorder"),
        DeclareLaunchArgument("record_dir", default_value="bags", description="folder of the bags"),
        DeclareLaunchArgument("compose", default_value="true",
                              description="the loop's nodes in one stage_container process"),
        OpaqueFunction(function=_stage_nodes),
    ])
