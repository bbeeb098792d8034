"""Setpoint controllers for stages with friction: PD, PID, reset PID, PD-to-PID, damped reset, IC-aware PID.

May import stage_sim only (its compiled helpers); no ROS.

Every controller is a plain object fed one quantised measurement per sample
(:meth:`PidController.update`).
"""
from __future__ import annotations

from stage_control.controllers.config import (
    ANTIWINDUP, STRATEGIES, ControllerConfig, gains_from_overall)
from stage_control.controllers.damped_reset import DampedResetController
from stage_control.controllers.ic_pid import IcPidController
from stage_control.controllers.pid import (
    ControlOutput, ControllerEvent, Measurement, PidController, ReferenceSample)
from stage_control.controllers.reset_pid import ResetPidController
from stage_control.controllers.switched import SwitchedController

_CLASSES = {
    "pd": PidController,
    "pid": PidController,
    "reset_pid": ResetPidController,
    "switched": SwitchedController,
    "damped_reset": DampedResetController,
    "ic_pid": IcPidController,
}


def make_controller(config: ControllerConfig, sample_time: float) -> PidController:
    """The controller of ``config.strategy`` (raises ``ValueError`` naming bad fields)."""
    problems = config.problems()
    if problems:
        raise ValueError("; ".join(problems))
    return _CLASSES[config.strategy](config, sample_time)


__all__ = [
    "ANTIWINDUP", "STRATEGIES", "ControlOutput", "ControllerConfig", "ControllerEvent",
    "DampedResetController", "IcPidController", "Measurement", "PidController", "ReferenceSample",
    "ResetPidController", "SwitchedController", "gains_from_overall", "make_controller",
]
