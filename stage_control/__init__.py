"""stage_control: setpoint control of high-precision stages with friction; here the core the other layers share.

The core modules of this folder (interface, reference, goal, safety, metrics, closed_loop, simulation) may import
``stage_sim`` and ``controllers`` only, and import no ROS when they are imported.

Layers from the top down; a module imports only from its own package and from layers below it, never
from a peer on its own line (test/test_layers.py walks every import):

    cli/                          console scripts: parse, call, print
    bridge/                       the hardware bridge node and its UDP protocol
    nodes/                        the node processes (plant, encoders, controller, recorder,
                                  container, bring-up), the node base and the client
    identification/  tuning/      tools on recorded experiments and on the kernel
    bags/  design/                bag IO, analysis and plots; linear ranges and sweeps
    (core)                        the ROS contract's names, reference, goal, safety,
                                  metrics, the closed-loop kernel, simulation
    controllers/                  the control laws in hybrid form
    stage_sim                     the simulated stage (a package of its own)
"""

__version__ = "0.1.0"
