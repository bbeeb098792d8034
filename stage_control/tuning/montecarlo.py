"""Monte Carlo design charts: the settling-time distribution per alpha/eta over friction uncertainty.

The question a chart answers: *for my uncertainty about the friction and the
start, which alpha (and eta2) gives the best 95th percentile of the settling
time?*  A :class:`ChartSpec` holds

* the uncertainty: uniform ranges of the friction factors of
  :func:`~stage_control.tuning.uncertainty.varied_law` (static ``level``, Stribeck
  ``drop``, ``asymmetry``, ``ripple_phase`` in rad, ``asperity`` stiffness) and of
  the start offset (m, the carriage at rest within ``start_spread``);
* the design grid: every pair of ``alphas`` x ``eta2s`` (N) of reset PID (or
  damped reset);
* the move: a step of ``step`` m watched for ``window`` s.

Sample ``i`` (one friction law and one start) is drawn from its own generator
``numpy.random.default_rng([seed, i])``, so a sample is the same whichever chunk
computes it, on whatever machine: :func:`run_chunk` computes samples
``first .. stop - 1`` (one kernel call per sample, one lane per grid point) and
:func:`chart` concatenates chunks in order.  :func:`summarise` gives per grid
point the fraction settled and the quantiles of the settling time, with an
unsettled move counted as longer than any settled one (a quantile that falls
on an unsettled move is ``inf``: "not settled within the window").
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from stage_control.closed_loop import LoopSetup, controller_rows, run_lanes
from stage_control.metrics import settling_time
from stage_control.simulation import build_scenario
from stage_control.tuning.moves import MEASURED_LOAD_COLUMN
from stage_control.tuning.uncertainty import varied_friction
from stage_sim.presets import get_preset

#: the friction factors that may be uncertain, with the value meaning "as the preset"
FACTORS = {"level": 1.0, "drop": 1.0, "asymmetry": 0.0, "ripple_phase": None, "asperity": 1.0}
QUANTILES = (0.5, 0.9, 0.95)


@dataclass(frozen=True)
class ChartSpec:
    """A Monte Carlo chart (see the module docstring); ranges as ``{factor: (low, high)}``."""

    preset: str = "nano_stage"
    strategy: str = "reset_pid"
    alphas: tuple[float, ...] = tuple(float(a) for a in np.round(np.linspace(0.0, 1.0, 11), 3))
    eta2s: tuple[float, ...] = (1.0,)
    ranges: dict = field(default_factory=lambda: {"level": (0.9, 1.2)})
    start_spread: float = 1.0e-6
    step: float = 1.0e-6
    window: float = 10.0
    samples: int = 64
    seed: int = 0

    def __post_init__(self) -> None:
        problems = []
        get_preset(self.preset)
        if self.strategy not in ("reset_pid", "damped_reset"):
            problems.append(f"strategy={self.strategy!r}: allowed values are reset_pid, damped_reset")
        if not self.alphas or not all(math.isfinite(a) and 0.0 <= a <= 1.0 for a in self.alphas):
            problems.append(f"alphas={self.alphas!r}: each must lie in [0, 1]")
        if not self.eta2s or not all(math.isfinite(e) and e >= 0.0 for e in self.eta2s):
            problems.append(f"eta2s={self.eta2s!r}: each must be >= 0 N")
        for name, bounds in self.ranges.items():
            if name not in FACTORS:
                problems.append(f"ranges: {name!r} is not a friction factor ({', '.join(FACTORS)})")
                continue
            low, high = bounds
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                problems.append(f"ranges[{name}]=({low!r}, {high!r}): needs finite low <= high")
        if not (math.isfinite(self.start_spread) and 0.0 <= self.start_spread <= 1.0e-3):
            problems.append(f"start_spread={self.start_spread!r} is outside the allowed range [0, 0.001] m")
        if not (math.isfinite(self.step) and 0.0 < abs(self.step) <= 1.0e-3):
            problems.append(f"step={self.step!r} is outside the allowed range 0 < |step| <= 0.001 m")
        if not (math.isfinite(self.window) and 0.0 < self.window <= 3600.0):
            problems.append(f"window={self.window!r} is outside the allowed range (0, 3600] s")
        if not (isinstance(self.samples, int) and 1 <= self.samples <= 10_000_000):
            problems.append(f"samples={self.samples!r} is outside the allowed range [1, 10000000]")
        if problems:
            raise ValueError("; ".join(problems))

    @property
    def grid(self) -> list[tuple[float, float]]:
        """``(alpha, eta2)`` of every lane, alpha fastest."""
        return [(a, e) for e in self.eta2s for a in self.alphas]

    def draw(self, index: int) -> tuple[dict, float]:
        """Friction factors and start offset (m) of sample ``index`` (its own seeded generator)."""
        rng = np.random.default_rng([self.seed, index])
        factors = {name: float(rng.uniform(*self.ranges[name])) for name in FACTORS if name in self.ranges}
        return factors, float(rng.uniform(0.0, self.start_spread))


def run_chunk(spec: ChartSpec, first: int, stop: int) -> np.ndarray:
    """Settling times (s, ``nan`` if not settled) of samples ``first .. stop - 1``: ``(stop - first, lanes)``.

    A faulted lane (a refused signal) counts as not settled.
    """
    preset = get_preset(spec.preset)
    configs = [build_scenario(preset, spec.strategy, alpha=a, eta2=e).controller for a, e in spec.grid]
    ts = preset.sample_time
    rows = [controller_rows(c, ts) for c in configs]
    gains, flags = np.array([g for g, _ in rows]), np.array([f for _, f in rows])
    samples = int(round(spec.window / ts)) + 1
    time = np.arange(samples) * ts
    lanes, dof = len(configs), preset.plant.dof
    out = np.full((stop - first, lanes), np.nan)
    for row, index in enumerate(range(first, stop)):
        factors, start = spec.draw(index)
        target = start + spec.step
        setup = LoopSetup.from_preset(varied_friction(preset, **factors), np.full(samples, target),
                                      np.zeros(samples))
        result = run_lanes(setup, gains, flags, np.full((lanes, dof), start), np.zeros((lanes, dof)),
                           np.zeros(lanes), record_every=1)
        for lane in range(lanes):
            if result.fault_sample[lane] >= 0:
                continue
            error = result.signals[lane, :, MEASURED_LOAD_COLUMN] - target
            settled = settling_time(time, error, 0.0, preset.band, preset.dwell)
            if settled is not None:
                out[row, lane] = settled
    return out


def chunk_bounds(samples: int, chunk: int) -> list[tuple[int, int]]:
    """``(first, stop)`` of consecutive chunks of ``chunk`` samples covering ``samples``."""
    if chunk < 1:
        raise ValueError(f"chunk={chunk!r}: must be >= 1 sample")
    return [(first, min(first + chunk, samples)) for first in range(0, samples, chunk)]


def chart(spec: ChartSpec, chunk: int = 8, workers: int = 2, client=None,
          progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Settling times of every sample and lane, ``(samples, lanes)``, chunk by chunk.

    In process on ``workers`` threads (the kernel releases the GIL), or on a
    Dask ``client`` (``distributed.Client``), one task per chunk; the result
    does not depend on where a chunk ran.  ``progress(done, total)`` counts chunks.
    """
    bounds = chunk_bounds(spec.samples, chunk)
    results: dict[int, np.ndarray] = {}
    if client is not None:
        from distributed import as_completed
        futures = {client.submit(run_chunk, spec, first, stop, pure=True): first for first, stop in bounds}
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            if progress is not None:
                progress(len(results), len(bounds))
    else:
        from concurrent.futures import ThreadPoolExecutor, as_completed as done_first
        with ThreadPoolExecutor(max(1, int(workers))) as pool:
            futures = {pool.submit(run_chunk, spec, first, stop): first for first, stop in bounds}
            for future in done_first(futures):
                results[futures[future]] = future.result()
                if progress is not None:
                    progress(len(results), len(bounds))
    return np.concatenate([results[first] for first, _ in bounds], axis=0)


