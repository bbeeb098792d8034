"""Damped reset (4.21): reset PID plus derivative action on the motor velocity.

On a flexible stage the reset of the integral term makes the frictionless motor
mass ring, and the internal force on the stuck carriage can overshoot the
friction level, so the carriage slips again (Fig. 4.14).  Damping the motor,
``u += -Td1 Kc (y_motor' - r')``, keeps the internal force close to the reset
integrator force, which allows a much larger ``alpha`` without hunting
(Fig. 4.15).  In this package the gain ``Td1 Kc`` is ``kd_motor`` (N s/m), and
the motor velocity comes from the motor encoder.
"""
from __future__ import annotations

from stage_control.controllers.reset_pid import ResetPidController


class DampedResetController(ResetPidController):
    """Reset PID of (3.10)/(3.13) with the extra motor damping of the gain row (4.21)."""

    @property
    def mode(self) -> str:
        return "damped_reset"

    def _motor_damping(self, motor_relative: float) -> float:
        return self.config.kd_motor * motor_relative
