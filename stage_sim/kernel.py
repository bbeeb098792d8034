"""Compiled plant and encoder: the Moreau step with its contact solve, and the quantiser.

These numba functions are the only place where the step of
:mod:`stage_sim.integrator` is computed; :class:`~stage_sim.integrator.MoreauStepper`
(used by the plant node) and the closed-loop lane kernel
(:mod:`stage_control.closed_loop`) both call them.  The pieces, in the order of
one step of length ``h``:

* :func:`free_velocity`: the trapezoidal rule for the linear part,
  ``S v_free = R v - h K q + h B u``, written with the precomputed rows of
  ``S^-1 R``, ``-h S^-1 K`` and ``h S^-1 B`` (:class:`PlantArrays`);
* :func:`contact_bounds`: the force interval ``[-lower, upper]`` of one contact
  over the step, from the Stribeck law (3.2-3.3) and the ripple (App. D) at
  the start of the step;
* :func:`solve_one_contact` / :func:`solve_two_contacts`: the implicit friction
  impulse at velocity level, ``w = w0 - h G F`` with ``G = W^T S^-1 W``, for
  rigid Coulomb (stick is ``w = 0``) or micro-slip contacts
  (``F = k_a (delta + h w) + c_a w`` within the band);
* :func:`moreau_step`: composes them and updates positions,
  ``q+ = q + h (v + v+) / 2``, and asperity deflections.

A plant's data travel as plain arrays (:class:`PlantArrays`), so one compiled
step serves every plant with one or two masses and zero, one or two contacts.
:func:`encoder_count` is the quantiser of :mod:`stage_sim.encoder`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from stage_sim.friction import ripple_scale, sliding_level
from stage_sim.plant import PlantModel

#: columns of a contact's row in :attr:`PlantArrays.laws`
(STATIC_POS, STATIC_NEG, COULOMB_POS, COULOMB_NEG, STRIBECK_SHAPE, RIPPLE_AMPLITUDE,
 RIPPLE_PERIOD, RIPPLE_PHASE, ASPERITY_STIFFNESS, CONSTANT_BOUNDS) = range(10)
LAW_COLUMNS = 10
#: slope of a rigid contact's law in stick
RIGID = math.inf
#: stick/slip regime of a contact in the two-contact solve
LOWER, INTERIOR, UPPER = -1, 0, 1
#: tried in this order after the regimes of the previous step
_REGIMES = np.array([[INTERIOR, INTERIOR], [INTERIOR, LOWER], [INTERIOR, UPPER],
                     [LOWER, INTERIOR], [LOWER, LOWER], [LOWER, UPPER],
                     [UPPER, INTERIOR], [UPPER, LOWER], [UPPER, UPPER]], dtype=np.int64)


@dataclass(frozen=True)
class PlantArrays:
    """A plant and step ``h`` (s) as the arrays the compiled step takes.

    ``free_from_velocity`` ``S^-1 R`` and ``free_from_position`` ``-h S^-1 K``
    are ``(dof, dof)``; ``free_from_force`` ``h S^-1 B`` (m/s per N) is ``(dof,)``;
    ``impulse_columns[c]`` is the velocity change of every mass per N of
    contact ``c`` (``h S^-1 W``), ``delassus`` ``G`` (``(contacts, contacts)``, m/(N s)),
    ``slopes`` the law's slope in stick (``k_a h + c_a`` N s/m, :data:`RIGID`
    for Coulomb), ``contact_mass`` the mass index of each contact and ``laws``
    one row per contact (columns :data:`STATIC_POS` ... :data:`CONSTANT_BOUNDS`).
    """

    step: float
    free_from_velocity: np.ndarray
    free_from_position: np.ndarray
    free_from_force: np.ndarray
    impulse_columns: np.ndarray
    delassus: np.ndarray
    slopes: np.ndarray
    contact_mass: np.ndarray
    laws: np.ndarray

    @classmethod
    def from_plant(cls, plant: PlantModel, step: float) -> "PlantArrays":
        """The arrays of ``plant`` for steps of ``step`` seconds (raises ``ValueError`` if ``step <= 0``)."""
        if not (math.isfinite(step) and step > 0.0):
            raise ValueError(f"step={step!r}: integration step must be > 0 s")
        h = step
        mass, stiff, damp = plant.mass_matrix(), plant.stiffness_matrix(), plant.damping_matrix()
        s_inv = np.linalg.inv(mass + 0.5 * h * damp + 0.25 * h * h * stiff)
        r_matrix = mass - 0.5 * h * damp - 0.25 * h * h * stiff
        contacts = plant.contacts()
        indices = [j for j, _ in contacts]
        laws = np.zeros((len(contacts), LAW_COLUMNS))
        for row, (_, law) in zip(laws, contacts):
            row[[STATIC_POS, STATIC_NEG, COULOMB_POS, COULOMB_NEG, STRIBECK_SHAPE, RIPPLE_AMPLITUDE,
                 RIPPLE_PERIOD, RIPPLE_PHASE]] = (
                law.static_pos, law.static_neg, law.coulomb_pos, law.coulomb_neg, law.stribeck_shape,
                law.ripple_amplitude, law.ripple_period, law.ripple_phase)
            row[ASPERITY_STIFFNESS] = 0.0 if law.is_rigid else law.asperity_stiffness
            row[CONSTANT_BOUNDS] = float(law.ripple_amplitude == 0.0 and (
                law.stribeck_shape == 0.0 or (law.coulomb_pos == law.static_pos
                                              and law.coulomb_neg == law.static_neg)))
        return cls(
            step=float(h),
            free_from_velocity=np.ascontiguousarray(s_inv @ r_matrix),
            free_from_position=np.ascontiguousarray(-h * s_inv @ stiff),
            free_from_force=np.ascontiguousarray(h * s_inv[:, 0]),
            impulse_columns=np.array([h * s_inv[:, j] for j in indices]).reshape(len(indices), plant.dof),
            delassus=np.array([[h * s_inv[a, b] for b in indices] for a in indices]).reshape(
                len(indices), len(indices)),
            slopes=np.array([RIGID if law.is_rigid else law.asperity_stiffness * h + law.asperity_damping
                             for _, law in contacts], dtype=float),
            contact_mass=np.array(indices, dtype=np.int64),
            laws=laws)

    def as_args(self) -> tuple:
        """The arrays in the order of the compiled functions' plant arguments."""
        return (self.free_from_velocity, self.free_from_position, self.free_from_force,
                self.impulse_columns, self.delassus, self.slopes, self.contact_mass, self.laws,
                self.step)


