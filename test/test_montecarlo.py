"""stage-montecarlo: the chart is the same in process and on a 2-worker Dask LocalCluster, and right."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from stage_control.cli import montecarlo as montecarlo_cli
from stage_control.simulation import build_scenario, simulate
from stage_control.tuning.montecarlo import ChartSpec, chart, summarise
from stage_control.tuning.uncertainty import varied_friction
from stage_sim.presets import get_preset

SMALL = ["--alphas", "0.3,0.6,1", "--eta2", "1,8", "--level", "0.9,1.2", "--asperity", "0.8,1.5",
         "--samples", "8", "--chunk", "3", "--window", "4", "--json"]


def run_cli(capsys, *extra):
    assert montecarlo_cli.main(SMALL + list(extra)) == 0
    captured = capsys.readouterr()
    return json.loads(captured.out), captured.err


def test_a_chart_on_a_two_worker_local_cluster_equals_the_in_process_chart(capsys):
    pytest.importorskip("distributed")
    in_process, _ = run_cli(capsys, "--workers", "2")
    on_cluster, progress = run_cli(capsys, "--local-cluster", "2")
    assert on_cluster == in_process
    assert "3/3" in progress                       # three chunks of 3, 3 and 2 samples
    assert len(in_process["rows"]) == 6 and any(r["fraction_settled"] < 1.0 for r in in_process["rows"])


def test_chunks_do_not_change_the_chart_and_each_sample_matches_a_single_simulation():
    spec = ChartSpec(alphas=(0.3, 1.0), eta2s=(1.0,), ranges={"level": (0.9, 1.2), "drop": (0.5, 2.0)},
                     window=4.0, samples=5, seed=3)
    whole = chart(spec, chunk=5, workers=1)
    assert np.array_equal(whole, chart(spec, chunk=2, workers=2), equal_nan=True)
    preset = get_preset("nano_stage")
    for index in (0, 4):
        factors, start = spec.draw(index)
        moved = dataclasses.replace(varied_friction(preset, **factors), start=start)
        for lane, (alpha, eta2) in enumerate(spec.grid):
            trace = simulate(build_scenario(moved, "reset_pid", alpha=alpha, eta2=eta2,
                                            target=start + 1.0e-6, duration=4.0))
            expected = trace.metrics().settling_time_s
            got = whole[index, lane]
            assert (math.isnan(got) and expected is None) or got == pytest.approx(expected, abs=1e-9)


def test_the_summary_quantiles_treat_an_unsettled_move_as_the_longest():
    spec = ChartSpec(alphas=(0.5,), samples=4, window=4.0)
    times = np.array([[1.0], [2.0], [3.0], [np.nan]])
    row, = summarise(spec, times)
    assert row["fraction_settled"] == 0.75
    assert row["p50_s"] == pytest.approx(2.5)           # between 2 and 3
    assert math.isinf(row["p95_s"])                     # falls between 3 and the unsettled move


@pytest.mark.parametrize("argv, message", [
    (["--alphas", "0.5,1.5"], "alphas"),
    (["--level", "2,1"], "low <= high"),
    (["--asymmetry", "-1,0.5"], "asymmetry"),
    (["--samples", "0"], "--samples"),
    (["--eta2", "-1"], "eta2"),
    (["--scheduler", "tcp://127.0.0.1:1", "--local-cluster", "2"], "exclude"),
])
def test_bad_arguments_exit_2_naming_the_field(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        montecarlo_cli.main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
