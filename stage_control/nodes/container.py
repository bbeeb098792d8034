"""``stage_container``: several of the stage's nodes in one process, on one executor.

The nodes stay the classes that ``plant_node``, ``motor_encoder_node``,
``carriage_encoder_node``, ``controller_node`` and ``recorder_node`` run one per
process; here they share one rclpy context (one DDS participant) and one events
executor, as a ROS 2 component container holds components.  Messages between
them then stay inside the process, which lifts the lockstep rate about
fivefold on a 2-core machine (``bench/lockstep.py``) and lets a realtime loop
close within one sample period.

``--nodes`` picks shipped nodes by name; ``--component module:callable`` loads
any other node factory (a callable returning an rclpy ``Node``), as ``ros2
component load`` would.  ROS arguments after ``--ros-args`` (namespace remap,
``--params-file``, ``-p``) apply to every node; a parameter file addresses each
node by its name.  Supervision and shutdown are those of a single node
(:func:`stage_control.nodes.base.spin_nodes`): a node that fails is named on
stderr and in the ``--failure-report`` file (JSON ``{"node", "reason"}``, read by
``stage-bringup --compose``), and the process exits 1.
"""
from __future__ import annotations

import argparse
import functools
import importlib
import json
import sys
from pathlib import Path

from stage_control import interface

#: shipped nodes: name -> ("module:class", constructor arguments)
SHIPPED = {
    interface.PLANT_NODE: ("stage_control.nodes.plant_node:PlantNode", ()),
    interface.MOTOR_ENCODER_NODE: ("stage_control.nodes.encoder_node:EncoderNode", ("motor",)),
    interface.CARRIAGE_ENCODER_NODE: ("stage_control.nodes.encoder_node:EncoderNode", ("carriage",)),
    interface.CONTROLLER_NODE: ("stage_control.nodes.controller_node:ControllerNode", ()),
    interface.RECORDER_NODE: ("stage_control.nodes.recorder_node:RecorderNode", ()),
}
#: the closed loop, in start order
STAGE_NODES = (interface.PLANT_NODE, interface.MOTOR_ENCODER_NODE, interface.CARRIAGE_ENCODER_NODE,
               interface.CONTROLLER_NODE)


def load_factory(target: str):
    """The callable named by ``module:callable``; ValueError naming it when it cannot be loaded."""
    module_name, _, attribute = target.partition(":")
    if not module_name or not attribute:
        raise ValueError(f"component {target!r}: expected module:callable")
    try:
        return getattr(importlib.import_module(module_name), attribute)
    except (ImportError, AttributeError) as error:
        raise ValueError(f"component {target!r}: {error}") from None


def factories(names: list[str], components: list[str]) -> list:
    """Node factories of the shipped ``names`` (in the given order), then of ``components``."""
    unknown = [name for name in names if name not in SHIPPED]
    if unknown:
        raise ValueError(f"--nodes: unknown {', '.join(unknown)}; allowed: {', '.join(SHIPPED)}")
    shipped = [functools.partial(load_factory(SHIPPED[name][0]), *SHIPPED[name][1]) for name in names]
    return shipped + [load_factory(component) for component in components]


def main(argv: list[str] | None = None) -> int:
    """Console script ``stage_container``."""
    from rclpy.utilities import remove_ros_args

    from stage_control.nodes.base import refuse_ros_arguments, spin_nodes
    argv = list(sys.argv if argv is None else argv)
    parser = argparse.ArgumentParser(prog="stage_container", description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", default=",".join(STAGE_NODES),
                        help=f"comma-separated shipped nodes (default: {','.join(STAGE_NODES)}); "
                             f"allowed: {', '.join(SHIPPED)}")
    parser.add_argument("--component", action="append", default=[], metavar="MODULE:CALLABLE",
                        help="one more node factory to load (repeatable)")
    parser.add_argument("--failure-report", type=Path, metavar="FILE",
                        help="write the name of a failed node and the reason here (JSON)")
    try:
        own_args = remove_ros_args(argv)[1:]
    except Exception as error:  # noqa: BLE001 - rclpy's RCLInvalidROSArgsError is not exported
        refuse_ros_arguments(error)
    args = parser.parse_args(own_args)
    names = [name for name in args.nodes.split(",") if name]
    try:
        node_factories = factories(names, args.component)
    except ValueError as error:
        parser.error(str(error))

    def report(node_name: str, reason: str) -> None:
        if args.failure_report is not None:
            args.failure_report.write_text(json.dumps({"node": node_name, "reason": reason}))

    spin_nodes(node_factories, argv, on_failure=report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
