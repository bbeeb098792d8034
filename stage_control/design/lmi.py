"""LMI stability tools of Sec. 4.5 and App. G: circle criterion (KYP), KYP synthesis, Bendixson-like criterion.

The Lur'e form (4.4)-(4.6)
--------------------------
``x' = A x + B u + H w``, ``y = C x``, ``w in -Psi(y)`` with ``Psi`` in the
sector ``[0, inf]`` (Coulomb friction, Fig. 4.2).  Here ``y`` is the velocity of
the mass that carries the friction contact and ``H`` the column that a force on
that mass enters (``1/m`` in its velocity row).  :func:`closed_loop_system`
takes the closed-loop matrix ``A + B K`` of :mod:`stage_control.design.stability`
(states ``[q, v]`` plus the integral term for PID, as in (4.8)/(4.9));
:func:`full_state_system` builds the open loop of Sec. 4.5.1 with the six
states ``[x1, x2, v1, v2, xi1, xi2]`` (an integrator on each position error) for
the synthesis of ``K_full`` in R^{1x6}.

The three conditions
--------------------
Each is solved as a semidefinite program with cvxpy and Clarabel, written so
that it always has a finite optimum: a margin ``t`` is maximised subject to the
condition with ``t`` in place of its strictness, and capped at 1.  The verdict is
``feasible`` for ``t > tolerance``, ``infeasible`` for ``t < -tolerance`` (or a
solver certificate of infeasibility), ``borderline`` in between or when the
solver reports an inaccurate solution.  A solver failure is reported as
``status`` with verdict ``borderline``, never raised.

* circle / KYP (G.1): ``P >= t I``, ``-(P Acl + Acl^T P) >= t I``, ``P H = C^T``.
  The zero (2,2) block of (G.3a) cannot be strictly negative, so the block
  inequality is read as its equivalent: the (1,1) block negative and the
  off-diagonal block zero.
* synthesis (G.2): ``Q >= t I``, ``-(A Q + Q A^T + B Z + Z^T B^T) >= t I``,
  ``Q C^T = H`` (the same reading of the zero block), ``K = Z Q^-1``.
* Bendixson-like (4.14): for a fixed ``mu``, ``P >= t I``,
  ``P (Acl - mu I) + (Acl - mu I)^T P >= 0``, ``H^T P = C`` and
  ``H^T (P Acl + Acl^T P) = -kappa C`` with ``kappa >= 0`` (the zero diagonal
  blocks of (4.14) force the blocks beside them to vanish); the periodic
  solutions are then excluded if ``tr(Acl) - (n - 2) mu < 0``.  The outer search
  over ``mu``: ``P > 0`` and the first inequality need ``mu <= min Re
  lambda(Acl)``, the trace condition needs ``mu > tr(Acl) / (n - 2)``; ``mu`` is
  searched on :data:`MU_POINTS` evenly spaced points of that interval (without
  its lower end).  An empty interval is a proof of infeasibility on its own,
  reported with the two bounds, and the LMI is still solved at the upper one to
  show what the solver says.

Numerics
--------
The states of a stage span metres, m/s and newtons, so the data are first
balanced by a diagonal similarity (``scipy.linalg.matrix_balance``, powers of 2)
and normalised (time scaled by the norm of ``A``, ``w`` and ``y`` scaled to unit
``H`` and ``C``).  Positive scalings of ``w`` and ``y`` keep the sector
``[0, inf]``, and a state scaling maps a solution ``P`` to ``D P D``, so the
verdict does not depend on the units the plant is written in (tested with
random signs and scales).

As an independent check, :func:`positive_real_check` evaluates ``Re G(j w)`` of
(4.7) on a frequency grid: strict positive realness needs it positive
everywhere, including ``w = 0``.  For every stage here ``y`` is a velocity of a
loop that holds the positions, so ``G(0) = 0``: the strict condition fails at
zero frequency whatever the gains, which is the frequency-domain face of the
thesis' argument (an equilibrium *set*, not a point).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import matrix_balance

from stage_control.design.stability import (
    INTEGRATING_STRATEGIES, closed_loop_matrix, overall_form, overall_gains, state_names)
from stage_sim.plant import PlantModel
from stage_sim.presets import Preset

LMI_KINDS = ("circle", "synthesis", "bendixson")
#: |margin| at or below this (on the normalised data) is reported as borderline
TOLERANCE = 1.0e-6
#: points of the mu grid of the Bendixson-like criterion
MU_POINTS = 24
SOLVER = "CLARABEL"
#: Clarabel's own statuses that cvxpy reports as inaccurate or failed
_ACCURATE = ("optimal",)
_INFEASIBLE = ("infeasible", "infeasible_inaccurate")


@dataclass(frozen=True)
class LureSystem:
    """``x' = A x + B u + H w``, ``y = C x``, ``w in -Psi(y)`` (4.4); ``A`` is closed-loop for the checks."""

    a: np.ndarray
    h: np.ndarray
    c: np.ndarray
    b: np.ndarray | None = None
    names: tuple[str, ...] = ()
    closed_loop: bool = True

    def __post_init__(self) -> None:
        n = self.a.shape[0]
        if self.a.shape != (n, n) or self.h.shape != (n,) or self.c.shape != (n,):
            raise ValueError(f"LureSystem: A must be n x n and H, C of length n (n={n})")
        if self.b is not None and self.b.shape != (n,):
            raise ValueError(f"LureSystem: B must have length n={n}")
        arrays = [self.a, self.h, self.c] + ([] if self.b is None else [self.b])
        if not all(np.all(np.isfinite(x)) for x in arrays):
            raise ValueError("LureSystem: every entry of A, B, H, C must be finite")

    @property
    def n(self) -> int:
        return self.a.shape[0]

    def transfer(self, omega: np.ndarray) -> np.ndarray:
        """``G(j omega) = C (j omega I - A)^-1 H`` of (4.7), omega in rad/s."""
        eye = np.eye(self.n)
        return np.array([self.c @ np.linalg.solve(1j * w * eye - self.a, self.h) for w in omega])

    def scaled(self, scales: np.ndarray) -> "LureSystem":
        """The same system in states ``z = x / scales`` (``x = D z``, ``D = diag(scales)``)."""
        d = np.asarray(scales, dtype=float)
        return LureSystem(self.a * d[None, :] / d[:, None], self.h / d, self.c * d,
                          None if self.b is None else self.b / d, self.names, self.closed_loop)


