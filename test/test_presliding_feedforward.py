"""Presliding feedforward (presliding_reset, Sec. 5.2) against reset PID, from bags.

``stage-repeat --nodes`` machinery on the modelled plant: every move through a freshly brought-up
nano_stage_presliding (lockstep), one bag each; the comparison table is computed from the bags
alone, equals the in-process run of the same starts, and is asserted in sign: the feedforward,
its jump sized with the contact's identified damping, never slides the stage, where reset PID at
its bound alpha = 1 does.  The same sign over whole start sets chosen here is asserted in
process, against the quasi-static feedforward (the model without its damping) too.  Settling
times over start sets are mixed (docs/nano_experiments.md section 8) and are not asserted.
A plant whose contact is the model checks the feedforward's force itself.
"""
from __future__ import annotations

import dataclasses
import os

import pytest

from ros_helpers import fresh_domain, ros_env
from stage_control.cli import repeat
from stage_sim.presets import get_preset

PRESET = "nano_stage_presliding"
CONTROLLERS = repeat.parse_controllers("1,ff")
#: the first two starts of seed 21 that reset within 4 s, 4 stage seconds each through the nodes
STARTS = [repeat.draw_starts(21, 8)[i] for i in (1, 2)]
DURATION_S = 4.0


@pytest.fixture(scope="module")
def through_nodes(tmp_path_factory):
    saved = dict(os.environ)
    os.environ.update(ros_env(fresh_domain()))
    try:
        return repeat.repeat_through_nodes(PRESET, CONTROLLERS, STARTS, 1.0e-6, DURATION_S, 0.05,
                                           tmp_path_factory.mktemp("feedforward"))
    finally:
        os.environ.clear()
        os.environ.update(saved)


def _summary(outcome, strategy):
    (found,) = [s for s in outcome["controllers"] if s["strategy"] == strategy]
    return found


def test_the_table_from_the_bags_is_the_in_process_one(through_nodes):
    assert len(through_nodes["bags"]) == len(STARTS) * len(CONTROLLERS)
    in_process = repeat.repeat(PRESET, CONTROLLERS, STARTS, 1.0e-6, DURATION_S, 0.05)
    assert repeat.differences(through_nodes, in_process) == []


def test_from_the_bags_the_feedforward_never_slides_the_stage_where_the_full_reset_does(through_nodes):
    print("\n".join(repeat.table_rows(through_nodes)))
    reset, feedforward = _summary(through_nodes, "reset_pid"), _summary(through_nodes, "presliding_reset")
    assert reset["alpha"] == 1.0
    assert feedforward["resets_that_slid"] == 0 < reset["resets_that_slid"]
    assert all(r["resets"] > 0 for r in through_nodes["runs"])       # both reset on both starts


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_over_start_sets_the_damped_feedforward_never_slides_the_stage(seed):
    """10 starts, 30 s: no reset of the feedforward slides the stage, while reset PID at alpha = 1 and
    the quasi-static feedforward (damping ratio 1: the jump sized without the ringing) slide it on
    every set, and the feedforward has fewer consecutive-reset bursts than either."""
    preset = get_preset(PRESET)
    gains = {name: dict(values) for name, values in preset.strategy_gains.items()}
    gains["presliding_reset"]["presliding_damping_ratio"] = 1.0
    quasi_static = dataclasses.replace(preset, strategy_gains=gains)
    starts = repeat.draw_starts(seed, 10)
    full, damped = repeat.repeat(preset, CONTROLLERS, starts, 1.0e-6, 30.0, 0.05)["controllers"]
    (static,) = repeat.repeat(quasi_static, CONTROLLERS[1:], starts, 1.0e-6, 30.0, 0.05)["controllers"]
    assert preset.gains("presliding_reset")["presliding_damping_ratio"] < 0.5
    assert damped["resets_that_slid"] == 0 < min(full["resets_that_slid"], static["resets_that_slid"])
    assert damped["consecutive_reset_episodes"] < min(full["consecutive_reset_episodes"],
                                                      static["consecutive_reset_episodes"])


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


