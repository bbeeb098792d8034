"""Linear stability ranges (App. F), Routh-Hurwitz, Assumption 1 and the equilibrium sets (App. E).

Every range is checked against a computation that does not use the code under
test: the characteristic polynomial written out from the transfer functions of
App. F, the Routh-Hurwitz determinants of that polynomial, and the static
force balance solved with numpy.
"""
import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from stage_control.cli import stability as stability_cli
from stage_control.design.stability import (
    assumption_one, characteristic_polynomial, closed_loop_matrix, equilibrium_set,
    hurwitz_determinants, is_hurwitz, overall_gains, preset_gain_range, stable_gain_range)
from stage_sim.presets import get_preset

FLEXIBLE = get_preset("flexible_benchmark")
M1, M2, K, D, FS = 1.0, 0.1, 1000.0, 10.0, 0.5       # Table 4.1
TD, TI = 0.02, 1.0 / 15.0                            # Table 4.2


def app_f_polynomial(kc: float, integral: bool) -> np.ndarray:
    """The closed-loop coefficients of App. F, ``[1, a1, ..., an]``, written out by hand.

    ``a1`` is ``(m1 + m2) d / (m1 m2)``: the thesis prints it without ``d``, but
    expanding (F.5) with (F.1) gives the factor (and the printed bounds agree with it).
    ``ki = Kc / Ti`` is the thesis' ``Ti Kc`` with its ``Ti = 15``.
    """
    ki = kc / TI
    mm = M1 * M2
    a1 = (M1 + M2) * D / mm
    a2 = ((M1 + M2) * K + D * kc * TD) / mm
    a3 = (K * kc * TD + D * kc) / mm
    if not integral:
        return np.array([1.0, a1, a2, a3, K * kc / mm])
    return np.array([1.0, a1, a2, a3, (D * ki + K * kc) / mm, K * ki / mm])


def routh_bound(low: float, high: float, integral: bool) -> float:
    """The gain where the last-but-one Hurwitz determinant of the App. F polynomial changes sign."""
    return brentq(lambda kc: hurwitz_determinants(app_f_polynomial(kc, integral))[-2], low, high,
                  xtol=1e-9)


def test_pd_range_matches_thesis_and_routh():
    result = stable_gain_range(FLEXIBLE.plant, "pd", TD)
    assert len(result.intervals) == 1
    assert result.kc_min == 0.0                       # stable down to the smallest gain scanned
    assert math.ceil(result.kc_max) == 10084          # (4.12): Kc < 10084
    assert result.kc_max == pytest.approx(routh_bound(5000.0, 20000.0, integral=False), rel=1e-9)
    for kc, stable in ((result.kc_max * (1 - 1e-6), True), (result.kc_max * (1 + 1e-6), False),
                       (1.0, True)):
        assert is_hurwitz(app_f_polynomial(kc, integral=False)) is stable


def test_pid_range_matches_thesis_and_routh():
    result = stable_gain_range(FLEXIBLE.plant, "pid", TD, TI)
    assert len(result.intervals) == 1
    assert math.floor(result.kc_min) == 798           # (4.13): 798 < Kc < 9917
    assert math.ceil(result.kc_max) == 9917
    assert result.kc_min == pytest.approx(routh_bound(100.0, 2000.0, integral=True), rel=1e-9)
    assert result.kc_max == pytest.approx(routh_bound(5000.0, 20000.0, integral=True), rel=1e-9)
    for bound in (result.kc_min, result.kc_max):
        inside = bound * (1 + 1e-6) if bound == result.kc_min else bound * (1 - 1e-6)
        outside = bound * (1 - 1e-6) if bound == result.kc_min else bound * (1 + 1e-6)
        assert is_hurwitz(app_f_polynomial(inside, integral=True))
        assert not is_hurwitz(app_f_polynomial(outside, integral=True))


@pytest.mark.parametrize("kc", [500.0, 3000.0, 12000.0])
@pytest.mark.parametrize("integral", [False, True])
def test_polynomial_and_matrix_agree_with_app_f(kc, integral):
    kp, ki, kd, _ = overall_gains(kc, TD, TI if integral else None)
    polynomial = characteristic_polynomial(FLEXIBLE.plant, kp, ki, kd, integral=integral)
    np.testing.assert_allclose(polynomial, app_f_polynomial(kc, integral), rtol=1e-12)
    eigenvalues = np.sort_complex(np.linalg.eigvals(closed_loop_matrix(FLEXIBLE.plant, kp, ki, kd,
                                                                       integral=integral)))
    np.testing.assert_allclose(eigenvalues, np.sort_complex(np.roots(polynomial)), rtol=1e-7)


def test_damped_reset_range_checked_by_routh():
    result = preset_gain_range(FLEXIBLE, "damped_reset")
    preset_td1 = FLEXIBLE.gains("damped_reset")["td_motor"]
    assert result.td_motor == pytest.approx(preset_td1) and result.td_motor > 0.0
    for interval in result.intervals:
        high = interval.kc_max if math.isfinite(interval.kc_max) else 1e7
        for kc, stable in ((interval.kc_min * 0.999, False), (interval.kc_min * 1.001, True),
                           (math.sqrt(interval.kc_min * high), True)):
            kp, ki, kd, kd_motor = overall_gains(kc, TD, TI, preset_td1)
            assert is_hurwitz(characteristic_polynomial(FLEXIBLE.plant, kp, ki, kd, kd_motor)) is stable


