"""Force limits, finite commands, divergence faults and the one validation gate of the controller.

The first part checks the pure core (config ranges, the finite-command rule of
pid.py, stage_control/safety.py, the presets' force limits) against numbers
worked out here.  The second part drives a live lockstep nano stage (plant and two
encoders composed in one process, the controller in its own, so that the test's readings
reach it; on their own domain) the way a user or a hostile publisher would, and watches the
topics.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ros_helpers import RosProbe, fresh_domain, start, start_composed, stop
from stage_control import interface
from stage_control.controllers import ControllerConfig, Measurement, ReferenceSample, make_controller
from stage_control.controllers.config import RANGES
from stage_control.safety import DivergenceMonitor, SafetyLimits
from stage_control.simulation import build_scenario, simulate
from stage_sim.presets import PRESETS

NS = "/stage"
SATURATION_TIMEOUT = 0.2  # s of stage time, for the live stage


# -- the pure core -------------------------------------------------------------------------------
def test_every_numeric_field_has_a_finite_range_and_its_largest_gains_give_a_finite_command():
    for name, field_range in RANGES.items():
        assert math.isfinite(field_range.low) and math.isfinite(field_range.high), name
    largest = {name: RANGES[name].high for name in ("kp", "ki", "kd", "kd_motor")}
    config = ControllerConfig(strategy="damped_reset", output_limit=RANGES["output_limit"].high,
                              **largest)
    assert config.problems() == []
    controller = make_controller(config, 1.0e-6)  # smallest sample time: largest velocities
    for k, position in enumerate((0.0, 2.0, -2.0, 2.0)):  # 2 m errors, 4e6 m/s velocities
        output = controller.update(Measurement(k * 1e-6, position, -position), ReferenceSample(0.0))
        assert math.isfinite(output.force) and abs(output.force) <= config.output_limit
        assert not output.fault


@pytest.mark.parametrize("name, value", [("kp", 1.0e308), ("ki", math.inf), ("kd", 1.0e10),
                                         ("eta2", 1.0e300), ("output_limit", math.nan)])
def test_gains_beyond_their_bound_are_refused_naming_field_and_range(name, value):
    problems = ControllerConfig(**{name: value}).problems()
    assert problems and problems[0].startswith(f"{name}=")
    assert f"{RANGES[name].high:g}" in problems[0]


def test_a_non_finite_unsaturated_output_gives_zero_newton_and_a_fault():
    controller = make_controller(ControllerConfig(strategy="pid", kp=1.0e12, output_limit=100.0), 1e-3)
    controller.update(Measurement(0.0, 0.0), ReferenceSample(0.0))
    before = controller.integral
    # kp e = 1e12 * 1e300 overflows to inf: not +100 N, not NaN, but 0 N and a fault
    output = controller.update(Measurement(1e-3, 1.0e300), ReferenceSample(0.0))
    assert output.force == 0.0
    assert "non-finite command" in output.fault
    assert controller.integral == before


def test_monitor_names_each_divergence_class():
    monitor = DivergenceMonitor(SafetyLimits(0.0, 0.04, margin=1e-3, saturation_timeout=0.5))
    assert monitor.check(0.0, 0.02, math.nan, 5.0, False) == ""  # no motor reading: fine
    assert monitor.check(0.0, 0.0409, 0.0, 5.0, False) == ""      # inside the margin
    assert "outside the travel" in monitor.check(0.0, 0.0411, 0.0, 5.0, False)
    assert "outside the travel" in monitor.check(0.0, 0.0, -0.0011, 5.0, False)
    assert "non-finite carriage" in monitor.check(0.0, math.inf, 0.0, 5.0, False)
    assert "non-finite motor" in monitor.check(0.0, 0.0, -math.inf, 5.0, False)
    assert "non-finite command" in monitor.check(0.0, 0.0, 0.0, math.nan, False)
    # saturated from t = 1.0 s: a fault only once more than 0.5 s have passed without a break
    times = np.round(np.arange(1.0, 1.7, 0.1), 12)
    faults = [monitor.check(t, 0.0, 0.0, 9.0, True) for t in times]
    assert faults[:6] == [""] * 6 and "saturated" in faults[6]
    monitor.reset()
    assert monitor.check(2.0, 0.0, 0.0, 9.0, True) == ""
    assert monitor.check(2.4, 0.0, 0.0, 9.0, False) == ""  # a break restarts the clock
    assert monitor.check(2.8, 0.0, 0.0, 9.0, True) == ""
    with pytest.raises(ValueError, match="saturation_timeout"):
        DivergenceMonitor(SafetyLimits(0.0, 1.0, saturation_timeout=math.inf))


def test_a_move_confines_the_carriage_to_its_span_widened_by_the_excursion_limit():
    monitor = DivergenceMonitor(SafetyLimits(0.0, 0.04, margin=1e-3, saturation_timeout=0.5,
                                             excursion_limit=1e-4))
    assert monitor.check(0.0, 0.03, math.nan, 5.0, False) == ""   # no move yet: the travel only
    monitor.confine_to(0.011, 0.010, math.nan)                 # a 1 mm step back, no reading yet
    assert monitor.move_span == (0.010, 0.011)
    for carriage in (0.011, 0.0100, 0.0111 - 1e-9, 0.0099 + 1e-9):   # a step's whole error is inside
        assert monitor.check(0.0, carriage, math.nan, 5.0, False) == "", carriage
    # the motor side runs ahead by the spring's deflection: only the travel holds for it
    assert monitor.check(0.0, 0.0105, 0.0112, 5.0, False) == ""
    assert "motor reading 0.0412 m outside the travel" in monitor.check(0.0, 0.0105, 0.0412, 5.0, False)
    for carriage in (0.0111 + 1e-9, 0.0099 - 1e-9):
        fault = monitor.check(0.0, carriage, math.nan, 5.0, False)
        assert fault == (f"carriage reading {carriage!r} m more than excursion_limit 0.0001 m "
                         "outside [0.01, 0.011] m, the span of the latest move or hold: command "
                         "set to 0 N"), fault
    # the block scan of the servo records finds the same first sample
    carriage = np.array([0.0105, 0.0110, 0.01112, 0.0105])
    args = (np.arange(4) * 1e-3, carriage, np.full(4, math.nan), np.full(4, 5.0), np.zeros(4, bool))
    assert monitor.first_divergence(*args) == 2
    assert monitor.first_divergence(*(a[:2] for a in args)) == 2   # none in the first two
    # a move that starts with the carriage elsewhere (a step preempted on the way) covers it
    monitor.confine_to(0.015, 0.010, 0.008)
    assert monitor.move_span == (0.008, 0.015)
    assert monitor.check(0.0, 0.008, math.nan, 5.0, False) == ""
    assert monitor.first_divergence(*args) == 4
    # an experiment lifts the span, a fault (reset) too; the travel stays
    monitor.release()
    assert monitor.check(0.0, 0.03, math.nan, 5.0, False) == ""
    monitor.confine_to(0.0, 1e-6)
    monitor.reset()
    assert monitor.move_span is None and monitor.check(0.0, 0.03, math.nan, 5.0, False) == ""
    # 0 (the default): nothing is confined
    unconfined = DivergenceMonitor(SafetyLimits(0.0, 0.04))
    unconfined.confine_to(0.0, 1e-6)
    assert unconfined.move_span is None and unconfined.check(0.0, 0.03, math.nan, 5.0, False) == ""
    for bad in (-1e-6, 1.5, math.inf, math.nan):
        with pytest.raises(ValueError, match=r"excursion_limit=.* \[0, 1\] m"):
            DivergenceMonitor(SafetyLimits(0.0, 0.04, excursion_limit=bad))


def test_every_preset_has_a_force_limit_with_anti_windup():
    for preset in PRESETS.values():
        for strategy in preset.strategy_gains:
            if strategy == "common":
                continue
            gains = preset.gains(strategy)
            assert 0.0 < gains["output_limit"] < math.inf, (preset.name, strategy)
            assert gains["antiwindup"] != "none", (preset.name, strategy)
        assert "force_limit" in preset.sources, preset.name
    # nano: u = I K_T / i with I K_T = 15 mN m and i = 0.5 mm / (2 pi) (Table A.1)
    assert PRESETS["nano_stage"].gains("pid")["output_limit"] == pytest.approx(
        0.015 / (5.0e-4 / (2.0 * math.pi)))


def test_the_nano_move_settles_as_without_a_limit():
    limited = build_scenario("nano_stage", "reset_pid", alpha=1.0, duration=3.0)
    unlimited = dataclasses.replace(limited, controller=limited.controller.with_changes(
        output_limit=math.inf, antiwindup="none"))
    with_limit, without = simulate(limited), simulate(unlimited)
    assert np.array_equal(with_limit.positions, without.positions)  # the limit never binds
    assert with_limit.metrics().settling_time_s == without.metrics().settling_time_s < 3.0
    assert np.max(np.abs(with_limit.force)) < limited.controller.output_limit


def test_a_long_step_stays_within_the_limit_and_settles():
    scenario = build_scenario("nano_stage", "reset_pid", alpha=1.0, target=0.013, duration=6.0,
                              band=1e-6)
    trace = simulate(scenario)
    limit = scenario.controller.output_limit
    assert np.all(np.isfinite(trace.force)) and np.max(np.abs(trace.force)) <= limit
    assert np.max(np.abs(trace.force)) == limit  # it does saturate on the way
    # the saturated stage runs at about limit / d_f1 (back-EMF damping 20000 N s/m, Table 2.3)
    velocity = np.max(trace.velocities[:, 1])
    assert velocity == pytest.approx((limit - 10.0) / 20000.0, rel=0.05)
    assert abs(trace.measured_load[-1] - 0.013) < 1e-6


# -- the live stage --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def stage():
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import WrenchStamped
    from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParametersAtomically
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String
    from std_srvs.srv import SetBool
    from stage_control.nodes.client import StageClient
    from stage_control.nodes import bringup
    domain = fresh_domain()
    # the controller in a process of its own: the tests feed it readings of their own, and a
    # controller composed with its encoders takes readings only from them (nodes/in_process.py)
    extra = ["-p", f"saturation_timeout:={SATURATION_TIMEOUT}"]
    container = start_composed(domain, extra=extra, names=[
        interface.PLANT_NODE, interface.MOTOR_ENCODER_NODE, interface.CARRIAGE_ENCODER_NODE])
    controller_process = start(bringup.node_command(
        dict(bringup.NODES)[interface.CONTROLLER_NODE], NS, bringup.resolve_config("nano_stage"),
        extra), domain)
    probe = RosProbe(domain, "safety_probe")
    node, qos = probe.node, interface.stream_qos()
    seen = {"commands": [], "command_times": [], "states": [], "diagnostics": [], "goals": []}

    def on_command(message):
        seen["commands"].append(message.wrench.force.x)
        seen["command_times"].append(message.header.stamp.sec + message.header.stamp.nanosec * 1e-9)

    node.create_subscription(WrenchStamped, f"{NS}/{interface.COMMAND}", on_command, qos)
    node.create_subscription(Float64MultiArray, f"{NS}/{interface.CONTROLLER_STATE}",
                             lambda m: seen["states"].append(list(m.data)), qos)
    node.create_subscription(String, f"{NS}/{interface.GOAL}",
                             lambda m: seen["goals"].append(__import__("json").loads(m.data)),
                             interface.latched_qos())

    def on_diagnostics(message):
        for status in message.status:
            if status.name == f"{NS}/{interface.CONTROLLER_NODE}":
                seen["diagnostics"].append(status)

    node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS, on_diagnostics, 10)
    controller = f"{NS}/{interface.CONTROLLER_NODE}"
    stage = {
        "probe": probe, "container": container, "controller": controller_process, "seen": seen,
        "client": StageClient(node, executor=probe.executor),
        "get": node.create_client(GetParameters, f"{controller}/get_parameters"),
        "set": node.create_client(SetParametersAtomically, f"{controller}/set_parameters_atomically"),
        "describe": node.create_client(DescribeParameters, f"{controller}/describe_parameters"),
        "pause": node.create_client(SetBool, f"{NS}/{interface.PLANT_PAUSE}"),
        "carriage": node.create_publisher(JointState, f"{NS}/{interface.CARRIAGE_ENCODER}", qos),
    }
    try:
        assert stage["client"].wait_for_server(30.0), "controller not up"
        assert probe.spin_until(lambda: stage["pause"].service_is_ready(), 30.0)
        yield stage
    finally:
        probe.close()
        stop(controller_process)
        stop(container)


def _call(stage, client, request, timeout=10.0):
    future = client.call_async(request)
    assert stage["probe"].spin_until(future.done, timeout), "no answer"
    return future.result()


def _parameters(stage, names) -> dict:
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python
    answer = _call(stage, stage["get"], GetParameters.Request(names=list(names)))
    return {name: parameter_value_to_python(v) for name, v in zip(names, answer.values)}


def _set(stage, **values):
    from rcl_interfaces.srv import SetParametersAtomically
    from rclpy.parameter import Parameter
    request = SetParametersAtomically.Request(
        parameters=[Parameter(n, value=v).to_parameter_msg() for n, v in values.items()])
    return _call(stage, stage["set"], request).result


def _controller_alive(stage) -> bool:
    return stage["controller"].poll() is None and stage["container"].poll() is None


def _diagnostic_value(status, key):
    return next((kv.value for kv in status.values if kv.key == key), None)


def _pause(stage, paused: bool) -> None:
    from std_srvs.srv import SetBool
    assert _call(stage, stage["pause"], SetBool.Request(data=paused)).success


def _quiet(stage, still_s=0.3, timeout=5.0) -> None:
    """Wait until the controller has published no new state for ``still_s`` s (a paused plant)."""
    import time
    states, last = stage["seen"]["states"], [len(stage["seen"]["states"]), time.monotonic()]

    def still():
        if len(states) != last[0]:
            last[:] = [len(states), time.monotonic()]
        return time.monotonic() - last[1] >= still_s
    assert stage["probe"].spin_until(still, timeout), "the controller still runs while paused"


def _settle_at(stage, target=0.0):
    _, result = _move(stage, target, strategy="reset_pid", alpha=1.0, dwell=0.5, goal_timeout=10.0)
    assert result["code"] in (interface.SUCCEEDED, interface.TIMEOUT), result


def _move(stage, target, **settings):
    client = stage["client"]
    answer = client.request_move(target, **settings)
    assert answer.accepted and answer.goal_id is not None, answer.reason
    result = client.wait_result(answer.goal_id, 60.0)
    assert result is not None, f"no result for goal {answer.goal_id}"
    return answer.goal_id, result


MOVE_NAMES = ("setpoint", "band", "dwell", "goal_timeout", "kp", "ki", "output_limit", "strategy")


@pytest.mark.parametrize("name, value, low, high", [
    ("band", math.inf, 1e-12, 1e-3),
    ("band", 1.0e308, 1e-12, 1e-3),
    ("band", 2.0e-3, 1e-12, 1e-3),
    ("dwell", math.inf, 0.0, 3600.0),
    ("goal_timeout", math.inf, 1e-3, 3600.0),
    ("goal_timeout", 1.0e9, 1e-3, 3600.0),
    ("kp", 1.0e308, 0.0, 1e12),
    ("output_limit", math.inf, 0.0, PRESETS["nano_stage"].force_limit),   # the ceiling
    ("velocity_limit", 1.0e-300, 1e-9, 10.0),
])
def test_move_settings_outside_their_range_are_refused_and_change_nothing(stage, name, value, low,
                                                                          high):
    before = _parameters(stage, MOVE_NAMES)
    answer = stage["client"].request_move(1.0e-6, **{name: value})
    assert not answer.accepted
    # rclpy's descriptor check ("Min: 1e-12, Max: 0.001") or the gate's ("[1e-12, 0.001] m")
    assert name in answer.reason, answer.reason
    assert any(f"{low!r}, Max: {high!r}" in answer.reason or f"{low:g}, {high:g}]" in answer.reason
               for low, high in [(low, high)]), answer.reason
    assert _parameters(stage, MOVE_NAMES) == before
    assert _controller_alive(stage)


def test_describe_shows_the_ranges(stage):
    from rcl_interfaces.srv import DescribeParameters
    names = ["kp", "band", "goal_timeout", "output_limit", "saturation_timeout"]
    answer = _call(stage, stage["describe"], DescribeParameters.Request(names=names))
    ranges = {d.name: (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value)
              for d in answer.descriptors}
    assert ranges == {"kp": (0.0, 1e12), "band": (1e-12, 1e-3), "goal_timeout": (1e-3, 3600.0),
                      "output_limit": (0.0, PRESETS["nano_stage"].force_limit),   # the ceiling
                      "saturation_timeout": (1e-3, 3600.0)}


def test_a_pending_goal_keeps_its_settings_and_move_goal_announces_what_runs(stage):
    client = stage["client"]
    _settle_at(stage)
    first = client.request_move(2.0e-6, strategy="reset_pid", alpha=1.0, dwell=100.0,
                                goal_timeout=200.0)
    assert first.accepted and first.goal_id is not None, first.reason
    assert client.spin_until(lambda: any(f["goal_id"] == first.goal_id for f in client.feedback), 20)
    _pause(stage, True)  # no new sample: the next goal stays pending
    try:
        _quiet(stage)  # readings the plant sent before the pause still reach the controller
        second = client.request_move(3.0e-6, strategy="reset_pid", alpha=0.5, kp=1.0e7,
                                     dwell=100.0, goal_timeout=200.0, timeout=2.0)
        assert second.accepted and second.goal_id is None  # pending: not announced yet
        refused = _set(stage, kp=2.0e7, strategy="pid")
        assert not refused.successful
        assert "kp" in refused.reason and "waiting for its first sample" in refused.reason
        assert _parameters(stage, ["kp", "strategy", "alpha"]) == {
            "kp": 1.0e7, "strategy": "reset_pid", "alpha": 0.5}
    finally:
        _pause(stage, False)
    goals = stage["seen"]["goals"]
    assert stage["probe"].spin_until(lambda: goals and goals[-1]["setpoint_m"] == 3.0e-6, 10.0)
    announced = goals[-1]["controller"]
    assert (announced["kp"], announced["strategy"], announced["alpha"]) == (1.0e7, "reset_pid", 0.5)
    assert client.cancel()[0]


def _faulted_state_and_zero_force(stage, since_state: int, since_command: int) -> None:
    seen, faulted = stage["seen"], interface.PHASES.index("faulted")
    phase, force = interface.state_index("phase"), interface.state_index("force")
    assert stage["probe"].spin_until(
        lambda: any(s[phase] == faulted for s in seen["states"][since_state:]), 10.0)
    first = next(s for s in seen["states"][since_state:] if s[phase] == faulted)
    assert first[force] == 0.0
    assert seen["commands"][since_command:] and seen["commands"][-1] == 0.0


def _diagnostics_error(stage, words: str):
    from diagnostic_msgs.msg import DiagnosticStatus
    count = len(stage["seen"]["diagnostics"])
    assert stage["probe"].spin_until(lambda: any(
        s.level == DiagnosticStatus.ERROR and words in s.message
        for s in stage["seen"]["diagnostics"][count:]), 5.0)


def _clear_fault(stage, words: str) -> None:
    client = stage["client"]
    refused = client.request_move(1.0e-6)
    assert not refused.accepted and "faulted" in refused.reason, refused.reason
    ok, message = client.cancel()
    assert ok and "fault cleared" in message and words in message, message


def test_saturation_longer_than_the_timeout_is_a_fault_with_zero_newton(stage):
    _settle_at(stage)
    seen = stage["seen"]
    states, commands = len(seen["states"]), len(seen["commands"])
    # 5 N cannot break the 10 N static friction: the command sits at the limit
    goal_id, result = _move(stage, 1.0e-4, output_limit=5.0, dwell=100.0, goal_timeout=200.0)
    assert result["code"] == interface.FAULT and "saturated" in result["message"], result
    duration = result["end_time_s"] - result["start_time_s"]
    assert SATURATION_TIMEOUT < duration <= SATURATION_TIMEOUT + 2.5e-3  # + the sample it is seen
    _faulted_state_and_zero_force(stage, states, commands)
    # the goal's own commands: the last ones of the move before may arrive after the snapshot
    forces = [f for f, t in zip(seen["commands"][commands:], seen["command_times"][commands:])
              if t >= result["start_time_s"] - 1e-9]
    assert max(abs(f) for f in forces) == 5.0 and all(math.isfinite(f) for f in forces)
    _diagnostics_error(stage, "saturated")
    _clear_fault(stage, "saturated")
    _move(stage, 0.0, output_limit=188.0, goal_timeout=10.0)


@pytest.mark.parametrize("forged, words", [
    (0.5, "carriage reading 0.5 m outside the travel"),   # 46 cm beyond the 4 cm travel
    # inside the travel, 0.6 mm past the move's span: nano_stage.yaml's excursion_limit is 0.1 mm
    (6.0e-4, "carriage reading 0.0006 m more than excursion_limit 0.0001 m outside ["),
])
def test_a_reading_outside_the_travel_or_far_beyond_the_move_is_a_fault_with_zero_newton(
        stage, forged, words):
    from sensor_msgs.msg import JointState
    client, seen = stage["client"], stage["seen"]
    _settle_at(stage)
    answer = client.request_move(1.0e-6, dwell=100.0, goal_timeout=200.0)
    assert answer.accepted and answer.goal_id is not None
    assert client.spin_until(lambda: any(f["goal_id"] == answer.goal_id for f in client.feedback), 20)
    publisher = stage["carriage"]
    assert stage["probe"].spin_until(lambda: publisher.get_subscription_count() >= 1, 10.0)
    _pause(stage, True)
    try:
        from stage_control.nodes.base import stamp
        time_index = interface.state_index("time")
        assert stage["probe"].spin_until(lambda: seen["states"], 5.0)
        _quiet(stage)  # take what is still queued
        states, commands = len(seen["states"]), len(seen["commands"])
        last = round(seen["states"][-1][time_index] / 1e-3)
        for k in range(last + 1, last + 20):  # the first one past the controller's last sample counts
            reading = JointState(name=["carriage"], position=[forged])
            reading.header.stamp = stamp(k * 1e-3)
            publisher.publish(reading)
        result = client.wait_result(answer.goal_id, 10.0)
        assert result is not None and result["code"] == interface.FAULT, result
        assert words in result["message"], result
        _faulted_state_and_zero_force(stage, states, commands)
    finally:
        _pause(stage, False)
    _diagnostics_error(stage, words)
    _clear_fault(stage, words)


def test_malformed_readings_are_dropped_counted_and_the_loop_goes_on(stage):
    from sensor_msgs.msg import JointState
    from builtin_interfaces.msg import Time
    _settle_at(stage)
    bad = [JointState(name=["carriage"], position=[]),
           JointState(name=["carriage"], position=[1e-6, 2e-6]),
           JointState(name=["motor"], position=[1e-6]),
           JointState(name=["carriage"], position=[1e-6]),    # stamped 68 years ahead, below
           JointState(name=["carriage"], position=[1e-6])]    # nanoseconds beyond a second
    bad[3].header.stamp = Time(sec=2**31 - 1, nanosec=0)
    bad[4].header.stamp = Time(sec=1, nanosec=2_000_000_000)
    # and bytes that are no JointState (the controller reads its readings from the raw CDR)
    from rclpy.serialization import serialize_message
    whole = serialize_message(JointState(name=["carriage"], position=[1e-6]))
    bad += [whole[:20], b"\x00\x01\x00\x00", whole[:12] + b"\xff" * 4 + whole[16:]]
    publisher = stage["carriage"]
    assert stage["probe"].spin_until(lambda: publisher.get_subscription_count() >= 1, 10.0)
    for message in bad:
        publisher.publish(message)
    diagnostics = stage["seen"]["diagnostics"]
    assert stage["probe"].spin_until(lambda: diagnostics and int(
        _diagnostic_value(diagnostics[-1], "dropped_carriage_reading") or 0) >= len(bad), 10.0)
    assert _controller_alive(stage)
    # the loop still runs: a move after the garbage settles as usual
    _, result = _move(stage, 1.0e-6, strategy="reset_pid", alpha=1.0, dwell=0.5, goal_timeout=10.0)
    assert result["code"] == interface.SUCCEEDED, result