def summarise(spec: ChartSpec, times: np.ndarray) -> list[dict]:
    """One row per grid point: fraction settled and the quantiles of :data:`QUANTILES` (s, inf if unsettled)."""
    rows = []
    for lane, (alpha, eta2) in enumerate(spec.grid):
        column = np.where(np.isnan(times[:, lane]), np.inf, times[:, lane])
        ordered = np.sort(column)
        row = {"alpha": alpha, "eta2_n": eta2, "samples": int(column.size),
               "fraction_settled": float(np.isfinite(column).mean())}
        for q in QUANTILES:
            row[f"p{round(q * 100)}_s"] = _quantile(ordered, q)
        rows.append(row)
    return rows


def _quantile(ordered: np.ndarray, q: float) -> float:
    """The ``q``-quantile of sorted values with linear interpolation; ``inf`` once an infinite value enters."""
    position = q * (ordered.size - 1)
    low, high = int(math.floor(position)), int(math.ceil(position))
    if not math.isfinite(ordered[high]):
        return math.inf
    return float(ordered[low] + (position - low) * (ordered[high] - ordered[low]))


def best(rows: list[dict], key: str = "p95_s") -> dict:
    """The grid point with the smallest ``key``; ties go to the larger fraction settled, then the smaller median."""
    return min(rows, key=lambda r: (r[key], -r["fraction_settled"], r["p50_s"]))
