"""Discrete PID on quantised measurements (3.7 / 4.3), the base of every strategy.

At each sample ``k`` (sample time ``Ts``), with ``e = y_load - r`` and the load
velocity relative to the reference ``v = y_load' - r'``:

    p = -kp e,   d = -kd v - kd_motor (y_motor' - r'),   u = sat(p + i + d)
    i <- i + Ts (-ki e) + anti-windup correction

The integral *term* ``i`` (N) is the stored state, not the error integral, so a
change of ``ki`` between moves does not make the output jump.  The derivative
acts on the measurement (minus the smooth reference velocity), so a setpoint
step gives no derivative kick.  The output saturates at ``output_limit``; the
anti-windup strategy decides what the integrator does meanwhile:

* ``none``: integrate regardless;
* ``clamping``: keep ``i`` within ``[-u_max - (p + d), u_max - (p + d)]`` so the
  unsaturated output never exceeds the limit;
* ``back_calculation``: ``i' = -ki e + (u - u_unsat) / T_t`` (tracking time ``T_t``);
* ``conditional_integration``: stop integrating while the output is saturated
  and the error would drive it further into saturation.

``integral_limit`` clamps ``i`` in every strategy.  A non-finite measurement or
reference is refused: the output is 0 N (with friction, the stage stops), the
fault is reported, and the state is left as it was.

The finite-command rule: the command is always finite and within
``[-output_limit, output_limit]``.  If the unsaturated output ``p + i + d`` is
not finite (an overflow, a NaN), the output is 0 N with a fault, and the
integral term keeps its value from before the sample.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from stage_control.controllers.config import ANTIWINDUP, ControllerConfig
from stage_control.controllers.laws import integral_flow, saturate
from stage_sim.compiled import python_twin

_integral_flow, _saturate = python_twin(integral_flow), python_twin(saturate)
from stage_control.controllers.signals import (
    CountIntervalVelocity, DifferenceVelocity, FirstOrderLowPass)


@dataclass(frozen=True)
class Measurement:
    """Encoder readings at one sample: time (s), positions (m)."""

    time: float
    load_position: float
    motor_position: float = math.nan


@dataclass(frozen=True)
class ReferenceSample:
    """Reference position (m) and its velocity (m/s) at one sample."""

    position: float
    velocity: float = 0.0


@dataclass(frozen=True)
class ControllerEvent:
    """A discrete event of the hybrid controller: a reset or a switch."""

    kind: str
    time: float
    error: float
    values: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ControlOutput:
    """What the controller computed for one sample; forces in N, error in m."""

    force: float
    error: float
    proportional: float
    integral: float
    derivative: float
    mode: str
    saturated: bool = False
    event: ControllerEvent | None = None
    fault: str = ""


class PidController:
    """PID (and PD when ``strategy == 'pd'``) running at a fixed sample time."""

    def __init__(self, config: ControllerConfig, sample_time: float) -> None:
        if not (math.isfinite(sample_time) and sample_time > 0.0):
            raise ValueError(f"sample_time={sample_time!r}: must be > 0 s")
        problems = config.problems()
        if problems:
            raise ValueError("; ".join(problems))
        self.config = config
        self.sample_time = sample_time
        self.events: list[ControllerEvent] = []
        self._event_counts: dict[str, int] = {}
        self.integral = 0.0
        self._load_velocity = DifferenceVelocity(sample_time, config.velocity_window)
        self._motor_velocity = DifferenceVelocity(sample_time, config.velocity_window)
        self._stick_velocity = CountIntervalVelocity(sample_time, config.stick_time)
        self.stick_velocity = 0.0   # m/s, the stick test's estimate at the last sample
        self._derivative_filter = FirstOrderLowPass(sample_time, config.derivative_filter_time)
        self._last_force = 0.0

    # -- public API -----------------------------------------------------------------
    @property
    def mode(self) -> str:
        """Name of the control law in use now."""
        return "pd" if not self.config.has_integrator else "pid"

    @property
    def reset_count(self) -> int:
        """Number of integrator resets so far."""
        return self._event_counts.get("reset", 0)

    @property
    def switch_count(self) -> int:
        """Number of strategy switches so far."""
        return self._event_counts.get("switch", 0)

    def reset(self) -> None:
        """Back to the initial state (integrator empty, no history, no events)."""
        self.integral = 0.0
        self.events = []
        self._event_counts = {}
        self._load_velocity.reset()
        self._motor_velocity.reset()
        self._stick_velocity.reset()
        self._derivative_filter.reset()
        self._last_force = 0.0

    def start_move(self) -> None:
        """A new move begins with the same settings (the state carries over, bumplessly)."""

    def retune(self, config: ControllerConfig) -> None:
        """Adopt new gains bumplessly (the integral term is kept); refuses bad values."""
        problems = config.problems()
        if problems:
            raise ValueError("; ".join(problems))
        if config.strategy != self.config.strategy:
            raise ValueError(f"strategy={config.strategy!r}: retune keeps the strategy "
                             f"{self.config.strategy!r}; build a new controller instead")
        self.config = config
        self._derivative_filter = FirstOrderLowPass(self.sample_time, config.derivative_filter_time)
        self._stick_velocity.hold_samples = CountIntervalVelocity(
            self.sample_time, config.stick_time).hold_samples

    def update(self, measurement: Measurement, reference: ReferenceSample) -> ControlOutput:
        """One sample: returns the force to hold until the next sample."""
        fault = self._fault(measurement, reference)
        if fault:
            self._last_force = 0.0
            return ControlOutput(0.0, math.nan, 0.0, self.integral, 0.0, self.mode, fault=fault)
        error = measurement.load_position - reference.position
        load_velocity = self._load_velocity.update(measurement.load_position)
        relative_velocity = load_velocity - reference.velocity
        self.stick_velocity = self._stick_velocity.update(measurement.load_position)
        stick_relative = self.stick_velocity - reference.velocity
        motor_relative = math.nan
        if self.config.needs_motor_encoder:
            motor_relative = self._motor_velocity.update(measurement.motor_position) - reference.velocity
        event = self._discrete_step(measurement, error, load_velocity, relative_velocity, motor_relative,
                                    stick_relative)
        gains = self._gains()
        proportional = -gains.kp * error
        derivative = self._derivative_filter.update(
            -gains.kd * relative_velocity - self._motor_damping(motor_relative))
        unsaturated = proportional + self.integral + derivative
        if not math.isfinite(unsaturated):
            self._last_force = 0.0
            return ControlOutput(0.0, error, proportional, self.integral, derivative, self.mode,
                                 event=event, fault=f"non-finite command ({unsaturated!r} N = "
                                 f"p {proportional!r} + i {self.integral!r} + d {derivative!r}): "
                                 "command set to 0 N")
        limit = self.config.output_limit
        force = min(max(unsaturated, -limit), limit)
        output = ControlOutput(force, error, proportional, self.integral, derivative, self.mode,
                               saturated=force != unsaturated, event=event)
        self._flow(error, proportional, derivative, force, unsaturated)
        self._last_force = force
        return output

    # -- hooks for the hybrid strategies -----------------------------------------------
    def _gains(self) -> ControllerConfig:
        """Gain set in use now (the switched strategy changes it)."""
        return self.config

    def _motor_damping(self, motor_relative: float) -> float:
        """Extra damping force on the motor velocity (damped reset, 4.21)."""
        return 0.0

    def _integral_rate(self, error: float) -> float:
        """Rate of the integral term, ``i' = -ki e`` (N/s)."""
        return -self._gains().ki * error

    def _discrete_step(self, measurement, error, load_velocity, relative_velocity, motor_relative,
                       stick_relative):
        """Jumps of a hybrid strategy before the output is formed; PID has none.

        ``stick_relative`` (m/s) is the stick test's velocity minus the reference velocity."""
        return None

    def _record(self, kind: str, time: float, error: float, **values) -> ControllerEvent:
        event = ControllerEvent(kind, time, error, values)
        self.events.append(event)
        self._event_counts[kind] = self._event_counts.get(kind, 0) + 1
        return event

    # -- internals ----------------------------------------------------------------------
    def _fault(self, measurement: Measurement, reference: ReferenceSample) -> str:
        checks = [("load_position", measurement.load_position),
                  ("reference.position", reference.position),
                  ("reference.velocity", reference.velocity)]
        if self.config.needs_motor_encoder:
            checks.append(("motor_position", measurement.motor_position))
        for name, value in checks:
            if not math.isfinite(value):
                return f"non-finite {name} ({value!r}): command set to 0 N, state kept"
        return ""

    def _clamp_integral(self, value: float) -> float:
        return _saturate(value, self.config.integral_limit)

    def _flow(self, error, proportional, derivative, force, unsaturated) -> None:
        """Discrete flow of the integral term over one sample (forward Euler)."""
        if self.mode == "pd":
            return
        config = self.config
        self.integral = _integral_flow(
            self.integral, self._integral_rate(error), proportional, derivative, force, unsaturated,
            self.sample_time, ANTIWINDUP.index(config.antiwindup), config.tracking_time,
            config.output_limit, config.integral_limit)
