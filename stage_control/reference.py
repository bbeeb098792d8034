"""Setpoint references: a step, and the 4th-order (snap-limited) point-to-point profile.

The thesis' experiments move along a fourth-order reference at 1 mm/s before
the settling window starts (Sec. 3.5).  Here the profile is the step of size
``D`` passed through four moving-average filters of lengths ``T1..T4``:
velocity = ``D`` times the convolution of four unit-area boxes.  Equivalently,
position = ``D`` times the distribution function of a sum of four uniform
variables, so the snap is piecewise constant with breakpoints at the 16 sums
of subsets of ``{T1..T4}``.  With

    T4 = j_max/s_max,  T3 = max(a_max/j_max, T4),  T2 = max(v_max/a_max, T3+T4),
    T1 = max(D/v_max, T2+T3+T4)

the pulses of each derivative do not overlap, and the peaks are
``D/T1 <= v_max``, ``D/(T1 T2) <= a_max``, ``D/(T1 T2 T3) <= j_max`` and
``D/(T1 T2 T3 T4) <= s_max``.  Short moves stay within the bounds by moving
slower.  The move lasts ``T1 + T2 + T3 + T4`` seconds.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from itertools import combinations

from stage_control.controllers.pid import ReferenceSample


@dataclass(frozen=True)
class MotionLimits:
    """Bounds of the 4th-order profile: m/s, m/s^2, m/s^3, m/s^4."""

    velocity: float = 1.0e-3
    acceleration: float = 1.0e-2
    jerk: float = 1.0
    snap: float = 100.0

    def problems(self) -> list[str]:
        """Every bound that is not finite and positive."""
        return [f"{name}={getattr(self, name)!r}: must be finite and > 0"
                for name in ("velocity", "acceleration", "jerk", "snap")
                if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0.0)]


class StepReference:
    """Jump from ``start`` to ``target`` (m) at ``start_time`` (s)."""

    def __init__(self, start: float, target: float, start_time: float = 0.0) -> None:
        self.start, self.target, self.start_time = float(start), float(target), float(start_time)

    @property
    def end_time(self) -> float:
        """When the reference reaches the target (s)."""
        return self.start_time

    def sample(self, time: float) -> ReferenceSample:
        """Position (m) and velocity (m/s) at ``time``."""
        return ReferenceSample(self.target if time >= self.start_time else self.start, 0.0)


class FourthOrderReference:
    """Snap-limited point-to-point move from ``start`` to ``target`` (m)."""

    def __init__(self, start: float, target: float, limits: MotionLimits = MotionLimits(),
                 start_time: float = 0.0) -> None:
        problems = limits.problems()
        if problems:
            raise ValueError("; ".join(problems))
        self.start, self.target, self.start_time = float(start), float(target), float(start_time)
        self.limits = limits
        distance = abs(self.target - self.start)
        t4 = limits.jerk / limits.snap
        t3 = max(limits.acceleration / limits.jerk, t4)
        t2 = max(limits.velocity / limits.acceleration, t3 + t4)
        t1 = max(distance / limits.velocity, t2 + t3 + t4)
        self.phase_lengths = (t1, t2, t3, t4)
        self.duration = t1 + t2 + t3 + t4 if distance > 0.0 else 0.0
        signed = self.target - self.start
        self._breakpoints, self._states = self._integrate_snap(signed)

    @property
    def end_time(self) -> float:
        """When the reference reaches the target (s)."""
        return self.start_time + self.duration

    def _integrate_snap(self, signed_distance: float):
        """Exact polynomial states ``(p, v, a, j, snap)`` at every breakpoint."""
        lengths = self.phase_lengths
        snap_unit = signed_distance / math.prod(lengths)
        jumps: dict[float, float] = {}
        for size in range(5):
            for subset in combinations(lengths, size):
                at = sum(subset)
                jumps[at] = jumps.get(at, 0.0) + (-1.0) ** size * snap_unit
        breakpoints = sorted(jumps)
        states = []
        p = v = a = j = snap = 0.0
        previous = 0.0
        for at in breakpoints:
            p, v, a, j = _propagate(p, v, a, j, snap, at - previous)
            snap += jumps[at]
            states.append((p, v, a, j, snap))
            previous = at
        return breakpoints, states

    def derivatives(self, time: float) -> tuple[float, float, float, float, float]:
        """Position (m) and its first four derivatives at ``time``."""
        local = time - self.start_time
        if self.duration == 0.0 or local >= self.duration:
            return self.target, 0.0, 0.0, 0.0, 0.0
        if local <= 0.0:
            return self.start, 0.0, 0.0, 0.0, 0.0
        index = bisect.bisect_right(self._breakpoints, local) - 1
        p, v, a, j, snap = self._states[index]
        p, v, a, j = _propagate(p, v, a, j, snap, local - self._breakpoints[index])
        return self.start + p, v, a, j, snap

    def sample(self, time: float) -> ReferenceSample:
        """Position (m) and velocity (m/s) at ``time``."""
        p, v, *_ = self.derivatives(time)
        return ReferenceSample(p, v)


def _propagate(p, v, a, j, snap, dt):
    """Integrate a constant snap over ``dt`` exactly."""
    return (p + dt * (v + dt * (a / 2.0 + dt * (j / 6.0 + dt * snap / 24.0))),
            v + dt * (a + dt * (j / 2.0 + dt * snap / 6.0)),
            a + dt * (j + dt * snap / 2.0),
            j + dt * snap)


def make_reference(kind: str, start: float, target: float, limits: MotionLimits | None = None,
                   start_time: float = 0.0):
    """``'step'`` or ``'fourth_order'`` reference (raises ``ValueError`` otherwise)."""
    if kind == "step":
        return StepReference(start, target, start_time)
    if kind == "fourth_order":
        return FourthOrderReference(start, target, limits or MotionLimits(), start_time)
    raise ValueError(f"reference={kind!r}: allowed values are 'step', 'fourth_order'")
