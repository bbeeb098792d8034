"""Compiled plant and encoder: the Moreau step with its contact solve, and the quantiser.

These numba functions are the only place where the step of
:mod:`stage_sim.integrator` is computed; :class:`~stage_sim.integrator.MoreauStepper`
(used by the plant node) and the closed-loop lane kernel
(:mod:`stage_control.closed_loop`) both call them.  The pieces, in the order of
one step of length ``h``:

* :func:`free_velocity`: the trapezoidal rule for the linear part,
  ``S v_free = R v - h K q + h B u``, written with the precomputed rows of
  ``S^-1 R``, ``-h S^-1 K`` and ``h S^-1 B`` (:class:`PlantArrays`);
* :func:`contact_scale` and :func:`contact_bounds`: the force interval
  ``[-lower, upper]`` of one contact over the step, from the Stribeck law
  (3.2-3.3) and the position-dependent scale (ripple and roughness, App. D) at
  the start of the step; the scale is kept in the state with the position it
  belongs to and recomputed only when the contact has moved, so a stuck
  contact (the most of a settling run) costs no more than a smooth one;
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

from stage_sim import friction
from stage_sim.compiled import drop_stale_caches, inlined_piece, kernel_piece, python_twin
from stage_sim.friction import PRESLIDING_MAX_ELEMENTS, element_share, level_scale, sliding_level
from stage_sim.plant import PlantModel

#: columns of a contact's law, in :attr:`PlantArrays.laws` and in the plant vector
(STATIC_POS, STATIC_NEG, COULOMB_POS, COULOMB_NEG, STRIBECK_SHAPE, RIPPLE_AMPLITUDE,
 RIPPLE_PERIOD, RIPPLE_PHASE, ASPERITY_STIFFNESS, CONSTANT_BOUNDS, ROUGHNESS_AMPLITUDE,
 ROUGHNESS_WAVELENGTH_MIN, ROUGHNESS_WAVELENGTH_MAX, ROUGHNESS_HARMONICS, ROUGHNESS_SEED,
 ASPERITY_DAMPING, PRESLIDING_ELEMENTS, PRESLIDING_SCATTER, CREEP_ONSET, CREEP_VISCOSITY) = range(20)
LAW_COLUMNS = 20
#: slope of a rigid contact's law in stick
RIGID = math.inf
#: stick/slip regime of a contact in the two-contact solve
LOWER, INTERIOR, UPPER = -1, 0, 1
#: tried in this order after the regimes of the previous step
_REGIMES = np.array([[INTERIOR, INTERIOR], [INTERIOR, LOWER], [INTERIOR, UPPER],
                     [LOWER, INTERIOR], [LOWER, LOWER], [LOWER, UPPER],
                     [UPPER, INTERIOR], [UPPER, LOWER], [UPPER, UPPER]], dtype=np.int64)

#: layout of the plant vector (:meth:`PlantArrays.vector`): counts, the rows of
#: ``S^-1 R`` and ``-h S^-1 K`` (row-major 2x2), ``h S^-1 B``, the step, ``G`` (2x2),
#: then one block per contact: its mass, slope, impulse column (2) and law
DOF, CONTACTS, FREE_FROM_VELOCITY, FREE_FROM_POSITION, FREE_FROM_FORCE, STEP, DELASSUS = 0, 1, 2, 6, 10, 12, 13
CONTACT_BLOCKS = 17
CONTACT_MASS, CONTACT_SLOPE, CONTACT_IMPULSE, CONTACT_LAW = 0, 1, 2, 4
CONTACT_STRIDE = CONTACT_LAW + LAW_COLUMNS
PLANT_VECTOR_SIZE = CONTACT_BLOCKS + 2 * CONTACT_STRIDE
#: layout of a plant state (a tuple of floats): positions (m), velocities (m/s),
#: asperity deflections (m), friction forces (N), stuck flags and regimes, two slots each;
#: then, per contact, the position-dependent scale of its levels (App. D) and the position (m)
#: it was computed at (NaN: not yet), so that a contact that has not moved does not recompute it
POSITION, VELOCITY, DEFLECTION, FRICTION, STUCK, REGIME, LEVEL_SCALE, LEVEL_SCALE_AT = 0, 2, 4, 6, 8, 10, 12, 14
#: then the Maxwell-slip elements of a presliding contact (the first contact; a plant with one is
#: allowed only one contact): deflections (m), their shares of the level, the junction (m: the
#: slider position of the strongest element, NaN: the contact's position) and the junction the
#: shares were computed at (NaN: not yet), and how far (m) its creep junction has flowed
ELEMENT_DEFLECTION, ELEMENT_SHARE, JUNCTION, SHARES_AT, CREEP_TRAVEL = 16, 16 + PRESLIDING_MAX_ELEMENTS, \
    16 + 2 * PRESLIDING_MAX_ELEMENTS, 17 + 2 * PRESLIDING_MAX_ELEMENTS, 18 + 2 * PRESLIDING_MAX_ELEMENTS
STATE_SIZE = 19 + 2 * PRESLIDING_MAX_ELEMENTS
assert PRESLIDING_MAX_ELEMENTS == 8, "presliding_step and initial_plant_state spell out eight elements"


@dataclass(frozen=True)
class PlantArrays:
    """A plant and step ``h`` (s) as the numbers the compiled step takes.

    ``free_from_velocity`` ``S^-1 R`` and ``free_from_position`` ``-h S^-1 K``
    are ``(dof, dof)``; ``free_from_force`` ``h S^-1 B`` (m/s per N) is ``(dof,)``;
    ``impulse_columns[c]`` is the velocity change of every mass per N of
    contact ``c`` (``h S^-1 W``), ``delassus`` ``G`` (``(contacts, contacts)``, m/(N s)),
    ``slopes`` the law's slope in stick (``k_a h + c_a`` N s/m, :data:`RIGID`
    for Coulomb), ``contact_mass`` the mass index of each contact and ``laws``
    one row per contact (columns :data:`STATIC_POS` ... :data:`CONSTANT_BOUNDS`).
    :meth:`vector` packs them for the compiled functions.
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
            row[[ROUGHNESS_AMPLITUDE, ROUGHNESS_WAVELENGTH_MIN, ROUGHNESS_WAVELENGTH_MAX,
                 ROUGHNESS_HARMONICS, ROUGHNESS_SEED]] = (
                law.roughness_amplitude, law.roughness_wavelength_min, law.roughness_wavelength_max,
                law.roughness_harmonics, law.roughness_seed)
            row[ASPERITY_STIFFNESS] = 0.0 if law.is_rigid else law.asperity_stiffness
            row[[ASPERITY_DAMPING, PRESLIDING_ELEMENTS, PRESLIDING_SCATTER, CREEP_ONSET, CREEP_VISCOSITY]] = (
                law.asperity_damping, law.presliding_elements, law.presliding_scatter, law.creep_onset,
                law.creep_viscosity)
            row[CONSTANT_BOUNDS] = float(not law.is_position_dependent and (
                law.stribeck_shape == 0.0 or (law.coulomb_pos == law.static_pos
                                              and law.coulomb_neg == law.static_neg)))
        return cls(
            step=float(h),
            free_from_velocity=s_inv @ r_matrix,
            free_from_position=-h * s_inv @ stiff,
            free_from_force=h * s_inv[:, 0],
            impulse_columns=np.array([h * s_inv[:, j] for j in indices]).reshape(len(indices), plant.dof),
            delassus=np.array([[h * s_inv[a, b] for b in indices] for a in indices]).reshape(
                len(indices), len(indices)),
            slopes=np.array([RIGID if law.is_rigid else law.asperity_stiffness * h + law.asperity_damping
                             for _, law in contacts], dtype=float),
            contact_mass=np.array(indices, dtype=np.int64),
            laws=laws)

    def vector(self) -> tuple:
        """The plant as one tuple of floats in the layout :data:`DOF` ... :data:`CONTACT_BLOCKS`."""
        dof, contacts = self.free_from_force.shape[0], self.slopes.shape[0]
        out = np.zeros(PLANT_VECTOR_SIZE)
        out[DOF], out[CONTACTS], out[STEP] = dof, contacts, self.step
        for row in range(dof):
            for column in range(dof):
                out[FREE_FROM_VELOCITY + 2 * row + column] = self.free_from_velocity[row, column]
                out[FREE_FROM_POSITION + 2 * row + column] = self.free_from_position[row, column]
            out[FREE_FROM_FORCE + row] = self.free_from_force[row]
        for c in range(contacts):
            for d in range(contacts):
                out[DELASSUS + 2 * c + d] = self.delassus[c, d]
            base = CONTACT_BLOCKS + c * CONTACT_STRIDE
            out[base + CONTACT_MASS] = self.contact_mass[c]
            out[base + CONTACT_SLOPE] = self.slopes[c]
            out[base + CONTACT_IMPULSE:base + CONTACT_IMPULSE + dof] = self.impulse_columns[c]
            out[base + CONTACT_LAW:base + CONTACT_STRIDE] = self.laws[c]
        return tuple(float(v) for v in out)


