"""The package's layers (stage_control/__init__.py): every import points down, and the lower layers load without ROS.

Two checks.  The import graph is read with ``ast`` from the source (imports inside functions
count too): a module may import its own package and the layers below its own; a peer on the
same line or any layer above is an error.  And in a fresh interpreter where rclpy and the ROS
message packages cannot be imported, every module of ``stage_sim``, of ``bags`` and of the pure
layers between them imports, and none of those packages gets loaded behind the test's back.
"""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from ros_helpers import ROOT

#: the layers from the bottom up; packages on one line are peers and may not import each other
LAYERS = (
    ("stage_sim",),
    ("stage_control.controllers",),
    ("stage_control",),  # the core: the modules directly in stage_control/
    ("stage_control.bags", "stage_control.design"),
    ("stage_control.identification", "stage_control.tuning"),
    ("stage_control.nodes",),
    ("stage_control.bridge",),
    ("stage_control.cli",),
)
RANK = {package: rank for rank, line in enumerate(LAYERS) for package in line}
#: what the lower layers must load without
ROS_PACKAGES = ("rclpy", "rcl_interfaces", "builtin_interfaces", "std_msgs", "std_srvs", "sensor_msgs",
                "geometry_msgs", "diagnostic_msgs", "rosgraph_msgs", "ament_index_python", "launch",
                "launch_ros")
#: the layers that a machine without ROS can import (bag analysis, simulation, design tools)
ROS_FREE = ("stage_sim", "stage_control.controllers", "stage_control", "stage_control.bags",
            "stage_control.design", "stage_control.identification", "stage_control.tuning")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def source_files() -> list[Path]:
    return sorted(p for top in ("stage_sim", "stage_control") for p in (ROOT / top).rglob("*.py"))