def test_one_dof_pid_lower_bound_in_closed_form():
    # m s^3 + (kd + c) s^2 + kp s + ki is Hurwitz iff (Kc Td + c) Kc > m Kc / Ti
    preset = get_preset("single_mass")
    mass, viscous = preset.plant.masses[0], preset.plant.friction[0].viscous
    td, ti = 0.1, 0.5
    result = stable_gain_range(preset.plant, "pid", td, ti)
    assert [i.kc_max for i in result.intervals] == [math.inf]
    assert result.kc_min == pytest.approx((mass / ti - viscous) / td, rel=1e-9)


def test_routh_hurwitz_on_known_polynomials():
    assert is_hurwitz(np.poly([-1.0, -2.0, -3.0]))
    assert is_hurwitz([2.0, 2.0, 2.0, 2.0]) is False          # s^3 + s^2 + s + 1: roots on the axis
    assert is_hurwitz([1.0, 1.0, 1.0, 2.0]) is False          # a1 a2 < a3
    assert not is_hurwitz(np.poly([-1.0, 0.5 + 2j, 0.5 - 2j]).real)


def test_assumption_one_is_routh_for_the_frictionless_mass():
    preset = get_preset("single_mass")
    gains = preset.gains("pid")
    check = assumption_one(gains["kp"], gains["ki"], gains["kd"], preset.plant.masses[0])
    assert check.holds and check.ki_bound == pytest.approx(45.0)   # 18 * 2.5 / 1 > 40
    assert not assumption_one(18.0, 50.0, 2.5, 1.0).holds
    assert not assumption_one(18.0, 0.0, 2.5, 1.0).holds
    rng = np.random.default_rng(1)
    for kp, ki, kd, mass in rng.uniform(0.1, 10.0, size=(50, 4)):
        assert assumption_one(kp, ki, kd, mass).holds == is_hurwitz([mass, kd, kp, ki])


def static_rest_states(kp: float, ki: float, friction: float, integral: bool) -> np.ndarray:
    """Solve the force balance at rest (E.4 / E.8) for ``[x1, x2, xi]`` with numpy."""
    if integral:   # unknowns x1, x2, i; rows: motor, carriage, xi' = x2 = 0
        a = np.array([[-K, K, 1.0], [K, -K, 0.0], [0.0, 1.0, 0.0]])
        x1, x2, i = np.linalg.solve(a, [0.0, friction, 0.0])
        return np.array([x1, x2, -i / ki])
    a = np.array([[-K, K - kp], [K, -K]])
    x1, x2 = np.linalg.solve(a, [0.0, friction])
    return np.array([x1, x2, 0.0])


@pytest.mark.parametrize("strategy, kc", [("pd", 4000.0), ("pd", 600.0), ("pid", 2000.0)])
def test_equilibrium_sets_solve_the_force_balance(strategy, kc):
    integral = strategy == "pid"
    kp, ki = kc, (kc / TI if integral else 0.0)
    eq = equilibrium_set(FLEXIBLE.plant, strategy, kp, ki)
    intervals = eq.intervals()
    ends = np.array([static_rest_states(kp, ki, f, integral) for f in (-FS, FS)])
    for column, name in enumerate(("x1", "x2", "xi")):
        assert intervals[name] == pytest.approx((ends[:, column].min(), ends[:, column].max()), abs=1e-15)
    assert intervals["v1"] == intervals["v2"] == (0.0, 0.0)
    if integral:
        assert intervals["x1"] == pytest.approx((-FS / K, FS / K))
        assert intervals["xi"] == pytest.approx((-FS / ki, FS / ki))
    else:
        half = abs(K - kc) * FS / (K * kc)
        assert intervals["x2"] == pytest.approx((-FS / kc, FS / kc))
        assert intervals["x1"] == pytest.approx((-half, half))
    # a point of the set is at zero distance, a point beside it is not
    inside = eq.point(0.3)
    assert np.all(eq.deviation(inside) < 1e-15)
    outside = inside.copy()
    outside[0] += 1e-4
    assert eq.deviation(outside)[0] == pytest.approx(1e-4)


def test_stability_cli_json(capsys):
    assert stability_cli.main(["--preset", "flexible_benchmark", "--strategy", "pid", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert math.floor(result["kc_min"]) == 798 and math.ceil(result["kc_max"]) == 9917
    assert result["intervals"] == [{"kc_min": result["kc_min"], "kc_max": result["kc_max"]}]
    assert all(check["hurwitz"] for check in result["routh_hurwitz_check"])


def test_stability_cli_one_dof_reports_assumption_one_and_rejects_bad_values(capsys):
    assert stability_cli.main(["--preset", "single_mass", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["assumption_1"]["holds"] is True
    assert result["kc_max"] is None                     # no upper bound for the 1-DOF PID
    with pytest.raises(SystemExit) as exit_info:
        stability_cli.main(["--ti", "0"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--ti" in err and "allowed range" in err
