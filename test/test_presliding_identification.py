"""``stage-identify presliding``: the Maxwell-slip contact fitted to breakaway bags recorded through the nodes.

``--run`` brings ``nano_stage_presliding`` up (lockstep, recorder composed), ramps the force
open loop once up and once down (the experiments of ``stage-identify breakaway``) and fits
the recorded bags.  The reference plant's contact is known, so the fit is checked against
it: levels, total stiffness, number of elements, the start state of each ramp, and the
elastic jumps upon reset that the fitted model predicts against the jumps the plant itself
makes (simulated here, independently of the fit).  The plant's element shares scatter with
position (``presliding_scatter`` 0.5), which the fit's fixed Iwan shares do not have: the
stated tolerances include that.
"""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from ros_helpers import bin_path, fresh_domain, ros_env
from stage_control.identification import presliding
from stage_sim.presets import get_preset, load_preset_file
from test_presliding import reset_jumps

PRESET = get_preset("nano_stage_presliding")
LAW = PRESET.plant.friction[0]


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    root = tmp_path_factory.mktemp("presliding")
    # 50 N/s: the down ramp reaches 65.55 N in 1.3 s of stage time, still quasi-static (the creep
    # of 14 nm in a second against the elements' 1.1e6 N s/m is 0.015 N); each ramp ends 0.3 um on
    done = subprocess.run(
        [bin_path("stage-identify"), "presliding", str(root / "bags"), "--run", "--config",
         "nano_stage_presliding", "--ramp-rate", "50", "--ramp-distance", "3e-7",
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
    # the base's Stribeck drop and roughness carried over; the damping ratio 0.5 of --damping-ratio
    assert law.coulomb_pos / law.static_pos == pytest.approx(LAW.coulomb_pos / LAW.static_pos)
    assert law.roughness_amplitude == LAW.roughness_amplitude
    assert law.asperity_damping == pytest.approx(
        2.0 * 0.5 * np.sqrt(law.asperity_stiffness * preset.plant.masses[0]))
    # and the presliding feedforward's model is the fitted contact
    gains = preset.gains("presliding_reset")
    assert (gains["presliding_stiffness"], gains["presliding_elements"], gains["presliding_level_pos"],
            gains["presliding_level_neg"]) == (law.asperity_stiffness, law.presliding_elements, law.static_pos,
                                               law.static_neg)


def test_a_ramp_that_never_slides_is_refused_by_name():
    ramp = presliding.Ramp(1, np.linspace(0.0, 10.0, 50), np.linspace(0.0, 3e-9, 50), 57.0)
    with pytest.raises(ValueError, match="no ramp in -x broke away"):
        presliding.fit_presliding([ramp], 1e-9)
    with pytest.raises(ValueError, match="max_elements=9"):
        presliding.fit_presliding([ramp], 1e-9, max_elements=9)
