"""PD-to-PID switching (4.20): high-gain PD to approach, then low-gain PID, switched once.

A flexible stage with friction on the carriage tolerates a higher gain under PD
than under PID before it hunts (Figs 4.5/4.6), but PD leaves an error.  So the
move starts with PD (``pd_kp``, ``pd_kd``) and switches to PID (``kp, ki, kd``)
once the carriage is stuck for good, which is when all of (4.20) hold:

    (4.20a)  x2' = 0                (the stick test's velocity, controllers.signals)
    (4.20b)  d/dt F_int = 0         at a peak or on a plateau of |F_int| (below)
    (4.20c)  |F_int| <= F_s         (``friction_level``)

with the internal force on the carriage (4.19), from one of two sources:

    acceleration:  F_int = u - m1 x1''                  (motor encoder, ``motor_mass``)
    model:         F_int = k (x2 - x1) + d (x2' - x1')  (``coupling_stiffness``/``_damping``)

d/dt F_int = 0 is tested in one of two ways, whichever comes first:

* peak: a local maximum of ``|F_int|`` (it rose, then fell) with the stick
  test reading zero at the sample before it, at it and after it, once the
  carriage has moved in this move.  This is the case of Fig. 4.11: stuck under
  PD, the command holds and the frictionless motor rings down, so the first
  peak below F_s means the carriage stays stuck.  The kink as the carriage
  first sticks is not that peak: there the motor still swings and can pull
  the carriage loose again (the maximum must lie inside the stick).
* plateau: ``|F_int|`` and the command both stay within
  ``switch_force_tolerance`` of their first values for ``switch_hold_time``,
  with the reference at rest.  Under PD (no integrator) a command that does
  not change means the carriage does not move by more than the tolerance over
  ``pd_kp``, which is how (4.20a) reads here: the count-interval stick test
  can see a carriage that stands on an encoder edge and dithers by one count
  as moving for ever.  This is the case of a stage whose internal force has no
  peak: with the friction at a heavily damped motor (the nano stage), the motor
  stops without ringing and F_int simply stands still, and a step whose PD
  force stays below F_s (nano_stage_fig38) never moves the stage at all.  A
  command and F_int that stand still below F_s with nothing moving is a rest
  point of the PD loop: PD cannot leave it, so PID must take over.  The
  tolerance should lie above what one carriage count changes the command
  (``pd_kp`` times the resolution) and below the change one motor count makes
  of ``m1 x1''`` (so a motor that still moves breaks the plateau); the hold
  time should cover the ring-down of the lighter mass on the coupling.

For the PD phase to end near the target it must break the stage loose:
``pd_kp`` times the step must exceed F_s, and ``pd_kp`` must stay below the
gain at which the loop without friction limit-cycles (the presets' sources
give the numbers).  :attr:`SwitchedController.missing_condition` says which
condition the PD phase still waits for.  The switch is bumpless: the integral
term starts at the value that keeps the output continuous, so the still-stuck
carriage sees no force step.
"""
from __future__ import annotations

import math

from stage_sim.compiled import kernel_piece, python_twin

from stage_control.controllers.config import ControllerConfig
from stage_control.controllers.pid import PidController
from stage_control.controllers.laws import stick_hold_samples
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
def plateau_update(count, force_level, command_level, force, command, tolerance):
    """One sample of the plateau test of (4.20a-b): returns the new ``(count, force_level, command_level)``.

    ``count`` is the number of samples in a row whose ``|F_int|`` (``force``, N)
    and last command (``command``, N) both stayed within ``tolerance`` (N) of
    their values at the first of them; a sample outside starts a new plateau.
    """
    if count > 0 and abs(force - force_level) <= tolerance and abs(command - command_level) <= tolerance:
        return count + 1, force_level, command_level
    return 1, force, command


#: what :func:`missing_switch_condition` returns, by number (0: none missing)
SWITCH_CONDITIONS = ("", "4.20a", "4.20b", "4.20c")
#: the missing condition as the feedback and the diagnostics state it
SWITCH_CONDITION_TEXT = ("", "4.20a: the carriage is not in stick",
                         "4.20b: |F_int| has neither peaked in stick nor held a plateau for "
                         "switch_hold_time",
                         "4.20c: |F_int| is above friction_level")