def _contact(plant: PlantModel) -> int:
    contacts = plant.contacts()
    if len(contacts) != 1:
        raise ValueError(f"plant {plant.name!r} has {len(contacts)} friction contacts; the Lur'e form "
                         "(4.4) here needs exactly one")
    return contacts[0][0]


def closed_loop_system(plant: PlantModel, kp: float, ki: float, kd: float, kd_motor: float = 0.0,
                       integral: bool = True) -> LureSystem:
    """The closed loop (4.6) of a P(I)D on ``plant``: ``A + B K`` from :func:`closed_loop_matrix`."""
    index = _contact(plant)
    a = closed_loop_matrix(plant, kp, ki, kd, kd_motor, integral)
    n, dof = a.shape[0], plant.dof
    h, c = np.zeros(n), np.zeros(n)
    h[dof + index] = 1.0 / plant.masses[index]
    c[dof + index] = 1.0
    names = state_names(dof)
    names = names if integral else names[:-1]
    return LureSystem(a, h, c, names=names)


def full_state_system(plant: PlantModel) -> LureSystem:
    """Open loop of Sec. 4.5.1 for the synthesis: ``[x1, x2, v1, v2, xi1, xi2]``, ``xi_j' = x_j``.

    ``u`` is the motor force, so ``u = K_full x`` with ``K_full`` in R^{1x6}.
    """
    if plant.dof != 2:
        raise ValueError(f"plant {plant.name!r} has {plant.dof} mass(es); K_full in R^(1x6) of "
                         "Sec. 4.5.1 needs the 2-mass stage")
    index = _contact(plant)
    a_mech, b_mech = plant.state_space()
    a = np.zeros((6, 6))
    a[:4, :4] = a_mech
    a[4, 0] = a[5, 1] = 1.0
    b = np.zeros(6)
    b[:4] = b_mech[:, 0]
    h, c = np.zeros(6), np.zeros(6)
    h[2 + index] = 1.0 / plant.masses[index]
    c[2 + index] = 1.0
    return LureSystem(a, h, c, b, ("x1", "x2", "v1", "v2", "xi1", "xi2"), closed_loop=False)


