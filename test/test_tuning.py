"""The tuner's core: the update law stays safe for any cost, descends a known bowl, refuses bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from stage_control.design.stability import characteristic_polynomial, is_hurwitz
from stage_control.simulation import build_scenario
from stage_control.tuning.cost import CostSpec, batch_cost
from stage_control.tuning.extremum_seeking import ExtremumSeeker, SeekerGains
from stage_control.tuning.moves import MoveOutcome
from stage_control.tuning.safe_set import Bound, GainBase, SafeSet
from stage_control.tuning.session import TuneSetup, tune
from stage_control.tuning.uncertainty import varied_law
from stage_sim.presets import get_preset

NANO = get_preset("nano_stage")
NANO_CONFIG = build_scenario("nano_stage", "reset_pid").controller
BASE = GainBase.from_config(NANO.plant, NANO_CONFIG)
# kp kd / m of the nano stage: the largest ki of Assumption 1 (1.159e8 N/(m s))
KI_BOUND = NANO_CONFIG.kp * NANO_CONFIG.kd / NANO_CONFIG.plant_mass


def wide_safe_set(names) -> SafeSet:
    """Bounds that reach far past Assumption 1 (ki up to 3e8, kc down to 1e6), so projection must act."""
    bounds = {"alpha": Bound("alpha", 0.0, 1.0), "eta1": Bound("eta1", 0.1, 10.0),
              "eta2": Bound("eta2", 0.1, 9.9), "kc": Bound("kc", 1.0e6, 4.0e7),
              "ki": Bound("ki", 1.0e7, 3.0e8)}
    anchor = {"alpha": 0.3, "eta1": 1.0, "eta2": 1.0, "kc": 1.0e7, "ki": 1.0e8}
    return SafeSet([bounds[n] for n in names], BASE, anchor)


def independently_safe(safe_set: SafeSet, theta: dict) -> bool:
    """Box, Routh-Hurwitz on the characteristic polynomial (App. F) and kp kd / m > ki, by hand."""
    for bound in safe_set.bounds:
        if not bound.low <= theta[bound.name] <= bound.high:
            return False
    scale = theta.get("kc", NANO_CONFIG.kp) / NANO_CONFIG.kp
    kp, kd = NANO_CONFIG.kp * scale, NANO_CONFIG.kd * scale
    ki = theta.get("ki", NANO_CONFIG.ki * scale)
    hurwitz = is_hurwitz(characteristic_polynomial(NANO.plant, kp, ki, kd))
    return hurwitz and kp * kd / NANO_CONFIG.plant_mass > ki > 0.0


SUBSETS = st.sampled_from([("alpha",), ("alpha", "eta2"), ("ki",), ("alpha", "kc", "ki"),
                           ("alpha", "eta1", "eta2", "kc", "ki")])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(names=SUBSETS,
       costs=st.lists(st.floats(-1.0e6, 1.0e6, allow_nan=False, allow_infinity=False), min_size=1, max_size=25),
       start=st.lists(st.floats(0.0, 1.0), min_size=5, max_size=5),
       amplitude=st.floats(0.01, 0.45), gain=st.floats(1.0e-4, 10.0), max_step=st.floats(0.01, 1.0))
def test_no_cost_sequence_makes_the_law_command_an_unsafe_set(names, costs, start, amplitude, gain, max_step):
    safe_set = wide_safe_set(names)
    first = safe_set.from_unit(start[:len(names)])
    seeker = ExtremumSeeker(safe_set, first, SeekerGains(amplitude, gain, max_step, 0.5))
    for cost in costs:
        commanded = seeker.command()
        assert independently_safe(safe_set, commanded), commanded
        estimate = seeker.update(cost)
        assert independently_safe(safe_set, estimate), estimate


def test_the_bounds_reach_past_assumption_one_so_the_property_test_exercises_the_projection():
    safe_set = wide_safe_set(("ki",))
    assert safe_set.bounds[0].high > KI_BOUND
    outside = {"ki": 2.0e8}
    assert not safe_set.is_safe(outside)
    assert any("Assumption 1" in p for p in safe_set.problems(outside))
    projected = safe_set.from_unit(safe_set.project(safe_set.to_unit(outside)))
    assert projected["ki"] < KI_BOUND and projected["ki"] > 0.99 * KI_BOUND   # to the edge, not the anchor


def test_a_non_finite_cost_is_refused_and_changes_nothing():
    seeker = ExtremumSeeker(wide_safe_set(("alpha",)), {"alpha": 0.5})
    seeker.command()
    before = seeker.estimate.copy()
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="cost"):
            seeker.update(bad)
        assert np.array_equal(seeker.estimate, before) and seeker.iteration == 0
    seeker.update(1.0)
    assert seeker.iteration == 1


def test_the_law_descends_a_bowl_to_its_minimum_in_two_parameters():
    """J = 10 (alpha - 0.7)^2 + 10 (u_eta2 - 0.25)^2: the estimate ends near (0.7, 0.25)."""
    safe_set = wide_safe_set(("alpha", "eta2"))
    seeker = ExtremumSeeker(safe_set, {"alpha": 0.2, "eta2": 5.0},
                            SeekerGains(amplitude=0.05, gain=0.05, max_step=0.05, washout=0.5))
    for _ in range(400):
        theta = seeker.command()
        unit = safe_set.to_unit(theta)
        seeker.update(10.0 * (unit[0] - 0.7) ** 2 + 10.0 * (unit[1] - 0.25) ** 2)
    final = safe_set.to_unit(seeker.estimate_set())
    assert abs(final[0] - 0.7) < 0.05 and abs(final[1] - 0.25) < 0.05


def test_bad_bounds_and_an_unsafe_anchor_are_refused_naming_the_field():
    with pytest.raises(ValueError, match="alpha"):
        Bound("alpha", 0.2, 1.5)
    with pytest.raises(ValueError, match="ki"):
        Bound("ki", 0.0, 1.0e8)
    with pytest.raises(ValueError, match="anchor is not safe.*Assumption 1"):
        SafeSet([Bound("ki", 1.0e7, 3.0e8)], BASE, {"ki": 2.0e8})
    with pytest.raises(ValueError, match="amplitude"):
        SeekerGains(amplitude=0.6)


def test_the_batch_cost_is_the_quantile_plus_penalties():
    times = [1.0, 2.0, None, 4.0]        # the unsettled move counts as window 10 s + penalty 5 s
    spec = CostSpec(quantile=0.5, unsettled_penalty_s=5.0, burst_penalty_s=0.2)
    # sorted 1, 2, 4, 15: the median is 3; episodes 1 + 0 + 0 + 3 -> 0.2 * 1 s
    assert batch_cost(times, [1, 0, 0, 3], 10.0, spec) == pytest.approx(3.0 + 0.2)


def test_friction_variation_scales_the_levels_and_the_drop():
    law = NANO.plant.friction[0]
    varied = varied_law(law, level=1.2, drop=2.0, asymmetry=0.1, asperity=0.5)
    assert varied.static_pos == pytest.approx(10.0 * 1.2 * 1.1)
    assert varied.static_neg == pytest.approx(10.0 * 1.2 * 0.9)
    assert varied.static_pos - varied.coulomb_pos == pytest.approx(2.0 * 0.3 * 1.2 * 1.1)
    assert varied.asperity_stiffness == pytest.approx(0.5e9)
    with pytest.raises(ValueError, match="level"):
        varied_law(law, level=-1.0)


def test_a_faulted_move_stops_tuning_and_restores_the_last_safe_set():
    """A stand-in stage: settles in 1 s, but the 4th round's second move faults."""
    commanded = []

    def runner(configs, moves):
        commanded.append(configs[0].alpha)
        return [[MoveOutcome(m, 1.0 + configs[0].alpha, 0, 0, m == 3 * 4 + 1, 1.0) for m in moves]]

    setup = TuneSetup(moves_per_iteration=4, iterations=10, start={"alpha": 0.5})
    result = tune("nano_stage", setup, 10.0, runner)
    assert len(result.records) == 3 and len(commanded) == 4
    assert "move 13 faulted" in result.stopped
    assert result.final_set["alpha"] == pytest.approx(commanded[2])
    assert result.final_set == result.records[-1].commanded
