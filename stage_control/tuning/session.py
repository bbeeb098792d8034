"""The tuning loop on repeated moves, and the best fixed set in hindsight on the same moves.

:func:`tune` runs ``iterations`` rounds of :class:`~stage_control.tuning.extremum_seeking.ExtremumSeeker`:
round ``k`` makes moves ``k N .. k N + N - 1`` of the schedule with the
commanded set, scores them with :func:`~stage_control.tuning.cost.batch_cost`
and feeds the cost back.  If a move faults, tuning stops and the result's
``final_set`` is the last commanded set whose moves all completed (the start
estimate if none did): the last safe set is restored.  A run that completes
leaves the final estimate (without perturbation) as ``final_set``.

:func:`fixed_sets` runs the same moves with sets held fixed (the exhaustive
grid of the comparison), and :func:`quantile_of_moves` scores any range of moves.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from stage_control.controllers import ControllerConfig
from stage_control.simulation import build_scenario
from stage_control.tuning.cost import CostSpec, batch_cost, cost_times
from stage_control.tuning.extremum_seeking import ExtremumSeeker, SeekerGains
from stage_control.tuning.moves import MoveOutcome, MoveSchedule, run_moves
from stage_control.tuning.safe_set import Bound, GainBase, SafeSet

#: runs controllers over moves: ``runner(configs, moves) -> outcomes[c][i]``
Runner = Callable[[list[ControllerConfig], list[int]], list[list[MoveOutcome]]]


def default_bounds(preset_name, strategy: str, names) -> list[Bound]:
    """Bounds of the tuned parameters around a preset's defaults.

    ``alpha`` [0, 1]; ``eta1`` and ``eta2`` a decade either side of the preset's,
    ``eta2`` below the friction level the jump set needs (it must stay below
    F_s so that resets can fire); ``kc`` and ``ki`` from half to twice the
    preset's (the safe set then cuts them to the stable, Assumption-1 part).
    """
    config = build_scenario(preset_name, strategy).controller
    out = []
    for name in names:
        if name == "alpha":
            out.append(Bound("alpha", 0.0, 1.0))
        elif name in ("eta1", "eta2"):
            value = getattr(config, name)
            high = 10.0 * value
            if name == "eta2" and config.friction_level > 0.0:
                high = min(high, 0.99 * config.friction_level)
            out.append(Bound(name, 0.1 * value, high))
        elif name == "kc":
            out.append(Bound("kc", 0.5 * config.kp, 2.0 * config.kp))
        elif name == "ki":
            out.append(Bound("ki", 0.5 * config.ki, 2.0 * config.ki))
        else:
            raise ValueError(f"parameter {name!r}: allowed values are alpha, eta1, eta2, kc, ki")
    return out


@dataclass(frozen=True)
class TuneSetup:
    """Everything a tuning run needs besides the moves: strategy, what is tuned and how."""

    strategy: str = "reset_pid"
    bounds: tuple[Bound, ...] = (Bound("alpha", 0.0, 1.0),)
    start: dict = field(default_factory=lambda: {"alpha": 0.3})
    gains: SeekerGains = SeekerGains()
    cost: CostSpec = CostSpec()
    moves_per_iteration: int = 8
    iterations: int = 20

    def __post_init__(self) -> None:
        if self.strategy not in ("reset_pid", "damped_reset"):
            raise ValueError(f"strategy={self.strategy!r}: allowed values are reset_pid, damped_reset")
        if not 1 <= self.moves_per_iteration <= 10_000:
            raise ValueError(f"moves_per_iteration={self.moves_per_iteration!r} is outside the allowed "
                             "range [1, 10000]")
        if not 1 <= self.iterations <= 100_000:
            raise ValueError(f"iterations={self.iterations!r} is outside the allowed range [1, 100000]")

    @property
    def moves(self) -> int:
        return self.moves_per_iteration * self.iterations


def controller(preset, strategy: str, theta: dict) -> ControllerConfig:
    """The controller of ``strategy`` with the preset's defaults and the tuned values ``theta``."""
    return build_scenario(preset, strategy, **theta).controller


def safe_set_for(preset, setup: TuneSetup) -> SafeSet:
    """The safe set of ``setup`` on ``preset``, anchored at the start set (which must be safe)."""
    scenario = build_scenario(preset, setup.strategy)
    return SafeSet(list(setup.bounds), GainBase.from_config(scenario.preset.plant, scenario.controller),
                   setup.start)


@dataclass(frozen=True)
class IterationRecord:
    """One round: the commanded set, its moves, its cost (s) and the estimate after the update."""

    iteration: int
    commanded: dict
    cost: float
    estimate: dict
    outcomes: tuple[MoveOutcome, ...]

    @property
    def settled_fraction(self) -> float:
        return sum(o.settling_time_s is not None for o in self.outcomes) / len(self.outcomes)


@dataclass
class TuneResult:
    """Rounds run, the set left on the stage (``final_set``) and why the run stopped early, if it did."""

    records: list[IterationRecord]
    final_set: dict
    stopped: str = ""

    def move_outcomes(self) -> list[MoveOutcome]:
        """Every move made, in order."""
        return [o for r in self.records for o in r.outcomes]


def schedule_runner(schedule: MoveSchedule, burst_gap: float, workers: int = 1) -> Runner:
    """The default runner: :func:`~stage_control.tuning.moves.run_moves` on ``schedule``."""
    def run(configs, moves):
        return run_moves(schedule, configs, moves, burst_gap=burst_gap, workers=workers)
    return run


def tune(preset, setup: TuneSetup, window: float, runner: Runner,
         report: Callable[[IterationRecord], None] | None = None) -> TuneResult:
    """Run the tuning loop of the module docstring; ``report`` sees every completed round."""
    seeker = ExtremumSeeker(safe_set_for(preset, setup), setup.start, setup.gains)
    last_safe = seeker.estimate_set()
    records: list[IterationRecord] = []
    per = setup.moves_per_iteration
    for k in range(setup.iterations):
        commanded = seeker.command()
        moves = list(range(k * per, (k + 1) * per))
        outcomes = runner([controller(preset, setup.strategy, commanded)], moves)[0]
        faulted = [o.move for o in outcomes if o.faulted]
        if faulted:
            return TuneResult(records, last_safe,
                              f"move {faulted[0]} faulted in round {k}; restored the last safe set")
        last_safe = commanded
        cost = batch_cost([o.settling_time_s for o in outcomes], [o.episodes for o in outcomes],
                          window, setup.cost)
        estimate = seeker.update(cost)
        record = IterationRecord(k, commanded, cost, estimate, tuple(outcomes))
        records.append(record)
        if report is not None:
            report(record)
    return TuneResult(records, seeker.estimate_set())


def fixed_sets(preset, strategy: str, sets: list[dict], moves: list[int], runner: Runner):
    """``outcomes[s][i]``: each set of ``sets`` held fixed over ``moves``."""
    return runner([controller(preset, strategy, theta) for theta in sets], moves)


def quantile_of_moves(outcomes: list[MoveOutcome], window: float, cost: CostSpec) -> float:
    """The ``cost.quantile`` of the moves' cost times (s): settled time or window plus penalty."""
    times = cost_times([o.settling_time_s for o in outcomes], window, cost.unsettled_penalty_s)
    return float(np.quantile(times, cost.quantile))