@kernel_piece
def contact_scale(plant, contact, position, cached_scale, cached_at):
    """The position-dependent scale of contact ``contact``'s levels at ``position`` (m) (App. D).

    ``cached_scale`` is the scale at ``cached_at`` (m); it is returned as it is when the
    contact has not moved since (a stuck contact keeps its position exactly), so the
    ripple and the roughness profile are evaluated only while it slides.
    """
    law = CONTACT_BLOCKS + contact * CONTACT_STRIDE + CONTACT_LAW
    if position == cached_at:
        return cached_scale
    return level_scale(plant[law + RIPPLE_AMPLITUDE], plant[law + RIPPLE_PERIOD],
                       plant[law + RIPPLE_PHASE], plant[law + ROUGHNESS_AMPLITUDE],
                       plant[law + ROUGHNESS_WAVELENGTH_MIN], plant[law + ROUGHNESS_WAVELENGTH_MAX],
                       plant[law + ROUGHNESS_HARMONICS], plant[law + ROUGHNESS_SEED], position)


@kernel_piece
def contact_bounds(plant, contact, scale, velocity):
    """``(lower, upper)`` of the friction force of contact ``contact`` over a step, N (3.2-3.3, App. D).

    ``scale`` is :func:`contact_scale` at the start of the step; the levels are
    taken at the state at the start of the step; in stick the interval is the
    full static band.
    """
    law = CONTACT_BLOCKS + contact * CONTACT_STRIDE + CONTACT_LAW
    if plant[law + CONSTANT_BOUNDS] != 0.0:
        return plant[law + STATIC_NEG], plant[law + STATIC_POS]
    speed = abs(velocity)
    shape = plant[law + STRIBECK_SHAPE]
    upper = sliding_level(plant[law + STATIC_POS], plant[law + COULOMB_POS], shape, speed)
    lower = sliding_level(plant[law + STATIC_NEG], plant[law + COULOMB_NEG], shape, speed)
    return scale * lower, scale * upper


