"""Parameter requests that rclpy cannot read never end a node (every node, both services).

A ``ParameterValue.type`` outside 1-9 and an empty name are refused with a reason naming the
problem; a name with an embedded NUL reaches the node cut at the NUL (the middleware's strings
end there) and is refused as undeclared.  The node keeps answering and its parameters are
unchanged.
"""
from __future__ import annotations

import pytest

from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop

NS = "/stage"
NODES = {"plant": "plant_node", "motor_encoder": "motor_encoder_node",
         "carriage_encoder": "carriage_encoder_node", "controller": "controller_node",
         "recorder": "recorder_node"}


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    domain = fresh_domain()
    out = tmp_path_factory.mktemp("bags")
    processes = {name: start([bin_path(exe), "--ros-args", "-r", f"__ns:={NS}",
                              *(["-p", f"output_dir:={out}"] if name == "recorder" else [])],
                             domain)
                 for name, exe in NODES.items()}
    probe = RosProbe(domain, "guard_probe")
    try:
        yield processes, probe
    finally:
        probe.close()
        for process in processes.values():
            stop(process)


def _call(probe, service_type, name, request, timeout=20.0):
    client = probe.node.create_client(service_type, name)
    try:
        assert probe.spin_until(client.service_is_ready, timeout), f"{name} not available"
        future = client.call_async(request)
        assert probe.spin_until(future.done, timeout), f"{name} did not answer"
        return future.result()
    finally:
        probe.node.destroy_client(client)


def _bad_parameters():
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    unknown_type = Parameter(name="kp", value=ParameterValue(type=42, double_value=1.0))
    unset = Parameter(name="kp", value=ParameterValue(type=ParameterType.PARAMETER_NOT_SET))
    empty_name = Parameter(name="", value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE))
    nul_name = Parameter(name="k\0p", value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE))
    return [(unknown_type, "type 42"), (unset, "type 0"), (empty_name, "name ''"),
            (nul_name, "refused")]


@pytest.mark.parametrize("node", sorted(NODES))
def test_unreadable_parameter_requests_are_refused_and_the_node_lives(stage, node):
    from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
    processes, probe = stage
    prefix = f"{NS}/{node}"
    before = _call(probe, GetParameters, f"{prefix}/get_parameters",
                   GetParameters.Request(names=["use_sim_time"])).values
    for parameter, words in _bad_parameters():
        single = _call(probe, SetParameters, f"{prefix}/set_parameters",
                       SetParameters.Request(parameters=[parameter]))
        assert len(single.results) == 1 and not single.results[0].successful
        assert words in single.results[0].reason, single.results[0].reason
        atomic = _call(probe, SetParametersAtomically, f"{prefix}/set_parameters_atomically",
                       SetParametersAtomically.Request(parameters=[parameter]))
        assert not atomic.result.successful and words in atomic.result.reason, atomic.result.reason
    after = _call(probe, GetParameters, f"{prefix}/get_parameters",
                  GetParameters.Request(names=["use_sim_time"])).values
    assert [v.bool_value for v in after] == [v.bool_value for v in before]
    assert processes[node].poll() is None, f"{node} exited with {processes[node].returncode}"
