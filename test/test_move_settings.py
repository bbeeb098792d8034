"""What a move request sets, and for how long, through the controller's parameter services.

* Move settings (band, dwell, goal_timeout, reference, limits) given together with
  ``setpoint`` apply to that move only; a later plain ``setpoint`` runs with the stored ones.
* ``goal_tag`` belongs to the one request that sets it; alone it is refused.
* ``ros2 param describe`` shows the travel of ``setpoint`` and the allowed strategy names.
* The state published at a step goal's first sample shows the phase the feedback shows.
"""
from __future__ import annotations

import pytest

from ros_helpers import RosProbe, fresh_domain, start_composed, stop
from stage_control import interface

NS = "/stage"


@pytest.fixture(scope="module")
def stage():
    from std_msgs.msg import Float64MultiArray, String
    from stage_control.nodes.base import parse_json
    domain = fresh_domain()
    stage = start_composed(domain)
    probe = RosProbe(domain, "move_settings_probe")
    goals, results, states = [], [], []
    probe.node.create_subscription(String, f"{NS}/{interface.GOAL}",
                                   lambda m: goals.append(parse_json(m)), interface.latched_qos())
    probe.node.create_subscription(String, f"{NS}/{interface.RESULT}",
                                   lambda m: results.append(parse_json(m)), interface.latched_qos())
    probe.node.create_subscription(Float64MultiArray, f"{NS}/{interface.CONTROLLER_STATE}",
                                   lambda m: states.append(list(m.data)), interface.stream_qos())
    try:
        yield {"probe": probe, "goals": goals, "results": results, "states": states}
    finally:
        probe.close()
        stop(stage)


def _service(probe, service_type, suffix):
    client = probe.node.create_client(service_type, f"{NS}/controller/{suffix}")
    assert probe.spin_until(client.service_is_ready, 30.0), suffix
    return client


def _call(probe, client, request):
    future = client.call_async(request)
    assert probe.spin_until(future.done, 20.0)
    return future.result()


def _value(name, value):
    from rcl_interfaces.msg import Parameter
    from rclpy.parameter import Parameter as RclpyParameter
    return Parameter(name=name, value=RclpyParameter(name, value=value).get_parameter_value())


def _stored(probe, *names):
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python
    answer = _call(probe, _service(probe, GetParameters, "get_parameters"),
                   GetParameters.Request(names=list(names)))
    return [parameter_value_to_python(v) for v in answer.values]


def _wait_result(stage, goal_id):
    assert stage["probe"].spin_until(
        lambda: any(r["goal_id"] == goal_id for r in stage["results"]), 60.0), goal_id
    return next(r for r in stage["results"] if r["goal_id"] == goal_id)


def test_settings_of_a_move_request_apply_to_that_move_only(stage):
    from rcl_interfaces.srv import SetParameters, SetParametersAtomically
    probe = stage["probe"]
    default_band, default_dwell = _stored(probe, "band", "dwell")
    atomic = _service(probe, SetParametersAtomically, "set_parameters_atomically")
    answer = _call(probe, atomic, SetParametersAtomically.Request(parameters=[
        _value("setpoint", 1.0e-6), _value("band", 2.0e-8), _value("dwell", 0.2),
        _value("goal_tag", "first-request")]))
    assert answer.result.successful, answer.result.reason
    assert probe.spin_until(lambda: any(g.get("tag") == "first-request" for g in stage["goals"]), 20.0)
    first = next(g for g in stage["goals"] if g.get("tag") == "first-request")
    assert (first["band_m"], first["dwell_s"]) == (2.0e-8, 0.2)
    _wait_result(stage, first["goal_id"])
    # nothing of the request stays behind in the stored parameters
    assert _stored(probe, "band", "dwell", "goal_tag") == [default_band, default_dwell, ""]
    single = _call(probe, _service(probe, SetParameters, "set_parameters"),
                   SetParameters.Request(parameters=[_value("setpoint", 2.0e-6)]))
    assert single.results[0].successful, single.results[0].reason
    assert probe.spin_until(lambda: any(g["goal_id"] == first["goal_id"] + 1 for g in stage["goals"]),
                            20.0)
    second = next(g for g in stage["goals"] if g["goal_id"] == first["goal_id"] + 1)
    assert (second["band_m"], second["dwell_s"], second.get("tag")) == (default_band, default_dwell, "")
    _wait_result(stage, second["goal_id"])