@kernel_piece
def free_velocity(plant, positions, velocities, force, mass):
    """Velocity of mass ``mass`` (m/s) after the step without friction (trapezoidal rule).

    ``positions``/``velocities`` are pairs (the second unused with one mass).
    """
    row = 2 * mass
    if plant[DOF] == 1.0:
        return (plant[FREE_FROM_VELOCITY] * velocities[0] + plant[FREE_FROM_POSITION] * positions[0]
                + plant[FREE_FROM_FORCE] * force)
    return (plant[FREE_FROM_VELOCITY + row] * velocities[0] + plant[FREE_FROM_VELOCITY + row + 1] * velocities[1]
            + plant[FREE_FROM_POSITION + row] * positions[0] + plant[FREE_FROM_POSITION + row + 1] * positions[1]
            + plant[FREE_FROM_FORCE + mass] * force)


@kernel_piece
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


@kernel_piece
def _element_range(share, lower, upper, stiffness, damping, step, deflection):
    """Contact velocities (m/s) between which a Maxwell-slip element is elastic over the step."""
    slope = stiffness * step + damping
    return (-share * lower - stiffness * deflection) / slope, (share * upper - stiffness * deflection) / slope


@kernel_piece
def _elements_force(w, elements, shares, deflections, lower, upper, stiffness, damping, step):
    """The sum (N) of the Maxwell-slip elements' clipped forces at contact velocity ``w`` (m/s)."""
    force = 0.0
    for i in range(elements):
        demand = stiffness * (deflections[i] + step * w) + damping * w
        force += min(max(demand, -shares[i] * lower), shares[i] * upper)
    return force


