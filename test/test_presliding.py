"""The Maxwell-slip presliding contact (Fig. 2.11): its elements, virgin curve, reversals and shares.

Each check is against a closed form of the model stated in
:mod:`stage_sim.friction` (an Iwan distribution of break displacements,
Masing's rule) or against the single micro-slip law it generalises, computed
here independently of the kernel's contact solve.
"""
import math

import numpy as np
import pytest

from stage_sim.friction import FrictionLaw, element_shares, friction_bounds
from stage_sim.integrator import MoreauStepper
from stage_sim.plant import PlantModel
from stage_sim.presets import get_preset

MASS, STIFFNESS, LEVEL = 1.0, 1.0e6, 1.0        # kg, N/m, N
STEP = 1.0e-4                                  # s


def single_mass(**fields):
    values = dict(static_pos=LEVEL, asperity_stiffness=STIFFNESS,
                  asperity_damping=2.0 * math.sqrt(STIFFNESS * MASS))      # critically damped presliding
    values.update(fields)
    return PlantModel(masses=(MASS,), ground_damping=(50.0,), friction=(FrictionLaw(**values),))


def hold(stepper, force, seconds=0.05):
    """Ramp the force from the last one to ``force`` (N) over 0.3 s (quasi-static), hold it; the position (m)."""
    last = getattr(stepper, "last_force", 0.0)
    for value in np.linspace(last, force, 1001)[1:]:
        stepper.advance(float(value), 3)
    stepper.advance(force, int(round(seconds / STEP)))
    stepper.last_force = force
    return stepper.state.positions[0]


def virgin_displacement(force, elements):
    """x at which sum_i min(k x, W_i) = force, with k = K / N and W_i = 2 i F_s / (N (N + 1))."""
    k = STIFFNESS / elements
    breaks = sorted(2.0 * i * LEVEL / (elements * (elements + 1)) for i in range(1, elements + 1))
    for count in range(elements + 1):         # ``count`` weakest elements broken
        carried = sum(breaks[:count])
        x = (force - carried) / (k * (elements - count))
        if count == elements - 1 or x <= breaks[count] / k:
            return x
    raise AssertionError("force above the level")


def test_one_element_is_the_micro_slip_law():
    """N = 1 is the elasto-plastic law of the rigid-band solve, through another code path."""
    micro, maxwell = MoreauStepper(single_mass(), STEP), MoreauStepper(single_mass(presliding_elements=1), STEP)
    visited = []
    for force in np.concatenate((np.linspace(0.0, 1.3, 40), np.linspace(1.3, -1.4, 60), np.linspace(-1.4, 0.2, 30))):
        micro.advance(float(force), 20)
        maxwell.advance(float(force), 20)
        assert maxwell.state.positions[0] == pytest.approx(micro.state.positions[0], rel=1e-9, abs=1e-15)
        assert maxwell.friction_forces[0] == pytest.approx(micro.friction_forces[0], rel=1e-9, abs=1e-12)
        visited.append(micro.state.positions[0])
    # it slid both ways, far beyond the presliding range F_s / k_a = 1 um
    assert max(visited) > 1e-5 and min(visited) < max(visited) - 2e-5


@pytest.mark.parametrize("elements", [3, 6])
def test_the_virgin_curve_is_the_iwan_parabola_of_the_elements(elements):
    stepper = MoreauStepper(single_mass(presliding_elements=elements), STEP)
    for fraction in (0.1, 0.3, 0.5, 0.7, 0.9, 0.97):
        x = hold(stepper, fraction * LEVEL)
        assert x == pytest.approx(virgin_displacement(fraction * LEVEL, elements), rel=1e-3)   # the ramp is not quite static
    # the secant stiffness falls as the weak elements break: from K towards K / 2 at the level
    assert 0.97 * LEVEL / x < 0.75 * STIFFNESS


