"""PD-to-PID switching (4.20): high-gain PD to approach, then low-gain PID, switched once.

A flexible stage with friction on the carriage tolerates a higher gain under PD
than under PID before it hunts (Figs 4.5/4.6), but PD leaves an error.  So the
move starts with PD (``pd_kp``, ``pd_kd``) and switches to PID (``kp, ki, kd``)
once the carriage is stuck for good, which is when all of (4.20) hold:

    (4.20a)  x2' = 0                (the stick test's velocity, controllers.signals)
    (4.20b)  d/dt F_int = 0         (a local maximum of |F_int|: it rose, then fell,
                                     all three samples in stick)
    (4.20c)  |F_int| <= F_s         (``friction_level``)

with the internal force on the carriage (4.19), from one of two sources:

    acceleration:  F_int = u - m1 x1''                  (motor encoder, ``motor_mass``)
    model:         F_int = k (x2 - x1) + d (x2' - x1')  (``coupling_stiffness``/``_damping``)

While stuck under PD the force is constant and the motor rings down, so the
first peak of ``|F_int|`` below ``F_s`` means the carriage will stay stuck.
The peak must lie inside the stick: the sample before it, the peak and the
sample after are all read as stuck.  The instant the carriage sticks, ``|F_int|``
stops rising with a kink (the friction takes over the load), and that kink
is not the maximum (4.20b) asks for: the motor is still swinging, and the
internal force can rise past F_s again and break the carriage loose.
The switch is armed only once the carriage has moved: the stick before the
move starts is not the stick the strategy waits for.
The switch is bumpless: the integral term starts at the value that keeps the
output continuous, so the still-stuck carriage sees no force step.
"""
from __future__ import annotations

import math

from stage_sim.compiled import kernel_piece, python_twin

from stage_control.controllers.config import ControllerConfig
from stage_control.controllers.pid import PidController
from stage_control.controllers.signals import SecondDifference


@kernel_piece
def internal_force_from_model(stiffness, damping, load_position, motor_position, load_velocity,
                              motor_velocity):
    """F_int = k (x2 - x1) + d (x2' - x1') of (4.19), N, from the coupling model."""
    return stiffness * (load_position - motor_position) + damping * (load_velocity - motor_velocity)


@kernel_piece
def internal_force_from_acceleration(previous_force, earlier_force, motor_mass, motor_acceleration):
    """F_int = u - m1 x1'' of (4.19), N; ``u`` is the mean of the two commands around the
    previous sample, where the second difference is centred."""
    applied = 0.5 * (previous_force + earlier_force)
    return applied - motor_mass * motor_acceleration


@kernel_piece
def switching_condition(armed, still_samples, before, peak, after, friction_level):
    """All of (4.20) on the last three ``|F_int|`` (N): carriage still (a), a peak (b), below F_s (c).

    ``armed`` is False until the carriage has moved in this move; ``still_samples``
    counts the samples up to this one whose stick velocity read zero, and all
    three must be among them.
    """
    peaked = peak > before and after <= peak
    return armed and still_samples >= 3 and peaked and peak <= friction_level


_internal_force_from_model, _internal_force_from_acceleration, _switching_condition = (
    python_twin(internal_force_from_model), python_twin(internal_force_from_acceleration),
    python_twin(switching_condition))


class SwitchedController(PidController):
    """PD (``pd_kp``, ``pd_kd``) until the switching conditions (4.20), then PID."""

    def __init__(self, config: ControllerConfig, sample_time: float) -> None:
        super().__init__(config, sample_time)
        self._motor_acceleration = SecondDifference(sample_time)
        self._switched = False
        self._armed = False
        self._still_samples = 0
        self._pd_gains: tuple[ControllerConfig, ControllerConfig] | None = None
        self._forces: list[float] = []
        self._internal_forces: list[float] = []

    @property
    def mode(self) -> str:
        return "pid" if self._switched else "pd"

    def reset(self) -> None:
        super().reset()
        self._motor_acceleration.reset()
        self._switched = False
        self._armed = False
        self._still_samples = 0
        self._forces = []
        self._internal_forces = []

    def start_move(self) -> None:
        """Every move starts in PD and switches once (4.20)."""
        self._switched = False
        self._armed = False
        self._still_samples = 0
        self._internal_forces = []

    def _gains(self) -> ControllerConfig:
        if self._switched:
            return self.config
        if self._pd_gains is None or self._pd_gains[0] is not self.config:
            # built once per configuration, not on every sample
            self._pd_gains = (self.config, self.config.with_changes(kp=self.config.pd_kp,
                                                                    kd=self.config.pd_kd))
        return self._pd_gains[1]

    def internal_force(self, measurement, load_velocity: float, motor_velocity: float) -> float | None:
        """F_int of (4.19) in N at this sample (``None`` until it can be computed)."""
        config = self.config
        if config.internal_force_source == "model":
            return _internal_force_from_model(config.coupling_stiffness, config.coupling_damping,
                                             measurement.load_position, measurement.motor_position,
                                             load_velocity, motor_velocity)
        acceleration = self._motor_acceleration.update(measurement.motor_position)
        if acceleration is None or len(self._forces) < 2:
            return None
        return _internal_force_from_acceleration(self._forces[-1], self._forces[-2], config.motor_mass,
                                                acceleration)

    def _discrete_step(self, measurement, error, load_velocity, relative_velocity, motor_relative,
                       stick_relative):
        if self._switched:
            return None
        self._armed = self._armed or load_velocity != 0.0
        self._still_samples = self._still_samples + 1 if self.stick_velocity == 0.0 else 0
        motor_velocity = motor_relative + (load_velocity - relative_velocity)
        force = self.internal_force(measurement, load_velocity, motor_velocity)
        if force is None:
            return None
        history = self._internal_forces
        history.append(abs(force))
        del history[:-3]
        if len(history) < 3 or not _switching_condition(self._armed, self._still_samples, *history,
                                                        self.config.friction_level):
            return None
        self._switch_bumplessly(error, relative_velocity)
        return self._record("switch", measurement.time, error, internal_force=math.copysign(
            history[1], force), friction_level=self.config.friction_level)

    def _switch_bumplessly(self, error: float, relative_velocity: float) -> None:
        pd = self._gains()
        held_force = -pd.kp * error - pd.kd * relative_velocity
        self._switched = True
        self.integral = self._clamp_integral(
            held_force - (-self.config.kp * error - self.config.kd * relative_velocity))

    def update(self, measurement, reference):
        output = super().update(measurement, reference)
        self._forces.append(output.force)
        del self._forces[:-2]
        return output