@njit(cache=True, nogil=True)
def contact_bounds(law, position, velocity):
    """``(lower, upper)`` of the friction force of one contact over a step, N (3.2-3.3, App. D).

    The levels are taken at the state at the start of the step; in stick the
    interval is the full static band.
    """
    if law[CONSTANT_BOUNDS] != 0.0:
        return law[STATIC_NEG], law[STATIC_POS]
    scale = ripple_scale(law[RIPPLE_AMPLITUDE], law[RIPPLE_PERIOD], law[RIPPLE_PHASE], position)
    speed = abs(velocity)
    upper = sliding_level(law[STATIC_POS], law[COULOMB_POS], law[STRIBECK_SHAPE], speed)
    lower = sliding_level(law[STATIC_NEG], law[COULOMB_NEG], law[STRIBECK_SHAPE], speed)
    return scale * lower, scale * upper


@njit(cache=True, nogil=True)
def free_velocity(free_v, free_q, free_u, positions, velocities, force, mass):
    """Velocity of mass ``mass`` (m/s) after the step without friction (trapezoidal rule)."""
    value = 0.0
    for other in range(positions.shape[0]):
        value += free_v[mass, other] * velocities[other]
    for other in range(positions.shape[0]):
        value += free_q[mass, other] * positions[other]
    return value + free_u[mass] * force