@dataclass(frozen=True)
class LmiResult:
    """The answer of one condition: verdict, solver status, margin and what was found."""

    lmi: str
    verdict: str
    status: str
    margin: float | None
    tolerance: float
    solver: str = SOLVER
    mu: float | None = None
    reason: str = ""
    details: dict = field(default_factory=dict)

    @property
    def feasible(self) -> bool | None:
        """True / False for a clear answer, ``None`` when borderline."""
        return {"feasible": True, "infeasible": False}.get(self.verdict)

    def as_dict(self) -> dict:
        out = {"lmi": self.lmi, "feasible": self.feasible, "verdict": self.verdict, "solver": self.solver,
               "status": self.status, "margin": self.margin, "tolerance": self.tolerance,
               "reason": self.reason}
        if self.lmi == "bendixson":
            out["mu"] = self.mu
        out.update(self.details)
        return out


def _normalise(system: LureSystem) -> tuple[LureSystem, np.ndarray, float]:
    """Balanced and normalised copy, the state scales ``D`` (x = D z) and the time scale."""
    _, (scales, _) = matrix_balance(system.a, permute=False, separate=True)
    balanced = system.scaled(scales)
    rate = float(np.linalg.norm(balanced.a, 2)) or 1.0
    h = balanced.h / rate
    h_norm, c_norm = float(np.linalg.norm(h)), float(np.linalg.norm(balanced.c))
    if h_norm == 0.0 or c_norm == 0.0:
        raise ValueError("LureSystem: H and C must not be zero")
    b = None if balanced.b is None else balanced.b / rate
    return (LureSystem(balanced.a / rate, h / h_norm, balanced.c / c_norm, b, system.names,
                       system.closed_loop), scales, rate)


def velocity_output(system: LureSystem, rtol: float = 1.0e-9) -> bool:
    """Whether ``y`` is the time derivative of a combination ``e^T x`` that ``u`` and ``w`` do not drive.

    Then ``e^T A = C``, ``e^T B = 0`` and ``e^T H = 0`` (least squares, residual
    below ``rtol`` of ``|C|``), so for every feedback ``K`` with ``A + B K``
    invertible ``G(s) = s e^T (sI - A - BK)^-1 H`` and ``G(0) = 0``: no gain
    makes ``G`` strictly positive real.  True for every stage here (``y`` is the
    velocity at the contact, ``e`` picks its position).
    """
    rows = [system.a.T, system.h[None, :]] + ([] if system.b is None else [system.b[None, :]])
    matrix = np.vstack(rows)                                        # A^T e = C^T, H^T e = 0, B^T e = 0
    target = np.concatenate([system.c, np.zeros(matrix.shape[0] - system.n)])
    e, *_ = np.linalg.lstsq(matrix, target, rcond=None)
    residual = float(np.linalg.norm(matrix @ e - target))
    return residual <= rtol * float(np.linalg.norm(system.c))


def _verdict(status: str, margin: float | None, tolerance: float) -> str:
    if status in _INFEASIBLE:
        return "infeasible"
    if margin is None or status not in _ACCURATE:
        return "borderline"
    if margin > tolerance:
        return "feasible"
    return "infeasible" if margin < -tolerance else "borderline"


