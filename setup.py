"""ament_python package ``stage_control`` (also installable with pip)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "stage_control"

setup(
    name=PACKAGE,
    version="0.1.0",
    # every folder with an __init__.py (the layers: stage_control/__init__.py lists them)
    packages=find_packages(include=["stage_control", "stage_control.*", "stage_sim", "stage_sim.*"]),
    # the Fast DDS profile of localhost-only discovery (stage_control/nodes/node_health.py) and the
    # identified presliding preset (stage_sim/presets.py)
    package_data={"stage_control.nodes": ["*.xml"], "stage_sim": ["*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml")),
        ("share/" + PACKAGE + "/launch", glob("launch/*.launch.py")),
        ("share/" + PACKAGE + "/msg_docs", glob("msg_docs/*.md")),
    ],
    install_requires=["setuptools"],
    extras_require={"plot": ["matplotlib>=3.8"], "test": ["pytest"]},
    zip_safe=True,
    maintainer="stage_control maintainers",
    maintainer_email="stage-control@example.org",
    description="Setpoint control of precision stages with friction (ROS 2 Jazzy)",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "stage-simulate = stage_control.cli.simulate:main",
            "stage-sweep = stage_control.cli.sweep:main",
            "stage-stability = stage_control.cli.stability:main",
            "stage-move = stage_control.cli.move:main",
            "stage-demo = stage_control.cli.demo:main",
            "stage-bringup = stage_control.nodes.bringup:main",
            "stage_container = stage_control.nodes.container:main",
            "plant_node = stage_control.nodes.plant_node:main",
            "motor_encoder_node = stage_control.nodes.encoder_node:motor_main",
            "carriage_encoder_node = stage_control.nodes.encoder_node:carriage_main",
            "controller_node = stage_control.nodes.controller_node:main",
            "recorder_node = stage_control.nodes.recorder_node:main",
            "stage-analyze = stage_control.cli.analyze:main",
            "stage-identify = stage_control.cli.identify:main",
            "stage-repeat = stage_control.cli.repeat:main",
            "stage-tune = stage_control.cli.tune:main",
            "stage-montecarlo = stage_control.cli.montecarlo:main",
            "hardware_bridge = stage_control.bridge.bridge_node:main",
            "stage-target-emulator = stage_control.cli.target_emulator:main",
        ],
    },
)
