"""Divergence detection of the closed loop: when the controller must stop pushing (no ROS).

The controller node asks :meth:`DivergenceMonitor.check` once per sample, after
the control law has run and before the command goes out.  A non-empty answer is
a fault: the node commands 0 N from that sample on (with friction, the stage
comes to rest) and ends the running goal with ``FAULT``.  Four classes:

* **non-finite state**: a carriage reading, an arrived motor reading or the
  command is NaN or infinite;
* **outside the travel**: a reading beyond ``[travel_min - margin,
  travel_max + margin]`` (m); the margin leaves room for a small overshoot of a
  move to the end of the travel;
* **beyond the move** (with ``excursion_limit`` > 0): a carriage reading more than
  ``excursion_limit`` (m) outside the span the latest move covers: its start, its
  setpoint and where the carriage was at its first sample (and the span of a move it
  preempted).  It is the position error a servo drive calls a following-error fault,
  taken against the move's whole span so that a step reference does not trip it.  A
  loop that swings (too much delay for its gains) leaves that span long before it
  leaves the travel.  Set by :meth:`DivergenceMonitor.confine_to`; a fault lifts it
  (the travel still holds) until the node confines the hold that clears it.  The
  motor reading is not confined: on a flexible stage it runs ahead of the carriage by
  the spring's deflection (0.11 mm at the nano stage's 188 N);
* **saturated too long**: the command has sat at the output limit for more than
  ``saturation_timeout`` s of stage time without a break (the stage is stuck or
  pushing against something, and the integrator would wind on).

For the servo loop's records, :meth:`DivergenceMonitor.first_divergence` and
:meth:`DivergenceMonitor.passed` answer the same for a block of samples at once
(:func:`scan_divergence`, compiled from the kernel pieces that :meth:`check` runs).

:class:`GuardedController` is the strategy's controller as the node runs it,
behind the monitor: a fault resets every state the controller holds, so no
value of a faulted sample (a non-finite integral term above all) reaches a
later move, whatever strategy that move runs.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from stage_control.controllers import (
    ControlOutput, ControllerConfig, Measurement, PidController, ReferenceSample, make_controller)
from stage_sim.compiled import entry_point, kernel_piece


@dataclass(frozen=True)
class SafetyLimits:
    """Where the loop is considered diverged; lengths in m, times in s of stage time."""

    travel_min: float
    travel_max: float
    margin: float = 1.0e-3
    saturation_timeout: float = 1.0
    excursion_limit: float = 0.0   # m beyond the latest move's span; 0: not checked

    def problems(self) -> list[str]:
        """Every setting outside its allowed range, naming field and range."""
        out = []
        if not (math.isfinite(self.travel_min) and math.isfinite(self.travel_max)
                and self.travel_min < self.travel_max):
            out.append(f"travel=[{self.travel_min!r}, {self.travel_max!r}]: must be finite with "
                       "travel_min < travel_max (m)")
        if not (math.isfinite(self.margin) and 0.0 <= self.margin <= 1.0):
            out.append(f"travel_margin={self.margin!r} is outside the allowed range: [0, 1] m")
        if not (math.isfinite(self.saturation_timeout) and 0.0 < self.saturation_timeout <= 3600.0):
            out.append(f"saturation_timeout={self.saturation_timeout!r} is outside the allowed "
                       "range: (0, 3600] s")
        if not (math.isfinite(self.excursion_limit) and 0.0 <= self.excursion_limit <= 1.0):
            out.append(f"excursion_limit={self.excursion_limit!r} is outside the allowed range: "
                       "[0, 1] m (0: not checked)")
        return out


class DivergenceMonitor:
    """Remembers how long the command has been saturated; names the first divergence seen."""

    def __init__(self, limits: SafetyLimits) -> None:
        problems = limits.problems()
        if problems:
            raise ValueError("; ".join(problems))
        self.limits = limits
        self._saturated_since = math.nan   # at the output limit since (s), NaN when not
        self.move_span: tuple[float, float] | None = None   # m, (low, high) the carriage may use

    def reset(self) -> None:
        """Forget the saturation history and the move's span (after a fault)."""
        self._saturated_since = math.nan
        self.move_span = None

    def confine_to(self, *positions: float) -> None:
        """From now on a carriage reading more than ``excursion_limit`` outside the span of the
        finite ``positions`` (m) is a fault.  Without an ``excursion_limit``, or without a
        finite position, nothing is confined."""
        finite = [x for x in positions if math.isfinite(x)]
        if finite and self.limits.excursion_limit > 0.0:
            self.move_span = (min(finite), max(finite))
        else:
            self.move_span = None

    def release(self) -> None:
        """No span from now on (an experiment's open-loop pushes go where friction lets them)."""
        self.move_span = None

    def check(self, time: float, carriage: float, motor: float, force: float,
              saturated: bool) -> str:
        """The divergence at this sample, or an empty string.

        ``time`` in s, ``carriage``/``motor`` readings in m (``motor`` NaN when no
        motor reading arrived for this sample), ``force`` the command (N) and
        whether it sits at the output limit.
        """
        limits = self.limits
        if not _sound(carriage, motor, force, *self._allowed()):
            return self._divergence(carriage, motor, force)
        self._saturated_since = _saturated_since(time, saturated, self._saturated_since)
        if saturated and _too_long(time, self._saturated_since, limits.saturation_timeout):
            return (f"command saturated at {force:g} N for {time - self._saturated_since:g} s "
                    f"(> saturation_timeout {limits.saturation_timeout:g} s): command set to 0 N")
        return ""

    def first_divergence(self, time: np.ndarray, carriage: np.ndarray, motor: np.ndarray,
                         force: np.ndarray, saturated: np.ndarray) -> int:
        """:meth:`check` for a block of samples (contiguous arrays, in order) without changing
        the monitor: the index of the first it would fault, their count if none."""
        return scan_divergence(time, carriage, motor, force, saturated, self._saturated_since,
                               *self._allowed(), self.limits.saturation_timeout)[0]

    def passed(self, time: np.ndarray, carriage: np.ndarray, motor: np.ndarray,
               force: np.ndarray, saturated: np.ndarray) -> None:
        """:meth:`check` for a block of samples at none of which it faults (see
        :meth:`first_divergence`)."""
        self._saturated_since = scan_divergence(
            time, carriage, motor, force, saturated, self._saturated_since, *self._allowed(),
            self.limits.saturation_timeout)[1]

    def _allowed(self) -> tuple[float, float, float, float]:
        """The lowest and highest carriage reading, then motor reading, allowed (m): the travel
        widened by the margin; the carriage's also within the latest move's span widened by
        the excursion limit."""
        limits = self.limits
        low, high = limits.travel_min - limits.margin, limits.travel_max + limits.margin
        if self.move_span is None:
            return low, high, low, high
        return (max(low, self.move_span[0] - limits.excursion_limit),
                min(high, self.move_span[1] + limits.excursion_limit), low, high)

    def _divergence(self, carriage: float, motor: float, force: float) -> str:
        """The text of a sample that is not :func:`sound`."""
        limits = self.limits
        readings = [("carriage reading", carriage)]
        if not math.isnan(motor):
            readings.append(("motor reading", motor))
        for name, value in readings + [("command", force)]:
            if not math.isfinite(value):
                return f"non-finite {name} ({value!r}): command set to 0 N"
        _, _, low, high = self._allowed()
        outside = [(name, value) for name, value in readings if not low <= value <= high]
        if outside:
            name, value = outside[0]
            return (f"{name} {value!r} m outside the travel [{limits.travel_min:g}, "
                    f"{limits.travel_max:g}] m by more than the margin {limits.margin:g} m: "
                    "command set to 0 N")
        span_low, span_high = self.move_span
        return (f"carriage reading {carriage!r} m more than excursion_limit "
                f"{limits.excursion_limit:g} m outside [{span_low:g}, {span_high:g}] m, the span "
                "of the latest move or hold: command set to 0 N")


