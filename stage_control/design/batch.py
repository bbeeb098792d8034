"""Many closed-loop runs at once (one lane = one controller and start) on the compiled kernel.

Every lane is one run of :func:`stage_control.simulation.simulate` with a
step to ``target`` from its own initial state, computed by the same kernel
(:mod:`stage_control.closed_loop`), so a lane reproduces a single run bit for
bit.  Everything the single run simulates is available: one or two friction
contacts, rigid or micro-slip, Stribeck, asymmetry, ripple, encoder offset and
noise (every lane reads the noise sequence of the preset's seeds), output and
integral limits with every anti-windup strategy, derivative filter, velocity
windows and all five strategies.

Besides the final state, each lane records the maximum and minimum of every
state ``(x1, x2, v1, v2, xi)`` over the two halves of a final window (the
max - min plotted in Figs 4.5/4.6, and whether it persists from one half to the
next), where ``xi = -i / ki`` is the error integral of (4.9).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Callable

import numpy as np

from stage_control.closed_loop import (
    KI, PD, STRATEGY, LoopSetup, controller_rows, run_lanes)
from stage_control.controllers import ControllerConfig
from stage_control.design.stability import state_names
from stage_sim.encoder import EncoderSpec
from stage_sim.plant import PlantModel
from stage_sim.presets import Preset

RESET_STRATEGIES = ("reset_pid", "damped_reset")


@dataclass(frozen=True)
class BatchSetup:
    """What all lanes share: the preset (plant, timing, encoders) and the step target (m)."""

    preset: Preset
    target: float

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

    def problems(self) -> list[str]:
        """Settings outside their ranges, as sentences."""
        out = []
        if not math.isfinite(self.target):
            out.append(f"target={self.target!r}: must be finite")
        return out

    @property
    def plant(self) -> PlantModel:
        return self.preset.plant

    @property
    def sample_time(self) -> float:
        return self.preset.sample_time

    @property
    def load_encoder(self) -> EncoderSpec:
        return self.preset.load_encoder

    @classmethod
    def from_preset(cls, preset: Preset, target: float | None = None) -> "BatchSetup":
        """The setup of ``preset`` with a step to ``target`` (default: the preset's)."""
        return cls(preset, preset.target if target is None else float(target))

    def loop_setup(self, samples: int) -> LoopSetup:
        """The kernel's shared data for ``samples`` controller samples."""
        return LoopSetup.from_preset(self.preset, np.full(samples, self.target), np.zeros(samples))


@dataclass(frozen=True)
class Lanes:
    """Per-lane controllers and initial states.

    ``gains``/``flags`` are the rows of :func:`~stage_control.closed_loop.controller_rows`
    (``(L, columns)``); ``positions`` and ``velocities`` have shape ``(dof, L)``
    (absolute m, m/s), ``integral`` is the initial integral term (N).
    """

    gains: np.ndarray
    flags: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    integral: np.ndarray

    @property
    def count(self) -> int:
        return int(self.gains.shape[0])

    @property
    def ki(self) -> np.ndarray:
        """Integral gain of each lane (N/(m s)), 0 for PD."""
        return np.where(self.flags[:, STRATEGY] == PD, 0.0, self.gains[:, KI])

    def subset(self, index) -> "Lanes":
        """The lanes selected by ``index`` (slice or index array)."""
        return Lanes(self.gains[index], self.flags[index], self.positions[:, index],
                     self.velocities[:, index], self.integral[index])

    @classmethod
    def concatenate(cls, parts: list["Lanes"]) -> "Lanes":
        """All lanes of ``parts``, in order."""
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts],
                                             axis=-1 if f.name in ("positions", "velocities") else 0)
                      for f in fields(cls)})

    @classmethod
    def from_configs(cls, configs: list[ControllerConfig], sample_time: float, positions,
                     velocities=None, integral=None) -> "Lanes":
        """Lanes from one :class:`ControllerConfig` per lane (raises ``ValueError`` naming bad fields).

        ``positions`` ``(dof, L)``; velocities and the integral term default to 0;
        PD lanes start with an empty integrator.
        """
        rows = [controller_rows(config, sample_time) for config in configs]
        gains = np.array([r[0] for r in rows])
        flags = np.array([r[1] for r in rows])
        positions = np.atleast_2d(np.asarray(positions, dtype=float)).copy()
        count = positions.shape[1]
        if count != len(configs):
            raise ValueError(f"positions: {count} lanes given for {len(configs)} controllers")
        velocities = np.broadcast_to(np.asarray(0.0 if velocities is None else velocities, dtype=float),
                                     positions.shape).copy()
        integral = np.broadcast_to(np.asarray(0.0 if integral is None else integral, dtype=float),
                                   (count,)).copy()
        integral[flags[:, STRATEGY] == PD] = 0.0
        return cls(gains, flags, positions, velocities, integral)