def test_a_setting_set_alone_is_kept_for_later_moves_and_a_tag_alone_is_refused(stage):
    from rcl_interfaces.srv import SetParameters
    probe = stage["probe"]
    client = _service(probe, SetParameters, "set_parameters")
    (default_dwell,) = _stored(probe, "dwell")
    tag = _call(probe, client, SetParameters.Request(parameters=[_value("goal_tag", "lonely")]))
    assert not tag.results[0].successful and "together with setpoint" in tag.results[0].reason
    kept = _call(probe, client, SetParameters.Request(parameters=[_value("dwell", 0.3)]))
    assert kept.results[0].successful, kept.results[0].reason
    assert _stored(probe, "dwell", "goal_tag") == [0.3, ""]
    restore = _call(probe, client, SetParameters.Request(parameters=[_value("dwell", default_dwell)]))
    assert restore.results[0].successful


def test_describe_shows_the_travel_of_setpoint_and_the_allowed_strategies(stage):
    from rcl_interfaces.srv import DescribeParameters
    from stage_sim.presets import PRESETS
    probe = stage["probe"]
    answer = _call(probe, _service(probe, DescribeParameters, "describe_parameters"),
                   DescribeParameters.Request(names=["setpoint", "strategy"]))
    setpoint, strategy = answer.descriptors
    low, high = PRESETS["nano_stage"].travel
    assert [(r.from_value, r.to_value) for r in setpoint.floating_point_range] == [(low, high)]
    assert all(name in strategy.additional_constraints
               for name in ("pd", "pid", "reset_pid", "switched", "damped_reset", "ic_pid"))


def test_the_state_at_a_step_goals_first_sample_shows_the_feedback_phase(stage):
    from rcl_interfaces.srv import SetParametersAtomically
    probe = stage["probe"]
    atomic = _service(probe, SetParametersAtomically, "set_parameters_atomically")
    answer = _call(probe, atomic, SetParametersAtomically.Request(parameters=[
        _value("setpoint", 3.0e-6), _value("reference", "step"), _value("goal_tag", "phase")]))
    assert answer.result.successful, answer.result.reason
    assert probe.spin_until(lambda: any(g.get("tag") == "phase" for g in stage["goals"]), 20.0)
    goal = next(g for g in stage["goals"] if g.get("tag") == "phase")
    _wait_result(stage, goal["goal_id"])
    index = {name: interface.state_index(name) for name in ("time", "goal_id", "phase")}
    assert probe.spin_until(lambda: any(s[index["goal_id"]] == goal["goal_id"] for s in stage["states"]),
                            10.0)
    phases = {interface.PHASES[int(s[index["phase"]])] for s in stage["states"]
              if s[index["goal_id"]] == goal["goal_id"]}
    assert phases and phases <= {"settling", "settled"}, phases  # a step goal is never "moving"


def test_an_allowed_but_inert_setting_is_accepted_with_a_warning_in_the_answer(stage):
    """eta2 >= friction_level is allowed, but no reset can then fire: the answer says so."""
    from stage_control.nodes.client import StageClient
    probe = stage["probe"]
    client = StageClient(probe.node, executor=probe.executor)
    (level,) = _stored(probe, "friction_level")
    answer = client.request_move(2.0e-6, strategy="reset_pid", eta2=level + 1.0, goal_timeout=1.0)
    assert answer.accepted and answer.goal_id is not None, answer.reason
    assert answer.reason.startswith(f"accepted goal {answer.goal_id}; warning: eta2="), answer.reason
    assert "no reset will fire" in answer.reason
    _wait_result(stage, answer.goal_id)
    plain = client.request_move(0.0, strategy="pid", goal_timeout=1.0)
    assert plain.reason == f"accepted goal {plain.goal_id}", plain.reason   # no warning: none said
    _wait_result(stage, plain.goal_id)
