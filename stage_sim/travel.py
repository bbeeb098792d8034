"""Hard end-stops of a stage's travel: a mass that would pass one stops against it.

The simulated stage has rigid stops at the ends of its travel (``Preset.travel``).
A mass found beyond a stop after a sample is put back onto the stop with zero
velocity, which is a fully plastic impact (no rebound): the simplest physical
model of a carriage running into a hard stop.  The ROS plant node applies it
after every sample and reports each hit.
"""
from __future__ import annotations


def clamp_to_travel(positions, velocities, low: float, high: float):
    """``(positions, velocities, hit)``: masses beyond ``[low, high]`` (m) put on the stop at rest."""
    if low > high:
        raise ValueError(f"travel [{low!r}, {high!r}]: the lower end must not exceed the upper")
    new_positions, new_velocities, hit = [], [], False
    for x, v in zip(positions, velocities):
        if x < low or x > high:
            x, v, hit = (low if x < low else high), 0.0, True
        new_positions.append(float(x))
        new_velocities.append(float(v))
    return new_positions, new_velocities, hit
