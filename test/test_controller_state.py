"""No setting leaves a trace in the controller's state, and no request lifts the force ceiling.

In process (issue 22.1): :class:`stage_control.safety.GuardedController`, the
object the controller node runs every sample through, on the nano stage's plant
(Moreau stepper and encoders, as the plant and encoder nodes run them).  A
property test draws any sequence of move requests with settings anywhere in
their ranges (extremes included; a request the gate refuses changes nothing, as
in the node), runs each for a while, then cancels and asks for a move with the
preset's settings: it must SUCCEED.

Through real nodes (one composed lockstep stage for the module): the issue's
commands (back-calculation with ``tracking_time=5e-324``), then the force
ceiling (``output_limit`` above ``force_limit`` refused, ``force_limit`` read-only,
extreme gains never command more than the ceiling).
"""
from __future__ import annotations

import math
import re
import subprocess

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from ros_helpers import (RosProbe, bin_path, fresh_domain, ros_env, start_composed, stop,
                         wait_until)
from stage_control import interface
from stage_control.controllers import ControllerConfig, Measurement, ReferenceSample
from stage_control.controllers.config import ANTIWINDUP, RANGES
from stage_control.goal import MoveGoal
from stage_control.reference import make_reference
from stage_control.safety import GuardedController, SafetyLimits
from stage_control.simulation import build_scenario
from stage_sim.encoder import Encoder
from stage_sim.integrator import MoreauStepper
from stage_sim.presets import get_preset

PRESET = get_preset("nano_stage")
NS = "/stage"
#: the default move of the property: the preset's settings, 1 um, settled within this (s)
DEFAULT_MOVE_LIMIT_S = 15.0
#: stage time (s) a faulted or saturated stage may take to fault in the live stage
SATURATION_TIMEOUT = 0.2


class InProcessStage:
    """The nano stage's plant and encoders with the node's controller rules, sample by sample."""

    def __init__(self) -> None:
        self.ts = PRESET.sample_time
        self.stepper = MoreauStepper(PRESET.plant, self.ts / PRESET.substeps)
        self.stepper.reset([PRESET.start] * PRESET.plant.dof)
        self.encoders = (Encoder(PRESET.motor_encoder), Encoder(PRESET.load_encoder))
        self.default = build_scenario("nano_stage").controller.with_changes(
            output_limit=PRESET.force_limit)
        self.guarded = GuardedController(self.default, self.ts, SafetyLimits(
            *PRESET.travel, saturation_timeout=SATURATION_TIMEOUT))
        self.k = 0
        self.goal: MoveGoal | None = None

    def readings(self) -> tuple[float, float]:
        motor, carriage = (encoder.measure(x) for encoder, x in
                           zip(self.encoders, self.stepper.state.positions))
        return carriage, motor

    def move(self, config: ControllerConfig, target: float) -> None:
        """A move request the gate accepted: preempts the running goal."""
        carriage, _ = self.readings()
        self.guarded.prepare(config)
        time = self.k * self.ts
        self.goal = MoveGoal(1, target, carriage, config.strategy,
                             make_reference("step", carriage, target, start_time=time), time,
                             PRESET.band, PRESET.dwell, 120.0, self.ts)

    def cancel(self) -> None:
        self.goal = None
        self.guarded.clear()

    def run(self, samples: int) -> str | None:
        """Up to ``samples`` samples; the goal's code when it ends."""
        for _ in range(samples):
            carriage, motor = self.readings()
            time = self.k * self.ts
            reference = (self.goal.reference.sample(time) if self.goal is not None
                         else ReferenceSample(carriage))
            output = self.guarded.step(Measurement(time, carriage, motor), reference)
            assert math.isfinite(output.force) and abs(output.force) <= PRESET.force_limit
            self.stepper.advance(output.force, PRESET.substeps)
            self.k += 1
            if self.goal is None:
                continue
            if output.fault:
                self.goal = None
                return interface.FAULT
            code = self.goal.update(time, carriage, output.force, 0, 0)
            if code is not None:
                self.goal = None
                return code
        return None


def _field(name: str):
    """Any allowed value of a controller field, its bounds and the smallest floats included."""
    field_range = RANGES[name]
    if field_range.integer:
        return st.integers(int(field_range.low), int(field_range.high))
    low = field_range.low
    edges = [field_range.high, 5e-324 if field_range.open_low else low, math.nextafter(low, math.inf)]
    return st.one_of(st.sampled_from(edges), st.floats(low, field_range.high, exclude_min=field_range.open_low))


