"""Batch lanes against single runs; sweep classes against single runs; the CLI.

Runs are kept short (a few seconds of simulated time) so the whole file stays
well under a minute; the long sweeps of Figs 4.5/4.6 are in ``bench/sweep.py``.
"""
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from stage_control.cli import sweep as sweep_cli
from stage_control.design.batch import BatchSetup, Lanes, simulate_batch
from stage_control.design.stability import equilibrium_set
from stage_control.design.sweep import (
    InitialCondition, SweepSpec, parse_initial_conditions, run_sweeps)
from stage_control.simulation import build_scenario, simulate
from stage_sim.presets import get_preset

ROOT = Path(__file__).resolve().parents[1]


def batch_of(scenarios, record_every=1):
    preset = scenarios[0].preset
    setup = BatchSetup.from_preset(preset, scenarios[0].target)
    lanes = Lanes.from_configs([s.controller for s in scenarios], preset.sample_time,
                               np.full((preset.plant.dof, len(scenarios)), preset.start))
    duration = scenarios[0].duration
    return simulate_batch(setup, lanes, duration, duration / 4, record_every=record_every)


@pytest.mark.parametrize("preset, runs, duration", [
    ("flexible_benchmark", [("pd", {"kc": 8000.0}), ("pid", {"kc": 4000.0}),
                            ("reset_pid", {"kc": 2500.0, "alpha": 0.3}),
                            ("damped_reset", {"kc": 2500.0, "alpha": 0.8}), ("switched", {})], 0.6),
    ("single_mass_stribeck", [("pid", {}), ("reset_pid", {})], 3.0),   # Stribeck bounds per step
    ("nano_stage", [("pid", {}), ("reset_pid", {}), ("switched", {}),
                    ("reset_pid", {"output_limit": 12.0, "antiwindup": "back_calculation"})], 1.0),
])
def test_lanes_reproduce_single_runs(preset, runs, duration):
    scenarios = [build_scenario(preset, strategy, duration=duration, **gains) for strategy, gains in runs]
    result = batch_of(scenarios)
    for lane, scenario in enumerate(scenarios):
        trace = simulate(scenario)
        np.testing.assert_array_equal(result.trajectory[:, :, lane], trace.positions)
        np.testing.assert_array_equal(result.positions[:, lane], trace.positions[-1])
        np.testing.assert_array_equal(result.velocities[:, lane], trace.velocities[-1])
        window = trace.time >= result.window_start
        np.testing.assert_array_equal(result.window_range[: trace.positions.shape[1], lane],
                                      np.ptp(trace.positions[window], axis=0))
        assert result.event_counts[0, lane] == sum(e.kind == "reset" for e in trace.events)
        assert result.event_counts[1, lane] == sum(e.kind == "switch" for e in trace.events)
        if scenario.controller.strategy == "pid":   # no jump at the last sample to tell apart
            assert result.integral[lane] == trace.integral[-1]


def test_threads_equal_one_thread():
    preset = get_preset("flexible_benchmark")
    setup = BatchSetup.from_preset(preset)
    kc = np.array([3000.0, 5000.0, 7000.0, 9000.0, 6000.0])
    strategies = ["pid", "reset_pid", "pid", "reset_pid", "pid"]
    configs = [build_scenario("flexible_benchmark", s, kc=k, alpha=0.5).controller for s, k in zip(strategies, kc)]
    lanes = Lanes.from_configs(configs, preset.sample_time, np.zeros((2, kc.size)))
    seen = []
    one = simulate_batch(setup, lanes, 0.2, 0.1, workers=1, progress=lambda d, t: seen.append((d, t)))
    many = Lanes.concatenate([lanes] * 8)
    two = simulate_batch(setup, many, 0.2, 0.1, workers=2)
    np.testing.assert_array_equal(np.tile(one.positions, 8), two.positions)
    np.testing.assert_array_equal(np.tile(one.half_max, 8), two.half_max)
    assert seen[-1][0] == seen[-1][1] == kc.size * 2000


def single_run_class(strategy: str, kc: float, duration: float) -> str:
    """Classify a single run with code independent of the sweep: metrics' limit-cycle test and App. E."""
    scenario = build_scenario("flexible_benchmark", strategy, kc=kc, duration=duration)
    trace = simulate(scenario)
    if trace.metrics().limit_cycle:
        return "limit_cycle"
    controller = scenario.controller
    x1, x2 = trace.positions[-1] - scenario.target
    intervals = equilibrium_set(scenario.preset.plant, strategy, controller.kp, controller.ki).intervals()
    slack = 0.01 * scenario.target
    at_rest = trace.velocities[-1, 1] == 0.0 and np.ptp(trace.positions[-5000:, 1]) == 0.0
    inside = (intervals["x1"][0] - slack <= x1 <= intervals["x1"][1] + slack
              and intervals["x2"][0] - slack <= x2 <= intervals["x2"][1] + slack)
    return "equilibrium" if at_rest and inside else "other"


