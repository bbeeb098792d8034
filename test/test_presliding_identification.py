"""``stage-identify presliding``: the Maxwell-slip contact fitted to breakaway bags recorded through the nodes.

``--run`` brings ``nano_stage_presliding_reference`` up (lockstep, recorder composed), ramps the force
open loop once up and once down (the experiments of ``stage-identify breakaway``), then runs the
full reset towards +x at 12 places and a ``force_reset`` per alpha (0.5, 1) and direction, and
fits the recorded bags.  The reference plant's contact is known, so the fit is checked against
it: levels, total stiffness, number of elements, the start state of each ramp, and the
elastic jumps upon reset that the fitted model predicts against the jumps the plant itself
makes (simulated here, independently of the fit).  The plant's element shares scatter with
position (``presliding_scatter`` 0.5), which the fit's fixed Iwan shares do not have: the
stated tolerances include that.
"""
from __future__ import annotations

import json
import math
import subprocess
from dataclasses import replace

import numpy as np
import pytest

from ros_helpers import bin_path, fresh_domain, ros_env
from stage_control.identification import experiment, presliding
from stage_sim.integrator import MoreauStepper
from stage_sim.presets import get_preset, load_preset_file
from test_presliding import reset_jumps

PRESET = get_preset("nano_stage_presliding_reference")
LAW = PRESET.plant.friction[0]
#: the reference contact's damping ratio: of the motor-side mass on the total stiffness
DAMPING_RATIO = LAW.asperity_damping / (2.0 * math.sqrt(LAW.asperity_stiffness * PRESET.plant.masses[0]))


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    root = tmp_path_factory.mktemp("presliding")
    # 50 N/s: the down ramp reaches 65.55 N in 1.3 s of stage time, still quasi-static (the creep
    # of 14 nm in a second against the elements' 1.1e6 N s/m is 0.015 N); each ramp ends 0.3 um on
    done = subprocess.run(
        [bin_path("stage-identify"), "presliding", str(root / "bags"), "--run", "--config",
         "nano_stage_presliding_reference", "--ramp-rate", "50", "--ramp-distance", "3e-7", "--reset-alphas", "0.5", "1",
         "--output", str(root / "fitted.json"), "--json"],
        capture_output=True, text=True, timeout=300, env=ros_env(fresh_domain()))
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout), root / "fitted.json"


def test_the_fit_recovers_the_reference_contact(fitted):
    summary, _ = fitted
    assert summary["static_pos_n"] == pytest.approx(LAW.static_pos, rel=0.02)
    assert summary["static_neg_n"] == pytest.approx(LAW.static_neg, rel=0.02)
    assert summary["asperity_stiffness_n_per_m"] == pytest.approx(LAW.asperity_stiffness, rel=0.10)
    # the curvature of the creep tells the elements only roughly (the residual is flat from 4 on)
    assert abs(summary["presliding_elements"] - LAW.presliding_elements) <= 1
    assert summary["rms_residual_m"] < 0.6 * PRESET.load_encoder.resolution   # quantisation: 0.29 counts
    # the first ramp starts from the relaxed contact, the second after the first's slip the other way
    assert [r["start_state"] for r in summary["ramps"]] == ["relaxed", "after_slip_backward"]
    assert [r["direction"] for r in summary["ramps"]] == [1, -1]


def test_the_fitted_model_predicts_the_plant_s_elastic_jumps_upon_reset(fitted):
    summary, _ = fitted
    alphas = (0.0, 0.25, 0.75)
    plant = reset_jumps(PRESET, 0.0, summary["jump_held_n"], np.array(alphas))
    model = np.array([summary["jump_per_reset_m"][str(alpha)] for alpha in alphas])
    assert np.all(np.abs(model / plant - 1.0) < 0.10), (model, plant)
    # and, as the plant's, more than in proportion to the reset (Sec. 3.5.4)
    assert np.all(np.diff(model / (1.0 + np.array(alphas))) > 0.0)