NUMERIC = ("kp", "ki", "kd", "kd_motor", "alpha", "eta1", "eta2", "pd_kp", "pd_kd",
           "integral_limit", "tracking_time", "velocity_window", "stick_time",
           "derivative_filter_time", "switch_hold_time", "switch_force_tolerance")
REQUEST = st.fixed_dictionaries({}, optional={
    **{name: _field(name) for name in NUMERIC},
    "output_limit": st.one_of(st.just(PRESET.force_limit), st.just(5e-324),
                              st.floats(1e-12, PRESET.force_limit)),
    "strategy": st.sampled_from([s for s in PRESET.strategy_gains if s != "common"]),
    "antiwindup": st.sampled_from(ANTIWINDUP)})
ACTIONS = st.lists(st.tuples(REQUEST, st.floats(-1e-3, 1e-3), st.integers(0, 300), st.booleans()),
                   max_size=4)


def _accepted(base: ControllerConfig, request: dict) -> ControllerConfig | None:
    """The config a request leads to, or None when the node's gate refuses it."""
    try:
        config = base.with_changes(**request)
    except TypeError:
        return None
    if config.problems() or not 0.0 < config.output_limit <= PRESET.force_limit:
        return None
    return config


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ACTIONS)
def test_any_accepted_settings_then_cancel_then_a_default_move_succeeds(actions):
    stage = InProcessStage()
    config = stage.default
    for request, step, samples, cancel in actions:
        accepted = _accepted(config, request)
        if accepted is None:
            continue     # refused: changes nothing
        config = accepted
        low, high = PRESET.travel
        stage.move(config, min(max(stage.readings()[0] + step, low), high))
        stage.run(samples)
        if cancel:
            stage.cancel()
    stage.cancel()
    assert stage.guarded.fault == ""
    # the property is the controller's: the next move starts from rest (after a 1 mm move at the
    # force ceiling the 172.6 kg stage still ran at 0.23 m/s, and braking it takes the default
    # move longer than the test's saturation_timeout of 0.2 s: a fault that is right)
    stage.stepper.reset(list(stage.stepper.state.positions))
    carriage = stage.readings()[0]
    stage.move(stage.default, carriage + (1e-6 if carriage < 0.0 else -1e-6))
    code = stage.run(round(DEFAULT_MOVE_LIMIT_S / stage.ts))
    assert code == interface.SUCCEEDED, (code, stage.guarded.fault)


def test_back_calculation_with_the_smallest_tracking_time_stays_finite():
    """Issue 22.1: T_t = 5e-324 s made (u - u_unsat) / T_t infinite; it now acts as T_t = Ts."""
    config = ControllerConfig(strategy="pid", kp=1e7, ki=1e8, kd=2e3, output_limit=1.0,
                              antiwindup="back_calculation", tracking_time=5e-324)
    guarded = GuardedController(config, 1e-3, SafetyLimits(*PRESET.travel))
    for k in range(50):
        output = guarded.step(Measurement(k * 1e-3, 0.0), ReferenceSample(1e-6))
        assert not output.fault and output.force == 1.0
        # the unsaturated output sits on the limit: p = 10 N, so i = 1 - 10 N
        # back-calculation puts p + i on the limit (p = kp 1 um = 10 N), then i flows by Ts ki 1 um
        assert guarded.controller.integral == pytest.approx(1.0 - 10.0 + 1e-3 * 1e8 * 1e-6)


def test_a_fault_resets_the_controller_and_cancel_leaves_no_trace():
    config = ControllerConfig(strategy="pid", kp=1e12, ki=1e3, kd=0.0, output_limit=100.0)
    guarded = GuardedController(config, 1e-3, SafetyLimits(*PRESET.travel))
    guarded.step(Measurement(0.0, 0.0), ReferenceSample(1e-3))
    assert guarded.controller.integral != 0.0
    output = guarded.step(Measurement(1e-3, 1.0e300), ReferenceSample(0.0))  # p overflows
    assert output.force == 0.0 and "non-finite command" in output.fault
    assert guarded.controller.integral == 0.0 and guarded.controller.events == []
    assert guarded.step(Measurement(2e-3, 0.0), ReferenceSample(0.0)).force == 0.0  # held
    assert "non-finite" in guarded.clear() and guarded.fault == ""
    other = guarded.prepare(config.with_changes(strategy="reset_pid"))
    assert other.integral == 0.0


