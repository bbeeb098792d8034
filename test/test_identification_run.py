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
