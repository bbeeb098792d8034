"""Simulation-based bifurcation analysis (Sec. 4.4) and the alpha study of the reset strategies (Sec. 4.6.2).

For every overall gain ``Kc`` (and every reset factor ``alpha``) and every
initial condition, one lane of :mod:`stage_control.design.batch` runs the
closed loop with a step reference on the compiled kernel, with everything the
preset has (micro-slip, noise, limits; every strategy, the switched one
classified against the equilibrium set of the PID it ends in); the long-run behaviour is then classified
from the final window (the last ``window`` seconds):

* ``limit_cycle``: a persistent oscillation, the dashed branches of Figs
  4.5/4.6: over the later half of the window the load position still moves by
  more than ``cycle_threshold`` (max - min), and by at least
  :data:`PERSISTENCE` times as much as over the earlier half;
* ``equilibrium``: no such oscillation, the final state lies within
  ``tolerance`` of the equilibrium set of App. E (4.10-4.11, see
  :func:`stage_control.design.stability.equilibrium_set`) and the velocities
  are below ``velocity_tolerance``;
* ``diverged``: a state is no longer finite, or the command overflowed and
  the lane was stopped with 0 N (a gain outside the linear stability range,
  4.12-4.13);
* ``undetermined``: none of these, e.g. an oscillation that still decays, or a
  run at rest outside the set.

The limit-cycle onset is the smallest swept gain at which any initial
condition ends in a limit cycle.  A stable limit cycle coexists with the
equilibrium set above the fold (Figs 4.7/4.8), so the onset found depends on
the initial conditions: the defaults start from the step and from larger and
smaller errors.

Coordinates are errors with respect to the target (the setpoint at the
origin, as in App. E): ``x - r`` for positions, the velocities, and
``xi = -i / ki`` (m s) for the integral term ``i`` (N).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stage_control.controllers import STRATEGIES
from stage_control.design.batch import RESET_STRATEGIES, BatchResult, BatchSetup, Lanes, simulate_batch
from stage_control.design.stability import equilibrium_set, state_names
from stage_control.simulation import build_scenario
from stage_sim.presets import get_preset

CLASSES = ("equilibrium", "limit_cycle", "undetermined", "diverged")
#: default starts: the step itself and errors of these multiples of the step, from rest
DEFAULT_ERROR_SCALES = (1.0, 3.0, 0.5, 0.2)
#: thresholds as fractions of the step size, and floors in load-encoder counts
CYCLE_FRACTION, CYCLE_COUNTS = 1.0e-2, 10
TOLERANCE_FRACTION, TOLERANCE_COUNTS = 1.0e-2, 2
#: an oscillation persists if its later-half range is at least this fraction of the earlier-half one
PERSISTENCE = 0.8
#: velocity tolerance: one position tolerance per this many seconds
VELOCITY_TIME = 0.01
WINDOW_FRACTION = 0.25


@dataclass(frozen=True)
class InitialCondition:
    """Start of a lane: position errors ``x - r`` (m, motor first), velocities (m/s), integral term (N)."""

    label: str
    position_errors: tuple[float, ...]
    velocities: tuple[float, ...]
    integral: float = 0.0

    def as_dict(self) -> dict:
        return {"label": self.label, "position_errors_m": list(self.position_errors),
                "velocities_m_s": list(self.velocities), "integral_n": self.integral}


def default_initial_conditions(dof: int, step: float) -> tuple[InitialCondition, ...]:
    """From rest with every position at ``-scale . step`` from the target, for :data:`DEFAULT_ERROR_SCALES`.

    ``step = target - start``; the first is the step response itself.
    """
    out = []
    for scale in DEFAULT_ERROR_SCALES:
        label = "step" if scale == 1.0 else f"{scale:g} x step"
        out.append(InitialCondition(label, (-scale * step,) * dof, (0.0,) * dof))
    return tuple(out)


def parse_initial_conditions(text: str, dof: int) -> tuple[InitialCondition, ...]:
    """``"e1,e2,v1,v2,i; ..."`` (2-DOF) or ``"e,v,i; ..."`` (1-DOF); trailing fields default to 0.

    Positions are errors from the target (m), velocities m/s, the integral term N.
    Raises ``ValueError`` naming the bad entry.
    """
    fields_per_ic = 2 * dof + 1
    out = []
    for number, chunk in enumerate(part for part in text.split(";") if part.strip()):
        try:
            values = [float(v) for v in chunk.split(",")]
        except ValueError:
            raise ValueError(f"initial condition {number + 1} ({chunk.strip()!r}) is not a list of numbers") from None
        if not 1 <= len(values) <= fields_per_ic or not all(math.isfinite(v) for v in values):
            raise ValueError(f"initial condition {number + 1} ({chunk.strip()!r}) needs 1 to {fields_per_ic} "
                             f"finite numbers: {', '.join(_ic_field_names(dof))}")
        values += [0.0] * (fields_per_ic - len(values))
        out.append(InitialCondition(f"ic{number + 1}", tuple(values[:dof]), tuple(values[dof:2 * dof]),
                                    values[-1]))
    if not out:
        raise ValueError("no initial condition given")
    return tuple(out)


def _ic_field_names(dof: int) -> list[str]:
    return (["e1 (m)", "e2 (m)", "v1 (m/s)", "v2 (m/s)"] if dof == 2 else ["e (m)", "v (m/s)"]) + ["i (N)"]


@dataclass(frozen=True)
class SweepSpec:
    """One sweep: a preset and strategy, the gains, alphas and starts, run length and thresholds.

    ``None`` means the default: the preset's target, duration and alpha; the
    starts of :func:`default_initial_conditions`; a window of the last quarter
    of the run; thresholds from the step size (module docstring).
    ``overrides`` are further controller settings for
    :func:`~stage_control.simulation.build_scenario` (``td``, ``ti``,
    ``td_motor``, ``eta1``, ``eta2``).
    """

    preset: str
    strategy: str
    kc_values: tuple[float, ...]
    initial_conditions: tuple[InitialCondition, ...] | None = None
    alphas: tuple[float, ...] | None = None
    target: float | None = None
    duration: float | None = None
    window: float | None = None
    cycle_threshold: float | None = None
    tolerance: float | None = None
    overrides: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SweepPoint:
    """The outcome of one lane: gain, alpha, start, class, final-window ranges and final state."""

    kc: float
    alpha: float | None
    initial_condition: int
    classification: str
    window_range: dict
    final: dict

    def as_dict(self) -> dict:
        return {"kc": self.kc, "alpha": self.alpha, "initial_condition": self.initial_condition,
                "class": self.classification, "window_range": self.window_range, "final": self.final}


@dataclass
class SweepResult:
    """All points of a sweep plus what is needed to read them."""

    preset: str
    strategy: str
    kc_values: tuple[float, ...]
    alphas: tuple[float | None, ...]
    initial_conditions: tuple[InitialCondition, ...]
    target: float
    duration: float
    window: float
    cycle_threshold: float
    tolerance: float
    velocity_tolerance: float
    points: list[SweepPoint]
    equilibrium_sets: dict

    @property
    def names(self) -> tuple[str, ...]:
        return state_names(get_preset(self.preset).plant.dof)

    @property
    def limit_cycle_onset_kc(self) -> float | None:
        """Smallest swept gain at which any start (and any alpha) ends in a limit cycle."""
        cycling = [p.kc for p in self.points if p.classification == "limit_cycle"]
        return min(cycling) if cycling else None

    def onset_by_alpha(self) -> dict:
        """``{alpha: limit-cycle onset Kc or None}``."""
        return {alpha: min((p.kc for p in self.points
                            if p.alpha == alpha and p.classification == "limit_cycle"), default=None)
                for alpha in self.alphas}

    def alphas_without_cycle(self) -> dict:
        """``{Kc: [the swept alphas at which no start ends in a limit cycle]}`` (Sec. 4.6.2)."""
        return {kc: [alpha for alpha in self.alphas
                     if not any(p.kc == kc and p.alpha == alpha and p.classification == "limit_cycle"
                                for p in self.points)]
                for kc in self.kc_values}

    def equilibrium_intervals(self, kc: float) -> dict:
        """Range of each state over the equilibrium set of App. E at a swept gain ``kc``."""
        return self.equilibrium_sets[kc].intervals()

    def as_dict(self) -> dict:
        out = {"preset": self.preset, "strategy": self.strategy, "target_m": self.target,
               "duration_s": self.duration, "window_s": self.window,
               "cycle_threshold_m": self.cycle_threshold, "tolerance_m": self.tolerance,
               "velocity_tolerance_m_s": self.velocity_tolerance,
               "kc_values": list(self.kc_values),
               "initial_conditions": [ic.as_dict() for ic in self.initial_conditions],
               "limit_cycle_onset_kc": self.limit_cycle_onset_kc,
               "counts": {c: sum(p.classification == c for p in self.points) for c in CLASSES},
               "points": [p.as_dict() for p in self.points]}
        if any(a is not None for a in self.alphas):
            out["alphas"] = list(self.alphas)
            out["onset_by_alpha"] = [{"alpha": a, "limit_cycle_onset_kc": kc}
                                     for a, kc in self.onset_by_alpha().items()]
            out["alphas_without_cycle"] = [{"kc": kc, "alphas": alphas, "largest": max(alphas, default=None)}
                                           for kc, alphas in self.alphas_without_cycle().items()]
        return out


def _scenario(preset: str, strategy: str, kc: float, alpha: float | None, target: float,
              duration: float, overrides: dict):
    return build_scenario(preset, strategy, target=target, duration=duration, kc=kc, alpha=alpha,
                          **overrides)


@dataclass(frozen=True)
class _Plan:
    """A spec with every default filled in, and its lanes."""

    spec: SweepSpec
    setup: BatchSetup
    lanes: Lanes
    configs: list
    keys: list
    initial_conditions: tuple[InitialCondition, ...]
    alphas: tuple[float | None, ...]
    target: float
    duration: float
    window: float
    cycle_threshold: float
    tolerance: float


def _plan(spec: SweepSpec) -> _Plan:
    if spec.strategy not in STRATEGIES:
        raise ValueError(f"strategy={spec.strategy!r}: allowed values are {', '.join(STRATEGIES)}")
    if not spec.kc_values:
        raise ValueError("kc_values: at least one gain is needed")
    preset = get_preset(spec.preset)
    dof = preset.plant.dof
    target = preset.target if spec.target is None else float(spec.target)
    duration = preset.duration if spec.duration is None else float(spec.duration)
    window = WINDOW_FRACTION * duration if spec.window is None else float(spec.window)
    if not 0.0 < window <= duration:
        raise ValueError(f"window={window!r} is outside the allowed range: (0, duration={duration:g}] s")
    step = target - preset.start
    initial_conditions = spec.initial_conditions or default_initial_conditions(dof, step)
    for ic in initial_conditions:
        if len(ic.position_errors) != dof or len(ic.velocities) != dof:
            raise ValueError(f"initial condition {ic.label!r}: needs {dof} positions and {dof} velocities")
    scale = abs(step) or max(abs(e) for ic in initial_conditions for e in ic.position_errors)
    if scale == 0.0:
        raise ValueError("target equals the start and every initial condition is at rest at the target: "
                         "nothing to classify")
    resolution = preset.load_encoder.resolution
    cycle_threshold = (max(CYCLE_FRACTION * scale, CYCLE_COUNTS * resolution)
                       if spec.cycle_threshold is None else float(spec.cycle_threshold))
    tolerance = (max(TOLERANCE_FRACTION * scale, TOLERANCE_COUNTS * resolution)
                 if spec.tolerance is None else float(spec.tolerance))
    if spec.strategy in RESET_STRATEGIES:
        alphas = spec.alphas or (preset.gains(spec.strategy).get("alpha", 1.0),)
    elif spec.alphas:
        raise ValueError(f"alphas: only the reset strategies ({', '.join(RESET_STRATEGIES)}) have alpha")
    else:
        alphas = (None,)
    configs, keys, starts = [], [], []
    for kc in spec.kc_values:
        for alpha in alphas:
            controller = _scenario(spec.preset, spec.strategy, kc, alpha, target, duration,
                                   spec.overrides).controller
            for index, ic in enumerate(initial_conditions):
                configs.append(controller)
                keys.append((float(kc), alpha, index))
                starts.append(ic)
    positions = np.array([[target + e for e in ic.position_errors] for ic in starts]).T
    velocities = np.array([list(ic.velocities) for ic in starts]).T
    integral = np.array([ic.integral for ic in starts])
    lanes = Lanes.from_configs(configs, preset.sample_time, positions, velocities, integral)
    return _Plan(spec, BatchSetup.from_preset(preset, target), lanes, configs, keys, initial_conditions,
                 alphas, target, duration, window, cycle_threshold, tolerance)


def _classify(plan: _Plan, batch: BatchResult) -> SweepResult:
    plant = get_preset(plan.spec.preset).plant
    names = state_names(plant.dof)
    load_row = plant.load_index
    velocity_tolerance = plan.tolerance / VELOCITY_TIME
    final = np.concatenate([batch.positions - plan.target, batch.velocities, _xi(batch, plan)[None]])
    ranges = batch.window_range
    halves = batch.half_ranges
    sets = {}
    for (kc, _, _), config in zip(plan.keys, plan.configs):
        if kc not in sets:
            sets[kc] = equilibrium_set(plant, linear_strategy(plan.spec.strategy), config.kp, config.ki,
                                       position=plan.target)
    points = []
    for lane, (kc, alpha, index) in enumerate(plan.keys):
        state = final[:, lane]
        if (batch.fault_sample[lane] >= 0 or not np.all(np.isfinite(state))
                or not np.all(np.isfinite(ranges[:, lane]))):
            label = "diverged"
        elif _persists(halves[:, load_row, lane], plan.cycle_threshold):
            label = "limit_cycle"
        else:
            label = ("equilibrium" if _at_rest_in_set(sets[kc], state, plan.tolerance, velocity_tolerance)
                     else "undetermined")
        points.append(SweepPoint(kc, alpha, index, label,
                                 {n: _finite_or_none(ranges[r, lane]) for r, n in enumerate(names)},
                                 {n: _finite_or_none(state[r]) for r, n in enumerate(names)}))
    return SweepResult(plan.spec.preset, plan.spec.strategy, tuple(float(k) for k in plan.spec.kc_values),
                       plan.alphas, plan.initial_conditions, plan.target, plan.duration, plan.window,
                       plan.cycle_threshold, plan.tolerance, velocity_tolerance, points, sets)


def linear_strategy(strategy: str) -> str:
    """The strategy whose linear analysis (App. E/F) applies: the switched one and the IC-aware PID end as PID."""
    return "pid" if strategy in ("switched", "ic_pid") else strategy


def _xi(batch: BatchResult, plan: _Plan) -> np.ndarray:
    ki = plan.lanes.ki
    return np.where(ki > 0.0, -batch.integral / np.where(ki > 0.0, ki, 1.0), 0.0)


def _at_rest_in_set(eq_set, state: np.ndarray, tolerance: float, velocity_tolerance: float) -> bool:
    """Within ``tolerance`` of the equilibrium set, velocities below ``velocity_tolerance``.

    The integral term may exceed the friction band by the force ``kp . tolerance``
    that a position error of one tolerance produces.
    """
    deviation = eq_set.deviation(state)
    dof = eq_set.dof
    positions_ok = np.all(deviation[:dof] <= tolerance)
    velocities_ok = np.all(np.abs(state[dof:2 * dof]) <= velocity_tolerance)
    integral_ok = (not eq_set.integral) or deviation[-1] * eq_set.ki <= eq_set.kp * tolerance
    return bool(positions_ok and velocities_ok and integral_ok)


def _persists(half_ranges: np.ndarray, threshold: float) -> bool:
    earlier, later = half_ranges
    return bool(later > threshold and later >= PERSISTENCE * earlier)


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def run_sweeps(specs: list[SweepSpec], workers: int = 2, progress=None) -> list[SweepResult]:
    """Several sweeps of one preset, target and run length as one batch (lanes of all of them at once).

    Mixing strategies in one batch costs little: the batch time is dominated by
    the number of samples, not of lanes.  ``progress(done, total)`` as in
    :func:`~stage_control.design.batch.simulate_batch`.
    """
    plans = [_plan(spec) for spec in specs]
    first = plans[0]
    for plan in plans[1:]:
        if (plan.setup, plan.duration, plan.window) != (first.setup, first.duration, first.window):
            raise ValueError("run_sweeps: all sweeps need the same preset, target, duration and window")
    lanes = Lanes.concatenate([plan.lanes for plan in plans])
    batch = simulate_batch(first.setup, lanes, first.duration, first.window, workers=workers,
                           progress=progress)
    results, start = [], 0
    for plan in plans:
        stop = start + plan.lanes.count
        results.append(_classify(plan, batch.lanes(slice(start, stop))))
        start = stop
    return results


def run_sweep(spec: SweepSpec, workers: int = 2, progress=None) -> SweepResult:
    """One sweep (:class:`SweepSpec`), classified point by point."""
    return run_sweeps([spec], workers, progress)[0]


def phase_plane(spec: SweepSpec, kc: float, record_every: int = 10) -> tuple[list, tuple[float, float]]:
    """Trajectories ``(label, e1, e2)`` (m) from every start of ``spec`` at gain ``kc`` (Figs 4.7/4.8).

    Uses the first alpha of the spec for the reset strategies.  Also returns the
    ``x2`` interval of the equilibrium set at ``kc``.
    """
    preset = get_preset(spec.preset)
    if preset.plant.dof != 2:
        raise ValueError(f"preset {spec.preset!r} has one mass: the x1-x2 phase plane needs two")
    alphas = spec.alphas[:1] if spec.alphas else None
    plan = _plan(SweepSpec(spec.preset, spec.strategy, (kc,), spec.initial_conditions, alphas, spec.target,
                           spec.duration, spec.window, spec.cycle_threshold, spec.tolerance, spec.overrides))
    batch = simulate_batch(plan.setup, plan.lanes, plan.duration, plan.window, record_every=record_every)
    errors = batch.trajectory - plan.target
    trajectories = [(ic.label, errors[:, 0, lane], errors[:, 1, lane])
                    for lane, ic in enumerate(plan.initial_conditions)]
    config = plan.configs[0]
    eq_set = equilibrium_set(preset.plant, linear_strategy(spec.strategy), config.kp, config.ki,
                             position=plan.target)
    return trajectories, eq_set.intervals()["x2"]


#: default basin sweep: initial errors per decade, from the preset's band (at least this many
#: load-encoder counts) up to the step
BASIN_POINTS_PER_DECADE = 4
BASIN_SMALLEST_COUNTS = 10


@dataclass(frozen=True)
class BasinResult:
    """A basin sweep (Sec. 5.2): the class of each start from rest at error ``+-e``, and the basin's radius.

    ``basin_error`` (m) is the largest swept ``e`` such that no start with
    ``|e'| <= e`` of either sign ends in a limit cycle (an oscillation of the
    carriage wider than the preset's band) or diverges; each start is also
    labelled ``settled`` when the carriage ends within the band and stays there
    over the final window (cycle threshold and tolerance of the sweep are the band); ``None`` if the
    smallest does not.  ``first_outside`` is the smallest swept error that does
    not (``None``: every swept start converges): the unstable branch lies between.
    """

    sweep: SweepResult
    kc: float
    errors: tuple[float, ...]
    classes: tuple[tuple[str, str], ...]    # (start at +e, start at -e) per error: settled or the sweep's class
    basin_error: float | None
    first_outside: float | None

    def as_dict(self) -> dict:
        return {"preset": self.sweep.preset, "strategy": self.sweep.strategy, "kc": self.kc,
                "target_m": self.sweep.target, "duration_s": self.sweep.duration,
                "errors_m": list(self.errors),
                "classes": [{"error_m": e, "positive": pos, "negative": neg}
                            for e, (pos, neg) in zip(self.errors, self.classes)],
                "basin_error_m": self.basin_error, "first_outside_m": self.first_outside}


def _basin_class(point: SweepPoint, load: str, band: float) -> str:
    """``settled`` when the carriage ends within ``band`` of the target and stands within it over
    the final window (also while the integrator still creeps the motor towards the set, which the
    sweep calls undetermined); else the sweep's class."""
    if point.classification in ("limit_cycle", "diverged"):
        return point.classification
    final, spread = point.final[load], point.window_range[load]
    if final is not None and spread is not None and abs(final) <= band and spread <= band:
        return "settled"
    return point.classification


