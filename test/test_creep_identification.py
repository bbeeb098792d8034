"""``stage-identify creep``: the creep junction fitted to forces held after a slide.

In process against exact Bingham rates; then as a user runs it: ``--run`` brings up a parameter file
of the reference plant with a creep junction (its ``friction_motor.creep_*`` parameters), holds the
force after slides through the setpoint service (``force_reset`` with ``reset_alpha`` -1), records
the bags and fits them; the fit must recover the plant's junction.
"""
import json
import subprocess

import pytest
import yaml

from ros_helpers import bin_path, fresh_domain, ros_env
from stage_control.identification.creep import CreepHold, fit_creep
from stage_sim.presets import PRESLIDING_FIT_FILE, get_preset, load_preset_file

RESOLUTION = 1.0e-9
LEVELS = {1: 57.5, -1: 65.55}


def bingham_hold(direction, force, viscosity=1.0e6, onset=0.97, seconds=0.3):
    """A hold whose carriage creeps exactly at the junction's rate (or holds still below the onset)."""
    rate = direction * max(abs(force) - onset * LEVELS[direction], 0.0) / viscosity
    return CreepHold(f"{direction:+d} {force:g}", direction, direction * force, rate, rate * seconds, seconds)


def test_the_fit_recovers_an_exact_junction_and_the_still_holds_bound_it():
    holds = [bingham_hold(1, f) for f in (55.0, 56.0, 56.5, 57.0)] + [bingham_hold(-1, f) for f in (63.0, 64.0, 65.0)]
    result = fit_creep(holds, LEVELS, RESOLUTION)
    assert result.viscosity == pytest.approx(1.0e6, rel=1e-9)
    assert result.onset == pytest.approx(0.97, rel=1e-9)
    assert (result.creeping, result.held_still) == (5, 2)


def test_one_hold_is_enough_in_the_other_direction_since_the_viscosity_is_shared():
    holds = [bingham_hold(1, 56.0), bingham_hold(1, 57.0), bingham_hold(-1, 64.5)]
    result = fit_creep(holds, LEVELS, RESOLUTION)
    assert result.viscosity == pytest.approx(1.0e6, rel=1e-9)
    assert result.threshold_n["-1"] == pytest.approx(0.97 * LEVELS[-1], rel=1e-9)


def test_no_creeping_hold_is_no_creep():
    result = fit_creep([bingham_hold(1, 50.0), bingham_hold(-1, 60.0)], LEVELS, RESOLUTION)
    assert (result.viscosity, result.onset, result.creeping) == (0.0, 1.0, 0)


@pytest.mark.parametrize("holds,words", [
    ([bingham_hold(1, 56.5), bingham_hold(1, 56.5), bingham_hold(-1, 64.0)], "one force per direction"),
    ([CreepHold("a", 1, 56.0, 1.0e-7, 3.0e-8, 0.3), CreepHold("b", 1, 57.0, 1.01e-7, 3.03e-8, 0.3)],
     r"creep_onset=-.* towards \+1 .* is outside the allowed range \(0, 1\)"),
    ([bingham_hold(1, 56.0), bingham_hold(1, 57.0), CreepHold("still", 1, 57.2, 0.0, 0.0, 0.3)],
     "still: held 57.2 N still, above the fitted onset"),
    ([CreepHold("a", 1, 56.0, 2e-6, 6e-7, 0.3), CreepHold("b", 1, 57.0, 1e-6, 3e-7, 0.3)],
     "does not grow with the held force"),
])
def test_holds_that_are_not_one_junction_are_refused_naming_why(holds, words):
    with pytest.raises(ValueError, match=words):
        fit_creep(holds, LEVELS, RESOLUTION)