@njit(cache=True, nogil=True)
def solve_one_contact(w0, anchor, delassus, slope, lower, upper):
    """Friction force (N) of a single contact and whether it sticks.

    The unsaturated demand is the force that makes the contact velocity zero
    (rigid, ``w0 / G``) or that satisfies the asperity law
    (``(k_a delta + slope w0) / (1 + slope G)``); the band clips it.
    """
    rigid = slope == RIGID
    demand = w0 / delassus if rigid else (anchor + slope * w0) / (1.0 + slope * delassus)
    if demand > upper:
        return upper, False
    if demand < -lower:
        return -lower, False
    return demand, rigid


@njit(cache=True, nogil=True)
def _constraint_row(contact, regime, w0, anchor, lower, upper, g_first, g_second, slope):
    """One row ``(a0, a1, rhs)`` of the 2x2 system of a stick/slip combination."""
    unit_first = 1.0 if contact == 0 else 0.0
    unit_second = 1.0 - unit_first
    if regime == UPPER:
        return unit_first, unit_second, upper
    if regime == LOWER:
        return unit_first, unit_second, -lower
    if slope == RIGID:  # w_c = 0
        return g_first, g_second, w0
    return unit_first + slope * g_first, unit_second + slope * g_second, anchor + slope * w0


@njit(cache=True, nogil=True)
def _law_violation(contact, regime, first, second, w0, anchor, lower, upper, delassus, slope):
    """How far forces ``(first, second)`` are from the law of ``contact`` in ``regime``."""
    g_first, g_second = delassus[contact, 0], delassus[contact, 1]
    force = first if contact == 0 else second
    w = w0 - g_first * first - g_second * second
    if regime == INTERIOR:
        return max(force - upper, -lower - force)
    # the demand of the unsaturated law must lie beyond the bound
    if slope == RIGID:
        excess = -w if regime == UPPER else w
        return excess * (1.0 / delassus[contact, contact])
    demand = anchor + slope * w
    return (upper - demand) if regime == UPPER else (demand + lower)


@njit(cache=True, nogil=True)
def solve_two_contacts(w0_first, w0_second, anchors, lowers, uppers, delassus, slopes, regimes):
    """Forces (N) of two coupled contacts: the unique consistent stick/slip combination.

    Tries the combination of the previous step first (``regimes``, updated in
    place), then the other eight; stops at the first that satisfies both laws.
    """
    w0 = (w0_first, w0_second)
    best_violation, best_first, best_second = math.inf, 0.0, 0.0
    best_regimes = (regimes[0], regimes[1])
    for attempt in range(10):
        if attempt == 0:
            first_regime, second_regime = regimes[0], regimes[1]
        else:
            first_regime, second_regime = _REGIMES[attempt - 1, 0], _REGIMES[attempt - 1, 1]
            if first_regime == regimes[0] and second_regime == regimes[1]:
                continue
        a00, a01, b0 = _constraint_row(0, first_regime, w0[0], anchors[0], lowers[0], uppers[0],
                                       delassus[0, 0], delassus[0, 1], slopes[0])
        a10, a11, b1 = _constraint_row(1, second_regime, w0[1], anchors[1], lowers[1], uppers[1],
                                       delassus[1, 0], delassus[1, 1], slopes[1])
        det = a00 * a11 - a01 * a10
        if det == 0.0:
            continue
        first = (b0 * a11 - a01 * b1) / det
        second = (a00 * b1 - b0 * a10) / det
        violation = max(0.0, _law_violation(0, first_regime, first, second, w0[0], anchors[0],
                                            lowers[0], uppers[0], delassus, slopes[0]))
        violation = max(violation, _law_violation(1, second_regime, first, second, w0[1], anchors[1],
                                                  lowers[1], uppers[1], delassus, slopes[1]))
        if violation < best_violation:
            best_violation, best_first, best_second = violation, first, second
            best_regimes = (first_regime, second_regime)
        if violation <= 1e-12 * (1.0 + max(abs(first), abs(second))):
            break
    regimes[0], regimes[1] = best_regimes
    return best_first, best_second


