"""What may be tuned and where: parameter bounds and the safety test of every commanded set.

A tuned set is a point ``theta`` of named parameters (:data:`TUNABLE`):

* ``alpha`` (reset ratio of the jump map 3.13b, in [0, 1]),
* ``eta1`` (N/s) and ``eta2`` (N), the thresholds of the jump set (3.13b),
* ``kc`` (N/m), the overall gain of (4.3): ``kp = Kc``, ``kd = Kc Td`` and, unless
  ``ki`` is tuned too, ``ki = Kc / Ti`` with the preset's ``Td`` and ``Ti``,
* ``ki`` (N/(m s)), the integral gain.

The tuner works in normalised coordinates ``u`` in [0, 1] per parameter
(linear between the bounds for ``alpha``, logarithmic for the positive scale
parameters), so one step size fits all.

A set is *safe* (:meth:`SafeSet.problems` is empty) when every parameter lies in
its bounds, the friction-free closed loop of the gains is asymptotically stable
(the spectral abscissa of :func:`~stage_control.design.stability.closed_loop_matrix`
is below ``-stability_margin``; the linear stability range of App. F) and
Assumption 1 holds (``kp kd / m > ki``, Sec. 3.3.2, as
:func:`~stage_control.design.stability.assumption_one`).  Friction cannot
destabilise what the linear loop keeps stable, and the reset parameters do not
enter either test, so for ``alpha``/``eta`` alone the box is the whole safe set.
:meth:`SafeSet.project` maps any point to a safe one: first onto the box, then,
if the gains fail a test, back along the segment to the anchor (a safe set
given at construction) to the last safe point found by bisection.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stage_control.controllers import ControllerConfig
from stage_control.design.stability import assumption_one, closed_loop_matrix, spectral_abscissa
from stage_sim.plant import PlantModel

TUNABLE = ("alpha", "eta1", "eta2", "kc", "ki")
#: parameters tuned on a logarithmic scale (positive scale factors)
LOG_SCALE = ("eta1", "eta2", "kc", "ki")
UNITS = {"alpha": "", "eta1": "N/s", "eta2": "N", "kc": "N/m", "ki": "N/(m s)"}
BISECTIONS = 40


@dataclass(frozen=True)
class Bound:
    """The allowed interval ``[low, high]`` of one tuned parameter (SI units of :data:`UNITS`)."""

    name: str
    low: float
    high: float

    def __post_init__(self) -> None:
        if self.name not in TUNABLE:
            raise ValueError(f"parameter {self.name!r}: allowed values are {', '.join(TUNABLE)}")
        positive = self.name in LOG_SCALE
        ok = (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high
              and (self.low > 0.0 if positive else self.low >= 0.0))
        if self.name == "alpha":
            ok = ok and self.high <= 1.0
        if not ok:
            allowed = "0 <= low < high <= 1" if self.name == "alpha" else "0 < low < high < inf"
            raise ValueError(f"bounds of {self.name}: [{self.low!r}, {self.high!r}] must satisfy {allowed} "
                             f"{UNITS[self.name]}".rstrip())

    def to_unit(self, value: float) -> float:
        """The normalised coordinate of ``value`` (0 at ``low``, 1 at ``high``)."""
        if self.name in LOG_SCALE:
            return math.log(value / self.low) / math.log(self.high / self.low)
        return (value - self.low) / (self.high - self.low)

    def from_unit(self, unit: float) -> float:
        """The value at normalised coordinate ``unit``."""
        if self.name in LOG_SCALE:
            value = self.low * (self.high / self.low) ** unit
        else:
            value = self.low + unit * (self.high - self.low)
        return min(max(value, self.low), self.high)     # rounding never leaves the bounds


@dataclass(frozen=True)
class GainBase:
    """The gains a tuned set modifies: the preset's ``kp, ki, kd, kd_motor`` and the plant.

    ``td = kd / kp`` and ``ti = kp / ki`` (s) are kept when ``kc`` is tuned (4.3).
    """

    plant: PlantModel
    kp: float
    ki: float
    kd: float
    kd_motor: float
    plant_mass: float

    @classmethod
    def from_config(cls, plant: PlantModel, config: ControllerConfig) -> "GainBase":
        return cls(plant, config.kp, config.ki, config.kd, config.kd_motor, config.plant_mass)

    def gains(self, theta: dict) -> tuple[float, float, float, float]:
        """``(kp, ki, kd, kd_motor)`` of the tuned set ``theta``."""
        scale = theta["kc"] / self.kp if "kc" in theta else 1.0
        ki = theta["ki"] if "ki" in theta else self.ki * scale
        return self.kp * scale, ki, self.kd * scale, self.kd_motor * scale


class SafeSet:
    """Bounds of the tuned parameters plus the stability tests; projects any point onto safe sets.

    ``anchor`` (a dict over the bounds' names) must itself be safe: it is the
    set the projection falls back towards.  ``stability_margin`` (1/s) is how far
    left of the imaginary axis the slowest closed-loop pole must stay.
    """

    def __init__(self, bounds: list[Bound], base: GainBase, anchor: dict, stability_margin: float = 0.0):
        if not bounds:
            raise ValueError("bounds: at least one parameter must be tuned")
        names = [b.name for b in bounds]
        if len(set(names)) != len(names):
            raise ValueError(f"bounds: parameter listed twice in {names}")
        if not (math.isfinite(stability_margin) and stability_margin >= 0.0):
            raise ValueError(f"stability_margin={stability_margin!r}: must be >= 0 1/s")
        self.bounds = tuple(bounds)
        self.base = base
        self.stability_margin = float(stability_margin)
        self.anchor = {n: float(anchor[n]) for n in names} if set(names) <= set(anchor) else None
        if self.anchor is None:
            raise ValueError(f"anchor: needs a value for each of {', '.join(names)}")
        problems = self.problems(self.anchor)
        if problems:
            raise ValueError("anchor is not safe: " + "; ".join(problems))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.bounds)

    def to_unit(self, theta: dict) -> np.ndarray:
        return np.array([b.to_unit(theta[b.name]) for b in self.bounds])

    def from_unit(self, unit) -> dict:
        return {b.name: b.from_unit(float(u)) for b, u in zip(self.bounds, unit)}

    def gain_problems(self, theta: dict) -> list[str]:
        """Why the gains of ``theta`` are unsafe (App. F stability, Assumption 1); empty if safe."""
        kp, ki, kd, kd_motor = self.base.gains(theta)
        out = []
        abscissa = spectral_abscissa(closed_loop_matrix(self.base.plant, kp, ki, kd, kd_motor))
        if not abscissa < -self.stability_margin:
            out.append(f"kp={kp:.6g}, ki={ki:.6g}, kd={kd:.6g}: the linear loop has a pole at "
                       f"Re = {abscissa:.6g} 1/s, must be < {-self.stability_margin:g} 1/s (App. F)")
        check = assumption_one(kp, ki, kd, self.base.plant_mass)
        out.extend(f"Assumption 1: {v}" for v in check.violations)
        return out

    def problems(self, theta: dict) -> list[str]:
        """Every reason ``theta`` is not safe, naming the field and its allowed range."""
        out = []
        for b in self.bounds:
            value = theta.get(b.name)
            if value is None or not (math.isfinite(value) and b.low <= value <= b.high):
                out.append(f"{b.name}={value!r} is outside the allowed range [{b.low:g}, {b.high:g}] "
                           f"{UNITS[b.name]}".rstrip())
        if out:
            return out
        if "kc" in self.names or "ki" in self.names:
            out.extend(self.gain_problems(theta))
        return out

    def is_safe(self, theta: dict) -> bool:
        return not self.problems(theta)

    def project(self, unit) -> np.ndarray:
        """A safe point in normalised coordinates near ``unit``: clipped to the box, then pulled to the anchor."""
        unit = np.clip(np.asarray(unit, dtype=float), 0.0, 1.0)
        if self.is_safe(self.from_unit(unit)):
            return unit
        anchor = self.to_unit(self.anchor)
        safe, unsafe = 0.0, 1.0     # fraction of the way from the anchor to ``unit``
        for _ in range(BISECTIONS):
            middle = 0.5 * (safe + unsafe)
            if self.is_safe(self.from_unit(anchor + middle * (unit - anchor))):
                safe = middle
            else:
                unsafe = middle
        return anchor + safe * (unit - anchor)     # the point tested safe last (the anchor if none)
