"""stage-tune --nodes: tuning rounds made through the real nodes, one bring-up and one bag per move.

The tuner runs as a user would start it (its own process, on an isolated domain). Every move
brings up the lockstep stage with that move's friction level and start, goes through the
setpoint service and is scored from its bag alone. The same rounds computed in process on the
compiled kernel must come out identical, move by move: settling time, reset count and cost.
"""
from __future__ import annotations

import csv
import subprocess

from stage_control.bags import analysis
from stage_control.cli import tune as tune_cli
from stage_control.tuning.moves import MoveSchedule
from stage_sim.presets import get_preset
from ros_helpers import bin_path, fresh_domain, ros_env

#: two rounds of one move: the second's alpha comes from the first's bag (0.4, then 0.2), and
#: the first settles while the second does not
ARGS = ["--rounds", "2", "--moves-per-round", "1", "--window", "3", "--level-end", "1.3"]


def test_rounds_through_the_nodes_equal_the_in_process_rounds_with_one_bag_per_move(tmp_path, capsys):
    bags, through_nodes, in_process = tmp_path / "bags", tmp_path / "nodes.csv", tmp_path / "kernel.csv"
    done = subprocess.run([bin_path("stage-tune"), "--nodes", "--record-dir", str(bags), "--csv",
                           str(through_nodes), *ARGS], env=ros_env(fresh_domain()), capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert tune_cli.main(ARGS + ["--csv", str(in_process)]) == 0
    capsys.readouterr()
    rows = list(csv.DictReader(through_nodes.open()))
    assert rows == list(csv.DictReader(in_process.open()))
    assert len(rows) == 2 and [r["settling_time_s"] == "" for r in rows] == [False, True]
    assert rows[0]["alpha"] != rows[1]["alpha"]           # the tuner moved alpha between rounds
    starts = MoveSchedule(get_preset("nano_stage"), 2, window=3.0, level_end=1.3).starts()
    for move, row in enumerate(rows):
        runs = analysis.load_runs([bags / f"move{move:05d}"], true_state=False)
        assert len(runs) == 1                                   # one bag, one goal per move
        run = runs[0]
        assert abs(run.goal["controller"]["alpha"] - float(row["alpha"])) < 1e-9
        # the move of the schedule: a 1 um step from that move's seeded start
        assert float(run.goal["setpoint_m"]) == float(starts[move]) + 1.0e-6