def test_an_integral_carried_into_new_settings_is_clipped_to_their_limits():
    wound = ControllerConfig(strategy="pid", kp=1.0, ki=1e15, kd=0.0, output_limit=100.0)
    guarded = GuardedController(wound, 1e-3, SafetyLimits(*PRESET.travel))
    guarded.step(Measurement(0.0, -1e-3), ReferenceSample(0.0))   # i = 1e-3 s * 1e15 * 1e-3 m
    assert guarded.controller.integral == pytest.approx(1e9)
    assert guarded.prepare(wound.with_changes(output_limit=50.0)).integral == 50.0
    assert guarded.prepare(wound.with_changes(output_limit=50.0, integral_limit=20.0,
                                              ki=1.0)).integral == 20.0


def test_every_preset_names_its_force_ceiling_and_defaults_to_it():
    for preset in (get_preset(name) for name in ("single_mass", "flexible_benchmark", "nano_stage",
                                                 "nano_stage_fig38")):
        assert 0.0 < preset.force_limit < math.inf and "force_limit" in preset.sources
        for strategy in preset.strategy_gains:
            if strategy != "common":
                assert preset.gains(strategy)["output_limit"] == preset.force_limit
    # nano: 15 mN m of motor torque through the 0.5 mm spindle, u = T 2 pi / pitch (Table A.1)
    assert PRESET.force_limit == pytest.approx(0.015 * 2.0 * math.pi / 5.0e-4)


def test_the_bridge_clamps_to_the_force_ceiling_before_the_voltage_range():
    from stage_control.bridge.amplifier import AmplifierGains
    gains = AmplifierGains(force_limit=PRESET.force_limit)
    assert gains.voltage_limit * gains.newtons_per_volt > 2900.0   # the +-10 V range: 2950 N
    volts, clamped = gains.voltage(5000.0)
    assert clamped and volts * gains.newtons_per_volt == pytest.approx(PRESET.force_limit)
    assert gains.voltage(-1e9)[0] * gains.newtons_per_volt == pytest.approx(-PRESET.force_limit)
    assert gains.voltage(100.0) == (pytest.approx(100.0 / gains.newtons_per_volt), False)
    with pytest.raises(ValueError, match="force_limit"):
        AmplifierGains(force_limit=-1.0)


# -- through real nodes -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    from geometry_msgs.msg import WrenchStamped
    from rcl_interfaces.srv import SetParameters
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    domain = fresh_domain()
    bags = tmp_path_factory.mktemp("controller_state_bags")
    container = start_composed(domain, record_dir=bags,
                               extra=["-p", f"saturation_timeout:={SATURATION_TIMEOUT}"])
    probe = RosProbe(domain, "state_probe")
    node, qos = probe.node, interface.stream_qos()
    seen = {"commands": [], "states": [], "applied": []}
    node.create_subscription(WrenchStamped, f"{NS}/{interface.COMMAND}",
                             lambda m: seen["commands"].append(m.wrench.force.x), qos)
    node.create_subscription(Float64MultiArray, f"{NS}/{interface.CONTROLLER_STATE}",
                             lambda m: seen["states"].append(list(m.data)), qos)
    node.create_subscription(JointState, f"{NS}/{interface.TRUE_STATE}",
                             lambda m: seen["applied"].append(m.effort[0]), qos)
    from stage_control.nodes.client import StageClient
    client = StageClient(node, executor=probe.executor)
    handles = {"probe": probe, "client": client, "seen": seen, "domain": domain, "bags": bags,
               "set": node.create_client(SetParameters, f"{NS}/controller/set_parameters")}
    try:
        assert client.wait_for_server(30.0), "controller not up"
        # the recorder's subscription and this probe's, matched: a bag gets a goal's first sample
        assert client.wait_for_state_subscribers(2, 30.0), "the recorder is not subscribed"
        yield handles
    finally:
        probe.close()
        stop(container)