# The tests of a sample, written once: compiled into the block scan below, and run by Python
# (``.py_func``: for a few comparisons a compiled call costs more) in DivergenceMonitor.check,
# so no piece calls another (its ``py_func`` would call the compiled one).
@kernel_piece
def sound(carriage: float, motor: float, force: float, carriage_low: float, carriage_high: float,
          motor_low: float, motor_high: float) -> bool:
    """Finite readings and command, each reading within its ``[low, high]`` (m); ``motor`` NaN:
    no reading (NaN and infinity fail the comparisons)."""
    return (carriage_low <= carriage <= carriage_high and abs(force) < math.inf
            and (motor != motor or motor_low <= motor <= motor_high))


@kernel_piece
def saturated_since(time: float, saturated: bool, since: float) -> float:
    """At the output limit since (s; NaN: not) after a sample at ``time`` (s), ``since`` before."""
    if not saturated:
        return math.nan
    return time if math.isnan(since) else since


@kernel_piece
def too_long(time: float, since: float, timeout: float) -> bool:
    """At the output limit since ``since`` (s) for more than ``timeout`` (s) at ``time``."""
    return time - since > timeout


_sound, _saturated_since, _too_long = sound.py_func, saturated_since.py_func, too_long.py_func


@entry_point
def scan_divergence(time, carriage, motor, force, saturated, since, carriage_low, carriage_high,
                    motor_low, motor_high, timeout):
    """:meth:`DivergenceMonitor.check` for samples in order: how many come before the first it
    faults, and the saturated-since (s, NaN) after them."""
    for i in range(time.size):
        if not sound(carriage[i], motor[i], force[i], carriage_low, carriage_high, motor_low,
                     motor_high):
            return i, since
        after = saturated_since(time[i], saturated[i], since)
        if saturated[i] and too_long(time[i], after, timeout):
            return i, since
        since = after
    return time.size, since