@njit(cache=True, nogil=True)
def moreau_step(positions, velocities, deflections, friction, stuck, regimes, force,
                free_v, free_q, free_u, impulse, delassus, slopes, contact_mass, laws, step):
    """One Moreau step of length ``step`` (s) with actuator force ``force`` (N), in place.

    ``positions``/``velocities`` (m, m/s) have one entry per mass;
    ``deflections`` (m, asperity), ``friction`` (N, resisting + motion),
    ``stuck`` and ``regimes`` one per contact.
    """
    dof = positions.shape[0]
    contacts = slopes.shape[0]
    new_first = free_velocity(free_v, free_q, free_u, positions, velocities, force, 0)
    new_second = free_velocity(free_v, free_q, free_u, positions, velocities, force, 1) if dof == 2 else 0.0
    lowers = (0.0, 0.0)
    uppers = (0.0, 0.0)
    if contacts == 1:
        j = contact_mass[0]
        lower, upper = contact_bounds(laws[0], positions[j], velocities[j])
        lowers, uppers = (lower, 0.0), (upper, 0.0)
        w0 = new_second if j == 1 else new_first
        force_0, stuck_0 = solve_one_contact(w0, laws[0, ASPERITY_STIFFNESS] * deflections[0],
                                             delassus[0, 0], slopes[0], lower, upper)
        new_first -= impulse[0, 0] * force_0
        if dof == 2:
            new_second -= impulse[0, 1] * force_0
        friction[0], stuck[0] = force_0, stuck_0
    elif contacts == 2:
        j0, j1 = contact_mass[0], contact_mass[1]
        lower_0, upper_0 = contact_bounds(laws[0], positions[j0], velocities[j0])
        lower_1, upper_1 = contact_bounds(laws[1], positions[j1], velocities[j1])
        lowers, uppers = (lower_0, lower_1), (upper_0, upper_1)
        anchors = (laws[0, ASPERITY_STIFFNESS] * deflections[0], laws[1, ASPERITY_STIFFNESS] * deflections[1])
        w0_0 = new_second if j0 == 1 else new_first
        w0_1 = new_second if j1 == 1 else new_first
        force_0, force_1 = solve_two_contacts(w0_0, w0_1, anchors, lowers, uppers, delassus, slopes, regimes)
        for c, value in ((0, force_0), (1, force_1)):
            if value != 0.0:
                new_first -= impulse[c, 0] * value
                if dof == 2:
                    new_second -= impulse[c, 1] * value
            friction[c] = value
            stuck[c] = regimes[c] == INTERIOR and slopes[c] == RIGID
    for c in range(contacts):
        if stuck[c]:
            if contact_mass[c] == 1:
                new_second = 0.0
            else:
                new_first = 0.0
    for c in range(contacts):
        k_a = laws[c, ASPERITY_STIFFNESS]
        if k_a != 0.0:
            stretched = deflections[c] + step * (new_second if contact_mass[c] == 1 else new_first)
            deflections[c] = min(max(stretched, -lowers[c] / k_a), uppers[c] / k_a)
    positions[0] += 0.5 * step * (velocities[0] + new_first)
    velocities[0] = new_first
    if dof == 2:
        positions[1] += 0.5 * step * (velocities[1] + new_second)
        velocities[1] = new_second


@njit(cache=True, nogil=True)
def advance_plant(positions, velocities, deflections, friction, stuck, regimes, force, steps,
                  free_v, free_q, free_u, impulse, delassus, slopes, contact_mass, laws, step):
    """``steps`` Moreau steps with ``force`` (N) held (zero-order hold), in place."""
    for _ in range(steps):
        moreau_step(positions, velocities, deflections, friction, stuck, regimes, force,
                    free_v, free_q, free_u, impulse, delassus, slopes, contact_mass, laws, step)


@njit(cache=True, nogil=True)
def encoder_count(position, offset, noise, resolution):
    """Encoder count (an integer, as float) of a true position: ``round((x + offset + n) / res)``.

    Rounds half to even, as Python's ``round``.
    """
    return np.rint((position + offset + noise) / resolution)
