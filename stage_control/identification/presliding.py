"""The Maxwell-slip presliding contact fitted to breakaway ramps (Figs 2.9, 2.11), pure numerics.

The model is the one of :mod:`stage_sim.friction` (``presliding_elements``):
``N`` elements in parallel, each a spring ``K / N`` in series with a Coulomb
slider that holds up to ``f_i L+`` towards +x and ``f_i L-`` towards -x, with
the Iwan shares ``f_i = 2 i / (N (N + 1))``.  Slow enough, a force ramp is
quasi-static: the contact sits where the elements' forces sum to the applied
force, and for a monotone ramp from a known element state the displacement is
piecewise linear in the force, with a break each time an element reaches its
slider's bound (:func:`ramp_curve`).

What a ramp tells (:func:`fit_presliding`):

* the global-slip force of each direction: the levels ``L+``, ``L-``
  (:func:`stage_control.identification.friction.breakaway`);
* below it, the creep ``x(F)`` (Fig. 2.9's micro-motion): the total initial
  stiffness ``K`` and, from the curvature, the number of elements ``N``.

The element state at the start of a ramp is not measured.  It is taken as the
one of three that fits best: relaxed (a stage that has not slid since it was
assembled, or a fresh simulation), or left by a gross slip in either direction
and a release to the ramp's first force (Masing's rule: the elements that the
release reversed hold part of the force backwards).  A ramp after a slip the
other way sees the full reversal, twice the virgin curve at half the force.
The damping of the elements is not seen by a quasi-static ramp, and neither is
how the shares vary with position (``presliding_scatter``): the fit gives fixed
Iwan shares.

What a reset tells (:func:`fit_damping_ratio`): a force changed in one sample
makes the contact's mass ring on the elements, and the ringing overshoots
the new force by an amount the damping sets, so a large reset breaks more
elements than the same change made slowly and the stuck stage jumps further
(Fig. 3.10).  The jumps of ``force_reset`` experiments are compared with the
jumps the fitted contact makes in a simulation of the same forces (the plant
of the base preset, Moreau steps at its sample time), and the damping ratio
of the contact's mass on the fitted stiffness is the one that matches best.

What a reset repeated at several places tells (:func:`fit_scatter`): with
shares that vary with position, the same reset makes jumps that differ from
one stick to the next (Fig. 3.10).  The profile of a real stage's shares is
not known, only how much the jumps spread; the scatter is the one whose model
spreads the jumps of that reset as much, over as many places.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import optimize, stats

from stage_control.identification.friction import breakaway
from stage_sim.friction import PRESLIDING_MAX_ELEMENTS, iwan_share
from stage_sim.integrator import MoreauStepper
from stage_sim.plant import PlantModel

#: the element states a ramp may start from
START_STATES = ("relaxed", "after_slip_forward", "after_slip_backward")
#: fraction of the global-slip force up to which a ramp's samples enter the fit
FIT_FRACTION = 0.97
#: the fitted total stiffness is searched within these bounds (N/m)
STIFFNESS_BOUNDS = (1.0e5, 1.0e13)


def iwan_shares(elements: int) -> np.ndarray:
    """The shares of the level carried by each element (:func:`stage_sim.friction.iwan_share`; they sum to 1)."""
    return np.array([iwan_share.py_func(float(elements), element) for element in range(elements)])


def ramp_curve(stiffness: float, elements: int, forward: float, backward: float, start: str,
               start_force: float) -> tuple[np.ndarray, np.ndarray]:
    """Breakpoints ``(force, displacement)`` of a quasi-static ramp, in the ramp's direction.

    ``forward``/``backward`` (N) are the levels in the ramp's direction and
    against it, ``start`` one of :data:`START_STATES` and ``start_force`` (N,
    signed in the ramp's direction) the force the ramp starts from.  The
    displacement (m) is counted from the start; the last breakpoint is the
    global slip (every element at its forward bound).
    """
    k = stiffness / elements
    shares = iwan_shares(elements)
    ahead, behind = shares * forward / k, shares * backward / k      # the sliders' bounds (m)
    if start == "relaxed":
        deflection = np.zeros(elements)
    elif start == "after_slip_forward":        # at the forward bounds, then released to start_force
        deflection = _released(ahead, -behind, k, forward - start_force)
    elif start == "after_slip_backward":
        deflection = -_released(behind, -ahead, k, backward + start_force)
    else:
        raise ValueError(f"start={start!r}: allowed values are {', '.join(START_STATES)}")
    reach = np.sort(ahead - deflection)            # travel (m) after which each element slides
    force = start_force + k * np.array([np.sum(np.minimum(x, reach)) for x in reach])
    return np.concatenate(([start_force], force)), np.concatenate(([0.0], reach))


def _released(bound: np.ndarray, other: np.ndarray, k: float, change: float) -> np.ndarray:
    """Deflections (m) of elements at ``bound`` after the force falls by ``change`` (N, >= 0) quasi-statically."""
    room = bound - other                           # how far each can move back before it slides back
    if change <= 0.0:
        return bound.copy()
    if change >= k * np.sum(room):
        return other.copy()
    back = optimize.brentq(lambda x: k * np.sum(np.minimum(x, room)) - change, 0.0, float(np.max(room)))
    return bound - np.minimum(back, room)


def displacement(force, curve: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """The displacement (m) at each ``force`` (N, in the ramp's direction) on a :func:`ramp_curve`."""
    return np.interp(force, curve[0], curve[1])


@dataclass
class Ramp:
    """The part of one ramp that enters the fit: force and displacement in its direction, its levels."""

    direction: int
    force: np.ndarray
    displacement: np.ndarray
    global_slip_n: float


@dataclass
class PreslidingFit:
    """Fitted Maxwell-slip contact (SI units) and how well it explains the ramps."""

    stiffness_n_per_m: float
    elements: int
    static_pos_n: float
    static_neg_n: float
    rms_residual_m: float
    start_states: list
    residual_by_elements: dict
    resolution_m: float

    def jump(self, held: float, change: float) -> float:
        """The displacement (m, >= 0) by which a reset of the force by ``change`` (N, >= 0) moves the contact.

        The contact was loaded towards +x up to ``held`` (N) on the virgin
        curve, then the force falls by ``change``: the elastic jump upon reset
        of Fig. 3.10 as this model predicts it.
        """
        shares = iwan_shares(self.elements)
        k = self.stiffness_n_per_m / self.elements
        curve = ramp_curve(self.stiffness_n_per_m, self.elements, self.static_pos_n, self.static_neg_n,
                           "relaxed", 0.0)
        if not 0.0 <= held < self.static_pos_n:
            raise ValueError(f"held={held!r}: allowed range is [0, {self.static_pos_n:g}) N")
        reached = float(displacement(held, curve))
        deflection = np.minimum(reached, shares * self.static_pos_n / k)
        room = deflection + shares * self.static_neg_n / k
        if change >= k * np.sum(room):
            return math.inf                            # the reset breaks the contact loose
        if change <= 0.0:
            return 0.0
        return float(optimize.brentq(lambda x: k * np.sum(np.minimum(x, room)) - change, 0.0,
                                     float(np.max(room))))

    def as_dict(self) -> dict:
        """JSON-ready fields."""
        return {"asperity_stiffness_n_per_m": self.stiffness_n_per_m, "presliding_elements": self.elements,
                "static_pos_n": self.static_pos_n, "static_neg_n": self.static_neg_n,
                "rms_residual_m": self.rms_residual_m, "start_states": self.start_states,
                "rms_residual_by_elements_m": {str(n): r for n, r in self.residual_by_elements.items()},
                "resolution_m": self.resolution_m}


def ramp_for_fit(force, position, sample_time: float, resolution: float, slip_velocity: float,
                 window: int = 10) -> Ramp | None:
    """The presliding part of one open-loop ramp, or ``None`` if it never broke away (no level).

    The part ends below the global slip (:data:`FIT_FRACTION` of its force) and
    starts once the carriage has stopped moving faster than ``slip_velocity``
    (m/s, over ``window`` samples): a ramp that begins while the stage still
    slides or rings from what went before creeps only from there.
    """
    result = breakaway(force, position, sample_time, resolution, slip_velocity, window)
    if not math.isfinite(result.global_slip_n):
        return None
    direction = result.direction
    magnitude = direction * np.asarray(force, dtype=float)
    position = np.asarray(position, dtype=float)
    last = np.flatnonzero(magnitude >= FIT_FRACTION * result.global_slip_n)
    end = int(last[0]) if len(last) else len(magnitude)
    speed = np.abs(position[window:end] - position[:end - window]) / (window * sample_time)
    moving = np.flatnonzero(speed > slip_velocity)
    start = int(moving[-1]) + 2 * window if len(moving) else 0
    if start >= end:
        return Ramp(direction, magnitude[:0], position[:0], result.global_slip_n)
    return Ramp(direction, magnitude[start:end], direction * (position[start:end] - position[start]),
                result.global_slip_n)


def fit_presliding(ramps: list[Ramp], resolution: float,
                   max_elements: int = PRESLIDING_MAX_ELEMENTS) -> PreslidingFit:
    """Least-squares fit of ``K`` for each ``N`` in ``1..max_elements``; the ``N`` with the smallest residual.

    The levels are the mean global-slip forces per direction (both needed).
    Each ramp takes the start state of :data:`START_STATES` that fits it best
    and a displacement offset within one count (the start's unknown place
    inside the count, ``resolution`` m).
    """
    if not 1 <= max_elements <= PRESLIDING_MAX_ELEMENTS:
        raise ValueError(f"max_elements={max_elements!r}: allowed range is [1, {PRESLIDING_MAX_ELEMENTS}]")
    levels = {}
    for direction, name in ((1, "+x"), (-1, "-x")):
        values = [r.global_slip_n for r in ramps if r.direction == direction]
        if not values:
            raise ValueError(f"presliding fit: no ramp in {name} broke away; both directions are needed "
                             "(the reversal branch depends on both levels)")
        levels[direction] = float(np.mean(values))
    usable = [r for r in ramps if len(r.force) >= 10 and np.ptp(r.displacement) >= 2.0 * resolution]
    if not usable:
        raise ValueError(f"presliding fit: no ramp creeps by 2 counts ({2.0 * resolution:g} m) or more "
                         "before it breaks away; a finer encoder or a stiffer-than-measurable contact")
    samples = sum(len(r.force) for r in usable)

    def ramp_cost(ramp: Ramp, stiffness: float, elements: int) -> tuple[float, str]:
        best = (math.inf, "")
        for start in START_STATES:
            curve = ramp_curve(stiffness, elements, levels[ramp.direction], levels[-ramp.direction], start,
                               float(ramp.force[0]))
            residual = ramp.displacement - displacement(ramp.force, curve)
            offset = float(np.clip(np.mean(residual), -resolution, resolution))
            cost = float(np.sum((residual - offset) ** 2))
            best = min(best, (cost, start))
        return best

    def total(log_stiffness: float, elements: int) -> float:
        return sum(ramp_cost(r, math.exp(log_stiffness), elements)[0] for r in usable)

    by_elements, best = {}, None
    low, high = (math.log(b) for b in STIFFNESS_BOUNDS)
    for elements in range(1, max_elements + 1):
        grid = np.linspace(low, high, 49)
        costs = [total(x, elements) for x in grid]
        at = int(np.argmin(costs))
        bracket = (grid[max(at - 1, 0)], grid[min(at + 1, len(grid) - 1)])
        solution = optimize.minimize_scalar(total, bounds=bracket, args=(elements,), method="bounded",
                                            options={"xatol": 1e-4})
        cost = float(solution.fun)
        by_elements[elements] = math.sqrt(cost / samples)
        if best is None or cost < best[0]:
            best = (cost, elements, math.exp(float(solution.x)))
    cost, elements, stiffness = best
    return PreslidingFit(stiffness_n_per_m=stiffness, elements=elements, static_pos_n=levels[1],
                         static_neg_n=levels[-1], rms_residual_m=math.sqrt(cost / samples),
                         start_states=[ramp_cost(r, stiffness, elements)[1] for r in usable],
                         residual_by_elements=by_elements, resolution_m=resolution)


#: the damping ratio is searched within these bounds (of the contact's mass on the fitted stiffness)
DAMPING_RATIO_BOUNDS = (0.02, 5.0)
#: how far above its level the model's force may ramp before it counts as never sliding
SLIDE_FORCE_FACTOR = 2.0
#: the model's ramp goes in steps of RAMP_CHUNK samples up to this fraction of its level, then sample by sample
RAMP_START_FRACTION = 0.9
RAMP_CHUNK = 20


@dataclass
class ResetJump:
    """One ``force_reset`` experiment: the forces (N) from its first held sample on and the jump (m) seen."""

    label: str
    direction: int
    start_position: float      # carriage (m) at the record's first sample
    slide_distance: float      # how far (m) the carriage slid before the force fell to the held one
    ramp_rate: float           # N/s of the ramp that made it slide
    forces: np.ndarray         # N per sample, the held force and then the reset one
    reset_index: int           # the first sample of ``forces`` with the reset force
    jump_m: float              # measured: how far the carriage moved back upon the reset (m)

    @property
    def held_n(self) -> float:
        return float(self.forces[0])

    @property
    def reset_n(self) -> float:
        return float(self.forces[-1])


def reset_jump(label: str, force, carriage, sample_time: float) -> ResetJump | None:
    """The reset of a ``force_reset`` record, or ``None`` if it has no held and reset phase of 2 samples each.

    The reset is the last change of the force, the held phase the constant run before it; the jump is
    the carriage's move from the last held sample to the record's end, towards the reset.
    """
    force, carriage = np.asarray(force, dtype=float), np.asarray(carriage, dtype=float)
    scale = max(1.0, float(np.max(np.abs(force)))) if len(force) else 1.0
    changes = np.flatnonzero(np.abs(np.diff(force)) > 1e-9 * scale) + 1
    if len(changes) < 2:
        return None
    held_from, reset_at = int(changes[-2]), int(changes[-1])
    if reset_at - held_from < 2 or len(force) - reset_at < 2 or held_from < 2:
        return None
    direction = 1 if force[held_from] > 0.0 else -1
    ramp_rate = float(np.median(np.abs(np.diff(force[:held_from])))) / sample_time
    if not ramp_rate > 0.0:
        return None
    return ResetJump(label, direction, float(carriage[0]), float(direction * (carriage[held_from] - carriage[0])),
                     ramp_rate, force[held_from:].copy(), reset_at - held_from,
                     float(direction * (carriage[reset_at] - carriage[-1])))


#: a reset whose jump reaches this fraction of the slide before it has not held (a jump is tens of nm)
LOOSE_FRACTION = 0.5


def broke_loose(record: ResetJump, dwell: float, sample_time: float) -> bool:
    """True if the reset of ``record`` slid the stage: its reset phase ended before ``dwell`` (s; the
    experiment stops once the carriage has moved the distance again), or it jumped by half the slide."""
    reset_samples = len(record.forces) - record.reset_index
    short = dwell > 0.0 and reset_samples < round(dwell / sample_time) - 1
    return short or abs(record.jump_m) >= LOOSE_FRACTION * record.slide_distance


def simulated_jump(plant: PlantModel, sample_time: float, substeps: int, record: ResetJump,
                   level: float) -> float:
    """The jump (m) ``plant`` makes under ``record``'s forces after a slide like the record's.

    The model ramps at the record's rate (in steps of :data:`RAMP_CHUNK` samples up to
    :data:`RAMP_START_FRACTION` of ``level``, N, its level in the record's direction) until its
    carriage has slid the record's distance: a gross slip leaves every element at its bound, so
    the contact's history before it does not matter.  It then takes the record's forces.  A model
    that has not slid by ``SLIDE_FORCE_FACTOR`` times its level raises ``ValueError``.
    """
    stepper = MoreauStepper(plant, sample_time / substeps)
    stepper.reset([record.start_position] * plant.dof)
    increment = record.direction * record.ramp_rate * sample_time
    # far below the level the ramp goes in steps of RAMP_CHUNK samples: each small enough to stay quasi-static
    chunks = int(RAMP_START_FRACTION * level / (record.ramp_rate * sample_time) // RAMP_CHUNK)
    for chunk in range(chunks):
        stepper.advance((chunk + 0.5) * RAMP_CHUNK * increment, substeps * RAMP_CHUNK)
    force = chunks * RAMP_CHUNK * increment
    while record.direction * (stepper.state.positions[-1] - record.start_position) < record.slide_distance:
        force += increment
        if abs(force) > SLIDE_FORCE_FACTOR * level:
            raise ValueError(f"{record.label}: the model did not slide by {abs(force):.4g} N "
                             f"({SLIDE_FORCE_FACTOR:g} times its level)")
        stepper.advance(force, substeps)
    _advance_through(stepper, record.forces[:record.reset_index], substeps)
    before = stepper.state.positions[-1]
    _advance_through(stepper, record.forces[record.reset_index:], substeps)
    return float(record.direction * (before - stepper.state.positions[-1]))


def _advance_through(stepper: MoreauStepper, forces, substeps: int) -> None:
    """``substeps`` steps per sample of ``forces`` (N), each run of one force in one call (the held
    and the reset force are constant)."""
    starts = np.flatnonzero(np.concatenate(([True], forces[1:] != forces[:-1])))
    for start, end in zip(starts, np.append(starts[1:], len(forces))):
        stepper.advance(float(forces[start]), substeps * int(end - start))


@dataclass
class DampingFit:
    """The contact's damping ratio fitted to reset jumps, and how well it explains them (SI units)."""

    damping_ratio: float
    ratio_range: tuple[float, float]
    rms_residual_m: float
    measured_m: list
    fitted_m: list

    def as_dict(self) -> dict:
        return {"damping_ratio": self.damping_ratio, "damping_ratio_range": list(self.ratio_range),
                "jump_rms_residual_m": self.rms_residual_m,
                "reset_jumps": [{"measured_m": m, "fitted_m": f} for m, f in zip(self.measured_m, self.fitted_m)]}


def fit_damping_ratio(records: list[ResetJump], plant_for: Callable[[float], PlantModel], sample_time: float,
                      substeps: int, levels: tuple[float, float], resolution: float) -> DampingFit:
    """Least squares over the jumps: the damping ratio ``z`` for which ``plant_for(z)`` jumps as measured.

    ``levels`` (N) are the model's levels towards +x and -x.  The best ratio is searched on a log
    grid over :data:`DAMPING_RATIO_BOUNDS` and refined; ``ratio_range`` reaches on each side to
    where the rms residual has grown by half a count (``resolution``, m), or to the bound: the
    ratios these jumps cannot tell apart at this encoder.
    """
    if not records:
        raise ValueError("damping fit: no force_reset record with a held and a reset phase")

    def jumps(ratio: float) -> np.ndarray:
        plant = plant_for(ratio)
        return np.array([simulated_jump(plant, sample_time, substeps, r, levels[0 if r.direction > 0 else 1])
                         for r in records])

    measured = np.array([r.jump_m for r in records])

    def rms(log_ratio: float) -> float:
        return float(np.sqrt(np.mean((jumps(math.exp(log_ratio)) - measured) ** 2)))

    grid = np.linspace(*(math.log(b) for b in DAMPING_RATIO_BOUNDS), 25)
    costs = np.array([rms(x) for x in grid])
    at = int(np.argmin(costs))
    solution = optimize.minimize_scalar(rms, bounds=(grid[max(at - 1, 0)], grid[min(at + 1, len(grid) - 1)]),
                                        method="bounded", options={"xatol": 1e-3})
    best_x, best = ((float(solution.x), float(solution.fun)) if solution.fun <= costs[at]
                    else (float(grid[at]), float(costs[at])))
    threshold = best + 0.5 * resolution

    def edge(step: int) -> float:
        """Where the rms residual crosses ``threshold`` on one side of the best (a bound if it never does)."""
        inside = best_x
        for index in range(at + (step > 0), len(grid) if step > 0 else -1, step):
            if (grid[index] - best_x) * step <= 0.0:
                continue
            if costs[index] > threshold:
                return math.exp(optimize.brentq(lambda x: rms(x) - threshold, inside, float(grid[index]),
                                                xtol=1e-3))
            inside = float(grid[index])
        return math.exp(inside)

    ratio = math.exp(best_x)
    return DampingFit(damping_ratio=ratio, ratio_range=(edge(-1), edge(1)), rms_residual_m=best,
                      measured_m=measured.tolist(), fitted_m=jumps(ratio).tolist())


#: the scatters tried by :func:`fit_scatter` (presliding_scatter is in [0, 1))
SCATTER_GRID = tuple(np.round(np.arange(0.0, 0.91, 0.1), 2))
#: the model's own profiles of shares (roughness seeds): a stage's profile is not known, only its spread
SCATTER_SEEDS = tuple(range(101, 111))
#: the fewest places a repeated reset needs for its spread to enter the scatter fit
SCATTER_MIN_PLACES = 4


@dataclass
class ScatterFit:
    """The shares' scatter matched to the spread of repeated resets' jumps."""

    scatter: float
    scatter_range: tuple[float, float]   # the scatters of the spread's 90 % interval over this many places
    measured_spread: float          # the jumps' coefficient of variation (count noise taken out)
    places: int
    spread_by_scatter: dict         # model's coefficient of variation for each scatter tried

    def as_dict(self) -> dict:
        return {"scatter_range": list(self.scatter_range),
                "jump_spread_measured": self.measured_spread,
                "jump_spread_places": self.places,
                "jump_spread_by_scatter": {f"{s:g}": v for s, v in self.spread_by_scatter.items()}}


def _spread(jumps: np.ndarray) -> tuple[float, float]:
    return float(np.mean(jumps)), float(np.std(jumps, ddof=1))


def fit_scatter(records: list[ResetJump], plant_for: Callable[[float, int], PlantModel], sample_time: float,
                substeps: int, level: float, resolution: float) -> ScatterFit:
    """The scatter whose model spreads the jumps of one repeated reset as much as measured.

    ``records`` are one reset (same direction, nearly the same held and reset forces) at
    several places; ``plant_for(scatter, seed)`` is the model with its profile drawn from
    ``seed``; ``level`` (N) its level in the resets' direction.  The measured variance loses
    that of the counts (two readings of ``resolution`` each, ``resolution^2 / 6``).  The model is
    simulated at the measured places for each of :data:`SCATTER_SEEDS`, and its coefficient of
    variation over all of them, made non-decreasing in the scatter, is interpolated to the
    measured one.
    """
    if len(records) < SCATTER_MIN_PLACES:
        raise ValueError(f"scatter fit: {len(records)} places; a repeated reset needs at least "
                         f"{SCATTER_MIN_PLACES}")
    mean, std = _spread(np.array([r.jump_m for r in records]))
    if not mean > resolution:
        raise ValueError(f"scatter fit: the jumps average {mean:.3g} m, not above one count ({resolution:g} m); "
                         "a larger reset or a finer encoder")
    measured = math.sqrt(max(std ** 2 - resolution ** 2 / 6.0, 0.0)) / mean
    spreads = {}
    for scatter in SCATTER_GRID:
        jumps = np.array([simulated_jump(plant_for(float(scatter), seed), sample_time, substeps, r, level)
                          for seed in SCATTER_SEEDS for r in records])
        model_mean, model_std = _spread(jumps)
        if not model_mean > 0.0:
            raise ValueError(f"scatter fit: the model does not jump back upon these resets (scatter {scatter:g})")
        spreads[float(scatter)] = model_std / model_mean
    grid = np.array(list(spreads))
    rising = np.maximum.accumulate(np.array(list(spreads.values())))

    def scatter_at(spread: float) -> float:
        if spread <= rising[0]:
            return 0.0
        if spread >= rising[-1]:
            return float(grid[-1])
        upper = int(np.argmax(rising >= spread))
        low, high = rising[upper - 1], rising[upper]
        fraction = 0.0 if high == low else (spread - low) / (high - low)
        return float(grid[upper - 1] + fraction * (grid[upper] - grid[upper - 1]))

    # a standard deviation from n places is known to within the chi-square interval of n - 1 degrees
    degrees = len(records) - 1
    interval = [measured * math.sqrt(degrees / stats.chi2.ppf(q, degrees)) for q in (0.95, 0.05)]
    return ScatterFit(scatter=scatter_at(measured), scatter_range=tuple(scatter_at(v) for v in interval),
                      measured_spread=measured, places=len(records), spread_by_scatter=spreads)