def test_sweep_classes_match_single_runs():
    duration = 4.0   # the PID run at Kc = 2000 sticks for good at t = 2.6 s
    step_only = (InitialCondition("step", (-5e-4, -5e-4), (0.0, 0.0)),)
    cases = {"pd": (4000.0, 8000.0), "pid": (2000.0, 4000.0)}
    specs = [SweepSpec("flexible_benchmark", strategy, gains, step_only, duration=duration, window=1.0)
             for strategy, gains in cases.items()]
    results = run_sweeps(specs, workers=2)
    expected = {("pd", 4000.0): "equilibrium", ("pd", 8000.0): "limit_cycle",
                ("pid", 2000.0): "equilibrium", ("pid", 4000.0): "limit_cycle"}
    for result in results:
        for point in result.points:
            key = (result.strategy, point.kc)
            assert point.classification == expected[key], key
            assert single_run_class(result.strategy, point.kc, duration) == expected[key], key


def test_parse_initial_conditions():
    ics = parse_initial_conditions("-5e-4,-5e-4; 1e-4, 2e-4, 0, 0.01, 0.2", dof=2)
    assert ics[0].position_errors == (-5e-4, -5e-4) and ics[0].velocities == (0.0, 0.0)
    assert ics[1].velocities == (0.0, 0.01) and ics[1].integral == 0.2
    for bad in ("", "1,2,3,4,5,6", "a,b", "nan"):
        with pytest.raises(ValueError):
            parse_initial_conditions(bad, dof=2)


def test_cli_small_sweep_finds_the_onset_between_its_neighbours(tmp_path):
    plot, phase = tmp_path / "bifurcation.png", tmp_path / "phase.png"
    completed = subprocess.run(
        [str(ROOT / ".venv/bin/stage-sweep"), "--preset", "flexible_benchmark", "--strategy", "pd",
         "--kc-min", "4000", "--kc-max", "8000", "--kc-steps", "3", "--duration", "2.5",
         "--initial-conditions=-5e-4,-5e-4;-1e-3,-1e-3", "--json",
         "--plot", str(plot), "--phase-plane", "8000", "--phase-plane-file", str(phase)],
        capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
    result = json.loads(completed.stdout)
    onset = result["limit_cycle_onset_kc"]
    classes = {}
    for point in result["points"]:
        classes.setdefault(point["kc"], set()).add(point["class"])
    cycling = sorted(kc for kc, c in classes.items() if "limit_cycle" in c)
    resting = sorted(kc for kc, c in classes.items() if c == {"equilibrium"})
    assert onset == cycling[0]
    assert max(kc for kc in resting if kc < onset) == 6000.0
    assert len(result["points"]) == 6
    assert plot.stat().st_size > 0 and phase.stat().st_size > 0


@pytest.mark.parametrize("args, name", [
    (("--kc-min", "-1", "--kc-max", "10"), "--kc-min"),
    (("--kc-min", "20", "--kc-max", "10"), "--kc-min"),
    (("--kc-min", "1", "--kc-max", "10", "--kc-steps", "0"), "--kc-steps"),
    (("--kc-min", "1", "--kc-max", "10", "--strategy", "reset_pid", "--alpha-sweep", "0.2,2"),
     "--alpha-sweep"),
    (("--kc-min", "1", "--kc-max", "10", "--initial-conditions", "1,2,3,4,5,6"), "--initial-conditions"),
    (("--kc-min", "1", "--kc-max", "10", "--preset", "single_mass", "--phase-plane", "5"), "--phase-plane"),
])
def test_cli_rejects_bad_arguments(args, name, capsys):
    with pytest.raises(SystemExit) as exit_info:
        sweep_cli.main(list(args))
    assert exit_info.value.code == 2
    assert name in capsys.readouterr().err


def test_nano_stage_sweeps_run_with_micro_slip_and_every_strategy():
    # the numpy batch refused this preset (micro-slip contact); the kernel runs it like simulate()
    specs = [SweepSpec("nano_stage", strategy, (1.0e7, 1.2e7), duration=1.0) for strategy in ("pid", "switched")]
    specs.append(SweepSpec("nano_stage", "reset_pid", (1.0e7,), alphas=(0.0, 1.0), duration=1.0))
    results = run_sweeps(specs, workers=2)
    for result in results:
        assert result.points and all(p.classification != "diverged" for p in result.points)
    reset = results[2]
    step = next(p for p in reset.points if p.alpha == 1.0 and p.initial_condition == 0)
    trace = simulate(build_scenario("nano_stage", "reset_pid", duration=1.0, kp=1.0e7, alpha=1.0))
    assert step.final["x1"] == pytest.approx(trace.positions[-1, 0] - trace.scenario.target, abs=1e-15)
