"""Moreau-type time-stepping of a plant with set-valued friction.

One step of length ``h`` (no event detection, no smoothing of ``Sign``):

1. Linear part by the trapezoidal rule (second order, A-stable):
   ``S v+ = R v - h K q + h B u - h W F`` with ``S = M + h/2 D + h^2/4 K`` and
   ``R = M - h/2 D - h^2/4 K``; then ``q+ = q + h (v + v+) / 2``.
2. Friction impulses ``h F`` solved *implicitly* at velocity level: with the
   contact velocities ``w = W^T v+ = w0 - h G F`` (``G = W^T S^-1 W``), every
   contact must satisfy its law (:mod:`stage_sim.friction`):

   * rigid Coulomb: ``F in [-lower, upper]`` if ``w = 0`` (stick, velocity set to
     exactly zero), ``F = upper`` if ``w > 0``, ``F = -lower`` if ``w < 0``;
   * micro-slip: ``F = clip(k_a (delta + h w) + c_a w, -lower, upper)`` with the
     asperity deflection ``delta`` updated as ``clip(delta + h w, -lower/k_a, upper/k_a)``.

   Both graphs are monotone, so the step has exactly one solution.  One contact
   gives a closed form (a clipped scalar); two contacts are solved by trying
   the nine stick/slip combinations, starting from the previous one.

The friction levels (ripple over position, Stribeck drop over speed) are taken
at the start of the step, which makes the scheme first order in the friction
and exact in stick.

The arithmetic is compiled once, in :mod:`stage_sim.kernel`; this module keeps
the per-sample object the plant node and the tests use.
"""
from __future__ import annotations

from dataclasses import dataclass

from stage_sim.kernel import (
    DEFLECTION, FRICTION, INTERIOR, LEVEL_SCALE, POSITION, REGIME, STATE_SIZE, STUCK, VELOCITY,
    PlantArrays, advance_plant_from_python, initial_plant_state_from_python)
from stage_sim.plant import PlantModel


@dataclass
class PlantState:
    """Positions (m), velocities (m/s), asperity deflections (m, one per contact)."""

    positions: list[float]
    velocities: list[float]
    deflections: list[float]


class MoreauStepper:
    """Advances a :class:`PlantModel` by fixed steps of ``step`` seconds.

    ``state`` is the source of truth between calls (it may be replaced);
    ``friction_forces`` (N) and ``stuck`` describe each contact over the last step.
    """

    def __init__(self, plant: PlantModel, step: float) -> None:
        self._plant_vector = PlantArrays.from_plant(plant, step).vector()
        self.plant = plant
        self.step = step
        self._contacts = plant.contacts()
        self.reset()

    @property
    def contact_indices(self) -> list[int]:
        """Mass index of each friction contact, in contact order."""
        return [j for j, _ in self._contacts]

    def reset(self, positions=None, velocities=None) -> None:
        """Set the state (defaults: at rest at zero, asperities relaxed)."""
        dof = self.plant.dof
        contacts = len(self._contacts)
        state = PlantState(
            [float(x) for x in (positions if positions is not None else [0.0] * dof)],
            [float(v) for v in (velocities if velocities is not None else [0.0] * dof)],
            [0.0] * contacts,
        )
        if len(state.positions) != dof or len(state.velocities) != dof:
            raise ValueError(f"positions and velocities need {dof} entries")
        self.state = state
        self._regimes = [float(INTERIOR)] * 2
        # the rest of the kernel's state (level scales, Maxwell-slip elements), kept between calls
        self._rest = list(initial_plant_state_from_python(0.0, 0.0, 0.0, 0.0)[LEVEL_SCALE:])
        self.friction_forces = [0.0] * contacts
        self.stuck = [False] * contacts

    def advance(self, force: float, steps: int = 1) -> None:
        """Take ``steps`` steps with the actuator force ``force`` (N) held constant."""
        if steps <= 0:
            return
        state = self.state
        dof, contacts = self.plant.dof, len(self._contacts)
        packed = [0.0] * STATE_SIZE
        packed[POSITION:POSITION + dof] = state.positions
        packed[VELOCITY:VELOCITY + dof] = state.velocities
        packed[DEFLECTION:DEFLECTION + contacts] = state.deflections
        packed[FRICTION:FRICTION + contacts] = self.friction_forces
        packed[STUCK:STUCK + contacts] = [1.0 if s else 0.0 for s in self.stuck]
        packed[REGIME:REGIME + 2] = self._regimes
        packed[LEVEL_SCALE:] = self._rest
        new = advance_plant_from_python(tuple(packed), float(force), int(steps), self._plant_vector)
        state.positions = list(new[POSITION:POSITION + dof])
        state.velocities = list(new[VELOCITY:VELOCITY + dof])
        state.deflections = list(new[DEFLECTION:DEFLECTION + contacts])
        self.friction_forces = list(new[FRICTION:FRICTION + contacts])
        self.stuck = [s != 0.0 for s in new[STUCK:STUCK + contacts]]
        self._regimes = list(new[REGIME:REGIME + 2])
        self._rest = list(new[LEVEL_SCALE:])
