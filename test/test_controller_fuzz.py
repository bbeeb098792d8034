"""Property-based tests against a LIVE controller node: random parameter requests and readings.

One controller process (nano preset, lockstep, no plant) serves the module.
Each example sends one random request, through ``set_parameters_atomically`` or
``set_parameters``: 1-3 entries with names from the node's own list plus junk,
any value type (also types rclpy does not know) and hostile values (NaN, inf,
1e308, huge strings, huge integers), together with a few malformed encoder
readings.  The properties: the node keeps answering; a refused request (or
entry) changes no parameter; an accepted one changes exactly the values it
named.  A goal a request started is cancelled again, so every example starts
from an idle controller.  ``python bench/fuzz_controller.py`` runs the same
properties much longer.
"""
from __future__ import annotations

import math
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ros_helpers import RosProbe, fresh_domain, start, stop, wait_until
from stage_control import interface

NS = "/stage"
EXAMPLES = int(os.environ.get("STAGE_FUZZ_EXAMPLES", "250"))
#: accepted and refused requests (entries of set_parameters) seen by the property test
OUTCOMES = {"accepted": 0, "refused": 0}
JUNK_NAMES = ["", "x" * 300, "kp.", "setpoint ", "foo", "/stage/controller/kp", "KP", "kp\x01",
              "qos_overrides./parameter_events.publisher.depth"]


@pytest.fixture(scope="module")
def controller():
    from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters, SetParametersAtomically
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    from stage_control.nodes import bringup
    domain = fresh_domain()
    target = dict(bringup.NODES)[interface.CONTROLLER_NODE]
    process = start(bringup.node_command(target, NS, bringup.resolve_config("nano_stage"), []), domain)
    probe = RosProbe(domain, "fuzz_probe")
    node, base = probe.node, f"{NS}/{interface.CONTROLLER_NODE}"
    handles = {
        "probe": probe, "process": process,
        "get": node.create_client(GetParameters, f"{base}/get_parameters"),
        "list": node.create_client(ListParameters, f"{base}/list_parameters"),
        "set": node.create_client(SetParameters, f"{base}/set_parameters"),
        "atomic": node.create_client(SetParametersAtomically, f"{base}/set_parameters_atomically"),
        "cancel": node.create_client(Trigger, f"{NS}/{interface.CANCEL}"),
        "readings": [node.create_publisher(JointState, f"{NS}/{topic}", interface.stream_qos())
                     for topic in (interface.CARRIAGE_ENCODER, interface.MOTOR_ENCODER)],
    }
    try:
        assert probe.spin_until(lambda: all(handles[k].service_is_ready()
                                            for k in ("get", "list", "set", "atomic", "cancel")), 30.0)
        # "ready" means the controller's request reader is matched; its answer reaches us only
        # once it has matched our reply reader too: ask until the first answer comes
        answered = []

        def ask() -> bool:
            future = handles["list"].call_async(ListParameters.Request())
            probe.spin_until(future.done, 2.0)
            answered[:] = [future.result()] if future.done() else []
            return bool(answered)
        assert wait_until(ask, 30.0, poll=0.0), f"list: no answer, node alive: {process.poll() is None}"
        handles["names"] = sorted(answered[0].result.names)
        yield handles
    finally:
        probe.close()
        code, _, err = stop(process)
        assert code == 0, err[-3000:]


def _call(handles, service, request, timeout=10.0):
    future = handles[service].call_async(request)
    assert handles["probe"].spin_until(future.done, timeout), f"{service}: no answer, node alive: " \
        f"{handles['process'].poll() is None}"
    return future.result()


def _state(handles) -> dict:
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python
    answer = _call(handles, "get", GetParameters.Request(names=handles["names"]))
    assert len(answer.values) == len(handles["names"])
    return {n: parameter_value_to_python(v) for n, v in zip(handles["names"], answer.values)}


