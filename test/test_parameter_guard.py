"""Parameter requests that rclpy cannot read never end a node (every node, both services).

A ``ParameterValue.type`` outside 1-9 and an empty name are refused with a reason naming the
problem; a name with an embedded NUL reaches the node cut at the NUL (the middleware's strings
end there) and is refused as undeclared.  The node keeps answering and its parameters are
unchanged.
"""
from __future__ import annotations

import pytest

from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop, stop_all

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
        stop_all(processes)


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


def _controller_parameters(probe):
    from rcl_interfaces.srv import GetParameters, ListParameters
    from rclpy.parameter import parameter_value_to_python
    prefix = f"{NS}/controller"
    names = list(_call(probe, ListParameters, f"{prefix}/list_parameters",
                       ListParameters.Request()).result.names)
    values = _call(probe, GetParameters, f"{prefix}/get_parameters",
                   GetParameters.Request(names=names)).values
    return {name: parameter_value_to_python(value) for name, value in zip(names, values)}


def test_numbers_as_the_command_line_writes_them_set_double_parameters(stage):
    """``1`` (integer), ``2.0e7`` and ``1e-08`` (strings after YAML) set a double parameter."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    _, probe = stage
    requests = [("kd", ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=2000), 2000.0),
                ("kp", ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="1.0e7"), 1.0e7),
                ("band", ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="1e-08"), 1.0e-8),
                ("integral_limit", ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                  string_value=".inf"), float("inf"))]
    for name, value, expected in requests:
        answer = _call(probe, SetParameters, f"{NS}/controller/set_parameters",
                       SetParameters.Request(parameters=[Parameter(name=name, value=value)]))
        assert answer.results[0].successful, (name, answer.results[0].reason)
        current = _controller_parameters(probe)[name]
        assert isinstance(current, float) and current == expected, (name, current)
    words = _call(probe, SetParameters, f"{NS}/controller/set_parameters", SetParameters.Request(
        parameters=[Parameter(name="kp", value=ParameterValue(
            type=ParameterType.PARAMETER_STRING, string_value="fast"))])).results[0]
    assert not words.successful and "type" in words.reason.lower(), words.reason


def test_a_dumped_parameter_file_loads_back_and_starts_no_move(stage, tmp_path):
    """``ros2 param dump`` then ``ros2 param load`` (rclpy's own loading path).

    Every setting applies; ``setpoint`` is left out with a reason, so loading a file never
    starts a move.
    """
    import yaml
    from rclpy.parameter_client import AsyncParameterClient
    from std_msgs.msg import String
    from stage_control import interface
    _, probe = stage
    announcements = []
    probe.node.create_subscription(String, f"{NS}/{interface.GOAL}", announcements.append,
                                   interface.latched_qos())
    before = _controller_parameters(probe)
    nested: dict = {}
    for name, value in before.items():  # as ros2 param dump nests dotted names
        *parents, leaf = name.split(".")
        level = nested
        for parent in parents:
            level = level.setdefault(parent, {})
        level[leaf] = value
    dump = tmp_path / "controller.yaml"
    dump.write_text(yaml.dump({f"{NS}/controller": {"ros__parameters": nested}}, default_flow_style=False))
    loaded = list(yaml.safe_load(dump.read_text())[f"{NS}/controller"]["ros__parameters"])
    client = AsyncParameterClient(probe.node, f"{NS}/controller")
    assert probe.spin_until(lambda: client.services_are_ready(), 20.0)
    future = client.load_parameter_file(str(dump))
    assert probe.spin_until(future.done, 20.0)
    results = dict(zip(loaded, future.result().results))
    assert not results["setpoint"].successful and "not loaded" in results["setpoint"].reason
    failed = [(name, r.reason) for name, r in results.items() if not r.successful and name != "setpoint"]
    assert not failed, failed
    assert _controller_parameters(probe) == before
    probe.spin_until(lambda: announcements, 1.0)
    assert announcements == [], "loading a parameter file started a move"


@pytest.mark.parametrize("executable,override", [
    ("controller_node", "kp:=abc"), ("controller_node", "alpha:=3.0"),
    ("controller_node", "mode:=bogus"), ("plant_node", "mode:=bogus"),
    ("plant_node", "substeps:=0"), ("carriage_encoder_node", "resolution:=fine"),
    ("recorder_node", "segment_s:=0.0"), ("recorder_node", "output_dir:=/proc/nope"),
    ("stage_container", "output_dir:=/proc/nope")])
def test_a_bad_start_parameter_is_one_clean_line_and_exit_2(executable, override):
    import subprocess
    from ros_helpers import ros_env
    arguments = ["--nodes", "recorder"] if executable == "stage_container" else []
    run = subprocess.run([bin_path(executable), *arguments, "--ros-args", "-p", override],
                         env=ros_env(fresh_domain()), capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, (run.returncode, run.stderr[-2000:])
    lines = run.stderr.strip().splitlines()
    assert lines[-1].startswith("error: start parameters: ") and "Traceback" not in run.stderr, run.stderr
    assert override.split(":=")[0] in lines[-1]
    if "mode" in override:
        assert "allowed values are lockstep, realtime" in lines[-1]


@pytest.mark.parametrize("executable", ["controller_node", "plant_node", "stage_container"])
@pytest.mark.parametrize("contents", [None, "a: [\n"], ids=["missing", "broken"])
def test_a_missing_or_broken_params_file_is_one_line_and_exit_2(executable, contents, tmp_path):
    import subprocess
    from ros_helpers import ros_env
    params = tmp_path / "params.yaml"
    if contents is not None:
        params.write_text(contents)
    run = subprocess.run([bin_path(executable), "--ros-args", "--params-file", str(params)],
                         env=ros_env(fresh_domain()), capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, (run.returncode, run.stderr[-2000:])
    lines = run.stderr.strip().splitlines()
    assert len(lines) <= 3 and "Traceback" not in run.stderr, run.stderr
    assert lines[-1].startswith("error: ROS arguments: ") and str(params) in lines[-1], lines


def test_an_integer_start_value_of_a_double_parameter_is_taken(tmp_path):
    from rcl_interfaces.srv import GetParameters
    domain = fresh_domain()
    process = start([bin_path("controller_node"), "--ros-args", "-r", f"__ns:={NS}",
                     "-p", "kp:=20000000", "-p", "band:=2e-8"], domain)
    probe = RosProbe(domain, "typing_probe")
    try:
        values = _call(probe, GetParameters, f"{NS}/controller/get_parameters",
                       GetParameters.Request(names=["kp", "band"])).values
        assert [v.double_value for v in values] == [2.0e7, 2.0e-8]
    finally:
        probe.close()
        stop(process)
