"""Set-valued friction laws of one contact (thesis eqs. 2.2-2.3, 3.2-3.3, 4.2).

A contact between a mass and the world transmits a friction force ``F`` that
resists motion in the positive direction (the force on the mass is ``-F``):

    F in  F_s+ . Sign(v)  + gamma . v  - f(v)          (3.2)
    f(v) = (F_s - F_c) . delta . v / (1 + delta |v|)    (3.3, Stribeck)

``Sign`` is the set-valued sign (2.3): at ``v = 0`` the force may take any value
between ``-F_s-`` and ``+F_s+``, which is what holds a stage in stick.  The law
here extends the thesis form in three ways that the experiments of Ch. 2-3 ask
for, each off by default:

* asymmetry: separate static and Coulomb levels for the two sliding directions;
* position dependence (App. D): the levels ripple with the spindle turn,
  ``level(x) = level . (1 + a sin(2 pi x / p + phase) + r(x))``, where ``r`` is an
  optional seeded roughness profile with nm-to-um structure (:func:`roughness`:
  the spindle's machining marks and dirt particles of App. D / Sec. 2.5.1), which
  the spindle orientation shifts together with the ripple;
* micro-slip (presliding, Fig. 2.11, Sec. 3.5.3): the contact is elastic with
  asperity stiffness ``k_a`` (and damping ``c_a``) until the spring force
  reaches the static level, then it slides.  A controller reset then moves the
  stuck mass by about ``delta_u / k_a``: the elastic jump of Fig. 3.10.
* Maxwell-slip presliding (``presliding_elements = N >= 1``, Fig. 2.11 with
  many asperities): ``N`` elasto-plastic elements in parallel, each a spring
  ``k_a / N`` (damper ``c_a / N``) in series with a Coulomb slider.  Element
  ``i = 1..N`` breaks at ``i`` times the deflection of the first, so its share
  of the level is ``f_i = 2 i / (N (N + 1))`` (a uniform distribution of break
  displacements, whose virgin curve is the parabola of an Iwan model; the
  sum of the shares is the level).  The stiffness falls as elements break, so a
  reversal of the force by ``delta_u`` moves the contact by ``2 x(delta_u / 2)``
  (Masing's rule): more than in proportion to the reset.  ``presliding_scatter``
  lets the shares vary with the position of the junction (:func:`element_shares`),
  while their sum, the macroscopic level, does not.
* creep (``creep_viscosity = eta > 0``, with Maxwell-slip elements): the
  elements sit behind a visco-plastic junction (a Bingham element, the
  lubricated junction that yields before the asperities let go) that carries
  the same force.  Within ``creep_onset`` times the levels it holds; beyond,
  it flows at ``(|F| - onset . level) / eta``, a creep that stops only when
  the force has fallen back below the onset.  So a stage that sticks after a
  slip, pushed at nearly the level, keeps creeping forward while the force
  falls, and the stick test waits (Sec. 3.6); under a slow breakaway ramp it
  creeps before it slides (Fig. 2.9).  The law stays set-valued: no smoothing
  of Sign, at the onset or at the level.  While the junction flows the
  elements hold, so the shares and the level stay those of the place where
  they last slid, however far the creep carries the contact.

The viscous term ``gamma . v`` is linear; the integrator folds it into the
plant's damping matrix.  The set-valued part and the Stribeck drop are handled
by :func:`friction_bounds`, which gives the force interval the contact can
supply during one time step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stage_sim.compiled import inlined_piece, kernel_piece, python_twin


@dataclass(frozen=True)
class FrictionLaw:
    """Friction of one contact; forces in N, velocities in m/s, lengths in m.

    ``coulomb_pos`` defaults to ``static_pos`` (no Stribeck effect, ``F_c = F_s``);
    ``coulomb_neg`` defaults to ``static_neg`` times the ratio ``coulomb_pos /
    static_pos`` (the same relative Stribeck drop in both directions, so a law
    given by ``static_pos`` and ``coulomb_pos`` alone is symmetric);
    ``stribeck_shape`` is ``delta`` of (3.3) in s/m.
    ``static_neg`` defaults to ``static_pos`` (symmetric friction).
    ``asperity_stiffness`` of ``None`` means a rigid Coulomb contact; a value
    in N/m switches on the micro-slip law with damping ``asperity_damping``
    (N s/m).

    ``presliding_elements`` of ``N >= 1`` (with ``asperity_stiffness`` set)
    splits the contact into ``N`` Maxwell-slip elements of total stiffness
    ``asperity_stiffness`` and total damping ``asperity_damping``;
    ``presliding_scatter`` (relative, in [0, 1)) is how much each element's
    share of the level varies with the junction's position (0: fixed shares).
    ``creep_viscosity`` (N s/m, 0: none) and ``creep_onset`` (fraction of the
    levels, in (0, 1], below 1 with a viscosity) put a visco-plastic creep
    junction in series with them.

    Position dependence (App. D): ``ripple_amplitude`` (relative) with period
    ``ripple_period`` (m; the default 0.5 mm is one spindle turn, App. D.1) and
    ``ripple_phase`` (rad, the spindle orientation); ``roughness_amplitude``
    (relative peak) of a profile of ``roughness_harmonics`` sines with
    wavelengths in ``[roughness_wavelength_min, roughness_wavelength_max]`` (m),
    drawn from ``roughness_seed`` (see :func:`roughness`).  The two amplitudes
    together stay below 1, so the levels stay positive.
    """

    static_pos: float
    static_neg: float | None = None
    coulomb_pos: float | None = None
    coulomb_neg: float | None = None
    viscous: float = 0.0
    stribeck_shape: float = 0.0
    ripple_amplitude: float = 0.0
    ripple_period: float = 5.0e-4
    ripple_phase: float = 0.0
    asperity_stiffness: float | None = None
    asperity_damping: float = 0.0
    roughness_amplitude: float = 0.0
    roughness_wavelength_min: float = 2.0e-8
    roughness_wavelength_max: float = 2.0e-7
    roughness_harmonics: int = 8
    roughness_seed: int = 0
    presliding_elements: int = 0
    presliding_scatter: float = 0.0
    creep_onset: float = 1.0
    creep_viscosity: float = 0.0

    def __post_init__(self) -> None:
        for name in ("roughness_harmonics", "roughness_seed", "presliding_elements"):
            value = getattr(self, name)
            if isinstance(value, float) and value.is_integer():
                object.__setattr__(self, name, int(value))   # as given by a (double) ROS parameter
        if self.static_neg is None:
            object.__setattr__(self, "static_neg", self.static_pos)
        if self.coulomb_pos is None:
            object.__setattr__(self, "coulomb_pos", self.static_pos)
        if self.coulomb_neg is None:
            ratio = self.coulomb_pos / self.static_pos if self.static_pos > 0.0 else 1.0
            object.__setattr__(self, "coulomb_neg", self.static_neg * ratio)
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

    def problems(self) -> list[str]:
        """Every field outside its allowed range, as readable sentences."""
        out = []
        for name in ("static_pos", "static_neg", "coulomb_pos", "coulomb_neg",
                     "viscous", "stribeck_shape", "asperity_damping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                out.append(f"{name}={value!r}: must be finite and >= 0")
        if self.coulomb_pos > self.static_pos or self.coulomb_neg > self.static_neg:
            out.append("coulomb_pos/coulomb_neg must not exceed static_pos/static_neg "
                       "(the Stribeck drop F_s - F_c is >= 0)")
        if not (0.0 <= self.ripple_amplitude < 1.0):
            out.append(f"ripple_amplitude={self.ripple_amplitude!r}: must be in [0, 1)")
        if not (math.isfinite(self.ripple_period) and self.ripple_period > 0.0):
            out.append(f"ripple_period={self.ripple_period!r}: must be > 0 m")
        if not (0.0 <= self.roughness_amplitude < 1.0 - self.ripple_amplitude):
            out.append(f"roughness_amplitude={self.roughness_amplitude!r}: must be in [0, 1 - "
                       f"ripple_amplitude) = [0, {1.0 - self.ripple_amplitude!r}) so the levels stay > 0")
        low, high = self.roughness_wavelength_min, self.roughness_wavelength_max
        if not (math.isfinite(low) and math.isfinite(high) and 0.0 < low <= high <= self.ripple_period):
            out.append(f"roughness_wavelength_min={low!r}, roughness_wavelength_max={high!r}: need "
                       f"0 < min <= max <= ripple_period ({self.ripple_period!r} m)")
        if not (isinstance(self.roughness_harmonics, int) and 1 <= self.roughness_harmonics
                <= ROUGHNESS_MAX_HARMONICS):
            out.append(f"roughness_harmonics={self.roughness_harmonics!r}: must be an integer in "
                       f"[1, {ROUGHNESS_MAX_HARMONICS}]")
        if not (isinstance(self.roughness_seed, int) and 0 <= self.roughness_seed < 2 ** 53):
            out.append(f"roughness_seed={self.roughness_seed!r}: must be an integer in [0, 2**53)")
        if not (isinstance(self.presliding_elements, int) and 0 <= self.presliding_elements
                <= PRESLIDING_MAX_ELEMENTS):
            out.append(f"presliding_elements={self.presliding_elements!r}: must be an integer in "
                       f"[0, {PRESLIDING_MAX_ELEMENTS}] (0: no Maxwell-slip elements)")
        elif self.presliding_elements > 0 and self.asperity_stiffness is None:
            out.append(f"presliding_elements={self.presliding_elements!r}: needs asperity_stiffness "
                       "(the elements' total stiffness, N/m)")
        if not (math.isfinite(self.presliding_scatter) and 0.0 <= self.presliding_scatter < 1.0):
            out.append(f"presliding_scatter={self.presliding_scatter!r}: must be in [0, 1)")
        if not (math.isfinite(self.creep_onset) and 0.0 < self.creep_onset <= 1.0):
            out.append(f"creep_onset={self.creep_onset!r}: must be in (0, 1] (a fraction of the levels)")
        if not (math.isfinite(self.creep_viscosity) and self.creep_viscosity >= 0.0
                and (self.creep_viscosity == 0.0 or math.isfinite(1.0 / self.creep_viscosity))):
            out.append(f"creep_viscosity={self.creep_viscosity!r}: must be finite and >= 0 N s/m (0: no creep)")
        elif self.creep_viscosity > 0.0:
            if self.presliding_elements == 0:
                out.append(f"creep_viscosity={self.creep_viscosity!r}: needs presliding_elements >= 1 (the creep "
                           "junction sits in series with the Maxwell-slip elements; 0 N s/m: no creep)")
            if self.creep_onset >= 1.0:
                out.append(f"creep_onset={self.creep_onset!r}: must be below 1 with creep_viscosity > 0 (at the "
                           "level the elements slide, so a junction with its onset there never flows)")
        if self.asperity_stiffness is not None and not (
                math.isfinite(self.asperity_stiffness) and self.asperity_stiffness > 0.0):
            out.append(f"asperity_stiffness={self.asperity_stiffness!r}: must be > 0 N/m or None")
        return out

    @property
    def is_rigid(self) -> bool:
        """True for a rigid Coulomb contact (no presliding compliance)."""
        return self.asperity_stiffness is None

    def level_scale(self, position: float) -> float:
        """Position-dependent scale of the friction levels (App. D), > 0: ripple and roughness."""
        return _level_scale(self.ripple_amplitude, self.ripple_period, self.ripple_phase,
                            self.roughness_amplitude, self.roughness_wavelength_min,
                            self.roughness_wavelength_max, float(self.roughness_harmonics),
                            float(self.roughness_seed), position)

    @property
    def is_presliding(self) -> bool:
        """True for a Maxwell-slip contact (``presliding_elements >= 1``)."""
        return self.presliding_elements > 0

    @property
    def is_position_dependent(self) -> bool:
        """True if the levels vary with position (a ripple or a roughness profile)."""
        return self.ripple_amplitude != 0.0 or self.roughness_amplitude != 0.0


@kernel_piece
def ripple_scale(amplitude: float, period: float, phase: float, position: float) -> float:
    """``1 + a sin(2 pi x / p + phase)`` (App. D): the scale of the levels at ``position`` (m)."""
    if amplitude == 0.0:
        return 1.0
    angle = 2.0 * math.pi * position / period + phase
    return 1.0 + amplitude * math.sin(angle)


#: most sines in a roughness profile
ROUGHNESS_MAX_HARMONICS = 32
#: most Maxwell-slip elements of one contact
PRESLIDING_MAX_ELEMENTS = 8
_GOLDEN = 0x9E3779B97F4A7C15


@kernel_piece
def unit_random(seed: float, index: int) -> float:
    """A number in [0, 1) that depends only on ``(seed, index)`` (the splitmix64 mixer)."""
    z = np.uint64(seed) * np.uint64(_GOLDEN) + np.uint64(index + 1) * np.uint64(0xD1B54A32D192ED03)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@inlined_piece
def roughness(amplitude: float, wavelength_min: float, wavelength_max: float, harmonics: float,
              seed: float, period: float, phase: float, position: float) -> float:
    """Seeded roughness of the levels at ``position`` (m), relative, within ``+-amplitude`` (App. D).

    ``r(x) = a sum_k w_k sin(n_k theta + psi_k) / sum_k w_k`` over the spindle
    angle ``theta = 2 pi x / period + phase``: harmonic ``k`` of ``harmonics``
    has a wavelength ``period / n_k`` drawn log-uniformly within the ``k``-th of
    equal slices of ``[wavelength_min, wavelength_max]``, a weight ``w_k`` in
    [0.5, 1] and a phase ``psi_k``, all from ``seed``.  Being whole harmonics of
    the turn, the profile repeats every spindle turn and turns with the spindle
    orientation exactly as the ripple does.
    """
    if amplitude == 0.0:
        return 0.0
    angle = 2.0 * math.pi * position / period + phase
    span = math.log(wavelength_max / wavelength_min)
    total = 0.0
    weights = 0.0
    count = int(harmonics)
    for k in range(count):
        wavelength = wavelength_min * math.exp(span * (k + unit_random(seed, 3 * k)) / count)
        turns = max(1.0, float(np.rint(period / wavelength)))
        weight = 0.5 + 0.5 * unit_random(seed, 3 * k + 1)
        total += weight * math.sin(turns * angle + 2.0 * math.pi * unit_random(seed, 3 * k + 2))
        weights += weight
    return amplitude * total / weights


@kernel_piece
def level_scale(ripple_amplitude: float, ripple_period: float, ripple_phase: float,
                roughness_amplitude: float, wavelength_min: float, wavelength_max: float,
                harmonics: float, seed: float, position: float) -> float:
    """The scale of the static and Coulomb levels at ``position`` (m): ripple plus roughness (App. D)."""
    return (ripple_scale(ripple_amplitude, ripple_period, ripple_phase, position)
            + roughness(roughness_amplitude, wavelength_min, wavelength_max, harmonics, seed,
                        ripple_period, ripple_phase, position))


@kernel_piece
def iwan_share(elements: float, element: int) -> float:
    """``f_i = 2 i / (N (N + 1))`` (``i = element + 1``): the share of the level element ``element`` of ``elements`` carries."""
    index = element + 1.0
    return 2.0 * index / (elements * (elements + 1.0))


@kernel_piece
def element_share(elements: float, scatter: float, wavelength_min: float, wavelength_max: float,
                  harmonics: float, seed: float, period: float, phase: float, junction: float,
                  element: int) -> float:
    """Unnormalised share of element ``element`` (0-based) of ``elements`` in the contact's level.

    ``f_i (1 + s r_i(junction))`` with ``f_i = 2 i / (N (N + 1))`` (``i = element + 1``)
    and ``r_i`` the roughness profile of :func:`roughness` at amplitude 1 with
    seed ``seed + 1 + element``: each asperity population has its own profile, so
    how the level divides among the elements depends on where the junction
    ``junction`` (m) sits.  :func:`element_shares` normalises them.
    """
    base = iwan_share(elements, element)
    if scatter == 0.0:
        return base
    return base * (1.0 + scatter * roughness(1.0, wavelength_min, wavelength_max, harmonics,
                                             seed + 1.0 + element, period, phase, junction))


def element_shares(law: FrictionLaw, junction: float) -> np.ndarray:
    """The shares (summing to 1) of the law's level carried by its Maxwell-slip elements at ``junction`` (m)."""
    if not law.is_presliding:
        raise ValueError("element_shares: the law has no Maxwell-slip elements (presliding_elements = 0)")
    raw = np.array([_element_share(float(law.presliding_elements), law.presliding_scatter,
                                   law.roughness_wavelength_min, law.roughness_wavelength_max,
                                   float(law.roughness_harmonics), float(law.roughness_seed),
                                   law.ripple_period, law.ripple_phase, junction, i)
                    for i in range(law.presliding_elements)])
    total = 0.0
    for value in raw:          # in the kernel's order, so that both give the same shares to the last bit
        total += value
    return raw / total