def _same(a, b) -> bool:
    """Equal values, NaN equal to NaN, element-wise for arrays (an accepted NaN would show here)."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def _same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)


# -- what is sent --------------------------------------------------------------------------------
HOSTILE_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -0.0, 5e-324, 1e-12, 1e-6,
                  2e-6, 0.04, 1.0, 1e7, 1e12, 1.0000001e12, 1e15]
floats = st.sampled_from(HOSTILE_FLOATS) | st.floats(allow_nan=True, allow_infinity=True)
integers = st.sampled_from([0, 1, -1, 1000, 1001, 2**63 - 1, -2**63]) | st.integers(-2**63, 2**63 - 1)
texts = (st.sampled_from(["pid", "reset_pid", "switched", "step", "fourth_order", "clamping",
                          "model", "", "x" * 300, "y" * 20000])
         | st.text(max_size=40).filter(lambda t: "\x00" not in t))


def _value(kind: int, payload):
    from rcl_interfaces.msg import ParameterValue
    value = ParameterValue(type=kind)
    field = {1: "bool_value", 2: "integer_value", 3: "double_value", 4: "string_value",
             5: "byte_array_value", 6: "bool_array_value", 7: "integer_array_value",
             8: "double_array_value", 9: "string_array_value"}.get(kind)
    if field is not None:
        setattr(value, field, payload)
    return value


values = st.one_of(
    st.tuples(st.just(0), st.none()),
    st.tuples(st.just(1), st.booleans()),
    st.tuples(st.just(2), integers),
    st.tuples(st.just(3), floats), st.tuples(st.just(3), floats),  # doubles twice as often
    st.tuples(st.just(4), texts),
    st.tuples(st.just(5), st.lists(st.binary(min_size=1, max_size=1), max_size=3)),
    st.tuples(st.just(6), st.lists(st.booleans(), max_size=3)),
    st.tuples(st.just(7), st.lists(integers, max_size=3)),
    st.tuples(st.just(8), st.lists(floats, max_size=3)),
    st.tuples(st.just(9), st.lists(texts, max_size=3)),
    st.tuples(st.sampled_from([10, 42, 255]), st.none()),  # types rclpy does not know
)
readings = st.tuples(
    st.sampled_from([0, 1]),                                         # carriage or motor topic
    st.lists(floats, max_size=3),                                    # positions
    st.sampled_from([[], ["carriage"], ["motor"], ["x", "y"]]),      # joint names
    st.integers(-2**31, 2**31 - 1), st.integers(0, 2**32 - 1))       # stamp sec, nanosec


KINDS = {bool: 1, int: 2, float: 3, str: 4}


def _typed_entry(data, state: dict):
    """A real name with a value of its own type: often near its current value, often hostile."""
    name = data.draw(st.sampled_from(sorted(state)))
    current = state[name]
    kind = KINDS.get(type(current), 3)
    if kind == 3:
        payload = data.draw(st.sampled_from([0.5, 1.0, 1.0, 2.0, 10.0]).map(lambda f: current * f)
                            | floats)
    elif kind == 2:
        payload = data.draw(st.sampled_from([current, current + 1, current * 2]) | integers)
    elif kind == 4:
        payload = data.draw(texts)
    else:
        payload = data.draw(st.booleans())
    return name, kind, payload


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data(), request=st.lists(st.tuples(st.integers(0, 10_000), values), max_size=3),
       typed=st.integers(0, 3), junk_name=st.sampled_from(JUNK_NAMES), atomic=st.booleans(),
       sent_readings=st.lists(readings, max_size=2))
def test_refused_requests_change_nothing_and_accepted_ones_exactly_what_they_said(
        controller, data, request, typed, junk_name, atomic, sent_readings):
    from rcl_interfaces.msg import Parameter
    from rcl_interfaces.srv import SetParameters, SetParametersAtomically
    from rclpy.parameter import parameter_value_to_python
    from sensor_msgs.msg import JointState
    from builtin_interfaces.msg import Time
    from std_srvs.srv import Trigger
    names = controller["names"] + [junk_name]
    for topic, positions, joint_names, sec, nanosec in sent_readings:
        message = JointState(name=joint_names, position=positions)
        message.header.stamp = Time(sec=sec, nanosec=nanosec)
        controller["readings"][topic].publish(message)
    before = _state(controller)
    parameters = [Parameter(name=names[index % len(names)], value=_value(kind, payload))
                  for index, (kind, payload) in request]
    for _ in range(typed if parameters else max(typed, 1)):
        name, kind, payload = _typed_entry(data, before)
        parameters.append(Parameter(name=name, value=_value(kind, payload)))
    if atomic:
        results = [_call(controller, "atomic",
                         SetParametersAtomically.Request(parameters=parameters)).result]
        entries = [parameters] if results[0].successful else []
    else:
        results = _call(controller, "set", SetParameters.Request(parameters=parameters)).results
        assert len(results) == len(parameters)
        entries = [[p] for p, r in zip(parameters, results) if r.successful]
    expected = dict(before)
    for group in entries:
        for parameter in group:
            value = parameter_value_to_python(parameter.value)
            if isinstance(before.get(parameter.name), float) and type(value) is int:
                value = float(value)  # an integer accepted for a double parameter is stored as a double
            expected[parameter.name] = value
    for result in results:
        assert result.successful or result.reason, "a refusal must say why"
        OUTCOMES["accepted" if result.successful else "refused"] += 1
    after = _state(controller)
    assert _same_state(after, expected), {k: (before[k], after[k], expected.get(k))
                                          for k in after if not _same(after[k], expected.get(k))}
    for name, value in after.items():  # no accepted value is unbounded ("no limit" aside)
        if isinstance(value, float) and name != "integral_limit":
            assert math.isfinite(value), (name, value)
    assert controller["process"].poll() is None
    # back to idle (a started goal waits for a plant that is not there; a reading may have faulted)
    _call(controller, "cancel", Trigger.Request())
    _call(controller, "cancel", Trigger.Request())


def test_the_node_still_answers_after_the_fuzzing(controller):
    from rcl_interfaces.srv import SetParametersAtomically
    from rclpy.parameter import Parameter
    assert controller["process"].poll() is None
    print(f"fuzz outcomes: {OUTCOMES}")
    # both properties were exercised (the generator is derandomized, so this is stable)
    assert OUTCOMES["accepted"] >= 5 and OUTCOMES["refused"] >= 50, OUTCOMES
    state = _state(controller)
    good = [Parameter("band", value=2.0e-8).to_parameter_msg()]
    result = _call(controller, "atomic", SetParametersAtomically.Request(parameters=good)).result
    assert result.successful, result.reason
    assert _state(controller) == {**state, "band": 2.0e-8}
