"""Repeated moves on the simulated stage: seeded starts, a seeded friction drift, the compiled kernel.

A :class:`MoveSchedule` fixes, for move ``j = 0 .. count - 1``, its start (the
carriage and motor at rest at an offset drawn uniformly within
``start_spread`` m, integral term zero, as the varied starts of Sec. 3.5.4)
and its friction level factor (:func:`~stage_control.tuning.uncertainty.varied_law`)

    level_j = level_start + (level_end - level_start) j / (count - 1) + jitter * n_j,

a ramp with seeded Gaussian jitter ``n_j``.  The move is a step of ``step`` m
from the start, run for ``window`` s.  Same seed, same moves: the tuner and
the fixed sets of the hindsight grid see exactly the same stage.

:func:`run_moves` runs a list of controllers over a list of moves, one kernel
call (:func:`stage_control.closed_loop.run_lanes`) per move with one lane per
controller, and returns per move and controller the settling time, the
resets, the consecutive-reset episodes and whether the move faulted: the
kernel refused a non-finite signal, or the error grew past ``fault_error``
(default 10 steps, far beyond any overshoot of a working loop).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stage_control.metrics import consecutive_reset_episodes
from stage_control.closed_loop import EVENT_KINDS, LoopSetup, controller_rows, run_lanes
from stage_control.controllers import ControllerConfig
from stage_control.metrics import settling_time
from stage_control.tuning.uncertainty import varied_friction
from stage_sim.presets import Preset

RESET = EVENT_KINDS.index("reset")
MEASURED_LOAD_COLUMN = 1      # of the kernel's recorded signals (closed_loop.SIGNALS)


@dataclass(frozen=True)
class MoveSchedule:
    """The moves of a tuning run; lengths in m, times in s (see the module docstring)."""

    preset: Preset
    count: int
    step: float = 1.0e-6
    window: float = 10.0
    seed: int = 0
    start_spread: float = 1.0e-6
    level_start: float = 1.0
    level_end: float = 1.0
    level_jitter: float = 0.0
    band: float | None = None
    dwell: float | None = None

    def __post_init__(self) -> None:
        problems = []
        if not (isinstance(self.count, int) and 1 <= self.count <= 1_000_000):
            problems.append(f"count={self.count!r} is outside the allowed range [1, 1000000]")
        if not (math.isfinite(self.step) and 0.0 < abs(self.step) <= 1.0e-3):
            problems.append(f"step={self.step!r} is outside the allowed range 0 < |step| <= 0.001 m")
        if not (math.isfinite(self.window) and 0.0 < self.window <= 3600.0):
            problems.append(f"window={self.window!r} is outside the allowed range (0, 3600] s")
        if not (math.isfinite(self.start_spread) and 0.0 <= self.start_spread <= 1.0e-3):
            problems.append(f"start_spread={self.start_spread!r} is outside the allowed range [0, 0.001] m")
        for name in ("level_start", "level_end"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.1 <= value <= 10.0):
                problems.append(f"{name}={value!r} is outside the allowed range [0.1, 10]")
        if not (math.isfinite(self.level_jitter) and 0.0 <= self.level_jitter <= 0.5):
            problems.append(f"level_jitter={self.level_jitter!r} is outside the allowed range [0, 0.5]")
        if problems:
            raise ValueError("; ".join(problems))

    @property
    def band_m(self) -> float:
        return self.preset.band if self.band is None else float(self.band)

    @property
    def dwell_s(self) -> float:
        return self.preset.dwell if self.dwell is None else float(self.dwell)

    def starts(self) -> np.ndarray:
        """Start offset (m) of every move."""
        rng = np.random.default_rng([self.seed, 1])
        return rng.uniform(0.0, self.start_spread, self.count)

    def levels(self) -> np.ndarray:
        """Friction level factor of every move (ramp plus seeded jitter, never below 0.1)."""
        ramp = np.linspace(self.level_start, self.level_end, self.count)
        jitter = np.random.default_rng([self.seed, 2]).normal(0.0, self.level_jitter, self.count)
        return np.maximum(ramp + jitter, 0.1)


@dataclass(frozen=True)
class MoveOutcome:
    """One move of one controller: settling time (s, ``None`` if not settled in the window)."""

    move: int
    settling_time_s: float | None
    resets: int
    episodes: int
    faulted: bool
    level: float


def run_moves(schedule: MoveSchedule, configs: list[ControllerConfig], moves, burst_gap: float = 0.05,
              fault_error: float | None = None, workers: int = 1) -> list[list[MoveOutcome]]:
    """``outcomes[c][i]``: controller ``configs[c]`` on move ``moves[i]`` (see the module docstring)."""
    preset = schedule.preset
    ts = preset.sample_time
    samples = int(round(schedule.window / ts)) + 1
    time = np.arange(samples) * ts
    rows = [controller_rows(config, ts) for config in configs]
    gains, flags = np.array([g for g, _ in rows]), np.array([f for _, f in rows])
    lanes, dof = len(configs), preset.plant.dof
    starts, levels = schedule.starts(), schedule.levels()
    limit = 10.0 * abs(schedule.step) if fault_error is None else float(fault_error)
    out: list[list[MoveOutcome]] = [[] for _ in configs]
    for move in moves:
        move = int(move)
        if not 0 <= move < schedule.count:
            raise ValueError(f"move={move}: outside the schedule's [0, {schedule.count - 1}]")
        start, level = float(starts[move]), float(levels[move])
        target = start + schedule.step
        setup = LoopSetup.from_preset(varied_friction(preset, level=level), np.full(samples, target),
                                      np.zeros(samples))
        result = run_lanes(setup, gains, flags, np.full((lanes, dof), start), np.zeros((lanes, dof)),
                           np.zeros(lanes), record_every=1, workers=workers)
        for lane in range(lanes):
            error = result.signals[lane, :, MEASURED_LOAD_COLUMN] - target
            faulted = bool(result.fault_sample[lane] >= 0 or not np.all(np.abs(error) <= limit))
            settle = None if faulted else settling_time(time, error, 0.0, schedule.band_m, schedule.dwell_s)
            resets = time[result.events[lane] == RESET]
            out[lane].append(MoveOutcome(move, settle, int(resets.size), consecutive_reset_episodes(resets, burst_gap),
                                         faulted, level))
    return out
