"""Linear stability ranges of the overall gain, Routh-Hurwitz, Assumption 1, equilibrium sets.

Friction-free closed loop (4.6 with ``w = 0``)
----------------------------------------------
The plant is ``x' = A x + B u`` with ``x = [q, v]`` from
:meth:`stage_sim.plant.PlantModel.state_space` (viscous friction and dampers
included, Coulomb friction left out), written in error coordinates (the
setpoint at the origin).  The controller of (4.3), with the motor damping row
of damped reset (4.21), is

    u = -kp e - kd e' - kd_motor x1' + i,      i' = -ki e,

where ``e`` is the load position error and ``i`` the integral term (N); the
overall gain form gives ``kp = Kc``, ``kd = Kc Td``, ``ki = Kc / Ti`` and
``kd_motor = Kc Td1`` (:func:`stage_control.controllers.gains_from_overall`).
The thesis' state ``xi`` of (4.9) is the error integral, ``i = -ki xi``.

:func:`closed_loop_matrix` builds the matrix of this loop (4 or 5 states on
the 2-mass stage, 2 or 3 on the 1-DOF mass).  :func:`stable_gain_range` scans
``Kc`` on a logarithmic grid, evaluates the spectral abscissa (the largest real
part of the eigenvalues) and refines each sign change with ``brentq``; the
result is every interval of stabilising gains, e.g. (4.12)-(4.13).

Independent check (App. F)
--------------------------
:func:`characteristic_polynomial` builds the closed-loop polynomial (F.5) by
polynomial arithmetic on the mechanical impedance ``Z(s) = M s^2 + D s + K``,
without eigenvalues; :func:`hurwitz_determinants` and :func:`is_hurwitz` apply
the Routh-Hurwitz criterion of App. F to its coefficients.

Equilibrium sets with Coulomb friction (App. E)
-----------------------------------------------
At rest the friction force ``F`` of the single contact may take any value in
``[-F_s-, F_s+]`` (Sign(0)); the spring forces cancel in the sum over the
masses, so ``F = u``.  With the contact on the load of the 2-mass stage:

* PD (E.4): ``F = -Kc x2`` and ``k (x1 - x2) = u``, hence
  ``x2 = -F / Kc`` and ``x1 = (k - Kc) x2 / k = -(k - Kc) F / (k Kc)``: the
  segment of (E.5), so ``x2 in [-F_s/Kc, F_s/Kc]`` and
  ``x1 in [-|k - Kc| F_s / (k Kc), |k - Kc| F_s / (k Kc)]``, with ``x1`` and
  ``x2`` of equal sign only when ``Kc < k``.  (The interval printed in (4.10)
  has the same value at both ends; the equations give the one here.)
* PID (E.8): ``x2 = 0``, ``F = i`` so ``x1 = F / k in [-F_s/k, F_s/k]`` and
  ``xi = -F / ki in [-F_s/ki, F_s/ki]`` (E.9; ``ki = Kc Ti`` in the thesis'
  notation).

With the contact on the motor, ``x1 = x2``; on the 1-DOF mass the PD set is
(3.6) and the PID set (3.9).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from stage_sim.friction import friction_bounds
from stage_sim.plant import PlantModel
from stage_sim.presets import Preset

#: strategies whose friction-free flow is the PID loop (the reset strategies flow as PID, 3.13a)
INTEGRATING_STRATEGIES = ("pid", "reset_pid", "damped_reset")
LINEAR_STRATEGIES = ("pd",) + INTEGRATING_STRATEGIES
#: default log-grid scan of Kc (N/m) and its density
KC_SCAN = (1.0e-6, 1.0e12)
POINTS_PER_DECADE = 40


def state_names(dof: int) -> tuple[str, ...]:
    """Names of the recorded states: positions, velocities, then the error integral ``xi``."""
    return ("x1", "x2", "v1", "v2", "xi") if dof == 2 else ("x1", "v1", "xi")


def _check_strategy(strategy: str) -> None:
    if strategy not in LINEAR_STRATEGIES:
        raise ValueError(f"strategy={strategy!r}: allowed values are {', '.join(LINEAR_STRATEGIES)}")


def closed_loop_matrix(plant: PlantModel, kp: float, ki: float, kd: float,
                       kd_motor: float = 0.0, integral: bool = True) -> np.ndarray:
    """Matrix of the friction-free closed loop (4.6, ``w = 0``), states ``[q, v]`` (+ ``i``).

    Gains in N/m, N/(m s), N s/m; ``integral=False`` is PD (4.8), else PID (4.9)
    with the integral term ``i`` (N) as the last state.
    """
    a, b = plant.state_space()
    dof = plant.dof
    load = plant.load_index
    feedback = np.zeros((1, 2 * dof))
    feedback[0, load] -= kp
    feedback[0, dof + load] -= kd
    feedback[0, dof] -= kd_motor
    loop = a + b @ feedback
    if not integral:
        return loop
    n = 2 * dof
    full = np.zeros((n + 1, n + 1))
    full[:n, :n] = loop
    full[:n, n] = b[:, 0]
    full[n, load] = -ki
    return full


def spectral_abscissa(matrix: np.ndarray) -> float:
    """Largest real part of the eigenvalues (1/s): negative iff asymptotically stable."""
    return float(np.max(np.linalg.eigvals(matrix).real))


def overall_gains(kc: float, td: float, ti: float | None, td_motor: float = 0.0):
    """``(kp, ki, kd, kd_motor)`` of the overall-gain form (4.3, 4.21); ``ti=None`` is PD."""
    ki = 0.0 if ti is None else kc / ti
    return kc, ki, kc * td, kc * td_motor


def characteristic_polynomial(plant: PlantModel, kp: float, ki: float, kd: float,
                              kd_motor: float = 0.0, integral: bool = True) -> np.ndarray:
    """Monic closed-loop polynomial (F.5), coefficients from the highest power, without eigenvalues.

    With ``Z(s) = M s^2 + D s + K``, ``Delta = det Z`` and the numerators
    ``N_load = adj(Z)[load, 0]``, ``N_motor = adj(Z)[0, 0]`` of the transfer
    functions from the motor force:
    PD ``Delta + (kp + kd s) N_load + kd_motor s N_motor``,
    PID ``s Delta + (kd s^2 + kp s + ki) N_load + kd_motor s^2 N_motor``.
    """
    mass, damp, stiff = plant.mass_matrix(), plant.damping_matrix(), plant.stiffness_matrix()

    def entry(i, j):
        return np.array([mass[i, j], damp[i, j], stiff[i, j]])

    if plant.dof == 1:
        delta = entry(0, 0)
        n_load = n_motor = np.array([1.0])
    else:
        delta = np.polysub(np.polymul(entry(0, 0), entry(1, 1)), np.polymul(entry(0, 1), entry(1, 0)))
        n_load = -entry(1, 0)
        n_motor = entry(1, 1)
    if integral:
        poly = np.polyadd(np.polymul([1.0, 0.0], delta), np.polymul([kd, kp, ki], n_load))
        poly = np.polyadd(poly, np.polymul([kd_motor, 0.0, 0.0], n_motor))
    else:
        poly = np.polyadd(delta, np.polymul([kd, kp], n_load))
        poly = np.polyadd(poly, np.polymul([kd_motor, 0.0], n_motor))
    poly = np.trim_zeros(np.asarray(poly, dtype=float), "f")
    return poly / poly[0]


def hurwitz_determinants(coefficients) -> np.ndarray:
    """Leading principal minors ``det H_1 .. det H_n`` of the Hurwitz matrix (App. F).

    ``coefficients`` are ``[1, a_1, ..., a_n]`` of ``P(s) = s^n + a_1 s^(n-1) + ... + a_n``
    (a non-monic polynomial is normalised); ``H[i, j] = a_(2i - j)`` (1-based,
    ``a_0 = 1``, ``a_k = 0`` outside ``0..n``).
    """
    a = np.asarray(coefficients, dtype=float)
    a = a / a[0]
    n = a.size - 1

    def coefficient(k):
        return a[k] if 0 <= k <= n else 0.0

    hurwitz = np.array([[coefficient(2 * i - j) for j in range(1, n + 1)] for i in range(1, n + 1)])
    return np.array([np.linalg.det(hurwitz[:m, :m]) for m in range(1, n + 1)])


def is_hurwitz(coefficients) -> bool:
    """Routh-Hurwitz criterion: all roots in the open left half-plane iff every ``det H_j > 0``."""
    return bool(np.all(hurwitz_determinants(coefficients) > 0.0))


@dataclass(frozen=True)
class GainInterval:
    """An interval of stabilising overall gains ``kc_min < Kc < kc_max`` (N/m).

    ``kc_min = 0`` means stable down to the bottom of the scan (arbitrarily small
    gains); ``kc_max = inf`` means stable up to the top of the scan.
    """

    kc_min: float
    kc_max: float

    def as_dict(self) -> dict:
        return {"kc_min": self.kc_min, "kc_max": self.kc_max if math.isfinite(self.kc_max) else None}


@dataclass(frozen=True)
class StabilityRange:
    """The stabilising gains of one plant and controller structure (4.12-4.13)."""

    plant: str
    strategy: str
    td: float
    ti: float | None
    td_motor: float
    intervals: tuple[GainInterval, ...]
    scan: tuple[float, float]

    @property
    def kc_min(self) -> float | None:
        """Lower end of the lowest interval (``None`` if no gain stabilises)."""
        return self.intervals[0].kc_min if self.intervals else None

    @property
    def kc_max(self) -> float | None:
        """Upper end of the highest interval (inf if unbounded, ``None`` if no gain stabilises)."""
        return self.intervals[-1].kc_max if self.intervals else None

    def contains(self, kc: float) -> bool:
        """Whether ``Kc`` lies in one of the intervals."""
        return any(i.kc_min < kc < i.kc_max for i in self.intervals)

    def as_dict(self) -> dict:
        kc_max = self.kc_max
        return {"plant": self.plant, "strategy": self.strategy, "td_s": self.td, "ti_s": self.ti,
                "td_motor_s": self.td_motor,
                "kc_min": self.kc_min,
                "kc_max": kc_max if kc_max is None or math.isfinite(kc_max) else None,
                "intervals": [i.as_dict() for i in self.intervals],
                "scan_kc": list(self.scan)}


def stable_gain_range(plant: PlantModel, strategy: str, td: float, ti: float | None = None,
                      td_motor: float = 0.0, scan: tuple[float, float] = KC_SCAN,
                      points_per_decade: int = POINTS_PER_DECADE) -> StabilityRange:
    """All intervals of ``Kc`` for which the friction-free closed loop is asymptotically stable.

    ``Kc`` is scanned on a logarithmic grid over ``scan``; every change of sign
    of the spectral abscissa between neighbouring grid points is refined with
    ``brentq`` to ``xtol = 1e-10 Kc``.  ``ti`` is required for the integrating
    strategies and ignored for PD.
    """
    _check_strategy(strategy)
    integral = strategy in INTEGRATING_STRATEGIES
    if integral and not (ti is not None and math.isfinite(ti) and ti > 0.0):
        raise ValueError(f"ti={ti!r}: an integrating strategy needs Ti > 0 s")
    low, high = scan
    if not (0.0 < low < high and math.isfinite(high)):
        raise ValueError(f"scan={scan!r}: needs 0 < low < high < inf")

    def abscissa(kc: float) -> float:
        kp, ki, kd, kd_motor = overall_gains(kc, td, ti if integral else None, td_motor)
        return spectral_abscissa(closed_loop_matrix(plant, kp, ki, kd, kd_motor, integral))

    decades = math.log10(high / low)
    grid = np.logspace(math.log10(low), math.log10(high), int(math.ceil(decades * points_per_decade)) + 1)
    values = np.array([abscissa(kc) for kc in grid])
    stable = values < 0.0
    edges = []
    for index in np.flatnonzero(stable[1:] != stable[:-1]):
        left, right = grid[index], grid[index + 1]
        edges.append(brentq(abscissa, left, right, xtol=1e-10 * left, rtol=1e-13))
    intervals = []
    start = 0.0 if stable[0] else None
    edge_iter = iter(edges)
    for index in range(1, grid.size):
        if stable[index] == stable[index - 1]:
            continue
        edge = next(edge_iter)
        if stable[index]:
            start = edge
        else:
            intervals.append(GainInterval(start, edge))
            start = None
    if start is not None:
        intervals.append(GainInterval(start, math.inf))
    ti_used = ti if integral else None
    return StabilityRange(plant.name, strategy, td, ti_used, td_motor, tuple(intervals), (low, high))


@dataclass(frozen=True)
class AssumptionOne:
    """Assumption 1 (Sec. 3.3.2) for a 1-DOF gain set: ``ki > 0``, ``kp > 0``, ``kp kd / m > ki``."""

    holds: bool
    kp: float
    ki: float
    kd: float
    mass: float
    ki_bound: float
    violations: tuple[str, ...]

    def as_dict(self) -> dict:
        return {"holds": self.holds, "kp": self.kp, "ki": self.ki, "kd": self.kd, "mass_kg": self.mass,
                "ki_bound": self.ki_bound, "violations": list(self.violations)}


def assumption_one(kp: float, ki: float, kd: float, mass: float) -> AssumptionOne:
    """Check Assumption 1; for ``F_s = 0`` it is the Routh-Hurwitz condition of ``m s^3 + kd s^2 + kp s + ki``."""
    if not (math.isfinite(mass) and mass > 0.0):
        raise ValueError(f"mass={mass!r}: must be > 0 kg")
    bound = kp * kd / mass
    violations = []
    if not ki > 0.0:
        violations.append(f"ki={ki!r} must be > 0 N/(m s)")
    if not kp > 0.0:
        violations.append(f"kp={kp!r} must be > 0 N/m")
    if not bound > ki:
        violations.append(f"kp kd / m = {bound:.6g} must exceed ki={ki!r}")
    return AssumptionOne(not violations, kp, ki, kd, mass, bound, tuple(violations))


@dataclass(frozen=True)
class EquilibriumSet:
    """Rest states with Coulomb friction (App. E), in error coordinates (setpoint at 0).

    The set is the segment traced by the friction force ``F`` in
    ``[-lower, upper]`` (N): :meth:`point` gives the state of the order of
    :func:`state_names` for one ``F``.  ``integral`` is True for the PID set (E.9).
    """

    dof: int
    integral: bool
    kp: float
    ki: float
    stiffness: float
    friction_on_load: bool
    lower: float
    upper: float

    @property
    def names(self) -> tuple[str, ...]:
        return state_names(self.dof)

    def point(self, force) -> np.ndarray:
        """State(s) at rest that hold the friction force ``force`` (N); shape ``(states, ...)``."""
        force = np.asarray(force, dtype=float)
        zero = np.zeros_like(force)
        if self.integral:
            load = zero
            xi = -force / self.ki
        else:
            load = -force / self.kp
            xi = zero
        if self.dof == 1:
            return np.stack([load, zero, xi])
        motor = load + force / self.stiffness if self.friction_on_load else load
        return np.stack([motor, load, zero, zero, xi])

    def intervals(self) -> dict[str, tuple[float, float]]:
        """Range of each state over the set: ``{name: (min, max)}``."""
        ends = self.point([-self.lower, self.upper])
        return {name: (float(min(row)), float(max(row))) for name, row in zip(self.names, ends)}

    def deviation(self, states: np.ndarray) -> np.ndarray:
        """Distance of each state (columns of ``states``) to the set's point of the same friction force.

        The friction force of a rest state is read from the integral term (PID,
        ``F = -ki xi``) or from the load error (PD, ``F = -kp x2``) and clipped to
        the friction band; the result is ``|state - point(F)|`` with the shape of ``states``.
        """
        states = np.asarray(states, dtype=float)
        load_row = self.names.index("x2" if self.dof == 2 else "x1")
        force = -self.ki * states[-1] if self.integral else -self.kp * states[load_row]
        return np.abs(states - self.point(np.clip(force, -self.lower, self.upper)))


def equilibrium_set(plant: PlantModel, strategy: str, kp: float, ki: float = 0.0,
                    position: float = 0.0) -> EquilibriumSet:
    """The equilibrium set of App. E for ``plant`` under ``strategy`` with gains ``kp``, ``ki``.

    The plant must have exactly one friction contact; its static band is taken
    at rest at ``position`` (m, for position-dependent friction).
    """
    _check_strategy(strategy)
    contacts = plant.contacts()
    if len(contacts) != 1:
        raise ValueError(f"plant {plant.name!r} has {len(contacts)} friction contacts; "
                         "the equilibrium sets of App. E need exactly one")
    (index, law), = contacts
    lower, upper = friction_bounds(law, position, 0.0)
    integral = strategy in INTEGRATING_STRATEGIES
    if integral and not ki > 0.0:
        raise ValueError(f"ki={ki!r}: the PID equilibrium set needs ki > 0 N/(m s)")
    return EquilibriumSet(plant.dof, integral, kp, ki, plant.stiffness,
                          index == plant.load_index, lower, upper)


def overall_form(preset: Preset, strategy: str) -> tuple[float, float | None, float]:
    """``(Td, Ti, Td1)`` (s) of a preset's default gains for ``strategy`` (4.3, 4.21).

    Presets given as ``kp, ki, kd`` (1-DOF) are converted with ``Td = kd / kp``,
    ``Ti = kp / ki`` and ``Td1 = kd_motor / kp``; ``Ti`` is ``None`` for PD.
    """
    gains = preset.gains(strategy)
    if "kc" in gains:
        td, ti, td_motor = gains["td"], gains["ti"], gains.get("td_motor", 0.0)
    else:
        kp = gains["kp"]
        td, ti, td_motor = gains["kd"] / kp, kp / gains["ki"], gains.get("kd_motor", 0.0) / kp
    if strategy != "damped_reset":
        td_motor = 0.0
    return td, (ti if strategy in INTEGRATING_STRATEGIES else None), td_motor


def preset_gain_range(preset: Preset, strategy: str, td: float | None = None, ti: float | None = None,
                      td_motor: float | None = None) -> StabilityRange:
    """:func:`stable_gain_range` of a preset's plant, with its default ``Td, Ti, Td1`` unless given."""
    default_td, default_ti, default_td_motor = overall_form(preset, strategy)
    return stable_gain_range(preset.plant, strategy,
                             default_td if td is None else td,
                             default_ti if ti is None else ti,
                             default_td_motor if td_motor is None else td_motor)