def test_the_written_preset_file_loads_with_the_fitted_contact(fitted):
    summary, path = fitted
    preset = load_preset_file(path)
    law = preset.plant.friction[0]
    assert (law.asperity_stiffness, law.presliding_elements, law.static_pos, law.static_neg) == (
        summary["asperity_stiffness_n_per_m"], summary["presliding_elements"], summary["static_pos_n"],
        summary["static_neg_n"])
    # the base's Stribeck drop and roughness carried over; the damping fitted to the resets
    assert law.coulomb_pos / law.static_pos == pytest.approx(LAW.coulomb_pos / LAW.static_pos)
    assert law.roughness_amplitude == LAW.roughness_amplitude
    assert law.asperity_damping == pytest.approx(
        2.0 * summary["damping_ratio"] * np.sqrt(law.asperity_stiffness * preset.plant.masses[0]))
    assert "fitted to the jumps of 15 resets" in preset.sources["friction"]
    assert law.presliding_scatter == summary["presliding_scatter"]
    assert "from the spread of one reset's jumps over 13 places" in preset.sources["friction"]
    # and the presliding feedforward's model is the fitted contact
    gains = preset.gains("presliding_reset")
    assert (gains["presliding_stiffness"], gains["presliding_elements"], gains["presliding_level_pos"],
            gains["presliding_level_neg"]) == (law.asperity_stiffness, law.presliding_elements, law.static_pos,
                                               law.static_neg)
    # with the damping ratio fitted to the resets, which sizes its jump against the ringing
    assert gains["presliding_damping_ratio"] == pytest.approx(summary["damping_ratio"], rel=1e-12)


def test_the_shipped_presliding_preset_is_this_fit(fitted):
    """nano_stage_presliding is the file this command wrote from the same experiments with 40 places
    for the scatter (docs/nano_experiments.md section 7): the ramps' contact to the bit, the damping
    and the scatter within what this shorter run can tell."""
    summary, _ = fitted
    shipped = get_preset("nano_stage_presliding")
    law = shipped.plant.friction[0]
    assert (law.asperity_stiffness, law.presliding_elements, law.static_pos, law.static_neg) == pytest.approx(
        (summary["asperity_stiffness_n_per_m"], summary["presliding_elements"], summary["static_pos_n"],
         summary["static_neg_n"]), rel=1e-9)
    ratio = law.asperity_damping / (2.0 * math.sqrt(law.asperity_stiffness * shipped.plant.masses[0]))
    low, high = summary["damping_ratio_range"]
    assert low <= ratio <= high
    assert law.presliding_scatter > 0.25 and abs(law.presliding_scatter - summary["presliding_scatter"]) < 0.3
    assert shipped.description.startswith("nano_stage_presliding_reference with the Maxwell-slip contact that "
                                          "stage-identify presliding fitted to 2 breakaway ramps")


def test_the_damping_is_fitted_to_the_jumps_of_the_resets_through_the_nodes(fitted):
    """The resets' jumps tell the contact's damping that the ramps cannot (25 % here: the fitted model
    has fixed shares and 7 elements where the plant has 6 whose shares scatter with position)."""
    summary, _ = fitted
    assert summary["damping_ratio"] == pytest.approx(DAMPING_RATIO, rel=0.25)
    low, high = summary["damping_ratio_range"]
    assert low <= DAMPING_RATIO <= high and high / low < 2.0
    # the full reset towards +x from 0.9 of the -x level passes the +x level: it broke the contact
    # loose and is left out (it comes last); the other 15 are fitted with fixed shares, within the
    # jumps' spread from place to place
    assert len(summary["resets_broke_loose"]) == 1
    assert len(summary["reset_jumps"]) == 15
    assert summary["jump_rms_residual_m"] < 5.0 * PRESET.load_encoder.resolution
    # and the larger reset, the larger jump: alpha = 0.5 towards +x (third from the end) below every full one
    half = summary["reset_jumps"][-3]
    full = [j["measured_m"] for j in summary["reset_jumps"] if j["held_n"] > 0 and j is not half]
    assert half["held_n"] > 0 and half["reset_n"] == pytest.approx(-0.5 * half["held_n"]) and len(full) == 13
    assert half["measured_m"] < min(full)
    # each reset slid one distance from the one before, the full ones towards +x at 12 places then
    assert summary["resets_without_reset"] == []


