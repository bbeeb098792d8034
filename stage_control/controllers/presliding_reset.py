"""Reset PID with presliding feedforward (Sec. 5.2): the reset takes its size from a Maxwell-slip model.

The thesis resets ``phi`` to ``-alpha phi`` (3.10e): a change of the force by
``(1 + alpha) |phi|`` whatever the error, and the elastic jump this causes is not
in proportion to it (Sec. 3.5.4, Fig. 3.10).  Its first recommendation (Sec. 5.2)
is a friction model with presliding, used as feedforward.  Here the model is
the identified Maxwell-slip contact (``stage-identify presliding``): total
stiffness K (``presliding_stiffness``), N elements (``presliding_elements``) of
stiffness ``k = K / N`` with the Iwan shares ``f_i = 2 i / (N (N + 1))``, and the
levels ``L+``, ``L-`` (``presliding_level_pos``, ``presliding_level_neg``).  The
reset changes ``phi`` by the force by which the model says the stuck contact must
be pushed to move from where it is onto the target: the presliding feedforward.

Where the contact is follows from ``q`` itself.  On the jump set the stage has
overshot (``zeta phi <= 0``, 3.13b): it slid in the direction ``s = sign(phi)``
of the force, which left every element at its bound ``f_i L_s``, and it has
stuck since, while the force fell to ``phi``.  Falling from the level, the
elements return along the release branch of Masing's rule,

    L_s - s phi = R(x_r),   R(x) = k sum_i min(x, f_i W / k),   W = L+ + L-,

so the contact has come back by ``x_r`` from where it stuck, and to reach the
target it must come back ``s e`` further (``e = -zeta / ki``, ``s e >= 0`` in D).
The force that holds it there is ``s (L_s - R(x_r + s e))``.  In the hybrid
form of (3.13), with ``q = (zeta, phi, v)`` of (3.11):

    F(q) = (-ki v, zeta - kp v, phi - kd v - F_s Sign(v))          q in C   (reset PID's)
    g(q) = (zeta, phi - s min(|u_ff(zeta, phi)|, (1 + alpha) |phi|, (|phi| + L_-s) / (1 + o)), v)   q in D
    u_ff(zeta, phi) = s (L_s - R(R^-1(L_s - s phi) + s e)) - phi
    o = exp(-pi z / sqrt(1 - z^2))  (z < 1; o = 0 from z = 1 on)
    C, D: those of reset PID (3.13b-c)

``u_ff`` is the feedforward, and reset PID's own jump ``-(1 + alpha) phi``
(3.10e) bounds it: where the model says a smaller change of the force reaches
the target, the reset is that smaller one; where the target lies beyond what
the bound can move the contact (out of the presliding range, ``R`` saturates at
``W``), the jump is reset PID's.  The bound matters: a change of the force by
nearly ``W`` in one sample makes the contact ring past its level and slide, and
the next reset then slides it back (measured on nano_stage_presliding_reference: an
unbounded feedforward hunts between the levels).  With an exact model a reset
within the bound puts the stuck carriage on the target; with a model off by a
fraction the jump misses by about that fraction, and the jump set fires again.

The model is quasi-static, the jump is not: it steps the force, and the motor
side rings on the contact (damping ratio ``z``, ``presliding_damping_ratio``, as
``stage-identify presliding`` fits it to the jumps of resets), so the contact's
force overshoots the new one by ``o`` times the change.  The third bound keeps
that overshoot within the level ``L_-s`` the other way, so the jump does not
break the contact loose (measured on nano_stage_presliding: the quasi-static
jump slid the stage 59-84 times per 15 starts, this one never;
docs/nano_experiments.md section 8).
"""
from __future__ import annotations

import math

from stage_sim.compiled import kernel_piece, python_twin
from stage_sim.friction import iwan_share

from stage_control.controllers.reset_pid import HybridState, ResetPidController


@kernel_piece
def released_force(back, elements, stiffness, width):
    """``R(x)`` (N): the fall of the force that brings the contact back by ``back`` (m) from a slip's end."""
    force = 0.0
    for element in range(elements):
        force += min(stiffness * back, iwan_share(float(elements), element) * width)
    return force


@kernel_piece
def release_displacement(fall, elements, stiffness, width):
    """``R^-1``: how far (m) a fall of the force by ``fall`` (N) from a slip's end brings the contact back.

    The weakest elements slide back first; ``inf`` once ``fall`` reaches ``width``.
    """
    if fall <= 0.0:
        return 0.0
    carried = 0.0
    for element in range(elements):
        room = iwan_share(float(elements), element) * width / stiffness
        back = (fall - carried) / (stiffness * (elements - element))
        if back <= room:
            return back
        carried += stiffness * room
    return math.inf


@kernel_piece
def presliding_feedforward(zeta, phi, ki, elements, total_stiffness, level_pos, level_neg):
    """``u_ff`` (N): the change of ``phi`` that moves the stuck contact onto the target (module docstring)."""
    if phi == 0.0 or ki == 0.0:
        return 0.0
    sign = 1.0 if phi > 0.0 else -1.0
    level = level_pos if phi > 0.0 else level_neg
    width = level_pos + level_neg
    stiffness = total_stiffness / elements
    returned = release_displacement(level - sign * phi, elements, stiffness, width)
    if returned == math.inf:          # phi beyond the other level: the model has no stick there
        return 0.0
    error = -zeta / ki
    return sign * (level - released_force(returned + sign * error, elements, stiffness, width)) - phi


@kernel_piece
def step_overshoot(damping_ratio):
    """The fraction by which a damped mass on a spring overshoots a step of its force: ``exp(-pi z / sqrt(1 - z^2))``,
    0 from critical damping (``z >= 1``) on."""
    if damping_ratio >= 1.0:
        return 0.0
    return math.exp(-math.pi * damping_ratio / math.sqrt(1.0 - damping_ratio * damping_ratio))


@kernel_piece
def feedforward_jump(q: HybridState, alpha, ki, elements, total_stiffness, level_pos, level_neg,
                     damping_ratio) -> HybridState:
    """Jump map g: ``(zeta, phi, v) -> (zeta, phi - s min(|u_ff|, (1 + alpha) |phi|, (|phi| + L_-s) / (1 + o)), v)``.

    The third bound sizes the jump with the contact's dynamics: the jump steps the force, and the motor
    side rings on the contact, so the contact's force runs past the new force by ``o`` (:func:`step_overshoot`
    of the contact's damping ratio) times the change.  Kept within the level the other way (``L_-s``),
    the ringing does not break the contact loose.
    """
    feedforward = presliding_feedforward(q.zeta, q.phi, ki, elements, total_stiffness, level_pos, level_neg)
    change = min(abs(feedforward), (1.0 + alpha) * abs(q.phi))
    overshoot = step_overshoot(damping_ratio)
    if overshoot > 0.0:   # without ringing the model's force already lies within the other level
        other_level = level_neg if q.phi > 0.0 else level_pos
        change = min(change, (abs(q.phi) + other_level) / (1.0 + overshoot))
    return HybridState(q.zeta, q.phi - change if q.phi > 0.0 else q.phi + change, q.velocity)


_feedforward_jump = python_twin(feedforward_jump)


class PreslidingResetController(ResetPidController):
    """Reset PID whose jump adds the identified presliding model's force for the error (Sec. 5.2)."""

    def _jump(self, q: HybridState) -> HybridState:
        config = self.config
        return _feedforward_jump(q, config.alpha, config.ki, config.presliding_elements, config.presliding_stiffness,
                                 config.presliding_level_pos, config.presliding_level_neg,
                                 config.presliding_damping_ratio)
