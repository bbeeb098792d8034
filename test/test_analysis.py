"""Bag analysis on bags written directly with the fake stage's known signals (no ROS graph)."""
import json
import math

import numpy as np
import pytest

import fake_stage
from stage_control import interface
from stage_control.bags import analysis
from stage_control.cli import analyze
from stage_control.metrics import compute_metrics

SAMPLES = 300


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "two_goals"
    fake_stage.write_bag(path, goals=2, samples=SAMPLES)
    return path


def expected_metrics(goal_id: int):
    """compute_metrics on the signal computed straight from its formula."""
    goal = fake_stage.goal_info(goal_id, SAMPLES)
    time = goal["start_time_s"] + np.arange(SAMPLES) * fake_stage.SAMPLE_TIME
    reading = np.array([fake_stage.carriage_reading(t, goal) for t in time])
    return compute_metrics(time, reading, goal["setpoint_m"], goal["start_m"],
                           goal["reference_end_s"], band=goal["band_m"], dwell=goal["dwell_s"],
                           resets=2, switches=1, force=-18.0 * (reading - goal["setpoint_m"]))


def test_runs_metrics_equal_compute_metrics_on_the_same_signal(bag):
    runs = analysis.load_runs([bag])
    assert [r.goal_id for r in runs] == [1, 2]
    assert [r.strategy for r in runs] == ["pid", "reset_pid"]
    for run in runs:
        assert run.code == interface.SUCCEEDED
        assert len(run.state["time"]) == SAMPLES
        assert run.metrics() == expected_metrics(run.goal_id)
        assert run.two_mass and len(run.true_state.time) == SAMPLES
        assert set(run.run_config) == {"plant", "controller"}


def test_bulk_decoding_equals_rclpy_for_every_message(bag):
    from rosbags.highlevel import AnyReader
    wanted = {"/stage/controller/state": analysis.FLOAT64_ARRAY,
              "/stage/true_state": analysis.JOINT_STATE,
              "/stage/motor_encoder/position": analysis.JOINT_STATE}   # empty effort
    raws = {topic: [] for topic in wanted}
    with AnyReader([bag]) as reader:
        for connection, _, raw in reader.messages(
                [c for c in reader.connections if c.topic in wanted]):
            raws[connection.topic].append(raw)
    table = analysis.decode_float64_arrays(raws["/stage/controller/state"])
    for row, raw in zip(table, raws["/stage/controller/state"]):
        assert list(row) == list(analysis.decode(raw, analysis.FLOAT64_ARRAY).data)
    for topic in ("/stage/true_state", "/stage/motor_encoder/position"):
        states = analysis.decode_joint_states(raws[topic])
        for i, raw in enumerate(raws[topic]):
            message = analysis.decode(raw, analysis.JOINT_STATE)
            assert states.time[i] == interface.stamp_to_seconds(message.header.stamp)
            for name in ("position", "velocity", "effort"):
                values = list(getattr(message, name))
                got = getattr(states, name)[i]
                assert list(got[:len(values)]) == values
                assert np.isnan(got[len(values):]).all()


def test_json_has_the_keys_of_stage_simulate(bag, capsys):
    assert analyze.main([str(bag), "--json"]) == 0
    runs = json.loads(capsys.readouterr().out)
    simulate_keys = {"preset", "strategy", "target_m", "duration_s", "sample_time_s", "controller",
                     *expected_metrics(1).as_dict()}
    assert len(runs) == 2
    for run in runs:
        assert simulate_keys | {"goal_id", "code"} <= set(run)
    assert runs[1]["settling_time_s"] == pytest.approx(expected_metrics(2).settling_time_s)


def test_comparison_table_and_repeatability(tmp_path, capsys):
    paths = []
    for i in range(3):
        paths.append(tmp_path / f"move{i}")
        fake_stage.write_bag(paths[-1], goals=1, samples=SAMPLES, strategies=("reset_pid",))
    assert analyze.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    table, spread = out.split("repeatability")
    assert len(table.strip().splitlines()) == 4 and "reset_pid" in table
    groups = analysis.repeatability([r.summary() for r in analysis.load_runs(paths)])
    settle = expected_metrics(1).settling_time_s
    assert groups == [{"strategy": "reset_pid", "alpha": 0.5, "target_m": 1e-6, "runs": 3,
                       "settled": 3, "settling_min_s": settle, "settling_median_s": settle,
                       "settling_max_s": settle}]
    assert "3/3" in spread


def test_plot_writes_pngs(bag, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    assert analyze.main([str(bag), "--plot", str(tmp_path / "plots")]) == 0
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert len(pngs) == 4 and sum(name.endswith("_phase.png") for name in pngs) == 2
    assert all((tmp_path / "plots" / n).read_bytes()[:4] == b"\x89PNG" for n in pngs)


@pytest.mark.parametrize("argv", [["/nonexistent/bag"], ["BAG", "--band", "-1"],
                                  ["BAG", "--band", "nan"], []])
def test_bad_arguments_exit_2(bag, argv, capsys):
    argv = [str(bag) if a == "BAG" else a for a in argv]
    with pytest.raises(SystemExit) as exit_info:
        analyze.main(argv)
    assert exit_info.value.code == 2
    assert capsys.readouterr().err


def test_internal_force_uses_the_plant_config(bag):
    run = analysis.load_runs([bag])[0]
    x1, x2, v1, v2 = run.plant_motion(run.state["time"])
    force = run.internal_force(x1, x2, v1, v2)
    plant = fake_stage.PLANT
    assert np.allclose(force, plant["stiffness"] * (x2 - x1) + plant["damping"] * (v2 - v1))
    assert math.isclose(force[0], plant["stiffness"] * -2e-9 + plant["damping"]
                        * (1e-6 * math.sin(0) - 1e-6 * math.cos(0)), rel_tol=1e-9)