def test_the_scatter_is_fitted_to_the_spread_of_the_repeated_reset_through_the_nodes(fitted):
    """The full reset towards +x at 13 places (12 and the one of the alphas): its jumps spread as a
    model's whose shares scatter, not as fixed shares' (docs/identification.md: the spread of a dozen
    jumps places the plant's 0.5 between 0.4 and 0.8)."""
    summary, _ = fitted
    assert summary["jump_spread_places"] == 13
    by_scatter = summary["jump_spread_by_scatter"]
    assert summary["jump_spread_measured"] > 3.0 * by_scatter["0"]     # fixed shares spread far less
    assert 0.25 <= summary["presliding_scatter"] <= 0.9
    low, high = summary["scatter_range"]
    assert 0.0 < low < high


def test_the_fit_builds_on_a_preset_file_as_a_real_stage_s_chain_does(fitted, tmp_path):
    """A real stage's plant comes from ``stage-identify fit`` as a preset file; ``--base FILE`` puts the
    fitted contact on it: the file's plant and sources carry over, and the damping ratio is of its masses."""
    summary, path = fitted
    heavier = (1.25 * PRESET.plant.masses[0], PRESET.plant.masses[1])
    frf_file = tmp_path / "frf_fitted.json"
    frf_file.write_text(json.dumps({"base": PRESET.name, "name": "frf_fitted", "plant": {"masses": heavier},
                                    "sources": {"plant": "stage-identify fit of a test"}}))
    output = tmp_path / "on_file.json"
    run = subprocess.run(
        [bin_path("stage-identify"), "presliding", str(path.parent / "bags"), "--base", str(frf_file),
         "--scatter", "0.5", "--output", str(output), "--json"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    refit = json.loads(run.stdout)
    written = json.loads(output.read_text())
    assert (written["base"], written["plant"]["masses"]) == (PRESET.name, list(heavier))
    assert written["sources"]["plant"] == "stage-identify fit of a test"
    assert "stage-identify presliding" in written["sources"]["friction"]
    # the ramps tell the same contact whatever the masses; the damping follows the file's motor mass
    assert (refit["asperity_stiffness_n_per_m"], refit["static_pos_n"]) == (
        summary["asperity_stiffness_n_per_m"], summary["static_pos_n"])
    preset = load_preset_file(output)
    law = preset.plant.friction[0]
    assert preset.plant.masses == heavier
    assert law.asperity_damping == pytest.approx(
        2.0 * refit["damping_ratio"] * math.sqrt(law.asperity_stiffness * heavier[0]))
    # a base that is neither a file nor a preset is refused by name, and nothing is written
    bad = subprocess.run(
        [bin_path("stage-identify"), "presliding", str(path.parent / "bags"), "--base", "no_such_stage",
         "--output", str(tmp_path / "bad.json")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--base" in bad.stderr and "no_such_stage" in bad.stderr, bad.stderr
    assert not (tmp_path / "bad.json").exists()


def _reset_record(preset, direction, alpha, start=0.0):
    """A force_reset run in process as the controller node samples it (1 nm carriage counts)."""
    settings = experiment.default_settings(preset.sample_time, 188.5)
    settings.update(experiment="force_reset", ramp_rate=50.0, reset_alpha=alpha)
    plan = experiment.plan(settings, start, start + direction * 3e-7, preset.sample_time, 188.5)
    stepper = MoreauStepper(preset.plant, preset.sample_time / preset.substeps)
    stepper.reset([start, start])
    forces, carriage, sample = [], [], 0
    while True:
        reading = round(stepper.state.positions[1] / 1e-9) * 1e-9
        forces.append(plan.open_loop_force(sample))
        carriage.append(reading)
        if plan.done(sample, reading):
            return presliding.reset_jump(f"{direction:+d} {alpha:g}", forces, carriage, preset.sample_time)
        stepper.advance(forces[-1], preset.substeps)
        sample += 1


@pytest.mark.parametrize("ratio", [0.2, 0.5, 1.5])
def test_the_damping_fit_recovers_the_plant_s_own_ratio_when_the_model_is_the_plant(ratio):
    """With the plant's own contact as the model, only the 1 nm counts stand between the fit and the ratio.
    A contact damped well beyond critical jumps nearly as a quasi-static one, whatever the ratio: the range
    then says the jumps cannot tell it."""
    def plant_for(value):
        damping = 2.0 * value * math.sqrt(LAW.asperity_stiffness * PRESET.plant.masses[0])
        return replace(PRESET.plant, friction=(replace(LAW, asperity_damping=damping), None))
    plant = replace(PRESET, plant=plant_for(ratio))
    records = [_reset_record(plant, 1, alpha) for alpha in (0.5, 1.0)] + [_reset_record(plant, -1, 0.5)]
    fit = presliding.fit_damping_ratio(records, plant_for, PRESET.sample_time, PRESET.substeps,
                                       (LAW.static_pos, LAW.static_neg), 1e-9)
    low, high = fit.ratio_range
    assert low <= ratio <= high and fit.rms_residual_m < 1e-9
    if ratio < 1.0:
        assert fit.damping_ratio == pytest.approx(ratio, rel=0.15) and high / low < 1.5
    else:
        assert high / low > 3.0


@pytest.mark.parametrize("scatter, places, allowed", [(0.5, 12, (0.3, 0.75)), (0.0, 6, (0.0, 0.1))])
def test_the_scatter_fit_tells_scattered_shares_from_fixed_ones_in_process(scatter, places, allowed):
    """The plant's own contact as the model, its scatter unknown: the spread of the full reset's jumps over
    ``places`` places 0.3 um apart gives the scatter within the range stated in docs/identification.md."""
    law = replace(LAW, presliding_scatter=scatter)
    plant = replace(PRESET, plant=replace(PRESET.plant, friction=(law, None)))
    records = [_reset_record(plant, 1, 1.0, start=1e-6 + place * 3e-7) for place in range(places)]

    def plant_for(value, seed):
        return replace(PRESET.plant, friction=(replace(LAW, presliding_scatter=value, roughness_seed=seed), None))
    fit = presliding.fit_scatter(records, plant_for, PRESET.sample_time, PRESET.substeps, LAW.static_pos, 1e-9)
    assert allowed[0] <= fit.scatter <= allowed[1] and fit.places == places, fit
    with pytest.raises(ValueError, match="3 places; a repeated reset needs at least 4"):
        presliding.fit_scatter(records[:3], plant_for, PRESET.sample_time, PRESET.substeps, LAW.static_pos, 1e-9)


def test_a_reset_that_slid_the_stage_is_told_from_one_that_held():
    loose = _reset_record(PRESET, -1, 1.0)     # from 0.9 of the -x level to beyond the +x level
    assert loose is not None and presliding.broke_loose(loose, 0.2, PRESET.sample_time)
    held = _reset_record(PRESET, 1, 0.5)
    assert not presliding.broke_loose(held, 0.2, PRESET.sample_time)
    assert presliding.broke_loose(held, 0.3, PRESET.sample_time)          # a reset phase cut short
    # a ramp that never came to a held force has no reset; jumps below a count tell no spread
    assert presliding.reset_jump("ramp", np.linspace(0.0, 60.0, 500), np.zeros(500), 1e-3) is None
    with pytest.raises(ValueError, match="not above one count"):
        presliding.fit_scatter([replace(held, jump_m=5e-10)] * 4, None, PRESET.sample_time, PRESET.substeps,
                               LAW.static_pos, 1e-9)


def test_a_ramp_that_never_slides_is_refused_by_name():
    ramp = presliding.Ramp(1, np.linspace(0.0, 10.0, 50), np.linspace(0.0, 3e-9, 50), 57.0)
    with pytest.raises(ValueError, match="no ramp in -x broke away"):
        presliding.fit_presliding([ramp], 1e-9)
    with pytest.raises(ValueError, match="max_elements=9"):
        presliding.fit_presliding([ramp], 1e-9, max_elements=9)