def test_a_reversal_moves_the_contact_by_twice_the_virgin_curve_at_half_the_change():
    """Masing's rule: after loading to F, a change of the force by -du moves the contact by 2 x(du / 2)."""
    elements, loaded = 6, 0.95 * LEVEL
    jumps = []
    for change in (0.2, 0.6, 1.0, 1.6):
        stepper = MoreauStepper(single_mass(presliding_elements=elements), STEP)
        start = hold(stepper, loaded)
        jump = start - hold(stepper, loaded - change * LEVEL)
        assert jump == pytest.approx(2.0 * virgin_displacement(0.5 * change * LEVEL, elements), rel=1e-3)
        jumps.append(jump / change)
    # the jump grows faster than the reset: no linear relation (Sec. 3.5.4)
    assert np.all(np.diff(jumps) > 0.0)
    # and with one element it is linear, du / k_a
    stepper = MoreauStepper(single_mass(presliding_elements=1), STEP)
    start = hold(stepper, loaded)
    assert start - hold(stepper, loaded - 0.6 * LEVEL) == pytest.approx(0.6 * LEVEL / STIFFNESS, rel=1e-6)


def test_the_contact_breaks_away_at_the_law_s_level_whatever_the_shares():
    """Gross slip needs the macroscopic level: the sum of the shares, at any scatter."""
    for scatter in (0.0, 0.6):
        plant = single_mass(presliding_elements=5, presliding_scatter=scatter, roughness_wavelength_min=2e-8,
                            roughness_wavelength_max=2e-7, roughness_seed=4)
        stepper = MoreauStepper(plant, STEP)
        crept = hold(stepper, 0.995 * LEVEL, 0.2)
        assert hold(stepper, 0.995 * LEVEL, 0.2) == pytest.approx(crept, abs=1e-12)   # presliding: at rest
        assert crept < 2.0 * LEVEL / STIFFNESS
        assert hold(stepper, 1.005 * LEVEL, 0.2) - crept > 1e-5   # gross slip (0.005 N on 50 N s/m)


def test_shares_sum_to_one_scale_with_the_junction_and_leave_the_level():
    law = FrictionLaw(static_pos=57.5, asperity_stiffness=7e9, presliding_elements=6, presliding_scatter=0.5,
                      roughness_amplitude=0.005, roughness_wavelength_min=5e-9, roughness_wavelength_max=1e-7)
    plain = element_shares(FrictionLaw(static_pos=57.5, asperity_stiffness=7e9, presliding_elements=6), 0.0)
    np.testing.assert_allclose(plain, 2.0 * np.arange(1, 7) / 42.0, rtol=1e-14)
    shares = [element_shares(law, x) for x in np.linspace(0.0, 2e-7, 21)]
    for value in shares:
        assert value.sum() == pytest.approx(1.0, rel=1e-14) and np.all(value > 0.0)
    spread = np.ptp(np.array(shares), axis=0) / plain
    assert np.max(spread) > 0.3                        # the division of the level moves with the junction
    # while the macroscopic level is that of the law (the roughness of the level alone)
    assert friction_bounds(law, 1e-7, 0.0) == friction_bounds(
        FrictionLaw(static_pos=57.5, roughness_amplitude=0.005, roughness_wavelength_min=5e-9,
                    roughness_wavelength_max=1e-7), 1e-7, 0.0)


@pytest.mark.parametrize("fields,named", [
    (dict(presliding_elements=9, asperity_stiffness=1e9), "presliding_elements"),
    (dict(presliding_elements=-1, asperity_stiffness=1e9), "presliding_elements"),
    (dict(presliding_elements=2.5, asperity_stiffness=1e9), "presliding_elements"),
    (dict(presliding_elements=3), "asperity_stiffness"),
    (dict(presliding_elements=3, asperity_stiffness=1e9, presliding_scatter=1.0), "presliding_scatter"),
    (dict(presliding_scatter=-0.1), "presliding_scatter"),
])
def test_bad_presliding_fields_are_refused_by_name(fields, named):
    with pytest.raises(ValueError, match=named):
        FrictionLaw(static_pos=1.0, **fields)


