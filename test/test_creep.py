"""The creep junction of a Maxwell-slip contact (``creep_viscosity``, ``creep_onset``; Fig. 2.9, Sec. 3.6).

A visco-plastic (Bingham) junction in series with the elements: it holds while
the force stays within the onset fraction of the level and flows at
``(|F| - onset level) / eta`` beyond.  Checked here against that closed form on
a single mass, and in the closed loop for what the thesis says creep does to
reset PID: the first reset waits for the creep to stop, and by then the
integrator has given up some of its force, so the reset is milder.
"""
import math

import numpy as np
import pytest

from stage_sim.friction import FrictionLaw, friction_bounds
from stage_sim.integrator import MoreauStepper
from stage_sim.plant import PlantModel
from stage_sim.presets import get_preset

MASS, STIFFNESS, LEVEL, VISCOSITY, ONSET = 1.0, 1.0e6, 1.0, 50.0, 0.9     # kg, N/m, N, N s/m, -
STEP = 1.0e-4                                                            # s
#: the creep of docs/nano_experiments.md section 9 on nano_stage_presliding (onset 0.98, 1e6 N s/m)
NANO_CREEP = dict(creep_viscosity=1.0e6, creep_onset=0.98)
#: samples of :func:`held` after which the ramp's transient has died out (the creep's own is m / eta = 20 ms)
SETTLED = 10


def creeping_mass(**fields):
    values = dict(static_pos=LEVEL, asperity_stiffness=STIFFNESS, asperity_damping=2.0 * math.sqrt(STIFFNESS * MASS),
                  presliding_elements=4, creep_viscosity=VISCOSITY, creep_onset=ONSET)
    values.update(fields)
    return PlantModel(masses=(MASS,), friction=(FrictionLaw(**values),))


def held(plant, force, seconds):
    """Positions (m) of the mass, every 10 ms of ``seconds``, under ``force`` (N) ramped in over 0.1 s and then
    held."""
    stepper = MoreauStepper(plant, STEP)
    for value in np.linspace(0.0, force, 101)[1:]:
        stepper.advance(float(value), 10)
    positions = []
    for _ in range(int(round(seconds / 0.01))):
        stepper.advance(force, 100)
        positions.append(stepper.state.positions[0])
    return np.array(positions)


@pytest.mark.parametrize("fields,named", [
    (dict(creep_viscosity=-1.0, presliding_elements=3, asperity_stiffness=1e9), "creep_viscosity"),
    (dict(creep_viscosity=math.inf, presliding_elements=3, asperity_stiffness=1e9), "creep_viscosity"),
    (dict(creep_viscosity=1e6), "creep_viscosity=1000000.0: needs presliding_elements"),
    (dict(creep_onset=0.0), "creep_onset"),
    (dict(creep_onset=1.5), r"creep_onset=1.5: must be in \(0, 1\]"),
    (dict(creep_viscosity=1e6, presliding_elements=3, asperity_stiffness=1e9), "creep_onset=1.0: must be below 1"),
    (dict(creep_viscosity=1e-320, creep_onset=0.9, presliding_elements=3, asperity_stiffness=1e9),
     "creep_viscosity"),
])
def test_bad_creep_fields_are_refused_by_name(fields, named):
    with pytest.raises(ValueError, match=named):
        FrictionLaw(static_pos=1.0, **fields)


def test_below_the_onset_the_stuck_contact_does_not_creep():
    positions = held(creeping_mass(), 0.85 * LEVEL, 0.5)[SETTLED:]
    assert np.ptp(positions) == 0.0
    # where the elements hold without the junction: the same (to rounding, the two solves differ)
    assert positions[0] == pytest.approx(held(creeping_mass(creep_viscosity=0.0), 0.85 * LEVEL, 0.5)[-1], abs=1e-18)


@pytest.mark.parametrize("fraction", [0.93, 0.97])
def test_between_the_onset_and_the_level_it_creeps_at_the_bingham_rate_and_does_not_slide(fraction):
    force = fraction * LEVEL
    positions = held(creeping_mass(), force, 0.5)
    rate = np.diff(positions[-11:]) / 0.01
    assert rate == pytest.approx(np.full(10, (force - ONSET * LEVEL) / VISCOSITY), rel=1e-6)
    # without the junction the same force is held still, inside the presliding range
    assert np.ptp(held(creeping_mass(creep_viscosity=0.0), force, 0.5)[SETTLED:]) == 0.0


def test_the_creep_is_signed_as_the_force_and_follows_the_asymmetric_levels():
    plant = creeping_mass(static_neg=0.5 * LEVEL)
    positions = held(plant, -0.95 * 0.5 * LEVEL, 0.5)
    rate = (positions[-1] - positions[-11]) / 0.1
    assert rate == pytest.approx((-0.95 * 0.5 * LEVEL + ONSET * 0.5 * LEVEL) / VISCOSITY, rel=1e-6)