def _stage_move(stage, *arguments) -> subprocess.CompletedProcess:
    """``stage-move ... --wait`` while the probe takes the topics in."""
    command = [bin_path("stage-move"), *arguments, "--wait", "--timeout", "60"]
    move = subprocess.Popen(command, env=ros_env(stage["domain"]), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        stage["probe"].spin_until(lambda: move.poll() is not None, 90.0)
        out, err = move.communicate(timeout=10)
    finally:
        if move.poll() is None:
            move.kill()
    return subprocess.CompletedProcess(command, move.returncode, out, err)


def test_the_issues_commands_end_with_a_clean_controller_and_the_next_move_succeeds(stage):
    seen = stage["seen"]
    # 1 N cannot break the 10 N friction loose: saturated until saturation_timeout, then FAULT;
    # never the non-finite integral of issue 22.1
    first = _stage_move(stage, "1e-6", "--set", "antiwindup=back_calculation",
                        "--set", "tracking_time=5e-324", "--set", "output_limit=1")
    assert first.returncode == 1 and "FAULT" in first.stdout, (first.stdout, first.stderr)
    assert "saturated" in first.stdout and "non-finite" not in first.stdout, first.stdout
    ok, message = stage["client"].cancel()
    assert ok and "fault cleared" in message, message
    since = len(seen["states"])
    second = _stage_move(stage, "2e-6", "--set", "antiwindup=conditional_integration",
                         "--set", "tracking_time=0.1", "--set", f"output_limit={PRESET.force_limit!r}")
    assert second.returncode == 0 and "SUCCEEDED" in second.stdout, (second.stdout, second.stderr)
    # the goal's own first sample, from its bag: the probe's stream may drop samples when the
    # lockstep stage outruns it (CI: the first one it got was 77 samples into the goal)
    second_goal = int(re.search(r"goal (\d+): SUCCEEDED", second.stdout).group(1))
    run = _recorded_run(stage["bags"], second_goal, 60.0)
    assert run.state["time"][0] == pytest.approx(run.goal["start_time_s"], abs=PRESET.sample_time / 2)
    integral = run.state["integral"][0]
    assert abs(integral) < 1.0, integral   # reset with the fault (was -9 N)


def _recorded_run(folder, goal_id: int, timeout: float):
    """The recorded run of ``goal_id`` once its bag holds the goal's result."""
    from stage_control.bags import analysis

    def finished():   # a bag's metadata lists closed segments only, so an open bag reads too
        runs = analysis.load_runs([folder], true_state=False)
        return next((run for run in runs if run.goal_id == goal_id and run.result is not None), None)
    assert wait_until(lambda: finished() is not None, timeout), f"no bag of goal {goal_id} with its result"
    return finished()


def test_output_limit_cannot_lift_the_force_ceiling_and_force_limit_is_read_only(stage):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    client = stage["client"]
    answer = client.request_move(1e-6, output_limit=1e9)
    # rclpy's range check of the descriptor answers before the node's gate: both name the ceiling
    assert not answer.accepted and "output_limit" in answer.reason, answer.reason
    assert repr(PRESET.force_limit) in answer.reason, answer.reason
    value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=1e9)
    future = stage["set"].call_async(SetParameters.Request(
        parameters=[Parameter(name="force_limit", value=value)]))
    assert stage["probe"].spin_until(future.done, 10.0)
    result = future.result().results[0]
    assert not result.successful and "read-only" in result.reason, result.reason


def test_extreme_gains_never_command_more_than_the_ceiling(stage):
    seen, client = stage["seen"], stage["client"]
    commands, applied = len(seen["commands"]), len(seen["applied"])
    answer = client.request_move(1e-6, kp=1e12, kd=1e9, ki=1e15, goal_timeout=0.5)
    assert answer.accepted and answer.goal_id is not None, answer.reason
    result = client.wait_result(answer.goal_id, 60.0)
    assert result is not None, "no result"
    assert stage["probe"].spin_until(lambda: len(seen["applied"]) > applied + 10, 10.0)
    limit = PRESET.force_limit * (1 + 1e-12)
    assert seen["commands"][commands:] and max(map(abs, seen["commands"][commands:])) <= limit
    assert max(map(abs, seen["applied"][applied:])) <= limit
    client.cancel()


# -- setup cross-checks (issue 22.8) ---------------------------------------------------------------
def _document(plant: dict, controller: dict, encoder: dict | None = None) -> dict:
    document = {"/**/plant": {"ros__parameters": plant},
                "/**/controller": {"ros__parameters": controller}}
    if encoder is not None:
        document["/**/carriage_encoder"] = {"ros__parameters": encoder}
    return document