def test_the_step_overshoot_is_that_of_a_damped_mass_on_a_spring():
    import numpy as np
    from stage_control.controllers.presliding_reset import step_overshoot
    assert step_overshoot.py_func(0.0) == 1.0 and step_overshoot.py_func(1.0) == step_overshoot.py_func(3.0) == 0.0
    assert step_overshoot.py_func(0.5) == pytest.approx(0.163, abs=1e-3)     # the textbook 16.3 %
    # and a simulated mass on a spring with that damping overshoots a step by as much
    ratio, stiffness, mass, dt = 0.44, 7.2e9, 171.0, 1.0e-7
    damping, x, v, peak = 2.0 * ratio * np.sqrt(stiffness * mass), 0.0, 0.0, 0.0
    for _ in range(int(2.0 * np.pi * np.sqrt(mass / stiffness) / dt)):
        v += dt * (1.0 - stiffness * x - damping * v) / mass
        x += dt * v
        peak = max(peak, stiffness * x)
    assert peak - 1.0 == pytest.approx(step_overshoot.py_func(ratio), rel=0.01)


def test_the_jump_sized_with_the_damping_keeps_a_contact_that_is_its_model_stuck():
    """A plant whose contact is the model, with the identified damping ratio, stuck after a slip towards
    -x with the force at -64 N: the full reset (+64 N, beyond the 57 N level towards +x) slides it, and
    so does the quasi-static feedforward (the model without ringing), whose jump rings the contact past
    the +x level; the jump sized with the damping ratio moves it within its presliding range only."""
    import numpy as np
    from stage_control.controllers.presliding_reset import feedforward_jump
    from stage_control.controllers.reset_pid import HybridState
    from stage_sim.friction import FrictionLaw
    from stage_sim.integrator import MoreauStepper
    from stage_sim.plant import PlantModel
    stiffness, elements, upper, lower, ki, mass, ratio = 7.2e9, 7, 57.0, 65.0, 1.0e8, 171.0, 0.44
    law = FrictionLaw(static_pos=upper, static_neg=lower, asperity_stiffness=stiffness,
                      asperity_damping=2.0 * ratio * np.sqrt(stiffness * mass), presliding_elements=elements)
    plant = PlantModel(masses=(mass,), ground_damping=(2.0e4,), friction=(law,))
    reach = 2.0 * 2.0 * elements * lower / ((elements + 1) * stiffness)     # twice the virgin curve at the level
    phi, error = -64.0, -40e-9          # past the target towards -x by 40 nm: beyond the presliding reach

    def moved_by(new_force):
        stepper = MoreauStepper(plant, 1.0e-5)
        for value in np.linspace(0.0, -1.02 * lower, 501)[1:]:
            stepper.advance(float(value), 100)          # breaks away and slides towards -x
        for value in np.linspace(-1.02 * lower, phi, 201)[1:]:
            stepper.advance(float(value), 100)
        stepper.advance(phi, 20000)
        stuck = stepper.state.positions[0]
        stepper.advance(new_force, 20000)                # the reset: a step of the force, then 0.2 s
        return abs(stepper.state.positions[0] - stuck)

    q = HybridState(-ki * error, phi, 0.0)
    quasi_static = feedforward_jump.py_func(q, 1.0, ki, elements, stiffness, upper, lower, 1.0).phi
    damped = feedforward_jump.py_func(q, 1.0, ki, elements, stiffness, upper, lower, ratio).phi
    assert quasi_static == pytest.approx(upper) and 0.0 < damped < quasi_static   # the bound of the levels
    assert moved_by(-phi) > 10.0 * reach
    assert moved_by(quasi_static) > 3.0 * reach
    assert moved_by(damped) < reach
