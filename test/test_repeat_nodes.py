"""stage-repeat --nodes: the moves through real brought-up stages, one real bag per move, the report
computed from the bags equal to the in-process report of the same seeded starts.

The preset is the rough nano_stage_fig38, whose friction turns with the spindle: each start's
orientation reaches the plant as its friction phase, and the bags' report reads it back."""
from __future__ import annotations

import json
import os

import pytest

from ros_helpers import fresh_domain, ros_env
from stage_control.bags import analysis
from stage_control.cli import repeat
from stage_sim.presets import get_preset

PRESET = "nano_stage_fig38"
CONTROLLERS = "pid,0.75"
RUNS, SEED, DURATION_S = 2, 2, 1.5


@pytest.fixture(scope="module")
def through_nodes(tmp_path_factory):
    bags = tmp_path_factory.mktemp("repeat") / "bags"
    saved = dict(os.environ)
    os.environ.update(ros_env(fresh_domain()))
    try:
        outcome = repeat.repeat_through_nodes(
            PRESET, repeat.parse_controllers(CONTROLLERS), repeat.draw_starts(SEED, RUNS), 1.0e-6,
            DURATION_S, 0.05, bags)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return bags, outcome


def test_one_bag_per_move_each_from_its_own_start(through_nodes):
    bags, outcome = through_nodes
    folders = analysis.bag_folders(sorted(p for p in bags.iterdir() if p.is_dir()))
    assert len(folders) == RUNS * 2
    runs = analysis.load_runs(folders, true_state=True)
    assert len(runs) == RUNS * 2                              # one goal per bag
    starts = repeat.draw_starts(SEED, RUNS)
    law = get_preset(PRESET).plant.friction[0]
    for number, run in enumerate(runs):
        offset, orientation = starts[number // 2]
        assert run.node_config("plant")["parameters"]["initial_position"] == offset
        # the plant ran with its friction turned by the start's orientation: phase = lead / period x angle
        phase = run.plant["friction"][0]["ripple_phase"]
        assert phase == pytest.approx(orientation * repeat.SPINDLE_LEAD_M / law.ripple_period, abs=1e-15)
        assert run.node_config("plant")["parameters"]["friction_motor.ripple_phase"] == phase
        assert run.goal["setpoint_m"] == pytest.approx(offset + 1.0e-6, abs=1e-15)
        # the plant really started there: its recorded true state at the move's first sample
        assert run.true_state.position[0, 1] == pytest.approx(offset, abs=1e-12)


def test_report_from_the_bags_equals_the_in_process_report(through_nodes):
    _, from_bags = through_nodes
    starts = repeat.draw_starts(SEED, RUNS)
    in_process = repeat.repeat(PRESET, repeat.parse_controllers(CONTROLLERS), starts, 1.0e-6, DURATION_S, 0.05)
    assert repeat.differences(from_bags, in_process) == []
    assert from_bags["controllers"] == in_process["controllers"]
    for number, (mine, theirs) in enumerate(zip(from_bags["runs"], in_process["runs"])):
        assert mine["settling_time_s"] == theirs["settling_time_s"]       # to the sample
        assert mine["orientation_rad"] == pytest.approx(starts[number // 2][1], abs=1e-12)
    # not a comparison of two empty reports: one start settles within the window, the other does not,
    # and reset PID resets
    assert [r["settling_time_s"] is None for r in from_bags["runs"]] == [True, True, False, False]
    assert from_bags["runs"][1]["resets"] >= 1
    # the orientation decides it: the same offsets with the spindle unturned give another report
    unturned = repeat.repeat(PRESET, repeat.parse_controllers(CONTROLLERS), [(o, 0.0) for o, _ in starts],
                             1.0e-6, DURATION_S, 0.05)
    assert [r["settling_time_s"] for r in unturned["runs"]] != [r["settling_time_s"] for r in from_bags["runs"]]


def test_cli_refuses_an_existing_bag_folder(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        repeat.main(["--nodes", "--bags", str(tmp_path), "--runs", "1"])
    assert stop.value.code == 2
    assert "--bags" in capsys.readouterr().err


def test_differences_names_the_run_and_field():
    report = {"runs": [{"controller": 0, "carriage_offset_m": 0.0, "orientation_rad": 0.0,
                        "settling_time_s": 0.7, "resets": 2, "consecutive_reset_episodes": 1,
                        "resets_that_slid": 0}],
              "controllers": []}
    other = json.loads(json.dumps(report))
    other["runs"][0]["settling_time_s"] = 0.701
    assert repeat.differences(report, other) == ["run 0: settling_time_s 0.7 against 0.701"]
