"""The plant node takes the roughness of the friction level (App. D) as start parameters, and refuses
a bad one with one line naming it (real processes)."""
from __future__ import annotations

import subprocess

import pytest

from ros_helpers import RosProbe, bin_path, fresh_domain, ros_env, start, stop
from stage_sim.presets import get_preset

NS = "/stage"
PREFIX = "friction_motor."


def test_the_rough_preset_runs_on_the_plant_node_and_takes_a_roughness_override():
    """nano_stage_fig38's contact (App. D roughness, asymmetric, rigid) as the node's parameters."""
    from rcl_interfaces.srv import GetParameters
    domain = fresh_domain()
    process = start([bin_path("plant_node"), "--ros-args", "-r", f"__ns:={NS}",
                     "-p", "preset:=nano_stage_fig38", "-p", PREFIX + "roughness_seed:=5"], domain)
    probe = RosProbe(domain, "roughness_probe")
    client = probe.node.create_client(GetParameters, f"{NS}/plant/get_parameters")
    try:
        assert probe.spin_until(client.service_is_ready, 30.0), "plant parameters not available"
        names = [PREFIX + field for field in ("roughness_amplitude", "roughness_seed", "roughness_wavelength_min",
                                              "roughness_wavelength_max", "roughness_harmonics", "static_neg",
                                              "asperity_stiffness")]
        answer = probe.call(client, GetParameters.Request(names=names), 30.0)
        assert answer is not None, "no answer from plant/get_parameters"
        values = [v.double_value for v in answer.values]
        # the override, and the preset's values for the rest (stage_sim/presets.py)
        law = get_preset("nano_stage_fig38").plant.friction[0]
        assert values == [law.roughness_amplitude, 5.0, law.roughness_wavelength_min,
                          law.roughness_wavelength_max, float(law.roughness_harmonics), law.static_neg, 0.0]
        assert values[0] > 0.0
        assert process.poll() is None
    finally:
        probe.node.destroy_client(client)
        probe.close()
        stop(process)


@pytest.mark.parametrize("override,named", [
    (PREFIX + "roughness_amplitude:=1.5", "roughness_amplitude"),
    (PREFIX + "roughness_harmonics:=2.5", "roughness_harmonics"),
])
def test_a_bad_roughness_parameter_is_one_clean_line_and_exit_2(override, named):
    run = subprocess.run([bin_path("plant_node"), "--ros-args", "-p", override],
                         env=ros_env(fresh_domain()), capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, (run.returncode, run.stderr[-2000:])
    lines = run.stderr.strip().splitlines()
    assert lines[-1].startswith("error: start parameters: ") and "Traceback" not in run.stderr, run.stderr
    assert named in lines[-1]
