"""Setpoint controllers for stages with friction: PD, PID, reset PID, PD-to-PID, damped reset, IC-aware PID,
reset PID with presliding feedforward.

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
from stage_control.controllers.presliding_reset import PreslidingResetController
from stage_control.controllers.reset_pid import ResetPidController
from stage_control.controllers.switched import SwitchedController

_CLASSES = {
    "pd": PidController,
    "pid": PidController,
    "reset_pid": ResetPidController,
    "switched": SwitchedController,
    "damped_reset": DampedResetController,
    "ic_pid": IcPidController,
    "presliding_reset": PreslidingResetController,
}


def make_controller(config: ControllerConfig, sample_time: float) -> PidController:
    """The controller of ``config.strategy`` (raises ``ValueError`` naming bad fields)."""
    problems = config.problems()
    if problems:
        raise ValueError("; ".join(problems))
    return _CLASSES[config.strategy](config, sample_time)


def warm_up(sample_time: float) -> None:
    """Run each strategy's law for a few samples of a made-up move and throw the result away.

    The compiled pieces load from numba's cache on their first call, about half a second
    in all; a realtime loop calls this at start-up so that its first sample does not wait
    for them (and its silence watchdog does not fire).
    """
    for strategy in STRATEGIES:
        try:
            controller = make_controller(ControllerConfig(strategy=strategy), sample_time)
        except ValueError:   # a strategy whose defaults need more settings: loaded on first use
            continue
        for k in range(8):
            position = 1.0e-9 * (k % 3)
            controller.update(Measurement(k * sample_time, position, position),
                              ReferenceSample(1.0e-6, 0.0))


__all__ = [
    "ANTIWINDUP", "STRATEGIES", "ControlOutput", "ControllerConfig", "ControllerEvent",
    "DampedResetController", "IcPidController", "Measurement", "PidController", "PreslidingResetController",
    "ReferenceSample",
    "ResetPidController", "SwitchedController", "gains_from_overall", "make_controller", "warm_up",
]
