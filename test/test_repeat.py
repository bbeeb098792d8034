"""stage-repeat (Fig. 3.9): seeded starts, deterministic for a seed, a spread across seeds."""
from __future__ import annotations

import json
import math

import pytest

from stage_control.cli import repeat
from stage_control.cli.repeat import draw_starts
from stage_control.metrics import consecutive_reset_episodes, resets_that_slid

ARGS = ["--controllers", "0.5,0.75", "--runs", "3", "--duration", "15", "--json"]


def run_cli(capsys, *extra):
    assert repeat.main(ARGS + list(extra)) == 0
    return json.loads(capsys.readouterr().out)


def test_the_same_seed_gives_the_same_numbers_and_other_seeds_spread(capsys):
    first, again = run_cli(capsys, "--seed", "3"), run_cli(capsys, "--seed", "3")
    assert first == again
    other = run_cli(capsys, "--seed", "4")
    starts = {(r["carriage_offset_m"], r["orientation_rad"]) for r in first["runs"]}
    assert starts.isdisjoint({(r["carriage_offset_m"], r["orientation_rad"]) for r in other["runs"]})
    times = [r["settling_time_s"] for r in first["runs"] + other["runs"] if r["settling_time_s"] is not None]
    assert len(set(times)) > 1                                   # the starts matter
    for summary in first["controllers"]:
        mine = [r["settling_time_s"] for r in first["runs"]
                if r["controller"] == first["controllers"].index(summary) and r["settling_time_s"] is not None]
        assert summary["settled"] == len(mine) and summary["fraction_settled"] == len(mine) / 3
        if mine:
            assert summary["settling_min_s"] == min(mine) and summary["settling_max_s"] == max(mine)
        # the median over every run counts an unsettled run as longer than any settled one
        every = sorted(mine) + [math.inf] * (3 - len(mine))
        assert summary["settling_median_all_s"] == (every[1] if math.isfinite(every[1]) else None)


def test_starts_lie_within_the_thesis_spread():
    starts = draw_starts(7, 50)
    assert all(0.0 <= offset <= 1.0e-6 and 0.0 <= angle <= 2.0 * math.pi / 100.0 for offset, angle in starts)


def test_consecutive_resets_form_episodes():
    assert consecutive_reset_episodes([1.0, 1.01, 1.02, 3.0, 5.0, 5.04], gap=0.05) == 2
    assert consecutive_reset_episodes([1.0, 2.0, 3.0], gap=0.05) == 0
    assert consecutive_reset_episodes([], gap=0.05) == 0


def test_a_reset_slid_the_stage_when_the_carriage_then_moved_beyond_the_distance_within_the_gap():
    time = [0.0, 0.01, 0.02, 0.03, 0.04, 0.1, 0.2]
    position = [0.0, 0.0, 3e-8, -2e-8, 0.0, 5e-7, 5e-7]     # an elastic jump, later a slide
    assert resets_that_slid(time, position, [0.01], 1e-7, 0.05) == 0   # 30 nm within 50 ms
    assert resets_that_slid(time, position, [0.04], 1e-7, 0.05) == 0   # the slide came after the gap
    assert resets_that_slid(time, position, [0.04], 1e-7, 0.1) == 1
    assert resets_that_slid(time, position, [0.01, 0.04], 1e-7, 0.07) == 1
    assert resets_that_slid(time, position, [], 1e-7, 0.05) == 0


@pytest.mark.parametrize("argv, words", [(["--controllers", "1.5"], "alpha=1.5"),
                                         (["--runs", "0"], "--runs=0"),
                                         (["--preset", "moon"], "--preset='moon'"),
                                         (["--controllers", "ff"], "'presliding_reset' is not offered"),
                                         (["--friction-scale", "0"], "--friction-scale"),
                                         (["--roughness-seed", "-1"], "--roughness-seed=-1"),
                                         (["--creep-onset", "0"], "--creep-onset"),
                                         (["--creep-viscosity", "-1"], "--creep-viscosity"),
                                         (["--creep-viscosity", "1e6"],
                                          "--preset='nano_stage_fig38' with this plant: creep_viscosity")])
def test_bad_arguments_exit_2_naming_them(capsys, argv, words):
    with pytest.raises(SystemExit) as stop:
        repeat.main(argv)
    assert stop.value.code == 2
    assert words in capsys.readouterr().err


def test_the_spindle_orientation_turns_ripple_and_roughness_alike():
    """A start's orientation moves every position-dependent profile (App. D), a rough one too."""
    from stage_sim.presets import get_preset
    rough = get_preset("nano_stage_fig38")
    law = next(law for law in rough.plant.friction if law is not None)
    assert law.ripple_amplitude == 0.0 and law.roughness_amplitude > 0.0
    turned = next(law for law in repeat.oriented(rough, 0.05).plant.friction if law is not None)
    shift = 0.05 * repeat.SPINDLE_LEAD_M / law.ripple_period
    assert turned.ripple_phase == pytest.approx((law.ripple_phase + shift) % (2 * math.pi))
    # the profile moves with the turn: the level of the turned law at x is the old one at x + d
    d = 0.05 * repeat.SPINDLE_LEAD_M / (2 * math.pi)
    for x in (0.0, 3.3e-8, 1.0e-6):
        assert turned.level_scale(x) == pytest.approx(law.level_scale(x + d), rel=1e-9)
    flat = get_preset("nano_stage")
    assert repeat.oriented(flat, 0.05) == flat   # nothing position-dependent: nothing turns


def test_the_spindle_lead_is_the_presets_pitch():
    from stage_sim.presets import NANO_SPINDLE_PITCH_M
    assert repeat.SPINDLE_LEAD_M == NANO_SPINDLE_PITCH_M


def test_a_plant_variant_changes_the_plant_s_friction_and_not_the_controllers():
    from stage_sim.presets import get_preset
    preset = get_preset("nano_stage_presliding")
    varied = repeat.PlantVariant(0.8, roughness_seed=7).apply(preset)
    law, changed = preset.plant.friction[0], varied.plant.friction[0]
    for name in repeat.VARIANT_LEVELS:
        assert getattr(changed, name) == pytest.approx(0.8 * getattr(law, name))
    assert (changed.roughness_seed, changed.asperity_stiffness, changed.presliding_elements) == (
        7, law.asperity_stiffness, law.presliding_elements)
    assert varied.strategy_gains == preset.strategy_gains          # the controllers' model stays
    assert repeat.parse_controllers("pid,ff,0.8") == [("pid", None), ("presliding_reset", None), ("reset_pid", 0.8)]
    with pytest.raises(ValueError, match="friction_scale=-1"):
        repeat.PlantVariant(-1.0)
    creeping = repeat.PlantVariant(creep_viscosity=1e6, creep_onset=0.98).apply(preset).plant.friction[0]
    assert (creeping.creep_viscosity, creeping.creep_onset, creeping.static_pos) == (1e6, 0.98, law.static_pos)
    with pytest.raises(ValueError, match="creep_viscosity=1000000.0: needs presliding_elements"):
        repeat.PlantVariant(creep_viscosity=1e6).apply(get_preset("nano_stage_fig38"))
