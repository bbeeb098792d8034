"""Benchmark of the batch simulator: the Fig. 4.5 + Fig. 4.6 sweeps against single runs.

Measures, in one run on this machine:

* ``single_steps_per_s``: controller samples per second of the single-run
  simulator (:func:`stage_control.simulation.simulate`, one 2 s PID run of
  ``flexible_benchmark``);
* ``sweep_s``: wall time of both bifurcation sweeps of Sec. 4.4 as one batch
  over the worker processes: PD and PID, 100 gains each spread over the linear
  stability range (4.12-4.13), 4 initial conditions, 20 s each;
* ``lane_steps_per_s``: lane-samples per second of that sweep (one lane-sample
  is one controller sample of one lane, with its plant substeps), and ``ratio``
  to the single-run rate.

The last line is ``sweep_s=<float> lane_steps_per_s=<float> single_steps_per_s=<float> ratio=<float>``.
Usage: ``python bench/sweep.py [--workers N] [--gains N] [--duration S]``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stage_control.design.batch import sample_count  # noqa: E402
from stage_control.design.stability import preset_gain_range  # noqa: E402
from stage_control.design.sweep import SweepSpec, run_sweeps  # noqa: E402
from stage_control.simulation import build_scenario, simulate  # noqa: E402
from stage_sim.presets import get_preset  # noqa: E402

PRESET = "flexible_benchmark"


def gains_over_linear_range(strategy: str, count: int) -> tuple[float, ...]:
    """``count`` gains at the middles of equal slices of the linear stability range (4.12-4.13)."""
    stability = preset_gain_range(get_preset(PRESET), strategy)
    low, high = stability.kc_min, stability.kc_max
    return tuple(low + (high - low) * (index + 0.5) / count for index in range(count))


def single_run_rate(duration: float = 2.0) -> float:
    """Controller samples per second of one in-process run."""
    scenario = build_scenario(PRESET, "pid", kc=2500.0, duration=duration)
    started = time.perf_counter()
    simulate(scenario)
    return scenario.samples / (time.perf_counter() - started)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--gains", type=int, default=100)
    parser.add_argument("--duration", type=float, default=20.0)
    args = parser.parse_args()
    single = single_run_rate()
    specs = [SweepSpec(PRESET, strategy, gains_over_linear_range(strategy, args.gains), duration=args.duration)
             for strategy in ("pd", "pid")]
    started = time.perf_counter()
    results = run_sweeps(specs, workers=args.workers)
    sweep_s = time.perf_counter() - started
    lanes = sum(len(r.points) for r in results)
    lane_steps = lanes * (sample_count(args.duration, get_preset(PRESET).sample_time) - 1)
    lane_rate = lane_steps / sweep_s
    for result, thesis in zip(results, (6700.0, 2730.0)):
        counts = {c: sum(p.classification == c for p in result.points)
                  for c in ("equilibrium", "limit_cycle", "undetermined", "diverged")}
        print(f"{result.strategy}: gains {result.kc_values[0]:.1f}..{result.kc_values[-1]:.1f} N/m, "
              f"limit-cycle onset Kc = {result.limit_cycle_onset_kc} N/m (thesis fold {thesis:g}), {counts}")
    print(f"{lanes} lanes x {args.duration:g} s on {args.workers} worker(s)")
    print(f"sweep_s={sweep_s:.3f} lane_steps_per_s={lane_rate:.6g} single_steps_per_s={single:.6g} "
          f"ratio={lane_rate / single:.6g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