def _solve(problem, margin_variable) -> tuple[str, float | None]:
    """Solve with Clarabel; any solver failure comes back as a status, not an exception."""
    import cvxpy as cp
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # an inaccurate solution shows in the status
            problem.solve(solver=SOLVER)
    except (cp.error.SolverError, ArithmeticError, ValueError) as error:
        return f"solver_error: {error}", None
    value = margin_variable.value
    return str(problem.status), (None if value is None else float(value))


def _sym(matrix):
    return 0.5 * (matrix + matrix.T)


_ZERO_TEXT = ("; y is the derivative of a state that u and w do not drive, so G(0) = 0 for every gain "
              "and the strict inequality fails at zero frequency (its margin can only approach 0)")


def circle_criterion(system: LureSystem, tolerance: float = TOLERANCE) -> LmiResult:
    """KYP form of the circle criterion (G.1): is ``G(s)`` of (4.7) strictly positive real?"""
    import cvxpy as cp
    if not system.closed_loop:
        raise ValueError("circle_criterion needs the closed-loop matrix A + B K")
    norm, scales, _ = _normalise(system)
    n = norm.n
    p = cp.Variable((n, n), symmetric=True)
    t = cp.Variable()
    eye = np.eye(n)
    lyapunov = p @ norm.a + norm.a.T @ p
    constraints = [p - t * eye >> 0, -_sym(lyapunov) - t * eye >> 0,
                   p @ norm.h == norm.c, t <= 1.0]
    status, margin = _solve(cp.Problem(cp.Maximize(t), constraints), t)
    verdict = _verdict(status, margin, tolerance)
    zero = velocity_output(norm)
    if zero and verdict == "borderline":
        verdict = "infeasible"  # the margin's supremum is 0 and not attained: G(0) = 0
    check = positive_real_check(system)
    details = {"positive_real": check}
    if verdict == "feasible":
        details["p"] = _plant_units(p.value, system, scales).tolist()
    reason = {"feasible": "a P > 0 satisfies (G.1): G(s) is strictly positive real, the loop is "
                          "absolutely stable for every friction law in the sector [0, inf]",
              "infeasible": "no P > 0 satisfies (G.1): the circle criterion cannot certify absolute "
                            "stability" + (_ZERO_TEXT if zero else ""),
              "borderline": "the margin of (G.1) is zero to the solver's accuracy"}[verdict]
    details["g_zero_for_every_gain"] = zero
    return LmiResult("circle", verdict, status, margin, tolerance, reason=reason, details=details)


def _plant_units(p_normalised: np.ndarray, system: LureSystem, scales: np.ndarray) -> np.ndarray:
    """``P`` of (G.1) for the system as given: undo the scaling of ``w``, ``y`` and the states.

    On the balanced states ``z`` (``x = D z``) ``P_z H_z = C_z^T`` holds with
    ``P_z = P_n |C_z| / |H_z|``; in ``x``, ``P = D^-1 P_z D^-1``.
    """
    balanced = system.scaled(scales)
    p_z = p_normalised * np.linalg.norm(balanced.c) / np.linalg.norm(balanced.h)
    p_z = 0.5 * (p_z + p_z.T)
    return p_z / scales[:, None] / scales[None, :]


