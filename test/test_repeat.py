"""stage-repeat (Fig. 3.9): seeded starts, deterministic for a seed, a spread across seeds."""
from __future__ import annotations

import json
import math

import pytest

from stage_control.cli import repeat
from stage_control.cli.repeat import draw_starts
from stage_control.metrics import consecutive_reset_episodes

ARGS = ["--controllers", "0.5,0.75", "--runs", "3", "--duration", "15", "--json"]


def run_cli(capsys, *extra):
    assert repeat.main(ARGS + list(extra)) == 0
    return json.loads(capsys.readouterr().out)


def test_the_same_seed_gives_the_same_numbers_and_other_seeds_spread(capsys):
    first, again = run_cli(capsys, "--seed", "3"), run_cli(capsys, "--seed", "3")
    assert first == again
    other = run_cli(capsys, "--seed", "4")
    starts = {(r["carriage_offset_m"], r["orientation_rad"]) for r in first["runs"]}
    assert starts.isdisjoint({(r["carriage_offset_m"], r["orientation_rad"]) for r in other["runs"]})
    times = [r["settling_time_s"] for r in first["runs"] + other["runs"] if r["settling_time_s"] is not None]
    assert len(set(times)) > 1                                   # the starts matter
    for summary in first["controllers"]:
        mine = [r["settling_time_s"] for r in first["runs"]
                if r["controller"] == first["controllers"].index(summary) and r["settling_time_s"] is not None]
        assert summary["settled"] == len(mine) and summary["fraction_settled"] == len(mine) / 3
        if mine:
            assert summary["settling_min_s"] == min(mine) and summary["settling_max_s"] == max(mine)


def test_starts_lie_within_the_thesis_spread():
    starts = draw_starts(7, 50)
    assert all(0.0 <= offset <= 1.0e-6 and 0.0 <= angle <= 2.0 * math.pi / 100.0 for offset, angle in starts)


def test_consecutive_resets_form_episodes():
    assert consecutive_reset_episodes([1.0, 1.01, 1.02, 3.0, 5.0, 5.04], gap=0.05) == 2
    assert consecutive_reset_episodes([1.0, 2.0, 3.0], gap=0.05) == 0
    assert consecutive_reset_episodes([], gap=0.05) == 0


@pytest.mark.parametrize("argv, words", [(["--controllers", "1.5"], "alpha=1.5"),
                                         (["--runs", "0"], "--runs=0"),
                                         (["--preset", "moon"], "--preset='moon'")])
def test_bad_arguments_exit_2_naming_them(capsys, argv, words):
    with pytest.raises(SystemExit) as stop:
        repeat.main(argv)
    assert stop.value.code == 2
    assert words in capsys.readouterr().err