def test_a_setup_whose_plant_and_controller_disagree_is_named_with_both_values():
    from stage_control.nodes.setup_check import file_problem
    assert file_problem(_document({"preset": "nano_stage"}, {"preset": "nano_stage"})) == ""
    # the preset's sample time is the default of both
    assert file_problem(_document({}, {"sample_time": 1e-3})) == ""
    assert file_problem(_document({"sample_time": 2e-3}, {})) == (
        "controller sample_time 0.001 s does not match plant sample_time 0.002 s")
    assert file_problem(_document({"mode": "lockstep"}, {"mode": "realtime"})) == (
        "controller mode 'realtime' does not match plant mode 'lockstep'")
    assert file_problem(_document({"preset": "nano_stage_fig38"}, {"preset": "nano_stage_fig38"},
                                  {"preset": "nano_stage"})) == (
        "carriage_encoder preset 'nano_stage' does not match plant preset 'nano_stage_fig38'")
    # a /** section applies to every node, a node's own section overrides it
    shared = {"/**": {"ros__parameters": {"sample_time": 2e-3}},
              **_document({}, {"sample_time": 1e-3})}
    assert "controller sample_time 0.001" in file_problem(shared)
    assert file_problem({"/**/controller": {"ros__parameters": {"mode": "realtime"}}}) == ""  # bridge


def test_stage_bringup_refuses_a_mismatched_setup_before_it_starts_anything(tmp_path):
    setup = tmp_path / "mismatch.yaml"
    setup.write_text("/**/plant:\n  ros__parameters:\n    sample_time: 0.002\n"
                     "/**/controller:\n  ros__parameters:\n    mode: lockstep\n")
    run = subprocess.run([bin_path("stage-bringup"), str(setup), "--no-record"],
                         env=ros_env(fresh_domain()), capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, (run.stdout, run.stderr)
    lines = run.stderr.strip().splitlines()
    assert lines == [f"stage-bringup: {setup}: controller sample_time 0.001 s does not match plant "
                     "sample_time 0.002 s"], run.stderr
    assert "up in" not in run.stdout


def test_a_controller_started_by_hand_refuses_moves_on_a_plant_of_another_setup(stage):
    from stage_control.nodes import bringup
    from stage_control.nodes.client import StageClient
    from ros_helpers import start
    params = bringup.resolve_config("nano_stage")
    targets = dict(bringup.NODES)
    processes = [start(bringup.node_command(targets[name], "/mismatch", params, extra), stage["domain"])
                 for name, extra in ((interface.PLANT_NODE, ["-p", "sample_time:=0.002"]),
                                     (interface.CONTROLLER_NODE, []))]
    try:
        client = StageClient(stage["probe"].node, namespace="/mismatch", executor=stage["probe"].executor)
        assert client.wait_for_server(60.0), "the hand-started controller did not come up"
        reason = ""
        for _ in range(20):   # until the plant's latched run_config has reached the controller
            reason = client.request_move(1e-6).reason
            if "does not match" in reason:
                break
            client.cancel()
            stage["probe"].spin_until(lambda: False, 0.5)
        assert reason == ("refused: controller sample_time 0.001 s does not match plant sample_time "
                          "0.002 s; start plant and controller with one setup"), reason
    finally:
        for process in processes:
            stop(process)


def test_a_burst_of_parameter_requests_is_answered_and_counted(stage):
    """Issue 22.10: every request of a burst is answered, and /diagnostics counts them, so a
    caller can tell answers lost in its own queue (depth 10 by default) from requests lost."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from rclpy.qos import qos_profile_parameters
    probe, burst = stage["probe"], 300
    counted, reports = {}, []   # the answered_* counters (absent before the first answer)

    def on_diagnostics(message):
        for status in message.status:
            if status.name == f"{NS}/{interface.CONTROLLER_NODE}":
                reports.append(status)
                counted.update({kv.key: int(kv.value) for kv in status.values
                                if kv.key.startswith("answered_")})

    subscription = probe.node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS,
                                                  on_diagnostics, 10)
    client = probe.node.create_client(SetParameters, f"{NS}/controller/set_parameters",
                                      qos_profile=qos_profile_parameters)
    try:
        assert probe.spin_until(lambda: client.service_is_ready() and reports, 30.0)
        before = counted.get("answered_set_parameters", 0)
        value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=PRESET.dwell)
        request = SetParameters.Request(parameters=[Parameter(name="dwell", value=value)])
        futures = [client.call_async(request) for _ in range(burst)]
        assert probe.spin_until(lambda: all(f.done() for f in futures), 60.0), \
            sum(f.done() for f in futures)
        assert all(f.result().results[0].successful for f in futures)
        assert probe.spin_until(lambda: counted.get("answered_set_parameters", 0) >= before + burst,
                                10.0)
        assert counted["answered_set_parameters"] == before + burst, (before, counted)
    finally:
        probe.node.destroy_client(client)
        probe.node.destroy_subscription(subscription)