def test_a_maxwell_slip_contact_must_be_the_only_contact():
    law = FrictionLaw(static_pos=1.0, asperity_stiffness=1e6, presliding_elements=3)
    with pytest.raises(ValueError, match="only friction contact"):
        PlantModel(masses=(1.0, 0.1), stiffness=1e3, friction=(law, FrictionLaw(static_pos=0.5)))


def test_the_reference_presliding_plant_keeps_fig38_s_levels():
    fig38, presliding = get_preset("nano_stage_fig38"), get_preset("nano_stage_presliding_reference")
    old, new = fig38.plant.friction[0], presliding.plant.friction[0]
    assert (new.static_pos, new.static_neg, new.coulomb_pos, new.roughness_amplitude) == (
        old.static_pos, old.static_neg, old.coulomb_pos, old.roughness_amplitude)
    assert new.is_presliding and 8e8 <= new.asperity_stiffness <= 7e9      # Sec. 3.5.3
    # damping ratio 0.5 of the motor side on the presliding stiffness
    ratio = new.asperity_damping / (2.0 * math.sqrt(new.asperity_stiffness * presliding.plant.masses[0]))
    assert ratio == pytest.approx(0.5)


def reset_jumps(preset, start, held, alphas):
    """Carriage jumps (m) when the force ``held`` (N) on the stuck stage at ``start`` (m) resets to -alpha held."""
    jumps = []
    for alpha in alphas:
        stepper = MoreauStepper(preset.plant, preset.sample_time / preset.substeps)
        stepper.reset([start, start])
        for value in np.linspace(0.0, held, 201)[1:]:            # the integrator's build-up, 1 s
            stepper.advance(float(value), 50)
        stepper.advance(held, 2000)
        before = stepper.state.positions[1]
        stepper.advance(-alpha * held, 2000)                     # the reset, then 0.2 s
        jumps.append(before - stepper.state.positions[1])
    return np.array(jumps)