def default_basin_errors(preset_name: str, target: float | None = None) -> tuple[float, ...]:
    """Errors (m) on a log grid, :data:`BASIN_POINTS_PER_DECADE` per decade, from the
    preset's band (at least :data:`BASIN_SMALLEST_COUNTS` load counts) up to the step."""
    preset = get_preset(preset_name)
    step = abs((preset.target if target is None else target) - preset.start)
    low = max(preset.band, BASIN_SMALLEST_COUNTS * preset.load_encoder.resolution)
    if not step > low:
        raise ValueError(f"target: the step ({step:g} m) must exceed the band or {BASIN_SMALLEST_COUNTS} "
                         f"load counts ({low:g} m) for a basin sweep")
    decades = math.log10(step / low)
    points = max(2, int(math.ceil(decades * BASIN_POINTS_PER_DECADE)) + 1)
    return tuple(float(e) for e in np.logspace(math.log10(low), math.log10(step), points))


def basin_sweep(preset: str, kc: float, strategy: str = "pid", errors: tuple[float, ...] | None = None,
                target: float | None = None, duration: float | None = None, workers: int = 2,
                overrides: dict | None = None) -> BasinResult:
    """Starts from rest with motor and carriage at ``+-e`` from the target, at gain ``kc``; the basin's radius.

    The sweep machinery of :func:`run_sweep` classifies each start (equilibrium,
    limit cycle, ...).  This is the switching surface of the IC-aware PID
    (:mod:`stage_control.controllers.ic_pid`): a cut through the unstable branch
    of the bifurcation diagram along the error at rest.
    """
    dof = get_preset(preset).plant.dof
    errors = tuple(sorted(float(e) for e in (errors or default_basin_errors(preset, target))))
    if not errors or not all(math.isfinite(e) and e > 0.0 for e in errors):
        raise ValueError(f"errors={errors!r}: every basin error must be a finite number > 0 m")
    the_preset = get_preset(preset)
    # what a move needs: at rest within the band of the set, and no oscillation wider than the band
    band = max(the_preset.band, TOLERANCE_COUNTS * the_preset.load_encoder.resolution)
    starts = tuple(InitialCondition(f"{sign * e:+g}", (sign * e,) * dof, (0.0,) * dof)
                   for e in errors for sign in (1.0, -1.0))
    result = run_sweep(SweepSpec(preset, strategy, (float(kc),), starts, target=target, duration=duration,
                                 cycle_threshold=band, tolerance=band, overrides=dict(overrides or {})),
                       workers=workers)
    load = "x2" if dof == 2 else "x1"
    labels = {p.initial_condition: _basin_class(p, load, band) for p in result.points}
    classes = tuple((labels[2 * i], labels[2 * i + 1]) for i in range(len(errors)))
    basin, outside = None, None
    for error, pair in zip(errors, classes):
        if any(label in ("limit_cycle", "diverged") for label in pair):
            outside = error
            break
        basin = error
    return BasinResult(result, float(kc), errors, classes, basin, outside)
