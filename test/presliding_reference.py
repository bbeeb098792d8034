"""A plain-Python Moreau stepper for a plant whose one contact is Maxwell-slip (tests only).

The same scheme as :func:`stage_sim.kernel.presliding_step`, written apart from
it: the contact velocity of a step is found by sorting the elements'
breakpoints and walking them (the kernel brackets the root without sorting),
the levels come from :func:`stage_sim.friction.friction_bounds` and the shares
from :func:`stage_sim.friction.element_shares`, both at the junction (the slider
position of the strongest element).  A creep junction (``creep_viscosity`` > 0)
in series with the elements flows at ``(|F| - onset level) / eta`` beyond the
onset; over a step where it flows, the elements see the contact's free
velocity raised by ``F_y / eta`` and its Delassus number by ``1 / eta``.
"""
from __future__ import annotations

import numpy as np

from stage_sim.friction import element_shares, friction_bounds
from stage_sim.plant import PlantModel


class PreslidingState:
    """Positions (m) and velocities (m/s) of the masses."""

    def __init__(self, positions, velocities):
        self.positions, self.velocities = list(positions), list(velocities)


class PreslidingReference:
    """Advances ``plant`` (one Maxwell-slip contact) by steps of ``step`` seconds."""

    def __init__(self, plant: PlantModel, step: float) -> None:
        (self.mass_index, self.law), = plant.contacts()
        h = self.step = step
        mass, stiff, damp = plant.mass_matrix(), plant.stiffness_matrix(), plant.damping_matrix()
        s_inv = np.linalg.inv(mass + 0.5 * h * damp + 0.25 * h * h * stiff)
        self.free_velocity = s_inv @ (mass - 0.5 * h * damp - 0.25 * h * h * stiff)
        self.free_position = -h * s_inv @ stiff
        self.free_force = h * s_inv[:, 0]
        self.impulse = h * s_inv[:, self.mass_index]
        self.delassus = self.impulse[self.mass_index]
        count = self.law.presliding_elements
        self.k = self.law.asperity_stiffness / count
        self.c = self.law.asperity_damping / count
        self.reset([0.0] * plant.dof)

    def reset(self, positions=None, velocities=None) -> None:
        dof = len(self.free_force)
        self.state = PreslidingState(positions if positions is not None else [0.0] * dof,
                                     velocities if velocities is not None else [0.0] * dof)
        self.deflections = np.zeros(self.law.presliding_elements)
        self.junction = self.state.positions[self.mass_index]
        self.friction = 0.0
        self.creep = 0.0

    def _force(self, w, shares, lower, upper):
        demand = self.k * (self.deflections + self.step * w) + self.c * w
        total = 0.0
        for value in np.minimum(np.maximum(demand, -shares * lower), shares * upper):
            total += value      # element by element, as the kernel adds them
        return total

    def _contact_velocity(self, w0, delassus, shares, lower, upper):
        """The elements' velocity (m/s) at which ``u = w0 - delassus F(u)``."""
        slope = self.k * self.step + self.c
        points = np.sort(np.concatenate(((-shares * lower - self.k * self.deflections) / slope,
                                         (shares * upper - self.k * self.deflections) / slope)))
        residual = [p - w0 + delassus * self._force(p, shares, lower, upper) for p in points]
        if residual[0] >= 0.0:
            inside = points[0] - 1.0
        elif residual[-1] < 0.0:
            inside = points[-1] + 1.0
        else:
            i = next(i for i, r in enumerate(residual) if r >= 0.0)
            inside = 0.5 * (points[i - 1] + points[i])
        # the residual is linear between those breakpoints: solve it with the elements' regimes there
        fixed, elastic = 0.0, 0
        for share, deflection in zip(shares, self.deflections):
            demand = self.k * (deflection + self.step * inside) + self.c * inside
            if demand >= share * upper:
                fixed += share * upper
            elif demand <= -share * lower:
                fixed -= share * lower
            else:
                fixed += self.k * deflection
                elastic += 1
        return (w0 - delassus * fixed) / (1.0 + delassus * elastic * (self.k * self.step + self.c))

    def _free(self, x, v, force):
        """Velocities (m/s) after the step without friction, summed term by term as the kernel does."""
        out = []
        for row in range(len(x)):
            value = 0.0
            for column in range(len(x)):
                value += self.free_velocity[row, column] * v[column]
            for column in range(len(x)):
                value += self.free_position[row, column] * x[column]
            out.append(value + self.free_force[row] * force)
        return np.array(out)

    def advance(self, force: float, steps: int = 1) -> None:
        for _ in range(steps):
            x, v = np.array(self.state.positions), np.array(self.state.velocities)
            j, h = self.mass_index, self.step
            shares = element_shares(self.law, self.junction)
            lower, upper = friction_bounds(self.law, self.junction, v[j])
            free = self._free(x, v, force)
            u = self._contact_velocity(free[j], self.delassus, shares, lower, upper)
            self.friction = self._force(u, shares, lower, upper)
            eta, onset = self.law.creep_viscosity, self.law.creep_onset
            flowing = eta > 0.0 and not -onset * lower <= self.friction <= onset * upper
            if flowing:
                threshold = onset * upper if self.friction > 0.0 else -onset * lower
                u = self._contact_velocity(free[j] + threshold / eta, self.delassus + 1.0 / eta, shares, lower, upper)
                self.friction = self._force(u, shares, lower, upper)
            new = free - self.impulse * self.friction
            if flowing:
                self.creep += h * (new[j] - u)
            else:
                u = new[j]
            moved = self.deflections + h * u
            self.deflections = np.minimum(np.maximum(moved, -shares * lower / self.k), shares * upper / self.k)
            x = x + 0.5 * h * (v + new)
            if self.deflections[-1] != moved[-1]:
                self.junction = x[j] - self.creep - self.deflections[-1]
            self.state = PreslidingState(x.tolist(), new.tolist())
