"""``stage-identify frf --run``: brings the stage up, records a short noise experiment, analyses it."""
from __future__ import annotations

import json
import subprocess

from ros_helpers import bin_path, fresh_domain, ros_env
from stage_control.identification import fit
from stage_sim.presets import get_preset


def test_frf_run_records_and_identifies_the_simulated_stage(tmp_path):
    truth = fit.linear_plant(fit.parameter_values(get_preset("nano_stage").plant))
    folder = tmp_path / "bags"
    # 3 s of stage time (3000 samples, Welch frames of 300: 3.3 Hz resolution) keeps this under a minute
    done = subprocess.run(
        [bin_path("stage-identify"), "frf", str(folder), "--run", "--config", "nano_stage",
         "--seconds", "3", "--start", "stiffness=2.5e6,damping=300", "--json"],
        capture_output=True, text=True, timeout=300, env=ros_env(fresh_domain()))
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout)
    assert abs(summary["resonance_hz"] / fit.resonance_hz(truth) - 1.0) < 0.03
    assert abs(summary["k_fit"] / truth.stiffness - 1.0) < 0.10
    assert list(folder.glob("*/metadata.yaml"))
    again = subprocess.run([bin_path("stage-identify"), "frf", str(folder), "--run", "--json"],
                           capture_output=True, text=True, timeout=60, env=ros_env(fresh_domain()))
    assert again.returncode == 2 and "not empty" in again.stderr


def test_breakaway_ramps_to_the_stage_force_limit_by_default():
    # nano_stage_fig38's static friction (57.5 N up, 65.55 N down) lies above the 50 N the
    # command once ramped to by default, and every force came back null with status 0
    from stage_control.cli.identify import _experiment_requests, build_parser
    args = build_parser().parse_args(["breakaway", "bags", "--run", "--config", "nano_stage_fig38"])
    requests = _experiment_requests(args, 0.0, get_preset("nano_stage_fig38"))
    limit = get_preset("nano_stage_fig38").gains("reset_pid")["output_limit"]
    assert [r["ramp_force_max"] for r in requests] == [limit, limit]
    assert limit > max(get_preset("nano_stage_fig38").plant.friction[0].static_pos,
                       get_preset("nano_stage_fig38").plant.friction[0].static_neg)


def test_a_breakaway_run_names_the_ramp_that_never_broke_away(tmp_path):
    # 60 N breaks nano_stage_fig38 loose upwards (57.5 N) but not downwards (65.55 N)
    law = get_preset("nano_stage_fig38").plant.friction[0]
    run = subprocess.run(
        [bin_path("stage-identify"), "breakaway", str(tmp_path / "bags"), "--run", "--config",
         "nano_stage_fig38", "--ramp-force-max", "60", "--json"],
        capture_output=True, text=True, timeout=300, env=ros_env(fresh_domain()))
    assert run.returncode == 1, run.stderr[-3000:]
    summary = json.loads(run.stdout)
    assert abs(summary["static_friction_pos_n"] / law.static_pos - 1.0) < 0.05, summary
    assert summary["static_friction_neg_n"] is None
    assert [r["direction"] for r in summary["not_broken_away"]] == [-1]
    assert abs(summary["not_broken_away"][0]["highest_force_n"] - 60.0) < 1.0
    lines = [line for line in run.stderr.splitlines() if "never broke away" in line]
    assert len(lines) == 1 and "-x" in lines[0] and "--ramp-force-max" in lines[0], run.stderr


def test_run_reads_the_start_from_a_parameter_file_and_refuses_a_setup_without_a_plant(tmp_path, capsys):
    from stage_control.cli.identify import _setup_start, main
    setup = tmp_path / "moved.yaml"
    setup.write_text("/**/plant:\n  ros__parameters:\n    preset: nano_stage_fig38\n    initial_position: 2.0e-6\n")
    preset, start = _setup_start(str(setup))
    assert (preset.name, start) == ("nano_stage_fig38", 2.0e-6)
    # a bridged stage's setup has no plant to say where the stage is: nothing is brought up
    assert main(["breakaway", str(tmp_path / "bags"), "--run", "--config", "nano_stage_bridge"]) == 2
    assert "--run needs a setup with a simulated plant" in capsys.readouterr().err
    assert not (tmp_path / "bags").exists()
