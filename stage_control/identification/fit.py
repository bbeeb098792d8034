"""Weighted nonlinear least-squares fit of the 2-mass model (2.1, 2.9) to a measured FRF (Sec. 2.6).

The model FRF from the motor force ``u`` to the load position ``x2`` is that of
the friction-free linear part of :class:`stage_sim.plant.PlantModel`
(:meth:`~stage_sim.plant.PlantModel.state_space`), discretised with a
zero-order hold at the controller's sample time when one is given (the loop
holds ``u`` over each sample, so this is the exact sampled plant).  Identified
``d_f1, d_f2`` therefore include any viscous friction.

The residual per frequency is the relative complex error
``w (G_model / G_measured - 1)`` split into real and imaginary parts (no phase
wrapping, so no false minima half a turn away), with ``w = |G| / std(G)`` from
the estimator's variance (the residual is then the error in standard
deviations) or ``sqrt(g^2 / (1 - g^2))`` from the coherence.
Parameters are fitted in logarithms (they are all positive); 95 % confidence
intervals come from the Jacobian at the optimum, ``cov = s^2 (J^T J)^-1``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy import linalg, optimize, signal

from stage_control.identification.frf import FrfEstimate
from stage_sim.plant import PlantModel

#: fit parameters: name -> how it is read from / written into a 2-mass PlantModel
PARAMETERS = ("motor_mass", "load_mass", "stiffness", "damping", "motor_ground_damping",
              "load_ground_damping")
UNITS = {"motor_mass": "kg", "load_mass": "kg", "stiffness": "N/m", "damping": "N s/m",
         "motor_ground_damping": "N s/m", "load_ground_damping": "N s/m"}
WEIGHTINGS = ("variance", "coherence", "none")
#: two-sided 95 % quantile of the normal distribution
Z95 = 1.959963984540054


def parameter_values(plant: PlantModel) -> dict[str, float]:
    """The six linear parameters of a 2-mass plant, SI units."""
    if plant.dof != 2:
        raise ValueError(f"plant {plant.name!r} has {plant.dof} mass(es): the fit needs the 2-mass model")
    return {"motor_mass": plant.masses[0], "load_mass": plant.masses[1],
            "stiffness": plant.stiffness, "damping": plant.damping,
            "motor_ground_damping": plant.ground_damping[0],
            "load_ground_damping": plant.ground_damping[1]}


def linear_plant(values: dict[str, float], name: str = "fitted") -> PlantModel:
    """A friction-free 2-mass :class:`PlantModel` from :func:`parameter_values`-style numbers."""
    return PlantModel(masses=(values["motor_mass"], values["load_mass"]),
                      stiffness=values["stiffness"], damping=values["damping"],
                      ground_damping=(values["motor_ground_damping"], values["load_ground_damping"]),
                      name=name)


def model_frf(plant: PlantModel, frequency, sample_time: float | None = None,
              output: str = "load") -> np.ndarray:
    """FRF (m/N) from the motor force to the ``load`` or ``motor`` position at ``frequency`` (Hz).

    With ``sample_time`` (s) the zero-order-hold discretisation, evaluated at
    ``z = exp(j 2 pi f Ts)``; without, the continuous ``C (j w I - A)^-1 B``.
    """
    a, b = plant.state_space()
    c = np.zeros((1, a.shape[0]))
    c[0, plant.load_index if output == "load" else 0] = 1.0
    omega = 2.0 * np.pi * np.asarray(frequency, dtype=float)
    if sample_time is None:
        points = 1j * omega
    else:
        a, b, c, _, _ = signal.cont2discrete((a, b, c, np.zeros((1, 1))), sample_time, method="zoh")
        points = np.exp(1j * omega * sample_time)
    # one batched solve (not a modal sum: a free rigid body makes A defective)
    matrices = points[:, None, None] * np.eye(a.shape[0])[None] - a[None]
    solved = np.linalg.solve(matrices, np.broadcast_to(b, (len(points),) + b.shape))
    return (c @ solved)[:, 0, 0]


def resonance_hz(plant: PlantModel) -> float:
    """Natural frequency (Hz) of the oscillating mode of the friction-free plant (|lambda| / 2 pi)."""
    a, _ = plant.state_space()
    eigenvalues = np.linalg.eigvals(a)
    oscillating = eigenvalues[np.abs(eigenvalues.imag) > 1e-9 * np.maximum(1.0, np.abs(eigenvalues))]
    if len(oscillating) == 0:
        return math.nan
    return float(np.max(np.abs(oscillating)) / (2.0 * np.pi))


def antiresonance_hz(plant: PlantModel) -> float:
    """Anti-resonance (Hz) of the collocated FRF (motor force to motor position): the load on the spring.

    Its zeros solve ``m2 s^2 + (d + d_f2) s + k = 0``, natural frequency
    ``sqrt(k / m2)``.  The non-collocated FRF to the load has no anti-resonance.
    """
    return math.sqrt(plant.stiffness / plant.masses[1]) / (2.0 * np.pi)


@dataclass
class FitResult:
    """Fitted values (SI) with 95 % intervals, the plant, and fit quality."""

    values: dict
    intervals: dict
    free: tuple
    plant: PlantModel
    resonance_hz: float
    antiresonance_hz: float
    residual_rms: float
    points: int
    weighting: str

    def as_dict(self) -> dict:
        """JSON-ready summary (``k_fit``, ``d_fit`` and every free parameter with its interval)."""
        out = {"k_fit": self.values["stiffness"], "d_fit": self.values["damping"],
               "resonance_hz": self.resonance_hz, "antiresonance_hz": self.antiresonance_hz,
               "residual_rms": self.residual_rms, "points": self.points,
               "weighting": self.weighting, "free": list(self.free)}
        for name in PARAMETERS:
            out[f"{name}_fit"] = self.values[name]
            if name in self.intervals:
                out[f"{name}_ci95"] = list(self.intervals[name])
        return out


def _weights(estimate: FrfEstimate, weighting: str) -> np.ndarray:
    if weighting == "variance":
        return estimate.weights()
    if weighting == "coherence":
        coherence = np.clip(np.minimum(estimate.coherence_s, estimate.coherence_ps), 0.0, 1.0 - 1e-9)
        return np.sqrt(coherence / (1.0 - coherence))
    return np.ones(len(estimate.frequency))


#: a start far from the truth can end in a local minimum of the FRF error; the fit also
#: starts from the start value with the stiffness (which places the resonance) scaled by these
STIFFNESS_START_FACTORS = (0.25, 0.5, 2.0, 4.0)


def _starts(start: np.ndarray, free: tuple) -> list[np.ndarray]:
    """The given start and, when the stiffness is free, starts with it scaled."""
    out = [start]
    if "stiffness" in free:
        index = free.index("stiffness")
        for factor in STIFFNESS_START_FACTORS:
            shifted = start.copy()
            shifted[index] += math.log(factor)
            out.append(shifted)
    return out


def fit_two_mass(estimate: FrfEstimate, initial: PlantModel, free=("stiffness", "damping"),
                 band: tuple[float, float] | None = None, sample_time: float | None = None,
                 weighting: str = "variance") -> FitResult:
    """Fit the ``free`` parameters of ``initial`` (a 2-mass plant) to ``estimate`` over ``band`` (Hz).

    ``initial`` gives the start values of the free parameters and the values of
    the others (its friction is ignored); the best of several starts is kept
    (:data:`STIFFNESS_START_FACTORS`).  Raises ``ValueError`` naming a bad argument.
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting={weighting!r}: allowed values are {', '.join(WEIGHTINGS)}")
    values = parameter_values(initial)
    free = tuple(free)
    unknown = [name for name in free if name not in PARAMETERS]
    if unknown or not free:
        raise ValueError(f"free={list(free)!r}: choose one or more of {', '.join(PARAMETERS)}")
    for name in free:
        if not values[name] > 0.0:
            raise ValueError(f"{name}: the start value must be > 0 {UNITS[name]} to be fitted")
    mask = np.isfinite(estimate.plant) & (np.abs(estimate.plant) > 0.0)
    if band is not None:
        mask &= estimate.band(*band)
    weights = _weights(estimate, weighting)
    mask &= np.isfinite(weights) & (weights > 0.0)
    if mask.sum() < len(free) + 1:
        raise ValueError(f"only {int(mask.sum())} usable frequencies in the band: need more than "
                         f"{len(free)} (the number of free parameters)")
    frequency = estimate.frequency[mask]
    measured = estimate.plant[mask]
    w = weights[mask]

    def plant_of(theta):
        trial = dict(values)
        trial.update({name: float(np.exp(t)) for name, t in zip(free, theta)})
        return linear_plant(trial)

    def residuals(theta):
        error = model_frf(plant_of(theta), frequency, sample_time) / measured - 1.0
        return np.concatenate([w * error.real, w * error.imag])

    start = np.log([values[name] for name in free])
    solution = None
    for candidate in _starts(start, free):
        trial = optimize.least_squares(residuals, candidate, method="lm", x_scale="jac")
        if solution is None or trial.cost < solution.cost:
            solution = trial
    jacobian = solution.jac
    dof = max(1, 2 * len(frequency) - len(free))
    scale = 2.0 * solution.cost / dof
    try:
        covariance = linalg.inv(jacobian.T @ jacobian) * scale
    except linalg.LinAlgError:
        covariance = np.full((len(free), len(free)), np.inf)
    fitted = plant_of(solution.x)
    fitted_values = parameter_values(fitted)
    intervals = {}
    for index, name in enumerate(free):
        half = Z95 * math.sqrt(max(covariance[index, index], 0.0))
        intervals[name] = (float(np.exp(solution.x[index] - half)), float(np.exp(solution.x[index] + half)))
    return FitResult(values=fitted_values, intervals=intervals, free=free,
                     plant=replace(fitted, name=f"{initial.name}_fitted"),
                     resonance_hz=resonance_hz(fitted), antiresonance_hz=antiresonance_hz(fitted),
                     residual_rms=float(math.sqrt(scale)), points=int(len(frequency)),
                     weighting=weighting)