def kyp_synthesis(system: LureSystem, tolerance: float = TOLERANCE) -> LmiResult:
    """KYP synthesis by ``Q = P^-1``, ``Z = K Q`` (G.2/G.3): a full-state ``K`` that makes (G.1) hold."""
    import cvxpy as cp
    if system.b is None or system.closed_loop:
        raise ValueError("kyp_synthesis needs the open loop with its input column B")
    norm, scales, _ = _normalise(system)
    n = norm.n
    q = cp.Variable((n, n), symmetric=True)
    z = cp.Variable((1, n))
    t = cp.Variable()
    eye = np.eye(n)
    b = norm.b[:, None]
    lyapunov = norm.a @ q + q @ norm.a.T + b @ z + z.T @ b.T
    constraints = [q - t * eye >> 0, -_sym(lyapunov) - t * eye >> 0, q @ norm.c == norm.h, t <= 1.0]
    status, margin = _solve(cp.Problem(cp.Maximize(t), constraints), t)
    verdict = _verdict(status, margin, tolerance)
    zero = velocity_output(norm)
    if zero and verdict == "borderline":
        verdict = "infeasible"
    details = {}
    if verdict == "feasible":
        gain_scaled = np.linalg.solve(q.value.T, z.value.T).T[0]  # K_z = Z Q^-1
        gain = gain_scaled / scales                                 # u = K_z z = K x, x = D z
        details["k_full"] = [float(k) for k in gain]
        details["states"] = list(system.names)
    details["g_zero_for_every_gain"] = zero
    reason = {"feasible": "(G.2) holds: K_full = Z Q^-1 renders G(s) strictly positive real",
              "infeasible": "(G.2) has no solution: no state feedback makes the loop absolutely stable "
                            "by the circle criterion" + (_ZERO_TEXT if zero else ""),
              "borderline": "the margin of (G.2) is zero to the solver's accuracy"}[verdict]
    return LmiResult("synthesis", verdict, status, margin, tolerance, reason=reason, details=details)


def _bendixson_at(norm: LureSystem, mu: float) -> tuple[str, float | None, float | None]:
    import cvxpy as cp
    n = norm.n
    p = cp.Variable((n, n), symmetric=True)
    kappa = cp.Variable(nonneg=True)
    t = cp.Variable()
    eye = np.eye(n)
    shifted = norm.a - mu * eye
    constraints = [p - t * eye >> 0, _sym(p @ shifted + shifted.T @ p) >> 0,
                   norm.h @ p == norm.c,
                   norm.h @ (p @ norm.a + norm.a.T @ p) == -kappa * norm.c, t <= 1.0]
    status, margin = _solve(cp.Problem(cp.Maximize(t), constraints), t)
    return status, margin, (None if kappa.value is None else float(kappa.value))


def mu_interval(system: LureSystem) -> tuple[float, float]:
    """``(tr(Acl)/(n-2), min Re lambda(Acl))`` (1/s): ``mu`` must lie above the first and at most at the second."""
    if system.n <= 2:
        raise ValueError("the Bendixson-like criterion (4.14) needs n > 2 states")
    low = float(np.trace(system.a)) / (system.n - 2)
    high = float(np.min(np.linalg.eigvals(system.a).real))
    return low, high


