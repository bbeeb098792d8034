"""Divergence detection of the closed loop: when the controller must stop pushing (no ROS).

The controller node asks :meth:`DivergenceMonitor.check` once per sample, after
the control law has run and before the command goes out.  A non-empty answer is
a fault: the node commands 0 N from that sample on (with friction, the stage
comes to rest) and ends the running goal with ``FAULT``.  Three classes:

* **non-finite state**: a carriage reading, an arrived motor reading or the
  command is NaN or infinite;
* **outside the travel**: a reading beyond ``[travel_min - margin,
  travel_max + margin]`` (m); the margin leaves room for a small overshoot of a
  move to the end of the travel;
* **saturated too long**: the command has sat at the output limit for more than
  ``saturation_timeout`` s of stage time without a break (the stage is stuck or
  pushing against something, and the integrator would wind on).
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SafetyLimits:
    """Where the loop is considered diverged; lengths in m, times in s of stage time."""

    travel_min: float
    travel_max: float
    margin: float = 1.0e-3
    saturation_timeout: float = 1.0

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
        return out


class DivergenceMonitor:
    """Remembers how long the command has been saturated; names the first divergence seen."""

    def __init__(self, limits: SafetyLimits) -> None:
        problems = limits.problems()
        if problems:
            raise ValueError("; ".join(problems))
        self.limits = limits
        self._saturated_since: float | None = None

    def reset(self) -> None:
        """Forget the saturation history (after a fault is cleared)."""
        self._saturated_since = None

    def check(self, time: float, carriage: float, motor: float, force: float,
              saturated: bool) -> str:
        """The divergence at this sample, or an empty string.

        ``time`` in s, ``carriage``/``motor`` readings in m (``motor`` NaN when no
        motor reading arrived for this sample), ``force`` the command (N) and
        whether it sits at the output limit.
        """
        limits = self.limits
        readings = [("carriage reading", carriage)]
        if not math.isnan(motor):
            readings.append(("motor reading", motor))
        for name, value in readings + [("command", force)]:
            if not math.isfinite(value):
                return f"non-finite {name} ({value!r}): command set to 0 N"
        low, high = limits.travel_min - limits.margin, limits.travel_max + limits.margin
        for name, value in readings:
            if not low <= value <= high:
                return (f"{name} {value!r} m outside the travel [{limits.travel_min:g}, "
                        f"{limits.travel_max:g}] m by more than the margin {limits.margin:g} m: "
                        "command set to 0 N")
        if not saturated:
            self._saturated_since = None
            return ""
        if self._saturated_since is None:
            self._saturated_since = time
        duration = time - self._saturated_since
        if duration > limits.saturation_timeout:
            return (f"command saturated at {force:g} N for {duration:g} s (> saturation_timeout "
                    f"{limits.saturation_timeout:g} s): command set to 0 N")
        return ""
