"""The seeded roughness of the friction levels (App. D): its spectrum, bounds, seed and spindle turn.

The checks are on the profile a law gives through :func:`friction_bounds`,
against properties stated in the docstring of
:func:`stage_sim.friction.roughness` (a sampled spectrum, a shifted copy),
not against stored numbers; the compiled kernel's bounds are compared with
the Python ones on the same law.
"""
import math

import numpy as np
import pytest

from stage_sim import kernel
from stage_sim.friction import FrictionLaw, friction_bounds
from stage_sim.plant import PlantModel

TURN = 5.0e-4   # m, the default ripple period: one spindle turn (App. D.1)


def rough(**fields):
    values = dict(static_pos=10.0, roughness_amplitude=0.05, roughness_wavelength_min=2.0e-8,
                  roughness_wavelength_max=2.0e-7, roughness_harmonics=8, roughness_seed=3)
    values.update(fields)
    return FrictionLaw(**values)


def profile(law, positions):
    return np.array([friction_bounds(law, x, 0.0)[1] for x in positions]) / law.static_pos - 1.0


def test_the_profile_is_whole_harmonics_of_the_turn_within_the_wavelength_band():
    law = rough()
    samples = 2 ** 16                      # 7.6 nm apart, well below the shortest wavelength
    positions = np.arange(samples) * TURN / samples
    spectrum = np.abs(np.fft.rfft(profile(law, positions))) / samples
    lines = np.flatnonzero(spectrum > 1e-6)
    # one turn holds whole periods only, so the spectrum of one turn has at most 8 sharp lines ...
    assert 1 <= len(lines) <= law.roughness_harmonics
    # ... at harmonics n whose wavelength TURN / n lies inside the band
    wavelengths = TURN / lines
    assert np.all(wavelengths >= law.roughness_wavelength_min * (1 - 1e-3))
    assert np.all(wavelengths <= law.roughness_wavelength_max * (1 + 1e-3))
    # energy off those lines is numerical noise
    assert spectrum[lines].sum() > 1e3 * np.delete(spectrum, lines).sum()


def test_the_profile_stays_within_its_amplitude_and_has_nm_structure():
    law = rough()
    positions = np.linspace(0.0, 2.0e-6, 4001)
    values = profile(law, positions)
    assert np.max(np.abs(values)) <= law.roughness_amplitude + 1e-12
    assert np.ptp(values) > 0.5 * law.roughness_amplitude
    # it changes sign within the longest wavelength, over and over
    crossings = np.count_nonzero(np.diff(np.sign(values)) != 0)
    assert crossings >= 2.0e-6 / law.roughness_wavelength_max


def test_a_seed_gives_one_profile_and_another_seed_another():
    positions = np.linspace(0.0, 1.0e-6, 301)
    assert np.array_equal(profile(rough(), positions), profile(rough(), positions))
    assert np.max(np.abs(profile(rough(), positions) - profile(rough(roughness_seed=4), positions))) > 0.01
    # a seed given as a whole float (a ROS double parameter) is the same seed
    assert np.array_equal(profile(rough(roughness_seed=3.0, roughness_harmonics=8.0), positions),
                          profile(rough(), positions))


def test_the_spindle_orientation_shifts_the_profile_like_the_ripple():
    """A phase of ``theta`` is the profile moved by ``theta TURN / (2 pi)``, and a turn repeats it."""
    positions = np.linspace(0.0, 1.0e-6, 201)
    theta = 0.7
    turned = profile(rough(ripple_phase=theta), positions)
    moved = profile(rough(), positions + theta * TURN / (2.0 * math.pi))
    np.testing.assert_allclose(turned, moved, atol=1e-9)
    np.testing.assert_allclose(profile(rough(), positions + TURN), profile(rough(), positions), atol=1e-9)


def test_ripple_and_roughness_add_up():
    positions = np.linspace(0.0, 1.0e-6, 101)
    both = profile(rough(ripple_amplitude=0.1), positions)
    ripple = 0.1 * np.sin(2.0 * math.pi * positions / TURN)
    np.testing.assert_allclose(both, ripple + profile(rough(), positions), atol=1e-12)


@pytest.mark.parametrize("fields,named", [
    (dict(roughness_amplitude=1.0), "roughness_amplitude"),
    (dict(roughness_amplitude=0.6, ripple_amplitude=0.5), "roughness_amplitude"),
    (dict(roughness_amplitude=-0.1), "roughness_amplitude"),
    (dict(roughness_wavelength_min=3.0e-7), "roughness_wavelength_min"),
    (dict(roughness_wavelength_min=0.0), "roughness_wavelength_min"),
    (dict(roughness_wavelength_max=1.0e-3), "roughness_wavelength_max"),
    (dict(roughness_harmonics=0), "roughness_harmonics"),
    (dict(roughness_harmonics=2.5), "roughness_harmonics"),
    (dict(roughness_harmonics=33), "roughness_harmonics"),
    (dict(roughness_seed=-1), "roughness_seed"),
])
def test_bad_roughness_fields_are_refused_by_name(fields, named):
    with pytest.raises(ValueError, match=named):
        rough(**fields)


def test_the_kernel_bounds_equal_the_python_bounds():
    law = rough(static_neg=8.0, coulomb_pos=9.5, stribeck_shape=1.0e6, ripple_amplitude=0.02,
                ripple_phase=1.3)
    plant = PlantModel(masses=(171.0, 1.6), stiffness=1.7e6, damping=550.0, friction=(law, None))
    vector = kernel.PlantArrays.from_plant(plant, 1.0e-4).vector()
    rng = np.random.default_rng(0)
    cached_scale, cached_at = 1.0, math.nan
    for position, velocity in zip(rng.uniform(-1e-5, 1e-5, 200), rng.normal(0.0, 1e-6, 200)):
        scale = kernel.contact_scale(vector, 0, position, cached_scale, cached_at)
        assert kernel.contact_bounds(vector, 0, scale, velocity) == pytest.approx(
            friction_bounds(law, position, velocity), rel=1e-13)
        # a stuck contact keeps its scale: the cached one is returned at the same position only
        assert kernel.contact_scale(vector, 0, position, scale, position) == scale
        assert kernel.contact_scale(vector, 0, position, 2.0, position) == 2.0
        cached_scale, cached_at = scale, position
