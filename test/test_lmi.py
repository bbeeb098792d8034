"""The LMI conditions of Sec. 4.5 / App. G: the thesis' infeasible answers, positive controls with known answers,
and invariance of the verdict to the units the states are written in."""
from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stage_control.cli import stability as stability_cli
from stage_control.design.lmi import (
    LureSystem, bendixson, circle_criterion, closed_loop_system, full_state_system, kyp_synthesis,
    mu_interval, preset_lmi)
from stage_control.design.stability import overall_gains
from stage_sim.presets import get_preset

BENCHMARK = get_preset("flexible_benchmark")


def _velocity_loop(mass=0.1, damping=10.0, with_input=False):
    """A damped mass seen from its velocity, ``m v' = -c v + w``: G(s) = 1 / (m s + c), SPR for c > 0, P = m."""
    b = np.array([1.0 / mass]) if with_input else None
    return LureSystem(np.array([[-damping / mass]]), np.array([1.0 / mass]), np.array([1.0]), b,
                      closed_loop=not with_input)


#: three real modes near each other, friction on the first: P = I, kappa = 2 solve (4.14) for mu in (-3.3, -1.2]
CLUSTERED = LureSystem(np.diag([-1.0, -1.2, -1.1]), np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]))


@pytest.mark.parametrize("strategy", ["pd", "pid"])
@pytest.mark.parametrize("kind", ["circle", "bendixson"])
def test_benchmark_checks_are_infeasible_as_the_thesis_reports(kind, strategy):
    result = preset_lmi(BENCHMARK, kind, strategy)
    assert result.verdict == "infeasible", result.as_dict()
    assert result.feasible is False and result.solver == "CLARABEL"
    if kind == "circle":
        # the frequency-domain face of it, computed without the LMI: Re G(j w) < 0 somewhere, G(0) = 0
        check = result.details["positive_real"]
        assert check["min_re_g"] < 0.0 and abs(check["g_at_zero"]) < 1e-9
        assert result.margin < -1e-3
    else:
        low, high = result.details["mu_interval"]["mu_low"], result.details["mu_interval"]["mu_high"]
        assert low < high and all(p["status"].startswith("infeasible") for p in result.details["mu_grid"])


@pytest.mark.parametrize("preset", ["flexible_benchmark", "nano_stage"])
def test_synthesis_is_infeasible(preset):
    result = preset_lmi(get_preset(preset), "synthesis")
    assert result.verdict == "infeasible" and result.margin <= result.tolerance
    assert result.details["g_zero_for_every_gain"] is True and "k_full" not in result.details


def test_circle_positive_control_finds_the_analytic_p():
    result = circle_criterion(_velocity_loop(mass=0.1, damping=10.0))
    assert result.verdict == "feasible" and result.status == "optimal"
    assert result.details["p"][0][0] == pytest.approx(0.1, rel=1e-6)  # P H = C^T with H = 1/m gives P = m
    two_state = LureSystem(np.array([[0.0, 1.0], [-3.0, -4.0]]), np.array([0.0, 1.0]), np.array([2.0, 1.0]))
    assert circle_criterion(two_state).verdict == "feasible"  # G = (s + 2) / ((s + 1)(s + 3)) is SPR


def test_circle_negative_control_relative_degree_two():
    """G = 1 / ((s + 1)(s + 2)): C H = 0, so H^T P H = 0 contradicts P > 0."""
    system = LureSystem(np.array([[0.0, 1.0], [-2.0, -3.0]]), np.array([0.0, 1.0]), np.array([1.0, 0.0]))
    result = circle_criterion(system)
    assert result.verdict == "infeasible" and result.details["positive_real"]["min_re_g"] < 0.0


def test_positive_real_but_not_strictly():
    """On the boundary of (G.1) the margin is 0: borderline, unless G(0) = 0 is proved for every gain.

    G = 1/s (P = 1 gives P A + A^T P = 0) is borderline; the single mass under PD seen from its
    velocity, G = s / (m s^2 + (c + kd) s + kp), is positive real with G(0) = 0: infeasible with that reason.
    """
    integrator = circle_criterion(LureSystem(np.zeros((1, 1)), np.array([1.0]), np.array([1.0])))
    assert integrator.verdict == "borderline" and integrator.feasible is None
    assert abs(integrator.margin) <= integrator.tolerance
    result = preset_lmi(get_preset("single_mass"), "circle", "pd")
    assert abs(result.margin) <= result.tolerance
    assert result.verdict == "infeasible" and result.details["g_zero_for_every_gain"] is True
    assert "G(0) = 0" in result.reason