def first_resets(preset, seed, runs=5, duration=3.0, alpha=0.0):
    """Per start of ``stage-repeat --seed seed``, reset PID's first reset: how long it waited after the last
    macroscopic motion (s; the last sample at which the carriage reading moved by 5 counts or more), how far
    the carriage reading moved towards phi in that wait (m), and |phi| just before the reset (N)."""
    from stage_control.cli.repeat import draw_starts, oriented
    from stage_control.closed_loop import RESET_EVENT, LoopSetup, controller_rows, run_lanes
    from stage_control.simulation import build_scenario
    config = build_scenario(preset, "reset_pid", alpha=alpha).controller
    gains, flags = controller_rows(config, preset.sample_time)
    samples = int(round(duration / preset.sample_time)) + 1
    out = []
    for offset, orientation in draw_starts(seed, runs):
        setup = LoopSetup.from_preset(oriented(preset, orientation), np.full(samples, offset + 1e-6), np.zeros(samples))
        result = run_lanes(setup, np.array([gains]), np.array([flags]), np.full((1, 2), offset), np.zeros((1, 2)),
                           np.zeros(1), record_every=1, workers=1)
        resets = np.nonzero(result.events[0] == RESET_EVENT)[0]
        reading = result.signals[0, :, 1]
        macroscopic = np.nonzero(np.abs(np.diff(reading[:resets[0]])) >= 5.0e-9)[0] if len(resets) else []
        if len(macroscopic) == 0:        # no reset, or none after a macroscopic motion
            continue
        first, still_from = resets[0], macroscopic[-1] + 1
        phi = result.event_values[0, first, 1]
        out.append(((first - still_from) * preset.sample_time,
                    math.copysign(1.0, phi) * (reading[first] - reading[still_from]), abs(phi)))
    return np.array(out)


def test_the_first_reset_waits_for_the_creep_and_is_milder():
    """Sec. 3.6 on nano_stage_presliding with the creep of section 9: after the approach the carriage keeps
    creeping in the direction of phi, so phi v > 0 and the jump set's stick test waits; meanwhile the
    integrator depletes, and the reset starts from a smaller |phi|.  Without the junction the same starts
    reset within a few samples of the last motion."""
    from stage_control.cli.repeat import PlantVariant
    plain = get_preset("nano_stage_presliding")
    creeping = PlantVariant(**NANO_CREEP).apply(plain)
    law = creeping.plant.friction[0]
    without, with_creep = first_resets(plain, 22), first_resets(creeping, 22)
    assert len(without) >= 3 and len(with_creep) >= 3
    assert np.median(without[:, 0]) < 0.02 < 0.1 < np.median(with_creep[:, 0])
    assert np.median(with_creep[:, 1]) >= 5.0e-9             # it crept forward while it waited
    assert np.median(with_creep[:, 2]) < np.median(without[:, 2]) - 0.3
    # the creep flows only beyond the onset: at the reset the force is back near it
    level = friction_bounds(law, 0.0, 0.0)[1]
    assert np.median(with_creep[:, 2]) < 0.99 * level


def test_through_the_nodes_the_plant_creeps_as_in_process(tmp_path):
    """``stage-repeat --nodes`` with the creep as plant parameters (friction_motor.creep_viscosity and
    .creep_onset): the bag records the plant's creep, and the report from the bag (its settling, its first
    reset after the wait) equals the in-process run of the same start."""
    import os

    from ros_helpers import fresh_domain, ros_env
    from stage_control.bags import analysis
    from stage_control.cli import repeat
    variant = repeat.PlantVariant(**NANO_CREEP)
    controllers, starts, duration = repeat.parse_controllers("0"), repeat.draw_starts(22, 1), 1.5
    saved = dict(os.environ)
    os.environ.update(ros_env(fresh_domain()))
    try:
        outcome = repeat.repeat_through_nodes("nano_stage_presliding", controllers, starts, 1.0e-6, duration, 0.05,
                                              tmp_path / "bags", variant=variant)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    in_process = repeat.repeat("nano_stage_presliding", controllers, starts, 1.0e-6, duration, 0.05,
                               variant=variant)
    assert repeat.differences(outcome, in_process) == []
    # and the creep took effect: the same start without it runs otherwise
    assert repeat.differences(outcome, repeat.repeat("nano_stage_presliding", controllers, starts, 1.0e-6, duration,
                                                     0.05)) != []
    assert outcome["creep_viscosity"] == 1.0e6 and outcome["runs"][0]["resets"] >= 1
    (run,) = analysis.load_runs(analysis.bag_folders([tmp_path / "bags" / "start000_controller00"]), true_state=False)
    recorded = run.plant["friction"][0]
    assert (recorded["creep_viscosity"], recorded["creep_onset"]) == (1.0e6, 0.98)


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_with_a_creep_onset_of_0_97_the_four_resets_rank_as_fig_3_8(seed):
    """Section 9's finding over start sets chosen here (8 starts, 60 s): with 1e6 N s/m beyond 0.97 of the
    levels every run settles and alpha 0 > 0.3 > 0.8 > 1 in the median, alpha 0 more than 3 times slower than
    alpha = 1 (measured: 27-29 / 22-23 / 11-13 / 2.5-3.0 s), which the contact without the junction does not
    give (alpha = 1 slower than 0.8 on eight of nine sets, section 7)."""
    from stage_control.cli.repeat import PlantVariant, draw_starts, repeat
    creeping = PlantVariant(creep_viscosity=1.0e6, creep_onset=0.97).apply(get_preset("nano_stage_presliding"))
    outcome = repeat(creeping, [("reset_pid", alpha) for alpha in (0.0, 0.3, 0.8, 1.0)], draw_starts(seed, 8),
                     1.0e-6, 60.0, 0.05)
    summaries = outcome["controllers"]
    assert all(s["settled"] == s["runs"] for s in summaries), summaries
    medians = [s["settling_median_all_s"] for s in summaries]
    assert all(slower > 1.1 * faster for slower, faster in zip(medians, medians[1:])), medians
    assert medians[0] > 3.0 * medians[-1]
