"""Benchmark of stage-tune: moves until the tuner is within 10 % of the best fixed alpha, per seed.

For each seed (``--seeds``, default 0-7) on the shipped nano_stage with the static friction
level ramped from 1.0 to 1.1 times the preset's over ``rounds x moves`` moves (the defaults of
``stage-tune``), in one run:

* the tuning run itself (alpha from 0.3, extremum seeking, 8 moves per round);
* every alpha of a 21-point grid held fixed over all the same moves (the exhaustive grid);
* for each window of ``--window-moves`` consecutive moves (ending at a round boundary), the
  tuner's 90th percentile of the settling cost against the best fixed alpha's on the same
  window (the best alpha chosen in hindsight for that window);
* ``moves_to_converge``: the first move after which every later window's tuned value is
  within 1.1 times the best fixed (``nan`` if the last window is not);
* ``tuned_p90_s`` / ``best_fixed_p90_s``: the last window's values, as the test scores them.

The last line is ``moves_to_converge= tuned_p90_s= best_fixed_p90_s=`` for the first seed; a
line per seed above it gives all of them, with the ratio and alpha = 0.3 on the same moves.
Usage: ``python bench/tune.py [--seeds 0,1,2,3,4,5,6,7] [--window-moves 40]``.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stage_control.tuning.moves import MoveSchedule  # noqa: E402
from stage_control.tuning.session import (  # noqa: E402
    TuneSetup, fixed_sets, quantile_of_moves, schedule_runner, tune)
from stage_sim.presets import get_preset  # noqa: E402

WINDOW_S = 10.0


def one_seed(seed: int, window_moves: int) -> dict:
    preset = get_preset("nano_stage")
    setup = TuneSetup(iterations=30, moves_per_iteration=8, start={"alpha": 0.3})
    schedule = MoveSchedule(preset, setup.moves, window=WINDOW_S, seed=seed, level_start=1.0, level_end=1.1)
    started = time.perf_counter()
    result = tune("nano_stage", setup, WINDOW_S, schedule_runner(schedule, setup.cost.burst_gap_s))
    tune_s = time.perf_counter() - started
    alphas = [float(a) for a in np.round(np.linspace(0.0, 1.0, 21), 3)]
    started = time.perf_counter()
    grid = fixed_sets("nano_stage", setup.strategy, [{"alpha": a} for a in alphas], list(range(setup.moves)),
                      schedule_runner(schedule, setup.cost.burst_gap_s, workers=2))
    grid_s = time.perf_counter() - started
    made = result.move_outcomes()
    per = setup.moves_per_iteration
    windows = []
    for end in range(window_moves, setup.moves + 1, per):
        span = slice(end - window_moves, end)
        tuned = quantile_of_moves(made[span], WINDOW_S, setup.cost)
        fixed = [quantile_of_moves(g[span], WINDOW_S, setup.cost) for g in grid]
        windows.append((end, tuned, min(fixed), fixed[alphas.index(0.3)]))
    converged = math.nan
    for index, (end, tuned, best, _) in enumerate(windows):
        if all(t <= 1.1 * b for _, t, b, _ in windows[index:]):
            converged = end - window_moves
            break
    _, tuned, best, advice = windows[-1]
    return {"seed": seed, "moves_to_converge": converged, "tuned": tuned, "best": best, "advice": advice,
            "tune_s": tune_s, "grid_s": grid_s, "lane_moves": len(alphas) * setup.moves}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2,3,4,5,6,7")
    parser.add_argument("--window-moves", type=int, default=40)
    args = parser.parse_args()
    rows = [one_seed(int(s), args.window_moves) for s in args.seeds.split(",")]
    for r in rows:
        print(f"seed={r['seed']} moves_to_converge={r['moves_to_converge']} tuned_p90_s={r['tuned']:.3f} "
              f"best_fixed_p90_s={r['best']:.3f} ratio={r['tuned'] / r['best']:.3f} "
              f"alpha_0.3_p90_s={r['advice']:.3f} tune_s={r['tune_s']:.1f} "
              f"grid_s={r['grid_s']:.1f} ({r['lane_moves']} lane-moves)")
    first = rows[0]
    print(f"moves_to_converge={first['moves_to_converge']} tuned_p90_s={first['tuned']:.3f} "
          f"best_fixed_p90_s={first['best']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
