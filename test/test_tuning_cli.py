"""stage-tune on the nano stage with a seeded friction drift: tuned against fixed alphas on the same moves.

The shipped nano_stage preset is used as it is: on the Fig. 3.8 model (nano_stage_fig38) no alpha
settles most moves within this 10 s window, so the cost is flat and there is nothing to tune
(docs/tuning.md measures it).  With the static level ramped from 1.0 to 1.1 times the preset's
over 240 moves, alpha = 0.3 hunts on the last moves while a plateau around 0.55-0.8 settles in
about 2 s; the tuner starts at 0.3.  The fixed alphas and the tuned run's own moves are
recomputed here with ``simulate`` (one scenario per move, its own reference, metrics and
friction law), not read back from the tuner.
"""
from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest

from stage_control.cli import tune as tune_cli
from stage_control.simulation import build_scenario, simulate
from stage_control.tuning.moves import MoveSchedule
from stage_control.tuning.uncertainty import varied_friction
from stage_sim.presets import get_preset

ROUNDS, PER_ROUND, WINDOW, LAST = 30, 8, 10.0, 40
ARGS = ["--rounds", str(ROUNDS), "--moves-per-round", str(PER_ROUND), "--window", str(WINDOW),
        "--level-start", "1.0", "--level-end", "1.1", "--seed", "0", "--last-moves", str(LAST)]
PENALTY = 5.0        # the cost's default unsettled penalty (s)


def settle_by_simulate(move: int, alpha: float, schedule: MoveSchedule) -> float:
    """The cost time of one move with ``alpha`` held, by an independent single-run simulation."""
    preset = schedule.preset
    start, level = float(schedule.starts()[move]), float(schedule.levels()[move])
    moved = dataclasses.replace(varied_friction(preset, level=level), start=start)
    trace = simulate(build_scenario(moved, "reset_pid", alpha=alpha, target=start + 1.0e-6, duration=WINDOW))
    settled = trace.metrics().settling_time_s
    return WINDOW + PENALTY if settled is None else settled


def test_tuned_alpha_matches_the_best_fixed_alpha_in_hindsight_and_beats_alpha_0_3(tmp_path, capsys):
    table = tmp_path / "tune.csv"
    assert tune_cli.main(ARGS + ["--compare", "--json", "--csv", str(table)]) == 0
    out = json.loads(capsys.readouterr().out)
    comparison = out["comparison"]
    assert len(out["rounds"]) == ROUNDS and out["stopped"] == ""

    schedule = MoveSchedule(get_preset("nano_stage"), ROUNDS * PER_ROUND, window=WINDOW, seed=0,
                            level_start=1.0, level_end=1.1)
    rows = list(csv.DictReader(table.open()))
    assert len(rows) == ROUNDS * PER_ROUND
    last = rows[-LAST:]
    # the tuner's own last moves, each rerun by simulate with the alpha it commanded
    tuned_times = [settle_by_simulate(int(r["move"]), float(r["alpha"]), schedule) for r in last]
    for row, time in zip(last, tuned_times):
        reported = WINDOW + PENALTY if row["settling_time_s"] == "" else float(row["settling_time_s"])
        assert time == pytest.approx(reported, abs=1e-5)
    tuned = float(np.quantile(tuned_times, 0.9))
    assert tuned == pytest.approx(comparison["tuned_quantile_s"], abs=1e-5)

    # the CLI's fixed-alpha quantiles, three of them rerun by simulate: 0.3, the CLI's best and 1
    moves = [int(r["move"]) for r in last]
    grid = {float(alpha): value for alpha, value in comparison["fixed_quantile_s"].items()}
    best_alpha = min(grid, key=grid.get)
    fixed = {alpha: float(np.quantile([settle_by_simulate(m, alpha, schedule) for m in moves], 0.9))
             for alpha in sorted({0.3, best_alpha, 1.0})}
    for alpha, value in fixed.items():
        assert value == pytest.approx(grid[alpha], abs=1e-5), alpha
    best = grid[best_alpha]
    assert best == comparison["best_fixed_quantile_s"]
    assert tuned <= 1.1 * best, (tuned, best, grid)
    assert tuned < fixed[0.3]


def test_every_commanded_alpha_stays_in_bounds_and_the_plot_is_written(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    plot = tmp_path / "tune.png"
    code = tune_cli.main(["--rounds", "4", "--moves-per-round", "2", "--window", "3",
                          "--bounds", "alpha_low=0.2,alpha_high=0.6", "--plot", str(plot), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and plot.stat().st_size > 10_000
    commanded = [r["commanded"]["alpha"] for r in out["rounds"]]
    assert len(commanded) == 4 and all(0.2 <= a <= 0.6 for a in commanded)


@pytest.mark.parametrize("argv, message", [
    (["--tune", "alpha,gamma"], "gamma"),
    (["--start", "alpha=2"], "alpha"),
    (["--bounds", "alpha_low=0.9,alpha_high=0.1"], "alpha"),
    (["--rounds", "0"], "--rounds"),
    (["--level-end", "50"], "allowed range"),
    (["--tune", "ki", "--start", "ki=2e8"], "Assumption 1"),
    (["--nodes", "--preset", "nano_stage_fig38"], "--config='nano_stage_demo' runs the plant preset"),
])
def test_bad_arguments_exit_2_naming_the_field(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        tune_cli.main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
