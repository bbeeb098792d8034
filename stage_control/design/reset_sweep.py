"""Choosing Td1 of damped reset (4.21) by a sweep over Td1 and alpha (Sec. 4.6.2, Figs 4.13-4.15).

The thesis' claim: on the flexible benchmark (5e-5 m step, Kc = 2500 N/m),
plain reset PID (3.10) settles only up to ``alpha = 0.2``, because a larger
reset makes the frictionless motor mass ring and the internal force on the
stuck carriage exceed the friction level (Fig. 4.14).  The motor damping
``Td1 Kc`` of (4.21) keeps the internal force near the reset integrator force,
so that ``alpha = 0.8`` still settles, with shorter sticks and a faster
settling time (Fig. 4.15).  The thesis gives no value of ``Td1``.

:func:`sweep_reset_alpha` runs, for plain reset PID and for damped reset at
every ``Td1``, the step at every ``alpha`` as lanes of the compiled kernel
(:mod:`stage_control.design.batch`, the loop :func:`~stage_control.simulation.simulate`
runs), and reads each lane with the settling metrics of a single run
(:func:`stage_control.metrics.compute_metrics`: settled for good in the
preset's band and dwell).  With ``step_scales`` it makes every move at several
step sizes (multiples of the step); a point then settles only if it settles
at every size, and its settling time is the slowest of them.  Per curve (one
``Td1``) it reports:

* the settling time against alpha, with the resets and whether the run hunts;
* the *largest safe alpha*: the largest swept alpha for which it and every
  smaller swept alpha settle (the thesis' "maximum value which does not result
  in limit cycling"; an isolated settling alpha above a hunting one is not safe);
* the *best alpha*: the fastest settling alpha within that safe range (the
  smallest of equal times);
* the settling time of the same loop with the jump set switched off (``eta1``
  out of reach): PID with the motor damping of (4.21).  Comparing it with the
  best alpha separates what the resets gain from what the damping alone gains.

The gain of a ``Td1`` is the best settling time of plain reset PID divided by
its own.  :meth:`ResetSweep.chosen` picks the ``Td1`` with the largest safe
alpha, and among those the largest gain.

Pure numerics: no ROS imports here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from stage_control.closed_loop import EVENT_KINDS, run_lanes
from stage_control.design.batch import BatchSetup, Lanes, sample_count
from stage_control.metrics import SettlingMetrics, compute_metrics
from stage_control.simulation import build_scenario, scenario_problems

#: the thesis' setup of Figs 4.13-4.15
FIG_4_14_PRESET = "flexible_benchmark"
FIG_4_14_TARGET_M = 5.0e-5
DEFAULT_TD1_S = (0.0025, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04)
DEFAULT_ALPHAS = tuple(round(0.1 * k, 1) for k in range(11))
#: ``eta1`` (N/s) that no ``|zeta| = ki |e|`` reaches: the jump set is empty, the loop is PID
NO_RESET_ETA1 = 1.0e15
#: lanes per kernel call: every lane records all its samples for the settling metrics
LANES_PER_CALL = 8
RESET_CODE = EVENT_KINDS.index("reset")


@dataclass(frozen=True)
class ResetSweepSpec:
    """Preset, step and run length; the ``Td1`` values (s) and alphas to sweep.

    ``kc`` (N/m) defaults to the preset's damped-reset gain, ``target`` (m) to
    the 5e-5 m step of Figs 4.13-4.15; ``step_scales`` are the step sizes as
    multiples of ``target - start`` (default the step alone); ``duration`` (s) to the preset's run
    length (20 s for the benchmark: long enough that a run which sits inside
    the band while its integrator creeps out again is not counted as settled).
    """

    preset: str = FIG_4_14_PRESET
    td1_values: tuple[float, ...] = DEFAULT_TD1_S
    alphas: tuple[float, ...] = DEFAULT_ALPHAS
    target: float = FIG_4_14_TARGET_M
    duration: float | None = None
    kc: float | None = None
    step_scales: tuple[float, ...] = (1.0,)

    def problems(self) -> list[str]:
        """Settings outside their ranges, as sentences naming the field."""
        out = []
        if not self.td1_values:
            out.append("td1_values: at least one Td1 is needed")
        out += [f"td1_values: {v!r} is outside the allowed range (0, 10] s"
                for v in self.td1_values if not (math.isfinite(v) and 0.0 < v <= 10.0)]
        if not self.alphas:
            out.append("alphas: at least one alpha is needed")
        out += [f"alphas: {a!r} is outside the allowed range [0, 1]"
                for a in self.alphas if not (math.isfinite(a) and 0.0 <= a <= 1.0)]
        if list(self.alphas) != sorted(set(self.alphas)):
            out.append("alphas: must be strictly increasing")
        if self.duration is not None and not (math.isfinite(self.duration) and 0.0 < self.duration <= 3600.0):
            out.append(f"duration={self.duration!r} is outside the allowed range (0, 3600] s")
        if not self.step_scales:
            out.append("step_scales: at least one step size is needed")
        out += [f"step_scales: {v!r} is outside the allowed range (0, 100]"
                for v in self.step_scales if not (math.isfinite(v) and 0.0 < v <= 100.0)]
        if self.kc is not None and not (math.isfinite(self.kc) and self.kc > 0.0):
            out.append(f"kc={self.kc!r} is outside the allowed range (0, inf) N/m")
        return out


@dataclass(frozen=True)
class AlphaPoint:
    """One alpha of one controller: the settling metrics of its move at every step size of the spec."""

    alpha: float
    metrics: tuple[SettlingMetrics, ...]

    @property
    def settled(self) -> bool:
        """Settled for good at every step size."""
        return all(m.settled for m in self.metrics)

    @property
    def settling_time_s(self) -> float | None:
        """The slowest settling time over the step sizes; ``None`` if one does not settle."""
        return max(m.settling_time_s for m in self.metrics) if self.settled else None

    def as_dict(self, targets) -> dict:
        return {"alpha": self.alpha, "settling_time_s": self.settling_time_s, "settled": self.settled,
                "moves": [{"target_m": target, "settling_time_s": m.settling_time_s, "resets": m.resets,
                           "limit_cycle": m.limit_cycle, "final_error_m": m.final_error_m,
                           "stick_time_s": m.stick_time_s} for target, m in zip(targets, self.metrics)]}


@dataclass(frozen=True)
class AlphaCurve:
    """Settling against alpha for one controller: plain reset PID (``td1 = 0``) or damped reset."""

    strategy: str
    td1: float
    points: tuple[AlphaPoint, ...]
    without_reset: AlphaPoint

    @property
    def largest_safe_alpha(self) -> float | None:
        """Largest swept alpha that settles together with every smaller swept alpha; ``None`` if the first does not."""
        safe = None
        for point in self.points:
            if not point.settled:
                break
            safe = point.alpha
        return safe

    @property
    def best(self) -> AlphaPoint | None:
        """The fastest settling point at or below the largest safe alpha."""
        limit = self.largest_safe_alpha
        if limit is None:
            return None
        return min((p for p in self.points if p.alpha <= limit), key=lambda p: p.settling_time_s)

    def as_dict(self, targets) -> dict:
        best = self.best
        return {"strategy": self.strategy, "td1_s": self.td1,
                "largest_safe_alpha": self.largest_safe_alpha,
                "best_alpha": None if best is None else best.alpha,
                "best_settling_time_s": None if best is None else best.settling_time_s,
                "without_reset_settling_time_s": self.without_reset.settling_time_s,
                "points": [p.as_dict(targets) for p in self.points]}


@dataclass(frozen=True)
class ResetSweep:
    """Plain reset PID and damped reset at every swept ``Td1``, on one setup."""

    spec: ResetSweepSpec
    kc: float
    targets: tuple[float, ...]
    duration: float
    band: float
    dwell: float
    plain: AlphaCurve
    damped: tuple[AlphaCurve, ...]

    def gain(self, curve: AlphaCurve) -> float | None:
        """Best settling time of plain reset PID over the best of ``curve`` (> 1: ``curve`` is faster)."""
        plain, mine = self.plain.best, curve.best
        if plain is None or mine is None:
            return None
        return plain.settling_time_s / mine.settling_time_s

    def chosen(self) -> AlphaCurve | None:
        """The damped-reset curve to use: the largest safe alpha, then the largest gain (``None`` if none settles).

        The safe range comes first because it is the margin against a reset
        that turns out larger than planned (the claim of Fig. 4.15); among
        equal ranges the faster one wins.
        """
        ranked = [c for c in self.damped if self.gain(c) is not None]
        return max(ranked, key=lambda c: (c.largest_safe_alpha, self.gain(c))) if ranked else None

    def as_dict(self) -> dict:
        chosen = self.chosen()
        return {"preset": self.spec.preset, "target_m": self.spec.target, "targets_m": list(self.targets),
                "duration_s": self.duration, "kc": self.kc, "band_m": self.band, "dwell_s": self.dwell,
                "alphas": list(self.spec.alphas), "plain_reset": self.plain.as_dict(self.targets),
                "damped_reset": [{**c.as_dict(self.targets), "gain_over_plain_reset": self.gain(c)}
                                 for c in self.damped],
                "chosen_td1_s": None if chosen is None else chosen.td1}


def _controller(spec: ResetSweepSpec, strategy: str, td1: float, alpha: float, resets: bool):
    overrides = {"kc": spec.kc, "alpha": alpha}
    if strategy == "damped_reset":
        overrides["td_motor"] = td1
    if not resets:
        overrides["eta1"] = NO_RESET_ETA1
    return build_scenario(spec.preset, strategy, target=spec.target, duration=spec.duration, **overrides)


def sweep_reset_alpha(spec: ResetSweepSpec = ResetSweepSpec(), workers: int = 2) -> ResetSweep:
    """Run the sweep of ``spec`` (module docstring); raises ``ValueError`` naming a bad field."""
    problems = spec.problems()
    if problems:
        raise ValueError("; ".join(problems))
    curves = [("reset_pid", 0.0)] + [("damped_reset", float(td1)) for td1 in spec.td1_values]
    scenarios = []
    for strategy, td1 in curves:
        scenarios += [_controller(spec, strategy, td1, float(a), True) for a in spec.alphas]
        scenarios.append(_controller(spec, strategy, td1, float(spec.alphas[0]), False))
    first = scenarios[0]
    targets = tuple(first.start + scale * (first.target - first.start) for scale in spec.step_scales)
    for target in targets:
        problems = scenario_problems(replace(first, target=target))
        if problems:
            raise ValueError(f"step_scales: {problems[0]}")
    configs = [s.controller for s in scenarios]
    by_target = [_run(first, target, configs, workers) for target in targets]
    metrics = [tuple(moves[lane] for moves in by_target) for lane in range(len(configs))]
    out, index = [], 0
    for strategy, td1 in curves:
        points = tuple(AlphaPoint(float(a), metrics[index + k]) for k, a in enumerate(spec.alphas))
        index += len(spec.alphas)
        out.append(AlphaCurve(strategy, td1, points, AlphaPoint(float(spec.alphas[0]), metrics[index])))
        index += 1
    return ResetSweep(spec, first.controller.kp, targets, first.duration, first.band, first.dwell, out[0],
                      tuple(out[1:]))


def _run(scenario, target: float, configs, workers: int) -> list[SettlingMetrics]:
    """Settling metrics of a step from the preset's start to ``target`` (m) for every controller in ``configs``."""
    preset = scenario.preset
    setup = BatchSetup.from_preset(preset, target)
    samples = sample_count(scenario.duration, preset.sample_time)
    time = np.arange(samples) * preset.sample_time
    loop = setup.loop_setup(samples)
    out = []
    for first in range(0, len(configs), LANES_PER_CALL):
        chunk = configs[first:first + LANES_PER_CALL]
        starts = np.full((preset.plant.dof, len(chunk)), scenario.start)
        lanes = Lanes.from_configs(chunk, preset.sample_time, starts)
        result = run_lanes(loop, lanes.gains, lanes.flags, lanes.positions.T, lanes.velocities.T,
                           lanes.integral, record_every=1, workers=workers)
        for lane in range(len(chunk)):
            out.append(compute_metrics(
                time, result.signals[lane, :, 1], target, scenario.start, 0.0,
                band=scenario.band, dwell=scenario.dwell,
                resets=int(np.count_nonzero(result.events[lane] == RESET_CODE)),
                force=result.signals[lane, :, 2]))
    return out
