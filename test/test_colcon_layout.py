"""A real ``colcon build`` of the package lays it out the way ``ros2 run`` expects.

colcon-common-extensions is installed in this environment (requirements.txt,
tests only), so the build runs with the venv's own python and the installed
executables get its shebang (rclpy importable).  No ROS install is needed:
colcon-ros parses package.xml and builds the ament_python package with setup.py.
"""
from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys

import pytest

from ros_helpers import BIN, ROOT

PACKAGE = "stage_control"
SOURCES = ("package.xml", "setup.py", "setup.cfg", "resource", "stage_control", "stage_sim",
           "config", "launch", "msg_docs")
COLCON = BIN / "colcon"


def console_scripts() -> list[str]:
    """Names of the console scripts declared in setup.py (read, not executed)."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict) and any(
                isinstance(k, ast.Constant) and k.value == "console_scripts" for k in node.keys):
            entries = ast.literal_eval(node)["console_scripts"]
            return [entry.split("=")[0].strip() for entry in entries]
    raise AssertionError("setup.py declares no console_scripts")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    if not COLCON.exists():
        pytest.skip("colcon is not installed in this environment (run scripts/bootstrap.sh)")
    base = tmp_path_factory.mktemp("colcon_ws")
    source = base / "src" / PACKAGE
    source.mkdir(parents=True)
    for name in SOURCES:
        origin = ROOT / name
        if origin.is_dir():
            shutil.copytree(origin, source / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info"))
        else:
            shutil.copy2(origin, source / name)
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)  # only adds "byte-compiling is disabled" noise
    build = subprocess.run(
        [str(COLCON), "--log-base", str(base / "log"), "build", "--base-paths", str(base / "src"),
         "--build-base", str(base / "build"), "--install-base", str(base / "install"),
         "--event-handlers", "console_direct+"],
        cwd=base, env=env, capture_output=True, text=True, timeout=180)
    output = build.stdout + build.stderr
    assert build.returncode == 0, output[-4000:]
    return {"install": base / "install" / PACKAGE, "output": output, "log": base / "log"}


def test_every_console_script_is_installed_in_lib_package(workspace):
    scripts = console_scripts()
    assert "plant_node" in scripts and "stage-bringup" in scripts
    lib = workspace["install"] / "lib" / PACKAGE
    missing = [name for name in scripts if not (lib / name).is_file()]
    assert not missing, f"not in {lib}: {missing}"
    assert all(os.access(lib / name, os.X_OK) for name in scripts)


def test_ament_index_marker_package_xml_and_config_are_installed(workspace):
    share = workspace["install"] / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    assert (share / PACKAGE / "package.xml").is_file()
    assert (share / PACKAGE / "config" / "nano_stage.yaml").is_file()
    assert (share / PACKAGE / "config" / "flexible_benchmark.yaml").is_file()


def test_nothing_is_installed_implicitly(workspace):
    # colcon-ros creates a missing marker / package.xml itself and only warns: the files
    # existing is not enough, setup.py must install them explicitly
    logs = "".join(p.read_text(errors="replace") for p in workspace["log"].rglob("*.log"))
    for text in (workspace["output"], logs):
        assert "doesn't explicitly install" not in text


def test_an_installed_executable_runs_from_the_install(workspace):
    install = workspace["install"]
    site = next((install / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(install))
    exe = install / "lib" / PACKAGE / "stage-simulate"
    run = subprocess.run([str(exe), "--help"], env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert "usage" in run.stdout.lower()
    # the package imported is the installed copy, not the source tree
    where = subprocess.run([sys.executable, "-c", "import stage_control, stage_sim; "
                            "print(stage_control.__file__); print(stage_sim.__file__)"],
                           env=env, capture_output=True, text=True, timeout=60, cwd=install)
    assert where.returncode == 0, where.stderr
    assert all(line.startswith(str(site)) for line in where.stdout.split()), where.stdout
    # and the bring-up finds its shipped configs through the ament index
    config = subprocess.run([sys.executable, "-c", "from stage_control.nodes.bringup import config_directory;"
                             " print(config_directory())"],
                            env=env, capture_output=True, text=True, timeout=60, cwd=install)
    assert config.returncode == 0, config.stderr
    assert config.stdout.strip() == str(install / "share" / PACKAGE / "config")
    # and the nodes find their loopback Fast DDS profile in the installed package (issue 22)
    profile = subprocess.run([sys.executable, "-c", "from stage_control.nodes.node_health import "
                              "LOCALHOST_PROFILE as p; print(p, p.is_file())"],
                             env=env, capture_output=True, text=True, timeout=60, cwd=install)
    assert profile.returncode == 0, profile.stderr
    path, found = profile.stdout.split()
    assert path.startswith(str(site)) and found == "True", profile.stdout
    # and the identified presliding preset, a data file of stage_sim (issue 25)
    fitted = subprocess.run([sys.executable, "-c", "from stage_sim.presets import PRESLIDING_FIT_FILE as p, "
                             "get_preset; print(p, get_preset('nano_stage_presliding').plant.friction[0]"
                             ".presliding_elements)"], env=env, capture_output=True, text=True, timeout=60, cwd=install)
    assert fitted.returncode == 0, fitted.stderr
    path, elements = fitted.stdout.split()
    assert path.startswith(str(site)) and elements == "7", fitted.stdout


def test_every_package_folder_is_installed(workspace):
    # a sub-package that setup.py does not list is missing from the install, and so is every
    # console script that imports it (stage-tune once was: stage_control.tuning)
    site = next((workspace["install"] / "lib").glob("python3*/site-packages"))
    folders = [init.parent.relative_to(ROOT) for top in ("stage_control", "stage_sim")
               for init in (ROOT / top).rglob("__init__.py")]
    assert len(folders) >= 10
    missing = [str(folder) for folder in folders if not (site / folder / "__init__.py").is_file()]
    assert not missing, f"not installed: {missing}"


def test_launch_file_is_installed(workspace):
    assert (workspace["install"] / "share" / PACKAGE / "launch" / "stage.launch.py").is_file()


LAUNCH_RUNNER = """
import sys
from launch import LaunchService
from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
service = LaunchService()
service.include_launch_description(IncludeLaunchDescription(
    PythonLaunchDescriptionSource(sys.argv[1]),
    launch_arguments=[arg.split(":=", 1) for arg in sys.argv[2:]]))