@pytest.mark.parametrize("system", [
    LureSystem(np.array([[1.0]]), np.array([1.0]), np.array([1.0]), np.array([1.0]), closed_loop=False),
    _velocity_loop(with_input=True)], ids=["unstable_first_order", "velocity_loop"])
def test_synthesis_positive_control_gain_passes_the_check(system):
    result = kyp_synthesis(system)
    assert result.verdict == "feasible"
    gain = np.array(result.details["k_full"])
    closed = LureSystem(system.a + np.outer(system.b, gain), system.h, system.c)
    assert circle_criterion(closed).verdict == "feasible"
    if system.a[0, 0] == 1.0:
        assert gain[0] < -1.0  # x' = (1 + K) x + w is SPR iff K < -1


def test_bendixson_positive_control():
    low, high = mu_interval(CLUSTERED)
    assert (low, high) == pytest.approx((-3.3, -1.2))
    result = bendixson(CLUSTERED)
    assert result.verdict == "feasible" and low < result.mu <= high
    assert np.trace(CLUSTERED.a) - (CLUSTERED.n - 2) * result.mu < 0.0
    assert result.details["kappa"] >= 0.0


def test_bendixson_empty_mu_interval_is_infeasible_with_the_bounds():
    """Modes -1, -1, -1, -20: mu <= -20 and mu > tr / 2 = -11.5 cannot both hold."""
    e1 = np.array([1.0, 0.0, 0.0, 0.0])
    spread = LureSystem(np.diag([-1.0, -1.0, -1.0, -20.0]), e1, e1)
    result = bendixson(spread)
    assert result.verdict == "infeasible" and "no mu exists" in result.reason


def test_bad_systems_are_refused_with_the_field():
    with pytest.raises(ValueError, match="finite"):
        LureSystem(np.array([[np.nan]]), np.array([1.0]), np.array([1.0]))
    with pytest.raises(ValueError, match="n > 2"):
        bendixson(_velocity_loop())
    with pytest.raises(ValueError, match="2-mass"):
        full_state_system(get_preset("single_mass").plant)


def _random_scaling(data, n):
    signs = data.draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=n, max_size=n))
    exponents = data.draw(st.lists(st.integers(-6, 6), min_size=n, max_size=n))
    return np.array(signs) * 10.0 ** np.array(exponents, dtype=float)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_verdict_is_invariant_to_state_scaling(data):
    """x = D z with random signs and powers of ten: the same verdict and the sign of the margin
    (where it is not within the tolerance of 0).

    The margin's size is measured in the balanced coordinates and moves with them (by up to a few times).
    """
    kp, ki, kd, kd_motor = overall_gains(2500.0, 0.02, 1.0 / 15.0)
    cases = [(closed_loop_system(BENCHMARK.plant, kp, ki, kd), circle_criterion),
             (full_state_system(BENCHMARK.plant), kyp_synthesis),
             (CLUSTERED, bendixson),
             (LureSystem(np.array([[0.0, 1.0], [-3.0, -4.0]]), np.array([0.0, 1.0]), np.array([2.0, 1.0])),
              circle_criterion)]
    index = data.draw(st.integers(0, len(cases) - 1))
    system, condition = cases[index]
    reference = condition(system)
    scaled = condition(system.scaled(_random_scaling(data, system.n)))
    assert scaled.verdict == reference.verdict
    # a margin within the solver's tolerance of 0 has no sign to keep (the synthesis LMI's fails
    # at zero frequency and can only approach 0: -5e-5 unscaled, +2.4e-10 scaled, seen once)
    if min(abs(reference.margin), abs(scaled.margin)) > max(reference.tolerance, scaled.tolerance):
        assert np.sign(scaled.margin) == np.sign(reference.margin)


def test_cli_json_keys(capsys):
    assert stability_cli.main(["--lmi", "bendixson", "--strategy", "pd", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"lmi", "feasible", "solver", "status", "mu", "margin"} <= set(out)
    assert out["lmi"] == "bendixson" and out["feasible"] is False and out["kc"] == 4000.0
    assert stability_cli.main(["--lmi", "synthesis", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["feasible"] is False and out["strategy"] is None


def test_cli_refusals(capsys):
    with pytest.raises(SystemExit) as exit_info:
        stability_cli.main(["--lmi", "synthesis", "--kc", "100"])
    assert exit_info.value.code == 2 and "--kc" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        stability_cli.main(["--lmi", "synthesis", "--preset", "single_mass"])
    assert "2-mass" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        stability_cli.main(["--kc", "100"])
    assert "--kc" in capsys.readouterr().err