def test_the_run_holds_each_fraction_after_a_slide_each_way():
    from stage_control.cli.identify import _experiment_requests, build_parser
    args = build_parser().parse_args(["creep", "bags", "--output", "c.json", "--run",
                                      "--hold-fractions", "0.96", "0.97"])
    preset = get_preset("nano_stage_presliding")
    requests = _experiment_requests(args, 0.0, preset)
    assert [(r["reset_held_fraction"], r["reset_alpha"], r["experiment"]) for r in requests] == [
        (0.96, -1.0, "force_reset")] * 2 + [(0.97, -1.0, "force_reset")] * 2
    assert [r["target"] for r in requests] == pytest.approx([2e-7, 0.0, 2e-7, 0.0])
    assert requests[0]["reset_dwell"] == pytest.approx(0.2)


def test_the_fit_through_the_nodes_recovers_the_plant_s_junction(tmp_path):
    """The reference plant with a junction of 1e6 N s/m beyond 0.97 of its levels (docs/nano_experiments.md
    section 9), six holds (0.95, 0.96, 0.97 of the force each slide slid at, each way): the fit comes within
    15 % of the viscosity and 0.005 of the onset (measured: 1.055e6 N s/m, 0.968; the levels' roughness at
    each hold's place is not known to the fit), and writes a preset file that carries the junction."""
    document = yaml.safe_load((get_preset_config("nano_stage_presliding_reference")).read_text())
    plant = next(v for k, v in document.items() if k.endswith("/plant"))["ros__parameters"]
    plant.update({"friction_motor.creep_viscosity": 1.0e6, "friction_motor.creep_onset": 0.97})
    setup = tmp_path / "creeping.yaml"
    setup.write_text(yaml.safe_dump(document, sort_keys=False))
    output = tmp_path / "creep.json"
    run = subprocess.run(
        [bin_path("stage-identify"), "creep", str(tmp_path / "bags"), "--run", "--config", str(setup),
         "--hold-fractions", "0.95", "0.96", "0.97", "--output", str(output), "--json"],
        capture_output=True, text=True, timeout=300, env=ros_env(fresh_domain()))
    assert run.returncode == 0, run.stderr[-3000:]
    summary = json.loads(run.stdout)
    assert summary["base"] == "nano_stage_presliding_reference"
    assert summary["creep_viscosity_ns_per_m"] == pytest.approx(1.0e6, rel=0.15), summary
    assert summary["creep_onset"] == pytest.approx(0.97, abs=0.005), summary
    assert summary["creeping_holds"] >= 4 and summary["still_holds"] >= 1
    law = load_preset_file(output).plant.friction[0]
    assert (law.creep_viscosity, law.creep_onset) == (summary["creep_viscosity_ns_per_m"], summary["creep_onset"])
    reference = get_preset("nano_stage_presliding_reference").plant.friction[0]
    assert law.presliding_elements == reference.presliding_elements
    # the same bags on an identified contact given as its preset file (the shipped fit): the junction joins
    # that contact, its levels (57.15 / 65.35 N) make the onset, and the file's base and sources carry over
    chained = tmp_path / "chained.json"
    again = subprocess.run(
        [bin_path("stage-identify"), "creep", str(tmp_path / "bags"), "--base", str(PRESLIDING_FIT_FILE),
         "--output", str(chained), "--json"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr[-3000:]
    refit = json.loads(again.stdout)
    identified = load_preset_file(PRESLIDING_FIT_FILE).plant.friction[0]
    assert refit["creep_viscosity_ns_per_m"] == pytest.approx(summary["creep_viscosity_ns_per_m"], rel=1e-9)
    assert refit["creep_onset"] == pytest.approx(summary["creep_onset"] * 57.5 / 57.15, rel=0.01)
    written = json.loads(chained.read_text())
    assert written["base"] == json.loads(PRESLIDING_FIT_FILE.read_text())["base"]
    assert "stage-identify presliding" in written["sources"]["friction"]
    law = load_preset_file(chained).plant.friction[0]
    assert (law.static_pos, law.asperity_stiffness, law.creep_viscosity) == (
        identified.static_pos, identified.asperity_stiffness, refit["creep_viscosity_ns_per_m"])


def get_preset_config(name):
    from stage_control.nodes.bringup import resolve_config
    return resolve_config(name)