class GuardedController:
    """One strategy's controller behind a :class:`DivergenceMonitor` (no ROS).

    * :meth:`prepare` gives the controller of the next move: the same one if the
      settings did not change (its state carries over), else a new one that takes
      over the integral term (bumpless across moves), clipped to what the new
      output and integral limits allow;
    * :meth:`step` runs one sample; a fault (the law's own, or the monitor's)
      gives 0 N, is kept in :attr:`fault` and resets the controller (integral term,
      filters, velocity windows, event counts) and the monitor;
    * :meth:`judge` is the monitor's half of :meth:`step`, for an output computed elsewhere;
    * :meth:`trip` faults for a reason found elsewhere (a silent encoder), with the
      same reset; :meth:`clear` ends the fault (``move/cancel``).

    While :attr:`fault` is set, :meth:`step` gives 0 N without running the law.
    """

    def __init__(self, config: ControllerConfig, sample_time: float, limits: SafetyLimits) -> None:
        self.monitor = DivergenceMonitor(limits)
        self.config = config
        self.sample_time = sample_time
        self.controller: PidController = make_controller(config, sample_time)
        self.fault = ""
        self.fault_count = 0

    def prepare(self, config: ControllerConfig, afresh: bool = False) -> PidController:
        """The controller of a move with ``config``; a new one (signal histories empty, the
        integral term carried over) when the settings change or ``afresh``."""
        if config != self.config or afresh:
            previous = self.controller
            self.config = config
            self.controller = make_controller(config, self.sample_time)
            if config.has_integrator:
                # bumpless across moves, but never a holding force the new settings could not
                # command (a move of other settings may have wound the integral term far up)
                limit = min(config.output_limit, config.integral_limit)
                self.controller.integral = min(max(previous.integral, -limit), limit)
        else:
            self.controller.start_move()
        return self.controller

    def step(self, measurement: Measurement, reference: ReferenceSample,
             shape=None) -> ControlOutput:
        """One sample; ``shape(output)`` may change the law's output before the monitor
        sees it (an identification experiment adds its excitation)."""
        if self.fault:
            return ControlOutput(0.0, math.nan, 0.0, self.controller.integral, 0.0,
                                 self.controller.mode, fault=self.fault)
        output = self.controller.update(measurement, reference)
        if shape is not None:
            output = shape(output)
        return self.judge(measurement, output)

    def judge(self, measurement: Measurement, output: ControlOutput) -> ControlOutput:
        """The law's ``output`` for ``measurement`` behind the monitor: a fault (the law's own or
        the monitor's) trips and gives 0 N.  :meth:`step` ends here; the servo loop's records,
        whose law ran in the loop, come here directly."""
        fault = output.fault or self.monitor.check(
            measurement.time, measurement.load_position, measurement.motor_position,
            output.force, output.saturated)
        if fault:
            self.trip(fault)
            output = dataclasses.replace(output, force=0.0, fault=fault)
        return output

    def trip(self, reason: str) -> None:
        """Fault for ``reason``: 0 N from now on, every state of the controller reset."""
        self.fault = reason
        self.fault_count += 1
        self.controller.reset()
        self.monitor.reset()

    def clear(self) -> str:
        """End the fault (the next move starts from a reset controller); returns it."""
        fault, self.fault = self.fault, ""
        return fault
