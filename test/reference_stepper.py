"""Reference copy of the pure-Python Moreau stepper the compiled kernel replaced (tests only).

Kept verbatim from before the kernel (only the class renamed) so that the tests can compare
the compiled step with an independent implementation of the same scheme.

Moreau-type time-stepping of a plant with set-valued friction.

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
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import product

import numpy as np

from stage_sim.friction import friction_bounds
from stage_sim.plant import PlantModel

_RIGID = math.inf
_LOWER, _INTERIOR, _UPPER = -1, 0, 1


@dataclass
class PlantState:
    """Positions (m), velocities (m/s), asperity deflections (m, one per contact)."""

    positions: list[float]
    velocities: list[float]
    deflections: list[float]


class ReferenceStepper:
    """Advances a :class:`PlantModel` by fixed steps of ``step`` seconds."""

    def __init__(self, plant: PlantModel, step: float) -> None:
        if not (math.isfinite(step) and step > 0.0):
            raise ValueError(f"step={step!r}: integration step must be > 0 s")
        self.plant = plant
        self.step = step
        h = step
        mass = plant.mass_matrix()
        stiff = plant.stiffness_matrix()
        damp = plant.damping_matrix()
        s_matrix = mass + 0.5 * h * damp + 0.25 * h * h * stiff
        s_inv = np.linalg.inv(s_matrix)
        r_matrix = mass - 0.5 * h * damp - 0.25 * h * h * stiff
        self._free_from_velocity = (s_inv @ r_matrix).tolist()
        self._free_from_position = (-h * s_inv @ stiff).tolist()
        self._free_from_force = (h * s_inv[:, 0]).tolist()
        self._contacts = plant.contacts()
        indices = [j for j, _ in self._contacts]
        # velocity change of every mass per unit friction force of each contact
        self._impulse_columns = [(h * s_inv[:, j]).tolist() for j in indices]
        self._delassus = [[h * s_inv[a, b] for b in indices] for a in indices]
        self._slopes = [
            _RIGID if law.is_rigid else law.asperity_stiffness * h + law.asperity_damping
            for _, law in self._contacts
        ]
        self._regimes = [_INTERIOR] * len(self._contacts)
        self._combinations = list(product((_INTERIOR, _LOWER, _UPPER), repeat=len(self._contacts)))
        dof = plant.dof
        self.state = PlantState([0.0] * dof, [0.0] * dof, [0.0] * len(self._contacts))
        self.friction_forces = [0.0] * len(self._contacts)
        self.stuck = [False] * len(self._contacts)

    @property
    def contact_indices(self) -> list[int]:
        """Mass index of each friction contact, in contact order."""
        return [j for j, _ in self._contacts]

    def reset(self, positions=None, velocities=None) -> None:
        """Set the state (defaults: at rest at zero, asperities relaxed)."""
        dof = self.plant.dof
        self.state = PlantState(
            [float(x) for x in (positions if positions is not None else [0.0] * dof)],
            [float(v) for v in (velocities if velocities is not None else [0.0] * dof)],
            [0.0] * len(self._contacts),
        )
        if len(self.state.positions) != dof or len(self.state.velocities) != dof:
            raise ValueError(f"positions and velocities need {dof} entries")
        self._regimes = [_INTERIOR] * len(self._contacts)
        self.friction_forces = [0.0] * len(self._contacts)
        self.stuck = [False] * len(self._contacts)

    def advance(self, force: float, steps: int = 1) -> None:
        """Take ``steps`` steps with the actuator force ``force`` (N) held constant."""
        if len(self._contacts) == 1:
            self._advance_one_contact(force, steps)
            return
        for _ in range(steps):
            self._one_step(force)

    def _advance_one_contact(self, force: float, steps: int) -> None:
        """The same step as :meth:`_one_step` for one contact, unrolled over local floats.

        Most setups have a single friction contact; this path is about four
        times faster than the general one and gives identical results.
        """
        h = self.step
        state = self.state
        dof = len(state.positions)
        (j, law), = self._contacts
        slope = self._slopes[0]
        rigid = slope == _RIGID
        g = self._delassus[0][0]
        k_a = law.asperity_stiffness
        constant_bounds = not law.is_position_dependent and (
            law.stribeck_shape == 0.0 or (law.coulomb_pos == law.static_pos
                                          and law.coulomb_neg == law.static_neg))
        lower, upper = law.static_neg, law.static_pos
        deflection = state.deflections[0]
        friction = self.friction_forces[0]
        stuck = self.stuck[0]
        if dof == 1:
            a, = self._free_from_velocity[0]
            p, = self._free_from_position[0]
            b, = self._free_from_force
            c, = self._impulse_columns[0]
            x, v = state.positions[0], state.velocities[0]
            for _ in range(steps):
                if not constant_bounds:
                    lower, upper = friction_bounds(law, x, v)
                w0 = a * v + p * x + b * force
                demand = w0 / g if rigid else (k_a * deflection + slope * w0) / (1.0 + slope * g)
                stuck = False
                if demand > upper:
                    friction = upper
                elif demand < -lower:
                    friction = -lower
                else:
                    friction = demand
                    stuck = rigid
                new_v = 0.0 if stuck else w0 - c * friction
                if not rigid:
                    deflection = min(max(deflection + h * new_v, -lower / k_a), upper / k_a)
                x += 0.5 * h * (v + new_v)
                v = new_v
            state.positions, state.velocities = [x], [v]
        else:
            (a00, a01), (a10, a11) = self._free_from_velocity
            (p00, p01), (p10, p11) = self._free_from_position
            b0, b1 = self._free_from_force
            c0, c1 = self._impulse_columns[0]
            x0, x1 = state.positions
            v0, v1 = state.velocities
            for _ in range(steps):
                if not constant_bounds:
                    lower, upper = friction_bounds(law, x1 if j else x0, v1 if j else v0)
                f0 = a00 * v0 + a01 * v1 + p00 * x0 + p01 * x1 + b0 * force
                f1 = a10 * v0 + a11 * v1 + p10 * x0 + p11 * x1 + b1 * force
                w0 = f1 if j else f0
                demand = w0 / g if rigid else (k_a * deflection + slope * w0) / (1.0 + slope * g)
                stuck = False
                if demand > upper:
                    friction = upper
                elif demand < -lower:
                    friction = -lower
                else:
                    friction = demand
                    stuck = rigid
                n0 = f0 - c0 * friction
                n1 = f1 - c1 * friction
                if stuck:
                    if j:
                        n1 = 0.0
                    else:
                        n0 = 0.0
                if not rigid:
                    deflection = min(max(deflection + h * (n1 if j else n0), -lower / k_a), upper / k_a)
                x0 += 0.5 * h * (v0 + n0)
                x1 += 0.5 * h * (v1 + n1)
                v0, v1 = n0, n1
            state.positions, state.velocities = [x0, x1], [v0, v1]
        state.deflections = [deflection]
        self.friction_forces = [friction]
        self.stuck = [stuck]

    def _one_step(self, force: float) -> None:
        h = self.step
        state = self.state
        q, v = state.positions, state.velocities
        dof = len(q)
        free = [
            sum(self._free_from_velocity[i][l] * v[l] + self._free_from_position[i][l] * q[l]
                for l in range(dof)) + self._free_from_force[i] * force
            for i in range(dof)
        ]
        new_v = free
        if self._contacts:
            forces, stuck = self._solve_contacts(free, q, v)
            for column, f in zip(self._impulse_columns, forces):
                if f != 0.0:
                    new_v = [vi - ci * f for vi, ci in zip(new_v, column)]
            for c, (j, _) in enumerate(self._contacts):
                if stuck[c]:
                    new_v[j] = 0.0
            self._update_deflections(new_v)
            self.friction_forces = forces
            self.stuck = stuck
        state.positions = [qi + 0.5 * h * (vi + ni) for qi, vi, ni in zip(q, v, new_v)]
        state.velocities = new_v

    def _solve_contacts(self, free, q, v):
        """Friction forces (N) of all contacts and which rigid contacts stick."""
        bounds = [friction_bounds(law, q[j], v[j]) for j, law in self._contacts]
        self._step_bounds = bounds
        w0 = [free[j] for j, _ in self._contacts]
        anchors = [
            0.0 if law.is_rigid else law.asperity_stiffness * d
            for (_, law), d in zip(self._contacts, self.state.deflections)
        ]
        if len(self._contacts) == 1:
            return self._solve_single(w0[0], anchors[0], bounds[0])
        return self._solve_coupled(w0, anchors, bounds)

    def _solve_single(self, w0, anchor, bounds):
        g = self._delassus[0][0]
        slope = self._slopes[0]
        lower, upper = bounds
        demand = w0 / g if slope == _RIGID else (anchor + slope * w0) / (1.0 + slope * g)
        if demand > upper:
            return [upper], [False]
        if demand < -lower:
            return [-lower], [False]
        return [demand], [slope == _RIGID]

    def _solve_coupled(self, w0, anchors, bounds):
        """Two contacts: the unique consistent stick/slip combination."""
        best = None
        ordered = [tuple(self._regimes)] + [c for c in self._combinations if c != tuple(self._regimes)]
        for regimes in ordered:
            forces = self._forces_for(regimes, w0, anchors, bounds)
            if forces is None:
                continue
            violation = self._violation(regimes, forces, w0, anchors, bounds)
            if best is None or violation < best[0]:
                best = (violation, regimes, forces)
            if violation <= 1e-12 * (1.0 + max(abs(f) for f in forces)):
                break
        _, regimes, forces = best
        self._regimes = list(regimes)
        stuck = [r == _INTERIOR and s == _RIGID for r, s in zip(regimes, self._slopes)]
        return forces, stuck

    def _forces_for(self, regimes, w0, anchors, bounds):
        """Solve the 2x2 linear system of one stick/slip combination."""
        g = self._delassus
        rows, rhs = [], []
        for c, regime in enumerate(regimes):
            lower, upper = bounds[c]
            if regime == _UPPER:
                rows.append([1.0 if d == c else 0.0 for d in range(2)])
                rhs.append(upper)
            elif regime == _LOWER:
                rows.append([1.0 if d == c else 0.0 for d in range(2)])
                rhs.append(-lower)
            elif self._slopes[c] == _RIGID:  # w_c = 0
                rows.append([g[c][0], g[c][1]])
                rhs.append(w0[c])
            else:  # F_c = anchor + slope * w_c
                slope = self._slopes[c]
                rows.append([(1.0 if d == c else 0.0) + slope * g[c][d] for d in range(2)])
                rhs.append(anchors[c] + slope * w0[c])
        det = rows[0][0] * rows[1][1] - rows[0][1] * rows[1][0]
        if det == 0.0:
            return None
        return [(rhs[0] * rows[1][1] - rows[0][1] * rhs[1]) / det,
                (rows[0][0] * rhs[1] - rhs[0] * rows[1][0]) / det]

    def _violation(self, regimes, forces, w0, anchors, bounds):
        """How far a candidate solution is from satisfying the contact laws."""
        g = self._delassus
        worst = 0.0
        for c, regime in enumerate(regimes):
            lower, upper = bounds[c]
            w = w0[c] - g[c][0] * forces[0] - g[c][1] * forces[1]
            slope = self._slopes[c]
            if regime == _INTERIOR:
                worst = max(worst, forces[c] - upper, -lower - forces[c])
            else:
                # the demand of the unsaturated law must lie beyond the bound
                if slope == _RIGID:
                    excess = -w if regime == _UPPER else w
                    scale = 1.0 / g[c][c]
                else:
                    demand = anchors[c] + slope * w
                    excess = (upper - demand) if regime == _UPPER else (demand + lower)
                    scale = 1.0
                worst = max(worst, excess * scale)
        return worst

    def _update_deflections(self, new_v) -> None:
        h = self.step
        deflections = self.state.deflections
        for c, (j, law) in enumerate(self._contacts):
            if law.is_rigid:
                continue
            lower, upper = self._step_bounds[c]
            stretched = deflections[c] + h * new_v[j]
            k_a = law.asperity_stiffness
            deflections[c] = min(max(stretched, -lower / k_a), upper / k_a)