def is_module(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def package_of(module: str) -> str:
    """The layer package a module belongs to (``stage_control`` for the core modules)."""
    for depth in (2, 1):
        candidate = ".".join(module.split(".")[:depth])
        if candidate in RANK:
            return candidate
    raise AssertionError(f"{module} lies in no layer of LAYERS: place its package there")


def imported_modules(source: str, module: str, is_package: bool) -> set[str]:
    """Every module of ours that ``source`` (the text of ``module``) imports, anywhere in the file."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")[: len(module.split(".")) - node.level + (1 if is_package else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            # ``from stage_control import interface`` imports the module stage_control.interface
            submodules = [f"{target}.{alias.name}" for alias in node.names if is_module(f"{target}.{alias.name}")]
            found.update(submodules or [target])
    return {name for name in found if name.split(".")[0] in ("stage_sim", "stage_control")}


def violations(source: str, module: str, is_package: bool = False) -> list[str]:
    """The imports of ``module`` that point up, or sideways to a peer package."""
    own = package_of(module)
    problems = []
    for target in sorted(imported_modules(source, module, is_package)):
        theirs = package_of(target)
        if theirs != own and RANK[theirs] >= RANK[own]:
            where = "a peer of" if RANK[theirs] == RANK[own] else "above"
            problems.append(f"{module} imports {target}: {theirs} is {where} {own}")
    return problems


def test_every_package_has_a_layer_and_a_docstring_that_says_what_it_may_import():
    packages = {module_name(p) for p in source_files() if p.name == "__init__.py"}
    assert packages == set(RANK), "LAYERS and the package folders differ"
    for package in packages:
        init = ROOT.joinpath(*package.split(".")) / "__init__.py"
        doc = ast.get_docstring(ast.parse(init.read_text())) or ""
        assert "import" in " ".join(doc.splitlines()[:4]).lower(), f"{init}: say what the folder may import"


def test_no_module_imports_from_a_layer_above_or_from_a_peer():
    problems = []
    for path in source_files():
        problems += violations(path.read_text(), module_name(path), path.name == "__init__.py")
    assert not problems, "\n".join(problems)


def test_stage_sim_imports_no_ros_anywhere_not_even_inside_a_function():
    for path in (ROOT / "stage_sim").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([alias.name for alias in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not [n for n in names if n.split(".")[0] in ROS_PACKAGES], f"{path}: {names}"


def test_the_checker_finds_an_upward_a_sideways_and_a_relative_import():
    assert violations("from stage_control.cli.common import finite_float", "stage_control.interface")
    assert violations("import stage_control.nodes.base", "stage_sim.kernel")
    assert violations("from stage_control.design import stability", "stage_control.bags.analysis")
    assert violations("from ..nodes import base", "stage_control.bags.analysis")
    assert violations("from stage_control import simulation", "stage_sim.presets")
    assert not violations("from stage_control.bags import cdr", "stage_control.nodes.recorder_node")
    assert not violations("from . import protocol", "stage_control.bridge", is_package=True)


BLOCKED_IMPORT = """
import importlib, json, sys
blocked = set(sys.argv[1].split(","))

class NoRos:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in blocked:
            raise ImportError(f"{name} is made unimportable by the test")
        return None

sys.meta_path.insert(0, NoRos())
failures = {}
for name in sys.argv[2:]:
    try:
        importlib.import_module(name)
    except Exception as error:
        failures[name] = f"{type(error).__name__}: {error}"
print(json.dumps({"failures": failures, "loaded": sorted(sys.modules)}))
"""


def import_without_ros(modules: list[str]) -> dict:
    run = subprocess.run([sys.executable, "-c", BLOCKED_IMPORT, ",".join(ROS_PACKAGES), *modules],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.splitlines()[-1])


@pytest.mark.parametrize("layer", ["stage_sim", "stage_control.bags", "the pure layers"])
def test_the_lower_layers_import_with_rclpy_unimportable(layer):
    packages = ROS_FREE if layer == "the pure layers" else (layer,)
    modules = [module_name(p) for p in source_files() if package_of(module_name(p)) in packages]
    assert modules
    outcome = import_without_ros(modules)
    assert not outcome["failures"], outcome["failures"]
    loaded = outcome["loaded"]
    assert not [name for name in loaded if name.split(".")[0] in ROS_PACKAGES]
    if layer == "stage_sim":
        assert not [name for name in loaded if name.split(".")[0] == "stage_control"]


#: the package.xml key of every third-party package the code imports (rosdep keys of ros/rosdistro)
ROSDEP_KEYS = {
    "numpy": "python3-numpy", "scipy": "python3-scipy", "numba": "python3-numba",
    "matplotlib": "python3-matplotlib", "rosbags": "python3-rosbags-pip",
    "zstandard": "python3-rosbags-pip", "lz4": "python3-rosbags-pip",   # rosbags' own dependencies
    "yaml": "python3-yaml", "launch": "launch",
    "launch_ros": "launch_ros", "ament_index_python": "ament_index_python", "rclpy": "rclpy",
    "builtin_interfaces": "builtin_interfaces", "diagnostic_msgs": "diagnostic_msgs",
    "geometry_msgs": "geometry_msgs", "rcl_interfaces": "rcl_interfaces",
    "rosgraph_msgs": "rosgraph_msgs", "sensor_msgs": "sensor_msgs", "std_msgs": "std_msgs",
    "std_srvs": "std_srvs",
}
#: imported, without a rosdep key: named in a package.xml comment with how to install them
PIP_ONLY = {"dask", "distributed", "cvxpy"}


def test_package_xml_declares_every_third_party_package_the_code_imports():
    import xml.etree.ElementTree as ElementTree
    declared = {e.text for e in ElementTree.parse(ROOT / "package.xml").getroot()
                if e.tag in ("exec_depend", "depend")}
    comments = (ROOT / "package.xml").read_text()
    imported = set()
    for path in [*source_files(), ROOT / "launch" / "stage.launch.py"]:
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([alias.name for alias in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and not node.level else [])
            imported.update(name.split(".")[0] for name in names)
    third_party = imported - set(sys.stdlib_module_names) - {"stage_control", "stage_sim"}
    unknown = third_party - set(ROSDEP_KEYS) - PIP_ONLY
    assert not unknown, f"imported but neither in ROSDEP_KEYS nor PIP_ONLY: {sorted(unknown)}"
    missing = {ROSDEP_KEYS[name] for name in third_party - PIP_ONLY} - declared
    assert not missing, f"package.xml lacks <exec_depend> for {sorted(missing)}"
    assert all(name in comments for name in PIP_ONLY & third_party)
