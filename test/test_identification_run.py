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


def test_breakaway_run_ramps_to_the_force_limit_and_names_a_ramp_that_never_broke_away(tmp_path):
    # nano_stage_fig38's static friction (57.5 N up, 65.55 N down) lies above the 50 N the
    # command once ramped to by default, and every force came back null with status 0
    law = get_preset("nano_stage_fig38").plant.friction[0]
    outcomes = {}
    for name, extra in (("default", []), ("short", ["--ramp-force-max", "30"])):
        outcomes[name] = subprocess.run(
            [bin_path("stage-identify"), "breakaway", str(tmp_path / name), "--run", "--config",
             "nano_stage_fig38", *extra, "--json"],
            capture_output=True, text=True, timeout=300, env=ros_env(fresh_domain()))
    found = outcomes["default"]
    assert found.returncode == 0, found.stderr[-3000:]
    summary = json.loads(found.stdout)
    assert abs(summary["static_friction_pos_n"] / law.static_pos - 1.0) < 0.05, summary
    assert abs(summary["static_friction_neg_n"] / law.static_neg - 1.0) < 0.05, summary
    assert summary["not_broken_away"] == []
    short = outcomes["short"]
    assert short.returncode == 1, short.stderr[-3000:]
    summary = json.loads(short.stdout)
    assert summary["static_friction_pos_n"] is None and summary["static_friction_neg_n"] is None
    assert [r["direction"] for r in summary["not_broken_away"]] == [1, -1]
    lines = [line for line in short.stderr.splitlines() if "never broke away" in line]
    assert len(lines) == 2 and all("--ramp-force-max" in line for line in lines), short.stderr
