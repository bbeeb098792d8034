"""The initial-condition-aware high-gain PID (Sec. 5.2): switching surface, kernel lanes, basin sweep, nodes.

In process: the switch on hand-made readings (stuck inside the surface, bumpless; not while
moving or outside it); the preset's surface is the basin sweep's radius at the high gain; no
start of the sweep's set ends in a limit cycle; what the approximation costs (docs/design_tools.md).
Through one composed lockstep stage of flexible_benchmark: an ic_pid move settles as in process.
A preset that does not offer ic_pid refuses it with the reason.
"""
from __future__ import annotations

import dataclasses
import json

import pytest

from ros_helpers import RosProbe, domains_held, fresh_domain, release_domains, start_composed, stop
from stage_control import interface
from stage_control.cli import sweep as sweep_cli
from stage_control.controllers import ControllerConfig, Measurement, ReferenceSample, make_controller
from stage_control.design.sweep import (
    SweepSpec, basin_sweep, default_basin_errors, default_initial_conditions, parse_initial_conditions, run_sweep)
from stage_control.simulation import build_scenario, simulate
from stage_sim.presets import PRESETS

BENCHMARK = PRESETS["flexible_benchmark"]
TS = BENCHMARK.sample_time


def _config(**changes) -> ControllerConfig:
    scenario = build_scenario("flexible_benchmark", "ic_pid")
    return scenario.controller.with_changes(**changes)


def _feed(controller, loads, reference=ReferenceSample(0.0)):
    outputs = []
    for k, load in enumerate(loads):
        outputs.append(controller.update(Measurement(k * TS, load, load), reference))
    return outputs


def test_a_stuck_carriage_inside_the_surface_switches_once_and_bumplessly():
    config = _config()
    controller = make_controller(config, TS)
    error = 0.5 * config.basin_error
    # moving first (a count every sample), then stuck at the error
    loads = [error + 1.0e-6 * (20 - k) for k in range(20)] + [error] * 40
    outputs = _feed(controller, loads)
    switches = [k for k, o in enumerate(outputs) if o.event is not None]
    assert len(switches) == 1 and switches[0] > 20
    k = switches[0]
    assert outputs[k].event.values == {"basin_error": config.basin_error, "basin_gain": config.basin_gain}
    # the P term grows basin_gain times, the integral term takes up the difference: no force step
    assert outputs[k].proportional == pytest.approx(-config.basin_gain * config.kp * error)
    assert outputs[k].force == pytest.approx(outputs[k - 1].force + TS * config.ki * -error, abs=1e-9)
    assert controller.inside and controller.switch_count == 1
    controller.start_move()
    assert not controller.inside


@pytest.mark.parametrize("case", ["outside", "moving_reference"])
def test_no_switch_outside_the_surface_or_while_the_reference_moves(case):
    config = _config()
    controller = make_controller(config, TS)
    if case == "outside":
        outputs = _feed(controller, [2.0 * config.basin_error] * 60)
    else:
        outputs = _feed(controller, [0.0] * 60, ReferenceSample(0.0, 1.0e-3))
    assert all(o.event is None for o in outputs) and not controller.inside


def test_bad_surface_settings_are_refused_with_the_field():
    assert any("basin_error" in p and "> 0 m" in p for p in _config(basin_error=0.0).problems())
    assert any("basin_gain" in p and "[1, 1000]" in p for p in _config(basin_gain=0.5).problems())


def test_the_presets_surface_is_the_basin_sweeps_radius_at_the_high_gain():
    config = _config()
    high = config.basin_gain * config.kp
    result = basin_sweep("flexible_benchmark", high, target=0.01)
    assert result.errors == default_basin_errors("flexible_benchmark", 0.01)
    assert result.basin_error == pytest.approx(config.basin_error, rel=1e-12)
    assert result.first_outside is not None and result.first_outside > result.basin_error
    # the low gain (below the fold) has no such bound in the swept range
    assert basin_sweep("flexible_benchmark", config.kp, target=0.01,
                       errors=(result.first_outside, 1.0e-3)).first_outside is None


