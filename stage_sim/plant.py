"""Plant models: the 1-DOF sliding mass (3.1) and the 2-mass flexible stage (2.1, 2.9, 4.1).

Both are written as one linear mechanical system with friction contacts:

    M v' = -K q - D v + B u - sum_j e_j F_j,       q' = v

with ``q = [x1]`` (1-DOF) or ``q = [x1, x2]`` (motor/actuated mass, then
carriage/load).  The actuator force ``u`` acts on ``x1``; the controller's main
sensor reads the last coordinate (the load).  ``K`` holds the coupling
stiffness ``k`` and ``D`` the coupling damper ``d`` plus the dampers to the world
``d_f1, d_f2`` of (2.9) and the viscous friction coefficients.  In (2.9) the
thesis prints ``+ d_f,j x_j'``; a damper dissipates only with the minus sign,
which is what is used here.  ``F_j`` is the set-valued friction of the contact
on mass ``j`` (:mod:`stage_sim.friction`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stage_sim.friction import FrictionLaw


@dataclass(frozen=True)
class PlantModel:
    """Masses in kg, stiffness in N/m, dampers in N s/m.

    ``friction[j]`` is the law of the contact on mass ``j`` or ``None``.
    With one mass, ``stiffness`` and ``damping`` are unused.
    """

    masses: tuple[float, ...]
    stiffness: float = 0.0
    damping: float = 0.0
    ground_damping: tuple[float, ...] = ()
    friction: tuple[FrictionLaw | None, ...] = ()
    name: str = field(default="plant", compare=False)

    def __post_init__(self) -> None:
        dof = len(self.masses)
        if not self.ground_damping:
            object.__setattr__(self, "ground_damping", (0.0,) * dof)
        if not self.friction:
            object.__setattr__(self, "friction", (None,) * dof)
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

    def problems(self) -> list[str]:
        """Every field outside its allowed range."""
        dof = len(self.masses)
        out = []
        if dof not in (1, 2):
            out.append(f"masses: {dof} given, 1 or 2 allowed")
        for index, mass in enumerate(self.masses):
            if not (math.isfinite(mass) and mass > 0.0):
                out.append(f"masses[{index}]={mass!r}: must be > 0 kg")
        for name in ("stiffness", "damping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                out.append(f"{name}={value!r}: must be finite and >= 0")
        if dof == 2 and self.stiffness <= 0.0:
            out.append("stiffness: must be > 0 N/m for the 2-mass stage")
        if len(self.ground_damping) != dof or len(self.friction) != dof:
            out.append("ground_damping and friction need one entry per mass")
        presliding = [j for j, law in enumerate(self.friction) if law is not None and law.is_presliding]
        if presliding and len([law for law in self.friction if law is not None]) != 1:
            out.append(f"friction[{presliding[0]}]: a Maxwell-slip contact (presliding_elements >= 1) "
                       "must be the plant's only friction contact")
        for index, value in enumerate(self.ground_damping):
            if not (math.isfinite(value) and value >= 0.0):
                out.append(f"ground_damping[{index}]={value!r}: must be >= 0 N s/m")
        return out

    @property
    def dof(self) -> int:
        """Number of masses (1 or 2)."""
        return len(self.masses)

    @property
    def load_index(self) -> int:
        """Index of the sensed load (the carriage); the motor is index 0."""
        return self.dof - 1

    def contacts(self) -> list[tuple[int, FrictionLaw]]:
        """The friction contacts as ``(mass index, law)``."""
        return [(j, law) for j, law in enumerate(self.friction) if law is not None]

    def mass_matrix(self) -> np.ndarray:
        """``M`` (kg)."""
        return np.diag(np.asarray(self.masses, dtype=float))

    def stiffness_matrix(self) -> np.ndarray:
        """``K`` (N/m) of the coupling spring."""
        if self.dof == 1:
            return np.zeros((1, 1))
        k = self.stiffness
        return np.array([[k, -k], [-k, k]])

    def damping_matrix(self, include_viscous_friction: bool = True) -> np.ndarray:
        """``D`` (N s/m): coupling damper, dampers to the world, viscous friction."""
        dof = self.dof
        if dof == 1:
            matrix = np.zeros((1, 1))
        else:
            d = self.damping
            matrix = np.array([[d, -d], [-d, d]])
        for j in range(dof):
            matrix[j, j] += self.ground_damping[j]
            law = self.friction[j]
            if include_viscous_friction and law is not None:
                matrix[j, j] += law.viscous
        return matrix

    def state_space(self) -> tuple[np.ndarray, np.ndarray]:
        """Friction-free linear part ``x' = A x + B u`` with ``x = [q, v]``."""
        dof = self.dof
        m_inv = np.linalg.inv(self.mass_matrix())
        a = np.zeros((2 * dof, 2 * dof))
        a[:dof, dof:] = np.eye(dof)
        a[dof:, :dof] = -m_inv @ self.stiffness_matrix()
        a[dof:, dof:] = -m_inv @ self.damping_matrix()
        b = np.zeros((2 * dof, 1))
        b[dof, 0] = 1.0 / self.masses[0]
        return a, b
