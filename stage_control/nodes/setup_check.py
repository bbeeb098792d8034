"""Start-up cross-checks of a stage's setup: the plant and the controller must agree (no ROS).

The plant, the encoders and the controller each take ``preset``, and plant and
controller each take ``sample_time`` and ``mode``.  A setup that gives them
different values starts and then misbehaves (a controller at 1 ms on a plant at
2 ms reads every stamp as another sample; a realtime controller on a lockstep
plant faults "carriage encoder silent"), so it is refused before anything runs:

* :func:`file_problem` checks a parameter file (``stage-bringup`` and the launch
  file call it before they start a process; the refusal is one line, exit 2);
* :func:`run_config_problem` checks the plant's latched ``run_config`` against the
  controller's own values (a controller started by hand: it refuses moves while
  they disagree, see msg_docs/parameters.md).

A value a node's section does not set is the node's default: ``preset``
``nano_stage``, ``mode`` ``lockstep``, ``sample_time`` the preset's.
"""
from __future__ import annotations

from stage_control import interface
from stage_sim.presets import get_preset

DEFAULT_PRESET = "nano_stage"
DEFAULT_MODE = "lockstep"
#: nodes whose preset must be the plant's
PRESET_NODES = (interface.MOTOR_ENCODER_NODE, interface.CARRIAGE_ENCODER_NODE,
                interface.CONTROLLER_NODE)


def section(document: dict, node: str) -> dict | None:
    """The parameters a file gives ``node``: its ``/**`` section overlaid by its own
    (``/**/node``, ``/ns/node``, ``node``); ``None`` when the file names the node nowhere."""
    merged, named = {}, False
    for key in sorted(document, key=lambda k: str(k).rsplit("/", 1)[-1] == node):
        entry = document[key]
        parameters = entry.get("ros__parameters") if isinstance(entry, dict) else None
        if not isinstance(parameters, dict):
            continue
        last = str(key).rsplit("/", 1)[-1]
        if last == node:
            named = True
            merged.update(parameters)
        elif last == "**":
            merged.update(parameters)
    return merged if named else None


def effective(parameters: dict) -> dict:
    """``preset``, ``mode`` and ``sample_time`` of one node, with the defaults filled in."""
    preset = str(parameters.get("preset", DEFAULT_PRESET))
    values = {"preset": preset, "mode": str(parameters.get("mode", DEFAULT_MODE))}
    sample_time = parameters.get("sample_time")
    if sample_time is None:
        try:
            sample_time = get_preset(preset).sample_time
        except ValueError:
            sample_time = None   # an unknown preset: the node itself refuses it at start
    values["sample_time"] = sample_time
    return values


def mismatch(plant: dict, other: dict, node: str, names=("preset", "mode", "sample_time")) -> str:
    """One line naming the first value ``node`` and the plant disagree on, or an empty string."""
    for name in names:
        if name in other and name in plant and other[name] != plant[name]:
            unit = " s" if name == "sample_time" else ""
            return (f"{node} {name} {other[name]!r}{unit} does not match plant {name} "
                    f"{plant[name]!r}{unit}")
    return ""


def file_problem(document: dict) -> str:
    """The first disagreement of the plant with the encoders and the controller in a parameter
    file's ``document``, or an empty string (also when the file has no plant: a bridge setup)."""
    plant_section = section(document, interface.PLANT_NODE)
    if plant_section is None:
        return ""
    plant = effective(plant_section)
    for node in PRESET_NODES:
        parameters = section(document, node)
        if parameters is None:
            continue
        names = ("preset", "mode", "sample_time") if node == interface.CONTROLLER_NODE else ("preset",)
        problem = mismatch(plant, effective(parameters), node, names)
        if problem:
            return problem
    return ""


def params_file_problem(path) -> str:
    """:func:`file_problem` of the parameter file at ``path`` (a file that cannot be read or
    parsed is left to the nodes, which name it when they start)."""
    import yaml
    try:
        with open(path, encoding="utf-8") as stream:
            document = yaml.safe_load(stream)
    except (OSError, yaml.YAMLError):
        return ""
    return file_problem(document) if isinstance(document, dict) else ""


def run_config_problem(run_config: dict, controller: dict) -> str:
    """Why the controller's ``preset``/``mode``/``sample_time`` (``controller``) disagree with the
    plant's ``run_config`` payload (its ``parameters``), or an empty string."""
    parameters = run_config.get("parameters")
    if not isinstance(parameters, dict):
        return ""
    plant = {name: parameters[name] for name in ("preset", "mode", "sample_time") if name in parameters}
    return mismatch(plant, controller, interface.CONTROLLER_NODE)