@inlined_piece
def _piece_root(w, w0, delassus, elements, shares, deflections, lower, upper, stiffness, damping, step):
    """Root (m/s) of ``w' - w0 + G F(w')`` on the linear piece of ``F`` that holds at ``w``.

    On that piece every element keeps its regime at ``w``: sliding ones give
    their bound, elastic ones ``k delta_i + (k h + c) w'``.
    """
    fixed = 0.0
    elastic = 0
    for i in range(elements):
        demand = stiffness * (deflections[i] + step * w) + damping * w
        if demand >= shares[i] * upper:
            fixed += shares[i] * upper
        elif demand <= -shares[i] * lower:
            fixed -= shares[i] * lower
        else:
            fixed += stiffness * deflections[i]
            elastic += 1
    return (w0 - delassus * fixed) / (1.0 + delassus * elastic * (stiffness * step + damping))


@inlined_piece
def solve_maxwell_slip(w0, delassus, elements, shares, deflections, lower, upper, stiffness, damping, step,
                       guess):
    """Contact velocity (m/s) and friction force (N) of a Maxwell-slip contact over one step.

    Each of the ``elements`` elements (stiffness and damping per element) gives
    ``clip(k (delta_i + h w) + c w, -share_i lower, share_i upper)``; their sum
    ``F(w)`` is monotone and piecewise linear, so ``w = w0 - G F(w)`` has one
    root.  From ``guess`` (the contact's last velocity) the root of the linear
    piece at the current point is taken until the piece no longer changes,
    which is exact and, with the elements' regimes mostly those of the last
    step, takes one or two rounds.  Should that cycle on a piece boundary, the
    root is bracketed instead: it lies between the largest element breakpoint
    with a negative residual and the smallest with a non-negative one, on the
    piece between them.
    """
    w = guess
    for _ in range(2 * elements + 2):
        new = _piece_root(w, w0, delassus, elements, shares, deflections, lower, upper, stiffness, damping, step)
        if new == w:
            return w, _elements_force(w, elements, shares, deflections, lower, upper, stiffness, damping, step)
        w = new
    below, above = -math.inf, math.inf
    for i in range(2 * elements):
        low, high = _element_range(shares[i // 2], lower, upper, stiffness, damping, step, deflections[i // 2])
        point = low if i % 2 == 0 else high
        value = point - w0 + delassus * _elements_force(point, elements, shares, deflections, lower, upper,
                                                        stiffness, damping, step)
        if value < 0.0 and point > below:
            below = point
        elif value >= 0.0 and point < above:
            above = point
    if below == -math.inf:
        inside = above - 1.0
    elif above == math.inf:
        inside = below + 1.0
    else:
        inside = 0.5 * (below + above)
    w = _piece_root(inside, w0, delassus, elements, shares, deflections, lower, upper, stiffness, damping, step)
    return w, _elements_force(w, elements, shares, deflections, lower, upper, stiffness, damping, step)


@kernel_piece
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


@kernel_piece
def _law_violation(regime, force, w, anchor, lower, upper, g_own, slope):
    """How far ``force`` (N) at contact velocity ``w`` is from the contact's law in ``regime``."""
    if regime == INTERIOR:
        return max(force - upper, -lower - force)
    # the demand of the unsaturated law must lie beyond the bound
    if slope == RIGID:
        excess = -w if regime == UPPER else w
        return excess * (1.0 / g_own)
    demand = anchor + slope * w
    return (upper - demand) if regime == UPPER else (demand + lower)


@inlined_piece
def solve_two_contacts(w0_first, w0_second, anchors, lowers, uppers, delassus, slopes, regimes):
    """Forces (N) of two coupled contacts: the unique consistent stick/slip combination.

    ``delassus`` is ``(G00, G01, G10, G11)``; tries the combination of the
    previous step (``regimes``) first, then the other eight, and stops at the
    first that satisfies both laws.  Returns the forces and the regimes found.
    """
    g00, g01, g10, g11 = delassus
    best_violation, best_first, best_second = math.inf, 0.0, 0.0
    best_regimes = regimes
    for attempt in range(10):
        if attempt == 0:
            first_regime, second_regime = regimes
        else:
            first_regime, second_regime = _REGIMES[attempt - 1, 0], _REGIMES[attempt - 1, 1]
            if first_regime == regimes[0] and second_regime == regimes[1]:
                continue
        a00, a01, b0 = _constraint_row(0, first_regime, w0_first, anchors[0], lowers[0], uppers[0],
                                       g00, g01, slopes[0])
        a10, a11, b1 = _constraint_row(1, second_regime, w0_second, anchors[1], lowers[1], uppers[1],
                                       g10, g11, slopes[1])
        det = a00 * a11 - a01 * a10
        if det == 0.0:
            continue
        first = (b0 * a11 - a01 * b1) / det
        second = (a00 * b1 - b0 * a10) / det
        violation = max(0.0, _law_violation(first_regime, first, w0_first - g00 * first - g01 * second,
                                            anchors[0], lowers[0], uppers[0], g00, slopes[0]))
        violation = max(violation, _law_violation(second_regime, second,
                                                  w0_second - g10 * first - g11 * second,
                                                  anchors[1], lowers[1], uppers[1], g11, slopes[1]))
        if violation < best_violation:
            best_violation, best_first, best_second = violation, first, second
            best_regimes = (first_regime, second_regime)
        if violation <= 1e-12 * (1.0 + max(abs(first), abs(second))):
            break
    return best_first, best_second, best_regimes


@kernel_piece
def _raw_share(plant, law, elements, junction, element):
    """:func:`~stage_sim.friction.element_share` of element ``element`` of the law at ``law``, 0 past the last."""
    if element >= elements:
        return 0.0
    return element_share(float(elements), plant[law + PRESLIDING_SCATTER], plant[law + ROUGHNESS_WAVELENGTH_MIN],
                         plant[law + ROUGHNESS_WAVELENGTH_MAX], plant[law + ROUGHNESS_HARMONICS],
                         plant[law + ROUGHNESS_SEED], plant[law + RIPPLE_PERIOD], plant[law + RIPPLE_PHASE],
                         junction, element)


@kernel_piece
def _element_deflection(deflections, shares, element, elements, w, step, lower, upper, stiffness):
    """Deflection (m) of a Maxwell-slip element after a step at contact velocity ``w``, within its elastic range."""
    if element >= elements:
        return 0.0
    return min(max(deflections[element] + step * w, -shares[element] * lower / stiffness),
               shares[element] * upper / stiffness)


@inlined_piece
def presliding_step(state, force, plant):
    """One Moreau step of a plant whose one contact is Maxwell-slip (Fig. 2.11): the next plant state.

    The elements' shares of the level and the level's position-dependent scale
    (App. D) are taken at the junction, the slider position of the strongest
    element, which moves only in gross slip; in presliding they are not
    recomputed.  The contact never sticks rigidly: its velocity is that of the
    elements' springs and dampers until each slides.

    With a creep junction (``creep_viscosity`` eta > 0) the elements sit behind a
    visco-plastic junction that carries the same force: it holds while the
    force stays within ``creep_onset`` times the levels and flows at
    ``d' = (F - F_y) / eta`` beyond (Bingham: ``F in F_y Sign(d') + eta d'``),
    so the contact velocity ``w`` is the elements' velocity ``u`` plus ``d'``.
    Where the junction flows, ``w = w0 - G F`` becomes
    ``u = w0 + F_y / eta - (G + 1 / eta) F(u)``: the elements' solve with a
    larger Delassus number, taken when the solve without flow gives a force
    beyond the onset (the law is monotone, so one of the two holds).
    """
    dof = int(plant[DOF])
    step = plant[STEP]
    positions = (state[POSITION], state[POSITION + 1])
    velocities = (state[VELOCITY], state[VELOCITY + 1])
    first = CONTACT_BLOCKS
    law = first + CONTACT_LAW
    j0 = int(plant[first + CONTACT_MASS])
    elements = int(plant[law + PRESLIDING_ELEMENTS])
    stiffness = plant[law + ASPERITY_STIFFNESS] / elements
    damping = plant[law + ASPERITY_DAMPING] / elements
    deflections = (state[ELEMENT_DEFLECTION + 0], state[ELEMENT_DEFLECTION + 1], state[ELEMENT_DEFLECTION + 2], state[ELEMENT_DEFLECTION + 3], state[ELEMENT_DEFLECTION + 4], state[ELEMENT_DEFLECTION + 5], state[ELEMENT_DEFLECTION + 6], state[ELEMENT_DEFLECTION + 7])
    shares = (state[ELEMENT_SHARE + 0], state[ELEMENT_SHARE + 1], state[ELEMENT_SHARE + 2], state[ELEMENT_SHARE + 3], state[ELEMENT_SHARE + 4], state[ELEMENT_SHARE + 5], state[ELEMENT_SHARE + 6], state[ELEMENT_SHARE + 7])
    junction = state[JUNCTION]
    if junction != junction:           # NaN: the elements are relaxed where the contact starts
        junction = positions[j0]
    shares_at = state[SHARES_AT]
    if junction != shares_at:
        raw = (_raw_share(plant, law, elements, junction, 0),
            _raw_share(plant, law, elements, junction, 1),
            _raw_share(plant, law, elements, junction, 2),
            _raw_share(plant, law, elements, junction, 3),
            _raw_share(plant, law, elements, junction, 4),
            _raw_share(plant, law, elements, junction, 5),
            _raw_share(plant, law, elements, junction, 6),
            _raw_share(plant, law, elements, junction, 7))
        total = 0.0
        for value in raw:
            total += value
        shares = (raw[0] / total, raw[1] / total, raw[2] / total, raw[3] / total, raw[4] / total, raw[5] / total, raw[6] / total, raw[7] / total)
        shares_at = junction
    scale = contact_scale(plant, 0, junction, state[LEVEL_SCALE], state[LEVEL_SCALE_AT])
    lower, upper = contact_bounds(plant, 0, scale, velocities[j0])
    new_0 = free_velocity(plant, positions, velocities, force, 0)
    new_1 = free_velocity(plant, positions, velocities, force, 1) if dof == 2 else 0.0
    viscosity = plant[law + CREEP_VISCOSITY]
    w0 = new_1 if j0 == 1 else new_0
    u, friction = solve_maxwell_slip(w0, plant[DELASSUS], elements, shares, deflections, lower, upper,
                                     stiffness, damping, step, velocities[j0])
    onset = plant[law + CREEP_ONSET]
    flowing = viscosity > 0.0 and (friction > onset * upper or friction < -onset * lower)
    if flowing:                                                        # the junction creeps over the step
        threshold = onset * upper if friction > 0.0 else -onset * lower
        u, friction = solve_maxwell_slip(w0 + threshold / viscosity, plant[DELASSUS] + 1.0 / viscosity,
                                         elements, shares, deflections, lower, upper, stiffness, damping, step, u)
    new_0 -= plant[first + CONTACT_IMPULSE] * friction
    if dof == 2:
        new_1 -= plant[first + CONTACT_IMPULSE + 1] * friction
    w = new_1 if j0 == 1 else new_0
    creep = state[CREEP_TRAVEL]
    if flowing:
        creep += step * (w - u)
    else:
        u = w
    updated = (_element_deflection(deflections, shares, 0, elements, u, step, lower, upper, stiffness),
                   _element_deflection(deflections, shares, 1, elements, u, step, lower, upper, stiffness),
                   _element_deflection(deflections, shares, 2, elements, u, step, lower, upper, stiffness),
                   _element_deflection(deflections, shares, 3, elements, u, step, lower, upper, stiffness),
                   _element_deflection(deflections, shares, 4, elements, u, step, lower, upper, stiffness),
                   _element_deflection(deflections, shares, 5, elements, u, step, lower, upper, stiffness),
                   _element_deflection(deflections, shares, 6, elements, u, step, lower, upper, stiffness),
                   _element_deflection(deflections, shares, 7, elements, u, step, lower, upper, stiffness))
    x0 = positions[0] + 0.5 * step * (velocities[0] + new_0)
    x1 = positions[1] + 0.5 * step * (velocities[1] + new_1) if dof == 2 else 0.0
    scale_at = junction
    strongest = elements - 1
    if updated[strongest] != deflections[strongest] + step * u:      # the strongest element slid
        junction = (x1 if j0 == 1 else x0) - creep - updated[strongest]
    return ((x0, x1, new_0, new_1, 0.0, 0.0, friction, 0.0, 0.0, 0.0, float(INTERIOR), float(INTERIOR),
             scale, 1.0, scale_at, math.nan) + updated + shares + (junction, shares_at, creep))


@inlined_piece
def moreau_step(state, force, plant):
    """One Moreau step with actuator force ``force`` (N): the next plant state (layout :data:`POSITION` ...)."""
    dof = int(plant[DOF])
    contacts = int(plant[CONTACTS])
    if contacts == 1 and plant[CONTACT_BLOCKS + CONTACT_LAW + PRESLIDING_ELEMENTS] > 0.0:
        return presliding_step(state, force, plant)
    step = plant[STEP]
    positions = (state[POSITION], state[POSITION + 1])
    velocities = (state[VELOCITY], state[VELOCITY + 1])
    deflection_0, deflection_1 = state[DEFLECTION], state[DEFLECTION + 1]
    friction_0, friction_1 = state[FRICTION], state[FRICTION + 1]
    stuck_0, stuck_1 = state[STUCK] != 0.0, state[STUCK + 1] != 0.0
    regime_0, regime_1 = int(state[REGIME]), int(state[REGIME + 1])
    scale_0, scale_1 = state[LEVEL_SCALE], state[LEVEL_SCALE + 1]
    scale_at_0, scale_at_1 = state[LEVEL_SCALE_AT], state[LEVEL_SCALE_AT + 1]
    new_0 = free_velocity(plant, positions, velocities, force, 0)
    new_1 = free_velocity(plant, positions, velocities, force, 1) if dof == 2 else 0.0
    first, second = CONTACT_BLOCKS, CONTACT_BLOCKS + CONTACT_STRIDE
    j0, j1 = int(plant[first + CONTACT_MASS]), int(plant[second + CONTACT_MASS])
    k_a0, k_a1 = plant[first + CONTACT_LAW + ASPERITY_STIFFNESS], plant[second + CONTACT_LAW + ASPERITY_STIFFNESS]
    lower_0 = upper_0 = lower_1 = upper_1 = 0.0
    if contacts >= 1:
        scale_0 = contact_scale(plant, 0, positions[j0], scale_0, scale_at_0)
        scale_at_0 = positions[j0]
        lower_0, upper_0 = contact_bounds(plant, 0, scale_0, velocities[j0])
    if contacts == 2:
        scale_1 = contact_scale(plant, 1, positions[j1], scale_1, scale_at_1)
        scale_at_1 = positions[j1]
        lower_1, upper_1 = contact_bounds(plant, 1, scale_1, velocities[j1])
    if contacts == 1:
        friction_0, stuck_0 = solve_one_contact(new_1 if j0 == 1 else new_0, k_a0 * deflection_0,
                                                plant[DELASSUS], plant[first + CONTACT_SLOPE], lower_0, upper_0)
        new_0 -= plant[first + CONTACT_IMPULSE] * friction_0
        if dof == 2:
            new_1 -= plant[first + CONTACT_IMPULSE + 1] * friction_0
    elif contacts == 2:
        slopes = (plant[first + CONTACT_SLOPE], plant[second + CONTACT_SLOPE])
        friction_0, friction_1, (regime_0, regime_1) = solve_two_contacts(
            new_1 if j0 == 1 else new_0, new_1 if j1 == 1 else new_0,
            (k_a0 * deflection_0, k_a1 * deflection_1), (lower_0, lower_1), (upper_0, upper_1),
            (plant[DELASSUS], plant[DELASSUS + 1], plant[DELASSUS + 2], plant[DELASSUS + 3]),
            slopes, (regime_0, regime_1))
        if friction_0 != 0.0:
            new_0 -= plant[first + CONTACT_IMPULSE] * friction_0
            if dof == 2:
                new_1 -= plant[first + CONTACT_IMPULSE + 1] * friction_0
        if friction_1 != 0.0:
            new_0 -= plant[second + CONTACT_IMPULSE] * friction_1
            if dof == 2:
                new_1 -= plant[second + CONTACT_IMPULSE + 1] * friction_1
        stuck_0 = regime_0 == INTERIOR and slopes[0] == RIGID
        stuck_1 = regime_1 == INTERIOR and slopes[1] == RIGID
    # stick is exact zero velocity of the contact's mass
    if contacts >= 1 and stuck_0:
        if j0 == 1:
            new_1 = 0.0
        else:
            new_0 = 0.0
    if contacts == 2 and stuck_1:
        if j1 == 1:
            new_1 = 0.0
        else:
            new_0 = 0.0
    # asperity deflections of micro-slip contacts, within the band's elastic range
    if contacts >= 1 and k_a0 != 0.0:
        deflection_0 = min(max(deflection_0 + step * (new_1 if j0 == 1 else new_0), -lower_0 / k_a0),
                           upper_0 / k_a0)
    if contacts == 2 and k_a1 != 0.0:
        deflection_1 = min(max(deflection_1 + step * (new_1 if j1 == 1 else new_0), -lower_1 / k_a1),
                           upper_1 / k_a1)
    x0 = positions[0] + 0.5 * step * (velocities[0] + new_0)
    x1 = positions[1] + 0.5 * step * (velocities[1] + new_1) if dof == 2 else 0.0
    return (x0, x1, new_0, new_1, deflection_0, deflection_1, friction_0, friction_1,
            1.0 if stuck_0 else 0.0, 1.0 if stuck_1 else 0.0, float(regime_0), float(regime_1),
            scale_0, scale_1, scale_at_0, scale_at_1) + state[ELEMENT_DEFLECTION:STATE_SIZE]


@kernel_piece
def initial_plant_state(motor_position, load_position, motor_velocity, load_velocity):
    """A plant state (layout :data:`POSITION` ...) at the given positions (m) and velocities (m/s):
    asperities relaxed, no friction force, regimes interior, no level scale computed yet."""
    return ((motor_position, load_position, motor_velocity, load_velocity, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
             float(INTERIOR), float(INTERIOR), 1.0, 1.0, math.nan, math.nan)
            + (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) + (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            + (math.nan, math.nan, 0.0))


@kernel_piece
def advance_plant(state, force, steps, plant):
    """The plant state after ``steps`` Moreau steps with ``force`` (N) held (zero-order hold)."""
    for _ in range(steps):
        state = moreau_step(state, force, plant)
    return state


@kernel_piece
def encoder_count(position, offset, noise, resolution):
    """Encoder count (an integer, as float) of a true position: ``round((x + offset + n) / res)``.

    Rounds half to even, as Python's ``round``.
    """
    return np.rint((position + offset + noise) / resolution)


# the cached twins below are built from the friction levels of stage_sim.friction too
drop_stale_caches(__file__, [__file__, friction.__file__])

#: the plant step and the quantiser as cached entry points for the per-sample classes
advance_plant_from_python = python_twin(advance_plant)
initial_plant_state_from_python = python_twin(initial_plant_state)
encoder_count_from_python = python_twin(encoder_count)
