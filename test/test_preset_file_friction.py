"""Preset files (stage-identify fit, --preset-file) set every friction field, the App. D ripple and
roughness included, through the same validation as the law itself."""
from __future__ import annotations

import json
import math

import pytest

from stage_sim.friction import FrictionLaw, friction_bounds
from stage_sim.presets import PRESET_FILE_FRICTION_KEYS, get_preset, load_preset_file

ROUGH = {"static_pos": 57.5, "static_neg": 65.55, "coulomb_pos": 57.2125, "stribeck_shape": 1.0e6,
         "asperity_stiffness": None, "roughness_amplitude": 0.005, "roughness_wavelength_min": 5.0e-9,
         "roughness_wavelength_max": 1.0e-7, "roughness_harmonics": 8, "roughness_seed": 3,
         "ripple_amplitude": 0.01, "ripple_period": 5.0e-4, "ripple_phase": 0.7}


def _load(tmp_path, friction: dict, base: str = "nano_stage"):
    path = tmp_path / "preset.json"
    path.write_text(json.dumps({"base": base, "name": "rough_file", "friction": friction}))
    return load_preset_file(path)


def test_every_friction_field_is_settable_from_a_preset_file():
    names = {f for f in FrictionLaw.__dataclass_fields__}
    assert set(PRESET_FILE_FRICTION_KEYS) == names


def test_a_rough_rippled_contact_from_a_file_is_the_law_written_in_it(tmp_path):
    law = _load(tmp_path, ROUGH).plant.friction[0]
    for name, value in ROUGH.items():
        assert getattr(law, name) == value
    # the levels follow the file's profile: ripple plus roughness at a position, by their closed forms
    x = 3.7e-7
    theta = 2.0 * math.pi * x / 5.0e-4 + 0.7
    roughness_only = FrictionLaw(static_pos=1.0, roughness_amplitude=0.005, roughness_wavelength_min=5.0e-9,
                                 roughness_wavelength_max=1.0e-7, roughness_seed=3, ripple_phase=0.7)
    scale = 1.0 + 0.01 * math.sin(theta) + (roughness_only.level_scale(x) - 1.0)
    assert friction_bounds(law, x, 0.0) == pytest.approx((65.55 * scale, 57.5 * scale), rel=1e-12)
    # the seed matters: another one gives another profile
    other = _load(tmp_path, {**ROUGH, "roughness_seed": 4}).plant.friction[0]
    assert other.level_scale(x) != law.level_scale(x)


def test_a_file_can_write_the_fig_3_8_contact_and_gets_the_shipped_preset_back(tmp_path):
    shipped = get_preset("nano_stage_fig38").plant.friction[0]
    fields = {name: getattr(shipped, name) for name in PRESET_FILE_FRICTION_KEYS}
    assert _load(tmp_path, fields).plant.friction[0] == shipped


@pytest.mark.parametrize("field, value, words", [
    ("roughness_amplitude", 1.5, "roughness_amplitude=1.5: must be in [0, 1 - ripple_amplitude)"),
    ("roughness_harmonics", 40, "roughness_harmonics=40: must be an integer in [1, 32]"),
    ("roughness_harmonics", 2.5, "roughness_harmonics=2.5: must be a whole number"),
    ("roughness_seed", -1, "roughness_seed=-1: must be an integer in [0, 2**53)"),
    ("roughness_wavelength_max", 1.0e-3, "need 0 < min <= max <= ripple_period"),
    ("ripple_amplitude", -0.1, "ripple_amplitude=-0.1: must be in [0, 1)"),
    ("ripple_period", 0.0, "ripple_period=0.0: must be > 0 m"),
    ("ripple_phase", "north", "ripple_phase='north': must be a number"),
    ("roughness_seed", True, "roughness_seed=True: must be a whole number"),
])
def test_bad_ripple_and_roughness_fields_are_refused_naming_the_field_and_range(tmp_path, field, value, words):
    with pytest.raises(ValueError) as error:
        _load(tmp_path, {**ROUGH, field: value})
    assert words in str(error.value) and str(error.value).startswith("preset file friction")


def test_a_friction_entry_that_is_no_object_is_refused(tmp_path):
    with pytest.raises(ValueError, match="preset file friction"):
        _load(tmp_path, [1, 2])   # type: ignore[arg-type]
