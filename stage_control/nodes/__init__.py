"""The node processes (plant, encoders, controller, recorder, container, bring-up) and their ROS helpers.

May import rclpy, the standard messages and every layer below it (stage_control/__init__.py): no bridge, no cli.

Besides the nodes: :mod:`.base` (the node base and the Jazzy main pattern), :mod:`.node_health`
(input checks, diagnostics), :mod:`.loop_stats`, :mod:`.realtime_scheduling`, :mod:`.move_gate`
(the lockstep plant's moves) and :mod:`.client` (the setpoint service's Python client).  A
``*_node.py`` file wires parameters, topics and timers; physics and control laws stay below.
"""
