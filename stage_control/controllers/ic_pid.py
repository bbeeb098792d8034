"""Initial-condition-aware high-gain PID (Sec. 5.2): PD outside the setpoint's basin, high-gain PID inside it.

The bifurcation sweeps of Sec. 4.4 show that a PID gain above the fold (Kc = 2730
on the benchmark) hunts only from large errors: the unstable limit cycle
separates the setpoint's basin from the stable cycle's (Figs 4.7/4.8).  Inside
that basin the high gain is safe, and its larger integral gain fills and
empties the integrator faster, so the stick phases are shorter.

This strategy approximates the idea on measured signals:

* outside the basin: PID with ``kp, ki, kd``, a gain below the fold (the
  benchmark's Kc = 2500), which reaches the setpoint from any start without a
  limit cycle (Fig. 4.6);
* the switching surface: the carriage is stuck (the stick test reads zero
  velocity, the reference at rest) with ``|e| <= basin_error``;
* inside: PID with ``basin_gain`` times ``kp, ki, kd`` (``Kc`` scaled with
  ``Td``, ``Ti`` kept, the overall-gain form 4.3), once per move, switched
  bumplessly (the integral term takes up the change of the P and D terms).

``basin_error`` comes from a basin sweep of the high gain (``stage-sweep
--basin``, :func:`stage_control.design.sweep.basin_sweep`): the largest initial
error, from rest, below which every swept start settles in the band.  That is a
one-dimensional cut through the unstable branch (at rest, motor and carriage at
the same error, integral term empty), not the surface in the full state space:
at the switch the integral term holds the friction and the motor sits off the
carriage by ``F / k``.  The sweep over the sweep's initial conditions
(docs/design_tools.md) is the check of what that approximation does.  A move
that starts inside the surface (a small step from rest) goes straight to the
high gain once the stick test reads zero.
"""
from __future__ import annotations

from stage_sim.compiled import kernel_piece, python_twin

from stage_control.controllers.pid import PidController


@kernel_piece
def in_basin(error, stick_velocity, reference_velocity, basin_error):
    """The switching surface: stuck (stick velocity 0, reference at rest) with ``|e| <= basin_error`` (m)."""
    return stick_velocity == 0.0 and reference_velocity == 0.0 and abs(error) <= basin_error


@kernel_piece
def bumpless_integral(integral, error, relative_velocity, kp, kd, gain):
    """The integral term (N) that keeps ``-kp e - kd v + i`` continuous when ``kp, kd`` grow ``gain`` times."""
    return integral + (gain - 1.0) * (kp * error + kd * relative_velocity)


_in_basin, _bumpless_integral = python_twin(in_basin), python_twin(bumpless_integral)


class IcPidController(PidController):
    """PID (``kp, ki, kd``) until the state reaches the basin (``basin_error``), then ``basin_gain`` times it."""

    def __init__(self, config, sample_time: float) -> None:
        super().__init__(config, sample_time)
        self._high_gains = None
        self.start_move()

    @property
    def inside(self) -> bool:
        """Whether this move has switched to the high gain."""
        return self._switched

    def reset(self) -> None:
        super().reset()
        self.start_move()

    def start_move(self) -> None:
        """Every move starts with the low gain and switches once."""
        self._switched = False

    def _gains(self):
        if not self._switched:
            return self.config
        config = self.config
        if self._high_gains is None or self._high_gains[0] is not config:
            gain = config.basin_gain
            self._high_gains = (config, config.with_changes(kp=gain * config.kp, ki=gain * config.ki,
                                                            kd=gain * config.kd))
        return self._high_gains[1]

    def _discrete_step(self, measurement, error, load_velocity, relative_velocity, motor_relative,
                       stick_relative):
        config = self.config
        if self._switched or not _in_basin(error, self.stick_velocity, load_velocity - relative_velocity,
                                           config.basin_error):
            return None
        self._switched = True
        self.integral = self._clamp_integral(_bumpless_integral(
            self.integral, error, relative_velocity, config.kp, config.kd, config.basin_gain))
        return self._record("switch", measurement.time, error, basin_error=config.basin_error,
                            basin_gain=config.basin_gain)