@kernel_piece
def missing_switch_condition(armed, still_samples, before, peak, after, friction_level,
                             plateau_samples, hold_samples, reference_still):
    """Which of (4.20) fails on the last three ``|F_int|`` (N): 0 when all hold.

    d/dt F_int = 0 (b) holds at a peak inside a stick (it rose, then fell, the
    stick test read zero for all three samples, ``still_samples``, and the
    carriage has moved in this move, ``armed``) or on a plateau of
    ``plateau_samples >= hold_samples`` with the reference at rest, which also
    stands for x2' = 0 (a): a command steady within the tolerance keeps the
    carriage within tolerance / pd_kp.  Returns 3 when the peak or the plateau
    is above F_s (c), else 1 while the carriage moves (a), 2 while it is still
    but ``|F_int|`` has neither peaked nor held (b).
    """
    peaked = armed and still_samples >= 3 and peak > before and after <= peak
    level = reference_still and plateau_samples >= hold_samples
    if peaked or level:
        return 3 if (peak if peaked else after) > friction_level else 0
    return 1 if still_samples < 3 else 2


_internal_force_from_model, _internal_force_from_acceleration = (
    python_twin(internal_force_from_model), python_twin(internal_force_from_acceleration))
_plateau_update, _missing_switch_condition = (
    python_twin(plateau_update), python_twin(missing_switch_condition))
_stick_hold_samples = python_twin(stick_hold_samples)


class SwitchedController(PidController):
    """PD (``pd_kp``, ``pd_kd``) until the switching conditions (4.20), then PID."""

    def __init__(self, config: ControllerConfig, sample_time: float) -> None:
        super().__init__(config, sample_time)
        self._motor_acceleration = SecondDifference(sample_time)
        self._switched = False
        self._pd_gains: tuple[ControllerConfig, ControllerConfig] | None = None
        self._forces: list[float] = []
        self.start_move()

    @property
    def mode(self) -> str:
        return "pid" if self._switched else "pd"

    @property
    def missing_condition(self) -> str:
        """The condition of (4.20) the PD phase waits for ("4.20a", "4.20b", "4.20c"; "" once switched)."""
        return SWITCH_CONDITIONS[self._missing]

    def switch_wait(self, time: float) -> dict | None:
        """While the PD phase waits for (4.20): how long (s, up to ``time``) and for what; else ``None``."""
        if self._switched or self._pd_since is None:
            return None
        return {"switch_wait_s": time - self._pd_since,
                "switch_missing": SWITCH_CONDITION_TEXT[self._missing]}

    def reset(self) -> None:
        super().reset()
        self._motor_acceleration.reset()
        self._forces = []
        self.start_move()

    def start_move(self) -> None:
        """Every move starts in PD and switches once (4.20)."""
        self._switched = False
        self._armed = False
        self._still_samples = 0
        self._plateau = (0, 0.0, 0.0)
        self._missing = 1
        self._pd_since = None
        self._internal_forces: list[float] = []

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
        config = self.config
        if self._pd_since is None:
            self._pd_since = measurement.time
        self._armed = self._armed or load_velocity != 0.0
        self._still_samples = self._still_samples + 1 if self.stick_velocity == 0.0 else 0
        motor_velocity = motor_relative + (load_velocity - relative_velocity)
        force = self.internal_force(measurement, load_velocity, motor_velocity)
        if force is None:
            return None
        history = self._internal_forces
        history.append(abs(force))
        del history[:-3]
        last_command = self._forces[-1] if self._forces else 0.0
        self._plateau = _plateau_update(*self._plateau, abs(force), last_command,
                                        config.switch_force_tolerance)
        if len(history) < 3:
            return None
        self._missing = _missing_switch_condition(
            self._armed, self._still_samples, *history, config.friction_level, self._plateau[0],
            _stick_hold_samples(config.switch_hold_time, self.sample_time),
            load_velocity - relative_velocity == 0.0)
        if self._missing:
            return None
        self._switch_bumplessly(error, relative_velocity)
        return self._record("switch", measurement.time, error, internal_force=math.copysign(
            history[1], force), friction_level=config.friction_level)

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
