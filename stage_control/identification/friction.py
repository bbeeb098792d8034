"""Friction identification from force ramps and constant-velocity runs (Sec. 2.5, Figs 2.9, 2.12).

Breakaway (Sec. 2.5.1, Fig. 2.9): the actuator force is ramped slowly from zero
in open loop until the stage slides.  The stick-to-slip transition comes in
stages; three forces are read from one ramp:

* first micro-motion: the displacement first reaches one encoder count;
* local slip: the velocity (difference over ``window`` samples) first exceeds
  ``slip_velocity`` (the spindle visibly turns, possibly sticking again);
* global slip: the start of the last stretch over which the velocity stays
  above ``slip_velocity`` up to the end of the ramp; the force there is the
  static friction of that direction and position (the circles of Fig. 2.12).

Friction characteristic (Sec. 2.5.2, 2.8): under a stabilising controller the
stage tracks constant velocities; in steady motion the mean actuator force
balances the friction of both masses, ``u = Psi_1 + Psi_2``.  Per direction,
the points are fitted with the static + Coulomb + viscous + Stribeck law of
(3.2, 3.3), ``F(v) = F_s - (F_s - F_c) delta |v| / (1 + delta |v|) + gamma |v|``;
``gamma`` then also holds the dampers to the world of the plant.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize


@dataclass
class Breakaway:
    """Forces (N, magnitudes) at the three stages of one ramp; ``nan`` when a stage was not reached."""

    direction: int
    position_m: float
    micro_motion_n: float
    local_slip_n: float
    global_slip_n: float

    def as_dict(self) -> dict:
        """JSON-ready fields."""
        return {"direction": self.direction, "position_m": self.position_m,
                "micro_motion_n": self.micro_motion_n, "local_slip_n": self.local_slip_n,
                "global_slip_n": self.global_slip_n}


def breakaway(force, position, sample_time: float, resolution: float, slip_velocity: float,
              window: int = 10) -> Breakaway:
    """Analyse one open-loop force ramp: ``force`` (N) and ``position`` (m) per sample.

    The direction is that of the mean force.  ``resolution`` is the encoder
    count (m), ``slip_velocity`` (m/s) the speed that counts as sliding.
    """
    force = np.asarray(force, dtype=float)
    position = np.asarray(position, dtype=float)
    if len(force) != len(position):
        raise ValueError(f"force ({len(force)}) and position ({len(position)}) need the same length")
    if len(force) <= 2 * window:
        raise ValueError(f"ramp of {len(force)} samples is too short: need more than {2 * window}")
    for name, value in (("sample_time", sample_time), ("resolution", resolution),
                        ("slip_velocity", slip_velocity)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name}={value!r}: must be > 0")
    if not (np.all(np.isfinite(force)) and np.all(np.isfinite(position))):
        raise ValueError("force/position: contain non-finite samples")
    direction = 1 if np.mean(force) >= 0.0 else -1
    displacement = direction * (position - position[0])
    magnitude = direction * force
    velocity = np.full(len(position), 0.0)
    velocity[window:] = (displacement[window:] - displacement[:-window]) / (window * sample_time)
    micro = np.flatnonzero(displacement >= resolution * (1.0 - 1e-6))
    sliding = velocity > slip_velocity
    local = np.flatnonzero(sliding)
    glob = math.nan
    if sliding[-1]:
        stuck = np.flatnonzero(~sliding)
        start = stuck[-1] + 1 if len(stuck) else 0
        glob = float(magnitude[max(start - window, 0)])
    def at(indices):
        return float(magnitude[indices[0]]) if len(indices) else math.nan
    # the window looks back: the slip started up to ``window`` samples before it shows
    local_force = float(magnitude[max(local[0] - window, 0)]) if len(local) else math.nan
    return Breakaway(direction=direction, position_m=float(position[0]), micro_motion_n=at(micro),
                     local_slip_n=local_force, global_slip_n=glob)


def steady_point(force, position, sample_time: float, settle_fraction: float = 0.3) -> tuple[float, float]:
    """(velocity m/s, mean force N) of one constant-velocity run after dropping its first part.

    The velocity is the slope of a straight line through the positions of the
    steady part; the force is the mean actuator force over it (2.8).
    """
    force = np.asarray(force, dtype=float)
    position = np.asarray(position, dtype=float)
    if not (0.0 <= settle_fraction < 1.0):
        raise ValueError(f"settle_fraction={settle_fraction!r}: allowed range is [0, 1)")
    first = int(settle_fraction * len(force))
    if len(force) - first < 10 or len(position) != len(force):
        raise ValueError(f"run of {len(force)} samples: need >= 10 steady samples with force and position")
    time = np.arange(len(force) - first) * sample_time
    slope = np.polyfit(time, position[first:], 1)[0]
    return float(slope), float(np.mean(force[first:]))


def stribeck_level(speed, static: float, coulomb: float, viscous: float, shape: float) -> np.ndarray:
    """Friction magnitude at sliding ``speed >= 0`` (3.2, 3.3), N."""
    speed = np.asarray(speed, dtype=float)
    return static - (static - coulomb) * shape * speed / (1.0 + shape * speed) + viscous * speed


@dataclass
class FrictionCurve:
    """Fitted characteristic of one direction (``+1`` or ``-1``), SI units."""

    direction: int
    static_n: float
    coulomb_n: float
    viscous_ns_per_m: float
    stribeck_velocity_m_per_s: float
    static_from: str
    residual_rms_n: float

    def as_dict(self) -> dict:
        """JSON-ready fields."""
        return dict(self.__dict__)


def fit_friction_curve(velocity, force, static: tuple[float, float] | None = None) -> list[FrictionCurve]:
    """Fit (3.2, 3.3) to steady (velocity, force) points, per direction present.

    ``static`` (N, magnitudes for the positive and negative direction, e.g. the
    breakaway results) fixes ``F_s`` when the runs do not reach slowly enough to
    see it; otherwise it is fitted with the rest.
    The Stribeck velocity is ``1 / delta``.
    """
    velocity = np.asarray(velocity, dtype=float)
    force = np.asarray(force, dtype=float)
    curves = []
    for direction in (1, -1):
        chosen = np.sign(velocity) == direction
        speed = np.abs(velocity[chosen])
        level = direction * force[chosen]
        free_static = static is None
        needed = 4 if free_static else 3
        if len(speed) < needed:
            continue
        slowest = speed.min()
        fast = speed.max()
        start_viscous = max(0.0, float(np.polyfit(speed, level, 1)[0])) if len(speed) > 1 else 0.0
        start_coulomb = float(np.min(level - start_viscous * speed))
        fixed_static = None if free_static else float(static[0 if direction > 0 else 1])

        def unpack(theta):
            if free_static:
                coulomb, drop, viscous, log_shape = theta
                return coulomb + drop, coulomb, viscous, math.exp(log_shape)
            coulomb, viscous, log_shape = theta
            return fixed_static, coulomb, viscous, math.exp(log_shape)

        def residuals(theta):
            s, c, g, shape = unpack(theta)
            return stribeck_level(speed, s, c, g, shape) - level

        log_shape0 = math.log(1.0 / slowest)
        low_shape, high_shape = math.log(0.01 / fast), math.log(1.0e3 / slowest)
        if free_static:
            start = [start_coulomb, 0.0, start_viscous, log_shape0]
            bounds = ([0.0, 0.0, 0.0, low_shape], [np.inf, np.inf, np.inf, high_shape])
        else:
            start = [min(start_coulomb, fixed_static), start_viscous, log_shape0]
            bounds = ([0.0, 0.0, low_shape], [fixed_static, np.inf, high_shape])
        solution = optimize.least_squares(residuals, start, bounds=bounds, method="trf")
        s, c, g, shape = unpack(solution.x)
        curves.append(FrictionCurve(
            direction=direction, static_n=float(s), coulomb_n=float(c), viscous_ns_per_m=float(g),
            stribeck_velocity_m_per_s=float(1.0 / shape),
            static_from="fit" if free_static else "given",
            residual_rms_n=float(np.sqrt(np.mean(solution.fun ** 2)))))
    if not curves:
        raise ValueError("friction curve: need at least 3 steady runs in one direction "
                         "(4 when the static friction is not given)")
    return curves