def test_fig_3_10_the_elastic_jump_upon_reset_grows_with_the_reset_and_depends_on_position():
    """nano_stage_presliding: a reset of the held force by (1 + alpha) |phi| moves the stuck carriage back by a
    jump that grows faster than the reset, by a secant stiffness inside Sec. 3.5.3's 8e8-7e9 N/m, and that differs
    from one stick position to another for the same reset."""
    preset = get_preset("nano_stage_presliding")
    alphas, held = np.array([0.0, 0.25, 0.75]), 50.0
    by_position = np.array([reset_jumps(preset, start, held, alphas) for start in (0.0, 3.1e-8, 7.7e-8, 1.5e-7)])
    resets = (1.0 + alphas) * held
    assert np.all(np.diff(by_position, axis=1) > 0.0)                       # larger reset, larger jump
    assert np.all(np.diff(by_position / resets, axis=1) > 0.0)              # and not in proportion
    secant = resets / by_position
    assert np.all((secant > 8e8) & (secant < 7e9))
    # position-dependent (docs/nano_experiments.md section 7): the same reset gives jumps that differ between
    # stick positions, by 2-3 % for the small resets and 15 % for the largest (on the reference: 2 % and 5 %)
    spread = np.ptp(by_position, axis=0) / by_position.mean(axis=0)
    assert np.all(spread > 0.01) and spread[-1] > 0.03


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_the_smaller_resets_rank_as_fig_3_8_and_the_full_one_bursts_over_seeded_start_sets(seed):
    """nano_stage_presliding over start sets chosen here (docs/nano_experiments.md section 7; it held on
    all nine measured): alpha 0 > 0.3 > 0.8 in the median over all 15 runs (90 s each), Fig. 3.8's
    ranking, and the robustness loss of the full reset (Fig. 3.9): many more consecutive-reset bursts
    than alpha = 0.8 has, most of them slides of the stage (the next test tells why)."""
    from stage_control.cli.repeat import draw_starts, repeat
    outcome = repeat("nano_stage_presliding", [("reset_pid", alpha) for alpha in (0.0, 0.3, 0.8, 1.0)],
                     draw_starts(seed, 15), 1.0e-6, 90.0, 0.05)
    never = math.inf   # the median run did not settle in 90 s
    medians = [c["settling_median_all_s"] or never for c in outcome["controllers"]]
    assert medians[0] > medians[1] > medians[2], outcome["controllers"]
    smaller, full = outcome["controllers"][2:]
    assert full["consecutive_reset_episodes"] > 5 * max(1, smaller["consecutive_reset_episodes"]), outcome["controllers"]


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_fig_3_9_elastic_bursts_shrink_by_alpha_and_the_full_reset_slides_the_stage(seed):
    """Where the robustness loss of large resets comes from on nano_stage_presliding (docs/nano_experiments.md
    section 7).  At alpha = 0.75 no reset slides the stage, and in a burst each reset leaves |phi| at most
    alpha times the last one's, so the elastic jumps shrink and the burst dies within a few resets.  The
    full reset slides the stage at least once per two of its bursts (measured: more slides than bursts);
    its gross slides (half the step or more) all follow a stick held by the stronger -x level, whose
    force it turns into one above the +x level (57.15 / 65.35 N = 0.875 < 1)."""
    from stage_control.cli.repeat import SLIDE_DISTANCE_M, draw_starts, oriented
    from stage_control.closed_loop import RESET_EVENT, EVENT_VALUE_NAMES, LoopSetup, controller_rows, run_lanes
    from stage_control.metrics import consecutive_reset_episodes, resets_that_slid
    from stage_control.simulation import build_scenario
    preset = get_preset("nano_stage_presliding")
    law = preset.plant.friction[0]
    alphas = (0.75, 1.0)
    assert alphas[0] < law.static_pos / law.static_neg < alphas[1]
    rows = [controller_rows(build_scenario(preset, "reset_pid", alpha=alpha).controller, preset.sample_time)
            for alpha in alphas]
    gains, flags = np.array([g for g, _ in rows]), np.array([f for _, f in rows])
    samples, gap = int(round(60.0 / preset.sample_time)) + 1, 0.05
    time = np.arange(samples) * preset.sample_time
    before, after = (EVENT_VALUE_NAMES["reset"].index(name) for name in ("phi_before", "phi_after"))
    ratios, longest, slid, slid_from, bursts_full = [], 0, [0, 0], [], 0
    for offset, orientation in draw_starts(seed, 8):
        setup = LoopSetup.from_preset(oriented(preset, orientation), np.full(samples, offset + 1e-6),
                                      np.zeros(samples))
        result = run_lanes(setup, gains, flags, np.full((2, 2), offset), np.zeros((2, 2)), np.zeros(2),
                           record_every=1)
        for lane in range(2):
            index = np.nonzero(result.events[lane] == RESET_EVENT)[0]
            carriage, values = result.signals[lane, :, 1], result.event_values[lane, index]
            slid[lane] += resets_that_slid(time, carriage, time[index], SLIDE_DISTANCE_M, gap)
            close = np.diff(time[index]) < gap
            if lane == 0:
                ratios += list(np.abs(values[1:, after][close] / values[:-1, after][close]))
                run = 0
                for link in close:
                    run = run + 1 if link else 0
                    longest = max(longest, run + 1)
            else:
                bursts_full += consecutive_reset_episodes(time[index], gap)
                # a slide of half the step or more: the gross slip of an overcompensating reset
                gross = [resets_that_slid(time, carriage, [time[k]], 5e-7, gap) for k in index]
                slid_from += [values[j, before] for j in np.nonzero(gross)[0]]
    assert slid[0] == 0
    assert ratios and max(ratios) <= alphas[0] + 0.01 and longest <= 6, (max(ratios, default=None), longest)
    assert slid_from and all(phi < -law.static_pos for phi in slid_from), slid_from
    assert slid[1] >= 0.5 * bursts_full, (slid[1], bursts_full)