sys.exit(service.run())
"""


def _launch_setup(workspace, domain: int):
    """(environment, launch file) to run the installed launch file on ``domain``; skips the
    test where launch_ros is not installed (no full ROS 2 install)."""
    pytest.importorskip("launch_ros", reason="launch_ros is not installed (no full ROS 2 install)")
    from ros_helpers import ros_env
    install = workspace["install"]
    site = next((install / "lib").glob("python3*/site-packages"))
    env = ros_env(domain, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(install))
    return env, install / "share" / PACKAGE / "launch" / "stage.launch.py"


@pytest.mark.parametrize("compose", ["true", "false"])
def test_launch_file_brings_up_a_stage_that_moves_and_records(workspace, tmp_path, compose):
    """Where launch_ros is installed (a full ROS 2 install): the launch file as ros2 launch runs it."""
    from ros_helpers import RosProbe, fresh_domain, stop
    domain = fresh_domain()
    env, launch_file = _launch_setup(workspace, domain)
    bags = tmp_path / "bags"
    process = subprocess.Popen(
        [sys.executable, "-c", LAUNCH_RUNNER, str(launch_file), "namespace:=/lt",
         f"record_dir:={bags}", f"compose:={compose}"], env=env, cwd=tmp_path, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True)
    probe = RosProbe(domain, "launch_probe")
    try:
        from stage_control.nodes.client import StageClient
        client = StageClient(probe.node, namespace="/lt", executor=probe.executor)
        assert client.wait_for_server(60.0), "controller of the launched stage not reachable"
        answer = client.request_move(1.0e-6, strategy="reset_pid", alpha=1.0)
        assert answer.accepted and answer.goal_id is not None, answer.reason
        result = client.wait_result(answer.goal_id, timeout=120.0)
        assert result is not None and result["code"] == "SUCCEEDED", result
    finally:
        probe.close()
        code, out, err = stop(process, timeout=20.0)
    assert code == 0, err[-3000:]
    assert len(list(bags.glob("*_goal0001_*"))) == 1, list(bags.iterdir())


@pytest.mark.parametrize("arguments, words", [
    (["compose:=maybe"], "compose:='maybe': allowed values are true, false"),
    (["record_dir:=/proc/nope"], "record_dir:='/proc/nope': cannot create it"),
    (["config:={bad}"], "stage_container-1 exited with status 2"),
], ids=["compose", "record_dir", "failing_stage"])
def test_launch_refuses_bad_arguments_and_fails_when_the_stage_fails(workspace, tmp_path, arguments, words):
    """Where launch_ros is installed: one error line, non-zero exit, nothing left running."""
    from ros_helpers import fresh_domain
    env, launch_file = _launch_setup(workspace, fresh_domain())
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**/controller:\n  ros__parameters:\n    alpha: 7.0\n")
    run = subprocess.run([sys.executable, "-c", LAUNCH_RUNNER, str(launch_file), "namespace:=/lt",
                          f"record_dir:={tmp_path / 'bags'}",
                          *[a.format(bad=bad) for a in arguments]],
                         env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert run.returncode != 0, run.stderr[-3000:]
    assert words in run.stderr + run.stdout, (run.stderr + run.stdout)[-3000:]


def test_two_namespaced_launches_in_one_domain_keep_one_clock_each(workspace, tmp_path):
    """Where launch_ros is installed: each stage's bag holds its own clock, never the other's."""
    from rosbags.highlevel import AnyReader
    from ros_helpers import RosProbe, fresh_domain, stop
    domain = fresh_domain()
    env, launch_file = _launch_setup(workspace, domain)
    stages = {}
    for name in ("stageA", "stageB"):
        stages[name] = subprocess.Popen(
            [sys.executable, "-c", LAUNCH_RUNNER, str(launch_file), f"namespace:=/{name}",
             f"record_dir:={tmp_path / name}"], env=env, cwd=tmp_path, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, start_new_session=True)
    probe = RosProbe(domain, "two_clocks_probe")
    try:
        from stage_control.nodes.client import StageClient
        clients = {name: StageClient(probe.node, namespace=f"/{name}", executor=probe.executor)
                   for name in stages}
        answers = {}
        for name, client in clients.items():
            assert client.wait_for_server(60.0), name
            answers[name] = client.request_move(1.0e-6, strategy="reset_pid", alpha=1.0)
            assert answers[name].accepted, answers[name].reason
        for name, client in clients.items():
            result = client.wait_result(answers[name].goal_id, 120.0)
            assert result is not None and result["code"] == "SUCCEEDED", result
    finally:
        probe.close()
        outcomes = {name: stop(process, timeout=20.0) for name, process in stages.items()}
    for name, (code, _, err) in outcomes.items():
        assert code == 0, err[-3000:]
        (bag,) = (tmp_path / name).glob("*_goal0001_*")
        with AnyReader([bag]) as reader:
            clocks = [c for c in reader.connections if c.msgtype == "rosgraph_msgs/msg/Clock"]
            assert [c.topic for c in clocks] == [f"/{name}/clock"], [c.topic for c in clocks]
            stamps = [t for _, t, _ in reader.messages(connections=clocks)]
        assert stamps and stamps == sorted(stamps), "the clock in the bag ran backwards"