def bendixson(system: LureSystem, tolerance: float = TOLERANCE, mu_points: int = MU_POINTS) -> LmiResult:
    """Bendixson-like criterion (4.14) with the outer grid search over ``mu`` (module docstring)."""
    if not system.closed_loop:
        raise ValueError("bendixson needs the closed-loop matrix A + B K")
    norm, _, rate = _normalise(system)
    low, high = mu_interval(norm)      # on the normalised data; mu in 1/s is rate times these
    interval = {"mu_low": low * rate, "mu_high": high * rate, "trace": float(np.trace(system.a))}
    if not low < high:
        status, margin, _ = _bendixson_at(norm, high)
        reason = (f"no mu exists: P > 0 with (4.14) needs mu <= min Re lambda = {high * rate:.6g} 1/s, "
                  f"and tr(A) - (n-2) mu < 0 needs mu > tr(A)/(n-2) = {low * rate:.6g} 1/s")
        return LmiResult("bendixson", "infeasible", status, margin, tolerance, mu=None, reason=reason,
                         details={"mu_interval": interval, "mu_grid": [
                             {"mu": high * rate, "status": status, "margin": margin}]})
    grid = np.linspace(low, high, mu_points + 1)[1:]
    tried, best = [], None
    for mu in grid:
        status, margin, kappa = _bendixson_at(norm, float(mu))
        tried.append({"mu": float(mu) * rate, "status": status, "margin": margin})
        verdict = _verdict(status, margin, tolerance)
        rank = {"feasible": 2, "borderline": 1, "infeasible": 0}[verdict]
        score = -math.inf if margin is None else margin
        if best is None or (rank, score) > (best[0], best[-1]):
            best = (rank, verdict, status, margin, float(mu) * rate, kappa, score)
        if verdict == "feasible":
            break
    _, verdict, status, margin, mu, kappa, _ = best
    reason = {"feasible": f"(4.14) holds at mu = {mu:.6g} 1/s with tr(A) - (n-2) mu < 0: no periodic "
                          "solution (quasi-periodic or chaotic ones are not excluded)",
              "infeasible": f"(4.14) has no solution at any of the {len(tried)} mu in "
                            f"({low * rate:.6g}, {high * rate:.6g}] 1/s",
              "borderline": "the best margin of (4.14) over the mu grid is zero to the solver's accuracy"}[verdict]
    details = {"mu_interval": interval, "mu_grid": tried}
    if kappa is not None and verdict == "feasible":
        details["kappa"] = kappa
    return LmiResult("bendixson", verdict, status, margin, tolerance, mu=mu if verdict != "infeasible" else None,
                     reason=reason, details=details)


def positive_real_check(system: LureSystem, points: int = 400) -> dict:
    """``min Re G(j w)`` of (4.7) over ``w = 0`` and a log grid around the eigenvalues' magnitudes.

    Independent of the LMI: strictly positive real needs this minimum > 0.
    """
    eig = np.abs(np.linalg.eigvals(system.a))
    eig = eig[eig > 0.0]
    low, high = (eig.min() / 100.0, eig.max() * 100.0) if eig.size else (1e-3, 1e3)
    omega = np.logspace(math.log10(low), math.log10(high), points)
    singular = np.linalg.matrix_rank(system.a) < system.n          # a pole at s = 0: no G(0)
    if not singular:
        omega = np.concatenate([[0.0], omega])
    real = system.transfer(omega).real
    index = int(np.argmin(real))
    return {"g_at_zero": None if singular else float(real[0]), "min_re_g": float(real[index]),
            "at_omega_rad_s": float(omega[index])}


def preset_lmi(preset: Preset, kind: str, strategy: str = "pid", kc: float | None = None,
               td: float | None = None, ti: float | None = None, td_motor: float | None = None) -> LmiResult:
    """One condition of :data:`LMI_KINDS` for a preset's plant and P(I)D structure at gain ``kc``.

    ``kc`` defaults to the preset's; ``synthesis`` ignores the controller (it designs ``K_full``).
    """
    if kind not in LMI_KINDS:
        raise ValueError(f"lmi={kind!r}: allowed values are {', '.join(LMI_KINDS)}")
    if kind == "synthesis":
        return kyp_synthesis(full_state_system(preset.plant))
    default_td, default_ti, default_td_motor = overall_form(preset, strategy)
    td = default_td if td is None else td
    ti = default_ti if ti is None else ti
    td_motor = default_td_motor if td_motor is None else td_motor
    integral = strategy in INTEGRATING_STRATEGIES
    if kc is None:
        gains = preset.gains(strategy)
        kc = gains["kc"] if "kc" in gains else gains["kp"]
    kp, ki, kd, kd_motor = overall_gains(kc, td, ti if integral else None, td_motor)
    result = (circle_criterion if kind == "circle" else bendixson)(
        closed_loop_system(preset.plant, kp, ki, kd, kd_motor, integral))
    details = dict(result.details, kc=kc, td_s=td, ti_s=ti if integral else None, td_motor_s=td_motor)
    return LmiResult(result.lmi, result.verdict, result.status, result.margin, result.tolerance,
                     result.solver, result.mu, result.reason, details)
