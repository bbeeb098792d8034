"""PD-to-PID switching (4.20) on the nano stages, where |F_int| has no peak in stick (issue 23).

In process: the plateau test of (4.20b) on hand-made readings; every strategy that
integrates settles the presets' 1 um step, switched no later than PID where PID
settles; 1-10 mm moves of every such strategy settle on nano_stage (test_every_preset runs
every strategy of every preset through the nodes).  Through a composed lockstep stage: a
switched move that cannot switch says why on ``move/feedback`` and ``/diagnostics``, and a
strategy a preset does not offer is refused with the reason.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
from pathlib import Path

import pytest

from ros_helpers import RosProbe, domains_held, fresh_domain, release_domains, start_composed, stop
from stage_control import interface
from stage_control.controllers import ControllerConfig, Measurement, ReferenceSample, make_controller
from stage_control.simulation import build_scenario, simulate
from stage_sim.presets import PRESETS

ROOT = Path(__file__).resolve().parents[1]
NANO = ("nano_stage", "nano_stage_fig38")
#: the strategies with an integrator; PD leaves an error by design, and PID on nano_stage hunts
#: past 120 s on its 1 um step (test_thesis_results), so PID is held to it on fig38 only
SETTLING = {"nano_stage": ("reset_pid", "damped_reset", "switched"),
            "nano_stage_fig38": ("pid", "reset_pid", "damped_reset", "switched")}


def _config(**changes) -> ControllerConfig:
    gains = dict(PRESETS["nano_stage"].gains("switched"))
    return ControllerConfig(strategy="switched", **{**gains, **changes})


def _run(controller, samples, load=0.0, motor=0.0, reference=ReferenceSample(1.0e-6)):
    """Feed ``samples`` still readings; returns the sample of the switch (or None)."""
    for k in range(samples):
        output = controller.update(Measurement(k * controller.sample_time, load, motor), reference)
        if output.event is not None and output.event.kind == "switch":
            return k
    return None


def test_a_still_stage_switches_after_the_hold_and_says_what_it_waits_for_before():
    config = _config()
    controller = make_controller(config, 1.0e-3)
    hold = math.ceil(config.switch_hold_time / 1.0e-3)
    # PD force 25 N against F_s = 10 N: a plateau, but above F_s (4.20c)
    assert _run(controller, 3 * hold) is None
    assert controller.missing_condition == "4.20c"
    assert controller.switch_wait(0.1)["switch_missing"].startswith("4.20c")
    # below F_s: the plateau switches once the hold has passed, counted from the third
    # sample (F_int from the motor acceleration needs three readings)
    controller = make_controller(config.with_changes(friction_level=30.0), 1.0e-3)
    k = _run(controller, 3 * hold)
    assert k is not None and hold <= k <= hold + 3
    assert controller.mode == "pid" and controller.switch_wait(1.0) is None


def test_a_moving_reference_or_a_moving_motor_holds_the_plateau_switch_back():
    config = _config(friction_level=30.0)
    controller = make_controller(config, 1.0e-3)
    hold = math.ceil(config.switch_hold_time / 1.0e-3)
    assert _run(controller, 3 * hold, reference=ReferenceSample(1.0e-6, 1.0e-3)) is None
    assert controller.missing_condition == "4.20b"
    # a motor count every few samples: m1 x1'' jumps by about 17 N, far beyond the tolerance
    controller = make_controller(config, 1.0e-3)
    for k in range(3 * hold):
        motor = 1.0e-7 * (k // 4)
        output = controller.update(Measurement(k * 1.0e-3, 0.0, motor), ReferenceSample(1.0e-6))
        assert output.event is None
    assert controller.mode == "pd"


@pytest.mark.parametrize("preset", NANO)
def test_every_integrating_strategy_settles_the_1_um_step_and_switched_keeps_up_with_pid(preset):
    times = {}
    for strategy in SETTLING[preset]:
        metrics = simulate(build_scenario(preset, strategy)).metrics()
        assert metrics.settled, (preset, strategy)
        times[strategy] = metrics.settling_time_s
    pid = simulate(build_scenario(preset, "pid")).metrics()
    # on nano_stage PID does not settle within the preset's 120 s (Sec. 3.5: it hunts)
    assert not pid.settled or times["switched"] <= pid.settling_time_s, times


def test_the_switch_on_nano_stage_comes_in_stick_with_the_pd_force_below_friction():
    trace = simulate(build_scenario("nano_stage", "switched", duration=2.0))
    switches = [event for event in trace.events if event.kind == "switch"]
    assert len(switches) == 1
    config, sample_time = trace.scenario.controller, trace.scenario.sample_time
    k = int(round(switches[0].time / sample_time))
    hold = math.ceil(config.switch_hold_time / sample_time)
    load = trace.measured_load[k - hold:k + 1]
    error = load[-1] - trace.scenario.target
    # the carriage stood within the tolerance over pd_kp over the hold, and the force it held,
    # PD's own, is below the friction level: a rest point PD cannot leave
    assert load.max() - load.min() <= config.switch_force_tolerance / config.pd_kp
    assert abs(config.pd_kp * error) < config.friction_level
    assert trace.modes[k - 1] == "pd" and all(mode == "pid" for mode in trace.modes[k:])


@pytest.mark.parametrize("target", (1.0e-3, 4.6e-3, -1.0e-2))
def test_long_moves_of_every_integrating_strategy_settle_and_switched_keeps_up_with_pid(target):
    times = {}
    for strategy in ("pid", "reset_pid", "damped_reset", "switched"):
        scenario = build_scenario("nano_stage", strategy, target=target, duration=1.0)
        reference = dataclasses.replace(scenario, reference_kind="fourth_order").reference()
        scenario = dataclasses.replace(scenario, reference_kind="fourth_order",
                                       duration=reference.end_time + 15.0)
        metrics = simulate(scenario).metrics()
        assert metrics.settled, (strategy, target)
        times[strategy] = metrics.settling_time_s
    assert times["switched"] <= times["pid"], times


# -- through the nodes ---------------------------------------------------------------------

@contextlib.contextmanager
def _stage(preset):
    """A composed lockstep stage of ``preset`` and a client with the diagnostics it hears."""
    from diagnostic_msgs.msg import DiagnosticArray
    from stage_control.nodes.client import StageClient
    mark = domains_held()
    domain = fresh_domain()
    process = start_composed(domain, config=preset)
    probe = RosProbe(domain, "switched_nano_probe")
    diagnostics = []
    probe.node.create_subscription(DiagnosticArray, "/diagnostics",
                                   lambda message: diagnostics.extend(message.status), 10)
    client = StageClient(probe.node, executor=probe.executor)
    try:
        assert client.wait_for_server(60.0), "the stage did not come up"
        yield client, diagnostics
    finally:
        probe.close()
        stop(process)
        release_domains(mark)


def test_a_switch_that_cannot_come_is_reported_on_feedback_and_diagnostics():
    with _stage("nano_stage") as (client, diagnostics):
        # a friction level of 0.01 N, below any force PD sticks with but within 0.4 nm of the
        # target: (4.20c) never holds
        answer = client.request_move(1.0e-6, strategy="switched", friction_level=0.01,
                                     goal_timeout=3600.0)
        assert answer.accepted, answer.reason

        def waiting(status):
            values = {value.key: value.value for value in status.values}
            return (status.name.endswith("controller")
                    and values.get("switch_missing", "").startswith("4.20c"))
        try:
            assert client.spin_until(lambda: any(waiting(s) for s in diagnostics), 60.0), diagnostics[-3:]
            reports = [f for f in client.feedback if f["goal_id"] == answer.goal_id and "switch_wait_s" in f]
            assert reports[-1]["switch_missing"].startswith("4.20c"), reports[-1]
            assert reports[-1]["switch_wait_s"] > reports[0]["switch_wait_s"]
            assert "4.20c" in next(s for s in diagnostics if waiting(s)).message
        finally:
            assert client.cancel()[0]
        assert client.wait_result(answer.goal_id, 30.0)["code"] == interface.CANCELED


def test_a_strategy_the_preset_does_not_offer_is_refused_with_the_reason():
    from stage_control.nodes import controller_node
    import rclpy
    rclpy.init(args=["test", "--ros-args", "-p", "preset:=single_mass"])
    try:
        node = controller_node.ControllerNode()
        try:
            from rclpy.parameter import Parameter
            before = dict(node.values)
            result = node.set_parameters_atomically([Parameter("setpoint", value=0.1),
                                                     Parameter("strategy", value="switched")])
            assert not result.successful
            assert "not offered on preset 'single_mass'" in result.reason
            assert "internal force" in result.reason
            assert node.values == before and node.goal is None
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown()


def test_the_mixed_soaks_moves_each_settle_in_process():
    """bench/soak.py --mix: its first 20 moves (seed 1), each as a step of the same length from
    rest with the same strategy and reference (the soak itself runs them one after the other)."""
    import sys
    sys.path.insert(0, str(ROOT / "bench"))
    from soak import MIX_TIMEOUT_S, mix_moves
    start = PRESETS["nano_stage"].start
    moves = mix_moves(1, 20, start, PRESETS["nano_stage"].travel)
    previous = start
    for strategy, target in moves:
        scenario = dataclasses.replace(build_scenario("nano_stage", strategy, target=start + target - previous),
                                       reference_kind="fourth_order")
        # within 15 s of the reference's end, well inside the soak's goal timeout
        duration = min(scenario.reference().end_time + 15.0, MIX_TIMEOUT_S)
        metrics = simulate(dataclasses.replace(scenario, duration=duration)).metrics()
        assert metrics.settled, (strategy, target - previous)
        previous = target