@kernel_piece
def sliding_level(static: float, coulomb: float, shape: float, speed: float) -> float:
    """Friction level at sliding speed ``speed >= 0`` without the viscous part (3.2-3.3).

    Equals ``F_s`` at zero speed and tends to ``F_c`` at high speed.
    """
    return static - (static - coulomb) * shape * speed / (1.0 + shape * speed)


_level_scale = python_twin(level_scale)
_element_share = python_twin(element_share)
_sliding_level = python_twin(sliding_level)


def friction_bounds(law: FrictionLaw, position: float, velocity: float) -> tuple[float, float]:
    """Interval ``[-lower, upper]`` of the friction force during one step, in N.

    The levels are evaluated at the state at the start of the step (position
    for the ripple, sliding speed for the Stribeck drop); the set-valued part
    is then solved implicitly by the integrator.  This keeps stick exact:
    at zero velocity the interval is the full static band ``[-F_s-, F_s+]``.
    """
    scale = law.level_scale(position)
    speed = abs(velocity)
    upper = _sliding_level(law.static_pos, law.coulomb_pos, law.stribeck_shape, speed)
    lower = _sliding_level(law.static_neg, law.coulomb_neg, law.stribeck_shape, speed)
    return scale * lower, scale * upper


def friction_force_set(law: FrictionLaw, position: float, velocity: float) -> tuple[float, float]:
    """The set of (3.2) at a state, as an interval ``(min, max)`` in N (viscous included).

    A single value (``min == max``) while sliding, the static band in stick.
    Useful to check a simulated friction force against the law.
    """
    scale = law.level_scale(position)
    if velocity > 0.0:
        level = scale * _sliding_level(law.static_pos, law.coulomb_pos, law.stribeck_shape, velocity)
        force = level + law.viscous * velocity
        return force, force
    if velocity < 0.0:
        level = scale * _sliding_level(law.static_neg, law.coulomb_neg, law.stribeck_shape, -velocity)
        force = -level + law.viscous * velocity
        return force, force
    return -scale * law.static_neg, scale * law.static_pos
