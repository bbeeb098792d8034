"""Reset PID (3.10) written as the hybrid system (3.13): flow map, jump map, flow set, jump set.

The controller works in the coordinates of (3.11), all computable from the
measurements and the controller's own integral term ``i``:

    zeta = -ki e            generalised position error (N/s)
    phi  = -kp e + i        P plus I force, the force the stage feels in stick (N)
    v    = y' - r'          load velocity relative to the reference (m/s), from the
                            count-interval estimate of controllers.signals

Closed loop (per unit mass, as the thesis writes it)::

    q' in F(q) = (-ki v,  zeta - kp v,  phi - kd v - F_s Sign(v))   for q in C
    q+  = g(q) = (zeta, -alpha phi, v)                              for q in D

    D = { zeta phi <= 0  and  phi v <= 0  and  |zeta| >= eta1  and  |phi| >= eta2 }   (3.13b)
    C = closure(R^3 minus D)                                                          (3.13c)

Of ``F`` the controller itself integrates only its own state: ``i' = zeta``
(the other two rows are the plant's).  The jump ``phi+ = -alpha phi`` is the
integrator reset (3.10e), ``z3+ = -alpha z3 - (1 + alpha) kp/ki e``, expressed in
the integral term: ``i+ = -alpha phi + kp e``.

Reading the four conditions of D: the stage has overshot (``zeta phi <= 0``),
it has stopped or reverses against the force (``phi v <= 0``; the velocity
reads zero once the encoder has not counted for ``stick_time``), it is still
outside the accuracy band (``|zeta| >= eta1``, e.g. ``eta1 = ki . 10 nm``) and
the force is worth resetting (``|phi| >= eta2``).  ``eta2`` must lie below the
static friction, or ``|phi| <= F_s`` in stick makes D unreachable.
"""
from __future__ import annotations

from typing import NamedTuple

from stage_sim.compiled import kernel_piece, python_twin

from stage_control.controllers.pid import PidController


class HybridState(NamedTuple):
    """The state ``q = (zeta, phi, v)`` of (3.11)."""

    zeta: float
    phi: float
    velocity: float


@kernel_piece
def flow_map(q: HybridState) -> float:
    """The controller's row of the flow map F: the rate of the integral term, ``i' = zeta`` (N/s)."""
    return q.zeta


@kernel_piece
def jump_map(q: HybridState, alpha: float) -> HybridState:
    """Jump map g of (3.13a): ``(zeta, phi, v) -> (zeta, -alpha phi, v)``."""
    return HybridState(q.zeta, -alpha * q.phi, q.velocity)


@kernel_piece
def in_jump_set(q: HybridState, eta1: float, eta2: float) -> bool:
    """Membership of the jump set D (3.13b)."""
    return (q.zeta * q.phi <= 0.0
            and q.phi * q.velocity <= 0.0
            and abs(q.zeta) >= eta1
            and abs(q.phi) >= eta2)


@kernel_piece
def in_flow_set(q: HybridState, eta1: float, eta2: float) -> bool:
    """Membership of the flow set C (3.13c), the closure of the complement of D.

    A point of D lies on the boundary of its complement unless all four
    conditions hold strictly.
    """
    strictly_inside_jump_set = (q.zeta * q.phi < 0.0
                                and q.phi * q.velocity < 0.0
                                and abs(q.zeta) > eta1
                                and abs(q.phi) > eta2)
    return not strictly_inside_jump_set


_flow_map, _jump_map, _in_jump_set, _in_flow_set = (
    python_twin(flow_map), python_twin(jump_map), python_twin(in_jump_set), python_twin(in_flow_set))


class ResetPidController(PidController):
    """PID whose integral term jumps by (3.10e) whenever the state is in D (3.13b).

    Jumps take priority on the overlap of C and D.  Every reset is recorded as
    a ``ControllerEvent`` with the hybrid state before and after.
    """

    @property
    def mode(self) -> str:
        return "reset_pid"

    def hybrid_state(self, error: float, relative_velocity: float) -> HybridState:
        """``q`` of (3.11) from the error (m), the velocity (m/s) and the integral term."""
        return HybridState(-self.config.ki * error, -self.config.kp * error + self.integral,
                           relative_velocity)

    def _discrete_step(self, measurement, error, load_velocity, relative_velocity, motor_relative,
                       stick_relative):
        config = self.config
        q = self.hybrid_state(error, stick_relative)
        event = None
        if _in_jump_set(q, config.eta1, config.eta2):
            after = self._jump(q)
            self.integral = self._clamp_integral(after.phi + config.kp * error)
            event = self._record("reset", measurement.time, error, zeta=q.zeta, phi_before=q.phi,
                                 phi_after=after.phi, velocity=q.velocity)
            q = self.hybrid_state(error, stick_relative)
        self._state_after_jumps = q
        return event

    def _jump(self, q: HybridState) -> HybridState:
        """The jump map applied on D: g of (3.13a)."""
        return _jump_map(q, self.config.alpha)

    def _flow(self, error, proportional, derivative, force, unsaturated) -> None:
        """Flow over one sample, only while q is in C."""
        if _in_flow_set(self._state_after_jumps, self.config.eta1, self.config.eta2):
            super()._flow(error, proportional, derivative, force, unsaturated)

    def _integral_rate(self, error: float) -> float:
        return _flow_map(self._state_after_jumps)