def test_no_start_of_the_sweeps_set_ends_in_a_limit_cycle():
    """The sweep's starts at the Fig. 4.12 step (1, 3, 0.5, 0.2 times it from rest) plus both signs of
    errors around the surface, classified by the sweep machinery with the band as cycle threshold."""
    extra = ";".join(f"{s * e},{s * e}" for e in (1.0e-5, 3.0e-5, 1.0e-4) for s in (1, -1))
    starts = default_initial_conditions(2, 0.01) + parse_initial_conditions(extra, 2)
    # an oscillation wider than the band counts (the sweep's default, 1 % of the step, would pass 100 um)
    result = run_sweep(SweepSpec("flexible_benchmark", "ic_pid", (BENCHMARK.gains("ic_pid")["kc"],), starts,
                                 target=0.01, duration=10.0, cycle_threshold=BENCHMARK.band,
                                 tolerance=BENCHMARK.band))
    assert [p.classification for p in result.points if p.classification in ("limit_cycle", "diverged")] == []


def test_what_the_rest_basin_misses():
    """The documented finding: the radius from rest does not carry over to the state at the switch.

    At 4000 N/m the sweep's radius from rest is 1e-4 m; switching there on the Fig. 4.12 step hunts,
    while the preset's 8000 N/m with its own radius does not (and neither does PID 2500 alone).
    """
    radius = basin_sweep("flexible_benchmark", 4000.0, target=0.01).basin_error
    assert radius is not None
    hunting = simulate(build_scenario("flexible_benchmark", "ic_pid", target=0.01, duration=8.0,
                                      basin_gain=4000.0 / 2500.0, basin_error=radius)).metrics()
    preset = simulate(build_scenario("flexible_benchmark", "ic_pid", target=0.01, duration=8.0)).metrics()
    pid = simulate(build_scenario("flexible_benchmark", "pid", target=0.01, duration=8.0)).metrics()
    assert hunting.limit_cycle and not hunting.settled
    assert preset.settled and not preset.limit_cycle and not pid.limit_cycle


def test_cli_basin_json(capsys):
    assert sweep_cli.main(["--basin", "8000", "--target", "0.01", "--basin-errors", "1e-5,3e-5,1e-4",
                           "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["kc"] == 8000.0 and out["basin_error_m"] == 3.0e-5 and out["first_outside_m"] == 1.0e-4
    with pytest.raises(SystemExit):
        sweep_cli.main(["--basin", "8000", "--strategy", "switched"])
    assert "--strategy" in capsys.readouterr().err


def test_a_preset_that_does_not_offer_ic_pid_refuses_it_with_the_reason():
    from rclpy.parameter import Parameter
    import rclpy
    from stage_control.nodes import controller_node
    rclpy.init(args=["test", "--ros-args", "-p", "preset:=nano_stage"])
    try:
        node = controller_node.ControllerNode()
        try:
            before = dict(node.values)
            result = node.set_parameters_atomically([Parameter("setpoint", value=1.0e-6),
                                                     Parameter("strategy", value="ic_pid")])
            assert not result.successful
            assert "not offered on preset 'nano_stage'" in result.reason and "basin sweep" in result.reason
            assert node.values == before and node.goal is None
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown()


def test_an_ic_pid_move_through_the_nodes_settles_as_in_process():
    """A 0.1 mm step: ic_pid switches mid-move (at 0.64 s) and settles; lockstep equals the kernel."""
    from stage_control.nodes.client import StageClient
    scenario = build_scenario("flexible_benchmark", "ic_pid", target=1.0e-4)
    mark = domains_held()
    domain = fresh_domain()
    process = start_composed(domain, config="flexible_benchmark")
    probe = RosProbe(domain, "ic_pid_probe")
    try:
        client = StageClient(probe.node, executor=probe.executor)
        assert client.wait_for_server(60.0), "the stage did not come up"
        # the node's own defaults for ic_pid are the preset's: only the strategy is sent
        answer = client.request_move(scenario.target, strategy="ic_pid", reference="step", goal_timeout=5.0)
        assert answer.accepted, answer.reason
        result = client.wait_result(answer.goal_id, 300.0)
    finally:
        probe.close()
        stop(process)
        release_domains(mark)
    assert result is not None and result["code"] == interface.SUCCEEDED, result
    trace = simulate(dataclasses.replace(scenario, duration=result["end_time_s"]))
    assert result["settling_time_s"] == pytest.approx(trace.metrics().settling_time_s, abs=1e-9)
    assert [e.kind for e in trace.events] == ["switch"] and 0.0 < trace.events[0].time < result["settling_time_s"]


def test_both_gains_lie_in_the_linear_stability_range():
    """(4.13): the friction-free loop is stable at the low gain and at basin_gain times it."""
    from stage_control.design.stability import preset_gain_range
    config = _config()
    linear = preset_gain_range(BENCHMARK, "pid")
    assert linear.contains(config.kp) and linear.contains(config.basin_gain * config.kp)
