"""Presliding feedforward (presliding_reset, Sec. 5.2) against reset PID, from bags.

``stage-repeat --nodes`` machinery on the plant with less friction than the model: every move
through a freshly brought-up nano_stage_presliding (lockstep), one bag each; the comparison
table is computed from the bags alone and equals the in-process run of the same starts (which
is what the modelled plant's claim then uses: each bring-up costs about ten seconds).  The
feedforward's model is the preset's own contact without the scatter of its shares (the preset
is the fit of ``stage-identify presliding``).  The signs asserted are those of
docs/nano_experiments.md section 8 for two starts each (over whole start sets both are mixed, as
the table there shows): on the modelled plant the feedforward settles sooner than reset PID at
its own bound alpha = 1; on a plant with 20 % less friction than the model it loses to reset PID
at alpha = 0.8.
A plant whose contact is the model checks the feedforward's force itself.
"""
from __future__ import annotations

import os

import pytest

from ros_helpers import fresh_domain, ros_env
from stage_control.cli import repeat

PRESET = "nano_stage_presliding"
#: per plant (its friction levels over the model's): the controllers compared, on two starts of seed 1
#: (docs/nano_experiments.md section 8), for so many stage seconds
CASES = {1.0: repeat.parse_controllers("1,ff"), 0.8: repeat.parse_controllers("0.8,ff")}
STARTS = {1.0: [repeat.draw_starts(1, 8)[i] for i in (1, 6)], 0.8: [repeat.draw_starts(1, 8)[i] for i in (1, 4)]}
DURATION_S = {1.0: 15.0, 0.8: 4.0}


def _through_nodes(bags, friction_scale):
    saved = dict(os.environ)
    os.environ.update(ros_env(fresh_domain()))
    try:
        return repeat.repeat_through_nodes(PRESET, CASES[friction_scale], STARTS[friction_scale], 1.0e-6,
                                           DURATION_S[friction_scale], 0.05, bags,
                                           variant=repeat.PlantVariant(friction_scale))
    finally:
        os.environ.clear()
        os.environ.update(saved)


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    """Per plant: the table through the nodes (the smaller friction) or in process."""
    return {1.0: repeat.repeat(PRESET, CASES[1.0], STARTS[1.0], 1.0e-6, DURATION_S[1.0], 0.05),
            0.8: _through_nodes(tmp_path_factory.mktemp("feedforward"), 0.8)}


def _summary(outcome, strategy):
    (found,) = [s for s in outcome["controllers"] if s["strategy"] == strategy]
    return found


def _median(summary, friction_scale):
    """The median over all runs, an unsettled median run as longer than the duration."""
    value = summary["settling_median_all_s"]
    return DURATION_S[friction_scale] + 1.0 if value is None else value


def test_the_table_from_the_bags_is_the_in_process_one(tables):
    outcome = tables[0.8]
    assert len(outcome["bags"]) == len(STARTS[0.8]) * len(CASES[0.8])
    assert outcome["friction_scale"] == 0.8
    in_process = repeat.repeat(PRESET, CASES[0.8], STARTS[0.8], 1.0e-6, DURATION_S[0.8], 0.05,
                               variant=repeat.PlantVariant(0.8))
    assert repeat.differences(outcome, in_process) == []


def test_on_the_modelled_plant_the_feedforward_settles_sooner_than_reset_pid_at_its_bound(tables):
    print("\n".join(repeat.table_rows(tables[1.0])))
    reset, feedforward = _summary(tables[1.0], "reset_pid"), _summary(tables[1.0], "presliding_reset")
    assert reset["alpha"] == 1.0
    assert _median(feedforward, 1.0) < _median(reset, 1.0)
    assert feedforward["settled"] == 2 and feedforward["settling_max_s"] < reset["settling_min_s"]


def test_on_a_plant_with_less_friction_than_the_model_it_loses_to_a_smaller_reset(tables):
    print("\n".join(repeat.table_rows(tables[0.8])))
    reset, feedforward = _summary(tables[0.8], "reset_pid"), _summary(tables[0.8], "presliding_reset")
    assert reset["alpha"] == 0.8
    assert _median(feedforward, 0.8) > _median(reset, 0.8)
    assert feedforward["settled"] < reset["settled"]


def test_the_feedforward_moves_a_contact_that_is_its_model_onto_the_target():
    """An independent check of u_ff: a plant whose contact is exactly the model (no scatter, no
    roughness, no Stribeck drop), stuck after a slip towards +x and released to phi; the force
    changed slowly by u_ff moves it back by the error, whatever the error within the range."""
    import numpy as np
    from stage_control.controllers.presliding_reset import presliding_feedforward
    from stage_sim.friction import FrictionLaw
    from stage_sim.integrator import MoreauStepper
    from stage_sim.plant import PlantModel
    stiffness, elements, upper, lower, ki, phi = 7.2e9, 7, 57.0, 65.0, 1.0e8, 50.0
    mass = 171.0
    law = FrictionLaw(static_pos=upper, static_neg=lower, asperity_stiffness=stiffness,
                      asperity_damping=2.0 * np.sqrt(stiffness * mass), presliding_elements=elements)
    plant = PlantModel(masses=(mass,), ground_damping=(2.0e4,), friction=(law,))
    for error in (3e-9, 8e-9, 15e-9):
        stepper = MoreauStepper(plant, 1.0e-4)

        def ramp(start, end, seconds):
            for value in np.linspace(start, end, int(seconds * 1e3) + 1)[1:]:
                stepper.advance(float(value), 10)

        ramp(0.0, 1.02 * upper, 0.5)            # breaks away and slides towards +x
        ramp(1.02 * upper, phi, 0.2)            # stops, then the force falls to phi
        stepper.advance(phi, 2000)
        stuck = stepper.state.positions[0]
        change = presliding_feedforward(-ki * error, phi, ki, elements, stiffness, upper, lower)
        assert change < 0.0
        ramp(phi, phi + change, 0.2)
        stepper.advance(phi + change, 2000)
        assert stuck - stepper.state.positions[0] == pytest.approx(error, rel=0.02)


def test_presliding_reset_needs_its_model_and_names_the_fields():
    from stage_control.controllers import ControllerConfig
    problems = ControllerConfig(strategy="presliding_reset").problems()
    for name in ("presliding_stiffness", "presliding_level_pos", "presliding_level_neg"):
        assert any(p.startswith(f"{name}=0.0") and "presliding_reset" in p for p in problems), problems
    (bad,) = ControllerConfig(strategy="presliding_reset", presliding_stiffness=7e9, presliding_level_pos=57.0,
                              presliding_level_neg=65.0, presliding_elements=9).problems()
    assert bad.startswith("presliding_elements=9") and "[1, 8]" in bad
