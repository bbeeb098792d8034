"""stage_sim: the simulated stage as a library (friction, plants, integrator, kernel, encoders, presets, stops).

Imports numpy, scipy, numba and its own modules only: no ROS and no ``stage_control`` (test/test_layers.py).
"""