@dataclass
class BatchResult:
    """States of every lane: final (at the last sample) and the final-window extremes.

    ``half_max``/``half_min`` have shape ``(2, states, L)``: the earlier and the
    later half of the final window, one row per state of
    :func:`~stage_control.design.stability.state_names` (positions absolute, m;
    velocities m/s; ``xi`` in m s).  ``trajectory`` holds the positions
    ``(recorded samples, dof, L)`` at ``trajectory_time`` when recording was asked for.
    ``fault_sample`` is the first sample whose command was refused (0 N), -1 if none;
    ``event_counts`` ``(2, L)`` the resets and switches.
    """

    names: tuple[str, ...]
    time: float
    positions: np.ndarray
    velocities: np.ndarray
    integral: np.ndarray
    half_max: np.ndarray
    half_min: np.ndarray
    window_start: float
    fault_sample: np.ndarray
    event_counts: np.ndarray
    trajectory_time: np.ndarray = field(default_factory=lambda: np.empty(0))
    trajectory: np.ndarray = field(default_factory=lambda: np.empty((0, 0, 0)))

    @property
    def window_range(self) -> np.ndarray:
        """Max - min of each state over the whole final window, ``(states, L)``."""
        return self.half_max.max(axis=0) - self.half_min.min(axis=0)

    @property
    def half_ranges(self) -> np.ndarray:
        """Max - min of each state over each half of the final window, ``(2, states, L)``."""
        return self.half_max - self.half_min

    def lanes(self, index) -> "BatchResult":
        """The result of the lanes selected by ``index`` (slice or index array)."""
        return replace(self, positions=self.positions[:, index], velocities=self.velocities[:, index],
                       integral=self.integral[index], half_max=self.half_max[..., index],
                       half_min=self.half_min[..., index], fault_sample=self.fault_sample[index],
                       event_counts=self.event_counts[:, index], trajectory=self.trajectory[..., index])


def sample_count(duration: float, sample_time: float) -> int:
    """Controller samples of a run including ``t = 0`` (as :class:`~stage_control.simulation.Scenario`)."""
    return int(round(duration / sample_time)) + 1


def simulate_batch(setup: BatchSetup, lanes: Lanes, duration: float, window: float,
                   record_every: int = 0, workers: int = 1,
                   progress: Callable[[int, int], None] | None = None) -> BatchResult:
    """Run all lanes for ``duration`` s; extremes over the last ``window`` s.

    ``record_every = N > 0`` keeps the positions of every N-th sample.  The
    lanes run on ``workers`` threads (the kernel releases the GIL);
    ``progress(done, total)`` receives lane-samples done and in total.
    """
    if not (math.isfinite(duration) and duration > 0.0):
        raise ValueError(f"duration={duration!r}: must be > 0 s")
    if not (math.isfinite(window) and 0.0 < window <= duration):
        raise ValueError(f"window={window!r}: must be in (0, duration] s")
    dof = setup.plant.dof
    if lanes.positions.shape[0] != dof:
        raise ValueError(f"lanes have {lanes.positions.shape[0]} positions per lane, the plant {dof}")
    ts = setup.sample_time
    samples = sample_count(duration, ts)
    window_samples = min(samples, max(1, int(round(window / ts))))
    first_window_sample = samples - window_samples
    total = lanes.count * (samples - 1)
    done = 0

    def report(lane_samples: int) -> None:
        nonlocal done
        done += lane_samples
        progress(done, total)

    out = run_lanes(setup.loop_setup(samples), lanes.gains, lanes.flags, lanes.positions.T,
                    lanes.velocities.T, lanes.integral, first_window_sample,
                    samples - window_samples // 2, record_every, workers,
                    report if progress is not None else None)
    final = out.final_state.T
    return BatchResult(
        names=state_names(dof), time=(samples - 1) * ts, positions=final[:dof].copy(),
        velocities=final[dof:2 * dof].copy(), integral=final[2 * dof].copy(),
        half_max=out.half_max.transpose(1, 2, 0).copy(), half_min=out.half_min.transpose(1, 2, 0).copy(),
        window_start=first_window_sample * ts, fault_sample=out.fault_sample,
        event_counts=out.event_counts.T.copy(),
        trajectory_time=np.arange(out.positions.shape[1]) * record_every * ts if record_every else np.empty(0),
        trajectory=out.positions.transpose(1, 2, 0).copy())
